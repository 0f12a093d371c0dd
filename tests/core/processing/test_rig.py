"""CalibratedRig: one depth → points path for full frames and previews."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from kinemesh_core.calibration import load_calibration
from kinemesh_core.camera import kinect_v2_depth
from kinemesh_core.processing import CalibratedRig, ProcessingError, preview_step
from tests._viewer_fixtures import write_calibration


@given(full=st.integers(64, 2048), max_width=st.integers(16, 640))
def test_preview_step_inverts_the_daemons_subsampling(full: int, max_width: int) -> None:
    step = max(1, -(-full // max_width))  # the daemon's downsample_preview
    width = -(-full // step)  # len(range(0, full, step))
    if step <= 8:  # beyond, several steps give one width: the daemons' previews are 2-4
        assert preview_step(full, width) == step, (full, max_width, width)
    assert preview_step(full, full) == 1


def test_preview_projector_is_the_full_camera_over_the_step(tmp_path: Path) -> None:
    write_calibration(tmp_path)
    cal = load_calibration(tmp_path / "calibration.json")
    K = replace(kinect_v2_depth(), distortion=(0.09, -0.28, 0.0003, -0.00005, 0.09))  # as calibrated in the sim
    rig = CalibratedRig.from_calibration(cal, intrinsics={"k1": K})
    proj = rig.projector("k1", 256, 212)
    assert proj is not None and rig.projector("k1", 256, 212) is proj, "projectors are cached per image size"
    Ks = proj.intrinsics
    assert (Ks.width, Ks.height) == (256, 212) and Ks.fx == pytest.approx(K.fx / 2)
    # Full-res pixel (2u, 2v) and preview pixel (u, v) see along the same ray.
    u, v = 100.0, 70.0
    full = K.pixel_rays(np.array([[2 * u, 2 * v]]))
    small = Ks.pixel_rays(np.array([[u, v]]))
    assert np.allclose(full, small, atol=1e-9), f"rays differ: {full} vs {small}"
    assert proj.options.edge_jump_m == pytest.approx(2 * rig.options.edge_jump_m), "edge threshold grows with step"
    assert rig.projector("k9") is None


def test_preview_and_full_frame_give_the_same_surface(tmp_path: Path) -> None:
    write_calibration(tmp_path)
    rig = CalibratedRig.from_calibration(load_calibration(tmp_path / "calibration.json"))
    K = rig.cameras["k1"].intrinsics
    # A tilted plane 2 m away: z = 2 + 0.3 x (camera frame), as uint16 mm.
    rays = K.pixel_grid_rays()
    z = 2.0 / (1.0 - 0.3 * rays[..., 0])
    depth = np.round(1000 * z).astype(np.uint16)
    full = rig.observe("k1", depth, 5)
    small = rig.observe("k1", np.ascontiguousarray(depth[::2, ::2]), 5)
    assert full is not None and small is not None and small.t_master_ns == 5
    ratio = small.n_points / full.n_points
    assert 0.2 < ratio < 0.3, f"a step-2 preview keeps a quarter of the points, got {ratio:.3f}"
    from scipy.spatial import cKDTree

    d, _ = cKDTree(full.points_world).query(small.points_world)
    assert float(np.max(d)) < 1e-6, f"preview points are full-frame points (max {1000 * float(np.max(d)):.3f} mm)"


def test_rig_leaves_out_uncalibrated_sensors_and_refuses_an_empty_one(tmp_path: Path) -> None:
    write_calibration(tmp_path)
    path = tmp_path / "calibration.json"
    d = json.loads(path.read_text())
    d["cameras"][1]["T_world_camera"] = None
    d["cameras"][1]["verdict"] = "failed"
    path.write_text(json.dumps(d))
    cal = load_calibration(path)
    rig = CalibratedRig.from_calibration(cal, sensors=("k1", "k2", "k3", "k4", "k7"))
    assert rig.sensor_ids == ("k1", "k3", "k4")
    assert rig.skipped == {"k2": "failed calibration", "k7": "not in the calibration"}
    with pytest.raises(ProcessingError, match="no calibrated sensor"):
        CalibratedRig.from_calibration(cal, sensors=("k2", "k7"))


def test_calibrated_depth_bias_is_removed_before_points_are_made() -> None:
    """A camera whose depth reads 7 mm long (what calibration estimates as depth_bias_mm = 7) gives the points of
    the true surface once the rig applies the bias; without the bias they sit 7 mm further away."""
    from kinemesh_core.calibration.external import CameraPose, external_calibration
    from kinemesh_core.camera import CameraIntrinsics

    K = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 2.0]
    T[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]  # looking down at the floor from 2 m
    true_mm = np.full((48, 64), 1500, dtype=np.uint16)  # a plane 0.5 m above the floor
    measured = true_mm + np.uint16(7)
    measured[0, 0] = 0  # no data stays no data
    for bias, want_z in ((7.0, 0.5), (0.0, 0.493)):
        cal = external_calibration({"c": CameraPose("c", T, bias)}, {"c": K}, source="test")
        obs = CalibratedRig.from_calibration(cal).observe("c", measured, 0)
        assert obs is not None and obs.n_points > 1000
        err = float(np.max(np.abs(obs.points_world[:, 2] - want_z)))
        assert err < 1e-6, f"bias {bias} mm: plane at z off by {err * 1000:.3f} mm from {want_z} m"


def _floor_and_box(floor_z: float) -> tuple[np.ndarray, np.ndarray]:
    """A 6 m floor at ``floor_z`` and a 0.5 × 0.4 × 1.7 m box standing on it (an athlete's bulk), as a mesh."""
    f = [(-3, -3), (3, -3), (3, 3), (-3, 3)]
    verts = [(x, y, floor_z) for x, y in f]
    faces = [(0, 1, 2), (0, 2, 3)]
    lo, hi = np.array([-0.25, -0.2, floor_z]), np.array([0.25, 0.2, floor_z + 1.7])
    corners = [(x, y, z) for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    for q in quads:
        a, b, c, d = (4 + i for i in q)
        faces += [(a, b, c), (a, c, d)]
    return np.array(verts + corners, dtype=np.float64), np.array(faces, dtype=np.int64)


def _world(kind: str, T_cam0: np.ndarray) -> np.ndarray:
    """A rigid world change (4, 4) from the z-up world: none, a y-up world, the first camera's own frame, 3° tilt."""
    from kinemesh_core.transforms import invert_transform, rotvec_to_matrix

    W = np.eye(4)
    if kind == "y up":
        W[:3, :3] = rotvec_to_matrix(np.array([-np.pi / 2, 0.0, 0.0]))
        W[:3, 3] = [0.3, 0.9, -0.2]
    elif kind == "camera 0":
        W = invert_transform(T_cam0)
    elif kind == "tilted 3 deg":
        W[:3, :3] = rotvec_to_matrix(np.radians(3.0) * np.array([0.6, 0.8, 0.0]))
    return W


@pytest.mark.parametrize(
    ("floor_z", "world"),
    [(0.0, "z up"), (0.07, "z up"), (-0.12, "z up"), (0.0, "y up"), (0.05, "camera 0"), (0.0, "tilted 3 deg")],
)
def test_the_floor_is_found_in_any_world_and_levelled(floor_z: float, world: str) -> None:
    """find_floor finds the floor plane off the upward-facing points of one frame per sensor (a box standing on
    it, its top facing up too, does not fool it) whatever the calibration's world: z up at another height, y up,
    the first camera's own frame (y down, looking down at the floor), tilted 3°. The rig moved by its
    T_level_world finds it level at z = 0; a view with no floor finds none."""
    from kinemesh_core.processing import FloorPlane, RigCamera, find_floor
    from kinemesh_core.recording import TimedFrame
    from tests._fitting_fixtures import camera_ring, render_depth_mm

    K = kinect_v2_depth()
    verts, faces = _floor_and_box(floor_z)
    cams = camera_ring(3, centre=np.array([0.0, 0.0, floor_z]))
    W = _world(world, cams[0])
    rig = CalibratedRig({f"k{i}": RigCamera(f"k{i}", K, W @ T) for i, T in enumerate(cams)})
    frames = [
        TimedFrame(f"k{i}", "init", 0, 0, render_depth_mm(verts, faces, K, T), None, None, t_master_ns=0)
        for i, T in enumerate(cams)
    ]
    floor = find_floor(rig, frames)
    assert floor is not None
    want_n = W[:3, :3] @ np.array([0.0, 0.0, 1.0])
    want_h = float(want_n @ (W[:3, :3] @ np.array([0.0, 0.0, floor_z]) + W[:3, 3]))
    angle = np.degrees(np.arccos(np.clip(floor.normal @ want_n, -1.0, 1.0)))
    assert angle < 0.1 and abs(floor.height_m - want_h) < 0.004, (angle, floor.height_m, want_h)
    level = find_floor(rig.moved(floor.T_level_world()), frames)
    assert level is not None and level.tilt_rad < np.radians(0.05) and abs(level.height_m) < 1e-3, level
    assert FloorPlane(np.array([0.0, 0.0, 1.0]), 0.0, 1).tilt_rad == 0.0
    # Only the box's side (no floor, no top in view): no floor.
    side = [
        TimedFrame("k0", "init", 0, 0, render_depth_mm(verts[4:], faces[2:] - 4, K, cams[0]), None, None,
                   t_master_ns=0)
    ]  # fmt: skip
    assert find_floor(rig, side) is None


def test_a_body_moved_with_its_world_keeps_its_shape() -> None:
    """The results of a take tracked in the level world are moved into the calibration's: the root turns about
    the rest root joint, so the posed joints of the moved pose and translation are the moved joints."""
    from kinemesh_core.body_model import forward, load_default, rest_joints
    from kinemesh_core.results import moved_body
    from kinemesh_core.transforms import rotvec_to_matrix

    model = load_default()
    rng = np.random.default_rng(3)
    betas = rng.normal(0.0, 0.8, model.n_betas)
    pose = rng.normal(0.0, 0.3, (model.n_joints, 3))
    transl = np.array([0.4, -0.2, 0.9])
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(np.array([1.1, -0.4, 0.7]))
    T[:3, 3] = [0.5, 1.5, -0.3]
    p2, t2 = moved_body(pose[None], transl[None], rest_joints(model, betas)[0], T)
    before = forward(model, betas, pose, transl, compute_normals=False)
    after = forward(model, betas, p2[0], t2[0], compute_normals=False)
    want = before.joints @ T[:3, :3].T + T[:3, 3]
    assert np.max(np.abs(after.joints - want)) < 1e-12
    assert np.max(np.abs(after.vertices - (before.vertices @ T[:3, :3].T + T[:3, 3]))) < 1e-6  # float32 skinning
    assert np.array_equal(p2[0, 1:], pose[1:]), "only the root turns"


def test_the_floor_noise_is_read_where_the_athlete_stands() -> None:
    """floor_noise_m reads the spread of the floor's heights around where the cameras look: ~0 on a clean render,
    growing with the depth noise (three times the noise, three times the spread), the box (the athlete) left out."""
    from kinemesh_core.processing import RigCamera, floor_noise_m
    from kinemesh_core.recording import TimedFrame
    from tests._fitting_fixtures import camera_ring, render_depth_mm

    K = kinect_v2_depth()
    verts, faces = _floor_and_box(0.0)
    cams = camera_ring(3)
    rig = CalibratedRig({f"k{i}": RigCamera(f"k{i}", K, T) for i, T in enumerate(cams)})
    clean = [render_depth_mm(verts, faces, K, T) for T in cams]
    rng = np.random.default_rng(5)

    def noise(sigma_mm: float) -> float:
        frames = []
        for i, d in enumerate(clean):
            noisy = np.where(d > 0, d + rng.normal(0.0, sigma_mm, d.shape), 0).clip(0, 65535).astype(np.uint16)
            frames.append(TimedFrame(f"k{i}", "init", 0, 0, noisy, None, None, t_master_ns=0))
        got = floor_noise_m(rig, frames)
        assert got is not None
        return got

    assert noise(0.0) < 0.001
    low, high = noise(5.0), noise(15.0)
    assert 0.001 < low < 0.006 and 2.5 < high / low < 3.5, (low, high)
    assert floor_noise_m(rig, []) is None
