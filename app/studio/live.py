"""Live tracking during a take: the sensors' depth previews → a :class:`~kinemesh_core.tracking.Tracker` → the viewer.

When a take starts in a session that has ``calibration.json`` and a transferred ``init`` capture, the
:class:`LiveTracker`

1. gets the athlete's body once per session: the static initialization of the init capture runs in a
   worker *process* (a spawned ``ProcessPoolExecutor``: it reads the capture and fits for seconds, which
   must not hold the server's GIL), and its betas, pose and deformation are cached;
2. raises the relay's preview rate and size (``LiveOptions.preview_rate_hz`` / ``preview_max_width``),
   places the body on the first depth preview of every calibrated sensor (:func:`place_body`), then keeps the
   newest unfitted preview of each sensor and fits the one of the sensor fitted longest ago
   (:func:`next_sensor`), back-projected with the intrinsics scaled to the preview (the daemon keeps every
   ``step``-th pixel, so the pinhole is the full one divided by ``step``) and the calibrated
   ``T_world_camera``, at its exposure time on the master clock (:func:`clock_for`: the sensor manager's clock
   estimate, else the receipt time), with :func:`live_tracking_options`. Each fit is offered to
   ``viewer.push_live`` (the skeleton every fit, mesh offsets every ``mesh_every_s``). A preview that was
   replaced before the tracker got to it is dropped, never queued;
3. stops with the take and reports ``state``, ``fits_per_s``, ``last_rms_mm``, latency and drop counts
   through :meth:`LiveTracker.status` (``GET /api/v1/sessions/{id}`` → ``live``).

The per-frame fit runs in one daemon *thread*: it is NumPy/pykdtree work whose large kernels release the
GIL; ``benchmarks/bench_live.py`` measures how long the event loop waits meanwhile (see
``benchmarks/README.md``).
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
from numpy.typing import NDArray

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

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
    replaces the tracker's options (default :func:`live_tracking_options`, made for preview rates).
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
    tracking: Any = None  # kinemesh_core.tracking.TrackingOptions; None: live_tracking_options()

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


@dataclass(frozen=True)
class LiveInit:
    """The athlete's body for live tracking: what the static initialization found (cached per session)."""

    betas: Array
    pose: Array
    transl: Array
    heading_rad: float
    deformation: Any  # kinemesh_core.deformation.DeformationState
    dress: Array | None = None  # (V,) the surface every fit wears, offsets along the normals (InitResult.dress)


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


def live_tracking_options(**changes: Any) -> Any:
    """The tracker's options for previews (a :class:`~kinemesh_core.tracking.TrackingOptions`).

    ``kinemesh process`` integrates every frame (4 sensors × 30 Hz: a fit every ~8 ms); the live track gets
    ~20-40 previews a second, so the body moves 3-5 times farther between two fits, each from one sensor. The
    constant-velocity prediction is damped more (``velocity_damping`` 0.5 instead of 0.9): a limb that one
    sensor barely sees gets a wrong velocity from its fit, and the next predictions — which the next fits are
    pulled toward — carry it on, flinging the limb away (measured in ``benchmarks/README.md``, live section).
    A lost track is searched for around the last heading only (``reinit_headings`` (0,): two hypotheses instead
    of eight): the athlete does not turn 90° within the few tenths of a second a live track is lost for, and
    eight multi-sensor fits stall the live track for seconds on a loaded machine. The two are the last good
    posture and the *anchor* — the body as placed at the take's start, with its own heading and height — not
    the model's rest posture at the last heading: a track that began wrong (the placing is seconds old by the
    time the first preview is fitted, and a squat moves the pelvis 40 cm in 0.3 s) has no right heading to
    keep, and in the studio flow such takes stayed lost to the end. The limb check is off: each check is 2-4
    more fits on a loop that has none to spare, for a preview (the studio flow measured 14.0 fits/s with it and
    13.7 without, one run each: no gain shown either way; ``benchmarks/README.md``). ``changes`` replace fields.
    """
    from kinemesh_core.tracking import TrackingOptions

    defaults = {
        "velocity_damping": 0.5,
        "reinit_headings": (0.0,),
        "reinit_postures": ("last", "anchor"),
        "limb_check_unexplained": None,
    }
    return replace(TrackingOptions(), **{**defaults, **changes})


def catch_up_fit_options() -> Any:
    """Fit options of a catch-up pass (:meth:`LiveTracker._catch_up`): a few iterations with correspondences as
    wide as a take start's first ones, a loose pull toward the previous pass (the body moved since)."""
    from kinemesh_core.fitting import FitOptions

    return FitOptions(
        max_iterations=5,
        tukey_schedule=(0.10, 0.07, 0.05, 0.035),
        prune_schedule=(0.15, 0.10, 0.07, 0.05),
        sigma_rotation=0.5,
        sigma_translation=None,
    )


