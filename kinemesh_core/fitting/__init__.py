"""Fitting the body model to depth observations (see :mod:`kinemesh_core.fitting._fit`)."""

from ._fit import ELBOW_MAX_CARRYING_RAD as ELBOW_MAX_CARRYING_RAD
from ._fit import ELBOW_MAX_FLEXION_RAD as ELBOW_MAX_FLEXION_RAD
from ._fit import BodyState as BodyState
from ._fit import Coverage as Coverage
from ._fit import FitOptions as FitOptions
from ._fit import FitResult as FitResult
from ._fit import JointLimits as JointLimits
from ._fit import PreparedObservation as PreparedObservation
from ._fit import _kdtree as _kdtree
from ._fit import clamp_to_limits as clamp_to_limits
from ._fit import clothing_offsets as clothing_offsets
from ._fit import coverage as coverage
from ._fit import data_energy as data_energy
from ._fit import default_joint_limits as default_joint_limits
from ._fit import fast_point_to_plane_jacobian as fast_point_to_plane_jacobian
from ._fit import fit as fit
from ._fit import gauss_newton_step as gauss_newton_step
from ._fit import prepare_observations as prepare_observations
from ._fit import visible_vertices as visible_vertices
