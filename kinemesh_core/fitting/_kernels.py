"""Compiled kernels of the fit (numba), each with the NumPy code it replaces as its reference.

:func:`point_to_plane_jacobian_sparse` computes what
:func:`kinemesh_core.fitting._solver.fast_point_to_plane_jacobian` does, using the sparsity of the skinning:
a vertex has a few non-zero weights, and a joint's rotation moves it only through the joints below it in the
tree, so each row costs (non-zero weights × depth of the tree) instead of J² dense products. The kernel is
compiled on first use (cached on disk next to this module when the folder is writable). Without numba
:data:`HAVE_NUMBA` is False and callers keep the NumPy path.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kinemesh_core.body_model import BodyModel, PosedBody
from kinemesh_core.typed import Array, IntArray

__all__ = ["HAVE_NUMBA", "point_to_plane_jacobian_sparse", "skinning_structure"]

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
    for r in range(n):
        i = ids[r]
        a = np.zeros((J, 3))
        s = np.zeros(J)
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


_compiled: Any = None


def _kernel() -> Any:
    global _compiled
    if _compiled is None:
        assert numba is not None
        _compiled = numba.njit(cache=True, nogil=True, fastmath=False)(_jacobian_rows)
    return _compiled


def point_to_plane_jacobian_sparse(model: BodyModel, posed: PosedBody, vertex_ids: IntArray, normals: Array) -> Array:
    """The point-to-plane Jacobian (n, 3 + 3J) of ``fast_point_to_plane_jacobian``, by the compiled sparse
    kernel. Requires :data:`HAVE_NUMBA`."""
    data, indices, indptr, anc_ptr, anc = skinning_structure(model)
    ids = np.ascontiguousarray(vertex_ids, dtype=np.int64)
    out = np.empty((ids.shape[0], 3 + 3 * model.n_joints))
    _kernel()(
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
        out,
    )
    return out
