"""The 3D viewer only behind the studio's login: viser on loopback answers nobody but the studio's ``/viewer/``
proxy (HTTP and websocket), and a viewer-role browser cannot make the server write files. A real uvicorn studio
with its viewer on loopback, a real websocket client speaking viser's subprotocol."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import httpx
import pytest

from app.studio.server import create_app
from app.studio.settings import StudioSettings

SETUP = "tok"
pytest.importorskip("viser")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def studio(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    import uvicorn

    port = _free_port()
    settings = StudioSettings(data_dir=tmp_path_factory.mktemp("studio"), port=port, viewer_port=_free_port())
    app = create_app(settings, setup_token=SETUP, preview_relay=False, viewer=True, live=False)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started, "studio did not start"
    base = f"http://127.0.0.1:{port}"
    with httpx.Client(base_url=base) as c:
        r = c.post("/api/v1/auth/setup", json={"setup_token": SETUP, "username": "coach", "password": "a-strong-pass"})
        admin = {"cookie": c.cookies["kinemesh_session"], "token": r.json()["access_token"]}
        csrf = {"X-CSRF-Token": r.json()["csrf_token"]}
        user = {"username": "parent", "password": "watching-only-pass", "role": "viewer"}
        assert c.post("/api/v1/auth/users", json=user, headers=csrf).status_code == 201
    with httpx.Client(base_url=base) as c:
        r = c.post("/api/v1/auth/login", json={"username": "parent", "password": "watching-only-pass"})
        viewer_login = {"cookie": c.cookies["kinemesh_session"], "token": r.json()["access_token"]}
    yield {"app": app, "base": base, "port": port, "admin": admin, "viewer": viewer_login}
    server.should_exit = True
    thread.join(timeout=10)


def _viser_subprotocol() -> str:
    import viser

    return f"viser-v{viser.__version__}"


async def _ws_first_message(url: str, headers: dict[str, str]) -> bytes | str:
    from websockets.asyncio.client import connect
    from websockets.typing import Subprotocol

    async with connect(
        url, additional_headers=headers, subprotocols=[Subprotocol(_viser_subprotocol())], open_timeout=10
    ) as ws:
        return await asyncio.wait_for(ws.recv(), 10)


def _ws_refused(url: str, headers: dict[str, str]) -> int:
    """The HTTP status a websocket handshake was refused with (0: it was accepted)."""
    from websockets.exceptions import InvalidStatus

    try:
        asyncio.run(_ws_first_message(url, headers))
    except InvalidStatus as exc:
        return int(exc.response.status_code)
    return 0


def test_viser_itself_answers_nobody_but_the_proxy(studio: dict[str, Any]) -> None:
    viewer = studio["app"].state.viewer
    port = viewer.get_port()
    assert viewer.host == "127.0.0.1", f"viser binds {viewer.host}, not loopback"
    for path in ("/", "/index.html", "/?websocket=x"):
        r = httpx.get(f"http://127.0.0.1:{port}{path}", timeout=5)
        assert r.status_code == 401, f"viser answered {path} without the proxy's key: {r.status_code}"
    assert _ws_refused(f"ws://127.0.0.1:{port}/", {}) == 401, "viser's websocket opened without the proxy's key"
    wrong = {"X-Kinemesh-Viewer-Key": "guess", "X-Kinemesh-Role": "admin"}
    assert _ws_refused(f"ws://127.0.0.1:{port}/", wrong) == 401


def test_the_proxy_needs_a_login(studio: dict[str, Any]) -> None:
    base = studio["base"]
    for path in ("/viewer", "/viewer/", "/viewer/index.html"):
        r = httpx.get(base + path, timeout=5)
        assert r.status_code == 401, f"{path} answered {r.status_code} without a login"
    ws = base.replace("http:", "ws:") + "/viewer"
    assert _ws_refused(ws, {}) == 403, "the viewer websocket opened without a login"
    assert _ws_refused(ws, {"Cookie": "kinemesh_session=forged"}) == 403
    cookie = {"Cookie": f"kinemesh_session={studio['admin']['cookie']}"}
    assert _ws_refused(ws, {**cookie, "Origin": "http://evil.example"}) == 403, "a cross-site page's websocket"


def test_a_logged_in_browser_gets_the_page_and_the_scene_through_the_studio_port(studio: dict[str, Any]) -> None:
    base, viewer = studio["base"], studio["app"].state.viewer
    cookie = {"Cookie": f"kinemesh_session={studio['admin']['cookie']}"}
    r = httpx.get(base + "/viewer/", headers=cookie, timeout=10)
    assert r.status_code == 200 and "<html" in r.text[:500].lower(), (r.status_code, r.text[:200])
    r = httpx.get(base + "/viewer/", headers={"Authorization": f"Bearer {studio['admin']['token']}"}, timeout=10)
    assert r.status_code == 200, "a bearer token opens the viewer too"
    first = asyncio.run(_ws_first_message(base.replace("http:", "ws:") + "/viewer", cookie))
    assert isinstance(first, bytes) and len(first) > 0, "viser's scene came through the proxy"
    info = httpx.get(base + "/api/v1/viewer", headers=cookie, timeout=5).json()
    assert info["embed_url"] == "/viewer/" and info["websocket"].endswith(f":{studio['port']}/viewer"), info
    assert str(viewer.get_port()) not in str(info), "the console is never told viser's private port"


def test_each_browser_has_its_login_role_and_only_operators_may_write(studio: dict[str, Any]) -> None:
    viewer = studio["app"].state.viewer
    ws = studio["base"].replace("http:", "ws:") + "/viewer"
    roles: dict[str, tuple[str, bool]] = {}

    async def hold(who: str) -> None:
        from websockets.asyncio.client import connect
        from websockets.typing import Subprotocol

        headers = {"Cookie": f"kinemesh_session={studio[who]['cookie']}"}
        sub = [Subprotocol(_viser_subprotocol())]
        async with connect(ws, additional_headers=headers, subprotocols=sub, open_timeout=10) as conn:
            await asyncio.wait_for(conn.recv(), 10)
            # viser makes a ClientHandle only after the browser's first camera message; the connection itself
            # (what the role is read from) exists as soon as the websocket is open.
            live = viewer.server._websock_server._live_connections
            (client_id,) = live.keys()  # one browser at a time here
            client = SimpleNamespace(client_id=client_id)
            roles[who] = (viewer.client_role(client), viewer.may_write(client))
        for _ in range(50):
            if not live:
                break
            await asyncio.sleep(0.1)

    asyncio.run(hold("viewer"))
    asyncio.run(hold("admin"))
    assert roles == {"viewer": ("viewer", False), "admin": ("admin", True)}, roles


def test_logout_closes_an_open_viewer_websocket(studio: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    from app.studio import routes_viewer

    monkeypatch.setattr(routes_viewer, "LOGIN_RECHECK_S", 0.2)
    base = studio["base"]
    with httpx.Client(base_url=base) as c:
        token = c.post("/api/v1/auth/login", json={"username": "parent", "password": "watching-only-pass"}).json()[
            "access_token"
        ]

    async def run() -> float:
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed
        from websockets.typing import Subprotocol

        headers = {"Authorization": f"Bearer {token}"}
        sub = [Subprotocol(_viser_subprotocol())]
        async with connect(
            base.replace("http:", "ws:") + "/viewer", additional_headers=headers, subprotocols=sub
        ) as ws:
            await ws.recv()
            async with httpx.AsyncClient(base_url=base) as c:
                assert (await c.post("/api/v1/auth/logout", headers=headers)).status_code == 200
            t0 = time.monotonic()
            try:
                while True:
                    await asyncio.wait_for(ws.recv(), 5)
            except ConnectionClosed:
                return time.monotonic() - t0
            except TimeoutError:
                return float("inf")

    took = asyncio.run(run())
    assert took < 3.0, f"the viewer websocket stayed open {took:.1f} s after logout"


def test_the_openapi_schema_needs_a_login(studio: dict[str, Any]) -> None:
    base = studio["base"]
    for path in ("/openapi.json", "/docs", "/redoc"):
        assert httpx.get(base + path, timeout=5).status_code == 404, f"{path} is served"
    assert httpx.get(base + "/api/v1/openapi.json", timeout=5).status_code == 401
    r = httpx.get(base + "/api/v1/openapi.json", headers={"Authorization": f"Bearer {studio['admin']['token']}"})
    assert r.status_code == 200 and "/api/v1/sessions" in r.json()["paths"]


def test_export_callback_refuses_a_read_only_browser(tmp_path: Path) -> None:
    """The panel's export button, clicked by a viewer-role client: nothing written, the refusal counted."""
    from app.viewer import ViewerServer

    with ViewerServer("127.0.0.1", _free_port(), proxy_key="k") as v:
        refused: list[Any] = []
        v._review.export_clip = lambda *a, **k: refused.append(a)  # type: ignore[method-assign]

        class Client:
            client_id = 12345  # not a live connection: its role is unknown, so read-only

            def add_notification(self, *a: Any, **k: Any) -> None:
                refused.append("notified")

        class Event:
            client = Client()

        for cb in v.gui.export._impl.update_cb:
            cb(Event())
        assert refused == ["notified"], "the export ran for a read-only browser"
        assert v.stats.writes_refused == 1
