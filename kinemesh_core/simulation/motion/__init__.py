"""A library of parametric sport motions that drive an SMPL-format body model.

Every motion is a :class:`Motion` that can be evaluated at arbitrary times,
``motion.sample(model, betas, t_s) -> (poses (T, J, 3), transl (T, 3))``, in the model's own parameter
convention (``pose[0]`` = root orientation including the model-to-world axis change, local rotation
vectors elsewhere; see :mod:`kinemesh_core.body_model`).

How a pose is built (see ``docs/simulation_motion.md``):

* Joint angles are expressed in a *canonical body frame* read off the shaped model's rest joints —
  ``left`` (left hip minus right hip, made horizontal), ``up`` (the model's up axis) and
  ``forward = left x up`` — so the same motion drives the default model, ``synthetic_smpl_like`` or an
  SMPL file whatever its rest pose (A- or T-pose arms): arm angles are measured from the hanging arm
  with a rest-pose correction per side.
* Scalar drivers (squat depth, hip flexion, ...) are smooth functions of time: quintic smootherstep
  envelopes, ``sin²`` bumps and piecewise cubic Hermite splines (C¹ everywhere, C² almost everywhere).
* The root translation is computed, not scripted: with the pose fixed, the lowest foot vertex of the
  shaped model is put on the floor (``z = 0``) and a weighted ankle midpoint at the motion's floor
  ``position`` (so feet do not skate). In flight phases the root height follows a ballistic parabola
  with ``g = 9.81 m/s²`` between the take-off and landing heights; the leg extension velocity at
  take-off/landing is solved on the shaped model so that the vertical velocity is continuous.

World frame: z up, a heading of 0° faces +x (the initialization pose faces the +x axis marker).

The modules: :mod:`._curves` (smooth scalar drivers), :mod:`._rig` (the canonical frame, angle helpers, the pose
builder), :mod:`._motion` (:class:`Motion`, grounding and flight), :mod:`._library` (the named motions),
:mod:`._composition` (:func:`make_motion`, :func:`blend`, :func:`concatenate`).
"""

from ._composition import blend as blend
from ._composition import concatenate as concatenate
from ._composition import make_motion as make_motion
from ._curves import hermite as hermite
from ._curves import smootherstep as smootherstep
from ._library import MOTIONS as MOTIONS
from ._library import MotionFactory as MotionFactory
from ._motion import DEFAULT_POSITION as DEFAULT_POSITION
from ._motion import GRAVITY_M_S2 as GRAVITY_M_S2
from ._motion import Motion as Motion
from ._rig import ArmPosture as ArmPosture
from ._rig import Rig as Rig
from ._rig import rig_for as rig_for

__all__ = [
    "DEFAULT_POSITION",
    "GRAVITY_M_S2",
    "MOTIONS",
    "ArmPosture",
    "Motion",
    "MotionFactory",
    "Rig",
    "blend",
    "concatenate",
    "hermite",
    "make_motion",
    "rig_for",
    "smootherstep",
]
