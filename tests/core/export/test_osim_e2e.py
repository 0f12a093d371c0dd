"""The biomechanics bar end to end on the shared simulated session (squat, then a countermovement jump),
processed with ``kinemesh process``: OpenSim's IK on the exported model fits the markers within 10 mm RMS and its
knee, hip and elbow angles agree with ``kinemesh_core.angles`` within 3 degrees RMS; the jump height from the CoM
agrees with the simulator's truth (the true body through the same segment parameters) within 1 cm."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from kinemesh_core.angles import joint_angles
from kinemesh_core.biomechanics import body_segment_parameters, centre_of_mass, detect_jump
from kinemesh_core.body_model import load_default
from kinemesh_core.results import read_result
from kinemesh_core.simulation.truth import read_truth
from tests._e2e_session import E2ESession

MARKER_RMS_MM = 10.0
ANGLE_RMS_DEG = 3.0
JUMP_CM = 1.0

# IK coordinate -> (Kinemesh angle, sign from the Kinemesh angle to the coordinate)
PAIRS = {
    **{f"knee_angle_{s}": (f"knee_{s}_flexion", 1.0) for s in "lr"},
    **{f"hip_flexion_{s}": (f"hip_{s}_flexion", 1.0) for s in "lr"},
    **{f"hip_adduction_{s}": (f"hip_{s}_abduction", -1.0) for s in "lr"},
    **{f"elbow_flex_{s}": (f"elbow_{s}_flexion", 1.0) for s in "lr"},
}


@pytest.fixture(scope="module")
def processed(e2e_session: E2ESession) -> E2ESession:
    """The shared take processed once (a result another test wrote is reused: processing is deterministic)."""
    if not (e2e_session.path / "results" / e2e_session.take / "result.json").is_file():
        assert main(["process", str(e2e_session.path), "--take", e2e_session.take]) == 0
    return e2e_session


@pytest.mark.slow
def test_opensim_ik_fits_the_markers_and_agrees_with_the_angles(processed: E2ESession, tmp_path: Path) -> None:
    import opensim as osim

    out = tmp_path / "osim"
    assert main(["export", str(processed.path), "--take", processed.take, "--format", "osim", "--out", str(out)]) == 0
    err = osim.TimeSeriesTable(str(out / f"{processed.take}_ik_marker_errors.sto"))
    rms = np.asarray(err.getDependentColumn("marker_error_RMS").to_numpy())
    assert 1000 * np.sqrt(np.mean(rms**2)) < MARKER_RMS_MM, f"marker RMS {1000 * np.sqrt(np.mean(rms**2)):.1f} mm"
    mot = osim.TimeSeriesTable(str(out / f"{processed.take}_ik.mot"))
    result = read_result(processed.path, processed.take)
    angles = joint_angles(load_default(), result.betas, result.poses)
    assert mot.getNumRows() == result.n_frames
    diffs = {}
    for coord, (name, sign) in PAIRS.items():
        ik = np.asarray(mot.getDependentColumn(coord).to_numpy())
        diffs[coord] = float(np.sqrt(np.mean((ik - sign * np.degrees(angles.column(name))) ** 2)))
    worst = max(diffs, key=diffs.__getitem__)
    assert diffs[worst] < ANGLE_RMS_DEG, f"{worst}: {diffs[worst]:.2f} deg RMS; all {diffs}"
    knee = np.asarray(mot.getDependentColumn("knee_angle_r").to_numpy())
    assert knee.max() > 60.0, "the squat and the jump bend the knees"


@pytest.mark.slow
def test_the_jump_height_matches_the_truth_within_a_centimetre(
    processed: E2ESession, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "take.json"
    assert (
        main(["export", str(processed.path), "--take", processed.take, "--format", "json", "--out", str(target)]) == 0
    )
    doc = json.loads(target.read_text())
    jump = doc["jump"]
    assert jump is not None, "the countermovement jump's flight is found"
    assert len(doc["centre_of_mass"]["position_m"]) == len(doc["time_s"])
    # The truth: the simulator's true body and pose through the same segment parameters and detection.
    truth = read_truth(processed.path)
    cap = truth.capture(processed.take)
    model = load_default()
    result = read_result(processed.path, processed.take)
    bsip = body_segment_parameters(model, truth.betas)
    t = (cap.t_master_ns - result.t_master_ns[0]) / 1e9
    true_jump = detect_jump(centre_of_mass(model, truth.betas, cap.poses, cap.transl, t, bsip))
    assert true_jump is not None and true_jump.height_m > 0.1
    err_cm = 100 * abs(jump["height_m"] - true_jump.height_m)
    assert err_cm < JUMP_CM, f"jump {jump['height_m']:.3f} m, truth {true_jump.height_m:.3f} m"
    assert abs(jump["takeoff_s"] - true_jump.takeoff_s) < 0.03
