"""Analytic Jacobians of posed vertices (DESIGN 4.2), for Gauss–Newton fitting.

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

from ._lbs import PosedBody
from ._model import BodyModel

__all__ = ["point_to_plane_jacobian", "pose_jacobian", "shape_jacobian"]

FloatArray = NDArray[np.float64]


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


def _lever_arms(model: BodyModel, posed: PosedBody, ids: NDArray[np.intp]) -> FloatArray:
    """d_ik = a_ik − s_ik c_k : (n, J, 3), the subtree-weighted vertex about each posed joint centre."""
    J = model.n_joints
    n = ids.shape[0]
    T_h = np.empty((n, 4))
    T_h[:, :3] = posed.rest_vertices[ids]
    T_h[:, 3] = 1.0
    x = (T_h @ posed.skinning[:, :3, :].reshape(3 * J, 4).T).reshape(n, J, 3)  # x_ij, one BLAS call
    w = model.weights[ids]  # (n, J)
    S = model._derived("subtree")  # (J, J): S[j, k] = j in subtree(k)
    wx = (w[:, :, None] * x).transpose(0, 2, 1)  # (n, 3, J)
    a = (wx @ S).transpose(0, 2, 1)  # (n, J, 3)
    s = w @ S  # (n, J)
    return np.asarray(a - s[:, :, None] * posed.joints[None, :, :])


def pose_jacobian(model: BodyModel, posed: PosedBody, vertex_ids: ArrayLike) -> FloatArray:
    """∂v_i/∂(transl, δ_0..δ_{J−1}) for the chosen posed vertices.

    Parameters
    ----------
    model : the model ``posed`` was computed with.
    posed : result of :func:`forward`.
    vertex_ids : (n,) int vertex indices.

    Returns
    -------
    (n, 3, 3 + 3J) float64 — see the module docstring for the column layout.
    """
    ids = _ids(model, posed, vertex_ids)
    J = model.n_joints
    n = ids.shape[0]
    d = _lever_arms(model, posed, ids)
    Rg = posed.T_world_joint[:, :3, :3]  # (J, 3, 3)
    out = np.zeros((n, 3, 3 + 3 * J))
    out[:, 0, 0] = out[:, 1, 1] = out[:, 2, 2] = 1.0
    # −[d]× R, written out: row a of [d]× is (0, −d2, d1), (d2, 0, −d0), (−d1, d0, 0).
    d0, d1, d2 = d[..., 0, None], d[..., 1, None], d[..., 2, None]  # (n, J, 1)
    R0, R1, R2 = Rg[None, :, 0, :], Rg[None, :, 1, :], Rg[None, :, 2, :]  # (1, J, 3) rows of R
    blk = out[:, :, 3:].reshape(n, 3, J, 3)
    blk[:, 0] = d2 * R1 - d1 * R2
    blk[:, 1] = d0 * R2 - d2 * R0
    blk[:, 2] = d1 * R0 - d0 * R1
    return out


def point_to_plane_jacobian(
    model: BodyModel, posed: PosedBody, vertex_ids: ArrayLike, normals: ArrayLike
) -> FloatArray:
    """∂(n_iᵀ v_i)/∂(transl, δ) with the normals held constant (point-to-plane residual rows).

    vertex_ids : (n,), normals : (n, 3) -> (n, 3 + 3J); column layout as :func:`pose_jacobian`.
    Row i is ``[n_iᵀ, ((d_ik × n_i)ᵀ G_k)_k]`` (DESIGN 4.2's ``((a_ik − s_ik c_k) × n_i)ᵀ``, converted
    to the local increment through the joint's global rotation).
    """
    ids = _ids(model, posed, vertex_ids)
    nrm = np.asarray(normals, dtype=np.float64)
    if nrm.shape != (ids.shape[0], 3):
        raise ValueError(f"normals must have shape (n={ids.shape[0]}, 3), got {nrm.shape}")
    J = model.n_joints
    d = _lever_arms(model, posed, ids)
    e = np.cross(d, nrm[:, None, :])  # (n, J, 3)
    Rg = posed.T_world_joint[:, :3, :3]
    out = np.empty((ids.shape[0], 3 + 3 * J))
    out[:, :3] = nrm
    out[:, 3:] = np.einsum("nkb,kbm->nkm", e, Rg).reshape(-1, 3 * J)
    return out


def shape_jacobian(model: BodyModel, posed: PosedBody, vertex_ids: ArrayLike) -> FloatArray:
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
    Rw = (w @ Rg.reshape(J, 9)).reshape(-1, 3, 3)
    S_i = model.shapedirs[ids]  # (n, 3, B)
    return np.asarray(Rw @ S_i + np.einsum("nj,jcb->ncb", w, D))
