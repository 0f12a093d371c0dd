"""Local surface deformations along the model normals (``docs/tracking.md``, *Deformations*): clothes, hair, soft tissue.

Each vertex carries a scalar offset ``d_i`` along its normal, ``v'_i = v_i + d_i n_i``. Per observation, for each
visible vertex i with measured points N_i near it:

* radial distance ``‖p − v_i‖_r² = ‖p − v_i‖² − (n_iᵀ(p − v_i))²``, weight ``w_p = exp(−‖p − v_i‖_r² / σ²)``;
* the unnormalised sums ``S_i = Σ w_p n_iᵀ(p − v_i)``, ``W_i = Σ w_p`` (and ``Q_i = Σ w_p (n_iᵀ(p − v_i))²`` for
  the variance) are filtered exponentially over time, ``S_i ← α S_i + (1 − α) S_new`` (same for W, Q), and
  ``d_i = S_i / W_i``. Only vertices observed in a frame are updated: the others keep their history.
* Before use, the offsets are smoothed iteratively over the mesh neighbours (one-ring plus the vertex itself):
  ``d_i ← Σ_{j∈N(i)} c_j d_j / Σ_{j∈N(i)} c_j`` with ``c_j = 1 / var_j``, the inverse weighted variance of
  vertex j's samples (floored). Vertices never observed get a tiny confidence so they take their neighbours'
  values and spread them smoothly, while well-measured vertices stay close to the data.

σ defaults to the mean edge length of the mesh (the spacing of the model's vertices: every measured point then
informs the two or three nearest vertices). Offsets beyond ``max_offset_m`` are not clothes but mismatches
(another limb, the floor) and are ignored.

**Which surface a point belongs to** (optional, :func:`point_parts`): where two body parts are close (a hand
against the thigh, the torso beside an arm), a vertex's nearest points along its normal may be the other part's.
Each measured point is given the body part of its nearest model vertex, and none when a vertex of a part that is
not that one's neighbour in the skeleton is almost as near (a contact cannot tell which surface a point is
on); a vertex then uses only the points of its own part or of a neighbouring one (test: a thigh beside a hand
4 cm away takes it as a 4 cm layer without the parts, and nothing with them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.typed import Array, IntArray

__all__ = [
    "DeformationOptions",
    "DeformationState",
    "apply_deformation",
    "mesh_neighbours",
    "part_adjacency",
    "point_parts",
    "smooth_offsets",
    "update_deformation",
]


@dataclass(frozen=True)
class DeformationOptions:
    """Options of the deformation estimate. ``sigma_m`` None: the model's mean edge length."""

    alpha: float = 0.9
    sigma_m: float | None = None
    k_neighbours: int = 8
    search_radius_m: float = 0.05
    max_offset_m: float = 0.06
    smoothing_iterations: int = 10
    variance_floor_m2: float = 1e-6
    min_weight: float = 1e-3

    def __post_init__(self) -> None:
        if not 0.0 <= self.alpha < 1.0:
            raise ValueError(f"alpha must be in [0, 1), got {self.alpha}")
        if self.k_neighbours < 1 or self.search_radius_m <= 0 or self.max_offset_m <= 0:
            raise ValueError("k_neighbours, search_radius_m and max_offset_m must be positive")


@dataclass(frozen=True)
class DeformationState:
    """Filtered per-vertex sums (V,) each: S = Σ w s, W = Σ w, Q = Σ w s² (s the normal offset of a sample)."""

    S: Array
    W: Array
    Q: Array

    @classmethod
    def zeros(cls, n_vertices: int) -> DeformationState:
        return cls(np.zeros(n_vertices), np.zeros(n_vertices), np.zeros(n_vertices))

    @property
    def n_vertices(self) -> int:
        return int(self.S.shape[0])

    def offsets(self, min_weight: float = 1e-3) -> Array:
        """Raw (unsmoothed) offsets ``S / W``, zero where ``W < min_weight``. -> (V,)"""
        ok = self.W >= min_weight
        return np.where(ok, self.S / np.where(ok, self.W, 1.0), 0.0)

    def variances(self, min_weight: float = 1e-3) -> Array:
        """Weighted variance of each vertex's samples (inf where unobserved). -> (V,)"""
        ok = self.W >= min_weight
        Wd = np.where(ok, self.W, 1.0)
        m = self.S / Wd
        return np.where(ok, np.maximum(self.Q / Wd - m * m, 0.0), np.inf)


