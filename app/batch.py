"""Batch processing of many sessions on Dask (``kinemesh batch``).

Each take is one task (process → evaluate when the session has ground truth); every requested export of a
processed take is a further task of its own, so formats are written in parallel. A failed take is reported
with its reason and never stops the others. A take whose inputs (its recordings, the init capture, the
calibration) and settings have the same content hash as at its last successful run is skipped.

The scheduler is a ``distributed.LocalCluster`` by default (processes, one thread each: open3d and the fitter
hold the GIL; each take on one thread, ``kinemesh process --threads 1``, as the workers already fill the cores),
or any scheduler address for a lab cluster (``docs/deploy.md`` shows ``dask-jobqueue`` for
SLURM/PBS). Workers only need Kinemesh installed and the session folders on a shared filesystem.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

STAMP = "batch.json"
_CHUNK = 1 << 20


@dataclass(frozen=True)
class TakeJob:
    session: str
    take: str
    init: str | None
    settings: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TaskOutcome:
    session: str
    take: str
    step: str  # process | export:<fmt>
    ok: bool
    skipped: bool = False
    reason: str = ""
    seconds: float = 0.0
    evaluation: dict[str, Any] | None = None
    summary: dict[str, Any] | None = None


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """Run one ``kinemesh`` command in this process; (exit status, stdout, stderr)."""
    from app.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse errors
            rc = int(exc.code) if isinstance(exc.code, int) else 2
    return rc, out.getvalue(), err.getvalue()


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and "%|" not in ln]
    return lines[-1] if lines else ""


def discover_takes(session_dir: Path, only: Iterable[str] = ()) -> tuple[list[str], str | None]:
    """(take names, init capture name) from ``session.json``; ValueError when it is not a session."""
    from kinemesh_core.recording import read_manifest

    manifest = read_manifest(session_dir)
    takes = [c.name for c in manifest.captures if c.kind == "take"]
    inits = [c.name for c in manifest.captures if c.kind == "init"]
    wanted = list(only)
    if wanted:
        missing = sorted(set(wanted) - set(takes))
        if missing:
            raise ValueError(f"{session_dir} has no take {', '.join(missing)} (it has {', '.join(takes) or 'none'})")
        takes = [t for t in takes if t in wanted]
    return takes, (inits[0] if inits else None)


def input_hash(job: TakeJob) -> str:
    """SHA-256 over the bytes of the take's and init's recordings, the calibration and the settings."""
    d = Path(job.session)
    h = hashlib.sha256(json.dumps(job.settings, sort_keys=True).encode())
    files: list[Path] = []
    for cap in (job.take, job.init):
        if cap:
            files += sorted((d / "captures" / cap).glob("*.mcap"))
    files.append(d / "calibration.json")
    for f in files:
        h.update(f.name.encode())
        if f.is_file():
            with f.open("rb") as fh:
                while chunk := fh.read(_CHUNK):
                    h.update(chunk)
        else:
            h.update(b"<missing>")
    return h.hexdigest()


def process_task(job: TakeJob, force: bool = False) -> TaskOutcome:
    """Process (and evaluate, when ``truth/`` exists) one take. Never raises: failures are outcomes."""
    t0 = time.perf_counter()
    d = Path(job.session)
    try:
        digest = input_hash(job)
        stamp = d / "results" / job.take / STAMP
        if not force and stamp.is_file():
            prev = json.loads(stamp.read_text())
            if prev.get("input_hash") == digest and (d / "results" / job.take / "result.json").is_file():
                return TaskOutcome(
                    job.session,
                    job.take,
                    "process",
                    True,
                    skipped=True,
                    reason="up to date",
                    evaluation=prev.get("evaluation"),
                    summary=prev.get("summary"),
                )
        if not (d / "calibration.json").is_file():
            # A session straight from the sensors (or the simulator) is calibrated first, once.
            rc, _, err = run_cli(["calibrate", str(d), "--json"])
            if rc != 0 or not (d / "calibration.json").is_file():
                reason = _last_line(err) or "see calibration.failed.json"
                return TaskOutcome(
                    job.session,
                    job.take,
                    "process",
                    False,
                    reason=f"calibration failed: {reason}",
                    seconds=time.perf_counter() - t0,
                )
            digest = input_hash(job)
        # One thread per take: the workers are the parallelism (one per core), a take's own threads would only
        # contend with the other workers for the same cores.
        argv = ["process", str(d), "--take", job.take, "--json", "--threads", "1"]
        if job.init:
            argv += ["--init", job.init]
        for k, v in sorted(job.settings.items()):
            argv += [f"--{k.replace('_', '-')}", str(v)]
        rc, out, err = run_cli(argv)
        if rc != 0:
            return TaskOutcome(
                job.session,
                job.take,
                "process",
                False,
                reason=_last_line(err) or f"exit status {rc}",
                seconds=time.perf_counter() - t0,
            )
        summary = json.loads(out) if out.strip() else {}
        evaluation = None
        if (d / "truth").is_dir():
            rc, out, err = run_cli(["evaluate", str(d), "--take", job.take, "--json"])
            if rc != 0:
                return TaskOutcome(
                    job.session,
                    job.take,
                    "process",
                    False,
                    summary=summary,
                    reason="evaluation failed: " + (_last_line(err) or f"exit status {rc}"),
                    seconds=time.perf_counter() - t0,
                )
            evaluation = json.loads(out)
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(json.dumps({"input_hash": digest, "evaluation": evaluation, "summary": summary}, indent=1))
        return TaskOutcome(
            job.session,
            job.take,
            "process",
            True,
            evaluation=evaluation,
            summary=summary,
            seconds=time.perf_counter() - t0,
        )
    except Exception as exc:  # a worker must report, not die: the batch goes on with the other takes
        return TaskOutcome(
            job.session,
            job.take,
            "process",
            False,
            reason=f"{type(exc).__name__}: {exc}",
            seconds=time.perf_counter() - t0,
        )


def export_task(outcome: TaskOutcome, fmt: str) -> TaskOutcome:
    t0 = time.perf_counter()
    if not outcome.ok:
        return TaskOutcome(outcome.session, outcome.take, f"export:{fmt}", False, reason="not processed")
    rc, out, err = run_cli(["export", outcome.session, "--take", outcome.take, "--format", fmt, "--json"])
    written: dict[str, Any] | None = None
    if rc == 0:
        with contextlib.suppress(ValueError):
            written = json.loads(out)  # the files, and for the formats with segment masses where the mass came from
    return TaskOutcome(
        outcome.session,
        outcome.take,
        f"export:{fmt}",
        rc == 0,
        reason="" if rc == 0 else _last_line(err),
        seconds=time.perf_counter() - t0,
        summary=written,
    )


@dataclass
class BatchReport:
    outcomes: list[TaskOutcome]
    seconds: float
    workers: int

    @property
    def ok(self) -> bool:
        return all(o.ok for o in self.outcomes)

    def to_dict(self) -> dict[str, Any]:
        processed = [o for o in self.outcomes if o.step == "process"]
        return {
            "ok": self.ok,
            "seconds": round(self.seconds, 3),
            "workers": self.workers,
            "takes": len(processed),
            "succeeded": sum(o.ok for o in processed),
            "failed": sum(not o.ok for o in processed),
            "skipped": sum(o.skipped for o in processed),
            "takes_per_minute": round(60.0 * len(processed) / self.seconds, 3) if self.seconds > 0 else None,
            "outcomes": [asdict(o) for o in self.outcomes],
        }


def run_batch(
    sessions: list[Path],
    *,
    takes: Iterable[str] = (),
    exports: Iterable[str] = (),
    scheduler: str | None = None,
    workers: int = 2,
    force: bool = False,
    settings: dict[str, Any] | None = None,
    progress: Callable[[TaskOutcome], None] | None = None,
) -> BatchReport:
    """Process every take of ``sessions`` on a Dask cluster; sessions that cannot be read become failures."""
    from distributed import Client, LocalCluster, as_completed

    t0 = time.perf_counter()
    outcomes: list[TaskOutcome] = []
    jobs: list[TakeJob] = []
    for s in sessions:
        try:
            names, init = discover_takes(s, takes)
        except (ValueError, OSError) as exc:
            outcomes.append(TaskOutcome(str(s), "*", "process", False, reason=str(exc)))
            continue
        if not names:
            outcomes.append(TaskOutcome(str(s), "*", "process", False, reason="the session has no takes"))
        jobs += [TakeJob(str(s.resolve()), t, init, dict(settings or {})) for t in names]
    for o in outcomes:
        if progress:
            progress(o)
    fmts = list(exports)
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        n_workers = len(client.scheduler_info().get("workers", {})) or workers
        futures = [
            client.submit(process_task, j, force, pure=False, key=f"process-{i}-{j.take}") for i, j in enumerate(jobs)
        ]
        pending = as_completed(futures)
        for fut in pending:
            done: TaskOutcome = fut.result()
            outcomes.append(done)
            if progress:
                progress(done)
            if done.step == "process" and done.ok:
                for fmt in fmts:
                    pending.add(client.submit(export_task, done, fmt, pure=False))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return BatchReport(outcomes, time.perf_counter() - t0, n_workers)
