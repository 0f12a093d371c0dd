"""Compiled kernels of the fit (numba), each with the NumPy code it replaces as its reference.

:func:`point_to_plane_jacobian_sparse` computes what
:func:`kinemesh_core.fitting._solver.fast_point_to_plane_jacobian` does, using the sparsity of the skinning:
a vertex has a few non-zero weights, and a joint's rotation moves it only through the joints below it in the
tree, so each row costs (non-zero weights × depth of the tree) instead of J² dense products. The kernel is
compiled on first use (cached on disk next to this module when the folder is writable). Without numba
:data:`HAVE_NUMBA` is False and callers keep the NumPy path.

:func:`shape_plane_jacobian_sparse` computes the shape columns of the point-to-plane rows, ``n_iᵀ ∂v_i/∂β``
for the first B betas, what ``einsum("nab,na->nb", shape_jacobian(...)[:, :, :B], normals)`` gives, without the
(n, 3, all betas) intermediate: ``n_iᵀ ∂v_i/∂β = Σ_j w_ij n_iᵀ D_j + (Σ_j w_ij G_jᵀ n_i)ᵀ S_i`` (``D`` the
per-joint term of :func:`kinemesh_core.body_model.shape_jacobian`, ``S_i`` the vertex's shape directions).

:func:`residuals_compiled` gives the point-to-plane residuals, their Tukey weights and the summed Tukey loss
in one pass (``_solver.tukey_weights`` / ``tukey_rho``). :func:`rotation_prior_compiled` adds the temporal rotation prior's J diagonal blocks to the normal equations
(the inverse right Jacobian of SO(3) at each joint's rotation error, as ``_solver._inv_right_jacobian``).

:func:`visible_vertices_compiled` is :func:`kinemesh_core.fitting.visible_vertices` (facing test and z-buffer)
in one pass over the vertices, without the NumPy version's dozen (V,)-sized temporaries.

The Jacobian kernels write into a caller's (n, P) row buffer at a column offset, so the normal equations assemble one
contiguous block of data rows (pose, shape, clothing) without concatenating.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kinemesh_core.body_model import BodyModel, PosedBody
from kinemesh_core.typed import Array, IntArray

__all__ = [
    "HAVE_NUMBA",
    "point_to_plane_jacobian_sparse",
    "residuals_compiled",
    "rotation_prior_compiled",
    "shape_plane_jacobian_sparse",
    "skinning_structure",
    "visible_vertices_compiled",
]

numba: Any
try:
    import numba
except ImportError:  # pragma: no cover - numba is a default dependency; a minimal install still fits
    numba = None

HAVE_NUMBA = numba is not None


def skinning_structure(model: BodyModel) -> tuple[Array, IntArray, IntArray, IntArray, IntArray]:
    """The skinning weights as CSR (``data, indices, indptr``) and each joint's ancestors, itself first
    (``anc_ptr`` (J + 1,), ``anc`` flat): cached on the model."""
    cached = model._cache.get("kernel_skinning")
    if cached is not None:
        return cached
    W = np.asarray(model.weights, dtype=np.float64)
    nz = W != 0.0
    indptr = np.concatenate([[0], np.cumsum(nz.sum(axis=1))]).astype(np.int64)
    indices = np.nonzero(nz)[1].astype(np.int64)
    data = np.ascontiguousarray(W[nz])
    anc_lists = []
    for j in range(model.n_joints):
        chain, k = [], j
        while k >= 0:
            chain.append(k)
            k = int(model.parents[k]) if k > 0 else -1
        anc_lists.append(chain)
    anc_ptr = np.concatenate([[0], np.cumsum([len(c) for c in anc_lists])]).astype(np.int64)
    anc = np.array([k for c in anc_lists for k in c], dtype=np.int64)
    out = (data, indices, indptr, anc_ptr, anc)
    model._cache["kernel_skinning"] = out
    return out


def _jacobian_rows(
    rest: Array,
    normals: Array,
    ids: IntArray,
    A: Array,
    joints: Array,
    R: Array,
    data: Array,
    indices: IntArray,
    indptr: IntArray,
    anc_ptr: IntArray,
    anc: IntArray,
    out: Array,
) -> None:  # pragma: no cover - compiled; the NumPy reference is tested against it
    n = ids.shape[0]
    J = joints.shape[0]
    a = np.empty((J, 3))
    s = np.empty(J)
    for r in range(n):
        i = ids[r]
        a[:] = 0.0
        s[:] = 0.0
        x0, x1, x2 = rest[i, 0], rest[i, 1], rest[i, 2]
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            wj = data[p]
            y0 = A[j, 0, 0] * x0 + A[j, 0, 1] * x1 + A[j, 0, 2] * x2 + A[j, 0, 3]
            y1 = A[j, 1, 0] * x0 + A[j, 1, 1] * x1 + A[j, 1, 2] * x2 + A[j, 1, 3]
            y2 = A[j, 2, 0] * x0 + A[j, 2, 1] * x1 + A[j, 2, 2] * x2 + A[j, 2, 3]
            for q in range(anc_ptr[j], anc_ptr[j + 1]):
                k = anc[q]
                a[k, 0] += wj * y0
                a[k, 1] += wj * y1
                a[k, 2] += wj * y2
                s[k] += wj
        n0, n1, n2 = normals[r, 0], normals[r, 1], normals[r, 2]
        out[r, 0] = n0
        out[r, 1] = n1
        out[r, 2] = n2
        for k in range(J):
            if s[k] == 0.0:
                out[r, 3 + 3 * k] = 0.0
                out[r, 4 + 3 * k] = 0.0
                out[r, 5 + 3 * k] = 0.0
                continue
            lx = a[k, 0] - s[k] * joints[k, 0]
            ly = a[k, 1] - s[k] * joints[k, 1]
            lz = a[k, 2] - s[k] * joints[k, 2]
            ex = ly * n2 - lz * n1
            ey = lz * n0 - lx * n2
            ez = lx * n1 - ly * n0
            for m in range(3):
                out[r, 3 + 3 * k + m] = ex * R[k, 0, m] + ey * R[k, 1, m] + ez * R[k, 2, m]


def _shape_rows(
    normals: Array,
    ids: IntArray,
    G: Array,
    D: Array,
    shapedirs: Array,
    data: Array,
    indices: IntArray,
    indptr: IntArray,
    col0: int,
    out: Array,
) -> None:  # pragma: no cover - compiled; the NumPy reference is tested against it
    n = ids.shape[0]
    B = D.shape[2]
    acc = np.empty(B)
    for r in range(n):
        i = ids[r]
        n0, n1, n2 = normals[r, 0], normals[r, 1], normals[r, 2]
        m0 = 0.0
        m1 = 0.0
        m2 = 0.0
        acc[:] = 0.0
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            wj = data[p]
            m0 += wj * (G[j, 0, 0] * n0 + G[j, 1, 0] * n1 + G[j, 2, 0] * n2)
            m1 += wj * (G[j, 0, 1] * n0 + G[j, 1, 1] * n1 + G[j, 2, 1] * n2)
            m2 += wj * (G[j, 0, 2] * n0 + G[j, 1, 2] * n1 + G[j, 2, 2] * n2)
            for b in range(B):
                acc[b] += wj * (n0 * D[j, 0, b] + n1 * D[j, 1, b] + n2 * D[j, 2, b])
        for b in range(B):
            out[r, col0 + b] = acc[b] + m0 * shapedirs[i, 0, b] + m1 * shapedirs[i, 1, b] + m2 * shapedirs[i, 2, b]


_compiled: dict[str, Any] = {}


def _jit(name: str, fn: Any) -> Any:
    k = _compiled.get(name)
    if k is None:
        assert numba is not None
        k = _compiled[name] = numba.njit(cache=True, nogil=True, fastmath=False)(fn)
    return k


def _out_rows(out: Array | None, n: int, width: int) -> Array:
    if out is None:
        return np.empty((n, width))
    if out.ndim != 2 or out.shape[0] != n or out.shape[1] < width or out.dtype != np.float64:
        raise ValueError(f"out must be ({n}, >= {width}) float64, got {out.shape} {out.dtype}")
    if not out.flags.c_contiguous:
        raise ValueError("out must be C-contiguous")
    return out


def point_to_plane_jacobian_sparse(
    model: BodyModel, posed: PosedBody, vertex_ids: IntArray, normals: Array, *, out: Array | None = None
) -> Array:
    """The point-to-plane Jacobian (n, 3 + 3J) of ``fast_point_to_plane_jacobian``, by the compiled sparse
    kernel. ``out``: a C-contiguous (n, P ≥ 3 + 3J) float64 buffer whose first 3 + 3J columns receive it (the
    others are left as they are); returned. Requires :data:`HAVE_NUMBA`."""
    data, indices, indptr, anc_ptr, anc = skinning_structure(model)
    ids = np.ascontiguousarray(vertex_ids, dtype=np.int64)
    res = _out_rows(out, ids.shape[0], 3 + 3 * model.n_joints)
    _jit("jacobian_rows", _jacobian_rows)(
        np.ascontiguousarray(posed.rest_vertices, dtype=np.float64),
        np.ascontiguousarray(normals, dtype=np.float64),
        ids,
        np.ascontiguousarray(posed.skinning, dtype=np.float64),
        np.ascontiguousarray(posed.joints, dtype=np.float64),
        np.ascontiguousarray(posed.T_world_joint[:, :3, :3], dtype=np.float64),
        data,
        indices,
        indptr,
        anc_ptr,
        anc,
        res,
    )
    return res


def shape_joint_terms(model: BodyModel, posed: PosedBody, n_betas: int) -> Array:
    """The per-joint part ``D_j`` (J, 3, B) of ``∂v_i/∂β = Σ_j w_ij D_j + (Σ_j w_ij G_j) S_i`` for the first
    ``n_betas`` betas: ``D_j = ∂g_j/∂β − G_j ∂J_j/∂β`` (``g_j`` the posed joint, ``J_j`` the rest joint)."""
    JS = np.asarray(model._derived("J_shape_basis"))[:, :, :n_betas]  # (J, 3, B)
    G = posed.T_world_joint[:, :3, :3]
    dg = np.empty_like(JS)
    dg[0] = JS[0]
    par = model.parents
    for k in range(1, model.n_joints):
        p = int(par[k])
        dg[k] = dg[p] + G[p] @ (JS[k] - JS[p])
    return np.ascontiguousarray(dg - G @ JS)


def shape_plane_jacobian_sparse(
    model: BodyModel,
    posed: PosedBody,
    vertex_ids: IntArray,
    normals: Array,
    n_betas: int,
    *,
    out: Array | None = None,
    col0: int = 0,
) -> Array:
    """The shape columns ``n_iᵀ ∂v_i/∂β`` (n, n_betas) of the point-to-plane rows (pose held), by the compiled
    sparse kernel; with ``out`` (C-contiguous (n, P) float64) written into its columns ``col0 : col0 +
    n_betas`` and ``out`` returned. Requires :data:`HAVE_NUMBA`."""
    if not 0 <= n_betas <= model.n_betas:
        raise ValueError(f"n_betas must be in [0, {model.n_betas}], got {n_betas}")
    data, indices, indptr, _, _ = skinning_structure(model)
    ids = np.ascontiguousarray(vertex_ids, dtype=np.int64)
    res = _out_rows(out, ids.shape[0], col0 + n_betas)
    _jit("shape_rows", _shape_rows)(
        np.ascontiguousarray(normals, dtype=np.float64),
        ids,
        np.ascontiguousarray(posed.T_world_joint[:, :3, :3], dtype=np.float64),
        shape_joint_terms(model, posed, n_betas),
        np.asarray(model.shapedirs, dtype=np.float64),
        data,
        indices,
        indptr,
        col0,
        res,
    )
    return res


def _visible(
    vertices: Array,
    normals: Array,
    viewpoint: Array,
    axis: Array,
    cell_rad: float,
    depth_tol_m: float,
    min_view_cos: float,
    ids: IntArray,
    out: IntArray,
) -> int:  # pragma: no cover - compiled; the NumPy reference is tested against it
    V = vertices.shape[0]
    # The viewing frame: z the axis, x = z × up (z × x̂ when the axis is vertical), y = z × x.
    na = np.sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
    z0, z1, z2 = axis[0] / na, axis[1] / na, axis[2] / na
    x0, x1, x2 = z1, -z0, 0.0
    nx = np.sqrt(x0 * x0 + x1 * x1)
    if nx < 1e-6:
        x0, x1, x2 = 0.0, z2, -z1
        nx = np.sqrt(x1 * x1 + x2 * x2)
    x0, x1, x2 = x0 / nx, x1 / nx, x2 / nx
    y0, y1, y2 = z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0
    rng = np.empty(V)
    iu = np.zeros(V, dtype=np.int64)
    iv = np.zeros(V, dtype=np.int64)
    ok = np.zeros(V, dtype=np.bool_)
    umin = 0
    vmin = 0
    for i in range(V):
        d0 = vertices[i, 0] - viewpoint[0]
        d1 = vertices[i, 1] - viewpoint[1]
        d2 = vertices[i, 2] - viewpoint[2]
        rng[i] = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        dz = d0 * z0 + d1 * z1 + d2 * z2
        if dz > 1e-6:
            u = (d0 * x0 + d1 * x1 + d2 * x2) / dz
            v = (d0 * y0 + d1 * y1 + d2 * y2) / dz
            if abs(u) < 3.0 and abs(v) < 3.0:  # within ±72° of the axis: bounds the z-buffer's size
                ok[i] = True
                iu[i] = int(np.floor(u / cell_rad))
                iv[i] = int(np.floor(v / cell_rad))
                umin = min(umin, iu[i])
                vmin = min(vmin, iv[i])
    umax = 0
    vmax = 0
    for i in range(V):
        iu[i] -= umin
        iv[i] -= vmin
        umax = max(umax, iu[i])
        vmax = max(vmax, iv[i])
    w = umax + 1
    zbuf = np.full(vmax * w + umax + 1, np.inf)
    for i in range(V):
        if ok[i]:
            c = iv[i] * w + iu[i]
            if rng[i] < zbuf[c]:
                zbuf[c] = rng[i]
    n = 0
    for q in range(ids.shape[0]):
        i = ids[q]
        if not ok[i]:
            continue
        d0 = vertices[i, 0] - viewpoint[0]
        d1 = vertices[i, 1] - viewpoint[1]
        d2 = vertices[i, 2] - viewpoint[2]
        facing = -(normals[i, 0] * d0 + normals[i, 1] * d1 + normals[i, 2] * d2) > min_view_cos * rng[i]
        if facing and rng[i] <= zbuf[iv[i] * w + iu[i]] + depth_tol_m:
            out[n] = i
            n += 1
    return n


def visible_vertices_compiled(
    vertices: Array,
    normals: Array,
    viewpoint: Array,
    axis: Array,
    *,
    cell_rad: float,
    depth_tol_m: float,
    min_view_cos: float,
    candidates: IntArray | None = None,
) -> IntArray:
    """The visible vertex ids of :func:`kinemesh_core.fitting.visible_vertices` by the compiled kernel, ``axis``
    (3,) the direction it looks along. Requires :data:`HAVE_NUMBA`."""
    V = vertices.shape[0]
    ids = np.arange(V, dtype=np.int64) if candidates is None else np.ascontiguousarray(candidates, dtype=np.int64)
    out = np.empty(ids.shape[0], dtype=np.int64)
    n = _jit("visible", _visible)(
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(normals, dtype=np.float64),
        np.ascontiguousarray(viewpoint, dtype=np.float64),
        np.ascontiguousarray(axis, dtype=np.float64),
        float(cell_rad),
        float(depth_tol_m),
        float(min_view_cos),
        ids,
        out,
    )
    return out[:n]


def _rotation_prior(e_rot: Array, wk: Array, H: Array, g: Array) -> float:  # pragma: no cover - compiled
    energy = 0.0
    Jr = np.empty((3, 3))
    for k in range(e_rot.shape[0]):
        x, y, z = e_rot[k, 0], e_rot[k, 1], e_rot[k, 2]
        t2 = x * x + y * y + z * z
        th = np.sqrt(t2)
        if th < 1e-6:
            coef = 1.0 / 12.0
        else:
            coef = 1.0 / th**2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))
        # Jr⁻¹ = I + K/2 + coef K², K = [e]×
        K = ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))
        for a in range(3):
            for b in range(3):
                kk = K[a][0] * K[0][b] + K[a][1] * K[1][b] + K[a][2] * K[2][b]
                Jr[a, b] = ((1.0 if a == b else 0.0) + 0.5 * K[a][b]) + coef * kk
        w = wk[k]
        o = 3 + 3 * k
        for b in range(3):
            for c in range(3):
                H[o + b, o + c] += (Jr[0, b] * Jr[0, c] + Jr[1, b] * Jr[1, c] + Jr[2, b] * Jr[2, c]) * w
            g[o + b] += (Jr[0, b] * x + Jr[1, b] * y + Jr[2, b] * z) * w
        energy += w * t2
    return energy


def rotation_prior_compiled(e_rot: Array, wk: Array, H: Array, g: Array) -> float:
    """Add ``Σ_k wk_k ‖e_k‖²`` linearised (``Jr⁻¹(e_k)ᵀ Jr⁻¹(e_k)`` to joint k's rotation block of ``H``,
    ``Jr⁻¹(e_k)ᵀ e_k`` to ``g``, both weighted by ``wk_k``) in place; returns the energy. ``e_rot`` (J, 3) the
    rotation errors, ``H`` (P, P) and ``g`` (P,) C-contiguous float64 with the rotations at columns 3 … 3 + 3J.
    Requires :data:`HAVE_NUMBA`."""
    if not (H.flags.c_contiguous and g.flags.c_contiguous and H.dtype == np.float64 and g.dtype == np.float64):
        raise ValueError("H and g must be C-contiguous float64")
    J = e_rot.shape[0]
    if H.shape[0] < 3 + 3 * J or H.shape[1] < 3 + 3 * J or g.shape[0] < 3 + 3 * J:
        raise ValueError(f"H {H.shape} and g {g.shape} have no room for {J} joints' rotations")
    return float(
        _jit("rotation_prior", _rotation_prior)(
            np.ascontiguousarray(e_rot, dtype=np.float64), np.ascontiguousarray(wk, dtype=np.float64), H, g
        )
    )


def _residuals(
    vertices: Array, ids: IntArray, points: Array, normals: Array, c: float, r: Array, w: Array
) -> float:  # pragma: no cover - compiled; the NumPy reference is tested against it
    rho = 0.0
    cap = c * c / 6.0
    for q in range(ids.shape[0]):
        i = ids[q]
        ri = (
            normals[q, 0] * (vertices[i, 0] - points[q, 0])
            + normals[q, 1] * (vertices[i, 1] - points[q, 1])
            + normals[q, 2] * (vertices[i, 2] - points[q, 2])
        )
        r[q] = ri
        x = ri / c
        if abs(x) < 1.0:
            u = 1.0 - x * x
            w[q] = u * u
        else:
            w[q] = 0.0
        x2 = min(x * x, 1.0)
        v = 1.0 - x2
        rho += cap * (1.0 - v * v * v)
    return rho


def residuals_compiled(
    vertices: Array, ids: IntArray, points: Array, normals: Array, c: float
) -> tuple[Array, Array, float]:
    """Point-to-plane residuals ``r_i = n_iᵀ (v_ids[i] − p_i)`` (n,), their Tukey weights ``(1 − (r/c)²)²``
    inside ``c`` (n,) and the summed Tukey loss ``Σ c²/6 (1 − (1 − min((r/c)², 1))³)``. Requires
    :data:`HAVE_NUMBA`."""
    n = ids.shape[0]
    r = np.empty(n)
    w = np.empty(n)
    rho = _jit("residuals", _residuals)(
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(ids, dtype=np.int64),
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(normals, dtype=np.float64),
        float(c),
        r,
        w,
    )
    return r, w, float(rho)
