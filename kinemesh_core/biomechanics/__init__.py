"""Biomechanics from the fitted body (``docs/biomechanics.md``): segment inertial parameters of the subject's own
mesh, the whole-body centre of mass over a take and the height of a jump."""

from ._analysis import TakeBiomechanics as TakeBiomechanics
from ._analysis import take_biomechanics as take_biomechanics
from ._bsip import DE_LEVA_1996 as DE_LEVA_1996
from ._bsip import BodySegmentParameters as BodySegmentParameters
from ._bsip import SegmentInertia as SegmentInertia
from ._bsip import body_segment_parameters as body_segment_parameters
from ._bsip import rest_surface as rest_surface
from ._com import GRAVITY_M_S2 as GRAVITY_M_S2
from ._com import CentreOfMass as CentreOfMass
from ._com import Jump as Jump
from ._com import centre_of_mass as centre_of_mass
from ._com import detect_jump as detect_jump
from ._mass import MeshMassProperties as MeshMassProperties
from ._mass import mesh_mass_properties as mesh_mass_properties
from ._segments import SEGMENTS as SEGMENTS
from ._segments import Segment as Segment
from ._segments import SegmentedMesh as SegmentedMesh
from ._segments import segment_mesh as segment_mesh

__all__ = [
    "DE_LEVA_1996",
    "GRAVITY_M_S2",
    "SEGMENTS",
    "BodySegmentParameters",
    "CentreOfMass",
    "Jump",
    "MeshMassProperties",
    "Segment",
    "SegmentInertia",
    "SegmentedMesh",
    "TakeBiomechanics",
    "body_segment_parameters",
    "centre_of_mass",
    "detect_jump",
    "mesh_mass_properties",
    "rest_surface",
    "segment_mesh",
    "take_biomechanics",
]
