"""The joint-angle accuracy bar end to end: the shared simulated session (a clothed athlete, calibrated with
``kinemesh calibrate``) processed with ``kinemesh process``; the joint angles of the fitted take against those of
the simulator's true pose (knee, hip, elbow flexion within 3 degrees RMS)."""

from __future__ import annotations

import json

import pytest

from app.cli import main
from tests._e2e_session import E2ESession

BAR_DEG = 3.0


@pytest.mark.slow
def test_flexion_angles_match_the_true_pose_within_3_degrees(
    e2e_session: E2ESession, capsys: pytest.CaptureFixture[str]
) -> None:
    out, take = e2e_session.path, e2e_session.take
    assert main(["process", str(out), "--take", take, "--json"]) == 0
    processed = json.loads(capsys.readouterr().out)
    assert processed["body_model"] == "default" and processed["init_status"] == "ok", processed
    assert processed["frames_lost"] == 0 and processed["frames_fitted"] > 100 * e2e_session.take_s, processed
    # The dress every fit wore: the 12 mm shirt, 15 mm shorts and 10 mm hair (0 on bare skin, at most 5 cm), part
    # of which the shape takes. With each camera's depth bias removed (the simulated units are biased by -5 to
    # +4 mm, most of them towards the camera, which made the body look ~2 mm thicker) its 95th percentile was
    # ~7 mm under the init's beta prior of sigma 0.5; at sigma 1 (SHAPE_PRIOR_SIGMA) the betas take more of the
    # shirt and it is ~5.5 mm (benchmarks/README.md: the beta prior's marker cost on a body near the mean).
    dress = processed["dress_mm"]
    assert dress["p50"] < 5.0 and 4.0 < dress["p95"] <= dress["max"] <= 50.0, dress
    assert main(["evaluate", str(out), "--take", take, "--json"]) == 0
    tracking = json.loads(capsys.readouterr().out)["tracking"]
    angles = tracking["joint_angles_rms_deg"]
    assert set(angles) == {f"{j}_{s}_flexion_rms_deg" for j in ("knee", "hip", "elbow") for s in "lr"}, angles
    worst = max(angles, key=angles.__getitem__)
    assert angles[worst] < BAR_DEG, f"{worst} = {angles[worst]:.2f} deg RMS (bar {BAR_DEG}); all: {angles}"
    assert tracking["mpjpe_mm"] < 25.0, tracking["mpjpe_mm"]
    # The initialization the take started from (results/<take>/init.json) against the init capture's truth.
    init = tracking["init"]
    assert init["status"] == "ok" and init["joint_error_mm_mean"] < 10.0, init
    assert init["wrong_limbs"] == [] and set(init["limb_error_mm"]) == {
        "left_arm",
        "right_arm",
        "left_leg",
        "right_leg",
    }
