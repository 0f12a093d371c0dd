"""Assemble and run one daemon process: backend + engine + UDP responder + HTTP server, and its command line."""

from __future__ import annotations

import argparse
import errno
import logging
import os
import secrets
import signal
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

import uvicorn

from app.daemon.backends.base import SensorBackend
from app.daemon.clock import DaemonClock
from app.daemon.connections import ConnectionGuard, ConnectionLimits, guarded_h11_protocol
from app.daemon.core import Daemon, DaemonConfig, DiskFree, disk_free_bytes
from app.daemon.options import add_arguments
from app.daemon.server import create_daemon_app
from app.daemon.settings import DaemonSettings
from app.daemon.sync_server import NetworkFaults, SyncResponder
from app.protocol import sync_key

log = logging.getLogger(__name__)


def make_clock(settings: DaemonSettings) -> DaemonClock:
    """The daemon clock: the board's own for real sensors; for ``sim``, the offset/drift given, else (with a
    scenario) that scenario sensor's true clock."""
    if settings.backend == "sim":
        offset_s, drift_ppm = settings.clock_offset_s, settings.clock_drift_ppm
        if settings.scenario is not None and offset_s == 0.0 and drift_ppm == 0.0:
            from kinemesh_core.simulation.scenario import load_scenario
            from kinemesh_core.simulation.session import build_rig

            rig = build_rig(load_scenario(settings.scenario))
            if settings.sim_index < len(rig.sensors):
                c = rig.sensors[settings.sim_index].clock
                offset_s, drift_ppm = float(c.offset_s), float(c.drift_ppm)
        return DaemonClock(
            offset_ns=round(offset_s * 1e9),
            drift_ppm=drift_ppm,
            t_ref_host_ns=settings.clock_ref_host_ns or time.time_ns(),
        )
    return DaemonClock()


def make_backend(settings: DaemonSettings, clock: DaemonClock) -> SensorBackend:
    """The backend the settings name; driver imports happen in ``open()``, so this never fails on a missing one."""
    if settings.backend == "sim":
        from app.daemon.backends.sim import SimBackend

        return SimBackend(
            clock,
            index=settings.sim_index,
            count=settings.sim_count,
            scenario=settings.scenario,
            fps=settings.fps,
            resolution_scale=settings.resolution_scale,
            frame_jitter_ns=settings.frame_jitter_ms * 1e6,
            epoch_host_ns=settings.epoch_host_ns,
            seed=settings.seed,
        )
    if settings.backend == "playback":
        from app.daemon.backends.playback import PlaybackBackend

        assert settings.playback_session is not None
        return PlaybackBackend(
            clock,
            settings.playback_session,
            capture=settings.playback_capture,
            sensor_id=settings.playback_sensor or settings.sensor_id,
            loop=settings.playback_loop,
            epoch_host_ns=settings.epoch_host_ns,
        )
    if settings.backend == "realsense":
        from app.daemon.backends.realsense import RealSenseBackend

        return RealSenseBackend(clock, fps=settings.fps)
    from app.daemon.backends.k4a import K4ABackend

    return K4ABackend(clock, fps=settings.fps)


@dataclass
class RunningDaemon:
    """A daemon running in this process (its HTTP server on a thread): what tests and ``kinemesh studio`` use."""

    daemon: Daemon
    sync: SyncResponder
    server: uvicorn.Server
    thread: threading.Thread
    guard: ConnectionGuard | None = None

    @property
    def port(self) -> int:
        return int(self.server.servers[0].sockets[0].getsockname()[1])

    @property
    def udp_port(self) -> int:
        return self.sync.port

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10.0)
        self.sync.close()
        self.daemon.close()


