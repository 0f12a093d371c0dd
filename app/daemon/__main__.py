"""``python -m app.daemon ARGS`` = ``kinemesh daemon ARGS``, loading only the daemon's own modules."""

from __future__ import annotations

from app.daemon.runner import main

if __name__ == "__main__":
    raise SystemExit(main())
