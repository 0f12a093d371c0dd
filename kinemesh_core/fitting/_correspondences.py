"""Correspondences of the data term: k-d trees of the measured points, visible model vertices, association.

The pairs (v_i, p_i) are the visible model vertices (facing the sensor and passing a z-buffer self-occlusion
test from that sensor's viewpoint, :func:`visible_vertices`) with their nearest measured point (pykdtree), kept
when closer than the pruning distance and when the measured normal agrees with the model normal
(:func:`associate`). With :attr:`FitOptions.two_sided`, measured points are paired with their nearest visible
vertex as well.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.body_model import PosedBody
from kinemesh_core.observations import Observation
from kinemesh_core.typed import Array, IntArray

from ._kernels import HAVE_NUMBA, visible_vertices_compiled
from ._options import FitOptions


@dataclass(frozen=True, eq=False)
class PreparedObservation:
    """An :class:`Observation` with its k-d tree built (build once per frame, reuse across ICP iterations)."""

    observation: Observation
    tree: object = field(repr=False)
    forward_world: Array = field(repr=False)


def build_kdtree(points: Array) -> object:
    """A k-d tree (pykdtree, leaf size 16) over ``points`` (n, 3); query it with ``.query(x, k=1)``.

    pykdtree's OpenMP threads are capped at one unless ``OMP_NUM_THREADS`` is set (more fight over few cores).
    """
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # pykdtree's OpenMP threads fight over 2 cores otherwise
    from pykdtree.kdtree import KDTree

    return KDTree(np.ascontiguousarray(points, dtype=np.float64), leafsize=16)


def prepare_observations(observations: Sequence[Observation]) -> list[PreparedObservation]:
    """Build the k-d trees of observations (those with no point are skipped)."""
    out = []
    for o in observations:
        if o.n_points == 0:
            continue
        out.append(PreparedObservation(o, build_kdtree(o.points_world), o.T_world_camera[:3, 2].copy()))
    return out


def visible_vertices(
    vertices: Array,
    normals: Array,
    viewpoint: Array,
    optical_axis: Array | None = None,
    *,
    cell_rad: float = 0.012,
    depth_tol_m: float = 0.05,
    candidates: IntArray | None = None,
    min_view_cos: float = 0.0,
    compiled: bool = True,
) -> IntArray:
    """Indices of vertices facing ``viewpoint`` and not hidden behind other vertices.

    Facing means ``cos(angle between the normal and the direction to the viewpoint) > min_view_cos``: vertices
    seen at grazing angles are dropped (the sensor samples them sparsely and badly, and their nearest measured
    point lies off their tangent plane).

    Self-occlusion by a z-buffer over angular cells of ``cell_rad`` radians seen from the viewpoint: a vertex is
    visible when its range is within ``depth_tol_m`` of the nearest range in its cell (the whole mesh occludes).
    vertices, normals : (V, 3); viewpoint : (3,); optical_axis : (3,) the camera's z axis (or toward the centroid).
    ``compiled``: the numba kernel (:func:`._kernels.visible_vertices_compiled`) when installed, else this NumPy
    code (its reference).
    """
    axis = optical_axis if optical_axis is not None else (vertices.mean(axis=0) - viewpoint)
    if compiled and HAVE_NUMBA:
        return visible_vertices_compiled(
            vertices, normals, viewpoint, axis, cell_rad=cell_rad, depth_tol_m=depth_tol_m,
            min_view_cos=min_view_cos, candidates=candidates,
        )  # fmt: skip
    z = axis / np.linalg.norm(axis)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    ids = np.arange(vertices.shape[0]) if candidates is None else candidates
    d = vertices - viewpoint
    rng = np.linalg.norm(d, axis=1)
    dz = d @ z
    ok = dz > 1e-6
    u = np.where(ok, (d @ x) / np.where(ok, dz, 1.0), 0.0)
    v = np.where(ok, (d @ y) / np.where(ok, dz, 1.0), 0.0)
    ok &= (np.abs(u) < 3.0) & (np.abs(v) < 3.0)  # within ±72° of the axis: bounds the z-buffer's size
    u = np.where(ok, u, 0.0)
    v = np.where(ok, v, 0.0)
    iu = np.floor(u / cell_rad).astype(np.int64)
    iv = np.floor(v / cell_rad).astype(np.int64)
    iu -= iu.min()
    iv -= iv.min()
    w = int(iu.max()) + 1
    cell = iv * w + iu
    zbuf = np.full(int(cell.max()) + 1, np.inf)
    np.minimum.at(zbuf, cell[ok], rng[ok])
    facing = np.einsum("ij,ij->i", normals[ids], -d[ids]) > min_view_cos * rng[ids]
    unoccluded = rng[ids] <= zbuf[cell[ids]] + depth_tol_m
    return ids[facing & unoccluded & ok[ids]]


@dataclass
class Associations:
    ids: IntArray
    points: Array
    normals: Array
    n_visible: int
    model_side: NDArray[np.bool_] | None = None  # True for model→data pairs (None: all are)


def associate(
    posed: PosedBody,
    prepared: Sequence[PreparedObservation],
    prune: float,
    options: FitOptions,
    candidates: IntArray | None,
    vis_cache: list[IntArray] | None = None,
) -> Associations:
    ids_all: list[IntArray] = []
    pts_all: list[Array] = []
    nrm_all: list[Array] = []
    side_all: list[NDArray[np.bool_]] = []
    n_vis = 0
    for k, po in enumerate(prepared):
        o = po.observation
        if vis_cache is not None and len(vis_cache) > k:
            vis = vis_cache[k]
        else:
            vis = visible_vertices(
                posed.vertices,
                posed.normals,
                o.viewpoint_world,
                po.forward_world,
                cell_rad=options.occlusion_cell_rad,
                depth_tol_m=options.occlusion_depth_tol_m,
                candidates=candidates,
                min_view_cos=options.min_view_cos,
            )
            if vis_cache is not None:
                vis_cache.append(vis)
        n_vis += vis.shape[0]
        if vis.shape[0] == 0:
            continue
        dist, idx = po.tree.query(posed.vertices[vis], k=1, distance_upper_bound=prune)  # type: ignore[attr-defined]
        ok = np.isfinite(dist) & (idx < o.n_points)
        if options.normal_agreement > -1.0 and ok.any():
            mn = o.normals_world[np.where(ok, idx, 0)]
            agree = np.einsum("ij,ij->i", mn, posed.normals[vis])
            known = np.einsum("ij,ij->i", mn, mn) > 0.5
            ok &= ~known | (agree > options.normal_agreement)
        ids_all.append(vis[ok])
        pts_all.append(o.points_world[idx[ok]])
        nrm_all.append(posed.normals[vis[ok]])
        side_all.append(np.ones(int(ok.sum()), dtype=bool))
        if options.two_sided:
            step = max(1, o.n_points // max(options.data_to_model_points, 1))
            sub = np.arange(0, o.n_points, step)
            d2, j2 = build_kdtree(posed.vertices[vis]).query(o.points_world[sub], k=1, distance_upper_bound=prune)  # type: ignore[attr-defined]
            ok2 = np.isfinite(d2) & (j2 < vis.shape[0])
            if options.normal_agreement > -1.0 and ok2.any():
                mn = o.normals_world[sub]
                agree = np.einsum("ij,ij->i", mn, posed.normals[vis[np.where(ok2, j2, 0)]])
                known = np.einsum("ij,ij->i", mn, mn) > 0.5
                ok2 &= ~known | (agree > options.normal_agreement)
            v2 = vis[j2[ok2]]
            ids_all.append(v2)
            pts_all.append(o.points_world[sub[ok2]])
            nrm_all.append(posed.normals[v2])
            side_all.append(np.zeros(v2.shape[0], dtype=bool))
    if ids_all:
        side = np.concatenate(side_all)
        return Associations(np.concatenate(ids_all), np.concatenate(pts_all), np.concatenate(nrm_all), n_vis, side)
    return Associations(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)), n_vis)
