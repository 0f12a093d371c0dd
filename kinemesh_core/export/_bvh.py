"""BVH (Biovision hierarchy) for animation tools: the model's skeleton with rest offsets from the
athlete's shape and the per-joint rotations.

* Axes: BVH is y-up; the file's frame is the model frame (y up, subject faces +z), and the root channels
  carry the subject's placement in the studio mapped into y-up (``p_bvh = Z_UP_TO_Y_UP @ p_world``).
* Units: centimetres (what most BVH readers assume).
* Rest pose: the model's rest pose (an A-pose for the default model); rotations are relative to it.
* Channels: root ``Xposition Yposition Zposition Zrotation Xrotation Yrotation``, joints
  ``Zrotation Xrotation Yrotation`` in degrees, meaning ``R = Rz · Rx · Ry``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from ..body_model import Y_UP_TO_Z_UP_MATRIX, BodyModel, rest_joints
from ..transforms import rotvec_to_matrix
from ._common import rate, writable

Z_UP_TO_Y_UP = Y_UP_TO_Z_UP_MATRIX.T
_CM = 100.0


def _end_site_offset(model: BodyModel, rest: np.ndarray, k: int) -> np.ndarray:
    """A short bone continuing the segment that ends at leaf joint k."""
    parent = int(model.parents[k])
    d = rest[k] - rest[parent] if parent >= 0 else np.array([0.0, 0.1, 0.0])
    n = np.linalg.norm(d)
    return (d / n if n > 1e-9 else np.array([0.0, 1.0, 0.0])) * 0.08


def write_bvh(
    path: str | Path,
    model: BodyModel,
    betas: ArrayLike | None,
    poses: ArrayLike,
    transl: ArrayLike,
    rate_hz: float,
) -> Path:
    """Write a pose sequence (T, J, 3) + root translation (T, 3) as BVH."""
    p = np.asarray(poses, dtype=np.float64)
    t = np.asarray(transl, dtype=np.float64)
    J = model.n_joints
    if p.ndim != 3 or p.shape[1:] != (J, 3):
        raise ValueError(f"poses must have shape (T, {J}, 3), got {p.shape}")
    if t.shape != (p.shape[0], 3):
        raise ValueError(f"transl must have shape ({p.shape[0]}, 3), got {t.shape}")
    if model.parents[0] != -1 or np.any(model.parents[1:] >= np.arange(1, J)):
        raise ValueError("BVH export needs joint 0 as the root and parents listed before children")
    r = rate(rate_hz)
    rest = rest_joints(model, betas)
    children: dict[int, list[int]] = {k: [] for k in range(J)}
    for k in range(1, J):
        children[int(model.parents[k])].append(k)
    names = [n.replace(" ", "_") for n in model.joint_names]

    lines: list[str] = ["HIERARCHY"]
    order: list[int] = []

    def emit(k: int, depth: int) -> None:
        ind = "  " * depth
        order.append(k)
        if k == 0:
            lines.append(f"ROOT {names[k]}")
            lines.append("{")
            lines.append("  OFFSET 0.000000 0.000000 0.000000")
            lines.append("  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            off = (rest[k] - rest[int(model.parents[k])]) * _CM
            lines.append(f"{ind}JOINT {names[k]}")
            lines.append(f"{ind}{{")
            lines.append(f"{ind}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
            lines.append(f"{ind}  CHANNELS 3 Zrotation Xrotation Yrotation")
        if children[k]:
            for c in children[k]:
                emit(c, depth + 1)
        else:
            e = _end_site_offset(model, rest, k) * _CM
            lines.append(f"{ind}  End Site")
            lines.append(f"{ind}  {{")
            lines.append(f"{ind}    OFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}")
            lines.append(f"{ind}  }}")
        lines.append(f"{ind}}}")

    emit(0, 0)

    R = rotvec_to_matrix(p)  # (T, J, 3, 3)
    R[:, 0] = Z_UP_TO_Y_UP @ R[:, 0]
    root_pos = np.einsum("ij,tj->ti", Z_UP_TO_Y_UP, rest[0] + t) * _CM
    euler = np.degrees(Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("ZXY")).reshape(p.shape[0], J, 3)
    lines += ["MOTION", f"Frames: {p.shape[0]}", f"Frame Time: {1.0 / r:.8f}"]
    for f in range(p.shape[0]):
        vals = [*root_pos[f]]
        for k in order:
            vals.extend(euler[f, k])
        lines.append(" ".join(f"{v:.6f}" for v in vals))
    out = writable(path)
    out.write_text("\n".join(lines) + "\n", encoding="ascii")
    return out
