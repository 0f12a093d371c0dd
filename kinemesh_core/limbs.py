"""The body's limbs for the initialization: anatomical arm postures, limbs set from 3D keypoints, and a
per-limb check of a fitted body against the measured points (``docs/tracking.md``, Initialization).

* :func:`arm_posture` puts an arm at a shoulder abduction and an elbow flexion measured from the anatomical
  neutral (:func:`kinemesh_core.angles.neutral_corrections`), with no axial rotation of the upper arm. The
  default joint limits let the default model's elbow (bent 41° at rest) straighten only with the forearm
  turned about its long axis; the smallest such turn is taken and the wrist turns it back, so the hand keeps
  its neutral orientation.
* :func:`align_limbs` turns the shoulder/elbow (hip/knee) of a posed body so that its bones point along
  3D keypoints, joint by joint down the kinematic chain.
* :func:`limb_verdicts` says per limb (left/right arm, left/right leg, torso and head) whether the body
  explains the measured points around it: measured points the body leaves far (data→model), limb vertices a
  sensor should see but whose points are far (model→data, per sensor), residuals, and the distance to 3D
  keypoints when there are some.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from kinemesh_core.angles import neutral_corrections
from kinemesh_core.body_model import BodyModel, forward
from kinemesh_core.fitting import JointLimits, build_kdtree, clamp_to_limits, visible_vertices
from kinemesh_core.observations import Observation
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix
from kinemesh_core.typed import Array

__all__ = [
    "LIMBS",
    "LimbVerdict",
    "align_limbs",
    "arm_posture",
    "limb_of_vertex",
    "limb_verdicts",
]

# The limbs the per-limb check names; a joint's vertices are the segment below it. Joints in no limb (pelvis,
# spine, neck, collars, head) make the torso and head.
LIMBS: dict[str, tuple[str, ...]] = {
    "left arm": ("left_shoulder", "left_elbow", "left_wrist", "left_hand"),
    "right arm": ("right_shoulder", "right_elbow", "right_wrist", "right_hand"),
    "left leg": ("left_hip", "left_knee", "left_ankle", "left_foot"),
    "right leg": ("right_hip", "right_knee", "right_ankle", "right_foot"),
}
TORSO = "torso and head"
LIMB_NAMES: tuple[str, ...] = (*LIMBS, TORSO)

# Bone chains keypoints set: (proximal, middle, distal) joint names.
_CHAINS: dict[str, tuple[str, str, str]] = {
    "left arm": ("left_shoulder", "left_elbow", "left_wrist"),
    "right arm": ("right_shoulder", "right_elbow", "right_wrist"),
    "left leg": ("left_hip", "left_knee", "left_ankle"),
    "right leg": ("right_hip", "right_knee", "right_ankle"),
}


def _euler(a: float, b: float, c: float) -> Array:
    return np.asarray(Rotation.from_euler("XZY", [a, b, c]).as_matrix())


def _elbow_local(C: Array, k_sh: int, k_el: int, flexion_rad: float, limits: JointLimits | None) -> tuple[Array, Array]:
    """The elbow's local rotation for an anatomical flexion with the smallest axial forearm turn the limits
    allow, and the wrist's local rotation that turns the hand back. -> (elbow rotvec, wrist rotvec)"""

    def local(c: float) -> Array:
        return np.asarray(C[k_sh] @ _euler(-flexion_rad, 0.0, c) @ C[k_el].T)

    R0 = local(0.0)
    best_c = 0.0
    if limits is not None:
        J = limits.lo.shape[0]
        for c in sorted(np.radians(np.arange(-90.0, 91.0, 5.0)), key=abs):
            p = np.zeros((J, 3))
            p[k_el] = matrix_to_rotvec(local(float(c)))
            if np.abs(clamp_to_limits(p, limits) - p).max() < 1e-6:
                best_c = float(c)
                break
    Rc = local(best_c)
    return matrix_to_rotvec(Rc), matrix_to_rotvec(Rc.T @ R0)


