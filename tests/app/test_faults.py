"""Fault injection with real processes: the studio killed mid-take and mid-transfer then restarted (also for
longer than the daemon's watchdog), a daemon killed (SIGKILL) or frozen (SIGSTOP) mid-take, a 30 s network outage
during a transfer, a real full disk on one daemon mid-take, forged and replayed clock-sync packets during a take,
a connection flood on a daemon during a take, damaged recordings.

Each test counts the durable frames lost (frames a daemon reported flushed before the fault that are not in the
session's file afterwards: always 0) and checks that the take ends in a state the console explains in words.
Short takes, two small simulated sensors (``resolution_scale`` 0.125).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml

from app.master import CaptureController, DaemonClient, DaemonEndpoint, RigConfig, SensorManager, TransferManager
from app.protocol import PROTOCOL_VERSION, CaptureFile
from kinemesh_core.recording import check_recording
from tests._daemon_fixtures import TOKEN, DaemonProcess, daemon_process, running
from tests._studio_fixtures import PASSWORD, Studio, start_studio, wait_for
from tests.app.daemon.test_resilience import _private_tmpfs_works

ROOT = Path(__file__).resolve().parents[2]
H = {"Authorization": f"Bearer {TOKEN}", "X-Kinemesh-Protocol": str(PROTOCOL_VERSION)}


# -- a small TCP proxy that throttles file downloads and drops the network on cue --------------------------------
class FaultProxy:
    """Forwards 127.0.0.1:``port`` to a daemon. Connections that download a file (``/file`` in the request) are
    throttled to ``file_bps`` bytes/s when set; after ``drop_after`` file bytes the network goes down for
    ``outage_s`` seconds: open connections are cut and new ones closed at once (a pulled cable, then back)."""

    def __init__(self, target_port: int, *, file_bps: float | None = None) -> None:
        self.target = ("127.0.0.1", target_port)
        self.file_bps = file_bps
        self.drop_after: int | None = None
        self.outage_s = 0.0
        self.file_bytes = 0
        self.down_until = 0.0
        self.outages: list[tuple[float, float]] = []  # (start, end) monotonic
        self._conns: set[socket.socket] = set()
        self._lock = threading.Lock()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.port = int(self.sock.getsockname()[1])
        self._run = True
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def down(self) -> bool:
        return time.monotonic() < self.down_until

    def _go_down(self) -> None:
        now = time.monotonic()
        self.down_until = now + self.outage_s
        self.outages.append((now, self.down_until))
        self.drop_after = None
        for c in list(self._conns):
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)

    def _accept(self) -> None:
        while self._run:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            if self.down:
                c.close()
                continue
            threading.Thread(target=self._serve, args=(c,), daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        try:
            upstream = socket.create_connection(self.target)
        except OSError:
            client.close()
            return
        with self._lock:
            self._conns.update((client, upstream))
        is_file = threading.Event()

        def pump_up() -> None:
            try:
                while b := client.recv(65536):
                    if b"/file " in b:
                        is_file.set()
                    upstream.sendall(b)
            except OSError:
                pass

        threading.Thread(target=pump_up, daemon=True).start()
        try:
            while b := upstream.recv(16384):
                if is_file.is_set():
                    if self.file_bps:
                        time.sleep(len(b) / self.file_bps)
                    with self._lock:
                        self.file_bytes += len(b)
                        drop = self.drop_after is not None and self.file_bytes >= self.drop_after
                    if drop:
                        self._go_down()
                        break
                client.sendall(b)
        except OSError:
            pass
        finally:
            with self._lock:
                self._conns.difference_update((client, upstream))
            for s in (client, upstream):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()

    def close(self) -> None:
        self._run = False
        self.sock.close()


# -- helpers ---------------------------------------------------------------------------------------------------------
def _rig_yaml(path: Path, endpoints: list[tuple[str, int, int]]) -> Path:
    """A rig file: (sensor id, HTTP port, UDP clock-sync port) per daemon."""
    sensors = [{"sensor_id": s, "port": p, "udp_port": u, "token": TOKEN} for s, p, u in endpoints]
    path.write_text(yaml.safe_dump({"sensors": sensors}))
    return path


class Api:
    def __init__(self, studio: Studio, token: str) -> None:
        self.url = studio.url + "/api/v1"
        self.h = {"Authorization": f"Bearer {token}"}

    def get(self, path: str) -> Any:
        r = httpx.get(self.url + path, headers=self.h, timeout=10)
        r.raise_for_status()
        return r.json()

    def post(self, path: str, body: Any = None) -> httpx.Response:
        return httpx.post(self.url + path, headers=self.h, json=body, timeout=30)

    def capture(self, session_id: int, name: str) -> dict[str, Any]:
        caps = {c["name"]: c for c in self.get(f"/sessions/{session_id}")["captures"]}
        return dict(caps[name])


def _login(studio: Studio) -> Api:
    if studio.setup_token:
        r = httpx.post(f"{studio.url}/api/v1/auth/setup", timeout=10,
                       json={"setup_token": studio.setup_token, "username": "coach", "password": PASSWORD})  # fmt: skip
    else:
        r = httpx.post(f"{studio.url}/api/v1/auth/login", json={"username": "coach", "password": PASSWORD}, timeout=10)
    r.raise_for_status()
    return Api(studio, r.json()["access_token"])


def _kill(studio: Studio) -> None:
    """SIGKILL the studio: no shutdown code runs at all."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(studio.proc.pid, signal.SIGKILL)
    studio.proc.wait(timeout=20)


