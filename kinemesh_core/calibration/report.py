"""The calibration result: poses, errors in mm, what was used and rejected, a verdict and advice.

Everything an operator needs to trust (or fix) a calibration is in :class:`CalibrationResult`; it round-trips
through JSON (``SESSION/calibration.json``, format in ``docs/calibration.md``) with :func:`save_calibration`
and :func:`load_calibration`. A camera without a trustworthy pose has ``T_world_camera = None`` and verdict
``failed``: a wrong pose is never written as if it were right.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.typed import Array

Verdict = Literal["good", "poor", "failed"]
VERDICTS: tuple[str, ...] = ("good", "poor", "failed")
FORMAT_VERSION = 1


def worst(verdicts: Sequence[str]) -> Verdict:
    """The worst of several verdicts (``failed`` < ``poor`` < ``good``); ``failed`` for none."""
    if not verdicts:
        return "failed"
    return _verdict(max(verdicts, key=VERDICTS.index))


@dataclass(frozen=True)
class MarkerObservation:
    """One marker seen by one camera.

    ``residual_mm``: on the floor, how far the camera's ray through the detected centroid lands from the
    marker's estimated position; ``reprojection_px`` the same in the image; ``depth_residual_mm`` measured minus
    predicted depth after removing the camera's depth bias. ``used`` is False with ``reason`` for outliers.
    """

    marker: str
    index: int
    pixel: tuple[float, float]
    residual_mm: float
    reprojection_px: float
    depth_residual_mm: float
    used: bool = True
    reason: str = ""


@dataclass(frozen=True)
class RejectedCandidate:
    """A bright spot that did not become a marker observation, and why."""

    pixel: tuple[float, float]
    reason: str


@dataclass(frozen=True)
class HeldOutCheck:
    """Leave-markers-out check: markers excluded from the fit, then predicted by it (mm on the floor)."""

    rms_mm: float
    max_mm: float
    n_markers: int
    folds: int


@dataclass(frozen=True)
class CameraCalibration:
    """Calibration of one camera.

    T_world_camera : (4, 4) or None when the camera failed. ``issues`` are stable codes (for programs),
    ``advice`` plain sentences (for people). Distances in mm, angles in degrees.
    """

    sensor_id: str
    verdict: Verdict
    T_world_camera: Array | None
    intrinsics: CameraIntrinsics
    n_frames: int
    n_candidates: int
    n_markers_used: int
    n_axis_markers: int
    residual_rms_mm: float
    residual_max_mm: float
    reprojection_rms_px: float
    held_out: HeldOutCheck | None
    depth_bias_mm: float
    height_m: float
    view_tilt_deg: float
    upside_down: bool
    image_coverage: float
    observations: tuple[MarkerObservation, ...]
    rejected: tuple[RejectedCandidate, ...]
    issues: tuple[str, ...]
    advice: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return self.T_world_camera is not None and self.verdict != "failed"


@dataclass(frozen=True)
class MarkerReport:
    """One marker over all cameras: estimated position, offset from its nominal spot, agreement."""

    marker: str
    index: int
    position_world: tuple[float, float, float]
    offset_from_nominal_mm: float
    n_cameras: int
    residual_rms_mm: float


@dataclass(frozen=True)
class CalibrationResult:
    """Calibration of a whole rig. ``verdict`` is the worst camera's; ``advice`` lists what to do first.

    ``grid`` is the marker grid the poses were fitted to, None for poses given from outside
    (``kinemesh calibrate --from``, a ``rig.yaml`` with ``T_world_camera``)."""

    verdict: Verdict
    cameras: tuple[CameraCalibration, ...]
    markers: tuple[MarkerReport, ...]
    grid: MarkerGrid | None
    residual_rms_mm: float
    held_out_rms_mm: float
    advice: tuple[str, ...]
    elapsed_s: float = 0.0

    def __bool__(self) -> bool:
        return self.verdict != "failed"

    def camera(self, sensor_id: str) -> CameraCalibration:
        for c in self.cameras:
            if c.sensor_id == sensor_id:
                return c
        raise ValueError(f"no camera {sensor_id!r} in this calibration; it has {[c.sensor_id for c in self.cameras]}")

    @property
    def T_world_camera(self) -> dict[str, Array]:
        """Poses of the cameras that have one (failed cameras are left out)."""
        return {c.sensor_id: c.T_world_camera for c in self.cameras if c.T_world_camera is not None}

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "kinemesh.calibration",
            "version": FORMAT_VERSION,
            "verdict": self.verdict,
            "residual_rms_mm": _num(self.residual_rms_mm),
            "held_out_rms_mm": _num(self.held_out_rms_mm),
            "elapsed_s": round(self.elapsed_s, 4),
            "advice": list(self.advice),
            "grid": None if self.grid is None else self.grid.to_dict(),
            "cameras": [_camera_to_dict(c) for c in self.cameras],
            "markers": [
                {
                    "marker": m.marker,
                    "index": m.index,
                    "position_world": list(m.position_world),
                    "offset_from_nominal_mm": _num(m.offset_from_nominal_mm),
                    "n_cameras": m.n_cameras,
                    "residual_rms_mm": _num(m.residual_rms_mm),
                }
                for m in self.markers
            ],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CalibrationResult:
        """Inverse of :meth:`to_dict`. Only ``format``, ``verdict``, ``cameras`` and per camera ``sensor_id``,
        ``verdict``, ``T_world_camera`` and ``intrinsics`` are required (every missing one is named at once); the
        marker grid, the markers and the error numbers are optional (poses given from outside have none)."""
        if d.get("format") != "kinemesh.calibration":
            raise ValueError(f"not a kinemesh calibration (format field is {d.get('format')!r})")
        if int(d.get("version", -1)) > FORMAT_VERSION:
            raise ValueError(
                f"calibration format version {d.get('version')} is newer than this kinemesh reads "
                f"({FORMAT_VERSION}); upgrade kinemesh"
            )
        missing = [k for k in ("verdict", "cameras") if k not in d]
        cams_raw = d.get("cameras", [])
        if not isinstance(cams_raw, list):
            raise ValueError(f"calibration field 'cameras' must be a list, got {type(cams_raw).__name__}")
        for i, c in enumerate(cams_raw):
            if not isinstance(c, dict):
                raise ValueError(f"calibration field 'cameras[{i}]' must be an object, got {type(c).__name__}")
            missing += [f"cameras[{i}].{k}" for k in _CAMERA_REQUIRED if k not in c]
        if missing:
            raise ValueError(
                f"calibration file is missing the field{'s' if len(missing) > 1 else ''} {', '.join(missing)}"
            )
        try:
            grid_raw = d.get("grid")
            return cls(
                verdict=_verdict(d["verdict"]),
                cameras=tuple(_camera_from_dict(c) for c in cams_raw),
                markers=tuple(
                    MarkerReport(
                        str(m["marker"]),
                        int(m["index"]),
                        tuple(float(v) for v in m["position_world"]),  # type: ignore[arg-type]
                        _unnum(m.get("offset_from_nominal_mm")),
                        int(m.get("n_cameras", 0)),
                        _unnum(m.get("residual_rms_mm")),
                    )
                    for m in d.get("markers", [])
                ),
                grid=None if grid_raw is None else MarkerGrid.from_dict(grid_raw),
                residual_rms_mm=_unnum(d.get("residual_rms_mm")),
                held_out_rms_mm=_unnum(d.get("held_out_rms_mm")),
                advice=tuple(str(a) for a in d.get("advice", [])),
                elapsed_s=float(d.get("elapsed_s", 0.0)),
            )
        except KeyError as exc:
            raise ValueError(f"calibration file is missing the field {exc.args[0]!r}") from None


_CAMERA_REQUIRED = ("sensor_id", "verdict", "T_world_camera", "intrinsics")


def _num(x: float) -> float | None:
    """JSON has no NaN/inf: write null."""
    return round(float(x), 4) if np.isfinite(x) else None


def _unnum(x: Any) -> float:
    return float("nan") if x is None else float(x)


def _verdict(v: Any) -> Verdict:
    if v not in VERDICTS:
        raise ValueError(f"verdict must be one of {VERDICTS}, got {v!r}")
    return v


def _camera_to_dict(c: CameraCalibration) -> dict[str, Any]:
    return {
        "sensor_id": c.sensor_id,
        "verdict": c.verdict,
        "T_world_camera": None if c.T_world_camera is None else np.asarray(c.T_world_camera).tolist(),
        "intrinsics": c.intrinsics.to_dict(),
        "n_frames": c.n_frames,
        "n_candidates": c.n_candidates,
        "n_markers_used": c.n_markers_used,
        "n_axis_markers": c.n_axis_markers,
        "residual_rms_mm": _num(c.residual_rms_mm),
        "residual_max_mm": _num(c.residual_max_mm),
        "reprojection_rms_px": _num(c.reprojection_rms_px),
        "held_out": None
        if c.held_out is None
        else {
            "rms_mm": _num(c.held_out.rms_mm),
            "max_mm": _num(c.held_out.max_mm),
            "n_markers": c.held_out.n_markers,
            "folds": c.held_out.folds,
        },
        "depth_bias_mm": _num(c.depth_bias_mm),
        "height_m": _num(c.height_m),
        "view_tilt_deg": _num(c.view_tilt_deg),
        "upside_down": c.upside_down,
        "image_coverage": _num(c.image_coverage),
        "issues": list(c.issues),
        "advice": list(c.advice),
        "observations": [
            {
                "marker": o.marker,
                "index": o.index,
                "pixel": [round(o.pixel[0], 3), round(o.pixel[1], 3)],
                "residual_mm": _num(o.residual_mm),
                "reprojection_px": _num(o.reprojection_px),
                "depth_residual_mm": _num(o.depth_residual_mm),
                "used": o.used,
                "reason": o.reason,
            }
            for o in c.observations
        ],
        "rejected": [{"pixel": [round(r.pixel[0], 2), round(r.pixel[1], 2)], "reason": r.reason} for r in c.rejected],
    }


def _camera_from_dict(d: dict[str, Any]) -> CameraCalibration:
    T = d.get("T_world_camera")
    ho = d.get("held_out")
    return CameraCalibration(
        sensor_id=str(d["sensor_id"]),
        verdict=_verdict(d["verdict"]),
        T_world_camera=None if T is None else np.asarray(T, dtype=np.float64).reshape(4, 4),
        intrinsics=CameraIntrinsics.from_dict(d["intrinsics"]),
        n_frames=int(d.get("n_frames", 0)),
        n_candidates=int(d.get("n_candidates", 0)),
        n_markers_used=int(d.get("n_markers_used", 0)),
        n_axis_markers=int(d.get("n_axis_markers", 0)),
        residual_rms_mm=_unnum(d.get("residual_rms_mm")),
        residual_max_mm=_unnum(d.get("residual_max_mm")),
        reprojection_rms_px=_unnum(d.get("reprojection_rms_px")),
        held_out=None
        if ho is None
        else HeldOutCheck(_unnum(ho["rms_mm"]), _unnum(ho["max_mm"]), int(ho["n_markers"]), int(ho["folds"])),
        depth_bias_mm=_unnum(d.get("depth_bias_mm")),
        height_m=_unnum(d.get("height_m")),
        view_tilt_deg=_unnum(d.get("view_tilt_deg")),
        upside_down=bool(d.get("upside_down", False)),
        image_coverage=_unnum(d.get("image_coverage")),
        observations=tuple(
            MarkerObservation(
                str(o["marker"]),
                int(o["index"]),
                (float(o["pixel"][0]), float(o["pixel"][1])),
                _unnum(o["residual_mm"]),
                _unnum(o["reprojection_px"]),
                _unnum(o["depth_residual_mm"]),
                bool(o.get("used", True)),
                str(o.get("reason", "")),
            )
            for o in d.get("observations", [])
        ),
        rejected=tuple(
            RejectedCandidate((float(r["pixel"][0]), float(r["pixel"][1])), str(r["reason"]))
            for r in d.get("rejected", [])
        ),
        issues=tuple(str(i) for i in d.get("issues", [])),
        advice=tuple(str(a) for a in d.get("advice", [])),
    )


def save_calibration(path: str | Path, result: CalibrationResult) -> Path:
    """Write ``result`` as JSON (atomically: a temporary file renamed into place). Returns the path."""
    p = Path(path)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(result.to_dict(), indent=1) + "\n")
    tmp.replace(p)
    return p


def load_calibration(path: str | Path) -> CalibrationResult:
    """Read a calibration written by :func:`save_calibration`; ValueError with the reason if it is not one."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"no calibration file at {p}; run `kinemesh calibrate SESSION` first")
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p} is not valid JSON ({exc})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{p} does not hold a calibration object")
    return CalibrationResult.from_dict(d)


