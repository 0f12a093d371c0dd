"""The ``kinemesh`` command line.

Each subcommand lives in ``app/commands/<name>.py`` with ``register(subparsers)`` that adds its parser and
sets ``func``. ``--json`` commands print exactly one JSON object on stdout; logs and progress go to stderr.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

# One BLAS thread (set before NumPy loads; a user's own setting wins). The pipeline's matrices are small (a fit's
# normal equations: a few thousand rows by ~75 columns): OpenBLAS's threads save little on an idle machine and,
# busy-waiting for a core, make each product 10-40x slower on a loaded one. The cores are used by processes
# instead (the batch runner's workers, the daemons).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from app.errors import CommandError
from kinemesh_core import __version__

# Order here is the order in `kinemesh --help`.
COMMANDS: tuple[str, ...] = (
    "studio",
    "daemon",
    "simulate",
    "import",
    "inspect",
    "calibrate",
    "process",
    "evaluate",
    "export",
    "batch",
    "bench",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kinemesh", description="Markerless motion-capture studio.")
    parser.add_argument("--version", action="version", version=f"kinemesh {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        # `import` is a keyword: its module is import_.py.
        importlib.import_module(f"app.commands.{name}_" if name == "import" else f"app.commands.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    # One line per HTTP request drowns the useful messages; keep those libraries at warnings.
    for noisy in ("httpx", "httpcore", "websockets"):
        logging.getLogger(noisy).setLevel(logging.DEBUG if args.verbose else logging.WARNING)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except CommandError as exc:
        print(f"kinemesh {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"kinemesh {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
