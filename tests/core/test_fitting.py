"""Fitting: GN step against finite differences, recovery from noiseless depth maps, joint limits, failures."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from kinemesh_core.body_model import forward, synthetic_smpl_like
from kinemesh_core.fitting import (
    BodyState,
    FitOptions,
    JointLimits,
    clamp_to_limits,
    default_joint_limits,
    fit,
    gauss_newton_step,
    prepare_observations,
)
from kinemesh_core.observations import DepthProjector, Observation
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix
from tests._fitting_fixtures import (
    SHIRT_AND_SHORTS,
    camera_ring,
    exterior_vertices,
    kinect,
    part_layer,
    render_depth_mm,
    standing_root,
    standing_transl,
    subdivided,
)


@pytest.fixture(scope="module")
def fine_model():  # type: ignore[no-untyped-def]
    return subdivided(synthetic_smpl_like(), 2)


def _truth_pose(model, seed: int = 0):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    pose = 0.15 * rng.standard_normal((model.n_joints, 3))
    pose[0] = standing_root(0.4)
    return clamp_to_limits(pose, default_joint_limits(model)), standing_transl(model, 0.1, -0.05)


def _central_differences(resid, n: int, h: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Jacobian (rows of ``resid``, n) of ``resid`` at 0 by central differences."""
    cols = []
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        cols.append((resid(e) - resid(-e)) / (2 * h))
    return np.stack(cols, axis=1)


def test_gauss_newton_step_matches_finite_difference_step() -> None:
    m = synthetic_smpl_like()
    rng = np.random.default_rng(1)
    pose, tr = _truth_pose(m)
    truth = forward(m, None, pose, tr)
    st = BodyState(
        pose + 0.03 * rng.standard_normal(pose.shape), tr + np.array([0.01, -0.01, 0.0]), np.zeros(m.n_betas)
    )
    ids = np.arange(0, m.n_vertices, 2)
    pts = truth.vertices[ids] + 0.002 * rng.standard_normal((ids.size, 3))
    opt = FitOptions(sigma_rotation=None, sigma_translation=None, tukey_schedule=(10.0,))
    step = gauss_newton_step(m, st, ids, pts, options=opt)
    n0 = forward(m, None, st.pose, st.transl).normals[ids]

    def resid(x: np.ndarray) -> np.ndarray:
        R = rotvec_to_matrix(st.pose) @ rotvec_to_matrix(x[3:].reshape(-1, 3))
        p = forward(m, None, matrix_to_rotvec(R), st.transl + x[:3])
        return np.einsum("ij,ij->i", n0, p.vertices[ids] - pts)

    P = 3 + 3 * m.n_joints
    Jn = _central_differences(resid, P)
    # Tukey weights with a huge c are ~1 but not exactly: use the same weights in the reference solve.
    r0 = resid(np.zeros(P))
    w = (1 - (r0 / 10.0) ** 2) ** 2
    ref = -np.linalg.solve((Jn * w[:, None]).T @ Jn, (Jn * w[:, None]).T @ r0)
    err = float(np.abs(step - ref).max())
    assert err < 1e-4 * max(1.0, float(np.abs(ref).max())), f"GN step differs from the FD step by {err:.2e}"


def test_recovers_known_pose_from_noiseless_depth_maps(fine_model) -> None:  # type: ignore[no-untyped-def]
    m = fine_model
    pose, tr = _truth_pose(m)
    truth = forward(m, None, pose, tr)
    K = kinect()
    obs = [DepthProjector(K, T)(render_depth_mm(truth.vertices, m.faces, K, T)) for T in camera_ring(4)]
    rng = np.random.default_rng(5)
    start = BodyState(
        pose + 0.05 * rng.standard_normal(pose.shape), tr + np.array([0.025, 0.015, -0.01]), np.zeros(m.n_betas)
    )
    res = fit(
        m,
        prepare_observations(obs),
        start,
        candidates=exterior_vertices(m),
        options=FitOptions(max_iterations=15, sigma_rotation=None, sigma_translation=None),
    )
    got = forward(m, None, res.pose, res.transl)
    start_err = 1000 * np.linalg.norm(forward(m, None, start.pose, start.transl).joints - truth.joints, axis=1).mean()
    err = 1000 * np.linalg.norm(got.joints - truth.joints, axis=1).mean()
    assert res.converged, res.reason
    assert err < 5.0, f"MPJPE after the fit {err:.2f} mm (start {start_err:.1f} mm), bar 5 mm"
    assert res.rms_residual_m < 0.008, f"rms point-to-plane residual {res.rms_residual_m * 1000:.1f} mm"


