"""The viewer's routes: where the 3D viewer is, and loading a take into its review room; and the sources the
studio gives the viewer (preview images, depth previews, the rig's calibration).

``app.state.viewer`` holds the running :class:`~app.viewer.ViewerServer` (``None`` when the studio runs without
one). viser listens on loopback only and answers nobody but this module: ``/viewer/`` on the studio's own port is
an authenticated reverse proxy for its page (HTTP) and its websocket (``/viewer``), both directions streamed.
The proxy adds the key that viser checks and the user's role, which the viewer reads to keep read-only users
from making the server write files (the clip export). The browser's iframe loads ``/viewer/``; viser's client
opens its websocket at the page's own URL, so nothing in its page needs rewriting.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import logging
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

import httpx
import numpy as np
from fastapi import APIRouter, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import RedirectResponse, Response, StreamingResponse
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from starlette.background import BackgroundTask
from starlette.requests import HTTPConnection

from app.studio.deps import MAX_ID, RowId, StoreDep, ViewerDep, login_of
from app.viewer import PROXY_KEY_HEADER, ROLE_HEADER, CalibrationSource, DepthSource, PreviewSource, ViewerServer

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/v1", tags=["viewer"])
proxy = APIRouter(tags=["viewer"])

#: Where the studio serves the viewer (page and websocket) on its own port.
VIEWER_PATH = "/viewer"
#: How often an open viewer websocket re-checks its login (a logout closes it within this time).
LOGIN_RECHECK_S = 5.0
_UPSTREAM_HEADERS = ("content-type", "content-encoding", "content-length", "cache-control", "last-modified", "etag")


_TAKE = r"^(s\d{1,9}-)?take-\d{3}$"  # the studio's take names


class ReviewRequest(BaseModel):
    """A take for the review room, optionally with a second take to compare (another athlete's session too)."""

    model_config = ConfigDict(extra="forbid")
    take: str = Field(pattern=_TAKE)
    compare_take: str | None = Field(default=None, pattern=_TAKE)
    compare_session_id: int | None = Field(default=None, ge=1, le=MAX_ID, description="default: the same session")


def _viewer(request: Request) -> ViewerServer:
    v: ViewerServer | None = getattr(request.app.state, "viewer", None)
    if v is None:
        raise HTTPException(409, "the 3D viewer is not running: start the studio with `kinemesh studio`")
    return v


def _urls(request: Request, viewer: ViewerServer) -> dict[str, Any]:
    # The browser reaches the viewer through the studio's own origin (scheme, host and port as it came).
    base = str(request.base_url).rstrip("/")
    ws = ("wss" if base.startswith("https:") else "ws") + base[base.index(":") :] + VIEWER_PATH
    return {"url": f"{base}{VIEWER_PATH}/", "websocket": ws, "embed_url": f"{VIEWER_PATH}/"}


@router.get("/viewer")
async def viewer_info(request: Request, user: ViewerDep) -> dict[str, Any]:
    v = _viewer(request)
    rt = v.review
    review = None if rt is None else {"take": rt.take, "n_frames": rt.n_frames, "rate_hz": rt.rate_hz}
    return {**_urls(request, v), "clients": v.client_count(), "review": review, "may_export": user.role != "viewer"}


# the proxy ---------------------------------------------------------------------------------------------------
def _upstream_headers(viewer: ViewerServer, role: str) -> dict[str, str]:
    return {PROXY_KEY_HEADER: viewer.proxy_key or "", ROLE_HEADER: role}


@proxy.get(VIEWER_PATH, include_in_schema=False)
async def viewer_root(user: ViewerDep) -> RedirectResponse:
    return RedirectResponse(f"{VIEWER_PATH}/", status_code=307)


@proxy.api_route(VIEWER_PATH + "/{path:path}", methods=["GET", "HEAD"], include_in_schema=False)
async def viewer_page(path: str, request: Request, user: ViewerDep) -> Response:
    """viser's page (one self-contained HTML file) through the login, streamed as viser sends it."""
    viewer = _viewer(request)
    client: httpx.AsyncClient = request.app.state.viewer_http
    headers = _upstream_headers(viewer, user.role)
    headers["Accept-Encoding"] = request.headers.get("accept-encoding", "identity")
    url = f"http://127.0.0.1:{viewer.get_port()}/{quote(path)}"
    try:
        upstream = await client.send(client.build_request(request.method, url, headers=headers), stream=True)
    except httpx.HTTPError as exc:
        raise HTTPException(502, f"the 3D viewer did not answer: {exc}") from None
    kept = {k: v for k, v in upstream.headers.items() if k.lower() in _UPSTREAM_HEADERS}
    return StreamingResponse(
        upstream.aiter_raw(), status_code=upstream.status_code, headers=kept, background=BackgroundTask(upstream.aclose)
    )


def _same_origin(connection: HTTPConnection) -> bool:
    """A browser's websocket from another site's page is refused (the Origin must name the studio's host)."""
    origin = connection.headers.get("origin")
    return origin is None or urlsplit(origin).netloc == connection.headers.get("host", "")


@proxy.websocket(VIEWER_PATH)
@proxy.websocket(VIEWER_PATH + "/")
async def viewer_socket(websocket: WebSocket) -> None:
    """viser's websocket through the login: frames streamed both ways, unchanged; closed when the login ends."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import WebSocketException
    from websockets.typing import Subprotocol

    store = websocket.app.state.store
    viewer: ViewerServer | None = getattr(websocket.app.state, "viewer", None)
    login = login_of(websocket, store)
    if login is None or viewer is None or not _same_origin(websocket):
        await websocket.close(code=1008)  # before accept: the browser's handshake is refused (HTTP 403)
        return
    user = login[0]
    try:
        upstream = await connect(
            f"ws://127.0.0.1:{viewer.get_port()}/",
            additional_headers=_upstream_headers(viewer, user.role),
            subprotocols=[Subprotocol(p) for p in websocket.scope.get("subprotocols", [])] or None,
            max_size=None,  # viser's own limit applies to what it sends; the browser's is uvicorn's
            compression=None,
            open_timeout=10,
        )
    except (OSError, TimeoutError, WebSocketException) as exc:
        log.warning("viewer proxy: cannot reach the 3D viewer: %s", exc)
        await websocket.close(code=1011)
        return
    await websocket.accept(subprotocol=upstream.subprotocol)

    async def to_browser() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)

    async def to_viewer() -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            if message.get("bytes") is not None:
                await upstream.send(message["bytes"])
            elif message.get("text") is not None:
                await upstream.send(message["text"])

    async def login_lasts() -> None:
        while True:
            await asyncio.sleep(LOGIN_RECHECK_S)
            if login_of(websocket, store) is None:
                return

    tasks = [asyncio.create_task(c()) for c in (to_browser, to_viewer, login_lasts)]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await upstream.close()
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await websocket.close()


@router.post("/sessions/{session_id}/review")
async def review(
    session_id: RowId, body: ReviewRequest, request: Request, store: StoreDep, user: ViewerDep
) -> dict[str, Any]:
    v = _viewer(request)
    d = Path(store.get_session(session_id)["directory"])
    if not (d / "results" / body.take / "result.json").is_file():
        raise HTTPException(409, f"{body.take} has not been processed yet: process it first")
    cd: Path | None = None
    if body.compare_take is not None:
        cd = d if body.compare_session_id is None else Path(store.get_session(body.compare_session_id)["directory"])
        if not (cd / "results" / body.compare_take / "result.json").is_file():
            raise HTTPException(409, f"{body.compare_take} (to compare) has not been processed yet")
    try:
        # Reading the result and projecting the raw frames takes a moment: keep it off the event loop.
        info = await asyncio.to_thread(v.load_take, d, body.take)
        if cd is not None and body.compare_take is not None:
            await asyncio.to_thread(v.load_compare, cd, body.compare_take)
    except ValueError as exc:
        raise HTTPException(409, str(exc)) from None
    return {
        "compare": body.compare_take,
        **_urls(request, v),
        "take": info.take,
        "n_frames": info.n_frames,
        "rate_hz": info.rate_hz,
        "sensors": list(info.sensors),
        "clouds": info.clouds_reason or "raw point clouds loaded",
    }


def depth_source_for(relay: Any) -> DepthSource | None:
    """A ``sensor_id -> depth preview (h, w) uint16`` function over the studio's preview relay, or None."""
    if relay is None:
        return None

    def source(sensor_id: str) -> NDArray[np.uint16] | None:
        img = relay.get(sensor_id, "depth")
        if img is None or img.encoding != "u16le":
            return None
        return np.frombuffer(img.payload, dtype="<u2").reshape(img.height, img.width).astype(np.uint16)

    return source


def latest_calibration_for(sessions_dir: Path) -> CalibrationSource:
    """The rig's current calibration: the most recently written ``calibration.json`` of any session."""

    def source() -> Path | None:
        if not sessions_dir.is_dir():
            return None
        found = [p for p in sessions_dir.glob("*/calibration.json") if p.is_file()]
        return max(found, key=lambda p: p.stat().st_mtime) if found else None

    return source


def preview_source_for(relay: Any) -> PreviewSource | None:
    """A ``sensor_id -> RGB image`` function over the studio's preview relay (IR, else depth), or None."""
    if relay is None:
        return None
    from PIL import Image

    from app.studio.previews import to_image_bytes

    def source(sensor_id: str) -> NDArray[np.uint8] | None:
        img = relay.get(sensor_id, "ir") or relay.get(sensor_id, "depth")
        if img is None:
            return None
        data, _ = to_image_bytes(img)
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.uint8)

    return source
