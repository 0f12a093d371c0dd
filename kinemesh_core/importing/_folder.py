"""The generic multi-camera folder (``docs/import.md``): read and validate it into a :class:`FolderRecording`.

Nothing is decoded here: the folder's YAML and JSON files are read and checked, the image files listed and
their timestamps parsed, the frames assigned to the captures on the master clock. Every problem of one file is
reported at once (:class:`ImportFailure`), before anything is written.
"""

from __future__ import annotations

import itertools
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinemesh_core.calibration.external import CameraPose, ExtrinsicsError, parse_poses, rigid_problem
from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.clock import ClockModel, declared_clock_model
from kinemesh_core.importing._errors import ImportFailure
from kinemesh_core.recording import CAPTURE_KINDS, SENSOR_MODELS
from kinemesh_core.typed import Array, IntArray

RIG_FILE = "rig.yaml"
INTRINSICS_FILE = "intrinsics.json"
DEFAULT_DEPTH_UNIT_M = 0.001
CLOCK_KINDS = ("shared", "per_camera")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_STAMP_RE = re.compile(r"^[0-9]{1,19}$")
DEPTH_SUFFIXES = (".png",)
COLOR_SUFFIXES = (".jpg", ".jpeg")


@dataclass(frozen=True, eq=False)
class CameraSource:
    """One camera of the folder: intrinsics, clock, and its image files in camera-clock order.

    ``depth_t_ns`` (n,) int64 strictly increasing camera times of ``depth_files``; the same for colour and the
    optional IR images (``ir_files`` maps a depth time to its IR image). ``clock`` maps the camera's clock to the
    master clock. ``pose`` is the camera's pose from ``rig.yaml`` (None: the session needs ``kinemesh calibrate``).
    """

    name: str
    model: str
    serial: str
    depth: CameraIntrinsics
    depth_unit_m: float
    color: CameraIntrinsics | None
    T_depth_color: Array
    depth_files: tuple[Path, ...]
    depth_t_ns: IntArray
    color_files: tuple[Path, ...]
    color_t_ns: IntArray
    ir_files: Mapping[int, Path]
    clock: ClockModel
    pose: CameraPose | None

    @property
    def nominal_rate_hz(self) -> float:
        """Depth frame rate from the median interval (30 Hz with fewer than two frames)."""
        if self.depth_t_ns.size < 2:
            return 30.0
        dt = float(np.median(np.diff(self.depth_t_ns)))
        return 1e9 / dt if dt > 0 else 30.0


@dataclass(frozen=True)
class CaptureSpec:
    """One capture: ``[start_master_ns, end_master_ns)`` on the master clock."""

    name: str
    kind: str
    start_master_ns: int
    end_master_ns: int

    @property
    def duration_s(self) -> float:
        return (self.end_master_ns - self.start_master_ns) / 1e9


@dataclass(frozen=True, eq=False)
class FolderRecording:
    """A validated folder: its cameras, clock kind and captures (every capture has frames)."""

    root: Path
    cameras: tuple[CameraSource, ...]
    clock_kind: str
    captures: tuple[CaptureSpec, ...]
    session_id: str

    @property
    def n_depth_frames(self) -> int:
        return int(sum(c.depth_t_ns.size for c in self.cameras))

    def depth_in(self, camera: CameraSource, capture: CaptureSpec) -> IntArray:
        """Indices into ``camera.depth_files`` of the frames inside ``capture`` (by master time)."""
        return _inside(camera.clock, camera.depth_t_ns, capture)

    def color_in(self, camera: CameraSource, capture: CaptureSpec) -> IntArray:
        """Indices into ``camera.color_files`` of the colour images inside ``capture`` (by their own master time)."""
        return _inside(camera.clock, camera.color_t_ns, capture)


def _inside(clock: ClockModel, t_ns: IntArray, capture: CaptureSpec) -> IntArray:
    if t_ns.size == 0:
        return np.zeros(0, dtype=np.int64)
    tm = clock.to_master(t_ns)
    return np.flatnonzero((tm >= capture.start_master_ns) & (tm < capture.end_master_ns)).astype(np.int64)


class _Fields:
    """Collects every missing or malformed field of one file, then raises them together."""

    def __init__(self, file: str) -> None:
        self.file = file
        self.missing: list[str] = []
        self.bad: list[str] = []

    def take(self, d: Mapping[str, Any], key: str, path: str, kind: str, *, required: bool = True) -> Any:
        if key not in d or d[key] is None:
            if required:
                self.missing.append(path)
            return None
        v = d[key]
        ok, out = _convert(v, kind)
        if not ok:
            self.bad.append(f"{path}: must be {_KIND_TEXT[kind]}, got {v!r}")
            return None
        return out

    def problem(self, text: str) -> None:
        self.bad.append(text)

    def done(self) -> None:
        parts = []
        if self.missing:
            parts.append(f"missing field{'s' if len(self.missing) > 1 else ''} {', '.join(self.missing)}")
        parts += self.bad
        if parts:
            raise ImportFailure(self.file, parts)


