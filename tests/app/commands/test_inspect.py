"""``kinemesh inspect`` on small sessions written here."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from kinemesh_core.clock import ClockModel
from kinemesh_core.recording import recording_path
from tests._recording_fixtures import write_session

EPOCH = 1_765_000_000_000_000_000


@pytest.fixture()
def session(tmp_path: Path) -> Path:
    clocks = {"k1": ClockModel(3.2e9, 80e-6, EPOCH), "k2": ClockModel(-1.7e9, -50e-6, EPOCH)}
    write_session(tmp_path / "s", clocks, n_frames=31)
    return tmp_path / "s"


def test_inspect_json(session: Path, capsys: pytest.CaptureFixture[str]):
    assert main(["inspect", str(session), "--json"]) == 0
    out = capsys.readouterr().out
    d = json.loads(out)  # exactly one JSON object
    assert d["ok"] is True and d["problems"] == []
    assert [s["sensor_id"] for s in d["sensors"]] == ["k1", "k2"]
    assert [c["name"] for c in d["captures"]] == ["calibration", "take-001"]
    take = d["captures"][1]
    assert take["kind"] == "take"
    for e, true_offset in zip(take["sensors"], (3.2e9, -1.7e9), strict=True):
        assert e["frames"] == 31 and e["dropped_frames"] == 0
        assert e["rate_hz"] == pytest.approx(30.0, rel=0.02), e["rate_hz"]
        assert e["duration_s"] == pytest.approx(1.0, abs=0.01)
        assert abs(e["clock"]["offset_ns"] - true_offset) < 10e6  # reference times differ: drift * a few s
        assert e["complete"] and e["ok"]


def test_inspect_reports_truncation_and_verify(session: Path, capsys: pytest.CaptureFixture[str]):
    p = recording_path(session, "take-001", "k2")
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * 0.6)])
    assert main(["inspect", str(session), "--json", "--verify"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert not d["ok"]
    (msg,) = [m for m in d["problems"] if m.startswith("k2/take-001.mcap is truncated after frame")]
    assert "frames up to there are usable" in msg
    e = d["captures"][1]["sensors"][1]
    assert e["truncated"] and 0 < e["frames"] < 31
    assert main(["inspect", str(session), "--strict"]) == 1
    text = capsys.readouterr().out
    assert "truncated" in text and "take-001" in text and "k1" in text


def test_inspect_human_table_and_single_file(session: Path, capsys: pytest.CaptureFixture[str]):
    assert main(["inspect", str(session)]) == 0
    text = capsys.readouterr().out
    assert "captures (2):" in text and "no problems found" in text and "30." in text
    assert main(["inspect", str(recording_path(session, "take-001", "k1")), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["n_frames"] == 31 and d["sensor_id"] == "k1"


def test_inspect_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    assert main(["inspect", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no session.json" in err and err.count("\n") == 1
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"garbage" * 10)
    assert main(["inspect", str(bad)]) == 2
    assert "not an MCAP recording" in capsys.readouterr().err


def _flip_inside_a_chunk(p: Path) -> None:
    """Damage one byte in the middle of the file (inside a chunk's data; the summary at the end stays intact)."""
    data = bytearray(p.read_bytes())
    i = len(data) * 2 // 5
    data[i : i + 8] = bytes(b ^ 0xFF for b in data[i : i + 8])
    p.write_bytes(bytes(data))


def test_inspect_verifies_chunk_crcs_by_default_and_fast_says_it_did_not(
    session: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _flip_inside_a_chunk(recording_path(session, "take-001", "k1"))
    assert main(["inspect", str(session), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert not d["ok"] and d["check"].startswith("verified")
    assert any("k1" in m and "corrupt" in m for m in d["problems"]), d["problems"]
    assert main(["inspect", str(session)]) == 0
    text = capsys.readouterr().out
    assert "no problems found" not in text and "verified: every chunk" in text
    # --fast trusts the summaries: it misses the damage, and says that it did not look.
    assert main(["inspect", str(session), "--fast"]) == 0
    text = capsys.readouterr().out
    assert "fast check: the recordings' summaries were trusted" in text
    assert main(["inspect", str(session), "--fast", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["check"].startswith("fast")
