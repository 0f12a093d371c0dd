"""Calibration of a session folder: read its calibration capture, evaluate against the simulator's truth.

Reading a session and writing ``SESSION/calibration.json`` sit here (not in the pure stages) so that the
command line, the studio and batch runs share one implementation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from kinemesh_core.calibration.check import CheckOptions, CheckResult, check_calibration
from kinemesh_core.calibration.external import CameraPose, ExtrinsicsError, external_calibration, parse_poses
from kinemesh_core.calibration.pipeline import CalibrationOptions, CameraCapture, calibrate
from kinemesh_core.calibration.report import CalibrationResult, CameraCalibration, load_calibration, save_calibration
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
    caps, grid, name, _ = read_capture_skipping(
        session_dir, capture, kind=kind, max_frames=max_frames, sensors=sensors, skip_bad=False
    )
    return caps, grid, name


def read_capture_skipping(
    session_dir: str | Path, capture: str | None = None, *, kind: str = "calibration", max_frames: int = 8,
    sensors: Sequence[str] | None = None, skip_bad: bool = True,
) -> tuple[list[CameraCapture], MarkerGrid | None, str, dict[str, str]]:  # fmt: skip
    """:func:`read_capture` that leaves out (``skip_bad``) a sensor whose recording cannot be read or holds no
    IR frame, returning ``{sensor id: why}`` last; ValueError when no sensor is left."""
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
    skipped: dict[str, str] = {}
    for sid in chosen:
        info = session.manifest.sensor(sid)
        try:
            frames = [f for f in session.frames(capture, [sid]) if f.ir is not None]
        except (RecordingError, OSError, ValueError) as exc:
            if not skip_bad:
                raise ValueError(f"{sid}/{capture}: {exc}") from None
            skipped[sid] = f"its recording of {capture} cannot be read ({exc})"
            continue
        if not frames:
            if not skip_bad:
                raise ValueError(f"{sid}/{capture}: no frames with an IR image; calibration needs IR + depth")
            skipped[sid] = f"its recording of {capture} holds no frame with an IR image"
            continue
        pick = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
        ir = np.stack([np.asarray(frames[i].ir) for i in pick])
        depth = np.stack([np.asarray(frames[i].depth_mm) for i in pick])
        if info.depth_scale_mm != 1.0:
            depth = np.clip(np.rint(depth * info.depth_scale_mm), 0, 65535).astype(np.uint16)
        out.append(CameraCapture(sid, info.depth, ir, depth))
    if not out:
        raise ValueError(
            f"session {session_dir}: no sensor's recording of {capture} can be read: "
            + "; ".join(f"{k}: {v}" for k, v in skipped.items())
        )
    return out, session.manifest.marker_grid, capture, skipped


def _unreadable_camera(sensor_id: str, intrinsics: Any, why: str) -> CameraCalibration:
    """The report entry of a camera left out because its data could not be read (no pose, verdict failed)."""
    nan = float("nan")
    return CameraCalibration(
        sensor_id=sensor_id, verdict="failed", T_world_camera=None, intrinsics=intrinsics, n_frames=0,
        n_candidates=0, n_markers_used=0, n_axis_markers=0, residual_rms_mm=nan, residual_max_mm=nan,
        reprojection_rms_px=nan, held_out=None, depth_bias_mm=nan, height_m=nan, view_tilt_deg=nan,
        upside_down=False, image_coverage=0.0, observations=(), rejected=(), issues=("unreadable_recording",),
        advice=(f"camera {sensor_id} was left out: {why}; record the calibration capture again",),
    )  # fmt: skip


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
    skipped: Mapping[str, str] = field(default_factory=dict)  # cameras left out (unreadable data), and why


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

    A camera whose recording cannot be read is left out: the others are calibrated, and the left-out one appears
    in the result as a failed camera (no pose) whose advice says why. ValueError when no camera can be read."""
    from kinemesh_core.calibration.grids import load_grid
    from kinemesh_core.recording import open_session

    d = Path(session_dir)
    caps, grid_manifest, name, skipped = read_capture_skipping(d, capture, max_frames=frames)
    result = calibrate(caps, grid or grid_manifest or load_grid("default"), options)
    if skipped:
        manifest = open_session(d).manifest
        left_out = tuple(_unreadable_camera(sid, manifest.sensor(sid).depth, why) for sid, why in skipped.items())
        result = replace(
            result,
            verdict="failed",
            cameras=result.cameras + left_out,
            advice=tuple(c.advice[0] for c in left_out) + result.advice,
        )
    target = d / CALIBRATION_FILE
    kept = result.verdict == "failed" and target.exists()
    if kept:
        target = d / FAILED_CALIBRATION_FILE
    save_calibration(target, result)
    return SessionCalibration(result, target, name, kept, skipped)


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
