"""The calibration layer: camera frusta at their calibrated poses, the floor markers, the sensors' previews.

Before a take is loaded it follows the rig's current calibration and shows each sensor's latest depth preview
as a point cloud at its calibrated pose (live monitoring) and its latest image on the frustum; in review the
frusta show the take's own depth frames at the cursor instead.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.viewer._context import SceneContext
from app.viewer._scene import RawClouds, bone_wxyz_positions, sensor_color, subsample

log = logging.getLogger(__name__)

#: sensor id -> RGB uint8 image (H, W, 3) or None; called from the viewer's preview thread.
PreviewSource = Callable[[str], "NDArray[np.uint8] | None"]
#: sensor id -> the latest depth preview (h, w) uint16 mm, every ``step``-th pixel of the full frame, or None.
DepthSource = Callable[[str], "NDArray[np.uint16] | None"]
#: -> the rig's current ``calibration.json`` (or None): the live view uses it until a take is loaded.
CalibrationSource = Callable[[], "Path | None"]


class CalibrationLayer:
    """Frusta, markers and live preview clouds of one viewer."""

    def __init__(
        self,
        ctx: SceneContext,
        *,
        preview_source: PreviewSource | None = None,
        depth_source: DepthSource | None = None,
        calibration_source: CalibrationSource | None = None,
    ) -> None:
        self.ctx = ctx
        self.preview_source = preview_source
        self.depth_source = depth_source
        self.calibration_source = calibration_source
        self.calibration: Any = None
        self._rig: Any = None  # kinemesh_core.processing.CalibratedRig of ``calibration`` (None: none calibrated)
        self.frusta: dict[str, Any] = {}
        self.live_clouds: dict[str, Any] = {}
        self.markers: Any = None
        self._calibration_key: tuple[str, float] | None = None
        panel = ctx.panel
        panel.frusta.on_update(lambda _: self.apply_layers())
        panel.markers.on_update(lambda _: self.apply_layers())

    def show(self, calibration: Any) -> None:
        """Frusta at each calibrated camera and the markers' estimated positions (``CalibrationResult``)."""
        server = self.ctx.server
        from kinemesh_core.observations import ObservationOptions
        from kinemesh_core.processing import CalibratedRig, ProcessingError

        with self.ctx.lock:
            self.calibration = calibration
            try:
                self._rig = CalibratedRig.from_calibration(
                    calibration, options=ObservationOptions(compute_normals=False)
                )
            except ProcessingError:
                self._rig = None
            for h in self.frusta.values():
                h.remove()
            self.frusta.clear()
            for i, cam in enumerate(calibration.cameras):
                if cam.T_world_camera is None:
                    continue
                K = cam.intrinsics
                T = np.asarray(cam.T_world_camera, dtype=np.float64)
                wxyz, pos = bone_wxyz_positions(T[None])
                fov = 2.0 * np.arctan2(K.height / 2.0, K.fy)
                self.frusta[cam.sensor_id] = server.scene.add_camera_frustum(
                    f"/cameras/{cam.sensor_id}",
                    fov=float(fov),
                    aspect=float(K.width / K.height),
                    scale=0.2,
                    thickness=0.008,
                    color=sensor_color(i),
                    wxyz=wxyz[0],
                    position=pos[0],
                )
                server.scene.add_label(f"/cameras/{cam.sensor_id}/label", cam.sensor_id)
            if self.markers is not None:
                self.markers.remove()
            pts = np.array([m.position_world for m in calibration.markers], dtype=np.float32).reshape(-1, 3)
            if pts.shape[0] == 0 and calibration.grid is not None:
                pts = np.asarray(calibration.grid.all_points_world(), dtype=np.float32).reshape(-1, 3)
            self.markers = server.scene.add_point_cloud(
                "/markers", pts, (20, 20, 20), point_size=0.05, point_shape="circle", precision="float32"
            )
            self.apply_layers()

    def show_file(self, session_dir: str | Path) -> bool:
        """Show ``SESSION/calibration.json``; False (logged) when the session has none or it does not load."""
        from kinemesh_core.calibration import load_calibration

        try:
            cal = load_calibration(Path(session_dir) / "calibration.json")
        except ValueError as exc:
            log.info("viewer: %s", exc)
            return False
        self.show(cal)
        return True

    def apply_layers(self) -> None:
        panel = self.ctx.panel
        with self.ctx.lock:
            for h in self.frusta.values():
                h.visible = bool(panel.frusta.value)
            if self.markers is not None:
                self.markers.visible = bool(panel.markers.value)

    def show_thumbnails(self, clouds: RawClouds, t_ns: int) -> None:
        """The raw depth frame at ``t_ns`` on each camera's frustum (the review's "preview image")."""
        for sid, h in self.frusta.items():
            img = clouds.nearest_thumbnail(sid, t_ns, int(1e9 / 15))
            if img is not None:
                h.image = img

    def follow_rig(self) -> None:
        """Show the rig's current calibration (reloaded when the file changes); called only outside review."""
        if self.calibration_source is None:
            return
        path = self.calibration_source()
        if path is None or not path.is_file():
            return
        key = (str(path), path.stat().st_mtime)
        if key != self._calibration_key:
            self._calibration_key = key
            self.show_file(path.parent)

    def show_live_clouds(self, *, in_review: bool) -> None:
        """The sensors' latest depth previews as point clouds at the calibrated poses (hidden in review)."""
        src, cal, rig = self.depth_source, self.calibration, self._rig
        on = bool(self.ctx.panel.live_clouds.value) and not in_review
        if src is None or cal is None or rig is None or not on:
            for h in self.live_clouds.values():
                h.visible = False
            return
        n = self.ctx.settings.points_per_cloud
        for i, cam in enumerate(cal.cameras):
            if cam.T_world_camera is None:
                continue
            depth = src(cam.sensor_id)
            if depth is None:
                continue
            obs = rig.observe(cam.sensor_id, np.asarray(depth), 0)
            pts = subsample(obs.points_world if obs is not None else np.zeros((0, 3)), n)
            if pts.shape[0] == 0:
                pts = np.zeros((1, 3), dtype=np.float32)
            h = self.live_clouds.get(cam.sensor_id)
            if h is None:
                h = self.live_clouds[cam.sensor_id] = self.ctx.server.scene.add_point_cloud(
                    f"/live_clouds/{cam.sensor_id}", pts, sensor_color(i), point_size=0.015, precision="float32"
                )
            else:
                h.points = pts
                h.visible = True

    def show_previews(self) -> None:
        """Each frustum's latest preview image from ``preview_source`` (a failing source is logged, skipped)."""
        src = self.preview_source
        if src is None:
            return
        for sid, h in list(self.frusta.items()):
            try:
                img = src(sid)
            except Exception as exc:  # a preview is a nicety: never let it stop the viewer
                log.debug("preview of %s: %s", sid, exc)
                continue
            if img is not None:
                with contextlib.suppress(Exception):
                    h.image = img
