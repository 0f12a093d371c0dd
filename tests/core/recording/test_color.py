"""Colour images with their own timestamps (``/kinemesh/color``), and the old in-frame colour slot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kinemesh_core.clock import declared_clock_model
from kinemesh_core.recording import (
    CaptureInfo,
    Frame,
    RecordingWriter,
    SensorInfo,
    SessionManifest,
    check_recording,
    iter_color,
    open_session,
    read_recording,
    recording_path,
    write_manifest,
)
from tests._recording_fixtures import tiny_intrinsics


def _session(root: Path, *, own_channel: bool) -> list[tuple[int, bytes]]:
    write_manifest(
        root, SessionManifest("s", (SensorInfo("k1", "other", tiny_intrinsics()),), (CaptureInfo("t", "take"),))
    )
    clock = declared_clock_model(1_000_000_000, 30.0)
    colors = [(1_000_000_000 + 5_000_000 + k * 33_000_000, b"\xff\xd8jpeg%d" % k) for k in range(6)]
    with RecordingWriter(recording_path(root, "t", "k1"), sensor_id="k1", capture="t") as w:
        w.write_clock_model(clock)
        for k in range(6):
            t = 1_000_000_000 + k * 33_000_000
            slot = None if own_channel else colors[k][1]
            w.write_frame(Frame("k1", "t", k, t, np.full((48, 64), 1000 + k, np.uint16), color_jpeg=slot))
            if own_channel:
                w.write_color(*colors[k])
    return colors if own_channel else [(1_000_000_000 + k * 33_000_000, colors[k][1]) for k in range(6)]


@pytest.mark.parametrize("own_channel", [True, False])
def test_color_frames_keep_their_own_time(tmp_path: Path, own_channel: bool) -> None:
    want = _session(tmp_path, own_channel=own_channel)
    s = open_session(tmp_path)
    got = list(s.color_frames("t", "k1"))
    assert [(c.t_sensor_ns, c.jpeg) for c in got] == want
    model = s.clock_model("t", "k1")
    assert [c.t_master_ns for c in got] == [model.to_master(t) for t, _ in want]
    rec = read_recording(recording_path(tmp_path, "t", "k1"))
    assert len(rec.frames) == 6 and check_recording(recording_path(tmp_path, "t", "k1")).ok
    if own_channel:
        assert list(iter_color(recording_path(tmp_path, "t", "k1"))) == want
        assert all(f.color_jpeg is None for f in rec.frames)


def test_write_color_refuses_time_going_backwards(tmp_path: Path) -> None:
    with RecordingWriter(tmp_path / "a.mcap", sensor_id="k1", capture="t") as w:
        w.write_color(100, b"\xff\xd8a")
        with pytest.raises(ValueError, match="backwards"):
            w.write_color(99, b"\xff\xd8b")
        with pytest.raises(ValueError, match="non-empty"):
            w.write_color(200, b"")
        assert w.colors_written == 1
