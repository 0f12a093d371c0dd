"""`kinemesh calibrate` end to end on the shared simulated session (slow: runs the simulator)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from kinemesh_core.calibration import format_report, load_calibration
from kinemesh_core.calibration.session import evaluate_calibration
from tests._e2e_session import E2ESession, kinemesh


def test_calibrate_refuses_a_folder_that_is_not_a_session(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate", str(tmp_path)]) == 2
    assert "not a session folder" in capsys.readouterr().err


@pytest.mark.slow
def test_calibrate_a_simulated_session_end_to_end(e2e_session: E2ESession, tmp_path: Path) -> None:
    """The shared session was calibrated with ``kinemesh calibrate --json`` (a subprocess): good, within the bar
    against the simulator's truth; the report table and the moved-camera check on the same capture agree."""
    session, d = e2e_session.path, e2e_session.calibrated
    assert d["verdict"] == "good", d["advice"]
    assert (session / "calibration.json").is_file() and d["written_to"] == str(session / "calibration.json")
    ev = evaluate_calibration(session)
    assert ev["cameras_failed"] == []
    assert ev["rotation_error_deg_max"] <= 0.15, ev
    assert ev["translation_error_mm_max"] <= 3.0, ev
    assert ev["residual_rms_mm"] <= 3.0, ev
    table = format_report(load_calibration(session / "calibration.json"))  # what the command prints without --json
    assert "Calibration: GOOD" in table and "sensor-1" in table, table

    check = kinemesh("calibrate", str(session), "--check", "calibration", "--json")
    assert check.returncode == 0, check.stderr[-2000:]
    c = json.loads(check.stdout)
    assert c["status"] == "ok", c
    assert all(cam["rotation_change_deg"] < 0.1 for cam in c["cameras"]), c


def test_calibration_goes_on_without_a_camera_whose_recording_is_unreadable(tmp_path: Path) -> None:
    from kinemesh_core.calibration.report import load_calibration
    from kinemesh_core.calibration.session import calibrate_session
    from kinemesh_core.clock import ClockModel
    from kinemesh_core.recording import recording_path
    from tests._recording_fixtures import write_session

    epoch = 1_765_000_000_000_000_000
    write_session(tmp_path / "s", {sid: ClockModel(0.0, 0.0, epoch) for sid in ("k1", "k2", "k3")}, n_frames=5)
    recording_path(tmp_path / "s", "calibration", "k2").write_bytes(b"garbage" * 100)
    done = calibrate_session(tmp_path / "s")
    assert list(done.skipped) == ["k2"] and "cannot be read" in done.skipped["k2"], done.skipped
    by_id = {c.sensor_id: c for c in done.result.cameras}
    assert set(by_id) == {"k1", "k2", "k3"}  # the left-out camera is reported, never silently dropped
    k2 = by_id["k2"]
    assert k2.T_world_camera is None and k2.issues == ("unreadable_recording",) and "left out" in k2.advice[0]
    assert by_id["k1"].n_frames > 0 and by_id["k3"].n_frames > 0  # the others were calibrated from their frames
    assert any("camera k2 was left out" in a for a in done.result.advice)
    stored = load_calibration(done.written_to)  # the report round-trips through calibration.json
    assert "unreadable_recording" in stored.camera("k2").issues
