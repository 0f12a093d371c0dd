"""The studio against strangers and bad luck outside the login itself: revoked tokens, login throttling,
password hashing off the event loop, streamed bodies past the limit, ``Secure`` cookies, refused requests that
leave nothing behind. Real uvicorn servers on loopback where the behaviour depends on the server."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from app.studio.auth import LoginThrottle
from app.studio.server import create_app
from app.studio.settings import StudioSettings

SETUP = "one-time-setup-token"
PASSWORD = "a-strong-passphrase"


def _settings(tmp_path: Path, **kw: Any) -> StudioSettings:
    return StudioSettings(data_dir=tmp_path / "data", port=0, viewer_port=0, **kw)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def _uvicorn(settings: StudioSettings) -> Iterator[str]:
    import uvicorn

    port = _free_port()
    app = create_app(settings, setup_token=SETUP, preview_relay=False)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started, "the studio did not start"
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def _setup(c: TestClient | httpx.Client) -> dict[str, Any]:
    r = c.post("/api/v1/auth/setup", json={"setup_token": SETUP, "username": "coach", "password": PASSWORD})
    assert r.status_code == 200, r.text
    data: dict[str, Any] = r.json()
    return data


def _login(c: TestClient, username: str = "coach", password: str = PASSWORD) -> httpx.Response:
    return c.post("/api/v1/auth/login", json={"username": username, "password": password})


# -- logout ---------------------------------------------------------------------------------------------------
def test_logout_revokes_the_bearer_token_and_the_cookie(tmp_path: Path) -> None:
    with TestClient(create_app(_settings(tmp_path), setup_token=SETUP, preview_relay=False)) as c:
        _setup(c)
        c.cookies.clear()
        token = _login(c).json()["access_token"]
        c.cookies.clear()
        bearer = {"Authorization": f"Bearer {token}"}
        assert c.get("/api/v1/auth/me", headers=bearer).status_code == 200
        assert c.post("/api/v1/auth/logout", headers=bearer).status_code == 200
        r = c.get("/api/v1/auth/me", headers=bearer)
        assert r.status_code == 401, f"the bearer token still works after logout: {r.status_code}"

        body = _login(c).json()
        cookie = c.cookies["kinemesh_session"]
        assert c.post("/api/v1/auth/logout", headers={"X-CSRF-Token": body["csrf_token"]}).status_code == 200
        c.cookies.clear()
        c.cookies.set("kinemesh_session", cookie)
        assert c.get("/api/v1/auth/me").status_code == 401, "the cookie's login still works after logout"
        r = c.get("/api/v1/auth/me", headers={"Authorization": f"Bearer {cookie}"})
        assert r.status_code == 401, "the cookie's token still works as a bearer token after logout"


# -- throttling -----------------------------------------------------------------------------------------------
def test_throttle_backs_off_exponentially_and_forgets() -> None:
    now = [0.0]
    t = LoginThrottle(free=3, base_s=2.0, max_s=10.0, window_s=60.0, clock=lambda: now[0])
    for _ in range(3):
        t.failed("user:a")
    assert t.retry_after("user:a") == 0.0, "the free failures lock nothing"
    waits = []
    for _ in range(4):
        t.failed("user:a")
        waits.append(t.retry_after("user:a"))
    assert waits == [2.0, 4.0, 8.0, 10.0], f"lockouts {waits} (expected doubling from 2 s, at most 10 s)"
    assert t.retry_after("user:b") == 0.0, "other keys are not locked"
    now[0] = 100.0  # past the lockout and the window
    assert t.retry_after("user:a") == 0.0
    t.failed("user:a")
    assert t.retry_after("user:a") == 0.0, "an old record was forgotten: this is a first failure again"
    small = LoginThrottle(free=1, base_s=1.0, max_s=1.0, window_s=60.0, max_keys=100, clock=lambda: now[0])
    for i in range(1000):
        small.failed(f"user:{i}")
    assert len(small._keys) == 100, "invented user names cannot grow the record without bound"


def test_login_lockout_refuses_even_the_right_password_until_it_ends(tmp_path: Path) -> None:
    settings = _settings(tmp_path, login_free_failures=3, login_lockout_s=1.0)
    with TestClient(create_app(settings, setup_token=SETUP, preview_relay=False)) as c:
        _setup(c)
        codes = [_login(c, password="wrong-password-x").status_code for _ in range(4)]
        assert codes == [401, 401, 401, 401], codes
        r = _login(c)
        assert r.status_code == 429, f"the right password during the lockout answered {r.status_code}"
        assert int(r.headers["Retry-After"]) >= 1 and "try again" in r.json()["detail"]
        time.sleep(1.1)
        assert _login(c).status_code == 200, "the right password after the lockout ended"
        # The success reset the count: three more failures are free again.
        codes = [_login(c, password="wrong-password-x").status_code for _ in range(3)]
        assert codes == [401, 401, 401], codes
        assert _login(c).status_code == 200


def test_login_throttle_per_address_covers_every_user_name(tmp_path: Path) -> None:
    settings = _settings(tmp_path, login_free_failures=100, login_free_failures_per_address=5, login_lockout_s=30.0)
    with TestClient(create_app(settings, setup_token=SETUP, preview_relay=False)) as c:
        _setup(c)
        codes = [_login(c, username=f"guess{i}", password="wrong-password-x").status_code for i in range(6)]
        assert codes == [401] * 6, codes
        r = _login(c)
        assert r.status_code == 429, f"a seventh try from the same address answered {r.status_code}"
        assert 25 <= int(r.headers["Retry-After"]) <= 30


def test_password_hashing_leaves_the_event_loop_free(tmp_path: Path) -> None:
    settings = _settings(tmp_path, login_free_failures=1000, login_free_failures_per_address=1000)
    with _uvicorn(settings) as base, httpx.Client(base_url=base, timeout=60) as c:
        _setup(c)

        def wrong(i: int) -> int:
            with httpx.Client(base_url=base, timeout=60) as ci:
                r = ci.post("/api/v1/auth/login", json={"username": "coach", "password": f"wrong-{i:04d}-x"})
                return r.status_code

        def one_round() -> tuple[float, int]:
            """The slowest of 5 health checks while 20 wrong logins hash, and how many were still hashing."""
            with ThreadPoolExecutor(20) as pool:
                futures = [pool.submit(wrong, i) for i in range(20)]
                time.sleep(0.2)  # the logins are in flight
                worst = 0.0
                for _ in range(5):
                    t0 = time.perf_counter()
                    assert c.get("/api/v1/health").status_code == 200
                    worst = max(worst, time.perf_counter() - t0)
                    time.sleep(0.05)
                still_hashing = sum(not f.done() for f in futures)
                codes = [f.result() for f in futures]
            assert codes == [401] * 20, codes
            return worst, still_hashing

        # Hashing on the event loop fails every round; a machine busy with other work may slow one round down,
        # so the best of three rounds is held to the bound.
        rounds = []
        for _ in range(3):
            rounds.append(one_round())
            if rounds[-1][0] < 0.5 and rounds[-1][1] > 0:
                break
    worst, still_hashing = min(rounds)
    assert still_hashing > 0, "the logins were over before /health was asked: the check proved nothing"
    assert worst < 0.5, f"/api/v1/health took {worst:.2f} s during 20 concurrent logins (bound 0.5 s), rounds {rounds}"


# -- body limit -----------------------------------------------------------------------------------------------
def _rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS in /proc/self/status")


def test_a_streamed_body_past_the_limit_gets_413_and_is_never_buffered(tmp_path: Path) -> None:
    total, chunk = 5 * 1024 * 1024, b"x" * 65536
    with _uvicorn(_settings(tmp_path)) as base:
        port = int(base.rsplit(":", 1)[1])
        rss0 = _rss_bytes()
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            # Unauthenticated, chunked, no Content-Length: what the limit used to let through.
            s.sendall(
                b"POST /api/v1/auth/login HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Transfer-Encoding: chunked\r\n\r\n"
            )
            sent = 0
            try:
                while sent < total:
                    s.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                    sent += len(chunk)
                s.sendall(b"0\r\n\r\n")
            except (BrokenPipeError, ConnectionResetError):
                pass  # the server hung up once it had answered: also fine
            reply = b""
            try:
                while b"\r\n\r\n" not in reply:
                    data = s.recv(65536)
                    if not data:
                        break
                    reply += data
            except ConnectionResetError:
                pass
        growth = _rss_bytes() - rss0
    status = reply.split(b"\r\n", 1)[0]
    assert b" 413 " in status, f"a 5 MB chunked body answered {reply[:600]!r}"
    assert growth < 3 * 1024 * 1024, f"the studio grew by {growth / 1e6:.1f} MB receiving it (bound 3 MB)"


def test_a_declared_length_past_the_limit_gets_413(tmp_path: Path) -> None:
    with TestClient(create_app(_settings(tmp_path), setup_token=SETUP, preview_relay=False)) as c:
        r = c.post("/api/v1/auth/login", content=b"x" * (2 << 20), headers={"Content-Type": "application/json"})
        assert r.status_code == 413 and "too large" in r.json()["detail"]
        r = c.post("/api/v1/auth/login", json={"username": "coach", "password": "x" * 100})
        assert r.status_code == 401, "a small body still reaches the route"


# -- cookies, leftovers ---------------------------------------------------------------------------------------
def test_cookie_secure_setting_marks_the_login_cookie(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("KINEMESH_COOKIE_SECURE", "true")
    settings = _settings(tmp_path)
    assert settings.cookie_secure, "KINEMESH_COOKIE_SECURE=true turns the setting on"
    with TestClient(create_app(settings, setup_token=SETUP, preview_relay=False), base_url="https://testserver") as c:
        r = c.post("/api/v1/auth/setup", json={"setup_token": SETUP, "username": "coach", "password": PASSWORD})
        cookie = r.headers["set-cookie"]
        assert "Secure" in cookie and "HttpOnly" in cookie and "SameSite=strict" in cookie, cookie
    monkeypatch.delenv("KINEMESH_COOKIE_SECURE")
    with TestClient(create_app(_settings(tmp_path / "b"), setup_token=SETUP, preview_relay=False)) as c:
        r = c.post("/api/v1/auth/setup", json={"setup_token": SETUP, "username": "coach", "password": PASSWORD})
        assert "Secure" not in r.headers["set-cookie"], "off by default (plain HTTP on loopback)"


def test_refused_creates_leave_nothing_behind(tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    with TestClient(create_app(settings, setup_token=SETUP, preview_relay=False)) as c:
        csrf = {"X-CSRF-Token": _setup(c)["csrf_token"]}
        before = sorted(p.name for p in settings.sessions_dir.iterdir())
        r = c.post("/api/v1/sessions", json={"name": "Ghost", "athlete_id": 999}, headers=csrf)
        assert r.status_code == 404, r.text
        after = sorted(p.name for p in settings.sessions_dir.iterdir())
        assert after == before, f"a refused session create left {sorted(set(after) - set(before))}"
        assert c.get("/api/v1/sessions").json()["sessions"] == []
        user = {"username": "coach", "password": "another-passphrase", "role": "viewer"}
        assert c.post("/api/v1/auth/users", json=user, headers=csrf).status_code == 409
        assert [u["username"] for u in c.get("/api/v1/auth/users").json()["users"]] == ["coach"]
        r = c.post("/api/v1/sessions", json={"name": "Real"}, headers=csrf)
        assert r.status_code == 201 and Path(r.json()["directory"]).is_dir()


def test_two_setups_racing_with_the_token_make_one_admin(tmp_path: Path) -> None:
    with _uvicorn(_settings(tmp_path)) as base:

        def setup(name: str) -> int:
            body = {"setup_token": SETUP, "username": name, "password": PASSWORD}
            return httpx.post(f"{base}/api/v1/auth/setup", json=body, timeout=30).status_code

        with ThreadPoolExecutor(4) as pool:
            codes = sorted(pool.map(setup, ["ann", "bob", "cyd", "dan"]))
        assert codes == [200, 409, 409, 409], f"racing setups answered {codes}"
