"""Floor-marker calibration of the camera rig (method and format in ``docs/calibration.md``).

``calibrate(captures, grid)`` turns each camera's IR + depth frames of the marker grid into a
:class:`CalibrationResult` (poses, errors in mm, verdicts, advice); ``check_calibration`` tells whether a
camera has moved since; ``save_calibration``/``load_calibration`` read and write ``SESSION/calibration.json``.
"""

from kinemesh_core.calibration.check import CameraCheck as CameraCheck
from kinemesh_core.calibration.check import CheckOptions as CheckOptions
from kinemesh_core.calibration.check import CheckResult as CheckResult
from kinemesh_core.calibration.check import check_calibration as check_calibration
from kinemesh_core.calibration.pipeline import CalibrationOptions as CalibrationOptions
from kinemesh_core.calibration.pipeline import CameraCapture as CameraCapture
from kinemesh_core.calibration.pipeline import calibrate as calibrate
from kinemesh_core.calibration.report import CalibrationResult as CalibrationResult
from kinemesh_core.calibration.report import CameraCalibration as CameraCalibration
from kinemesh_core.calibration.report import format_report as format_report
from kinemesh_core.calibration.report import load_calibration as load_calibration
from kinemesh_core.calibration.report import save_calibration as save_calibration

__all__ = [
    "CalibrationOptions",
    "CalibrationResult",
    "CameraCalibration",
    "CameraCapture",
    "CameraCheck",
    "CheckOptions",
    "CheckResult",
    "calibrate",
    "check_calibration",
    "format_report",
    "load_calibration",
    "save_calibration",
]
