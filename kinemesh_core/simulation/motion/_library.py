"""A library of parametric sport motions that drive an SMPL-format body model (issue 3, item 5).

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
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.body_model import BodyModel, global_transforms, rest_joints, shaped_vertices
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix

__all__ = [
    "GRAVITY_M_S2",
    "MOTIONS",
    "Motion",
    "MotionFactory",
    "blend",
    "concatenate",
    "make_motion",
]

FloatArray = NDArray[np.float64]

#: Standard gravity used for flight phases.
GRAVITY_M_S2 = 9.81
#: Default floor position of a motion: the centre of the default marker grid.
DEFAULT_POSITION: tuple[float, float] = (float(MarkerGrid().centre_world[0]), float(MarkerGrid().centre_world[1]))

_DEG = np.pi / 180.0


# ----------------------------------------------------------------------------------------------------
# Smooth scalar building blocks
# ----------------------------------------------------------------------------------------------------


def smootherstep(x: ArrayLike) -> FloatArray:
    """Quintic 0→1 ramp ``6x⁵ − 15x⁴ + 10x³`` on [0, 1] (clamped outside): C² with zero slope and
    curvature at both ends."""
    u = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return u * u * u * (u * (u * 6.0 - 15.0) + 10.0)


def _window(t: FloatArray, t0: float, t1: float, ramp: float) -> FloatArray:
    """1 on [t0 + ramp, t1 − ramp], smoothly 0 outside [t0, t1]."""
    ramp = max(min(ramp, 0.5 * (t1 - t0)), 1e-9)
    return smootherstep((t - t0) / ramp) * (1.0 - smootherstep((t - (t1 - ramp)) / ramp))


def hermite(knots_t: Sequence[float], values: Sequence[float], slopes: Sequence[float], t: ArrayLike) -> FloatArray:
    """Piecewise cubic Hermite spline through ``(knots_t[i], values[i])`` with the given slopes (C¹);
    constant outside the knot range. knots_t must increase strictly."""
    kt = np.asarray(knots_t, dtype=np.float64)
    kv = np.asarray(values, dtype=np.float64)
    km = np.asarray(slopes, dtype=np.float64)
    if kt.ndim != 1 or kt.shape != kv.shape or kt.shape != km.shape or kt.size < 2:
        raise ValueError(f"hermite needs >= 2 knots of equal length, got {kt.shape}, {kv.shape}, {km.shape}")
    if np.any(np.diff(kt) <= 0):
        raise ValueError(f"hermite knot times must increase strictly, got {kt.tolist()}")
    tt = np.asarray(t, dtype=np.float64)
    i = np.clip(np.searchsorted(kt, tt, side="right") - 1, 0, kt.size - 2)
    h = kt[i + 1] - kt[i]
    u = np.clip((tt - kt[i]) / h, 0.0, 1.0)
    u2, u3 = u * u, u * u * u
    out = (
        (2 * u3 - 3 * u2 + 1) * kv[i]
        + (u3 - 2 * u2 + u) * h * km[i]
        + (-2 * u3 + 3 * u2) * kv[i + 1]
        + (u3 - u2) * h * km[i + 1]
    )
    out = np.where(tt < kt[0], kv[0], out)
    return np.asarray(np.where(tt > kt[-1], kv[-1], out), dtype=np.float64)


def _sin2_bump(phase: FloatArray) -> FloatArray:
    """``sin²(2π·phase)`` on the first half of each cycle, 0 on the second half (C¹)."""
    ph = np.mod(phase, 1.0)
    return np.where(ph < 0.5, np.sin(2.0 * np.pi * ph) ** 2, 0.0)


# ----------------------------------------------------------------------------------------------------
# The rig: canonical body frame, angle helpers, grounding
# ----------------------------------------------------------------------------------------------------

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


def _axis_rot(axis: FloatArray, angle: FloatArray) -> FloatArray:
    """Rotation matrices (T, 3, 3) about a fixed unit axis (3,) by angles (T,)."""
    return rotvec_to_matrix(np.asarray(angle, dtype=np.float64)[..., None] * axis)


# Canonical axes: e_L (left), e_U (up), e_F (forward); (L, U, F) is right-handed like SMPL's (x, y, z).
_EL = np.array([1.0, 0.0, 0.0])
_EU = np.array([0.0, 1.0, 0.0])
_EF = np.array([0.0, 0.0, 1.0])


class _Rig:
    """Per-(model, betas) kinematic data shared by all motions."""

    def __init__(self, model: BodyModel, betas: FloatArray) -> None:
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
        self.rest_abduction: dict[str, float] = {}
        self.arm_corr: dict[str, FloatArray] = {}
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            d = self.M.T @ (jr[self.idx[f"{side}_elbow"]] - jr[self.idx[f"{side}_shoulder"]])
            e = float(np.arctan2(sgn * d[0], -d[1]))
            self.rest_abduction[side] = e
            self.arm_corr[side] = _axis_rot(_EF, np.array(-sgn * e))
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

    def to_model_rotvec(self, rotvec_c: FloatArray) -> FloatArray:
        """Canonical rotation vectors (..., 3) -> model-frame rotation vectors."""
        return np.asarray(rotvec_c @ self.M.T, dtype=np.float64)

    def matrix_to_model_rotvec(self, R_c: FloatArray) -> FloatArray:
        return self.to_model_rotvec(matrix_to_rotvec(R_c))

    def arm(
        self,
        side: str,
        abduction: FloatArray,
        plane: FloatArray,
        twist: FloatArray,
        elbow: FloatArray,
        flex: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray]:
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
        return self.matrix_to_model_rotvec(R), self.to_model_rotvec(np.asarray(elbow)[..., None] * elbow_axis)

    def rest_arm(self, side: str, n: int) -> tuple[FloatArray, FloatArray]:
        z = np.zeros(n)
        return self.arm(side, np.full(n, self.rest_abduction[side]), z, z, z)

    def leg(
        self, side: str, flexion: FloatArray, abduction: FloatArray, knee: FloatArray, ankle: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Hip, knee, ankle model rotvecs (T, 3): hip flexion (thigh forward), abduction (outwards),
        knee flexion (>= 0, shank backwards), ankle plantar flexion (toes down; negative = dorsiflexion)."""
        sgn = 1.0 if side == "left" else -1.0
        R_hip = _axis_rot(-_EL, flexion) @ _axis_rot(sgn * _EF, abduction)
        knee_rv = np.asarray(knee)[..., None] * _EL
        ankle_rv = np.asarray(ankle)[..., None] * _EL
        return self.matrix_to_model_rotvec(R_hip), self.to_model_rotvec(knee_rv), self.to_model_rotvec(ankle_rv)

    def root_matrix(self, heading: FloatArray, R_c: FloatArray) -> FloatArray:
        """World root rotations (T, 3, 3): heading about world z (0 faces +x), then canonical R_c."""
        c, s = np.cos(heading), np.sin(heading)
        T = heading.shape[0]
        W = np.zeros((T, 3, 3))
        W[:, :, 0] = np.stack([-s, c, np.zeros(T)], axis=-1)  # left
        W[:, 2, 1] = 1.0  # up
        W[:, :, 2] = np.stack([c, s, np.zeros(T)], axis=-1)  # forward
        return np.asarray(W @ R_c @ self.M.T, dtype=np.float64)

    # -- grounding ------------------------------------------------------------------------------------

    def ground(self, poses: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Lowest foot-vertex height (T,) and ankle positions left/right (T, 3) with zero translation."""
        R = rotvec_to_matrix(poses)
        G = global_transforms(self.model.parents, R, self.joints_rest)
        A = G[..., :3, :].copy()
        A[..., :3, 3] -= np.einsum("tkab,kb->tka", G[..., :3, :3], self.joints_rest)
        # (Vf, J) @ (T, J, 12) broadcasts into BLAS matmuls (einsum here is ~10x slower).
        Mv = np.matmul(self.foot_weights, A.reshape(A.shape[0], -1, 12)).reshape(A.shape[0], -1, 3, 4)
        z = np.einsum("tvb,vb->tv", Mv[:, :, 2, :3], self.foot_rest) + Mv[:, :, 2, 3]
        return z.min(axis=1), G[:, self.idx["left_ankle"], :3, 3], G[:, self.idx["right_ankle"], :3, 3]


_RIGS: weakref.WeakKeyDictionary[BodyModel, dict[bytes, _Rig]] = weakref.WeakKeyDictionary()


def _rig(model: BodyModel, betas: ArrayLike | None) -> _Rig:
    if not isinstance(model, BodyModel):
        raise ValueError(f"model must be a BodyModel, got {type(model).__name__}")
    b = np.zeros(model.n_betas) if betas is None else np.asarray(betas, dtype=np.float64)
    if b.ndim != 1 or b.shape[0] > model.n_betas or not np.all(np.isfinite(b)):
        raise ValueError(f"betas must be finite with shape (B,), B <= {model.n_betas}, got {b.shape}")
    b = np.concatenate([b, np.zeros(model.n_betas - b.shape[0])])
    per_model = _RIGS.setdefault(model, {})
    key = b.tobytes()
    if key not in per_model:
        if len(per_model) > 16:
            per_model.clear()
        per_model[key] = _Rig(model, b)
    return per_model[key]


# ----------------------------------------------------------------------------------------------------
# Drives: what a motion produces before grounding
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Drive:
    """Model-frame local rotvecs (T, J, 3) (entry 0 ignored), canonical root rotation (T, 3, 3), heading
    (T,) rad, the weight of the left ankle in the floor anchor (T,), and flight windows (t0, t1)."""

    local: FloatArray
    root_c: FloatArray
    heading: FloatArray
    anchor_left: FloatArray
    flights: tuple[tuple[float, float], ...] = ()


@dataclass
class _Pose:
    """Mutable per-call pose builder used by the drive functions (canonical angles, radians)."""

    rig: _Rig
    t: FloatArray
    local: FloatArray = field(init=False)
    pitch: FloatArray = field(init=False)  # root forward lean about left
    yaw: FloatArray = field(init=False)  # root twist about up (in addition to heading)
    roll: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        n = self.t.shape[0]
        self.local = np.zeros((n, self.rig.J, 3))
        self.pitch = np.zeros(n)
        self.yaw = np.zeros(n)
        self.roll = np.zeros(n)
        for side in ("left", "right"):
            self.set_arm(side)

    def zeros(self) -> FloatArray:
        return np.zeros(self.t.shape[0])

    def set(self, joint: str, rotvec_c: FloatArray) -> None:
        self.local[:, self.rig.idx[joint]] = self.rig.to_model_rotvec(rotvec_c)

    def set_spine(self, flex: FloatArray, twist: FloatArray | None = None, bend: FloatArray | None = None) -> None:
        """Distribute trunk flexion (forward), twist (to the left) and side bend over spine1..3."""
        z = self.zeros()
        tw = z if twist is None else twist
        bd = z if bend is None else bend
        for j, share in (("spine1", 0.4), ("spine2", 0.3), ("spine3", 0.3)):
            self.set(j, share * np.stack([flex, tw, bd], axis=-1))

    def set_head(self, flex: FloatArray, twist: FloatArray | None = None) -> None:
        z = self.zeros()
        tw = z if twist is None else twist
        self.set("neck", 0.5 * np.stack([flex, tw, z], axis=-1))
        self.set("head", 0.5 * np.stack([flex, tw, z], axis=-1))

    def set_arm(
        self,
        side: str,
        abduction: FloatArray | None = None,
        plane: FloatArray | None = None,
        twist: FloatArray | None = None,
        elbow: FloatArray | None = None,
        flex: FloatArray | None = None,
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
        flexion: FloatArray,
        knee: FloatArray,
        ankle: FloatArray,
        abduction: FloatArray | None = None,
    ) -> None:
        hip, kn, an = self.rig.leg(side, flexion, self.zeros() if abduction is None else abduction, knee, ankle)
        self.local[:, self.rig.idx[f"{side}_hip"]] = hip
        self.local[:, self.rig.idx[f"{side}_knee"]] = kn
        self.local[:, self.rig.idx[f"{side}_ankle"]] = an

    def squat_legs(self, s: FloatArray, *, abduction: FloatArray | None = None) -> None:
        """Both legs and the pelvis for a squat depth s in [0, 1] (1 = thighs about parallel), feet flat.

        Sagittal angles add along the chain (all about the left axis): pelvis lean P, hip −h, knee +k,
        ankle a; a flat foot needs P − h + k + a = 0."""
        pelvis = 40.0 * _DEG * s
        knee = 120.0 * _DEG * s
        hip = 125.0 * _DEG * s
        ankle = hip - knee - pelvis
        self.pitch = self.pitch + pelvis
        for side in ("left", "right"):
            self.set_leg(side, hip, knee, ankle, abduction)
        # Keep the chest from pitching over too far and the gaze level.
        self.set_spine(-10.0 * _DEG * s)
        self.set_head(-25.0 * _DEG * s)

    def drive(
        self,
        heading: FloatArray,
        anchor_left: FloatArray | None = None,
        flights: Sequence[tuple[float, float]] = (),
    ) -> _Drive:
        R_c = _axis_rot(_EU, self.yaw) @ _axis_rot(_EL, self.pitch) @ _axis_rot(_EF, self.roll)
        al = np.full(self.t.shape[0], 0.5) if anchor_left is None else anchor_left
        return _Drive(self.local, R_c, heading, al, tuple(flights))


DriveFn = Callable[[_Rig, FloatArray], _Drive]


# ----------------------------------------------------------------------------------------------------
# Motion
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Motion:
    """A motion that can be sampled at any time in ``[0, duration_s]`` (clamped outside).

    Attributes
    ----------
    name : library name (or ``"concatenation"``/``"blend"``/``"bvh"``).
    params : the parameters it was made with (defaults filled in).
    duration_s : length in seconds.
    """

    name: str
    params: Mapping[str, Any]
    duration_s: float
    _drive: DriveFn | None = field(default=None, repr=False)
    _sampler: Callable[[BodyModel, FloatArray, FloatArray], tuple[FloatArray, FloatArray]] | None = field(
        default=None, repr=False
    )

    def sample(self, model: BodyModel, betas: ArrayLike | None, t_s: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Poses and root translations at times ``t_s``.

        Parameters
        ----------
        model : BodyModel with SMPL joint names.
        betas : (B,) the subject's shape (grounding uses the shaped feet).
        t_s : (T,) seconds from the motion's start.

        Returns
        -------
        poses : (T, J, 3) local rotation vectors, ``poses[:, 0]`` the root's world orientation.
        transl : (T, 3) root translation, metres (world, z up).
        """
        t = np.asarray(t_s, dtype=np.float64)
        if t.ndim != 1 or not np.all(np.isfinite(t)):
            raise ValueError(f"t_s must be a finite (T,) array of seconds, got shape {t.shape}")
        t = np.clip(t, 0.0, self.duration_s)
        rig = _rig(model, betas)
        if self._sampler is not None:
            return self._sampler(model, rig.betas, t)
        if self._drive is None:  # pragma: no cover - constructed only by this module
            raise ValueError(f"motion {self.name!r} has nothing to sample")
        pos = self.params.get("position", DEFAULT_POSITION)
        return _ground_drive(rig, self._drive, t, (float(pos[0]), float(pos[1])))


def _pose_and_ground(rig: _Rig, d: _Drive, position: tuple[float, float]) -> tuple[FloatArray, FloatArray]:
    poses = d.local.copy()
    poses[:, 0] = matrix_to_rotvec(rig.root_matrix(d.heading, d.root_c))
    zmin, ank_l, ank_r = rig.ground(poses)
    # Fore-aft: the weighted (stance) ankle stays put; sideways: the ankle midpoint (no lateral sway
    # of a whole hip width when the support switches feet).
    w = d.anchor_left[:, None]
    mid = 0.5 * (ank_l + ank_r)
    fwd = np.stack([np.cos(d.heading), np.sin(d.heading), np.zeros_like(d.heading)], axis=-1)
    dev = w * ank_l + (1.0 - w) * ank_r - mid
    anchor = mid + fwd * np.einsum("tc,tc->t", dev, fwd)[:, None]
    transl = np.zeros((poses.shape[0], 3))
    transl[:, 0] = position[0] - anchor[:, 0]
    transl[:, 1] = position[1] - anchor[:, 1]
    transl[:, 2] = -zmin
    return poses, transl


def _ground_drive(
    rig: _Rig, drive: DriveFn, t: FloatArray, position: tuple[float, float]
) -> tuple[FloatArray, FloatArray]:
    d = drive(rig, t)
    poses, transl = _pose_and_ground(rig, d, position)
    flights = [f for f in d.flights if np.any((t > f[0]) & (t < f[1]))]
    if not flights:
        return poses, transl
    # Heights at take-off and landing with the pose exactly at those instants (one batched call).
    t_ev = np.array([x for f in flights for x in f])
    _, tr_ev = _pose_and_ground(rig, drive(rig, t_ev), position)
    for i, (t0, t1) in enumerate(flights):
        inside = (t > t0) & (t < t1)
        z0, z1 = tr_ev[2 * i, 2], tr_ev[2 * i + 1, 2]
        T_f = t1 - t0
        v0 = (z1 - z0) / T_f + 0.5 * GRAVITY_M_S2 * T_f
        tau = t[inside] - t0
        transl[inside, 2] = z0 + v0 * tau - 0.5 * GRAVITY_M_S2 * tau * tau
    return poses, transl


# ----------------------------------------------------------------------------------------------------
# Hops: stance/flight sequences with continuous vertical velocity
# ----------------------------------------------------------------------------------------------------


def _event_slopes(
    rig: _Rig,
    pose_fn: Callable[[FloatArray, FloatArray], _Drive],
    flights: Sequence[tuple[float, float]],
    s_event: float,
) -> list[tuple[float, float]]:
    """Squat-depth rates ds/dt at each flight's take-off (< 0, extending) and landing (> 0, flexing) that
    make the grounded vertical velocity equal the ballistic one, solved on the shaped model by central
    differences of the grounded root height in s (other drivers at the event time)."""
    eps = 1e-4
    t_ev = np.array([x for f in flights for x in f])
    n = t_ev.shape[0]
    tt = np.concatenate([t_ev, t_ev, t_ev])
    ss = np.concatenate([np.full(n, s_event), np.full(n, s_event + eps), np.full(n, s_event - eps)])
    _, tr = _pose_and_ground(rig, pose_fn(tt, ss), (0.0, 0.0))
    z = tr[:n, 2]
    dz = (tr[n : 2 * n, 2] - tr[2 * n :, 2]) / (2 * eps)
    if np.any(dz >= -1e-3):
        raise ValueError("squat depth does not lower the body at the take-off depth; cannot jump")
    out = []
    for i, (t0, t1) in enumerate(flights):
        T_f = t1 - t0
        v0 = (z[2 * i + 1] - z[2 * i]) / T_f + 0.5 * GRAVITY_M_S2 * T_f
        v1 = v0 - GRAVITY_M_S2 * T_f
        out.append((float(v0 / dz[2 * i]), float(v1 / dz[2 * i + 1])))
    return out


def _flight_knots(
    flights: Sequence[tuple[float, float]], slopes: Sequence[tuple[float, float]], s_event: float, s_air: float
) -> list[tuple[float, float, float]]:
    """Knots for take-off, in-air extension to ``s_air`` and landing. The extension lasts 2·Δs/|ṡ| so the
    cubic stays monotone (no knee hyperextension), at most 30 % of the flight."""
    out: list[tuple[float, float, float]] = []
    ds = s_event - s_air
    for (t0, t1), (m0, m1) in zip(flights, slopes, strict=True):
        d_up = min(2.0 * ds / abs(m0), 0.3 * (t1 - t0))
        d_dn = min(2.0 * ds / abs(m1), 0.3 * (t1 - t0))
        out += [(t0, s_event, m0), (t0 + d_up, s_air, 0.0), (t1 - d_dn, s_air, 0.0), (t1, s_event, m1)]
    return out


def _spline(knots: list[tuple[float, float, float]], t: FloatArray) -> FloatArray:
    k = sorted(knots, key=lambda x: x[0])
    return hermite([x[0] for x in k], [x[1] for x in k], [x[2] for x in k], t)


# ----------------------------------------------------------------------------------------------------
# The motions
# ----------------------------------------------------------------------------------------------------


def _rad(deg: float) -> float:
    return float(deg) * _DEG


def _heading(p: Mapping[str, Any], t: FloatArray) -> FloatArray:
    return np.full(t.shape[0], _rad(p["heading_deg"]))


def _static(p: Mapping[str, Any], arms: str) -> DriveFn:
    def drive(rig: _Rig, t: FloatArray) -> _Drive:
        pose = _Pose(rig, t)
        if arms == "t":
            for side in ("left", "right"):
                pose.set_arm(side, abduction=np.full(t.shape[0], np.pi / 2))
        elif p.get("arm_abduction_deg") is not None:
            for side in ("left", "right"):
                pose.set_arm(side, abduction=np.full(t.shape[0], _rad(p["arm_abduction_deg"])))
        return pose.drive(_heading(p, t))

    return drive


def _reps_period(p: Mapping[str, Any], margin: float) -> tuple[float, float]:
    reps = int(p["repetitions"])
    active = float(p["duration_s"]) - 2 * margin
    if reps < 1 or active <= 0:
        raise ValueError(f"need repetitions >= 1 and duration_s > {2 * margin} s, got {reps}, {p['duration_s']}")
    return margin, active / reps


def _squat(p: Mapping[str, Any]) -> DriveFn:
    def drive(rig: _Rig, t: FloatArray) -> _Drive:
        start, period = _reps_period(p, 0.3)
        u = np.mod(np.clip(t - start, 0.0, period * int(p["repetitions"]) - 1e-12), period) / period
        # Down in 45 % of a repetition, 10 % hold, up in 45 % (smootherstep each way: C²).
        s = float(p["depth"]) * np.where(u < 0.5, smootherstep(u / 0.45), smootherstep((1.0 - u) / 0.45))
        s = np.where((t < start) | (t > start + period * int(p["repetitions"])), 0.0, s)
        pose = _Pose(rig, t)
        pose.squat_legs(s)
        frac = s / max(float(p["depth"]), 1e-9)
        for side in ("left", "right"):
            ab0 = rig.rest_abduction[side]
            # Arms come forward (sagittal raise) and in as the body lowers.
            pose.set_arm(side, abduction=ab0 * (1.0 - 0.8 * frac), flex=frac * _rad(p["arm_raise_deg"]))
        return pose.drive(_heading(p, t))

    return drive


def _forward_bend(p: Mapping[str, Any]) -> DriveFn:
    def drive(rig: _Rig, t: FloatArray) -> _Drive:
        start, period = _reps_period(p, 0.3)
        n = int(p["repetitions"])
        u = np.mod(np.clip(t - start, 0.0, period * n - 1e-12), period) / period
        # Down in 40 % of a repetition, 20 % hold at the bottom, up in 40 %.
        s = np.where(u < 0.5, smootherstep(u / 0.4), smootherstep((1.0 - u) / 0.4))
        s = np.where((t < start) | (t > start + period * n), 0.0, s)
        pose = _Pose(rig, t)
        # Legs straight and vertical: the pelvis tips forward over the hips (hip flexion = pelvis lean), the
        # spine rounds on top of it, the head follows.
        lean = _rad(p["pelvis_deg"]) * s
        pose.pitch = pose.pitch + lean
        z = pose.zeros()
        for side in ("left", "right"):
            pose.set_leg(side, lean, z, z)
        pose.set_spine(_rad(p["spine_deg"]) * s)
        pose.set_head(_rad(p["head_deg"]) * s)
        return pose.drive(_heading(p, t))

    return drive


def _cmj(p: Mapping[str, Any]) -> DriveFn:
    jump_h = float(p["jump_height_m"])
    if not 0.02 <= jump_h <= 0.8:
        raise ValueError(f"countermovement_jump.jump_height_m must be in [0.02, 0.8], got {jump_h}")
    depth = float(p["depth"])
    T_f = 2.0 * np.sqrt(2.0 * GRAVITY_M_S2 * jump_h) / GRAVITY_M_S2
    reps = int(p["repetitions"])
    # One cycle: stand 0.3, countermovement 0.5, push-off 0.3, flight T_f, absorb 0.3, rise 0.7.
    cycle = 0.3 + 0.5 + 0.3 + T_f + 0.3 + 0.7
    if cycle * reps > float(p["duration_s"]) + 1e-9:
        raise ValueError(
            f"countermovement_jump needs duration_s >= {cycle * reps:.2f} s for {reps} jump(s) of "
            f"{jump_h} m, got {p['duration_s']}"
        )
    spare = (float(p["duration_s"]) - cycle * reps) / reps

    def arms(pose: _Pose, t: FloatArray, cycles: list[float]) -> None:
        # Arm swing: back during the countermovement, forward/up through push-off, down after landing.
        flex = np.zeros_like(t)
        for c0 in cycles:
            kt = [c0 + 0.3, c0 + 0.75, c0 + 1.15, c0 + 1.1 + T_f, c0 + 1.1 + T_f + 0.9]
            flex = flex + hermite(kt, [0.0, -50 * _DEG, 130 * _DEG, 40 * _DEG, 0.0], [0, 0, 0, -2.0, 0], t)
        for side in ("left", "right"):
            ab0 = pose.rig.rest_abduction[side]
            near = 1.0 - np.exp(-((flex / (30 * _DEG)) ** 2))  # smooth in flex (no kink at 0)
            pose.set_arm(side, abduction=ab0 * (1.0 - 0.7 * near), flex=flex, elbow=15 * _DEG * near)

    def drive(rig: _Rig, t: FloatArray) -> _Drive:
        cycles = [i * (cycle + spare) + 0.5 * spare for i in range(reps)]
        flights = [(c0 + 1.1, c0 + 1.1 + T_f) for c0 in cycles]
        s_event = 0.35

        def pose_fn(tt: FloatArray, s: FloatArray) -> _Drive:
            pose = _Pose(rig, tt)
            pose.squat_legs(s)
            arms(pose, tt, cycles)
            return pose.drive(_heading(p, tt), flights=flights)

        slopes = _event_slopes(rig, pose_fn, flights, s_event)
        knots: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0), (float(p["duration_s"]) + 1.0, 0.0, 0.0)]
        for c0, (m0, m1) in zip(cycles, slopes, strict=True):
            # Push-off from the bottom, cubic with a rest start: monotone when it lasts >= Δs/|ṡ|·... 2.5.
            push = float(np.clip(2.5 * (depth - s_event) / abs(m0), 0.12, 0.45))
            absorb = float(np.clip(2.5 * (0.9 * depth - s_event) / abs(m1), 0.12, 0.45))
            t_land = c0 + 1.1 + T_f
            knots += [(c0 + 0.3, 0.0, 0.0), (c0 + 1.1 - push, depth, 0.0)]
            knots += [(t_land + absorb, 0.9 * depth, 0.0), (t_land + absorb + 0.8, 0.0, 0.0)]
        knots += _flight_knots(flights, slopes, s_event, 0.03)
        return pose_fn(t, _spline(knots, t))

    return drive


