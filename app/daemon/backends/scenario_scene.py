"""Live rendering of one sensor of a scenario with :mod:`kinemesh_core.simulation` (the studio simulator).

Imported only by the ``sim`` backend when ``--scenario`` is given: it pulls the body model and the open3d
raycaster, which a real ARM daemon never needs. The scene is the scenario's first take (the backend plays it forward and backward), seen by rig
sensor ``index`` with its unit's noise, lens and sub-exposure blur, rendered frame by frame as the daemon's clock
reaches each exposure.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.protocol import SensorDescription
from kinemesh_core.camera import CameraIntrinsics

LIVE_SUB_EXPOSURES = 1
# The take's motion is sampled once at this rate when the sensor starts and interpolated per frame (SLERP of the
# joint rotations, linear translation): evaluating the motion library per live frame costs milliseconds the
# sensor loop does not have, and at 250 Hz the table's vertices stay within 0.1 mm of the exact ones.
MOTION_TABLE_HZ = 250.0


class MotionTable:
    """A motion sampled at ``rate_hz`` over ``[0, duration_s]``, interpolated in between (clipped outside)."""

    def __init__(self, state: Any, motion: Any, duration_s: float, rate_hz: float = MOTION_TABLE_HZ) -> None:
        from kinemesh_core.transforms import rotvec_to_quat_wxyz

        if duration_s <= 0 or rate_hz <= 0:
            raise ValueError(f"MotionTable needs duration_s > 0 and rate_hz > 0, got {duration_s}, {rate_hz}")
        n = max(2, int(np.ceil(duration_s * rate_hz)) + 1)
        self.rate_hz = (n - 1) / duration_s  # the grid ends exactly at duration_s
        self.duration_s = float(duration_s)
        poses, self._transl = state(motion, np.linspace(0.0, duration_s, n))
        self._quats = rotvec_to_quat_wxyz(poses)

    def __call__(self, times_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Poses (T, J, 3) and translations (T, 3) at ``times_s``."""
        from kinemesh_core.transforms import quat_slerp, quat_wxyz_to_rotvec

        u = np.clip(np.asarray(times_s, dtype=np.float64), 0.0, self.duration_s) * self.rate_hz
        k = np.minimum(u.astype(np.int64), len(self._transl) - 2)
        a = u - k
        q = quat_slerp(self._quats[k], self._quats[k + 1], a[:, None])
        tr = (1.0 - a)[:, None] * self._transl[k] + a[:, None] * self._transl[k + 1]
        return quat_wxyz_to_rotvec(q), tr


def _scale(cam: CameraIntrinsics, s: float) -> CameraIntrinsics:
    if s == 1.0:
        return cam
    w, h = max(8, round(cam.width * s)), max(8, round(cam.height * s))
    sx, sy = w / cam.width, h / cam.height
    return replace(
        cam,
        width=w,
        height=h,
        fx=cam.fx * sx,
        fy=cam.fy * sy,
        cx=(cam.cx + 0.5) * sx - 0.5,
        cy=(cam.cy + 0.5) * sy - 0.5,
    )


class ScenarioScene:
    """Renders sensor ``index`` of ``scenario_path`` at scene time ``t`` (seconds, clipped to the take)."""

    def __init__(self, scenario_path: Path, index: int, *, resolution_scale: float = 1.0, seed: int = 0) -> None:
        from kinemesh_core.simulation.render import FrameRenderer, RenderOptions, StaticScene
        from kinemesh_core.simulation.scenario import load_scenario
        from kinemesh_core.simulation.session import SimBody, build_rig

        scenario = load_scenario(scenario_path)
        rig = build_rig(scenario)
        if not 0 <= index < len(rig.sensors):
            raise ValueError(f"scenario {scenario_path} has {len(rig.sensors)} sensors; --sim-index {index} is not one")
        if not scenario.takes:
            raise ValueError(f"scenario {scenario_path} has no take to play")
        rs = rig.sensors[index]
        self.scale = resolution_scale
        self.sensor_id = rs.sensor_id
        self.clock = rs.clock
        # One sub-exposure (no motion blur): a third of the ray casting, so four live sensors keep up on a
        # small machine; ``kinemesh simulate`` renders the blur offline.
        noise = replace(rs.unit.noise, n_sub_exposures=LIVE_SUB_EXPOSURES)
        self.unit = replace(rs.unit, depth=_scale(rs.unit.depth, resolution_scale), noise=noise)
        self.T_world_camera = np.asarray(rs.T_world_camera, dtype=np.float64)
        self.body = SimBody.from_scenario(scenario)
        self.motion = self.body.take_motion(scenario, 0)
        self.duration_s = float(scenario.takes[0].duration_s)
        self._take = MotionTable(self.body.state, self.motion, self.duration_s)
        # The wizard's other captures: the calibration floor (empty unless the scenario puts someone on it)
        # and the init pose, held still (a static motion: one sample).
        self._init_motion = self.body.static_motion(scenario.init.pose, 3600.0)
        self._init_state = self.body.state(self._init_motion, np.zeros(1))
        self._calibration_person = bool(scenario.calibration.person_in_view)
        self._faces = self.body.faces
        self._renderer: Any = FrameRenderer(
            self.unit,
            self.T_world_camera,
            StaticScene.from_marker_grid(scenario.marker_grid),
            RenderOptions(threads=1),
        )
        self._rng = np.random.default_rng(seed * 1000 + index)

    def description(self) -> SensorDescription:
        u = self.unit
        return SensorDescription(
            model=str(u.kind),
            depth_width=u.depth.width,
            depth_height=u.depth.height,
            fps=1.0 / float(self.clock.frame_interval_s),
            has_ir=True,
            has_color=False,
            depth_intrinsics=u.depth.to_dict(),
            color_intrinsics=u.color.to_dict(),
            T_depth_color=np.asarray(u.T_depth_color).tolist(),
        )

    def render(self, t_s: float, phase: str = "take") -> tuple[NDArray[np.uint16], NDArray[np.uint16], bytes | None]:
        """Depth, IR (and no colour) at scene time ``t_s``; ``phase`` is ``calibration`` (empty floor),
        ``init`` (the init pose), or ``take``/``idle`` (the take's motion)."""
        if phase == "calibration" and not self._calibration_person:
            fr = self._renderer.render(None, None, rng=self._rng, with_color=False)
            return fr.depth_mm, fr.ir, None
        offs = self.unit.noise.sub_exposure_offsets_s()
        if phase in ("init", "calibration"):
            p0, t0 = self._init_state
            poses, transl = np.repeat(p0, len(offs), axis=0), np.repeat(t0, len(offs), axis=0)
        else:
            poses, transl = self._take(t_s + np.asarray(offs, dtype=np.float64))
        verts = self.body.surface(poses, transl).astype(np.float32)
        fr = self._renderer.render(verts, self._faces, rng=self._rng, with_color=False)
        return fr.depth_mm, fr.ir, None
