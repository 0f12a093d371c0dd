"""``kinemesh studio``: master + web console + simulated daemons (or a real rig from ``--config``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.cli import CommandError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("studio", help="run the studio: master, web console and simulated sensors")
    p.add_argument("--sim", type=int, default=4, metavar="N", help="number of simulated sensor daemons (default 4)")
    p.add_argument("--config", type=Path, metavar="FILE", help="rig configuration (YAML) for real sensor daemons")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8600, help="console port (default 8600)")
    p.add_argument("--data-dir", type=Path, default=Path("kinemesh-data"), help="database, sessions and logs")
    p.add_argument("--scenario", type=Path, default=None, help="scenario the simulated sensors render")
    p.add_argument("--sim-fps", type=float, default=30.0, help="frame rate of the simulated sensors")
    p.add_argument("--sim-resolution-scale", type=float, default=1.0, help="render the simulated depth smaller")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.studio.launcher import run_studio

    try:
        return run_studio(
            host=args.host,
            port=args.port,
            data_dir=args.data_dir,
            sim=args.sim,
            config=args.config,
            scenario=args.scenario,
            sim_fps=args.sim_fps,
            sim_resolution_scale=args.sim_resolution_scale,
        )
    except (ValueError, RuntimeError, OSError) as exc:
        raise CommandError(str(exc)) from None
