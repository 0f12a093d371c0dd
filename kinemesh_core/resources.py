"""The data files that ship inside the package: simulation scenarios, marker-grid layouts and BVH joint maps.

They live in ``kinemesh_core/data/{scenarios,grids,bvh_joint_maps}/NAME.yaml`` and travel in the wheel, so an
installed ``kinemesh`` finds them from any folder. Each ``*_path(name_or_path)`` takes either a file path or a
bundled name:

* a path to an existing file is that file;
* a bare name (no folder, no suffix: ``default``, ``large-9x9``, ``cmu``) is the bundled ``NAME.yaml``, and an
  unknown name is a ``ValueError`` that lists the bundled names;
* any other path comes back unchanged, so the caller reports the missing file in its own words.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = [
    "bundled_grids",
    "bundled_joint_maps",
    "bundled_scenarios",
    "data_dir",
    "grid_path",
    "is_bundled_name",
    "joint_map_path",
    "scenario_path",
]

# kind (the folder under data/) -> (what one is called, what several are called) in error messages
_KINDS = {
    "scenarios": ("scenario", "scenarios"),
    "grids": ("grid layout", "grid layouts"),
    "bvh_joint_maps": ("joint map", "joint maps"),
}


def data_dir(kind: str) -> Path:
    """The folder of one kind of bundled file: ``scenarios``, ``grids`` or ``bvh_joint_maps``."""
    if kind not in _KINDS:
        raise ValueError(f"unknown kind of bundled data {kind!r}; expected one of {sorted(_KINDS)}")
    # kinemesh_core is a regular package installed as files (not zipped): its resources are real paths.
    return Path(str(resources.files("kinemesh_core").joinpath("data", kind)))


def _bundled(kind: str) -> tuple[str, ...]:
    d = data_dir(kind)
    return tuple(sorted(p.stem for p in d.glob("*.yaml"))) if d.is_dir() else ()


def bundled_scenarios() -> tuple[str, ...]:
    """Names of the bundled scenarios (``default``, ``sports-mix``, …), sorted."""
    return _bundled("scenarios")


def bundled_grids() -> tuple[str, ...]:
    """Names of the bundled marker-grid layouts (``default``, ``compact-6x8``, ``large-9x9``), sorted."""
    return _bundled("grids")


def bundled_joint_maps() -> tuple[str, ...]:
    """Names of the bundled BVH joint maps (``cmu``), sorted."""
    return _bundled("bvh_joint_maps")


def is_bundled_name(name_or_path: str | Path) -> bool:
    """Whether ``name_or_path`` reads as a bundled name: no folder part and no suffix."""
    s = str(name_or_path)
    return bool(s) and "/" not in s and "\\" not in s and not Path(s).suffix and s not in (".", "..")


def _resolve(kind: str, name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.is_file() or not is_bundled_name(name_or_path):
        return p
    q = data_dir(kind) / f"{name_or_path}.yaml"
    if q.is_file():
        return q
    one, several = _KINDS[kind]
    raise ValueError(
        f"{one} {str(name_or_path)!r} is neither a file nor a bundled name "
        f"(bundled {several}: {', '.join(_bundled(kind)) or 'none'})"
    )


def scenario_path(name_or_path: str | Path) -> Path:
    """A scenario YAML file: the file itself, or the bundled scenario of that name (see the module doc)."""
    return _resolve("scenarios", name_or_path)


def grid_path(name_or_path: str | Path) -> Path:
    """A marker-grid layout YAML file: the file itself, or the bundled layout of that name."""
    return _resolve("grids", name_or_path)


def joint_map_path(name_or_path: str | Path) -> Path:
    """A BVH joint-map YAML file: the file itself, or the bundled joint map of that name."""
    return _resolve("bvh_joint_maps", name_or_path)
