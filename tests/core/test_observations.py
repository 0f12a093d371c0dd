"""Depth frames to world points: geometry, floor removal, flying pixels, crop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kinemesh_core.camera import kinect_v2_depth
from kinemesh_core.observations import DepthProjector, ObservationOptions, crop_to_box
from tests._fitting_fixtures import look_at


def _scene_depth() -> tuple[np.ndarray, np.ndarray]:
    K = kinect_v2_depth()
    T = look_at(np.array([2.5, 0.0, 1.5]), np.array([0.0, 0.0, 0.8]))
    # A floor (z = 0) and a box-shaped wall patch 0.6 m wide at x = 0 (a plane facing +x), rendered analytically.
    rays = K.pixel_grid_rays() @ T[:3, :3].T  # world directions per pixel (z-camera = 1)
    o = T[:3, 3]
    t_floor = np.where(rays[..., 2] < 0, -o[2] / np.where(rays[..., 2] < 0, rays[..., 2], -1), np.inf)
    t_wall = np.where(rays[..., 0] < 0, -o[0] / np.where(rays[..., 0] < 0, rays[..., 0], -1), np.inf)
    hit_wall = o + t_wall[..., None] * rays
    on_wall = (np.abs(hit_wall[..., 1]) < 0.3) & (hit_wall[..., 2] > 0.2) & (hit_wall[..., 2] < 1.8)
    t = np.where(on_wall & (t_wall < t_floor), t_wall, t_floor)
    depth = np.where(np.isfinite(t), np.round(t * 1000), 0).astype(np.uint16)  # t is z-depth (z-camera = 1)
    return depth, T


def test_points_land_on_the_scene_and_the_floor_is_removed() -> None:
    depth, T = _scene_depth()
    proj = DepthProjector(kinect_v2_depth(), T, ObservationOptions(stride=2), sensor_id="s0")
    obs = proj(depth, t_master_ns=123)
    assert obs.n_points > 500 and obs.t_master_ns == 123 and obs.sensor_id == "s0"
    assert obs.points_world[:, 2].min() > 0.02, "floor points left"
    assert np.abs(obs.points_world[:, 0]).max() < 0.01, (
        f"wall points off the plane by {np.abs(obs.points_world[:, 0]).max():.3f} m"
    )
    # Normals face the sensor (+x for this wall).
    assert np.median(obs.normals_world[:, 0]) > 0.95
    assert np.allclose(obs.viewpoint_world, T[:3, 3])


def test_flying_pixels_between_surfaces_are_dropped() -> None:
    depth, T = _scene_depth()
    d = depth.astype(np.float64)
    # Mixed pixels: one column of each wall edge averaged with the background behind it.
    wall = (d > 0) & (d < 2400)
    edge = wall & ~np.roll(wall, 1, axis=1)
    d[np.roll(edge, -1, axis=1)] = (d[edge] + 3000.0) / 2.0 if edge.any() else d[np.roll(edge, -1, axis=1)]
    obs = DepthProjector(kinect_v2_depth(), T, ObservationOptions(stride=1))(d.astype(np.uint16))
    off = np.abs(obs.points_world[:, 0])
    floating = (off > 0.03) & (obs.points_world[:, 2] > 0.2)
    assert floating.sum() < 5, f"{floating.sum()} flying points kept"


def test_crop_and_validation() -> None:
    depth, T = _scene_depth()
    obs = DepthProjector(kinect_v2_depth(), T)(depth)
    c = crop_to_box(obs, (-1, -0.1, 0), (1, 0.1, 3))
    assert c.n_points < obs.n_points and np.abs(c.points_world[:, 1]).max() <= 0.1
    with pytest.raises(ValueError, match="depth frame"):
        DepthProjector(kinect_v2_depth(), T)(np.zeros((10, 10), np.uint16))
    with pytest.raises(ValueError, match="stride"):
        ObservationOptions(stride=0)


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("bias_mm", [0.0, -3.8])
def test_a_window_for_a_box_gives_the_whole_frames_points_in_that_box(stride: int, bias_mm: float) -> None:
    depth, T = _scene_depth()
    K = kinect_v2_depth()
    K = dataclasses.replace(K, distortion=(0.05, -0.02, 0.0, 0.0, 0.0))  # a distorted lens too
    proj = DepthProjector(K, T, ObservationOptions(stride=stride))
    full = proj(depth, depth_bias_mm=bias_mm)
    lo, hi = np.array([-0.2, -0.25, 0.5]), np.array([0.2, 0.15, 1.4])
    win = proj.window_for_box(lo, hi)
    assert win is not None
    r0, r1, c0, c1 = win
    H, W = depth[::stride, ::stride].shape
    assert (r1 - r0) * (c1 - c0) < 0.5 * H * W, f"window {win} is not smaller than the frame {H}x{W}"
    part = proj(depth, window=win, depth_bias_mm=bias_mm)
    a, b = crop_to_box(full, lo, hi), crop_to_box(part, lo, hi)
    assert a.n_points > 200, f"the box holds only {a.n_points} points"
    # The same points, normals and order: exactly, not approximately.
    assert np.array_equal(a.points_world, b.points_world) and np.array_equal(a.normals_world, b.normals_world)
    # The window's points are the whole frame's (a subset, in order).
    assert part.n_points < full.n_points
    inside = {tuple(p) for p in full.points_world}
    assert all(tuple(p) in inside for p in part.points_world[:: max(1, part.n_points // 500)])


def test_a_window_falls_back_or_is_empty_when_the_box_is_behind_or_beside_the_camera() -> None:
    depth, T = _scene_depth()
    proj = DepthProjector(kinect_v2_depth(), T)
    eye = T[:3, 3]
    assert proj.window_for_box(eye - 0.5, eye + 0.5) is None  # the camera inside the box: whole frame
    behind = eye + 3.0 * (eye - np.array([0.0, 0.0, 0.8])) / np.linalg.norm(eye - np.array([0.0, 0.0, 0.8]))
    assert proj.window_for_box(behind - 0.1, behind + 0.1) is None
    # Far to the side (outside the field of view): an empty window, and no point from it.
    side = np.array([0.0, 40.0, 0.8])
    win = proj.window_for_box(side - 0.1, side + 0.1)
    assert win is not None and (win[1] - win[0]) * (win[3] - win[2]) == 0
    assert proj(depth, window=win).n_points == 0


@pytest.mark.parametrize("stride", [1, 2])
def test_the_compiled_projector_equals_the_numpy_one(stride: int, monkeypatch: pytest.MonkeyPatch) -> None:
    import kinemesh_core.observations as observations

    if not observations.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    depth, T = _scene_depth()
    d = depth.astype(np.float64)
    d[::7, ::5] = 0.0  # holes
    d[100:140, 200:260] += 80.0  # a step: depth edges inside the wall
    proj = DepthProjector(kinect_v2_depth(), T, ObservationOptions(stride=stride, volume_max=(1.0, 0.25, 1.6)))
    win = proj.window_for_box((-0.3, -0.3, 0.1), (0.3, 0.3, 1.9))
    for window in (None, win):
        got = proj(d, 5, window=window, depth_bias_mm=2.5)
        monkeypatch.setattr(observations, "HAVE_NUMBA", False)
        ref = proj(d, 5, window=window, depth_bias_mm=2.5)
        monkeypatch.setattr(observations, "HAVE_NUMBA", True)
        assert ref.n_points > 500 and got.n_points == ref.n_points, (got.n_points, ref.n_points)
        dp = np.abs(got.points_world - ref.points_world).max()
        dn = np.abs(got.normals_world - ref.normals_world).max()
        assert dp < 1e-12 and dn < 1e-9, f"points differ by {dp:.1e} m, normals by {dn:.1e}"
