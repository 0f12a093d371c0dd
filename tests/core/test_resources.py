"""The bundled data files: names resolve to package files, paths pass through, unknown names list the bundle."""

from __future__ import annotations

from pathlib import Path

import pytest

import kinemesh_core
from kinemesh_core.resources import (
    bundled_grids,
    bundled_joint_maps,
    bundled_scenarios,
    data_dir,
    grid_path,
    is_bundled_name,
    joint_map_path,
    scenario_path,
)

PACKAGE = Path(kinemesh_core.__file__).resolve().parent


def test_bundled_names_are_the_package_files() -> None:
    assert {"default", "ideal-debug", "sports-mix", "long-take-benchmark"} <= set(bundled_scenarios())
    assert bundled_grids() == ("compact-6x8", "default", "large-9x9")
    assert bundled_joint_maps() == ("cmu",)
    assert scenario_path("default") == PACKAGE / "data" / "scenarios" / "default.yaml"
    assert grid_path("large-9x9") == PACKAGE / "data" / "grids" / "large-9x9.yaml"
    assert joint_map_path("cmu") == PACKAGE / "data" / "bvh_joint_maps" / "cmu.yaml"
    for kind, names in (("scenarios", bundled_scenarios()), ("grids", bundled_grids())):
        assert all((data_dir(kind) / f"{n}.yaml").is_file() for n in names)


def test_paths_pass_through_and_unknown_names_list_the_bundle(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    mine = tmp_path / "default"  # an existing file wins over the bundled name
    mine.write_text("seed: 1\n", encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    assert scenario_path("default") == Path("default")
    assert scenario_path(tmp_path / "missing.yaml") == tmp_path / "missing.yaml"  # the caller reports it
    assert grid_path("sub/large-9x9") == Path("sub/large-9x9")
    with pytest.raises(
        ValueError, match=r"^grid layout 'huge' .* \(bundled grid layouts: compact-6x8, default, large-9x9\)$"
    ):
        grid_path("huge")
    with pytest.raises(ValueError, match=r"bundled joint maps: cmu\)$"):
        joint_map_path("vicon")
    with pytest.raises(ValueError, match="unknown kind"):
        data_dir("textures")
    assert is_bundled_name("large-9x9") and not is_bundled_name("a.yaml") and not is_bundled_name("x/y")
    assert not is_bundled_name("") and not is_bundled_name("..")