_KIND_TEXT = {
    "int": "an integer",
    "pos_int": "a positive integer",
    "float": "a finite number",
    "pos_float": "a positive number",
    "str": "a string",
    "map": "a mapping",
    "list": "a list",
    "dist5": "a list of 5 numbers [k1, k2, p1, p2, k3]",
    "mat4": "a 4x4 matrix of numbers",
}


def _convert(v: Any, kind: str) -> tuple[bool, Any]:
    if kind in ("int", "pos_int"):
        if isinstance(v, bool):
            return False, None
        if isinstance(v, float) and v.is_integer():
            v = int(v)
        if not isinstance(v, int) or (kind == "pos_int" and v <= 0):
            return False, None
        return True, v
    if kind in ("float", "pos_float"):
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
            return False, None
        if kind == "pos_float" and not v > 0:
            return False, None
        return True, float(v)
    if kind == "str":
        return (True, v) if isinstance(v, str) else (False, None)
    if kind == "map":
        return (True, v) if isinstance(v, dict) else (False, None)
    if kind == "list":
        return (True, v) if isinstance(v, list) else (False, None)
    if kind == "dist5":
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            return False, None
        if a.shape != (5,) or not np.all(np.isfinite(a)):
            return False, None
        return True, tuple(float(x) for x in a)
    if kind == "mat4":
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            return False, None
        if a.shape != (4, 4) or not np.all(np.isfinite(a)):
            return False, None
        return True, a
    raise AssertionError(kind)


