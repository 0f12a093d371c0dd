"""The studio API from create_app(test_settings): auth on every route, roles, CSRF, clear 4xx errors."""

from __future__ import annotations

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
            path = path.replace("{file_name}", "x.c3d")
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
