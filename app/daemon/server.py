"""The daemon's HTTP control API and preview WebSocket (FastAPI), over a :class:`~app.daemon.core.Daemon`.

Security model: every route but ``GET /api/v1/health`` needs ``Authorization: Bearer <token>`` (compared in
constant time) and ``X-Kinemesh-Protocol: <version>``; request bodies above :data:`MAX_REQUEST_BYTES` are refused
(413) before they are read; the only files served are finished captures resolved inside the recordings folder.
Every authorized request tells the engine the master is alive (its capture watchdog); with a
:class:`~app.daemon.connections.ConnectionGuard` the connections that carry the token are kept through floods.
"""

from __future__ import annotations

import asyncio
import hmac
import io
import json
import logging
import re
from collections.abc import AsyncIterator, Awaitable, Callable, MutableMapping
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse, Response, StreamingResponse
from pydantic import ValidationError

from app.daemon.backends.base import RawFrame
from app.daemon.connections import ConnectionGuard, GuardMiddleware
from app.daemon.core import Daemon, DaemonError
from app.protocol import (
    API_PREFIX,
    MAX_REQUEST_BYTES,
    MAX_WS_MESSAGE_BYTES,
    PROTOCOL_HEADER,
    PROTOCOL_VERSION,
    CaptureList,
    CaptureStartRequest,
    CaptureStartResponse,
    CaptureStopRequest,
    CaptureStopResponse,
    ConfigureRequest,
    DaemonStatus,
    Health,
    PreviewHeader,
    PreviewSettings,
    PreviewSubscribe,
    encode_preview,
    version_mismatch_message,
)

log = logging.getLogger(__name__)

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


class BodyLimit:
    """ASGI middleware: refuse HTTP bodies above ``limit`` bytes (by ``Content-Length`` and while streaming)."""

    def __init__(self, app: ASGIApp, limit: int = MAX_REQUEST_BYTES) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for k, v in scope.get("headers", []):
            if k == b"content-length" and (not v.isdigit() or int(v) > self.limit):
                await JSONResponse({"detail": f"request body over {self.limit} bytes"}, status_code=413)(
                    scope, receive, send
                )
                return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    raise HTTPException(413, f"request body over {self.limit} bytes")
            return msg

        await self.app(scope, limited, send)


def _check_auth(token: str, authorization: str | None, protocol: str | None) -> None:
    expected = f"Bearer {token}".encode()
    if authorization is None or not hmac.compare_digest(authorization.encode(), expected):
        raise HTTPException(401, "missing or wrong token: send 'Authorization: Bearer <daemon token>'")
    if protocol is None or protocol.strip() != str(PROTOCOL_VERSION):
        raise HTTPException(409, version_mismatch_message(ours=PROTOCOL_VERSION, theirs=protocol, peer="master"))


_RANGE_RE = re.compile(r"^bytes=(\d*)-(\d*)$")


def parse_range(header: str, size: int) -> tuple[int, int] | None:
    """``(start, end_inclusive)`` of a single ``bytes=`` range, ``None`` when it cannot be satisfied.

    Raises ``ValueError`` for a malformed or multi-part header.
    """
    m = _RANGE_RE.match(header.strip())
    if m is None:
        raise ValueError(f"unsupported Range header {header!r}: use a single 'bytes=start-end'")
    a, b = m.group(1), m.group(2)
    if a == "" and b == "":
        raise ValueError("empty byte range")
    if a == "":  # suffix: the last b bytes
        n = int(b)
        if n == 0:
            return None
        return max(0, size - n), size - 1
    start = int(a)
    end = size - 1 if b == "" else min(int(b), size - 1)
    if start >= size or end < start:
        return None
    return start, end


async def _file_chunks(path: Path, start: int, length: int, chunk: int = 1 << 20) -> AsyncIterator[bytes]:
    with path.open("rb") as f:
        f.seek(start)
        left = length
        while left > 0:
            b = await asyncio.to_thread(f.read, min(chunk, left))
            if not b:
                break
            left -= len(b)
            yield b