def _running(p: Mapping[str, Any]) -> DriveFn:
    f = float(p["cadence_hz"]) / 2.0  # stride frequency (each leg)
    lift = _rad(p["knee_lift_deg"])

    def drive(rig: _Rig, t: FloatArray) -> _Drive:
        env = _window(t, 0.0, float(p["duration_s"]), 0.6)
        bl = env * _sin2_bump(f * t)
        br = env * _sin2_bump(f * t + 0.5)
        pose = _Pose(rig, t)
        pose.pitch = 8 * _DEG * env
        for side, b in (("left", bl), ("right", br)):
            hip = lift * b + pose.pitch  # flexion relative to the leaning pelvis (thigh global = pitch − hip)
            knee = (lift * 1.5 + 10 * _DEG) * b
            ankle = 25 * _DEG * b + (hip - knee - pose.pitch) * (1.0 - b)
            pose.set_leg(side, hip, knee, ankle)
        # Arms swing opposite to the legs: the left arm forward while the right knee lifts.
        swing = 35 * _DEG * env * np.sin(2 * np.pi * f * t)
        for side, sg in (("left", -1.0), ("right", 1.0)):
            ab0 = rig.rest_abduction[side]
            pose.set_arm(side, abduction=ab0 * (1.0 - 0.6 * env), flex=sg * swing, elbow=env * 90 * _DEG)
        pose.set_spine(-pose.pitch * 0.5, twist=-0.3 * swing)
        anchor = 0.5 * (1.0 + br - bl)
        return pose.drive(_heading(p, t), anchor_left=anchor)

    return drive


