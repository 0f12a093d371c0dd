"""The job runner: calibration, processing and export jobs run as ``kinemesh`` subprocesses.

A subprocess per job keeps open3d and the fitting off the server's threads (open3d holds the GIL), and a
crash in the pipeline cannot take the studio down. Progress comes from the percentage the command's
progress bar prints on stderr; the result is the one JSON object it prints on stdout with ``--json``.
"""

from __future__ import annotations

import json
import logging
import re
import subprocess
import sys
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from app.studio.store import Store

log = logging.getLogger(__name__)

_PERCENT = re.compile(rb"(\d{1,3})%\|")


_LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d[ T]\d\d:\d\d:\d\d\S*\s+(DEBUG|INFO|WARNING|ERROR|CRITICAL)\s")
_STEP = {"calibrate": "calibration", "check": "the rig check", "process": "processing", "export": "the export"}


def failure_reason(command: str, rc: int, stderr: str, result: dict[str, Any]) -> str:
    """One sentence a coach can act on, from a failed ``kinemesh <command> --json`` run.

    ``CommandError`` lines (``kinemesh <command>: what happened; what to do``) are shown without the prefix;
    a calibration that ran but failed gives its first piece of advice; a crash (a traceback) or an unknown
    failure points to the studio log instead of showing the traceback.
    """
    step = _STEP.get(command, command)
    if rc < 0:
        return f"{step} was stopped: the studio was shut down while it ran; start it again"
    advice = result.get("advice")
    if isinstance(advice, list) and advice and all(isinstance(a, str) for a in advice):
        return f"{step} failed: {advice[0]}" + (f" (and {len(advice) - 1} more hints below)" if len(advice) > 1 else "")
    if "Traceback (most recent call last)" in stderr:
        return f"{step} stopped on an internal error (not something you did); the details are in the studio log"
    prefix = f"kinemesh {'calibrate' if command == 'check' else command}: "
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip() and "%|" not in ln and not _LOG_LINE.match(ln)]
    for ln in reversed(lines):
        if ln.startswith(prefix):
            return ln[len(prefix) :]
    return f"{step} did not finish (exit status {rc}); the details are in the studio log"


def _log_crash(job_id: int, fut: Future[None]) -> None:
    if not fut.cancelled() and fut.exception() is not None:
        log.error("job %d crashed: %s", job_id, fut.exception())


class JobRunner:
    """Runs jobs locally as subprocesses, or on a Dask cluster when ``scheduler`` is an address.

    On a cluster the job runs in a worker process through :func:`app.batch.run_cli` (the same command, the
    session folder must be on a filesystem the workers share); progress then jumps from 0 to done.
    """

    def __init__(self, store: Store, *, workers: int = 1, scheduler: str | None = None) -> None:
        self.store = store
        self.scheduler = scheduler
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="studio-job")
        self._procs: dict[int, subprocess.Popen[bytes]] = {}
        self._lock = threading.Lock()
        self._closed = False

    def submit(
        self,
        session_id: int,
        kind: str,
        target: str,
        argv: list[str],
        on_done: Callable[[dict[str, Any]], None] | None = None,
    ) -> int:
        """Queue ``kinemesh <argv> --json``; returns the job id. ``on_done(result)`` runs after a success."""
        job_id = self.store.add_job(session_id, kind, target)
        fut: Future[None] = self._pool.submit(self._run, job_id, argv, on_done)
        fut.add_done_callback(lambda f: _log_crash(job_id, f))
        return job_id

    def _run(self, job_id: int, argv: list[str], on_done: Callable[[dict[str, Any]], None] | None = None) -> None:
        if self._closed:
            return
        self.store.update_job(job_id, state="running", progress=0.0, message="started")
        if self.scheduler:
            self._run_on_cluster(job_id, argv)
            return
        cmd = [sys.executable, "-m", "app.cli", *argv, "--json"]
        log.info("job %d: %s", job_id, " ".join(cmd[2:]))
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        with self._lock:
            self._procs[job_id] = proc
        tail: list[bytes] = []

        def read_stderr() -> None:
            assert proc.stderr is not None
            buf = b""
            while chunk := proc.stderr.read1(4096):  # type: ignore[attr-defined]
                buf = (buf + chunk)[-8192:]
                hits = _PERCENT.findall(chunk)
                if hits:
                    self.store.update_job(job_id, progress=min(int(hits[-1]), 100) / 100.0)
                tail[:] = [buf]

        reader = threading.Thread(target=read_stderr, daemon=True)
        reader.start()
        assert proc.stdout is not None
        out = proc.stdout.read()
        rc = proc.wait()
        reader.join(timeout=5)
        with self._lock:
            self._procs.pop(job_id, None)
        result: dict[str, Any] = {}
        try:
            parsed = json.loads(out.decode() or "{}")
            result = parsed if isinstance(parsed, dict) else {"value": parsed}
        except (UnicodeDecodeError, json.JSONDecodeError):
            result = {}
        if rc == 0:
            self.store.update_job(job_id, state="done", progress=1.0, message="finished", result=result)
            if on_done is not None:
                try:
                    on_done(result)
                except Exception:
                    log.exception("job %d: the follow-up after it finished failed", job_id)
            return
        err = (tail[0] if tail else b"").decode(errors="replace")
        reason = failure_reason("check" if "--check" in argv else argv[0], rc, err, result)
        log.warning("job %d (%s) failed: %s\n%s", job_id, " ".join(argv), reason, err[-4000:])
        self.store.update_job(job_id, state="failed", message=reason[-500:], result=result)

    def _run_on_cluster(self, job_id: int, argv: list[str]) -> None:
        from distributed import Client

        from app.batch import run_cli

        try:
            with Client(self.scheduler, timeout=10) as client:
                rc, out, err = client.submit(run_cli, [*argv, "--json"], pure=False).result()
        except Exception as exc:
            self.store.update_job(
                job_id, state="failed", message=f"the cluster at {self.scheduler} failed: {exc}"[:500]
            )
            return
        try:
            parsed = json.loads(out or "{}")
        except json.JSONDecodeError:
            parsed = {}
        result = parsed if isinstance(parsed, dict) else {"value": parsed}
        if rc == 0:
            self.store.update_job(job_id, state="done", progress=1.0, message="finished on the cluster", result=result)
        else:
            lines = [ln for ln in err.splitlines() if ln.strip() and "%|" not in ln]
            self.store.update_job(job_id, state="failed", message=(lines[-1] if lines else f"exit status {rc}")[-500:])

    def shutdown(self) -> None:
        self._closed = True
        with self._lock:
            procs = list(self._procs.values())
        for p in procs:
            p.terminate()
        self._pool.shutdown(wait=False, cancel_futures=True)
