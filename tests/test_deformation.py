"""Local deformations: recovery of a known normal offset, filtering, smoothing spreads and respects confidence."""

from __future__ import annotations

import numpy as np
from _fitting_fixtures import subdivided

from kinemesh_core.body_model import forward, synthetic_smpl_like
from kinemesh_core.deformation import (
    DeformationOptions,
    DeformationState,
    apply_deformation,
    mesh_neighbours,
    smooth_offsets,
    update_deformation,
)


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
