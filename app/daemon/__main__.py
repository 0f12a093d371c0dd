"""``python -m app.daemon ARGS`` = ``kinemesh daemon ARGS``, loading only the daemon's own modules."""

from __future__ import annotations

import argparse
import logging
import sys

from app.commands.daemon import register
from app.errors import CommandError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="kinemesh")
    sub = parser.add_subparsers(dest="command")
    register(sub)
    args = parser.parse_args(["daemon", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return int(args.func(args) or 0)
    except CommandError as exc:
        print(f"kinemesh daemon: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
