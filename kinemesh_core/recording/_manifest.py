"""``session.json``: the rig and the list of captures of one session folder."""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemesh_core import __version__
from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.recording._types import RecordingError

MANIFEST_NAME = "session.json"
MANIFEST_FORMAT = "kinemesh-session"
MANIFEST_VERSION = 1
CAPTURE_KINDS = ("calibration", "init", "take")
SENSOR_MODELS = ("kinect_v2", "kinect_v1", "ideal", "realsense", "azure_kinect", "orbbec", "other")

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


def _check_name(what: str, name: Any) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(
            f"{what} must be 1-64 characters of letters, digits, '.', '_' or '-' starting with a letter or digit "
            f"(it names files), got {name!r}"
        )
    return name


def take_name(number: int) -> str:
    """The conventional name of take ``number`` (1-based): ``take-001``."""
    if number < 1:
        raise ValueError(f"take numbers start at 1, got {number}")
    return f"take-{number:03d}"


@dataclass(frozen=True, eq=False)
class SensorInfo:
    """One RGB-D sensor of the rig.

    ``T_depth_color`` (4, 4) maps colour-camera coordinates into the depth camera's frame.
    ``depth_scale_mm``: millimetres per depth unit on disk (1.0 for every sensor kinemesh writes).
    """

    sensor_id: str
    model: str
    depth: CameraIntrinsics
    color: CameraIntrinsics | None = None
    T_depth_color: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    serial: str = ""
    depth_scale_mm: float = 1.0
    nominal_rate_hz: float = 30.0

    def __post_init__(self) -> None:
        _check_name("sensor_id", self.sensor_id)
        if self.model not in SENSOR_MODELS:
            raise ValueError(f"sensor {self.sensor_id}: model must be one of {SENSOR_MODELS}, got {self.model!r}")
        if not isinstance(self.depth, CameraIntrinsics):
            raise ValueError(
                f"sensor {self.sensor_id}: depth must be CameraIntrinsics, got {type(self.depth).__name__}"
            )
        if self.color is not None and not isinstance(self.color, CameraIntrinsics):
            raise ValueError(f"sensor {self.sensor_id}: color must be CameraIntrinsics or None")
        T = np.array(self.T_depth_color, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"sensor {self.sensor_id}: T_depth_color must be a finite 4x4 matrix, got shape {T.shape}")
        R = T[:3, :3]
        if (
            not np.allclose(T[3], [0, 0, 0, 1])
            or not np.allclose(R @ R.T, np.eye(3), atol=1e-6)
            or np.linalg.det(R) < 0
        ):
            raise ValueError(
                f"sensor {self.sensor_id}: T_depth_color must be a rigid transform (rotation + translation)"
            )
        T.flags.writeable = False
        object.__setattr__(self, "T_depth_color", T)
        if not self.depth_scale_mm > 0:
            raise ValueError(f"sensor {self.sensor_id}: depth_scale_mm must be > 0, got {self.depth_scale_mm}")
        if not self.nominal_rate_hz > 0:
            raise ValueError(f"sensor {self.sensor_id}: nominal_rate_hz must be > 0, got {self.nominal_rate_hz}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SensorInfo):
            return NotImplemented
        return (
            self.sensor_id,
            self.model,
            self.depth,
            self.color,
            self.serial,
            self.depth_scale_mm,
            self.nominal_rate_hz,
        ) == (
            other.sensor_id,
            other.model,
            other.depth,
            other.color,
            other.serial,
            other.depth_scale_mm,
            other.nominal_rate_hz,
        ) and np.array_equal(self.T_depth_color, other.T_depth_color)

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self) -> dict[str, Any]:
        return {
            "sensor_id": self.sensor_id,
            "model": self.model,
            "serial": self.serial,
            "depth_intrinsics": self.depth.to_dict(),
            "color_intrinsics": None if self.color is None else self.color.to_dict(),
            "T_depth_color": self.T_depth_color.tolist(),
            "depth_scale_mm": self.depth_scale_mm,
            "nominal_rate_hz": self.nominal_rate_hz,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "sensor") -> SensorInfo:
        _require(d, ("sensor_id", "model", "depth_intrinsics"), where)
        w = f"{where} {d.get('sensor_id')!r}"
        try:
            depth = CameraIntrinsics.from_dict(_obj(d["depth_intrinsics"], f"{w}.depth_intrinsics"))
            col = d.get("color_intrinsics")
            color = None if col is None else CameraIntrinsics.from_dict(_obj(col, f"{w}.color_intrinsics"))
            return cls(
                sensor_id=d["sensor_id"],
                model=d["model"],
                depth=depth,
                color=color,
                T_depth_color=np.asarray(d.get("T_depth_color", np.eye(4).tolist()), dtype=np.float64),
                serial=str(d.get("serial", "")),
                depth_scale_mm=float(d.get("depth_scale_mm", 1.0)),
                nominal_rate_hz=float(d.get("nominal_rate_hz", 30.0)),
            )
        except (TypeError, ValueError) as exc:
            raise ValueError(f"session.json: {w}: {exc}") from None


