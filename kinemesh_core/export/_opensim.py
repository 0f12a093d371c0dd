"""OpenSim's TRC (marker trajectories) and MOT (coordinates/angles) text formats.

OpenSim models are y-up with x forward; Kinemesh's world is z-up. Files are written in OpenSim's
convention: ``p_opensim = WORLD_TO_OPENSIM @ p_world`` (x stays x, world z becomes y, world y becomes
-z), so a subject standing in the studio stands upright in OpenSim's GUI.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from ._common import rate, trajectories, writable

WORLD_TO_OPENSIM = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
WORLD_TO_OPENSIM.setflags(write=False)


def _times(times_s: ArrayLike | None, n: int, rate_hz: float) -> np.ndarray:
    if times_s is None:
        return np.arange(n) / rate_hz
    t = np.asarray(times_s, dtype=np.float64)
    if t.shape != (n,):
        raise ValueError(f"times_s must have shape ({n},), got {t.shape}")
    if n > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("times_s must be strictly increasing")
    return t


def write_trc(
    path: str | Path,
    labels: list[str] | tuple[str, ...],
    positions_m: ArrayLike,
    rate_hz: float,
    *,
    times_s: ArrayLike | None = None,
) -> Path:
    """Write marker trajectories (T, M, 3) in metres (world frame) as an OpenSim TRC file in mm.

    Occluded samples (NaN) are left empty, as OpenSim expects for missing markers.
    """
    p = trajectories(labels, positions_m)
    r = rate(rate_hz)
    if any(any(ch.isspace() for ch in lab) for lab in labels):
        raise ValueError("TRC marker labels cannot contain whitespace")
    t = _times(times_s, p.shape[0], r)
    q = np.einsum("ij,tmj->tmi", WORLD_TO_OPENSIM, p) * 1000.0
    out = writable(path)
    n_frames, n_markers = p.shape[0], p.shape[1]
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{out.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{r:g}\t{r:g}\t{n_frames}\t{n_markers}\tmm\t{r:g}\t1\t{n_frames}",
        "Frame#\tTime\t" + "\t".join(f"{lab}\t\t" for lab in labels).rstrip("\t"),
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(n_markers)),
        "",
    ]
    for f in range(n_frames):
        vals = "\t".join("" if np.isnan(v) else f"{v:.5f}" for v in q[f].ravel())
        lines.append(f"{f + 1}\t{t[f]:.6f}\t{vals}")
    out.write_text("\n".join(lines) + "\n", encoding="ascii")
    return out


def write_mot(
    path: str | Path,
    names: list[str] | tuple[str, ...],
    values: ArrayLike,
    times_s: ArrayLike,
    *,
    in_degrees: bool = True,
    title: str = "kinemesh",
) -> Path:
    """Write a storage/MOT file: columns ``time`` + names, one row per sample."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != len(names):
        raise ValueError(f"values must have shape (T, {len(names)}), got {v.shape}")
    if any(any(ch.isspace() for ch in n) for n in names) or "time" in names:
        raise ValueError("MOT column names cannot contain whitespace or be 'time'")
    t = _times(times_s, v.shape[0], 1.0)
    out = writable(path)
    lines = [
        title,
        "version=1",
        f"nRows={v.shape[0]}",
        f"nColumns={v.shape[1] + 1}",
        f"inDegrees={'yes' if in_degrees else 'no'}",
        "endheader",
        "time\t" + "\t".join(names),
    ]
    for i in range(v.shape[0]):
        lines.append(f"{t[i]:.6f}\t" + "\t".join(f"{x:.6f}" for x in v[i]))
    out.write_text("\n".join(lines) + "\n", encoding="ascii")
    return out
