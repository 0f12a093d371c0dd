"""A library of parametric sport motions that drive an SMPL-format body model (see :mod:`._library`)."""

from ._library import DEFAULT_POSITION as DEFAULT_POSITION
from ._library import GRAVITY_M_S2 as GRAVITY_M_S2
from ._library import MOTIONS as MOTIONS
from ._library import Motion as Motion
from ._library import MotionFactory as MotionFactory
from ._library import _rig as _rig
from ._library import blend as blend
from ._library import concatenate as concatenate
from ._library import hermite as hermite
from ._library import make_motion as make_motion
from ._library import smootherstep as smootherstep
