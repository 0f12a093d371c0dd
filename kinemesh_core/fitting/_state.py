"""Body parameters and what bounds them: :class:`BodyState`, the joint limits, the clothing layer's offsets.

* **Joint limits** (:class:`JointLimits`): a box on each joint's local rotation vector in the model frame, with
  an optional cap on each joint's rotation angle and on the elbows' carrying angle. :func:`clamp_to_limits`
  enforces them hard after every step (the solver adds them softly to the normal equations), so impossible poses
  (knees or elbows bending backwards, heads turned 180°) are never reached. The default table,
  :func:`default_joint_limits`, is written for SMPL's y-up frame (x to the subject's left, z forward): knee flexion
  is +x, left elbow flexion −y, right elbow +y.
* **Offsets.** Per-vertex normal offsets (clothes, hair) ride on the skinned surface
  (:func:`posed_with_offsets`); the per-part clothing layer spreads over the surface by the skinning weights
  (:func:`clothing_offsets`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from kinemesh_core._numba import rotvec_to_matrix
from kinemesh_core.body_model import BodyModel, PosedBody, forward, rest_joints
from kinemesh_core.transforms import matrix_to_rotvec
from kinemesh_core.typed import Array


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


# How far past straight an elbow may go (the table's margin): a few degrees of hyper-extension are common.
ELBOW_HYPEREXTENSION_RAD = 0.15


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
            k = names.index(chain[1])
            max_angle[k] = max(ELBOW_MAX_FLEXION_RAD - bend, np.radians(60.0))
            # The table's elbow box is written for a straight rest arm (SMPL's T-pose). A rest mesh whose elbows
            # are bent (the default model's A-pose: 41°) needs the local rotation that straightens them, about
            # the oblique axis f × u, inside the box too (plus the table's hyper-extension margin): without it a
            # straight-armed athlete's elbow can only be reached by twisting the forearm and bending the wrist back.
            axis = np.cross(f, u)
            if bend > 1e-3 and np.linalg.norm(axis) > 1e-9:
                straight = axis / np.linalg.norm(axis) * bend
                lo[k] = np.minimum(lo[k], straight - ELBOW_HYPEREXTENSION_RAD)
                hi[k] = np.maximum(hi[k], straight + ELBOW_HYPEREXTENSION_RAD)
    from kinemesh_core.angles import neutral_corrections

    C = neutral_corrections(model)
    carrying = tuple(
        (k, C[int(model.parents[k])], C[k], float(ELBOW_MAX_CARRYING_RAD))
        for k in (names.index(n) for n in ("left_elbow", "right_elbow") if n in names)
        if int(model.parents[k]) >= 0
    )
    return JointLimits(lo=lo, hi=hi, max_angle=max_angle, carrying=carrying)


def carrying_sin(R_rel: Array) -> float:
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
        if abs(carrying_sin(R_rel)) > np.sin(bmax):
            a, b, c = Rotation.from_matrix(R_rel).as_euler("XZY")
            R_new = Rotation.from_euler("XZY", [a, float(np.clip(b, -bmax, bmax)), c]).as_matrix()
            out[k] = matrix_to_rotvec(Cp @ R_new @ Ck.T)
    if limits.max_angle is not None:
        ang = np.linalg.norm(out, axis=1)
        over = ang > limits.max_angle
        if np.any(over):
            out[over] *= (limits.max_angle[over] / ang[over])[:, None]
    return out


def posed_with_offsets(model: BodyModel, betas: Array, pose: Array, transl: Array, offsets: Array | None) -> PosedBody:
    """``forward`` with the per-vertex normal offsets applied (``v'_i = v_i + d_i n_i``).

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


def check_offsets(model: BodyModel, offsets: ArrayLike | None) -> Array | None:
    if offsets is None:
        return None
    d = np.asarray(offsets, dtype=np.float64)
    if d.shape != (model.n_vertices,) or not np.all(np.isfinite(d)):
        raise ValueError(f"offsets must be ({model.n_vertices},) finite metres, got shape {d.shape}")
    return d
