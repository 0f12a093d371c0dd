"""Calibration stages on synthetic data: sub-pixel detection, local planes, matching, the joint solve, files."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.calibration.detection import detect_blobs, merge_frames
from kinemesh_core.calibration.geometry import Plane, fit_plane, fit_plane_ransac, marker_positions
from kinemesh_core.calibration.grids import load_grid
from kinemesh_core.calibration.matching import kabsch, marker_name, match_grid
from kinemesh_core.calibration.report import worst
from kinemesh_core.calibration.solve import Observations, floor_residuals_mm, solve_cameras
from kinemesh_core.camera import kinect_v2_depth
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.simulation.sensor import look_at
from kinemesh_core.transforms import invert_transform, make_transform, rotvec_to_matrix
from tests._calibration_fixtures import pose_errors


def _blob_image(centres: list[tuple[float, float]], radius: float, seed: int = 0) -> np.ndarray:
    """Saturated discs with 8x8 supersampled coverage on a noisy dim background."""
    rng = np.random.default_rng(seed)
    h, w = 120, 160
    ss = 8
    yy, xx = np.mgrid[0:h * ss, 0:w * ss]  # fmt: skip
    xs, ys = (xx + 0.5) / ss - 0.5, (yy + 0.5) / ss - 0.5
    cov = np.zeros((h * ss, w * ss))
    for cx, cy in centres:
        cov = np.maximum(cov, ((xs - cx) ** 2 + (ys - cy) ** 2 < radius**2).astype(float))
    cov = cov.reshape(h, ss, w, ss).mean(axis=(1, 3))
    img = 300 + 20 * rng.standard_normal((h, w)) + 200000 * cov
    return np.clip(img, 0, 65535).astype(np.uint16)


def test_subpixel_centroids_and_shape_rejection() -> None:
    truth = [(30.3, 40.7), (80.55, 60.25), (120.9, 30.1)]
    img = _blob_image(truth, 3.0)
    img[90:110, 10:60] = 65535  # a big bright patch (a reflection)
    det = detect_blobs(img)
    found = np.array([b.centroid_px for b in det.blobs])
    assert len(found) == 3, f"expected the 3 markers, got {found}"
    err = np.linalg.norm(found[np.argsort(found[:, 0])] - np.array(truth), axis=1)
    # Saturated discs (edge pixels clip too) keep a small bias; 0.1 px is ~0.8 mm at 3 m.
    assert err.max() < 0.1, f"centroid errors {err} px exceed 0.1 px"
    assert any("too large" in r for _, r in det.rejected), det.rejected


def test_no_markers_in_a_dim_image_and_merge_over_frames() -> None:
    rng = np.random.default_rng(1)
    dim = (500 + 30 * rng.standard_normal((60, 80))).astype(np.uint16)
    assert detect_blobs(dim).blobs == ()
    frames = [detect_blobs(_blob_image([(40.0 + 0.02 * i, 50.0)], 3.0, seed=i)) for i in range(6)]
    merged = merge_frames(frames)
    assert len(merged.markers) == 1 and merged.markers[0].frames_seen == 6
    assert abs(merged.markers[0].centroid_px[0] - 40.05) < 0.05


def test_fit_plane_and_ransac_reject_outliers() -> None:
    rng = np.random.default_rng(2)
    n = np.array([0.1, -0.9, -0.3])
    n /= np.linalg.norm(n)
    d = 2.0
    basis = np.linalg.svd(n[None])[2][1:]
    p = rng.normal(size=(400, 2)) @ basis - d * n + 0.001 * rng.normal(size=(400, 1)) * n
    out = rng.normal(size=(100, 3))
    plane, inl = fit_plane_ransac(np.concatenate([p, out]), 0.01, 100)
    assert plane is not None and inl[:400].mean() > 0.98 and inl[400:].mean() < 0.1
    assert abs(abs(plane.normal @ n) - 1) < 1e-4 and abs(plane.offset - d) < 1e-3
    with pytest.raises(ValueError, match="fit_plane needs"):
        fit_plane(np.zeros((2, 3)))


def test_marker_on_local_plane_ignores_biased_depth_on_the_marker() -> None:
    cam = kinect_v2_depth()
    T = look_at([0.0, -2.0, 2.0], [0.0, 0.0, 0.0])
    T_cw = invert_transform(T)
    rays = cam.pixel_grid_rays()
    # Floor depth for every pixel, then 30 mm of bias and holes on the marker itself.
    Rwc = T[:3, :3]
    d_w = rays @ Rwc.T
    s = -T[2, 3] / d_w[..., 2]
    depth = s.copy()
    marker_w = np.array([0.1, 0.05, 0.0])
    uv = cam.project((T_cw[:3, :3] @ marker_w + T_cw[:3, 3])[None])[0]
    yy, xx = np.mgrid[0 : cam.height, 0 : cam.width]
    on = np.hypot(xx - uv[0], yy - uv[1]) < 4
    depth[on] += 0.03
    depth[on & (xx % 2 == 0)] = np.nan
    floor = Plane(T_cw[:3, :3] @ np.array([0.0, 0.0, 1.0]), float(T[2, 3]))
    (mp,) = marker_positions(depth, cam, rays, uv[None], np.array([3.0]), floor)
    assert mp.position_camera is not None, mp.reason
    p_w = Rwc @ mp.position_camera + T[:3, 3]
    assert np.linalg.norm(p_w - marker_w) < 1e-3, f"marker off by {np.linalg.norm(p_w - marker_w) * 1000:.2f} mm"


def _synthetic_view(grid: MarkerGrid, T: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray, Plane]:
    cam = kinect_v2_depth()
    T_cw = invert_transform(T)
    pw = grid.all_points_world()
    pc = pw @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv = cam.project(pc)
    vis = (pc[:, 2] > 0.5) & (pc[:, 2] < 4.5) & (uv[:, 0] > 8) & (uv[:, 0] < 503) & (uv[:, 1] > 8) & (uv[:, 1] < 415)
    rng = np.random.default_rng(seed)
    pc_noisy = pc[vis] + rng.normal(0, 0.002, pc[vis].shape)
    floor = Plane(T_cw[:3, :3] @ np.array([0.0, 0.0, 1.0]), float(T[2, 3]))
    return pc_noisy, uv[vis], floor


def test_match_grid_labels_markers_and_finds_the_pose() -> None:
    grid = MarkerGrid()
    T = look_at([-1.2, -1.0, 2.3], [1.5, 1.5, 0.0])
    pc, uv, floor = _synthetic_view(grid, T)
    m = match_grid(pc, uv, floor, grid, kinect_v2_depth())
    assert m.ok, m.detail
    assert m.n_axis_matched == 5
    dr, dt = pose_errors(T, m.T_world_camera)  # type: ignore[arg-type]
    assert dr < 0.5 and dt < 10, f"rough pose off by {dr:.2f} deg, {dt:.1f} mm"


def test_match_grid_refuses_a_mirrored_layout() -> None:
    grid = MarkerGrid()
    T = look_at([-1.2, -1.0, 2.3], [1.5, 1.5, 0.0])
    mirrored = MarkerGrid(axis_x_count=2, axis_y_count=3)  # what is on the floor: axes swapped
    cam = kinect_v2_depth()
    T_cw = invert_transform(T)
    pc = mirrored.all_points_world() @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv = cam.project(pc)
    floor = Plane(T_cw[:3, :3] @ np.array([0.0, 0.0, 1.0]), float(T[2, 3]))
    m = match_grid(pc, uv, floor, grid, cam)
    assert not m.ok and m.reason == "mirrored_layout", (m.reason, m.detail)
    assert "swapped" in m.detail


def test_kabsch_and_marker_names() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(10, 3))
    T = make_transform(rotvec_to_matrix(np.array([0.3, -0.2, 1.0])), np.array([1.0, 2.0, 3.0]))
    b = a @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(kabsch(a, b), T, atol=1e-10)
    grid = MarkerGrid()
    assert [marker_name(grid, i) for i in (0, 8, 49, 51, 52, 53)] == ["r0c0", "r1c1", "x1", "x3", "y1", "y2"]
    with pytest.raises(ValueError):
        marker_name(grid, 54)
    assert worst(["good", "poor"]) == "poor" and worst(["failed", "good"]) == "failed" and worst([]) == "failed"


def test_joint_solve_recovers_poses_and_a_kicked_marker() -> None:
    """Two cameras see a marker that lies 15 mm off its nominal spot: the joint solve finds it."""
    grid = MarkerGrid()
    cam = kinect_v2_depth()
    Ts = [look_at([-1.0, -1.0, 2.2], [1.5, 1.5, 0]), look_at([4.0, 4.0, 2.2], [1.5, 1.5, 0])]
    nominal = grid.all_points_world()
    actual = nominal.copy()
    kicked = 24  # r3c3, the centre
    actual[kicked, :2] += [0.012, -0.009]
    rng = np.random.default_rng(4)
    obs_c, obs_m, obs_px, obs_z = [], [], [], []
    for k, T in enumerate(Ts):
        T_cw = invert_transform(T)
        pc = actual @ T_cw[:3, :3].T + T_cw[:3, 3]
        uv = cam.project(pc) + rng.normal(0, 0.05, (len(pc), 2))
        ok = (pc[:, 2] < 4.5) & (uv[:, 0] > 0) & (uv[:, 0] < 511) & (uv[:, 1] > 0) & (uv[:, 1] < 423)
        obs_c.append(np.full(ok.sum(), k))
        obs_m.append(np.nonzero(ok)[0])
        obs_px.append(uv[ok])
        obs_z.append(pc[ok, 2] + 0.003)  # a 3 mm depth bias
    obs = Observations(
        np.concatenate(obs_c),
        np.concatenate(obs_m),
        np.concatenate(obs_px),
        np.concatenate(obs_z),
        np.ones(sum(len(c) for c in obs_c)),
    )
    T0 = np.stack(
        [make_transform(rotvec_to_matrix(np.array([0.01, 0.0, -0.01])) @ T[:3, :3], T[:3, 3] + 0.02) for T in Ts]
    )
    sol = solve_cameras(T0, [cam, cam], obs, nominal)
    for T, Te in zip(Ts, sol.T_world_camera, strict=True):
        dr, dt = pose_errors(T, Te)
        assert dr < 0.03 and dt < 1.0, f"pose off by {dr:.3f} deg, {dt:.2f} mm"
    np.testing.assert_allclose(sol.depth_bias_m, 0.003, atol=0.001)
    found = np.linalg.norm(sol.markers_world[kicked, :2] - actual[kicked, :2]) * 1000
    assert found < 3.0, f"kicked marker estimated {found:.1f} mm from where it lies"
    res = floor_residuals_mm(
        sol.T_world_camera[0], cam, obs.pixel[obs.camera == 0], sol.markers_world[obs.marker[obs.camera == 0]]
    )
    assert np.sqrt(np.mean(res**2)) < 1.0


def test_grid_files_load_and_errors_are_clear(tmp_path) -> None:  # type: ignore[no-untyped-def]
    assert load_grid("default") == MarkerGrid()
    g = load_grid("compact-6x8")
    assert (g.rows, g.cols, g.spacing_m) == (8, 6, 0.4)
    assert load_grid("large-9x9").rows == 9
    bad = tmp_path / "bad.yaml"
    bad.write_text("spacing_m: 0.5\nrowz: 7\n")
    with pytest.raises(ValueError, match="unknown fields"):
        load_grid(bad)
    with pytest.raises(ValueError, match="not found"):
        load_grid(tmp_path / "missing.yaml")
