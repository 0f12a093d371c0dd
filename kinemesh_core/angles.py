"""Anatomical joint angles from body-model poses.

Conventions (documented in ``docs/joint_angles.md``):

* The model frame is SMPL's: y up, the subject faces +z, the subject's left is +x. Every joint's local
  rotation (``pose[k]``) rotates the segment below joint k relative to its parent segment, starting from
  the model's rest pose.
* The rest pose of the default model is an A-pose (arms ~45° abducted, legs slightly apart). Angles are
  reported from the **anatomical neutral** instead (limbs hanging straight down): each limb segment gets a
  constant correction ``C_k`` (the smallest rotation taking "straight down" to the segment's rest
  direction), and the anatomical relative rotation at joint k is ``C_parent^T · R_local_k · C_k``.
* That relative rotation is decomposed as intrinsic Cardan angles X–Z–Y (ISB-like): first about the
  medio-lateral axis x (flexion/extension), then about the anterior axis z (ab/adduction), then about the
  segment's long axis y (internal/external rotation). Signs are chosen per joint so that flexion,
  abduction and internal rotation are positive on both sides (knee flexion positive when the heel moves
  back, hip/shoulder/elbow flexion positive when the distal segment moves forward, ankle dorsiflexion
  positive when the toes rise, spine and neck flexion positive when the head moves forward).
* The sequence is the ISB's (Wu et al. 2002, 2005) for the hip, knee, ankle, spine, elbow and wrist; the shoulder
  uses flexion–abduction–rotation instead of ISB's Y–X–Y. The OpenSim model of ``kinemesh export --format osim``
  replays the same decomposition; ``docs/joint_angles.md`` lists every angle's and coordinate's sign.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from kinemesh_core.typed import Array

from .body_model import BodyModel, rest_joints
from .transforms import rotvec_to_matrix

__all__ = ["ANGLE_JOINTS", "JointAngles", "joint_angles"]


# (label, model joint, side, sign that turns the rotation about +x into anatomical flexion)
# side: +1 left, -1 right, 0 midline.
ANGLE_JOINTS: tuple[tuple[str, str, int, float], ...] = (
    ("hip_l", "left_hip", +1, -1.0),
    ("hip_r", "right_hip", -1, -1.0),
    ("knee_l", "left_knee", +1, +1.0),
    ("knee_r", "right_knee", -1, +1.0),
    ("ankle_l", "left_ankle", +1, -1.0),
    ("ankle_r", "right_ankle", -1, -1.0),
    ("shoulder_l", "left_shoulder", +1, -1.0),
    ("shoulder_r", "right_shoulder", -1, -1.0),
    ("elbow_l", "left_elbow", +1, -1.0),
    ("elbow_r", "right_elbow", -1, -1.0),
    ("lumbar", "spine1", 0, +1.0),
    ("thorax", "spine3", 0, +1.0),
    ("neck", "neck", 0, +1.0),
)

# Segments that hang straight down in the anatomical neutral: joint -> child joint that ends the segment.
_LIMB_SEGMENTS: dict[str, str] = {
    "left_hip": "left_knee",
    "right_hip": "right_knee",
    "left_knee": "left_ankle",
    "right_knee": "right_ankle",
    "left_shoulder": "left_elbow",
    "right_shoulder": "right_elbow",
    "left_elbow": "left_wrist",
    "right_elbow": "right_wrist",
}

_COMPONENTS = ("flexion", "abduction", "rotation")


@dataclass(frozen=True)
class JointAngles:
    """Joint angles over time.

    names : (A,) column names ``<joint>_<component>``, e.g. ``knee_r_flexion``
    values_rad : (T, A) radians
    """

    names: tuple[str, ...]
    values_rad: Array

    @property
    def values_deg(self) -> Array:
        return np.degrees(self.values_rad)

    def column(self, name: str) -> Array:
        """One angle over time (radians); raises KeyError naming the valid columns."""
        try:
            return self.values_rad[:, self.names.index(name)]
        except ValueError:
            raise KeyError(f"no joint angle {name!r}; available: {', '.join(self.names)}") from None


def _min_rotation(a: Array, b: Array) -> Array:
    """Smallest rotation matrix taking unit vector a onto unit vector b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 0.0, 1.0])
        return rotvec_to_matrix(np.pi * perp / np.linalg.norm(perp))
    return rotvec_to_matrix(axis / s * np.arctan2(s, c))


def neutral_corrections(model: BodyModel, betas: ArrayLike | None = None) -> Array:
    """Per-joint constant rotations C_k (J, 3, 3) from the anatomical neutral to the model's rest pose."""
    J = rest_joints(model, betas)
    names = model.joint_names
    C = np.broadcast_to(np.eye(3), (model.n_joints, 3, 3)).copy()
    down = np.array([0.0, -1.0, 0.0])
    for joint, child in _LIMB_SEGMENTS.items():
        if joint in names and child in names:
            k, c = names.index(joint), names.index(child)
            C[k] = _min_rotation(down, J[c] - J[k])
    return C


def joint_angles(model: BodyModel, betas: ArrayLike | None, poses: ArrayLike) -> JointAngles:
    """Anatomical joint angles of a pose sequence.

    Parameters
    ----------
    model : a body model with SMPL joint names (joints it lacks are skipped)
    betas : (B,) shape (it only moves the rest directions used for the A-pose correction)
    poses : (T, J, 3) local rotation vectors

    Returns
    -------
    JointAngles with three columns per joint (flexion, abduction, rotation), radians.
    """
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3 or p.shape[1:] != (model.n_joints, 3):
        raise ValueError(f"poses must have shape (T, {model.n_joints}, 3), got {np.shape(poses)}")
    C = neutral_corrections(model, betas)
    R_local = rotvec_to_matrix(p)  # (T, J, 3, 3)
    names: list[str] = []
    cols: list[Array] = []
    for label, joint, side, flex_sign in ANGLE_JOINTS:
        if joint not in model.joint_names:
            continue
        k = model.joint_names.index(joint)
        parent = int(model.parents[k])
        C_parent = C[parent] if parent >= 0 else np.eye(3)
        R_rel = C_parent.T @ R_local[:, k] @ C[k]
        # Intrinsic X-Z-Y: R = Rx(a) Rz(b) Ry(c).
        a, b, c = Rotation.from_matrix(R_rel).as_euler("XZY").T
        abd_sign = float(side) if side != 0 else 1.0  # midline: lateral bend to the left is positive
        rot_sign = -float(side) if side != 0 else 1.0  # internal rotation positive on both sides
        cols.extend([flex_sign * a, abd_sign * b, rot_sign * c])
        names.extend(f"{label}_{comp}" for comp in _COMPONENTS)
    values = np.stack(cols, axis=-1) if cols else np.zeros((p.shape[0], 0))
    return JointAngles(names=tuple(names), values_rad=values)