def test_knee_limits_follow_the_model_frame_and_forbid_hyperextension() -> None:
    m = synthetic_smpl_like()
    lim = default_joint_limits(m)
    k = m.joint_names.index("left_knee")
    a = m.joint_names.index("left_ankle")
    # Allowed flexion (+x in the y-up frame, z forward) moves the ankle backward (-z).
    p = np.zeros((m.n_joints, 3))
    p[k] = [1.0, 0.0, 0.0]
    rest = forward(m).joints[a]
    bent = forward(m, None, clamp_to_limits(p, lim)).joints[a]
    assert bent[2] < rest[2] - 0.1, f"flexion moved the ankle by {bent - rest} (expected backward, -z)"
    # Backward bending is clamped to the 0.1 rad allowance.
    p[k] = [-1.0, 0.0, 0.0]
    assert clamp_to_limits(p, lim)[k, 0] == pytest.approx(-0.1)


def test_fit_never_leaves_the_joint_limits() -> None:
    m = synthetic_smpl_like()
    lim = default_joint_limits(m)
    k = m.joint_names.index("right_knee")
    pose, tr = _truth_pose(m, seed=3)
    bad = pose.copy()
    bad[k] = [-0.9, 0.0, 0.0]  # a knee bent backwards
    truth = forward(m, None, bad, tr)
    K = kinect()
    obs = [DepthProjector(K, T)(render_depth_mm(truth.vertices, m.faces, K, T)) for T in camera_ring(3)]
    res = fit(m, obs, BodyState(pose, tr, np.zeros(m.n_betas)), options=FitOptions(max_iterations=6))
    assert np.all(res.pose >= lim.lo - 1e-9) and np.all(res.pose <= lim.hi + 1e-9), "fit left the joint limits"
    assert lim.max_angle is not None and np.all(np.linalg.norm(res.pose, axis=1) <= lim.max_angle + 1e-9)
    assert res.pose[k, 0] >= -0.1 - 1e-9, f"knee hyper-extended to {res.pose[k, 0]:.2f} rad"


def test_an_elbow_cannot_fold_past_its_angle_limit() -> None:
    from kinemesh_core.fitting import ELBOW_MAX_FLEXION_RAD, JointLimits

    m = synthetic_smpl_like()  # straight rest arms: the cap is the whole 150°
    lim = default_joint_limits(m)
    k = m.joint_names.index("left_elbow")
    assert lim.max_angle is not None and lim.max_angle[k] == pytest.approx(ELBOW_MAX_FLEXION_RAD, abs=1e-6)
    ELBOW_MAX_ANGLE_RAD = float(lim.max_angle[k])
    # The forearm folded onto the upper arm (170°, inside the component box): clamped back to the angle cap,
    # along the same axis; a pose within the cap is untouched.
    axis = np.array([-0.74, -0.67, 0.0]) / np.linalg.norm([-0.74, -0.67, 0.0])
    pose = np.zeros((m.n_joints, 3))
    pose[k] = np.radians(170.0) * axis
    pose = np.clip(pose, lim.lo, lim.hi)
    got = clamp_to_limits(pose, lim)
    assert np.linalg.norm(got[k]) <= ELBOW_MAX_ANGLE_RAD + 1e-12, np.linalg.norm(got[k])
    assert np.allclose(got[k] / np.linalg.norm(got[k]), pose[k] / np.linalg.norm(pose[k]))
    ok = np.zeros_like(pose)
    ok[k] = np.radians(120.0) * axis
    assert np.array_equal(clamp_to_limits(ok, lim), np.clip(ok, lim.lo, lim.hi))
    with pytest.raises(ValueError, match="max_angle"):
        JointLimits(lim.lo, lim.hi, max_angle=np.zeros(m.n_joints))


def test_too_few_correspondences_is_a_typed_failure() -> None:
    m = synthetic_smpl_like()
    pose, tr = _truth_pose(m)
    far = Observation(np.array([[10.0, 10.0, 1.0], [10.0, 10.1, 1.0]]), np.zeros((2, 3)), np.array([12.0, 10.0, 1.5]))
    res = fit(m, [far], BodyState(pose, tr, np.zeros(m.n_betas)))
    assert not res.converged and "too few correspondences" in res.reason, res.reason
    assert not bool(res)


