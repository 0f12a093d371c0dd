"""The initialization of athletes whose arms are not the model's rest arms (straight-arm A-pose), the 3D
keypoints from projected 2D skeletons, and the per-limb check.

Bodies: the default model (its rest elbows are bent 41°, hands forward) with the default scenario's betas and
clothes, rendered by the simulator's sensor model from four Kinect v2 units at 2.4-3.2 m
(:mod:`tests.core._arm_captures`)."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.angles import joint_angles
from kinemesh_core.body_model import forward, load_default
from kinemesh_core.detection import ProjectedJointsDetector
from kinemesh_core.fitting import BodyState, default_joint_limits
from kinemesh_core.initialization import InitOptions, initialize, prescribed_pose
from kinemesh_core.limbs import align_limbs, arm_posture, limb_verdicts
from kinemesh_core.triangulation import KeypointView, triangulate_keypoints
from tests.core._arm_captures import a_pose, limits_ok, mpjpe_mm, render_capture

# Initial joint error bounds (mean over the 24 joints): the straight-arm A-pose within 10 mm (the issue's
# bound); the model's own rest pose within 1 mm of what the init reached before the arm hypotheses (4.5 mm).
STRAIGHT_MPJPE_MM = 10.0
REST_MPJPE_MM = 4.5 + 1.0


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    return load_default()


@pytest.fixture(scope="module")
def straight(model):  # type: ignore[no-untyped-def]
    """Left arm 35° out with a straight elbow, right arm 55° out with the elbow bent 15°; 3 instants."""
    return render_capture(model, a_pose(model, (35.0, 55.0), (0.0, 15.0)), n_steps=3)


def test_arm_posture_is_the_asked_anatomical_posture(model) -> None:  # type: ignore[no-untyped-def]
    lim = default_joint_limits(model)
    pose = prescribed_pose(model)
    for side, abd, el in (("left", 35.0, 0.0), ("right", 55.0, 15.0)):
        pose = arm_posture(model, pose, side, np.radians(abd), np.radians(el), limits=lim)
    ja = joint_angles(model, None, pose)
    got = {n: float(ja.column(n)[0]) for n in ja.names}
    assert abs(np.degrees(got["shoulder_l_abduction"]) - 35.0) < 1.0, got
    assert abs(np.degrees(got["shoulder_r_abduction"]) - 55.0) < 1.0, got
    assert abs(np.degrees(got["elbow_l_flexion"])) < 1.0 and abs(np.degrees(got["elbow_r_flexion"]) - 15.0) < 1.0
    # The default limits hold the straight elbow of a rest mesh whose elbows are bent (the default model's
    # A-pose): the posture needs no axial forearm turn, and the limited posture is the free one.
    assert limits_ok(model, pose)
    free = prescribed_pose(model)
    for side, abd, el in (("left", 35.0, 0.0), ("right", 55.0, 15.0)):
        free = arm_posture(model, free, side, np.radians(abd), np.radians(el))
    assert limits_ok(model, free), "the untwisted straight elbow must be inside the default limits"
    assert np.abs(free - pose).max() < 1e-9


def test_align_limbs_puts_the_bones_on_the_keypoints(model) -> None:  # type: ignore[no-untyped-def]
    truth = a_pose(model, (35.0, 55.0), (0.0, 15.0))
    betas = np.zeros(model.n_betas)
    j = forward(model, betas, truth, compute_normals=False).joints
    kp = {n: j[i] for i, n in enumerate(model.joint_names)}
    start = prescribed_pose(model, 0.15)
    pose, done = align_limbs(model, betas, start, np.zeros(3), kp, limits=default_joint_limits(model))
    assert set(done) == {"left arm", "right arm", "left leg", "right leg"}
    got = forward(model, betas, pose, compute_normals=False).joints
    names = model.joint_names
    for n in ("left_elbow", "left_wrist", "right_elbow", "right_wrist", "left_knee", "right_ankle"):
        err = 1000 * np.linalg.norm(got[names.index(n)] - j[names.index(n)])
        assert err < 3.0, f"{n} {err:.1f} mm from its keypoint"


def test_triangulation_recovers_the_joints_and_drops_a_wrong_view(straight, model) -> None:  # type: ignore[no-untyped-def]
    cams = straight.color
    names = model.joint_names
    det = ProjectedJointsDetector(straight.joints, names, cams, noise_px=2.0, seed=1)
    views = [
        KeypointView(s, kp, K, T) for s, (K, T) in cams.items() if (kp := det.detect(np.zeros((1, 1, 3), np.uint8), s))
    ]
    tri = triangulate_keypoints(views)
    err = np.array([np.linalg.norm(tri.points[n] - straight.joints[names.index(n)]) for n in tri.points])
    assert len(tri.points) == len(names) and 1000 * np.median(err) < 10.0, f"median {1000 * np.median(err):.1f} mm"
    # One view's left wrist 80 px off (a detector's left/right confusion): RANSAC leaves that view out.
    k = names.index("left_wrist")
    bad = views[0].keypoints
    uv = bad.uv.copy()
    uv[k] += 80.0
    views[0] = KeypointView(views[0].sensor_id, type(bad)(bad.names, uv, bad.confidence), views[0].intrinsics,
                            views[0].T_world_color)  # fmt: skip
    tri2 = triangulate_keypoints(views)
    assert views[0].sensor_id not in tri2.views["left_wrist"], tri2.views["left_wrist"]
    assert 1000 * np.linalg.norm(tri2.points["left_wrist"] - straight.joints[k]) < 15.0


def test_the_limb_check_names_a_folded_forearm_and_passes_the_truth(straight, model) -> None:  # type: ignore[no-untyped-def]
    obs = straight.frames[0]

    def verdicts(pose):  # type: ignore[no-untyped-def]
        p = forward(model, straight.betas, pose, straight.transl)
        return {v.limb: v for v in limb_verdicts(model, obs, p.vertices, p.normals, p.joints)}

    good = verdicts(straight.pose)
    assert all(v.ok for v in good.values()), {k: v.reason for k, v in good.items() if not v.ok}
    folded = arm_posture(model, straight.pose, "left", np.radians(35.0), np.radians(85.0))
    bad = verdicts(folded)
    assert not bad["left arm"].ok and "left arm" in bad["left arm"].reason, bad["left arm"]
    assert "hold the arms" in bad["left arm"].reason and bad["left arm"].worst_sensor.startswith("k")
    assert bad["right arm"].ok and bad["left leg"].ok and bad["right leg"].ok, bad
    with pytest.raises(ValueError, match="limb_max_unseen"):
        InitOptions(limb_max_unseen=0.0)


@pytest.mark.slow
def test_straight_arm_a_pose_from_depth_only(straight, model) -> None:  # type: ignore[no-untyped-def]
    res = initialize(model, straight.frames)
    err = mpjpe_mm(model, res.state, straight.joints)
    assert res.ok and not res.poor, res.reason
    assert err <= STRAIGHT_MPJPE_MM, f"initial MPJPE {err:.1f} mm (arms {res.arm_choice}, {res.arms})"
    assert all(v.ok for v in res.limbs) and len(res.limbs) == 5


@pytest.mark.slow
def test_straight_arm_a_pose_with_projected_keypoints(straight, model) -> None:  # type: ignore[no-untyped-def]
    names = model.joint_names
    det = ProjectedJointsDetector(straight.joints, names, straight.color, noise_px=3.0, seed=2)
    views = [
        KeypointView(s, kp, K, T)
        for s, (K, T) in straight.color.items()
        if (kp := det.detect(np.zeros((1, 1, 3), np.uint8), s))
    ]
    kp3 = triangulate_keypoints(views).points
    res = initialize(model, straight.frames, keypoints_3d=kp3)
    err = mpjpe_mm(model, res.state, straight.joints)
    assert res.ok and not res.poor, res.reason
    assert err <= STRAIGHT_MPJPE_MM, f"initial MPJPE {err:.1f} mm (arms {res.arm_choice}, {res.arms})"
    assert "keypoints" in [a for a, _, _ in res.arms]
    kp_mm = [v.keypoint_mm for v in res.limbs if v.keypoint_mm is not None]
    assert len(kp_mm) == 4 and max(kp_mm) < 80.0, kp_mm


@pytest.mark.slow
def test_the_rest_pose_is_no_worse(model) -> None:  # type: ignore[no-untyped-def]
    cap = render_capture(model, prescribed_pose(model, 0.15), n_steps=3)
    res = initialize(model, cap.frames)
    err = mpjpe_mm(model, res.state, cap.joints)
    assert res.ok and not res.poor, res.reason
    assert err <= REST_MPJPE_MM, f"initial MPJPE {err:.1f} mm (arms {res.arm_choice})"
    assert isinstance(res.state, BodyState)


# A body far from the model's mean (betas of the simulator's phenotype for a short, light athlete: several
# beyond 1): the shape prior (``SHAPE_PRIOR_SIGMA``) must let the depth carry the betas there. Measured: 5.2 mm
# with the prior at 1.0, 6.9 mm with the earlier 0.5 (its betas held near the mean).
FAR_BETAS = np.array([-0.54, 1.86, 1.01, 0.26, 0.28, -1.29, -0.35, -0.37, 0.11, 0.03])


@pytest.mark.slow
def test_a_body_far_from_the_mean_gets_its_own_skeleton(model) -> None:  # type: ignore[no-untyped-def]
    cap = render_capture(model, a_pose(model, (40.0, 45.0), (5.0, 5.0), betas=FAR_BETAS), betas=FAR_BETAS, n_steps=2)
    res = initialize(model, cap.frames)
    err = mpjpe_mm(model, res.state, cap.joints)
    assert res.ok and not res.poor, res.reason
    assert err <= 6.0, f"initial MPJPE {err:.1f} mm, betas {np.round(res.state.betas[:6], 2)}"


def test_an_arm_the_check_finds_off_is_fitted_again_and_a_good_one_is_left(straight, model) -> None:  # type: ignore[no-untyped-def]
    # Under a loose sleeve the fits turned the wrist to lay the hand on the sleeve (held-out seed 71: the hand
    # 86 mm off, the arm flagged). The repair fits the flagged arm again, as it stands and with the wrist and
    # hand neutral, and keeps what explains the arm's points best.
    from kinemesh_core.fitting import prepare_observations
    from kinemesh_core.initialization import repair_arms

    prepared = prepare_observations([o for f in straight.frames for o in f])
    truth = BodyState(straight.pose, straight.transl, straight.betas)
    hand = model.joint_names.index("left_hand")

    def hand_mm(state: BodyState) -> float:
        j = forward(model, state.betas, state.pose, state.transl, compute_normals=False).joints
        return 1000 * float(np.linalg.norm(j[hand] - straight.joints[hand]))

    off = truth.pose.copy()
    off[model.joint_names.index("left_wrist")] = [0.0, 0.0, 0.9]  # the hand turned 52° at the wrist
    wrong = truth.with_(pose=off)
    assert hand_mm(wrong) > 50.0, f"this test can fail: the turned hand is {hand_mm(wrong):.0f} mm off"
    fixed, notes = repair_arms(model, prepared, wrong, ["left"])
    assert notes[0][0] == "left" and notes[0][1] != "as it stood" and notes[0][3] < 0.9 * notes[0][2], notes
    assert hand_mm(fixed) < 15.0, f"hand {hand_mm(fixed):.1f} mm off after the repair ({notes})"
    right = [model.joint_names.index(n) for n in ("right_shoulder", "right_elbow", "right_wrist", "right_hand")]
    assert np.array_equal(fixed.pose[right], wrong.pose[right]), "only the repaired arm's joints move"
    # An arm as the truth has it is left as it stood: no hypothesis beats it by the margin.
    kept, notes = repair_arms(model, prepared, truth, ["right"])
    assert notes[0][1] == "as it stood" and np.array_equal(kept.pose, truth.pose), notes
