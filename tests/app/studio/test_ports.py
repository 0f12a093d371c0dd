"""``kinemesh studio --host 0.0.0.0`` opens no port that answers without credentials: every TCP port its process
tree listens on (the studio, the 3D viewer, the simulated sensors), found in ``/proc``, is probed without
credentials over HTTP and as a websocket upgrade; only ``/api/v1/health`` and the login page may answer 2xx."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from tests._studio_fixtures import running_studio

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc"),
]

# Paths of the studio, the viewer and the daemon APIs, plus guesses.
PROBES = (
    "/",
    "/index.html",
    "/viewer",
    "/viewer/",
    "/api/v1/viewer",
    "/api/v1/sessions",
    "/api/v1/athletes",
    "/api/v1/sensors",
    "/api/v1/auth/me",
    "/api/v1/auth/users",
    "/api/v1/openapi.json",
    "/openapi.json",
    "/docs",
    "/api/v1/status",
    "/api/v1/captures",
    "/api/v1/preview",
)
UPGRADES = ("/", "/viewer", "/api/v1/preview")
# What may answer 2xx without credentials: the health check everywhere, the login page on the studio's port.
OPEN_EVERYWHERE = {"/api/v1/health"}
LOGIN_PAGE = {"/", "/api/v1/auth/state"}


def _listening() -> dict[int, tuple[str, int]]:
    """Socket inode -> (address, port) of every listening TCP socket (IPv4 and IPv6)."""
    found: dict[int, tuple[str, int]] = {}
    for table, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        if not Path(table).exists():
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] != "0A":  # TCP_LISTEN
                continue
            addr_hex, port_hex = fields[1].split(":")
            if v6:
                addr = {0: "::", 1 << 24: "::1"}.get(int(addr_hex, 16), addr_hex)  # /proc's byte order
            else:
                addr = socket.inet_ntoa(bytes.fromhex(addr_hex)[::-1])
            found[int(fields[9])] = (addr, int(port_hex, 16))
    return found


def _tree(root: int) -> set[int]:
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    tree, frontier = {root}, [root]
    while frontier:
        pid = frontier.pop()
        kids = [p for p, pp in parents.items() if pp == pid and p not in tree]
        tree.update(kids)
        frontier.extend(kids)
    return tree


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return inodes
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


def _status(host: str, port: int, request: bytes) -> int | None:
    """The HTTP status the port answers ``request`` with (None: it answered no HTTP)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect((host, port))
        s.sendall(request)
        reply = b""
        try:
            while b"\r\n" not in reply:
                data = s.recv(4096)
                if not data:
                    break
                reply += data
        except (TimeoutError, ConnectionResetError):
            pass
    parts = reply.split(b"\r\n", 1)[0].split()
    return int(parts[1]) if len(parts) >= 2 and parts[0].startswith(b"HTTP/") and parts[1].isdigit() else None


def test_no_port_of_the_studio_answers_without_credentials(tmp_path: Path) -> None:
    with running_studio(tmp_path / "data", "--host", "0.0.0.0", "--sim", "1") as studio:
        studio_port = int(studio.url.rsplit(":", 1)[1])
        listening = _listening()
        ports: dict[int, str] = {}
        for pid in _tree(studio.proc.pid):
            for inode in _socket_inodes(pid) & listening.keys():
                addr, port = listening[inode]
                ports[port] = addr
        assert studio_port in ports, f"the studio's own port {studio_port} not found among {ports}"
        assert ports[studio_port] == "0.0.0.0", f"the studio listens on {ports[studio_port]}"
        assert len(ports) >= 3, f"expected the studio, the viewer and a sensor to listen: {ports}"
        answered: list[str] = []
        for port, addr in sorted(ports.items()):
            host = "127.0.0.1" if addr in ("0.0.0.0", "127.0.0.1") else "::1"
            if addr not in ("0.0.0.0", "::"):
                assert addr.startswith("127.") or addr == "::1", f"port {port} listens on {addr}"
            allowed = OPEN_EVERYWHERE | (LOGIN_PAGE if port == studio_port else set())
            for path in PROBES:
                code = _status(host, port, f"GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
                if code is not None and code < 400 and path not in allowed:
                    answered.append(f"{addr}:{port} GET {path} -> {code}")
            for path in UPGRADES:
                upgrade = (
                    f"GET {path} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                    "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                    "Sec-WebSocket-Protocol: viser-v1.1.1\r\n\r\n"
                ).encode()
                code = _status(host, port, upgrade)
                if code is not None and code < 400:
                    answered.append(f"{addr}:{port} websocket {path} -> {code}")
        assert not answered, "answered without credentials:\n" + "\n".join(answered)
