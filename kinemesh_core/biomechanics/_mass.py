"""Mass properties of closed triangle meshes: volume, centroid and second moments by signed tetrahedra."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.typed import Array

__all__ = ["MeshMassProperties", "inertia_from_moments", "mesh_mass_properties", "tetra_moments"]


@dataclass(frozen=True)
class MeshMassProperties:
    """Volume (m³), centroid (3,) and inertia tensor per unit density (3, 3, m⁵) about the centroid."""

    volume_m3: float
    centroid_m: Array
    inertia_per_density: Array

    def inertia(self, density_kg_m3: float) -> Array:
        """Inertia tensor (kg m²) about the centroid for a uniform density."""
        return np.asarray(density_kg_m3 * self.inertia_per_density, dtype=np.float64)


def tetra_moments(tri: ArrayLike, *, second: bool = True) -> tuple[Array, Array, Array | None]:
    """Zeroth, first and second moments of the signed tetrahedra (origin, a, b, c) of triangles.

    tri : (..., N, 3, 3) triangle corners -> volumes (..., N), first moments (..., N, 3) = volume · centroid,
    second moments (..., N, 3, 3) = ∫ x xᵀ dV (``None`` when ``second`` is false). Summed over a closed, outward-oriented surface they are the
    exact moments of the enclosed solid (the divergence theorem); the origin cancels out of the sums.
    """
    t = np.asarray(tri, dtype=np.float64)
    a, b, c = t[..., 0, :], t[..., 1, :], t[..., 2, :]
    # a · (b × c), written out: numpy's cross and einsum are several times slower on (T, N, 3) stacks.
    vol = (
        a[..., 0] * (b[..., 1] * c[..., 2] - b[..., 2] * c[..., 1])
        - a[..., 1] * (b[..., 0] * c[..., 2] - b[..., 2] * c[..., 0])
        + a[..., 2] * (b[..., 0] * c[..., 1] - b[..., 1] * c[..., 0])
    ) / 6.0
    s = a + b + c
    first = vol[..., None] * s / 4.0
    if not second:
        return vol, first, None
    # ∫ x xᵀ over a tetrahedron with corners p0..p3 = V/20 (Σ pᵢ pᵢᵀ + (Σ pᵢ)(Σ pᵢ)ᵀ), here p0 = 0.
    outer = (
        np.einsum("...i,...j->...ij", a, a)
        + np.einsum("...i,...j->...ij", b, b)
        + np.einsum("...i,...j->...ij", c, c)
        + np.einsum("...i,...j->...ij", s, s)
    )
    return vol, first, vol[..., None, None] * outer / 20.0


def inertia_from_moments(volume: float, first: Array, second: Array) -> tuple[Array, Array]:
    """Centroid and inertia per unit density about it from the summed moments of a solid."""
    c = first / volume
    cov = second - volume * np.outer(c, c)  # ∫ (x - c)(x - c)ᵀ dV
    inertia = np.trace(cov) * np.eye(3) - cov
    return c, 0.5 * (inertia + inertia.T)


def mesh_mass_properties(vertices: ArrayLike, faces: ArrayLike) -> MeshMassProperties:
    """Exact mass properties of the solid a closed, outward-oriented triangle mesh bounds.

    vertices : (V, 3); faces : (F, 3) counter-clockwise seen from outside. Raises ``ValueError`` for a mesh that
    encloses no positive volume (open, inside out or empty).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    origin = v.mean(axis=0) if len(v) else np.zeros(3)
    vol, first, second = tetra_moments((v - origin)[f])
    assert second is not None
    V = float(vol.sum())
    if not V > 0:
        raise ValueError(f"the mesh encloses no positive volume ({V:.3g} m³): is it closed and outward-oriented?")
    c, inertia = inertia_from_moments(V, first.sum(axis=0), second.sum(axis=0))
    return MeshMassProperties(V, c + origin, inertia)
