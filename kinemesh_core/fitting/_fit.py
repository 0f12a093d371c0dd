"""The ICP loop (:func:`fit`), its outcome (:class:`FitResult`) and the scores of a posed model on the data
(:func:`data_energy`, :func:`coverage`).

Each ICP iteration poses the model, associates (:mod:`._correspondences`), solves the damped normal equations
(:mod:`._solver`) for the free parameters, limits the step (a trust region on the largest joint rotation and on
the translation), applies it and clamps the pose into the joint limits. Tukey's ``c`` and the pruning distance
shrink along :attr:`FitOptions.tukey_schedule` / :attr:`FitOptions.prune_schedule` over the iterations
(coarse-to-fine: a far start can still lock on).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core._numba import matrix_to_rotvec as fast_matrix_to_rotvec
from kinemesh_core._numba import rotvec_to_matrix
from kinemesh_core.body_model import BodyModel, forward
from kinemesh_core.observations import Observation
from kinemesh_core.typed import Array, IntArray

from ._correspondences import PreparedObservation, associate, build_kdtree, prepare_observations
from ._options import FitOptions
from ._solver import normal_equations, tukey_rho
from ._state import (
    BodyState,
    JointLimits,
    check_offsets,
    clamp_to_limits,
    clothing_offsets,
    default_joint_limits,
    posed_with_offsets,
)


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit`.

    ``converged`` is False with a ``reason`` when the fit had too few correspondences or the normal matrix was
    singular; the parameters are then the best ones reached (possibly the start). Residual statistics are over the
    final correspondences: ``rms_residual_m`` (point-to-plane, unweighted), ``inlier_fraction`` (share of the
    visible vertices that found a point within the final pruning distance and Tukey's c).
    """

    converged: bool
    reason: str
    state: BodyState
    iterations: int
    n_correspondences: int
    n_visible: int
    rms_residual_m: float
    median_abs_residual_m: float
    inlier_fraction: float
    energy: float
    clothing: Array | None = None  # (J,) per-part thickness, metres, when ``options.fit_clothing``

    @property
    def pose(self) -> Array:
        return self.state.pose

    @property
    def transl(self) -> Array:
        return self.state.transl

    @property
    def betas(self) -> Array:
        return self.state.betas

    def __bool__(self) -> bool:
        return self.converged


def data_energy(
    model: BodyModel,
    prepared: Sequence[PreparedObservation],
    state: BodyState,
    *,
    options: FitOptions | None = None,
    candidates: IntArray | None = None,
    offsets: ArrayLike | None = None,
) -> tuple[float, int]:
    """Robust data energy (mean Tukey loss over visible vertices, unmatched counted at the cap) and matches.

    Used to score initialization hypotheses: lower is better. ``offsets`` as in :func:`fit`.
    """
    opt = options or FitOptions()
    posed = posed_with_offsets(model, state.betas, state.pose, state.transl, check_offsets(model, offsets))
    c = opt.tukey_c(len(opt.tukey_schedule) - 1)
    prune = opt.prune(0)
    asc = associate(posed, prepared, prune, opt, candidates)
    cap = c * c / 6.0
    if asc.n_visible == 0:
        return float("inf"), 0
    r = np.einsum("ij,ij->i", asc.normals, posed.vertices[asc.ids] - asc.points)
    rho = tukey_rho(r, c)
    total = float(rho.sum() + cap * (asc.n_visible - asc.ids.shape[0]))
    return total / asc.n_visible, int(asc.ids.shape[0])


@dataclass(frozen=True)
class Coverage:
    """How well a posed model explains the measured points (the data→model side of a fit).

    ``unexplained_fraction``: share of the measured points farther than ``threshold_m`` from every model vertex;
    ``mean_distance_m``: mean point→nearest-vertex distance, each capped at ``cap_m`` (a one-sided chamfer);
    ``n_points``: points used (a regular subsample).
    """

    unexplained_fraction: float
    mean_distance_m: float
    n_points: int
    threshold_m: float


