"""The whole-body centre of mass over a take, and the height of a jump from its flight phase.

Every frame's posed surface is split into the same closed segments as the rest surface; each segment's centroid
on the posed surface, weighted by the segment's (constant) mass from :func:`body_segment_parameters`, gives the
whole-body CoM. The flight phase is when the lowest point of both feet is above the contact level; the jump height
is the CoM's rise from take-off to the apex of the flight (``docs/biomechanics.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.body_model import BodyModel, forward_batch
from kinemesh_core.typed import Array

from ._bsip import BodySegmentParameters
from ._segments import SEGMENTS, SegmentedMesh, segment_mesh

__all__ = ["GRAVITY_M_S2", "CentreOfMass", "Jump", "centre_of_mass", "detect_jump"]

GRAVITY_M_S2 = 9.81
_FEET = ("foot_l", "foot_r")


@dataclass(frozen=True)
class CentreOfMass:
    """Whole-body CoM per frame: times (T,) s, position (T, 3) m and velocity (T, 3) m/s in the world frame
    (z up), and the lowest point of the feet (T,) m (world z), which the jump detection reads."""

    times_s: Array
    position_m: Array
    velocity_m_s: Array
    feet_lowest_m: Array


@dataclass(frozen=True)
class Jump:
    """One jump's flight: take-off and landing times (s), CoM height at take-off and at the apex (m), the jump
    height (CoM rise take-off → apex, m), the take-off vertical velocity (m/s) and the flight-time estimate
    ``g t² / 8`` (m)."""

    takeoff_s: float
    landing_s: float
    apex_s: float
    com_takeoff_m: float
    com_apex_m: float
    height_m: float
    takeoff_velocity_m_s: float
    flight_time_height_m: float

    def as_dict(self) -> dict[str, Any]:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


def centre_of_mass(
    model: BodyModel,
    betas: ArrayLike | None,
    poses: ArrayLike,
    transl: ArrayLike,
    times_s: ArrayLike,
    bsip: BodySegmentParameters,
    *,
    segmented: SegmentedMesh | None = None,
    chunk: int = 32,
) -> CentreOfMass:
    """The whole-body CoM trajectory of a pose sequence (poses (T, J, 3), transl (T, 3), times (T,))."""
    p = np.asarray(poses, dtype=np.float64)
    tr = np.asarray(transl, dtype=np.float64)
    t = np.asarray(times_s, dtype=np.float64)
    if p.ndim != 3 or tr.shape != (p.shape[0], 3) or t.shape != (p.shape[0],):
        raise ValueError(
            f"poses (T, J, 3), transl (T, 3) and times (T,) must agree, got {p.shape}, {tr.shape}, {t.shape}"
        )
    seg = segmented or segment_mesh(model)
    masses = bsip.masses_kg
    foot_idx = [i for i, s in enumerate(SEGMENTS) if s.name in _FEET]
    foot_faces = np.isin(seg.face_segment, foot_idx)
    foot_verts = np.unique(np.asarray(model.faces)[foot_faces])
    com = np.zeros((p.shape[0], 3))
    feet = np.zeros(p.shape[0])
    for i in range(0, p.shape[0], chunk):
        verts, _ = forward_batch(model, betas, p[i : i + chunk], tr[i : i + chunk])
        _, cents = seg.centroids(verts)
        com[i : i + chunk] = np.einsum("s,tsc->tc", masses, cents) / masses.sum()
        feet[i : i + chunk] = verts[:, foot_verts, 2].min(axis=1)
    vel: Array = np.asarray(np.gradient(com, t, axis=0)) if len(t) > 1 else np.zeros_like(com)
    return CentreOfMass(t, com, vel, feet)


def _crossing(t: Array, y: Array, i: int, level: float) -> float:
    """Time between samples i and i+1 where y crosses ``level`` (linear)."""
    y0, y1 = float(y[i]), float(y[i + 1])
    u = 0.5 if y1 == y0 else float(np.clip((level - y0) / (y1 - y0), 0.0, 1.0))
    return float(t[i] + u * (t[i + 1] - t[i]))


def detect_jump(com: CentreOfMass, *, clearance_m: float = 0.02, min_flight_s: float = 0.1) -> Jump | None:
    """The highest jump of a take, or ``None`` when the feet never leave the floor for ``min_flight_s``.

    Contact level: the 5th percentile of the feet's lowest point. Flight: the feet's lowest point above it by
    ``clearance_m`` while the CoM rises at the start (a run of frames; take-off and landing interpolated to the
    crossing). The apex is the CoM's highest point in the flight (a parabola through the three highest samples).
    """
    t, z, vz, feet = com.times_s, com.position_m[:, 2], com.velocity_m_s[:, 2], com.feet_lowest_m
    if len(t) < 5:
        return None
    level = float(np.percentile(feet, 5)) + clearance_m
    up = feet > level
    runs: list[tuple[int, int]] = []
    i = 0
    while i < len(up):
        if up[i]:
            j = i
            while j + 1 < len(up) and up[j + 1]:
                j += 1
            if i > 0 and j < len(up) - 1:
                runs.append((i, j))
            i = j + 1
        else:
            i += 1
    best: Jump | None = None
    for i, j in runs:
        t_to = _crossing(t, feet, i - 1, level)
        t_land = _crossing(t, feet, j, level)
        if t_land - t_to < min_flight_s or vz[i] <= 0:
            continue
        k = i + int(np.argmax(z[i : j + 1]))
        t_apex, z_apex = float(t[k]), float(z[k])
        if 0 < k < len(t) - 1:
            a, b, c = np.polyfit(t[k - 1 : k + 2] - t[k], z[k - 1 : k + 2], 2)
            if a < 0:
                dt = float(np.clip(-b / (2 * a), t[k - 1] - t[k], t[k + 1] - t[k]))
                t_apex, z_apex = float(t[k] + dt), float(a * dt * dt + b * dt + c)
        z_to = float(np.interp(t_to, t, z))
        v_to = float(np.interp(t_to, t, vz))
        flight = t_land - t_to
        jump = Jump(t_to, t_land, t_apex, z_to, z_apex, z_apex - z_to, v_to, GRAVITY_M_S2 * flight**2 / 8.0)
        if best is None or jump.height_m > best.height_m:
            best = jump
    return best