def _kick(p: Mapping[str, Any]) -> DriveFn:
    side = str(p["side"])
    if side not in ("left", "right"):
        raise ValueError(f"kick.side must be 'left' or 'right', got {side!r}")
    other = "left" if side == "right" else "right"
    speed = float(p["speed"])
    if not 0.3 <= speed <= 2.0:
        raise ValueError(f"kick.speed must be in [0.3, 2.0] (1 = a firm instep kick), got {speed}")
    height = _rad(p["height_deg"])

    def drive(rig: _Rig, t: FloatArray) -> _Drive:
        start, period = _reps_period(p, 0.2)
        reps = int(p["repetitions"])
        hip = np.zeros_like(t)
        knee = np.zeros_like(t)
        for r in range(reps):
            c0 = start + r * period
            # Backswing 0.45 s, strike (scaled by speed), follow-through, return.
            tb = c0 + 0.3
            ts = tb + 0.45
            tc = ts + 0.16 / speed  # contact: leg nearly straight, fastest
            tf = tc + 0.12 / speed
            te = min(tf + 0.7, c0 + period - 0.05)
            hip = hip + hermite(
                [c0, ts, tc, tf, te],
                [0.0, -35 * _DEG, 0.35 * height, height, 0.0],
                [0.0, 0.0, 14.0 * speed, 0.0, 0.0],
                t,
            )
            # Knee: loaded to 95° in the backswing, whips open fastest around 50° and is nearly straight
            # (10°) at contact; the cubic pieces stay monotone (no hyperextension).
            tm = ts + 0.1 / speed
            knee = knee + hermite(
                [c0, ts, tm, tc, tf, te],
                [0.0, 95 * _DEG, 50 * _DEG, 10 * _DEG, 8 * _DEG, 0.0],
                [0.0, 0.0, -14.0 * speed, 0.0, 0.0, 0.0],
                t,
            )
        active = smootherstep(hip / max(height, 1e-6))
        pose = _Pose(rig, t)
        pose.set_leg(side, hip, knee, -20 * _DEG * np.abs(knee) / (95 * _DEG) + 30 * _DEG * active)
        supp_knee = 12 * _DEG * smootherstep(np.abs(knee) / (60 * _DEG) + active)
        pose.set_leg(other, 0.5 * supp_knee, supp_knee, -0.5 * supp_knee)
        pose.set_spine(-15 * _DEG * active)
        ab = rig.rest_abduction
        balance = smootherstep(np.abs(knee) / (60 * _DEG) + active)
        pose.set_arm(other, abduction=ab[other] + (70 * _DEG - ab[other]) * balance)
        anchor = np.full_like(t, 1.0 if side == "right" else 0.0)
        return pose.drive(_heading(p, t), anchor_left=anchor)

    return drive


