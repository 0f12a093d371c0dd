"""The 3D viewer: a viser server on its own port and threads, the one object the studio talks to.

Scene (world frame, z up): floor grid, world axes, calibration markers, camera frusta at their calibrated
poses (with the sensors' latest preview images), per-sensor raw point clouds, and per body: the skinned mesh
(bones = ``T_world_joint``), the skeleton (bones as line segments + joint frames) and a fit-residual overlay.

:class:`ViewerServer` is a facade over three parts sharing one scene: the review room
(:mod:`app.viewer._review`: a processed take on a timeline, compare, clip export), the live channel
(:mod:`app.viewer._live`: the newest live pose, forwarded at no more than ``live_max_hz``) and the calibration
layer (:mod:`app.viewer._calibration`: frusta, markers, live preview clouds). viser's private API is used only
in :mod:`app.viewer._viser_adapter`. See ``docs/viewer.md``.
"""

from __future__ import annotations

import hmac
import logging
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from app.viewer._calibration import CalibrationLayer, CalibrationSource, DepthSource, PreviewSource
from app.viewer._context import SceneContext, ViewerStats
from app.viewer._live import LiveChannel
from app.viewer._panel import ViewerPanel
from app.viewer._review import ReviewInfo, ReviewRoom
from app.viewer._scene import RawClouds, Residuals, ReviewTake
from app.viewer._settings import ViewerSettings
from app.viewer._viser_adapter import client_request_headers, guard_handshakes, refuse_share_links, scene_node_names
from kinemesh_core.body_model import BodyModel
from kinemesh_core.typed import Array

log = logging.getLogger(__name__)

#: Headers the studio's proxy adds to every request it forwards to viser: the key that proves it is the proxy,
#: and the logged-in user's role.
PROXY_KEY_HEADER = "X-Kinemesh-Viewer-Key"
ROLE_HEADER = "X-Kinemesh-Role"