@dataclass(frozen=True)
class CaptureInfo:
    """One capture of a session: ``kind`` is calibration, init or take; ``name`` names its folder.

    ``sensors`` lists the sensors that recorded it (empty = all sensors of the rig).
    """

    name: str
    kind: str
    sensors: tuple[str, ...] = ()
    started_utc: str | None = None
    duration_s: float | None = None
    notes: str = ""

    def __post_init__(self) -> None:
        _check_name("capture name", self.name)
        if self.kind not in CAPTURE_KINDS:
            raise ValueError(f"capture {self.name!r}: kind must be one of {CAPTURE_KINDS}, got {self.kind!r}")
        object.__setattr__(self, "sensors", tuple(self.sensors))
        for s in self.sensors:
            _check_name(f"capture {self.name!r}: sensor id", s)
        if self.duration_s is not None and not self.duration_s >= 0:
            raise ValueError(f"capture {self.name!r}: duration_s must be >= 0, got {self.duration_s}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "kind": self.kind,
            "sensors": list(self.sensors),
            "started_utc": self.started_utc,
            "duration_s": self.duration_s,
            "notes": self.notes,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "capture") -> CaptureInfo:
        _require(d, ("name", "kind"), where)
        try:
            dur = d.get("duration_s")
            return cls(
                name=d["name"],
                kind=d["kind"],
                sensors=tuple(d.get("sensors") or ()),
                started_utc=d.get("started_utc"),
                duration_s=None if dur is None else float(dur),
                notes=str(d.get("notes", "")),
            )
        except (TypeError, ValueError) as exc:
            raise ValueError(f"session.json: {where}: {exc}") from None


def _now_utc() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


