"""Authenticated clock sync under attack: forged, replayed and wrong-source datagrams on real loopback sockets."""

from __future__ import annotations

import asyncio
import socket
import struct
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from app.daemon.runner import RunningDaemon
from app.master import DaemonEndpoint, RigConfig, SensorManager
from app.protocol import SYNC_PACKET_BYTES, SyncKind, SyncPacket
from app.studio.routes_sensors import sensor_alerts
from kinemesh_core.clock import fit_clock_model
from kinemesh_core.recording import read_clock_exchanges
from tests._daemon_fixtures import HEADERS, TOKEN, inproc_daemon

T2_AT = 36  # byte offset of t2 in a sync packet (see app.protocol._SYNC_STRUCT)
PREV_T4_AT = 60


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[RunningDaemon]:
    rd = inproc_daemon(tmp_path / "data", clock_offset_s=1.5, clock_drift_ppm=80.0)
    yield rd
    rd.stop()


def _shift(data: bytes, at: int, delta_ns: int) -> bytes:
    """``data`` with the int64 at ``at`` moved by ``delta_ns``: what an attacker without the key can do."""
    (v,) = struct.unpack_from("!q", data, at)
    out = bytearray(data)
    struct.pack_into("!q", out, at, v + delta_ns)
    return bytes(out)