class ViewerServer:
    """The studio's 3D viewer.

    Parameters
    ----------
    host : interface to bind (always explicit: viser's own default is every interface).
    port : wanted port; viser silently takes the next free one when it is busy, so read :meth:`get_port`.
    settings : sizes and rates (:class:`ViewerSettings`).
    preview_source : optional ``sensor_id -> RGB image`` for the frusta (refreshed every ``preview_interval_s``).
    depth_source : optional ``sensor_id -> depth preview`` shown as live point clouds before a take is loaded.
    calibration_source : optional ``-> calibration.json`` of the rig, followed until a take is loaded.
    proxy_key : when given, viser answers only requests that carry it in ``X-Kinemesh-Viewer-Key`` (what the
        studio's authenticated proxy adds), HTTP and websocket alike, everything else gets 401; each browser's role
        is then the ``X-Kinemesh-Role`` its websocket opened with, and only ``operator`` and ``admin`` may make the
        server write files (the clip export). Without it (a standalone viewer on loopback) every browser may.
        The check is put in place right after viser starts listening, before this constructor returns (viser
        offers no hook before it binds).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8610,
        settings: ViewerSettings | None = None,
        *,
        preview_source: PreviewSource | None = None,
        depth_source: DepthSource | None = None,
        calibration_source: CalibrationSource | None = None,
        label: str = "Kinemesh viewer",
        proxy_key: str | None = None,
    ) -> None:
        import viser

        self.settings = settings or ViewerSettings()
        self.host = host
        self._proxy_key = proxy_key
        self.server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
        if proxy_key is not None:
            key = proxy_key.encode()

            def from_proxy(headers: Mapping[str, str]) -> bool:
                return hmac.compare_digest(headers.get(PROXY_KEY_HEADER, "").encode(), key)

            try:
                guard_handshakes(self.server, from_proxy, "the 3D viewer is reached through the studio: log in there")
            except RuntimeError:
                self.server.stop()
                raise
        # No public share links: viser's share button opens a tunnel through an outside server.
        refuse_share_links(self.server)
        sc = self.server.scene
        sc.set_up_direction("+z")
        sc.world_axes.visible = True
        sc.add_grid("/floor", width=8.0, height=8.0, cell_size=0.25, section_size=1.0, position=(2.0, 2.0, 0.0))
        self.gui = ViewerPanel(self.server.gui)
        self._ctx = SceneContext(self.server, self.settings, self.gui)
        self._calibration = CalibrationLayer(
            self._ctx, preview_source=preview_source, depth_source=depth_source, calibration_source=calibration_source
        )
        self._review = ReviewRoom(self._ctx, self._calibration, may_write=self.may_write)
        self._live = LiveChannel(self._ctx)
        for cb in (self.gui.mesh, self.gui.skeleton, self.gui.joints, self.gui.residuals, self.gui.quality):
            cb.on_update(lambda _: self.apply_layers(refresh=True))
        self._threads = [
            threading.Thread(target=self._review.run, name="viewer-play", daemon=True),
            threading.Thread(target=self._live.run, name="viewer-live", daemon=True),
            threading.Thread(target=self._preview_loop, name="viewer-previews", daemon=True),
        ]
        for t in self._threads:
            t.start()

    # ------------------------------------------------------------------ who is watching
    def client_role(self, client: Any) -> str:
        """The studio role of a connected browser (a viser ``ClientHandle``): what its websocket opened with
        through the studio's proxy, ``viewer`` when unknown; ``operator`` for every browser of an unguarded
        (standalone) viewer."""
        if self._proxy_key is None:
            return "operator"
        if client is None:
            return "viewer"
        headers = client_request_headers(self.server, int(client.client_id))
        role = (headers or {}).get(ROLE_HEADER, "viewer")
        return role if role in ("admin", "operator", "viewer") else "viewer"

    @property
    def proxy_key(self) -> str | None:
        """The key the studio's proxy sends in ``X-Kinemesh-Viewer-Key`` (None: an unguarded viewer)."""
        return self._proxy_key

    def may_write(self, client: Any) -> bool:
        """Whether this browser may make the server write files (operators and admins)."""
        return self.client_role(client) in ("admin", "operator")

    # ------------------------------------------------------------------ lifecycle
    def get_port(self) -> int:
        """The port viser actually bound (may differ from the one asked for)."""
        return int(self.server.get_port())

    def url(self, host: str | None = None) -> str:
        h = host or ("127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host)
        return f"http://{h}:{self.get_port()}/"

    def close(self) -> None:
        self._ctx.stop.set()
        self._live.event.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.server.stop()

    def __enter__(self) -> ViewerServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def stats(self) -> ViewerStats:
        return self._ctx.stats

    def apply_layers(self, refresh: bool = False) -> None:
        """Apply the panel's layer toggles to every body, the frusta and the markers (``refresh``: redraw)."""
        with self._ctx.lock:
            if self._live.body is not None:
                self.gui.show_layers(self._live.body, residuals=False)
            self._calibration.apply_layers()
            self._review.apply_layers(refresh=refresh)

    # ------------------------------------------------------------------ calibration layer
    @property
    def calibration(self) -> Any:
        """The calibration shown (a ``CalibrationResult``), or None."""
        return self._calibration.calibration

    def show_calibration(self, calibration: Any) -> None:
        """Frusta at each calibrated camera and the markers' estimated positions (``CalibrationResult``)."""
        self._calibration.show(calibration)

    def show_calibration_file(self, session_dir: str | Path) -> bool:
        """Show ``SESSION/calibration.json``; False (logged) when it is missing or does not load."""
        return self._calibration.show_file(session_dir)

    def _preview_loop(self) -> None:
        ctx = self._ctx
        while not ctx.stop.wait(self.settings.preview_interval_s):
            try:
                if self._review.review is None:
                    self._calibration.follow_rig()
                with ctx.lock:
                    self._calibration.show_live_clouds(in_review=self._review.review is not None)
            except Exception as exc:  # live monitoring is a nicety: log, never stop the viewer
                log.warning("viewer: live clouds: %s", exc)
            if not self._review.clouds.thumbnails:  # in review the frusta show the take's own depth frames
                self._calibration.show_previews()

    # ------------------------------------------------------------------ review room
    @property
    def review(self) -> ReviewTake | None:
        """The take in the review room, or None."""
        return self._review.review

    @property
    def compare(self) -> ReviewTake | None:
        """The second take shown beside or over it, or None."""
        return self._review.compare

    @property
    def clouds(self) -> RawClouds:
        """The review take's raw point clouds (empty before a take is loaded)."""
        return self._review.clouds

    @property
    def frame_index(self) -> int:
        return self._review.frame_index

    @property
    def playing(self) -> bool:
        return self._review.playing

    @property
    def last_residuals(self) -> Residuals | None:
        """The fit residuals last drawn (with the residual layer on), or None."""
        return self._review.last_residuals

    def load_take(
        self,
        session_dir: str | Path,
        take: str,
        model: BodyModel | None = None,
        *,
        clouds: RawClouds | None = None,
    ) -> ReviewInfo:
        """Load a processed take into the review room (``ValueError`` when it has no result).

        The raw clouds come from the session's recordings and calibration unless ``clouds`` is given.
        """
        return self._review.load_take(session_dir, take, model, clouds=clouds)

    def load_compare(self, session_dir: str | Path, take: str, model: BodyModel | None = None) -> None:
        """Overlay (or place beside) a second processed take, matched by time from each take's start."""
        self._review.load_compare(session_dir, take, model)

    def clear_compare(self) -> None:
        self._review.clear_compare()

    def set_frame(self, k: int) -> None:
        """Show output frame ``k`` of the loaded take (clipped to the take)."""
        self._review.set_frame(k)

    def step(self, delta: int) -> None:
        """Pause and move the cursor by ``delta`` frames."""
        self._review.step(delta)

    def set_playing(self, playing: bool) -> None:
        self._review.set_playing(playing)

    def export_clip(self, start: int, end: int, path: str | Path | None = None) -> tuple[bytes, Path]:
        """Record frames ``start..end`` of the loaded take as a self-contained ``.viser`` file.

        The scene as it is (cameras, markers, clouds, bodies) is the file's first state; each frame's updates
        follow at the take's rate. Written to ``SESSION/exports/<take>/<take>-clip-<start>-<end>.viser``
        unless ``path`` is given; returns (bytes, path).
        """
        return self._review.export_clip(start, end, path)

    # ------------------------------------------------------------------ live channel
    def start_live(self, model: BodyModel, betas: Array | None = None) -> None:
        """Prepare the live body (one subject) before :meth:`push_live`."""
        self._live.start(model, betas)

    def push_live(
        self,
        poses: Array,
        transl: Array,
        *,
        offsets: Array | None = None,
        clouds: dict[str, Array] | None = None,
        t_master_ns: int | None = None,
    ) -> None:
        """Offer the newest live pose (J, 3) + (3,); never blocks, never queues.

        ``offsets`` (V,) update the mesh's deformation at most ``mesh_update_hz``; ``clouds`` maps sensor ids
        to (n, 3) world points (subsampled to ``points_per_cloud``). A frame not yet forwarded when the next
        arrives is replaced (counted in ``stats.live_replaced``).
        """
        self._live.push(poses, transl, offsets=offsets, clouds=clouds, t_master_ns=t_master_ns)

    def stop_live(self) -> None:
        self._live.stop()

    # ------------------------------------------------------------------ introspection (tests, benchmarks)
    def body_bone_state(self, which: str = "review") -> tuple[Array, Array]:
        """Server-side bones (wxyz, positions) of the ``review``, ``compare`` or ``live`` body."""
        with self._ctx.lock:
            layer = {"review": self._review.body, "compare": self._review.compare_body, "live": self._live.body}[which]
            if layer is None:
                raise ValueError(f"no {which} body in the scene")
            return layer.bone_state()

    def scene_node_names(self) -> list[str]:
        """Names of the scene nodes the server currently holds (what a new browser receives)."""
        return scene_node_names(self.server)

    def client_count(self) -> int:
        return len(self.server.get_clients())