def _throw(p: Mapping[str, Any]) -> DriveFn:
    side = str(p["side"])
    if side not in ("left", "right"):
        raise ValueError(f"throw.side must be 'left' or 'right', got {side!r}")
    other = "left" if side == "right" else "right"
    speed = float(p["speed"])
    if not 0.3 <= speed <= 2.0:
        raise ValueError(f"throw.speed must be in [0.3, 2.0] (1 = a firm overarm throw), got {speed}")
    sg = 1.0 if side == "left" else -1.0  # twist towards the throwing side is +sg about up

    def drive(rig: _Rig, t: FloatArray) -> _Drive:
        start, period = _reps_period(p, 0.2)
        reps = int(p["repetitions"])
        ab0 = rig.rest_abduction[side]
        abd = np.full_like(t, ab0)
        twist = np.zeros_like(t)
        plane = np.zeros_like(t)
        elbow = np.zeros_like(t)
        trunk = np.zeros_like(t)
        for r in range(reps):
            c0 = start + r * period
            tc = c0 + 0.8  # cocked
            tr = tc + 0.14 / speed  # release
            tf = tr + 0.25 / speed  # follow-through
            te = min(tf + 0.9, c0 + period - 0.05)
            kt = [c0, tc, tr, tf, te]
            abd = abd + hermite(kt, [0.0, 95 * _DEG - ab0, 100 * _DEG - ab0, 40 * _DEG - ab0, 0.0], [0, 0, 0, 0, 0], t)
            twist = twist + hermite(kt, [0.0, 100 * _DEG, 0.0, -40 * _DEG, 0.0], [0.0, 0.0, -18.0 * speed, 0.0, 0.0], t)
            plane = plane + hermite(kt, [0.0, -20 * _DEG, 40 * _DEG, 80 * _DEG, 0.0], [0.0, 0.0, 5.0 * speed, 0, 0], t)
            elbow = elbow + hermite(kt, [0.0, 95 * _DEG, 25 * _DEG, 30 * _DEG, 0.0], [0.0, 0.0, -6.0 * speed, 0, 0], t)
            trunk = trunk + hermite(kt, [0.0, -45 * _DEG, 10 * _DEG, 35 * _DEG, 0.0], [0.0, 0.0, 4.0 * speed, 0, 0], t)
        pose = _Pose(rig, t)
        pose.set_arm(side, abduction=abd, plane=plane, twist=twist, elbow=elbow)
        # trunk > 0 rotates the chest towards the target (the throwing shoulder comes forward).
        pose.set_spine(0.3 * np.clip(trunk, 0, None), twist=-sg * trunk)
        pose.set_head(pose.zeros(), twist=sg * 0.8 * trunk)
        ab_o = rig.rest_abduction[other]
        lead = smootherstep(-trunk / (45 * _DEG))
        pose.set_arm(other, abduction=ab_o + (80 * _DEG - ab_o) * lead, plane=lead * np.pi / 2)
        return pose.drive(_heading(p, t))

    return drive


