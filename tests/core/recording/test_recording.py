"""Recording format: bit-exact round trip, damaged files, manifest validation, merged master-time iteration."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kinemesh_core.clock import ClockExchange, ClockModel
from kinemesh_core.recording import (
    CaptureInfo,
    Frame,
    RecordingError,
    RecordingWriter,
    SensorInfo,
    SessionManifest,
    check_recording,
    iter_frames,
    open_session,
    read_clock_exchanges,
    read_frame_index,
    read_manifest,
    read_recording,
    recording_path,
    write_manifest,
)
from tests._paths import ROOT
from tests._recording_fixtures import (
    PERIOD_NS,
    make_frame,
    synthetic_exchanges,
    tiny_intrinsics,
    write_recording,
    write_session,
)

EPOCH = 1_765_000_000_000_000_000


@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_round_trip_is_bit_exact(tmp_path: Path, compression: str):
    truth = ClockModel(2.5e9, 40e-6, EPOCH)
    ex = synthetic_exchanges(truth, EPOCH - 10**9, 3.0, 10.0, np.random.default_rng(0))
    p = tmp_path / "k1.mcap"
    frames = write_recording(
        p, "k1", "take-001", 40, t0_sensor_ns=EPOCH, drop=(7, 8, 20), exchanges=ex, compression=compression
    )
    got = list(iter_frames(p))
    assert len(got) == len(frames) == 37
    for a, b in zip(frames, got, strict=True):
        assert a.same_content(b), f"frame {a.frame_index} differs after the round trip"
        assert b.depth_mm.dtype == np.uint16 and b.depth_mm.shape == (24, 32)
    assert sum(f.ir is None for f in got) > 0 and sum(f.color_jpeg is None for f in got) > 0
    assert read_clock_exchanges(p) == tuple(ex)
    contents = read_recording(p)
    assert len(contents.frames) == 37 and contents.clock_exchanges == tuple(ex)
    assert (
        contents.report.ok
        and contents.report.verified
        and contents.report.n_frames_with_ir == sum(f.ir is not None for f in frames)
    )
    for verify in (True, False):
        r = check_recording(p, verify=verify, sha256=True)
        assert r.ok, r.problems
        assert r.complete and not r.truncated and r.verified == verify
        assert r.sensor_id == "k1" and r.capture == "take-001" and r.compression == compression
        assert r.n_frames == 37 and r.dropped_frames == 3
        assert [(g.after_index, g.missing) for g in r.gaps] == [(6, 2), (19, 1)]
        assert r.n_clock_exchanges == len(ex)
        assert r.rate_hz == pytest.approx(36 / ((frames[-1].t_sensor_ns - frames[0].t_sensor_ns) / 1e9))
        assert r.sha256 is not None and len(r.sha256) == 64
    idx = read_frame_index(p)
    assert idx.tolist() == [[f.frame_index, f.t_sensor_ns] for f in frames]


def test_writer_validates(tmp_path: Path):
    rng = np.random.default_rng(0)
    p = tmp_path / "a.mcap"
    with RecordingWriter(p, sensor_id="k1", capture="init") as w:
        w.write_frame(make_frame("k1", "init", 5, 1000, rng))
        with pytest.raises(ValueError, match="frame_index must increase"):
            w.write_frame(make_frame("k1", "init", 5, 2000, rng))
        with pytest.raises(ValueError, match="backwards"):
            w.write_frame(make_frame("k1", "init", 6, 999, rng))
        with pytest.raises(ValueError, match="this writer records k1/init"):
            w.write_frame(make_frame("k2", "init", 7, 3000, rng))
        with pytest.raises(ValueError, match="ClockExchange"):
            w.write_clock_exchange((1, 2, 3, 4))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="already closed"):
        w.write_frame(make_frame("k1", "init", 9, 5000, rng))
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        RecordingWriter(p, sensor_id="k1", capture="init")
    with pytest.raises(ValueError, match="sensor_id"):
        RecordingWriter(tmp_path / "b.mcap", sensor_id="k 1/x", capture="init")
    with pytest.raises(ValueError, match="compression"):
        RecordingWriter(tmp_path / "c.mcap", sensor_id="k1", capture="init", compression="gzip")  # type: ignore[arg-type]
    assert check_recording(p).n_frames == 1


def test_frame_validation():
    d = np.zeros((4, 5), np.uint16)
    with pytest.raises(ValueError, match="uint16"):
        Frame("k1", "take-001", 0, 0, d.astype(np.float32))
    with pytest.raises(ValueError, match="ir must be a 2-D uint16"):
        Frame("k1", "take-001", 0, 0, d, ir=np.zeros(5, np.uint16))
    with pytest.raises(ValueError, match="t_sensor_ns must be >= 0"):
        Frame("k1", "take-001", 0, -1, d)
    with pytest.raises(ValueError, match="color_jpeg"):
        Frame("k1", "take-001", 0, 0, d, color_jpeg="jpeg")  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Frame], bytes]:
    p = tmp_path_factory.mktemp("rec") / "k2.mcap"
    frames = write_recording(p, "k2", "take-001", 60, t0_sensor_ns=EPOCH, chunk_max_s=0.2)
    return p, frames, p.read_bytes()


@pytest.mark.parametrize("cut", [0.97, 0.75, 0.5, 0.31, 0.1])
def test_truncated_file_is_read_up_to_the_damage(tmp_path: Path, recorded, cut: float):
    _, frames, data = recorded
    q = tmp_path / "cut.mcap"
    n_bytes = int(len(data) * cut)
    q.write_bytes(data[:n_bytes])
    got = list(iter_frames(q))
    # chunks hold 0.2 s = ~6 frames: everything before the damaged chunk must come back
    assert len(got) >= int(len(frames) * cut) - 14, f"only {len(got)} of {len(frames)} frames at {cut:.0%}"
    assert len(got) < len(frames)
    for a, b in zip(frames, got, strict=False):
        assert a.same_content(b)
    r = check_recording(q)
    assert r.error is None and r.truncated and not r.complete and not r.ok
    assert r.n_frames == len(got)
    assert any("truncated" in p for p in r.problems), r.problems
    assert any(f"frames up to frame {got[-1].frame_index}" in p for p in r.problems) if got else True
    contents = read_recording(q)
    assert len(contents.frames) == len(got) and contents.report.truncated
    # the fast path notices the missing footer and scans instead
    assert check_recording(q, verify=False).n_frames == len(got)
    with pytest.raises(RecordingError, match="truncated"):
        list(iter_frames(q, strict=True))


def test_file_cut_inside_summary_keeps_every_frame(tmp_path: Path, recorded):
    _, frames, data = recorded
    q = tmp_path / "cut.mcap"
    q.write_bytes(data[:-40])  # footer and the end of the summary are gone
    assert len(list(iter_frames(q))) == len(frames)
    r = check_recording(q)
    assert r.truncated and r.n_frames == len(frames)
    assert any("all frames are intact" in p for p in r.problems), r.problems


def test_every_byte_offset_in_the_head_is_handled(tmp_path: Path, recorded):
    """No cut position crashes the reader: each gives a report (frames or a clear problem)."""
    data = recorded[2]
    q = tmp_path / "cut.mcap"
    for n in [1, 4, 7, 8, 9, 12, 16, 30, 60, 100, 200, 400, 700, 1000, 2000]:
        q.write_bytes(data[:n])
        r = check_recording(q)
        assert r.error is None and r.truncated and r.n_frames == 0 and r.problems, (n, r)


def test_corrupt_chunk_is_skipped_and_reported(tmp_path: Path, recorded):
    _, frames, data = recorded
    buf = bytearray(data)
    mid = len(buf) // 2
    buf[mid : mid + 64] = bytes(64)  # zero 64 bytes inside a chunk's compressed data
    q = tmp_path / "corrupt.mcap"
    q.write_bytes(bytes(buf))
    got = list(iter_frames(q))
    r = check_recording(q)
    assert r.corrupt_chunks == 1, r.problems
    assert 0 < len(got) < len(frames) and len(got) >= len(frames) - 8, len(got)
    assert any("corrupt chunk" in p for p in r.problems)
    good = {f.frame_index: f for f in frames}
    assert all(good[f.frame_index].same_content(f) for f in got)
    assert got[-1].frame_index == frames[-1].frame_index  # reading resumed after the bad chunk


def test_garbage_and_missing_files_give_clear_errors(tmp_path: Path):
    g = tmp_path / "garbage.mcap"
    g.write_bytes(b"this is not a recording\n" * 50)
    with pytest.raises(RecordingError, match="not an MCAP recording"):
        list(iter_frames(g))
    assert "not an MCAP recording" in (check_recording(g).error or "")
    with pytest.raises(RecordingError, match="does not exist"):
        list(iter_frames(tmp_path / "missing.mcap"))
    assert "does not exist" in (check_recording(tmp_path / "missing.mcap").error or "")
    e = tmp_path / "empty.mcap"
    e.write_bytes(b"")
    assert "empty" in (check_recording(e).error or "")
    # an MCAP file from another tool
    from mcap.writer import Writer

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        w.finish()
    with pytest.raises(RecordingError, match="not a kinemesh recording"):
        list(iter_frames(other))


def test_kill_minus_nine_loses_at_most_the_open_chunk(tmp_path: Path):
    """A writer process killed without closing leaves a readable file of every flushed chunk."""
    import subprocess

    p = tmp_path / "killed.mcap"
    code = f"""
