"""``kinemesh daemon``: one sensor daemon (HTTP control API, preview WebSocket, UDP clock sync, local recording).

A shell over :mod:`app.daemon.options` and :mod:`app.daemon.runner`, which own the options and the runner (``python -m app.daemon`` uses the
same). Imports nothing heavy (no open3d, no viser): it runs on a small ARM board. See ``docs/daemon.md``.
"""

from __future__ import annotations

import argparse

from app.daemon.options import add_arguments
from app.errors import CommandError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("daemon", help="run one sensor daemon (sim, playback or a real camera driver)")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.daemon.runner import run_from_args

    try:
        run_from_args(args)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    return 0
