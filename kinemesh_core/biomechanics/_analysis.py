"""A take's biomechanics in one call: segment parameters, the CoM over the take and its jump."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.body_model import BodyModel

from ._bsip import BodySegmentParameters, body_segment_parameters
from ._com import CentreOfMass, Jump, centre_of_mass, detect_jump
from ._segments import segment_mesh

__all__ = ["TakeBiomechanics", "take_biomechanics"]


@dataclass(frozen=True)
class TakeBiomechanics:
    """The subject's segment parameters, the whole-body CoM per analysed frame and the highest jump (or None)."""

    bsip: BodySegmentParameters
    com: CentreOfMass
    jump: Jump | None


def take_biomechanics(
    model: BodyModel,
    betas: ArrayLike | None,
    poses: ArrayLike,
    transl: ArrayLike,
    times_s: ArrayLike,
    *,
    mass_kg: float | None = None,
    offsets: ArrayLike | None = None,
    stride: int = 1,
) -> TakeBiomechanics:
    """Segment parameters of the subject's rest surface (the bare shape unless ``offsets``), the CoM of every
    ``stride``-th frame and the jump. Raises ``ValueError`` for a body model the segments cannot split."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    seg = segment_mesh(model)
    bsip = body_segment_parameters(model, betas, offsets=offsets, mass_kg=mass_kg, segmented=seg)
    sl = slice(None, None, stride)
    p, tr, t = np.asarray(poses)[sl], np.asarray(transl)[sl], np.asarray(times_s)[sl]
    com = centre_of_mass(model, betas, p, tr, t, bsip, segmented=seg)
    return TakeBiomechanics(bsip, com, detect_jump(com))