def mesh_neighbours(faces: ArrayLike, n_vertices: int) -> scipy.sparse.csr_matrix:
    """One-ring adjacency with self-loops, (V, V) CSR of ones: row i holds N(i) ∪ {i}. Precompute once per model."""
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {f.shape}")
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0], np.arange(n_vertices)])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2], np.arange(n_vertices)])
    A = scipy.sparse.csr_matrix((np.ones(i.shape[0]), (i, j)), shape=(n_vertices, n_vertices))
    A.data[:] = 1.0  # duplicates summed: back to ones
    return A


def part_adjacency(parents: ArrayLike) -> NDArray[np.bool_]:
    """(J, J) True where two body parts are the same or parent and child (``parents`` (J,), -1 at the root)."""
    par = np.asarray(parents, dtype=np.int64)
    A = np.eye(par.shape[0], dtype=bool)
    child = np.flatnonzero(par >= 0)
    A[child, par[child]] = A[par[child], child] = True
    return A


def point_parts(
    vertices: Array,
    vertex_parts: IntArray,
    adjacency: NDArray[np.bool_],
    points: Array,
    *,
    ambiguity_m: float = 0.015,
    k: int = 16,
    radius_m: float = 0.05,
) -> IntArray:
    """The body part each measured point lies on, -1 for none: (n,) from ``vertices`` (V, 3) (the posed, dressed
    model), their parts ``vertex_parts`` (V,), the parts' ``adjacency`` (:func:`part_adjacency`) and ``points``
    (n, 3). A point takes its nearest vertex's part, and none when no vertex is within ``radius_m`` or when a
    vertex of a part not adjacent to that one is within ``ambiguity_m`` of the nearest distance (a contact)."""
    from pykdtree.kdtree import KDTree

    out = np.full(points.shape[0], -1, dtype=np.int64)
    if points.shape[0] == 0:
        return out
    k = min(k, vertices.shape[0])
    tree = KDTree(np.ascontiguousarray(vertices, dtype=np.float64))
    dist, idx = tree.query(np.ascontiguousarray(points, dtype=np.float64), k=k, distance_upper_bound=radius_m)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    ok = np.isfinite(dist) & (idx < vertices.shape[0])
    part = np.where(ok, vertex_parts[np.where(ok, idx, 0)], -1)
    owner = part[:, 0]
    near = ok & (dist <= dist[:, :1] + ambiguity_m)
    foreign = near & ~adjacency[np.maximum(owner, 0)[:, None], np.maximum(part, 0)]
    keep = ok[:, 0] & ~foreign.any(axis=1)
    out[keep] = owner[keep]
    return out


def mean_edge_length(vertices: Array, faces: IntArray) -> float:
    e = np.concatenate([vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 1]]])
    return float(np.linalg.norm(e, axis=1).mean())


