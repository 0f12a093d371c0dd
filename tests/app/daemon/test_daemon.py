"""Sensor daemon: HTTP API, auth, protocol versions, path safety, disk guards, previews, backends (loopback)."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets

from app.daemon.backends.base import BackendUnavailable
from app.daemon.clock import DaemonClock
from app.daemon.runner import RunningDaemon, start_in_thread
from app.daemon.server import parse_range
from app.daemon.settings import DaemonSettings
from app.protocol import (
    PROTOCOL_VERSION,
    SYNC_PACKET_BYTES,
    PreviewSettings,
    PreviewSubscribe,
    SyncAuthError,
    SyncKind,
    SyncPacket,
    decode_preview,
    sync_key,
)
from kinemesh_core.clock import ClockModel
from kinemesh_core.recording import check_recording, iter_frames, read_clock_models
from kinemesh_core.resources import scenario_path
from tests._daemon_fixtures import HEADERS, ROOT, TOKEN

KEY = sync_key(TOKEN)


class FakeDisk:
    """Injectable free-space function."""

    def __init__(self, free: int) -> None:
        self.free = free

    def __call__(self, path: Path) -> int:
        return self.free


@pytest.fixture
def disk() -> FakeDisk:
    return FakeDisk(10 << 30)


@pytest.fixture
def daemon(tmp_path: Path, disk: FakeDisk) -> Iterator[RunningDaemon]:
    s = DaemonSettings(
        sensor_id="cam0",
        token=TOKEN,
        data_dir=tmp_path / "data",
        port=0,
        udp_port=0,
        resolution_scale=0.125,
        min_free_bytes_start=100 << 20,
        min_free_bytes_run=50 << 20,
        clock_offset_s=1.5,
    )
    rd = start_in_thread(s, disk_free=disk)
    end = time.monotonic() + 10
    while rd.daemon.status().state.value != "idle" and time.monotonic() < end:
        time.sleep(0.02)
    yield rd
    rd.stop()


def url(rd: RunningDaemon, path: str) -> str:
    return f"http://127.0.0.1:{rd.port}/api/v1{path}"


def wait_frames(rd: RunningDaemon, n: int, timeout_s: float = 20.0) -> None:
    """Wait until the running capture has ``n`` frames (the machine is shared: time alone is not enough)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        c = rd.daemon.status().capture
        if c is not None and c.frames_written >= n:
            return
        time.sleep(0.05)
    raise AssertionError(f"the capture did not reach {n} frames in {timeout_s} s")


def record(rd: RunningDaemon, name: str, seconds: float, min_frames: int = 0) -> dict[str, object]:
    r = httpx.post(url(rd, "/captures/start"), headers=HEADERS, json={"capture": name, "t_master_ns": time.time_ns()})
    assert r.status_code == 200, r.text
    time.sleep(seconds)
    if min_frames:
        wait_frames(rd, min_frames)
    r = httpx.post(
        url(rd, "/captures/stop"), headers=HEADERS, json={"capture": name, "t_master_ns": time.time_ns()}, timeout=20
    )
    assert r.status_code == 200, r.text
    f: dict[str, object] = r.json()["file"]
    return f


def test_status_contract_and_health_without_token(daemon: RunningDaemon) -> None:
    h = httpx.get(url(daemon, "/health"))
    assert h.status_code == 200 and h.json() == {"ok": True, "protocol_version": PROTOCOL_VERSION}
    st = httpx.get(url(daemon, "/status"), headers=HEADERS).json()
    for key in ("sensor_id", "backend", "state", "fps", "frames_dropped", "disk_free_bytes", "protocol_version"):
        assert key in st, f"status lacks {key}: {sorted(st)}"
    assert st["sensor_id"] == "cam0" and st["backend"] == "sim" and st["state"] == "idle"
    assert st["disk_free_bytes"] == 10 << 30
    # The daemon clock carries the injected 1.5 s offset.
    assert abs(st["sensor_time_ns"] - time.time_ns() - 1.5e9) < 0.2e9, st["sensor_time_ns"]


