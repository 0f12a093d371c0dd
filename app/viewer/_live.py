"""The live channel: the body the studio's live tracker streams during a take.

:meth:`LiveChannel.push` keeps only the newest pose; :meth:`LiveChannel.run` (the viewer's live thread)
forwards it at no more than ``live_max_hz``. Slow browsers never queue frames: viser coalesces each bone's
pending update by key, so a client that falls behind receives the newest pose, not a backlog.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from app.viewer._body import BodyLayer
from app.viewer._context import SceneContext
from app.viewer._scene import bone_transforms, rest_offset_vertices, sensor_color, skinned_body, subsample
from kinemesh_core.body_model import BodyModel
from kinemesh_core.typed import Array

LIVE_COLOR = (120, 210, 140)


@dataclass(frozen=True)
class LiveFrame:
    """The newest live pose waiting to be sent."""

    poses: Array
    transl: Array
    offsets: Array | None
    clouds: dict[str, Array] | None
    t_master_ns: int | None


class LiveChannel:
    """One live subject: its body layer, the newest frame not yet sent, the sender's pacing."""

    def __init__(self, ctx: SceneContext) -> None:
        self.ctx = ctx
        self.body: BodyLayer | None = None
        self.model: BodyModel | None = None
        self.betas: Array | None = None
        self.slot: LiveFrame | None = None
        self.event = threading.Event()
        self._last_offsets_sent = 0.0

    def start(self, model: BodyModel, betas: Array | None = None) -> None:
        """Prepare the live body (one subject) before :meth:`push`."""
        with self.ctx.lock:
            if self.body is not None:
                self.body.remove()
            b = None if betas is None else np.asarray(betas, dtype=np.float64)
            self.model = model
            self.betas = b
            self.body = BodyLayer(self.ctx.server, "/live", skinned_body(model, b), LIVE_COLOR)
            self.ctx.panel.show_layers(self.body, residuals=False)

    def stop(self) -> None:
        with self.ctx.lock:
            if self.body is not None:
                self.body.remove()
            self.body = None
            self.slot = None

    def push(
        self,
        poses: Array,
        transl: Array,
        *,
        offsets: Array | None = None,
        clouds: dict[str, Array] | None = None,
        t_master_ns: int | None = None,
    ) -> None:
        """Offer the newest live pose (J, 3) + (3,); never blocks, never queues (see ``ViewerServer.push_live``)."""
        model = self.model
        if model is None:
            raise ValueError("call start_live(model, betas) before push_live")
        p = np.asarray(poses, dtype=np.float64)
        t = np.asarray(transl, dtype=np.float64)
        if p.shape != (model.n_joints, 3) or t.shape != (3,):
            raise ValueError(f"push_live needs poses ({model.n_joints}, 3) and transl (3,), got {p.shape}, {t.shape}")
        off = None if offsets is None else np.asarray(offsets, dtype=np.float64)
        if off is not None and off.shape != (model.n_vertices,):
            raise ValueError(f"offsets must be ({model.n_vertices},), got {off.shape}")
        stats = self.ctx.stats
        with self.ctx.lock:
            if self.slot is not None:
                stats.live_replaced += 1
            self.slot = LiveFrame(p, t, off, clouds, t_master_ns)
            stats.live_pushed += 1
        self.event.set()

    def run(self) -> None:
        """The sender thread: the newest frame, at most ``live_max_hz``, until the viewer stops."""
        stop = self.ctx.stop
        last = 0.0
        while not stop.is_set():
            self.event.wait(0.1)
            self.event.clear()
            wait = 1.0 / self.ctx.settings.live_max_hz - (time.monotonic() - last)
            if wait > 0:
                stop.wait(wait)
            taken = self._take()
            if taken is None:
                continue
            last = time.monotonic()
            self._send(*taken)

    def send_pending(self) -> bool:
        """Send the waiting frame now, if there is one and a live body; True when one was sent."""
        taken = self._take()
        if taken is not None:
            self._send(*taken)
        return taken is not None

    def _take(self) -> tuple[BodyLayer, BodyModel, LiveFrame] | None:
        with self.ctx.lock:
            slot, self.slot = self.slot, None
            body, model = self.body, self.model
        if slot is None or body is None or model is None:
            return None
        return body, model, slot

    def _send(self, body: BodyLayer, model: BodyModel, frame: LiveFrame) -> None:
        ctx = self.ctx
        settings = ctx.settings
        t_start = time.perf_counter()
        G = bone_transforms(model, self.betas, frame.poses[None], frame.transl[None])[0]
        with ctx.lock, ctx.server.atomic():
            body.show(G)
            now = time.monotonic()
            if frame.offsets is not None and now - self._last_offsets_sent >= 1.0 / settings.mesh_update_hz:
                self._last_offsets_sent = now
                body.set_rest_vertices(rest_offset_vertices(model, self.betas, frame.offsets).astype(np.float32))
                ctx.stats.mesh_vertex_updates += 1
            for sid, pts in (frame.clouds or {}).items():
                h = ctx.clouds.get(sid)
                if h is None:
                    h = ctx.clouds[sid] = ctx.server.scene.add_point_cloud(
                        f"/clouds/{sid}",
                        np.zeros((1, 3), dtype=np.float32),
                        sensor_color(len(ctx.clouds)),
                        point_size=0.008,
                        precision="float32",
                    )
                sub = subsample(np.asarray(pts), settings.points_per_cloud)
                h.points = sub if sub.shape[0] else np.zeros((1, 3), dtype=np.float32)
        ctx.server.flush()
        ctx.stats.live_sent += 1
        ctx.stats.live_send_s += time.perf_counter() - t_start
