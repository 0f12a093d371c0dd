"""Fitting the body model to depth observations: ICP with Gauss-Newton (DESIGN 4.2).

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
  (:func:`kinemesh_core.body_model.point_to_plane_jacobian`, DESIGN 4.2's formula).

All of it is NumPy on float64; one ICP iteration on ~2k correspondences costs ~2-3 ms (see ``benchmarks/``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from kinemesh_core.body_model import BodyModel, PosedBody, forward, rest_joints, shape_jacobian
from kinemesh_core.observations import Observation
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix, skew

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = [
    "BodyState",
    "Coverage",
    "FitOptions",
    "FitResult",
    "JointLimits",
    "PreparedObservation",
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


@dataclass(frozen=True)
class BodyState:
    """Body parameters: pose (J, 3) local rotation vectors, transl (3,), betas (B,)."""

    pose: Array
    transl: Array
    betas: Array

    def __post_init__(self) -> None:
        for name, arr, nd in (("pose", self.pose, 2), ("transl", self.transl, 1), ("betas", self.betas, 1)):
            a = np.asarray(arr, dtype=np.float64)
            if a.ndim != nd or not np.all(np.isfinite(a)):
                raise ValueError(f"BodyState.{name} must be a finite {nd}-d array, got shape {a.shape}")
            object.__setattr__(self, name, a)
        if self.pose.shape[1] != 3 or self.transl.shape != (3,):
            raise ValueError(f"BodyState needs pose (J, 3) and transl (3,), got {self.pose.shape}, {self.transl.shape}")

    def with_(self, **kw: ArrayLike) -> BodyState:
        d = {"pose": self.pose, "transl": self.transl, "betas": self.betas}
        d.update({k: np.asarray(v, dtype=np.float64) for k, v in kw.items()})
        return BodyState(**d)


@dataclass(frozen=True)
class JointLimits:
    """Limits on the local rotation vector of each joint (model frame), radians.

    lo, hi : (J, 3) a box on the components. max_angle : (J,) an optional cap on the rotation angle ``‖θ_k‖``
    (inf: none): a hinge such as the elbow cannot fold past ~150°, which no box on the components can say
    (the elbow's hinge axis is oblique in the model frame). carrying : per hinge ``(joint, C_parent, C_joint,
    max_rad)``, a cap on its anatomical ab/adduction (the Cardan angle b of :mod:`kinemesh_core.angles`,
    ``R_rel = C_parentᵀ R_k C_joint = Rx(a) Rz(b) Ry(c)``): an elbow bends forward, its carrying angle stays
    within ~20°; without the cap a fit may bend it sideways and twist the upper arm to reach the same forearm.
    """

    lo: Array
    hi: Array
    max_angle: Array | None = None
    carrying: tuple[tuple[int, Array, Array, float], ...] = ()

    def __post_init__(self) -> None:
        if self.lo.shape != self.hi.shape or self.lo.ndim != 2 or self.lo.shape[1] != 3:
            raise ValueError(f"JointLimits lo/hi must both be (J, 3), got {self.lo.shape}, {self.hi.shape}")
        if np.any(self.lo > self.hi):
            raise ValueError("JointLimits needs lo <= hi everywhere")
        if self.max_angle is not None and (
            self.max_angle.shape != (self.lo.shape[0],) or np.any(~(self.max_angle > 0))
        ):
            raise ValueError(f"JointLimits max_angle must be ({self.lo.shape[0]},) positive, got {self.max_angle}")


# Full active elbow flexion, ~150° between the upper arm and the forearm: a fit past it has folded the forearm
# onto the upper arm (its vertices then match the upper arm's points and the fit never leaves). The cap on the
# elbow's local rotation is this minus the rest mesh's own bend (41° for the default model's A-pose, 0° for a
# straight-armed T-pose model).
ELBOW_MAX_FLEXION_RAD = np.radians(150.0)
# The elbow's carrying angle (valgus) is 5-15° in adults; ±20° leaves room for it and for a fit's noise.
ELBOW_MAX_CARRYING_RAD = np.radians(20.0)


def default_joint_limits(model: BodyModel) -> JointLimits:
    """Anatomical box limits for SMPL-named joints in SMPL's y-up frame (x left, z forward).

    Generous ranges (they exist to forbid the impossible, not to bias the fit); the root and unknown joints are
    free. Knees flex about +x only (hyper-extension 0.1 rad allowed), elbows about −y (left) / +y (right).
    """
    J = model.n_joints
    lo = np.full((J, 3), -np.pi)
    hi = np.full((J, 3), np.pi)
    table: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
        "left_hip": ((-2.6, 1.0), (-1.2, 1.2), (-0.9, 1.6)),
        "right_hip": ((-2.6, 1.0), (-1.2, 1.2), (-1.6, 0.9)),
        "left_knee": ((-0.1, 2.7), (-0.35, 0.35), (-0.25, 0.25)),
        "right_knee": ((-0.1, 2.7), (-0.35, 0.35), (-0.25, 0.25)),
        "left_ankle": ((-0.9, 0.9), (-0.6, 0.6), (-0.6, 0.6)),
        "right_ankle": ((-0.9, 0.9), (-0.6, 0.6), (-0.6, 0.6)),
        "left_foot": ((-0.5, 0.5), (-0.3, 0.3), (-0.3, 0.3)),
        "right_foot": ((-0.5, 0.5), (-0.3, 0.3), (-0.3, 0.3)),
        "spine1": ((-0.8, 1.0), (-0.7, 0.7), (-0.6, 0.6)),
        "spine2": ((-0.5, 0.6), (-0.5, 0.5), (-0.4, 0.4)),
        "spine3": ((-0.5, 0.6), (-0.5, 0.5), (-0.4, 0.4)),
        "neck": ((-0.8, 0.9), (-0.9, 0.9), (-0.6, 0.6)),
        "head": ((-0.7, 0.7), (-0.9, 0.9), (-0.5, 0.5)),
        "left_collar": ((-0.5, 0.5), (-0.6, 0.6), (-0.6, 0.6)),
        "right_collar": ((-0.5, 0.5), (-0.6, 0.6), (-0.6, 0.6)),
        "left_elbow": ((-1.8, 1.8), (-2.8, 0.15), (-0.5, 0.5)),
        "right_elbow": ((-1.8, 1.8), (-0.15, 2.8), (-0.5, 0.5)),
        "left_wrist": ((-1.5, 1.5), (-1.0, 1.0), (-1.2, 1.2)),
        "right_wrist": ((-1.5, 1.5), (-1.0, 1.0), (-1.2, 1.2)),
        "left_hand": ((-0.5, 0.5), (-0.5, 0.5), (-0.5, 0.5)),
        "right_hand": ((-0.5, 0.5), (-0.5, 0.5), (-0.5, 0.5)),
    }
    max_angle = np.full(J, np.inf)
    names = model.joint_names
    for k, name in enumerate(names):
        if name in table:
            for a in range(3):
                lo[k, a], hi[k, a] = table[name][a]
    rest = rest_joints(model, None)
    for side in ("left", "right"):
        chain = [f"{side}_shoulder", f"{side}_elbow", f"{side}_wrist"]
        if all(n in names for n in chain):
            s_, e_, w_ = (rest[names.index(n)] for n in chain)
            u, f = e_ - s_, w_ - e_
            bend = float(np.arccos(np.clip(u @ f / (np.linalg.norm(u) * np.linalg.norm(f)), -1.0, 1.0)))
            max_angle[names.index(chain[1])] = max(ELBOW_MAX_FLEXION_RAD - bend, np.radians(60.0))
    from kinemesh_core.angles import neutral_corrections

    C = neutral_corrections(model)
    carrying = tuple(
        (k, C[int(model.parents[k])], C[k], float(ELBOW_MAX_CARRYING_RAD))
        for k in (names.index(n) for n in ("left_elbow", "right_elbow") if n in names)
        if int(model.parents[k]) >= 0
    )
    return JointLimits(lo=lo, hi=hi, max_angle=max_angle, carrying=carrying)


def _carrying_sin(R_rel: Array) -> float:
    """sin b of the intrinsic X-Z-Y Cardan angles of ``R_rel = Rx(a) Rz(b) Ry(c)``: ``−R_rel[0, 1]``."""
    return float(-R_rel[0, 1])


def clamp_to_limits(pose: ArrayLike, limits: JointLimits | None) -> Array:
    """Clamp local rotation vectors (J, 3) into the box of ``limits`` (no-op for ``None``)."""
    p = np.asarray(pose, dtype=np.float64)
    if limits is None:
        return p.copy()
    if p.shape != limits.lo.shape:
        raise ValueError(f"pose must be {limits.lo.shape} to match the limits, got {p.shape}")
    out = np.clip(p, limits.lo, limits.hi)
    for k, Cp, Ck, bmax in limits.carrying:
        R_rel = Cp.T @ rotvec_to_matrix(out[k]) @ Ck
        if abs(_carrying_sin(R_rel)) > np.sin(bmax):
            a, b, c = Rotation.from_matrix(R_rel).as_euler("XZY")
            R_new = Rotation.from_euler("XZY", [a, float(np.clip(b, -bmax, bmax)), c]).as_matrix()
            out[k] = matrix_to_rotvec(Cp @ R_new @ Ck.T)
    if limits.max_angle is not None:
        ang = np.linalg.norm(out, axis=1)
        over = ang > limits.max_angle
        if np.any(over):
            out[over] *= (limits.max_angle[over] / ang[over])[:, None]
    return out


@dataclass(frozen=True)
class FitOptions:
    """Options of :func:`fit`. Distances in metres, angles in radians.

    The schedules are indexed by ICP iteration (the last value repeats). ``visibility_iterations``: ICP iterations
    that recompute the visible set; later ones reuse the last (the pose changes by millimetres by then). ``sigma_*`` are the standard deviations
    that weigh each term against the data term (``sigma_data``); ``None`` switches a prior off.

    ``two_sided`` adds data→model pairs to the data term: up to ``data_to_model_points`` measured points per
    observation, each paired with its nearest visible model vertex (point-to-plane on that vertex's normal). The
    one-sided model→data term lets a body shrink or fold its arms onto the torso (every model vertex still finds a
    point); measured points that the model leaves unexplained pull it back. Used for the initialization's shape fit.

    ``sigma_posture`` (radians) pulls the local rotations of ``posture_joints`` (by name; the model's missing ones
    are skipped) toward the rest pose, ``‖log R_k‖² / σ_p²``. The torso's surface barely tells a tilted pelvis
    with a bent lumbar spine from an upright pelvis with a straight one, least of all while the shape is free
    and the body is clothed. Off by default: measured in ``docs/tracking.md`` ("Joint angles and clothing").

    ``fit_clothing`` estimates a clothing layer with the pose (and shape): one outward thickness ``c_k`` per body
    part, spread over the surface by the skinning weights, ``d_i = Σ_k W_ik c_k`` along the vertex normals
    (:func:`clothing_offsets`). Its prior ``‖c‖² / σ_c²`` (``sigma_clothing_m``) and the box
    ``[0, max_clothing_m]`` keep it a garment; without it the shape and the posture absorb the clothes.
    """

    max_iterations: int = 8
    tukey_schedule: tuple[float, ...] = (0.08, 0.05, 0.035, 0.025)
    prune_schedule: tuple[float, ...] = (0.15, 0.10, 0.07, 0.05)
    normal_agreement: float = 0.3
    sigma_data: float = 0.01
    sigma_translation: float | None = 0.05
    sigma_rotation: float | None = 0.35
    sigma_shape: float = 1.5
    sigma_limits: float = 0.01
    fit_shape: bool = False
    n_shape: int = 10
    max_step_rad: float = 0.4
    max_step_m: float = 0.15
    damping: float = 1e-6
    converge_step: float = 5e-4
    min_correspondences: int = 40
    occlusion_cell_rad: float = 0.012
    occlusion_depth_tol_m: float = 0.05
    min_view_cos: float = 0.3
    visibility_iterations: int = 1000
    two_sided: bool = False
    data_to_model_points: int = 1500
    sigma_posture: float | None = None
    posture_joints: tuple[str, ...] = ("spine1", "spine2", "spine3", "neck")
    fit_clothing: bool = False
    sigma_clothing_m: float = 0.02
    max_clothing_m: float = 0.05

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if not self.tukey_schedule or not self.prune_schedule:
            raise ValueError("tukey_schedule and prune_schedule need at least one value")
        if min(self.tukey_schedule) <= 0 or min(self.prune_schedule) <= 0:
            raise ValueError("schedule values must be positive")
        if self.sigma_data <= 0 or self.sigma_shape <= 0 or self.sigma_limits <= 0:
            raise ValueError("sigma_data, sigma_shape and sigma_limits must be positive")
        if self.sigma_posture is not None and self.sigma_posture <= 0:
            raise ValueError(f"sigma_posture must be positive or None, got {self.sigma_posture}")
        if not self.sigma_clothing_m > 0 or not self.max_clothing_m > 0:
            raise ValueError(
                f"sigma_clothing_m and max_clothing_m must be positive, got {self.sigma_clothing_m}, "
                f"{self.max_clothing_m}"
            )

    def tukey_c(self, it: int) -> float:
        return self.tukey_schedule[min(it, len(self.tukey_schedule) - 1)]

    def prune(self, it: int) -> float:
        return self.prune_schedule[min(it, len(self.prune_schedule) - 1)]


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


@dataclass(frozen=True, eq=False)
class PreparedObservation:
    """An :class:`Observation` with its k-d tree built (build once per frame, reuse across ICP iterations)."""

    observation: Observation
    tree: object = field(repr=False)
    forward_world: Array = field(repr=False)


def _kdtree(points: Array) -> object:
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # pykdtree's OpenMP threads fight over 2 cores otherwise
    from pykdtree.kdtree import KDTree

    return KDTree(np.ascontiguousarray(points, dtype=np.float64), leafsize=16)


def prepare_observations(observations: Sequence[Observation]) -> list[PreparedObservation]:
    """Build the k-d trees of observations (those with no point are skipped)."""
    out = []
    for o in observations:
        if o.n_points == 0:
            continue
        out.append(PreparedObservation(o, _kdtree(o.points_world), o.T_world_camera[:3, 2].copy()))
    return out


def visible_vertices(
    vertices: Array,
    normals: Array,
    viewpoint: Array,
    optical_axis: Array | None = None,
    *,
    cell_rad: float = 0.012,
    depth_tol_m: float = 0.05,
    candidates: IntArray | None = None,
    min_view_cos: float = 0.0,
) -> IntArray:
    """Indices of vertices facing ``viewpoint`` and not hidden behind other vertices.

    Facing means ``cos(angle between the normal and the direction to the viewpoint) > min_view_cos``: vertices
    seen at grazing angles are dropped (the sensor samples them sparsely and badly, and their nearest measured
    point lies off their tangent plane).

    Self-occlusion by a z-buffer over angular cells of ``cell_rad`` radians seen from the viewpoint: a vertex is
    visible when its range is within ``depth_tol_m`` of the nearest range in its cell (the whole mesh occludes).
    vertices, normals : (V, 3); viewpoint : (3,); optical_axis : (3,) the camera's z axis (or toward the centroid).
    """
    ids = np.arange(vertices.shape[0]) if candidates is None else candidates
    d = vertices - viewpoint
    rng = np.linalg.norm(d, axis=1)
    axis = optical_axis if optical_axis is not None else (vertices.mean(axis=0) - viewpoint)
    z = axis / np.linalg.norm(axis)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    dz = d @ z
    ok = dz > 1e-6
    u = np.where(ok, (d @ x) / np.where(ok, dz, 1.0), 0.0)
    v = np.where(ok, (d @ y) / np.where(ok, dz, 1.0), 0.0)
    ok &= (np.abs(u) < 3.0) & (np.abs(v) < 3.0)  # within ±72° of the axis: bounds the z-buffer's size
    u = np.where(ok, u, 0.0)
    v = np.where(ok, v, 0.0)
    iu = np.floor(u / cell_rad).astype(np.int64)
    iv = np.floor(v / cell_rad).astype(np.int64)
    iu -= iu.min()
    iv -= iv.min()
    w = int(iu.max()) + 1
    cell = iv * w + iu
    zbuf = np.full(int(cell.max()) + 1, np.inf)
    np.minimum.at(zbuf, cell[ok], rng[ok])
    facing = np.einsum("ij,ij->i", normals[ids], -d[ids]) > min_view_cos * rng[ids]
    unoccluded = rng[ids] <= zbuf[cell[ids]] + depth_tol_m
    return ids[facing & unoccluded & ok[ids]]


def fast_point_to_plane_jacobian(model: BodyModel, posed: PosedBody, vertex_ids: IntArray, normals: Array) -> Array:
    """:func:`kinemesh_core.body_model.point_to_plane_jacobian` computed with (n·3, J) BLAS products and
    elementwise (n, J) arithmetic instead of n small batched matrix products (same result, ~5x faster here).

    vertex_ids : (n,), normals : (n, 3) -> (n, 3 + 3J)
    """
    J = model.n_joints
    n = vertex_ids.shape[0]
    A = posed.skinning[:, :3, :]  # (J, 3, 4)
    rest = posed.rest_vertices[vertex_ids]
    # x[i, c, j] = (A_j [T_i; 1])_c
    x = (rest @ A[:, :, :3].reshape(3 * J, 3).T + A[:, :, 3].reshape(3 * J)).reshape(n, J, 3).transpose(0, 2, 1)
    w = model.weights[vertex_ids]  # (n, J)
    S = np.asarray(model._derived("subtree"))  # (J, J)
    a = ((x * w[:, None, :]).reshape(n * 3, J) @ S).reshape(n, 3, J)
    s = w @ S  # (n, J)
    lx = a[:, 0] - s * posed.joints[:, 0]
    ly = a[:, 1] - s * posed.joints[:, 1]
    lz = a[:, 2] - s * posed.joints[:, 2]
    nx, ny, nz = normals[:, 0:1], normals[:, 1:2], normals[:, 2:3]
    ex = ly * nz - lz * ny  # (n, J): world-axis derivative (lever × n)
    ey = lz * nx - lx * nz
    ez = lx * ny - ly * nx
    R = posed.T_world_joint[:, :3, :3]  # (J, 3, 3): local = R_kᵀ e_k
    out = np.empty((n, 3 + 3 * J))
    out[:, :3] = normals
    blk = out[:, 3:].reshape(n, J, 3)
    for m in range(3):
        blk[:, :, m] = ex * R[:, 0, m] + ey * R[:, 1, m] + ez * R[:, 2, m]
    return out


def _posed(model: BodyModel, betas: Array, pose: Array, transl: Array, offsets: Array | None) -> PosedBody:
    """``forward`` with the per-vertex normal offsets applied (``v'_i = v_i + d_i n_i``, DESIGN 4.4).

    The offsets ride on the skinned surface, so the Jacobian of the bare vertex (its lever arm is off by the
    offset, a centimetre against the tens of centimetres to the joint) is kept for the displaced one.
    """
    posed = forward(model, betas, pose, transl)
    if offsets is None:
        return posed
    return replace(posed, vertices=posed.vertices + offsets[:, None] * posed.normals)


def clothing_offsets(model: BodyModel, clothing: ArrayLike) -> Array:
    """Per-vertex normal offsets (V,) of a per-part clothing layer (J,): ``d_i = Σ_k W_ik c_k``."""
    c = np.asarray(clothing, dtype=np.float64)
    if c.shape != (model.n_joints,):
        raise ValueError(f"clothing must be ({model.n_joints},) metres, got shape {c.shape}")
    return np.asarray(model.weights @ c, dtype=np.float64)


def _check_offsets(model: BodyModel, offsets: ArrayLike | None) -> Array | None:
    if offsets is None:
        return None
    d = np.asarray(offsets, dtype=np.float64)
    if d.shape != (model.n_vertices,) or not np.all(np.isfinite(d)):
        raise ValueError(f"offsets must be ({model.n_vertices},) finite metres, got shape {d.shape}")
    return d


def _inv_right_jacobian(phi: Array) -> Array:
    """Inverse right Jacobian of SO(3) at rotation vectors phi (..., 3): d log(R exp(δ)) = Jr⁻¹ δ."""
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew(phi)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    coef = np.where(small, 1.0 / 12.0, 1.0 / ths**2 - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(ths)))
    return np.eye(3) + 0.5 * K + coef * (K @ K)


@dataclass
class _Assoc:
    ids: IntArray
    points: Array
    normals: Array
    n_visible: int
    model_side: NDArray[np.bool_] | None = None  # True for model→data pairs (None: all are)


def _associate(
    posed: PosedBody,
    prepared: Sequence[PreparedObservation],
    prune: float,
    options: FitOptions,
    candidates: IntArray | None,
    vis_cache: list[IntArray] | None = None,
) -> _Assoc:
    ids_all: list[IntArray] = []
    pts_all: list[Array] = []
    nrm_all: list[Array] = []
    side_all: list[NDArray[np.bool_]] = []
    n_vis = 0
    for k, po in enumerate(prepared):
        o = po.observation
        if vis_cache is not None and len(vis_cache) > k:
            vis = vis_cache[k]
        else:
            vis = visible_vertices(
                posed.vertices,
                posed.normals,
                o.viewpoint_world,
                po.forward_world,
                cell_rad=options.occlusion_cell_rad,
                depth_tol_m=options.occlusion_depth_tol_m,
                candidates=candidates,
                min_view_cos=options.min_view_cos,
            )
            if vis_cache is not None:
                vis_cache.append(vis)
        n_vis += vis.shape[0]
        if vis.shape[0] == 0:
            continue
        dist, idx = po.tree.query(posed.vertices[vis], k=1, distance_upper_bound=prune)  # type: ignore[attr-defined]
        ok = np.isfinite(dist) & (idx < o.n_points)
        if options.normal_agreement > -1.0 and ok.any():
            mn = o.normals_world[np.where(ok, idx, 0)]
            agree = np.einsum("ij,ij->i", mn, posed.normals[vis])
            known = np.einsum("ij,ij->i", mn, mn) > 0.5
            ok &= ~known | (agree > options.normal_agreement)
        ids_all.append(vis[ok])
        pts_all.append(o.points_world[idx[ok]])
        nrm_all.append(posed.normals[vis[ok]])
        side_all.append(np.ones(int(ok.sum()), dtype=bool))
        if options.two_sided:
            step = max(1, o.n_points // max(options.data_to_model_points, 1))
            sub = np.arange(0, o.n_points, step)
            d2, j2 = _kdtree(posed.vertices[vis]).query(o.points_world[sub], k=1, distance_upper_bound=prune)  # type: ignore[attr-defined]
            ok2 = np.isfinite(d2) & (j2 < vis.shape[0])
            if options.normal_agreement > -1.0 and ok2.any():
                mn = o.normals_world[sub]
                agree = np.einsum("ij,ij->i", mn, posed.normals[vis[np.where(ok2, j2, 0)]])
                known = np.einsum("ij,ij->i", mn, mn) > 0.5
                ok2 &= ~known | (agree > options.normal_agreement)
            v2 = vis[j2[ok2]]
            ids_all.append(v2)
            pts_all.append(o.points_world[sub[ok2]])
            nrm_all.append(posed.normals[v2])
            side_all.append(np.zeros(v2.shape[0], dtype=bool))
    if ids_all:
        side = np.concatenate(side_all)
        return _Assoc(np.concatenate(ids_all), np.concatenate(pts_all), np.concatenate(nrm_all), n_vis, side)
    return _Assoc(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)), n_vis)


def _tukey_weights(r: Array, c: float) -> Array:
    x = r / c
    return np.where(np.abs(x) < 1.0, (1.0 - x * x) ** 2, 0.0)


def _tukey_rho(r: Array, c: float) -> Array:
    x = np.minimum((r / c) ** 2, 1.0)
    return (c * c / 6.0) * (1.0 - (1.0 - x) ** 3)


def _normal_equations(
    model: BodyModel,
    posed: PosedBody,
    ids: IntArray,
    points: Array,
    normals: Array,
    c: float,
    R_cur: Array,
    betas: Array,
    prior_state: BodyState,
    R_prior: Array,
    lim: JointLimits,
    opt: FitOptions,
    B: int,
    clothing: Array | None = None,
) -> tuple[Array, Array, float, Array, Array]:
    """Gauss-Newton normal equations (H, g), energy, residuals r and IRLS weights w at ``posed``.

    Parameters are laid out ``[transl, rotations, betas[:B], clothing]``, the clothing layer (J,) only when given.
    """
    J = model.n_joints
    P = 3 + 3 * J + B + (J if clothing is not None else 0)
    pose = posed.pose
    transl = posed.transl
    inv_sd2 = 1.0 / opt.sigma_data**2
    r = np.einsum("ij,ij->i", normals, posed.vertices[ids] - points)
    w = _tukey_weights(r, c)
    Jd = fast_point_to_plane_jacobian(model, posed, ids, normals)
    if B:
        Js = shape_jacobian(model, posed, ids)[:, :, :B]
        Jd = np.concatenate([Jd, np.einsum("nab,na->nb", Js, normals)], axis=1)
    if clothing is not None:
        Jd = np.concatenate([Jd, model.weights[ids]], axis=1)  # ∂(nᵀ(v + d n − p))/∂c_k = W_ik
    Jw = Jd * (w * inv_sd2)[:, None]
    H = Jw.T @ Jd
    g = Jw.T @ r
    energy = float(inv_sd2 * _tukey_rho(r, c).sum())
    # Temporal priors toward the prediction.
    if opt.sigma_translation is not None:
        wt = 1.0 / opt.sigma_translation**2
        e = transl - prior_state.transl
        H[:3, :3] += wt * np.eye(3)
        g[:3] += wt * e
        energy += wt * float(e @ e)
    if opt.sigma_rotation is not None:
        wq = 1.0 / opt.sigma_rotation**2
        e_rot = matrix_to_rotvec(np.swapaxes(R_prior, -1, -2) @ R_cur)  # (J, 3)
        Jr = _inv_right_jacobian(e_rot)  # (J, 3, 3)
        wk = np.full(J, wq)
        wk[0] = 0.25 * wq  # whole-body turns are well observed: a weaker pull on the root
        JtJ = np.einsum("kab,kac->kbc", Jr, Jr) * wk[:, None, None]
        Jte = np.einsum("kab,ka->kb", Jr, e_rot) * wk[:, None]
        for k in range(J):
            sl = slice(3 + 3 * k, 6 + 3 * k)
            H[sl, sl] += JtJ[k]
            g[sl] += Jte[k]
        energy += float(np.sum(wk * np.sum(e_rot**2, axis=1)))
    # Joint limits (soft, in the normal equations), with the Jacobian of the rotation vector itself.
    wl = 1.0 / opt.sigma_limits**2
    viol_lo = pose < lim.lo
    viol_hi = pose > lim.hi
    if np.any(viol_lo | viol_hi):
        Jrp = _inv_right_jacobian(pose)
        ev = np.where(viol_lo, pose - lim.lo, np.where(viol_hi, pose - lim.hi, 0.0))
        for kk in np.nonzero(np.any(viol_lo | viol_hi, axis=1))[0]:
            k = int(kk)
            rows = np.nonzero(viol_lo[k] | viol_hi[k])[0]
            Jk = Jrp[k][rows]
            sl = slice(3 + 3 * k, 6 + 3 * k)
            H[sl, sl] += wl * Jk.T @ Jk
            g[sl] += wl * Jk.T @ ev[k, rows]
            energy += wl * float(ev[k, rows] @ ev[k, rows])
    # The hinges' carrying angle (JointLimits.carrying), soft as the box: sin b = −R_rel[0, 1] with
    # R_rel ← R_rel exp([C_jointᵀ δ]×) for the increment δ of R_k, so ∂ sin b / ∂δ = −C_joint (R02, 0, −R00).
    for k, Cp, Ck, bmax in lim.carrying:
        R_rel = Cp.T @ R_cur[k] @ Ck
        sin_b = _carrying_sin(R_rel)
        smax = float(np.sin(bmax))
        if abs(sin_b) > smax:
            e = sin_b - np.copysign(smax, sin_b)
            Jb = -(Ck @ np.array([R_rel[0, 2], 0.0, -R_rel[0, 0]]))
            sl = slice(3 + 3 * k, 6 + 3 * k)
            H[sl, sl] += wl * np.outer(Jb, Jb)
            g[sl] += wl * Jb * e
            energy += wl * float(e * e)
    # Posture prior: the torso joints toward the rest pose (a straight spine).
    if opt.sigma_posture is not None:
        wp = 1.0 / opt.sigma_posture**2
        names = model.joint_names
        for name in opt.posture_joints:
            if name not in names:
                continue
            k = names.index(name)
            Jk = _inv_right_jacobian(pose[k][None])[0]
            sl = slice(3 + 3 * k, 6 + 3 * k)
            H[sl, sl] += wp * Jk.T @ Jk
            g[sl] += wp * Jk.T @ pose[k]
            energy += wp * float(pose[k] @ pose[k])
    if clothing is not None:
        wc = 1.0 / opt.sigma_clothing_m**2
        sc = slice(3 + 3 * J + B, P)
        H[sc, sc] += wc * np.eye(J)
        g[sc] += wc * clothing
        energy += wc * float(clothing @ clothing)
    if B:
        ws = 1.0 / opt.sigma_shape**2
        sb = slice(3 + 3 * J, 3 + 3 * J + B)
        H[sb, sb] += ws * np.eye(B)
        g[sb] += ws * betas[:B]
        energy += ws * float(betas[:B] @ betas[:B])
    return H, g, energy, r, w


def gauss_newton_step(
    model: BodyModel,
    state: BodyState,
    vertex_ids: IntArray,
    points: Array,
    *,
    prior: BodyState | None = None,
    limits: JointLimits | None = None,
    options: FitOptions | None = None,
    iteration: int = 0,
    clothing: ArrayLike | None = None,
) -> Array:
    """One undamped Gauss-Newton step for fixed correspondences (``vertex_ids[i]`` ↔ ``points[i]``).

    The model normals at ``state`` are the residual planes. Returns the step (3 + 3J [+ n_shape] [+ J],) in the
    layout of :func:`kinemesh_core.body_model.point_to_plane_jacobian` (shape next when ``options.fit_shape``, the
    clothing layer last when ``options.fit_clothing``, starting from ``clothing`` or zeros); apply it as
    ``transl += step[:3]``, ``R_k ← R_k exp([step_k]×)``, ``betas[:n] += step[3+3J:3+3J+n]``, ``c += step[-J:]``.
    """
    opt = options or FitOptions()
    lim = (
        limits
        if limits is not None
        else JointLimits(np.full(state.pose.shape, -np.inf), np.full(state.pose.shape, np.inf))
    )
    B = min(opt.n_shape, model.n_betas) if opt.fit_shape else 0
    cloth = None
    if opt.fit_clothing:
        cloth = np.zeros(model.n_joints) if clothing is None else np.asarray(clothing, dtype=np.float64)
    posed = _posed(
        model, state.betas, state.pose, state.transl, None if cloth is None else clothing_offsets(model, cloth)
    )
    ids = np.asarray(vertex_ids, dtype=np.int64)
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape != (ids.shape[0], 3):
        raise ValueError(f"points must be ({ids.shape[0]}, 3), got {pts.shape}")
    pr = prior if prior is not None else state
    H, g, _, _, _ = _normal_equations(
        model,
        posed,
        ids,
        pts,
        posed.normals[ids],
        opt.tukey_c(iteration),
        rotvec_to_matrix(state.pose),
        posed.betas,
        pr,
        rotvec_to_matrix(pr.pose),
        lim,
        opt,
        B,
        cloth,
    )
    return np.asarray(-np.linalg.solve(H, g))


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
    posed = _posed(model, state.betas, state.pose, state.transl, _check_offsets(model, offsets))
    c = opt.tukey_c(len(opt.tukey_schedule) - 1)
    prune = opt.prune(0)
    asc = _associate(posed, prepared, prune, opt, candidates)
    cap = c * c / 6.0
    if asc.n_visible == 0:
        return float("inf"), 0
    r = np.einsum("ij,ij->i", asc.normals, posed.vertices[asc.ids] - asc.points)
    rho = _tukey_rho(r, c)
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
    d, _ = _kdtree(np.asarray(v, dtype=np.float64)).query(pts, k=1)  # type: ignore[attr-defined]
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
    d_off = _check_offsets(model, offsets)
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
        posed = _posed(model, betas, pose, transl, d_it)
        if it >= opt.visibility_iterations:  # the last fresh visibility is kept for the later iterations
            vis_cache = vis_cache if vis_cache is not None else []
        asc = _associate(posed, prepared, opt.prune(it - 1), opt, candidates, vis_cache)
        n_vis = asc.n_visible
        n_corr = int(asc.ids.shape[0])
        if n_corr < opt.min_correspondences:
            reason = f"too few correspondences ({n_corr} < {opt.min_correspondences})"
            converged = False
            break
        c = opt.tukey_c(it - 1)
        R_cur = rotvec_to_matrix(pose)
        H, g, energy, r, w = _normal_equations(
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
        pose = clamp_to_limits(matrix_to_rotvec(R_new), lim)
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