class SyncAttacker:
    """A UDP relay in the daemon's place (so it *is* the daemon's address for the master) that forwards every
    honest datagram and injects, around each one: a reply with t2 moved by +25 ms (forged), a forged REJECT of
    protocol v99, a duplicate and an old reply (replayed), an old reply from another address (wrong source), and
    towards the daemon an old SYNC (replayed) and one with a follow-up t4 moved by +25 ms (forged)."""

    def __init__(self, daemon_udp_port: int) -> None:
        self.daemon = ("127.0.0.1", daemon_udp_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = int(self.sock.getsockname()[1])
        self.stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.stranger.bind(("127.0.0.1", 0))
        self.master: tuple[str, int] | None = None
        self.syncs: list[bytes] = []
        self.replies: list[bytes] = []
        self.injected = 0
        self._run = True
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while self._run:
            try:
                data, addr = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            if addr == self.daemon and self.master is not None:
                self.sock.sendto(_shift(data, T2_AT, 25_000_000), self.master)  # forged, before the real one
                forged_reject = SyncPacket(SyncKind.REJECT, 0, 0, version=99).pack(b"not the key")
                self.sock.sendto(forged_reject[:8] + data[8:-32] + forged_reject[-32:], self.master)
                self.sock.sendto(data, self.master)
                self.sock.sendto(data, self.master)  # duplicate: replayed
                if len(self.replies) > 5:
                    self.sock.sendto(self.replies[-5], self.master)  # old: replayed
                    self.stranger.sendto(self.replies[-3], self.master)  # wrong source
                self.replies.append(data)
                self.injected += 5
            elif addr != self.daemon:
                self.master = addr
                self.sock.sendto(data, self.daemon)
                if len(self.syncs) > 3:
                    self.sock.sendto(self.syncs[-3], self.daemon)  # replayed
                self.sock.sendto(_shift(data, PREV_T4_AT, 25_000_000), self.daemon)  # forged follow-up
                self.syncs.append(data)

    def close(self) -> None:
        self._run = False
        self._thread.join(timeout=2)
        self.sock.close()
        self.stranger.close()


def test_forged_replayed_and_wrong_source_sync_packets_are_counted_never_applied(daemon: RunningDaemon) -> None:
    """Two links to one daemon (offset 1.5 s, +80 ppm): one honest, one through the attacker. The attacked
    estimate stays within the honest one's error (both ≤ 0.5 ms; the injected +25 ms would show as 12.5 ms),
    a forged REJECT marks nothing incompatible, every refused datagram is counted on both ends and alerted, and
    the exchanges the daemon recorded into a take during the attack fit the truth."""
    attacker = SyncAttacker(daemon.udp_port)
    clock = daemon.daemon.clock
    rig = RigConfig(
        sensors=(
            DaemonEndpoint(sensor_id="honest", port=daemon.port, udp_port=daemon.udp_port, token=TOKEN),
            DaemonEndpoint(sensor_id="attacked", port=daemon.port, udp_port=attacker.port, token=TOKEN),
        )
    )

    async def scenario() -> tuple[dict[str, list[float]], dict[str, float], list[dict[str, object]]]:
        errors: dict[str, list[float]] = {"honest": [], "attacked": []}
        drift: dict[str, float] = {}
        async with SensorManager(rig, poll_interval_s=0.3, sync_interval_s=0.01) as m:
            assert await m.wait_online(10)
            assert await m.wait_synced(15, min_exchanges=100), {k: v.estimator.estimate() for k, v in m.links.items()}
            r = httpx.post(
                f"http://127.0.0.1:{daemon.port}/api/v1/captures/start",
                headers=HEADERS,
                json={"capture": "take-1", "t_master_ns": time.time_ns()},
            )
            assert r.status_code == 200, r.text
            for _ in range(6):
                await asyncio.sleep(0.4)
                now = time.time_ns()
                for sid, link in m.links.items():
                    model = link.estimator.model
                    assert model is not None
                    errors[sid].append(abs(model.to_sensor(now) - clock.host_to_sensor(now)) / 1e6)
                    drift[sid] = model.drift_ppm
            r = httpx.post(
                f"http://127.0.0.1:{daemon.port}/api/v1/captures/stop",
                headers=HEADERS,
                json={"capture": "take-1", "t_master_ns": time.time_ns()},
                timeout=20,
            )
            assert r.status_code == 200, r.text
            await asyncio.sleep(0.5)  # one more status poll carries the daemon's counts
            for link in m.links.values():  # bound to the interface towards the daemon, not every interface
                assert link.sync is not None and link.sync.bound is not None
                assert link.sync.bound[0] == "127.0.0.1", link.sync.bound
            return errors, drift, m.sensors()

    try:
        errors, drift, sensors = asyncio.run(scenario())
    finally:
        attacker.close()
    honest, attacked = max(errors["honest"]), max(errors["attacked"])
    assert attacker.injected > 100, attacker.injected
    assert honest <= 0.5 and attacked <= 0.5, f"offset errors: honest {honest:.3f} ms, attacked {attacked:.3f} ms"
    assert attacked <= honest + 0.2, f"attacked {attacked:.3f} ms vs honest {honest:.3f} ms: forged data applied?"
    assert abs(drift["attacked"] - drift["honest"]) < 100.0, drift  # the forged +25 ms would be thousands of ppm
    by_id = {str(s["sensor_id"]): s for s in sensors}
    bad = by_id["attacked"]
    assert bad["state"] in ("online", "recording"), bad  # a forged REJECT must not make it "incompatible"
    master_counts = bad["sync_refused"]
    assert isinstance(master_counts, dict)
    assert master_counts["forged"] > 50 and master_counts["replayed"] > 50 and master_counts["wrong_source"] > 20, (
        master_counts
    )
    assert by_id["honest"]["sync_refused"] == {"forged": 0, "replayed": 0, "wrong_source": 0}, by_id["honest"]
    d = bad["daemon"]
    assert isinstance(d, dict)
    assert d["sync_refused"]["forged"] > 50 and d["sync_refused"]["replayed"] > 50, d["sync_refused"]
    alerts = [a["message"] for a in sensor_alerts(sensors) if a["sensor_id"] == "attacked"]
    assert any("clock-sync packets refused" in a for a in alerts), alerts
    # What the daemon wrote into the take: only honest exchanges (a forged follow-up would be 12.5 ms off).
    path = daemon.daemon.config.data_dir / "captures" / "take-1" / "k3.mcap"
    ex = read_clock_exchanges(path)
    assert len(ex) > 50, len(ex)
    arr = np.array([(e.t1_master_ns, e.t2_sensor_ns, e.t3_sensor_ns, e.t4_master_ns) for e in ex], np.int64)
    t1, t2, t3, t4 = arr.T
    true_offset = np.array([clock.host_to_sensor(int(t)) - int(t) for t in t1], np.int64)
    err_ms = np.abs((t2 - t1 - (t4 - t3)) / 2 - true_offset) / 1e6
    delay_ms = ((t4 - t1) - (t3 - t2)) / 2e6
    assert np.all(err_ms <= delay_ms + 0.05), f"recorded exchange off by {err_ms.max():.3f} ms"
    model = fit_clock_model(list(ex))
    now = time.time_ns()
    assert abs(model.to_sensor(now) - clock.host_to_sensor(now)) / 1e6 <= 0.5


def test_daemon_answers_only_authentic_fresh_syncs(daemon: RunningDaemon) -> None:
    """A forged SYNC gets no answer (no reflector), a replay of an answered one neither; both are counted."""
    from app.protocol import sync_key

    key = sync_key(TOKEN)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.3)
        good = SyncPacket(SyncKind.SYNC, 1, time.time_ns(), session=42).pack(key)
        s.sendto(good, ("127.0.0.1", daemon.udp_port))
        reply = SyncPacket.unpack(s.recvfrom(SYNC_PACKET_BYTES)[0], key)
        assert reply.kind == SyncKind.REPLY and reply.session == 42 and reply.epoch != 0
        for data in (good, SyncPacket(SyncKind.SYNC, 2, time.time_ns(), session=42).pack(b"guess")):
            s.sendto(data, ("127.0.0.1", daemon.udp_port))
            with pytest.raises(TimeoutError):
                s.recvfrom(SYNC_PACKET_BYTES)
    st = daemon.daemon.status()
    assert (st.sync_forged, st.sync_replayed) == (1, 1), st
