"""The daemon's command-line options: argparse only, so that ``kinemesh --help`` loads no server."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The daemon's command-line options (``kinemesh daemon`` and ``python -m app.daemon``)."""
    p.add_argument("--backend", choices=("sim", "playback", "realsense", "k4a"), default="sim")
    p.add_argument("--id", dest="sensor_id", required=True, help="sensor id (letters, digits, '-', '_')")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8700, help="HTTP port; the UDP sync port is the same unless --udp-port")
    p.add_argument("--udp-port", type=int, default=0)
    p.add_argument("--token", default=None, help="shared token (default: $KINEMESH_DAEMON_TOKEN, else a new one)")
    p.add_argument("--data-dir", type=Path, default=None, help="recordings folder (default ./daemon-data/ID)")
    p.add_argument("--min-free-mb", type=float, default=1024.0, help="refuse to start a capture below this")
    p.add_argument("--reserve-mb", type=float, default=256.0, help="stop a capture below this much free space")
    p.add_argument(
        "--master-timeout-s",
        type=float,
        default=30.0,
        help="end a capture after this long without word from the master (0: never; default 30)",
    )
    p.add_argument(
        "--header-timeout-s", type=float, default=10.0, help="close a connection whose request head is late (10)"
    )
    p.add_argument(
        "--max-client-connections",
        type=int,
        default=16,
        help="connections per client address before it carries the token (default 16; the oldest is closed)",
    )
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
