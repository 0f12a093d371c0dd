"""Master ↔ daemon link on loopback: clock sync, takes across daemons, faults (kill, dropped link, silence,
wrong token, protocol mismatch), transfers and session assembly. Real processes and sockets."""

from __future__ import annotations

import asyncio
import hashlib
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from app.daemon.clock import DaemonClock
from app.daemon.runner import RunningDaemon
from app.master import (
    CaptureController,
    ClockSyncEstimator,
    DaemonClient,
    DaemonEndpoint,
    RigConfig,
    SensorManager,
    SyncClient,
    download_capture,
)
from app.master.capture import CaptureOutcome
from app.protocol import PROTOCOL_VERSION, CaptureFile
from kinemesh_core.recording import check_recording, iter_frames, open_session
from tests._daemon_fixtures import (
    TOKEN,
    CuttableProxy,
    DaemonProcess,
    SilentServer,
    daemon_process,
    inproc_daemon,
    running,
)


def endpoint(sensor_id: str, port: int, udp_port: int = 0, token: str = TOKEN) -> DaemonEndpoint:
    return DaemonEndpoint(sensor_id=sensor_id, port=port, udp_port=udp_port, token=token)


def rig_of(*procs: DaemonProcess) -> RigConfig:
    return RigConfig(sensors=tuple(endpoint(p.sensor_id, p.port) for p in procs))


@pytest.fixture
def inproc(tmp_path: Path) -> Iterator[RunningDaemon]:
    rd = inproc_daemon(tmp_path / "d0", "cam0", clock_offset_s=-2.0)
    yield rd
    rd.stop()


@pytest.mark.slow
def test_clock_sync_with_offset_drift_and_asymmetric_jitter(tmp_path: Path) -> None:
    """Offsets of seconds, ±100 ppm drift, one-sided exponential jitter 1.5 ms in / 0.3 ms out: the master's
    estimate, and the pipeline's fit from the exchanges stored in the take, stay within 0.5 ms."""
    ref = time.time_ns()
    truth = {
        "fast": DaemonClock(offset_ns=3_200_000_000, drift_ppm=100.0, t_ref_host_ns=ref),
        "slow": DaemonClock(offset_ns=-41_700_000_000, drift_ppm=-100.0, t_ref_host_ns=ref),
    }
    procs = [
        daemon_process(
            tmp_path,
            sid,
            index=i,
            count=2,
            offset_s=c.offset_ns / 1e9,
            drift_ppm=c.drift_ppm,
            ref_ns=ref,
            jitter_in_ms=1.5,
            jitter_out_ms=0.3,
        )
        for i, (sid, c) in enumerate(truth.items())
    ]

    async def scenario() -> tuple[dict[str, list[float]], list[dict[str, object]], dict[str, object]]:
        errors: dict[str, list[float]] = {k: [] for k in truth}
        async with SensorManager(rig_of(*procs), poll_interval_s=0.5, sync_interval_s=0.02, request_timeout_s=10) as m:
            assert await m.wait_online(15), [link.message for link in m.links.values()]
            assert await m.wait_synced(15, min_exchanges=100)
            ctl = CaptureController(m)
            start = await ctl.start("take-001")
            assert start.ok, start
            for _ in range(8):  # over the take, every 0.5 s
                await asyncio.sleep(0.5)
                now = time.time_ns()
                for sid, link in m.links.items():
                    model = link.estimator.model
                    assert model is not None
                    errors[sid].append(abs(model.to_sensor(now) - truth[sid].host_to_sensor(now)) / 1e6)
            stop = await ctl.stop("take-001")
            assert stop.ok, stop
            sensors = m.sensors()
            asm = await ctl.assemble(tmp_path / "session", "take-001")
            assert asm.ok, asm
        return errors, sensors

    with running(*procs):
        errors, sensors = asyncio.run(scenario())
    for sid, errs in errors.items():
        assert max(errs) <= 0.5, f"{sid}: master offset error up to {max(errs):.3f} ms (bar 0.5 ms): {errs}"
    for entry in sensors:
        c = truth[str(entry["sensor_id"])]
        clock = entry["clock"]
        assert isinstance(clock, dict)
        assert isinstance(clock["offset_ns"], int) and isinstance(clock["jitter_ns"], int), clock
        assert abs(clock["offset_ns"] - c.offset_ns) < 5_000_000, clock  # offset at "now" includes drift·t
        assert abs(clock["drift_ppm"] - c.drift_ppm) < 40.0, f"drift {clock['drift_ppm']:.1f} vs {c.drift_ppm}"
        assert clock["quality"] in ("good", "fair"), clock
        assert clock["jitter_ns"] > 50_000, "the injected jitter must be visible"
    assert {str(s["sensor_id"]) for s in sensors} == set(truth)
    # The pipeline's own fit, from the exchanges recorded inside each take file.
    session = open_session(tmp_path / "session")
    for sid, c in truth.items():
        model = session.clock_model("take-001", sid)
        t = np.array([f.t_sensor_ns for f in iter_frames(session.recording_path("take-001", sid))], np.int64)
        assert len(t) > 30
        est_master = model.to_master(t)
        true_master = np.array([c.sensor_to_host(int(x)) for x in t], np.int64)
        err_ms = np.abs(est_master - true_master) / 1e6
        assert err_ms.max() <= 0.5, f"{sid}: recorded-exchange fit error up to {err_ms.max():.3f} ms over the take"


