"""``kinemesh studio``: master + web console + viewer + simulated daemons (issue 7)."""

from __future__ import annotations

import argparse

from app.cli import CommandError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("studio", help="run the studio: master, web console, viewer and simulated sensors")
    p.add_argument("--sim", type=int, default=4, metavar="N", help="number of simulated sensor daemons (default 4)")
    p.add_argument("--config", metavar="FILE", help="rig configuration for real sensors")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8600)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    raise CommandError(
        "the studio server is not built yet in this version; "
        "use `kinemesh simulate`, `kinemesh inspect` and `kinemesh calibrate` on session folders meanwhile"
    )