def test_shape_is_recovered_with_several_views(fine_model) -> None:  # type: ignore[no-untyped-def]
    m = fine_model
    pose, tr = _truth_pose(m, seed=2)
    betas = np.zeros(m.n_betas)
    betas[:2] = [1.0, -0.8]
    truth = forward(m, betas, pose, tr)
    K = kinect()
    obs = [DepthProjector(K, T)(render_depth_mm(truth.vertices, m.faces, K, T)) for T in camera_ring(4)]
    res = fit(
        m,
        obs,
        BodyState(pose, tr, np.zeros(m.n_betas)),
        candidates=exterior_vertices(m),
        options=FitOptions(fit_shape=True, n_shape=4, max_iterations=10, sigma_rotation=None, sigma_translation=None),
    )
    got = forward(m, res.betas, res.pose, res.transl)
    v_err = 1000 * np.linalg.norm(got.vertices - truth.vertices, axis=1).mean()
    v_start = 1000 * np.linalg.norm(forward(m, None, pose, tr).vertices - truth.vertices, axis=1).mean()
    assert v_err < 0.4 * v_start and v_err < 8.0, (
        f"vertex error {v_err:.1f} mm after the shape fit (start {v_start:.1f})"
    )


def test_fast_jacobian_equals_the_body_model_jacobian() -> None:
    from kinemesh_core.body_model import point_to_plane_jacobian
    from kinemesh_core.fitting import fast_point_to_plane_jacobian

    m = synthetic_smpl_like()
    pose, tr = _truth_pose(m, seed=4)
    posed = forward(m, None, pose, tr)
    ids = np.arange(0, m.n_vertices, 3)
    ref = point_to_plane_jacobian(m, posed, ids, posed.normals[ids])
    got = fast_point_to_plane_jacobian(m, posed, ids, posed.normals[ids])
    assert np.abs(got - ref).max() < 1e-12, f"max difference {np.abs(got - ref).max():.2e}"


def test_posture_prior_step_matches_finite_differences() -> None:
    # The posture term ‖log R_k‖²/σ² for the spine joints, linearised in the right-multiplied increment.
    m = synthetic_smpl_like()
    rng = np.random.default_rng(3)
    pose, tr = _truth_pose(m)
    truth = forward(m, None, pose, tr)
    st = BodyState(pose + 0.05 * rng.standard_normal(pose.shape), tr, np.zeros(m.n_betas))
    ids = np.arange(0, m.n_vertices, 2)
    pts = truth.vertices[ids]
    sigma = 0.05
    opt = FitOptions(sigma_rotation=None, sigma_translation=None, tukey_schedule=(10.0,), sigma_posture=sigma)
    step = gauss_newton_step(m, st, ids, pts, options=opt)
    n0 = forward(m, None, st.pose, st.transl).normals[ids]
    P = 3 + 3 * m.n_joints
    spine = [m.joint_names.index(n) for n in opt.posture_joints if n in m.joint_names]
    assert spine, "the synthetic model has SMPL spine joints"

    def resid(x: np.ndarray) -> np.ndarray:
        R = rotvec_to_matrix(st.pose) @ rotvec_to_matrix(x[3:].reshape(-1, 3))
        p = forward(m, None, matrix_to_rotvec(R), st.transl + x[:3])
        data = np.einsum("ij,ij->i", n0, p.vertices[ids] - pts) / opt.sigma_data
        prior = matrix_to_rotvec(R[spine]).ravel() / sigma
        return np.concatenate([data, prior])

    Jn = _central_differences(resid, P)
    r0 = resid(np.zeros(P))
    w = np.ones(r0.size)
    w[: ids.size] = (1 - (r0[: ids.size] * opt.sigma_data / 10.0) ** 2) ** 2
    ref = -np.linalg.solve((Jn * w[:, None]).T @ Jn, (Jn * w[:, None]).T @ r0)
    err = float(np.abs(step - ref).max())
    assert err < 1e-4 * max(1.0, float(np.abs(ref).max())), f"GN step with the posture prior differs by {err:.2e}"
    plain = gauss_newton_step(m, st, ids, pts, options=FitOptions(sigma_rotation=None, sigma_translation=None,
                                                                    tukey_schedule=(10.0,)))  # fmt: skip
    assert float(np.abs(step - plain).max()) > 1e-6, "the posture prior must change the step"