def scaled_intrinsics(K: Any, width: int, height: int, full_width: int = 0) -> Any:
    """The pinhole of a preview that keeps every ``step``-th pixel of the full frame (centre of pixel 0 at 0)."""
    step = max(1, round((full_width or K.width) / width)) if full_width else max(1, -(-K.width // width))
    return K.subsampled(step, width, height), step


def next_sensor(pending: dict[str, tuple[int, Any]], turn: dict[str, int]) -> str:
    """The sensor whose preview the live tracker fits next: of ``pending`` (sensor → (master time, preview),
    each newer than the track), the sensor fitted longest ago (``turn``: sensor → the fit count at its last
    fit; missing = never), the oldest preview on a tie."""
    if not pending:
        raise ValueError("next_sensor: no pending preview")
    return min(pending, key=lambda k: (turn.get(k, 0), pending[k][0]))


def place_body(
    model: Any,
    first_obs: list[Any],
    betas: Array,
    heading: float,
    init_pose: Array | None = None,
    heading_offsets: tuple[float, ...] = (0.0,),
    dress: Array | None = None,
) -> Any | None:
    """Place the initialized body on the first previews: ``kinemesh process``'s start of a take (the postures
    of :func:`~app.commands.process.pose_hypotheses`, lowest data energy), with only the headings
    ``heading + heading_offsets`` (process tries four: a live start has no time for them — each hypothesis is
    a multi-sensor fit of a second or more on a loaded machine, and the athlete moves meanwhile; the athlete
    starts a take facing about as at the init). ``dress``: the init's dress (V,). Returns a ``BodyState``
    or None."""
    from app.commands.process import start_of_take

    return start_of_take(model, first_obs, betas, heading, init_pose, heading_offsets, dress)


def _initialize_session(session_dir: str, init_capture: str, model_name: str) -> LiveInit:
    """Static initialization of ``init_capture`` (runs in a worker process): the same steps as ``kinemesh process``."""
    from app.commands.process import initialize_from_capture, load_body_model, load_rig
    from app.errors import CommandError
    from kinemesh_core.recording import open_session

    model = load_body_model(model_name)
    session = open_session(Path(session_dir))
    rig = load_rig(session, None)
    init = initialize_from_capture(model, session, rig, init_capture)
    if not init.ok:
        raise CommandError(f"the initialization of {init_capture} failed: {init.reason}")
    s = init.state
    return LiveInit(
        np.asarray(s.betas),
        np.asarray(s.pose),
        np.asarray(s.transl),
        float(init.heading_rad),
        init.deformation,
        None if init.dress is None else np.asarray(init.dress),
    )


def _ignore_sigint() -> None:
    """Worker processes leave Ctrl-C to the studio (which shuts the pool down), instead of each printing a traceback."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _model_name_for(session_dir: Path) -> str:
    """The body model ``kinemesh process`` picks for the session (``synthetic`` for simulated synthetic subjects)."""
    import json

    hp = session_dir / "truth" / "truth.json"
    try:
        mid = str(json.loads(hp.read_text()).get("body_model_id", "")) if hp.is_file() else ""
    except (OSError, ValueError):
        mid = ""
    return "synthetic" if "synthetic" in mid else "default"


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
    initializer : ``(session_dir, init_capture, model_name) -> LiveInit``; the default runs the static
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
        initializer: Callable[[str, str, str], LiveInit] | None = None,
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
        self._inits: dict[tuple[str, str, float, str], Future[LiveInit]] = {}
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
        cams = {c.sensor_id: c for c in cal.cameras if c.T_world_camera is not None}
        if not cams:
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
        key = (str(d.resolve()), init_capture, cal_path.stat().st_mtime, "")
        self._thread = threading.Thread(
            target=self._run, args=(d, init_capture, cams, key, self._stop), name="live-tracker", daemon=True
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

    def body_result(self, session_dir: Path) -> tuple[str, LiveInit | None, str]:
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
        from app.commands.process import load_body_model

        name = _model_name_for(session_dir)
        return load_body_model(name), name

    def prepare(self, session_dir: Path, init_capture: str) -> bool:
        """Start the static initialization of ``init_capture`` now (the studio calls this when an init capture
        has been transferred), so the next take's live track need not wait for it. False when the session has
        no calibration yet (the take will initialize then)."""
        d = Path(session_dir)
        cal_path = d / "calibration.json"
        if not cal_path.is_file() or self.initializer is not None or not self.options.init_in_process:
            return False  # only the worker process runs it off the caller's thread
        key = (str(d.resolve()), init_capture, cal_path.stat().st_mtime, _model_name_for(d))
        self._future(d, init_capture, key)
        return True

    def _future(self, d: Path, init_capture: str, key: tuple[str, str, float, str]) -> Future[LiveInit]:
        with self._lock:
            fut = self._inits.get(key)
            if fut is not None and not (fut.done() and fut.exception() is not None):
                return fut
            if self.initializer is not None:
                fut = Future()
                try:
                    fut.set_result(self.initializer(str(d), init_capture, key[3]))
                except Exception as exc:
                    fut.set_exception(exc)
            elif self.options.init_in_process:
                import multiprocessing

                if self._pool is None:
                    ctx = multiprocessing.get_context("spawn")  # never fork a process that runs servers/threads
                    self._pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_ignore_sigint)
                fut = self._pool.submit(_initialize_session, str(d), init_capture, key[3])
            else:
                fut = Future()
                try:
                    fut.set_result(_initialize_session(str(d), init_capture, key[3]))
                except Exception as exc:
                    fut.set_exception(exc)
            self._inits[key] = fut
            return fut

    def _initialize(
        self, d: Path, init_capture: str, model_name: str, key: tuple[str, str, float, str], stop: threading.Event
    ) -> LiveInit:
        # A take that stops during the initialization leaves it running: its result serves the next take.
        fut = self._future(d, init_capture, (*key[:3], model_name))
        t0 = time.monotonic()
        while not fut.done():
            if stop.wait(0.1):
                raise _Stopped
        with self._lock:
            self._init_wait_s = round(time.monotonic() - t0, 2)
        return fut.result()

    # ------------------------------------------------------------------ the loop
    def _run(self, d: Path, init_capture: str, cams: dict[str, Any], key: Any, stop: threading.Event) -> None:
        try:
            self._track(d, init_capture, cams, key, stop)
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

    def _observation(self, sid: str, img: Any, t_master_ns: int, projectors: dict[Any, Any], cams: Any) -> Any:
        from kinemesh_core.observations import DepthProjector, ObservationOptions

        pkey = (sid, img.width, img.height)
        proj = projectors.get(pkey)
        if proj is None:
            cam = cams[sid]
            Ks, step = scaled_intrinsics(cam.intrinsics, img.width, img.height, getattr(img, "full_width", 0))
            # Neighbouring preview pixels are ``step`` full pixels apart: the depth-edge threshold grows with it.
            opts = ObservationOptions(edge_jump_m=0.03 * step)
            proj = projectors[pkey] = DepthProjector(Ks, cam.T_world_camera, opts, sid)
        depth = np.frombuffer(img.payload, dtype="<u2").reshape(img.height, img.width)
        return proj(depth, t_master_ns)

    def _newest(self, cams: Any, seen: dict[str, int]) -> list[tuple[int, str, Any]]:
        """The new newest depth preview of every sensor (each at most once), in master-time order."""
        out = []
        for sid in cams:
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
        model: Any,
        start: Any,
        first: dict[str, Any],
        cams: Any,
        seen: dict[str, int],
        projectors: Any,
        stop: Any,
        offsets: Array | None = None,
    ) -> tuple[Any, dict[str, Any]]:
        """Placing the body on the first previews takes seconds, and the athlete moves meanwhile: fit it again on
        the newest preview of every sensor together until that fit is fresh (≤ ``catch_up_s`` old).

        While the body is more than ``relocate_s`` old, a pass places its posture again at its own heading
        (:func:`~kinemesh_core.initialization.locate_body`: standing height, the points' centre, wide
        correspondences — seconds of motion apart); after that a pass is a few iterations from where the body
        is (the pelvis may be low in a squat or high in a jump), so the gap shrinks pass by pass and a single
        sensor's fit starts at most ``catch_up_s`` behind (from a 0.3 s gap, in a squat, the replayed starts were lost).
        ``offsets`` (V,) dress the body (the init's dress)."""
        from app.commands.process import _take_start_fit
        from kinemesh_core.fitting import fit, prepare_observations
        from kinemesh_core.initialization import facing_heading, locate_body

        bridge = catch_up_fit_options()
        report: dict[str, Any] = {"relocated": 0, "bridged": 0, "failed": 0}
        age_s = float("nan")
        for _ in range(self.options.catch_up_passes):
            age_s = (time.time_ns() - max(int(o.t_master_ns) for o in first.values())) * 1e-9
            if age_s <= self.options.catch_up_s or stop.is_set():
                break
            fresh = {sid: self._observation(sid, img, t, projectors, cams) for t, sid, img in self._newest(cams, seen)}
            if not fresh:
                stop.wait(0.01)
                continue
            merged = {**first, **fresh}  # a sensor without a new preview keeps its last one
            if age_s > self.options.relocate_s:
                res, _ = locate_body(
                    model, list(merged.values()), start.betas, base_pose=start.pose,
                    headings=[facing_heading(model, start)], options=_take_start_fit(), offsets=offsets,
                )  # fmt: skip
                report["relocated"] += 1
            else:
                res = fit(model, prepare_observations(list(merged.values())), start, options=bridge, offsets=offsets)
                report["bridged"] += 1
            if res is None or res.inlier_fraction < 0.3:
                # Keep the last good placing and try the next previews: a kick or a stride is a bad instant for
                # a standing posture, the next one may not be (stopping here started the track 0.6-0.8 s stale,
                # and it was lost at once: 4 of 4 such starts).
                report["failed"] += 1
                continue
            start, first = res.state, merged
        else:
            age_s = (time.time_ns() - max(int(o.t_master_ns) for o in first.values())) * 1e-9
        with self._lock:
            self._stats.starts.append({**report, "age_ms": round(1000 * age_s, 1)})
        return start, first

    def _track(self, d: Path, init_capture: str, cams: dict[str, Any], key: Any, stop: threading.Event) -> None:
        from kinemesh_core.deformation import mesh_neighbours, smooth_offsets
        from kinemesh_core.fitting import BodyState
        from kinemesh_core.initialization import facing_heading
        from kinemesh_core.tracking import Tracker

        opt = self.options
        model, model_name = self.model_loader(d)
        init = self._initialize(d, init_capture, model_name, key, stop)
        if stop.is_set():
            return
        self._set("waiting", "waiting for the sensors' depth previews", stop)
        projectors: dict[Any, Any] = {}
        seen: dict[str, int] = {}
        first: dict[str, Any] = {}
        deadline = time.monotonic() + opt.first_preview_timeout_s
        while not stop.is_set():
            for t, sid, img in self._newest(cams, seen):
                first[sid] = self._observation(sid, img, t, projectors, cams)
            if len(first) == len(cams) or (first and time.monotonic() > deadline):
                break
            stop.wait(0.02)
        if stop.is_set():
            return
        start = BodyState(init.pose, init.transl, init.betas)
        anchor = start
        if opt.locate_at_start:
            self._set("waiting", "placing the athlete's body on the first previews", stop)

            located = place_body(model, list(first.values()), init.betas, init.heading_rad, init.pose,
                                 opt.start_heading_offsets, init.dress)  # fmt: skip
            if located is not None:
                start = anchor = located
                start, first = self._catch_up(model, start, first, cams, seen, projectors, stop, init.dress)
            else:
                with self._lock:
                    self._stats.starts.append({"placed": False})
        t0 = min(int(o.t_master_ns) for o in first.values())
        topt = opt.tracking if opt.tracking is not None else live_tracking_options()
        topt = replace(topt, update_deformations=opt.update_deformations, deformation_every=opt.deformation_every)
        # The placed body is as old as the placing took (seconds on a loaded machine): the first fits start
        # from it with the take-start options (wide correspondences, no pull toward the stale pose), then
        # the tracker's own.
        from app.commands.process import _take_start_fit

        warm = replace(topt, fit=_take_start_fit())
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
        turn: dict[str, int] = dict.fromkeys(cams, 0)  # the fit count when each sensor was last fitted
        while not stop.is_set():
            for t, sid, img in self._newest(cams, seen):
                if sid in pending:
                    with self._lock:
                        self._stats.dropped += 1  # replaced before the tracker got to it
                pending[sid] = (t, img)
            for sid in [k for k, (t, _) in pending.items() if tracker._t is not None and t <= tracker._t]:
                del pending[sid]
                with self._lock:
                    self._stats.late += 1
            if not pending:
                stop.wait(opt.poll_interval_s)
                continue
            sid = next_sensor(pending, turn)
            t, img = pending.pop(sid)
            turn[sid] = self._stats.fits + 1
            obs = self._observation(sid, img, t, projectors, cams)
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
                placed = place_body(model, list(latest.values()), init.betas, facing_heading(model, anchor),
                                    init.pose, opt.start_heading_offsets, init.dress)  # fmt: skip
                with self._lock:
                    self._stats.replaced += 1
                if placed is not None:
                    placed, latest = self._catch_up(model, placed, latest, cams, seen, projectors, stop, init.dress)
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
                st.latencies_s = [*st.latencies_s[-99:], done - float(img.received_mono)]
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