@pytest.mark.slow
def test_four_daemon_take_zero_frames_lost(tmp_path: Path) -> None:
    procs = [
        daemon_process(tmp_path, f"k{i}", index=i, count=4, offset_s=(i - 1.5) * 2.0, drift_ppm=(i - 1.5) * 40.0)
        for i in range(4)
    ]

    async def scenario() -> tuple[CaptureOutcome, CaptureOutcome, object]:
        async with SensorManager(rig_of(*procs), poll_interval_s=0.5, sync_interval_s=0.05, request_timeout_s=10) as m:
            assert await m.wait_online(20)
            assert await m.wait_synced(10, min_exchanges=30)
            ctl = CaptureController(m)
            start = await ctl.start("take-001")
            assert start.ok, start
            await asyncio.sleep(2.0)
            stop = await ctl.stop("take-001")
            asm = await ctl.assemble(tmp_path / "session", "take-001")
        return start, stop, asm

    with running(*procs):
        start, stop, asm = asyncio.run(scenario())
    assert stop.ok, stop  # type: ignore[attr-defined]
    assert asm.ok, asm  # type: ignore[attr-defined]
    session = open_session(tmp_path / "session")
    assert set(session.sensors("take-001")) == {"k0", "k1", "k2", "k3"}
    total = 0
    for s in stop.sensors:  # type: ignore[attr-defined]
        f = s.file
        assert f is not None and f.state == "complete"
        rep = check_recording(session.recording_path("take-001", s.sensor_id))
        assert rep.ok, rep.problems
        assert rep.n_frames == f.frames_written >= 20, (s.sensor_id, rep.n_frames, f.frames_written)
        # The device frame counter has no gap inside the take: no frame was lost between sensor and master.
        assert rep.dropped_frames == 0 and not rep.gaps, f"{s.sensor_id}: gaps {rep.gaps}"
        assert asm.frames[s.sensor_id] == rep.n_frames  # type: ignore[attr-defined]
        assert rep.n_clock_exchanges > 10, rep.n_clock_exchanges
        total += rep.n_frames
    t_master = [f.t_master_ns for f in session.frames("take-001")]
    assert len(t_master) == total, "every recorded frame must come out of the session reader"
    assert bool(np.all(np.diff(np.array(t_master, np.int64)) >= 0)), "frames must be in master-time order"
    # Started and stopped on common master-time instants: no sensor recorded a frame before the start or after
    # the stop (up to the 0.5 ms sync bar). How soon after the start the first frame comes is not asserted: on this
    # shared 2-core machine (load 10-20) a starved sim daemon skips exposure slots, honestly, for 100s of ms.
    for sid in session.sensors("take-001"):
        t = [f.t_master_ns for f in session.frames("take-001", sensors=[sid])]
        assert t[0] >= start.t_master_ns - 0.5e6, f"{sid} started {(start.t_master_ns - t[0]) / 1e6:.2f} ms early"
        assert t[-1] < stop.t_master_ns + 0.5e6, f"{sid} stopped {(t[-1] - stop.t_master_ns) / 1e6:.2f} ms late"


