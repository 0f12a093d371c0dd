"""The kinemesh recording format: session folders of per-sensor MCAP files (``docs/recording_format.md``).

Light on purpose: imports numpy and mcap only (no open3d, viser, cv2), so the sensor daemon on an ARM
board can write recordings with it.
"""

from kinemesh_core.recording._format import FORMAT_VERSION as FORMAT_VERSION
from kinemesh_core.recording._format import FormatError as FormatError
from kinemesh_core.recording._manifest import CAPTURE_KINDS as CAPTURE_KINDS
from kinemesh_core.recording._manifest import MANIFEST_NAME as MANIFEST_NAME
from kinemesh_core.recording._manifest import SENSOR_MODELS as SENSOR_MODELS
from kinemesh_core.recording._manifest import CaptureInfo as CaptureInfo
from kinemesh_core.recording._manifest import SensorInfo as SensorInfo
from kinemesh_core.recording._manifest import SessionManifest as SessionManifest
from kinemesh_core.recording._manifest import read_manifest as read_manifest
from kinemesh_core.recording._manifest import take_name as take_name
from kinemesh_core.recording._manifest import write_manifest as write_manifest
from kinemesh_core.recording._reader import check_recording as check_recording
from kinemesh_core.recording._reader import iter_color as iter_color
from kinemesh_core.recording._reader import iter_frames as iter_frames
from kinemesh_core.recording._reader import read_clock_exchanges as read_clock_exchanges
from kinemesh_core.recording._reader import read_clock_models as read_clock_models
from kinemesh_core.recording._reader import read_frame_index as read_frame_index
from kinemesh_core.recording._reader import read_recording as read_recording
from kinemesh_core.recording._session import CALIBRATION_FILE as CALIBRATION_FILE
from kinemesh_core.recording._session import CAPTURES_DIR as CAPTURES_DIR
from kinemesh_core.recording._session import RESULTS_DIR as RESULTS_DIR
from kinemesh_core.recording._session import TRUTH_DIR as TRUTH_DIR
from kinemesh_core.recording._session import SensorCaptureReport as SensorCaptureReport
from kinemesh_core.recording._session import Session as Session
from kinemesh_core.recording._session import SessionReport as SessionReport
from kinemesh_core.recording._session import open_session as open_session
from kinemesh_core.recording._session import recording_path as recording_path
from kinemesh_core.recording._types import ColorFrame as ColorFrame
from kinemesh_core.recording._types import Frame as Frame
from kinemesh_core.recording._types import FrameGap as FrameGap
from kinemesh_core.recording._types import RecordingContents as RecordingContents
from kinemesh_core.recording._types import RecordingError as RecordingError
from kinemesh_core.recording._types import RecordingReport as RecordingReport
from kinemesh_core.recording._types import TimedFrame as TimedFrame
from kinemesh_core.recording._writer import RecordingWriter as RecordingWriter

__all__ = [
    "CALIBRATION_FILE",
    "CAPTURES_DIR",
    "CAPTURE_KINDS",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "RESULTS_DIR",
    "SENSOR_MODELS",
    "TRUTH_DIR",
    "CaptureInfo",
    "ColorFrame",
    "FormatError",
    "Frame",
    "FrameGap",
    "RecordingContents",
    "RecordingError",
    "RecordingReport",
    "RecordingWriter",
    "SensorCaptureReport",
    "SensorInfo",
    "Session",
    "SessionManifest",
    "SessionReport",
    "TimedFrame",
    "check_recording",
    "iter_color",
    "iter_frames",
    "open_session",
    "read_clock_exchanges",
    "read_clock_models",
    "read_frame_index",
    "read_manifest",
    "read_recording",
    "recording_path",
    "take_name",
    "write_manifest",
]
