"""Simulated calibration rigs for the calibration tests: the simulator's FrameRenderer, a few frames per camera."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.calibration import CameraCapture
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.simulation.render import Box, FrameRenderer, StaticScene
from kinemesh_core.simulation.sensor import look_at, make_sensor
from kinemesh_core.transforms import make_transform, rotation_angle, rotvec_to_matrix

Array = NDArray[np.float64]


@dataclass(frozen=True)
class CameraSpec:
    name: str
    T_world_camera: Array
    seed: int


def ring_rig(
    grid: MarkerGrid, *, n: int = 4, radius: float = 3.2, height: float = 2.2, phase: float = 0.8, jitter: float = 0.0,
    seed: int = 0, look_at_height: float = 0.0,
) -> list[CameraSpec]:  # fmt: skip
    """n cameras on a ring around the grid centre, looking at it (optionally with random aim jitter)."""
    rng = np.random.default_rng(seed)
    c = grid.centre_world
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n + phase
        eye = c + np.array([radius * np.cos(a), radius * np.sin(a), height])
        target = c + np.concatenate([rng.normal(0.0, jitter, 2), [look_at_height]])
        out.append(CameraSpec(f"k{k}", look_at(eye, target), seed * 10 + k))
    return out


def person_mesh(center_xy: tuple[float, float]) -> tuple[Array, NDArray[np.int64]]:
    """A crude standing person: a 1.7 m capsule body and two leg capsules, feet on the floor."""
    import trimesh

    parts = []
    body = trimesh.creation.capsule(height=0.7, radius=0.2)
    body.apply_translation([center_xy[0], center_xy[1], 1.2])
    parts.append(body)
    for dx in (-0.12, 0.12):
        leg = trimesh.creation.capsule(height=0.8, radius=0.08)
        leg.apply_translation([center_xy[0] + dx, center_xy[1], 0.48])
        parts.append(leg)
    m = trimesh.util.concatenate(parts)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def render_captures(
    grid: MarkerGrid,
    cams: Sequence[CameraSpec],
    *,
    n_frames: int = 4,
    kind: str = "kinect_v2",
    person_xy: tuple[float, float] | None = None,
    boxes: Sequence[Box] = (),
    markers_world: Array | None = None,
    moved_halfway: dict[str, Array] | None = None,
) -> list[CameraCapture]:
    """Render IR + depth calibration frames for each camera.

    ``markers_world`` overrides the marker positions (e.g. no axis markers); ``moved_halfway`` maps a
    camera name to the pose it jumps to half-way through the capture.
    """
    if markers_world is None:
        scene = StaticScene.from_marker_grid(grid, boxes=boxes)
    else:
        c = grid.centre_world
        scene = StaticScene(
            floor_center_xy=(float(c[0]), float(c[1])),
            markers_world=tuple((float(p[0]), float(p[1]), 0.0) for p in markers_world),
            marker_diameter_m=grid.marker_diameter_m,
            boxes=tuple(boxes),
        )
    body = person_mesh(person_xy) if person_xy is not None else (None, None)
    out = []
    for cs in cams:
        sensor = make_sensor(kind, seed=cs.seed, name=cs.name)
        rng = np.random.default_rng(cs.seed + 1000)
        r = FrameRenderer(sensor, cs.T_world_camera, scene)
        r2 = FrameRenderer(sensor, moved_halfway[cs.name], scene) if moved_halfway and cs.name in moved_halfway else r
        frames = []
        for i in range(n_frames):
            rr = r if i < n_frames // 2 else r2
            frames.append(rr.render(body[0], body[1], rng=rng, with_color=False))
        out.append(
            CameraCapture(
                cs.name, sensor.depth, np.stack([f.ir for f in frames]), np.stack([f.depth_mm for f in frames])
            )
        )
    return out


def pose_errors(T_true: Array, T_est: Array) -> tuple[float, float]:
    """(rotation error in degrees, translation error in mm)."""
    dR = float(np.degrees(rotation_angle(T_true[:3, :3].T @ T_est[:3, :3])))
    return dR, float(np.linalg.norm(T_true[:3, 3] - T_est[:3, 3]) * 1000.0)


def perturb(T: Array, rot_deg: float, trans_mm: float, seed: int = 0) -> Array:
    """T_world_camera turned by rot_deg about a random axis through the camera centre and moved trans_mm."""
    rng = np.random.default_rng(seed)
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    dt = rng.normal(size=3)
    dt *= trans_mm / 1000.0 / np.linalg.norm(dt)
    R = T[:3, :3] @ rotvec_to_matrix(ax * np.radians(rot_deg))
    return make_transform(R, T[:3, 3] + dt)