def arm_posture(
    model: BodyModel,
    pose: Array,
    side: str,
    abduction_rad: float,
    elbow_flexion_rad: float,
    *,
    betas: Array | None = None,
    limits: JointLimits | None = None,
    shoulder_flexion_rad: float = 0.0,
) -> Array:
    """``pose`` (J, 3) with the ``side`` ("left"/"right") arm at an anatomical shoulder abduction (0 = hanging,
    in the body's frontal plane), shoulder flexion (forward) and elbow flexion (0 = straight), no axial
    rotation of the upper arm, the wrist neutral. With ``limits`` the forearm takes the smallest axial turn the
    limits allow (the wrist undoes it)."""
    names = model.joint_names
    out = np.array(pose, dtype=np.float64, copy=True)
    k_sh, k_el, k_wr = (names.index(f"{side}_{n}") for n in ("shoulder", "elbow", "wrist"))
    s = 1.0 if side == "left" else -1.0
    C = neutral_corrections(model, betas)
    k_par = int(model.parents[k_sh])
    C_par = C[k_par] if k_par >= 0 else np.eye(3)
    # Flexion sign: -1 turns +x rotation into anatomical flexion for shoulders and elbows (kinemesh_core.angles).
    out[k_sh] = matrix_to_rotvec(C_par @ _euler(-shoulder_flexion_rad, s * abduction_rad, 0.0) @ C[k_sh].T)
    out[k_el], out[k_wr] = _elbow_local(C, k_sh, k_el, elbow_flexion_rad, limits)
    return out


def _kabsch(src: Array, dst: Array, w: Array) -> Array:
    """Rotation R (3, 3) minimising Σ w ‖R src − dst‖² over unit vectors (rows)."""
    H = (src * w[:, None]).T @ dst
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return np.asarray(Vt.T @ np.diag([1.0, 1.0, d]) @ U.T)


def _min_rotation(a: Array, b: Array) -> Array:
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    if s < 1e-9:
        return np.eye(3)
    return rotvec_to_matrix(axis / s * np.arctan2(s, float(a @ b)))


def _angle(u: Array, v: Array) -> float:
    return float(np.arccos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v) + 1e-12), -1.0, 1.0)))


def align_limbs(
    model: BodyModel,
    betas: Array,
    pose: Array,
    transl: Array,
    keypoints: Mapping[str, Array],
    *,
    limits: JointLimits | None = None,
    min_bend_for_twist_rad: float = 0.35,
) -> tuple[Array, tuple[str, ...]]:
    """Set the arms and legs of a posed body from 3D keypoints (world): per chain shoulder→elbow→wrist
    (hip→knee→ankle) with all three keypoints, the middle joint gets the keypoints' flexion (anatomical, the
    elbow's axial turn as in :func:`arm_posture`), then the proximal joint turns the upper bone onto the
    keypoints' direction — and, when the limb is bent by more than ``min_bend_for_twist_rad``, the bending
    plane onto theirs (a straight limb keeps its axial rotation); last the middle joint turns the lower bone
    onto the keypoints by the smallest rotation. -> (pose (J, 3), the limbs set)"""
    names = model.joint_names
    out = np.array(pose, dtype=np.float64, copy=True)
    C = neutral_corrections(model, betas)
    done: list[str] = []
    for limb, (a, b, c) in _CHAINS.items():
        if not all(n in keypoints for n in (a, b, c)) or not all(n in names for n in (a, b, c)):
            continue
        P0, P1, P2 = (np.asarray(keypoints[n], dtype=np.float64) for n in (a, b, c))
        u_t, f_t = P1 - P0, P2 - P1
        if min(np.linalg.norm(u_t), np.linalg.norm(f_t)) < 0.05:
            continue
        bend = _angle(u_t, f_t)
        ka, kb, kc = names.index(a), names.index(b), names.index(c)
        if limb.endswith("arm"):
            out[kb], out[kc] = _elbow_local(C, ka, kb, bend, limits)
        else:
            out[kb] = matrix_to_rotvec(C[ka] @ _euler(bend, 0.0, 0.0) @ C[kb].T)  # knee flexion is +x
        posed = forward(model, betas, out, transl, compute_normals=False)
        j = posed.joints
        u, f = j[kb] - j[ka], j[kc] - j[kb]
        if bend > min_bend_for_twist_rad and _angle(u, f) > min_bend_for_twist_rad:
            src = np.stack([u, f, np.cross(u, f)])
            dst = np.stack([u_t, f_t, np.cross(u_t, f_t)])
            src /= np.linalg.norm(src, axis=1, keepdims=True)
            dst /= np.linalg.norm(dst, axis=1, keepdims=True)
            Q = _kabsch(src, dst, np.array([2.0, 1.0, 1.0]))
        else:
            Q = _min_rotation(u, u_t)
        G = posed.T_world_joint[ka][:3, :3]
        kp = int(model.parents[ka])
        Gp = posed.T_world_joint[kp][:3, :3] if kp >= 0 else np.eye(3)
        out[ka] = matrix_to_rotvec(Gp.T @ Q @ G)
        # What the anatomical flexion leaves (a rest bend out of the sagittal plane): the lower bone's smallest
        # turn onto the keypoints.
        posed = forward(model, betas, out, transl, compute_normals=False)
        j = posed.joints
        Ga, Gb = posed.T_world_joint[ka][:3, :3], posed.T_world_joint[kb][:3, :3]
        out[kb] = matrix_to_rotvec(Ga.T @ _min_rotation(j[kc] - j[kb], f_t) @ Gb)
        done.append(limb)
    if limits is not None:
        out = clamp_to_limits(out, limits)
    return out, tuple(done)