def format_report(result: CalibrationResult) -> str:
    """A plain-text report table for the terminal."""
    lines = [f"Calibration: {result.verdict.upper()}  (residual RMS {_fmt(result.residual_rms_mm)} mm, "
             f"held-out {_fmt(result.held_out_rms_mm)} mm, {result.elapsed_s:.1f} s)", ""]  # fmt: skip
    head = f"{'camera':<12} {'verdict':<7} {'markers':>7} {'axis':>4} {'rms mm':>7} {'max mm':>7} {'held-out':>8} "
    head += f"{'px rms':>6} {'bias mm':>7} {'height m':>8} {'tilt':>5}"
    lines += [head, "-" * len(head)]
    for c in result.cameras:
        ho = c.held_out.rms_mm if c.held_out else float("nan")
        lines.append(
            f"{c.sensor_id:<12} {c.verdict:<7} {c.n_markers_used:>7} {c.n_axis_markers:>4} "
            f"{_fmt(c.residual_rms_mm):>7} {_fmt(c.residual_max_mm):>7} {_fmt(ho):>8} "
            f"{_fmt(c.reprojection_rms_px, 2):>6} {_fmt(c.depth_bias_mm):>7} {_fmt(c.height_m, 2):>8} "
            f"{_fmt(c.view_tilt_deg, 0):>5}"
        )
    off = sorted((m for m in result.markers if np.isfinite(m.offset_from_nominal_mm)),
                 key=lambda m: -m.offset_from_nominal_mm)[:3]  # fmt: skip
    if off:
        lines += ["", "Largest marker offsets from the layout: " + ", ".join(
            f"{m.marker} {m.offset_from_nominal_mm:.1f} mm" for m in off)]  # fmt: skip
    if result.advice:
        lines += ["", "What to do:"] + [f"  - {a}" for a in result.advice]
    return "\n".join(lines)


def _fmt(x: float, nd: int = 1) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{nd}f}"