def _jacks(p: Mapping[str, Any]) -> DriveFn:
    rate = float(p["rate_hz"])
    hop = float(p["hop_height_m"])
    if not 0.01 <= hop <= 0.2:
        raise ValueError(f"jumping_jacks.hop_height_m must be in [0.01, 0.2], got {hop}")
    T_f = 2.0 * np.sqrt(2.0 * GRAVITY_M_S2 * hop) / GRAVITY_M_S2
    half = 0.5 / rate
    if half < T_f + 0.2:
        raise ValueError(f"jumping_jacks.rate_hz {rate} is too fast for hops of {hop} m (max {0.5 / (T_f + 0.2):.2f})")
    legs_deg = float(p["leg_abduction_deg"])

    def drive(rig: _Rig, t: FloatArray) -> _Drive:
        D = float(p["duration_s"])
        n_half = int(np.floor((D - 1.0) / half))
        if n_half < 2:
            raise ValueError(f"jumping_jacks needs duration_s >= {1.0 + 2 * half:.2f} s, got {D}")
        n_half -= n_half % 2  # end with the feet together
        t_first = 0.5 + 0.5 * (D - 1.0 - n_half * half)
        # Each half cycle: stance (knees dip) then a hop in which legs/arms switch between closed and open.
        flights = [
            (t_first + i * half + (half - T_f) * 0.5, t_first + i * half + (half + T_f) * 0.5) for i in range(n_half)
        ]

        def pose_fn(tt: FloatArray, s: FloatArray) -> _Drive:
            op = np.zeros_like(tt)  # legs open/close in the air
            arm = np.zeros_like(tt)  # arms take longer, centred on the hop
            for i, (a, b) in enumerate(flights):
                sg = 1.0 if i % 2 == 0 else -1.0
                op = op + sg * smootherstep((tt - a) / (b - a))
                w = 0.4 * half
                arm = arm + sg * smootherstep((tt - 0.5 * (a + b) + w) / (2 * w))
            pose = _Pose(rig, tt)
            pose.squat_legs(s, abduction=op * _rad(legs_deg))
            for side in ("left", "right"):
                ab0 = rig.rest_abduction[side]
                pose.set_arm(side, abduction=ab0 + arm * (_rad(p["arm_abduction_deg"]) - ab0), elbow=arm * 10 * _DEG)
            return pose.drive(_heading(p, tt), flights=flights)

        knots: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0), (t_first - 0.3, 0.0, 0.0)]
        for i in range(len(flights) - 1):
            mid = 0.5 * (flights[i][1] + flights[i + 1][0])
            knots.append((mid, 0.28, 0.0))
        knots += [(flights[-1][1] + 0.3, 0.0, 0.0), (D + 1.0, 0.0, 0.0)]
        slopes = _event_slopes(rig, pose_fn, flights, 0.15)
        knots += _flight_knots(flights, slopes, 0.15, 0.02)
        return pose_fn(t, _spline(knots, t))

    return drive


