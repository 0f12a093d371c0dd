"""The daemon under bad luck and strangers: connection floods, a crashing stop, a silent master, failing disks,
and restarts that must say why they cannot start (real servers and processes on loopback)."""

from __future__ import annotations

import errno
import os
import re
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

import kinemesh_core.recording as recording
from app.daemon.recorder import CaptureRecorder
from app.daemon.runner import RunningDaemon
from kinemesh_core.recording import check_recording, iter_frames
from tests._daemon_fixtures import HEADERS, ROOT, TOKEN, free_port, inproc_daemon


def make_daemon(tmp_path: Path, **kw: Any) -> RunningDaemon:
    return inproc_daemon(tmp_path / "data", **kw)


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[RunningDaemon]:
    rd = make_daemon(tmp_path, header_timeout_s=2.0, master_timeout_s=1.5)
    yield rd
    rd.stop()


def url(rd: RunningDaemon, path: str) -> str:
    return f"http://127.0.0.1:{rd.port}/api/v1{path}"


def start(rd: RunningDaemon, name: str) -> None:
    r = httpx.post(url(rd, "/captures/start"), headers=HEADERS, json={"capture": name, "t_master_ns": time.time_ns()})
    assert r.status_code == 200, r.text


def stop(rd: RunningDaemon, name: str) -> dict[str, Any]:
    r = httpx.post(
        url(rd, "/captures/stop"), headers=HEADERS, json={"capture": name, "t_master_ns": time.time_ns()}, timeout=20
    )
    assert r.status_code == 200, r.text
    f: dict[str, Any] = r.json()["file"]
    return f


