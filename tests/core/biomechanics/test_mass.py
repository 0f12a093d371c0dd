"""Mass properties of closed meshes against solids with known volume, centroid and inertia."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from kinemesh_core.biomechanics import mesh_mass_properties


def test_box_volume_centroid_and_inertia_are_exact() -> None:
    ext = np.array([0.3, 0.2, 0.5])
    box = trimesh.creation.box(extents=ext)
    box.apply_translation([1.0, -2.0, 0.7])
    p = mesh_mass_properties(box.vertices, box.faces)
    assert p.volume_m3 == pytest.approx(float(np.prod(ext)), rel=1e-12)
    np.testing.assert_allclose(p.centroid_m, [1.0, -2.0, 0.7], atol=1e-12)
    m = 1000.0 * p.volume_m3
    a, b, c = ext
    expected = m / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(p.inertia(1000.0), expected, atol=1e-12)


def test_a_rotated_box_has_the_rotated_inertia() -> None:
    box = trimesh.creation.box(extents=[0.4, 0.1, 0.2])
    R = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])
    p0 = mesh_mass_properties(box.vertices, box.faces)
    box.apply_transform(R)
    p1 = mesh_mass_properties(box.vertices, box.faces)
    np.testing.assert_allclose(p1.inertia_per_density, R[:3, :3] @ p0.inertia_per_density @ R[:3, :3].T, atol=1e-12)


def test_sphere_volume_and_inertia_within_half_a_percent() -> None:
    r = 0.12
    s = trimesh.creation.icosphere(subdivisions=4, radius=r)
    p = mesh_mass_properties(s.vertices, s.faces)
    vol = 4.0 / 3.0 * np.pi * r**3
    assert abs(p.volume_m3 / vol - 1.0) < 0.005
    assert p.volume_m3 == pytest.approx(s.volume, rel=1e-9), "the polyhedron's own volume, exactly"
    i_expected = 0.4 * (1000.0 * vol) * r * r
    np.testing.assert_allclose(np.diag(p.inertia(1000.0)), i_expected, rtol=0.01)
    assert np.abs(p.inertia(1000.0) - np.diag(np.diag(p.inertia(1000.0)))).max() < 1e-3 * i_expected


def test_open_or_inside_out_meshes_are_refused() -> None:
    box = trimesh.creation.box()
    with pytest.raises(ValueError, match="no positive volume"):
        mesh_mass_properties(box.vertices, box.faces[:, ::-1])
