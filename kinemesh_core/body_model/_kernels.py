"""Compiled kernels of the forward pass (numba): sparse linear blend skinning and vertex normals.

A vertex of the body model has a few non-zero skinning weights (two on average for the default model), so
blending its 3×4 matrix from those alone is ~10× less work than the dense (V, J) @ (J, 12) product; the normals
scatter each face's area-weighted normal to its three vertices instead of a sparse-matrix product. Both give
the NumPy code's values to rounding (``tests/core/body_model/test_kernels.py``). Without numba
:data:`HAVE_NUMBA` is False and :func:`~kinemesh_core.body_model.forward` keeps the NumPy path.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.typed import Array

from ._model import BodyModel

__all__ = ["HAVE_NUMBA", "kinematics_kernel", "normals_kernel", "skin_kernel", "weights_csr"]

numba: Any
try:
    import numba
except ImportError:  # pragma: no cover - numba is a default dependency
    numba = None

HAVE_NUMBA = numba is not None


def weights_csr(model: BodyModel) -> tuple[Array, NDArray[np.int64], NDArray[np.int64]]:
    """The skinning weights as CSR (``data, indices, indptr``), cached on the model."""
    cached = model._cache.get("kernel_weights_csr")
    if cached is not None:
        return cached
    W = np.asarray(model.weights, dtype=np.float64)
    nz = W != 0.0
    indptr = np.concatenate([[0], np.cumsum(nz.sum(axis=1))]).astype(np.int64)
    out = (np.ascontiguousarray(W[nz]), np.nonzero(nz)[1].astype(np.int64), indptr)
    model._cache["kernel_weights_csr"] = out
    return out


def _skin(
    v_rest: Array, A: Array, data: Array, indices: NDArray[np.int64], indptr: NDArray[np.int64], out: Array
) -> None:  # pragma: no cover - compiled; tested against the NumPy path
    for i in range(v_rest.shape[0]):
        x0, x1, x2 = v_rest[i, 0], v_rest[i, 1], v_rest[i, 2]
        y0 = 0.0
        y1 = 0.0
        y2 = 0.0
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            w = data[p]
            y0 += w * (A[j, 0, 0] * x0 + A[j, 0, 1] * x1 + A[j, 0, 2] * x2 + A[j, 0, 3])
            y1 += w * (A[j, 1, 0] * x0 + A[j, 1, 1] * x1 + A[j, 1, 2] * x2 + A[j, 1, 3])
            y2 += w * (A[j, 2, 0] * x0 + A[j, 2, 1] * x1 + A[j, 2, 2] * x2 + A[j, 2, 3])
        out[i, 0] = y0
        out[i, 1] = y1
        out[i, 2] = y2


def _normals(verts: Array, faces: NDArray[np.int64], out: Array) -> None:  # pragma: no cover - compiled
    out[:] = 0.0
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        e0 = verts[b, 0] - verts[a, 0]
        e1 = verts[b, 1] - verts[a, 1]
        e2 = verts[b, 2] - verts[a, 2]
        g0 = verts[c, 0] - verts[a, 0]
        g1 = verts[c, 1] - verts[a, 1]
        g2 = verts[c, 2] - verts[a, 2]
        n0 = e1 * g2 - e2 * g1
        n1 = e2 * g0 - e0 * g2
        n2 = e0 * g1 - e1 * g0
        for v in (a, b, c):
            out[v, 0] += n0
            out[v, 1] += n1
            out[v, 2] += n2
    for i in range(out.shape[0]):
        s = np.sqrt(out[i, 0] * out[i, 0] + out[i, 1] * out[i, 1] + out[i, 2] * out[i, 2])
        inv = 1.0 / max(s, 1e-300)  # a vertex in no face keeps a zero normal
        out[i, 0] *= inv
        out[i, 1] *= inv
        out[i, 2] *= inv


def _kinematics(
    parents: NDArray[np.int64], R: Array, j_rest: Array, t: Array, G: Array, A: Array
) -> None:  # pragma: no cover - compiled; tested against the NumPy path
    J = R.shape[0]
    G[:] = 0.0
    for k in range(J):
        G[k, 3, 3] = 1.0
    for a in range(3):
        for b in range(3):
            G[0, a, b] = R[0, a, b]
        G[0, a, 3] = j_rest[0, a]
    for k in range(1, J):
        p = parents[k]
        d0 = j_rest[k, 0] - j_rest[p, 0]
        d1 = j_rest[k, 1] - j_rest[p, 1]
        d2 = j_rest[k, 2] - j_rest[p, 2]
        for a in range(3):
            for b in range(3):
                G[k, a, b] = G[p, a, 0] * R[k, 0, b] + G[p, a, 1] * R[k, 1, b] + G[p, a, 2] * R[k, 2, b]
            G[k, a, 3] = G[p, a, 3] + (G[p, a, 0] * d0 + G[p, a, 1] * d1 + G[p, a, 2] * d2)
    for k in range(J):
        for a in range(3):
            G[k, a, 3] += t[a]
        for a in range(4):
            for b in range(4):
                A[k, a, b] = G[k, a, b]
        for a in range(3):
            A[k, a, 3] -= G[k, a, 0] * j_rest[k, 0] + G[k, a, 1] * j_rest[k, 1] + G[k, a, 2] * j_rest[k, 2]


_compiled: dict[str, Any] = {}


def _jit(name: str, fn: Any) -> Any:
    k = _compiled.get(name)
    if k is None:
        k = _compiled[name] = numba.njit(cache=True, nogil=True)(fn)
    return k


def skin_kernel(model: BodyModel, A: Array, v_rest: Array) -> Array:
    """Posed vertices (V, 3) ``Σ_k w_ik A_k [v_i; 1]`` from the LBS matrices ``A`` (J, 4, 4) and the rest mesh."""
    data, indices, indptr = weights_csr(model)
    out = np.empty((v_rest.shape[0], 3))
    _jit("skin", _skin)(np.ascontiguousarray(v_rest, dtype=np.float64), np.ascontiguousarray(A, dtype=np.float64),
                        data, indices, indptr, out)  # fmt: skip
    return out


def normals_kernel(model: BodyModel, verts: Array) -> Array:
    """Unit area-weighted vertex normals (V, 3) of ``verts`` on the model's faces."""
    faces = model._cache.get("kernel_faces")
    if faces is None:
        faces = model._cache["kernel_faces"] = np.ascontiguousarray(model.faces, dtype=np.int64)
    out = np.empty((verts.shape[0], 3))
    _jit("normals", _normals)(np.ascontiguousarray(verts, dtype=np.float64), faces, out)
    return out


def kinematics_kernel(model: BodyModel, R: Array, j_rest: Array, t: Array) -> tuple[Array, Array]:
    """Forward kinematics of one pose: the global transforms ``G`` (J, 4, 4) (joint positions with the root
    translation ``t``) and the LBS matrices ``A_k = G_k · [I | −J_k]`` from the local rotations ``R`` (J, 3, 3)
    and the rest joints (J, 3): :func:`~kinemesh_core.body_model.global_transforms` and the skinning matrices of
    :func:`~kinemesh_core.body_model.forward`, without a NumPy call per joint."""
    parents = model._cache.get("kernel_parents")
    if parents is None:
        parents = model._cache["kernel_parents"] = np.ascontiguousarray(model.parents, dtype=np.int64)
    J = R.shape[0]
    G = np.empty((J, 4, 4))
    A = np.empty((J, 4, 4))
    _jit("kinematics", _kinematics)(parents, np.ascontiguousarray(R, dtype=np.float64),
                                    np.ascontiguousarray(j_rest, dtype=np.float64),
                                    np.ascontiguousarray(t, dtype=np.float64), G, A)  # fmt: skip
    return G, A
