"""The master's link to the sensor daemons: sensor manager, clock sync, capture control, transfers, assembly.

Public API::

    from app.master import SensorManager, CaptureController, RigConfig, DaemonEndpoint
"""

from app.master.capture import AssembledCapture as AssembledCapture
from app.master.capture import CaptureController as CaptureController
from app.master.capture import CaptureOutcome as CaptureOutcome
from app.master.client import DaemonCallError as DaemonCallError
from app.master.client import DaemonClient as DaemonClient
from app.master.clock_sync import ClockSyncEstimator as ClockSyncEstimator
from app.master.clock_sync import SyncClient as SyncClient
from app.master.clock_sync import SyncEstimate as SyncEstimate
from app.master.rig import DaemonEndpoint as DaemonEndpoint
from app.master.rig import RigConfig as RigConfig
from app.master.rig import load_rig as load_rig
from app.master.sensors import SensorLink as SensorLink
from app.master.sensors import SensorManager as SensorManager
from app.master.transfer import TransferManager as TransferManager
from app.master.transfer import TransferResult as TransferResult
from app.master.transfer import download_capture as download_capture

__all__ = [
    "AssembledCapture",
    "CaptureController",
    "CaptureOutcome",
    "ClockSyncEstimator",
    "DaemonCallError",
    "DaemonClient",
    "DaemonEndpoint",
    "RigConfig",
    "SensorLink",
    "SensorManager",
    "SyncClient",
    "SyncEstimate",
    "TransferManager",
    "TransferResult",
    "download_capture",
    "load_rig",
]
