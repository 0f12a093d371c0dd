"""The Gauss-Newton normal equations of the energy: data term (Tukey IRLS), temporal priors, joint limits.

For fixed correspondences, :func:`normal_equations` linearises the energy of :mod:`kinemesh_core.fitting` at the
current parameters: the point-to-plane data term on the model normals with Tukey weights ``(1 − (r/c)²)²``
inside ``c``, the priors toward the predicted translation and rotations (geodesic, linearised with the inverse
right Jacobian of SO(3)), the joint limits (soft, stiff ``σ_lim``), the posture, clothing and shape priors.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core._numba import matrix_to_rotvec as fast_matrix_to_rotvec
from kinemesh_core.body_model import BodyModel, PosedBody, shape_jacobian
from kinemesh_core.transforms import rotvec_to_matrix, skew
from kinemesh_core.typed import Array, IntArray

from ._kernels import (
    HAVE_NUMBA,
    point_to_plane_jacobian_sparse,
    residuals_compiled,
    rotation_prior_compiled,
    shape_plane_jacobian_sparse,
)
from ._options import FitOptions
from ._state import BodyState, JointLimits, carrying_sin, clothing_offsets, posed_with_offsets


def fast_point_to_plane_jacobian(model: BodyModel, posed: PosedBody, vertex_ids: IntArray, normals: Array) -> Array:
    """:func:`kinemesh_core.body_model.point_to_plane_jacobian`, fast: the compiled sparse kernel
    (:func:`._kernels.point_to_plane_jacobian_sparse`) when numba is installed, else
    :func:`numpy_point_to_plane_jacobian` (the same values to rounding).

    vertex_ids : (n,), normals : (n, 3) -> (n, 3 + 3J)
    """
    if HAVE_NUMBA:
        return point_to_plane_jacobian_sparse(model, posed, vertex_ids, normals)
    return numpy_point_to_plane_jacobian(model, posed, vertex_ids, normals)


def numpy_point_to_plane_jacobian(model: BodyModel, posed: PosedBody, vertex_ids: IntArray, normals: Array) -> Array:
    """:func:`kinemesh_core.body_model.point_to_plane_jacobian` computed with (n·3, J) BLAS products and
    elementwise (n, J) arithmetic instead of n small batched matrix products (same result, faster).

    vertex_ids : (n,), normals : (n, 3) -> (n, 3 + 3J)
    """
    J = model.n_joints
    n = vertex_ids.shape[0]
    A = posed.skinning[:, :3, :]  # (J, 3, 4)
    rest = posed.rest_vertices[vertex_ids]
    # x[i, c, j] = (A_j [T_i; 1])_c
    x = (rest @ A[:, :, :3].reshape(3 * J, 3).T + A[:, :, 3].reshape(3 * J)).reshape(n, J, 3).transpose(0, 2, 1)
    w = model.weights[vertex_ids]  # (n, J)
    S = np.asarray(model._derived("subtree"))  # (J, J)
    a = ((x * w[:, None, :]).reshape(n * 3, J) @ S).reshape(n, 3, J)
    s = w @ S  # (n, J)
    lx = a[:, 0] - s * posed.joints[:, 0]
    ly = a[:, 1] - s * posed.joints[:, 1]
    lz = a[:, 2] - s * posed.joints[:, 2]
    nx, ny, nz = normals[:, 0:1], normals[:, 1:2], normals[:, 2:3]
    ex = ly * nz - lz * ny  # (n, J): world-axis derivative (lever × n)
    ey = lz * nx - lx * nz
    ez = lx * ny - ly * nx
    R = posed.T_world_joint[:, :3, :3]  # (J, 3, 3): local = R_kᵀ e_k
    out = np.empty((n, 3 + 3 * J))
    out[:, :3] = normals
    blk = out[:, 3:].reshape(n, J, 3)
    for m in range(3):
        blk[:, :, m] = ex * R[:, 0, m] + ey * R[:, 1, m] + ez * R[:, 2, m]
    return out


def _data_rows(model: BodyModel, posed: PosedBody, ids: IntArray, normals: Array, B: int, clothing: bool) -> Array:
    """The data term's Jacobian rows (n, 3 + 3J [+ B] [+ J]): pose, shape (first B betas), clothing layer."""
    J = model.n_joints
    P = 3 + 3 * J + B + (J if clothing else 0)
    if HAVE_NUMBA:
        rows = np.empty((ids.shape[0], P))
        point_to_plane_jacobian_sparse(model, posed, ids, normals, out=rows)
        if B:
            shape_plane_jacobian_sparse(model, posed, ids, normals, B, out=rows, col0=3 + 3 * J)
    else:
        rows = numpy_point_to_plane_jacobian(model, posed, ids, normals)
        if B:
            Js = shape_jacobian(model, posed, ids)[:, :, :B]
            rows = np.concatenate([rows, np.einsum("nab,na->nb", Js, normals)], axis=1)
        if clothing:
            rows = np.concatenate([rows, np.empty((ids.shape[0], J))], axis=1)
    if clothing:
        rows[:, 3 + 3 * J + B :] = model.weights[ids]  # ∂(nᵀ(v + d n − p))/∂c_k = W_ik
    return rows


