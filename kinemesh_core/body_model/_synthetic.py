"""Tiny deterministic body models for fast tests (closed ellipsoid parts on a joint tree)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.typed import Array

from ._model import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel

__all__ = ["synthetic_model", "synthetic_smpl_like"]


def _unit_sphere(n_lat: int, n_lon: int) -> tuple[Array, NDArray[np.int64]]:
    """UV sphere with poles; faces counter-clockwise seen from outside. Symmetric about the centre."""
    verts = [np.array([0.0, 0.0, 1.0])]
    for i in range(1, n_lat + 1):
        th = np.pi * i / (n_lat + 1)
        for j in range(n_lon):
            ph = 2.0 * np.pi * j / n_lon
            verts.append(np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)]))
    verts.append(np.array([0.0, 0.0, -1.0]))
    V = np.array(verts)
    south = len(verts) - 1

    def ring(i: int, j: int) -> int:
        return 1 + (i - 1) * n_lon + (j % n_lon)

    faces = []
    for j in range(n_lon):
        faces.append((0, ring(1, j), ring(1, j + 1)))
        faces.append((south, ring(n_lat, j + 1), ring(n_lat, j)))
    for i in range(1, n_lat):
        for j in range(n_lon):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1)
            faces.append((a, c, d))
            faces.append((a, d, b))
    return V, np.array(faces, dtype=np.int64)


def _frame(axis: Array) -> Array:
    """Rotation whose third column is ``axis`` (unit), determinant +1."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _build(
    joints: Array,
    parents: tuple[int, ...],
    blob_radius: Array,
    seg_radius: Array,
    n_lat: int,
    n_lon: int,
) -> tuple[Array, NDArray[np.int64], Array, Array, Array]:
    """Vertices, faces, weights, per-vertex part centre (for radial shape directions), joint regressor.

    Each joint gets a rigid sphere (weight 1, centred on the joint, so its vertex mean is the joint);
    each bone parent→child gets an ellipsoid driven by the parent, blending into the child near the
    child end (so skinning mixes joints there).
    """
    J = len(parents)
    us, uf = _unit_sphere(n_lat, n_lon)
    verts: list[Array] = []
    faces: list[NDArray[np.int64]] = []
    weights: list[Array] = []
    centres: list[Array] = []
    regressor = np.zeros((J, 0))
    offset = 0
    reg_blocks = []
    for k in range(J):
        v = joints[k] + blob_radius[k] * us
        w = np.zeros((len(v), J))
        w[:, k] = 1.0
        r = np.zeros((J, len(v)))
        r[k] = 1.0 / len(v)
        verts.append(v)
        faces.append(uf + offset)
        weights.append(w)
        centres.append(np.broadcast_to(joints[k], v.shape))
        reg_blocks.append(r)
        offset += len(v)
        p = parents[k]
        if p < 0:
            continue
        axis = joints[k] - joints[p]
        length = float(np.linalg.norm(axis))
        Rf = _frame(axis)
        c = 0.5 * (joints[k] + joints[p])
        scale = np.array([seg_radius[k], seg_radius[k], 0.5 * length])
        v = c + (us * scale) @ Rf.T
        u = np.clip((v - joints[p]) @ (axis / length) / length, 0.0, 1.0)
        wk = 0.5 * np.clip((u - 0.6) / 0.4, 0.0, 1.0)  # child share rises to 1/2 at the child joint
        w = np.zeros((len(v), J))
        w[:, p] = 1.0 - wk
        w[:, k] = wk
        verts.append(v)
        faces.append(uf + offset)
        weights.append(w)
        centres.append(c + np.outer(u - 0.5, axis))  # nearest point on the bone axis
        reg_blocks.append(np.zeros((J, len(v))))
        offset += len(v)
    regressor = np.concatenate(reg_blocks, axis=1)
    return (
        np.concatenate(verts),
        np.concatenate(faces),
        np.concatenate(weights),
        np.concatenate(centres),
        regressor,
    )


def _shape_space(verts: Array, centres: Array, joints: Array, n_betas: int, seed: int) -> tuple[Array, Array]:
    """Shape directions: beta 0 scales about the origin (height), beta 1 changes girth, the others are
    random small linear warps; joints follow the same warps (girth leaves them in place)."""
    rng = np.random.default_rng(seed)
    V, J = len(verts), len(joints)
    sd = np.zeros((V, 3, n_betas))
    jsd = np.zeros((J, 3, n_betas))
    for b in range(n_betas):
        if b == 0:
            M = 0.05 * np.eye(3)
        elif b == 1:
            sd[:, :, b] = 0.15 * (verts - centres)
            continue
        else:
            M = 0.03 * rng.standard_normal((3, 3))
        sd[:, :, b] = verts @ M.T
        jsd[:, :, b] = joints @ M.T
    return sd, jsd


