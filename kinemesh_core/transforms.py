"""Rotations and rigid transforms, vectorised over leading batch dimensions.

Conventions (see ``docs/conventions.md``):

* rotation vectors (axis-angle) ``rotvec : (..., 3)``, angle = norm in radians;
* rotation matrices ``R : (..., 3, 3)``;
* quaternions carry their order in the name: ``quat_wxyz`` (viser's order, used here)
  or ``quat_xyzw`` (scipy's order, only at that edge);
* homogeneous rigid transforms ``T : (..., 4, 4)`` named by frames, ``T_world_camera``
  maps camera coordinates into world coordinates.

Every function is stable near the identity (Taylor expansions below ``_SMALL``) and near a
half turn (the rotation-vector logarithm reads the axis from the symmetric part of ``R``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.typed import Array

__all__ = [
    "Array",
    "apply_transform",
    "compose_transforms",
    "invert_transform",
    "make_transform",
    "matrix_to_quat_wxyz",
    "matrix_to_rotvec",
    "orthonormalize",
    "quat_conjugate",
    "quat_distance",
    "quat_multiply",
    "quat_normalize",
    "quat_slerp",
    "quat_wxyz_to_matrix",
    "quat_wxyz_to_rotvec",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "rotation_angle",
    "rotvec_compose",
    "rotvec_to_matrix",
    "rotvec_to_quat_wxyz",
    "skew",
    "small_angle_matrix",
]


# Below this angle (radians) the closed forms lose precision; Taylor series take over.
_SMALL = 1e-6


def _as_float(x: ArrayLike, last: tuple[int, ...], name: str) -> Array:
    a = np.asarray(x, dtype=np.float64)
    if a.shape[a.ndim - len(last) :] != last or a.ndim < len(last):
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, last))}), got {a.shape}")
    return a


def skew(v: ArrayLike) -> Array:
    """Cross-product matrices ``[v]x`` such that ``[v]x @ w == cross(v, w)``.

    v : (..., 3) -> (..., 3, 3)
    """
    v = _as_float(v, (3,), "v")
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def rotvec_to_matrix(rotvec: ArrayLike) -> Array:
    """Rodrigues' formula. rotvec : (..., 3) -> R : (..., 3, 3)."""
    rv = _as_float(rotvec, (3,), "rotvec")
    theta2 = np.einsum("...i,...i->...", rv, rv)
    theta = np.sqrt(theta2)
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    # sin(t)/t and (1 - cos t)/t^2 with their Taylor series near 0.
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = skew(rv)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def rotation_angle(R: ArrayLike) -> Array:
    """Rotation angle in [0, pi] of rotation matrices R : (..., 3, 3) -> (...)."""
    R = _as_float(R, (3, 3), "R")
    # atan2 of |axis*sin| and cos is accurate over the whole range, unlike arccos near 0.
    s = 0.5 * np.linalg.norm(
        np.stack(
            [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
            axis=-1,
        ),
        axis=-1,
    )
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(s, c)


def matrix_to_rotvec(R: ArrayLike) -> Array:
    """Logarithm of rotation matrices, R : (..., 3, 3) -> rotvec : (..., 3), angle in [0, pi].

    Goes through the quaternion, whose extraction (Shepperd's method) is stable everywhere,
    including half turns.
    """
    return quat_wxyz_to_rotvec(matrix_to_quat_wxyz(R))


def rotvec_to_quat_wxyz(rotvec: ArrayLike) -> Array:
    """rotvec : (..., 3) -> unit quaternion (..., 4) in wxyz order with w >= 0 for angles <= pi."""
    rv = _as_float(rotvec, (3,), "rotvec")
    theta2 = np.einsum("...i,...i->...", rv, rv)
    theta = np.sqrt(theta2)
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    half_sinc = np.where(small, 0.5 - theta2 / 48.0, np.sin(0.5 * safe) / safe)
    w = np.cos(0.5 * theta)
    return np.concatenate([w[..., None], half_sinc[..., None] * rv], axis=-1)


def quat_wxyz_to_rotvec(quat_wxyz: ArrayLike) -> Array:
    """Unit quaternion (..., 4) wxyz -> rotvec (..., 3) with angle in [0, pi].

    q and -q give the same rotation vector (the hemisphere is chosen with w >= 0).
    """
    q = quat_normalize(quat_wxyz)
    q = np.where(q[..., :1] < 0.0, -q, q)
    w = q[..., 0]
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < _SMALL
    # angle / sin(angle/2) = 2 atan2(s, w) / s, which near s = 0 is 2 / w * (1 - s^2 / (3 w^2)).
    # Both branches are evaluated everywhere: the small-angle one must not divide by w = 0 (a half turn).
    wm = np.maximum(w, _SMALL)
    factor = np.where(small, 2.0 / wm * (1.0 - s * s / (3.0 * wm * wm)), angle / np.where(small, 1.0, s))
    return factor[..., None] * xyz


def quat_normalize(quat: ArrayLike) -> Array:
    """Scale quaternions (..., 4) to unit norm; a zero quaternion raises ValueError."""
    q = _as_float(quat, (4,), "quat")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("cannot normalise a zero quaternion")
    return q / n


def quat_wxyz_to_matrix(quat_wxyz: ArrayLike) -> Array:
    """Quaternion (..., 4) wxyz (normalised here) -> R : (..., 3, 3)."""
    q = quat_normalize(quat_wxyz)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat_wxyz(R: ArrayLike) -> Array:
    """R : (..., 3, 3) -> unit quaternion (..., 4) wxyz with w >= 0 (Shepperd's method)."""
    R = _as_float(R, (3, 3), "R")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate formulas; use the one with the largest pivot for each matrix.
    cand = np.stack(
        [
            np.stack(
                [1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
            ),
            np.stack(
                [
                    R[..., 2, 1] - R[..., 1, 2],
                    1 + m00 - m11 - m22,
                    R[..., 0, 1] + R[..., 1, 0],
                    R[..., 0, 2] + R[..., 2, 0],
                ],
                -1,
            ),
            np.stack(
                [
                    R[..., 0, 2] - R[..., 2, 0],
                    R[..., 0, 1] + R[..., 1, 0],
                    1 - m00 + m11 - m22,
                    R[..., 1, 2] + R[..., 2, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    R[..., 1, 0] - R[..., 0, 1],
                    R[..., 0, 2] + R[..., 2, 0],
                    R[..., 1, 2] + R[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                -1,
            ),
        ],
        axis=-2,
    )
    pivots = np.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(q)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_wxyz_to_xyzw(quat_wxyz: ArrayLike) -> Array:
    """Reorder (..., 4) wxyz -> xyzw (scipy's order)."""
    q = _as_float(quat_wxyz, (4,), "quat_wxyz")
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(quat_xyzw: ArrayLike) -> Array:
    """Reorder (..., 4) xyzw (scipy's order) -> wxyz."""
    q = _as_float(quat_xyzw, (4,), "quat_xyzw")
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def quat_multiply(q1_wxyz: ArrayLike, q2_wxyz: ArrayLike) -> Array:
    """Hamilton product q1 * q2 (apply q2 first), both wxyz, broadcast over batches."""
    a = _as_float(q1_wxyz, (4,), "q1_wxyz")
    b = _as_float(q2_wxyz, (4,), "q2_wxyz")
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conjugate(quat_wxyz: ArrayLike) -> Array:
    """Conjugate (the inverse for unit quaternions), wxyz."""
    q = _as_float(quat_wxyz, (4,), "quat_wxyz")
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_distance(q1_wxyz: ArrayLike, q2_wxyz: ArrayLike) -> Array:
    """Geodesic angle in [0, pi] between rotations; q and -q are the same rotation."""
    diff = quat_multiply(quat_conjugate(quat_normalize(q1_wxyz)), quat_normalize(q2_wxyz))
    # atan2 of the vector and scalar parts is accurate at 0 and at pi, unlike arccos(|<a, b>|).
    return 2.0 * np.arctan2(np.linalg.norm(diff[..., 1:], axis=-1), np.abs(diff[..., 0]))


def quat_slerp(q0_wxyz: ArrayLike, q1_wxyz: ArrayLike, t: ArrayLike) -> Array:
    """Spherical linear interpolation along the shorter arc.

    q0_wxyz, q1_wxyz : (..., 4); t : (...) in [0, 1] (extrapolation is allowed), broadcast.
    """
    a = quat_normalize(q0_wxyz)
    b = quat_normalize(q1_wxyz)
    t = np.asarray(t, dtype=np.float64)
    dot = np.einsum("...i,...i->...", a, b)
    # Shorter arc: flip b where the quaternions are in opposite hemispheres.
    b = np.where(dot[..., None] < 0.0, -b, b)
    dot = np.abs(dot)
    omega = np.arccos(np.clip(dot, -1.0, 1.0))
    so = np.sin(omega)
    near = so < 1e-9
    safe = np.where(near, 1.0, so)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * omega) / safe)
    w1 = np.where(near, t, np.sin(t * omega) / safe)
    return quat_normalize(w0[..., None] * a + w1[..., None] * b)


def rotvec_compose(rv1: ArrayLike, rv2: ArrayLike) -> Array:
    """Rotation vector of R(rv1) @ R(rv2)."""
    return quat_wxyz_to_rotvec(quat_multiply(rotvec_to_quat_wxyz(rv1), rotvec_to_quat_wxyz(rv2)))


def small_angle_matrix(delta: ArrayLike) -> Array:
    """First-order rotation ``I + [delta]x`` for small rotation vectors (Gauss-Newton updates)."""
    d = _as_float(delta, (3,), "delta")
    return np.broadcast_to(np.eye(3), (*d.shape[:-1], 3, 3)) + skew(d)


def orthonormalize(R: ArrayLike) -> Array:
    """Nearest rotation matrix (SVD, determinant +1) to each (..., 3, 3) matrix."""
    M = _as_float(R, (3, 3), "R")
    U, _, Vt = np.linalg.svd(M)
    D = np.ones((*M.shape[:-2], 3))
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def make_transform(R: ArrayLike, t: ArrayLike) -> Array:
    """Build T : (..., 4, 4) from R : (..., 3, 3) and t : (..., 3)."""
    R = _as_float(R, (3, 3), "R")
    t = _as_float(t, (3,), "t")
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*shape, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T: ArrayLike) -> Array:
    """Inverse of rigid transforms (..., 4, 4) using R^T (exact for rigid T)."""
    T = _as_float(T, (4, 4), "T")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def compose_transforms(*Ts: ArrayLike) -> Array:
    """Compose left to right: compose_transforms(T_a_b, T_b_c) == T_a_c."""
    if not Ts:
        raise ValueError("compose_transforms needs at least one transform")
    out = _as_float(Ts[0], (4, 4), "T")
    for T in Ts[1:]:
        out = out @ _as_float(T, (4, 4), "T")
    return out


def apply_transform(T: ArrayLike, points: ArrayLike) -> Array:
    """Map points (..., N, 3) or (N, 3) with T (..., 4, 4): ``R @ p + t``."""
    T = _as_float(T, (4, 4), "T")
    p = _as_float(points, (3,), "points")
    return np.einsum("...ij,...nj->...ni", T[..., :3, :3], p) + T[..., None, :3, 3]
