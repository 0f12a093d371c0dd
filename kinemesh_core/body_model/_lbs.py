"""Shape, linear blend skinning and normals (``docs/body_model.md``), as pure functions of the model arrays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core._numba import rotvec_to_matrix as fast_rotvec_to_matrix
from kinemesh_core.transforms import rotvec_to_matrix
from kinemesh_core.typed import Array

from ._kernels import HAVE_NUMBA, kinematics_kernel, normals_kernel, skin_kernel
from ._model import BodyModel

__all__ = [
    "PosedBody",
    "forward",
    "forward_batch",
    "global_transforms",
    "rest_joints",
    "shaped_vertices",
    "vertex_normals",
]


def _betas(model: BodyModel, betas: ArrayLike | None) -> Array:
    if betas is None:
        return np.zeros(model.n_betas)
    b = np.asarray(betas, dtype=np.float64)
    if b.ndim != 1 or b.shape[0] > model.n_betas:
        raise ValueError(f"betas must have shape (B,) with B <= {model.n_betas}, got {b.shape}")
    if b.shape[0] < model.n_betas:  # fewer betas than the model has: the rest are zero (as SMPL tools do)
        b = np.concatenate([b, np.zeros(model.n_betas - b.shape[0])])
    if not np.all(np.isfinite(b)):
        raise ValueError("betas contain NaN or inf")
    return b


def _pose(model: BodyModel, pose: ArrayLike | None, batch: bool = False) -> Array:
    J = model.n_joints
    if pose is None:
        return np.zeros((J, 3))
    p = np.asarray(pose, dtype=np.float64)
    want = (J, 3)
    if batch:
        if p.ndim != 3 or p.shape[1:] != want:
            raise ValueError(f"poses must have shape (T, J={J}, 3) (local rotation vectors), got {p.shape}")
    elif p.shape != want:
        if p.shape == (3 * J,):
            p = p.reshape(J, 3)
        else:
            raise ValueError(f"pose must have shape (J={J}, 3) (local rotation vectors), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("pose contains NaN or inf")
    return p


def _transl(t: ArrayLike | None, shape: tuple[int, ...]) -> Array:
    if t is None:
        return np.zeros(shape)
    a = np.asarray(t, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"transl must have shape {shape}, got {a.shape}")
    return a


def shaped_vertices(model: BodyModel, betas: ArrayLike | None) -> Array:
    """Rest mesh of a shape, ``v_template + shapedirs @ betas``.

    betas : (B,) (fewer than the model's B are zero-padded) -> (V, 3) float64
    """
    b = _betas(model, betas)
    # A take is fitted with one shape, thousands of times: keep the last shape's rest mesh (read-only, so a
    # caller cannot change the cached copy; one entry, replaced whole, so threads see one or the other).
    key = b.tobytes()
    last = model._cache.get("shaped_last")
    if last is not None and last[0] == key:
        return last[1]
    v = model.v_template + (model._derived("shapedirs_flat") @ b).reshape(-1, 3)
    v.setflags(write=False)
    model._cache["shaped_last"] = (key, v)
    return v


def rest_joints(model: BodyModel, betas: ArrayLike | None) -> Array:
    """Rest joints of a shape: ``J_template + J_shapedirs @ betas`` when present, else the regressor
    on the shaped rest mesh (both linear in the betas, so computed the same way). -> (J, 3)"""
    b = _betas(model, betas)
    return model._derived("J_rest_mean") + model._derived("J_shape_basis") @ b


def global_transforms(parents: NDArray[np.int64], R_local: Array, joints_rest: Array) -> Array:
    """Forward kinematics ``G_k = G_parent(k) · [R_k | J_k − J_parent(k)]``, ``G_0 = [R_0 | J_0]``.

    R_local : (..., J, 3, 3), joints_rest : (J, 3) -> G : (..., J, 4, 4) (no root translation)
    """
    batch = R_local.shape[:-3]
    J = R_local.shape[-3]
    G = np.zeros((*batch, J, 4, 4))
    G[..., 3, 3] = 1.0
    G[..., 0, :3, :3] = R_local[..., 0, :, :]
    G[..., 0, :3, 3] = joints_rest[0]
    for k in range(1, J):
        p = int(parents[k])
        Rp = G[..., p, :3, :3]
        G[..., k, :3, :3] = Rp @ R_local[..., k, :, :]
        G[..., k, :3, 3] = G[..., p, :3, 3] + Rp @ (joints_rest[k] - joints_rest[p])
    return G


def _cross(a: Array, b: Array) -> Array:
    """Cross product over the last axis, written out (np.cross is several times slower on big arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def _incidence_normals(incidence: object, vertices: Array, faces: NDArray[np.int64]) -> Array:
    v0 = vertices[..., faces[:, 0], :]
    fn = _cross(vertices[..., faces[:, 1], :] - v0, vertices[..., faces[:, 2], :] - v0)  # 2 × area-weighted
    if vertices.ndim == 2:
        n = np.asarray(incidence @ fn)  # type: ignore[operator]
    else:
        lead = vertices.shape[:-2]
        F = faces.shape[0]
        flat = np.moveaxis(fn.reshape(-1, F, 3), 0, 1).reshape(F, -1)
        n = np.moveaxis((incidence @ flat).reshape(-1, int(np.prod(lead)), 3), 1, 0).reshape(*lead, -1, 3)  # type: ignore[operator]
    norm = np.sqrt(np.einsum("...a,...a->...", n, n))
    # Vertices in no face (or only degenerate ones) keep a zero normal: 0 × (1 / tiny) = 0, no NaN.
    return np.asarray(n * (1.0 / np.maximum(norm, 1e-300))[..., None])


def vertex_normals(vertices: ArrayLike, faces: ArrayLike) -> Array:
    """Unit vertex normals from area-weighted face normals.

    vertices : (..., V, 3), faces : (F, 3) int (counter-clockwise seen from outside) -> (..., V, 3);
    vertices in no face get a zero vector.
    """
    import scipy.sparse

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim < 2 or v.shape[-1] != 3:
        raise ValueError(f"vertices must have shape (..., V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    V = v.shape[-2]
    if f.size and (f.min() < 0 or f.max() >= V):
        raise ValueError(f"faces index vertices outside [0, {V})")
    F = f.shape[0]
    inc = scipy.sparse.csr_matrix((np.ones(3 * F), (f.ravel(), np.repeat(np.arange(F), 3))), shape=(V, F))
    return _incidence_normals(inc, v, f)


@dataclass(frozen=True, eq=False)
class PosedBody:
    """The result of :func:`forward`.

    Attributes
    ----------
    vertices : (V, 3) posed vertices (model frame rotated by the root, plus ``transl``: the world).
    normals : (V, 3) unit area-weighted vertex normals of ``vertices``.
    joints : (J, 3) posed joint positions.
    T_world_joint : (J, 4, 4) global rotation of each joint, translation = its posed position.
    skinning : (J, 4, 4) LBS matrices ``A_k = G_k · [I | −J_k]`` including the root translation,
        so that ``vertices[i] = Σ_k weights[i, k] · A_k · [rest_vertices[i]; 1]``.
    rotations_local : (J, 3, 3) local rotation matrices of ``pose``.
    rest_vertices : (V, 3) shaped rest mesh plus pose blendshapes.
    rest_joints : (J, 3) rest joints of ``betas``.
    betas : (B,), pose : (J, 3), transl : (3,) the parameters.
    """

    vertices: Array
    normals: Array
    joints: Array
    T_world_joint: Array
    skinning: Array
    rotations_local: Array
    rest_vertices: Array
    rest_joints: Array
    betas: Array
    pose: Array
    transl: Array


def _apply_blended(M: Array, v: Array) -> Array:
    """Apply per-vertex 3×4 matrices M (..., V, 3, 4) to points v (..., V, 3), written out for speed."""
    x, y, z = v[..., 0, None], v[..., 1, None], v[..., 2, None]
    return np.asarray(M[..., 0] * x + M[..., 1] * y + M[..., 2] * z + M[..., 3])


def _pose_feature(R_local: Array) -> Array:
    """SMPL's pose-corrective input ``(R_k − I)`` for the non-root joints, flattened. (..., J, 3, 3) -> (..., 9(J−1))"""
    d = R_local[..., 1:, :, :] - np.eye(3)
    return d.reshape(*R_local.shape[:-3], -1)


def forward(
    model: BodyModel,
    betas: ArrayLike | None = None,
    pose: ArrayLike | None = None,
    transl: ArrayLike | None = None,
    *,
    compute_normals: bool = True,
) -> PosedBody:
    """Pose and shape the model (SMPL: blendshapes, then linear blend skinning).

    Parameters
    ----------
    betas : (B,) shape coefficients (``None``: mean shape).
    pose : (J, 3) local rotation vectors; ``pose[0]`` is the root's global orientation, which also
        carries the model-to-world axis change (see ``Y_UP_TO_Z_UP_ROTVEC``). ``None``: rest pose.
    transl : (3,) root translation added to everything (``None``: zero).
    compute_normals : skip the normals (zeros) when the caller does not need them.

    Returns
    -------
    PosedBody
    """
    b = _betas(model, betas)
    p = _pose(model, pose)
    t = _transl(transl, (3,))
    R = fast_rotvec_to_matrix(p)
    v_rest = shaped_vertices(model, b)
    pdf = model._derived("posedirs_flat")
    if pdf is not None:
        v_rest = v_rest + (pdf @ _pose_feature(R)).reshape(-1, 3)
    j_rest = rest_joints(model, b)
    if HAVE_NUMBA:
        G, A = kinematics_kernel(model, R, j_rest, t)
    else:
        G = global_transforms(model.parents, R, j_rest)
        G[:, :3, 3] += t
        A = G.copy()
        A[:, :3, 3] -= np.einsum("kab,kb->ka", G[:, :3, :3], j_rest)
    if HAVE_NUMBA:  # the compiled sparse kernels (._kernels): the same values to rounding
        verts = skin_kernel(model, A, v_rest)
    else:
        # Blend the 3×4 matrices per vertex, then apply: (V, J) @ (J, 12) is one BLAS call.
        M = (model.weights @ A[:, :3, :].reshape(-1, 12)).reshape(-1, 3, 4)
        verts = _apply_blended(M, v_rest)
    if compute_normals:
        if HAVE_NUMBA:
            normals = normals_kernel(model, verts)
        else:
            normals = _incidence_normals(model._derived("vertex_face_incidence"), verts, model.faces)
    else:
        normals = np.zeros_like(verts)
    return PosedBody(
        vertices=verts,
        normals=normals,
        joints=G[:, :3, 3].copy(),
        T_world_joint=G,
        skinning=A,
        rotations_local=R,
        rest_vertices=v_rest,
        rest_joints=j_rest,
        betas=b,
        pose=p,
        transl=t,
    )


def joints_batch(
    model: BodyModel,
    betas: ArrayLike | None,
    poses: ArrayLike,
    transl: ArrayLike | None = None,
) -> Array:
    """The joints (T, J, 3) of :func:`forward_batch` without skinning the vertices: the kinematic chain only (a
    60 Hz take's joints in milliseconds instead of a second). betas : (B,) one shape for all frames."""
    P = _pose(model, poses, batch=True)
    t = _transl(transl, (P.shape[0], 3))
    b_arr = None if betas is None else np.asarray(betas, dtype=np.float64)
    if b_arr is not None and b_arr.ndim != 1:
        raise ValueError(f"betas must be (B,), got {b_arr.shape}")
    G = global_transforms(model.parents, rotvec_to_matrix(P), rest_joints(model, _betas(model, b_arr)))
    G[..., :3, 3] += t[:, None, :]
    return G[..., :3, 3].copy()


def forward_batch(
    model: BodyModel,
    betas: ArrayLike | None,
    poses: ArrayLike,
    transl: ArrayLike | None = None,
) -> tuple[Array, Array]:
    """Vectorised :func:`forward` over T frames of one subject (no normals).

    betas : (B,) one shape for all frames, or (T, B); poses : (T, J, 3); transl : (T, 3)
    -> vertices (T, V, 3), joints (T, J, 3)
    """
    P = _pose(model, poses, batch=True)
    T = P.shape[0]
    t = _transl(transl, (T, 3))
    b_arr = None if betas is None else np.asarray(betas, dtype=np.float64)
    R = rotvec_to_matrix(P)  # (T, J, 3, 3)
    if b_arr is not None and b_arr.ndim == 2:
        if b_arr.shape[0] != T:
            raise ValueError(f"betas must be (B,) or (T={T}, B), got {b_arr.shape}")
        bb = np.stack([_betas(model, x) for x in b_arr])
        v_rest = model.v_template + (bb @ model._derived("shapedirs_flat").T).reshape(T, -1, 3)
        j_rest_t = model._derived("J_rest_mean") + np.einsum("jcb,tb->tjc", model._derived("J_shape_basis"), bb)
        G = np.stack([global_transforms(model.parents, R[i], j_rest_t[i]) for i in range(T)])
    else:
        b = _betas(model, b_arr)
        v_rest = np.broadcast_to(shaped_vertices(model, b), (T, model.n_vertices, 3))
        j_rest_t = np.broadcast_to(rest_joints(model, b), (T, model.n_joints, 3))
        G = global_transforms(model.parents, R, j_rest_t[0])
    pdf = model._derived("posedirs_flat")
    if pdf is not None:
        v_rest = v_rest + (_pose_feature(R) @ pdf.T).reshape(T, -1, 3)
    G[..., :3, 3] += t[:, None, :]
    A = G[..., :3, :].copy()
    A[..., :3, 3] -= np.einsum("tkab,tkb->tka", G[..., :3, :3], j_rest_t)
    J = model.n_joints
    # One (V, J) @ (J, T·12) product blends every frame's matrices.
    M = (model.weights @ A.reshape(T, J, 12).transpose(1, 0, 2).reshape(J, T * 12)).reshape(-1, T, 3, 4)
    verts = _apply_blended(M.transpose(1, 0, 2, 3), v_rest)
    return verts, G[..., :3, 3].copy()
