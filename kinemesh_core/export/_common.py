"""Input checks shared by the writers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray


def trajectories(labels: list[str] | tuple[str, ...], positions_m: ArrayLike) -> NDArray[np.float64]:
    """Validate marker/joint trajectories (T, M, 3) against M labels; NaN marks an occluded sample."""
    p = np.asarray(positions_m, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"positions must have shape (T, M, 3), got {p.shape}")
    if p.shape[1] != len(labels):
        raise ValueError(f"{len(labels)} labels for {p.shape[1]} trajectories")
    if len(set(labels)) != len(labels):
        raise ValueError("labels must be unique")
    if p.shape[0] == 0:
        raise ValueError("no frames to export")
    return p


def rate(rate_hz: float) -> float:
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
    return float(rate_hz)


def writable(path: str | Path) -> Path:
    """The path, with its folder created; a clear error when it cannot be written."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"cannot create the folder {p.parent}: {exc.strerror}") from exc
    if p.exists() and p.is_dir():
        raise IsADirectoryError(f"{p} is a folder; give a file name")
    return p
