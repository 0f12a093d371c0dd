"""The studio's job runner: local subprocess jobs and jobs on a real Dask LocalCluster."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from app.studio.jobs import JobRunner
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
        ok = runner.submit(sid, "export", "take-001.bvh", ["export", str(d), "--take", "take-001", "--format", "bvh"])
        bad = runner.submit(sid, "export", "take-404.bvh", ["export", str(d), "--take", "take-404", "--format", "bvh"])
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
            ok = runner.submit(
                sid, "export", "take-001.csv", ["export", str(d), "--take", "take-001", "--format", "csv"]
            )
            job = _wait(store, ok)
            assert job["state"] == "done" and job["message"] == "finished on the cluster", job
            assert (d / "exports" / "take-001" / "take-001.csv").is_file()
            bad = runner.submit(sid, "export", "x", ["export", str(d), "--take", "take-404", "--format", "csv"])
            job = _wait(store, bad)
            assert job["state"] == "failed" and "take-404" in job["message"]
        finally:
            runner.shutdown()


def test_failure_reasons_are_sentences_not_logs_or_tracebacks() -> None:
    from app.studio.jobs import failure_reason

    log_then_error = (
        "2026-12-14 19:06:19,764 INFO app.commands.process: fitting 30 frames\n"
        " 40%|████      | 12/30 [00:03<00:04]\n"
        "kinemesh process: no init capture in this session; record one first\n"
    )
    assert failure_reason("process", 2, log_then_error, {}) == "no init capture in this session; record one first"
    crash = "Traceback (most recent call last):\n  File x\nZeroDivisionError: division by zero\n"
    msg = failure_reason("process", 1, crash, {})
    assert "studio log" in msg and "ZeroDivision" not in msg and "Traceback" not in msg, msg
    msg = failure_reason("calibrate", 1, "2026-12-14 19:06:19,764 INFO x: y\n", {"advice": ["move k1", "see k3"]})
    assert msg.startswith("calibration failed: move k1") and "1 more" in msg, msg
    assert "shut down" in failure_reason("export", -15, "", {})
    assert "INFO" not in failure_reason("export", 1, "2026-12-14 19:06:19,764 INFO x: y\n", {})