def coverage(
    model: BodyModel,
    observations: Sequence[Observation] | Sequence[PreparedObservation],
    state: BodyState,
    *,
    threshold_m: float = 0.05,
    cap_m: float = 0.1,
    max_points: int = 4000,
    vertices: Array | None = None,
) -> Coverage:
    """Data→model coverage of ``state`` on ``observations`` (see :class:`Coverage`).

    A model→data fit can sit comfortably with its arms folded onto the torso: every model vertex finds a point.
    The measured points of the real arms are then far from the model, which this measures. ``vertices`` (V, 3)
    may pass the posed vertices when already computed. Returns ``Coverage`` with fraction 1.0 and 0 points when
    there is no point.
    """
    if threshold_m <= 0 or cap_m <= 0 or max_points < 1:
        raise ValueError(
            f"threshold_m, cap_m and max_points must be positive, got {threshold_m}, {cap_m}, {max_points}"
        )
    obs = [o.observation if isinstance(o, PreparedObservation) else o for o in observations]
    pts_l = [o.points_world for o in obs if o.n_points > 0]
    if not pts_l:
        return Coverage(1.0, cap_m, 0, threshold_m)
    pts = np.concatenate(pts_l)
    pts = pts[:: max(1, pts.shape[0] // max_points)]
    v = (
        vertices
        if vertices is not None
        else forward(model, state.betas, state.pose, state.transl, compute_normals=False).vertices
    )
    d, _ = build_kdtree(np.asarray(v, dtype=np.float64)).query(pts, k=1)  # type: ignore[attr-defined]
    d = np.minimum(np.asarray(d, dtype=np.float64), cap_m)
    return Coverage(float(np.mean(d > threshold_m)), float(np.mean(d)), int(pts.shape[0]), threshold_m)


def fit(
    model: BodyModel,
    observations: Sequence[Observation] | Sequence[PreparedObservation],
    start: BodyState,
    *,
    prior: BodyState | None = None,
    limits: JointLimits | None = None,
    options: FitOptions | None = None,
    candidates: IntArray | None = None,
    free_joints: NDArray[np.bool_] | None = None,
    offsets: ArrayLike | None = None,
    clothing: ArrayLike | None = None,
) -> FitResult:
    """Fit pose (and shape when ``options.fit_shape``) to one or several observations by ICP + Gauss-Newton.

    Parameters
    ----------
    model : the body model.
    observations : one per sensor (or per sensor and frame, all assumed simultaneous); pass
        :func:`prepare_observations` output to reuse k-d trees.
    start : the starting parameters (e.g. the predicted pose).
    prior : the parameters the temporal priors pull toward (default: ``start``).
    limits : joint limits (default :func:`default_joint_limits`); pass ``JointLimits`` with ±inf to disable.
    options : :class:`FitOptions`.
    candidates : (m,) vertex ids taking part in the data term (default: all). A subsample speeds up tracking.
    free_joints : (J,) bool, joints whose rotation is optimised (default: all).
    offsets : (V,) per-vertex normal offsets (clothes, hair; :mod:`kinemesh_core.deformation`) the data term
        fits with, so that clothing is explained by the offsets instead of pulling the pose.
    clothing : (J,) the clothing layer to start from when ``options.fit_clothing`` (default: none), added to
        ``offsets``; the fitted layer is ``FitResult.clothing``.

    Returns
    -------
    FitResult
    """
    opt = options or FitOptions()
    if start.pose.shape != (model.n_joints, 3):
        raise ValueError(f"start.pose must be ({model.n_joints}, 3), got {start.pose.shape}")
    d_off = check_offsets(model, offsets)
    lim = limits if limits is not None else default_joint_limits(model)
    if any(isinstance(o, Observation) for o in observations):
        prepared = prepare_observations([o for o in observations if isinstance(o, Observation)])
    else:
        prepared = [o for o in observations if isinstance(o, PreparedObservation)]
    prior_state = prior if prior is not None else start
    J = model.n_joints
    B = min(opt.n_shape, model.n_betas) if opt.fit_shape else 0
    cloth: Array | None = None
    if opt.fit_clothing:
        cloth = np.zeros(J) if clothing is None else np.clip(np.asarray(clothing, dtype=np.float64), 0.0, None)
        if cloth.shape != (J,) or not np.all(np.isfinite(cloth)):
            raise ValueError(f"clothing must be ({J},) finite metres, got shape {cloth.shape}")
    P = 3 + 3 * J + B + (J if cloth is not None else 0)
    free = np.ones(J, dtype=bool) if free_joints is None else np.asarray(free_joints, dtype=bool)
    pose = clamp_to_limits(start.pose, lim)
    transl = start.transl.copy()
    betas = np.zeros(model.n_betas)
    betas[: start.betas.shape[0]] = start.betas[: model.n_betas]
    R_prior = rotvec_to_matrix(prior_state.pose)

    mask = np.ones(P, dtype=bool)
    mask[3 : 3 + 3 * J][~np.repeat(free, 3)] = False

    reason = "max_iterations"
    converged = False
    it = 0
    last_r = np.zeros(0)
    last_w = np.zeros(0)
    n_vis = 0
    n_corr = 0
    energy = float("nan")
    vis_cache: list[IntArray] | None = None
    for it in range(1, opt.max_iterations + 1):
        d_it = d_off
        if cloth is not None:
            layer = clothing_offsets(model, cloth)
            d_it = layer if d_off is None else d_off + layer
        posed = posed_with_offsets(model, betas, pose, transl, d_it)
        if it >= opt.visibility_iterations:  # the last fresh visibility is kept for the later iterations
            vis_cache = vis_cache if vis_cache is not None else []
        asc = associate(posed, prepared, opt.prune(it - 1), opt, candidates, vis_cache)
        n_vis = asc.n_visible
        n_corr = int(asc.ids.shape[0])
        if n_corr < opt.min_correspondences:
            reason = f"too few correspondences ({n_corr} < {opt.min_correspondences})"
            converged = False
            break
        c = opt.tukey_c(it - 1)
        R_cur = posed.rotations_local  # rotvec_to_matrix(pose), made by the forward pass
        H, g, energy, r, w = normal_equations(
            model, posed, asc.ids, asc.points, asc.normals, c, R_cur, betas, prior_state, R_prior, lim, opt, B, cloth
        )
        last_r, last_w = r, w
        if asc.model_side is not None and asc.model_side.shape == w.shape:
            last_w = np.where(asc.model_side, w, 0.0)
        Hm = H[np.ix_(mask, mask)]
        gm = g[mask]
        Hm[np.diag_indices_from(Hm)] += opt.damping * (1.0 + np.diag(Hm))
        try:
            step_m = -np.linalg.solve(Hm, gm)
        except np.linalg.LinAlgError:
            reason = "singular normal equations"
            converged = False
            break
        if not np.all(np.isfinite(step_m)):
            reason = "non-finite step"
            break
        step = np.zeros(P)
        step[mask] = step_m
        # Trust region: limit the largest joint rotation and the translation of one step.
        dq = step[3 : 3 + 3 * J].reshape(J, 3)
        ang = np.linalg.norm(dq, axis=1)
        scale = min(1.0, opt.max_step_rad / max(float(ang.max()), 1e-12))
        tnorm = float(np.linalg.norm(step[:3]))
        scale = min(scale, opt.max_step_m / max(tnorm, 1e-12))
        step *= scale
        transl = transl + step[:3]
        R_new = R_cur @ rotvec_to_matrix(step[3 : 3 + 3 * J].reshape(J, 3))
        pose = clamp_to_limits(fast_matrix_to_rotvec(R_new), lim)
        if B:
            betas[:B] += step[3 + 3 * J : 3 + 3 * J + B]
        if cloth is not None:
            cloth = np.clip(cloth + step[3 + 3 * J + B :], 0.0, opt.max_clothing_m)
        size = max(float(np.abs(step[:3]).max()), float(ang.max() * scale) * 0.1)
        if size < opt.converge_step and it >= min(len(opt.tukey_schedule), opt.max_iterations):
            converged = True
            reason = "converged"
            break
    else:
        converged = True
        reason = "max_iterations"
    state = BodyState(pose=pose, transl=transl, betas=betas)
    inl = float(np.count_nonzero(last_w > 0) / max(n_vis, 1))
    return FitResult(
        converged=converged,
        reason=reason,
        state=state,
        iterations=it,
        n_correspondences=n_corr,
        n_visible=n_vis,
        rms_residual_m=float(np.sqrt(np.mean(last_r**2))) if last_r.size else float("nan"),
        median_abs_residual_m=float(np.median(np.abs(last_r))) if last_r.size else float("nan"),
        inlier_fraction=inl,
        energy=energy,
        clothing=cloth,
    )