@pytest.mark.slow
def test_daemon_killed_mid_recording_is_restarted_and_the_take_assembled(tmp_path: Path) -> None:
    a = daemon_process(tmp_path, "ok0", index=0, count=2)
    b = daemon_process(tmp_path, "kill1", index=1, count=2, offset_s=5.0)

    async def scenario() -> tuple[int, object, object, list[str]]:
        async with SensorManager(rig_of(a, b), poll_interval_s=0.2, max_backoff_s=0.5) as m:
            assert await m.wait_online(20)
            assert await m.wait_synced(10, min_exchanges=20)
            ctl = CaptureController(m)
            assert (await ctl.start("take-001")).ok
            durable = 0
            end = time.monotonic() + 20
            while durable < 20 and time.monotonic() < end:  # a shared machine: wait for frames, not for time
                await asyncio.sleep(0.1)
                st = await asyncio.to_thread(b.status)
                durable = int(st["capture"]["frames_durable"])  # type: ignore[index]
            b.kill()  # SIGKILL mid-recording
            link = m.links["kill1"]
            end = time.monotonic() + 5
            while link.state != "offline" and time.monotonic() < end:
                await asyncio.sleep(0.05)
            await asyncio.to_thread(b.start)  # restarted on the same port and data folder
            assert await m.wait_online(10, ["kill1"]), link.message
            await asyncio.sleep(0.5)
            stop = await ctl.stop("take-001")
            asm = await ctl.assemble(tmp_path / "session", "take-001")
            states = [s for _, s in link.transitions]
        return durable, stop, asm, states

    with running(a, b):
        durable, stop, asm, states = asyncio.run(scenario())
    assert "offline" in states and states[-1] in ("online", "recording"), states
    by_id = {s.sensor_id: s for s in stop.sensors}  # type: ignore[attr-defined]
    assert by_id["ok0"].ok and by_id["ok0"].file.state == "complete"
    killed = by_id["kill1"].file
    assert killed is not None and killed.state == "interrupted" and "stopped during the capture" in killed.reason
    assert asm.ok, asm  # type: ignore[attr-defined]
    session = open_session(tmp_path / "session")
    path = session.recording_path("take-001", "kill1")
    rep = check_recording(path)
    assert rep.error is None and rep.corrupt_chunks == 0, rep
    assert rep.n_frames >= durable >= 20, f"{rep.n_frames} frames readable, {durable} reported durable before the kill"
    assert rep.n_frames == killed.frames_written
    assert hashlib.sha256(path.read_bytes()).hexdigest() == killed.sha256
    frames = list(iter_frames(path))
    assert len(frames) == rep.n_frames and all(f.depth_mm.max() > 0 for f in frames), "frames must be intact"
    assert len(list(session.frames("take-001", sensors=["kill1"]))) == rep.n_frames


