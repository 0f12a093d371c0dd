"""Live tracking during a take: the sensors' depth previews → a :class:`~kinemesh_core.tracking.Tracker` → the viewer.

When a take starts in a session that has ``calibration.json`` and a transferred ``init`` capture, the
:class:`LiveTracker`

1. gets the athlete's body once per session: the static initialization of the init capture runs in a
   worker *process* (a spawned ``ProcessPoolExecutor``: it reads the capture and fits for seconds, which
   must not hold the server's GIL), and its betas, pose and deformation are cached;
2. raises the relay's preview rate and size (``LiveOptions.preview_rate_hz`` / ``preview_max_width``),
   starts the take as :class:`kinemesh_core.processing.TakeStart` does (placing the body on the first depth
   preview of every calibrated sensor, then catching up), then keeps the newest unfitted preview of each sensor
   and fits the one of the sensor fitted longest ago (:func:`next_sensor`), back-projected by the session's
   :class:`kinemesh_core.processing.CalibratedRig` (previews keep every ``step``-th pixel) at its exposure time
   on the master clock (:func:`clock_for`: the sensor manager's clock estimate, else the receipt time), with
   :meth:`kinemesh_core.tracking.TrackingOptions.live`. Each fit is offered to
   ``viewer.push_live`` (the skeleton every fit, mesh offsets every ``mesh_every_s``). A preview that was
   replaced before the tracker got to it is dropped, never queued;
3. stops with the take and reports ``state``, ``fits_per_s``, ``last_rms_mm``, latency and drop counts
   through :meth:`LiveTracker.status` (``GET /api/v1/sessions/{id}`` → ``live``).

The per-frame fit runs in one daemon *thread*: it is NumPy/pykdtree work whose large kernels release the
GIL; ``benchmarks/bench_live.py`` measures how long the event loop waits meanwhile.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from kinemesh_core.processing import AthleteBody, CalibratedRig, TakeStart, TakeStartOptions
from kinemesh_core.typed import Array

log = logging.getLogger(__name__)


#: ``state`` values of :meth:`LiveTracker.status`.
LIVE_STATES = (
    "idle",  # no take is being tracked
    "no_calibration",  # the session has no usable calibration.json
    "no_init",  # the session has no transferred init capture
    "initializing",  # the static initialization of the init capture runs (once per session)
    "waiting",  # waiting for the first depth previews of the take
    "tracking",
    "lost",  # the tracker lost the body and tries to find it again
    "failed",  # something went wrong; ``reason`` says what
)


class PreviewSource(Protocol):
    """What the live tracker needs from the preview relay (:class:`app.studio.previews.PreviewRelay`)."""

    def get(self, sensor_id: str, channel: str) -> Any: ...


class LiveSink(Protocol):
    """What the live tracker needs from the viewer (:class:`app.viewer.ViewerServer`)."""

    def start_live(self, model: Any, betas: Array | None = None) -> None: ...
    def push_live(
        self,
        poses: Array,
        transl: Array,
        *,
        offsets: Array | None = None,
        clouds: dict[str, Array] | None = None,
        t_master_ns: int | None = None,
    ) -> None: ...
    def stop_live(self) -> None: ...


@dataclass(frozen=True)
class LiveOptions:
    """Rates and sizes of the live track.

    ``preview_rate_hz``/``preview_max_width`` are what the relay asks the daemons for during a take (the
    protocol allows ≤ 15 Hz, ≤ 640 px). ``locate_at_start`` places the initialized body on the first previews
    (postures × headings, as ``kinemesh process`` does) instead of starting from the init pose. ``tracking``
    replaces the tracker's options (default :meth:`~kinemesh_core.tracking.TrackingOptions.live`, made for
    preview rates). ``catch_up_s``, ``catch_up_passes``, ``relocate_s`` and ``start_heading_offsets`` are the
    take start's (:class:`~kinemesh_core.processing.TakeStartOptions`).
    """

    preview_rate_hz: float = 15.0
    preview_max_width: int = 256
    mesh_every_s: float = 1.0
    poll_interval_s: float = 0.003
    first_preview_timeout_s: float = 5.0
    locate_at_start: bool = True
    update_deformations: bool = True
    deformation_every: int = 6
    init_in_process: bool = True
    catch_up_s: float = 0.15
    catch_up_passes: int = 8
    relocate_s: float = 0.4
    replace_after_s: float = 1.5  # lost this long: place the body again as at the take's start
    start_heading_offsets: tuple[float, ...] = (0.0,)  # headings tried at the take's start, about the init's
    warmup_fits: int = 4  # the first fits use the take-start fit options (the placed body may be stale)
    stats_window_s: float = 3.0
    tracking: Any = None  # kinemesh_core.tracking.TrackingOptions; None: TrackingOptions.live()

    def __post_init__(self) -> None:
        if not 0 < self.preview_rate_hz <= 15 or not 16 <= self.preview_max_width <= 640:
            raise ValueError(
                f"preview_rate_hz must be in (0, 15] and preview_max_width in [16, 640], "
                f"got {self.preview_rate_hz}, {self.preview_max_width}"
            )
        if self.mesh_every_s <= 0 or self.poll_interval_s <= 0 or self.deformation_every < 1:
            raise ValueError(
                f"mesh_every_s, poll_interval_s must be > 0 and deformation_every >= 1, got "
                f"{self.mesh_every_s}, {self.poll_interval_s}, {self.deformation_every}"
            )


@dataclass
class _Stats:
    fits: int = 0
    dropped: int = 0
    late: int = 0
    lost: int = 0
    replaced: int = 0  # times the body was placed again after a long loss
    starts: list[dict[str, Any]] = field(default_factory=list)  # each placing: how it went (status "starts")
    offered: int = 0
    last_rms_mm: float | None = None
    last_status: str = ""
    fit_times: list[float] = field(default_factory=list)  # monotonic end times of recent fits
    latencies_s: list[float] = field(default_factory=list)  # preview receipt → push, recent fits
    fit_s: list[float] = field(default_factory=list)
    by_sensor: dict[str, int] = field(default_factory=dict)  # fits per sensor
    last_fit: dict[str, Any] = field(default_factory=dict)  # the last fit that was not ``lost``: its quality
    statuses: dict[str, int] = field(default_factory=dict)  # fits per TrackedFrame.status (ok/poor/lost/reinit)
    clock_timed: int = 0  # previews timed with the sensor manager's clock estimate
    receipt_timed: int = 0  # previews timed by their receipt (no estimate yet)
    ages_s: list[float] = field(default_factory=list)  # receipt (master wall clock) − mapped exposure time


def next_sensor(pending: dict[str, tuple[int, Any]], turn: dict[str, int]) -> str:
    """The sensor whose preview the live tracker fits next: of ``pending`` (sensor → (master time, preview),
    each newer than the track), the sensor fitted longest ago (``turn``: sensor → the fit count at its last
    fit; missing = never), the oldest preview on a tie."""
    if not pending:
        raise ValueError("next_sensor: no pending preview")
    return min(pending, key=lambda k: (turn.get(k, 0), pending[k][0]))


def _initialize_session(session_dir: str, init_capture: str, model_name: str) -> AthleteBody:
    """Static initialization of ``init_capture`` (runs in a worker process): the same steps as ``kinemesh process``."""
    from kinemesh_core.body_model import resolve_body_model
    from kinemesh_core.processing import ProcessingError, initialize_athlete
    from kinemesh_core.recording import open_session

    model, _ = resolve_body_model(model_name)
    try:
        session = open_session(Path(session_dir))
        rig = CalibratedRig.from_session(session)
        init = initialize_athlete(model, session, rig, init_capture)
    except (ValueError, OSError) as exc:  # a damaged recording (ProcessingError passes through as it is)
        raise ProcessingError(f"cannot read the init capture {init_capture}: {exc}") from None
    return AthleteBody.from_init(init)


def _ignore_sigint() -> None:
    """Worker processes leave Ctrl-C to the studio (which shuts the pool down), instead of each printing a traceback."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _model_name_for(session_dir: Path) -> str:
    """The spec of the body model ``kinemesh process`` picks for the session (what the worker loads)."""
    from app.body_model import app_body_model

    return app_body_model(None, session_dir)[1]