def synthetic_model(n_betas: int = 4, seed: int = 0, *, with_posedirs: bool = False) -> BodyModel:
    """A tiny 5-joint tree (root, spine, head, arm, leg) of ellipsoid parts, ~400 vertices, y-up.

    Uses a dense ``J_regressor`` (each joint is the mean of its rigid sphere) rather than
    ``J_template``. ``with_posedirs`` adds small random pose correctives to exercise that path.
    Deterministic for a given ``(n_betas, seed)``.
    """
    if n_betas < 1:
        raise ValueError(f"n_betas must be >= 1, got {n_betas}")
    parents = (-1, 0, 1, 1, 0)
    joints = np.array([[0.0, 1.0, 0.0], [0.0, 1.3, 0.02], [0.0, 1.6, 0.0], [0.3, 1.35, 0.0], [0.1, 0.6, 0.05]])
    blob = np.array([0.08, 0.06, 0.09, 0.04, 0.05])
    seg = np.array([0.0, 0.1, 0.05, 0.04, 0.06])
    v, f, w, cen, reg = _build(joints, parents, blob, seg, n_lat=5, n_lon=8)
    sd, _ = _shape_space(v, cen, joints, n_betas, seed)
    posedirs = None
    if with_posedirs:
        rng = np.random.default_rng(seed + 1)
        posedirs = 0.01 * rng.standard_normal((len(v), 3, 9 * (len(parents) - 1)))
    return BodyModel(
        v_template=v,
        shapedirs=sd,
        posedirs=posedirs,
        J_regressor=reg,
        J_template=None,
        J_shapedirs=None,
        weights=w,
        parents=np.array(parents),
        faces=f,
        joint_names=("root", "spine", "head", "arm", "leg"),
        up_axis="y",
        name=f"synthetic-5 (seed {seed})",
    )


# Rest joint offsets from the parent (metres, y-up, facing +z, left = +x), SMPL-like, A-pose arms.
_S = np.sqrt(0.5)
_SMPL_LIKE_OFFSETS = np.array(
    [
        [0.0, 0.93, 0.0],  # pelvis (feet on y = 0)
        [0.07, -0.09, 0.0],  # left_hip
        [-0.07, -0.09, 0.0],  # right_hip
        [0.0, 0.11, -0.02],  # spine1
        [0.02, -0.38, 0.0],  # left_knee
        [-0.02, -0.38, 0.0],  # right_knee
        [0.0, 0.13, 0.0],  # spine2
        [0.0, -0.40, -0.03],  # left_ankle
        [0.0, -0.40, -0.03],  # right_ankle
        [0.0, 0.06, 0.02],  # spine3
        [0.0, -0.05, 0.12],  # left_foot
        [0.0, -0.05, 0.12],  # right_foot
        [0.0, 0.21, -0.03],  # neck
        [0.08, 0.12, 0.0],  # left_collar
        [-0.08, 0.12, 0.0],  # right_collar
        [0.0, 0.09, 0.05],  # head
        [0.10, 0.03, 0.0],  # left_shoulder
        [-0.10, 0.03, 0.0],  # right_shoulder
        [0.26 * _S, -0.26 * _S, 0.0],  # left_elbow
        [-0.26 * _S, -0.26 * _S, 0.0],  # right_elbow
        [0.25 * _S, -0.25 * _S, 0.0],  # left_wrist
        [-0.25 * _S, -0.25 * _S, 0.0],  # right_wrist
        [0.08 * _S, -0.08 * _S, 0.0],  # left_hand
        [-0.08 * _S, -0.08 * _S, 0.0],  # right_hand
    ]
)
_SMPL_LIKE_BLOB = np.array(
    [
        0.13,
        0.08,
        0.08,
        0.12,
        0.06,
        0.06,
        0.13,
        0.045,
        0.045,
        0.13,
        0.04,
        0.04,
        0.055,
        0.05,
        0.05,
        0.1,
        0.055,
        0.055,
        0.045,
        0.045,
        0.035,
        0.035,
        0.04,
        0.04,
    ]
)
_SMPL_LIKE_SEG = np.array(
    [
        0.0,
        0.1,
        0.1,
        0.13,
        0.075,
        0.075,
        0.14,
        0.055,
        0.055,
        0.14,
        0.045,
        0.045,
        0.06,
        0.06,
        0.06,
        0.06,
        0.06,
        0.06,
        0.05,
        0.05,
        0.04,
        0.04,
        0.035,
        0.035,
    ]
)


def synthetic_smpl_like(n_betas: int = 10, seed: int = 0) -> BodyModel:
    """A 24-joint model with SMPL's joint names and parents, human proportions (1.75 m), y-up,
    facing +z, A-pose arms, feet on y = 0; ~2.6k vertices of closed ellipsoid parts.

    Uses ``J_template`` + ``J_shapedirs`` like the default model. Beta 0 scales height (~5 % per
    unit), beta 1 girth, the rest are small random warps. Deterministic for ``(n_betas, seed)``.
    """
    if n_betas < 1:
        raise ValueError(f"n_betas must be >= 1, got {n_betas}")
    J = len(SMPL_PARENTS)
    joints = np.zeros((J, 3))
    for k in range(J):
        joints[k] = _SMPL_LIKE_OFFSETS[k] + (joints[SMPL_PARENTS[k]] if SMPL_PARENTS[k] >= 0 else 0.0)
    v, f, w, cen, _ = _build(joints, SMPL_PARENTS, _SMPL_LIKE_BLOB, _SMPL_LIKE_SEG, n_lat=5, n_lon=8)
    sd, jsd = _shape_space(v, cen, joints, n_betas, seed)
    return BodyModel(
        v_template=v,
        shapedirs=sd,
        posedirs=None,
        J_regressor=None,
        J_template=joints,
        J_shapedirs=jsd,
        weights=w,
        parents=np.array(SMPL_PARENTS),
        faces=f,
        joint_names=SMPL_JOINT_NAMES,
        up_axis="y",
        name=f"synthetic-smpl-like (seed {seed})",
    )