def limb_of_vertex(model: BodyModel) -> Array:
    """(V,) index into :data:`LIMB_NAMES` of each vertex (its largest skinning weight's joint)."""
    names = model.joint_names
    joint_limb = np.full(model.n_joints, len(LIMBS), dtype=np.int64)
    for i, joints in enumerate(LIMBS.values()):
        for n in joints:
            if n in names:
                joint_limb[names.index(n)] = i
    return np.asarray(joint_limb[np.argmax(model.weights, axis=1)])


@dataclass(frozen=True)
class LimbVerdict:
    """The per-limb check of an initialized body (:func:`limb_verdicts`).

    ``unexplained_fraction``: of the measured points nearest this limb, the share farther than the threshold
    from the body; ``unseen_fraction``: of the limb's vertices that some sensor should see, the share with no
    point of that sensor within the threshold; ``worst_sensor``: the sensor whose points disagree most;
    ``residual_mm``: median distance of the limb's explained points; ``keypoint_mm``: largest distance between
    the limb's elbow/wrist (knee/ankle) and their 3D keypoints (None without keypoints); ``reason``: "" when
    ``ok``.
    """

    limb: str
    ok: bool
    unexplained_fraction: float
    unseen_fraction: float
    residual_mm: float
    keypoint_mm: float | None = None
    worst_sensor: str = ""
    reason: str = ""

    def to_dict(self) -> dict[str, object]:
        return {
            "limb": self.limb,
            "ok": self.ok,
            "unexplained_fraction": round(self.unexplained_fraction, 4),
            "unseen_fraction": round(self.unseen_fraction, 4),
            "residual_mm": round(self.residual_mm, 1),
            "keypoint_mm": None if self.keypoint_mm is None else round(self.keypoint_mm, 1),
            "worst_sensor": self.worst_sensor,
            "reason": self.reason,
        }


_ADVICE = {
    "arm": "ask the athlete to hold the arms straight and away from the body (30-60°), palms in, and record the "
    "init capture again",
    "leg": "ask the athlete to stand with the feet apart, knees straight, and record the init capture again",
    "torso and head": "ask the athlete to stand upright facing the axis marker, and record the init capture again",
}


def limb_advice(limb: str) -> str:
    """What to ask the athlete when ``limb`` (a :data:`LIMB_NAMES` entry) is not explained."""
    return _ADVICE["arm" if limb.endswith("arm") else "leg" if limb.endswith("leg") else TORSO]


