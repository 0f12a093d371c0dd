"""Property tests of kinemesh_core.transforms against the rotation-group axioms."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from kinemesh_core import transforms as tf

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
rotvecs = arrays(np.float64, (3,), elements=finite)
unit_quats = arrays(np.float64, (4,), elements=st.floats(-1, 1, allow_nan=False)).filter(
    lambda q: np.linalg.norm(q) > 1e-3
)
small = st.floats(-1e-7, 1e-7, allow_nan=False)
small_rotvecs = arrays(np.float64, (3,), elements=small)


def _wrap(rv: np.ndarray) -> np.ndarray:
    """Canonical rotation vector (angle in [0, pi]) of the same rotation."""
    return Rotation.from_rotvec(rv).as_rotvec()


@given(rotvecs)
def test_rotvec_matrix_round_trip(rv: np.ndarray) -> None:
    R = tf.rotvec_to_matrix(rv)
    np.testing.assert_allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(tf.rotvec_to_matrix(tf.matrix_to_rotvec(R)), R, atol=1e-10)


@given(rotvecs)
def test_matrices_are_rotations(rv: np.ndarray) -> None:
    R = tf.rotvec_to_matrix(rv)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12


@given(unit_quats)
def test_quat_matrix_round_trip_and_sign(q: np.ndarray) -> None:
    R = tf.quat_wxyz_to_matrix(q)
    np.testing.assert_allclose(R, tf.quat_wxyz_to_matrix(-q), atol=1e-12)  # antipodal: same rotation
    q2 = tf.matrix_to_quat_wxyz(R)
    qn = q / np.linalg.norm(q)
    assert min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max()) < 1e-9
    np.testing.assert_allclose(R, Rotation.from_quat(tf.quat_wxyz_to_xyzw(q)).as_matrix(), atol=1e-12)


@given(rotvecs, rotvecs, rotvecs)
def test_group_axioms(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
    qa, qb, qc = (tf.rotvec_to_quat_wxyz(x) for x in (a, b, c))
    # associativity, and the product matches matrix multiplication
    lhs = tf.quat_multiply(tf.quat_multiply(qa, qb), qc)
    rhs = tf.quat_multiply(qa, tf.quat_multiply(qb, qc))
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)
    np.testing.assert_allclose(
        tf.quat_wxyz_to_matrix(tf.quat_multiply(qa, qb)), tf.rotvec_to_matrix(a) @ tf.rotvec_to_matrix(b), atol=1e-11
    )
    # inverse
    ident = tf.quat_multiply(qa, tf.quat_conjugate(qa))
    np.testing.assert_allclose(np.abs(ident), [1, 0, 0, 0], atol=1e-12)


@given(rotvecs)
def test_quat_rotvec_round_trip(rv: np.ndarray) -> None:
    back = tf.quat_wxyz_to_rotvec(tf.rotvec_to_quat_wxyz(rv))
    np.testing.assert_allclose(tf.rotvec_to_matrix(back), tf.rotvec_to_matrix(rv), atol=1e-10)
    assert np.linalg.norm(back) <= np.pi + 1e-9


@given(small_rotvecs)
def test_near_identity_is_first_order_exact(rv: np.ndarray) -> None:
    R = tf.rotvec_to_matrix(rv)
    np.testing.assert_allclose(R, tf.small_angle_matrix(rv), atol=1e-13)
    np.testing.assert_allclose(tf.matrix_to_rotvec(R), rv, atol=1e-15, rtol=1e-6)
    np.testing.assert_allclose(tf.quat_wxyz_to_rotvec(tf.rotvec_to_quat_wxyz(rv)), rv, atol=1e-16, rtol=1e-9)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [0.3, -0.9, 0.2]])
@pytest.mark.parametrize("eps", [0.0, 1e-9, 1e-6, 1e-3])
def test_half_turn_is_stable(axis: list[float], eps: float) -> None:
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    rv = (np.pi - eps) * n
    R = tf.rotvec_to_matrix(rv)
    back = tf.matrix_to_rotvec(R)
    np.testing.assert_allclose(tf.rotvec_to_matrix(back), R, atol=1e-9)
    assert abs(tf.rotation_angle(R) - (np.pi - eps)) < 1e-9


@given(rotvecs, rotvecs)
def test_quat_distance_is_geodesic(a: np.ndarray, b: np.ndarray) -> None:
    d = tf.quat_distance(tf.rotvec_to_quat_wxyz(a), tf.rotvec_to_quat_wxyz(b))
    expected = (Rotation.from_rotvec(a).inv() * Rotation.from_rotvec(b)).magnitude()
    assert abs(d - expected) < 1e-8
    # antipodal quaternions are the same rotation
    assert tf.quat_distance(tf.rotvec_to_quat_wxyz(a), -tf.rotvec_to_quat_wxyz(a)) < 1e-7


@given(rotvecs, rotvecs, st.floats(0.0, 1.0))
def test_slerp_constant_angular_velocity(a: np.ndarray, b: np.ndarray, t: float) -> None:
    qa, qb = tf.rotvec_to_quat_wxyz(a), tf.rotvec_to_quat_wxyz(b)
    qt = tf.quat_slerp(qa, qb, t)
    total = tf.quat_distance(qa, qb)
    assert abs(tf.quat_distance(qa, qt) - t * total) < 1e-7
    assert abs(tf.quat_distance(qt, qb) - (1 - t) * total) < 1e-7


def test_slerp_batched_and_endpoints() -> None:
    rng = np.random.default_rng(0)
    q0 = tf.rotvec_to_quat_wxyz(rng.normal(size=(5, 24, 3)))
    q1 = tf.rotvec_to_quat_wxyz(rng.normal(size=(5, 24, 3)))
    assert tf.quat_slerp(q0, q1, np.full((5, 24), 0.5)).shape == (5, 24, 4)
    np.testing.assert_allclose(tf.quat_distance(tf.quat_slerp(q0, q1, 0.0), q0), 0, atol=1e-7)
    np.testing.assert_allclose(tf.quat_distance(tf.quat_slerp(q0, -q1, 1.0), q1), 0, atol=1e-7)
    # identical inputs (sin(omega) == 0) do not produce NaN
    assert np.all(np.isfinite(tf.quat_slerp(q0, q0, 0.3)))


@given(rotvecs, arrays(np.float64, (3,), elements=finite), rotvecs, arrays(np.float64, (3,), elements=finite))
def test_se3_compose_invert_apply(ra: np.ndarray, ta: np.ndarray, rb: np.ndarray, tb: np.ndarray) -> None:
    T_a_b = tf.make_transform(tf.rotvec_to_matrix(ra), ta)
    T_b_c = tf.make_transform(tf.rotvec_to_matrix(rb), tb)
    pts = np.random.default_rng(1).normal(size=(7, 3))
    T_a_c = tf.compose_transforms(T_a_b, T_b_c)
    np.testing.assert_allclose(
        tf.apply_transform(T_a_c, pts), tf.apply_transform(T_a_b, tf.apply_transform(T_b_c, pts)), atol=1e-9
    )
    np.testing.assert_allclose(tf.compose_transforms(T_a_b, tf.invert_transform(T_a_b)), np.eye(4), atol=1e-12)


def test_orthonormalize_projects_to_so3() -> None:
    rng = np.random.default_rng(2)
    R = tf.rotvec_to_matrix(rng.normal(size=(10, 3)))
    noisy = R + 1e-4 * rng.normal(size=R.shape)
    out = tf.orthonormalize(noisy)
    np.testing.assert_allclose(out @ np.swapaxes(out, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert np.all(tf.rotation_angle(np.swapaxes(out, -1, -2) @ R) < 1e-3)


def test_bad_shapes_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match=r"rotvec must have shape \(\.\.\., 3\), got \(4,\)"):
        tf.rotvec_to_matrix(np.zeros(4))
    with pytest.raises(ValueError, match="zero quaternion"):
        tf.quat_normalize(np.zeros(4))
