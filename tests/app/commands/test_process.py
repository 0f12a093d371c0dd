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


def test_process_rejects_zero_threads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["process", str(tmp_path), "--take", "t", "--threads", "0"])
    assert rc == 2 and "threads must be >= 1" in capsys.readouterr().err


def test_evaluate_without_a_result_says_what_to_do(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["evaluate", str(tmp_path), "--take", "t", "--model", "synthetic", "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and "kinemesh process" in err, err


def test_commands_are_registered() -> None:
    from app.cli import COMMANDS

    assert {"process", "evaluate", "bench"} <= set(COMMANDS)


EPOCH = 1_765_000_000_000_000_000


def _session_with_init(root: Path, sensors: tuple[str, ...]) -> Path:
    """A small session (tests._recording_fixtures) with an init capture next to its take; no calibration."""
    import numpy as np

    from kinemesh_core.clock import ClockModel
    from kinemesh_core.recording import CaptureInfo, read_manifest, recording_path, write_manifest
    from tests._recording_fixtures import synthetic_exchanges, write_recording, write_session

    clocks = {sid: ClockModel(1e9 * k, 20e-6 * k, EPOCH) for k, sid in enumerate(sensors)}
    write_session(root, clocks, n_frames=20)
    write_manifest(root, read_manifest(root).with_capture(CaptureInfo("init", "init", duration_s=0.5)))
    rng = np.random.default_rng(1)
    for k, (sid, model) in enumerate(clocks.items()):
        ex = synthetic_exchanges(model, EPOCH - 2_000_000_000, 4.0, 10.0, rng)
        write_recording(recording_path(root, "init", sid), sid, "init", 15, t0_sensor_ns=model.to_sensor(EPOCH),
                        seed=k, exchanges=ex)  # fmt: skip
    return root


@pytest.mark.parametrize("damage", ["empty", "garbage"])
def test_process_stops_at_once_with_one_line_when_too_few_recordings_are_usable(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], damage: str
) -> None:
    import json
    import time

    from kinemesh_core.recording import recording_path

    s = _session_with_init(tmp_path / "s", ("k1", "k2"))
    bad = recording_path(s, "take-001", "k2")
    bad.write_bytes(b"" if damage == "empty" else b"\x89not an mcap at all\n" * 500)
    t0 = time.monotonic()
    rc = main(["process", str(s), "--take", "take-001", "--model", "synthetic", "--json"])
    dt = time.monotonic() - t0
    out, err = capsys.readouterr()
    assert rc == 2 and dt < 10, (rc, dt)
    line = err.strip().splitlines()[-1]
    assert line.startswith("kinemesh process: only 1 of 2 sensors have usable recordings (2 needed)"), err
    assert "k2: its recording of take-001 is unreadable" in line, line
    assert "Traceback" not in err
    d = json.loads(out)  # --json: one JSON object, the error
    assert d["error"].startswith("only 1 of 2") and d["take"] == "take-001"


def test_process_leaves_out_a_damaged_sensor_when_enough_remain(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from kinemesh_core.processing import check_recordings
    from kinemesh_core.recording import open_session, recording_path

    s = _session_with_init(tmp_path / "s", ("k1", "k2", "k3"))
    recording_path(s, "take-001", "k3").write_bytes(b"")
    p = recording_path(s, "take-001", "k2")  # truncated: its readable frames are kept, with a warning
    p.write_bytes(p.read_bytes()[: p.stat().st_size * 3 // 5])
    bad = check_recordings(open_session(s), ("init", "take-001"), ("k1", "k2", "k3"))
    assert list(bad) == ["k3"] and "empty" in bad["k3"], bad
    assert any("k2" in r.getMessage() and "truncated" in r.getMessage() for r in caplog.records)
    # The command goes past the check (k3 left out with a warning) to the next stage: here, the missing calibration.
    caplog.clear()
    rc = main(["process", str(s), "--take", "take-001", "--model", "synthetic"])
    assert rc == 2
    msgs = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("sensor k3: its recording of take-001 is unreadable") and "left out" in m for m in msgs)
    assert not any(m.startswith("sensor k2:") for m in msgs), msgs


def _chunks_garbled(path: Path) -> None:
    """Overwrite the compressed records of every chunk of an MCAP file with random bytes, keeping the rest (the
    summary and the frame index attachment) intact: a file that looks complete but holds no readable frame."""
    import os

    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    spans = []
    with path.open("rb") as f:
        for rec in StreamReader(f, skip_magic=False, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                spans.append((f.tell() - len(rec.data), f.tell()))
    assert spans
    data = bytearray(path.read_bytes())
    for lo, hi in spans:
        data[lo:hi] = os.urandom(hi - lo)
    path.write_bytes(bytes(data))


def test_a_take_whose_chunks_are_garbage_behind_an_intact_summary_is_found_by_the_reading(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The take's summary check before the init trusts a complete file's frame index; reading it through (the
    full check, and the tracking's decode) finds a file whose chunks are garbage: no frame, and a warning."""
    from kinemesh_core.processing import check_recordings
    from kinemesh_core.recording import iter_frames, open_session, recording_path

    s = _session_with_init(tmp_path / "s", ("k1", "k2", "k3"))
    p = recording_path(s, "take-001", "k3")
    _chunks_garbled(p)
    session = open_session(s)
    sensors = ("k1", "k2", "k3")
    assert check_recordings(session, ("take-001",), sensors, verify=False) == {}
    full = check_recordings(session, ("take-001",), sensors)
    assert list(full) == ["k3"] and "no readable frame" in full["k3"], full
    caplog.clear()
    assert list(iter_frames(p)) == []
    assert any("k3" in r.getMessage() and r.levelname == "WARNING" for r in caplog.records), caplog.records
