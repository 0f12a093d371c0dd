"""`kinemesh bench --process`: the whole `kinemesh process` of a tiny simulated session, per stage, with the
evaluation of that same run."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from app.cli import main
from kinemesh_core.simulation import parse_scenario, simulate_session

SCENARIO: dict[str, Any] = {
    "name": "bench-process-tiny",
    "seed": 3,
    "sensors": {"model": "kinect_v2", "count": 3, "layout": {"radius_m": 2.7, "height_m": 1.8}},
    "subject": {"body_model": "synthetic", "betas": [0.2, -0.1]},
    "captures": {
        "calibration": {"duration_s": 0.3},
        "init": {"duration_s": 0.3},
        "takes": [{"name": "take-001", "duration_s": 0.4, "motions": [{"name": "running_in_place"}]}],
    },
}


def test_bench_process_times_every_stage_and_evaluates_the_same_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    session = tmp_path / "s"
    simulate_session(parse_scenario(SCENARIO), session, workers=1)
    assert main(["calibrate", str(session), "--json"]) == 0
    capsys.readouterr()
    assert main(["bench", "--process", str(session), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    n = res["frames_fitted"]
    assert res["take"] == "take-001" and n >= 20, res
    stages = res["stages"]
    for name in ("check", "decode", "points", "crop", "init", "take_start", "fit", "resampling", "writing"):
        assert name in stages and stages[name]["wall_s"] >= 0.0, f"stage {name} missing: {sorted(stages)}"
    # Fitting runs once per fitted frame.
    assert stages["fit"]["count"] == n
    assert n < stages["crop"]["count"] <= 2 * n  # the window in the image, then the box on the points
    # The main thread's stages are exclusive: together they are the command's wall time, less what ran outside
    # any of them. The prefetch thread's ("... (background)") overlap them and are left out of that sum.
    main_thread = {k: v for k, v in stages.items() if not k.endswith(" (background)")}
    assert sum(s["wall_s"] for s in main_thread.values()) <= res["wall_s"] + 1e-6
    assert 0 <= res["other_wall_s"] < 0.25 * res["wall_s"], res["other_wall_s"]
    assert res["fits_per_second_whole"] == pytest.approx(n / res["wall_s"])
    assert res["cpu_ms_per_fit"] > 0 and len(res["load_average_before"]) == 3
    ev = res["evaluation"]
    assert 0 < ev["mpjpe_mm"] < 60, ev
    assert (session / "results" / "take-001").is_dir()


def test_bench_process_reports_a_missing_session(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["bench", "--process", str(tmp_path / "nope")])
    assert rc == 2 and "cannot open session" in capsys.readouterr().err
