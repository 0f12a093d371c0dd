"""Static initialization of the body: rough pose, then shape + pose from all sensors, first deformations
(``docs/tracking.md``, Initialization).

The subject holds the prescribed static pose (A-pose facing the +x axis marker) for the ``init`` capture.

1. **Rough pose.** With keypoints from a :class:`~kinemesh_core.detection.PoseDetector`, each colour keypoint is
   lifted to 3D: its colour-camera ray is mapped into the depth camera with the device's ``T_depth_color`` and the
   measured point closest to that ray is taken. The heading comes from the lifted hips and shoulders
   (``forward = (left − right) × up``), the root from the lifted hip centre. Without keypoints (the default
   :class:`~kinemesh_core.detection.PrescribedPoseDetector`), the root is the centre of the point cloud and
   ``n_headings`` heading hypotheses are tried.
2. Every hypothesis starts from the prescribed pose, is fitted (pose only, wide correspondence schedule) to all
   sensors' points together and scored by the robust data energy; the best is kept.
3. **Shape + pose** are then fitted to several frames of all sensors at once (one data term per sensor and frame,
   the subject being static), the shape prior keeping the betas small.
4. **Deformations**: a first estimate from the same frames (:mod:`kinemesh_core.deformation`).

:func:`locate_body` does steps 1-2 (pose only, shape given) and serves to start a take from the initialized
shape wherever the subject stands when the take begins.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from kinemesh_core._parallel import thread_map
from kinemesh_core.body_model import Y_UP_TO_Z_UP_MATRIX, BodyModel, KnownShape, ModelId, forward, rest_joints
from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.deformation import (
    DeformationOptions,
    DeformationState,
    mean_edge_length,
    mesh_neighbours,
    part_adjacency,
    point_parts,
    smooth_offsets,
    update_deformation,
)
from kinemesh_core.detection import Keypoints2D
from kinemesh_core.fitting import (
    BodyState,
    Coverage,
    FitOptions,
    FitResult,
    JointLimits,
    PreparedObservation,
    build_kdtree,
    clothing_offsets,
    coverage,
    data_energy,
    default_joint_limits,
    fit,
    prepare_observations,
    visible_vertices,
)
from kinemesh_core.limbs import LIMBS, LimbVerdict, align_limbs, limb_of_vertex, limb_verdicts
from kinemesh_core.observations import Observation
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix
from kinemesh_core.typed import Array

log = logging.getLogger(__name__)


__all__ = [
    "InitOptions",
    "InitResult",
    "arm_hypotheses",
    "facing_heading",
    "heading_from_keypoints",
    "initialize",
    "lift_keypoints",
    "locate_body",
    "prescribed_pose",
    "standing_pelvis_height",
    "transl_for_pelvis",
]


@dataclass(frozen=True)
class InitOptions:
    """Options of :func:`initialize`."""

    n_headings: int = 8
    rough_fit: FitOptions = field(default_factory=FitOptions.init_rough)
    shape_fit: FitOptions = field(default_factory=FitOptions.init_shape)
    root_shape_fit: FitOptions = field(default_factory=FitOptions.init_root_shape)
    root_shape_rounds: int = 2
    # ... and from a known shape (``initialize(known_shape=...)``): the coarse stage finds the body's proportions
    # from the mean shape before the limbs are freed; a known shape has them, and one round places the root on them
    # (none leaves the root where the rough fit of the limbs-held body put it: joints off by a few mm more).
    known_shape_root_shape_rounds: int = 1
    one_sided_shape_fit: FitOptions | None = field(default_factory=FitOptions.init_shape_one_sided)
    shape_rounds: int = 2
    coverage_threshold_m: float = 0.05
    max_unexplained_fraction: float = 0.04
    deformation: DeformationOptions = field(default_factory=DeformationOptions)
    min_points: int = 300
    prescribed_heading_rad: float = 0.0
    # The athlete stands straight at init: a prior (radians) holding the spine and neck near the rest pose in the
    # shape fits, so that clothing goes into the shape rather than into a bent lumbar spine and a tilted pelvis.
    # None (default): no prior (benchmarks/README.md, joint angles, has its ablation).
    posture_sigma_rad: float | None = None
    # Clothing layer (FitOptions.fit_clothing): the shape fits estimate one outward thickness per body part with
    # the shape and pose, and weigh the data by ``clothing_sigma_data_m`` instead of the fits' ``sigma_data``. At
    # the usual 1 cm the data term, tens of thousands of pairs, outweighs every prior, so the shape and posture
    # soak up each detail of the garments the layer cannot draw (hems, folds) and the betas grow to dress the
    # body; at 10 cm the priors (betas small, clothing thin but free) decide what the data cannot. None: no layer.
    clothing_sigma_data_m: float | None = 0.1
    # A later shape+pose hypothesis (one-sided, prescribed limbs) replaces the first only when its mean
    # point→model distance is lower by more than this: a tenth of a millimetre is noise, not a better body.
    hypothesis_margin_m: float = 0.0005
    # Always try the prescribed limbs as a third hypothesis (False: only when the first leave too many points
    # unexplained, as before; one shape + pose fit less).
    always_prescribed_limbs: bool = True
    # The dressed surface the take's fits wear (``InitResult.dress``): the init's per-vertex deformations (the
    # measured points along each vertex normal, smoothed over the mesh), kept to [0, this]: clothes only add
    # thickness, and a negative offset is a pose error. It draws what the per-part layer cannot (a hem, folds, a
    # loose shirt's back). None: the dress is the clothing layer alone.
    dress_max_m: float | None = 0.05
    # ... and, with a clothing layer, to at most twice the layer plus this.
    dress_margin_m: float = 0.003
    # Arm hypotheses after the rough fit (the athlete's arms need not be the model's rest arms): per side the
    # rough fit's arms, the model's rest arms, straight arms (elbow ``arm_straight_elbow_deg``) at each of these
    # shoulder abductions, and the keypoints' arms when there are keypoints; each is fitted cheaply
    # (``arm_fit``, one instant) and scored per arm on the data→model and model→data distances; the best arm
    # of each side starts the shape + pose fits. () switches the hypotheses off.
    arm_abductions_deg: tuple[float, ...] = (30.0, 45.0, 60.0)
    arm_straight_elbow_deg: float = 5.0
    arm_fit: FitOptions = field(default_factory=FitOptions.init_arms)
    arm_upright_torso: bool = True  # the hypotheses start with the spine, neck and collars in the rest pose
    # An arm the per-limb check finds off after the shape + pose fits is fitted again (``arm_fit``, every instant)
    # as it stands and with its wrist and hand neutral, and takes the best of those by :func:`_arm_costs` when it
    # beats the arm as it stands by ``arm_repair_margin`` of its cost (a loose sleeve hides the forearm's twist,
    # and the fits turn the wrist to lay the hand on the sleeve: the hand 86 mm off). False: no repair.
    arm_repair: bool = True
    arm_repair_margin: float = 0.1
    # The per-limb check (kinemesh_core.limbs.limb_verdicts): of the points nearest a limb, at most this share
    # farther than ``coverage_threshold_m`` from the body; of its surface a sensor should see, at most this share
    # without a point of that sensor; its joints within this of the 3D keypoints.
    limb_max_unexplained: float = 0.12
    limb_max_unseen: float = 0.2
    limb_max_keypoint_m: float = 0.08
    # Threads fitting independent hypotheses at once (headings, arms, the shape + pose hypotheses): the result is
    # the serial one, 1 fits them one after the other.
    workers: int = 2

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.known_shape_root_shape_rounds < 0:
            raise ValueError(f"known_shape_root_shape_rounds must be >= 0, got {self.known_shape_root_shape_rounds}")
        if self.n_headings < 1 or self.shape_rounds < 0:
            raise ValueError(
                f"n_headings must be >= 1 and shape_rounds >= 0, got {self.n_headings}, {self.shape_rounds}"
            )
        if self.posture_sigma_rad is not None and not self.posture_sigma_rad > 0:
            raise ValueError(f"posture_sigma_rad must be positive or None, got {self.posture_sigma_rad}")
        if self.clothing_sigma_data_m is not None and not self.clothing_sigma_data_m > 0:
            raise ValueError(f"clothing_sigma_data_m must be positive or None, got {self.clothing_sigma_data_m}")
        if self.dress_max_m is not None and not self.dress_max_m > 0:
            raise ValueError(f"dress_max_m must be positive or None, got {self.dress_max_m}")
        if not self.dress_margin_m >= 0:
            raise ValueError(f"dress_margin_m must be >= 0, got {self.dress_margin_m}")
        if not (self.limb_max_unexplained > 0 and self.limb_max_unseen > 0 and self.limb_max_keypoint_m > 0):
            raise ValueError(
                f"limb_max_unexplained, limb_max_unseen and limb_max_keypoint_m must be positive, got "
                f"{self.limb_max_unexplained}, {self.limb_max_unseen}, {self.limb_max_keypoint_m}"
            )


@dataclass(frozen=True)
class InitResult:
    """Outcome of :func:`initialize` (``ok`` False with a ``reason`` when it could not find the body)."""

    ok: bool
    reason: str
    state: BodyState
    deformation: DeformationState
    fit: FitResult | None
    heading_rad: float
    hypotheses: tuple[tuple[float, float], ...] = ()  # (heading, energy) per hypothesis
    coverage: Coverage | None = None  # data→model coverage of the final state on every init observation
    attempts: tuple[tuple[str, float], ...] = ()  # (hypothesis, mean point→model distance m) per shape+pose fit
    clothing: Array | None = None  # (J,) the clothing layer (metres per body part), see InitOptions
    dress: Array | None = None  # (V,) metres along the normals: the surface every fit of a take wears, see InitOptions
    model_id: ModelId | None = None  # the model ``state.betas`` belong to
    shape_seed: str = ""  # "" no known shape given; "known shape" when it seeded the fits; else why it was not used
    limbs: tuple[LimbVerdict, ...] = ()  # the per-limb check of the final body (kinemesh_core.limbs)
    arms: tuple[tuple[str, float, float], ...] = ()  # (arm hypothesis, left cost m, right cost m)
    arm_choice: tuple[str, str] = ("", "")  # the (left, right) arm hypothesis the shape + pose fits started from
    keypoints_3d: dict[str, Array] | None = None  # the 3D keypoints the init used (None: depth only)
    # (side, hypothesis taken or "as it stood", arm cost before, after; metres) per arm fitted again because the
    # per-limb check found it off (InitOptions.arm_repair)
    arm_repairs: tuple[tuple[str, str, float, float], ...] = ()

    def __bool__(self) -> bool:
        return self.ok

    @property
    def poor(self) -> bool:
        """True when the body was found but leaves measured points unexplained or a limb off (see ``reason``)."""
        return self.ok and self.reason.startswith("poor")

    @property
    def poor_limbs(self) -> tuple[str, ...]:
        """The limbs the per-limb check found not explained."""
        return tuple(v.limb for v in self.limbs if not v.ok)


def prescribed_pose(model: BodyModel, heading_rad: float = 0.0) -> Array:
    """The prescribed static pose (the model's rest A-pose) standing up in the world, facing ``heading_rad``
    (0 = +x). -> (J, 3). A y-up model facing +z faces −y after the axis change, hence the extra +90° turn."""
    pose = np.zeros((model.n_joints, 3))
    Rz = rotvec_to_matrix(np.array([0.0, 0.0, heading_rad + np.pi / 2]))
    pose[0] = matrix_to_rotvec(Rz @ Y_UP_TO_Z_UP_MATRIX)
    return pose


def transl_for_pelvis(model: BodyModel, betas: Array, pose: Array, target: Array) -> Array:
    """The root translation (3,) that puts the pelvis joint of the posed body at ``target`` (3,)."""
    p = forward(model, betas, pose, np.zeros(3), compute_normals=False)
    return np.asarray(target - p.joints[0])


def standing_pelvis_height(model: BodyModel, betas: Array) -> float:
    """Height of the pelvis above the lowest vertex in the rest pose (the model's up axis)."""
    from kinemesh_core.body_model import shaped_vertices

    ax = {"x": 0, "y": 1, "z": 2}[model.up_axis]
    v = shaped_vertices(model, betas)
    return float(rest_joints(model, betas)[0, ax] - v[:, ax].min())


def lift_keypoints(
    keypoints: Keypoints2D,
    color: CameraIntrinsics,
    T_depth_color: Array,
    observation: Observation,
    *,
    max_ray_distance_m: float = 0.05,
) -> dict[str, Array]:
    """Lift colour keypoints to world 3D using the depth points of the same device.

    For each keypoint the colour ray is mapped into the world (``T_world_depth @ T_depth_color``) and the measured
    point nearest to the ray (within ``max_ray_distance_m``) is returned. -> {name: (3,) world point}
    """
    T_world_color = observation.T_world_camera @ np.asarray(T_depth_color, dtype=np.float64)
    o = T_world_color[:3, 3]
    pts = observation.points_world
    out: dict[str, Array] = {}
    if pts.shape[0] == 0:
        return out
    rel = pts - o
    for name in keypoints.names:
        uv = keypoints.get(name)
        if uv is None:
            continue
        d = T_world_color[:3, :3] @ color.pixel_rays(uv)
        d = d / np.linalg.norm(d)
        along = rel @ d
        perp = np.linalg.norm(rel - along[:, None] * d, axis=1)
        perp = np.where(along > 0, perp, np.inf)
        i = int(np.argmin(perp))
        if perp[i] <= max_ray_distance_m:
            out[name] = pts[i]
    return out


def heading_from_keypoints(points: dict[str, Array]) -> tuple[float, Array] | None:
    """Heading (rad, 0 = facing +x) and hip centre from lifted hips/shoulders; None when too few are known."""
    lefts = [points[n] for n in ("left_hip", "left_shoulder") if n in points]
    rights = [points[n] for n in ("right_hip", "right_shoulder") if n in points]
    if not lefts or not rights:
        return None
    left = np.mean(lefts, axis=0) - np.mean(rights, axis=0)
    left[2] = 0.0
    if np.linalg.norm(left) < 0.05:
        return None
    fwd = np.cross(left, [0.0, 0.0, 1.0])
    hips = [points[n] for n in ("left_hip", "right_hip") if n in points]
    centre = np.mean(hips, axis=0) if hips else np.mean(lefts + rights, axis=0)
    return float(np.arctan2(fwd[1], fwd[0])), np.asarray(centre)


def _facing(model: BodyModel, state: BodyState) -> Array:
    """Horizontal (x, y) facing direction of a posed body: (left hip − right hip) × up."""
    j = forward(model, state.betas, state.pose, state.transl, compute_normals=False).joints
    names = model.joint_names
    left = (
        j[names.index("left_hip")] - j[names.index("right_hip")] if "left_hip" in names else np.array([0.0, 1.0, 0.0])
    )
    f = np.cross(left, [0.0, 0.0, 1.0])
    return np.asarray(f[:2] / max(float(np.linalg.norm(f[:2])), 1e-9))


def facing_heading(model: BodyModel, state: BodyState) -> float:
    """Heading (rad about z, 0 = facing +x) of a posed body, from :func:`_facing`."""
    f = _facing(model, state)
    return float(np.arctan2(f[1], f[0]))


def locate_body(
    model: BodyModel,
    observations: Sequence[Observation],
    betas: Array,
    *,
    base_pose: Array | None = None,
    headings: Sequence[float] | None = None,
    centre_xy: Array | None = None,
    options: FitOptions | None = None,
    limits: JointLimits | None = None,
    candidates: NDArray[np.int64] | None = None,
    prefer_heading: float | None = None,
    prefer_factor: float = 0.75,
    offsets: Array | None = None,
    workers: int = 1,
) -> tuple[FitResult | None, tuple[tuple[float, float], ...]]:
    """Rough pose by heading hypotheses: fit each to all observations together, keep the lowest energy.

    With ``prefer_heading`` (the protocol's prescribed heading), hypotheses within 0.4 rad of it have their energy
    multiplied by ``prefer_factor``: a near front/back-symmetric body (noise, loose clothes) must clearly fit
    better facing another way before the protocol is overruled.

    ``base_pose`` (J, 3) gives the non-root joints (default: the prescribed pose); ``offsets`` (V,) dress the body
    (the clothing layer, :func:`kinemesh_core.fitting.clothing_offsets`). ``workers``: threads fitting the
    hypotheses (the result does not depend on it). Returns the best fit (None when no hypothesis converged) and
    the (heading, energy) of each hypothesis.
    """
    opt = options or FitOptions.init_rough()
    lim = limits if limits is not None else default_joint_limits(model)
    pts = np.concatenate([o.points_world for o in observations]) if observations else np.zeros((0, 3))
    if pts.shape[0] == 0:
        return None, ()
    if centre_xy is None:
        # The body is the densest thing above the floor: median of the points, then refine on a 0.8 m disc.
        c = np.median(pts[:, :2], axis=0)
        near = pts[np.linalg.norm(pts[:, :2] - c, axis=1) < 0.8]
        centre_xy = np.median(near[:, :2], axis=0) if near.shape[0] > 50 else c
    hs = list(headings) if headings is not None else [2 * np.pi * k / 8 for k in range(8)]
    h_pelvis = standing_pelvis_height(model, betas)
    prepared = prepare_observations(observations)
    best: FitResult | None = None
    best_e = np.inf
    scores: list[tuple[float, float]] = []
    target = np.array([centre_xy[0], centre_xy[1], h_pelvis])

    def one(h: float) -> tuple[FitResult, float]:
        pose = prescribed_pose(model, h)
        if base_pose is not None:
            pose[1:] = base_pose[1:]
        start = BodyState(pose, transl_for_pelvis(model, betas, pose, target), betas)
        res = fit(model, prepared, start, limits=lim, options=opt, candidates=candidates, offsets=offsets)
        e, _ = data_energy(model, prepared, res.state, options=opt, candidates=candidates, offsets=offsets)
        return res, e

    for h, (res, e) in zip(hs, thread_map(one, hs, workers), strict=True):
        scores.append((float(h), float(e)))
        if prefer_heading is not None and abs(np.angle(np.exp(1j * (h - prefer_heading)))) < 0.4:
            e *= prefer_factor
        if res.n_correspondences > 0 and e < best_e:
            best, best_e = res, e
    return best, tuple(scores)


_ARM_JOINTS = {"left": LIMBS["left arm"], "right": LIMBS["right arm"]}
_TORSO_JOINTS = ("spine1", "spine2", "spine3", "neck", "head", "left_collar", "right_collar")


def _arm_costs(
    model: BodyModel,
    prepared: Sequence[PreparedObservation],
    states: Sequence[BodyState],
    *,
    cap_m: float = 0.1,
    max_points: int = 6000,
) -> list[tuple[float, float]]:
    """Per state, (left, right) arm cost in metres: the mean distance (capped) from the measured points of
    that arm to the body plus the mean distance (capped) from the arm's vertices each sensor should see to that
    sensor's points. The points of an arm are those whose nearest vertex is on that arm in any of the states,
    so every state is scored on the same points."""
    obs = [po.observation for po in prepared]
    pts = np.concatenate([o.points_world for o in obs])
    pts = pts[:: max(1, pts.shape[0] // max_points)]
    limb_v = limb_of_vertex(model)
    arm_ids = {side: list(LIMBS).index(f"{side} arm") for side in _ARM_JOINTS}
    dists, owners, m2d = [], [], []
    for st in states:
        posed = forward(model, st.betas, st.pose, st.transl)
        d, i = build_kdtree(posed.vertices).query(pts, k=1)  # type: ignore[attr-defined]
        dists.append(np.minimum(np.asarray(d, dtype=np.float64), cap_m))
        owners.append(limb_v[np.asarray(i, dtype=np.int64)])
        side_cost = {}
        for side, li in arm_ids.items():
            acc: list[Array] = []
            for po in prepared:
                o = po.observation
                vis = visible_vertices(
                    posed.vertices, posed.normals, o.viewpoint_world, o.T_world_camera[:3, 2], min_view_cos=0.3
                )
                vis = vis[limb_v[vis] == li]
                if vis.size:
                    dv, _ = po.tree.query(posed.vertices[vis], k=1)  # type: ignore[attr-defined]
                    acc.append(np.minimum(np.asarray(dv, dtype=np.float64), cap_m))
            side_cost[side] = float(np.mean(np.concatenate(acc))) if acc else cap_m
        m2d.append(side_cost)
    out = []
    members = {side: np.any([ow == li for ow in owners], axis=0) for side, li in arm_ids.items()}
    for d, mc in zip(dists, m2d, strict=True):
        costs = []
        for side in ("left", "right"):
            sel = members[side]
            costs.append((float(d[sel].mean()) if np.any(sel) else cap_m) + mc[side])
        out.append((costs[0], costs[1]))
    return out


def arm_hypotheses(
    model: BodyModel,
    observations: Sequence[Observation],
    state: BodyState,
    *,
    options: InitOptions | None = None,
    limits: JointLimits | None = None,
    candidates: NDArray[np.int64] | None = None,
    keypoints_3d: dict[str, Array] | None = None,
) -> tuple[BodyState, tuple[tuple[str, float, float], ...], tuple[str, str]]:
    """Several arm postures on a roughly placed body, the best per arm kept (:class:`InitOptions`).

    The hypotheses: ``state``'s own arms, the model's rest arms, straight arms at each of
    ``arm_abductions_deg``, and with ``keypoints_3d`` the arms the keypoints draw (:func:`align_limbs`). Each
    but the first is fitted (pose only, ``arm_fit``) and scored per arm by :func:`_arm_costs`; the state of the
    lowest total cost, with the other side's arm joints from that side's best, is returned with the scores
    ((name, left cost, right cost) per hypothesis) and the (left, right) choice."""
    opt = options or InitOptions()
    lim = limits if limits is not None else default_joint_limits(model)
    prepared = prepare_observations([o for o in observations if o.n_points > 0])
    names = ["rough fit", "rest arms"]
    starts: list[Array | None] = [None]
    rough = state
    if opt.arm_upright_torso:
        # The rough fit bends the spine, neck and collars to bring its arms to the measured ones; the athlete
        # stands upright, and the hypotheses start so.
        up = state.pose.copy()
        for n in _TORSO_JOINTS:
            if n in model.joint_names:
                up[model.joint_names.index(n)] = 0.0
        state = state.with_(pose=up)
    rest = state.pose.copy()
    for side in _ARM_JOINTS:
        for n in _ARM_JOINTS[side]:
            rest[model.joint_names.index(n)] = 0.0
    starts.append(rest)
    # Straight arms in the world: the body stands upright, so "down" is −z and the frontal plane holds the
    # hips' left-right line (the rough fit may have turned the spine and collars to reach the arms it had).
    posed = forward(model, state.betas, state.pose, state.transl, compute_normals=False)
    j = posed.joints
    ix = model.joint_names.index
    fwd = np.append(_facing(model, state), 0.0)
    left = np.cross([0.0, 0.0, 1.0], fwd)
    down = np.array([0.0, 0.0, -1.0])
    for a in opt.arm_abductions_deg:
        targets: dict[str, Array] = {}
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            sh, el, wr = (ix(f"{side}_{n}") for n in ("shoulder", "elbow", "wrist"))
            u = np.cos(np.radians(a)) * down + np.sin(np.radians(a)) * sgn * left
            e = np.radians(opt.arm_straight_elbow_deg)
            f = np.cos(e) * u + np.sin(e) * fwd
            lu, lf = np.linalg.norm(j[el] - j[sh]), np.linalg.norm(j[wr] - j[el])
            targets[f"{side}_shoulder"] = j[sh]
            targets[f"{side}_elbow"] = j[sh] + lu * u
            targets[f"{side}_wrist"] = j[sh] + lu * u + lf * f
        p, _ = align_limbs(model, state.betas, state.pose, state.transl, targets, limits=lim)
        names.append(f"straight {a:.0f}°")
        starts.append(p)
    if keypoints_3d:
        p, done = align_limbs(model, state.betas, state.pose, state.transl, keypoints_3d, limits=lim)
        if any(d.endswith("arm") for d in done):
            names.append("keypoints")
            starts.append(p)

    def one(sp: Array | None) -> BodyState:
        assert sp is not None
        r = fit(model, prepared, state.with_(pose=sp), limits=lim, options=opt.arm_fit, candidates=candidates)
        return r.state if r.n_correspondences > 0 else state.with_(pose=sp)

    states = [rough, *thread_map(one, starts[1:], opt.workers)]
    costs = _arm_costs(model, prepared, states)
    best_total = int(np.argmin([lc + rc for lc, rc in costs]))
    pick = {"left": int(np.argmin([c[0] for c in costs])), "right": int(np.argmin([c[1] for c in costs]))}
    pose = states[best_total].pose.copy()
    for side, k in pick.items():
        for n in _ARM_JOINTS[side]:
            pose[ix(n)] = states[k].pose[ix(n)]
    scores = tuple((n, lc, rc) for n, (lc, rc) in zip(names, costs, strict=True))
    return states[best_total].with_(pose=pose), scores, (names[pick["left"]], names[pick["right"]])


def repair_arms(
    model: BodyModel,
    prepared: Sequence[PreparedObservation],
    state: BodyState,
    sides: Sequence[str],
    *,
    options: InitOptions | None = None,
    limits: JointLimits | None = None,
    candidates: NDArray[np.int64] | None = None,
) -> tuple[BodyState, tuple[tuple[str, str, float, float], ...]]:
    """Fit the arms of ``sides`` ("left", "right") again from ``state`` (see ``InitOptions.arm_repair``).

    Per side the hypotheses are the arm as it stands and with the wrist and hand (then the wrist alone) in their
    rest rotation, each fitted (that arm's joints only, ``arm_fit``, on ``prepared``); the fit of the lowest arm cost gives
    that side's arm joints when it beats ``state``'s cost by ``arm_repair_margin``. Returns the state and, per
    side, (side, hypothesis taken or "as it stood", cost before, cost after)."""
    opt = options or InitOptions()
    lim = limits if limits is not None else default_joint_limits(model)
    ix = model.joint_names.index
    starts: list[tuple[str, str, Array]] = []
    for side in sides:
        starts.append((side, "refitted", state.pose))
        for label, joints in (("wrist and hand neutral", ("wrist", "hand")), ("wrist neutral", ("wrist",))):
            pose = state.pose.copy()
            for j in joints:
                pose[ix(f"{side}_{j}")] = 0.0
            starts.append((side, label, pose))

    def one(start: tuple[str, str, Array]) -> BodyState:
        # Only that arm's joints move: the body as fitted holds it (a free fit turns the torso to reach it).
        free = np.isin(np.arange(model.n_joints), [ix(n) for n in _ARM_JOINTS[start[0]]])
        r = fit(model, prepared, state.with_(pose=start[2]), limits=lim, options=opt.arm_fit, candidates=candidates,
                free_joints=free)  # fmt: skip
        return r.state if r.converged else state

    fitted = thread_map(one, starts, opt.workers)
    costs = _arm_costs(model, prepared, [state, *fitted])
    pose = state.pose.copy()
    notes = []
    for side in sides:
        col = 0 if side == "left" else 1
        before = costs[0][col]
        mine = [k for k, st in enumerate(starts) if st[0] == side]
        k = min(mine, key=lambda i: costs[i + 1][col])
        after = costs[k + 1][col]
        if after < (1.0 - opt.arm_repair_margin) * before:
            for n in _ARM_JOINTS[side]:
                pose[ix(n)] = fitted[k].pose[ix(n)]
            notes.append((side, starts[k][1], before, after))
        else:
            notes.append((side, "as it stood", before, before))
    return state.with_(pose=pose), tuple(notes)


def initialize(
    model: BodyModel,
    frames: Sequence[Sequence[Observation]],
    *,
    keypoints_3d: dict[str, Array] | None = None,
    options: InitOptions | None = None,
    limits: JointLimits | None = None,
    candidates: NDArray[np.int64] | None = None,
    known_shape: KnownShape | None = None,
) -> InitResult:
    """Initialize shape, pose and deformations from a static capture.

    Parameters
    ----------
    frames : a few time steps, each a list of observations (one per sensor).
    keypoints_3d : lifted keypoints (:func:`lift_keypoints`) merged over sensors; fixes heading and root.
    known_shape : the subject's shape from an earlier session (an athlete's profile). When its model id is this
        model's (:meth:`KnownShape.usable_with`), the rough pose and the shape fits start from its betas instead
        of the mean shape; otherwise it is ignored, logged, and ``InitResult.shape_seed`` says why. The betas are
        still fitted: a known shape is a start, not a constraint.
    """
    opt = options or InitOptions()
    lim = limits if limits is not None else default_joint_limits(model)
    mid = model.identity
    betas0 = np.zeros(model.n_betas)
    seed_note = ""
    if known_shape is not None:
        refusal = known_shape.usable_with(model)
        if refusal:
            log.info("initialization: %s", refusal)
            seed_note = refusal
        else:
            betas0 = np.array(known_shape.betas, dtype=np.float64)
            seed_note = "known shape"
    empty = DeformationState.zeros(model.n_vertices)
    all_obs = [o for f in frames for o in f if o.n_points > 0]
    n_pts = sum(o.n_points for o in all_obs)
    if not frames or n_pts < opt.min_points:
        return InitResult(
            False,
            f"too few measured points ({n_pts}) in the init capture",
            BodyState(prescribed_pose(model), np.zeros(3), betas0),
            empty,
            None,
            0.0,
            model_id=mid,
            shape_seed=seed_note,
        )
    first = [o for o in frames[0] if o.n_points > 0]
    headings: list[float] = [2 * np.pi * k / opt.n_headings for k in range(opt.n_headings)]
    centre = None
    base_pose = None
    if keypoints_3d:
        hk = heading_from_keypoints(keypoints_3d)
        if hk is not None:
            headings = [hk[0] + d for d in (-0.3, 0.0, 0.3)]
            centre = hk[1][:2]
            # The keypoints' arms and legs on the prescribed pose at their heading, the hips on theirs.
            p0 = prescribed_pose(model, hk[0])
            base_pose, _ = align_limbs(
                model, betas0, p0, transl_for_pelvis(model, betas0, p0, hk[1]), keypoints_3d, limits=lim
            )
    best, scores = locate_body(
        model,
        first,
        betas0,
        base_pose=base_pose,
        headings=headings,
        centre_xy=centre,
        options=opt.rough_fit,
        limits=lim,
        candidates=candidates,
        workers=opt.workers,
    )
    if best is None:
        return InitResult(
            False,
            "no heading hypothesis matched the point cloud",
            BodyState(prescribed_pose(model), np.zeros(3), betas0),
            empty,
            None,
            0.0,
            scores,
            model_id=mid,
            shape_seed=seed_note,
        )
    prepared = prepare_observations(all_obs)
    coarse_rounds = opt.known_shape_root_shape_rounds if seed_note == "known shape" else opt.root_shape_rounds
    free_root = np.zeros(model.n_joints, dtype=bool)
    free_root[0] = True

    def shape_fit_options(o: FitOptions, dressed: bool) -> FitOptions:
        if opt.posture_sigma_rad is not None:
            o = replace(o, sigma_posture=opt.posture_sigma_rad)
        if dressed and opt.clothing_sigma_data_m is not None:
            o = replace(o, fit_clothing=True, sigma_data=opt.clothing_sigma_data_m)
        return o

    def shape_and_pose(
        start: BodyState, fine: FitOptions, coarse: bool, dressed: bool = True
    ) -> tuple[BodyState, FitResult, Coverage]:
        fine = shape_fit_options(fine, dressed)
        # Coarse to fine: root + shape with the limbs held, then every joint; both two-sided (data→model pairs
        # keep the arms on the measured arms instead of folding onto the torso).
        st, last = start, best
        cloth: Array | None = None
        for _ in range(coarse_rounds if coarse else 0):
            coarse_opt = shape_fit_options(opt.root_shape_fit, dressed)
            r = fit(model, prepared, st, limits=lim, options=coarse_opt, candidates=candidates, free_joints=free_root,
                    clothing=cloth)  # fmt: skip
            if r.converged:
                st, last, cloth = r.state, r, r.clothing
        for _ in range(opt.shape_rounds):
            r = fit(model, prepared, st, limits=lim, options=fine, candidates=candidates, clothing=cloth)
            if r.converged:
                st, last, cloth = r.state, r, r.clothing
        return st, last, dressed_coverage(st, last.clothing if last is not best else None)

    def dressed_coverage(st: BodyState, cloth: Array | None) -> Coverage:
        posed = forward(model, st.betas, st.pose, st.transl)
        v = (
            posed.vertices
            if cloth is None
            else posed.vertices + clothing_offsets(model, cloth)[:, None] * posed.normals
        )
        return coverage(model, prepared, st, threshold_m=opt.coverage_threshold_m, vertices=v)

    assert best is not None
    start = best.state
    arms: tuple[tuple[str, float, float], ...] = ()
    arm_choice = ("", "")
    if opt.arm_abductions_deg or keypoints_3d:
        start, arms, arm_choice = arm_hypotheses(
            model, first, best.state, options=opt, limits=lim, candidates=candidates, keypoints_3d=keypoints_3d
        )
    # Hypotheses scored by the data→model side (mean point→model distance): the model→data energy cannot
    # tell a body that explains all the points from one that folded its arms onto the torso. They are
    # independent fits (on ``opt.workers`` threads); each later one replaces the kept one only when better by
    # the margin. Two-sided coarse to fine first; one-sided bare (a one-sided fit under a free clothing layer may
    # shrink the body inside it); from the prescribed (A-pose) limbs, keeping the root: the rough fit's wide
    # correspondences can leave a forearm on the hip, 8-11 cm off, which no later fit undoes.
    alt_pose = prescribed_pose(model)
    alt_pose[0] = best.state.pose[0]
    jobs: list[tuple[str, BodyState, FitOptions, bool, bool]] = [
        ("two-sided, coarse to fine", start, opt.shape_fit, True, True)
    ]
    if opt.one_sided_shape_fit is not None:
        jobs.append(("one-sided", start, opt.one_sided_shape_fit, False, False))
    prescribed_job = ("prescribed limbs", best.state.with_(pose=alt_pose), opt.shape_fit, True, True)
    if opt.always_prescribed_limbs:
        jobs.append(prescribed_job)

    def run(job: tuple[str, BodyState, FitOptions, bool, bool]) -> tuple[BodyState, FitResult, Coverage]:
        return shape_and_pose(job[1], job[2], job[3], dressed=job[4])

    outcomes = list(zip([j[0] for j in jobs], thread_map(run, jobs, opt.workers), strict=True))
    if not opt.always_prescribed_limbs:
        kept = outcomes[0][1]
        for _, alt in outcomes[1:]:
            if alt[2].mean_distance_m < kept[2].mean_distance_m - opt.hypothesis_margin_m:
                kept = alt
        if kept[2].unexplained_fraction > opt.max_unexplained_fraction:
            outcomes.append((prescribed_job[0], run(prescribed_job)))
    state, res, cov = outcomes[0][1]
    attempts = [(outcomes[0][0], cov.mean_distance_m)]
    for name, (sk, rk, ck) in outcomes[1:]:
        attempts.append((name, ck.mean_distance_m))
        if ck.mean_distance_m < cov.mean_distance_m - opt.hypothesis_margin_m:
            state, res, cov = sk, rk, ck
    heading = float(np.arctan2(*_facing(model, best.state)[::-1]))  # the rough fit's heading (start-of-take hypotheses)
    cloth_v = None if res.clothing is None else clothing_offsets(model, res.clothing)

    def verdicts(st: BodyState) -> tuple[LimbVerdict, ...]:
        posed = forward(model, st.betas, st.pose, st.transl)
        verts = posed.vertices if cloth_v is None else posed.vertices + cloth_v[:, None] * posed.normals
        return limb_verdicts(
            model, all_obs, verts, posed.normals, posed.joints, threshold_m=opt.coverage_threshold_m,
            max_unexplained=opt.limb_max_unexplained, max_unseen=opt.limb_max_unseen,
            max_keypoint_m=opt.limb_max_keypoint_m, keypoints=keypoints_3d,
        )  # fmt: skip

    limbs = verdicts(state)
    off_arms = [side for side in _ARM_JOINTS if any(v.limb == f"{side} arm" and not v.ok for v in limbs)]
    repairs: tuple[tuple[str, str, float, float], ...] = ()
    if opt.arm_repair and off_arms:
        state, repairs = repair_arms(model, prepared, state, off_arms, options=opt, limits=lim, candidates=candidates)
        for side, label, before, after in repairs:
            log.info("initialization: the %s arm was off; %s (arm cost %.1f -> %.1f mm)", side, label,
                     1000 * before, 1000 * after)  # fmt: skip
        if any(label != "as it stood" for _, label, _, _ in repairs):
            limbs = verdicts(state)
            cov = dressed_coverage(state, res.clothing)
    problems = []
    if cov.unexplained_fraction > opt.max_unexplained_fraction:
        problems.append(
            f"{100 * cov.unexplained_fraction:.1f} % of the measured points are farther than "
            f"{1000 * opt.coverage_threshold_m:.0f} mm from the body (limit {100 * opt.max_unexplained_fraction:.0f} %)"
        )
    problems.extend(v.reason for v in limbs if not v.ok)
    reason = "poor initialization: " + "; ".join(problems) if problems else "initialized"
    # First deformation estimate from every observation of the static capture. A vertex uses only the points on
    # its own body part or a neighbouring one (deformation.point_parts): a thigh must not take the points of a
    # hand hanging beside it as clothes.
    posed = forward(model, state.betas, state.pose, state.transl)
    sigma = opt.deformation.sigma_m or mean_edge_length(model.v_template, model.faces)
    layer = None if res.clothing is None else clothing_offsets(model, res.clothing)
    surface = posed.vertices if layer is None else posed.vertices + layer[:, None] * posed.normals
    vparts = np.argmax(model.weights, axis=1).astype(np.int64)
    adjacency = part_adjacency(model.parents)
    dstate = empty
    for po in prepared:
        o = po.observation
        vis = visible_vertices(
            posed.vertices, posed.normals, o.viewpoint_world, o.T_world_camera[:3, 2], min_view_cos=0.3
        )
        owners = point_parts(surface, vparts, adjacency, o.points_world)
        dstate = update_deformation(
            dstate,
            posed.vertices,
            posed.normals,
            vis,
            o.points_world,
            tree=po.tree,
            sigma_m=sigma,
            options=opt.deformation,
            parts=(vparts, adjacency, owners),
        )
    dress = layer
    if opt.dress_max_m is not None and np.any(dstate.W > 0):
        # The layer, which the priors decide, says where the clothes are; the dress draws their folds. A bare
        # forearm whose twist the fit got wrong must not become a 2 cm sleeve (sports-mix: p90 26 mm).
        cap = np.full(model.n_vertices, opt.dress_max_m)
        if dress is not None:
            cap = np.minimum(cap, 2.0 * dress + opt.dress_margin_m)
        dress = np.clip(smooth_offsets(dstate, mesh_neighbours(model.faces, model.n_vertices)), 0.0, cap)
    return InitResult(
        True, reason, state, dstate, res, heading, scores, cov, tuple(attempts), res.clothing, dress, mid, seed_note,
        limbs, arms, arm_choice, dict(keypoints_3d) if keypoints_3d else None, repairs,
    )  # fmt: skip
