"""The studio's job runner: typed tasks in local worker processes and on a real Dask LocalCluster."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from app.studio.jobs import CalibrateTask, ExportTask, JobProgress, JobRunner, ProcessTask
from app.studio.store import Store
from tests._take_fixtures import make_processed_take


def _wait(store: Store, job_id: int, timeout_s: float = 120.0) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        job = store.get_job(job_id)
        if job["state"] in ("done", "failed"):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish: {store.get_job(job_id)}")


@pytest.fixture
def setup(tmp_path: Path) -> tuple[Store, int, Path]:
    store = Store(tmp_path / "db.sqlite3")
    (tmp_path / "s1").mkdir()
    session_dir = make_processed_take(tmp_path / "s1")
    sid = store.add_session("s", str(session_dir), None)["id"]
    return store, sid, session_dir


def test_local_jobs_report_results_and_plain_failures(setup: tuple[Store, int, Path]) -> None:
    store, sid, d = setup
    runner = JobRunner(store)
    try:
        ok = runner.submit(sid, "export", "take-001.bvh", ExportTask(str(d), "take-001", "bvh"))
        bad = runner.submit(sid, "export", "take-404.bvh", ExportTask(str(d), "take-404", "bvh"))
        job = _wait(store, ok)
        assert job["state"] == "done" and job["progress"] == 1.0
        assert job["result"]["files"][0].endswith("take-001.bvh")
        job = _wait(store, bad)
        assert job["state"] == "failed" and "no result for take 'take-404'" in job["message"]
        assert "Traceback" not in job["message"]
    finally:
        runner.shutdown()


@pytest.mark.slow
def test_jobs_run_on_a_dask_cluster_when_configured(setup: tuple[Store, int, Path]) -> None:
    from distributed import LocalCluster

    store, sid, d = setup
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        runner = JobRunner(store, scheduler=cluster.scheduler_address)
        try:
            ok = runner.submit(sid, "export", "take-001.csv", ExportTask(str(d), "take-001", "csv"))
            job = _wait(store, ok)
            assert job["state"] == "done" and job["message"] == "finished on the cluster", job
            assert (d / "exports" / "take-001" / "take-001.csv").is_file()
            bad = runner.submit(sid, "export", "x", ExportTask(str(d), "take-404", "csv"))
            job = _wait(store, bad)
            assert job["state"] == "failed" and "take-404" in job["message"]
        finally:
            runner.shutdown()


class _Crash:
    """A task that fails on an internal error (not a JobFailed)."""

    def run(self, report: Any) -> dict[str, object]:
        report(JobProgress(0.5, "halfway"))
        raise ZeroDivisionError("division by zero")


class _Progress:
    """A task that reports progress, then a result."""

    def run(self, report: Any) -> dict[str, object]:
        for k in range(1, 5):
            report(JobProgress(k / 4, "tracking"))
            time.sleep(0.05)
        return {"value": 42}


def test_failures_are_sentences_not_logs_or_tracebacks(setup: tuple[Store, int, Path]) -> None:
    store, sid, d = setup
    runner = JobRunner(store)
    try:
        crash = _wait(store, runner.submit(sid, "process", "x", _Crash()))
        assert crash["state"] == "failed", crash
        assert "studio log" in crash["message"] and "ZeroDivision" not in crash["message"], crash["message"]
        assert "Traceback" not in crash["message"]
        # A session that is no session: a plain sentence naming the problem.
        (d.parent / "empty").mkdir()
        bad = _wait(store, runner.submit(sid, "process", "take-001", ProcessTask(str(d.parent / "empty"), "take-001")))
        assert bad["state"] == "failed" and bad["message"].startswith("processing failed: cannot open session"), bad
        cal = _wait(store, runner.submit(sid, "calibrate", "c", CalibrateTask(str(d), "no-such-capture")))
        assert cal["state"] == "failed" and cal["message"].startswith("calibration failed:"), cal
        assert "Traceback" not in cal["message"]
    finally:
        runner.shutdown()


def test_progress_comes_typed_from_the_worker(setup: tuple[Store, int, Path]) -> None:
    store, sid, _ = setup
    runner = JobRunner(store)
    seen: list[float] = []
    try:
        job_id = runner.submit(sid, "process", "x", _Progress(), on_done=lambda r: seen.append(float(r["value"])))
        end = time.monotonic() + 60
        progress = set()
        while time.monotonic() < end:
            job = store.get_job(job_id)
            progress.add(job["progress"])
            if job["state"] in ("done", "failed"):
                break
            time.sleep(0.01)
        assert job["state"] == "done" and job["result"] == {"value": 42}, job
        assert seen == [42.0], "on_done gets the result"
        assert job["progress"] == 1.0
    finally:
        runner.shutdown()


def test_a_job_killed_by_shutdown_says_so(setup: tuple[Store, int, Path]) -> None:
    store, sid, _ = setup
    runner = JobRunner(store)

    job_id = runner.submit(sid, "process", "x", _Sleep())
    end = time.monotonic() + 60
    while store.get_job(job_id)["state"] != "running" and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(1.0)
    runner.shutdown()
    job = _wait(store, job_id)
    assert job["state"] == "failed" and "shut down" in job["message"], job


class _Sleep:
    def run(self, report: Any) -> dict[str, object]:
        time.sleep(60)
        return {}