def test_every_endpoint_but_health_needs_the_token(daemon: RunningDaemon) -> None:
    record(daemon, "take-001", 0.3)
    bad = [{}, {"Authorization": "Bearer nope", "X-Kinemesh-Protocol": str(PROTOCOL_VERSION)}, {"Authorization": TOKEN}]
    calls = [
        ("GET", "/status", None),
        ("POST", "/configure", {"fps": 15}),
        ("POST", "/captures/start", {"capture": "x", "t_master_ns": 1}),
        ("POST", "/captures/stop", {"capture": "take-001", "t_master_ns": 1}),
        ("GET", "/captures", None),
        ("GET", "/captures/take-001/file", None),
    ]
    for headers in bad:
        for method, path, body in calls:
            r = httpx.request(method, url(daemon, path), headers=headers, json=body)
            assert r.status_code == 401, f"{method} {path} with {headers}: {r.status_code} {r.text[:100]}"
            assert "token" in r.json()["detail"]
    assert daemon.daemon.status().capture is None, "an unauthenticated start must not start a capture"

    async def ws_refused() -> str:
        uri = f"ws://127.0.0.1:{daemon.port}/api/v1/preview"
        try:
            async with websockets.connect(uri, additional_headers={"Authorization": "Bearer nope"}) as ws:
                await ws.recv()
        except websockets.ConnectionClosed as exc:
            return str(exc.rcvd.reason if exc.rcvd else "")
        except websockets.InvalidStatus as exc:
            return str(exc.response.status_code)
        return "accepted"

    assert asyncio.run(ws_refused()) != "accepted"


