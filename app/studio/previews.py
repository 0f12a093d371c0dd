"""Low-rate previews relayed from the daemons to the console.

One asyncio task per sensor subscribes to the daemon's preview WebSocket (rate and size chosen here),
keeps only the latest image per channel (a slow browser never makes frames queue up) and reconnects
with backoff when the daemon goes away. Images are turned into PNG/JPEG only when a browser asks.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import time
from dataclasses import dataclass

import numpy as np

from app.master.rig import DaemonEndpoint
from app.master.sensors import cancel_all
from app.protocol import (
    API_PREFIX,
    PROTOCOL_HEADER,
    PROTOCOL_VERSION,
    PreviewSettings,
    PreviewSubscribe,
    decode_preview,
)

log = logging.getLogger(__name__)


@dataclass
class PreviewImage:
    channel: str
    width: int
    height: int
    encoding: str
    payload: bytes
    frame_index: int
    received_mono_ns: int  # time.monotonic_ns() at receipt (latency)
    t_sensor_ns: int = 0  # capture time on the sensor's clock (the live tracker maps it to master time)
    full_width: int = 0  # the full frame's size (a preview is every step-th pixel of it)
    full_height: int = 0
    received_ns: int = 0  # master wall clock (time.time_ns) at receipt
    seq: int = 0  # 1, 2, ... per sensor and channel as received (a gap = previews replaced before a reader came)


def to_image_bytes(img: PreviewImage) -> tuple[bytes, str]:
    """(bytes, media type): JPEG colour passes through, depth/IR become 8-bit PNG (depth colour-mapped)."""
    if img.encoding == "jpeg":
        return img.payload, "image/jpeg"
    from PIL import Image

    if img.encoding == "u16le":
        a = np.frombuffer(img.payload, dtype="<u2").reshape(img.height, img.width).astype(np.float64)
        valid = a > 0
        # 0.5-4.5 m mapped to bright-near/dark-far; invalid pixels black.
        g = np.where(valid, np.clip(255.0 * (4500.0 - a) / 4000.0, 20, 255), 0).astype(np.uint8)
        rgb = np.stack([g, (g * 0.85).astype(np.uint8), (255 - g) * valid], axis=-1).astype(np.uint8)
        im = Image.fromarray(rgb, "RGB")
    else:
        a8 = np.frombuffer(img.payload, dtype=np.uint8).reshape(img.height, img.width)
        im = Image.fromarray(a8, "L")
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return buf.getvalue(), "image/png"


class PreviewRelay:
    def __init__(self, endpoints: tuple[DaemonEndpoint, ...], settings: PreviewSettings | None = None) -> None:
        self.endpoints = {ep.sensor_id: ep for ep in endpoints}
        self.settings = settings or PreviewSettings(rate_hz=2.0, max_width=160, channels=("depth", "ir"))
        self.latest: dict[tuple[str, str], PreviewImage] = {}
        self._seq: dict[tuple[str, str], int] = {}
        self._tasks: list[asyncio.Task[None]] = []

    def start(self) -> None:
        for ep in self.endpoints.values():
            self._tasks.append(asyncio.create_task(self._follow(ep), name=f"preview-{ep.sensor_id}"))

    async def close(self) -> None:
        await cancel_all(self._tasks)

    def set_settings(self, settings: PreviewSettings) -> None:
        """Change rate/size/channels (the live tracker raises them during a take): the links resubscribe."""
        if settings == self.settings:
            return
        self.settings = settings
        if self._tasks:
            for t in self._tasks:
                t.cancel()
            self._tasks.clear()
            self.start()

    def get(self, sensor_id: str, channel: str) -> PreviewImage | None:
        return self.latest.get((sensor_id, channel))

    async def _follow(self, ep: DaemonEndpoint) -> None:
        import websockets

        url = f"ws://{ep.host}:{ep.port}{API_PREFIX}/preview"
        headers = {"Authorization": f"Bearer {ep.token}", PROTOCOL_HEADER: str(PROTOCOL_VERSION)}
        backoff = 0.5
        while True:
            try:
                async with websockets.connect(
                    url, additional_headers=headers, max_size=4 << 20, open_timeout=3, compression=None
                ) as ws:
                    sub = PreviewSubscribe(protocol_version=PROTOCOL_VERSION, settings=self.settings)
                    await ws.send(json.dumps(sub.model_dump(mode="json")))
                    backoff = 0.5
                    async for msg in ws:
                        if isinstance(msg, str):
                            log.warning("preview of %s: %s", ep.sensor_id, msg[:200])
                            continue
                        try:
                            head, payload = decode_preview(msg)
                        except ValueError as exc:
                            log.warning("bad preview from %s: %s", ep.sensor_id, exc)
                            continue
                        key = (ep.sensor_id, head.channel)
                        self._seq[key] = self._seq.get(key, 0) + 1
                        self.latest[key] = PreviewImage(
                            head.channel,
                            head.width,
                            head.height,
                            head.encoding,
                            payload,
                            head.frame_index,
                            time.monotonic_ns(),
                            head.t_sensor_ns,
                            head.full_width,
                            head.full_height,
                            time.time_ns(),
                            self._seq[key],
                        )
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # daemon offline, restarting, refusing: retry with backoff
                log.debug("preview link to %s: %s", ep.sensor_id, exc)
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2.0, 8.0)