@contextlib.contextmanager
def _studio(data_dir: Path, rig: Path, **env: str) -> Iterator[Studio]:
    base = {**os.environ, **env}
    s = start_studio(data_dir, "--config", str(rig), base_env=base)
    try:
        yield s
    finally:
        s.stop()


def _online(api: Api, n: int) -> bool:
    return sum(s["state"] == "online" for s in api.get("/sensors")["sensors"]) == n


def _wait_durable(d: DaemonProcess, n: int, timeout_s: float = 30.0) -> int:
    def ok() -> int:
        cap = d.status().get("capture") or {}
        got = int(cap.get("frames_durable", 0))  # type: ignore[union-attr]
        return got if got >= n else 0

    return int(wait_for(ok, timeout_s, f"{d.sensor_id}: {n} durable frames"))


def _listing(d: DaemonProcess, capture: str) -> CaptureFile:
    r = httpx.get(d.url + "/captures", headers=H, timeout=5)
    return next(CaptureFile.model_validate(c) for c in r.json()["captures"] if c["capture"] == capture)


def _session_file(data_dir: Path, capture: str, sid: str) -> Path:
    (path,) = (data_dir / "sessions").glob(f"*/captures/{capture}/{sid}.mcap")
    return path


def _frames_lost(path: Path, durable_before: int, listed: CaptureFile) -> int:
    """Durable frames (reported flushed before the fault) that the session's file does not hold."""
    rep = check_recording(path)
    assert rep.error is None and rep.corrupt_chunks == 0, rep
    assert hashlib.sha256(path.read_bytes()).hexdigest() == listed.sha256, (
        "the file must be the daemon's, byte for byte"
    )
    assert rep.n_frames == listed.frames_written
    return max(0, durable_before - rep.n_frames)


