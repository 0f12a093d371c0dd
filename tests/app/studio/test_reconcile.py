"""The studio's start-up reconcile and the retry-transfer route, on the store and the folders (no daemons);
the real-process faults are in tests/app/test_faults.py."""

from __future__ import annotations

import time
from pathlib import Path

from fastapi.testclient import TestClient

from app.master.transfer import TransferProgress
from app.studio.reconcile import install, remove_stale_parts
from app.studio.server import create_app
from app.studio.settings import StudioSettings
from app.studio.store import Store

SETUP = "one-time-setup-token"


def test_stale_part_files_are_removed_and_resumable_ones_kept(tmp_path: Path) -> None:
    store = Store(tmp_path / "db.sqlite3")
    d = tmp_path / "s1"
    s = store.add_session("s", str(d), None)
    for name, state in (("t-resume", "transferring"), ("t-done", "transferred"), ("t-retry", "transfer_incomplete")):
        store.upsert_capture(s["id"], name, "take", state, {})
        (d / "captures" / name).mkdir(parents=True)
        (d / "captures" / name / "k1.mcap.part").write_bytes(b"x" * 10)
    (d / "captures" / "t-unknown").mkdir()
    (d / "captures" / "t-unknown" / "k1.mcap.part").write_bytes(b"x")
    (d / "captures" / "t-resume" / "k2.mcap").write_bytes(b"done")  # verified already: its part is stale
    (d / "captures" / "t-resume" / "k2.mcap.part").write_bytes(b"x")
    removed = remove_stale_parts(store.list_sessions(), {s["id"]: store.list_captures(s["id"])})
    names = sorted(f"{p.parent.name}/{p.name}" for p in removed)
    assert names == ["t-done/k1.mcap.part", "t-resume/k2.mcap.part", "t-unknown/k1.mcap.part"], names
    left = sorted(f"{p.parent.name}/{p.name}" for p in (d / "captures").glob("*/*.part"))
    assert left == ["t-resume/k1.mcap.part", "t-retry/k1.mcap.part"]


def test_transfer_progress_says_what_it_waits_for() -> None:
    p = TransferProgress("k3", "take-001", 1000, done_bytes=250)
    assert p.message() == "k3: pending 25.0 %"
    p.state, p.error, p.retry_at = "waiting", "cannot reach the sensor", time.monotonic() + 8.2
    assert p.message().startswith("waiting for k3 (retry in 8 s)"), p.message()
    p.state = "failed"
    assert p.message().endswith("retry the transfer when the sensor is back")


def test_restart_resumes_unfinished_captures_and_retry_route_checks_state(tmp_path: Path) -> None:
    settings = StudioSettings(data_dir=tmp_path / "data", port=0, viewer_port=0, transfer_retry_s=5)
    store = Store(settings.database_path)
    d = settings.sessions_dir / "0001-s"
    d.mkdir(parents=True)
    s = store.add_session("s", str(d), None)
    store.upsert_capture(s["id"], "s1-take-001", "take", "transferring", {"stopped": {}})
    store.upsert_capture(s["id"], "s1-take-002", "take", "transfer_incomplete", {"missing": ["k2"]})
    app = create_app(settings, setup_token=SETUP, preview_relay=False)
    install(app)
    assert app.state.captures.transfers.retry_for_s == 5
    with TestClient(app) as client:
        r = client.post("/api/v1/auth/setup", json={"setup_token": SETUP, "username": "coach",
                                                    "password": "a-strong-passphrase"})  # fmt: skip
        h = {"X-CSRF-Token": r.json()["csrf_token"]}
        end = time.monotonic() + 10
        while time.monotonic() < end:
            caps = {c["name"]: c for c in store.list_captures(s["id"])}
            if caps["s1-take-001"]["state"] != "transferring":
                break
            time.sleep(0.05)
        c = caps["s1-take-001"]
        assert c["state"] == "transferred", c  # an empty rig: nothing to pull
        assert c["detail"]["message"].startswith("transfer resumed after the studio restarted"), c["detail"]
        base = f"/api/v1/sessions/{s['id']}/captures"
        assert client.post(f"{base}/s1-take-009/retry-transfer", headers=h).status_code == 404
        store.upsert_capture(s["id"], "s1-take-003", "take", "recording", {})
        r = client.post(f"{base}/s1-take-003/retry-transfer", headers=h)
        assert r.status_code == 409 and "still recording" in r.json()["detail"]
        r = client.post(f"{base}/s1-take-002/retry-transfer", headers=h)
        assert r.status_code == 202, r.text
        end = time.monotonic() + 10
        while store.list_captures(s["id"])[1]["state"] == "transferring" and time.monotonic() < end:
            time.sleep(0.05)
        c = store.list_captures(s["id"])[1]
        assert c["state"] == "transferred" and "transfer retried by the operator" in c["detail"]["message"], c
