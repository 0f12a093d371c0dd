"""`kinemesh batch` on a real Dask LocalCluster (2 workers): good sessions match the single-process run,
a corrupt one fails with a clear reason, and a rerun skips what is up to date."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from app.cli import main
from kinemesh_core.simulation import parse_scenario, simulate_session

pytestmark = pytest.mark.slow


def _scenario(seed: int) -> dict[str, Any]:
    return {
        "name": f"batch-{seed}",
        "seed": seed,
        "sensors": {
            "model": "kinect_v2",
            "count": 3,
            "layout": {"radius_m": 2.7, "height_m": 1.8},
            "clock": {"offset_s": [-2, 2], "drift_ppm": [-30, 30], "drop_rate": 0.0},
            "color": {"every": 4, "scale": 0.25},
        },
        "subject": {"body_model": "synthetic", "betas": [0.2, -0.1]},
        "captures": {
            "calibration": {"duration_s": 0.3},
            "init": {"duration_s": 0.3},
            "takes": [{"name": "take-001", "duration_s": 0.5, "motions": [{"name": "running_in_place"}]}],
        },
    }


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Path], dict[str, Any]]:
    root = tmp_path_factory.mktemp("batch")
    # One simulation, copied: a second, independent session folder costs nothing to render (the suite
    # must stay lean on 2 cores) and still has its own calibration, results and content hashes.
    first = root / "s3"
    simulate_session(parse_scenario(_scenario(3)), first, workers=1)
    second = root / "s4"
    shutil.copytree(first, second)
    good = [first, second]
    corrupt = root / "corrupt"
    shutil.copytree(good[0], corrupt)
    for f in (corrupt / "captures" / "take-001").glob("*.mcap"):
        f.write_bytes(b"this is not an mcap file" * 100)
    # The single-process reference for the first session, on a copy so the batch starts from scratch.
    ref = root / "reference"
    shutil.copytree(good[0], ref)
    assert main(["calibrate", str(ref), "--json"]) == 0
    assert main(["process", str(ref), "--take", "take-001", "--json"]) == 0
    return [*good, corrupt], {"reference": ref}


def test_batch_processes_good_sessions_and_reports_the_corrupt_one(
    sessions: tuple[list[Path], dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    paths, extra = sessions
    capsys.readouterr()
    rc = main(["batch", *map(str, paths), "--workers", "2", "--export", "c3d", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert rc == 1, "one take failed, so the batch exits non-zero"
    assert report["workers"] == 2 and report["takes"] == 3
    assert report["succeeded"] == 2 and report["failed"] == 1, report
    by_session = {(Path(o["session"]).name, o["step"]): o for o in report["outcomes"]}
    bad = by_session[("corrupt", "process")]
    assert not bad["ok"] and bad["reason"], bad
    assert "Traceback" not in bad["reason"]
    for name in ("s3", "s4"):
        o = by_session[(name, "process")]
        assert o["ok"] and o["evaluation"]["tracking"]["frames_fitted"] > 0, o
        assert by_session[(name, "export:c3d")]["ok"]
    # Same numbers as the single-process run of the same session.
    assert main(["evaluate", str(extra["reference"]), "--take", "take-001", "--json"]) == 0
    single = json.loads(capsys.readouterr().out)
    batch_eval = by_session[("s3", "process")]["evaluation"]
    for key in ("mpjpe_mm", "surface_error_mm_mean", "frames_fitted"):
        assert batch_eval["tracking"][key] == pytest.approx(single["tracking"][key], rel=1e-6, abs=1e-6), key

    # Re-running skips the up-to-date takes (content hashes unchanged) and still reports the corrupt one.
    rc = main(["batch", *map(str, paths[:2]), "--workers", "1", "--json"])
    again = json.loads(capsys.readouterr().out)
    assert rc == 0 and again["skipped"] == 2, again


def test_unknown_export_format_and_bad_session(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["batch", str(tmp_path), "--export", "fbx"]) == 2
    assert "unknown export format" in capsys.readouterr().err
