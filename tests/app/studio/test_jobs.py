"""The studio's job runner: typed tasks in local worker processes and on a real Dask LocalCluster."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from app.studio.jobs import CalibrateTask, ExportTask, JobProgress, JobRunner, ProcessTask, TimeLeft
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


def test_time_left_is_the_frames_left_at_the_tracking_stages_mean_rate() -> None:
    clock = TimeLeft(min_frames=5, min_s=1.0)
    assert clock.update(JobProgress(None, "initializing"), 0.0) is None, "no estimate during the initialization"
    assert clock.update(JobProgress(0.01, "tracking", 1, 100), 30.0) is None, "the first frame starts the clock"
    assert clock.update(JobProgress(0.04, "tracking", 4, 100), 31.5) is None, "fewer than 5 frames: no guess"
    assert clock.update(JobProgress(0.05, "tracking", 5, 100), 30.5) is None, "under 1 s: no guess"
    # 20 frames in 4 s since the first: 0.2 s a frame, 79 frames left.
    eta = clock.update(JobProgress(0.21, "tracking", 21, 100), 34.0)
    assert eta == pytest.approx(79 * 0.2, abs=0.05), eta
    # The rate is the stage's mean: a slow stretch raises the estimate, but not as if every frame were slow.
    eta = clock.update(JobProgress(0.41, "tracking", 41, 100), 44.0)  # 40 frames in 14 s
    assert eta == pytest.approx(59 * 14 / 40, abs=0.05), eta
    assert clock.update(JobProgress(1.0, "tracking", 100, 100), 60.0) == 0.0
    assert clock.update(JobProgress(1.0, "resampling", 100, 100), 60.5) is None
    assert TimeLeft().update(JobProgress(None, "tracking", 3, None), 1.0) is None, "unknown total: no estimate"


class _Tracking:
    """A task that reports as processing does: the initialization, then frames fitted at a steady pace."""

    frames = 60
    frame_s = 0.05

    def run(self, report: Any) -> dict[str, object]:
        report(JobProgress(None, "initializing"))
        time.sleep(0.5)
        for k in range(1, self.frames + 1):
            time.sleep(self.frame_s)
            report(JobProgress(k / self.frames, "tracking", k, self.frames))
        report(JobProgress(1.0, "resampling", self.frames, self.frames))
        return {"frames": self.frames}


def test_a_processing_job_reports_its_time_left_through_the_api(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from app.studio.server import create_app
    from app.studio.settings import StudioSettings

    app = create_app(StudioSettings(data_dir=tmp_path / "data", port=0, viewer_port=0), setup_token="token",
                     preview_relay=False)  # fmt: skip
    with TestClient(app) as client:
        r = client.post("/api/v1/auth/setup", json={"setup_token": "token", "username": "coach",
                                                    "password": "a-strong-passphrase"})  # fmt: skip
        csrf = {"X-CSRF-Token": r.json()["csrf_token"]}
        s = client.post("/api/v1/sessions", json={"name": "eta"}, headers=csrf).json()
        job_id = app.state.jobs.submit(s["id"], "process", "take-001", _Tracking())
        seen: list[tuple[str, float, float | None, float]] = []  # (stage, progress, eta_s, s since it was made)
        end = time.monotonic() + 120
        while time.monotonic() < end:
            job = client.get(f"/api/v1/jobs/{job_id}").json()
            if job["state"] in ("done", "failed"):
                break
            if job["state"] == "running":
                seen.append((job["stage"], job["progress"], job["eta_s"], time.time() - job["updated"]))
            time.sleep(0.05)
        assert job["state"] == "done" and job["eta_s"] is None, job
        assert all(eta is None for stage, _, eta, _ in seen if stage != "tracking"), seen
        tracking = [(p, eta, age) for stage, p, eta, age in seen if stage == "tracking" and eta is not None]
        assert tracking, f"no estimate of the time left while tracking: {seen}"
        # At least 0.05 s a frame (the task's pace; slower on a loaded machine): the estimate, as it was made
        # (it counts down between updates), is no less.
        for p, eta, age in tracking:
            left = (1 - p) * _Tracking.frames * _Tracking.frame_s
            assert left * 0.8 - 0.2 <= eta + age and eta <= left * 10 + 1.0, (
                f"eta {eta} s ({age:.2f} s after it was made) at progress {p} ({left:.2f} s at the task's pace)"
            )
        detail = client.get(f"/api/v1/sessions/{s['id']}").json()
        assert detail["jobs"][0]["eta_s"] is None and detail["jobs"][0]["stage"] == "resampling", detail["jobs"][0]
