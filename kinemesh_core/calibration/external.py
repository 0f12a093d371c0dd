"""Camera poses given from outside: a ``rig.yaml``-style cameras block or OpenCV ``rvec``/``tvec`` per camera.

Two layouts are read (format in ``docs/calibration.md``, "Poses from outside"):

* ``cameras: {<camera>: {T_world_camera: 4x4}}`` — the camera-to-world transform (``p_world = T @ p_camera``),
  metres, the world frame of ``docs/conventions.md``;
* ``{<camera>: {rvec: [3], tvec: [3]}}`` (optionally under ``cameras:``) — OpenCV's extrinsics, which map
  **world to camera** (``p_camera = R(rvec) @ p_world + tvec``, as ``cv2.solvePnP`` and ``cv2.calibrateCamera``
  give them); they are inverted here.

Each camera may also give ``depth_bias_mm`` (measured minus true depth), applied in processing like the bias
a floor-marker calibration estimates. Every problem of the file (missing fields, unknown cameras, matrices that
are not rigid) is reported at once, in one line that names the file and the fields.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kinemesh_core.calibration.report import CalibrationResult, CameraCalibration
from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.transforms import rotvec_to_matrix
from kinemesh_core.typed import Array

RIGID_TOLERANCE = 1e-3  # max |R·Rᵀ − I| accepted (poses typed with 4-6 digits); R is then re-orthonormalised


class ExtrinsicsError(ValueError):
    """A poses file that cannot be used; ``str()`` is one line naming the file and every bad field."""

    def __init__(self, file: str, problems: Sequence[str]) -> None:
        self.file = file
        self.problems = tuple(problems)
        super().__init__(f"{file}: {'; '.join(self.problems)}")


@dataclass(frozen=True)
class CameraPose:
    """One camera's pose from outside: ``T_world_camera`` (4, 4) rigid, and its depth bias in mm (0: none)."""

    sensor_id: str
    T_world_camera: Array
    depth_bias_mm: float = 0.0


def _matrix(x: Any, shape: tuple[int, ...]) -> Array | None:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if a.shape != shape or not np.all(np.isfinite(a)):
        return None
    return a


def _vec3(x: Any) -> Array | None:
    """3 finite numbers, flat or as OpenCV's (3, 1) column."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if a.size != 3 or not np.all(np.isfinite(a)):
        return None
    return a.reshape(3)


def rigid_problem(T: Array) -> str | None:
    """Why ``T`` (4, 4) is not a rigid transform, or None when it is one (within :data:`RIGID_TOLERANCE`)."""
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        return f"is not a rigid transform (last row {T[3].tolist()}, not [0, 0, 0, 1])"
    R = T[:3, :3]
    dev = float(np.max(np.abs(R @ R.T - np.eye(3))))
    if dev > RIGID_TOLERANCE:
        return f"is not a rigid transform (R·Rᵀ deviates from the identity by {dev:.3g})"
    if np.linalg.det(R) < 0:
        return "is not a rigid transform (a reflection: det R < 0)"
    return None


def _orthonormal(T: Array) -> Array:
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = T.copy()
    out[:3, :3] = U @ Vt
    return out


def parse_poses(data: Any, *, file: str, sensors: Sequence[str] | None = None) -> dict[str, CameraPose]:
    """The poses of a parsed YAML/JSON document (either layout of the module docstring).

    ``sensors`` are the rig's camera names (a camera outside it is an error); ``file`` names the file in the
    messages. Raises :class:`ExtrinsicsError` listing every problem at once.
    """
    problems: list[str] = []
    if not isinstance(data, dict):
        raise ExtrinsicsError(file, [f"must hold a mapping of cameras, got {type(data).__name__}"])
    block = data.get("cameras", data) if isinstance(data.get("cameras"), dict) else data
    prefix = "cameras." if block is not data else ""
    if not block:
        raise ExtrinsicsError(file, [f"{prefix or 'cameras'}: no camera given"])
    out: dict[str, CameraPose] = {}
    for name, entry in block.items():
        where = f"{prefix}{name}"
        if sensors is not None and name not in sensors:
            problems.append(f"{where}: unknown camera (the rig has {', '.join(sensors)})")
            continue
        if not isinstance(entry, dict):
            problems.append(f"{where}: must be a mapping with T_world_camera, or rvec and tvec")
            continue
        T: Array | None = None
        if "T_world_camera" in entry:
            T = _matrix(entry["T_world_camera"], (4, 4))
            if T is None:
                problems.append(f"{where}.T_world_camera: must be a 4x4 matrix of finite numbers")
                continue
            why = rigid_problem(T)
            if why is not None:
                problems.append(f"{where}.T_world_camera: {why}")
                continue
        elif "rvec" in entry or "tvec" in entry:
            miss = [k for k in ("rvec", "tvec") if k not in entry]
            if miss:
                problems.append(", ".join(f"{where}.{k}: missing" for k in miss))
                continue
            r, t = _vec3(entry["rvec"]), _vec3(entry["tvec"])
            bad = [k for k, v in (("rvec", r), ("tvec", t)) if v is None]
            if bad or r is None or t is None:
                problems.append(", ".join(f"{where}.{k}: must be 3 finite numbers" for k in bad))
                continue
            T_cw = np.eye(4)
            T_cw[:3, :3] = rotvec_to_matrix(r)
            T_cw[:3, 3] = t
            T = np.asarray(np.linalg.inv(T_cw), dtype=np.float64)
        else:
            problems.append(f"{where}: missing T_world_camera (or rvec and tvec)")
            continue
        bias = entry.get("depth_bias_mm", 0.0)
        if isinstance(bias, bool) or not isinstance(bias, int | float) or not np.isfinite(bias):
            problems.append(f"{where}.depth_bias_mm: must be a number of mm, got {bias!r}")
            continue
        assert T is not None
        out[str(name)] = CameraPose(str(name), _orthonormal(T), float(bias))
    if problems:
        raise ExtrinsicsError(file, problems)
    return out


def external_calibration(
    poses: Mapping[str, CameraPose], intrinsics: Mapping[str, CameraIntrinsics], *, source: str
) -> CalibrationResult:
    """A :class:`CalibrationResult` holding poses given from outside (no marker grid, no residuals).

    ``intrinsics`` gives each camera's depth intrinsics (every pose needs one); ``source`` names where the poses
    came from (kept in the advice).
    """
    cams = []
    for sid, pose in poses.items():
        if sid not in intrinsics:
            raise ValueError(f"no intrinsics for camera {sid!r}; cameras with intrinsics: {sorted(intrinsics)}")
        nan = float("nan")
        cams.append(
            CameraCalibration(
                sensor_id=sid,
                verdict="good",
                T_world_camera=pose.T_world_camera,
                intrinsics=intrinsics[sid],
                n_frames=0,
                n_candidates=0,
                n_markers_used=0,
                n_axis_markers=0,
                residual_rms_mm=nan,
                residual_max_mm=nan,
                reprojection_rms_px=nan,
                held_out=None,
                depth_bias_mm=pose.depth_bias_mm,
                height_m=float(pose.T_world_camera[2, 3]),
                view_tilt_deg=nan,
                upside_down=False,
                image_coverage=nan,
                observations=(),
                rejected=(),
                issues=("external",),
                advice=(),
            )
        )
    return CalibrationResult(
        verdict="good",
        cameras=tuple(cams),
        markers=(),
        grid=None,
        residual_rms_mm=float("nan"),
        held_out_rms_mm=float("nan"),
        advice=(f"poses given from {source}; not checked against floor markers",),
    )
