"""Local deformations: recovery of a known normal offset, filtering, smoothing spreads and respects confidence."""

from __future__ import annotations

import numpy as np

from kinemesh_core.body_model import forward, synthetic_smpl_like
from kinemesh_core.deformation import (
    DeformationOptions,
    DeformationState,
    apply_deformation,
    mesh_neighbours,
    part_adjacency,
    point_parts,
    smooth_offsets,
    update_deformation,
)
from tests._fitting_fixtures import subdivided


def _dense_points_on(
    vertices: np.ndarray, faces: np.ndarray, offsets: np.ndarray, normals: np.ndarray, n: int, seed: int
):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    surf = apply_deformation(vertices, normals, offsets)
    f = faces[rng.integers(0, faces.shape[0], n)]
    w = rng.dirichlet([1.0, 1.0, 1.0], n)
    return np.einsum("nk,nkc->nc", w, surf[f])


def test_constant_offset_is_recovered_and_lowers_the_surface_error() -> None:
    m = subdivided(synthetic_smpl_like(), 2)  # the default model's vertex spacing or finer
    posed = forward(m)
    true_d = np.full(m.n_vertices, 0.012)  # 12 mm of clothing everywhere
    pts = _dense_points_on(posed.vertices, m.faces, true_d, posed.normals, 120000, 0)
    vis = np.arange(m.n_vertices)
    st = update_deformation(DeformationState.zeros(m.n_vertices), posed.vertices, posed.normals, vis, pts, sigma_m=0.01)
    d = smooth_offsets(st, mesh_neighbours(m.faces, m.n_vertices), iterations=5)
    med = float(np.median(d))
    assert abs(med - 0.012) < 0.003, f"median recovered offset {med * 1000:.1f} mm, true 12 mm"
    bare = np.abs(true_d).mean()
    after = np.abs(d - true_d).mean()
    assert after < 0.5 * bare, f"mean offset error {after * 1000:.1f} mm vs {bare * 1000:.1f} mm bare"


def test_exponential_filter_and_unobserved_vertices_follow_neighbours() -> None:
    m = subdivided(synthetic_smpl_like(), 2)  # the default model's vertex spacing or finer
    posed = forward(m)
    A = mesh_neighbours(m.faces, m.n_vertices)
    opt = DeformationOptions(alpha=0.5)
    st = DeformationState.zeros(m.n_vertices)
    half = np.arange(0, m.n_vertices, 2)
    pts = _dense_points_on(posed.vertices, m.faces, np.full(m.n_vertices, 0.01), posed.normals, 120000, 1)
    st = update_deformation(st, posed.vertices, posed.normals, half, pts, sigma_m=0.01, options=opt)
    observed = st.W > 0
    assert observed[half].mean() > 0.8 and not observed[1::2].any()
    d0 = st.offsets()[half[observed[half]]]
    # A second update with no offset: filtered halfway (alpha 0.5).
    pts0 = _dense_points_on(posed.vertices, m.faces, np.zeros(m.n_vertices), posed.normals, 120000, 2)
    st2 = update_deformation(st, posed.vertices, posed.normals, half, pts0, sigma_m=0.01, options=opt)
    d1 = st2.offsets()[half[observed[half]]]
    ratio = float(np.median(d1) / np.median(d0))
    assert 0.3 < ratio < 0.7, f"filtered offset ratio {ratio:.2f}, expected ~0.5"
    d = smooth_offsets(st, A, iterations=3)
    filled = d[1::2]
    assert np.median(filled) > 0.007, f"unobserved vertices got {np.median(filled) * 1000:.1f} mm (neighbours ~10 mm)"


def test_a_vertex_takes_no_offset_from_another_limb_touching_it() -> None:
    # Two sibling parts (a hand, 1, hanging 12 mm beside a thigh, 2; both children of the pelvis, 0): the thigh's
    # vertices facing the hand find the hand's points along their normals. With the points' parts
    # (deformation.point_parts), they take no offset from them, and points in the contact belong to no part.
    grid = np.stack(np.meshgrid(np.linspace(0, 0.1, 11), np.linspace(0, 0.1, 11)), -1).reshape(-1, 2)
    thigh = np.c_[np.zeros(len(grid)), grid]  # the plane x = 0, normals +x (toward the hand)
    hand = np.c_[np.full(len(grid), 0.012), grid]  # the plane x = 12 mm, normals -x
    pelvis = np.c_[grid[:, 0] - 0.3, np.full(len(grid), -0.3), grid[:, 1]]  # far away
    vertices = np.concatenate([pelvis, hand, thigh])
    normals = np.concatenate([np.tile([0.0, 1.0, 0.0], (len(grid), 1)), np.tile([-1.0, 0, 0], (len(grid), 1)),
                              np.tile([1.0, 0, 0], (len(grid), 1))])  # fmt: skip
    vparts = np.repeat(np.arange(3), len(grid))
    adjacency = part_adjacency([-1, 0, 0])
    assert adjacency[0, 1] and adjacency[2, 0] and not adjacency[1, 2]
    points = hand + np.array([0.001, 0.0, 0.0])  # the hand's surface, seen; the thigh's face is hidden by it
    parts = point_parts(vertices, vparts, adjacency, points)
    assert np.all(parts == -1), "points within 15 mm of two non-adjacent parts belong to neither"
    # The hand 4.2 cm from the thigh: its points are the hand's, and the thigh's vertices find them along their
    # normals within the 5 cm search radius.
    moved = np.concatenate([pelvis, hand + np.array([0.03, 0.0, 0.0]), thigh])
    away = hand + np.array([0.031, 0.0, 0.0])
    away_parts = point_parts(moved, vparts, adjacency, away)
    assert np.all(away_parts == 1)
    thigh_ids = np.arange(2 * len(grid), 3 * len(grid))
    st0 = DeformationState.zeros(len(vertices))
    naive = update_deformation(st0, moved, normals, thigh_ids, away, sigma_m=0.01)
    assert np.median(naive.offsets()[thigh_ids]) > 0.04, "without the parts the thigh takes the hand as a 4 cm layer"
    owned = update_deformation(
        st0, moved, normals, thigh_ids, away, sigma_m=0.01, parts=(vparts, adjacency, away_parts)
    )
    assert not np.any(owned.W[thigh_ids] > 0)