def _shape_mtime(session_dir: Path) -> float:
    """When the athlete's stored shape of the session changed (0: none): a new one is a new initialization."""
    p = Path(session_dir) / "athlete_shape.json"
    return p.stat().st_mtime if p.is_file() else 0.0


class LiveTracker:
    """Track the take being recorded from the depth previews and stream it to the viewer.

    Parameters
    ----------
    source : the preview relay (``get(sensor_id, "depth")`` → newest preview or None).
    viewer : where the poses go (``start_live``/``push_live``/``stop_live``), or None (status only).
    to_master : ``(sensor_id, t_sensor_ns) -> t_master_ns | None`` (the sensor manager's clock estimate);
        None or a None answer falls back to the preview's receipt time.
    set_preview_settings : called with the take's ``PreviewSettings`` at start and the previous ones at stop.
    options : :class:`LiveOptions`.
    initializer : ``(session_dir, init_capture, model_name) -> AthleteBody``; the default runs the static
        initialization in a worker process.
    model_loader : ``session_dir -> (model, model_name)``; the default picks the session's model as
        ``kinemesh process`` does.
    """

    def __init__(
        self,
        source: PreviewSource,
        viewer: LiveSink | None = None,
        *,
        to_master: Callable[[str, int], int | None] | None = None,
        set_preview_settings: Callable[[Any], None] | None = None,
        preview_settings: Callable[[], Any] | None = None,
        options: LiveOptions | None = None,
        initializer: Callable[[str, str, str], AthleteBody] | None = None,
        model_loader: Callable[[Path], tuple[Any, str]] | None = None,
    ) -> None:
        self.source = source
        self.viewer = viewer
        self.to_master = to_master
        self.set_preview_settings = set_preview_settings
        self.preview_settings = preview_settings
        self.options = options or LiveOptions()
        self.initializer = initializer
        self.model_loader = model_loader or self._default_model_loader
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session_id: int | None = None
        self._take: str | None = None
        self._state = "idle"
        self._reason = ""
        self._stats = _Stats()
        self._inits: dict[tuple[str, str, float, float, str], Future[AthleteBody]] = {}
        self._init_wait_s: float | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._saved_settings: Any = None
        self._started_mono = 0.0
        self._clock_warned: set[str] = set()

    # ------------------------------------------------------------------ control
    def start(self, session_id: int, session_dir: Path, take: str, init_capture: str | None) -> dict[str, Any]:
        """Begin tracking ``take`` (stops a previous one). Returns :meth:`status` right away; the work is in a
        thread. Without a calibration or an init capture the state says so and nothing runs."""
        self.stop()
        d = Path(session_dir)
        with self._lock:
            self._session_id, self._take = session_id, take
            self._stats = _Stats()
            self._started_mono = time.monotonic()
            self._init_wait_s = None
        cal_path = d / "calibration.json"
        if not cal_path.is_file():
            self._set("no_calibration", "calibrate the rig first: the live track needs the camera positions")
            return self.status(session_id)
        if not init_capture:
            self._set("no_init", "record the initialization (the athlete standing still) before the take")
            return self.status(session_id)
        try:
            from kinemesh_core.calibration import load_calibration

            cal = load_calibration(cal_path)
        except ValueError as exc:
            self._set("no_calibration", f"calibration.json cannot be used: {exc}")
            return self.status(session_id)
        from kinemesh_core.processing import ProcessingError

        try:
            rig = CalibratedRig.from_calibration(cal)
        except ProcessingError:
            self._set("no_calibration", "no sensor has a calibrated pose: run the calibration again")
            return self.status(session_id)
        self._set("initializing", "")
        self._stop = threading.Event()
        if self.set_preview_settings is not None and self.preview_settings is not None:
            old = self.preview_settings()
            self._saved_settings = old
            channels = tuple(old.channels) if "depth" in old.channels else ("depth", *old.channels)
            self.set_preview_settings(
                old.model_copy(
                    update={
                        "rate_hz": self.options.preview_rate_hz,
                        "max_width": self.options.preview_max_width,
                        "channels": channels,
                    }
                )
            )
        key = (str(d.resolve()), init_capture, cal_path.stat().st_mtime, _shape_mtime(d), "")
        self._thread = threading.Thread(
            target=self._run, args=(d, init_capture, rig, key, self._stop), name="live-tracker", daemon=True
        )
        self._thread.start()
        return self.status(session_id)

    def stop(self) -> None:
        """End the live track (the take stopped): the thread ends after its current fit; previews go back."""
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None:
            # Do not hold the caller (the event loop) for long: the thread ends after its current fit.
            t.join(timeout=0.2)
        if self._saved_settings is not None and self.set_preview_settings is not None:
            self.set_preview_settings(self._saved_settings)
            self._saved_settings = None
        with self._lock:
            if self._state not in ("no_calibration", "no_init", "failed"):
                self._state, self._reason = "idle", ""

    def close(self) -> None:
        self.stop()
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    # ------------------------------------------------------------------ status
    def body_state(self, session_dir: Path) -> str:
        """The athlete's body for the session's live track: ``none``, ``fitting``, ``ready`` or ``failed``."""
        d = str(Path(session_dir).resolve())
        with self._lock:
            futs = [f for k, f in self._inits.items() if k[0] == d]
        if not futs:
            return "none"
        f = futs[-1]
        if not f.done():
            return "fitting"
        return "failed" if f.exception() is not None else "ready"

    def body_result(self, session_dir: Path) -> tuple[str, AthleteBody | None, str]:
        """(state, the fitted body when ready, the failure reason when failed) of the session's latest
        static initialization — what the initialization wizard shows."""
        d = str(Path(session_dir).resolve())
        with self._lock:
            futs = [f for k, f in self._inits.items() if k[0] == d]
        if not futs:
            return "none", None, ""
        f = futs[-1]
        if not f.done():
            return "fitting", None, ""
        exc = f.exception()
        if exc is not None:
            return "failed", None, str(exc) or type(exc).__name__
        return "ready", f.result(), ""

    def status(self, session_id: int | None = None, session_dir: Path | None = None) -> dict[str, Any]:
        """``{state, reason, take, fits, fits_per_s, last_rms_mm, latency_ms, dropped, ...}`` for the session
        being tracked; ``{"state": "idle"}`` for any other session. With ``session_dir``, ``body`` says whether
        the athlete's body is fitted (:meth:`body_state`)."""
        extra = {} if session_dir is None else {"body": self.body_state(session_dir)}
        with self._lock:
            if session_id is not None and session_id != self._session_id:
                return {"state": "idle", "reason": "", "take": None, **extra}
            st = self._stats
            now = time.monotonic()
            w = self.options.stats_window_s
            recent = [t for t in st.fit_times if now - t <= w]
            span = min(w, max(now - self._started_mono, 1e-3))
            lat = sorted(st.latencies_s)
            return {
                "state": self._state,
                "reason": self._reason,
                "take": self._take,
                "fits": st.fits,
                "fits_per_s": round(len(recent) / span, 2) if recent else 0.0,
                "last_rms_mm": None if st.last_rms_mm is None else round(st.last_rms_mm, 2),
                "last_fit_status": st.last_status,
                "latency_ms": round(1000 * lat[len(lat) // 2], 1) if lat else None,
                "fit_ms": round(1000 * float(np.median(st.fit_s)), 1) if st.fit_s else None,
                "previews_offered": st.offered,
                "previews_dropped": st.dropped,
                "late_skipped": st.late,
                "lost_fits": st.lost,
                "body_replaced": st.replaced,
                "starts": [dict(x) for x in st.starts[-5:]],
                "fits_by_sensor": dict(st.by_sensor),
                "fit_statuses": dict(st.statuses),
                "last_fit": dict(st.last_fit),
                "previews_timed_by_clock": st.clock_timed,
                "previews_timed_by_receipt": st.receipt_timed,
                "preview_age_ms": round(1000 * float(np.median(st.ages_s)), 1) if st.ages_s else None,
                "init_wait_s": self._init_wait_s,
                **extra,
            }

    def _set(self, state: str, reason: str, stop: threading.Event | None = None) -> None:
        with self._lock:
            if stop is not None and stop.is_set():
                return
            self._state, self._reason = state, reason
        if state in ("no_calibration", "no_init", "failed"):
            log.info("live tracking: %s (%s)", state, reason)

    # ------------------------------------------------------------------ body
    @staticmethod
    def _default_model_loader(session_dir: Path) -> tuple[Any, str]:
        from app.body_model import app_body_model

        return app_body_model(None, session_dir)

    def prepare(self, session_dir: Path, init_capture: str) -> bool:
        """Start the static initialization of ``init_capture`` now (the studio calls this when an init capture
        has been transferred), so the next take's live track need not wait for it. False when the session has
        no calibration yet (the take will initialize then)."""
        d = Path(session_dir)
        cal_path = d / "calibration.json"
        if not cal_path.is_file() or self.initializer is not None or not self.options.init_in_process:
            return False  # only the worker process runs it off the caller's thread
        key = (str(d.resolve()), init_capture, cal_path.stat().st_mtime, _shape_mtime(d), _model_name_for(d))
        self._future(d, init_capture, key)
        return True

    def _future(self, d: Path, init_capture: str, key: tuple[str, str, float, float, str]) -> Future[AthleteBody]:
        with self._lock:
            fut = self._inits.get(key)
            if fut is not None and not (fut.done() and fut.exception() is not None):
                return fut
            if self.initializer is not None:
                fut = Future()
                try:
                    fut.set_result(self.initializer(str(d), init_capture, key[4]))
                except Exception as exc:
                    fut.set_exception(exc)
            elif self.options.init_in_process:
                import multiprocessing

                if self._pool is None:
                    ctx = multiprocessing.get_context("spawn")  # never fork a process that runs servers/threads
                    self._pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_ignore_sigint)
                fut = self._pool.submit(_initialize_session, str(d), init_capture, key[4])
            else:
                fut = Future()
                try:
                    fut.set_result(_initialize_session(str(d), init_capture, key[4]))
                except Exception as exc:
                    fut.set_exception(exc)
            self._inits[key] = fut
            return fut

    def _initialize(
        self,
        d: Path,
        init_capture: str,
        model_name: str,
        key: tuple[str, str, float, float, str],
        stop: threading.Event,
    ) -> AthleteBody:
        # A take that stops during the initialization leaves it running: its result serves the next take.
        fut = self._future(d, init_capture, (*key[:4], model_name))
        t0 = time.monotonic()
        while not fut.done():
            if stop.wait(0.1):
                raise _Stopped
        with self._lock:
            self._init_wait_s = round(time.monotonic() - t0, 2)
        return fut.result()

    # ------------------------------------------------------------------ the loop
    def _run(self, d: Path, init_capture: str, rig: CalibratedRig, key: Any, stop: threading.Event) -> None:
        try:
            self._track(d, init_capture, rig, key, stop)
        except _Stopped:
            pass
        except Exception as exc:  # live tracking is a nicety: report it, never take the studio down
            log.exception("live tracking failed")
            self._set("failed", f"live tracking stopped: {exc}", stop)
        finally:
            if self.viewer is not None:
                try:
                    self.viewer.stop_live()
                except Exception as exc:
                    log.debug("viewer stop_live: %s", exc)

    def _t_master(self, sid: str, img: Any) -> int:
        t = None
        if self.to_master is not None and int(getattr(img, "t_sensor_ns", 0)) > 0:
            try:
                t = self.to_master(sid, int(img.t_sensor_ns))
            except Exception as exc:  # never silently: the receipt time is a poor time base
                if sid not in self._clock_warned:
                    self._clock_warned.add(sid)
                    log.warning("live tracking: no clock estimate for %s (%s); using receipt times", sid, exc)
        with self._lock:
            if t is None:
                self._stats.receipt_timed += 1
            else:
                self._stats.clock_timed += 1
        if t is None:
            t = int(getattr(img, "received_ns", 0)) or time.time_ns()
        return int(t)

    @staticmethod
    def _observation(rig: CalibratedRig, sid: str, img: Any, t_master_ns: int) -> Any:
        depth = np.frombuffer(img.payload, dtype="<u2").reshape(img.height, img.width)
        return rig.observe(sid, depth, t_master_ns)

    def _newest(self, rig: CalibratedRig, seen: dict[str, int]) -> list[tuple[int, str, Any]]:
        """The new newest depth preview of every sensor (each at most once), in master-time order."""
        out = []
        for sid in rig.sensor_ids:
            img = self.source.get(sid, "depth")
            if img is None or img.encoding != "u16le":
                continue
            # The relay numbers what it receives per sensor/channel (``seq``); the daemon's frame index is
            # full-rate, so it counts replaced previews only where ``seq`` is missing.
            mark = int(getattr(img, "seq", 0) or img.frame_index)
            prev = seen.get(sid)
            if prev == mark:
                continue
            seen[sid] = mark
            with self._lock:
                self._stats.offered += 1
                if prev is not None and int(getattr(img, "seq", 0)) > 0 and mark > prev + 1:
                    self._stats.dropped += mark - prev - 1  # replaced in the relay before the tracker read them
            out.append((self._t_master(sid, img), sid, img))
        out.sort(key=lambda x: x[0])
        return out

    def _catch_up(
        self,
        starter: TakeStart,
        start: Any,
        first: dict[str, Any],
        rig: CalibratedRig,
        seen: dict[str, int],
        stop: threading.Event,
    ) -> tuple[Any, dict[str, Any]]:
        """:meth:`TakeStart.catch_up` on the newest previews (placing the body takes seconds, and the athlete
        moves meanwhile); the pass counts and the final age go into the status's ``starts``."""

        def newest() -> dict[str, Any]:
            return {sid: self._observation(rig, sid, img, t) for t, sid, img in self._newest(rig, seen)}

        caught = starter.catch_up(start, first, newest, time.time_ns, stop.is_set, stop.wait)
        with self._lock:
            self._stats.starts.append(caught.report())
        return caught.state, dict(caught.observations)

    def _track(self, d: Path, init_capture: str, rig: CalibratedRig, key: Any, stop: threading.Event) -> None:
        from kinemesh_core.deformation import mesh_neighbours, smooth_offsets
        from kinemesh_core.tracking import Tracker, TrackingOptions

        opt = self.options
        model, model_name = self.model_loader(d)
        init = self._initialize(d, init_capture, model_name, key, stop)
        if stop.is_set():
            return
        self._set("waiting", "waiting for the sensors' depth previews", stop)
        seen: dict[str, int] = {}
        first: dict[str, Any] = {}
        deadline = time.monotonic() + opt.first_preview_timeout_s
        while not stop.is_set():
            for t, sid, img in self._newest(rig, seen):
                first[sid] = self._observation(rig, sid, img, t)
            if len(first) == len(rig.cameras) or (first and time.monotonic() > deadline):
                break
            stop.wait(0.02)
        if stop.is_set():
            return
        starter = TakeStart(model, init, TakeStartOptions.live(
            heading_offsets=opt.start_heading_offsets, catch_up_s=opt.catch_up_s,
            catch_up_passes=opt.catch_up_passes, relocate_s=opt.relocate_s,
        ))  # fmt: skip
        start = init.state
        anchor = start
        if opt.locate_at_start:
            self._set("waiting", "placing the athlete's body on the first previews", stop)
            located = starter.place(list(first.values()))
            if located is not None:
                start = anchor = located
                start, first = self._catch_up(starter, start, first, rig, seen, stop)
            else:
                with self._lock:
                    self._stats.starts.append({"placed": False})
        t0 = min(int(o.t_master_ns) for o in first.values())
        topt = opt.tracking if opt.tracking is not None else TrackingOptions.live()
        topt = replace(topt, update_deformations=opt.update_deformations, deformation_every=opt.deformation_every)
        # The placed body is as old as the placing took (seconds on a loaded machine): the first fits start
        # from it with the take-start options (wide correspondences, no pull toward the stale pose), then
        # the tracker's own.
        warm = replace(topt, fit=starter.options.fit)
        tracker = Tracker(model, start, options=warm if opt.warmup_fits > 0 else topt,
                          deformation=init.deformation, t_start_ns=t0, anchor=anchor, dress=init.dress)  # fmt: skip
        neighbours = mesh_neighbours(model.faces, model.n_vertices)
        if self.viewer is not None:
            self.viewer.start_live(model, init.betas)
        last_mesh = 0.0
        self._set("tracking", "", stop)
        # The newest not yet fitted preview of every sensor. Each fit takes the one of the sensor fitted longest
        # ago (the oldest preview on a tie) among those newer than the track, then looks again: the sensors take
        # turns, so no sensor's view carries the track (each sees other limbs; oldest- or newest-first alone
        # lets the sensors' phases pick the same sensor again and again), and a preview replaced meanwhile is
        # dropped for its replacement, never queued.
        pending: dict[str, tuple[int, Any]] = {}
        lost_since: float | None = None  # monotonic time the track was lost at
        turn: dict[str, int] = dict.fromkeys(rig.sensor_ids, 0)  # the fit count when each sensor was last fitted
        while not stop.is_set():
            for t, sid, img in self._newest(rig, seen):
                if sid in pending:
                    with self._lock:
                        self._stats.dropped += 1  # replaced before the tracker got to it
                pending[sid] = (t, img)
            for sid in [k for k, (t, _) in pending.items() if tracker.t_last_ns is not None and t <= tracker.t_last_ns]:
                del pending[sid]
                with self._lock:
                    self._stats.late += 1
            if not pending:
                stop.wait(opt.poll_interval_s)
                continue
            sid = next_sensor(pending, turn)
            t, img = pending.pop(sid)
            turn[sid] = self._stats.fits + 1
            obs = self._observation(rig, sid, img, t)
            t1 = time.perf_counter()
            fr = tracker.integrate(obs)
            dt = time.perf_counter() - t1
            if self._stats.fits + 1 >= opt.warmup_fits and tracker.options is not topt:
                tracker.options = topt
            lost_since = (lost_since or time.monotonic()) if tracker.lost else None
            if lost_since is not None and time.monotonic() - lost_since > opt.replace_after_s:
                # Lost for a while: the athlete is in none of the re-initialization's postures. Start again as at
                # the take's start (every sensor's last preview, the postures of `kinemesh process`, catch-up).
                lost_since = None
                latest = {o.sensor_id: o for o in tracker.latest_observations()}
                placed = starter.place_again(list(latest.values()), anchor)
                with self._lock:
                    self._stats.replaced += 1
                if placed is not None:
                    placed, latest = self._catch_up(starter, placed, latest, rig, seen, stop)
                    tracker.restart(placed, max(int(o.t_master_ns) for o in latest.values()))
                else:
                    with self._lock:
                        self._stats.starts.append({"placed": False})
            log.debug(
                "live fit %s t=%.3f s: %s rms %.1f mm, inliers %.2f, %.0f ms",
                sid, (t - t0) * 1e-9, fr.status, 1000 * fr.rms_residual_m, fr.inlier_fraction, 1000 * dt,
            )  # fmt: skip
            offsets = None
            now = time.monotonic()
            if now - last_mesh >= opt.mesh_every_s:
                last_mesh = now
                offsets = smooth_offsets(tracker.deformation, neighbours)
            if self.viewer is not None and fr.status != "lost":
                self.viewer.push_live(fr.state.pose, fr.state.transl, offsets=offsets, t_master_ns=fr.t_master_ns)
            done = time.monotonic()
            with self._lock:
                st = self._stats
                st.fits += 1
                st.lost += fr.status == "lost"
                st.last_status = fr.status
                st.last_rms_mm = float(fr.rms_residual_m * 1000.0)
                st.by_sensor[sid] = st.by_sensor.get(sid, 0) + 1
                st.statuses[fr.status] = st.statuses.get(fr.status, 0) + 1
                if fr.status != "lost" or fr.iterations > 0:  # a fit, or a failed re-initialization
                    st.last_fit = {
                        "status": fr.status,
                        "sensor": sid,
                        "rms_mm": round(1000 * fr.rms_residual_m, 1),
                        "inliers": round(fr.inlier_fraction, 3),
                        "unexplained": round(fr.unexplained_fraction, 3),
                        "reason": fr.reason,
                    }
                st.fit_times = [x for x in st.fit_times if done - x <= opt.stats_window_s] + [done]
                st.latencies_s = [*st.latencies_s[-99:], done - img.received_mono_ns * 1e-9]
                rec_ns = int(getattr(img, "received_ns", 0))
                if rec_ns:
                    st.ages_s = [*st.ages_s[-99:], (rec_ns - t) * 1e-9]
                st.fit_s = [*st.fit_s[-99:], dt]
                if not stop.is_set():  # after stop() the state stays idle
                    self._state = "lost" if tracker.lost else "tracking"
                    self._reason = "the body was lost; looking for it again" if tracker.lost else ""


class _Stopped(Exception):
    """The take ended while the live tracker was still preparing."""


def clock_for(manager: Any) -> Callable[[str, int], int | None]:
    """``(sensor_id, t_sensor_ns) -> t_master_ns`` from the sensor manager's clock estimates (None before sync)."""

    def to_master(sensor_id: str, t_sensor_ns: int) -> int | None:
        link = manager.links.get(sensor_id)
        # ``ClockSyncEstimator.model`` is a property (calling it raised, and every preview fell back to its
        # receipt time: network and event-loop jitter of tens of ms in the tracker's time base).
        model = None if link is None else link.estimator.model
        return None if model is None else int(model.to_master(int(t_sensor_ns)))

    return to_master
