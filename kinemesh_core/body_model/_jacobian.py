"""Analytic Jacobians of posed vertices (``docs/body_model.md``, Jacobians), for Gauss–Newton fitting.

Parameterisation of the pose update (what the fitter applies):

* columns ``0:3`` — root translation ``transl``;
* columns ``3 + 3k : 6 + 3k`` — an increment ``δ_k`` applied on the **right** of joint k's local
  rotation, ``R_local_k ← R_local_k @ exp([δ_k]×)``; update ``pose[k] = rotvec(R_local_k @ exp(δ_k))``.

Right-multiplying the local rotation is the same as rotating joint k's whole subtree about the posed
joint centre ``c_k`` by the world-frame axis ``G_k δ_k`` (``G_k`` the joint's global rotation). With
``x_ij = A_j [T_i; 1]`` the vertex as moved by joint j alone, ``a_ik = Σ_{j ∈ subtree(k)} w_ij x_ij`` and
``s_ik = Σ_{j ∈ subtree(k)} w_ij``::

    ∂v_i/∂δ_k = −[a_ik − s_ik c_k]× · G_k

so one matrix product with the per-model subtree mask gives every joint at once. Pose blendshapes
(real SMPL files) are ignored in the pose Jacobian — their effect on a Gauss–Newton step is second
order; the default model has none, so there the Jacobian is exact. The shape Jacobian is exact
(shape moves the rest vertices and, through the rest joints, every posed joint).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.typed import Array

from ._lbs import PosedBody
from ._model import BodyModel

__all__ = ["point_to_plane_jacobian", "pose_jacobian", "shape_jacobian"]


def _ids(model: BodyModel, posed: PosedBody, vertex_ids: ArrayLike) -> NDArray[np.intp]:
    if posed.rest_vertices.shape != (model.n_vertices, 3) or posed.skinning.shape != (model.n_joints, 4, 4):
        raise ValueError(
            f"posed body does not belong to this model: rest_vertices {posed.rest_vertices.shape}, "
            f"skinning {posed.skinning.shape}, model has V={model.n_vertices}, J={model.n_joints}"
        )
    ids = np.asarray(vertex_ids)
    if ids.ndim != 1 or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
        raise ValueError(f"vertex_ids must be a 1-D integer array, got shape {ids.shape} dtype {ids.dtype}")
    ids = ids.astype(np.intp, copy=False)
    if ids.size and (ids.min() < 0 or ids.max() >= model.n_vertices):
        raise ValueError(f"vertex_ids must lie in [0, {model.n_vertices}), got range [{ids.min()}, {ids.max()}]")
    return ids


def _lever_arms(model: BodyModel, posed: PosedBody, ids: NDArray[np.intp]) -> Array:
    """d_ik = a_ik − s_ik c_k as (n, 3, J): the subtree-weighted vertex about each posed joint centre.

    Laid out (n, 3, J) so both products are single 2-D BLAS calls: x = [T_i; 1] · A (n × 4 @ 4 × 3J) and
    a = (w ∘ x) · S ((3n) × J @ J × J, S the subtree mask). Few, in-place temporaries: at these sizes
    fresh allocations (page faults) cost more than the arithmetic.
    """
    J = model.n_joints
    n = ids.shape[0]
    T_h = np.empty((n, 4))
    T_h[:, :3] = posed.rest_vertices[ids]
    T_h[:, 3] = 1.0
    A = posed.skinning[:, :3, :].transpose(2, 1, 0).reshape(4, 3 * J)  # column c·J + j
    w = model.weights[ids]  # (n, J)
    x = T_h @ A  # x_ij, (n, 3J)
    x.reshape(n, 3, J)[:] *= w[:, None, :]  # w_ij x_ij
    S = model._derived("subtree")  # (J, J): S[j, k] = j in subtree(k)
    a = (x.reshape(3 * n, J) @ S).reshape(n, 3, J)
    s = w @ S  # (n, J)
    c = posed.joints
    for k in range(3):
        a[:, k, :] -= s * c[:, k]
    return a


def _rows_flat(posed: PosedBody) -> Array:
    """(3, 3J) with ``[c, 3k + m] = G_k[c, m]`` (row c of each joint's global rotation, side by side)."""
    Rg = posed.T_world_joint[:, :3, :3]
    return np.ascontiguousarray(Rg.transpose(1, 0, 2).reshape(3, -1))


def _out(out: Array | None, shape: tuple[int, ...]) -> Array:
    if out is None:
        return np.empty(shape)
    if out.shape != shape or out.dtype != np.float64:
        raise ValueError(f"out must be a float64 array of shape {shape}, got {out.dtype} {out.shape}")
    return out


def pose_jacobian(model: BodyModel, posed: PosedBody, vertex_ids: ArrayLike, *, out: Array | None = None) -> Array:
    """∂v_i/∂(transl, δ_0..δ_{J−1}) for the chosen posed vertices.

    Parameters
    ----------
    model : the model ``posed`` was computed with.
    posed : result of :func:`forward`.
    vertex_ids : (n,) int vertex indices.
    out : optional (n, 3, 3 + 3J) float64 array to write into (saves an allocation per call).

    Returns
    -------
    (n, 3, 3 + 3J) float64 — see the module docstring for the column layout.
    """
    ids = _ids(model, posed, vertex_ids)
    J = model.n_joints
    n = ids.shape[0]
    d = _lever_arms(model, posed, ids)
    res = _out(out, (n, 3, 3 + 3 * J))
    res[:, :, :3] = np.eye(3)
    # −[d]× G_k, written out: rows of [d]× are (0, −d2, d1), (d2, 0, −d0), (−d1, d0, 0). Each d_c is
    # repeated to (n, 3J) so every product runs over a contiguous 3J-long row (NumPy is slow on
    # broadcasts whose innermost axis has length 3).
    Rf = _rows_flat(posed)  # (3, 3J): Rf[c, 3k + m] = G_k[c, m]
    r = [np.repeat(d[:, c, :], 3, axis=1) for c in range(3)]  # r[c][:, 3k + m] = d[:, c, k]
    tmp = np.empty((n, 3 * J))
    for row, (p, q) in enumerate(((2, 1), (0, 2), (1, 0))):
        # row 0: d2 G[1] − d1 G[2]; row 1: d0 G[2] − d2 G[0]; row 2: d1 G[0] − d0 G[1]
        dst = res[:, row, 3:]
        np.multiply(r[p], Rf[(row + 1) % 3], out=dst)
        np.multiply(r[q], Rf[(row + 2) % 3], out=tmp)
        dst -= tmp
    return res


def point_to_plane_jacobian(
    model: BodyModel,
    posed: PosedBody,
    vertex_ids: ArrayLike,
    normals: ArrayLike,
    *,
    out: Array | None = None,
) -> Array:
    """∂(n_iᵀ v_i)/∂(transl, δ) with the normals held constant (point-to-plane residual rows).

    vertex_ids : (n,), normals : (n, 3) -> (n, 3 + 3J); column layout as :func:`pose_jacobian`.
    Row i is ``[n_iᵀ, ((d_ik × n_i)ᵀ G_k)_k]`` (the documented ``((a_ik − s_ik c_k) × n_i)ᵀ``, converted
    to the local increment through the joint's global rotation). ``out``: optional (n, 3 + 3J) float64.
    """
    ids = _ids(model, posed, vertex_ids)
    nrm = np.asarray(normals, dtype=np.float64)
    if nrm.shape != (ids.shape[0], 3):
        raise ValueError(f"normals must have shape (n={ids.shape[0]}, 3), got {nrm.shape}")
    J = model.n_joints
    n = ids.shape[0]
    d = _lever_arms(model, posed, ids)
    d0, d1, d2 = d[:, 0], d[:, 1], d[:, 2]  # (n, J)
    n0, n1, n2 = nrm[:, 0, None], nrm[:, 1, None], nrm[:, 2, None]  # (n, 1)
    Rf = _rows_flat(posed)
    res = _out(out, (n, 3 + 3 * J))
    res[:, :3] = nrm
    # (d × n)ᵀ G_k = Σ_c (d × n)_c · row c of G_k, with (d × n)_c repeated over the 3 columns of joint k
    blk = res[:, 3:]
    tmp = np.empty((n, 3 * J))
    np.multiply(np.repeat(d1 * n2 - d2 * n1, 3, axis=1), Rf[0], out=blk)
    np.multiply(np.repeat(d2 * n0 - d0 * n2, 3, axis=1), Rf[1], out=tmp)
    blk += tmp
    np.multiply(np.repeat(d0 * n1 - d1 * n0, 3, axis=1), Rf[2], out=tmp)
    blk += tmp
    return res


def shape_jacobian(model: BodyModel, posed: PosedBody, vertex_ids: ArrayLike) -> Array:
    """∂v_i/∂β for the chosen posed vertices (pose held fixed). vertex_ids : (n,) -> (n, 3, B).

    ``v_i = Σ_j w_ij (G_j (T_i − J_j) + g_j)``: betas move the rest vertex ``T_i`` (``shapedirs``)
    and every rest joint ``J_j``, hence every posed joint position ``g_j``.
    """
    ids = _ids(model, posed, vertex_ids)
    J = model.n_joints
    JS = model._derived("J_shape_basis")  # (J, 3, B)
    Rg = posed.T_world_joint[:, :3, :3]
    dg = np.empty_like(JS)
    dg[0] = JS[0]
    par = model.parents
    for k in range(1, J):
        p = int(par[k])
        dg[k] = dg[p] + Rg[p] @ (JS[k] - JS[p])
    D = dg - Rg @ JS  # (J, 3, B)
    w = model.weights[ids]
    Rw = (w @ Rg.reshape(J, 9)).reshape(-1, 3, 3)  # blended rotations Σ_j w_ij G_j
    S_i = model.shapedirs[ids]  # (n, 3, B)
    out = (w @ D.reshape(J, -1)).reshape(-1, 3, D.shape[2])
    for a in range(3):  # Rw @ S_i, written out (batched 3×3 matmuls are slow in NumPy)
        out += Rw[:, :, a, None] * S_i[:, None, a, :]
    return np.asarray(out)
