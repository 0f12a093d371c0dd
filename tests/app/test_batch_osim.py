"""`kinemesh batch --export osim`: the format is accepted and its export task writes the OpenSim folder (run here,
without a cluster: the task is what a Dask worker runs)."""

from __future__ import annotations

from pathlib import Path

from app.batch import TaskOutcome, export_task
from app.commands.batch import EXPORTS
from tests._take_fixtures import make_processed_take


def test_the_osim_export_task_writes_the_opensim_folder(tmp_path: Path) -> None:
    d = make_processed_take(tmp_path / "s", n_frames=3)
    assert "osim" in EXPORTS
    done = export_task(TaskOutcome(str(d), "take-001", "process", True), "osim")
    assert done.ok and done.step == "export:osim", done.reason
    assert done.summary is not None and done.summary["mass_source"] == "mesh volume × densities"
    files = {Path(p).name for p in done.summary["files"]}
    assert {"take-001.osim", "take-001_ik.mot"} <= files
    assert (d / "exports" / "take-001" / "opensim" / "take-001.osim").is_file()
    failed = export_task(TaskOutcome(str(d), "take-404", "process", True), "osim")
    assert not failed.ok and "take-404" in failed.reason