# -- the studio killed -------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_studio_and_a_daemon_killed_mid_take_then_restarted_lose_no_durable_frame(tmp_path: Path) -> None:
    """SIGKILL the studio mid-take (the daemons record on, as on a real rig), then SIGKILL daemon k2 too. The
    restarted studio stops k1's capture and transfers it, says k2 is unreachable; k2 restarted, "retry transfer"
    brings its interrupted file in. The next take starts."""
    a = daemon_process(tmp_path, "k1", index=0, count=2)
    b = daemon_process(tmp_path, "k2", index=1, count=2)
    data = tmp_path / "studio"
    with running(a, b):
        rig = _rig_yaml(tmp_path / "rig.yaml", [(a.sensor_id, a.port, a.port), (b.sensor_id, b.port, b.port)])
        with _studio(data, rig) as s1:
            api = _login(s1)
            wait_for(lambda: _online(api, 2), 30, "both sensors online")
            sid = api.post("/sessions", {"name": "faults"}).json()["id"]
            r = api.post(f"/sessions/{sid}/captures", {"kind": "take"})
            assert r.status_code == 201, r.text
            take = r.json()["capture"]
            durable = {d.sensor_id: _wait_durable(d, 15) for d in (a, b)}
            _kill(s1)
        assert a.status()["state"] == "recording", "on a real rig the daemons outlive the studio"
        durable["k2"] = _wait_durable(b, durable["k2"])
        b.kill()
        with _studio(data, rig, KINEMESH_TRANSFER_RETRY_S="3") as s2:
            api = _login(s2)
            c = wait_for(lambda: (c := api.capture(sid, take))["state"] == "transfer_incomplete" and c, 60,
                         "the take ends transfer_incomplete")  # fmt: skip
            msg = c["detail"]["message"]
            assert msg.startswith("the studio restarted during this take: stopped at"), msg
            assert "k2 unreachable" in msg and "retry the transfer when the sensor is back" in msg, msg
            assert c["detail"]["missing"] == ["k2"]
            assert a.status()["state"] == "idle"
            b.start()  # k2 back: its capture is recovered as interrupted, every durable frame kept
            wait_for(lambda: _online(api, 2), 30, "k2 online again")
            r = api.post(f"/sessions/{sid}/captures/{take}/retry-transfer")
            assert r.status_code == 202, r.text
            c = wait_for(lambda: (c := api.capture(sid, take))["state"] == "transferred" and c, 60, "transferred")
            assert "transfer retried by the operator" in c["detail"]["message"], c["detail"]
            lost = {
                d.sensor_id: _frames_lost(_session_file(data, take, d.sensor_id), n, _listing(d, take))
                for d, n in ((a, durable["k1"]), (b, durable["k2"]))
            }
            assert lost == {"k1": 0, "k2": 0}, lost
            assert _listing(b, take).state == "interrupted" and _listing(a, take).state == "complete"
            assert not list((data / "sessions").glob("*/captures/*/*.part"))
            r = api.post(f"/sessions/{sid}/captures", {"kind": "take"})  # the rig is free for the next take
            assert r.status_code == 201, r.text
            assert api.post(f"/sessions/{sid}/captures/{r.json()['capture']}/stop").status_code == 200


@pytest.mark.slow
def test_studio_killed_mid_transfer_resumes_it_byte_identical_after_restart(tmp_path: Path) -> None:
    a = daemon_process(tmp_path, "k1", index=0, count=1)
    data = tmp_path / "studio"
    with running(a):
        proxy = FaultProxy(a.port, file_bps=60_000)  # a slow link: the kill lands mid-transfer
        try:
            rig = _rig_yaml(tmp_path / "rig.yaml", [("k1", proxy.port, a.port)])
            with _studio(data, rig) as s1:
                api = _login(s1)
                wait_for(lambda: _online(api, 1), 30, "the sensor online")
                sid = api.post("/sessions", {"name": "faults"}).json()["id"]
                take = api.post(f"/sessions/{sid}/captures", {"kind": "take"}).json()["capture"]
                _wait_durable(a, 45)
                assert api.post(f"/sessions/{sid}/captures/{take}/stop").status_code == 200
                listed = _listing(a, take)
                assert listed.size_bytes > 150_000, listed.size_bytes

                def part_size() -> int:
                    parts = list((data / "sessions").glob(f"*/captures/{take}/k1.mcap.part"))
                    n = parts[0].stat().st_size if parts else 0
                    return n if n >= 60_000 else 0

                at_kill = wait_for(part_size, 30, "a partial download", poll_s=0.1)
                _kill(s1)
            assert at_kill < listed.size_bytes
            proxy.file_bps = None
            with _studio(data, rig) as s2:
                api = _login(s2)
                c = wait_for(lambda: (c := api.capture(sid, take))["state"] == "transferred" and c, 60, "transferred")
                assert c["detail"]["message"].startswith("transfer resumed after the studio restarted"), c["detail"]
                (resumed_at,) = c["detail"]["resumed"]["k1"]
                assert resumed_at >= at_kill > 0, (resumed_at, at_kill)  # resumed, not started over
                assert _frames_lost(_session_file(data, take, "k1"), listed.frames_written, listed) == 0
                assert not list((data / "sessions").glob("*/captures/*/*.part"))
        finally:
            proxy.close()


