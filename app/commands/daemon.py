"""``kinemesh daemon``: one sensor daemon (HTTP control API, preview WebSocket, UDP clock sync, local recording).

Imports nothing heavy (no open3d, no viser): it runs on a small ARM board. See ``docs/daemon.md``.
"""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import sys
from pathlib import Path

from app.errors import CommandError

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("daemon", help="run one sensor daemon (sim, playback or a real camera driver)")
    p.add_argument("--backend", choices=("sim", "playback", "realsense", "k4a"), default="sim")
    p.add_argument("--id", dest="sensor_id", required=True, help="sensor id (letters, digits, '-', '_')")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8700, help="HTTP port; the UDP sync port is the same unless --udp-port")
    p.add_argument("--udp-port", type=int, default=0)
    p.add_argument("--token", default=None, help="shared token (default: $KINEMESH_DAEMON_TOKEN, else a new one)")
    p.add_argument("--data-dir", type=Path, default=None, help="recordings folder (default ./daemon-data/ID)")
    p.add_argument("--min-free-mb", type=float, default=1024.0, help="refuse to start a capture below this")
    p.add_argument("--reserve-mb", type=float, default=256.0, help="stop a capture below this much free space")
    g = p.add_argument_group("sim backend")
    g.add_argument("--sim-index", type=int, default=0, help="which sensor of the simulated rig (0-based)")
    g.add_argument("--sim-count", type=int, default=4)
    g.add_argument("--scenario", type=Path, default=None, help="scenario file (default: the synthetic NumPy scene)")
    g.add_argument("--fps", type=float, default=30.0)
    g.add_argument("--resolution-scale", type=float, default=1.0)
    g.add_argument("--clock-offset-s", type=float, default=0.0, help="simulated sensor clock offset")
    g.add_argument("--clock-drift-ppm", type=float, default=0.0, help="simulated sensor clock drift")
    g.add_argument("--clock-ref-ns", type=int, default=0, help="host time (ns) where the offset holds (default: start)")
    g.add_argument("--frame-jitter-ms", type=float, default=0.4)
    g.add_argument("--sync-jitter-in-ms", type=float, default=0.0, help="injected master→daemon delay (mean)")
    g.add_argument("--sync-jitter-out-ms", type=float, default=0.0, help="injected daemon→master delay (mean)")
    g.add_argument("--seed", type=int, default=0)
    g = p.add_argument_group("playback backend")
    g.add_argument("--session", type=Path, default=None, help="session folder to replay")
    g.add_argument("--capture", default=None, help="capture to replay (default: the first take)")
    g.add_argument("--sensor", default=None, help="sensor of the session to replay (default: --id)")
    g.add_argument("--no-loop", action="store_true", help="stop at the end instead of looping")
    p.add_argument(
        "--epoch-ns",
        type=int,
        default=0,
        help="host time (ns) of scene time 0 (sim) / of the recording's start (playback: lockstep replay)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from app.daemon.runner import run_forever
    from app.daemon.settings import DaemonSettings

    token = args.token or os.environ.get("KINEMESH_DAEMON_TOKEN")
    if not token:
        token = secrets.token_urlsafe(24)
        print(f"kinemesh daemon {args.sensor_id}: generated token {token}", file=sys.stderr)
    try:
        settings = DaemonSettings(
            sensor_id=args.sensor_id,
            backend=args.backend,
            host=args.host,
            port=args.port,
            udp_port=args.udp_port,
            token=token,
            data_dir=args.data_dir or Path("daemon-data") / args.sensor_id,
            min_free_bytes_start=int(args.min_free_mb * 2**20),
            min_free_bytes_run=int(args.reserve_mb * 2**20),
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
        raise CommandError(f"{msgs}; see `kinemesh daemon --help`") from None
    try:
        run_forever(settings)
    except OSError as exc:
        raise CommandError(f"cannot listen on {settings.host}:{settings.port} ({exc}); choose another --port") from None
    return 0
