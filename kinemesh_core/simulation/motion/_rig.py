"""The rig: a shaped model's canonical body frame, the angle helpers that turn canonical joint angles into the
model's rotation vectors, the feet used for grounding, and the pose builder of the drive functions.

The canonical frame is read off the shaped model's rest joints: ``left`` (left hip minus right hip, made
horizontal), ``up`` (the model's up axis) and ``forward = left x up``, so the same motion drives any SMPL-format
model whatever its rest pose (A- or T-pose arms): arm angles are measured from the hanging arm with a rest-pose
correction per side. :func:`rig_for` caches one :class:`Rig` per (model, betas, posture).

An :class:`ArmPosture` replaces the model's rest arms as the neutral arm posture of every motion: the rest
upper arm is first turned to hang straight down with its elbow hinge on the body's left-right axis, then abducted
in the frontal plane and the elbow set to the posture's flexion, both measured geometrically from the joints
(upper arm from the vertical, forearm from the upper arm's line). Motions that move the arms add their angles to
that neutral (elbow flexion on top of the posture's), so they start from and return to it.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.body_model import BodyModel, global_transforms, rest_joints, shaped_vertices
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix
from kinemesh_core.typed import Array

DEG = np.pi / 180.0


_UP_VECTORS = {"x": np.array([1.0, 0.0, 0.0]), "y": np.array([0.0, 1.0, 0.0]), "z": np.array([0.0, 0.0, 1.0])}


_REQUIRED_JOINTS = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
)


@dataclass(frozen=True)
class ArmPosture:
    """The neutral arm posture of a subject, degrees per side: shoulder abduction (upper arm from hanging,
    in the frontal plane) and elbow flexion (0 = straight), as measured on the posed joints. Wrists stay at
    the model's neutral."""

    left_abduction_deg: float
    right_abduction_deg: float
    left_elbow_deg: float
    right_elbow_deg: float

    def __post_init__(self) -> None:
        for name in ("left_abduction_deg", "right_abduction_deg"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and 0.0 <= v <= 120.0):
                raise ValueError(f"ArmPosture.{name} must be in [0, 120] degrees, got {v!r}")
        for name in ("left_elbow_deg", "right_elbow_deg"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and 0.0 <= v <= 140.0):
                raise ValueError(f"ArmPosture.{name} must be in [0, 140] degrees, got {v!r}")

    def abduction_deg(self, side: str) -> float:
        return float(self.left_abduction_deg if side == "left" else self.right_abduction_deg)

    def elbow_deg(self, side: str) -> float:
        return float(self.left_elbow_deg if side == "left" else self.right_elbow_deg)

    def key(self) -> bytes:
        return np.array(
            [self.left_abduction_deg, self.right_abduction_deg, self.left_elbow_deg, self.right_elbow_deg]
        ).tobytes()

    def to_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


def _frame_rotation(a_from: Array, b_from: Array, a_to: Array, b_to: Array) -> Array:
    """The rotation taking direction ``a_from`` onto ``a_to`` and ``b_from`` (made orthogonal to ``a_from``)
    onto ``b_to`` (orthogonal to ``a_to``)."""

    def frame(a: Array, b: Array) -> Array:
        x = a / np.linalg.norm(a)
        y = b - x * float(b @ x)
        y /= np.linalg.norm(y)
        return np.stack([x, y, np.cross(x, y)], axis=1)

    return np.asarray(frame(a_to, b_to) @ frame(a_from, b_from).T, dtype=np.float64)


def _axis_rot(axis: Array, angle: Array) -> Array:
    """Rotation matrices (T, 3, 3) about a fixed unit axis (3,) by angles (T,)."""
    return rotvec_to_matrix(np.asarray(angle, dtype=np.float64)[..., None] * axis)


# Canonical axes: e_L (left), e_U (up), e_F (forward); (L, U, F) is right-handed like SMPL's (x, y, z).
_EL = np.array([1.0, 0.0, 0.0])


_EU = np.array([0.0, 1.0, 0.0])


_EF = np.array([0.0, 0.0, 1.0])