# Below this many row entries (rows × columns) one dense ``Aᵀ A`` is cheaper than the grouped products.
_GROUPED_MIN_ENTRIES = 200_000


def _row_groups(model: BodyModel, B: int, clothing: bool) -> tuple[IntArray, list[IntArray]]:
    """Vertices grouped by the columns their data rows can fill: a vertex moves with the joints of its skinning
    weights and their ancestors only, so its row is zero at every other joint's rotation (and clothing) column.
    -> (V,) group of each vertex, and per group its column indices (translation, its joints' rotations, the B
    shape columns, its joints' clothing columns). Cached on the model."""
    key = f"fit_row_groups_{B}_{int(clothing)}"
    cached = model._cache.get(key)
    if cached is not None:
        return cached
    J = model.n_joints
    W = np.asarray(model.weights) != 0.0
    sub = np.asarray(model._derived("subtree")) > 0  # (J, J): sub[j, k] when joint j is in k's subtree
    moves = (W.astype(np.int64) @ sub.astype(np.int64)) > 0  # (V, J): joint k moves vertex v
    keys, vgroup = np.unique(moves, axis=0, return_inverse=True)
    cols: list[IntArray] = []
    for mk in keys:
        ks = np.flatnonzero(mk)
        c = [np.arange(3), (3 + 3 * ks[:, None] + np.arange(3)).ravel(), 3 + 3 * J + np.arange(B)]
        if clothing:
            c.append(3 + 3 * J + B + ks)
        cols.append(np.concatenate(c).astype(np.int64))
    out = (np.asarray(vgroup, dtype=np.int64).ravel(), cols)
    model._cache[key] = out
    return out


def _data_normal_equations(
    model: BodyModel,
    posed: PosedBody,
    ids: IntArray,
    normals: Array,
    r: Array,
    w: Array,
    inv_sd2: float,
    B: int,
    clothing: bool,
) -> tuple[Array, Array]:
    """The data term's ``H = Σ w_i/σ² J_iᵀ J_i`` and ``g = Σ w_i/σ² J_iᵀ r_i``.

    Only the pairs with a non-zero Tukey weight contribute, so only their rows are built, scaled by ``√(w_i)/σ``
    (``H = Aᵀ A``, a symmetric rank-k product). Many rows (the initialization's shape fits on every sensor and
    instant): the rows are grouped by the columns they can fill (:func:`_row_groups`) and each group adds its
    small ``Aᵀ A`` on those columns: the same sums at a tenth of the products."""
    J = model.n_joints
    P = 3 + 3 * J + B + (J if clothing else 0)
    live = np.flatnonzero(w > 0.0)
    grouped = live.shape[0] * P >= _GROUPED_MIN_ENTRIES
    if grouped:
        vgroup, cols = _row_groups(model, B, clothing)
        gid = vgroup[ids[live]]
        order = np.argsort(gid, kind="stable")
        live = live[order]
        bounds = np.searchsorted(gid[order], np.arange(len(cols) + 1))
    rows = _data_rows(model, posed, ids[live], normals[live], B, clothing)
    sw = np.sqrt(w[live] * inv_sd2)
    rows *= sw[:, None]
    g = rows.T @ (r[live] * sw)
    if not grouped:
        return rows.T @ rows, g
    H = np.zeros((P, P))
    for k, c in enumerate(cols):
        s, e = int(bounds[k]), int(bounds[k + 1])
        if e > s:
            A = rows[s:e][:, c]
            H[np.ix_(c, c)] += A.T @ A
    return H, g


@lru_cache(maxsize=8)
def _rotation_blocks(J: int) -> tuple[IntArray, IntArray]:
    """Row and column indices (J, 3, 3) of the J joints' diagonal 3×3 rotation blocks of H."""
    idx = 3 + 3 * np.arange(J)[:, None] + np.arange(3)  # (J, 3)
    return idx[:, :, None] + 0 * idx[:, None, :], idx[:, None, :] + 0 * idx[:, :, None]


