"""The 3D viewer: a viser server on its own port and thread (the only module of the app that imports viser).

Scene (world frame, z up): floor grid, world axes, calibration markers, camera frusta at their calibrated
poses (with the sensors' latest preview images), per-sensor raw point clouds, and per body: the skinned mesh
(bones = ``T_world_joint``), the skeleton (bones as line segments + joint frames) and a fit-residual overlay.

Review room: a processed take with a timeline (play/pause, frame slider, speed, frame step, loop range),
layer toggles, the raw clouds nearest the cursor, joint-angle curves following the cursor, a second take to
compare (overlaid or side by side) and a clip export as a self-contained ``.viser`` recording.

Live: :meth:`ViewerServer.push_live` keeps only the newest pose; a sender thread forwards it at no more than
``live_max_hz``. Slow browsers never queue frames: viser coalesces each bone's pending update by key, so a
client that falls behind receives the newest pose, not a backlog (``docs/viewer.md``).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.viewer._scene import (
    PLOTTED_ANGLES,
    RawClouds,
    ReviewTake,
    SkinnedBody,
    bone_transforms,
    bone_wxyz_positions,
    load_raw_clouds,
    load_review_take,
    quality_color,
    rest_offset_vertices,
    sensor_color,
    skeleton_segments,
    skinned_body,
    subsample,
    vertex_residuals,
)
from app.viewer._settings import ViewerSettings
from kinemesh_core.body_model import BodyModel

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
#: sensor id -> RGB uint8 image (H, W, 3) or None; called from the viewer's preview thread.
PreviewSource = Callable[[str], "NDArray[np.uint8] | None"]
#: sensor id -> the latest depth preview (h, w) uint16 mm, every ``step``-th pixel of the full frame, or None.
DepthSource = Callable[[str], "NDArray[np.uint16] | None"]
#: -> the rig's current ``calibration.json`` (or None): the live view uses it until a take is loaded.
CalibrationSource = Callable[[], "Path | None"]

BODY_COLOR = (90, 170, 230)
COMPARE_COLOR = (240, 160, 60)
LIVE_COLOR = (120, 210, 140)
SIDE_BY_SIDE_OFFSET_M = (0.0, 1.2, 0.0)


@dataclass(frozen=True)
class ReviewInfo:
    """What :meth:`ViewerServer.load_take` loaded."""

    take: str
    n_frames: int
    rate_hz: float
    sensors: tuple[str, ...]
    clouds_reason: str


@dataclass(frozen=True)
class _LiveFrame:
    poses: Array
    transl: Array
    offsets: Array | None
    clouds: dict[str, Array] | None
    t_master_ns: int | None


@dataclass
class ViewerStats:
    """Counters for tests and benchmarks."""

    frames_shown: int = 0
    live_pushed: int = 0
    live_sent: int = 0
    live_replaced: int = 0
    mesh_vertex_updates: int = 0
    live_send_s: float = 0.0
    """Wall time spent preparing and queueing live frames (server-side cost; divide by ``live_sent``)."""


class _BodyLayer:
    """One body in the scene: skinned mesh, skeleton segments, joint frames, residual overlay."""

    def __init__(self, server: Any, root: str, body: SkinnedBody, color: tuple[int, int, int]) -> None:
        self.server = server
        self.root = root
        self.body = body
        self.color = color
        J = body.n_bones
        self.frame = server.scene.add_frame(root, show_axes=False)
        self.mesh = server.scene.add_mesh_skinned(
            f"{root}/mesh",
            body.rest_vertices,
            body.faces,
            bone_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (J, 1)),
            bone_positions=body.rest_bone_positions,
            skin_weights=body.skin_weights,
            color=color,
        )
        segs = skeleton_segments(body.rest_bone_positions, body.parents)
        self.skeleton = server.scene.add_line_segments(f"{root}/skeleton", segs, (30, 30, 30), thickness=0.012)
        self.joint_frames = server.scene.add_batched_axes(
            f"{root}/joints",
            np.tile([1.0, 0.0, 0.0, 0.0], (J, 1)),
            body.rest_bone_positions,
            axes_length=0.07,
            axes_radius=0.006,
        )
        self.residuals = server.scene.add_point_cloud(
            f"{root}/residuals",
            np.zeros((1, 3), dtype=np.float32),
            (150, 150, 150),
            point_size=0.012,
            precision="float32",
            visible=False,
        )
        self.T_world_joint: Array | None = None

    def show(self, T_world_joint: Array) -> None:
        """Move the bones, skeleton and joint frames to one frame's ``T_world_joint`` (J, 4, 4).

        Hidden parts are not sent (a skeleton-only view costs no bone messages); they catch up when shown.
        """
        self.T_world_joint = np.asarray(T_world_joint, dtype=np.float64).copy()
        wxyz, pos = bone_wxyz_positions(self.T_world_joint)
        if self.mesh.visible:
            self._set_bones(wxyz, pos)
        if self.skeleton.visible:
            self.skeleton.points = skeleton_segments(pos, self.body.parents)
        if self.joint_frames.visible:
            self.joint_frames.batched_wxyzs = wxyz
            self.joint_frames.batched_positions = pos

    def _set_bones(self, wxyz: Array, pos: Array) -> None:
        """All bones at once: one vectorised change test instead of viser's per-setter ``np.allclose``.

        Same messages and server-side state as ``bone.wxyz = …; bone.position = …`` (falls back to those
        setters if viser's internals differ); about half the server CPU per frame for 24 bones.
        """
        bones = self.mesh.bones
        try:
            from viser import _messages

            queue = self.mesh._impl.api._queue_scene_message
            cur_q = np.stack([b._impl.wxyz for b in bones])
            cur_p = np.stack([b._impl.position for b in bones])
        except (AttributeError, ImportError):  # pragma: no cover - other viser versions
            for i, bone in enumerate(bones):
                bone.wxyz = wxyz[i]
                bone.position = pos[i]
            return
        name = self.mesh.name
        dq = ~np.isclose(wxyz, cur_q).all(axis=1)
        dp = ~np.isclose(pos, cur_p).all(axis=1)
        for iq in np.flatnonzero(dq).tolist():
            q = tuple(float(x) for x in wxyz[iq])
            bones[iq]._impl.wxyz[:] = q
            queue(_messages.SetBoneOrientationMessage(name, iq, q))  # type: ignore[arg-type]
        for ip in np.flatnonzero(dp).tolist():
            t = tuple(float(x) for x in pos[ip])
            bones[ip]._impl.position[:] = t
            queue(_messages.SetBonePositionMessage(name, ip, t))  # type: ignore[arg-type]

    def set_rest_vertices(self, vertices: NDArray[np.float32]) -> None:
        self.mesh.vertices = np.asarray(vertices, dtype=np.float32)

    def bone_state(self) -> tuple[Array, Array]:
        """Server-side bone orientations (J, 4) wxyz and positions (J, 3), as last sent to browsers."""
        return (
            np.stack([np.asarray(b.wxyz, dtype=np.float64) for b in self.mesh.bones]),
            np.stack([np.asarray(b.position, dtype=np.float64) for b in self.mesh.bones]),
        )

    def set_visible(self, *, mesh: bool, skeleton: bool, joints: bool, residuals: bool) -> None:
        shown_more = (
            (mesh and not self.mesh.visible)
            or (skeleton and not self.skeleton.visible)
            or (joints and not self.joint_frames.visible)
        )
        self.mesh.visible = mesh
        self.skeleton.visible = skeleton
        self.joint_frames.visible = joints
        self.residuals.visible = residuals
        if shown_more and self.T_world_joint is not None:
            self.show(self.T_world_joint)

    def remove(self) -> None:
        for h in (self.mesh, self.skeleton, self.joint_frames, self.residuals, self.frame):
            with contextlib.suppress(Exception):
                h.remove()


class ViewerServer:
    """The studio's 3D viewer.

    Parameters
    ----------
    host : interface to bind (always explicit: viser's own default is every interface).
    port : wanted port; viser silently takes the next free one when it is busy, so read :meth:`get_port`.
    settings : sizes and rates (:class:`ViewerSettings`).
    preview_source : optional ``sensor_id -> RGB image`` for the frusta (refreshed every ``preview_interval_s``).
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
    ) -> None:
        import viser

        self.settings = settings or ViewerSettings()
        self.host = host
        self.server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.stats = ViewerStats()
        self.preview_source = preview_source
        self.depth_source = depth_source
        self.calibration_source = calibration_source
        self.calibration: Any = None
        self._calibration_key: tuple[str, float] | None = None
        self._live_cloud_handles: dict[str, Any] = {}
        self.review: ReviewTake | None = None
        self.compare: ReviewTake | None = None
        self.clouds = RawClouds()
        self.frame_index = 0
        self.playing = False
        self._body: _BodyLayer | None = None
        self._compare_body: _BodyLayer | None = None
        self._live_body: _BodyLayer | None = None
        self._live_model: BodyModel | None = None
        self._live_betas: Array | None = None
        self._live_slot: _LiveFrame | None = None
        self._live_event = threading.Event()
        self._last_offsets_sent = 0.0
        self._last_residual_s = 0.0
        self._last_plot_s = 0.0
        self._cloud_handles: dict[str, Any] = {}
        self._frusta: dict[str, Any] = {}
        self._plots: list[tuple[Any, tuple[int, ...]]] = []
        self._marker_handle: Any = None

        # No public share links: viser's share button opens a tunnel through an outside server. Hide it and
        # refuse the request message too, so a crafted client cannot publish the studio's scene.
        self.server.gui.configure_theme(show_share_button=False)
        from viser import _messages

        for msg in (_messages.ShareUrlRequest, _messages.ShareUrlDisconnect):
            with contextlib.suppress(AssertionError, KeyError, AttributeError):
                self.server._websock_server.unregister_handler(msg)
        sc = self.server.scene
        sc.set_up_direction("+z")
        sc.world_axes.visible = True
        sc.add_grid("/floor", width=8.0, height=8.0, cell_size=0.25, section_size=1.0, position=(2.0, 2.0, 0.0))
        self._build_gui()
        self._threads = [
            threading.Thread(target=self._play_loop, name="viewer-play", daemon=True),
            threading.Thread(target=self._live_loop, name="viewer-live", daemon=True),
            threading.Thread(target=self._preview_loop, name="viewer-previews", daemon=True),
        ]
        for t in self._threads:
            t.start()

    # ------------------------------------------------------------------ lifecycle
    def get_port(self) -> int:
        """The port viser actually bound (may differ from the one asked for)."""
        return int(self.server.get_port())

    def url(self, host: str | None = None) -> str:
        h = host or ("127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host)
        return f"http://{h}:{self.get_port()}/"

    def close(self) -> None:
        self._stop.set()
        self._live_event.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.server.stop()

    def __enter__(self) -> ViewerServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        self.gui_status = gui.add_markdown("**Kinemesh viewer** — no take loaded")
        with gui.add_folder("Timeline"):
            self.gui_frame = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0, disabled=True)
            self.gui_play = gui.add_button("Play / pause", icon=None)
            self.gui_prev = gui.add_button("◀ Frame")
            self.gui_next = gui.add_button("Frame ▶")
            self.gui_speed = gui.add_dropdown("Speed", ("0.25", "0.5", "1", "2"), initial_value="1")
            self.gui_loop = gui.add_checkbox("Loop", True)
            self.gui_range = gui.add_multi_slider("Loop range", min=0, max=1, step=1, initial_value=(0, 1))
            self.gui_time = gui.add_markdown("t = 0.000 s")
        with gui.add_folder("Layers"):
            self.gui_mesh = gui.add_checkbox("Body mesh", True)
            self.gui_skeleton = gui.add_checkbox("Skeleton", True)
            self.gui_joints = gui.add_checkbox("Joint frames", False)
            self.gui_quality = gui.add_checkbox("Tint by fit quality", True)
            self.gui_residuals = gui.add_checkbox("Fit residuals (per vertex)", False)
            self.gui_frusta = gui.add_checkbox("Cameras", True)
            self.gui_markers = gui.add_checkbox("Floor markers", True)
            self.gui_live_clouds = gui.add_checkbox("Live sensor clouds (previews)", True)
            self.gui_clouds_folder = gui.add_folder("Point clouds")
        with gui.add_folder("Compare"):
            self.gui_compare = gui.add_dropdown("Second take", ("none",), initial_value="none")
            self.gui_compare_mode = gui.add_dropdown("Placement", ("overlay", "side by side"), initial_value="overlay")
        self.gui_plots_folder = gui.add_folder("Joint angles")
        with gui.add_folder("Export"):
            self.gui_export = gui.add_button("Export loop range (.viser)")

        @self.gui_frame.on_update
        def _(_: Any) -> None:
            if int(self.gui_frame.value) != self.frame_index:
                self.set_frame(int(self.gui_frame.value))

        @self.gui_play.on_click
        def _(_: Any) -> None:
            self.set_playing(not self.playing)

        @self.gui_prev.on_click
        def _(_: Any) -> None:
            self.step(-1)

        @self.gui_next.on_click
        def _(_: Any) -> None:
            self.step(1)

        for cb in (self.gui_mesh, self.gui_skeleton, self.gui_joints, self.gui_residuals, self.gui_quality):
            cb.on_update(lambda _: self._apply_layers(refresh=True))
        self.gui_frusta.on_update(lambda _: self._apply_layers())
        self.gui_markers.on_update(lambda _: self._apply_layers())

        @self.gui_compare.on_update
        def _(_: Any) -> None:
            choice = str(self.gui_compare.value)
            if self.review is None:
                return
            if choice == "none":
                self.clear_compare()
            else:
                self.load_compare(self.review.session_dir, choice)

        self.gui_compare_mode.on_update(lambda _: self._place_compare())

        @self.gui_export.on_click
        def _(event: Any) -> None:
            a, b = (int(x) for x in self.gui_range.value)
            try:
                data, path = self.export_clip(a, b)
            except ValueError as exc:
                self.gui_status.content = f"**Export failed:** {exc}"
                return
            self.gui_status.content = f"Clip frames {a}–{b} saved to `{path}` ({len(data) / 1e6:.1f} MB)"
            if event.client is not None:
                event.client.send_file_download(path.name, data)

    # ------------------------------------------------------------------ calibration scene
    def show_calibration(self, calibration: Any) -> None:
        """Frusta at each calibrated camera and the markers' estimated positions (``CalibrationResult``)."""
        with self._lock:
            self.calibration = calibration
            for h in self._frusta.values():
                h.remove()
            self._frusta.clear()
            for i, cam in enumerate(calibration.cameras):
                if cam.T_world_camera is None:
                    continue
                K = cam.intrinsics
                T = np.asarray(cam.T_world_camera, dtype=np.float64)
                wxyz, pos = bone_wxyz_positions(T[None])
                fov = 2.0 * np.arctan2(K.height / 2.0, K.fy)
                self._frusta[cam.sensor_id] = self.server.scene.add_camera_frustum(
                    f"/cameras/{cam.sensor_id}",
                    fov=float(fov),
                    aspect=float(K.width / K.height),
                    scale=0.2,
                    thickness=0.008,
                    color=sensor_color(i),
                    wxyz=wxyz[0],
                    position=pos[0],
                )
                self.server.scene.add_label(f"/cameras/{cam.sensor_id}/label", cam.sensor_id)
            if self._marker_handle is not None:
                self._marker_handle.remove()
            pts = np.array([m.position_world for m in calibration.markers], dtype=np.float32).reshape(-1, 3)
            if pts.shape[0] == 0:
                pts = np.asarray(calibration.grid.all_points_world(), dtype=np.float32).reshape(-1, 3)
            self._marker_handle = self.server.scene.add_point_cloud(
                "/markers", pts, (20, 20, 20), point_size=0.05, point_shape="circle", precision="float32"
            )
            self._apply_layers()

    def show_calibration_file(self, session_dir: str | Path) -> bool:
        from kinemesh_core.calibration import load_calibration

        try:
            cal = load_calibration(Path(session_dir) / "calibration.json")
        except ValueError as exc:
            log.info("viewer: %s", exc)
            return False
        self.show_calibration(cal)
        return True

    def _follow_rig_calibration(self) -> None:
        """Before any take is loaded, show the rig's current calibration (reloaded when the file changes)."""
        if self.calibration_source is None or self.review is not None:
            return
        path = self.calibration_source()
        if path is None or not path.is_file():
            return
        key = (str(path), path.stat().st_mtime)
        if key != self._calibration_key:
            self._calibration_key = key
            self.show_calibration_file(path.parent)

    def _show_live_clouds(self) -> None:
        """The sensors' latest depth previews as point clouds at the calibrated poses (live monitoring)."""
        from app.viewer._scene import preview_points

        src, cal = self.depth_source, self.calibration
        on = bool(self.gui_live_clouds.value) and self.review is None
        if src is None or cal is None or not on:
            for h in self._live_cloud_handles.values():
                h.visible = False
            return
        for i, cam in enumerate(cal.cameras):
            if cam.T_world_camera is None:
                continue
            depth = src(cam.sensor_id)
            if depth is None:
                continue
            pts = subsample(preview_points(depth, cam.intrinsics, cam.T_world_camera), self.settings.points_per_cloud)
            if pts.shape[0] == 0:
                pts = np.zeros((1, 3), dtype=np.float32)
            h = self._live_cloud_handles.get(cam.sensor_id)
            if h is None:
                h = self._live_cloud_handles[cam.sensor_id] = self.server.scene.add_point_cloud(
                    f"/live_clouds/{cam.sensor_id}", pts, sensor_color(i), point_size=0.015, precision="float32"
                )
            else:
                h.points = pts
                h.visible = True

    def _preview_loop(self) -> None:
        while not self._stop.wait(self.settings.preview_interval_s):
            try:
                self._follow_rig_calibration()
                with self._lock:
                    self._show_live_clouds()
            except Exception as exc:  # live monitoring is a nicety: log, never stop the viewer
                log.warning("viewer: live clouds: %s", exc)
            src = self.preview_source
            if src is None or self.clouds.thumbnails:
                continue  # in review the frusta show the take's own depth frames
            for sid, h in list(self._frusta.items()):
                try:
                    img = src(sid)
                except Exception as exc:  # a preview is a nicety: never let it stop the viewer
                    log.debug("preview of %s: %s", sid, exc)
                    continue
                if img is not None:
                    with contextlib.suppress(Exception):
                        h.image = img

    # ------------------------------------------------------------------ review room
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
        rt = load_review_take(session_dir, take, model)
        if clouds is None:
            clouds = load_raw_clouds(
                session_dir, take, points_per_cloud=self.settings.points_per_cloud, stride=self.settings.raw_stride
            )
        with self._lock:
            self.playing = False
            self.clear_compare()
            if self._body is not None:
                self._body.remove()
                self._body = None
            self.review = rt
            self.clouds = clouds
            self.show_calibration_file(session_dir)
            self._body = _BodyLayer(
                self.server,
                "/review",
                skinned_body(rt.model, rt.result.betas, rt.result.offsets),
                BODY_COLOR,
            )
            self._build_clouds(clouds)
            self._build_plots(rt)
            n = rt.n_frames
            self.gui_frame.max = max(n - 1, 1)
            self.gui_frame.disabled = False
            self.gui_range.max = max(n - 1, 1)
            self.gui_range.value = (0, max(n - 1, 1))  # type: ignore[misc]
            others = self._other_takes(rt.session_dir, take)
            self.gui_compare.options = ("none", *others)
            self.gui_compare.value = "none"  # type: ignore[misc]
            note = f" · {clouds.reason}" if clouds.reason else f" · clouds from {', '.join(clouds.sensors)}"
            self.gui_status.content = f"**{take}** — {n} frames at {rt.rate_hz:g} Hz{note}"
            self._aim_camera(rt.T_world_joint[:, 0, :3, 3].mean(axis=0))
            self.frame_index = -1
            self.set_frame(0)
            self._apply_layers(refresh=True)
        return ReviewInfo(take, rt.n_frames, rt.rate_hz, clouds.sensors, clouds.reason)

    def _aim_camera(self, centre: Array) -> None:
        """New browsers look at the take's mean pelvis from ~6 m away and 3.5 m up: outside a camera ring (z up)."""
        c = np.asarray(centre, dtype=np.float64)
        cam = self.server.initial_camera
        cam.up = (0.0, 0.0, 1.0)
        cam.look_at = (float(c[0]), float(c[1]), 0.9)
        cam.position = (float(c[0]) - 4.0, float(c[1]) - 4.0, 3.5)

    @staticmethod
    def _other_takes(session_dir: Path, take: str) -> tuple[str, ...]:
        d = session_dir / "results"
        if not d.is_dir():
            return ()
        return tuple(sorted(p.name for p in d.iterdir() if (p / "result.json").is_file() and p.name != take))

    def _build_clouds(self, clouds: RawClouds) -> None:
        for h in self._cloud_handles.values():
            h.remove()
        self._cloud_handles.clear()
        for cb in getattr(self, "_cloud_checks", {}).values():
            cb.remove()
        self._cloud_checks: dict[str, Any] = {}
        for i, sid in enumerate(clouds.sensors):
            self._cloud_handles[sid] = self.server.scene.add_point_cloud(
                f"/clouds/{sid}",
                np.zeros((1, 3), dtype=np.float32),
                sensor_color(i),
                point_size=0.008,
                precision="float32",
            )
            with self.gui_clouds_folder:
                cb = self.server.gui.add_checkbox(sid, True)
            cb.on_update(self._cloud_toggler(sid))
            self._cloud_checks[sid] = cb

    def _cloud_toggler(self, sid: str) -> Callable[[Any], None]:
        def toggle(_: Any) -> None:
            self._toggle_cloud(sid)

        return toggle

    def _toggle_cloud(self, sid: str) -> None:
        h = self._cloud_handles.get(sid)
        if h is not None:
            h.visible = bool(self._cloud_checks[sid].value)

    def _build_plots(self, rt: ReviewTake) -> None:
        from viser import uplot

        for h, _ in self._plots:
            h.remove()
        self._plots = []
        t = rt.t_s
        for title, cols in PLOTTED_ANGLES:
            idx = tuple(rt.angle_names.index(c) for c in cols if c in rt.angle_names)
            if not idx:
                continue
            data = [t] + [rt.angles_deg[:, i] for i in idx] + [np.full_like(t, np.nan) for _ in idx]
            series = [uplot.Series(label="t (s)")]
            series += [
                uplot.Series(label=rt.angle_names[i].split("_")[1], stroke=c)
                for i, c in zip(idx, _STROKES, strict=False)
            ]
            series += [
                uplot.Series(label="cursor", stroke="black", width=0, points={"show": True, "size": 9}) for _ in idx
            ]
            with self.gui_plots_folder:
                h = self.server.gui.add_uplot(
                    tuple(np.asarray(d, dtype=np.float64) for d in data),
                    tuple(series),
                    title=title,
                    aspect=2.0,
                    legend={"show": False},
                )
            self._plots.append((h, idx))

    def _update_plots(self, k: int) -> None:
        rt = self.review
        if rt is None:
            return
        for h, idx in self._plots:
            cursor = []
            for i in idx:
                c = np.full(rt.n_frames, np.nan)
                c[k] = rt.angles_deg[k, i]
                cursor.append(c)
            h.data = (rt.t_s, *(rt.angles_deg[:, i] for i in idx), *cursor)

    def set_frame(self, k: int, *, force_overlays: bool = True) -> None:
        """Show output frame ``k`` of the loaded take (clipped to the take)."""
        with self._lock:
            rt = self.review
            if rt is None or self._body is None:
                return
            k = int(np.clip(k, 0, rt.n_frames - 1))
            if k == self.frame_index and not force_overlays:
                return
            now = time.monotonic()
            with self.server.atomic():
                self._body.show(rt.T_world_joint[k])
                self.frame_index = k
                if self.gui_quality.value:
                    self._body.mesh.color = quality_color(float(rt.frame_rms_mm[k]), self.settings.residual_max_mm)
                else:
                    self._body.mesh.color = BODY_COLOR
                self._show_compare_at(float(rt.t_s[k]))
                self._show_clouds(int(rt.result.t_master_ns[k]))
                if int(self.gui_frame.value) != k:
                    self.gui_frame.value = k  # type: ignore[misc]
                self.gui_time.content = (
                    f"t = {rt.t_s[k]:.3f} s · frame {k}/{rt.n_frames - 1} · fit rms {rt.frame_rms_mm[k]:.1f} mm"
                )
            period = 1.0 / self.settings.mesh_update_hz
            if not self.playing or now - self._last_residual_s >= period:
                self._last_residual_s = now
                self._show_thumbnails(int(rt.result.t_master_ns[k]))
                if self.gui_residuals.value:
                    self._show_residuals(k)
            if not self.playing or now - self._last_plot_s >= 1.0 / self.settings.plot_update_hz:
                self._last_plot_s = now
                self._update_plots(k)
            self.server.flush()
            self.stats.frames_shown += 1

    def _show_clouds(self, t_ns: int) -> None:
        rt = self.review
        if rt is None:
            return
        max_gap = int(1e9 / 15)  # nearest frame within ~2 frame periods of a 30 Hz sensor
        for sid, h in self._cloud_handles.items():
            pts = self.clouds.nearest(sid, t_ns, max_gap)
            if pts is None or pts.shape[0] == 0:
                pts = np.zeros((1, 3), dtype=np.float32)
            h.points = pts

    def _show_thumbnails(self, t_ns: int) -> None:
        """The raw depth frame at the cursor on each camera's frustum (the review's "preview image")."""
        for sid, h in self._frusta.items():
            img = self.clouds.nearest_thumbnail(sid, t_ns, int(1e9 / 15))
            if img is not None:
                h.image = img

    def _show_residuals(self, k: int) -> None:
        rt = self.review
        if rt is None or self._body is None:
            return
        v = rt.deformed_vertices(k)
        t_ns = int(rt.result.t_master_ns[k])
        clouds = [self.clouds.nearest(s, t_ns, int(1e9 / 15)) for s in self.clouds.sensors]
        pts = [c for c in clouds if c is not None and c.shape[0]]
        points = np.concatenate(pts).astype(np.float64) if pts else np.zeros((0, 3))
        res = vertex_residuals(
            v, points, max_mm=self.settings.residual_max_mm, unseen_mm=self.settings.residual_unseen_mm
        )
        self._body.residuals.points = v.astype(np.float32)
        self._body.residuals.colors = res.colors
        self.last_residuals = res

    def _apply_layers(self, refresh: bool = False) -> None:
        with self._lock:
            for layer in (self._body, self._compare_body, self._live_body):
                if layer is not None:
                    layer.set_visible(
                        mesh=bool(self.gui_mesh.value),
                        skeleton=bool(self.gui_skeleton.value),
                        joints=bool(self.gui_joints.value),
                        residuals=bool(self.gui_residuals.value) and layer is self._body,
                    )
            for h in self._frusta.values():
                h.visible = bool(self.gui_frusta.value)
            if self._marker_handle is not None:
                self._marker_handle.visible = bool(self.gui_markers.value)
            if refresh and self.review is not None:
                self.set_frame(self.frame_index)

    def step(self, delta: int) -> None:
        with self._lock:
            self.playing = False
            self.set_frame(self.frame_index + int(delta))

    def set_playing(self, playing: bool) -> None:
        with self._lock:
            self.playing = bool(playing) and self.review is not None
            self._play_origin: tuple[float, int] = (time.monotonic(), self.frame_index)

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            if not self.playing or self.review is None:
                self._stop.wait(0.02)
                continue
            with self._lock:
                rt = self.review
                if rt is None:
                    continue
                speed = float(self.gui_speed.value)
                a, b = (int(x) for x in self.gui_range.value)
                a, b = max(0, min(a, b)), min(rt.n_frames - 1, max(a, b))
                t0, k0 = self._play_origin
                k = k0 + int((time.monotonic() - t0) * rt.rate_hz * speed)
                if k > b or k < a:
                    if self.gui_loop.value and b > a:
                        k = a
                        self._play_origin = (time.monotonic(), a)
                    else:
                        k = b
                        self.playing = False
                if k != self.frame_index:
                    self.set_frame(k, force_overlays=False)
            # Never faster than the take's rate or 60 Hz; frames are skipped, not slowed, at high speed.
            self._stop.wait(1.0 / min(60.0, max(rt.rate_hz * speed, 1.0)))

    # ------------------------------------------------------------------ compare
    def load_compare(self, session_dir: str | Path, take: str, model: BodyModel | None = None) -> None:
        """Overlay (or place beside) a second processed take, matched by time from each take's start."""
        rt = load_review_take(session_dir, take, model)
        with self._lock:
            self.clear_compare()
            self.compare = rt
            self._compare_body = _BodyLayer(
                self.server, "/compare", skinned_body(rt.model, rt.result.betas, rt.result.offsets), COMPARE_COLOR
            )
            self._place_compare()
            self._apply_layers(refresh=True)

    def clear_compare(self) -> None:
        with self._lock:
            if self._compare_body is not None:
                self._compare_body.remove()
            self._compare_body = None
            self.compare = None

    def _place_compare(self) -> None:
        if self._compare_body is not None:
            side = self.gui_compare_mode.value == "side by side"
            self._compare_body.frame.position = SIDE_BY_SIDE_OFFSET_M if side else (0.0, 0.0, 0.0)

    def _show_compare_at(self, t_s: float) -> None:
        if self.compare is None or self._compare_body is None:
            return
        j = int(np.clip(np.searchsorted(self.compare.t_s, t_s), 0, self.compare.n_frames - 1))
        self._compare_body.show(self.compare.T_world_joint[j])

    # ------------------------------------------------------------------ export
    def export_clip(self, start: int, end: int, path: str | Path | None = None) -> tuple[bytes, Path]:
        """Record frames ``start..end`` of the loaded take as a self-contained ``.viser`` file.

        The scene as it is (cameras, markers, clouds, bodies) is the file's first state; each frame's updates
        follow at the take's rate. Written to ``SESSION/exports/<take>/<take>-clip-<start>-<end>.viser``
        unless ``path`` is given; returns (bytes, path).
        """
        with self._lock:
            rt = self.review
            if rt is None:
                raise ValueError("load a take before exporting a clip")
            a, b = int(start), int(end)
            if not (0 <= a <= b < rt.n_frames):
                raise ValueError(f"clip frames must satisfy 0 <= start <= end < {rt.n_frames}, got {a}..{b}")
            was_playing, keep = self.playing, self.frame_index
            self.playing = False
            self.set_frame(a)
            ser = self.server.get_scene_serializer()
            dt = 1.0 / rt.rate_hz
            for k in range(a + 1, b + 1):
                ser.insert_sleep(dt)
                self.set_frame(k)
            ser.insert_sleep(dt)
            data = ser.serialize()
            out = (
                Path(path)
                if path is not None
                else rt.session_dir / "exports" / rt.take / f"{rt.take}-clip-{a}-{b}.viser"
            )
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(data)
            self.set_frame(keep)
            self.set_playing(was_playing)
            return data, out

    # ------------------------------------------------------------------ live
    def start_live(self, model: BodyModel, betas: Array | None = None) -> None:
        """Prepare the live body (one subject) before :meth:`push_live`."""
        with self._lock:
            if self._live_body is not None:
                self._live_body.remove()
            b = None if betas is None else np.asarray(betas, dtype=np.float64)
            self._live_model = model
            self._live_betas = b
            self._live_body = _BodyLayer(self.server, "/live", skinned_body(model, b), LIVE_COLOR)
            self._apply_layers()

    def stop_live(self) -> None:
        with self._lock:
            if self._live_body is not None:
                self._live_body.remove()
            self._live_body = None
            self._live_slot = None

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
        model = self._live_model
        if model is None:
            raise ValueError("call start_live(model, betas) before push_live")
        p = np.asarray(poses, dtype=np.float64)
        t = np.asarray(transl, dtype=np.float64)
        if p.shape != (model.n_joints, 3) or t.shape != (3,):
            raise ValueError(f"push_live needs poses ({model.n_joints}, 3) and transl (3,), got {p.shape}, {t.shape}")
        off = None if offsets is None else np.asarray(offsets, dtype=np.float64)
        if off is not None and off.shape != (model.n_vertices,):
            raise ValueError(f"offsets must be ({model.n_vertices},), got {off.shape}")
        with self._lock:
            if self._live_slot is not None:
                self.stats.live_replaced += 1
            self._live_slot = _LiveFrame(p, t, off, clouds, t_master_ns)
            self.stats.live_pushed += 1
        self._live_event.set()

    def _live_loop(self) -> None:
        last = 0.0
        while not self._stop.is_set():
            self._live_event.wait(0.1)
            self._live_event.clear()
            wait = 1.0 / self.settings.live_max_hz - (time.monotonic() - last)
            if wait > 0:
                self._stop.wait(wait)
            with self._lock:
                slot, self._live_slot = self._live_slot, None
                body, model = self._live_body, self._live_model
            if slot is None or body is None or model is None:
                continue
            last = time.monotonic()
            self._send_live(body, model, slot)

    def _send_live(self, body: _BodyLayer, model: BodyModel, frame: _LiveFrame) -> None:
        t_start = time.perf_counter()
        G = bone_transforms(model, self._live_betas, frame.poses[None], frame.transl[None])[0]
        with self._lock, self.server.atomic():
            body.show(G)
            now = time.monotonic()
            if frame.offsets is not None and now - self._last_offsets_sent >= 1.0 / self.settings.mesh_update_hz:
                self._last_offsets_sent = now
                body.set_rest_vertices(rest_offset_vertices(model, self._live_betas, frame.offsets).astype(np.float32))
                self.stats.mesh_vertex_updates += 1
            for sid, pts in (frame.clouds or {}).items():
                h = self._cloud_handles.get(sid)
                if h is None:
                    h = self._cloud_handles[sid] = self.server.scene.add_point_cloud(
                        f"/clouds/{sid}",
                        np.zeros((1, 3), dtype=np.float32),
                        sensor_color(len(self._cloud_handles)),
                        point_size=0.008,
                        precision="float32",
                    )
                sub = subsample(np.asarray(pts), self.settings.points_per_cloud)
                h.points = sub if sub.shape[0] else np.zeros((1, 3), dtype=np.float32)
        self.server.flush()
        self.stats.live_sent += 1
        self.stats.live_send_s += time.perf_counter() - t_start

    # ------------------------------------------------------------------ introspection (tests, benchmarks)
    def body_bone_state(self, which: str = "review") -> tuple[Array, Array]:
        with self._lock:
            layer = {"review": self._body, "compare": self._compare_body, "live": self._live_body}[which]
            if layer is None:
                raise ValueError(f"no {which} body in the scene")
            return layer.bone_state()

    def scene_node_names(self) -> list[str]:
        """Names of the scene nodes the server currently holds (what a new browser receives)."""
        return sorted(self.server.scene._handle_from_node_name.keys())

    def client_count(self) -> int:
        return len(self.server.get_clients())


_STROKES = ("#d62728", "#1f77b4")
