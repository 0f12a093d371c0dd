"""Body segment inertial parameters (BSIP) from the fitted mesh, and the de Leva (1996) tables to compare with.

Each segment of :data:`~kinemesh_core.biomechanics.SEGMENTS` is a closed piece of the subject's rest surface
(``docs/biomechanics.md``); its volume, centroid and inertia tensor are exact integrals over that polyhedron. Mass
is volume times the segment's density (Dempster via Winter). A known total mass (the athlete's profile) rescales
every segment's mass by one factor (the densities keep the proportions); without one, the densities' mass is
the subject's mass.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.body_model import BodyModel, rest_joints, shaped_vertices, vertex_normals
from kinemesh_core.typed import Array

from ._mass import mesh_mass_properties
from ._segments import SEGMENTS, SegmentedMesh, segment_mesh

__all__ = [
    "DE_LEVA_1996",
    "BodySegmentParameters",
    "SegmentInertia",
    "body_segment_parameters",
    "rest_surface",
]

#: de Leva (1996), "Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters", J Biomech 29(9):1223-30,
#: Table 4: mass in % of body mass and longitudinal CoM position in % of the segment length from its proximal
#: end, (male, female). Keys are Kinemesh's segments (trunk = pelvis + torso; head includes the neck).
DE_LEVA_1996: dict[str, dict[str, tuple[float, float]]] = {
    "mass_percent": {
        "head": (6.94, 6.68),
        "trunk": (43.46, 42.57),
        "humerus": (2.71, 2.55),
        "forearm": (1.62, 1.38),
        "hand": (0.61, 0.56),
        "femur": (14.16, 14.78),
        "tibia": (4.33, 4.81),
        "foot": (1.37, 1.29),
    },
    "com_percent_from_proximal": {
        "humerus": (57.72, 57.54),
        "forearm": (45.74, 45.59),
        "femur": (40.95, 36.12),
        "tibia": (44.59, 44.16),
    },
}


@dataclass(frozen=True)
class SegmentInertia:
    """One segment: volume (m³), density (kg/m³), mass (kg), centre of mass (3,) and inertia tensor about it
    (3, 3, kg m²) in the model frame of the rest pose, its origin and distal joints' rest positions (3,)."""

    name: str
    volume_m3: float
    density_kg_m3: float
    mass_kg: float
    com_m: Array
    inertia_kg_m2: Array
    origin_m: Array
    distal_m: Array  # the distal joint's rest position (the origin for a segment without one)

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.distal_m - self.origin_m))