# -- a daemon frozen, the network down ------------------------------------------------------------------------------
def _endpoint(sid: str, port: int, udp_port: int = 0) -> DaemonEndpoint:
    return DaemonEndpoint(sensor_id=sid, port=port, udp_port=udp_port, token=TOKEN)


def test_daemon_frozen_mid_take_sigstop_loses_no_durable_frame(tmp_path: Path) -> None:
    a = daemon_process(tmp_path, "k1", index=0, count=1)

    async def scenario() -> tuple[int, Any, Any, list[str]]:
        rig = RigConfig(sensors=(_endpoint("k1", a.port),))
        async with SensorManager(rig, poll_interval_s=0.2, max_backoff_s=0.5) as m:
            assert await m.wait_online(20)
            ctl = CaptureController(m, transfers=TransferManager(retry_for_s=30, backoff_s=0.2))
            assert (await ctl.start("take-001")).ok
            durable = await asyncio.to_thread(_wait_durable, a, 15)
            assert a.proc is not None
            os.kill(a.proc.pid, signal.SIGSTOP)  # frozen: answers nothing, records nothing
            link = m.links["k1"]
            try:
                end = time.monotonic() + 15
                while link.state != "offline" and time.monotonic() < end:
                    await asyncio.sleep(0.1)
                assert link.state == "offline", link.state
            finally:
                os.kill(a.proc.pid, signal.SIGCONT)
            assert await m.wait_online(15), link.message
            await asyncio.sleep(0.5)
            stop = await ctl.stop("take-001")
            asm = await ctl.assemble(tmp_path / "session", "take-001")
            return durable, stop, asm, [s for _, s in link.transitions]

    with running(a):
        durable, stop, asm, states = asyncio.run(scenario())
        listed = _listing(a, "take-001")
    assert "offline" in states and states[-1] in ("online", "recording"), states
    assert stop.ok and stop.sensors[0].file.state == "complete", stop
    assert asm.ok, asm
    assert _frames_lost(tmp_path / "session" / "captures" / "take-001" / "k1.mcap", durable, listed) == 0


