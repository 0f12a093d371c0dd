"""`kinemesh calibrate` end to end on a tiny simulated session (slow: runs the simulator)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main
from kinemesh_core.calibration.session import evaluate_calibration

SCENARIO = """\
name: tiny-calibration
seed: 11
sensors:
  model: kinect_v2
  count: 4
  layout: {kind: ring, radius_m: 3.0, height_m: 2.2, look_at_height_m: 0.0}
subject:
  betas: [0.0]
captures:
  calibration: {duration_s: 0.2, person_in_view: true}
  init: {duration_s: 0.1}
  takes:
    - name: t
      duration_s: 0.7
      motions: [{name: squat}]
"""


def _kinemesh(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, check=False)


def test_calibrate_refuses_a_folder_that_is_not_a_session(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate", str(tmp_path)]) == 2
    assert "not a session folder" in capsys.readouterr().err


@pytest.mark.slow
def test_calibrate_a_simulated_session_end_to_end(tmp_path: Path) -> None:
    scen = tmp_path / "tiny.yaml"
    scen.write_text(SCENARIO)
    session = tmp_path / "S"
    sim = _kinemesh("simulate", str(scen), "--out", str(session))
    assert sim.returncode == 0, sim.stderr[-2000:]

    out = _kinemesh("calibrate", str(session), "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    d = json.loads(out.stdout)
    assert d["verdict"] == "good", d["advice"]
    assert (session / "calibration.json").is_file()
    ev = evaluate_calibration(session)
    assert ev["cameras_failed"] == []
    assert ev["rotation_error_deg_max"] <= 0.15, ev
    assert ev["translation_error_mm_max"] <= 3.0, ev
    assert ev["residual_rms_mm"] <= 3.0, ev

    table = _kinemesh("calibrate", str(session))
    assert table.returncode == 0 and "Calibration: GOOD" in table.stdout and "sensor-1" in table.stdout

    check = _kinemesh("calibrate", str(session), "--check", "calibration", "--json")
    assert check.returncode == 0, check.stderr[-2000:]
    c = json.loads(check.stdout)
    assert c["status"] == "ok", c
    assert all(cam["rotation_change_deg"] < 0.1 for cam in c["cameras"]), c