def test_clothing_offsets_in_the_data_term_keep_the_pose(fine_model) -> None:  # type: ignore[no-untyped-def]
    # A 'jacket' 25 mm thick on the front of the body only: fitted bare, the body leans into it; fitted with the
    # offsets the data term explains the jacket and the joints stay where they are.
    m = fine_model
    pose, tr = _truth_pose(m)
    truth = forward(m, None, pose, tr)
    rest = forward(m, None, np.zeros_like(pose), np.zeros(3))
    offsets = np.where(rest.vertices[:, 2] > 0.02, 0.025, 0.0)
    clothed = truth.vertices + offsets[:, None] * truth.normals
    K = kinect()
    obs = [DepthProjector(K, T)(render_depth_mm(clothed, m.faces, K, T)) for T in camera_ring(4)]
    prepared = prepare_observations(obs)
    start = BodyState(pose, tr, np.zeros(m.n_betas))
    opt = FitOptions(max_iterations=12, sigma_rotation=None, sigma_translation=None)

    def mpjpe(res) -> float:  # type: ignore[no-untyped-def]
        return float(1000 * np.linalg.norm(forward(m, None, res.pose, res.transl).joints - truth.joints, axis=1).mean())

    bare = fit(m, prepared, start, candidates=exterior_vertices(m), options=opt)
    dressed = fit(m, prepared, start, candidates=exterior_vertices(m), options=opt, offsets=offsets)
    assert dressed.converged, dressed.reason
    assert mpjpe(dressed) < 3.0, f"with the offsets: MPJPE {mpjpe(dressed):.2f} mm (bare {mpjpe(bare):.2f})"
    assert mpjpe(bare) > 2 * mpjpe(dressed), f"bare {mpjpe(bare):.2f} mm vs dressed {mpjpe(dressed):.2f} mm"
    assert dressed.rms_residual_m < bare.rms_residual_m
    with pytest.raises(ValueError, match="offsets"):
        fit(m, prepared, start, offsets=np.zeros(3))


def test_clothing_layer_step_matches_finite_differences() -> None:
    # The layer's columns ∂r/∂c_k = W_ik and its prior ‖c‖²/σ_c², linearised with the pose (normals held).
    from kinemesh_core.fitting import clothing_offsets

    m = synthetic_smpl_like()
    rng = np.random.default_rng(7)
    pose, tr = _truth_pose(m)
    c_true = part_layer(m, SHIRT_AND_SHORTS)
    truth = forward(m, None, pose, tr)
    ids = np.arange(0, m.n_vertices, 2)
    pts = (truth.vertices + clothing_offsets(m, c_true)[:, None] * truth.normals)[ids]
    st = BodyState(pose + 0.03 * rng.standard_normal(pose.shape), tr, np.zeros(m.n_betas))
    c0 = np.full(m.n_joints, 0.004)
    opt = FitOptions(sigma_rotation=None, sigma_translation=None, tukey_schedule=(10.0,), fit_clothing=True)
    step = gauss_newton_step(m, st, ids, pts, options=opt, clothing=c0)
    n0 = forward(m, None, st.pose, st.transl).normals[ids]
    P = 3 + 3 * m.n_joints

    def resid(x: np.ndarray) -> np.ndarray:
        R = rotvec_to_matrix(st.pose) @ rotvec_to_matrix(x[3:P].reshape(-1, 3))
        p = forward(m, None, matrix_to_rotvec(R), st.transl + x[:3])
        c = c0 + x[P:]
        data = (np.einsum("ij,ij->i", n0, p.vertices[ids] - pts) + clothing_offsets(m, c)[ids]) / opt.sigma_data
        return np.concatenate([data, c / opt.sigma_clothing_m])

    Jn = _central_differences(resid, P + m.n_joints)
    r0 = resid(np.zeros(P + m.n_joints))
    w = np.ones(r0.size)
    w[: ids.size] = (1 - (r0[: ids.size] * opt.sigma_data / 10.0) ** 2) ** 2
    ref = -np.linalg.solve((Jn * w[:, None]).T @ Jn, (Jn * w[:, None]).T @ r0)
    assert step.shape == ref.shape
    err = float(np.abs(step - ref).max())
    assert err < 1e-4 * max(1.0, float(np.abs(ref).max())), f"GN step with the clothing layer differs by {err:.2e}"


