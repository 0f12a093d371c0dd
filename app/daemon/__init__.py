"""The sensor daemon: one per camera, on a small board. Light imports only (no open3d, no viser).

Public API::

    from app.daemon import Daemon, DaemonSettings, DaemonClock, create_daemon_app, start_in_thread, run_forever
"""

from __future__ import annotations

import importlib
from typing import Any

# Loaded on first use (PEP 562): ``kinemesh daemon --help`` and the other commands must not pay for the server.
_LAZY = {
    "DaemonClock": "app.daemon.clock",
    "Daemon": "app.daemon.core",
    "DaemonConfig": "app.daemon.core",
    "DaemonError": "app.daemon.core",
    "RunningDaemon": "app.daemon.runner",
    "make_backend": "app.daemon.runner",
    "run_forever": "app.daemon.runner",
    "start_in_thread": "app.daemon.runner",
    "create_daemon_app": "app.daemon.server",
    "DaemonSettings": "app.daemon.settings",
    "NetworkFaults": "app.daemon.sync_server",
    "SyncResponder": "app.daemon.sync_server",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'app.daemon' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


__all__ = [
    "Daemon",
    "DaemonClock",
    "DaemonConfig",
    "DaemonError",
    "DaemonSettings",
    "NetworkFaults",
    "RunningDaemon",
    "SyncResponder",
    "create_daemon_app",
    "make_backend",
    "run_forever",
    "start_in_thread",
]
