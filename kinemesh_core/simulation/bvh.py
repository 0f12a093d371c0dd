"""BVH motion files: a parser and a retargeting :class:`BvhMotion` that drives an SMPL-format body.

Parsing
-------
``HIERARCHY`` (``ROOT``/``JOINT``/``End Site`` with ``OFFSET`` and ``CHANNELS`` in any order) and
``MOTION`` (``Frames``, ``Frame Time``, one line of channel values per frame). A joint's local rotation is
the product of its rotation channels in the order they are listed, ``R = R_c1(a1) · R_c2(a2) · R_c3(a3)``
(degrees), the usual BVH reading; its local transform is ``[R | offset + position channels]``.

Retargeting (rest-pose alignment)
---------------------------------
The BVH skeleton's rest pose (all channels zero; CMU files are in a T-pose) generally differs from the
model's (the default model rests in an A-pose). For each mapped model joint ``k`` (bvh joint ``b(k)``):

1. ``A`` maps BVH world axes into the z-up world (BVH ``up_axis``/``forward_axis`` → world z / the
   heading direction);
2. ``G_b(f)`` is the BVH joint's global rotation at frame f (rest = identity);
3. ``C_k`` is the minimal rotation taking the model's rest bone direction (joint k → its mapped child,
   in world axes at rest) onto the BVH rest bone direction (``A`` applied); identity for the root and
   for joints without a mapped child;
4. the model joint's global rotation is ``G_k(f) = A · G_b(f) · Aᵀ · C_k · R_world_model``, so every
   mapped bone points where the BVH bone points, and a BVH at its rest pose shows the model in the BVH's
   rest pose (a T-pose BVH lifts the A-pose model's arms to a T);
5. local rotations follow as ``R_k = G_parent(k)ᵀ · G_k`` (unmapped joints keep their parent's frame).

The root translation is the BVH root position times ``scale`` (``None``: the model's hip height over the
BVH's), mapped by ``A``, shifted so the first frame's root stands over ``position`` and the lowest foot
vertex of the first frame touches the floor. Frames are resampled at any time by SLERP per joint
(:func:`kinemesh_core.transforms.quat_slerp`) and linear interpolation of the translation.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinemesh_core.body_model import BodyModel
from kinemesh_core.resources import bundled_joint_maps, joint_map_path
from kinemesh_core.simulation.motion import DEFAULT_POSITION, Motion, rig_for
from kinemesh_core.transforms import (
    matrix_to_quat_wxyz,
    matrix_to_rotvec,
    quat_slerp,
    quat_wxyz_to_matrix,
    rotvec_to_matrix,
)
from kinemesh_core.typed import Array

__all__ = [
    "BvhError",
    "BvhJoint",
    "BvhMotion",
    "BvhSkeleton",
    "default_joint_map",
    "load_joint_map",
    "parse_bvh",
    "write_bvh",
]


_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_AXES = {"x": np.array([1.0, 0.0, 0.0]), "y": np.array([0.0, 1.0, 0.0]), "z": np.array([0.0, 0.0, 1.0])}


class BvhError(ValueError):
    """A BVH file is malformed; the message names the line."""


@dataclass(frozen=True)
class BvhJoint:
    name: str
    parent: int  # -1 for the root
    offset: tuple[float, float, float]
    channels: tuple[str, ...]
    end_site: tuple[float, float, float] | None = None


@dataclass(frozen=True, eq=False)
class BvhSkeleton:
    """A parsed BVH file.

    joints : in file order (parents first); frame_time_s; motion (F, C) channel values in file order
    (degrees for rotations, file units for positions).
    """

    joints: tuple[BvhJoint, ...]
    frame_time_s: float
    motion: Array
    channel_index: tuple[tuple[int, ...], ...] = field(default=())

    def __post_init__(self) -> None:
        starts = []
        c = 0
        for j in self.joints:
            starts.append(tuple(range(c, c + len(j.channels))))
            c += len(j.channels)
        object.__setattr__(self, "channel_index", tuple(starts))
        if self.motion.ndim != 2 or self.motion.shape[1] != c:
            raise BvhError(f"motion must have {c} channels per frame, got shape {self.motion.shape}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"BVH has no joint {name!r}; joints: {list(self.names)}") from None

    def local_transforms(self) -> tuple[Array, Array]:
        """Local rotations (F, N, 3, 3) and translations (F, N, 3) of every joint and frame."""
        Fn, N = self.n_frames, len(self.joints)
        R = np.broadcast_to(np.eye(3), (Fn, N, 3, 3)).copy()
        t = np.zeros((Fn, N, 3))
        for k, j in enumerate(self.joints):
            t[:, k] = j.offset
            for ci, ch in zip(self.channel_index[k], j.channels, strict=True):
                val = self.motion[:, ci]
                axis = _AXES[ch[0].lower()]
                if ch.endswith("position"):
                    t[:, k] += val[:, None] * axis
                else:
                    R[:, k] = R[:, k] @ rotvec_to_matrix(np.radians(val)[:, None] * axis)
        return R, t

    def global_transforms(self) -> tuple[Array, Array]:
        """Global rotations (F, N, 3, 3) and positions (F, N, 3) in BVH world coordinates."""
        R, t = self.local_transforms()
        G = np.empty_like(R)
        p = np.empty_like(t)
        for k, j in enumerate(self.joints):
            if j.parent < 0:
                G[:, k], p[:, k] = R[:, k], t[:, k]
            else:
                G[:, k] = G[:, j.parent] @ R[:, k]
                p[:, k] = p[:, j.parent] + np.einsum("fab,fb->fa", G[:, j.parent], t[:, k])
        return G, p

    def rest_positions(self) -> Array:
        """(N, 3) joint positions with all channels zero (offsets only)."""
        p = np.zeros((len(self.joints), 3))
        for k, j in enumerate(self.joints):
            p[k] = np.asarray(j.offset) + (p[j.parent] if j.parent >= 0 else 0.0)
        return p


def parse_bvh(text: str) -> BvhSkeleton:
    """Parse BVH text. Raises :class:`BvhError` naming the line on malformed input."""
    tokens: list[tuple[str, int]] = []
    for ln, line in enumerate(text.splitlines(), 1):
        tokens += [(tok, ln) for tok in line.replace("{", " { ").replace("}", " } ").split()]
    pos = 0

    def take(expect: str | None = None) -> tuple[str, int]:
        nonlocal pos
        if pos >= len(tokens):
            raise BvhError(f"unexpected end of file{f' (expected {expect!r})' if expect else ''}")
        tok, ln = tokens[pos]
        if expect is not None and tok.upper() != expect.upper():
            raise BvhError(f"line {ln}: expected {expect!r}, got {tok!r}")
        pos += 1
        return tok, ln

    def number() -> float:
        tok, ln = take()
        try:
            return float(tok)
        except ValueError:
            raise BvhError(f"line {ln}: expected a number, got {tok!r}") from None

    take("HIERARCHY")
    joints: list[BvhJoint] = []

    def parse_joint(parent: int) -> None:
        name, ln = take()
        take("{")
        take("OFFSET")
        offset = (number(), number(), number())
        take("CHANNELS")
        n_tok, ln = take()
        if not n_tok.isdigit():
            raise BvhError(f"line {ln}: expected a channel count, got {n_tok!r}")
        chans = []
        for _ in range(int(n_tok)):
            ch, cl = take()
            if ch not in _CHANNELS:
                raise BvhError(f"line {cl}: unknown channel {ch!r}; valid: {list(_CHANNELS)}")
            chans.append(ch)
        me = len(joints)
        joints.append(BvhJoint(name, parent, offset, tuple(chans)))
        while True:
            tok, tl = take()
            if tok == "}":
                return
            if tok.upper() == "JOINT":
                parse_joint(me)
            elif tok.upper() == "END":
                take("Site")
                take("{")
                take("OFFSET")
                es = (number(), number(), number())
                take("}")
                j = joints[me]
                joints[me] = BvhJoint(j.name, j.parent, j.offset, j.channels, es)
            else:
                raise BvhError(f"line {tl}: expected JOINT, End Site or '}}', got {tok!r}")

    take("ROOT")
    parse_joint(-1)
    take("MOTION")
    take("Frames:")
    n_frames = int(number())
    take("Frame")
    take("Time:")
    frame_time = number()
    if not frame_time > 0:
        raise BvhError(f"Frame Time must be positive, got {frame_time}")
    n_ch = sum(len(j.channels) for j in joints)
    need = n_frames * n_ch
    rest = tokens[pos:]
    if len(rest) < need:
        raise BvhError(f"MOTION has {len(rest)} values, {n_frames} frames x {n_ch} channels need {need}")
    try:
        values = np.array([float(tok) for tok, _ in rest[:need]], dtype=np.float64)
    except ValueError as exc:
        raise BvhError(f"MOTION contains a non-number: {exc}") from None
    return BvhSkeleton(tuple(joints), float(frame_time), values.reshape(n_frames, n_ch))


def write_bvh(skeleton: BvhSkeleton, *, precision: int = 6) -> str:
    """BVH text for a skeleton (round-trips through :func:`parse_bvh`)."""
    children: dict[int, list[int]] = {}
    for k, j in enumerate(skeleton.joints):
        children.setdefault(j.parent, []).append(k)
    lines = ["HIERARCHY"]

    def fmt(v: tuple[float, ...] | Array) -> str:
        return " ".join(f"{float(x):.{precision}f}" for x in v)

    def emit(k: int, depth: int) -> None:
        j = skeleton.joints[k]
        ind = "  " * depth
        lines.append(f"{ind}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {fmt(j.offset)}")
        lines.append(f"{ind}  CHANNELS {len(j.channels)} {' '.join(j.channels)}".rstrip())
        for c in children.get(k, []):
            emit(c, depth + 1)
        if j.end_site is not None:
            lines.extend([f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET {fmt(j.end_site)}", f"{ind}  }}"])
        lines.append(f"{ind}}}")

    emit(children[-1][0], 0)
    lines += ["MOTION", f"Frames: {skeleton.n_frames}", f"Frame Time: {skeleton.frame_time_s:.8f}"]
    lines += [fmt(row) for row in skeleton.motion]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------
# Joint maps
# ----------------------------------------------------------------------------------------------------


def load_joint_map(name_or_path: str | Path) -> dict[str, str]:
    """A joint map (model joint → BVH joint) from a YAML file, or a bundled one by name (``cmu``)."""
    import yaml

    p = joint_map_path(name_or_path)
    if not p.is_file():
        raise ValueError(
            f"joint map file {str(name_or_path)!r} not found (bundled joint maps: {', '.join(bundled_joint_maps())})"
        )
    data = yaml.safe_load(p.read_text())
    jm = data.get("joint_map", data) if isinstance(data, dict) else None
    if not isinstance(jm, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in jm.items()):
        raise ValueError(f"{p}: expected a mapping 'joint_map: {{model_joint: bvh_joint}}'")
    return dict(jm)


#: CMU-style names (the cgspeed BVH conversion of the CMU mocap database); same as the bundled ``cmu`` joint map.
_CMU_MAP = {
    "pelvis": "Hips",
    "left_hip": "LeftUpLeg",
    "right_hip": "RightUpLeg",
    "spine1": "LowerBack",
    "left_knee": "LeftLeg",
    "right_knee": "RightLeg",
    "spine2": "Spine",
    "left_ankle": "LeftFoot",
    "right_ankle": "RightFoot",
    "spine3": "Spine1",
    "left_foot": "LeftToeBase",
    "right_foot": "RightToeBase",
    "neck": "Neck",
    "left_collar": "LeftShoulder",
    "right_collar": "RightShoulder",
    "head": "Head",
    "left_shoulder": "LeftArm",
    "right_shoulder": "RightArm",
    "left_elbow": "LeftForeArm",
    "right_elbow": "RightForeArm",
    "left_wrist": "LeftHand",
    "right_wrist": "RightHand",
}


def default_joint_map() -> dict[str, str]:
    """The CMU joint map (the bundled ``cmu.yaml`` when present, else the built-in copy)."""
    try:
        return load_joint_map("cmu")
    except (ValueError, OSError):
        return dict(_CMU_MAP)


# ----------------------------------------------------------------------------------------------------
# Retargeting
# ----------------------------------------------------------------------------------------------------


def _min_rotation(a: Array, b: Array) -> Array:
    """Smallest rotation taking direction a onto direction b (3, 3)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    c = np.cross(a, b)
    s = np.linalg.norm(c)
    d = float(a @ b)
    if s < 1e-12:
        if d > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return rotvec_to_matrix(np.pi * perp / np.linalg.norm(perp))
    return rotvec_to_matrix(c / s * np.arctan2(s, d))