def test_link_dropped_during_transfer_resumes_and_verifies(inproc: RunningDaemon, tmp_path: Path) -> None:
    base = f"http://127.0.0.1:{inproc.port}/api/v1"
    h = {"Authorization": f"Bearer {TOKEN}", "X-Kinemesh-Protocol": str(PROTOCOL_VERSION)}
    httpx.post(base + "/captures/start", headers=h, json={"capture": "t1", "t_master_ns": 1})
    time.sleep(1.5)
    info = CaptureFile.model_validate(
        httpx.post(base + "/captures/stop", headers=h, json={"capture": "t1", "t_master_ns": 2}, timeout=20).json()[
            "file"
        ]
    )
    assert info.size_bytes > 60_000, info.size_bytes
    proxy = CuttableProxy(inproc.port, cut_after=info.size_bytes // 3, cuts=2)
    try:
        client = DaemonClient(endpoint("cam0", proxy.port))

        async def go() -> object:
            try:
                return await download_capture(client, info, tmp_path / "got" / "cam0.mcap", backoff_s=0.05)
            finally:
                await client.aclose()

        res = asyncio.run(go())
    finally:
        proxy.close()
    assert proxy.cuts_done == 2, "the proxy must have dropped the link twice"
    assert res.ok and res.attempts == 3, res  # type: ignore[attr-defined]
    assert len(res.resumed_from) == 2 and all(r > 0 for r in res.resumed_from), res  # type: ignore[attr-defined]
    data = (tmp_path / "got" / "cam0.mcap").read_bytes()
    assert hashlib.sha256(data).hexdigest() == info.sha256 and len(data) == info.size_bytes
    assert not (tmp_path / "got" / "cam0.mcap.part").exists()


def test_daemon_that_never_answers(inproc: RunningDaemon, tmp_path: Path) -> None:
    silent = SilentServer()
    rig = RigConfig(sensors=(endpoint("cam0", inproc.port, inproc.udp_port), endpoint("mute", silent.port)))

    async def scenario() -> tuple[str, str, object, float, dict[str, object]]:
        async with SensorManager(rig, poll_interval_s=0.2, request_timeout_s=0.5, max_backoff_s=1.0) as m:
            assert await m.wait_online(5, ["cam0"])
            await asyncio.sleep(1.5)
            mute = m.links["mute"]
            state, msg = mute.state, mute.message
            t0 = time.monotonic()
            ctl = CaptureController(m)
            start = await ctl.start("t-mute")
            took = time.monotonic() - t0
            await ctl.stop("t-mute", sensors=["cam0"])
            entry = next(e for e in m.sensors() if e["sensor_id"] == "mute")
        return state, msg, start, took, entry

    try:
        state, msg, start, took, entry = asyncio.run(scenario())
    finally:
        silent.close()
    assert state == "offline" and "no answer" in msg, (state, msg)
    assert start.failed == ("mute",), start  # type: ignore[attr-defined]
    assert took < 2.0, f"starting with a mute daemon took {took:.1f} s"
    assert entry["clock"]["quality"] == "none" and entry["clock"]["lost"] > 0, entry  # type: ignore[index]
    assert entry["clock"]["offset_ns"] is None, "no estimate: no number rather than a made-up 0"  # type: ignore[index]


def test_wrong_token_and_bad_protocol_version(inproc: RunningDaemon) -> None:
    OTHER = PROTOCOL_VERSION + 1
    rig_bad_token = RigConfig(sensors=(endpoint("cam0", inproc.port, inproc.udp_port, token="wrong"),))
    rig = RigConfig(sensors=(endpoint("cam0", inproc.port, inproc.udp_port),))

    async def scenario() -> tuple[str, str, str, str, object]:
        async with SensorManager(rig_bad_token, poll_interval_s=0.2, clock_sync=False) as m:
            await asyncio.sleep(0.6)
            tok_state, tok_msg = m.links["cam0"].state, m.links["cam0"].message
            refused = await CaptureController(m).start("t-token")
        async with SensorManager(rig, poll_interval_s=0.2, clock_sync=False, version=OTHER) as m:
            await asyncio.sleep(0.6)
            ver_state, ver_msg = m.links["cam0"].state, m.links["cam0"].message
        return tok_state, tok_msg, ver_state, ver_msg, refused

    tok_state, tok_msg, ver_state, ver_msg, refused = asyncio.run(scenario())
    assert tok_state == "unauthorized" and "token" in tok_msg, (tok_state, tok_msg)
    assert refused.failed == ("cam0",), refused  # type: ignore[attr-defined]
    assert inproc.daemon.status().capture is None
    assert ver_state == "incompatible" and "protocol version mismatch" in ver_msg and f"v{OTHER}" in ver_msg, ver_msg
    # The UDP side refuses too, with a message rather than silence.
    est = ClockSyncEstimator()
    got: list[str] = []
    sc = SyncClient(
        "127.0.0.1", inproc.udp_port, est, token=TOKEN, interval_s=0.02, version=OTHER, on_incompatible=got.append
    )
    sc.start()
    end = time.monotonic() + 3
    while not got and time.monotonic() < end:
        time.sleep(0.02)
    sc.stop()
    assert got and "protocol version mismatch" in got[0] and est.model is None, got


def test_sensor_manager_reports_the_daemon_online_with_its_clock(inproc: RunningDaemon) -> None:
    rig = RigConfig(sensors=(endpoint("cam0", inproc.port, inproc.udp_port),))

    async def scenario() -> dict[str, object]:
        m = SensorManager(rig, poll_interval_s=0.2, sync_interval_s=0.02)
        await m.start()
        try:
            end = time.monotonic() + 10
            entry: dict[str, object] = {}
            while time.monotonic() < end:
                entry = m.sensors()[0]
                if entry["state"] == "online" and entry["clock"]["n_exchanges"] >= 30:  # type: ignore[index]
                    break
                await asyncio.sleep(0.1)
            return entry
        finally:
            await m.close()

    entry = asyncio.run(scenario())
    assert entry["state"] == "online", entry
    clock = entry["clock"]
    assert isinstance(clock, dict)
    assert isinstance(clock["offset_ns"], int), clock  # int ns in the JSON, not a float
    assert abs(clock["offset_ns"] + 2_000_000_000) < 1_000_000, clock  # the in-process daemon runs 2 s behind
    for key in ("jitter_ns", "delay_min_ns", "delay_median_ns"):
        assert isinstance(clock[key], int) and clock[key] >= 0, (key, clock)
    assert not any(k.endswith("_ms") for k in clock), clock
    daemon = entry["daemon"]
    assert isinstance(daemon, dict) and daemon["fps"] > 10 and daemon["backend"] == "sim", daemon


def test_sync_estimate_is_int_ns_and_null_before_a_fit() -> None:
    """The estimator's view of a daemon: offset (at now), jitter and delays as int ns, drift in ppm."""
    from kinemesh_core.clock import ClockModel
    from tests._recording_fixtures import synthetic_exchanges

    est = ClockSyncEstimator()
    empty = est.estimate().to_dict()
    assert empty["quality"] == "none" and empty["offset_ns"] is None and empty["jitter_ns"] is None, empty
    now = time.time_ns()
    truth = ClockModel(offset_ns=3_200_000_000, drift=50e-6, t_ref_sensor_ns=now)
    for ex in synthetic_exchanges(truth, now - 30 * 10**9, 30.0, 20.0, np.random.default_rng(11)):
        est.add(ex)
    e = est.estimate()
    d = e.to_dict()
    for key in ("offset_ns", "jitter_ns", "delay_min_ns", "delay_median_ns"):
        assert type(getattr(e, key)) is int and type(d[key]) is int, (key, d)
    # offset now = truth's offset moved along its drift since t_ref (~0 s ago): within the 0.5 ms bar
    assert abs(e.offset_ns - truth.offset_at(truth.to_sensor(time.time_ns()))) < 500_000, d
    assert abs(e.drift_ppm - 50.0) < 10.0 and d["quality"] in ("good", "fair"), d
    assert 150_000 - 1 <= e.delay_min_ns <= e.delay_median_ns, d


def test_a_capture_ended_by_the_daemon_is_reported_once_and_only_then() -> None:
    """The hook fires for a poll sent after the start that finds the capture gone with an ``alert``; never for a
    status that may predate the start, a restarted daemon (the take goes on), or a capture the master stopped."""
    from app.protocol import CaptureSummary, DaemonState, DaemonStatus

    def status(state: str, capture: str | None = None, alert: str = "", uptime_s: float = 50.0) -> DaemonStatus:
        return DaemonStatus(
            protocol_version=PROTOCOL_VERSION, sensor_id="k3", backend="sim", state=DaemonState(state), fps=30.0,
            nominal_fps=30.0, frames_total=1, frames_dropped=0, disk_free_bytes=1 << 30, sensor_time_ns=1,
            uptime_s=uptime_s, alert=alert,
            capture=None if capture is None else CaptureSummary(name=capture, state="recording", frames_written=9),
        )  # fmt: skip

    class FakeClient:
        def __init__(self) -> None:
            self.next: DaemonStatus | None = None

        async def status(self) -> DaemonStatus:
            assert self.next is not None
            return self.next

    full = "disk full on k3 at 12:04:31, 209 frames kept"

    async def scenario() -> list[tuple[str, str]]:
        m = SensorManager(RigConfig(sensors=(endpoint("k3", 1),)), clock_sync=False)
        link = m.links["k3"]
        client = FakeClient()
        link.client = client  # type: ignore[assignment]
        seen: list[tuple[str, str]] = []
        m.on_capture_ended = lambda lk, cap, why: seen.append((cap, why))
        client.next = status("idle", alert=full)  # the alert of an earlier take, before this one started
        await m.poll_once(link)
        link.capture, link.capture_since_mono = "take-002", time.monotonic() + 60  # a start answered after the poll
        await m.poll_once(link)
        assert seen == [] and link.capture == "take-002"
        link.capture_since_mono = time.monotonic()
        client.next = status("recording", "take-002")
        await m.poll_once(link)
        assert seen == [] and link.state == "recording"
        client.next = status("idle", uptime_s=1.0)  # killed and restarted: lost the capture, no alert
        await m.poll_once(link)
        assert seen == [] and link.capture is None
        link.capture = "take-003"
        client.next = status("recording", "take-003", uptime_s=2.0)
        await m.poll_once(link)
        client.next = status("idle", alert=full, uptime_s=3.0)
        await m.poll_once(link)
        await m.poll_once(link)  # reported once
        return seen

    assert asyncio.run(scenario()) == [("take-003", full)]
