"""The job runner: calibration, processing and export jobs, each in a worker process that calls the core.

A spawned process per job keeps open3d and the fitting off the server's threads (open3d holds the GIL), and a
crash in the pipeline cannot take the studio down. A job is a typed task (:class:`ProcessTask`,
:class:`CalibrateTask`, :class:`CheckTask`, :class:`ExportTask`) whose ``run(report)`` calls the core
(:func:`kinemesh_core.processing.process_session`, :func:`kinemesh_core.calibration.session.calibrate_session`,
:func:`kinemesh_core.export.export_take`) and returns a JSON-able dict; the worker sends its
:class:`JobProgress` and the outcome back over a pipe. A failure the user can act on is a :class:`JobFailed`
whose message is one sentence for the console; anything else is an internal error, logged with its traceback
and shown as "see the studio log".
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Protocol

from app.studio.store import Store

log = logging.getLogger(__name__)

JobValue = dict[str, object]


@dataclass(frozen=True)
class JobProgress:
    """How far a job is: ``fraction`` in [0, 1] (None: unknown), the stage it is in and, for processing, the
    depth frames fitted so far and expected (``frames_expected`` None: unknown)."""

    fraction: float | None
    stage: str = ""
    frames_done: int = 0
    frames_expected: int | None = None


class TimeLeft:
    """The estimated seconds left of a processing job, from its :class:`JobProgress` messages.

    Only the tracking stage has a known amount of work (frames fitted / expected): the estimate is the frames
    left × the mean wall time per frame fitted so far in this stage (the whole stage's mean: it includes the
    decoding, points and deformation of each frame, and evens out the fits that re-initialize). None before
    ``min_frames`` frames and ``min_s`` seconds of tracking (a first guess from two frames misleads), during
    the initialization (its length depends on the init capture, not on the take), and after the tracking
    (resampling and writing take a second or two).
    """

    def __init__(self, *, min_frames: int = 5, min_s: float = 1.0) -> None:
        self.min_frames = min_frames
        self.min_s = min_s
        self._t0: float | None = None  # when the first tracking message came
        self._done0 = 0  # frames fitted by then

    def update(self, p: JobProgress, now_s: float) -> float | None:
        """Seconds left after ``p``, received at ``now_s`` (monotonic seconds), or None (unknown)."""
        if p.stage != "tracking" or not p.frames_expected:
            return None
        if self._t0 is None:
            self._t0, self._done0 = now_s, p.frames_done
            return None
        done, elapsed = p.frames_done - self._done0, now_s - self._t0
        if done < self.min_frames or elapsed < self.min_s:
            return None
        left = max(p.frames_expected - p.frames_done, 0)
        return round(left * elapsed / done, 1)


Reporter = Callable[[JobProgress], None]


class JobFailed(Exception):
    """A job that ran but failed for a reason the user can act on: ``message`` is shown as is; ``result``
    (e.g. a failed calibration's report) is kept with the job."""

    def __init__(self, message: str, result: JobValue | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.result = result or {}


class JobTask(Protocol):
    """What a job runs in its worker process."""

    def run(self, report: Reporter) -> JobValue: ...


def _clean(x: object) -> object:
    """JSON has no NaN: null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    return x


@dataclass(frozen=True)
class ProcessTask:
    """``kinemesh process``: initialize on ``init_capture`` (default the session's first), track ``take``."""

    session_dir: str
    take: str
    init_capture: str | None = None

    def run(self, report: Reporter) -> JobValue:
        from app.body_model import model_for_session
        from kinemesh_core.processing import ProcessingError, TakeProgress, process_session

        def progress(p: TakeProgress) -> None:
            report(JobProgress(p.fraction, p.stage, p.frames_done, p.frames_expected))

        try:
            model = model_for_session(Path(self.session_dir))
            outcome = process_session(self.session_dir, self.take, model, init_capture=self.init_capture,
                                      progress=progress)  # fmt: skip
        except ProcessingError as exc:
            raise JobFailed(f"processing failed: {exc}") from None
        return outcome.summary()


def _calibration_advice(step: str, advice: list[str]) -> str:
    more = f" (and {len(advice) - 1} more hints below)" if len(advice) > 1 else ""
    return f"{step} failed: {advice[0]}{more}" if advice else f"{step} failed"


@dataclass(frozen=True)
class CalibrateTask:
    """``kinemesh calibrate``: the floor-marker calibration of ``capture`` (default the session's last)."""

    session_dir: str
    capture: str | None = None

    def run(self, report: Reporter) -> JobValue:
        from kinemesh_core.calibration.session import calibrate_session

        try:
            done = calibrate_session(self.session_dir, self.capture)
        except ValueError as exc:
            raise JobFailed(f"calibration failed: {exc}") from None
        out = {**done.result.to_dict(), "written_to": str(done.written_to), "capture": done.capture}
        result: JobValue = _clean(out)  # type: ignore[assignment]
        if done.result.verdict == "failed":
            raise JobFailed(_calibration_advice("calibration", list(done.result.advice)), result)
        return result


@dataclass(frozen=True)
class CheckTask:
    """``kinemesh calibrate --check``: has a camera moved since the stored calibration?"""

    session_dir: str
    capture: str

    def run(self, report: Reporter) -> JobValue:
        from kinemesh_core.calibration.session import check_session

        try:
            res, name = check_session(self.session_dir, self.capture)
        except ValueError as exc:
            raise JobFailed(f"the rig check failed: {exc}") from None
        result: JobValue = _clean({**res.to_dict(), "capture": name})  # type: ignore[assignment]
        if res.status != "ok":
            raise JobFailed(_calibration_advice("the rig check", list(res.advice)), result)
        return result


@dataclass(frozen=True)
class ExportTask:
    """``kinemesh export``: one processed take in one format, to ``out`` (default under ``SESSION/exports/``).

    The segment masses take ``mass_kg``, else the athlete's mass the studio wrote into the session
    (``athlete.json``), else the mesh's volume × densities; the result says which (``mass_source``). Its
    ``download`` is the name to fetch under ``exports/<take>/``: the file, or ``<folder>.zip`` for a folder
    (``osim``, the mesh sequences)."""

    session_dir: str
    take: str
    format: str
    out: str | None = None
    mass_kg: float | None = None

    def run(self, report: Reporter) -> JobValue:
        from app.athlete import MASS_FORMATS, AthleteFileError, resolve_mass
        from app.body_model import model_for_result
        from kinemesh_core.export import ExportError, default_target, export_take

        d = Path(self.session_dir)
        target = Path(self.out) if self.out is not None else default_target(d, self.take, self.format)
        try:
            mass, source = resolve_mass(d, self.mass_kg) if self.format in MASS_FORMATS else (None, "")
            outcome = export_take(
                d, self.take, self.format, target, model_for=lambda r: model_for_result(r, d), mass_kg=mass
            )
        except (ExportError, AthleteFileError) as exc:
            raise JobFailed(f"the export failed: {exc}") from None
        result = outcome.as_dict()
        if self.format in MASS_FORMATS:
            result |= {"mass_kg": mass, "mass_source": source}
        result["download"] = target.name + ".zip" if target.is_dir() else target.name
        return result


def run_task(task: JobTask) -> tuple[str, JobValue, str]:
    """Run ``task`` here (a Dask worker): ``("done", result, "")`` or ``("failed", result, message)``."""
    try:
        return "done", task.run(lambda p: None), ""
    except JobFailed as exc:
        return "failed", exc.result, exc.message


def _worker(conn: Connection, task: JobTask) -> None:
    """The job's worker process: runs ``task``, sends ``("progress", JobProgress)`` messages, then one of
    ``("done", result)``, ``("failed", message, result)`` or ``("crashed", what)``."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the studio's: it ends the jobs
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        result = task.run(lambda p: conn.send(("progress", p)))
        conn.send(("done", result))
    except JobFailed as exc:
        conn.send(("failed", exc.message, exc.result))
    except Exception as exc:
        logging.getLogger(__name__).exception("job %s crashed", type(task).__name__)
        conn.send(("crashed", type(exc).__name__))
    finally:
        conn.close()


_STEP = {"ProcessTask": "processing", "CalibrateTask": "calibration", "CheckTask": "the rig check",
         "ExportTask": "the export"}  # fmt: skip


def _internal_error(task: JobTask) -> str:
    step = _STEP.get(type(task).__name__, "the job")
    return f"{step} stopped on an internal error (not something you did); the details are in the studio log"


def _log_crash(job_id: int, fut: Future[None]) -> None:
    if not fut.cancelled() and fut.exception() is not None:
        log.error("job %d crashed: %s", job_id, fut.exception())


class JobRunner:
    """Runs jobs in local worker processes, or on a Dask cluster when ``scheduler`` is an address.

    On a cluster the task runs in a worker through :func:`run_task` (the session folder must be on a filesystem
    the workers share); progress then jumps from 0 to done.
    """

    def __init__(self, store: Store, *, workers: int = 1, scheduler: str | None = None) -> None:
        self.store = store
        self.scheduler = scheduler
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="studio-job")
        self._procs: dict[int, multiprocessing.process.BaseProcess] = {}
        self._lock = threading.Lock()
        self._closed = False

    def submit(
        self,
        session_id: int,
        kind: str,
        target: str,
        task: JobTask,
        on_done: Callable[[JobValue], None] | None = None,
    ) -> int:
        """Queue ``task``; returns the job id. ``on_done(result)`` runs (in the runner's thread) after a success."""
        job_id = self.store.add_job(session_id, kind, target)
        fut: Future[None] = self._pool.submit(self._run, job_id, task, on_done)
        fut.add_done_callback(lambda f: _log_crash(job_id, f))
        return job_id

    def _run(self, job_id: int, task: JobTask, on_done: Callable[[JobValue], None] | None = None) -> None:
        if self._closed:
            return
        self.store.update_job(job_id, state="running", progress=0.0, message="started")
        if self.scheduler:
            self._run_on_cluster(job_id, task)
            return
        log.info("job %d: %s", job_id, task)
        ctx = multiprocessing.get_context("spawn")  # never fork a process that runs servers and threads
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_worker, args=(child, task), name=f"studio-job-{job_id}", daemon=True)
        with self._lock:
            if self._closed:
                return
            proc.start()
            self._procs[job_id] = proc
        child.close()
        outcome: tuple[object, ...] | None = None
        last_progress = -1.0
        last_stage = ""
        clock = TimeLeft()
        try:
            while True:
                try:
                    msg = parent.recv()
                except EOFError:
                    break
                if msg[0] == "progress":
                    p: JobProgress = msg[1]
                    eta = clock.update(p, time.monotonic())
                    if p.stage != last_stage or (p.fraction is not None and p.fraction - last_progress >= 0.01):
                        last_stage = p.stage
                        if p.fraction is not None:
                            last_progress = p.fraction
                        self.store.update_job(
                            job_id,
                            progress=None if p.fraction is None else round(p.fraction, 3),
                            stage=p.stage,
                            eta_s=eta,
                        )
                else:
                    outcome = msg
        finally:
            proc.join(timeout=10)
            parent.close()
            with self._lock:
                self._procs.pop(job_id, None)
        if outcome is not None and outcome[0] == "done":
            result: JobValue = outcome[1]  # type: ignore[assignment]
            self.store.update_job(job_id, state="done", progress=1.0, message="finished", result=result)
            if on_done is not None:
                try:
                    on_done(result)
                except Exception:
                    log.exception("job %d: the follow-up after it finished failed", job_id)
            return
        if outcome is not None and outcome[0] == "failed":
            message, failed = str(outcome[1]), outcome[2]
            log.warning("job %d (%s) failed: %s", job_id, task, message)
            self.store.update_job(job_id, state="failed", message=message[-500:], result=failed)  # type: ignore[arg-type]
            return
        if outcome is None and (self._closed or (proc.exitcode is not None and proc.exitcode < 0)):
            reason = f"{_STEP.get(type(task).__name__, 'the job')} was stopped: the studio was shut down while it ran; start it again"
        else:
            reason = _internal_error(task)
        log.warning("job %d (%s) did not finish (exit status %s)", job_id, task, proc.exitcode)
        self.store.update_job(job_id, state="failed", message=reason)

    def _run_on_cluster(self, job_id: int, task: JobTask) -> None:
        from distributed import Client

        try:
            with Client(self.scheduler, timeout=10) as client:
                state, result, message = client.submit(run_task, task, pure=False).result()
        except Exception as exc:
            self.store.update_job(
                job_id, state="failed", message=f"the cluster at {self.scheduler} failed: {exc}"[:500]
            )
            return
        if state == "done":
            self.store.update_job(job_id, state="done", progress=1.0, message="finished on the cluster", result=result)
        else:
            self.store.update_job(job_id, state="failed", message=message[-500:], result=result)

    def shutdown(self) -> None:
        self._closed = True
        with self._lock:
            procs = list(self._procs.values())
        for p in procs:
            p.terminate()
        self._pool.shutdown(wait=False, cancel_futures=True)
