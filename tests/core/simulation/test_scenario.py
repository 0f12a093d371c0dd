"""Scenario files: shipped scenarios parse; bad fields give errors naming the field path."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml

from kinemesh_core.resources import bundled_scenarios, scenario_path
from kinemesh_core.simulation.scenario import (
    ExplicitLayout,
    RingLayout,
    ScenarioError,
    load_scenario,
    parse_scenario,
)

SCENARIOS = [scenario_path(n) for n in bundled_scenarios()]

BASE: dict[str, Any] = {
    "seed": 3,
    "sensors": {"model": "kinect_v2", "count": 2, "layout": {"kind": "ring", "radius_m": 2.5, "height_m": 1.7}},
    "subject": {"betas": [0.1, 0.2]},
    "captures": {"takes": [{"name": "t1", "duration_s": 1.0, "motions": [{"name": "squat"}]}]},
}


def _with(path: str, value: Any) -> dict[str, Any]:
    d = copy.deepcopy(BASE)
    keys = path.split(".")
    cur: Any = d
    for k in keys[:-1]:
        cur = cur[int(k)] if isinstance(cur, list) else cur.setdefault(k, {})
    if isinstance(cur, list):
        cur[int(keys[-1])] = value
    else:
        cur[keys[-1]] = value
    return d


def test_shipped_scenarios_parse() -> None:
    names = {p.stem for p in SCENARIOS}
    assert {"default", "sports-mix", "person-in-view-calibration", "mhad-kinect-v1", "ideal-debug"} <= names, names
    for p in SCENARIOS:
        sc = load_scenario(p)
        assert sc.takes, p
        assert sc.source == p.resolve()
    default = load_scenario(SCENARIOS[[p.stem for p in SCENARIOS].index("default")])
    assert default.sensors.count == 4 and default.sensors.model == "kinect_v2"
    assert [t.duration_s for t in default.takes] == [5.0]


def test_minimal_scenario_defaults() -> None:
    sc = parse_scenario(BASE)
    assert isinstance(sc.sensors.layout, RingLayout)
    assert sc.sensors.layout.radius_m == 2.5
    assert sc.sensors.clock.fps == 30.0
    assert sc.calibration.person_in_view is False
    assert sc.takes[0].motions[0].name == "squat"
    assert sc.take("t1").duration_s == 1.0


@pytest.mark.parametrize(
    ("path", "value", "field", "expect"),
    [
        ("sensors.layout.radius_m", -2, "sensors.layout.radius_m", "expected a positive number, got -2"),
        ("sensors.model", "kinect_v3", "sensors.model", "expected one of kinect_v2, kinect_v1, ideal"),
        ("sensors.count", 0, "sensors.count", "integer in [1, 32]"),
        ("sensors.count", 2.5, "sensors.count", "integer"),
        ("sensors.clock.drop_rate", 0.9, "sensors.clock.drop_rate", "number in [0, 0.5]"),
        ("sensors.clock.offset_s", [3, 1], "sensors.clock.offset_s", "low <= high"),
        ("sensors.layout.radus_m", 2.0, "sensors.layout.radus_m", "unknown key"),
        ("sensors.layout.jitter.angle_deg", "5", "sensors.layout.jitter.angle_deg", "got '5'"),
        ("captures.takes.0.duration_s", -1, "captures.takes[0].duration_s", "positive number"),
        ("captures.takes.0.name", "bad name!", "captures.takes[0].name", "letters, digits"),
        ("subject.phenotype", {"height": 1.5}, "subject.betas", "either betas or phenotype"),
        ("subject.clothing.shrt", 0.01, "subject.clothing.shrt", "unknown key"),
        ("captures.calibration.person_in_view", "yes", "captures.calibration.person_in_view", "true or false"),
        ("captures.takes", [], "captures.takes", "non-empty list"),
        ("marker_grid", {"spacing_m": 0.5, "rows": 1}, "marker_grid", "at least 2 rows"),
        ("seeed", 1, "seeed", "unknown key"),
        (
            "captures.takes.0.motions",
            [{"name": "squat", "params": {"depht": 0.5}}],
            "captures.takes[0].motions[0].params.depht",
            "motion 'squat' has no such parameter",
        ),
        ("captures.takes.0.motions", ["moonwalk"], "captures.takes[0].motions[0].name", "unknown motion 'moonwalk'"),
        ("captures.init.pose", "x_pose", "captures.init.pose", "expected one of a_pose, t_pose"),
    ],
)
def test_bad_fields_name_the_path(path: str, value: Any, field: str, expect: str) -> None:
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(_with(path, value))
    assert ei.value.path == field, str(ei.value)
    assert str(ei.value).startswith(field + ":"), str(ei.value)
    assert expect in str(ei.value), str(ei.value)


def test_phenotype_values_validated() -> None:
    d = copy.deepcopy(BASE)
    del d["subject"]["betas"]
    d["subject"]["phenotype"] = {"height": 1.5}
    with pytest.raises(ScenarioError, match=r"subject\.phenotype\.height: expected a number in \[0, 1\], got 1.5"):
        parse_scenario(d)
    d["subject"]["phenotype"] = {"heigth": 0.5}
    with pytest.raises(ScenarioError, match=r"subject\.phenotype\.heigth: unknown key"):
        parse_scenario(d)


def test_take_needs_motions_or_bvh_and_durations() -> None:
    d = _with("captures.takes", [{"name": "a", "duration_s": 2.0}])
    with pytest.raises(ScenarioError, match=r"captures\.takes\[0\]\.motions: give either motions"):
        parse_scenario(d)
    d = _with("captures.takes", [{"name": "a", "duration_s": 2.0, "motions": [{"name": "squat"}, "kick"]}])
    with pytest.raises(ScenarioError, match=r"captures\.takes\[0\]\.motions\[0\]\.duration_s: is required"):
        parse_scenario(d)
    d = _with(
        "captures.takes",
        [{"name": "a", "duration_s": 1.0, "motions": ["squat"]}, {"name": "a", "duration_s": 1.0, "motions": ["kick"]}],
    )
    with pytest.raises(ScenarioError, match=r"captures\.takes\[1\]\.name: take names must be unique"):
        parse_scenario(d)


def test_explicit_layout_checks_count_and_rigidity() -> None:
    eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 1.5], [0, 0, 0, 1.0]]
    d = _with("sensors.layout", {"kind": "explicit", "T_world_camera": [eye, eye]})
    sc = parse_scenario(d)
    assert isinstance(sc.sensors.layout, ExplicitLayout)
    assert sc.sensors.layout.matrices().shape == (2, 4, 4)
    d = _with("sensors.layout", {"kind": "explicit", "T_world_camera": [eye]})
    with pytest.raises(ScenarioError, match=r"sensors\.layout\.T_world_camera: expected a list of 2"):
        parse_scenario(d)
    bad = copy.deepcopy(eye)
    bad[0][0] = 2.0
    d = _with("sensors.layout", {"kind": "explicit", "T_world_camera": [eye, bad]})
    with pytest.raises(ScenarioError, match=r"sensors\.layout\.T_world_camera\[1\]: expected a rigid"):
        parse_scenario(d)


def test_load_scenario_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read scenario file"):
        load_scenario(tmp_path / "missing.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("seed: [1,\n", encoding="utf-8")
    with pytest.raises(ScenarioError, match="not valid YAML"):
        load_scenario(p)
    p.write_text(yaml.safe_dump(_with("sensors.layout.height_m", 0)), encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"^sensors\.layout\.height_m: expected a positive number, got 0$"):
        load_scenario(p)
    b = _with("captures.takes", [{"name": "b", "duration_s": 1.0, "bvh": {"file": "walk.bvh"}}])
    p.write_text(yaml.safe_dump(b), encoding="utf-8")
    bvh = load_scenario(p).takes[0].bvh
    assert bvh is not None and bvh.file == tmp_path / "walk.bvh"


def test_bundled_scenarios_load_by_name() -> None:
    sc = load_scenario("default")
    assert sc.source == scenario_path("default").resolve() and sc.sensors.count == 4
    with pytest.raises(ScenarioError, match=r"'studio-9' is neither a file nor a bundled name \(bundled scenarios: "):
        load_scenario("studio-9")


def test_marker_grid_by_bundled_name_or_file(tmp_path: Path) -> None:
    assert parse_scenario({**BASE, "marker_grid": "large-9x9"}).marker_grid.rows == 9
    (tmp_path / "mine.yaml").write_text("spacing_m: 0.3\nrows: 5\ncols: 4\n", encoding="utf-8")
    g = parse_scenario({**BASE, "marker_grid": "mine.yaml"}, base_dir=tmp_path).marker_grid
    assert (g.spacing_m, g.rows, g.cols) == (0.3, 5, 4)
    with pytest.raises(ScenarioError, match=r"^marker_grid: grid layout 'huge' is neither a file nor a bundled name"):
        parse_scenario({**BASE, "marker_grid": "huge"})
    with pytest.raises(ScenarioError, match=r"^marker_grid: grid layout file .*absent\.yaml not found"):
        parse_scenario({**BASE, "marker_grid": "absent.yaml"}, base_dir=tmp_path)
