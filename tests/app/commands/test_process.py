"""`kinemesh process/evaluate/bench` argument handling and user-facing errors (one line, exit status 2)."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main


def test_process_reports_a_missing_session(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["process", str(tmp_path / "nope"), "--take", "t"])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot open session" in err, err


def test_process_rejects_a_bad_rate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["process", str(tmp_path), "--take", "t", "--rate", "500"])
    assert rc == 2 and "--rate" in capsys.readouterr().err


@pytest.mark.parametrize("hz", ["30", "-1", "45"])
def test_process_rejects_a_bad_smoothing_cutoff(tmp_path: Path, capsys: pytest.CaptureFixture[str], hz: str) -> None:
    rc = main(["process", str(tmp_path), "--take", "t", "--smooth-hz", hz])
    err = capsys.readouterr().err
    assert rc == 2 and "--smooth-hz must be 0 (off) or in (0, 30)" in err, err


def test_evaluate_without_a_result_says_what_to_do(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["evaluate", str(tmp_path), "--take", "t", "--model", "synthetic", "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and "kinemesh process" in err, err


def test_commands_are_registered() -> None:
    from app.cli import COMMANDS

    assert {"process", "evaluate", "bench"} <= set(COMMANDS)
