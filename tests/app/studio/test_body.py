"""The initialization wizard's body routes: state, 3D view and accepting the shape into the athlete profile."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.studio.server import create_app
from app.studio.settings import StudioSettings
from kinemesh_core.body_model import Y_UP_TO_Z_UP_ROTVEC, read_known_shape, synthetic_smpl_like
from kinemesh_core.processing import AthleteBody

SETUP = "setup-token-for-body"


class FakeLive:
    def __init__(self) -> None:
        self.state = "none"
        self.prepared: list[str] = []
        model = synthetic_smpl_like()
        pose = np.zeros((model.n_joints, 3))
        pose[0] = Y_UP_TO_Z_UP_ROTVEC
        self.body = AthleteBody(np.full(model.n_betas, 0.1), pose, np.array([1.5, 1.5, 0.0]), 0.0, None)

    def body_result(self, d: Path) -> tuple[str, Any, str]:
        if self.state == "ready":
            return "ready", self.body, ""
        return self.state, None, "init fit diverged" if self.state == "failed" else ""

    def prepare(self, d: Path, init: str) -> bool:
        self.prepared.append(init)
        self.state = "fitting"
        return True

    def status(self, *a: Any, **k: Any) -> dict[str, Any]:
        return {"state": "idle"}

    def close(self) -> None:
        pass


class FakeViewer:
    def __init__(self) -> None:
        self.pushed: list[Any] = []

    def start_live(self, model: Any, betas: Any) -> None:
        self.model = model

    def push_live(self, poses: Any, transl: Any) -> None:
        self.pushed.append((poses, transl))

    def close(self) -> None:
        pass


@pytest.fixture
def client(tmp_path: Path) -> Iterator[tuple[TestClient, Any]]:
    app = create_app(StudioSettings(data_dir=tmp_path / "data"), setup_token=SETUP, preview_relay=False)
    with TestClient(app) as c:
        live, viewer = FakeLive(), FakeViewer()
        app.state.live, app.state.viewer = live, viewer
        r = c.post(
            "/api/v1/auth/setup", json={"setup_token": SETUP, "username": "coach", "password": "a-strong-passphrase"}
        )
        csrf = {"X-CSRF-Token": r.json()["csrf_token"]}
        yield c, (app, live, viewer, csrf)


def test_body_flow(client: tuple[TestClient, Any]) -> None:
    c, (app, live, viewer, csrf) = client
    athlete = c.post("/api/v1/athletes", json={"name": "Ana"}, headers=csrf).json()
    s = c.post("/api/v1/sessions", json={"name": "Mon", "athlete_id": athlete["id"]}, headers=csrf).json()
    sid = s["id"]
    r = c.get(f"/api/v1/sessions/{sid}/body")
    assert r.status_code == 409 and "capture the initialization first" in r.json()["detail"]
    store = app.state.store
    store.upsert_capture(sid, "s1-init", "init", "transferred", {})
    r = c.get(f"/api/v1/sessions/{sid}/body")
    assert r.status_code == 409 and "calibrate the rig first" in r.json()["detail"]
    (Path(s["directory"]) / "calibration.json").write_text("{}")
    assert c.get(f"/api/v1/sessions/{sid}/body").json()["state"] == "fitting"
    assert live.prepared == ["s1-init"], "the fit starts when both the init capture and the calibration exist"
    r = c.post(f"/api/v1/sessions/{sid}/body/accept", headers=csrf)
    assert r.status_code == 409 and "not fitted yet" in r.json()["detail"]
    live.state = "ready"
    b = c.get(f"/api/v1/sessions/{sid}/body").json()
    assert b["state"] == "ready" and 1.2 < b["height_m"] < 2.2 and len(b["betas"]) == len(live.body.betas)
    assert c.post(f"/api/v1/sessions/{sid}/body/view", headers=csrf).json() == {"ok": True}
    assert len(viewer.pushed) == 1
    r = c.post(f"/api/v1/sessions/{sid}/body/accept", headers=csrf)
    assert r.status_code == 200 and r.json()["body_model"] == b["body_model"]
    assert store.get_athlete(athlete["id"])["betas"] == pytest.approx(list(live.body.betas))
    kept = store.athlete_shape(athlete["id"])
    assert kept is not None and str(kept.model) == b["body_model"], "the shape is kept with its model id"
    # The athlete's next session starts its initialization from that shape (SESSION/athlete_shape.json).
    s2 = c.post("/api/v1/sessions", json={"name": "Tue", "athlete_id": athlete["id"]}, headers=csrf).json()
    seed = read_known_shape(Path(s2["directory"]))
    assert seed is not None and seed.model == kept.model and np.allclose(seed.betas, live.body.betas)
    assert read_known_shape(Path(s["directory"])) is None, "the first session had no shape to start from"
    alone = c.post("/api/v1/sessions", json={"name": "Wed"}, headers=csrf).json()
    assert read_known_shape(Path(alone["directory"])) is None
    live.state = "failed"
    assert c.get(f"/api/v1/sessions/{sid}/body").json() == {
        "state": "failed",
        "reason": "init fit diverged",
        "height_m": None,
        "betas": None,
    }