def _load_yaml(path: Path, rel: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ImportFailure(rel, f"not valid YAML ({' '.join(str(exc).split())})") from None


def _load_json(path: Path, rel: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ImportFailure(rel, f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError:
        raise ImportFailure(rel, "not UTF-8 text") from None


def _intrinsics(f: _Fields, d: Mapping[str, Any], where: str, *, depth: bool) -> CameraIntrinsics | None:
    w = f.take(d, "width", f"{where}width", "pos_int")
    h = f.take(d, "height", f"{where}height", "pos_int")
    fx = f.take(d, "fx", f"{where}fx", "pos_float")
    fy = f.take(d, "fy", f"{where}fy", "pos_float")
    cx = f.take(d, "cx", f"{where}cx", "float")
    cy = f.take(d, "cy", f"{where}cy", "float")
    dist = f.take(d, "distortion", f"{where}distortion", "dist5")
    lo = hi = None
    if depth:
        lo = f.take(d, "min_depth_m", f"{where}min_depth_m", "float", required=False)
        hi = f.take(d, "max_depth_m", f"{where}max_depth_m", "pos_float", required=False)
    if None in (w, h, fx, fy, cx, cy, dist):
        return None
    return CameraIntrinsics(
        w, h, fx, fy, cx, cy, dist, min_depth_m=lo or 0.0, max_depth_m=float("inf") if hi is None else hi
    )


def _stamped(folder: Path, rel: str, suffixes: tuple[str, ...], what: str) -> tuple[tuple[Path, ...], IntArray]:
    """The ``<t_ns>.<suffix>`` files of ``folder`` in time order; ImportFailure for a bad name or a repeat."""
    if not folder.is_dir():
        return (), np.zeros(0, dtype=np.int64)
    items: list[tuple[int, Path]] = []
    for p in folder.iterdir():
        if p.name.startswith("."):
            continue
        r = f"{rel}/{p.name}"
        if p.suffix.lower() not in suffixes:
            raise ImportFailure(r, f"{what}: only {'/'.join(suffixes)} files named by their timestamp belong here")
        if not _STAMP_RE.match(p.stem) or int(p.stem) > np.iinfo(np.int64).max:
            raise ImportFailure(r, f"{what}: the file name must be the camera timestamp in ns (digits only)")
        items.append((int(p.stem), p))
    items.sort(key=lambda x: (x[0], x[1].name))
    for (t0, p0), (t1, p1) in itertools.pairwise(items):
        if t1 <= t0:
            raise ImportFailure(
                f"{rel}/{p1.name}", f"timestamp: {t1} ns repeats {rel}/{p0.name} (timestamps must increase)"
            )
    return tuple(p for _, p in items), np.array([t for t, _ in items], dtype=np.int64)


def _camera(root: Path, name: str, clock: ClockModel, pose: CameraPose | None) -> CameraSource:
    rel_i = f"{name}/{INTRINSICS_FILE}"
    d = _load_json(root / name / INTRINSICS_FILE, rel_i)
    f = _Fields(rel_i)
    if not isinstance(d, dict):
        raise ImportFailure(rel_i, f"must hold a JSON object, got {type(d).__name__}")
    depth = _intrinsics(f, d, "", depth=True)
    unit = f.take(d, "depth_unit_m", "depth_unit_m", "pos_float", required=False) or DEFAULT_DEPTH_UNIT_M
    color = None
    col = f.take(d, "color", "color", "map", required=False)
    if col is not None:
        color = _intrinsics(f, col, "color.", depth=False)
    T = f.take(d, "T_depth_color", "T_depth_color", "mat4", required=False)
    if T is not None:
        why = rigid_problem(T)
        if why is not None:
            f.problem(f"T_depth_color: {why}")
    serial = f.take(d, "serial", "serial", "str", required=False) or ""
    model = f.take(d, "model", "model", "str", required=False) or "other"
    if model not in SENSOR_MODELS:
        f.problem(f"model: must be one of {', '.join(SENSOR_MODELS)}, got {model!r}")
    f.done()
    assert depth is not None
    depth_files, depth_t = _stamped(root / name / "depth", f"{name}/depth", DEPTH_SUFFIXES, "depth")
    if not depth_files:
        raise ImportFailure(f"{name}/depth", "no depth frames (16-bit PNGs named <t_ns>.png)")
    color_files, color_t = _stamped(root / name / "color", f"{name}/color", COLOR_SUFFIXES, "color")
    ir_list, ir_t = _stamped(root / name / "ir", f"{name}/ir", DEPTH_SUFFIXES, "ir")
    known = set(depth_t.tolist())
    for t, p in zip(ir_t.tolist(), ir_list, strict=True):
        if t not in known:
            raise ImportFailure(f"{name}/ir/{p.name}", "timestamp: no depth frame has this timestamp")
    return CameraSource(
        name=name,
        model=model,
        serial=serial,
        depth=depth,
        depth_unit_m=float(unit),
        color=color,
        T_depth_color=np.eye(4) if T is None else T,
        depth_files=depth_files,
        depth_t_ns=depth_t,
        color_files=color_files,
        color_t_ns=color_t,
        ir_files=dict(zip(ir_t.tolist(), ir_list, strict=True)),
        clock=clock,
        pose=pose,
    )


def read_folder(root: str | Path, *, session_id: str | None = None) -> FolderRecording:
    """Read and validate the generic multi-camera folder ``root`` (layout in ``docs/import.md``).

    Raises :class:`ImportFailure` (one line naming the file and every bad field in it) for a missing or malformed
    field, a camera named in ``rig.yaml`` without its folder, a file name that is not a timestamp, a repeated
    timestamp, or a capture that holds no depth frame.
    """
    r = Path(root)
    if not (r / RIG_FILE).is_file():
        raise ImportFailure(str(r), f"not an import folder: it has no {RIG_FILE}")
    rig = _load_yaml(r / RIG_FILE, RIG_FILE)
    if not isinstance(rig, dict):
        raise ImportFailure(RIG_FILE, f"must hold a mapping (cameras, clock, captures), got {type(rig).__name__}")
    f = _Fields(RIG_FILE)
    folders = sorted(p.name for p in r.iterdir() if (p / INTRINSICS_FILE).is_file())
    cams_raw = f.take(rig, "cameras", "cameras", "map", required=False)
    names: list[str] = list(cams_raw) if cams_raw is not None else folders
    if cams_raw is None and not folders:
        f.problem(f"cameras: none given, and no folder next to it holds a {INTRINSICS_FILE}")
    for n in names:
        if not isinstance(n, str) or not _NAME_RE.match(n):
            f.problem(f"cameras.{n}: a camera name is 1-64 letters, digits, '.', '_' or '-' (it names files)")
        elif n not in folders:
            f.problem(f"cameras.{n}: unknown camera (no folder {n}/ with {INTRINSICS_FILE} next to {RIG_FILE})")
    clock_d = f.take(rig, "clock", "clock", "map")
    kind = None
    clocks: dict[str, ClockModel] = {}
    if clock_d is not None:
        kind = f.take(clock_d, "kind", "clock.kind", "str")
        if kind is not None and kind not in CLOCK_KINDS:
            f.problem(f"clock.kind: must be one of {', '.join(CLOCK_KINDS)}, got {kind!r}")
        elif kind == "shared":
            clocks = {n: ClockModel.identity() for n in names}
        elif kind == "per_camera":
            per = f.take(clock_d, "cameras", "clock.cameras", "map")
            if per is not None:
                for n in per:
                    if n not in names:
                        f.problem(f"clock.cameras.{n}: unknown camera (cameras: {', '.join(map(str, names))})")
                for n in names:
                    e = per.get(n)
                    if e is None:
                        f.missing.append(f"clock.cameras.{n}")
                        continue
                    if not isinstance(e, dict):
                        f.problem(f"clock.cameras.{n}: must be a mapping with offset_ns and drift_ppm")
                        continue
                    off = f.take(e, "offset_ns", f"clock.cameras.{n}.offset_ns", "int")
                    ppm = f.take(e, "drift_ppm", f"clock.cameras.{n}.drift_ppm", "float")
                    if off is not None and ppm is not None:
                        try:
                            clocks[n] = declared_clock_model(off, ppm)
                        except ValueError as exc:
                            f.problem(f"clock.cameras.{n}.drift_ppm: {exc}")
    caps_raw = f.take(rig, "captures", "captures", "list")
    captures: list[CaptureSpec] = []
    if caps_raw is not None:
        if not caps_raw:
            f.problem("captures: the list is empty (give at least one take)")
        for i, c in enumerate(caps_raw):
            w = f"captures[{i}]"
            if not isinstance(c, dict):
                f.problem(f"{w}: must be a mapping with name, kind, start_s and end_s")
                continue
            nm = f.take(c, "name", f"{w}.name", "str")
            kd = f.take(c, "kind", f"{w}.kind", "str")
            s0 = f.take(c, "start_s", f"{w}.start_s", "float")
            s1 = f.take(c, "end_s", f"{w}.end_s", "float")
            if nm is not None and not _NAME_RE.match(nm):
                f.problem(f"{w}.name: 1-64 letters, digits, '.', '_' or '-' (it names a folder), got {nm!r}")
                nm = None
            if nm is not None and nm in {x.name for x in captures}:
                f.problem(f"{w}.name: {nm!r} is used twice")
                nm = None
            if kd is not None and kd not in CAPTURE_KINDS:
                f.problem(f"{w}.kind: must be one of {', '.join(CAPTURE_KINDS)}, got {kd!r}")
                kd = None
            if s0 is not None and s1 is not None and not s1 > s0:
                f.problem(f"{w}.end_s: must be after start_s ({s0} s), got {s1}")
                s1 = None
            if None not in (nm, kd, s0, s1):
                captures.append(CaptureSpec(nm, kd, round(s0 * 1e9), round(s1 * 1e9)))
    poses: dict[str, CameraPose] = {}
    if cams_raw is not None:
        with_pose = {n: e for n, e in cams_raw.items() if isinstance(e, dict) and e}
        for n, e in cams_raw.items():
            if e is not None and not isinstance(e, dict):
                f.problem(f"cameras.{n}: must be a mapping (T_world_camera: 4x4) or empty")
        if with_pose:
            try:
                poses = parse_poses({"cameras": with_pose}, file=RIG_FILE, sensors=names)
            except ExtrinsicsError as exc:
                f.bad += list(exc.problems)
            without = [n for n in names if n not in with_pose]
            if without and not f.bad:
                f.problem(
                    ", ".join(f"cameras.{n}.T_world_camera: missing" for n in without)
                    + f" ({', '.join(with_pose)} {'has' if len(with_pose) == 1 else 'have'} one: give every "
                    "camera's pose or none)"
                )
    sid = session_id if session_id is not None else rig.get("session_id", r.resolve().name)
    if not isinstance(sid, str) or not _NAME_RE.match(sid):
        sid = re.sub(r"[^A-Za-z0-9._-]", "-", str(sid)).strip("-._")[:64] or "imported"
    f.done()
    assert kind is not None
    cameras = tuple(_camera(r, n, clocks[n], poses.get(n)) for n in names)
    rec = FolderRecording(r, cameras, kind, tuple(captures), sid)
    for i, cap in enumerate(rec.captures):
        if not any(rec.depth_in(cam, cap).size for cam in cameras):
            spans = []
            for cam in cameras:
                tm = cam.clock.to_master(cam.depth_t_ns[[0, -1]])
                spans.append(f"{cam.name} {tm[0] / 1e9:.3f}-{tm[1] / 1e9:.3f} s")
            raise ImportFailure(
                RIG_FILE,
                f"captures[{i}] ({cap.name}): no depth frame of any camera between start_s {cap.start_master_ns / 1e9:g}"
                f" and end_s {cap.end_master_ns / 1e9:g} (master time; the frames span {', '.join(spans)})",
            )
    return rec
