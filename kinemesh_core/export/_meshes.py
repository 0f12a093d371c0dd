"""Per-frame deformed meshes (PLY or OBJ sequences) for studies that need the outer surface."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from ._common import writable

FORMATS = ("ply", "obj")


def write_mesh_sequence(
    folder: str | Path,
    vertices: ArrayLike,
    faces: ArrayLike,
    *,
    fmt: str = "ply",
    stem: str = "frame",
) -> list[Path]:
    """Write one mesh per frame: ``folder/<stem>_000000.<fmt>``; vertices (T, V, 3) metres, world frame.

    Returns the written paths in frame order.
    """
    import trimesh

    if fmt not in FORMATS:
        raise ValueError(f"unknown mesh format {fmt!r}; choose one of {', '.join(FORMATS)}")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise ValueError(f"vertices must have shape (T, V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= v.shape[1]:
        raise ValueError(f"faces must be (F, 3) indices into {v.shape[1]} vertices")
    out_dir = Path(folder)
    paths: list[Path] = []
    for i in range(v.shape[0]):
        p = writable(out_dir / f"{stem}_{i:06d}.{fmt}")
        mesh = trimesh.Trimesh(vertices=v[i], faces=f, process=False)
        mesh.export(p, file_type=fmt)
        paths.append(p)
    return paths