def _listen_tcp(host: str, port: int) -> socket.socket:
    """The daemon's HTTP socket, bound here so that a refusal names its real cause; ``ValueError`` when the
    address cannot be used."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ValueError(_listen_error("tcp", host, port, exc)) from None
    sock.set_inheritable(True)
    return sock


def _listen_error(proto: str, host: str, port: int, exc: OSError) -> str:
    why = exc.strerror or str(exc)
    if exc.errno == errno.EADDRINUSE:
        return f"cannot listen on {proto} {host}:{port} ({why}: another program uses it); choose another --port"
    if exc.errno == errno.EADDRNOTAVAIL:
        return f"cannot listen on {proto} {host}:{port} ({why}: no interface has that address); check --host"
    if exc.errno == errno.EACCES:
        return (
            f"cannot listen on {proto} {host}:{port} ({why}: ports below 1024 need privileges); choose another --port"
        )
    return f"cannot listen on {proto} {host}:{port} ({why})"


def build(
    settings: DaemonSettings, *, disk_free: DiskFree = disk_free_bytes, backend: SensorBackend | None = None
) -> tuple[Daemon, SyncResponder, uvicorn.Server, socket.socket, ConnectionGuard]:
    """Assemble a daemon; ``ValueError`` with the real reason (port taken, recordings folder unusable)."""
    clock = backend.clock if backend is not None and hasattr(backend, "clock") else make_clock(settings)
    be = backend or make_backend(settings, clock)
    sock = _listen_tcp(settings.host, settings.port)
    try:
        try:
            daemon = Daemon(
                DaemonConfig(
                    sensor_id=settings.sensor_id,
                    data_dir=settings.data_dir,
                    backend_name=settings.backend,
                    min_free_bytes_start=settings.min_free_bytes_start,
                    min_free_bytes_run=settings.min_free_bytes_run,
                    master_timeout_s=settings.master_timeout_s,
                ),
                be,
                clock,
                disk_free=disk_free,
            )
        except OSError as exc:
            full = " (the disk is full)" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else ""
            raise ValueError(
                f"cannot use the recordings folder {settings.data_dir}: {exc.strerror or exc}{full}; "
                "check --data-dir, its permissions and free space"
            ) from None
        udp_port = settings.udp_port or settings.port
        try:
            sync = SyncResponder(
                clock,
                settings.host,
                udp_port,
                key=sync_key(settings.token),
                faults=NetworkFaults(
                    settings.sync_inbound_jitter_ms,
                    settings.sync_outbound_jitter_ms,
                    seed=settings.seed + settings.sim_index,
                ),
                on_exchange=daemon.on_clock_exchange,
                on_master=daemon.heard_from_master,
                on_refused=daemon.count_sync_refused,
            )
        except OSError as exc:
            raise ValueError(_listen_error("udp", settings.host, udp_port, exc) + " or --udp-port") from None
    except BaseException:
        sock.close()
        raise
    guard = ConnectionGuard(
        settings.token,
        ConnectionLimits(
            header_timeout_s=settings.header_timeout_s, max_untrusted_per_client=settings.max_client_connections
        ),
    )
    app = create_daemon_app(daemon, token=settings.token, guard=guard)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=int(sock.getsockname()[1]),
        log_level="warning",
        access_log=False,
        http=guarded_h11_protocol(guard),
        ws_max_size=1 << 16,
        # Previews are raw depth: permessage-deflate costs ~2.5 ms of CPU per 256 px preview (108 -> 29 KB) on
        # the sensor's board, to save 0.8 MB/s of a wired link at 10 Hz; the live tracker needs the CPU more.
        ws_per_message_deflate=False,
        # No limit_concurrency: at its cap uvicorn answers 503 to everyone, the master included; the guard caps
        # the connections that do not carry the token instead.
        timeout_keep_alive=30,
        h11_max_incomplete_event_size=16 * 1024,  # a request head above 16 KiB is refused
    )
    return daemon, sync, uvicorn.Server(config), sock, guard


def start_in_thread(
    settings: DaemonSettings, *, disk_free: DiskFree = disk_free_bytes, backend: SensorBackend | None = None
) -> RunningDaemon:
    """Start a daemon in this process and return once its HTTP server listens."""
    daemon, sync, server, sock, guard = build(settings, disk_free=disk_free, backend=backend)
    daemon.start()
    sync.start()
    t = threading.Thread(
        target=server.run, kwargs={"sockets": [sock]}, name=f"daemon-{settings.sensor_id}", daemon=True
    )
    t.start()
    deadline = time.monotonic() + 10.0
    while not server.started:
        if not t.is_alive() or time.monotonic() > deadline:
            raise RuntimeError(f"daemon {settings.sensor_id} did not start its HTTP server")
        time.sleep(0.01)
    return RunningDaemon(daemon, sync, server, t, guard)


def run_forever(settings: DaemonSettings) -> None:
    """Run a daemon in the foreground until SIGINT/SIGTERM (``kinemesh daemon``); ``ValueError`` with the real
    reason when it cannot start."""
    daemon, sync, server, sock, _ = build(settings)
    daemon.start()
    sync.start()
    log.info(
        "daemon %s (%s) on http://%s:%d, sync udp %d, data in %s",
        settings.sensor_id,
        settings.backend,
        settings.host,
        int(sock.getsockname()[1]),
        sync.port,
        settings.data_dir,
    )

    def _term(signum: int, frame: FrameType | None) -> None:
        server.should_exit = True

    signal.signal(signal.SIGTERM, _term)
    try:
        server.run(sockets=[sock])
    finally:
        sync.close()
        daemon.close()
        sock.close()


def settings_from_args(args: argparse.Namespace) -> DaemonSettings:
    """The settings the options name; ``ValueError`` with a sentence for the user when they are invalid.

    Without ``--token`` (or ``$KINEMESH_DAEMON_TOKEN``) a new token is generated and printed on stderr.
    """
    from pydantic import ValidationError

    token = args.token or os.environ.get("KINEMESH_DAEMON_TOKEN")
    if not token:
        token = secrets.token_urlsafe(24)
        print(f"kinemesh daemon {args.sensor_id}: generated token {token}", file=sys.stderr)
    try:
        return DaemonSettings(
            sensor_id=args.sensor_id,
            backend=args.backend,
            host=args.host,
            port=args.port,
            udp_port=args.udp_port,
            token=token,
            data_dir=args.data_dir or Path("daemon-data") / args.sensor_id,
            min_free_bytes_start=int(args.min_free_mb * 2**20),
            min_free_bytes_run=int(args.reserve_mb * 2**20),
            master_timeout_s=args.master_timeout_s,
            header_timeout_s=args.header_timeout_s,
            max_client_connections=args.max_client_connections,
            sim_index=args.sim_index,
            sim_count=args.sim_count,
            scenario=args.scenario,
            fps=args.fps,
            resolution_scale=args.resolution_scale,
            clock_offset_s=args.clock_offset_s,
            clock_drift_ppm=args.clock_drift_ppm,
            clock_ref_host_ns=args.clock_ref_ns,
            frame_jitter_ms=args.frame_jitter_ms,
            sync_inbound_jitter_ms=args.sync_jitter_in_ms,
            sync_outbound_jitter_ms=args.sync_jitter_out_ms,
            seed=args.seed,
            playback_session=args.session,
            playback_capture=args.capture,
            playback_sensor=args.sensor,
            playback_loop=not args.no_loop,
            epoch_host_ns=args.epoch_ns,
        )
    except ValidationError as exc:
        msgs = "; ".join(e["msg"].removeprefix("Value error, ") for e in exc.errors())
        raise ValueError(f"{msgs}; see `kinemesh daemon --help`") from None


def run_from_args(args: argparse.Namespace) -> None:
    """Run the daemon the options describe in the foreground; ``ValueError`` with a sentence when it cannot."""
    settings = settings_from_args(args)
    run_forever(settings)  # its ValueErrors name the real cause (port taken, recordings folder unusable)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m app.daemon ARGS``: the same options and exit codes as ``kinemesh daemon ARGS``."""
    parser = argparse.ArgumentParser(prog="kinemesh daemon", description="Run one sensor daemon.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        run_from_args(args)
    except ValueError as exc:
        print(f"kinemesh daemon: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0
