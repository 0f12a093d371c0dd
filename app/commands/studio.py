"""``kinemesh studio``: master + web console + simulated daemons (or a real rig from ``--config``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.errors import CommandError

# Kept in step with app.studio.launcher (not imported here: the CLI imports every command module at start).
DEFAULT_SCENARIO = "default"  # the bundled scenario (kinemesh_core.resources)
SIM_FPS = 10.0
SIM_RESOLUTION_SCALE = 1.0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("studio", help="run the studio: master, web console and simulated sensors")
    p.add_argument("--sim", type=int, default=4, metavar="N", help="number of simulated sensor daemons (default 4)")
    p.add_argument("--config", type=Path, metavar="FILE", help="rig configuration (YAML) for real sensor daemons")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8600, help="console port (default 8600)")
    p.add_argument("--data-dir", type=Path, default=Path("kinemesh-data"), help="database, sessions and logs")
    p.add_argument(
        "--scenario",
        default=DEFAULT_SCENARIO,
        metavar="FILE",
        help="scenario the simulated sensors render live: a YAML file or a bundled name (default: the bundled "
        f"{DEFAULT_SCENARIO!r}; 'synthetic' for the NumPy test scene, which has no floor markers or body)",
    )
    p.add_argument(
        "--sim-fps", type=float, default=SIM_FPS, help=f"frame rate of the simulated sensors (default {SIM_FPS:g})"
    )
    p.add_argument(
        "--sim-resolution-scale",
        type=float,
        default=SIM_RESOLUTION_SCALE,
        help=f"fraction of the Kinect v2 depth resolution to render (default {SIM_RESOLUTION_SCALE:g})",
    )
    p.add_argument(
        "--grid",
        default="default",
        metavar="FILE",
        help="floor-marker layout of a real rig: YAML or bundled name (simulated: the scenario's)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.studio.launcher import run_studio
    from kinemesh_core.resources import scenario_path

    try:
        return run_studio(
            host=args.host,
            port=args.port,
            data_dir=args.data_dir,
            sim=args.sim,
            config=args.config,
            # a bundled name becomes its file here: the simulated daemons get a path they can open anywhere
            scenario=None if args.scenario == "synthetic" else scenario_path(args.scenario).resolve(),
            sim_fps=args.sim_fps,
            sim_resolution_scale=args.sim_resolution_scale,
            grid=args.grid,
        )
    except (ValueError, RuntimeError, OSError) as exc:
        raise CommandError(str(exc)) from None