def _inv_right_jacobian(phi: Array) -> Array:
    """Inverse right Jacobian of SO(3) at rotation vectors phi (..., 3): d log(R exp(δ)) = Jr⁻¹ δ."""
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew(phi)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    coef = np.where(small, 1.0 / 12.0, 1.0 / ths**2 - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(ths)))
    return np.eye(3) + 0.5 * K + coef * (K @ K)


def tukey_weights(r: Array, c: float) -> Array:
    x = r / c
    return np.where(np.abs(x) < 1.0, (1.0 - x * x) ** 2, 0.0)


def tukey_rho(r: Array, c: float) -> Array:
    x = np.minimum((r / c) ** 2, 1.0)
    return (c * c / 6.0) * (1.0 - (1.0 - x) ** 3)


def normal_equations(
    model: BodyModel,
    posed: PosedBody,
    ids: IntArray,
    points: Array,
    normals: Array,
    c: float,
    R_cur: Array,
    betas: Array,
    prior_state: BodyState,
    R_prior: Array,
    lim: JointLimits,
    opt: FitOptions,
    B: int,
    clothing: Array | None = None,
) -> tuple[Array, Array, float, Array, Array]:
    """Gauss-Newton normal equations (H, g), energy, residuals r and IRLS weights w at ``posed``.

    Parameters are laid out ``[transl, rotations, betas[:B], clothing]``, the clothing layer (J,) only when given.
    """
    J = model.n_joints
    P = 3 + 3 * J + B + (J if clothing is not None else 0)
    pose = posed.pose
    transl = posed.transl
    inv_sd2 = 1.0 / opt.sigma_data**2
    if HAVE_NUMBA:
        r, w, rho = residuals_compiled(posed.vertices, ids, points, normals, c)
    else:
        r = np.einsum("ij,ij->i", normals, posed.vertices[ids] - points)
        w = tukey_weights(r, c)
        rho = float(tukey_rho(r, c).sum())
    H, g = _data_normal_equations(model, posed, ids, normals, r, w, inv_sd2, B, clothing is not None)
    energy = float(inv_sd2 * rho)
    # Temporal priors toward the prediction.
    if opt.sigma_translation is not None:
        wt = 1.0 / opt.sigma_translation**2
        e = transl - prior_state.transl
        H[:3, :3] += wt * np.eye(3)
        g[:3] += wt * e
        energy += wt * float(e @ e)
    if opt.sigma_rotation is not None:
        wq = 1.0 / opt.sigma_rotation**2
        e_rot = fast_matrix_to_rotvec(np.swapaxes(R_prior, -1, -2) @ R_cur)  # (J, 3)
        wk = np.full(J, wq)
        wk[0] = 0.25 * wq  # whole-body turns are well observed: a weaker pull on the root
        if HAVE_NUMBA and H.flags.c_contiguous and g.flags.c_contiguous:
            energy += rotation_prior_compiled(e_rot, wk, H, g)  # the same blocks, in one compiled pass
        else:
            Jr = _inv_right_jacobian(e_rot)  # (J, 3, 3)
            JtJ = np.einsum("kab,kac->kbc", Jr, Jr) * wk[:, None, None]
            Jte = np.einsum("kab,ka->kb", Jr, e_rot) * wk[:, None]
            rows, cols = _rotation_blocks(J)
            H[rows, cols] += JtJ  # the J diagonal 3×3 blocks at once (they do not overlap)
            g[3 : 3 + 3 * J] += Jte.ravel()
            energy += float(np.sum(wk * np.sum(e_rot**2, axis=1)))
    # Joint limits (soft, in the normal equations), with the Jacobian of the rotation vector itself.
    wl = 1.0 / opt.sigma_limits**2
    viol_lo = pose < lim.lo
    viol_hi = pose > lim.hi
    if np.any(viol_lo | viol_hi):
        Jrp = _inv_right_jacobian(pose)
        ev = np.where(viol_lo, pose - lim.lo, np.where(viol_hi, pose - lim.hi, 0.0))
        for kk in np.nonzero(np.any(viol_lo | viol_hi, axis=1))[0]:
            k = int(kk)
            rows = np.nonzero(viol_lo[k] | viol_hi[k])[0]
            Jk = Jrp[k][rows]
            sl = slice(3 + 3 * k, 6 + 3 * k)
            H[sl, sl] += wl * Jk.T @ Jk
            g[sl] += wl * Jk.T @ ev[k, rows]
            energy += wl * float(ev[k, rows] @ ev[k, rows])
    # The hinges' carrying angle (JointLimits.carrying), soft as the box: sin b = −R_rel[0, 1] with
    # R_rel ← R_rel exp([C_jointᵀ δ]×) for the increment δ of R_k, so ∂ sin b / ∂δ = −C_joint (R02, 0, −R00).
    for k, Cp, Ck, bmax in lim.carrying:
        R_rel = Cp.T @ R_cur[k] @ Ck
        sin_b = carrying_sin(R_rel)
        smax = float(np.sin(bmax))
        if abs(sin_b) > smax:
            e = sin_b - np.copysign(smax, sin_b)
            Jb = -(Ck @ np.array([R_rel[0, 2], 0.0, -R_rel[0, 0]]))
            sl = slice(3 + 3 * k, 6 + 3 * k)
            H[sl, sl] += wl * np.outer(Jb, Jb)
            g[sl] += wl * Jb * e
            energy += wl * float(e * e)
    # Posture prior: the torso joints toward the rest pose (a straight spine).
    if opt.sigma_posture is not None:
        wp = 1.0 / opt.sigma_posture**2
        names = model.joint_names
        for name in opt.posture_joints:
            if name not in names:
                continue
            k = names.index(name)
            Jk = _inv_right_jacobian(pose[k][None])[0]
            sl = slice(3 + 3 * k, 6 + 3 * k)
            H[sl, sl] += wp * Jk.T @ Jk
            g[sl] += wp * Jk.T @ pose[k]
            energy += wp * float(pose[k] @ pose[k])
    if clothing is not None:
        wc = 1.0 / opt.sigma_clothing_m**2
        sc = slice(3 + 3 * J + B, P)
        H[sc, sc] += wc * np.eye(J)
        g[sc] += wc * clothing
        energy += wc * float(clothing @ clothing)
    if B:
        ws = 1.0 / opt.sigma_shape**2
        sb = slice(3 + 3 * J, 3 + 3 * J + B)
        H[sb, sb] += ws * np.eye(B)
        g[sb] += ws * betas[:B]
        energy += ws * float(betas[:B] @ betas[:B])
    return H, g, energy, r, w


