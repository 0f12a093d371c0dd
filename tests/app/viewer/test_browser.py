"""The studio's review of a processed take in headless chromium: the embedded viewer receives the scene and frames.

Debian's ``/usr/bin/chromium`` with software GL (never ``playwright install``); screenshots go to
``test-artifacts/`` (gitignored).
"""

from __future__ import annotations

import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from kinemesh_core.transforms import quat_wxyz_to_matrix
from tests._paths import ROOT
from tests._studio_fixtures import CHROMIUM, CHROMIUM_ARGS
from tests._viewer_fixtures import fake_clouds, write_calibration, write_take

ARTIFACTS = ROOT / "test-artifacts"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not Path(CHROMIUM).is_file() or shutil.which(CHROMIUM) is None, reason="needs Debian chromium"),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def studio(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The studio (with its viewer) under uvicorn, an admin logged in, one session with a processed take."""
    import uvicorn

    from app.studio.server import create_app
    from app.studio.settings import StudioSettings

    port = _free_port()
    settings = StudioSettings(data_dir=tmp_path_factory.mktemp("studio"), port=port, viewer_port=_free_port())
    app = create_app(settings, setup_token="tok", preview_relay=False, viewer=True)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started, "studio did not start"
    with httpx.Client(base_url=base) as c:
        r = c.post("/api/v1/auth/setup", json={"setup_token": "tok", "username": "coach", "password": "a-strong-pass"})
        csrf = {"X-CSRF-Token": r.json()["csrf_token"]}
        sid = c.post("/api/v1/sessions", json={"name": "Browser"}, headers=csrf).json()["id"]
        cookie = c.cookies["kinemesh_session"]
    d = Path(app.state.store.get_session(sid)["directory"])
    (d / "session.json").write_text("{}")
    write_take(d, "take-001", n_frames=90, rate_hz=30.0)
    write_calibration(d)
    yield {"app": app, "base": base, "sid": sid, "cookie": cookie}
    server.should_exit = True
    thread.join(timeout=10)


def _bone_error(viewer: Any, G: np.ndarray) -> float:
    wxyz, pos = viewer.body_bone_state()
    return max(float(np.abs(quat_wxyz_to_matrix(wxyz) - G[:, :3, :3]).max()), float(np.abs(pos - G[:, :3, 3]).max()))


def test_studio_review_streams_the_take_to_the_embedded_viewer(studio: dict[str, Any]) -> None:
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(exist_ok=True)
    received: list[float] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            ctx = browser.new_context(viewport={"width": 1280, "height": 900})
            ctx.add_cookies([{"name": "kinemesh_session", "value": studio["cookie"], "url": studio["base"]}])
            page = ctx.new_page()
            sockets: list[str] = []

            def on_ws(ws: Any) -> None:
                sockets.append(ws.url)
                ws.on("framereceived", lambda _payload: received.append(time.monotonic()))

            page.on("websocket", on_ws)
            page.goto(f"{studio['base']}/#session/{studio['sid']}")
            page.get_by_role("button", name="View in 3D").first.click(timeout=15_000)
            page.wait_for_selector("#viewer-frame[src]", timeout=15_000)
            viewer = studio["app"].state.viewer
            port = viewer.get_port()
            src = page.get_attribute("#viewer-frame", "src") or ""
            assert src == "/viewer/", src

            deadline = time.monotonic() + 30
            while viewer.client_count() < 1 and time.monotonic() < deadline:
                page.wait_for_timeout(100)
            assert viewer.client_count() == 1, "the iframe's viewer connected over its own websocket"
            studio_port = studio["base"].rsplit(":", 1)[1]
            assert any(u.endswith(f":{studio_port}/viewer") for u in sockets), (
                f"the page's viewer websocket goes through the studio's port: {sockets}"
            )
            assert not any(f":{port}" in u for u in sockets), f"the page reached viser's private port: {sockets}"

            # The scene a connecting browser gets: body mesh, skeleton, joint frames, floor.
            names = set(viewer.scene_node_names())
            cams = tuple(f"/cameras/k{i}" for i in range(1, 5))
            for n in ("/review/mesh", "/review/skeleton", "/review/joints", "/floor", "/markers", *cams):
                assert n in names, f"{n} not in the scene {sorted(names)}"
            frame = page.frame_locator("#viewer-frame")
            frame.get_by_role("button", name="Play / pause").wait_for(timeout=20_000)
            page.wait_for_timeout(1500)  # let the first frames render in software GL
            page.screenshot(path=str(ARTIFACTS / "viewer-review-paused.png"))

            # Playback through the GUI: frames must arrive at (about) the take's 30 Hz.
            frame.get_by_role("button", name="Play / pause").click()
            page.wait_for_timeout(500)
            n0, t0 = len(received), time.monotonic()
            page.wait_for_timeout(2000)
            rate = (len(received) - n0) / (time.monotonic() - t0)
            page.screenshot(path=str(ARTIFACTS / "viewer-review-playing.png"))
            frame.get_by_role("button", name="Play / pause").click()
            (ARTIFACTS / "viewer-browser.json").write_text(f'{{"ws_messages_per_s_playing_30hz": {rate:.1f}}}\n')
            # The 20 Hz bar is measured by benchmarks/bench_viewer.py on a quiet machine; here, on a shared CI
            # core with software WebGL, only check that playback really streams (half the bar).
            assert rate >= 10.0, f"{rate:.1f} websocket messages/s during 30 Hz playback (expected >= 10)"

            # Frame step from the browser moves the mesh to exactly that frame's bones.
            page.wait_for_timeout(300)
            k0 = viewer.frame_index
            frame.get_by_role("button", name="Frame ▶").click()
            deadline = time.monotonic() + 5
            while viewer.frame_index != min(k0 + 1, 89) and time.monotonic() < deadline:
                page.wait_for_timeout(50)
            k = viewer.frame_index
            assert k == min(k0 + 1, 89), f"frame step went {k0} -> {k}"
            err = _bone_error(viewer, viewer.review.T_world_joint[k])
            assert err < 1e-6, f"bones differ from T_world_joint[{k}] by {err:.2e}"
            page.screenshot(path=str(ARTIFACTS / "viewer-review-step.png"))

            # Raw point clouds (4 sensors) and per-vertex residuals at the cursor.
            from kinemesh_core.results import read_result

            d = viewer.review.session_dir
            viewer.load_take(d, "take-001", clouds=fake_clouds(read_result(d, "take-001")))
            viewer.gui.residuals.value = True
            viewer.set_frame(45)
            n_before = len(received)
            page.wait_for_timeout(1500)
            assert len(received) > n_before, "the reloaded scene with clouds reached the browser"
            page.screenshot(path=str(ARTIFACTS / "viewer-review-clouds.png"))
        finally:
            browser.close()
    assert len(received) > 50, f"only {len(received)} websocket messages received"


def test_a_viewer_role_browser_sees_the_scene_through_the_studio_but_cannot_export(studio: dict[str, Any]) -> None:
    from playwright.sync_api import sync_playwright

    base, viewer = studio["base"], studio["app"].state.viewer
    with httpx.Client(base_url=base) as c:
        r = c.post("/api/v1/auth/login", json={"username": "coach", "password": "a-strong-pass"})
        csrf = {"X-CSRF-Token": r.json()["csrf_token"]}
        user = {"username": "parent", "password": "watching-only-pass", "role": "viewer"}
        assert c.post("/api/v1/auth/users", json=user, headers=csrf).status_code == 201
    with httpx.Client(base_url=base) as c:
        assert c.post("/api/v1/auth/login", json={"username": "parent", "password": "watching-only-pass"}).is_success
        cookie = c.cookies["kinemesh_session"]
        r = c.post(f"/api/v1/sessions/{studio['sid']}/review", json={"take": "take-001"})
        assert r.status_code == 403, "a cookie login without the CSRF token may not load a take"
    d = Path(studio["app"].state.store.get_session(studio["sid"])["directory"])
    if viewer.review is None:  # run alone: the take the first test loaded
        viewer.load_take(d, "take-001")
    exports = d / "exports"
    refused0 = viewer.stats.writes_refused
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            ctx = browser.new_context(viewport={"width": 1280, "height": 900})
            page = ctx.new_page()
            assert page.goto(f"{base}/viewer/").status == 401, "the viewer page without a login"
            ctx.add_cookies([{"name": "kinemesh_session", "value": cookie, "url": base}])
            sockets: list[str] = []
            page.on("websocket", lambda ws: sockets.append(ws.url))
            page.goto(f"{base}/viewer/")
            export = page.get_by_role("button", name="Export loop range (.viser)")
            export.wait_for(timeout=30_000)  # the panel arrived over the proxied websocket
            assert sockets and all(u.startswith(base.replace("http:", "ws:") + "/viewer") for u in sockets), sockets
            export.click()
            page.get_by_text("Export not allowed").wait_for(timeout=10_000)
            page.screenshot(path=str(ARTIFACTS / "viewer-read-only-export.png"))
        finally:
            browser.close()
    assert viewer.stats.writes_refused == refused0 + 1, "the click reached the viewer and was refused"
    written = sorted(exports.rglob("*.viser")) if exports.exists() else []
    assert not written, f"a viewer-role browser wrote {written}"
