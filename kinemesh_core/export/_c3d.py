"""C3D (the biomechanics interchange format) through ezc3d: 3D points only, no analog channels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from ._common import rate, trajectories, writable


def write_c3d(
    path: str | Path,
    labels: list[str] | tuple[str, ...],
    positions_m: ArrayLike,
    rate_hz: float,
    *,
    descriptions: list[str] | None = None,
) -> Path:
    """Write point trajectories (T, M, 3) in metres, world frame (z up), as millimetres.

    Occluded samples (NaN) are written as C3D's invalid points (residual -1), which readers skip.
    """
    import ezc3d

    p = trajectories(labels, positions_m)
    out = writable(path)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = np.array([rate(rate_hz)])
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    if descriptions is not None:
        if len(descriptions) != len(labels):
            raise ValueError(f"{len(descriptions)} descriptions for {len(labels)} labels")
        c["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = tuple(descriptions)
    c.add_parameter("POINT", "UNITS", "mm")
    pts = np.ones((4, p.shape[1], p.shape[0]))
    pts[:3] = np.transpose(p, (2, 1, 0)) * 1000.0
    c["data"]["points"] = pts
    # Per-point residuals: 0 = valid, -1 = invalid (NaN samples).
    invalid = np.isnan(p).any(axis=2).T  # (M, T)
    c["data"]["meta_points"]["residuals"] = np.where(invalid, -1.0, 0.0)[None]
    c["data"]["meta_points"]["camera_masks"] = np.zeros((7, p.shape[1], p.shape[0]), dtype=bool)
    c.write(str(out))
    return out
