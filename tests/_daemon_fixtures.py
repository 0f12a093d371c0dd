"""Helpers for the daemon / master-link tests: free ports, daemon subprocesses, a cuttable TCP proxy."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx

from app.protocol import PROTOCOL_HEADER, PROTOCOL_VERSION

if TYPE_CHECKING:
    from app.daemon.runner import RunningDaemon

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "test-token-0123456789"
HEADERS = {"Authorization": f"Bearer {TOKEN}", PROTOCOL_HEADER: str(PROTOCOL_VERSION)}


def inproc_daemon(data_dir: Path, sensor_id: str = "k3", **kw: Any) -> RunningDaemon:
    """A daemon in a thread of this process (small frames, no free-space reserve), once it reports idle."""
    from app.daemon.runner import start_in_thread
    from app.daemon.settings import DaemonSettings

    s = DaemonSettings(
        sensor_id=sensor_id,
        token=TOKEN,
        data_dir=data_dir,
        port=0,
        udp_port=0,
        resolution_scale=0.125,
        min_free_bytes_start=0,
        min_free_bytes_run=0,
        **kw,
    )
    rd = start_in_thread(s)
    end = time.monotonic() + 10
    while rd.daemon.status().state.value != "idle" and time.monotonic() < end:
        time.sleep(0.02)
    return rd


def free_port() -> int:
    """A port number free for both TCP and UDP on 127.0.0.1."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
            t.bind(("127.0.0.1", 0))
            port = int(t.getsockname()[1])
            try:
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
                    u.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


@dataclass
class DaemonProcess:
    """A ``kinemesh daemon`` subprocess on loopback."""

    sensor_id: str
    port: int
    data_dir: Path
    args: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    extra: dict[str, str] = field(default_factory=dict)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/api/v1"

    def start(self, timeout_s: float = 20.0) -> DaemonProcess:
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "app.daemon", *self.args], cwd=ROOT, env=env, stdout=log, stderr=log
            )
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"daemon {self.sensor_id} exited: {self.log_path.read_text()[-2000:]}")
            try:
                r = httpx.get(self.url + "/status", headers=HEADERS, timeout=0.5)
                if r.status_code == 200 and r.json()["state"] == "idle":
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"daemon {self.sensor_id} did not come up: {self.log_path.read_text()[-2000:]}")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()  # SIGKILL: no cleanup at all
            self.proc.wait(timeout=10)

    def terminate(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def status(self) -> dict[str, object]:
        r = httpx.get(self.url + "/status", headers=HEADERS, timeout=2.0)
        r.raise_for_status()
        d: dict[str, object] = r.json()
        return d


def daemon_process(
    tmp: Path,
    sensor_id: str,
    *,
    index: int = 0,
    count: int = 4,
    scale: float = 0.125,
    offset_s: float = 0.0,
    drift_ppm: float = 0.0,
    ref_ns: int = 0,
    jitter_in_ms: float = 0.0,
    jitter_out_ms: float = 0.0,
    extra: list[str] | None = None,
) -> DaemonProcess:
    port = free_port()
    data = tmp / f"daemon-{sensor_id}"
    args = [
        "--backend",
        "sim",
        "--id",
        sensor_id,
        "--port",
        str(port),
        "--token",
        TOKEN,
        "--data-dir",
        str(data),
        "--min-free-mb",
        "1",
        "--reserve-mb",
        "0.5",
        "--sim-index",
        str(index),
        "--sim-count",
        str(count),
        "--resolution-scale",
        str(scale),
        "--clock-offset-s",
        str(offset_s),
        "--clock-drift-ppm",
        str(drift_ppm),
        "--clock-ref-ns",
        str(ref_ns),
        "--sync-jitter-in-ms",
        str(jitter_in_ms),
        "--sync-jitter-out-ms",
        str(jitter_out_ms),
        "--seed",
        str(index),
        *(extra or []),
    ]
    return DaemonProcess(sensor_id, port, data, args, tmp / f"daemon-{sensor_id}.log")


@contextlib.contextmanager
def running(*daemons: DaemonProcess) -> Iterator[tuple[DaemonProcess, ...]]:
    try:
        for d in daemons:
            d.start()
        yield daemons
    finally:
        for d in daemons:
            d.terminate()


class CuttableProxy:
    """A TCP proxy on loopback that closes each connection after ``cut_after`` bytes from the server while
    ``cuts_left`` > 0 (a dropped link mid-transfer); later connections pass through."""

    def __init__(self, target_port: int, *, cut_after: int, cuts: int = 1) -> None:
        self.target = ("127.0.0.1", target_port)
        self.cut_after = cut_after
        self.cuts_left = cuts
        self.cuts_done = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.port = int(self.sock.getsockname()[1])
        self._run = True
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while self._run:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(c,), daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        upstream = socket.create_connection(self.target)
        with self._lock:
            cut = self.cuts_left > 0
            if cut:
                self.cuts_left -= 1
        limit = self.cut_after if cut else None

        def pump_up() -> None:
            try:
                while b := client.recv(65536):
                    upstream.sendall(b)
            except OSError:
                pass

        threading.Thread(target=pump_up, daemon=True).start()
        sent = 0
        try:
            while b := upstream.recv(65536):
                if limit is not None and sent + len(b) > limit:
                    client.sendall(b[: limit - sent])
                    with self._lock:
                        self.cuts_done += 1
                    break
                client.sendall(b)
                sent += len(b)
        except OSError:
            pass
        finally:
            for s in (client, upstream):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()

    def close(self) -> None:
        self._run = False
        self.sock.close()


class SilentServer:
    """Accepts TCP connections and reads, never answers; a UDP socket on the same port that never replies."""

    def __init__(self) -> None:
        self.port = free_port()
        self.tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.tcp.bind(("127.0.0.1", self.port))
        self.tcp.listen(16)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", self.port))
        self._conns: list[socket.socket] = []
        self._run = True
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while self._run:
            try:
                c, _ = self.tcp.accept()
            except OSError:
                return
            self._conns.append(c)  # held open, never answered

    def close(self) -> None:
        self._run = False
        for c in self._conns:
            c.close()
        self.tcp.close()
        self.udp.close()