import os, numpy as np
from kinemesh_core.recording import RecordingWriter
from tests._recording_fixtures import make_frame
rng = np.random.default_rng(0)
w = RecordingWriter({str(p)!r}, sensor_id="k3", capture="take-002", chunk_max_s=0.5)
for i in range(50):
    w.write_frame(make_frame("k3", "take-002", i, 10**9 + i * {PERIOD_NS}, rng))
os._exit(9)  # like kill -9: no close, no atexit, no flush of Python buffers
"""
    subprocess.run([sys.executable, "-c", code], check=False, cwd=ROOT)
    got = list(iter_frames(p))
    # a chunk closes once it spans 0.5 s (17 frames at 30 Hz): the kill loses at most that open chunk
    lost_s = (50 - len(got)) * PERIOD_NS / 1e9
    assert lost_s <= 0.5 + PERIOD_NS / 1e9, f"{len(got)} of 50 frames survived ({lost_s:.3f} s lost)"
    assert [f.frame_index for f in got] == list(range(len(got)))
    r = check_recording(p)
    assert r.truncated and not r.complete and r.n_frames == len(got)


# -- manifest -------------------------------------------------------------------------------------------------


def _manifest() -> SessionManifest:
    sensors = tuple(
        SensorInfo(sensor_id=s, model="kinect_v2", depth=tiny_intrinsics(), serial=f"00{i}")
        for i, s in enumerate("abc")
    )
    return SessionManifest(
        "s1", sensors, (CaptureInfo("calibration", "calibration"), CaptureInfo("take-001", "take", sensors=("a", "b")))
    )


def test_manifest_round_trip(tmp_path: Path):
    m = _manifest()
    write_manifest(tmp_path, m)
    back = read_manifest(tmp_path)
    assert back == m
    assert back.capture_sensors("take-001") == ("a", "b")
    assert back.capture_sensors("calibration") == ("a", "b", "c")
    assert not list(tmp_path.glob(".session.*")), "temporary file left behind"
    m2 = m.with_capture(CaptureInfo("take-002", "take"))
    write_manifest(tmp_path, m2)
    assert [c.name for c in read_manifest(tmp_path).captures] == ["calibration", "take-001", "take-002"]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("session_id"), "missing the field 'session_id'"),
        (lambda d: d.update(format_version=99), "format_version"),
        (lambda d: d.update(format="other"), "field 'format'"),
        (lambda d: d["rig"]["sensors"][0].pop("depth_intrinsics"), "missing the field 'depth_intrinsics'"),
        (lambda d: d["rig"]["sensors"][0]["depth_intrinsics"].pop("fx"), "'fx'"),
        (lambda d: d["rig"]["sensors"][1].update(model="kinect_v9"), "model must be one of"),
        (lambda d: d["rig"]["sensors"][1].update(sensor_id="a"), "duplicate sensor ids"),
        (lambda d: d["rig"]["sensors"][0].update(T_depth_color=[[1, 0], [0, 1]]), "T_depth_color"),
        (lambda d: d["captures"][0].update(kind="warmup"), "kind must be one of"),
        (lambda d: d["captures"][1].update(sensors=["z"]), "unknown sensors"),
        (lambda d: d["captures"][1].pop("name"), "captures\\[1\\]: missing the field 'name'"),
        (lambda d: d["rig"].update(marker_grid={"rows": 1}), "marker_grid"),
        (lambda d: d.update(rig=[]), "rig"),
    ],
)
def test_manifest_errors_name_the_field(tmp_path: Path, edit, message: str):
    write_manifest(tmp_path, _manifest())
    f = tmp_path / "session.json"
    d = json.loads(f.read_text())
    edit(d)
    f.write_text(json.dumps(d))
    with pytest.raises(RecordingError, match=message):
        read_manifest(tmp_path)


def test_manifest_file_errors(tmp_path: Path):
    with pytest.raises(RecordingError, match="does not exist"):
        read_manifest(tmp_path / "nope")
    with pytest.raises(RecordingError, match=r"no session\.json"):
        read_manifest(tmp_path)
    (tmp_path / "session.json").write_text('{"format": "kinemesh-session",')
    with pytest.raises(RecordingError, match="not valid JSON \\(line 1"):
        read_manifest(tmp_path)


# -- session ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, ClockModel]]:
    root = tmp_path_factory.mktemp("session")
    clocks = {
        "k1": ClockModel(3.2e9, 80e-6, EPOCH),
        "k2": ClockModel(-1.7e9, -95e-6, EPOCH + 5 * 10**9),
        "k3": ClockModel(42.0e9, 10e-6, EPOCH - 10**12),
    }
    write_session(root, clocks, n_frames=45)
    return root, clocks


def test_session_clock_models_match_truth(session_dir):
    root, clocks = session_dir
    s = open_session(root)
    assert [c.name for c in s.captures()] == ["calibration", "take-001"]
    assert [c.name for c in s.captures("take")] == ["take-001"]
    assert s.sensors("take-001") == ("k1", "k2", "k3")
    for sid, truth in clocks.items():
        m = s.clock_model("take-001", sid)
        t_sensor = np.array([f.t_sensor_ns for f in iter_frames(s.recording_path("take-001", sid))], np.int64)
        err = np.abs(m.to_master(t_sensor) - truth.to_master(t_sensor)).max()
        assert err < 300_000, f"{sid}: master-time error {err / 1e6:.3f} ms"


def test_session_frames_merge_in_master_time_order_lazily(session_dir, monkeypatch):
    root, clocks = session_dir
    s = open_session(root)
    merged = list(s.frames("take-001"))
    assert len(merged) == 3 * 45
    t = [f.t_master_ns for f in merged]
    assert t == sorted(t), "frames are not in master-time order"
    assert {f.sensor_id for f in merged[:6]} == {"k1", "k2", "k3"}, "sensors are not interleaved"
    for f in merged:
        assert f.t_master_ns == s.clock_model("take-001", f.sensor_id).to_master(f.t_sensor_ns)
    # per sensor, the frames stay in their own order
    for sid in clocks:
        assert [f.frame_index for f in merged if f.sensor_id == sid] == list(range(45))
    lo, hi = t[20], t[80]
    window = list(s.frames("take-001", start_master_ns=lo, end_master_ns=hi))
    assert [f.t_master_ns for f in window] == [x for x in t if lo <= x <= hi]
    only = list(s.frames("take-001", sensors=["k2"]))
    assert [f.frame_index for f in only] == list(range(45))

    # lazy: taking the first frames decodes only the first chunk of each file
    import kinemesh_core.recording._reader as reader

    decoded = 0
    real = reader._frame_from

    def counting(*a, **k):
        nonlocal decoded
        decoded += 1
        return real(*a, **k)

    monkeypatch.setattr(reader, "_frame_from", counting)
    it = s.frames("take-001")
    first = [next(it) for _ in range(3)]
    assert len(first) == 3 and decoded <= 3 * 9, f"{decoded} frames decoded to yield 3"
    with pytest.raises(RecordingError, match="did not record"):
        list(s.frames("take-001", sensors=["k9"]))


def test_session_report_describes_truncation(tmp_path: Path):
    clocks = {"k1": ClockModel(1e9, 0.0, EPOCH), "k2": ClockModel(2e9, 0.0, EPOCH)}
    write_session(tmp_path, clocks, n_frames=60)
    p = recording_path(tmp_path, "take-001", "k2")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    s = open_session(tmp_path)
    rep = s.report()
    assert not rep.ok
    msg = [m for m in rep.problems if m.startswith("k2/take-001.mcap is truncated after frame")]
    assert msg, rep.problems
    assert "of 2.0 s); frames up to there are usable" in msg[0], msg[0]
    assert rep.entry("take-001", "k1").recording.ok  # type: ignore[union-attr]
    merged = list(s.frames("take-001"))
    assert len([f for f in merged if f.sensor_id == "k1"]) == 60
    assert 15 < len([f for f in merged if f.sensor_id == "k2"]) < 60
    recording_path(tmp_path, "calibration", "k1").unlink()
    rep2 = s.report()
    assert any("calibration.mcap: the recording" in m and "missing" in m for m in rep2.problems), rep2.problems
    json.dumps(rep2.to_dict())


def test_clock_model_without_exchanges_is_a_clear_error(tmp_path: Path):
    write_manifest(tmp_path, _manifest())
    write_recording(recording_path(tmp_path, "take-001", "a"), "a", "take-001", 5, t0_sensor_ns=10**9)
    s = open_session(tmp_path)
    with pytest.raises(RecordingError, match="cannot map its frames to master time"):
        s.clock_model("take-001", "a")
    # a model stored by the writer is the fallback
    p = recording_path(tmp_path, "take-001", "b")
    with RecordingWriter(p, sensor_id="b", capture="take-001") as w:
        w.write_frame(make_frame("b", "take-001", 0, 10**9, np.random.default_rng(0)))
        w.write_clock_model(ClockModel(5e8, 1e-6, 10**9))
        w.write_clock_exchange(ClockExchange(0, 5 * 10**8, 5 * 10**8 + 10, 100))
    assert s.clock_model("take-001", "b").offset_ns == 5e8


def test_files_are_standard_mcap(tmp_path: Path):
    """The official mcap reader (seeking and streaming) reads our files: summary, indexes, messages, attachments."""
    from mcap.reader import NonSeekingReader, make_reader

    truth = ClockModel(1e9, 0.0, EPOCH)
    ex = synthetic_exchanges(truth, EPOCH, 1.0, 10.0, np.random.default_rng(0))
    p = tmp_path / "k1.mcap"
    frames = write_recording(p, "k1", "take-001", 20, t0_sensor_ns=EPOCH, exchanges=ex, compression="zstd")
    with open(p, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        summary = r.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(frames) + len(ex)
        assert len(summary.chunk_indexes) >= 3
        assert {c.topic for c in summary.channels.values()} >= {"/kinemesh/frames", "/kinemesh/clock/exchange"}
        msgs = [(ch.topic, m.log_time, m.data) for _s, ch, m in r.iter_messages(topics=["/kinemesh/frames"])]
        assert [t for _, t, _ in msgs] == [fr.t_sensor_ns for fr in frames]
        assert {a.name for a in r.iter_attachments()} == {"kinemesh.frame_index.i64", "kinemesh.clock_exchanges.i64"}
        assert [m.name for m in r.iter_metadata()] == ["kinemesh.recording"]
    with open(p, "rb") as f:
        n = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert n == len(frames) + len(ex)


@settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_corruption_never_crashes_nor_returns_wrong_frames(recorded, tmp_path_factory, data):
    """Flipped bytes anywhere: the reader returns a report or a RecordingError, and only frames that are intact."""
    _, frames, raw = recorded
    buf = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(buf) - 1))
        buf[pos] ^= data.draw(st.integers(1, 255))
    q = tmp_path_factory.mktemp("fuzz") / "fuzz.mcap"
    q.write_bytes(bytes(buf))
    report = check_recording(q)
    assert report.error is None or isinstance(report.error, str)
    check_recording(q, verify=False)
    by_index = {f.frame_index: f for f in frames}
    try:
        got = list(iter_frames(q))
    except RecordingError:
        return
    for f in got:
        orig = by_index.get(f.frame_index)
        assert orig is not None, f"frame index {f.frame_index} was never written"
        assert f.t_sensor_ns == orig.t_sensor_ns and np.array_equal(f.depth_mm, orig.depth_mm)


@given(
    h=st.integers(1, 40),
    w=st.integers(1, 40),
    with_ir=st.booleans(),
    jpeg=st.one_of(st.none(), st.binary(max_size=64)),
    fi=st.integers(0, 2**63 - 1),
    t=st.integers(0, 2**63 - 1),
)
def test_frame_codec_round_trip(h: int, w: int, with_ir: bool, jpeg: bytes | None, fi: int, t: int):
    from kinemesh_core.recording._format import decode_frame, encode_frame

    rng = np.random.default_rng(h * 41 + w)
    depth = rng.integers(0, 65536, (h, w), dtype=np.uint16)
    ir = rng.integers(0, 65536, (w, h), dtype=np.uint16) if with_ir else None  # IR may differ in shape
    fi2, t2, d2, ir2, jpeg2 = decode_frame(encode_frame(fi, t, depth, ir, jpeg))
    assert (fi2, t2, jpeg2) == (fi, t, jpeg)
    assert np.array_equal(d2, depth) and d2.dtype == np.uint16
    assert (ir2 is None) == (ir is None) and (ir is None or np.array_equal(ir2, ir))


def test_misplaced_recording_is_reported(tmp_path: Path):
    clocks = {"k1": ClockModel(1e9, 0.0, EPOCH), "k2": ClockModel(2e9, 0.0, EPOCH)}
    write_session(tmp_path, clocks, n_frames=10)
    a, b = recording_path(tmp_path, "take-001", "k1"), recording_path(tmp_path, "take-001", "k2")
    data_a = a.read_bytes()
    a.write_bytes(b.read_bytes())  # k2's file copied over k1's
    s = open_session(tmp_path)
    assert any("k1/take-001.mcap: the file holds sensor 'k2'" in p for p in s.report().problems)
    with pytest.raises(RecordingError, match="misplaced"):
        list(s.frames("take-001"))
    a.write_bytes(data_a)
    (tmp_path / "captures" / "stray").mkdir()
    assert any("captures/stray/ is not listed" in p for p in open_session(tmp_path).report().problems)


def test_recording_package_stays_light_for_the_daemon():
    """The ARM daemon imports kinemesh_core.recording: no open3d, viser, OpenCV or scipy on that path."""
    import subprocess

    code = (
        "import sys, kinemesh_core.recording, kinemesh_core.clock\n"
        "heavy = sorted(m for m in ('open3d', 'viser', 'cv2', 'scipy', 'torch') if m in sys.modules)\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"heavy modules imported: {out.stdout.strip()}"