def wait_durable(rd: RunningDaemon, n: int, timeout_s: float = 15.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        c = rd.daemon.status().capture
        if c is not None and c.frames_durable >= n:
            return
        time.sleep(0.05)
    raise AssertionError(f"the capture did not reach {n} durable frames in {timeout_s} s")


def wait_idle(rd: RunningDaemon, timeout_s: float = 10.0) -> None:
    """Wait (through the engine, not HTTP: an HTTP poll is word from the master) until no capture runs."""
    end = time.monotonic() + timeout_s
    while rd.daemon.status().capture is not None and time.monotonic() < end:
        time.sleep(0.05)
    st = rd.daemon.status()
    assert st.capture is None and st.state.value == "idle", st


# -- connection floods ------------------------------------------------------------------------------------------


def test_master_is_served_while_100_idle_and_slow_header_connections_are_held(daemon: RunningDaemon) -> None:
    """100 idle connections and 10 that send their request head a byte every 0.2 s: the master's authorized
    /status answers within 1 s on fresh connections and on its kept-alive one, a take starts and stops, and the
    strangers' connections are closed (evicted, or by the 2 s header deadline)."""
    keep = httpx.Client(headers=HEADERS, timeout=5)
    assert keep.get(url(daemon, "/status")).status_code == 200  # the master's kept-alive connection, now trusted
    idle = [socket.create_connection(("127.0.0.1", daemon.port)) for _ in range(100)]
    slow = [socket.create_connection(("127.0.0.1", daemon.port)) for _ in range(10)]
    stop_slow = threading.Event()

    def trickle() -> None:
        head = b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"a" * 200
        for i in range(len(head)):
            if stop_slow.is_set():
                return
            for s in slow:
                try:
                    s.send(head[i : i + 1])
                except OSError:
                    pass
            time.sleep(0.2)

    t = threading.Thread(target=trickle, daemon=True)
    t.start()
    try:
        time.sleep(0.3)
        for _ in range(5):
            t0 = time.monotonic()
            r = httpx.get(url(daemon, "/status"), headers=HEADERS, timeout=5)  # a new connection each time
            dt = time.monotonic() - t0
            assert r.status_code == 200 and dt < 1.0, f"fresh connection: {r.status_code} after {dt:.2f} s"
            t0 = time.monotonic()
            r = keep.get(url(daemon, "/status"))
            dt = time.monotonic() - t0
            assert r.status_code == 200 and dt < 1.0, f"kept-alive connection: {r.status_code} after {dt:.2f} s"
        start(daemon, "under-flood")
        wait_durable(daemon, 5)
        f = stop(daemon, "under-flood")
        assert f["state"] == "complete" and f["frames_written"] >= 5, f
        # Every stranger's connection is closed within the header deadline (+ slack for a busy machine).
        end = time.monotonic() + 6.0
        open_left = list(idle + slow)
        while open_left and time.monotonic() < end:
            still = []
            for s in open_left:
                s.settimeout(0.01)
                try:
                    if s.recv(1) != b"":
                        still.append(s)
                except TimeoutError:
                    still.append(s)
                except OSError:
                    pass
            open_left = still
        assert not open_left, f"{len(open_left)} of 110 stranger connections still open"
        g = daemon.guard
        assert g is not None and g.evicted + g.closed_slow >= 110, (g.evicted, g.closed_slow)
        assert keep.get(url(daemon, "/status")).status_code == 200, "the master's connection must survive"
    finally:
        stop_slow.set()
        t.join(timeout=2)
        for s in idle + slow:
            s.close()
        keep.close()


# -- the capture state machine ----------------------------------------------------------------------------------


def test_a_crash_while_finishing_still_ends_the_capture_and_stop_tells_the_truth(
    daemon: RunningDaemon, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken_finish(self: CaptureRecorder, *a: object) -> None:
        raise RuntimeError("injected crash while finishing")

    start(daemon, "crash")
    wait_durable(daemon, 5)
    monkeypatch.setattr(CaptureRecorder, "_finish", broken_finish)
    f = stop(daemon, "crash")
    assert f["state"] == "interrupted" and "finishing the capture failed" in f["reason"], f
    assert f["frames_written"] >= 5
    st = daemon.daemon.status()
    assert st.capture is None and st.state.value == "idle" and "finishing the capture failed" in st.alert, st
    assert stop(daemon, "crash") == f, "a second stop answers the same outcome"
    monkeypatch.undo()
    start(daemon, "after-crash")  # the next take is not refused
    wait_durable(daemon, 3)
    assert stop(daemon, "after-crash")["state"] == "complete"


# -- the master watchdog ----------------------------------------------------------------------------------------


def test_capture_ends_without_word_from_the_master_and_a_polled_one_does_not(daemon: RunningDaemon) -> None:
    start(daemon, "polled")
    end = time.monotonic() + 3.0  # twice the 1.5 s timeout, with the studio's status polls
    while time.monotonic() < end:
        assert httpx.get(url(daemon, "/status"), headers=HEADERS).json()["state"] == "recording"
        time.sleep(0.5)
    assert stop(daemon, "polled")["state"] == "complete"

    start(daemon, "abandoned")
    wait_durable(daemon, 5)
    wait_idle(daemon, timeout_s=5.0)
    st = daemon.daemon.status()
    m = re.fullmatch(r"capture ended by the daemon: no word from the master for 1\.5 s; (\d+) frames kept", st.alert)
    assert m and st.last_stop_reason == st.alert, st
    f = stop(daemon, "abandoned")  # the studio comes back: its stop answers the outcome
    assert f["state"] == "interrupted" and f["reason"] == st.alert and f["sha256"], f
    path = daemon.daemon.config.data_dir / "captures" / "abandoned" / "k3.mcap"
    assert check_recording(path).error is None and not check_recording(path).truncated, "closed with its footer"
    assert len(list(iter_frames(path))) == f["frames_written"] == int(m.group(1))


# -- write failures ---------------------------------------------------------------------------------------------


class FailingFile:
    """A file object that writes normally until ``budget`` bytes, then writes part of the next block (a torn
    write) and raises ``OSError(code)`` on every later write: a disk that fills or fails mid-chunk."""

    def __init__(self, f: Any, budget: int, code: int) -> None:
        self._f, self.budget, self.code = f, budget, code

    def write(self, b: bytes | memoryview) -> int:
        if self.budget <= 0:
            raise OSError(self.code, os.strerror(self.code))
        if len(b) > self.budget:
            self._f.write(bytes(b)[: self.budget])
            self._f.flush()
            self.budget = 0
            raise OSError(self.code, os.strerror(self.code))
        self.budget -= len(b)
        return int(self._f.write(b))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)


@pytest.mark.parametrize(
    ("code", "sentence"),
    [
        (errno.ENOSPC, r"disk full on k3 at \d\d:\d\d:\d\d, (\d+) frames kept"),
        (
            errno.EIO,
            r"write error on k3 at "
            r"\d\d:\d\d:\d\d \(Input/output error\), (\d+) frames kept",
        ),
    ],
)
def test_a_write_failure_ends_the_capture_and_keeps_every_durable_frame(
    daemon: RunningDaemon, monkeypatch: pytest.MonkeyPatch, code: int, sentence: str
) -> None:
    """The failure hits the writer's file object mid-chunk, before any reserve check could see it."""
    real = recording.RecordingWriter

    class FailingWriter(real):  # type: ignore[misc, valid-type]
        def __init__(self, *a: Any, **kw: Any) -> None:
            super().__init__(*a, **kw)
            wrapped = FailingFile(self._file, budget=60_000, code=code)
            self._file = wrapped
            self._mcap._f = wrapped

    monkeypatch.setattr(recording, "RecordingWriter", FailingWriter)
    start(daemon, "failing")
    wait_idle(daemon, timeout_s=15.0)
    st = daemon.daemon.status()
    m = re.fullmatch(sentence, st.alert)
    assert m and st.last_stop_reason == st.alert, st
    kept = int(m.group(1))
    assert kept >= 3, st.alert
    f = stop(daemon, "failing")
    assert f["state"] == "interrupted" and f["reason"] == st.alert and f["frames_written"] == kept, f
    path = daemon.daemon.config.data_dir / "captures" / "failing" / "k3.mcap"
    report = check_recording(path)
    assert f["size_bytes"] == path.stat().st_size == report.intact_bytes, (f, report)  # the torn tail was cut
    assert report.error is None and report.corrupt_chunks == 0 and report.n_frames == kept, report
    assert len(list(iter_frames(path))) == kept
    monkeypatch.undo()
    start(daemon, "after-failure")  # the disk is back: the next take records
    wait_durable(daemon, 3)
    assert stop(daemon, "after-failure")["state"] == "complete"
    assert daemon.daemon.status().alert == ""


def test_a_failure_to_create_the_capture_leaves_nothing_behind(
    daemon: RunningDaemon, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = recording.RecordingWriter

    def full(*a: Any, **kw: Any) -> Any:
        w = real(*a, **kw)
        w.close()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(recording, "RecordingWriter", full)
    r = httpx.post(url(daemon, "/captures/start"), headers=HEADERS, json={"capture": "nospace", "t_master_ns": 1})
    assert r.status_code == 507 and "disk full on k3" in r.json()["detail"], r.text
    assert not (daemon.daemon.config.data_dir / "captures" / "nospace").exists()
    monkeypatch.undo()
    start(daemon, "nospace")  # the same name works once there is space
    assert stop(daemon, "nospace")["state"] in ("complete", "failed")
    assert daemon.daemon.status().state.value == "idle"


# -- restarts ---------------------------------------------------------------------------------------------------


def run_daemon_cli(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(
        [sys.executable, "-m", "app.daemon", "--id", "k3", "--token", TOKEN, *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_start_errors_name_their_real_cause(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        r = run_daemon_cli(tmp_path, "--port", str(port), "--data-dir", str(tmp_path / "d"))
    assert r.returncode == 2 and "Address already in use" in r.stderr, r.stderr[-800:]
    assert "choose another --port" in r.stderr
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("a file where the recordings folder should be")
    r = run_daemon_cli(tmp_path, "--port", str(free_port()), "--data-dir", str(blocked))
    assert r.returncode == 2 and "cannot use the recordings folder" in r.stderr, r.stderr[-800:]
    assert "--port" not in r.stderr.splitlines()[-1], "a folder problem must not be reported as a port problem"


def test_restart_with_metadata_it_cannot_write_still_serves_and_says_why(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A daemon killed mid-take restarts on a disk that refuses writes: it starts, lists the capture as
    interrupted (from memory), says why in its alert, and the capture can still be stopped and downloaded."""
    rd = make_daemon(tmp_path)
    try:
        start(rd, "cut")
        wait_durable(rd, 5)
        meta = (rd.daemon.config.data_dir / "captures" / "cut" / "k3.json").read_text()
    finally:
        rd.stop()
    # Put back the metadata a SIGKILL would have left ("recording"), then refuse every metadata write.
    (tmp_path / "data" / "captures" / "cut" / "k3.json").write_text(meta)

    def refuse(path: Path, m: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("app.daemon.recorder.write_meta", refuse)
    monkeypatch.setattr("app.daemon.core.write_meta", refuse)
    rd = make_daemon(tmp_path)
    try:
        st = httpx.get(url(rd, "/status"), headers=HEADERS).json()
        assert "cut" in st["last_stop_reason"] and "No space left on device" in st["alert"], st
        listed = httpx.get(url(rd, "/captures"), headers=HEADERS).json()["captures"]
        assert [(c["capture"], c["state"]) for c in listed] == [("cut", "interrupted")], listed
        f = stop(rd, "cut")
        assert f["state"] == "interrupted" and f["frames_written"] >= 5, f
        assert httpx.get(url(rd, "/captures/cut/file"), headers=HEADERS).status_code == 200
    finally:
        rd.stop()


# -- a real full disk: a 1 MiB tmpfs in a private mount namespace -----------------------------------------------


def _private_tmpfs_works() -> bool:
    if sys.platform != "linux" or not Path("/usr/bin/unshare").exists():
        return False
    probe = subprocess.run(
        ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
        capture_output=True,
        timeout=20,
    )
    return probe.returncode == 0


def _child_pids(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


@pytest.mark.skipif(not _private_tmpfs_works(), reason="needs unprivileged user + mount namespaces (unshare)")
def test_a_real_full_disk_ends_the_take_and_a_restart_on_it_says_so(tmp_path: Path) -> None:
    """A daemon process records onto a 1 MiB tmpfs until the kernel answers ENOSPC (no reserve to warn it):
    the take ends by itself with every durable frame readable after download; killed, the rest of the disk filled,
    restarted on it, the daemon starts, lists the take, and refuses a new one for lack of space (not "port busy")."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    port = free_port()
    daemon_cmd = (
        f'"{sys.executable}" -m app.daemon --id k3 --port {port} --token {TOKEN} --data-dir "$1/data" '
        "--resolution-scale 0.25 --min-free-mb 0.01 --reserve-mb 0"
    )
    script = (
        'mount -t tmpfs -o size=1m tmpfs "$1" || exit 97\n'
        f"{daemon_cmd}\n"
        'head -c 10000000 /dev/zero > "$1/filler" 2>/dev/null\n'
        f"exec {daemon_cmd}\n"
    )
    log = (tmp_path / "daemon.log").open("wb")
    proc = subprocess.Popen(
        ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script, "sh", str(mnt)],
        cwd=ROOT,
        env=dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1"),
        stdout=log,
        stderr=log,
    )
    base = f"http://127.0.0.1:{port}/api/v1"

    def status(timeout_s: float = 20.0) -> dict[str, Any]:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            assert proc.poll() is None, (tmp_path / "daemon.log").read_text()[-2000:]
            try:
                r = httpx.get(base + "/status", headers=HEADERS, timeout=1)
                if r.status_code == 200 and r.json()["state"] != "starting":
                    d: dict[str, Any] = r.json()
                    return d
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise AssertionError(f"no daemon status: {(tmp_path / 'daemon.log').read_text()[-2000:]}")

    try:
        status()
        r = httpx.post(base + "/captures/start", headers=HEADERS, json={"capture": "fill-up", "t_master_ns": 1})
        assert r.status_code == 200, r.text
        end = time.monotonic() + 30
        st = status()
        while st["capture"] is not None and time.monotonic() < end:
            time.sleep(0.3)
            st = status()
        m = re.fullmatch(r"disk full on k3 at \d\d:\d\d:\d\d, (\d+) frames kept", st["alert"])
        assert m and st["state"] == "idle", st
        kept = int(m.group(1))
        assert kept >= 5, st
        r = httpx.post(
            base + "/captures/stop", headers=HEADERS, json={"capture": "fill-up", "t_master_ns": 2}, timeout=20
        )
        assert r.status_code == 200, r.text
        f = r.json()["file"]
        assert f["state"] == "interrupted" and f["frames_written"] == kept and f["reason"] == st["alert"], f
        got = tmp_path / "fill-up.mcap"
        got.write_bytes(httpx.get(base + "/captures/fill-up/file", headers=HEADERS, timeout=20).content)
        assert len(list(iter_frames(got))) == kept and check_recording(got).corrupt_chunks == 0

        (daemon1,) = _child_pids(proc.pid)
        os.kill(daemon1, 9)  # the script fills the rest of the disk and restarts the daemon on it
        end = time.monotonic() + 20
        while time.monotonic() < end:
            try:
                again = httpx.get(base + "/status", headers=HEADERS, timeout=1).json()
                if again["uptime_s"] < st["uptime_s"]:  # a new process answers
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None, (tmp_path / "daemon.log").read_text()[-2000:]
            time.sleep(0.2)
        else:
            raise AssertionError(f"the daemon did not restart: {(tmp_path / 'daemon.log').read_text()[-2000:]}")
        assert again["disk_free_bytes"] < 10 * 1024, again
        listed = httpx.get(base + "/captures", headers=HEADERS).json()["captures"]
        assert [(c["capture"], c["state"], c["frames_written"]) for c in listed] == [("fill-up", "interrupted", kept)]
        assert listed[0]["reason"] == st["alert"], "the final metadata must have reached the full disk"
        r = httpx.post(base + "/captures/start", headers=HEADERS, json={"capture": "next", "t_master_ns": 3})
        assert r.status_code == 507 and "not enough disk space" in r.json()["detail"], r.text
        assert "choose another --port" not in (tmp_path / "daemon.log").read_text()
    finally:
        for pid in _child_pids(proc.pid):
            os.kill(pid, 9)
        proc.kill()
        proc.wait(timeout=10)
        log.close()
