"""The studio API from create_app(test_settings): auth on every route, roles, CSRF, clear 4xx errors."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.studio.server import create_app
from app.studio.settings import StudioSettings

SETUP = "one-time-setup-token"
PUBLIC = {
    ("GET", "/api/v1/health"),
    ("GET", "/api/v1/auth/state"),
    ("POST", "/api/v1/auth/setup"),
    ("POST", "/api/v1/auth/login"),
    ("GET", "/"),
}


@pytest.fixture
def settings(tmp_path: Path) -> StudioSettings:
    return StudioSettings(data_dir=tmp_path / "data", port=0, viewer_port=0)


@pytest.fixture
def client(settings: StudioSettings) -> Iterator[TestClient]:
    app = create_app(settings, setup_token=SETUP, preview_relay=False)
    with TestClient(app) as c:
        c.openapi = app.openapi()  # type: ignore[attr-defined]
        yield c


def _admin(client: TestClient) -> dict[str, str]:
    r = client.post(
        "/api/v1/auth/setup", json={"setup_token": SETUP, "username": "coach", "password": "a-strong-passphrase"}
    )
    assert r.status_code == 200, r.text
    return {"X-CSRF-Token": r.json()["csrf_token"]}


def test_every_route_but_the_public_ones_needs_a_login(client: TestClient) -> None:
    checked = 0
    for route_path, ops in client.openapi["paths"].items():  # type: ignore[attr-defined]
        for method in (m.upper() for m in ops):
            if (method, route_path) in PUBLIC:
                continue
            path = route_path.replace("{session_id}", "1").replace("{job_id}", "1").replace("{sensor_id}", "k1")
            path = path.replace("{channel}", "depth").replace("{name}", "take-001").replace("{take}", "take-001")
            path = path.replace("{file_name}", "x.c3d").replace("{athlete_id}", "1")
            r = client.request(method, path, json={})
            assert r.status_code == 401, f"{method} {path} answered {r.status_code} without a login"
            assert "log in" in r.json()["detail"]
            checked += 1
    assert checked >= 15


def test_first_run_setup_is_one_time_and_needs_the_printed_token(client: TestClient) -> None:
    assert client.get("/api/v1/auth/state").json() == {"needs_setup": True}
    r = client.post(
        "/api/v1/auth/setup", json={"setup_token": "guess", "username": "coach", "password": "a-strong-passphrase"}
    )
    assert r.status_code == 403 and "setup token" in r.json()["detail"]
    r = client.post("/api/v1/auth/setup", json={"setup_token": SETUP, "username": "coach", "password": "short"})
    assert r.status_code == 422 and "at least" in r.json()["detail"]
    _admin(client)
    assert client.get("/api/v1/auth/state").json() == {"needs_setup": False}
    r = client.post(
        "/api/v1/auth/setup", json={"setup_token": SETUP, "username": "eve", "password": "another-passphrase"}
    )
    assert r.status_code == 409


def test_cookie_login_needs_csrf_for_changes_and_bearer_does_not(client: TestClient) -> None:
    csrf = _admin(client)
    assert client.get("/api/v1/auth/me").json()["role"] == "admin"
    r = client.post("/api/v1/athletes", json={"name": "Ana"})
    assert r.status_code == 403 and "CSRF" in r.json()["detail"]
    r = client.post("/api/v1/athletes", json={"name": "Ana"}, headers=csrf)
    assert r.status_code == 201 and r.json()["name"] == "Ana"
    token = client.post("/api/v1/auth/login", json={"username": "coach", "password": "a-strong-passphrase"}).json()[
        "access_token"
    ]
    client.cookies.clear()
    r = client.post("/api/v1/athletes", json={"name": "Ben"}, headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 201
    assert (
        client.post("/api/v1/auth/login", json={"username": "coach", "password": "wrong-password!"}).status_code == 401
    )
    assert (
        client.post("/api/v1/auth/login", json={"username": "nobody", "password": "wrong-password!"}).status_code == 401
    )


def test_viewer_role_is_read_only(client: TestClient) -> None:
    csrf = _admin(client)
    r = client.post(
        "/api/v1/auth/users", json={"username": "staff", "password": "monitoring-only", "role": "viewer"}, headers=csrf
    )
    assert r.status_code == 201, r.text
    client.cookies.clear()
    login = client.post("/api/v1/auth/login", json={"username": "staff", "password": "monitoring-only"}).json()
    h = {"X-CSRF-Token": login["csrf_token"]}
    assert client.get("/api/v1/sensors").status_code == 200
    assert client.get("/api/v1/sessions").status_code == 200
    r = client.post("/api/v1/sessions", json={"name": "Monday"}, headers=h)
    assert r.status_code == 403 and "operator" in r.json()["detail"]
    assert client.get("/api/v1/auth/users").status_code == 403


def test_bad_inputs_get_clear_4xx(client: TestClient) -> None:
    csrf = _admin(client)
    r = client.post("/api/v1/sessions", json={"name": ""}, headers=csrf)
    assert r.status_code == 422 and r.json()["detail"].startswith("invalid request: name")
    r = client.post("/api/v1/sessions", json={"name": "Mon", "athlete_id": 42}, headers=csrf)
    assert r.status_code == 404 and "no athlete" in r.json()["detail"]
    assert client.get("/api/v1/sessions/77").json()["detail"] == "no session with id 77"
    s = client.post("/api/v1/sessions", json={"name": "Monday"}, headers=csrf).json()
    r = client.post(f"/api/v1/sessions/{s['id']}/calibrate", headers=csrf)
    assert r.status_code == 404 and "record it first" in r.json()["detail"]
    r = client.post(f"/api/v1/sessions/{s['id']}/captures", json={"kind": "take"}, headers=csrf)
    assert r.status_code == 409 and "no sensor" in r.json()["detail"]
    r = client.post(f"/api/v1/sessions/{s['id']}/export", json={"take": "../etc", "format": "c3d"}, headers=csrf)
    assert r.status_code == 422
    r = client.get(f"/api/v1/sessions/{s['id']}/exports/take-001/..%2F..%2Fstudio.sqlite3")
    assert r.status_code == 404
    r = client.post("/api/v1/athletes", content=b"x" * (2 << 20), headers={**csrf, "Content-Type": "application/json"})
    assert r.status_code == 413
    assert client.get("/api/v1/health").json()["ok"] is True


def test_the_athletes_mass_is_validated_and_written_into_the_sessions(client: TestClient) -> None:
    """20-250 kg or none; a session of the athlete gets it as ``athlete.json``, kept up to date by an edit."""
    csrf = _admin(client)
    for bad in (10, 400, "heavy"):
        r = client.post("/api/v1/athletes", json={"name": "Ana", "mass_kg": bad}, headers=csrf)
        assert r.status_code == 422 and r.json()["detail"].startswith("invalid request: mass_kg"), r.text
    assert client.get("/api/v1/athletes").json()["athletes"] == [], "a refused athlete is not stored"
    a = client.post("/api/v1/athletes", json={"name": "Ana", "mass_kg": 61.5}, headers=csrf).json()
    assert a["mass_kg"] == 61.5
    plain = client.post("/api/v1/athletes", json={"name": "Ben"}, headers=csrf).json()
    assert plain["mass_kg"] is None
    s = client.post("/api/v1/sessions", json={"name": "Mon", "athlete_id": a["id"]}, headers=csrf).json()
    d = Path(s["directory"])
    assert json.loads((d / "athlete.json").read_text())["mass_kg"] == 61.5
    r = client.patch(f"/api/v1/athletes/{a['id']}", json={"mass_kg": 400}, headers=csrf)
    assert r.status_code == 422
    r = client.patch(f"/api/v1/athletes/{a['id']}", json={"mass_kg": 63.0}, headers=csrf)
    assert r.status_code == 200 and r.json()["mass_kg"] == 63.0 and r.json()["name"] == "Ana"
    assert json.loads((d / "athlete.json").read_text())["mass_kg"] == 63.0
    r = client.patch(f"/api/v1/athletes/{a['id']}", json={"notes": "sprinter"}, headers=csrf)
    assert r.json()["mass_kg"] == 63.0 and r.json()["notes"] == "sprinter", "fields not sent stay"
    r = client.patch(f"/api/v1/athletes/{a['id']}", json={"mass_kg": None}, headers=csrf)
    assert r.json()["mass_kg"] is None and not (d / "athlete.json").exists()
    assert client.patch("/api/v1/athletes/999", json={"mass_kg": 70}, headers=csrf).status_code == 404
    assert client.patch(f"/api/v1/athletes/{a['id']}", json={"name": None}, headers=csrf).status_code == 422
    s2 = client.post("/api/v1/sessions", json={"name": "Tue", "athlete_id": plain["id"]}, headers=csrf).json()
    assert not (Path(s2["directory"]) / "athlete.json").exists(), "no mass, no file"


def test_sensors_api_gives_clock_quantities_as_int_ns(tmp_path: Path) -> None:
    """``GET /api/v1/sensors``: the clock offset, jitter and delays of a sensor are int ns (``*_ns``), drift ppm."""
    import time

    import numpy as np

    from app.master.rig import DaemonEndpoint, RigConfig
    from kinemesh_core.clock import ClockModel
    from tests._daemon_fixtures import free_port
    from tests._recording_fixtures import synthetic_exchanges

    port = free_port()  # nothing listens there: the sensor is offline, its clock estimate is what we feed it
    rig = RigConfig(sensors=(DaemonEndpoint(sensor_id="k1", port=port, token="t"),))
    settings = StudioSettings(data_dir=tmp_path / "data", port=0, viewer_port=0, rig=rig)
    app = create_app(settings, setup_token=SETUP, preview_relay=False)
    now = time.time_ns()
    truth = ClockModel(offset_ns=-2_345_678_901, drift=0.0, t_ref_sensor_ns=now)
    with TestClient(app) as c:
        h = _admin(c)
        est = app.state.sensor_manager.links["k1"].estimator
        for ex in synthetic_exchanges(truth, now - 20 * 10**9, 20.0, 20.0, np.random.default_rng(3)):
            est.add(ex)
        (entry,) = c.get("/api/v1/sensors", headers=h).json()["sensors"]
    clock = entry["clock"]
    for key in ("offset_ns", "jitter_ns", "delay_min_ns", "delay_median_ns"):
        assert type(clock[key]) is int, (key, clock)
    assert not any(k.endswith(("_ms", "_us")) for k in clock), clock
    assert abs(clock["offset_ns"] - truth.offset_ns) < 500_000, clock  # the bar of the clock sync: 0.5 ms
    assert 140_000 <= clock["delay_min_ns"] <= clock["delay_median_ns"] < 5_000_000, clock  # base delay 150 µs
    assert 10_000 < clock["jitter_ns"] < 2_000_000 and isinstance(clock["drift_ppm"], float), clock


def _console_js() -> str:
    from tests._paths import ROOT

    for p in (ROOT / "app" / "static" / "app.js", ROOT / "static" / "app.js"):
        if p.exists():
            return p.read_text()
    raise AssertionError("the console's app.js is in neither app/static/ nor static/")


def test_console_shows_the_ns_clock_fields_in_ms_and_us() -> None:
    """The console's own conversion functions (run with node): int ns from the API → ms and µs on the screen."""
    import json
    import re
    import shutil
    import subprocess

    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    src = _console_js()
    funcs = [m.group(0) for m in re.finditer(r"^function (fmt|nsToMs|nsToUs|clockText)\(.*$", src, re.MULTILINE)]
    assert len(funcs) == 4, funcs
    clock = {"offset_ns": -2_345_678_901, "jitter_ns": 81_234, "drift_ppm": 12.345}
    script = "\n".join(funcs) + f"\nconsole.log(JSON.stringify([clockText({json.dumps(clock)}), clockText({{}})]));"
    out = subprocess.run([node, "-e", script], capture_output=True, text=True, timeout=30, check=True).stdout
    shown, missing = json.loads(out)
    assert shown == {"offset": "-2345.679 ms", "jitterDrift": "81 µs / 12.35 ppm"}, shown
    assert missing == {"offset": "–", "jitterDrift": "– / –"}, missing  # no estimate yet: dashes, not "0 ms"
    assert "offset_ms" not in src and "jitter_ms" not in src, "the API no longer sends ms fields"