def _axis_change(up_axis: str, forward_axis: str, heading_rad: float) -> Array:
    """A: BVH world -> our world; BVH up -> +z, BVH forward -> (cos h, sin h, 0)."""

    def vec(s: str) -> Array:
        sign = -1.0 if s.startswith("-") else 1.0
        key = s.lstrip("+-").lower()
        if key not in _AXES:
            raise ValueError(f"axis must be one of x, y, z, -x, -y, -z, got {s!r}")
        return sign * _AXES[key]

    u, f = vec(up_axis), vec(forward_axis)
    if abs(float(u @ f)) > 1e-9:
        raise ValueError(f"up_axis {up_axis!r} and forward_axis {forward_axis!r} must be orthogonal")
    left = np.cross(u, f)
    src = np.stack([f, left, u], axis=1)  # BVH forward, left, up as columns
    h = heading_rad
    dst = np.stack(
        [np.array([np.cos(h), np.sin(h), 0.0]), np.array([-np.sin(h), np.cos(h), 0.0]), np.array([0.0, 0.0, 1.0])],
        axis=1,
    )
    return np.asarray(dst @ src.T, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class BvhMotion:
    """A BVH file retargeted onto a body model (see the module docstring for the method).

    Use :meth:`from_file` or :meth:`from_skeleton`; :meth:`motion` gives a :class:`~.motion.Motion`, and
    :meth:`sample` evaluates it directly.
    """

    skeleton: BvhSkeleton
    joint_map: Mapping[str, str]
    scale: float | None = None
    start_s: float = 0.0
    up_axis: str = "y"
    forward_axis: str = "z"
    heading_deg: float = 0.0
    position: tuple[float, float] | None = DEFAULT_POSITION
    ground: bool = True
    source: str = ""
    _frames: dict[tuple[int, bytes], tuple[Array, Array]] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        names = set(self.skeleton.names)
        missing = sorted({v for v in self.joint_map.values() if v not in names})
        if missing:
            raise ValueError(
                f"joint map names BVH joints {missing} that {self.source or 'the BVH'} lacks; it has {sorted(names)}"
            )
        if self.scale is not None and not self.scale > 0:
            raise ValueError(f"scale must be positive (or None for automatic), got {self.scale}")
        if not 0.0 <= self.start_s < self.skeleton.n_frames * self.skeleton.frame_time_s:
            raise ValueError(f"start_s {self.start_s} is outside the BVH's {self.bvh_duration_s:.3f} s")
        _axis_change(self.up_axis, self.forward_axis, 0.0)  # validates the axes

    @classmethod
    def from_file(cls, path: str | Path, joint_map: Mapping[str, str] | str | None = None, **kwargs: Any) -> BvhMotion:
        """Read a BVH file; ``joint_map`` a mapping, a map name/YAML path, or None for the CMU map."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ValueError(f"cannot read BVH file {p}: {exc.strerror}") from None
        try:
            sk = parse_bvh(text)
        except BvhError as exc:
            raise BvhError(f"{p}: {exc}") from None
        if joint_map is None:
            jm = default_joint_map()
        elif isinstance(joint_map, str | Path):
            jm = load_joint_map(joint_map)
        else:
            jm = dict(joint_map)
        kwargs = {k: v for k, v in kwargs.items() if v is not None or k in ("position",)}
        return cls(skeleton=sk, joint_map=jm, source=str(p), **kwargs)

    @property
    def bvh_duration_s(self) -> float:
        return (self.skeleton.n_frames - 1) * self.skeleton.frame_time_s

    @property
    def duration_s(self) -> float:
        return max(self.bvh_duration_s - self.start_s, 0.0)

    def frames(self, model: BodyModel, betas: Any = None) -> tuple[Array, Array]:
        """Retargeted poses (F, J, 3) and translations (F, 3) at the BVH's own frames."""
        rig = rig_for(model, betas)
        sk = self.skeleton
        unknown = sorted(k for k in self.joint_map if k not in rig.idx)
        if unknown:
            raise ValueError(f"joint map names model joints {unknown} that {model.name!r} lacks")
        A = _axis_change(self.up_axis, self.forward_axis, np.radians(self.heading_deg))
        G_b, p_b = sk.global_transforms()
        rest_b = sk.rest_positions()
        Jm = rig.joints_rest
        # Model frame -> world at rest: the model faces the heading direction like the BVH subject.
        R_wm = rig.root_matrix(np.array([np.radians(self.heading_deg)]), np.eye(3)[None])[0]
        parents = model.parents
        J = model.n_joints
        mapped = {rig.idx[k]: sk.index(v) for k, v in self.joint_map.items()}
        # Mapped child of each mapped model joint (the first in joint order), for the bone directions.
        child: dict[int, int] = {}
        for k in range(J):
            a = int(parents[k])
            while a >= 0 and a not in mapped:
                a = int(parents[a])
            if a >= 0 and k in mapped and a not in child:
                child[a] = k
        C = np.broadcast_to(np.eye(3), (J, 3, 3)).copy()
        for k, c in child.items():
            if parents[k] < 0:
                continue  # the root's orientation comes from the BVH root alone
            bone_m = R_wm @ (Jm[c] - Jm[k])
            bone_b = A @ (rest_b[mapped[c]] - rest_b[mapped[k]])
            if np.linalg.norm(bone_m) > 1e-6 and np.linalg.norm(bone_b) > 1e-9:
                C[k] = _min_rotation(bone_m, bone_b)
        Fn = sk.n_frames
        G = np.empty((Fn, J, 3, 3))
        for k in range(J):
            if k in mapped:
                G[:, k] = A @ G_b[:, mapped[k]] @ A.T @ C[k] @ R_wm
            elif parents[k] < 0:
                G[:, k] = R_wm
            else:
                G[:, k] = G[:, parents[k]]
        R_loc = np.empty_like(G)
        R_loc[:, 0] = G[:, 0]
        for k in range(1, J):
            R_loc[:, k] = np.swapaxes(G[:, parents[k]], -1, -2) @ G[:, k]
        poses = matrix_to_rotvec(R_loc)
        root_b = mapped.get(0)
        if root_b is None:
            raise ValueError("the joint map must map the model's root joint (pelvis)")
        if self.scale is None:
            # Hip height of the model over the BVH's at rest (root above the lowest rest joint).
            up_b = A.T @ np.array([0.0, 0.0, 1.0])
            h_b = float((rest_b[root_b] - rest_b.min(axis=0)) @ np.abs(up_b))
            h_m = float((Jm[0] - Jm.min(axis=0)) @ rig.M[:, 1])
            scale = h_m / h_b if h_b > 1e-9 else 1.0
        else:
            scale = float(self.scale)
        root_w = scale * (p_b[:, root_b] @ A.T)
        # transl puts the model's root joint (at R·J0 + transl... SMPL rotates about J0) at root_w.
        transl = root_w - Jm[0]
        if self.position is not None:
            transl[:, :2] += np.asarray(self.position) - root_w[0, :2]
        if self.ground:
            zmin, _, _ = rig.ground(poses[:1])
            transl[:, 2] += -(zmin[0] + transl[0, 2])
        return poses, transl

    def sample(self, model: BodyModel, betas: Any, t_s: Any) -> tuple[Array, Array]:
        """Poses (T, J, 3) and translations (T, 3) at times ``t_s`` after ``start_s``, by SLERP
        (the retargeted frames are cached per model and betas)."""
        b = rig_for(model, betas).betas
        key = (id(model), b.tobytes())
        if key not in self._frames:
            self._frames.clear()
            self._frames[key] = self.frames(model, b)
        poses, transl = self._frames[key]
        return _resample(poses, transl, self.skeleton.frame_time_s, self.start_s + np.asarray(t_s, dtype=np.float64))

    def motion(self) -> Motion:
        """This BVH as a :class:`~.motion.Motion` (to concatenate or blend with library motions)."""

        def sampler(model: BodyModel, betas: Array, t: Array) -> tuple[Array, Array]:
            return self.sample(model, betas, t)

        params = {"file": self.source, "start_s": self.start_s, "scale": self.scale, "heading_deg": self.heading_deg}
        return Motion("bvh", params, self.duration_s, _sampler=sampler)


def _resample(poses: Array, transl: Array, dt: float, t: Array) -> tuple[Array, Array]:
    Fn = poses.shape[0]
    x = np.clip(t / dt, 0.0, Fn - 1)
    i0 = np.minimum(np.floor(x).astype(np.int64), Fn - 1)
    i1 = np.minimum(i0 + 1, Fn - 1)
    w = x - i0
    q0 = matrix_to_quat_wxyz(rotvec_to_matrix(poses[i0]))
    q1 = matrix_to_quat_wxyz(rotvec_to_matrix(poses[i1]))
    q = quat_slerp(q0, q1, w[:, None])
    out = matrix_to_rotvec(quat_wxyz_to_matrix(q))
    tr = (1 - w)[:, None] * transl[i0] + w[:, None] * transl[i1]
    return out, tr