def _turn(p: Mapping[str, Any]) -> DriveFn:
    total = _rad(p["turn_deg"])

    def drive(rig: _Rig, t: FloatArray) -> _Drive:
        D = float(p["duration_s"])
        u = smootherstep((t - 0.3) / max(D - 0.6, 1e-6))
        heading = _rad(p["heading_deg"]) + total * u
        # Small stepping rhythm while turning: alternate knee bends, as a person shuffles round.
        env = _window(t, 0.3, D - 0.3, 0.4)
        f = float(p["step_rate_hz"]) / 2.0
        bl = env * _sin2_bump(f * t)
        br = env * _sin2_bump(f * t + 0.5)
        pose = _Pose(rig, t)
        for side, b in (("left", bl), ("right", br)):
            hip = 25 * _DEG * b
            knee = 45 * _DEG * b
            pose.set_leg(side, hip, knee, hip - knee)
        pose.set_head(pose.zeros(), twist=0.15 * np.sign(total) * env)
        return pose.drive(heading, anchor_left=0.5 * (1.0 + br - bl))

    return drive


# ----------------------------------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------------------------------

_COMMON: dict[str, Any] = {"duration_s": 5.0, "heading_deg": 0.0, "position": DEFAULT_POSITION}


@dataclass(frozen=True)
class MotionFactory:
    """Builds a named motion from parameters (``defaults`` lists every accepted one)."""

    name: str
    description: str
    defaults: Mapping[str, Any]
    build: Callable[[Mapping[str, Any]], DriveFn] = field(repr=False)

    def __call__(self, params: Mapping[str, Any] | None = None) -> Motion:
        params = dict(params or {})
        unknown = sorted(set(params) - set(self.defaults))
        if unknown:
            raise ValueError(f"motion {self.name!r} has no parameter(s) {unknown}; valid: {sorted(self.defaults)}")
        full = {**self.defaults, **params}
        dur = full["duration_s"]
        if not isinstance(dur, int | float) or not np.isfinite(dur) or dur <= 0:
            raise ValueError(f"motion {self.name!r}: duration_s must be a positive number, got {dur!r}")
        pos = full["position"]
        try:
            pos_t = (float(pos[0]), float(pos[1]))
            if len(pos) != 2:
                raise TypeError
        except (TypeError, ValueError, IndexError):
            raise ValueError(f"motion {self.name!r}: position must be [x, y] metres, got {pos!r}") from None
        full["position"] = pos_t
        for k, v in full.items():
            if k not in ("position", "side", "arm_abduction_deg") and not isinstance(v, int | float):
                raise ValueError(f"motion {self.name!r}: parameter {k} must be a number, got {v!r}")
        if "repetitions" in full and (int(full["repetitions"]) != full["repetitions"] or full["repetitions"] < 1):
            raise ValueError(
                f"motion {self.name!r}: repetitions must be a positive integer, got {full['repetitions']!r}"
            )
        drive = self.build(full)
        return Motion(name=self.name, params=full, duration_s=float(dur), _drive=drive)


