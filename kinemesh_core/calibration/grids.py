"""Marker-grid layout files (bundled by name, or the user's own): the fields of :class:`~kinemesh_core.marker_grid.MarkerGrid`."""

from __future__ import annotations

from pathlib import Path

from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.resources import bundled_grids, grid_path


def load_grid(path: str | Path) -> MarkerGrid:
    """Read a grid layout YAML file; ValueError naming the file and the problem.

    ``path`` may also be the name of a bundled layout (``default``, ``compact-6x8``, ``large-9x9``).
    """
    import yaml

    p = grid_path(path)
    if not p.is_file():
        raise ValueError(f"grid layout file {path} not found (bundled layouts: {', '.join(bundled_grids())})")
    try:
        d = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"{p}: not valid YAML ({exc})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{p}: expected a mapping of MarkerGrid fields, got {type(d).__name__}")
    try:
        return MarkerGrid.from_dict(d)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{p}: {exc}") from None