class Rig:
    """Per-(model, betas) kinematic data shared by all motions."""

    def __init__(self, model: BodyModel, betas: Array, posture: ArmPosture | None = None) -> None:
        names = model.joint_names
        missing = [n for n in _REQUIRED_JOINTS if n not in names]
        if missing:
            raise ValueError(
                f"motions need a model with SMPL joint names; model {model.name!r} lacks {missing} "
                f"(it has {list(names)})"
            )
        self.model = model
        self.betas = betas
        self.idx = {n: i for i, n in enumerate(names)}
        self.J = model.n_joints
        self.joints_rest = rest_joints(model, betas)
        jr = self.joints_rest
        up = _UP_VECTORS[model.up_axis]
        left = jr[self.idx["left_hip"]] - jr[self.idx["right_hip"]]
        left = left - up * float(left @ up)
        if np.linalg.norm(left) < 1e-6:
            raise ValueError("cannot find the body's left direction: the hip joints coincide")
        left /= np.linalg.norm(left)
        fwd = np.cross(left, up)
        #: columns: canonical (left, up, forward) axes in model coordinates.
        self.M = np.stack([left, up, fwd], axis=1)
        # Arm rest-pose corrections: rotate each rest upper arm, about the forward axis, onto the hanging
        # direction; arm angles are then measured from hanging (abduction 0 = arm down).
        self.posture = posture
        self.rest_abduction: dict[str, float] = {}
        self.arm_corr: dict[str, Array] = {}
        #: elbow rotation (rad, about the elbow hinge) added to every elbow angle: the posture's flexion
        #: minus the rest flexion (0 without a posture).
        self.elbow_offset: dict[str, float] = {"left": 0.0, "right": 0.0}
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            d = self.M.T @ (jr[self.idx[f"{side}_elbow"]] - jr[self.idx[f"{side}_shoulder"]])
            if posture is None:
                e = float(np.arctan2(sgn * d[0], -d[1]))
                self.rest_abduction[side] = e
                self.arm_corr[side] = _axis_rot(_EF, np.array(-sgn * e))
                continue
            wrist = f"{side}_wrist" if f"{side}_wrist" in self.idx else None
            if wrist is None:
                raise ValueError(f"an arm posture needs the {side}_wrist joint; model {model.name!r} lacks it")
            f = self.M.T @ (jr[self.idx[wrist]] - jr[self.idx[f"{side}_elbow"]])
            hinge = np.cross(d, f)
            if np.linalg.norm(hinge) < 1e-9 * np.linalg.norm(d) * np.linalg.norm(f):
                hinge = np.cross(d, _EF)  # a straight rest arm: flex towards the front
            rest_flex = float(np.arccos(np.clip(d @ f / np.linalg.norm(d) / np.linalg.norm(f), -1.0, 1.0)))
            # Hang the upper arm straight down with the elbow hinge on -left (the forearm flexes forward).
            self.arm_corr[side] = _frame_rotation(d, hinge, -_EU, -_EL)
            self.rest_abduction[side] = float(np.radians(posture.abduction_deg(side)))
            self.elbow_offset[side] = float(np.radians(posture.elbow_deg(side))) - rest_flex
        # Foot vertices (dominated by ankle/foot joints) for grounding: the lowest body point in stance.
        w = model.weights
        foot_cols = [self.idx[n] for n in ("left_ankle", "right_ankle", "left_foot", "right_foot")]
        foot_w = w[:, foot_cols].sum(axis=1)
        sel = np.flatnonzero(foot_w > 0.5)
        if sel.size == 0:
            raise ValueError(f"model {model.name!r} has no vertices skinned to the ankles/feet; cannot ground it")
        self.foot_vertex_ids = sel
        self.foot_rest = shaped_vertices(model, betas)[sel]
        self.foot_weights = np.ascontiguousarray(w[sel])

    # -- angle helpers: canonical rotations -> model rotation vectors --------------------------------

    def to_model_rotvec(self, rotvec_c: Array) -> Array:
        """Canonical rotation vectors (..., 3) -> model-frame rotation vectors."""
        return np.asarray(rotvec_c @ self.M.T, dtype=np.float64)

    def matrix_to_model_rotvec(self, R_c: Array) -> Array:
        return self.to_model_rotvec(matrix_to_rotvec(R_c))

    def arm(
        self,
        side: str,
        abduction: Array,
        plane: Array,
        twist: Array,
        elbow: Array,
        flex: Array | None = None,
    ) -> tuple[Array, Array]:
        """Shoulder and elbow model rotvecs (T, 3) for a side.

        abduction : elevation from hanging, in the frontal plane (0 down, π/2 horizontal, π overhead);
        plane : then swing about the vertical towards the front (π/2 = straight forward);
        twist : humeral rotation before elevation (positive = external rotation);
        elbow : flexion in [0, 2.6] rad (forearm towards the front when the arm hangs);
        flex : finally a sagittal swing about the left axis (positive = forward/up, negative = backward).
        """
        sgn = 1.0 if side == "left" else -1.0
        fl = np.zeros_like(np.asarray(abduction, dtype=np.float64)) if flex is None else flex
        R = (
            _axis_rot(-_EL, fl)
            @ _axis_rot(-sgn * _EU, plane)
            @ _axis_rot(sgn * _EF, abduction)
            @ _axis_rot(sgn * _EU, twist)
            @ self.arm_corr[side]
        )
        elbow_axis = self.arm_corr[side].T @ (-_EL)
        el = np.asarray(elbow) + self.elbow_offset[side] if self.posture is not None else np.asarray(elbow)
        return self.matrix_to_model_rotvec(R), self.to_model_rotvec(el[..., None] * elbow_axis)

    def rest_arm(self, side: str, n: int) -> tuple[Array, Array]:
        z = np.zeros(n)
        return self.arm(side, np.full(n, self.rest_abduction[side]), z, z, z)

    def leg(self, side: str, flexion: Array, abduction: Array, knee: Array, ankle: Array) -> tuple[Array, Array, Array]:
        """Hip, knee, ankle model rotvecs (T, 3): hip flexion (thigh forward), abduction (outwards),
        knee flexion (>= 0, shank backwards), ankle plantar flexion (toes down; negative = dorsiflexion)."""
        sgn = 1.0 if side == "left" else -1.0
        R_hip = _axis_rot(-_EL, flexion) @ _axis_rot(sgn * _EF, abduction)
        knee_rv = np.asarray(knee)[..., None] * _EL
        ankle_rv = np.asarray(ankle)[..., None] * _EL
        return self.matrix_to_model_rotvec(R_hip), self.to_model_rotvec(knee_rv), self.to_model_rotvec(ankle_rv)

    def root_matrix(self, heading: Array, R_c: Array) -> Array:
        """World root rotations (T, 3, 3): heading about world z (0 faces +x), then canonical R_c."""
        c, s = np.cos(heading), np.sin(heading)
        T = heading.shape[0]
        W = np.zeros((T, 3, 3))
        W[:, :, 0] = np.stack([-s, c, np.zeros(T)], axis=-1)  # left
        W[:, 2, 1] = 1.0  # up
        W[:, :, 2] = np.stack([c, s, np.zeros(T)], axis=-1)  # forward
        return np.asarray(W @ R_c @ self.M.T, dtype=np.float64)

    # -- grounding ------------------------------------------------------------------------------------

    def ground(self, poses: Array) -> tuple[Array, Array, Array]:
        """Lowest foot-vertex height (T,) and ankle positions left/right (T, 3) with zero translation."""
        R = rotvec_to_matrix(poses)
        G = global_transforms(self.model.parents, R, self.joints_rest)
        A = G[..., :3, :].copy()
        A[..., :3, 3] -= np.einsum("tkab,kb->tka", G[..., :3, :3], self.joints_rest)
        # (Vf, J) @ (T, J, 12) broadcasts into BLAS matmuls (einsum here is ~10x slower).
        Mv = np.matmul(self.foot_weights, A.reshape(A.shape[0], -1, 12)).reshape(A.shape[0], -1, 3, 4)
        z = np.einsum("tvb,vb->tv", Mv[:, :, 2, :3], self.foot_rest) + Mv[:, :, 2, 3]
        return z.min(axis=1), G[:, self.idx["left_ankle"], :3, 3], G[:, self.idx["right_ankle"], :3, 3]