def limb_verdicts(
    model: BodyModel,
    observations: Sequence[Observation],
    vertices: Array,
    normals: Array,
    joints: Array,
    *,
    threshold_m: float = 0.05,
    max_unexplained: float = 0.12,
    max_unseen: float = 0.2,
    max_keypoint_m: float = 0.08,
    keypoints: Mapping[str, Array] | None = None,
    max_points: int = 6000,
) -> tuple[LimbVerdict, ...]:
    """Per limb (:data:`LIMB_NAMES`), whether the posed body (``vertices``/``normals`` (V, 3), the surface the
    fits wear; ``joints`` (J, 3)) explains the measured points of ``observations`` near it.

    A limb is not ``ok`` when more than ``max_unexplained`` of the measured points whose nearest vertex is on
    it lie farther than ``threshold_m`` from the body (its points are somewhere the limb is not), when more
    than ``max_unseen`` of its vertices that a sensor should see (facing it, not hidden) have none of that
    sensor's points within ``threshold_m`` (the limb is where that sensor measured nothing), or when one of its
    joints is farther than ``max_keypoint_m`` from its 3D keypoint."""
    limb_v = limb_of_vertex(model)
    n_l = len(LIMB_NAMES)
    tree = build_kdtree(np.asarray(vertices, dtype=np.float64))
    far = np.zeros(n_l)
    near = np.zeros(n_l)
    resid: list[list[float]] = [[] for _ in range(n_l)]
    seen = np.zeros(n_l)
    unseen = np.zeros(n_l)
    per_sensor: list[dict[str, float]] = [{} for _ in range(n_l)]
    obs = [o for o in observations if o.n_points > 0]
    total = sum(o.n_points for o in obs)
    for o in obs:
        step = max(1, (o.n_points * len(obs)) // max(max_points, 1))
        pts = o.points_world[::step]
        d, i = tree.query(pts, k=1)  # type: ignore[attr-defined]
        d = np.asarray(d, dtype=np.float64)
        lv = limb_v[np.asarray(i, dtype=np.int64)]
        out = d > threshold_m
        far += np.bincount(lv[out], minlength=n_l)
        near += np.bincount(lv, minlength=n_l)
        for k in range(n_l):
            sel = (lv == k) & ~out
            if np.any(sel):
                resid[k].extend(d[sel][:: max(1, int(sel.sum()) // 500)].tolist())
        # model→data, this sensor: the limb's vertices it should see, and whether its points are there
        vis = visible_vertices(vertices, normals, o.viewpoint_world, o.T_world_camera[:3, 2], min_view_cos=0.5)
        if vis.size == 0:
            continue
        dv, _ = build_kdtree(pts).query(np.asarray(vertices[vis], dtype=np.float64), k=1)  # type: ignore[attr-defined]
        miss = np.asarray(dv) > threshold_m
        lvv = limb_v[vis]
        seen += np.bincount(lvv, minlength=n_l)
        unseen += np.bincount(lvv[miss], minlength=n_l)
        for k in range(n_l):
            nk = int(np.sum(lvv == k))
            if nk:
                per_sensor[k][o.sensor_id or "?"] = per_sensor[k].get(o.sensor_id or "?", 0.0) + float(
                    np.sum(miss[lvv == k]) + np.sum(out[lv == k])
                )
    del total
    names = model.joint_names
    out_v: list[LimbVerdict] = []
    for k, limb in enumerate(LIMB_NAMES):
        uf = float(far[k] / near[k]) if near[k] else 0.0
        sf = float(unseen[k] / seen[k]) if seen[k] else 0.0
        res_mm = 1000.0 * float(np.median(resid[k])) if resid[k] else 0.0
        kp_mm = None
        if keypoints and limb in LIMBS:
            # The distal joints only: a detector's shoulders and hips are not the model's joint centres.
            ds = [
                float(np.linalg.norm(joints[names.index(n)] - np.asarray(keypoints[n])))
                for n in _CHAINS[limb][1:]
                if n in keypoints and n in names
            ]
            kp_mm = 1000.0 * max(ds) if ds else None
        worst = max(per_sensor[k], key=lambda s: per_sensor[k][s]) if per_sensor[k] else ""
        problems = []
        if uf > max_unexplained:
            problems.append(f"{100 * uf:.0f} % of its measured points are off the body")
        if sf > max_unseen:
            problems.append(f"{100 * sf:.0f} % of its surface has no measured point")
        if kp_mm is not None and kp_mm > 1000.0 * max_keypoint_m:
            problems.append(f"a joint is {kp_mm:.0f} mm from its keypoint")
        reason = ""
        if problems:
            by = f" by {worst}'s points" if worst else ""
            reason = f"{limb} not explained{by} ({'; '.join(problems)}): {limb_advice(limb)}"
        out_v.append(LimbVerdict(limb, not problems, uf, sf, res_mm, kp_mm, worst, reason))
    return tuple(out_v)
