"""The joint-angle accuracy bar end to end: simulate a clothed athlete, calibrate, process, and compare the joint angles
of the fitted take with those of the simulator's true pose (knee, hip, elbow flexion within 3 degrees RMS)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from app.cli import main
from kinemesh_core.resources import scenario_path

BAR_DEG = 3.0


@pytest.mark.slow
def test_flexion_angles_match_the_true_pose_within_3_degrees(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The default studio (4 Kinect v2 with their noise and clocks, a clothed subject), a shorter take: one deep
    # squat with the arms coming forward, then a counter-movement jump (knees and hips 5-105 degrees).
    scenario = yaml.safe_load(scenario_path("default").read_text(encoding="utf-8"))
    scenario["captures"]["init"]["duration_s"] = 1.2
    scenario["captures"]["takes"] = [
        {
            "name": "take-001",
            "duration_s": 4.4,
            "motions": [
                {"name": "squat", "duration_s": 1.8, "params": {"repetitions": 1, "depth": 0.8}},
                {"name": "countermovement_jump", "duration_s": 2.6},
            ],
        }
    ]
    path = tmp_path / "scenario.yaml"
    path.write_text(yaml.safe_dump(scenario), encoding="utf-8")
    out = tmp_path / "session"
    assert main(["simulate", str(path), "--out", str(out), "--json"]) == 0
    capsys.readouterr()
    assert main(["calibrate", str(out), "--json"]) == 0
    capsys.readouterr()
    assert main(["process", str(out), "--take", "take-001", "--json"]) == 0
    processed = json.loads(capsys.readouterr().out)
    # The dress every fit wore: the 12 mm shirt, 15 mm shorts and 10 mm hair (0 on bare skin, at most 5 cm).
    dress = processed["dress_mm"]
    assert dress["p50"] < 5.0 and 8.0 < dress["p95"] <= dress["max"] <= 50.0, dress
    assert main(["evaluate", str(out), "--take", "take-001", "--json"]) == 0
    tracking = json.loads(capsys.readouterr().out)["tracking"]
    angles = tracking["joint_angles_rms_deg"]
    assert set(angles) == {f"{j}_{s}_flexion_rms_deg" for j in ("knee", "hip", "elbow") for s in "lr"}, angles
    worst = max(angles, key=angles.__getitem__)
    assert angles[worst] < BAR_DEG, f"{worst} = {angles[worst]:.2f} deg RMS (bar {BAR_DEG}); all: {angles}"
    assert tracking["mpjpe_mm"] < 25.0, tracking["mpjpe_mm"]
