"""Check mode: has a camera moved since it was calibrated?

A new IR + depth capture of the floor markers is compared with the stored calibration: detected markers are
matched to where the stored pose predicts them, the pose is re-estimated against the stored marker positions,
and the change is reported in degrees and millimetres. A camera bumped by more than the thresholds is
``moved``; one whose markers are no longer where it expects them at all is re-identified from the grid from
scratch (a large move) or reported ``failed`` with advice.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from kinemesh_core.calibration.matching import match_grid
from kinemesh_core.calibration.pipeline import CalibrationOptions, CameraCapture, observe_camera
from kinemesh_core.calibration.report import CalibrationResult
from kinemesh_core.calibration.solve import Observations, solve_cameras
from kinemesh_core.transforms import invert_transform, rotation_angle
from kinemesh_core.typed import Array

CheckStatus = Literal["ok", "moved", "failed", "not_calibrated"]


@dataclass(frozen=True)
class CheckOptions:
    """Thresholds of check mode: a camera that turned more than ``max_rotation_deg`` or whose centre moved more
    than ``max_translation_mm`` has moved (the calibration itself repeats to ~0.05 degrees / ~1 mm)."""

    max_rotation_deg: float = 0.2
    max_translation_mm: float = 4.0
    match_tolerance_px: float = 6.0
    min_markers: int = 6
    calibration: CalibrationOptions = field(default_factory=CalibrationOptions)


@dataclass(frozen=True)
class CameraCheck:
    """One camera's check: pose change since calibration (degrees, mm), median marker shift in the image."""

    sensor_id: str
    status: CheckStatus
    rotation_change_deg: float
    translation_change_mm: float
    marker_shift_px: float
    n_markers: int
    T_world_camera_now: Array | None
    advice: str = ""


@dataclass(frozen=True)
class CheckResult:
    """The rig's check: ``status`` is ``moved`` if any camera moved, ``failed`` if one could not be checked."""

    status: Literal["ok", "moved", "failed"]
    cameras: tuple[CameraCheck, ...]
    advice: tuple[str, ...]

    def __bool__(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict[str, Any]:
        def num(x: float) -> float | None:
            return round(float(x), 4) if np.isfinite(x) else None

        return {
            "status": self.status,
            "advice": list(self.advice),
            "cameras": [
                {
                    "sensor_id": c.sensor_id,
                    "status": c.status,
                    "rotation_change_deg": num(c.rotation_change_deg),
                    "translation_change_mm": num(c.translation_change_mm),
                    "marker_shift_px": num(c.marker_shift_px),
                    "n_markers": c.n_markers,
                    "T_world_camera_now": None if c.T_world_camera_now is None else c.T_world_camera_now.tolist(),
                    "advice": c.advice,
                }
                for c in self.cameras
            ],
        }


def _nan_check(sid: str, status: CheckStatus, advice: str, n: int = 0, shift: float = float("nan")) -> CameraCheck:
    return CameraCheck(sid, status, float("nan"), float("nan"), shift, n, None, advice)


def check_calibration(
    stored: CalibrationResult, captures: Sequence[CameraCapture], options: CheckOptions | None = None
) -> CheckResult:
    """Compare new captures with a stored calibration and report moved cameras.

    Parameters
    ----------
    stored : the calibration to check against (``load_calibration(SESSION / "calibration.json")``).
    captures : new frames of (some of) the calibrated cameras.
    options : thresholds in degrees and mm.
    """
    opts = options or CheckOptions()
    if not captures:
        raise ValueError("check_calibration needs at least one camera capture")
    grid = stored.grid
    if grid is None:
        raise ValueError(
            "the stored calibration was given from outside (no marker grid); a capture can only be checked "
            "against a floor-marker calibration"
        )
    model = grid.all_points_world()
    for m in stored.markers:
        model[m.index] = m.position_world
    out: list[CameraCheck] = []
    for cap in captures:
        sid = cap.sensor_id
        try:
            cal = stored.camera(sid)
        except ValueError:
            cal = None
        if cal is None or cal.T_world_camera is None:
            out.append(_nan_check(sid, "not_calibrated", f"camera {sid} has no stored calibration: calibrate it first"))
            continue
        T0 = np.asarray(cal.T_world_camera)
        ob = observe_camera(cap, opts.calibration)
        cam = ob.intrinsics
        if len(ob.pixels) < opts.min_markers:
            out.append(
                _nan_check(
                    sid,
                    "failed",
                    f"camera {sid} sees only {len(ob.pixels)} floor marker(s) now (it saw {cal.n_markers_used} when "
                    "calibrated): it may have been moved or covered. Check its view, then recalibrate",
                    len(ob.pixels),
                )
            )
            continue
        T_cw0 = invert_transform(T0)
        pc = model @ T_cw0[:3, :3].T + T_cw0[:3, 3]
        front = pc[:, 2] > 0.1
        pred = np.full((len(model), 2), np.inf)
        pred[front] = cam.project(pc[front])
        from scipy.spatial import cKDTree

        d, idx = cKDTree(pred[front]).query(ob.pixels)
        front_idx = np.nonzero(front)[0]
        labels = np.where(d < opts.match_tolerance_px, front_idx[np.minimum(idx, len(front_idx) - 1)], -1)
        shift = float(np.median(d[labels >= 0])) if np.any(labels >= 0) else float("inf")
        T_init = T0
        if np.sum(labels >= 0) < max(opts.min_markers, 0.5 * len(ob.pixels)):
            # Markers are far from where they were: re-identify from the grid from scratch.
            if ob.floor is None:
                out.append(_nan_check(sid, "failed", f"camera {sid}: no floor in view; check the camera", 0))
                continue
            gm = match_grid(ob.points_camera, ob.pixels, ob.floor, grid, cam, ob.background_depth_m,
                           opts.calibration.matching)  # fmt: skip
            if not gm.ok or gm.T_world_camera is None:
                out.append(
                    _nan_check(
                        sid,
                        "failed",
                        f"camera {sid}: its markers are no longer where they were and the grid cannot be "
                        f"re-identified ({gm.detail}): it was moved a lot or its view is blocked; recalibrate",
                        len(ob.pixels),
                    )
                )
                continue
            labels = gm.labels
            T_init = gm.T_world_camera
            shift = float("nan")
        g = labels >= 0
        obs = Observations(
            np.zeros(int(g.sum()), np.int64),
            labels[g].astype(np.int64),
            ob.pixels[g],
            ob.points_camera[g, 2],
            np.ones(int(g.sum())),
        )
        sol = solve_cameras(T_init[None], [cam], obs, model, free_markers=False, options=opts.calibration.solve)
        T1 = sol.T_world_camera[0]
        dR = float(np.degrees(rotation_angle(T0[:3, :3].T @ T1[:3, :3])))
        dt = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]) * 1000.0)
        moved = dR > opts.max_rotation_deg or dt > opts.max_translation_mm
        advice = (
            f"camera {sid} has moved since calibration ({dR:.2f} degrees, {dt:.0f} mm): fix it and recalibrate "
            "before the next take (kinemesh calibrate SESSION)"
            if moved
            else ""
        )
        out.append(CameraCheck(sid, "moved" if moved else "ok", dR, dt, shift, int(g.sum()), T1, advice))
    status: Literal["ok", "moved", "failed"] = "ok"
    if any(c.status == "moved" for c in out):
        status = "moved"
    if any(c.status in ("failed", "not_calibrated") for c in out):
        status = "failed"
    return CheckResult(status, tuple(out), tuple(c.advice for c in out if c.advice))
