"""The viewer's routes: where the 3D viewer is, and loading a take into its review room; and the sources the
studio gives the viewer (preview images, depth previews, the rig's calibration).

``app.state.viewer`` holds the running :class:`~app.viewer.ViewerServer` (``None`` when the studio runs without
one). The browser embeds the viewer's own page in an iframe with ``?websocket=ws://HOST:PORT``: the 3D data
goes straight from viser to the browser, never through the studio's server.
"""

from __future__ import annotations

import asyncio
import io
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, Request
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from app.studio.deps import MAX_ID, RowId, StoreDep, ViewerDep
from app.viewer import CalibrationSource, DepthSource, PreviewSource, ViewerServer

router = APIRouter(prefix="/api/v1", tags=["viewer"])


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
    # The browser reaches the viewer on the host it used for the studio, at the port viser actually bound.
    host = request.url.hostname or "127.0.0.1"
    port = viewer.get_port()
    ws = f"ws://{host}:{port}"
    return {"url": f"http://{host}:{port}/", "websocket": ws, "embed_url": f"http://{host}:{port}/?websocket={ws}"}


@router.get("/viewer")
async def viewer_info(request: Request, user: ViewerDep) -> dict[str, Any]:
    v = _viewer(request)
    rt = v.review
    review = None if rt is None else {"take": rt.take, "n_frames": rt.n_frames, "rate_hz": rt.rate_hz}
    return {**_urls(request, v), "port": v.get_port(), "clients": v.client_count(), "review": review}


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