@pytest.mark.slow
def test_transfer_waits_out_a_30_s_network_outage_and_resumes_byte_identical(tmp_path: Path) -> None:
    a = daemon_process(tmp_path, "k1", index=0, count=1)
    with running(a):
        httpx.post(a.url + "/captures/start", headers=H, json={"capture": "take-001", "t_master_ns": 1})
        _wait_durable(a, 40)
        r = httpx.post(a.url + "/captures/stop", headers=H, json={"capture": "take-001", "t_master_ns": 2}, timeout=30)
        info = CaptureFile.model_validate(r.json()["file"])
        assert info.size_bytes > 100_000, info.size_bytes
        proxy = FaultProxy(a.port, file_bps=400_000)
        proxy.drop_after, proxy.outage_s = info.size_bytes // 3, 30.0
        seen: list[str] = []

        async def go() -> Any:
            client = DaemonClient(_endpoint("k1", proxy.port))
            tm = TransferManager(retry_for_s=120, backoff_s=0.5, max_backoff_s=8)
            try:
                job = asyncio.ensure_future(tm.download_all([(client, info, tmp_path / "got" / "k1.mcap")]))
                while not job.done():
                    p = tm.progress.get(("take-001", "k1"))
                    if p is not None and p.state == "waiting":
                        seen.append(p.message())
                    await asyncio.sleep(0.25)
                return (await job)[0]
            finally:
                await client.aclose()

        try:
            t0 = time.monotonic()
            res = asyncio.run(go())
            elapsed = time.monotonic() - t0
        finally:
            proxy.close()
    assert len(proxy.outages) == 1 and elapsed >= 30, (proxy.outages, elapsed)
    assert res.ok, res
    assert res.resumed_from and min(res.resumed_from) > 0, res.resumed_from  # every retry resumed, none started over
    assert any(m.startswith("waiting for k1 (retry in") for m in seen), seen[:3]
    data = (tmp_path / "got" / "k1.mcap").read_bytes()
    assert len(data) == info.size_bytes and hashlib.sha256(data).hexdigest() == info.sha256
    assert _frames_lost(tmp_path / "got" / "k1.mcap", info.frames_durable, info) == 0


