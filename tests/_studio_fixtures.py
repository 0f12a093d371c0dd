"""A real ``kinemesh studio`` subprocess on loopback for the end-to-end and browser tests."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
PASSWORD = "a-long-coach-passphrase"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Studio:
    """``kinemesh studio`` running in its own process group; ``stop()`` sends Ctrl-C (SIGINT)."""

    proc: subprocess.Popen[str]
    url: str
    setup_token: str | None
    data_dir: Path
    lines: list[str] = field(default_factory=list)

    def rig(self) -> dict[str, Any]:
        data: dict[str, Any] = json.loads((self.data_dir / "rig.json").read_text())
        return data

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        return int(self.proc.returncode)


def start_studio(
    data_dir: Path,
    *args: str,
    timeout_s: float = 120.0,
    program: Sequence[str] = (sys.executable, "-m", "app.cli"),
    cwd: Path = ROOT,
    base_env: Mapping[str, str] | None = None,
) -> Studio:
    """``program studio ...`` (the checkout's CLI unless told otherwise) in ``cwd`` with ``base_env`` (os.environ)."""
    port, viewer_port = free_port(), free_port()
    env = {
        **(os.environ if base_env is None else base_env),
        "OMP_NUM_THREADS": "1",
        "KINEMESH_VIEWER_PORT": str(viewer_port),
        "PYTHONUNBUFFERED": "1",
    }
    cmd = [*program, "studio", "--port", str(port), "--data-dir", str(data_dir), *args]
    proc = subprocess.Popen(
        cmd, cwd=cwd, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, start_new_session=True
    )
    lines: list[str] = []
    found: dict[str, str] = {}
    ready = threading.Event()

    def pump() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line.rstrip())
            if m := re.search(r"open (http://\S+)", line):
                found["url"] = m.group(1)
            if m := re.search(r"one-time token (\S+)", line):
                found["token"] = m.group(1)
                ready.set()
            if "url" in found and "first run" not in line and "open" in line:
                threading.Timer(1.0, ready.set).start()  # no token: the studio already has accounts
        ready.set()

    threading.Thread(target=pump, daemon=True).start()
    ready.wait(timeout_s)
    if "url" not in found:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        raise RuntimeError("kinemesh studio did not start:\n" + "\n".join(lines[-30:]))
    studio = Studio(proc, found["url"].rstrip("/"), found.get("token"), data_dir, lines)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{studio.url}/api/v1/health", timeout=2).status_code == 200:
                return studio
        time.sleep(0.3)
    studio.stop()
    raise RuntimeError("the studio never answered /api/v1/health:\n" + "\n".join(lines[-30:]))


@contextlib.contextmanager
def running_studio(data_dir: Path, *args: str, **kwargs: Any) -> Iterator[Studio]:
    studio = start_studio(data_dir, *args, **kwargs)
    try:
        yield studio
    finally:
        rc = studio.stop()
        print(f"studio exited with {rc}; last lines:\n" + "\n".join(studio.lines[-15:]))


def wait_for(fn: Any, timeout_s: float, what: str, poll_s: float = 0.5) -> Any:
    """Poll ``fn()`` until it returns something truthy; ``AssertionError`` naming ``what`` otherwise."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        last = fn()
        if last:
            return last
        time.sleep(poll_s)
    raise AssertionError(f"{what}: not within {timeout_s:.0f} s (last: {last!r})")
