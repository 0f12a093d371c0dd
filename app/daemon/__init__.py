"""The sensor daemon: one per camera, on a small board. Light imports only (no open3d, no viser).

Public API::

    from app.daemon import Daemon, DaemonSettings, DaemonClock, create_daemon_app, start_in_thread, run_forever
"""

from app.daemon.clock import DaemonClock as DaemonClock
from app.daemon.core import Daemon as Daemon
from app.daemon.core import DaemonConfig as DaemonConfig
from app.daemon.core import DaemonError as DaemonError
from app.daemon.runner import RunningDaemon as RunningDaemon
from app.daemon.runner import make_backend as make_backend
from app.daemon.runner import run_forever as run_forever
from app.daemon.runner import start_in_thread as start_in_thread
from app.daemon.server import create_daemon_app as create_daemon_app
from app.daemon.settings import DaemonSettings as DaemonSettings
from app.daemon.sync_server import NetworkFaults as NetworkFaults
from app.daemon.sync_server import SyncResponder as SyncResponder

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
