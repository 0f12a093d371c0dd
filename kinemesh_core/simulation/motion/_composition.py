"""Making and composing motions: a library motion by name, blends and sequences of motions."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.body_model import BodyModel
from kinemesh_core.typed import Array

from ._curves import smootherstep
from ._library import MOTIONS
from ._motion import Motion
from ._rig import ArmPosture


def make_motion(name: str, params: Mapping[str, Any] | None = None, *, posture: ArmPosture | None = None) -> Motion:
    """The library motion ``name`` with ``params`` (missing ones take the defaults in ``MOTIONS``), its
    neutral arms those of ``posture`` (None: the model's rest arms).

    Raises ``ValueError`` naming the valid motions or parameters."""
    if name not in MOTIONS:
        raise ValueError(f"unknown motion {name!r}; valid: {sorted(MOTIONS)} (or a BVH file)")
    return MOTIONS[name](params, posture=posture)


def _slerp_poses(p0: Array, p1: Array, w: Array) -> Array:
    from kinemesh_core.transforms import quat_slerp, quat_wxyz_to_rotvec, rotvec_to_quat_wxyz

    q = quat_slerp(rotvec_to_quat_wxyz(p0), rotvec_to_quat_wxyz(p1), w[:, None])
    return quat_wxyz_to_rotvec(q)


def blend(a: Motion, b: Motion, weight: ArrayLike | Callable[[Array], Array]) -> Motion:
    """Per-joint SLERP of two motions (translation interpolated linearly); ``weight`` is a constant in
    [0, 1] or a function of time (0 = ``a``, 1 = ``b``). Duration = the shorter one."""

    def wfn(t: Array) -> Array:
        w = weight(t) if callable(weight) else np.broadcast_to(np.asarray(weight, dtype=np.float64), t.shape)
        return np.clip(np.asarray(w, dtype=np.float64), 0.0, 1.0)

    def sampler(model: BodyModel, betas: Array, t: Array) -> tuple[Array, Array]:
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

    def sampler(model: BodyModel, betas: Array, t: Array) -> tuple[Array, Array]:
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