@dataclass(frozen=True)
class BodySegmentParameters:
    """The segments' inertial parameters, the whole mesh's volume and where the total mass came from
    (``"profile"``: given; ``"densities"``: the sum of volume × density)."""

    segments: tuple[SegmentInertia, ...]
    mesh_volume_m3: float
    total_mass_kg: float
    mass_source: str
    density_mass_kg: float

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.segments)

    @property
    def masses_kg(self) -> Array:
        return np.array([s.mass_kg for s in self.segments])

    def segment(self, name: str) -> SegmentInertia:
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(f"no segment {name!r}; segments: {', '.join(self.names)}")

    def com_m(self) -> Array:
        """Whole-body centre of mass (3,) of the rest pose."""
        m = self.masses_kg
        return np.asarray((m[:, None] * np.stack([s.com_m for s in self.segments])).sum(0) / m.sum())

    def mass_percent(self) -> dict[str, float]:
        """Mass of every de Leva segment (both sides averaged) in % of the total."""
        m = {s.name: s.mass_kg for s in self.segments}
        out = {"head": m["head"], "trunk": m["pelvis"] + m["torso"]}
        for k in ("humerus", "forearm", "hand", "femur", "tibia", "foot"):
            out[k] = 0.5 * (m[f"{k}_l"] + m[f"{k}_r"])
        return {k: 100.0 * v / self.total_mass_kg for k, v in out.items()}

    def com_percent_from_proximal(self) -> dict[str, float]:
        """CoM position along proximal→distal joint centres in % of that length (both sides averaged)."""
        out: dict[str, float] = {}
        for k in DE_LEVA_1996["com_percent_from_proximal"]:
            vals = []
            for side in ("l", "r"):
                s = self.segment(f"{k}_{side}")
                axis = s.distal_m - s.origin_m
                vals.append(100.0 * float(np.dot(s.com_m - s.origin_m, axis) / np.dot(axis, axis)))
            out[k] = float(np.mean(vals))
        return out

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (SI units, model frame of the rest pose)."""
        return {
            "total_mass_kg": self.total_mass_kg,
            "mass_source": self.mass_source,
            "density_mass_kg": self.density_mass_kg,
            "mesh_volume_m3": self.mesh_volume_m3,
            "segments": {
                s.name: {
                    "volume_m3": s.volume_m3,
                    "density_kg_m3": s.density_kg_m3,
                    "mass_kg": s.mass_kg,
                    "com_m": s.com_m,
                    "inertia_kg_m2": s.inertia_kg_m2,
                    "origin_m": s.origin_m,
                    "length_m": s.length_m,
                }
                for s in self.segments
            },
            "mass_percent": self.mass_percent(),
            "com_percent_from_proximal": self.com_percent_from_proximal(),
            "de_leva_1996_male_female": DE_LEVA_1996,
            "frame": "body model frame of the rest pose (y up), metres; inertia about each segment's CoM",
            "densities": "Dempster (1955) via Winter (2009) Table 4.1",
        }


def rest_surface(model: BodyModel, betas: ArrayLike | None, offsets: ArrayLike | None = None) -> Array:
    """The subject's rest surface (V, 3): the shaped mesh, plus per-vertex offsets along the normal if given."""
    v = np.array(shaped_vertices(model, betas), dtype=np.float64)
    if offsets is not None:
        o = np.asarray(offsets, dtype=np.float64)
        if o.shape != (model.n_vertices,):
            raise ValueError(f"offsets must have shape ({model.n_vertices},), got {o.shape}")
        v = v + o[:, None] * vertex_normals(v, model.faces)
    return v


def body_segment_parameters(
    model: BodyModel,
    betas: ArrayLike | None,
    *,
    offsets: ArrayLike | None = None,
    mass_kg: float | None = None,
    segmented: SegmentedMesh | None = None,
) -> BodySegmentParameters:
    """Inertial parameters of every segment of the subject's rest surface.

    offsets : per-vertex offsets along the normal to include (e.g. clothing); ``None`` = the bare shape
    mass_kg : the subject's known mass; ``None`` = volume × density
    """
    if mass_kg is not None and not (np.isfinite(mass_kg) and mass_kg > 0):
        raise ValueError(f"mass_kg must be a positive number, got {mass_kg}")
    verts = rest_surface(model, betas, offsets)
    seg = segmented or segment_mesh(model)
    vol, com, inertia_unit = seg.properties(verts)
    if np.any(vol <= 0):
        bad = [SEGMENTS[s].name for s in np.flatnonzero(vol <= 0)]
        raise ValueError(f"segments {bad} enclose no volume: the mesh is not watertight")
    dens = np.array([s.density_kg_m3 for s in SEGMENTS])
    density_mass = float((vol * dens).sum())
    scale = 1.0 if mass_kg is None else float(mass_kg) / density_mass
    J = rest_joints(model, betas)
    names = model.joint_names
    out = []
    for s, sd in enumerate(SEGMENTS):
        origin = J[names.index(sd.origin)]
        distal = J[names.index(sd.distal)] if sd.distal else origin
        out.append(
            SegmentInertia(
                name=sd.name,
                volume_m3=float(vol[s]),
                density_kg_m3=sd.density_kg_m3,
                mass_kg=float(vol[s] * dens[s] * scale),
                com_m=com[s],
                inertia_kg_m2=inertia_unit[s] * dens[s] * scale,
                origin_m=np.array(origin),
                distal_m=np.array(distal),
            )
        )
    whole = mesh_mass_properties(verts, model.faces).volume_m3
    return BodySegmentParameters(
        segments=tuple(out),
        mesh_volume_m3=whole,
        total_mass_kg=density_mass * scale,
        mass_source="densities" if mass_kg is None else "profile",
        density_mass_kg=density_mass,
    )
