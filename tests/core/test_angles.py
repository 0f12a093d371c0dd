"""Anatomical joint angles: known poses give known angles, and root motion does not change them."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.angles import joint_angles
from kinemesh_core.body_model import forward, synthetic_smpl_like
from kinemesh_core.transforms import rotvec_to_matrix


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    return synthetic_smpl_like()


def _pose(model, **rotvecs: list[float]) -> np.ndarray:  # type: ignore[no-untyped-def]
    pose = np.zeros((model.n_joints, 3))
    for name, rv in rotvecs.items():
        pose[model.joint_names.index(name)] = rv
    return pose


@pytest.mark.parametrize("deg", [10.0, 45.0, 90.0, 120.0])
def test_knee_flexion_moves_heel_back_and_reads_positive(model, deg: float) -> None:  # type: ignore[no-untyped-def]
    pose = _pose(model, left_knee=[np.radians(deg), 0, 0], right_knee=[np.radians(deg), 0, 0])
    a = joint_angles(model, None, pose[None])
    rest = joint_angles(model, None, np.zeros((1, model.n_joints, 3)))
    for side in "lr":
        # The rest shank is tilted a few degrees against the thigh: that is rest knee flexion, not zero.
        got = np.degrees(a.column(f"knee_{side}_flexion")[0] - rest.column(f"knee_{side}_flexion")[0])
        assert abs(got - deg) < 1.0, f"knee_{side} flexion {got:.2f} deg, expected {deg}"
        assert abs(np.degrees(rest.column(f"knee_{side}_flexion")[0])) < 10.0
    # the physical check: the ankle moved backward (-z) relative to the knee
    body = forward(model, None, pose)
    k, an = model.joint_names.index("left_knee"), model.joint_names.index("left_ankle")
    assert body.joints[an, 2] < body.joints[k, 2]


def test_hip_flexion_moves_thigh_forward(model) -> None:  # type: ignore[no-untyped-def]
    pose = _pose(model, left_hip=[-np.radians(30), 0, 0])
    a = joint_angles(model, None, pose[None])
    assert abs(np.degrees(a.column("hip_l_flexion")[0]) - 30.0) < 2.0
    assert abs(np.degrees(a.column("hip_r_flexion")[0])) < 1e-9
    body = forward(model, None, pose)
    h, k = model.joint_names.index("left_hip"), model.joint_names.index("left_knee")
    assert body.joints[k, 2] > body.joints[h, 2] + 0.1


@pytest.mark.parametrize(("joint", "label"), [("spine1", "lumbar"), ("spine3", "thorax"), ("neck", "neck")])
def test_trunk_flexion_moves_the_head_forward_and_reads_positive(model, joint: str, label: str) -> None:  # type: ignore[no-untyped-def]
    pose = _pose(model, **{joint: [np.radians(25), 0, 0]})
    a = joint_angles(model, None, pose[None])
    got = np.degrees(a.column(f"{label}_flexion")[0])
    assert abs(got - 25.0) < 0.5, f"{label} flexion {got:.2f} deg, expected +25"
    body, rest = forward(model, None, pose), forward(model, None, np.zeros((model.n_joints, 3)))
    head = model.joint_names.index("head")
    assert body.joints[head, 2] > rest.joints[head, 2] + 0.01, "flexion must move the head forward (+z)"


def test_a_pose_shoulders_read_as_abducted_symmetrically(model) -> None:  # type: ignore[no-untyped-def]
    a = joint_angles(model, None, np.zeros((1, model.n_joints, 3)))
    left, right = a.column("shoulder_l_abduction")[0], a.column("shoulder_r_abduction")[0]
    assert np.degrees(left) > 20.0, "the A-pose rest has abducted arms"
    assert abs(left - right) < 1e-9
    assert abs(a.column("elbow_l_flexion")[0]) < np.radians(5)


def test_root_motion_does_not_change_joint_angles(model) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(3)
    poses = 0.3 * rng.normal(size=(5, model.n_joints, 3))
    moved = poses.copy()
    moved[:, 0] = rng.normal(size=(5, 3))
    a, b = joint_angles(model, None, poses), joint_angles(model, None, moved)
    np.testing.assert_allclose(a.values_rad, b.values_rad, atol=1e-12)
    assert a.values_rad.shape == (5, 3 * 13)


def test_mirrored_poses_give_equal_left_and_right_angles(model) -> None:  # type: ignore[no-untyped-def]
    # Mirror x -> -x: a rotation vector (x, y, z) maps to (x, -y, -z).
    rv = np.array([0.4, 0.3, -0.2])
    mirror = rv * np.array([1, -1, -1])
    pose = _pose(model, left_hip=list(rv), right_hip=list(mirror), left_knee=[0.5, 0, 0], right_knee=[0.5, 0, 0])
    a = joint_angles(model, None, pose[None])
    for comp in ("flexion", "abduction", "rotation"):
        assert abs(a.column(f"hip_l_{comp}")[0] - a.column(f"hip_r_{comp}")[0]) < 0.02, comp


def test_bad_shape_and_unknown_column(model) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="poses must have shape"):
        joint_angles(model, None, np.zeros((3, 5, 3)))
    with pytest.raises(KeyError, match="available"):
        joint_angles(model, None, np.zeros((1, model.n_joints, 3))).column("tail_wag")
    assert rotvec_to_matrix(np.zeros(3)).shape == (3, 3)


def test_joint_angle_errors_against_truth(model) -> None:  # type: ignore[no-untyped-def]
    from kinemesh_core.evaluation import joint_angle_errors

    t_true = np.arange(0, 1.0, 1 / 120)
    poses = np.zeros((t_true.size, model.n_joints, 3))
    k = model.joint_names.index("right_knee")
    poses[:, k, 0] = np.radians(60) * (1 - np.cos(2 * np.pi * t_true)) / 2  # a 0-60 deg knee bend
    t_pred = np.arange(0.01, 0.99, 1 / 60)
    pred = np.zeros((t_pred.size, model.n_joints, 3))
    pred[:, k, 0] = np.radians(60) * (1 - np.cos(2 * np.pi * t_pred)) / 2 + np.radians(2.0)  # 2 deg off
    errs = joint_angle_errors(model, None, pred, t_pred, None, poses, t_true)
    assert abs(errs["knee_r_flexion_rms_deg"] - 2.0) < 0.05, errs
    assert errs["knee_l_flexion_rms_deg"] < 1e-6 and set(errs) == {
        f"{j}_{s}_flexion_rms_deg" for j in ("knee", "hip", "elbow") for s in "lr"
    }
    with pytest.raises(ValueError, match="overlap"):
        joint_angle_errors(model, None, pred, t_pred + 5, None, poses, t_true)