def gauss_newton_step(
    model: BodyModel,
    state: BodyState,
    vertex_ids: IntArray,
    points: Array,
    *,
    prior: BodyState | None = None,
    limits: JointLimits | None = None,
    options: FitOptions | None = None,
    iteration: int = 0,
    clothing: ArrayLike | None = None,
) -> Array:
    """One undamped Gauss-Newton step for fixed correspondences (``vertex_ids[i]`` ↔ ``points[i]``).

    The model normals at ``state`` are the residual planes. Returns the step (3 + 3J [+ n_shape] [+ J],) in the
    layout of :func:`kinemesh_core.body_model.point_to_plane_jacobian` (shape next when ``options.fit_shape``, the
    clothing layer last when ``options.fit_clothing``, starting from ``clothing`` or zeros); apply it as
    ``transl += step[:3]``, ``R_k ← R_k exp([step_k]×)``, ``betas[:n] += step[3+3J:3+3J+n]``, ``c += step[-J:]``.
    """
    opt = options or FitOptions()
    lim = (
        limits
        if limits is not None
        else JointLimits(np.full(state.pose.shape, -np.inf), np.full(state.pose.shape, np.inf))
    )
    B = min(opt.n_shape, model.n_betas) if opt.fit_shape else 0
    cloth = None
    if opt.fit_clothing:
        cloth = np.zeros(model.n_joints) if clothing is None else np.asarray(clothing, dtype=np.float64)
    posed = posed_with_offsets(
        model, state.betas, state.pose, state.transl, None if cloth is None else clothing_offsets(model, cloth)
    )
    ids = np.asarray(vertex_ids, dtype=np.int64)
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape != (ids.shape[0], 3):
        raise ValueError(f"points must be ({ids.shape[0]}, 3), got {pts.shape}")
    pr = prior if prior is not None else state
    H, g, _, _, _ = normal_equations(
        model,
        posed,
        ids,
        pts,
        posed.normals[ids],
        opt.tukey_c(iteration),
        rotvec_to_matrix(state.pose),
        posed.betas,
        pr,
        rotvec_to_matrix(pr.pose),
        lim,
        opt,
        B,
        cloth,
    )
    return np.asarray(-np.linalg.solve(H, g))
