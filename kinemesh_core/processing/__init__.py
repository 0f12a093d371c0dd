"""The processing pipeline: a calibrated rig, the static initialization, the start of a take, tracking,
resampling — what ``kinemesh process``, the studio's jobs and its live track all call.

* :class:`CalibratedRig` — per sensor the depth camera and pose; depth images (full frames and previews) → points.
* :func:`initialize_capture` — the static initialization on an init capture → :class:`AthleteBody`.
* :func:`start_take` / :class:`TakeStart` — the one take-start policy (placing, catch-up, placing again),
  offline and live.
* :func:`process_take` / :func:`process_session` — track a take and resample it (and write it).

Failures the user can act on raise :class:`ProcessingError`.
"""

from kinemesh_core.processing._body import AthleteBody as AthleteBody
from kinemesh_core.processing._body import default_detector as default_detector
from kinemesh_core.processing._body import init_color_images as init_color_images
from kinemesh_core.processing._body import init_keypoints as init_keypoints
from kinemesh_core.processing._body import init_observations as init_observations
from kinemesh_core.processing._body import initialize_athlete as initialize_athlete
from kinemesh_core.processing._body import initialize_capture as initialize_capture
from kinemesh_core.processing._errors import ProcessingError as ProcessingError
from kinemesh_core.processing._rig import FLOOR_NOISE_MARGIN as FLOOR_NOISE_MARGIN
from kinemesh_core.processing._rig import FLOOR_TILT_TOLERANCE_RAD as FLOOR_TILT_TOLERANCE_RAD
from kinemesh_core.processing._rig import FLOOR_TOLERANCE_M as FLOOR_TOLERANCE_M
from kinemesh_core.processing._rig import CalibratedRig as CalibratedRig
from kinemesh_core.processing._rig import FloorPlane as FloorPlane
from kinemesh_core.processing._rig import RigCamera as RigCamera
from kinemesh_core.processing._rig import find_floor as find_floor
from kinemesh_core.processing._rig import floor_noise_m as floor_noise_m
from kinemesh_core.processing._rig import preview_step as preview_step
from kinemesh_core.processing._session import MIN_SENSORS as MIN_SENSORS
from kinemesh_core.processing._session import ProcessOutcome as ProcessOutcome
from kinemesh_core.processing._session import check_recordings as check_recordings
from kinemesh_core.processing._session import open_for_processing as open_for_processing
from kinemesh_core.processing._session import process_session as process_session
from kinemesh_core.processing._start import QUARTER_TURNS as QUARTER_TURNS
from kinemesh_core.processing._start import CatchUp as CatchUp
from kinemesh_core.processing._start import TakeStart as TakeStart
from kinemesh_core.processing._start import TakeStartOptions as TakeStartOptions
from kinemesh_core.processing._start import pose_hypotheses as pose_hypotheses
from kinemesh_core.processing._start import start_take as start_take
from kinemesh_core.processing._take import SMOOTH_HZ as SMOOTH_HZ
from kinemesh_core.processing._take import ProcessOptions as ProcessOptions
from kinemesh_core.processing._take import TakeProgress as TakeProgress
from kinemesh_core.processing._take import TakeSummary as TakeSummary
from kinemesh_core.processing._take import expected_frames as expected_frames
from kinemesh_core.processing._take import process_take as process_take

__all__ = [
    "FLOOR_NOISE_MARGIN",
    "FLOOR_TILT_TOLERANCE_RAD",
    "FLOOR_TOLERANCE_M",
    "MIN_SENSORS",
    "QUARTER_TURNS",
    "SMOOTH_HZ",
    "AthleteBody",
    "CalibratedRig",
    "CatchUp",
    "FloorPlane",
    "ProcessOptions",
    "ProcessOutcome",
    "ProcessingError",
    "RigCamera",
    "TakeProgress",
    "TakeStart",
    "TakeStartOptions",
    "TakeSummary",
    "check_recordings",
    "default_detector",
    "expected_frames",
    "find_floor",
    "floor_noise_m",
    "init_color_images",
    "init_keypoints",
    "init_observations",
    "initialize_athlete",
    "initialize_capture",
    "open_for_processing",
    "pose_hypotheses",
    "preview_step",
    "process_session",
    "process_take",
    "start_take",
]