# -- damaged files -----------------------------------------------------------------------------------------------
def test_damaged_recordings_are_found_before_any_work(tmp_path: Path) -> None:
    """The real command line on a session whose take has a 0-byte and a garbage recording: exit 2 within seconds,
    one line on stderr, one JSON object with --json; ``inspect`` (CRCs by default) names the damage."""
    from tests.app.commands.test_process import _session_with_init

    s = _session_with_init(tmp_path / "s", ("k1", "k2", "k3"))
    (s / "captures" / "take-001" / "k2.mcap").write_bytes(b"")
    (s / "captures" / "take-001" / "k3.mcap").write_bytes(os.urandom(50_000))
    cli = [sys.executable, "-m", "app.cli"]
    t0 = time.monotonic()
    p = subprocess.run([*cli, "process", str(s), "--take", "take-001", "--model", "synthetic", "--json"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)  # fmt: skip
    dt = time.monotonic() - t0
    assert p.returncode == 2 and dt < 60, (p.returncode, dt, p.stderr[-2000:])
    assert "Traceback" not in p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("kinemesh process: only 1 of 3 sensors have usable recordings (2 needed)"), last
    import json

    assert json.loads(p.stdout)["error"].startswith("only 1 of 3")
    q = subprocess.run([*cli, "inspect", str(s), "--strict"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert q.returncode == 1 and "no problems found" not in q.stdout
    assert "k2/take-001.mcap" in q.stdout and "k3/take-001.mcap" in q.stdout, q.stdout


# -- daemons ending a take by themselves: a full disk, their watchdog ----------------------------------------------
def _start_on_tmpfs(d: DaemonProcess, mnt: Path, size: str, reserve_mb: float = 0.0) -> DaemonProcess:
    """Start daemon ``d`` with its recordings on a ``size`` tmpfs mounted at ``mnt`` in a private user + mount
    namespace (no root needed): a real disk that really fills. Without a reserve the kernel's ENOSPC ends the take,
    with one the daemon's free-space check does."""
    mnt.mkdir()
    free = ["--min-free-mb", str(max(reserve_mb, 0.01)), "--reserve-mb", str(reserve_mb)]
    args = [*d.args, "--data-dir", str(mnt / "data"), *free]
    script = f"mount -t tmpfs -o size={size} tmpfs {shlex.quote(str(mnt))} || exit 97\nexec " + shlex.join(
        [sys.executable, "-m", "app.daemon", *args]
    )
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    with d.log_path.open("ab") as log:
        d.proc = subprocess.Popen(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script],
                                  cwd=ROOT, env=env, stdout=log, stderr=log)  # fmt: skip
    d.data_dir = mnt / "data"
    wait_for(lambda: d.proc is not None and d.proc.poll() is None and _idle(d), 20, f"{d.sensor_id} on a tmpfs")
    return d


def _idle(d: DaemonProcess) -> bool:
    with contextlib.suppress(httpx.HTTPError):
        return d.status()["state"] == "idle"
    return False


def _watch_capture(d: DaemonProcess, timeout_s: float) -> tuple[int, dict[str, Any]]:
    """Poll ``d`` until its capture has ended: (the most frames it reported durable while recording, the status)."""
    durable, end = 0, time.monotonic() + timeout_s
    while time.monotonic() < end:
        st = d.status()
        cap: Any = st.get("capture")
        if cap is None:
            return durable, st
        durable = max(durable, int(cap["frames_durable"]))
        time.sleep(0.1)
    raise AssertionError(f"{d.sensor_id} still records after {timeout_s} s: {d.status()}")


@pytest.mark.slow
@pytest.mark.skipif(not _private_tmpfs_works(), reason="needs unprivileged user + mount namespaces (unshare)")
@pytest.mark.parametrize("disk", ["enospc", "reserve"])
def test_a_full_disk_on_one_daemon_mid_take_ends_the_take_everywhere_and_says_so(tmp_path: Path, disk: str) -> None:
    """k3 records onto a real small disk (a tmpfs) until ``enospc``: the kernel refuses a write (512 KiB, no
    reserve to warn it), or ``reserve``: its free space falls below the daemon's 1.6 MiB reserve (2 MiB disk).
    Within a few seconds the studio stops the take on k1 too, transfers both files and shows k3's sentence
    ("disk full on k3 at HH:MM:SS, N frames kept") on the take and as a dashboard alert; every durable frame of
    both is in."""
    a = daemon_process(tmp_path, "k1", index=0, count=2)
    b = daemon_process(tmp_path, "k3", index=1, count=2)
    data = tmp_path / "studio"
    with running(a):
        if disk == "enospc":
            _start_on_tmpfs(b, tmp_path / "disk", "512k")
        else:
            _start_on_tmpfs(b, tmp_path / "disk", "2m", reserve_mb=1.6)
        try:
            rig = _rig_yaml(tmp_path / "rig.yaml", [(a.sensor_id, a.port, a.port), (b.sensor_id, b.port, b.port)])
            with _studio(data, rig) as s:
                api = _login(s)
                wait_for(lambda: _online(api, 2), 30, "both sensors online")
                sid = api.post("/sessions", {"name": "faults"}).json()["id"]
                r = api.post(f"/sessions/{sid}/captures", {"kind": "take"})
                assert r.status_code == 201 and r.json()["sensors"] == ["k1", "k3"], r.text
                take = r.json()["capture"]
                durable_k3, st = _watch_capture(b, 40)
                t_full = time.monotonic()
                m = re.fullmatch(r"disk full on k3 at \d\d:\d\d:\d\d, (\d+) frames kept( \(.+ reserve\))?", st["alert"])
                assert m and int(m.group(1)) >= 5 and bool(m.group(2)) == (disk == "reserve"), st
                durable_k1, _ = _watch_capture(a, 10)  # the studio stops k1 by itself
                wait_for(lambda: api.get(f"/sessions/{sid}")["recording"] is None, 10, "the take no longer recording")
                noticed_s = time.monotonic() - t_full
                c = wait_for(lambda: (c := api.capture(sid, take))["state"] == "transferred" and c, 60, "transferred")
                msg = c["detail"]["message"]
                assert msg.startswith(st["alert"] + "; the studio stopped k1 at "), msg
                assert msg.endswith("transferred and verified"), msg
                alerts = [x["message"] for x in api.get("/sensors")["alerts"]]
                assert any(x.startswith(f"sensor k3: {st['alert']}: free space on k3") for x in alerts), alerts
                lost = {
                    d.sensor_id: _frames_lost(_session_file(data, take, d.sensor_id), n, _listing(d, take))
                    for d, n in ((a, durable_k1), (b, durable_k3))
                }
                assert lost == {"k1": 0, "k3": 0}, lost
                assert _listing(b, take).frames_written == int(m.group(1))
                assert noticed_s <= 5.0, f"the studio took {noticed_s:.1f} s to notice"
        finally:
            b.kill()


@pytest.mark.slow
def test_studio_down_longer_than_the_daemon_watchdog_says_the_daemon_ended_the_take(tmp_path: Path) -> None:
    """The studio is SIGKILLed mid-take and stays down past the daemon's ``--master-timeout-s`` (2 s): the daemon
    ends the capture itself; the restarted studio transfers it and says the daemon ended it, in its words."""
    a = daemon_process(tmp_path, "k1", index=0, count=1, extra=["--master-timeout-s", "2"])
    data = tmp_path / "studio"
    with running(a):
        rig = _rig_yaml(tmp_path / "rig.yaml", [(a.sensor_id, a.port, a.port)])
        with _studio(data, rig) as s1:
            api = _login(s1)
            wait_for(lambda: _online(api, 1), 30, "the sensor online")
            sid = api.post("/sessions", {"name": "faults"}).json()["id"]
            take = api.post(f"/sessions/{sid}/captures", {"kind": "take"}).json()["capture"]
            durable = _wait_durable(a, 10)
            _kill(s1)
        time.sleep(3.5)  # silence: a status request carries the token and would count as word from the master
        _, st = _watch_capture(a, 1)
        assert st["alert"].startswith("capture ended by the daemon: no word from the master for 2 s"), st
        with _studio(data, rig) as s2:
            api = _login(s2)
            c = wait_for(lambda: (c := api.capture(sid, take))["state"] == "transferred" and c, 60, "transferred")
            msg = c["detail"]["message"]
            assert msg.startswith(f"the sensors ended this take while the studio was down: k1: {st['alert']}"), msg
            assert "stopped at" not in msg, msg
            listed = _listing(a, take)
            assert listed.state == "interrupted" and listed.reason == st["alert"], listed
            assert _frames_lost(_session_file(data, take, "k1"), durable, listed) == 0


# -- strangers on the network: forged clock sync, a connection flood ------------------------------------------------
@pytest.mark.slow
def test_forged_and_replayed_sync_packets_during_a_take_change_no_clock_and_raise_an_alert(tmp_path: Path) -> None:
    """Every clock-sync datagram between the studio and k1 (clock 1.5 s ahead) passes a relay that also forges
    and replays packets both ways (each would move the estimate by 12.5 ms). The studio's estimate and the
    exchanges recorded in the take stay within 0.5 ms of the truth, the dashboard says packets were refused, and
    the take is transferred whole."""
    from kinemesh_core.clock import fit_clock_model
    from kinemesh_core.recording import read_clock_exchanges
    from tests.app.daemon.test_sync_auth import SyncAttacker

    a = daemon_process(tmp_path, "k1", index=0, count=1, offset_s=1.5)
    data = tmp_path / "studio"
    with running(a):
        attacker = SyncAttacker(a.port)
        try:
            rig = _rig_yaml(tmp_path / "rig.yaml", [(a.sensor_id, a.port, attacker.port)])
            with _studio(data, rig) as s:
                api = _login(s)

                def synced() -> Any:
                    (k1,) = api.get("/sensors")["sensors"]
                    return k1["state"] == "online" and (k1["clock"].get("n_exchanges") or 0) >= 40 and k1

                wait_for(synced, 30, "k1 online and synced")
                sid = api.post("/sessions", {"name": "faults"}).json()["id"]
                take = api.post(f"/sessions/{sid}/captures", {"kind": "take"}).json()["capture"]
                durable = _wait_durable(a, 30)
                (k1,) = api.get("/sensors")["sensors"]
                assert api.post(f"/sessions/{sid}/captures/{take}/stop").status_code == 200
                c = wait_for(lambda: (c := api.capture(sid, take))["state"] == "transferred" and c, 60, "transferred")
                assert c["detail"]["message"] == "transferred and verified", c["detail"]
                alerts = [x["message"] for x in api.get("/sensors")["alerts"]]
        finally:
            attacker.close()
        listed = _listing(a, take)
    assert attacker.injected > 100, attacker.injected
    assert k1["state"] == "recording", k1  # a forged REJECT must not make it "incompatible"
    assert abs(k1["clock"]["offset_ns"] - 1.5e9) <= 0.5e6 and abs(k1["clock"]["drift_ppm"]) < 50, k1["clock"]
    assert k1["sync_refused"]["forged"] > 20 and k1["daemon"]["sync_refused"]["forged"] > 20, k1
    assert any("clock-sync packets refused" in x and "the clock was not changed" in x for x in alerts), alerts
    path = _session_file(data, take, "k1")
    model = fit_clock_model(list(read_clock_exchanges(path)))
    now = time.time_ns()
    assert abs(model.to_sensor(now) - now - 1.5e9) <= 0.5e6, "the take's stored clock model moved"
    assert _frames_lost(path, durable, listed) == 0


@pytest.mark.slow
def test_a_connection_flood_on_a_daemon_during_a_take_does_not_stop_the_take(tmp_path: Path) -> None:
    """200 idle connections and 10 that send their request head a byte at a time are held on k1 from mid-take
    until its file is transferred: the studio keeps k1 recording (never offline), stops and transfers the take."""
    a = daemon_process(tmp_path, "k1", index=0, count=1)
    data = tmp_path / "studio"
    held: list[socket.socket] = []
    stop_slow = threading.Event()

    def slow_header(sock: socket.socket) -> None:
        with contextlib.suppress(OSError):
            for ch in b"GET /api/v1/status HTTP/1.1\r\nHost: k1\r\n":
                if stop_slow.wait(0.2):
                    return
                sock.send(bytes([ch]))

    with running(a):
        rig = _rig_yaml(tmp_path / "rig.yaml", [(a.sensor_id, a.port, a.port)])
        with _studio(data, rig) as s:
            api = _login(s)
            wait_for(lambda: _online(api, 1), 30, "the sensor online")
            sid = api.post("/sessions", {"name": "faults"}).json()["id"]
            take = api.post(f"/sessions/{sid}/captures", {"kind": "take"}).json()["capture"]
            _wait_durable(a, 10)
            try:
                for i in range(210):
                    sock = socket.create_connection(("127.0.0.1", a.port), timeout=5)
                    held.append(sock)
                    if i >= 200:
                        threading.Thread(target=slow_header, args=(sock,), daemon=True).start()
                states = []
                for _ in range(8):  # 4 s under the flood
                    time.sleep(0.5)
                    (k1,) = api.get("/sensors")["sensors"]
                    states.append(k1["state"])
                durable = int(_listing(a, take).frames_durable)
                r = api.post(f"/sessions/{sid}/captures/{take}/stop")
                assert r.status_code == 200 and r.json()["stopped"] == {"k1": "complete"}, r.text
                c = wait_for(lambda: (c := api.capture(sid, take))["state"] == "transferred" and c, 60, "transferred")
            finally:
                stop_slow.set()
                for sock in held:
                    sock.close()
            assert c["detail"]["message"] == "transferred and verified", c["detail"]
            assert set(states) == {"recording"}, states
            listed = _listing(a, take)
            assert listed.state == "complete", listed
            assert _frames_lost(_session_file(data, take, "k1"), durable, listed) == 0