def test_clothing_layer_is_recovered_and_keeps_the_pose(fine_model) -> None:  # type: ignore[no-untyped-def]
    from kinemesh_core.fitting import clothing_offsets

    m = fine_model
    pose, tr = _truth_pose(m, seed=5)
    c_true = part_layer(m, SHIRT_AND_SHORTS)
    truth = forward(m, None, pose, tr)
    dressed = truth.vertices + clothing_offsets(m, c_true)[:, None] * truth.normals
    K = kinect()
    prepared = prepare_observations(
        [DepthProjector(K, T)(render_depth_mm(dressed, m.faces, K, T)) for T in camera_ring(4)]
    )
    rng = np.random.default_rng(2)
    start = BodyState(pose + 0.03 * rng.standard_normal(pose.shape), tr, np.zeros(m.n_betas))
    opt = FitOptions(max_iterations=12, sigma_rotation=None, sigma_translation=None)

    def mpjpe(res) -> float:  # type: ignore[no-untyped-def]
        return float(1000 * np.linalg.norm(forward(m, None, res.pose, res.transl).joints - truth.joints, axis=1).mean())

    bare = fit(m, prepared, start, candidates=exterior_vertices(m), options=opt)
    layered = fit(m, prepared, start, candidates=exterior_vertices(m), options=replace(opt, fit_clothing=True))
    assert layered.converged and layered.clothing is not None, layered.reason
    worn = c_true > 0
    err_mm = 1000 * np.abs(layered.clothing - c_true)
    assert err_mm[worn].max() < 3.0, f"layer error on the garments {np.round(err_mm[worn], 1)} mm"
    assert 1000 * layered.clothing[~worn].max() < 4.0, f"layer on bare parts {1000 * layered.clothing.max():.1f} mm"
    assert mpjpe(layered) < 2.0 and mpjpe(bare) > 3 * mpjpe(layered), (
        f"MPJPE with the layer {mpjpe(layered):.2f} mm, bare {mpjpe(bare):.2f} mm"
    )
    assert bare.clothing is None
    with pytest.raises(ValueError, match="clothing"):
        fit(m, prepared, start, options=replace(opt, fit_clothing=True), clothing=np.zeros(3))
    with pytest.raises(ValueError, match="sigma_clothing_m"):
        FitOptions(sigma_clothing_m=0.0)


def test_carrying_angle_limit_step_matches_finite_differences() -> None:
    # The elbow's carrying-angle cap, soft in the normal equations: sin b = −R_rel[0, 1] beyond sin(b_max).
    from kinemesh_core.angles import joint_angles

    m = synthetic_smpl_like()
    lim = default_joint_limits(m)
    assert len(lim.carrying) == 2, "both elbows carry a cap"
    k, Cp, Ck, bmax = lim.carrying[1]
    pose, tr = _truth_pose(m)
    pose[k] = matrix_to_rotvec(Cp @ rotvec_to_matrix(np.array([0.3, 0.0, 0.7])) @ Ck.T)  # b well past the cap
    st = BodyState(pose, tr, np.zeros(m.n_betas))
    ids = np.arange(0, m.n_vertices, 2)
    pts = forward(m, None, pose, tr).vertices[ids]  # the data sit on the model: only the cap pulls
    opt = FitOptions(sigma_rotation=None, sigma_translation=None, tukey_schedule=(10.0,))
    box = JointLimits(np.full_like(lim.lo, -np.inf), np.full_like(lim.hi, np.inf), carrying=lim.carrying)
    step = gauss_newton_step(m, st, ids, pts, options=opt, limits=box)
    n0 = forward(m, None, st.pose, st.transl).normals[ids]
    P = 3 + 3 * m.n_joints

    def resid(x: np.ndarray) -> np.ndarray:
        R = rotvec_to_matrix(st.pose) @ rotvec_to_matrix(x[3:].reshape(-1, 3))
        p = forward(m, None, matrix_to_rotvec(R), st.transl + x[:3])
        data = np.einsum("ij,ij->i", n0, p.vertices[ids] - pts) / opt.sigma_data
        sin_b = -(Cp.T @ R[k] @ Ck)[0, 1]
        return np.concatenate([data, [(sin_b - np.sin(bmax)) / opt.sigma_limits]])

    Jn = _central_differences(resid, P)
    r0 = resid(np.zeros(P))
    ref = -np.linalg.solve(Jn.T @ Jn, Jn.T @ r0)  # zero data residuals: every Tukey weight is exactly 1
    err = float(np.abs(step - ref).max())
    assert err < 1e-4 * max(1.0, float(np.abs(ref).max())), f"GN step with the carrying cap differs by {err:.2e}"
    assert float(np.abs(step).max()) > 1e-3, "the cap must pull the elbow back"
    # The hard clamp puts the elbow back within the cap, keeping its flexion.
    before = joint_angles(m, None, pose[None])
    clamped = clamp_to_limits(pose, box)
    after = joint_angles(m, None, clamped[None])
    assert abs(np.degrees(after.column("elbow_r_abduction")[0])) <= np.degrees(bmax) + 1e-6
    assert abs(np.degrees(before.column("elbow_r_abduction")[0])) > np.degrees(bmax) + 10
    assert after.column("elbow_r_flexion")[0] == pytest.approx(before.column("elbow_r_flexion")[0], abs=1e-9)
