"""Marker-grid layout files (``configs/grids/*.yaml``): the fields of :class:`~kinemesh_core.marker_grid.MarkerGrid`."""

from __future__ import annotations

from pathlib import Path

from kinemesh_core.marker_grid import MarkerGrid

# configs/grids/ of a source checkout (the package is installed editable).
GRIDS_DIR = Path(__file__).resolve().parents[2] / "configs" / "grids"


def load_grid(path: str | Path) -> MarkerGrid:
    """Read a grid layout YAML file; ValueError naming the file and the problem.

    ``path`` may also be the name of a bundled layout (``default``, ``compact-6x8``, ``large-9x9``).
    """
    import yaml

    p = Path(path)
    if not p.is_file() and (GRIDS_DIR / f"{path}.yaml").is_file():
        p = GRIDS_DIR / f"{path}.yaml"
    if not p.is_file():
        known = sorted(q.stem for q in GRIDS_DIR.glob("*.yaml")) if GRIDS_DIR.is_dir() else []
        raise ValueError(f"grid layout file {path} not found (bundled layouts: {known})")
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
