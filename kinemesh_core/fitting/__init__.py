"""Fitting the body model to depth observations: ICP with Gauss-Newton.

The energy, for parameters θ = (t, δ_0..δ_{J-1}[, β]):

``E = Σ_i ψ_c(n_iᵀ(v_i − p_i)) / σ_d²
      + ‖β‖² / σ_β²                                  (shape prior, only when fitting shape)
      + ‖t − t̂‖² / σ_t²                               (translation change, toward the prediction t̂)
      + Σ_k ‖log(R̂_kᵀ R_k)‖² / σ_q²                   (joint rotation change, toward the predicted R̂_k)
      + Σ_k Σ_a hinge(θ_ka − [lo_ka, hi_ka])² / σ_lim²  (joint limits on the local rotation vectors)``

* **Data term.** Point-to-plane on the *model* normal ``n_i``; pairs (v_i, p_i) are the visible model vertices
  (facing the sensor and passing a z-buffer self-occlusion test from that sensor's viewpoint) with their nearest
  measured point (pykdtree), kept when closer than the pruning distance of the schedule and when the measured
  normal agrees with the model normal. ψ_c is Tukey's biweight solved by IRLS, weight ``(1 − (r/c)²)²`` inside
  ``c``; ``c`` and the pruning distance shrink along :attr:`FitOptions.tukey_schedule` /
  :attr:`FitOptions.prune_schedule` over the ICP iterations (coarse-to-fine: a far start can still lock on).
* **Temporal priors.** The paper regularises toward the previous frame's parameters; we regularise toward the
  *predicted* pose (constant angular / linear velocity, :mod:`kinemesh_core.tracking`), which is the previous
  pose when no velocity is known. Limbs no sensor sees in a frame then keep moving as predicted instead of
  freezing or drifting. Rotations use the geodesic distance (the quaternion angle), linearised with the inverse
  right Jacobian of SO(3).
* **Joint limits** (:class:`JointLimits`): a box on each joint's local rotation vector in the model frame,
  enforced softly in the normal equations (stiff ``σ_lim``) and hard by clamping after every step, so impossible
  poses (knees or elbows bending backwards, heads turned 180°) are never reached. The default table,
  :func:`default_joint_limits`, is written for SMPL's y-up frame (x to the subject's left, z forward): knee flexion
  is +x, left elbow flexion −y, right elbow +y.
* **Parametrisation.** Translation additively; each joint's local rotation by a right-multiplied increment
  ``R_k ← R_k · exp([δ_k]×)``; betas additively. The analytic Jacobian is the body model's
  (:func:`kinemesh_core.body_model.point_to_plane_jacobian`).

All of it is float64: NumPy, with compiled kernels (numba, :mod:`._kernels`: the data rows of the normal
equations and the visibility test; each tested against its NumPy reference). The modules: :mod:`._state` (the parameters, joint limits, offsets),
:mod:`._options` (:class:`FitOptions`), :mod:`._correspondences` (k-d trees, visibility, association),
:mod:`._solver` (the normal equations, priors, one Gauss-Newton step), :mod:`._fit` (the ICP loop, the scores).
"""

from ._correspondences import PreparedObservation as PreparedObservation
from ._correspondences import build_kdtree as build_kdtree
from ._correspondences import prepare_observations as prepare_observations
from ._correspondences import visible_vertices as visible_vertices
from ._fit import Coverage as Coverage
from ._fit import FitResult as FitResult
from ._fit import coverage as coverage
from ._fit import data_energy as data_energy
from ._fit import fit as fit
from ._options import FitOptions as FitOptions
from ._solver import fast_point_to_plane_jacobian as fast_point_to_plane_jacobian
from ._solver import gauss_newton_step as gauss_newton_step
from ._state import ELBOW_MAX_CARRYING_RAD as ELBOW_MAX_CARRYING_RAD
from ._state import ELBOW_MAX_FLEXION_RAD as ELBOW_MAX_FLEXION_RAD
from ._state import BodyState as BodyState
from ._state import JointLimits as JointLimits
from ._state import clamp_to_limits as clamp_to_limits
from ._state import clothing_offsets as clothing_offsets
from ._state import default_joint_limits as default_joint_limits

__all__ = [
    "ELBOW_MAX_CARRYING_RAD",
    "ELBOW_MAX_FLEXION_RAD",
    "BodyState",
    "Coverage",
    "FitOptions",
    "FitResult",
    "JointLimits",
    "PreparedObservation",
    "build_kdtree",
    "clamp_to_limits",
    "clothing_offsets",
    "coverage",
    "data_energy",
    "default_joint_limits",
    "fast_point_to_plane_jacobian",
    "fit",
    "gauss_newton_step",
    "prepare_observations",
    "visible_vertices",
]