_RIGS: weakref.WeakKeyDictionary[BodyModel, dict[bytes, Rig]] = weakref.WeakKeyDictionary()


def rig_for(model: BodyModel, betas: ArrayLike | None, posture: ArmPosture | None = None) -> Rig:
    """The :class:`Rig` of ``model`` shaped by ``betas`` (zero-padded to ``n_betas``; None: zeros), with the
    neutral arms of ``posture`` (None: the model's rest arms), cached per model.

    Raises ``ValueError`` for a non-:class:`BodyModel`, non-finite betas or more betas than the model has.
    """
    if not isinstance(model, BodyModel):
        raise ValueError(f"model must be a BodyModel, got {type(model).__name__}")
    b = np.zeros(model.n_betas) if betas is None else np.asarray(betas, dtype=np.float64)
    if b.ndim != 1 or b.shape[0] > model.n_betas or not np.all(np.isfinite(b)):
        raise ValueError(f"betas must be finite with shape (B,), B <= {model.n_betas}, got {b.shape}")
    b = np.concatenate([b, np.zeros(model.n_betas - b.shape[0])])
    per_model = _RIGS.setdefault(model, {})
    key = b.tobytes() + (b"" if posture is None else b"posture" + posture.key())
    if key not in per_model:
        if len(per_model) > 16:
            per_model.clear()
        per_model[key] = Rig(model, b, posture)
    return per_model[key]