def downsample_preview(frame: RawFrame, settings: PreviewSettings, sensor_id: str, t_sent: int) -> list[bytes]:
    """Preview messages (one per channel) for ``frame``, at most ``settings.max_width`` pixels wide."""
    out: list[bytes] = []
    h, w = frame.depth_mm.shape
    step = max(1, -(-w // settings.max_width))
    for ch in settings.channels:
        if ch in ("depth", "ir"):
            img = frame.depth_mm if ch == "depth" else frame.ir
            if img is None:
                continue
            small = np.ascontiguousarray(img[::step, ::step]).astype("<u2")
            payload, enc, sh, sw = small.tobytes(), "u16le", small.shape[0], small.shape[1]
            full_h, full_w = h, w
        else:
            if frame.color_jpeg is None:
                continue
            from PIL import Image  # only when a colour preview is asked for

            im = Image.open(io.BytesIO(frame.color_jpeg))
            full_w, full_h = im.size
            im.thumbnail((settings.max_width, settings.max_width))
            buf = io.BytesIO()
            im.convert("RGB").save(buf, format="JPEG", quality=70)
            payload, enc, sw, sh = buf.getvalue(), "jpeg", im.size[0], im.size[1]
        header = PreviewHeader(
            sensor_id=sensor_id,
            channel=ch,
            frame_index=frame.sequence,
            t_sensor_ns=frame.t_sensor_ns,
            t_sent_sensor_ns=t_sent,
            width=sw,
            height=sh,
            encoding=enc,  # type: ignore[arg-type]
            full_width=full_w,
            full_height=full_h,
        )
        out.append(encode_preview(header, payload))
    return out


def create_daemon_app(daemon: Daemon, *, token: str, guard: ConnectionGuard | None = None) -> FastAPI:
    """The daemon's FastAPI app. ``token`` must be non-empty; ``guard`` (when given) learns which connections
    carry it."""
    if not token:
        raise ValueError("the daemon needs a non-empty token")
    app = FastAPI(title=f"kinemesh daemon {daemon.config.sensor_id}", docs_url=None, redoc_url=None, openapi_url=None)

    def authorized(
        authorization: Annotated[str | None, Header()] = None,
        x_kinemesh_protocol: Annotated[str | None, Header(alias=PROTOCOL_HEADER)] = None,
    ) -> None:
        _check_auth(token, authorization, x_kinemesh_protocol)
        daemon.heard_from_master()

    Auth = Depends(authorized)
    api = APIRouter(prefix=API_PREFIX)

    @app.exception_handler(DaemonError)
    async def _daemon_error(request: Request, exc: DaemonError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=exc.status)

    @api.get("/health", response_model=Health)
    async def health() -> Health:
        return Health(ok=True, protocol_version=PROTOCOL_VERSION)

    @api.get("/status", response_model=DaemonStatus, dependencies=[Auth])
    async def status() -> DaemonStatus:
        return await asyncio.to_thread(daemon.status)

    @api.post("/configure", response_model=DaemonStatus, dependencies=[Auth])
    async def configure(req: ConfigureRequest) -> DaemonStatus:
        return await asyncio.to_thread(daemon.configure, req)

    @api.post("/captures/start", response_model=CaptureStartResponse, dependencies=[Auth])
    async def start(req: CaptureStartRequest) -> CaptureStartResponse:
        return await asyncio.to_thread(daemon.start_capture, req)

    @api.post("/captures/stop", response_model=CaptureStopResponse, dependencies=[Auth])
    async def stop(req: CaptureStopRequest) -> CaptureStopResponse:
        return await asyncio.to_thread(daemon.stop_capture, req)

    @api.get("/captures", response_model=CaptureList, dependencies=[Auth])
    async def captures() -> CaptureList:
        return await asyncio.to_thread(daemon.list_captures)

    @api.get("/captures/{capture}/file", dependencies=[Auth])
    async def download(capture: str, range: Annotated[str | None, Header()] = None) -> Response:
        path, info = daemon.capture_file(capture)
        size = path.stat().st_size
        headers = {"Accept-Ranges": "bytes", "ETag": f'"{info.sha256}"', "X-Sha256": info.sha256}
        if range is None:
            headers["Content-Length"] = str(size)
            return StreamingResponse(
                _file_chunks(path, 0, size), media_type="application/octet-stream", headers=headers
            )
        try:
            r = parse_range(range, size)
        except ValueError as exc:
            raise HTTPException(416, str(exc)) from None
        if r is None:
            return Response(status_code=416, headers={"Content-Range": f"bytes */{size}"})
        start, end = r
        headers["Content-Range"] = f"bytes {start}-{end}/{size}"
        headers["Content-Length"] = str(end - start + 1)
        return StreamingResponse(
            _file_chunks(path, start, end - start + 1),
            status_code=206,
            media_type="application/octet-stream",
            headers=headers,
        )

    @app.websocket(f"{API_PREFIX}/preview")
    async def preview(ws: WebSocket) -> None:
        try:
            _check_auth(token, ws.headers.get("authorization"), ws.headers.get(PROTOCOL_HEADER.lower()))
        except HTTPException as exc:
            await ws.close(code=1008, reason=str(exc.detail)[:120])
            return
        daemon.heard_from_master()
        await ws.accept()
        settings = daemon.preview_settings
        stop = asyncio.Event()

        async def reader() -> None:
            nonlocal settings
            try:
                while True:
                    text = await ws.receive_text()
                    if len(text) > MAX_WS_MESSAGE_BYTES:
                        await ws.close(code=1009, reason="message too big")
                        break
                    try:
                        sub = PreviewSubscribe.model_validate(json.loads(text))
                    except (ValueError, ValidationError) as exc:
                        await ws.send_text(json.dumps({"error": f"bad preview subscription: {exc}"[:500]}))
                        continue
                    if sub.protocol_version != PROTOCOL_VERSION:
                        msg = version_mismatch_message(
                            ours=PROTOCOL_VERSION, theirs=sub.protocol_version, peer="master"
                        )
                        await ws.close(code=1008, reason=msg[:120])
                        break
                    settings = sub.settings
                    daemon.heard_from_master()
            except (WebSocketDisconnect, RuntimeError):
                pass
            finally:
                stop.set()

        task = asyncio.create_task(reader())
        loop = asyncio.get_running_loop()
        try:
            while not stop.is_set():
                t_next = loop.time() + 1.0 / settings.rate_hz
                # Wait for the *next* frame, not the latest one: a preview leaves as soon as its frame exists.
                now_index, _ = daemon.latest_frame()
                _, frame = await asyncio.to_thread(daemon.wait_frame, now_index, 1.0)
                if frame is not None and not stop.is_set():
                    msgs = downsample_preview(frame, settings, daemon.config.sensor_id, daemon.clock.now_ns())
                    for m in msgs:
                        await ws.send_bytes(m)
                delay = t_next - loop.time()
                if delay > 0:
                    try:
                        await asyncio.wait_for(stop.wait(), timeout=delay)
                    except TimeoutError:
                        pass
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            task.cancel()

    app.include_router(api)
    app.add_middleware(BodyLimit, limit=MAX_REQUEST_BYTES)
    if guard is not None:
        app.add_middleware(GuardMiddleware, guard=guard)  # outermost: sees every request head first
    return app
