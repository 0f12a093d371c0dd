"""Evaluation basics on known inputs: zero error, known offsets give known errors, marker RMSE protocol."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.evaluation import (
    attach_markers,
    calibration_errors,
    follow_markers,
    marker_rmse,
    marker_rmse_histogram_png,
    mpjpe,
    point_to_mesh_distance,
    sample_at_times,
    sample_poses_at_times,
    surface_error,
)
from kinemesh_core.transforms import make_transform, rotvec_to_matrix


def _sphere(n_lat: int = 16, n_lon: int = 24, r: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """A closed UV sphere (vertices (V, 3), outward faces (F, 3))."""
    verts = [[0.0, 0.0, r]]
    for i in range(1, n_lat):
        th = np.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * np.pi * j / n_lon
            verts.append([r * np.sin(th) * np.cos(ph), r * np.sin(th) * np.sin(ph), r * np.cos(th)])
    verts.append([0.0, 0.0, -r])
    faces = []
    for j in range(n_lon):
        faces.append([0, 1 + j, 1 + (j + 1) % n_lon])
    for i in range(n_lat - 2):
        a, b = 1 + i * n_lon, 1 + (i + 1) * n_lon
        for j in range(n_lon):
            j2 = (j + 1) % n_lon
            faces.append([a + j, b + j, b + j2])
            faces.append([a + j, b + j2, a + j2])
    last = len(verts) - 1
    base = 1 + (n_lat - 2) * n_lon
    for j in range(n_lon):
        faces.append([last, base + (j + 1) % n_lon, base + j])
    return np.asarray(verts), np.asarray(faces, dtype=np.int64)


def test_calibration_errors_zero_and_known() -> None:
    rng = np.random.default_rng(0)
    truth = {f"s{i}": make_transform(rotvec_to_matrix(rng.normal(size=3)), rng.normal(size=3)) for i in range(3)}
    zero = calibration_errors(truth, truth)
    assert zero.rotation_error_deg_max < 1e-6 and zero.translation_error_mm_max < 1e-9
    est = dict(truth)
    d = make_transform(rotvec_to_matrix([0.0, 0.0, np.radians(0.5)]), [0.0, 0.0, 0.0])
    est["s1"] = truth["s1"] @ d  # rotate the camera about its own centre by 0.5 deg
    T = truth["s2"].copy()
    T[:3, 3] += [0.003, -0.004, 0.0]  # move the centre by 5 mm
    est["s2"] = T
    e = calibration_errors(est, truth)
    assert e.rotation_error_deg[1] == pytest.approx(0.5, abs=1e-9), e.rotation_error_deg
    assert e.translation_error_mm[1] == pytest.approx(0.0, abs=1e-9)
    assert e.translation_error_mm[2] == pytest.approx(5.0, abs=1e-9), e.translation_error_mm
    assert e.rotation_error_deg_max == pytest.approx(0.5) and e.translation_error_mm_max == pytest.approx(5.0)
    with pytest.raises(ValueError, match="s0"):
        calibration_errors({"s1": truth["s1"]}, {"s0": truth["s0"], "s1": truth["s1"]})


def test_mpjpe_known_offset() -> None:
    rng = np.random.default_rng(1)
    true = rng.normal(size=(10, 24, 3))
    assert mpjpe(true, true) == 0.0
    shifted = true + np.array([0.0, 0.012, 0.0])
    assert mpjpe(shifted, true) == pytest.approx(12.0, abs=1e-9)
    with pytest.raises(ValueError, match="same"):
        mpjpe(true[:, :10], true)


def test_point_to_mesh_and_surface_error_on_sphere() -> None:
    v, f = _sphere(r=0.3)
    # Points on the rays through the vertices at r + 0.01: 10 mm off the faces only at the vertices.
    pts = v * (0.31 / 0.3)
    d = point_to_mesh_distance(pts, v, f)
    assert np.allclose(d, 0.01, atol=2e-6), (d.min(), d.max())
    assert surface_error(v, f, v).mean_mm < 1e-3
    grown = v * (0.305 / 0.3)
    se = surface_error(grown, f, v, true_faces=f, symmetric=True)
    # Inward distance from the small sphere's vertices to the larger mesh's faces: 5 mm minus the faceting
    # sag (r(1 - cos(half-angle)) < 3 mm here), so between 2 and 5 mm; the other direction is exactly 5 mm.
    assert 2.0 < se.truth_to_pred_mean_mm < 5.0, se
    assert se.pred_to_truth_mean_mm == pytest.approx(5.0, abs=0.01), se


def test_marker_rmse_zero_for_rigid_motion_with_normal_offset(tmp_path) -> None:
    v, f = _sphere(r=0.3)
    rng = np.random.default_rng(2)
    # Markers 12 mm above random surface points (along the face normal, like a skin marker).
    tri = rng.choice(len(f), size=20, replace=False)
    c = v[f[tri]]
    bary = rng.dirichlet([2.0, 2.0, 2.0], size=20)
    sp = np.einsum("nk,nki->ni", bary, c)
    n = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    m0 = sp + 0.012 * n
    T = 30
    verts = np.empty((T, len(v), 3))
    marks = np.empty((T, 20, 3))
    for k in range(T):
        R = rotvec_to_matrix([0.05 * k, 0.02 * k, -0.03 * k])
        t = np.array([0.01 * k, 0.0, 0.5 + 0.002 * k])
        verts[k] = v @ R.T + t
        marks[k] = m0 @ R.T + t
    att = attach_markers(verts[0], f, marks[0])
    assert np.allclose(att.local_offset[:, 2], 0.012, atol=1e-5), att.local_offset[:, 2]
    assert np.allclose(follow_markers(att, verts[5], f), marks[5], atol=1e-6)
    res = marker_rmse(verts, f, marks)
    assert res.median_mm < 1e-3, res.median_mm
    # A known 7 mm tracking error in later frames (fitted mesh displaced along z after the first frame).
    moved = verts.copy()
    moved[1:] += np.array([0.0, 0.0, 0.007])
    res2 = marker_rmse(moved, f, marks, exclude=np.arange(20) < 5)
    expected = 7.0 * np.sqrt((T - 1) / T)
    assert res2.median_mm == pytest.approx(expected, rel=1e-4), (res2.median_mm, expected)
    assert res2.evaluated.sum() == 15
    png = marker_rmse_histogram_png(res2, tmp_path / "hist.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sample_at_times() -> None:
    t = np.array([0.0, 1.0, 2.0])
    vals = np.array([[0.0, 0.0], [1.0, 10.0], [3.0, 30.0]])
    out, ok = sample_at_times(t, vals, np.array([-0.5, 0.5, 1.5, 2.0, 2.5]))
    assert ok.tolist() == [False, True, True, True, False]
    assert np.allclose(out[1], [0.5, 5.0]) and np.allclose(out[2], [2.0, 20.0]) and np.allclose(out[3], [3.0, 30.0])
    assert np.isnan(out[0]).all() and np.isnan(out[4]).all()
    with pytest.raises(ValueError, match="increasing"):
        sample_at_times(np.array([0.0, 0.0]), np.zeros((2, 1)), np.array([0.0]))


def test_sample_poses_at_times_slerps_through_a_half_turn() -> None:
    # A heading of 170° then 190° (stored as -170°): the rotation vectors are nearly opposite, so a linear
    # interpolation passes near the identity (the body facing the other way for a frame); SLERP gives 180°.
    t = np.array([0.0, 1.0])
    poses = np.zeros((2, 2, 3))
    poses[:, 0, 2] = np.radians([170.0, -170.0])
    poses[:, 1] = [[0.3, 0.0, 0.0], [0.5, 0.0, 0.0]]  # a knee bending 0.3 -> 0.5 rad
    out, ok = sample_poses_at_times(t, poses, np.array([-0.1, 0.5, 1.0]))
    assert ok.tolist() == [False, True, True] and np.isnan(out[0]).all()
    mid = rotvec_to_matrix(out[1, 0])
    assert np.allclose(mid, rotvec_to_matrix(np.array([0.0, 0.0, np.pi])), atol=1e-9)
    assert np.allclose(out[1, 1], [0.4, 0.0, 0.0]) and np.allclose(out[2], poses[1])
    linear, _ = sample_at_times(t, poses.reshape(2, -1), np.array([0.5]))
    assert np.linalg.norm(linear.reshape(2, 3)[0]) < 0.01, "the linear interpolation's heading is near 0"
    with pytest.raises(ValueError, match="poses must be"):
        sample_poses_at_times(t, np.zeros((2, 3)), t)
