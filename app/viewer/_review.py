"""The review room: a processed take on a timeline, with its raw clouds, joint-angle curves, a second take to
compare (overlaid or side by side) and a clip export as a self-contained ``.viser`` recording."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.viewer._body import BodyLayer
from app.viewer._calibration import CalibrationLayer
from app.viewer._context import SceneContext
from app.viewer._scene import (
    PLOTTED_ANGLES,
    RawClouds,
    Residuals,
    ReviewTake,
    load_raw_clouds,
    load_review_take,
    quality_color,
    sensor_color,
    skinned_body,
    vertex_residuals,
)
from kinemesh_core.body_model import BodyModel
from kinemesh_core.typed import Array

BODY_COLOR = (90, 170, 230)
COMPARE_COLOR = (240, 160, 60)
SIDE_BY_SIDE_OFFSET_M = (0.0, 1.2, 0.0)
log = logging.getLogger(__name__)
_STROKES = ("#d62728", "#1f77b4")
# The plots' x axis is seconds into the take, not a date (uPlot's default x scale is time).
_SECONDS_X: dict[str, Any] = {"x": {"time": False}}


@dataclass(frozen=True)
class ReviewInfo:
    """What :meth:`ViewerServer.load_take` loaded."""

    take: str
    n_frames: int
    rate_hz: float
    sensors: tuple[str, ...]
    clouds_reason: str


class ReviewRoom:
    """The loaded take, the cursor and playback, the compared take; owns the timeline, compare and export controls."""

    def __init__(
        self, ctx: SceneContext, calibration: CalibrationLayer, may_write: Callable[[Any], bool] = lambda _: True
    ) -> None:
        """``may_write(client)``: whether a connected browser may make the server write files (the export)."""
        self.ctx = ctx
        self.calibration = calibration
        self.may_write = may_write
        self.review: ReviewTake | None = None
        self.compare: ReviewTake | None = None
        self.clouds = RawClouds()
        self.frame_index = 0
        self.playing = False
        self.body: BodyLayer | None = None
        self.compare_body: BodyLayer | None = None
        self.last_residuals: Residuals | None = None
        self._cloud_checks: dict[str, Any] = {}
        self._plots: list[tuple[Any, tuple[int, ...]]] = []
        self._biomechanics: list[Any] = []
        self._play_origin: tuple[float, int] = (0.0, 0)
        self._last_residual_s = 0.0
        self._last_plot_s = 0.0
        self._connect(ctx.panel)

    def _connect(self, panel: Any) -> None:
        @panel.frame.on_update
        def _(_: Any) -> None:
            if int(panel.frame.value) != self.frame_index:
                self.set_frame(int(panel.frame.value))

        @panel.play.on_click
        def _(_: Any) -> None:
            self.set_playing(not self.playing)

        @panel.prev.on_click
        def _(_: Any) -> None:
            self.step(-1)

        @panel.next.on_click
        def _(_: Any) -> None:
            self.step(1)

        @panel.compare.on_update
        def _(_: Any) -> None:
            choice = str(panel.compare.value)
            if self.review is None:
                return
            if choice == "none":
                self.clear_compare()
            else:
                self.load_compare(self.review.session_dir, choice)

        panel.compare_mode.on_update(lambda _: self.place_compare())

        @panel.export.on_click
        def _(event: Any) -> None:
            if not self.may_write(event.client):
                self.ctx.stats.writes_refused += 1
                if event.client is not None:
                    event.client.add_notification(
                        "Export not allowed", "Your account is read-only: an operator can export clips.", color="red"
                    )
                return
            a, b = (int(x) for x in panel.range.value)
            try:
                data, path = self.export_clip(a, b)
            except ValueError as exc:
                panel.status.content = f"**Export failed:** {exc}"
                return
            panel.status.content = f"Clip frames {a}–{b} saved to `{path}` ({len(data) / 1e6:.1f} MB)"
            if event.client is not None:
                event.client.send_file_download(path.name, data)

    # ------------------------------------------------------------------ loading
    def load_take(
        self,
        session_dir: str | Path,
        take: str,
        model: BodyModel | None = None,
        *,
        clouds: RawClouds | None = None,
    ) -> ReviewInfo:
        """Load a processed take (see :meth:`ViewerServer.load_take`)."""
        settings, panel = self.ctx.settings, self.ctx.panel
        rt = load_review_take(session_dir, take, model)
        if clouds is None:
            clouds = load_raw_clouds(
                session_dir, take, points_per_cloud=settings.points_per_cloud, stride=settings.raw_stride
            )
        with self.ctx.lock:
            self.playing = False
            self.clear_compare()
            if self.body is not None:
                self.body.remove()
                self.body = None
            self.review = rt
            self.clouds = clouds
            self.calibration.show_file(session_dir)
            self.body = BodyLayer(
                self.ctx.server,
                "/review",
                skinned_body(rt.model, rt.result.betas, rt.result.offsets),
                BODY_COLOR,
            )
            self._build_clouds(clouds)
            self._build_plots(rt)
            n = rt.n_frames
            panel.frame.max = max(n - 1, 1)
            panel.frame.disabled = False
            panel.range.max = max(n - 1, 1)
            panel.range.value = (0, max(n - 1, 1))
            others = self._other_takes(rt.session_dir, take)
            panel.compare.options = ("none", *others)
            panel.compare.value = "none"
            note = f" · {clouds.reason}" if clouds.reason else f" · clouds from {', '.join(clouds.sensors)}"
            panel.status.content = f"**{take}** — {n} frames at {rt.rate_hz:g} Hz{note}"
            self._aim_camera(rt.T_world_joint[:, 0, :3, 3].mean(axis=0))
            self.frame_index = -1
            self.set_frame(0)
            self.apply_layers(refresh=True)
        return ReviewInfo(take, rt.n_frames, rt.rate_hz, clouds.sensors, clouds.reason)

    def _aim_camera(self, centre: Array) -> None:
        """New browsers look at the take's mean pelvis from ~6 m away and 3.5 m up: outside a camera ring (z up)."""
        c = np.asarray(centre, dtype=np.float64)
        cam = self.ctx.server.initial_camera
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
        server, handles = self.ctx.server, self.ctx.clouds
        for h in handles.values():
            h.remove()
        handles.clear()
        for cb in self._cloud_checks.values():
            cb.remove()
        self._cloud_checks = {}
        for i, sid in enumerate(clouds.sensors):
            handles[sid] = server.scene.add_point_cloud(
                f"/clouds/{sid}",
                np.zeros((1, 3), dtype=np.float32),
                sensor_color(i),
                point_size=0.008,
                precision="float32",
            )
            with self.ctx.panel.clouds_folder:
                cb = server.gui.add_checkbox(sid, True)
            cb.on_update(self._cloud_toggler(sid))
            self._cloud_checks[sid] = cb

    def _cloud_toggler(self, sid: str) -> Callable[[Any], None]:
        def toggle(_: Any) -> None:
            h = self.ctx.clouds.get(sid)
            if h is not None:
                h.visible = bool(self._cloud_checks[sid].value)

        return toggle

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
            with self.ctx.panel.plots_folder:
                h = self.ctx.server.gui.add_uplot(
                    tuple(np.asarray(d, dtype=np.float64) for d in data),
                    tuple(series),
                    title=title,
                    aspect=2.0,
                    legend={"show": False},
                    scales=_SECONDS_X,
                )
            self._plots.append((h, idx))
        self._build_biomechanics(rt)

    def _build_biomechanics(self, rt: ReviewTake) -> None:
        """The centre of mass over the take (height and vertical velocity) and a table of the segments' inertial
        parameters and the jump (``docs/biomechanics.md``); at most ~400 frames of a long take (a plot; the exports
        use every frame)."""
        from viser import uplot

        from app.athlete import AthleteFileError, read_athlete_mass
        from kinemesh_core.biomechanics import take_biomechanics

        for h in self._biomechanics:
            h.remove()
        self._biomechanics = []
        r = rt.result
        gui = self.ctx.server.gui
        try:
            mass = read_athlete_mass(rt.session_dir)  # the athlete profile's mass, as the exports use it
        except AthleteFileError as exc:
            log.warning("%s; the segment masses come from the mesh volume", exc)
            mass = None
        try:
            bio = take_biomechanics(
                rt.model, r.betas, r.poses, r.transl, rt.t_s, mass_kg=mass, stride=max(1, -(-rt.n_frames // 400))
            )
        except ValueError as exc:
            with self.ctx.panel.plots_folder:
                self._biomechanics.append(gui.add_markdown(f"Centre of mass not available: {exc}"))
            return
        c = bio.com
        with self.ctx.panel.plots_folder:
            self._biomechanics.append(
                gui.add_uplot(
                    (c.times_s, c.position_m[:, 2], c.velocity_m_s[:, 2]),
                    (
                        uplot.Series(label="t (s)"),
                        uplot.Series(label="CoM height (m)", stroke=_STROKES[1]),
                        uplot.Series(label="CoM vertical velocity (m/s, + up)", stroke=_STROKES[0]),
                    ),
                    title="Centre of mass: height (m), vertical velocity (m/s)",
                    aspect=2.0,
                    scales=_SECONDS_X,
                )
            )
            b = bio.bsip
            rows = "\n".join(
                f"| {s.name} | {s.mass_kg:.2f} | {100 * s.mass_kg / b.total_mass_kg:.1f} | {1000 * s.volume_m3:.2f} |"
                for s in b.segments
            )
            jump = (
                f"Jump: **{100 * bio.jump.height_m:.1f} cm** (CoM rise from take-off at {bio.jump.takeoff_s:.2f} s "
                f"to the apex; flight time gives {100 * bio.jump.flight_time_height_m:.1f} cm)"
                if bio.jump is not None
                else "No flight phase (no jump) in this take."
            )
            self._biomechanics.append(
                gui.add_markdown(
                    f"{jump}\n\nSegments of the fitted shape: {b.total_mass_kg:.1f} kg ({b.mass_source})\n\n"
                    f"| segment | kg | % | litres |\n|---|---|---|---|\n{rows}"
                )
            )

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

    # ------------------------------------------------------------------ the cursor
    def set_frame(self, k: int, *, force_overlays: bool = True) -> None:
        """Show output frame ``k`` of the loaded take (clipped to the take)."""
        ctx, panel, settings = self.ctx, self.ctx.panel, self.ctx.settings
        with ctx.lock:
            rt = self.review
            if rt is None or self.body is None:
                return
            k = int(np.clip(k, 0, rt.n_frames - 1))
            if k == self.frame_index and not force_overlays:
                return
            now = time.monotonic()
            with ctx.server.atomic():
                self.body.show(rt.T_world_joint[k])
                self.frame_index = k
                if panel.quality.value:
                    self.body.mesh.color = quality_color(float(rt.frame_rms_mm[k]), settings.residual_max_mm)
                else:
                    self.body.mesh.color = BODY_COLOR
                self._show_compare_at(float(rt.t_s[k]))
                self._show_clouds(int(rt.result.t_master_ns[k]))
                if int(panel.frame.value) != k:
                    panel.frame.value = k
                panel.time.content = (
                    f"t = {rt.t_s[k]:.3f} s · frame {k}/{rt.n_frames - 1} · fit rms {rt.frame_rms_mm[k]:.1f} mm"
                )
            period = 1.0 / settings.mesh_update_hz
            if not self.playing or now - self._last_residual_s >= period:
                self._last_residual_s = now
                self.calibration.show_thumbnails(self.clouds, int(rt.result.t_master_ns[k]))
                if panel.residuals.value:
                    self._show_residuals(k)
            if not self.playing or now - self._last_plot_s >= 1.0 / settings.plot_update_hz:
                self._last_plot_s = now
                self._update_plots(k)
            ctx.server.flush()
            ctx.stats.frames_shown += 1

    def _show_clouds(self, t_ns: int) -> None:
        if self.review is None:
            return
        max_gap = int(1e9 / 15)  # nearest frame within ~2 frame periods of a 30 Hz sensor
        for sid, h in self.ctx.clouds.items():
            pts = self.clouds.nearest(sid, t_ns, max_gap)
            if pts is None or pts.shape[0] == 0:
                pts = np.zeros((1, 3), dtype=np.float32)
            h.points = pts

    def _show_residuals(self, k: int) -> None:
        rt = self.review
        if rt is None or self.body is None:
            return
        settings = self.ctx.settings
        v = rt.deformed_vertices(k)
        t_ns = int(rt.result.t_master_ns[k])
        clouds = [self.clouds.nearest(s, t_ns, int(1e9 / 15)) for s in self.clouds.sensors]
        pts = [c for c in clouds if c is not None and c.shape[0]]
        points = np.concatenate(pts).astype(np.float64) if pts else np.zeros((0, 3))
        res = vertex_residuals(v, points, max_mm=settings.residual_max_mm, unseen_mm=settings.residual_unseen_mm)
        self.body.residuals.points = v.astype(np.float32)
        self.body.residuals.colors = res.colors
        self.last_residuals = res

    def apply_layers(self, refresh: bool = False) -> None:
        """Apply the body toggles to the review and compare bodies; ``refresh`` redraws the cursor's frame."""
        with self.ctx.lock:
            if self.body is not None:
                self.ctx.panel.show_layers(self.body, residuals=True)
            if self.compare_body is not None:
                self.ctx.panel.show_layers(self.compare_body, residuals=False)
            if refresh and self.review is not None:
                self.set_frame(self.frame_index)

    def step(self, delta: int) -> None:
        with self.ctx.lock:
            self.playing = False
            self.set_frame(self.frame_index + int(delta))

    def set_playing(self, playing: bool) -> None:
        with self.ctx.lock:
            self.playing = bool(playing) and self.review is not None
            self._play_origin = (time.monotonic(), self.frame_index)

    def run(self) -> None:
        """The playback thread: follows the wall clock at the chosen speed, looping the range when asked."""
        ctx, panel = self.ctx, self.ctx.panel
        while not ctx.stop.is_set():
            if not self.playing or self.review is None:
                ctx.stop.wait(0.02)
                continue
            with ctx.lock:
                rt = self.review
                if rt is None:
                    continue
                speed = float(panel.speed.value)
                a, b = (int(x) for x in panel.range.value)
                a, b = max(0, min(a, b)), min(rt.n_frames - 1, max(a, b))
                t0, k0 = self._play_origin
                k = k0 + int((time.monotonic() - t0) * rt.rate_hz * speed)
                if k > b or k < a:
                    if panel.loop.value and b > a:
                        k = a
                        self._play_origin = (time.monotonic(), a)
                    else:
                        k = b
                        self.playing = False
                if k != self.frame_index:
                    self.set_frame(k, force_overlays=False)
            # Never faster than the take's rate or 60 Hz; frames are skipped, not slowed, at high speed.
            ctx.stop.wait(1.0 / min(60.0, max(rt.rate_hz * speed, 1.0)))

    # ------------------------------------------------------------------ compare
    def load_compare(self, session_dir: str | Path, take: str, model: BodyModel | None = None) -> None:
        """Overlay (or place beside) a second processed take, matched by time from each take's start."""
        rt = load_review_take(session_dir, take, model)
        with self.ctx.lock:
            self.clear_compare()
            self.compare = rt
            self.compare_body = BodyLayer(
                self.ctx.server, "/compare", skinned_body(rt.model, rt.result.betas, rt.result.offsets), COMPARE_COLOR
            )
            self.place_compare()
            self.apply_layers(refresh=True)

    def clear_compare(self) -> None:
        with self.ctx.lock:
            if self.compare_body is not None:
                self.compare_body.remove()
            self.compare_body = None
            self.compare = None

    def place_compare(self) -> None:
        """Overlay the compared body, or move it beside the review's (the panel's placement)."""
        if self.compare_body is not None:
            side = self.ctx.panel.compare_mode.value == "side by side"
            self.compare_body.frame.position = SIDE_BY_SIDE_OFFSET_M if side else (0.0, 0.0, 0.0)

    def _show_compare_at(self, t_s: float) -> None:
        if self.compare is None or self.compare_body is None:
            return
        j = int(np.clip(np.searchsorted(self.compare.t_s, t_s), 0, self.compare.n_frames - 1))
        self.compare_body.show(self.compare.T_world_joint[j])

    # ------------------------------------------------------------------ export
    def export_clip(self, start: int, end: int, path: str | Path | None = None) -> tuple[bytes, Path]:
        """Record frames ``start..end`` as a ``.viser`` file (see :meth:`ViewerServer.export_clip`)."""
        with self.ctx.lock:
            rt = self.review
            if rt is None:
                raise ValueError("load a take before exporting a clip")
            a, b = int(start), int(end)
            if not (0 <= a <= b < rt.n_frames):
                raise ValueError(f"clip frames must satisfy 0 <= start <= end < {rt.n_frames}, got {a}..{b}")
            was_playing, keep = self.playing, self.frame_index
            self.playing = False
            self.set_frame(a)
            ser = self.ctx.server.get_scene_serializer()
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
