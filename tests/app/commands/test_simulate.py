"""``kinemesh simulate``: clear errors, refusal to overwrite, and the default scenario end to end (slow)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from app.cli import main
from kinemesh_core.resources import bundled_scenarios
from tests._e2e_session import E2ESession


def _write(tmp_path: Path, data: dict) -> Path:
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump(data), encoding="utf-8")
    return p


def test_bad_scenario_is_one_line_naming_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _write(
        tmp_path,
        {
            "sensors": {"layout": {"radius_m": -2}},
            "captures": {"takes": [{"name": "a", "duration_s": 1, "motions": ["squat"]}]},
        },
    )
    rc = main(["simulate", str(p), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.endswith("sensors.layout.radius_m: expected a positive number, got -2"), err
    assert "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_unknown_motion_and_motion_too_short(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _write(tmp_path, {"captures": {"takes": [{"name": "a", "duration_s": 1, "motions": ["moonwalk"]}]}})
    assert main(["simulate", str(p), "--out", str(tmp_path / "o1")]) == 2
    err = capsys.readouterr().err
    assert "captures.takes[0].motions[0].name: unknown motion 'moonwalk'" in err and "squat" in err, err
    short = {
        "subject": {"body_model": "synthetic"},
        "captures": {"takes": [{"name": "a", "duration_s": 1.0, "motions": ["countermovement_jump"]}]},
    }
    p = _write(tmp_path, short)
    assert main(["simulate", str(p), "--out", str(tmp_path / "o2"), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert "captures.takes[0]" in err and "countermovement_jump" in err, err
    assert not (tmp_path / "o2" / "captures").exists(), "nothing is rendered before the motions are checked"


def test_refuses_non_empty_out(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine", encoding="utf-8")
    scen = "ideal-debug"  # a bundled name
    assert main(["simulate", scen, "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["simulate", scen, "--out", str(out), "--force"]) == 2
    assert "not a session folder" in capsys.readouterr().err
    assert (out / "notes.txt").read_text(encoding="utf-8") == "mine"


def test_scenario_is_a_bundled_name_or_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """SCENARIO or --scenario, exactly one; an unknown name lists the bundled ones. Nothing renders here: each
    call stops at a non-empty --out (the scenario loads first) or at the scenario itself."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine", encoding="utf-8")
    for args in (["ideal-debug"], ["--scenario", "ideal-debug"]):
        assert main(["simulate", *args, "--out", str(out)]) == 2
        assert "not empty" in capsys.readouterr().err, args
    assert main(["simulate", "--scenario", "no-such-studio", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "'no-such-studio' is neither a file nor a bundled name" in err, err
    assert all(n in err for n in bundled_scenarios()) and "default" in bundled_scenarios(), err
    for args in ([], ["default", "--scenario", "default"]):
        assert main(["simulate", *args, "--out", str(tmp_path / "o")]) == 2
        assert "give one scenario" in capsys.readouterr().err, args
    assert main(["simulate", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "cannot read scenario file" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_default_scenario_end_to_end(e2e_session: E2ESession, capsys: pytest.CaptureFixture[str]) -> None:
    """The acceptance on the shared session (the default studio, a shorter take): 4 sensors, calibration + init +
    one take, ~30 Hz per sensor in `kinemesh inspect`, ground truth written."""
    out, summary = e2e_session.path, e2e_session.simulated
    assert int(summary["frames_rendered"]) > 0  # type: ignore[call-overload]
    coverage = summary["coverage"]
    assert isinstance(coverage, list) and len(coverage) == 4
    assert all(c["markers_in_view"] >= 12 and c["body_points_in_view"] == 1.0 for c in coverage), coverage
    assert main(["inspect", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    caps = {c["name"]: c for c in rep["captures"]}
    assert set(caps) == {"calibration", "init", e2e_session.take}, set(caps)
    assert len(rep["sensors"]) == 4
    take = caps[e2e_session.take]
    assert len(take["sensors"]) == 4
    n = round(30 * e2e_session.take_s)
    for s in take["sensors"]:
        assert s["frames"] + s["dropped_frames"] in range(n - 2, n + 2), (n, s)
        assert 29.0 < s["rate_hz"] < 31.0, s["rate_hz"]
        assert s["clock"] is not None and s["clock_error"] is None
    assert (out / "truth" / "truth.json").is_file() and (out / "truth" / f"{e2e_session.take}.npz").is_file()