@dataclass(frozen=True)
class Drive:
    """Model-frame local rotvecs (T, J, 3) (entry 0 ignored), canonical root rotation (T, 3, 3), heading
    (T,) rad, the weight of the left ankle in the floor anchor (T,), and flight windows (t0, t1)."""

    local: Array
    root_c: Array
    heading: Array
    anchor_left: Array
    flights: tuple[tuple[float, float], ...] = ()


@dataclass
class PoseBuilder:
    """Mutable per-call pose builder used by the drive functions (canonical angles, radians)."""

    rig: Rig
    t: Array
    local: Array = field(init=False)
    pitch: Array = field(init=False)  # root forward lean about left
    yaw: Array = field(init=False)  # root twist about up (in addition to heading)
    roll: Array = field(init=False)

    def __post_init__(self) -> None:
        n = self.t.shape[0]
        self.local = np.zeros((n, self.rig.J, 3))
        self.pitch = np.zeros(n)
        self.yaw = np.zeros(n)
        self.roll = np.zeros(n)
        for side in ("left", "right"):
            self.set_arm(side)

    def zeros(self) -> Array:
        return np.zeros(self.t.shape[0])

    def set(self, joint: str, rotvec_c: Array) -> None:
        self.local[:, self.rig.idx[joint]] = self.rig.to_model_rotvec(rotvec_c)

    def set_spine(self, flex: Array, twist: Array | None = None, bend: Array | None = None) -> None:
        """Distribute trunk flexion (forward), twist (to the left) and side bend over spine1..3."""
        z = self.zeros()
        tw = z if twist is None else twist
        bd = z if bend is None else bend
        for j, share in (("spine1", 0.4), ("spine2", 0.3), ("spine3", 0.3)):
            self.set(j, share * np.stack([flex, tw, bd], axis=-1))

    def set_head(self, flex: Array, twist: Array | None = None) -> None:
        z = self.zeros()
        tw = z if twist is None else twist
        self.set("neck", 0.5 * np.stack([flex, tw, z], axis=-1))
        self.set("head", 0.5 * np.stack([flex, tw, z], axis=-1))

    def set_arm(
        self,
        side: str,
        abduction: Array | None = None,
        plane: Array | None = None,
        twist: Array | None = None,
        elbow: Array | None = None,
        flex: Array | None = None,
    ) -> None:
        z = self.zeros()
        ab = np.full_like(z, self.rig.rest_abduction[side]) if abduction is None else abduction
        sh, el = self.rig.arm(
            side,
            ab,
            z if plane is None else plane,
            z if twist is None else twist,
            z if elbow is None else elbow,
            z if flex is None else flex,
        )
        self.local[:, self.rig.idx[f"{side}_shoulder"]] = sh
        self.local[:, self.rig.idx[f"{side}_elbow"]] = el

    def set_leg(
        self,
        side: str,
        flexion: Array,
        knee: Array,
        ankle: Array,
        abduction: Array | None = None,
    ) -> None:
        hip, kn, an = self.rig.leg(side, flexion, self.zeros() if abduction is None else abduction, knee, ankle)
        self.local[:, self.rig.idx[f"{side}_hip"]] = hip
        self.local[:, self.rig.idx[f"{side}_knee"]] = kn
        self.local[:, self.rig.idx[f"{side}_ankle"]] = an

    def squat_legs(self, s: Array, *, abduction: Array | None = None) -> None:
        """Both legs and the pelvis for a squat depth s in [0, 1] (1 = thighs about parallel), feet flat.

        Sagittal angles add along the chain (all about the left axis): pelvis lean P, hip −h, knee +k,
        ankle a; a flat foot needs P − h + k + a = 0."""
        pelvis = 40.0 * DEG * s
        knee = 120.0 * DEG * s
        hip = 125.0 * DEG * s
        ankle = hip - knee - pelvis
        self.pitch = self.pitch + pelvis
        for side in ("left", "right"):
            self.set_leg(side, hip, knee, ankle, abduction)
        # Keep the chest from pitching over too far and the gaze level.
        self.set_spine(-10.0 * DEG * s)
        self.set_head(-25.0 * DEG * s)

    def drive(
        self,
        heading: Array,
        anchor_left: Array | None = None,
        flights: Sequence[tuple[float, float]] = (),
    ) -> Drive:
        R_c = _axis_rot(_EU, self.yaw) @ _axis_rot(_EL, self.pitch) @ _axis_rot(_EF, self.roll)
        al = np.full(self.t.shape[0], 0.5) if anchor_left is None else anchor_left
        return Drive(self.local, R_c, heading, al, tuple(flights))


DriveFn = Callable[[Rig, Array], Drive]
