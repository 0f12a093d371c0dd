"""Calibration of a session folder: read its calibration capture, evaluate against the simulator's truth.

Reading a session and writing ``SESSION/calibration.json`` sit here (not in the pure stages) so that the
command line, the studio and batch runs share one implementation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinemesh_core.calibration.check import CheckOptions, CheckResult, check_calibration
from kinemesh_core.calibration.external import CameraPose, ExtrinsicsError, external_calibration, parse_poses
from kinemesh_core.calibration.pipeline import CalibrationOptions, CameraCapture, calibrate
from kinemesh_core.calibration.report import CalibrationResult, load_calibration, save_calibration
from kinemesh_core.marker_grid import MarkerGrid

CALIBRATION_FILE = "calibration.json"
FAILED_CALIBRATION_FILE = "calibration.failed.json"


def read_capture(
    session_dir: str | Path, capture: str | None = None, *, kind: str = "calibration", max_frames: int = 8,
    sensors: Sequence[str] | None = None,
) -> tuple[list[CameraCapture], MarkerGrid | None, str]:  # fmt: skip
    """IR + depth frames of one capture, per sensor (up to ``max_frames`` each, spread over the capture).

    Returns the captures, the session's marker grid (None when the manifest has none) and the capture name.
    ``capture`` None picks the session's last capture of ``kind``. ValueError when there is nothing to read.
    """
    from kinemesh_core.recording import RecordingError, open_session

    if max_frames < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    try:
        session = open_session(session_dir)
    except RecordingError as exc:
        raise ValueError(str(exc)) from None
    if capture is None:
        caps = session.captures(kind)
        if not caps:
            raise ValueError(f"session {session_dir} has no {kind} capture; record one first")
        capture = caps[-1].name
    try:
        ids = session.sensors(capture)
    except (KeyError, ValueError, RecordingError) as exc:
        raise ValueError(f"session {session_dir}: {exc}") from None
    chosen = list(sensors) if sensors is not None else list(ids)
    out: list[CameraCapture] = []
    for sid in chosen:
        info = session.manifest.sensor(sid)
        try:
            frames = [f for f in session.frames(capture, [sid]) if f.ir is not None]
        except RecordingError as exc:
            raise ValueError(f"{sid}/{capture}: {exc}") from None
        if not frames:
            raise ValueError(f"{sid}/{capture}: no frames with an IR image; calibration needs IR + depth")
        pick = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
        ir = np.stack([np.asarray(frames[i].ir) for i in pick])
        depth = np.stack([np.asarray(frames[i].depth_mm) for i in pick])
        if info.depth_scale_mm != 1.0:
            depth = np.clip(np.rint(depth * info.depth_scale_mm), 0, 65535).astype(np.uint16)
        out.append(CameraCapture(sid, info.depth, ir, depth))
    return out, session.manifest.marker_grid, capture


@dataclass(frozen=True)
class SessionCalibration:
    """A session calibrated: the result, the file it went to and the capture it came from ("" for poses given
    from a file).

    A failed calibration never replaces a working one: it goes to ``calibration.failed.json`` instead
    (``kept_previous`` True)."""

    result: CalibrationResult
    written_to: Path
    capture: str
    kept_previous: bool = False


def calibrate_session(
    session_dir: str | Path,
    capture: str | None = None,
    *,
    grid: MarkerGrid | None = None,
    frames: int = 8,
    options: CalibrationOptions | None = None,
) -> SessionCalibration:
    """Calibrate the session's cameras from ``capture`` (default its last calibration capture) with ``grid``
    (default the session's marker grid, else the default layout) and write ``SESSION/calibration.json``.
    ValueError when the capture cannot be read."""
    from kinemesh_core.calibration.grids import load_grid

    d = Path(session_dir)
    caps, grid_manifest, name = read_capture(d, capture, max_frames=frames)
    result = calibrate(caps, grid or grid_manifest or load_grid("default"), options)
    target = d / CALIBRATION_FILE
    kept = result.verdict == "failed" and target.exists()
    if kept:
        target = d / FAILED_CALIBRATION_FILE
    save_calibration(target, result)
    return SessionCalibration(result, target, name, kept)


def read_poses_file(path: str | Path, sensors: Sequence[str] | None = None) -> dict[str, CameraPose]:
    """The camera poses of a YAML or JSON file (:mod:`kinemesh_core.calibration.external` layouts).

    Raises :class:`ExtrinsicsError` (a ValueError) naming the file and every bad field."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise ExtrinsicsError(str(p), ["no such file"])
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ExtrinsicsError(str(p), [f"not valid YAML or JSON ({' '.join(str(exc).split())})"]) from None
    return parse_poses(data, file=str(p), sensors=sensors)


def calibrate_session_from(session_dir: str | Path, poses_file: str | Path) -> SessionCalibration:
    """Write ``SESSION/calibration.json`` from camera poses given in ``poses_file`` (no marker grid needed).

    The session's depth intrinsics go with each pose. ValueError (:class:`ExtrinsicsError` for the file) naming
    what is wrong: the session cannot be read, a field is missing or malformed, a camera is not in the rig."""
    from kinemesh_core.recording import RecordingError, open_session

    d = Path(session_dir)
    try:
        session = open_session(d)
    except RecordingError as exc:
        raise ValueError(str(exc)) from None
    ids = session.manifest.sensor_ids
    poses = read_poses_file(poses_file, ids)
    intrinsics = {s.sensor_id: s.depth for s in session.manifest.sensors}
    result = external_calibration(poses, intrinsics, source=Path(poses_file).name)
    target = save_calibration(d / CALIBRATION_FILE, result)
    return SessionCalibration(result, target, capture="")


def check_session(
    session_dir: str | Path, capture: str, *, frames: int = 8, options: CheckOptions | None = None
) -> tuple[CheckResult, str]:
    """Compare ``capture`` with the stored ``SESSION/calibration.json``: which cameras moved. Returns the check
    and the capture's name. ValueError when either cannot be read."""
    d = Path(session_dir)
    stored = load_calibration(d / CALIBRATION_FILE)
    caps, _, name = read_capture(d, capture, max_frames=frames)
    return check_calibration(stored, caps, options), name


def evaluate_calibration(session_dir: str | Path) -> dict[str, Any]:
    """Calibration errors of ``SESSION/calibration.json`` against ``SESSION/truth/`` (the ``calibration`` keys of ``kinemesh evaluate --json``).

    Returns ``rotation_error_deg_max``, ``translation_error_mm_max`` (over the cameras with a pose),
    ``residual_rms_mm``, ``verdict``, ``cameras_failed`` (ids of cameras without a pose: never silently left out)
    and ``per_sensor``. ValueError when the calibration or the truth is missing.
    """
    from kinemesh_core.evaluation import calibration_errors
    from kinemesh_core.simulation.truth import read_truth

    root = Path(session_dir)
    cal = load_calibration(root / CALIBRATION_FILE)
    truth = read_truth(root)
    true = truth.T_world_camera
    est = {c.sensor_id: np.asarray(c.T_world_camera) for c in cal.cameras if c.T_world_camera is not None}
    failed = sorted(set(true) - set(est))
    nan = float("nan")
    out: dict[str, Any] = {
        "rotation_error_deg_max": nan,
        "translation_error_mm_max": nan,
        "residual_rms_mm": float(cal.residual_rms_mm),
        "held_out_rms_mm": float(cal.held_out_rms_mm),
        "verdict": cal.verdict,
        "cameras_failed": failed,
        "per_sensor": {},
    }
    common = {k: v for k, v in true.items() if k in est}
    if common:
        ce = calibration_errors(est, common)
        out["rotation_error_deg_max"] = ce.rotation_error_deg_max
        out["translation_error_mm_max"] = ce.translation_error_mm_max
        out["per_sensor"] = ce.to_dict()["per_sensor"]
    return out