def test_bad_protocol_version_is_refused_with_a_clear_message(daemon: RunningDaemon) -> None:
    r = httpx.get(url(daemon, "/status"), headers={**HEADERS, "X-Kinemesh-Protocol": "99"})
    assert r.status_code == 409
    msg = r.json()["detail"]
    assert "protocol version mismatch" in msg and f"v{PROTOCOL_VERSION}" in msg and "v99" in msg, msg
    r = httpx.get(url(daemon, "/status"), headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 409, "a request without a protocol version must be refused"
    # UDP: a SYNC of another version gets a REJECT naming the daemon's version.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(2.0)
        s.sendto(
            SyncPacket(SyncKind.SYNC, 7, time.time_ns(), version=99, session=5).pack(KEY),
            ("127.0.0.1", daemon.udp_port),
        )
        reply = SyncPacket.unpack(s.recvfrom(SYNC_PACKET_BYTES)[0], KEY)
    assert reply.kind == SyncKind.REJECT and reply.version == PROTOCOL_VERSION and reply.seq == 7


def test_sync_responder_stamps_on_the_daemon_clock(daemon: RunningDaemon) -> None:
    best: tuple[float, float] | None = None  # (delay, offset) of the lowest-delay exchange: the machine is busy
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(2.0)
        for seq in range(10, 30):
            t1 = time.time_ns()
            s.sendto(SyncPacket(SyncKind.SYNC, seq, t1, session=6).pack(KEY), ("127.0.0.1", daemon.udp_port))
            reply = SyncPacket.unpack(s.recvfrom(SYNC_PACKET_BYTES)[0], KEY)
            t4 = time.time_ns()
            assert reply.kind == SyncKind.REPLY and reply.t1_master_ns == t1 and reply.seq == seq
            offset = ((reply.t2_sensor_ns - t1) - (t4 - reply.t3_sensor_ns)) / 2
            delay = ((reply.t2_sensor_ns - t1) + (t4 - reply.t3_sensor_ns)) / 2
            if best is None or delay < best[0]:
                best = (delay, offset)
        s.sendto(b"garbage", ("127.0.0.1", daemon.udp_port))  # ignored, the responder survives
        s.sendto(SyncPacket(SyncKind.SYNC, 2, time.time_ns(), session=7).pack(KEY), ("127.0.0.1", daemon.udp_port))
        assert SyncPacket.unpack(s.recvfrom(SYNC_PACKET_BYTES)[0], KEY).seq == 2
    assert best is not None
    assert abs(best[1] - 1.5e9) < 1e6, f"offset {best[1] / 1e6:.3f} ms, injected 1500 ms"


def test_path_traversal_is_refused(daemon: RunningDaemon, tmp_path: Path) -> None:
    record(daemon, "take-001", 0.2)
    secret = tmp_path / "secret.txt"
    secret.write_text("TOPSECRET")
    # A symlink planted inside the recordings folder, pointing outside it.
    evil = daemon.daemon.config.data_dir / "captures" / "evil"
    evil.mkdir()
    (evil / "cam0.mcap").symlink_to(secret)
    (evil / "cam0.json").write_text(
        (daemon.daemon.config.data_dir / "captures" / "take-001" / "cam0.json").read_text().replace("take-001", "evil")
    )
    attempts = [
        "/captures/../../secret.txt/file",
        "/captures/..%2F..%2Fsecret.txt/file",
        "/captures/%2e%2e/file",
        "/captures/..%5C..%5Csecret.txt/file",
        "/captures/.hidden/file",
        "/captures/evil/file",
        "/captures/%2Fetc%2Fpasswd/file",
    ]
    for a in attempts:
        r = httpx.get(url(daemon, a), headers=HEADERS)
        assert r.status_code in (400, 403, 404), f"{a}: {r.status_code}"
        assert b"TOPSECRET" not in r.content and b"root:" not in r.content, a
    r = httpx.post(url(daemon, "/captures/start"), headers=HEADERS, json={"capture": "../../escape", "t_master_ns": 1})
    assert r.status_code == 422, r.text
    assert not (tmp_path / "escape").exists()


def test_request_size_is_bounded(daemon: RunningDaemon) -> None:
    big = json.dumps({"fps": 15, "pad": "x" * 200_000})
    r = httpx.post(url(daemon, "/configure"), headers={**HEADERS, "Content-Type": "application/json"}, content=big)
    assert r.status_code == 413, r.status_code
    r = httpx.post(url(daemon, "/configure"), headers=HEADERS, json={"fps": 15, "unknown": 1})
    assert r.status_code == 422, "unknown fields are refused"


def test_recording_range_download_and_listing(daemon: RunningDaemon) -> None:
    f = record(daemon, "take-002", 0.5, min_frames=15)
    assert f["state"] == "complete" and f["frames_written"] >= 15, f
    lst = httpx.get(url(daemon, "/captures"), headers=HEADERS).json()["captures"]
    assert [c["capture"] for c in lst] == ["take-002"] and lst[0]["sha256"] == f["sha256"]
    full = httpx.get(url(daemon, "/captures/take-002/file"), headers=HEADERS)
    assert full.status_code == 200 and len(full.content) == f["size_bytes"]
    import hashlib

    assert hashlib.sha256(full.content).hexdigest() == f["sha256"]
    part = httpx.get(url(daemon, "/captures/take-002/file"), headers={**HEADERS, "Range": "bytes=100-"})
    assert part.status_code == 206 and part.content == full.content[100:]
    assert part.headers["content-range"] == f"bytes 100-{len(full.content) - 1}/{len(full.content)}"
    r = httpx.get(url(daemon, "/captures/take-002/file"), headers={**HEADERS, "Range": f"bytes={10**9}-"})
    assert r.status_code == 416
    report = check_recording(daemon.daemon.config.data_dir / "captures" / "take-002" / "cam0.mcap")
    assert report.ok and report.n_frames == f["frames_written"] and report.dropped_frames == 0, report.problems


def test_clock_fields_are_int_ns_on_the_wire_and_in_the_recording(daemon: RunningDaemon) -> None:
    """The start request carries no clock estimate (v2); the master's model sent at stop lands in the recording
    with its offset, jitter and delays as int ns."""
    r = httpx.post(
        url(daemon, "/captures/start"),
        headers=HEADERS,
        json={"capture": "take-ns", "t_master_ns": time.time_ns(), "clock_offset_ns": 1_500_000_000},
    )
    assert r.status_code == 422 and "clock_offset_ns" in r.text, r.text
    r = httpx.post(url(daemon, "/captures/start"), headers=HEADERS, json={"capture": "take-ns", "t_master_ns": 1})
    assert r.status_code == 200, r.text
    assert type(r.json()["start_at_sensor_ns"]) is int and type(r.json()["t_sensor_received_ns"]) is int
    wait_frames(daemon, 3)
    sent = ClockModel(1_500_000_123, 20e-6, time.time_ns(), n_used=30, n_total=40, jitter_ns=81_234, delay_min_ns=9)
    r = httpx.post(
        url(daemon, "/captures/stop"),
        headers=HEADERS,
        json={"capture": "take-ns", "t_master_ns": time.time_ns(), "clock_model": sent.to_dict()},
        timeout=20,
    )
    assert r.status_code == 200, r.text
    f = r.json()["file"]
    assert all(type(f[k]) is int for k in ("first_t_sensor_ns", "last_t_sensor_ns", "t_master_stop_ns")), f
    (stored,) = read_clock_models(daemon.daemon.config.data_dir / "captures" / "take-ns" / "cam0.mcap")
    assert stored == sent and type(stored.offset_ns) is int and stored.offset_ns == 1_500_000_123
    meta = json.loads((daemon.daemon.config.data_dir / "captures" / "take-ns" / "cam0.json").read_text())
    assert "clock_offset_ns" not in meta and type(meta["start_at_sensor_ns"]) is int, meta


def test_capture_metadata_written_by_an_older_daemon_still_lists(daemon: RunningDaemon) -> None:
    """Older daemons stored the master's offset estimate (``clock_offset_ns``, ``clock_drift_ppm``) in each
    capture's metadata file; those captures still list and download."""
    d = daemon.daemon.config.data_dir / "captures" / "old-take"
    d.mkdir(parents=True)
    (d / "cam0.mcap").write_bytes(b"not really mcap")
    old = {
        "capture": "old-take",
        "sensor_id": "cam0",
        "state": "complete",
        "frames_written": 12,
        "sha256": "ab" * 32,
        "size_bytes": 15,
        "t_master_start_ns": 1_765_000_000_000_000_000,
        "start_at_sensor_ns": 1_765_000_001_500_000_000,
        "t_sensor_received_ns": 1_765_000_001_400_000_000,
        "clock_offset_ns": 1_500_000_000,
        "clock_drift_ppm": 12.5,
        "extra": {},
    }
    (d / "cam0.json").write_text(json.dumps(old))
    lst = httpx.get(url(daemon, "/captures"), headers=HEADERS).json()["captures"]
    (entry,) = [c for c in lst if c["capture"] == "old-take"]
    assert entry["frames_written"] == 12 and entry["t_master_start_ns"] == old["t_master_start_ns"], entry
    r = httpx.get(url(daemon, "/captures/old-take/file"), headers=HEADERS)
    assert r.status_code == 200 and r.content == b"not really mcap"


def test_parse_range() -> None:
    assert parse_range("bytes=0-9", 100) == (0, 9)
    assert parse_range("bytes=90-", 100) == (90, 99)
    assert parse_range("bytes=-10", 100) == (90, 99)
    assert parse_range("bytes=50-500", 100) == (50, 99)
    assert parse_range("bytes=100-", 100) is None
    with pytest.raises(ValueError, match="single"):
        parse_range("bytes=0-1,5-6", 100)


def test_start_refused_when_disk_nearly_full(daemon: RunningDaemon, disk: FakeDisk) -> None:
    disk.free = 60 << 20  # below the 100 MiB needed to start
    r = httpx.post(url(daemon, "/captures/start"), headers=HEADERS, json={"capture": "t", "t_master_ns": 1})
    assert r.status_code == 507 and "disk space" in r.json()["detail"], r.text
    assert daemon.daemon.status().capture is None


def test_capture_stops_cleanly_when_disk_fills(daemon: RunningDaemon, disk: FakeDisk) -> None:
    r = httpx.post(url(daemon, "/captures/start"), headers=HEADERS, json={"capture": "full", "t_master_ns": 1})
    assert r.status_code == 200
    wait_frames(daemon, 10)
    disk.free = 10 << 20  # below the 50 MiB reserve: the daemon must stop on its own
    end = time.monotonic() + 5
    while daemon.daemon.status().capture is not None and time.monotonic() < end:
        time.sleep(0.05)
    st = daemon.daemon.status()
    assert st.capture is None and st.state.value == "idle", st
    assert "disk full" in st.last_stop_reason, st.last_stop_reason
    info = httpx.get(url(daemon, "/captures"), headers=HEADERS).json()["captures"][0]
    assert info["state"] == "interrupted" and "disk full" in info["reason"] and info["sha256"], info
    frames = list(iter_frames(daemon.daemon.config.data_dir / "captures" / "full" / "cam0.mcap"))
    assert len(frames) == info["frames_written"] >= 10, (len(frames), info["frames_written"])


def test_configure_and_preview_stream(daemon: RunningDaemon) -> None:
    r = httpx.post(url(daemon, "/configure"), headers=HEADERS, json={"preview": {"rate_hz": 10, "max_width": 32}})
    assert r.status_code == 200

    async def grab() -> list[tuple[object, bytes, int]]:
        uri = f"ws://127.0.0.1:{daemon.port}/api/v1/preview"
        out = []
        async with websockets.connect(uri, additional_headers=HEADERS) as ws:
            sub = PreviewSubscribe(
                protocol_version=PROTOCOL_VERSION,
                settings=PreviewSettings(rate_hz=10, max_width=32, channels=("depth", "ir")),
            )
            await ws.send(sub.model_dump_json())
            t0 = time.monotonic()
            while len(out) < 12 and time.monotonic() - t0 < 5:
                m = await ws.recv()
                assert isinstance(m, bytes)
                h, payload = decode_preview(m)
                out.append((h, payload, time.monotonic()))
        return out

    msgs = asyncio.run(grab())
    assert len(msgs) >= 12
    for h, payload, _ in msgs:
        assert h.width <= 32 and h.full_width == 64, h  # type: ignore[attr-defined]
        img = np.frombuffer(payload, "<u2").reshape(h.height, h.width)  # type: ignore[attr-defined]
        assert img.max() > 0, "preview depth is empty"
    depth = [m for m in msgs if m[0].channel == "depth"]  # type: ignore[attr-defined]
    rate = (len(depth) - 1) / (depth[-1][2] - depth[0][2])
    assert 5.0 < rate < 16.0, f"preview rate {rate:.1f} Hz, asked 10 Hz"


def test_daemon_imports_without_open3d_or_viser(tmp_path: Path) -> None:
    code = (
        "import sys\n"
        "for m in ('open3d', 'viser', 'cv2', 'torch'): sys.modules[m] = None\n"
        "import app.daemon, app.daemon.backends.sim, app.daemon.backends.playback, app.commands.daemon\n"
        "import app.daemon.backends.realsense, app.daemon.backends.k4a, app.protocol\n"
        "from app.daemon.clock import DaemonClock\n"
        "from app.daemon.backends.sim import SimBackend\n"
        "b = SimBackend(DaemonClock(), resolution_scale=0.1, fps=60)\n"
        "b.open(); f = b.read(1.0); assert f is not None and f.depth_mm.max() > 0\n"
        "bad = [m for m in ('open3d', 'viser') if sys.modules.get(m) is not None]\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_real_drivers_report_missing_driver_cleanly() -> None:
    from app.daemon.backends.k4a import K4ABackend
    from app.daemon.backends.realsense import RealSenseBackend

    for backend, words in ((RealSenseBackend(DaemonClock()), "realsense"), (K4ABackend(DaemonClock()), "k4a")):
        with pytest.raises(BackendUnavailable) as exc:
            backend.open()
        msg = str(exc.value)
        assert ("not installed" in msg and f"kinemesh[{words}]" in msg) or "no " in msg, msg


def test_missing_driver_daemon_survives_and_reports(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The driver is absent whatever this machine has installed: a None entry makes ``import pyrealsense2`` fail.
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    s = DaemonSettings(sensor_id="rs0", backend="realsense", token=TOKEN, data_dir=tmp_path / "d", port=0)
    rd = start_in_thread(s)
    try:
        end = time.monotonic() + 5
        st = rd.daemon.status()
        while not st.error and time.monotonic() < end:
            time.sleep(0.05)
            st = rd.daemon.status()
        assert st.state.value == "error" and "pyrealsense2 is not installed" in st.error, st
        r = httpx.post(url(rd, "/captures/start"), headers=HEADERS, json={"capture": "t", "t_master_ns": 1})
        assert r.status_code == 503 and "not streaming" in r.json()["detail"]
        assert httpx.get(url(rd, "/health")).status_code == 200, "the daemon keeps serving"
    finally:
        rd.stop()


def test_sim_timestamps_follow_the_sensor_clock() -> None:
    from app.daemon.backends.sim import SimBackend

    clock = DaemonClock(offset_ns=5_000_000_000, drift_ppm=100.0)
    b = SimBackend(clock, resolution_scale=0.1, fps=30, frame_jitter_ns=0.0)
    b.open()
    frames = [b.read(1.0) for _ in range(10)]
    t = np.array([f.t_sensor_ns for f in frames if f is not None])
    assert len(t) == 10
    seqs = [f.sequence for f in frames if f is not None]
    dt = np.diff(t)[np.diff(seqs) == 1]
    assert np.all(np.abs(dt - 1e9 / 30) < 2), f"sensor-clock periods {dt} ns"
    host_now = time.time_ns()
    assert abs(clock.sensor_to_host(int(t[-1])) - host_now) < 50e6, "frame time must be the capture time"


def test_daemon_clock_round_trip() -> None:
    c = DaemonClock(offset_ns=-3_000_000_000, drift_ppm=-100.0, t_ref_host_ns=1_700_000_000_000_000_000)
    for t in (1_700_000_000_000_000_000, 1_700_000_100_000_000_000):
        assert abs(c.sensor_to_host(c.host_to_sensor(t)) - t) <= 1
    # 100 s after the reference, a -100 ppm clock has lost 10 ms.
    assert c.host_to_sensor(1_700_000_100_000_000_000) - 1_700_000_100_000_000_000 == -3_000_000_000 - 10_000_000


def test_sync_packet_round_trip() -> None:
    p = SyncPacket(
        SyncKind.REPLY, 2**32 - 1, 1_797_000_000_123_456_789, 5, 6, 3, 1_797_000_000_999_999_999, session=2**64 - 1
    )
    assert SyncPacket.unpack(p.pack(KEY), KEY) == p
    with pytest.raises(ValueError, match="bytes"):
        SyncPacket.unpack(p.pack(KEY)[:-1], KEY)
    with pytest.raises(ValueError, match="magic"):
        SyncPacket.unpack(b"XXXX" + p.pack(KEY)[4:], KEY)
    # One changed bit, or another token, and the MAC no longer verifies.
    data = bytearray(p.pack(KEY))
    data[20] ^= 1
    with pytest.raises(SyncAuthError):
        SyncPacket.unpack(bytes(data), KEY)
    with pytest.raises(SyncAuthError):
        SyncPacket.unpack(p.pack(sync_key("another-token-0123456")), KEY)


@pytest.mark.skipif(os.environ.get("CI_NO_PLAYBACK") == "1", reason="opt-out")
def test_playback_backend_replays_a_session(daemon: RunningDaemon, tmp_path: Path) -> None:
    """Record with sim, assemble a one-sensor session by hand, replay it through the playback backend."""
    from kinemesh_core.camera import CameraIntrinsics
    from kinemesh_core.recording import CaptureInfo, SensorInfo, SessionManifest, write_manifest

    record(daemon, "take-001", 0.6)
    src = daemon.daemon.config.data_dir / "captures" / "take-001" / "cam0.mcap"
    session = tmp_path / "sess"
    (session / "captures" / "take-001").mkdir(parents=True)
    (session / "captures" / "take-001" / "cam0.mcap").write_bytes(src.read_bytes())
    st = daemon.daemon.status()
    assert st.sensor is not None and st.sensor.depth_intrinsics is not None
    depth = CameraIntrinsics.from_dict(dict(st.sensor.depth_intrinsics))
    write_manifest(
        session,
        SessionManifest("sess", (SensorInfo("cam0", "other", depth),), (CaptureInfo("take-001", "take", ("cam0",)),)),
    )
    s = DaemonSettings(
        sensor_id="cam0",
        backend="playback",
        token=TOKEN,
        data_dir=tmp_path / "pb",
        port=0,
        playback_session=session,
        min_free_bytes_start=0,
        min_free_bytes_run=0,
    )
    rd = start_in_thread(s)
    try:
        end = time.monotonic() + 5
        while rd.daemon.status().state.value != "idle" and time.monotonic() < end:
            time.sleep(0.05)
        f = record(rd, "replay", 0.5, min_frames=15)
        assert f["frames_written"] >= 15, f
        frames = list(iter_frames(tmp_path / "pb" / "captures" / "replay" / "cam0.mcap"))
        originals = {fr.depth_mm.tobytes() for fr in iter_frames(src)}
        assert all(fr.depth_mm.tobytes() in originals for fr in frames), "replayed frames differ from the recording"
    finally:
        rd.stop()


def test_sim_backend_renders_a_scenario_with_its_clock(tmp_path: Path) -> None:
    """With --scenario the sim backend renders the studio simulator's body for that rig sensor, and the daemon
    clock takes that sensor's true offset and drift."""
    from app.daemon.runner import make_backend, make_clock
    from kinemesh_core.simulation.scenario import load_scenario
    from kinemesh_core.simulation.session import build_rig

    scenario = scenario_path("sports-mix")
    s = DaemonSettings(
        sensor_id="sensor-2", token=TOKEN, data_dir=tmp_path, scenario=scenario, sim_index=1, resolution_scale=0.25
    )
    truth = build_rig(load_scenario(scenario)).sensors[1].clock
    clock = make_clock(s)
    assert clock.offset_ns == round(truth.offset_s * 1e9) and clock.drift_ppm == truth.drift_ppm
    backend = make_backend(s, clock)
    desc = backend.open()
    assert desc.depth_width == 128 and desc.model == "kinect_v2", desc
    frames = [f for f in (backend.read(2.0) for _ in range(4)) if f is not None]
    assert len(frames) == 4
    valid = [float((f.depth_mm > 0).mean()) for f in frames]
    assert min(valid) > 0.2, f"valid depth fractions {valid}"
    assert len({f.t_sensor_ns for f in frames}) == 4
    assert bool(np.all(np.diff([f.sequence for f in frames]) > 0))


def test_colour_preview_is_a_small_jpeg() -> None:
    import io

    from PIL import Image

    from app.daemon.backends.base import RawFrame
    from app.daemon.server import downsample_preview

    buf = io.BytesIO()
    Image.fromarray(np.full((108, 192, 3), 200, np.uint8)).save(buf, format="JPEG")
    frame = RawFrame(123, np.full((42, 51), 1500, np.uint16), None, buf.getvalue(), 7)
    msgs = downsample_preview(frame, PreviewSettings(max_width=48, channels=("depth", "ir", "color")), "c", 456)
    assert len(msgs) == 2, "no IR in this frame: depth and colour only"
    h, payload = decode_preview(msgs[1])
    assert h.channel == "color" and h.encoding == "jpeg" and (h.full_width, h.full_height) == (192, 108)
    im = Image.open(io.BytesIO(payload))
    assert im.size == (h.width, h.height) and max(im.size) <= 48, im.size
    hd, pd = decode_preview(msgs[0])
    assert hd.width <= 48 and hd.t_sensor_ns == 123 and hd.frame_index == 7
    assert np.all(np.frombuffer(pd, "<u2") == 1500)


def test_configure_changes_the_stream_and_is_refused_while_recording(daemon: RunningDaemon) -> None:
    r = httpx.post(url(daemon, "/configure"), headers=HEADERS, json={"fps": 15})
    assert r.status_code == 200
    end = time.monotonic() + 10
    st = daemon.daemon.status()
    while not (st.nominal_fps == 15.0 and st.state.value == "idle") and time.monotonic() < end:
        time.sleep(0.05)
        st = daemon.daemon.status()
    assert st.nominal_fps == 15.0, st
    r = httpx.post(url(daemon, "/configure"), headers=HEADERS, json={"color": True})
    assert r.status_code == 422 and "colour" in r.json()["detail"]
    httpx.post(url(daemon, "/captures/start"), headers=HEADERS, json={"capture": "busy", "t_master_ns": 1})
    r = httpx.post(url(daemon, "/configure"), headers=HEADERS, json={"fps": 30})
    assert r.status_code == 409 and "during a capture" in r.json()["detail"]
    r = httpx.post(url(daemon, "/captures/start"), headers=HEADERS, json={"capture": "busy2", "t_master_ns": 1})
    assert r.status_code == 409 and "already running" in r.json()["detail"]