def _f(name: str, description: str, build: Callable[[Mapping[str, Any]], DriveFn], **defaults: Any) -> MotionFactory:
    return MotionFactory(name, description, {**_COMMON, **defaults}, build)


MOTIONS: dict[str, MotionFactory] = {
    f.name: f
    for f in (
        _f(
            "static_a_pose",
            "initialization pose: the model's rest arms (A-pose), standing",
            lambda p: _static(p, "a"),
            arm_abduction_deg=None,
        ),
        _f("t_pose", "arms horizontal, standing", lambda p: _static(p, "t")),
        _f("squat", "bodyweight squats, arms forward", _squat, repetitions=3, depth=0.8, arm_raise_deg=90.0),
        _f(
            "countermovement_jump",
            "counter-movement jump(s) with arm swing; ballistic flight",
            _cmj,
            duration_s=4.0,
            repetitions=1,
            jump_height_m=0.25,
            depth=0.6,
        ),
        _f(
            "forward_bend",
            "forward bend toward the toes: pelvis over straight legs, rounded spine",
            _forward_bend,
            duration_s=4.0,
            repetitions=2,
            pelvis_deg=55.0,
            spine_deg=40.0,
            head_deg=10.0,
        ),
        _f("running_in_place", "jogging on the spot with arm swing", _running, cadence_hz=2.8, knee_lift_deg=55.0),
        _f(
            "kick",
            "instep kick with backswing and follow-through",
            _kick,
            duration_s=3.0,
            repetitions=1,
            side="right",
            speed=1.0,
            height_deg=80.0,
        ),
        _f(
            "throw", "overarm throw with trunk rotation", _throw, duration_s=3.0, repetitions=1, side="right", speed=1.0
        ),
        _f(
            "jumping_jacks",
            "jumping jacks: hops opening legs and raising arms",
            _jacks,
            duration_s=6.0,
            rate_hz=0.9,
            hop_height_m=0.05,
            leg_abduction_deg=16.0,
            arm_abduction_deg=165.0,
        ),
        _f("turn_on_spot", "turning on the spot with small steps", _turn, turn_deg=360.0, step_rate_hz=2.0),
    )
}