def update_deformation(
    state: DeformationState,
    vertices: Array,
    normals: Array,
    visible_ids: IntArray,
    points: Array,
    *,
    tree: object | None = None,
    sigma_m: float,
    options: DeformationOptions | None = None,
    parts: tuple[IntArray, NDArray[np.bool_], IntArray] | None = None,
) -> DeformationState:
    """One observation's update of the filtered sums (vertices are the *undeformed* posed model).

    vertices, normals : (V, 3); visible_ids : (m,); points : (n, 3) measured world points;
    tree : a pykdtree ``KDTree`` of ``points`` (built when None);
    parts : (vertex parts (V,), part adjacency (J, J), point parts (n,) from :func:`point_parts`): a vertex uses
    only the points on its own part or a neighbouring one.
    """
    opt = options or DeformationOptions()
    if vertices.shape != normals.shape or vertices.shape[0] != state.n_vertices:
        raise ValueError(f"vertices/normals must be ({state.n_vertices}, 3), got {vertices.shape}, {normals.shape}")
    if points.shape[0] == 0 or visible_ids.shape[0] == 0:
        return state
    if tree is None:
        from pykdtree.kdtree import KDTree

        tree = KDTree(np.ascontiguousarray(points, dtype=np.float64))
    k = min(opt.k_neighbours, points.shape[0])
    v = vertices[visible_ids]
    n = normals[visible_ids]
    dist, idx = tree.query(v, k=k, distance_upper_bound=opt.search_radius_m)  # type: ignore[attr-defined]
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    ok = np.isfinite(dist) & (idx < points.shape[0])
    p = points[np.where(ok, idx, 0)]  # (m, k, 3)
    dvec = p - v[:, None, :]
    s = np.einsum("mkc,mc->mk", dvec, n)
    rad2 = np.maximum(np.einsum("mkc,mkc->mk", dvec, dvec) - s * s, 0.0)
    use = ok & (np.abs(s) < opt.max_offset_m)
    if parts is not None:
        vparts, adjacency, pparts = parts
        pp = pparts[np.where(ok, idx, 0)]
        use &= (pp >= 0) & adjacency[vparts[visible_ids][:, None], np.maximum(pp, 0)]
    w = np.exp(-rad2 / sigma_m**2) * use
    S_new = np.einsum("mk,mk->m", w, s)
    W_new = w.sum(axis=1)
    Q_new = np.einsum("mk,mk->m", w, s * s)
    a = opt.alpha
    S, W, Q = state.S.copy(), state.W.copy(), state.Q.copy()
    seen = W_new > 0
    ids = visible_ids[seen]
    # A vertex seen for the first time takes its measurement outright (no decay toward an empty history).
    first = W[ids] <= 0
    aa = np.where(first, 0.0, a)
    S[ids] = aa * S[ids] + (1 - aa) * S_new[seen]
    W[ids] = aa * W[ids] + (1 - aa) * W_new[seen]
    Q[ids] = aa * Q[ids] + (1 - aa) * Q_new[seen]
    return DeformationState(S, W, Q)


def smooth_offsets(
    state: DeformationState,
    neighbours: scipy.sparse.csr_matrix,
    *,
    iterations: int = 10,
    variance_floor_m2: float = 1e-6,
    min_weight: float = 1e-3,
) -> Array:
    """Variance-weighted iterative smoothing over mesh neighbours -> offsets d (V,)."""
    if neighbours.shape != (state.n_vertices, state.n_vertices):
        raise ValueError(f"neighbours must be ({state.n_vertices}, {state.n_vertices}), got {neighbours.shape}")
    d = state.offsets(min_weight)
    var = state.variances(min_weight)
    observed = np.isfinite(var)
    c = np.where(observed, 1.0 / np.maximum(np.where(observed, var, 1.0), variance_floor_m2), 0.0)
    if not observed.any():
        return d
    # Unobserved vertices: a confidence far below any observed one, so they follow their neighbours.
    c = np.where(observed, c, 1e-6 * float(c[observed].min()))
    for _ in range(iterations):
        num = neighbours @ (c * d)
        den = neighbours @ c
        d = num / den
    return np.asarray(d)


def apply_deformation(vertices: Array, normals: Array, offsets: Array) -> Array:
    """Deformed surface ``v + d n``: (V, 3), (V, 3), (V,) -> (V, 3)."""
    if offsets.shape != (vertices.shape[0],):
        raise ValueError(f"offsets must be ({vertices.shape[0]},), got {offsets.shape}")
    return vertices + offsets[:, None] * normals