@dataclass(frozen=True)
class SessionManifest:
    """Contents of ``session.json``."""

    session_id: str
    sensors: tuple[SensorInfo, ...]
    captures: tuple[CaptureInfo, ...] = ()
    marker_grid: MarkerGrid | None = None
    created_utc: str = field(default_factory=_now_utc)
    software: str = f"kinemesh {__version__}"
    format_version: int = MANIFEST_VERSION
    description: str = ""

    def __post_init__(self) -> None:
        _check_name("session_id", self.session_id)
        object.__setattr__(self, "sensors", tuple(self.sensors))
        object.__setattr__(self, "captures", tuple(self.captures))
        if not self.sensors:
            raise ValueError("session manifest needs at least one sensor")
        ids = [s.sensor_id for s in self.sensors]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"session manifest has duplicate sensor ids {dup}")
        names = [c.name for c in self.captures]
        dupc = sorted({n for n in names if names.count(n) > 1})
        if dupc:
            raise ValueError(f"session manifest has duplicate capture names {dupc}")
        for c in self.captures:
            unknown = sorted(set(c.sensors) - set(ids))
            if unknown:
                raise ValueError(f"capture {c.name!r} lists unknown sensors {unknown}; the rig has {ids}")
        if self.format_version != MANIFEST_VERSION:
            raise ValueError(f"session manifest format_version {self.format_version} is not {MANIFEST_VERSION}")

    @property
    def sensor_ids(self) -> tuple[str, ...]:
        return tuple(s.sensor_id for s in self.sensors)

    def sensor(self, sensor_id: str) -> SensorInfo:
        for s in self.sensors:
            if s.sensor_id == sensor_id:
                return s
        raise KeyError(f"no sensor {sensor_id!r} in this session; sensors: {list(self.sensor_ids)}")

    def capture(self, name: str) -> CaptureInfo:
        for c in self.captures:
            if c.name == name:
                return c
        raise KeyError(f"no capture {name!r} in this session; captures: {[c.name for c in self.captures]}")

    def capture_sensors(self, name: str) -> tuple[str, ...]:
        c = self.capture(name)
        return c.sensors or self.sensor_ids

    def with_capture(self, capture: CaptureInfo) -> SessionManifest:
        """A copy with ``capture`` added, or replacing the capture of the same name."""
        caps = [c for c in self.captures if c.name != capture.name]
        if len(caps) == len(self.captures):
            caps.append(capture)
        else:
            caps = [capture if c.name == capture.name else c for c in self.captures]
        return _replace(self, captures=tuple(caps))

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": MANIFEST_FORMAT,
            "format_version": self.format_version,
            "session_id": self.session_id,
            "created_utc": self.created_utc,
            "software": self.software,
            "description": self.description,
            "rig": {
                "sensors": [s.to_dict() for s in self.sensors],
                "marker_grid": None if self.marker_grid is None else self.marker_grid.to_dict(),
            },
            "captures": [c.to_dict() for c in self.captures],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SessionManifest:
        if not isinstance(d, dict):
            raise ValueError(f"session.json must hold a JSON object, got {type(d).__name__}")
        if d.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"session.json: field 'format' must be {MANIFEST_FORMAT!r}, got {d.get('format')!r}")
        v = d.get("format_version")
        if v != MANIFEST_VERSION:
            raise ValueError(
                f"session.json: field 'format_version' is {v!r}; this kinemesh reads version {MANIFEST_VERSION}"
            )
        _require(d, ("session_id", "rig"), "session.json")
        rig = _obj(d["rig"], "session.json: rig")
        _require(rig, ("sensors",), "session.json: rig")
        sensors_raw = rig["sensors"]
        if not isinstance(sensors_raw, list):
            raise ValueError("session.json: field 'rig.sensors' must be a list")
        sensors = tuple(
            SensorInfo.from_dict(_obj(s, f"rig.sensors[{i}]"), f"rig.sensors[{i}]") for i, s in enumerate(sensors_raw)
        )
        caps_raw = d.get("captures", [])
        if not isinstance(caps_raw, list):
            raise ValueError("session.json: field 'captures' must be a list")
        captures = tuple(
            CaptureInfo.from_dict(_obj(c, f"captures[{i}]"), f"captures[{i}]") for i, c in enumerate(caps_raw)
        )
        grid = None
        if rig.get("marker_grid") is not None:
            try:
                grid = MarkerGrid.from_dict(_obj(rig["marker_grid"], "rig.marker_grid"))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"session.json: rig.marker_grid: {exc}") from None
        try:
            return cls(
                session_id=d["session_id"],
                sensors=sensors,
                captures=captures,
                marker_grid=grid,
                created_utc=str(d.get("created_utc", "")),
                software=str(d.get("software", "")),
                format_version=int(v),
                description=str(d.get("description", "")),
            )
        except ValueError as exc:
            raise ValueError(f"session.json: {exc}") from None


def _replace(m: SessionManifest, **kw: Any) -> SessionManifest:
    from dataclasses import replace

    return replace(m, **kw)


def _obj(x: Any, where: str) -> dict[str, Any]:
    if not isinstance(x, dict):
        raise ValueError(f"session.json: field {where!r} must be a JSON object, got {type(x).__name__}")
    return x


def _require(d: dict[str, Any], keys: tuple[str, ...], where: str) -> None:
    for k in keys:
        if k not in d:
            raise ValueError(
                f"{where if where.startswith('session.json') else 'session.json: ' + where}: missing the field {k!r}"
            )


def read_manifest(session_dir: str | os.PathLike[str]) -> SessionManifest:
    """Read and validate ``SESSION/session.json``; :class:`RecordingError` with the reason otherwise."""
    p = Path(session_dir)
    f = p / MANIFEST_NAME
    if not p.is_dir():
        raise RecordingError(f"session folder {p} does not exist")
    if not f.is_file():
        raise RecordingError(f"{p} is not a kinemesh session: it has no {MANIFEST_NAME}")
    try:
        d = json.loads(f.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{f} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError:
        raise RecordingError(f"{f} is not UTF-8 text") from None
    try:
        return SessionManifest.from_dict(d)
    except ValueError as exc:
        raise RecordingError(str(exc)) from None


def write_manifest(session_dir: str | os.PathLike[str], manifest: SessionManifest) -> Path:
    """Write ``SESSION/session.json`` atomically (temp file in the same folder, fsync, rename)."""
    if not isinstance(manifest, SessionManifest):
        raise ValueError(f"write_manifest needs a SessionManifest, got {type(manifest).__name__}")
    p = Path(session_dir)
    p.mkdir(parents=True, exist_ok=True)
    text = json.dumps(manifest.to_dict(), indent=2) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=".session.", suffix=".json.tmp", dir=p)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p / MANIFEST_NAME)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p / MANIFEST_NAME