def make_motion(name: str, params: Mapping[str, Any] | None = None) -> Motion:
    """The library motion ``name`` with ``params`` (missing ones take the defaults in ``MOTIONS``).

    Raises ``ValueError`` naming the valid motions or parameters."""
    if name not in MOTIONS:
        raise ValueError(f"unknown motion {name!r}; valid: {sorted(MOTIONS)} (or a BVH file)")
    return MOTIONS[name](params)


# ----------------------------------------------------------------------------------------------------
# Composition
# ----------------------------------------------------------------------------------------------------


def _slerp_poses(p0: FloatArray, p1: FloatArray, w: FloatArray) -> FloatArray:
    from kinemesh_core.transforms import quat_slerp, quat_wxyz_to_rotvec, rotvec_to_quat_wxyz

    q = quat_slerp(rotvec_to_quat_wxyz(p0), rotvec_to_quat_wxyz(p1), w[:, None])
    return quat_wxyz_to_rotvec(q)


def blend(a: Motion, b: Motion, weight: ArrayLike | Callable[[FloatArray], FloatArray]) -> Motion:
    """Per-joint SLERP of two motions (translation interpolated linearly); ``weight`` is a constant in
    [0, 1] or a function of time (0 = ``a``, 1 = ``b``). Duration = the shorter one."""

    def wfn(t: FloatArray) -> FloatArray:
        w = weight(t) if callable(weight) else np.broadcast_to(np.asarray(weight, dtype=np.float64), t.shape)
        return np.clip(np.asarray(w, dtype=np.float64), 0.0, 1.0)

    def sampler(model: BodyModel, betas: FloatArray, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        pa, ta = a.sample(model, betas, t)
        pb, tb = b.sample(model, betas, t)
        w = wfn(t)
        return _slerp_poses(pa, pb, w), (1 - w)[:, None] * ta + w[:, None] * tb

    return Motion("blend", {"a": a.name, "b": b.name}, min(a.duration_s, b.duration_s), _sampler=sampler)


def concatenate(motions: Sequence[Motion], *, transition_s: float = 0.5) -> Motion:
    """Play motions one after the other; each boundary cross-fades over ``transition_s`` (per-joint
    SLERP with a smootherstep weight) centred on the boundary. Library motions start and end in the
    standing rest pose, so the fades are short and smooth."""
    if not motions:
        raise ValueError("concatenate needs at least one motion")
    if transition_s < 0:
        raise ValueError(f"transition_s must be >= 0, got {transition_s}")
    starts = np.concatenate([[0.0], np.cumsum([m.duration_s for m in motions])])

    def sampler(model: BodyModel, betas: FloatArray, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        seg = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(motions) - 1)
        J = model.n_joints
        poses = np.zeros((t.shape[0], J, 3))
        transl = np.zeros((t.shape[0], 3))
        for i, m in enumerate(motions):
            sel = seg == i
            if np.any(sel):
                poses[sel], transl[sel] = m.sample(model, betas, t[sel] - starts[i])
        h = 0.5 * transition_s
        for i in range(1, len(motions)):
            b = starts[i]
            near = np.abs(t - b) < h
            if h <= 0 or not np.any(near):
                continue
            tt = t[near]
            pa, ta = motions[i - 1].sample(model, betas, tt - starts[i - 1])
            pb, tb = motions[i].sample(model, betas, tt - b)
            w = smootherstep((tt - (b - h)) / (2 * h))
            poses[near] = _slerp_poses(pa, pb, w)
            transl[near] = (1 - w)[:, None] * ta + w[:, None] * tb
        return poses, transl

    return Motion("concatenation", {"motions": [m.name for m in motions]}, float(starts[-1]), _sampler=sampler)
