"""Tracking one take from the athlete's initialized body: start, track every frame, resample, smooth."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from kinemesh_core.body_model import BodyModel, joints_batch
from kinemesh_core.deformation import mesh_neighbours, smooth_offsets
from kinemesh_core.initialization import InitResult
from kinemesh_core.observations import Observation
from kinemesh_core.processing._body import AthleteBody
from kinemesh_core.processing._errors import ProcessingError
from kinemesh_core.processing._region import athlete_points
from kinemesh_core.processing._rig import CalibratedRig
from kinemesh_core.processing._start import TakeStartOptions, start_take
from kinemesh_core.recording import Session, TimedFrame
from kinemesh_core.resampling import resample_poses, smooth_sequence
from kinemesh_core.results import TakeResult
from kinemesh_core.timing import StageTimes, collect_stages, current_stages, stage, timed_iter
from kinemesh_core.tracking import TrackedFrame, Tracker, TrackingOptions
from kinemesh_core.typed import Array

__all__ = ["SMOOTH_HZ", "ProcessOptions", "TakeProgress", "TakeSummary", "process_take"]

#: Default low-pass of the output motion: above what a body segment does in sport (joint angles are commonly
#: filtered at 6-12 Hz), below the fits' alternating sensor noise.
SMOOTH_HZ = 10.0


@dataclass(frozen=True)
class ProcessOptions:
    """Options of :func:`process_take`.

    ``rate_hz``: output rate, (0, 120]; ``smooth_hz``: zero-phase low-pass of the output motion (0: none; the fits
    stay raw), below half the rate; ``max_frames``: stop after this many depth frames (debugging);
    ``drop_sensor``: (sensor, seconds into the take) after which that sensor's frames are ignored (a simulated
    dropout, for testing); ``take_start``/``tracking``: the take-start and tracker options.

    ``prefetch``: a thread decodes frame k+1 and makes its points while frame k is fitted, cropped in image
    space to the tracker's latest crop box widened by ``prefetch_margin_m`` (the box the tracker will ask for
    is not known yet); a frame whose prefetched box does not hold the tracker's box is made again with it, so
    the tracker crops the same points either way. False: every frame is read and made in turn.

    ``threads``: the most threads the take uses at once (the init's and the take start's hypotheses, the
    prefetch thread; every count gives the same result); 1 for a batch worker that shares the cores with others.
    """

    rate_hz: float = 60.0
    smooth_hz: float = SMOOTH_HZ
    max_frames: int | None = None
    drop_sensor: tuple[str, float] | None = None
    take_start: TakeStartOptions = field(default_factory=TakeStartOptions)
    tracking: TrackingOptions | None = None
    prefetch: bool = True
    prefetch_margin_m: float = 0.1
    threads: int = 2

    def __post_init__(self) -> None:
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if not self.prefetch_margin_m >= 0:
            raise ValueError(f"prefetch_margin_m must be >= 0, got {self.prefetch_margin_m}")
        if not 0 < self.rate_hz <= 120:
            raise ValueError(f"the output rate must be in (0, 120] Hz, got {self.rate_hz}")
        if self.smooth_hz != 0 and not 0 < self.smooth_hz < self.rate_hz / 2:
            raise ValueError(
                f"the smoothing cut-off must be 0 (off) or in (0, {self.rate_hz / 2:g}) Hz at "
                f"{self.rate_hz:g} Hz, got {self.smooth_hz}"
            )
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1 or None, got {self.max_frames}")


@dataclass(frozen=True)
class TakeProgress:
    """Where processing stands: ``stage`` (``initializing``, ``tracking``, ``resampling``, ``writing``), depth
    frames fitted so far and the number expected (None when unknown)."""

    stage: str
    frames_done: int = 0
    frames_expected: int | None = None

    @property
    def fraction(self) -> float | None:
        """Share of the take fitted, in [0, 1] (None when the total is unknown)."""
        if not self.frames_expected:
            return None
        return min(1.0, self.frames_done / self.frames_expected)


@dataclass(frozen=True)
class TakeSummary:
    """Counts, timing and quality of a processed take (``result.json``'s ``summary``).

    ``limb_refits``: frames whose fit the tracker's limb checks replaced; ``frames_limb_flagged``: per limb, the
    frames its health check found it off its points.

    ``clothing_mm``: the init's clothing layer, millimetres per worn body part; ``dress_mm``: the dress every fit
    wore, its per-vertex offsets' median, 95th percentile and largest, millimetres.
    """

    frames_fitted: int
    frames_ok: int
    frames_poor: int
    frames_lost: int
    reinitializations: int
    limb_refits: int
    frames_limb_flagged: dict[str, int]
    output_frames: int
    output_rate_hz: float
    smoothing_hz: float | None
    fits_per_second: float
    processing_s: float
    median_rms_mm: float
    median_unexplained_fraction: float
    p95_unexplained_fraction: float
    clothing_mm: dict[str, float] | None
    dress_mm: dict[str, float] | None

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def _limb_flag_counts(fitted: list[TrackedFrame]) -> dict[str, int]:
    """Frames on which the tracker's limb health check flagged each limb (the limbs never flagged left out)."""
    counts: dict[str, int] = {}
    for f in fitted:
        for limb in f.limbs_flagged:
            counts[limb] = counts.get(limb, 0) + 1
    return counts


def expected_frames(session: Session, rig: CalibratedRig, take: str) -> int | None:
    """Depth frames the take should hold: its duration × the calibrated sensors' nominal rates (None: unknown)."""
    cap = next((c for c in session.captures("take") if c.name == take), None)
    rates = {s.sensor_id: float(s.nominal_rate_hz or 30.0) for s in session.manifest.sensors}
    if cap is None:
        return None
    return int((cap.duration_s or 0) * sum(rates.get(sid, 30.0) for sid in rig.sensor_ids)) or None


Box = tuple[Array, Array]
_END = object()


def _holds(outer: Box | None, inner: Box | None) -> bool:
    """True when the points made for box ``outer`` include those of box ``inner`` (None: the whole frame)."""
    if outer is None:
        return True
    if inner is None:
        return False
    return bool(np.all(outer[0] <= inner[0]) and np.all(outer[1] >= inner[1]))


class _Background:
    """One thread that runs the submitted calls in order (the tracker's deformation updates), its stages timed as
    background stages."""

    def __init__(self, name: str) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
        self.times: StageTimes | None = StageTimes.for_thread() if current_stages() is not None else None

    def submit(self, fn: Callable[[], None]) -> Future[None]:
        def run() -> None:
            if self.times is None:
                fn()
                return
            with collect_stages(self.times), stage("deformation"):
                fn()

        return self._pool.submit(run)

    def close(self) -> None:
        """Wait for the calls submitted so far and end the thread."""
        self._pool.shutdown(wait=True)


class _Prefetcher:
    """Frames read and made into points on a thread, a few ahead of the tracker (:class:`ProcessOptions`).

    Iterating yields ``(frame, box, observation)``: the observation made for ``box``, the latest :meth:`hint`
    widened by the margin. Decompression and the compiled depth→points kernel release the GIL, so this runs
    beside the fit on the second core."""

    def __init__(
        self,
        rig: CalibratedRig,
        frames: Iterator[TimedFrame],
        margin_m: float,
        skip: Callable[[TimedFrame], bool],
        depth: int = 3,
    ) -> None:
        self._rig, self._frames, self._margin, self._skip = rig, frames, margin_m, skip
        self._q: queue.Queue[object] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._hint: Box | None = None
        self.times: StageTimes | None = StageTimes.for_thread() if current_stages() is not None else None
        self._thread = threading.Thread(target=self._run, name="kinemesh-prefetch", daemon=True)
        self._thread.start()

    def hint(self, box: Box | None) -> None:
        """The box the tracker crops to now (read by the thread for the frames it makes next)."""
        self._hint = box

    def _put(self, item: object) -> None:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def _run(self) -> None:
        try:
            with collect_stages(self.times) if self.times is not None else nullcontext():
                for fr in self._frames:
                    if self._stop.is_set():
                        return
                    if self._skip(fr):
                        continue
                    h = self._hint
                    box = None if h is None else (h[0] - self._margin, h[1] + self._margin)
                    self._put((fr, box, self._rig.observe_frame(fr, box)))
        except BaseException as exc:  # raised again in the consumer's thread
            self._put(exc)
        finally:
            self._put(_END)

    def __iter__(self) -> Iterator[tuple[TimedFrame, Box | None, Observation | None]]:
        while True:
            item = self._q.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item  # type: ignore[misc]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def process_take(
    model: BodyModel,
    session: Session,
    rig: CalibratedRig,
    take: str,
    body: AthleteBody | InitResult,
    *,
    options: ProcessOptions | None = None,
    progress: Callable[[TakeProgress], None] | None = None,
) -> TakeResult:
    """Track ``take`` from the initialized ``body`` and resample it (:class:`~kinemesh_core.results.TakeResult`
    with its :class:`TakeSummary` as ``summary``). The take starts on the first frame of every sensor together
    (:class:`~kinemesh_core.processing.TakeStart`), then every frame is integrated in master-time order.
    Raises :class:`ProcessingError` when no frame could be fitted or the track was lost from the start."""
    opt = options or ProcessOptions()
    athlete = AthleteBody.from_init(body) if isinstance(body, InitResult) else body
    total = expected_frames(session, rig, take)
    frames = timed_iter(session.frames(take), "decode")
    t0 = time.perf_counter()
    # The first frame of every calibrated sensor together (the frames read to find them are tracked after).
    first: dict[str, TimedFrame] = {}
    pending: list[TimedFrame] = []
    for fr in frames:
        pending.append(fr)
        if fr.sensor_id in rig.cameras:
            first.setdefault(fr.sensor_id, fr)
        if len(first) == len(rig.cameras) or len(pending) > 4 * len(rig.cameras):
            break
    first_obs = [o for o in (rig.observe_frame(f) for f in first.values()) if o is not None]
    # The athlete's points near where the init left the body (not the wall or bench the sensors also see).
    pelvis = joints_batch(model, athlete.betas, athlete.pose[None], athlete.transl[None])[0, 0, :2]
    first_obs = athlete_points(first_obs, pelvis)
    with stage("take_start"):
        start = start_take(model, athlete, first_obs,
                           replace(opt.take_start, workers=min(opt.take_start.workers, opt.threads)))  # fmt: skip
    background = _Background("kinemesh-deformation") if opt.threads > 1 else None
    tracker = Tracker(model, start, options=opt.tracking, deformation=athlete.deformation, dress=athlete.dress,
                      deformation_submit=None if background is None else background.submit)  # fmt: skip

    def all_frames() -> Iterator[TimedFrame]:
        yield from pending
        yield from frames

    fitted: list[TrackedFrame] = []
    fit_time = 0.0
    t_take0 = int(first_obs[0].t_master_ns) if first_obs else 0
    drop = opt.drop_sensor

    def dropped(fr: TimedFrame) -> bool:
        return drop is not None and fr.sensor_id == drop[0] and (int(fr.t_master_ns) - t_take0) * 1e-9 > drop[1]

    def made_in_turn() -> Iterator[tuple[TimedFrame, Box | None, Observation | None]]:
        for fr in all_frames():
            if not dropped(fr):
                box = tracker.crop_box()
                yield fr, box, rig.observe_frame(fr, box)

    prefetch = opt.prefetch and opt.threads > 1
    prefetcher = _Prefetcher(rig, all_frames(), opt.prefetch_margin_m, dropped) if prefetch else None
    try:
        for fr, made_for, made in prefetcher if prefetcher is not None else made_in_turn():
            # Only the pixels that can hold the body's points (the tracker crops to this box anyway).
            box = tracker.crop_box()
            o = made if _holds(made_for, box) else rig.observe_frame(fr, box)
            if o is None:
                continue
            t1 = time.perf_counter()
            with stage("fit"):
                fitted.append(tracker.integrate(o))
            fit_time += time.perf_counter() - t1
            if prefetcher is not None:
                prefetcher.hint(tracker.crop_box())
            if progress is not None:
                progress(TakeProgress("tracking", len(fitted), total))
            if opt.max_frames is not None and len(fitted) >= opt.max_frames:
                break
    finally:
        st = current_stages()
        if prefetcher is not None:
            prefetcher.close()
            if st is not None and prefetcher.times is not None:
                st.merge_background(prefetcher.times)
        if background is not None:
            background.close()
            if st is not None and background.times is not None:
                st.merge_background(background.times)
    if not fitted:
        raise ProcessingError(f"take {take!r} has no depth frame from a calibrated sensor")
    keep = [f for f in fitted if f.status != "lost"]
    if len(keep) < 2:
        raise ProcessingError(
            f"the track of {take!r} was lost from the start; check the calibration and the init capture"
        )
    if progress is not None:
        progress(TakeProgress("resampling", len(fitted), total))
    with stage("resampling"):
        seq = resample_poses(
            np.array([f.t_master_ns for f in keep], dtype=np.int64),
            np.stack([f.state.pose for f in keep]),
            np.stack([f.state.transl for f in keep]),
            rate_hz=opt.rate_hz,
        )
        if opt.smooth_hz > 0:
            seq = smooth_sequence(seq, opt.smooth_hz)
        # nearest_fit indexes ``keep``: map it to the index among all fitted frames.
        keep_idx = np.array([i for i, f in enumerate(fitted) if f.status != "lost"], dtype=np.int64)
        betas = athlete.betas
        joints = joints_batch(model, betas, seq.poses, seq.transl)
        offsets = smooth_offsets(tracker.deformation, mesh_neighbours(model.faces, model.n_vertices))
    statuses = np.array([f.status for f in fitted])
    unexplained = [f.unexplained_fraction for f in fitted]
    clothing = athlete.clothing
    summary = TakeSummary(
        frames_fitted=len(fitted),
        frames_ok=int(np.sum(statuses == "ok")),
        frames_poor=int(np.sum(statuses == "poor")),
        frames_lost=int(np.sum(statuses == "lost")),
        reinitializations=int(tracker.n_reinit),
        limb_refits=int(tracker.n_limb_refits),
        frames_limb_flagged=_limb_flag_counts(fitted),
        output_frames=seq.n_frames,
        output_rate_hz=opt.rate_hz,
        smoothing_hz=opt.smooth_hz if opt.smooth_hz > 0 else None,
        fits_per_second=len(fitted) / max(fit_time, 1e-9),
        processing_s=time.perf_counter() - t0,
        median_rms_mm=float(np.nanmedian([f.rms_residual_m * 1000 for f in fitted])),
        median_unexplained_fraction=float(np.nanmedian(unexplained)),
        p95_unexplained_fraction=float(np.nanpercentile(unexplained, 95)),
        clothing_mm=None
        if clothing is None
        else {n: round(1000 * float(c), 1) for n, c in zip(model.joint_names, clothing, strict=True) if c >= 5e-4},
        dress_mm=None
        if athlete.dress is None
        else {
            k: round(1000 * float(np.percentile(athlete.dress, q)), 1)
            for k, q in (("p50", 50), ("p95", 95), ("max", 100))
        },
    )
    return TakeResult(
        take=take,
        body_model_id=model.identity.name,
        body_model_version=model.identity.version,
        joint_names=tuple(model.joint_names),
        rate_hz=opt.rate_hz,
        t_master_ns=seq.t_master_ns,
        poses=seq.poses,
        transl=seq.transl,
        joints=joints,
        nearest_fit=keep_idx[seq.nearest_fit],
        gap_s=seq.gap_s,
        betas=betas,
        offsets=offsets,
        fit_t_master_ns=np.array([f.t_master_ns for f in fitted], dtype=np.int64),
        fit_sensor=np.array([f.sensor_id for f in fitted]),
        fit_status=statuses,
        fit_rms_mm=np.array([f.rms_residual_m * 1000 for f in fitted]),
        fit_inlier_fraction=np.array([f.inlier_fraction for f in fitted]),
        fit_poses=np.stack([f.state.pose for f in fitted]),
        fit_transl=np.stack([f.state.transl for f in fitted]),
        summary=summary.as_dict(),
    )
