"""Test helper: init captures of the default model holding its arms in other postures than its rest arms,
rendered with the simulator's sensor and renderer (Kinect v2 noise) from four cameras at 2.4-3.2 m."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinemesh_core.body_model import BodyModel, forward
from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.fitting import default_joint_limits
from kinemesh_core.initialization import prescribed_pose, standing_pelvis_height, transl_for_pelvis
from kinemesh_core.limbs import arm_posture
from kinemesh_core.observations import DepthProjector, Observation
from kinemesh_core.simulation.render import FrameRenderer, StaticScene
from kinemesh_core.simulation.sensor import look_at, make_sensor
from kinemesh_core.simulation.subject import ClothingSpec, clothing_offsets

BETAS = np.array([0.4, -0.3, 0.2, 0.0, 0.1, -0.1])  # the default scenario's athlete
RANGES_M = (2.4, 2.7, 3.0, 3.2)


@dataclass(frozen=True)
class ArmCapture:
    """A rendered init capture: the truth and per instant the four sensors' observations."""

    betas: np.ndarray
    pose: np.ndarray
    transl: np.ndarray
    joints: np.ndarray
    frames: list[list[Observation]]
    color: dict[str, tuple[CameraIntrinsics, np.ndarray]]  # sensor id -> (colour intrinsics, T_world_color)


def a_pose(
    model: BodyModel,
    abduction_deg: tuple[float, float] = (45.0, 45.0),
    elbow_deg: tuple[float, float] = (8.0, 8.0),
    heading: float = 0.15,
    betas: np.ndarray | None = None,
) -> np.ndarray:
    """The prescribed heading with both arms at (left, right) abduction / elbow flexion (straight-arm A-pose:
    elbows 0-20°, arms 30-60°), no axial rotation, wrists neutral, the rest of the body in its rest pose."""
    b = _betas(model, betas)
    pose = prescribed_pose(model, heading)
    for side, abd, el in zip(("left", "right"), abduction_deg, elbow_deg, strict=True):
        pose = arm_posture(model, pose, side, np.radians(abd), np.radians(el), betas=b)
    return pose


def _betas(model: BodyModel, betas: np.ndarray | None) -> np.ndarray:
    b = np.zeros(model.n_betas)
    src = BETAS if betas is None else betas
    b[: src.size] = src
    return b


def render_capture(
    model: BodyModel,
    pose: np.ndarray,
    *,
    betas: np.ndarray | None = None,
    xy: tuple[float, float] = (0.2, -0.1),
    n_steps: int = 1,
    seed: int = 0,
    clothed: bool = True,
) -> ArmCapture:
    """Render ``pose`` standing at ``xy`` with four Kinect v2 units on a ring at 2.4-3.2 m (heights 1.6-1.9 m,
    looking at 1 m) -> :class:`ArmCapture` (``n_steps`` instants, independent sensor noise)."""
    b = _betas(model, betas)
    tr = transl_for_pelvis(model, b, pose, np.array([*xy, standing_pelvis_height(model, b)]))
    body = forward(model, b, pose, tr)
    verts = body.vertices
    if clothed:
        off = clothing_offsets(model, b, ClothingSpec(shirt=0.012, shorts=0.015), seed=seed)
        verts = verts + off[:, None] * body.normals
    scene = StaticScene()
    centre = np.array([*xy, 0.0])
    rng = np.random.default_rng(seed)
    frames: list[list[Observation]] = [[] for _ in range(n_steps)]
    color: dict[str, tuple[CameraIntrinsics, np.ndarray]] = {}
    for i, r in enumerate(RANGES_M):
        a = 2 * np.pi * i / len(RANGES_M) + np.pi / 4
        eye = centre + np.array([r * np.cos(a), r * np.sin(a), 1.6 + 0.1 * i])
        T = look_at(eye, centre + np.array([0.0, 0.0, 1.0]))
        sensor = make_sensor("kinect_v2", seed=seed * 10 + i, name=f"k{i + 1}")
        renderer = FrameRenderer(sensor, T, scene)
        proj = DepthProjector(sensor.depth, T, sensor_id=sensor.name)
        for k in range(n_steps):
            fr = renderer.render(verts, model.faces, rng=rng, with_color=False)
            frames[k].append(proj(fr.depth_mm, 0))
        color[sensor.name] = (sensor.color, T @ sensor.T_depth_color)
    return ArmCapture(b, pose, tr, body.joints, frames, color)


def mpjpe_mm(model: BodyModel, state: object, joints: np.ndarray) -> float:
    """Mean joint error (mm) of a body state against true joints."""
    s = state
    got = forward(model, s.betas, s.pose, s.transl, compute_normals=False).joints  # type: ignore[attr-defined]
    return float(1000 * np.linalg.norm(got - joints, axis=1).mean())


def limits_ok(model: BodyModel, pose: np.ndarray) -> bool:
    """True when ``pose`` is inside the default joint limits (the fit can reach it exactly)."""
    from kinemesh_core.fitting import clamp_to_limits

    return bool(np.abs(clamp_to_limits(pose, default_joint_limits(model)) - pose).max() < 1e-6)
