"""Scenario files: what ``kinemesh simulate`` renders (schema in ``docs/simulation.md``).

A scenario is a YAML (or an already-parsed mapping) with these top-level keys::

    seed: 7                      # every random choice derives from it
    sensors: {model, count, layout, clock, color}
    subject: {betas | phenotype, clothing, posture, mesh}
    captures: {calibration, init, takes: [...]}
    marker_grid: {spacing_m, rows, cols, marker_diameter_m, axis_x_count, axis_y_count} | a grid name or YAML file
    network: {interval_s, base_delay_ms, jitter_ms, asymmetry_ms}
    render: {motion_blur_samples, exposure_ms}
    truth: {rate_hz, marker_rate_hz, frame_vertices}

It parses into frozen dataclasses. Validation names the failing field path and what was expected
(``sensors.layout.radius_m: expected a positive number, got -2``); unknown keys are errors, so a typo never
passes silently. :class:`ScenarioError` (a ``ValueError``) carries ``path``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.resources import is_bundled_name, scenario_path

__all__ = [
    "SENSOR_MODELS",
    "BvhSpec",
    "CalibrationCapture",
    "ClockConfig",
    "ClothingConfig",
    "ColorConfig",
    "ExplicitLayout",
    "InitCapture",
    "MotionSpec",
    "NetworkConfig",
    "PostureConfig",
    "RenderConfig",
    "RingJitter",
    "RingLayout",
    "Scenario",
    "ScenarioError",
    "SensorsConfig",
    "SubjectConfig",
    "TakeSpec",
    "TruthConfig",
    "load_scenario",
    "parse_scenario",
]

SENSOR_MODELS = ("kinect_v2", "kinect_v1", "ideal")
PHENOTYPE_KEYS = ("gender", "age", "muscle", "weight", "height", "proportions")
CLOTHING_GARMENTS = ("shirt", "shorts", "trousers", "hair")
# The subject's mesh: the fitting model's own, or one Loop subdivision of it (another density).
SUBJECT_MESHES = ("model", "subdivided")
# Static initialization poses -> the motion library's names.
STATIC_POSES = {"a_pose": "static_a_pose", "t_pose": "t_pose"}


class ScenarioError(ValueError):
    """A scenario field is wrong. ``path`` is the dotted field path (``captures.takes[0].duration_s``)."""

    def __init__(self, path: str, message: str) -> None:
        self.path = path
        super().__init__(f"{path}: {message}" if path else message)


# --------------------------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class ClockConfig:
    """Free-running sensor clocks; each sensor draws its offset and drift uniformly from the ranges."""

    offset_s: tuple[float, float] = (-3.0, 3.0)
    drift_ppm: tuple[float, float] = (-40.0, 40.0)
    jitter_ms: float = 0.4
    drop_rate: float = 0.002
    fps: float = 30.0


@dataclass(frozen=True)
class RingJitter:
    """Uniform perturbations of the ring layout (so the rig is not perfectly symmetric)."""

    angle_deg: float = 0.0
    radius_m: float = 0.0
    height_m: float = 0.0
    look_at_m: float = 0.0
    roll_deg: float = 0.0


@dataclass(frozen=True)
class RingLayout:
    """Sensors evenly spaced on a horizontal circle, all looking at ``look_at_m``.

    ``centre_m`` is the ring centre on the floor (x, y); ``None`` = the marker grid's centre. ``look_at_m``
    (x, y, z) defaults to (centre, 0.9 m). ``radii_m``: one radius per sensor instead of ``radius_m`` (a rig
    whose cameras stand at different distances, e.g. both ends of a studio range), jittered alike.
    """

    radius_m: float = 2.8
    radii_m: tuple[float, ...] | None = None
    height_m: float = 1.8
    start_angle_deg: float = 45.0
    centre_m: tuple[float, float] | None = None
    look_at_m: tuple[float, float, float] | None = None
    look_at_height_m: float = 0.9
    jitter: RingJitter = field(default_factory=RingJitter)
    kind: Literal["ring"] = "ring"


@dataclass(frozen=True)
class ExplicitLayout:
    """One 4x4 ``T_world_camera`` per sensor (OpenCV camera frame, metres)."""

    T_world_camera: tuple[tuple[tuple[float, ...], ...], ...]
    kind: Literal["explicit"] = "explicit"

    def matrices(self) -> NDArray[np.float64]:
        return np.asarray(self.T_world_camera, dtype=np.float64)


@dataclass(frozen=True)
class ColorConfig:
    """Colour stream options. ``every`` = render colour for one depth frame in N (1 = every frame, the real
    rig's behaviour; larger values leave gaps in the colour stream). ``scale`` renders the colour image at that
    fraction of its size and upscales it: files keep the full 1920x1080 JPEG format, only detail is lost.
    ``enabled: false`` writes no colour at all (debug rigs only: initialization needs colour)."""

    enabled: bool = True
    every: int = 1
    scale: float = 0.5
    jpeg_quality: int = 85


@dataclass(frozen=True)
class SensorsConfig:
    model: str = "kinect_v2"
    count: int = 4
    layout: RingLayout | ExplicitLayout = field(default_factory=RingLayout)
    clock: ClockConfig = field(default_factory=ClockConfig)
    color: ColorConfig = field(default_factory=ColorConfig)


@dataclass(frozen=True)
class ClothingConfig:
    """Clothing offsets along the surface normal, metres (0 = garment absent)."""

    shirt: float = 0.0
    shorts: float = 0.0
    trousers: float = 0.0
    hair: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in CLOTHING_GARMENTS}


@dataclass(frozen=True)
class PostureConfig:
    """The subject's neutral arm posture (held in the init capture, the start of every motion): per side,
    shoulder abduction and elbow flexion in degrees, each drawn uniformly from its ``[low, high]`` range with the
    scenario's seed (a single number = that value)."""

    shoulder_abduction_deg: tuple[float, float] = (30.0, 60.0)
    elbow_flexion_deg: tuple[float, float] = (0.0, 20.0)


@dataclass(frozen=True)
class SubjectConfig:
    """The body: ``betas`` (shape coefficients) or a ``phenotype`` (values in [0, 1]); not both.

    ``body_model``: ``"default"`` (the packaged model), ``"synthetic"`` (the tiny test model) or a model file.
    ``posture``: the neutral arm posture (None = the model's own rest arms). ``mesh``: ``"model"`` renders the
    fitting model's mesh, ``"subdivided"`` a Loop subdivision of it (4x the triangles, every vertex moved).
    """

    body_model: str = "default"
    betas: tuple[float, ...] | None = None
    phenotype: Mapping[str, float] | None = None
    clothing: ClothingConfig = field(default_factory=ClothingConfig)
    posture: PostureConfig | None = None
    mesh: str = "model"


@dataclass(frozen=True)
class MotionSpec:
    """One named motion of the library with its parameters; ``duration_s`` None = until the take ends."""

    name: str
    params: Mapping[str, Any] = field(default_factory=dict)
    duration_s: float | None = None


@dataclass(frozen=True)
class BvhSpec:
    """Drive the body from a BVH file; ``joint_map`` maps body-model joint names to BVH joint names, or names a
    map (``cmu``, a YAML file); None = the CMU map."""

    file: Path
    joint_map: Mapping[str, str] | str | None = None
    start_s: float = 0.0
    scale: float | None = None


@dataclass(frozen=True)
class TakeSpec:
    name: str
    duration_s: float
    motions: tuple[MotionSpec, ...] = ()
    bvh: BvhSpec | None = None


@dataclass(frozen=True)
class CalibrationCapture:
    duration_s: float = 1.0
    person_in_view: bool = False


@dataclass(frozen=True)
class InitCapture:
    duration_s: float = 2.0
    pose: str = "a_pose"


@dataclass(frozen=True)
class NetworkConfig:
    """PTP-like clock-sync exchanges: one every ``interval_s``; one-way delay = base + exponential jitter,
    the return leg ``asymmetry_ms`` slower on average (a constant asymmetry biases any PTP estimate)."""

    interval_s: float = 0.5
    base_delay_ms: float = 0.15
    jitter_ms: float = 0.5
    asymmetry_ms: float = 0.0


@dataclass(frozen=True)
class RenderConfig:
    """Overrides of the sensor model's motion blur: ``motion_blur_samples`` poses inside each frame's exposure
    (1 = no blur), spread over ``exposure_ms``; ``None`` = the sensor kind's own (Kinect v2: 3 over 12 ms)."""

    motion_blur_samples: int | None = None
    exposure_ms: float | None = None


@dataclass(frozen=True)
class TruthConfig:
    """Ground-truth rates: pose and joints at ``rate_hz``, clothed surface vertices at ``vertex_rate_hz``
    (float32; the surface at any time is also exactly ``forward(pose) + clothing offsets``), markers at
    ``marker_rate_hz`` (``markers: false`` skips them). ``frame_vertices`` also stores vertices at every rendered frame's time (large)."""

    rate_hz: float = 120.0
    vertex_rate_hz: float = 30.0
    marker_rate_hz: float = 480.0
    frame_vertices: bool = False
    markers: bool = True


@dataclass(frozen=True)
class Scenario:
    seed: int = 0
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    subject: SubjectConfig = field(default_factory=SubjectConfig)
    calibration: CalibrationCapture = field(default_factory=CalibrationCapture)
    init: InitCapture = field(default_factory=InitCapture)
    takes: tuple[TakeSpec, ...] = ()
    marker_grid: MarkerGrid = field(default_factory=MarkerGrid)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    truth: TruthConfig = field(default_factory=TruthConfig)
    name: str = "scenario"
    source: Path | None = None

    def take(self, name: str) -> TakeSpec:
        for t in self.takes:
            if t.name == name:
                return t
        raise KeyError(f"scenario {self.name!r} has no take {name!r}; takes: {[t.name for t in self.takes]}")


# --------------------------------------------------------------------------------------------- parsing


class _Node:
    """A mapping being read at ``path``; every key must be consumed (unknown keys are errors)."""

    def __init__(self, data: Any, path: str) -> None:
        if not isinstance(data, Mapping):
            raise ScenarioError(path, f"expected a mapping, got {_show(data)}")
        for k in data:
            if not isinstance(k, str):
                raise ScenarioError(path, f"keys must be strings, got {_show(k)}")
        self.data: Mapping[str, Any] = data
        self.path = path
        self.used: set[str] = set()

    def sub(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.data and self.data[key] is not None

    def raw(self, key: str) -> Any:
        self.used.add(key)
        return self.data.get(key)

    def node(self, key: str) -> _Node:
        v = self.raw(key)
        return _Node({} if v is None else v, self.sub(key))

    def number(
        self,
        key: str,
        default: float,
        *,
        positive: bool = False,
        nonneg: bool = False,
        lo: float | None = None,
        hi: float | None = None,
    ) -> float:
        v = self.raw(key)
        if v is None:
            return default
        return _number(v, self.sub(key), positive=positive, nonneg=nonneg, lo=lo, hi=hi)

    def integer(self, key: str, default: int, *, lo: int | None = None, hi: int | None = None) -> int:
        v = self.raw(key)
        if v is None:
            return default
        return _integer(v, self.sub(key), lo=lo, hi=hi)

    def boolean(self, key: str, default: bool) -> bool:
        v = self.raw(key)
        if v is None:
            return default
        if not isinstance(v, bool):
            raise ScenarioError(self.sub(key), f"expected true or false, got {_show(v)}")
        return v

    def string(self, key: str, default: str | None, *, choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(key)
        if v is None:
            if default is None:
                raise ScenarioError(
                    self.sub(key), "is required" + (f" (one of {', '.join(choices)})" if choices else "")
                )
            return default
        if not isinstance(v, str) or not v:
            raise ScenarioError(self.sub(key), f"expected a non-empty string, got {_show(v)}")
        if choices is not None and v not in choices:
            raise ScenarioError(self.sub(key), f"expected one of {', '.join(choices)}, got {v!r}")
        return v

    def vector(self, key: str, n: int) -> tuple[float, ...] | None:
        v = self.raw(key)
        if v is None:
            return None
        return _vector(v, self.sub(key), n)

    def range_(self, key: str, default: tuple[float, float], *, nonneg: bool = False) -> tuple[float, float]:
        """A ``[lo, hi]`` pair or a single number (= a fixed value)."""
        v = self.raw(key)
        if v is None:
            return default
        p = self.sub(key)
        if isinstance(v, int | float) and not isinstance(v, bool):
            x = _number(v, p, nonneg=nonneg)
            return (x, x)
        lo, hi = _vector(v, p, 2, what="a number or a [low, high] pair")
        if lo > hi:
            raise ScenarioError(p, f"expected low <= high, got [{lo}, {hi}]")
        if nonneg and lo < 0:
            raise ScenarioError(p, f"expected non-negative values, got [{lo}, {hi}]")
        return (lo, hi)

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            known = sorted(self.used)
            raise ScenarioError(
                self.sub(unknown[0]),
                f"unknown key (typo?); keys allowed here: {', '.join(known) if known else '(none)'}",
            )


def _show(v: Any) -> str:
    if isinstance(v, str):
        return repr(v)
    if v is None:
        return "nothing (null)"
    if isinstance(v, Mapping):
        return "a mapping"
    if isinstance(v, list | tuple):
        return f"a list of {len(v)}"
    return str(v)


def _number(
    v: Any,
    path: str,
    *,
    positive: bool = False,
    nonneg: bool = False,
    lo: float | None = None,
    hi: float | None = None,
) -> float:
    what = "a positive number" if positive else "a non-negative number" if nonneg else "a number"
    if lo is not None and hi is not None:
        what = f"a number in [{lo:g}, {hi:g}]"
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise ScenarioError(path, f"expected {what}, got {_show(v)}")
    x = float(v)
    if (positive and not x > 0) or (nonneg and x < 0) or (lo is not None and x < lo) or (hi is not None and x > hi):
        raise ScenarioError(path, f"expected {what}, got {_show(v)}")
    return x


def _integer(v: Any, path: str, *, lo: int | None = None, hi: int | None = None) -> int:
    what = "an integer" + (f" >= {lo}" if lo is not None and hi is None else "")
    if lo is not None and hi is not None:
        what = f"an integer in [{lo}, {hi}]"
    if isinstance(v, bool) or not isinstance(v, int):
        raise ScenarioError(path, f"expected {what}, got {_show(v)}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ScenarioError(path, f"expected {what}, got {v}")
    return int(v)


def _vector(v: Any, path: str, n: int, *, what: str | None = None) -> tuple[float, ...]:
    what = what or f"a list of {n} numbers"
    if not isinstance(v, list | tuple) or len(v) != n:
        raise ScenarioError(path, f"expected {what}, got {_show(v)}")
    return tuple(_number(x, f"{path}[{i}]") for i, x in enumerate(v))


def _parse_clock(n: _Node) -> ClockConfig:
    d = ClockConfig()
    out = ClockConfig(
        offset_s=n.range_("offset_s", d.offset_s),
        drift_ppm=n.range_("drift_ppm", d.drift_ppm),
        jitter_ms=n.number("jitter_ms", d.jitter_ms, nonneg=True),
        drop_rate=n.number("drop_rate", d.drop_rate, lo=0.0, hi=0.5),
        fps=n.number("fps", d.fps, positive=True),
    )
    if max(abs(x) for x in out.drift_ppm) > 1000:
        raise ScenarioError(n.sub("drift_ppm"), f"expected |drift| <= 1000 ppm, got {list(out.drift_ppm)}")
    if out.jitter_ms * 1e-3 * 4 > 1.0 / out.fps:
        raise ScenarioError(n.sub("jitter_ms"), f"expected jitter well below the frame interval, got {out.jitter_ms}")
    n.finish()
    return out


def _parse_layout(n: _Node, count: int) -> RingLayout | ExplicitLayout:
    kind = n.string("kind", "ring", choices=("ring", "explicit"))
    if kind == "explicit":
        v = n.raw("T_world_camera")
        p = n.sub("T_world_camera")
        if not isinstance(v, list) or len(v) != count:
            raise ScenarioError(p, f"expected a list of {count} 4x4 matrices (one per sensor), got {_show(v)}")
        mats = []
        for i, m in enumerate(v):
            pi = f"{p}[{i}]"
            if not isinstance(m, list) or len(m) != 4:
                raise ScenarioError(pi, f"expected a 4x4 matrix (4 rows of 4 numbers), got {_show(m)}")
            rows = tuple(_vector(r, f"{pi}[{j}]", 4) for j, r in enumerate(m))
            arr = np.asarray(rows)
            R = arr[:3, :3]
            if not np.allclose(arr[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-5):
                raise ScenarioError(pi, "expected a rigid transform (orthonormal rotation, last row 0 0 0 1)")
            if np.linalg.det(R) < 0:
                raise ScenarioError(pi, "expected a proper rotation (determinant +1), got a reflection")
            mats.append(rows)
        n.finish()
        return ExplicitLayout(T_world_camera=tuple(mats))
    d = RingLayout()
    j = n.node("jitter")
    jitter = RingJitter(
        angle_deg=j.number("angle_deg", 0.0, nonneg=True),
        radius_m=j.number("radius_m", 0.0, nonneg=True),
        height_m=j.number("height_m", 0.0, nonneg=True),
        look_at_m=j.number("look_at_m", 0.0, nonneg=True),
        roll_deg=j.number("roll_deg", 0.0, nonneg=True),
    )
    j.finish()
    centre = n.vector("centre_m", 2)
    look_at = n.vector("look_at_m", 3)
    radii = n.vector("radii_m", count)
    if radii is not None and min(radii) <= 0:
        raise ScenarioError(n.sub("radii_m"), f"expected positive radii, got {list(radii)}")
    out = RingLayout(
        radius_m=n.number("radius_m", d.radius_m, positive=True),
        radii_m=radii,
        height_m=n.number("height_m", d.height_m, positive=True),
        start_angle_deg=n.number("start_angle_deg", d.start_angle_deg),
        centre_m=None if centre is None else (centre[0], centre[1]),
        look_at_m=None if look_at is None else (look_at[0], look_at[1], look_at[2]),
        look_at_height_m=n.number("look_at_height_m", d.look_at_height_m, nonneg=True),
        jitter=jitter,
    )
    smallest = min(out.radii_m) if out.radii_m is not None else out.radius_m
    if out.jitter.radius_m >= smallest:
        raise ScenarioError(j.sub("radius_m"), f"expected less than the ring radius {smallest}")
    n.finish()
    return out


def _parse_sensors(n: _Node) -> SensorsConfig:
    d = SensorsConfig()
    model = n.string("model", d.model, choices=SENSOR_MODELS)
    count = n.integer("count", d.count, lo=1, hi=32)
    layout = _parse_layout(n.node("layout"), count)
    clock = _parse_clock(n.node("clock"))
    c = n.node("color")
    color = ColorConfig(
        enabled=c.boolean("enabled", True),
        every=c.integer("every", 1, lo=1),
        scale=c.number("scale", 0.5, lo=0.05, hi=1.0),
        jpeg_quality=c.integer("jpeg_quality", 85, lo=10, hi=100),
    )
    c.finish()
    n.finish()
    return SensorsConfig(model=model, count=count, layout=layout, clock=clock, color=color)


def _parse_subject(n: _Node) -> SubjectConfig:
    betas_raw = n.raw("betas")
    pheno_raw = n.raw("phenotype")
    if betas_raw is not None and pheno_raw is not None:
        raise ScenarioError(n.sub("betas"), "give either betas or phenotype, not both")
    betas: tuple[float, ...] | None = None
    if betas_raw is not None:
        p = n.sub("betas")
        if not isinstance(betas_raw, list) or not 1 <= len(betas_raw) <= 300:
            raise ScenarioError(p, f"expected a list of 1-300 numbers, got {_show(betas_raw)}")
        betas = tuple(_number(b, f"{p}[{i}]", lo=-5.0, hi=5.0) for i, b in enumerate(betas_raw))
    phenotype: dict[str, float] | None = None
    if pheno_raw is not None:
        pn = _Node(pheno_raw, n.sub("phenotype"))
        phenotype = {}
        for k in PHENOTYPE_KEYS:
            if pn.has(k):
                phenotype[k] = pn.number(k, 0.5, lo=0.0, hi=1.0)
        pn.used.update(PHENOTYPE_KEYS)
        pn.finish()
    body_model = n.string("body_model", "default")
    c = n.node("clothing")
    clothing = ClothingConfig(**{g: c.number(g, 0.0, lo=0.0, hi=0.1) for g in CLOTHING_GARMENTS})
    c.finish()
    posture = None
    if n.has("posture"):
        pn = n.node("posture")
        d = PostureConfig()
        posture = PostureConfig(
            shoulder_abduction_deg=_range_within(pn, "shoulder_abduction_deg", d.shoulder_abduction_deg, 120.0),
            elbow_flexion_deg=_range_within(pn, "elbow_flexion_deg", d.elbow_flexion_deg, 140.0),
        )
        pn.finish()
    else:
        n.raw("posture")
    mesh = n.string("mesh", "model", choices=SUBJECT_MESHES)
    n.finish()
    return SubjectConfig(
        body_model=body_model, betas=betas, phenotype=phenotype, clothing=clothing, posture=posture, mesh=mesh
    )


def _range_within(n: _Node, key: str, default: tuple[float, float], top: float) -> tuple[float, float]:
    lo, hi = n.range_(key, default, nonneg=True)
    if hi > top:
        raise ScenarioError(n.sub(key), f"expected degrees in [0, {top:g}], got [{lo:g}, {hi:g}]")
    return (lo, hi)


def _parse_motion(v: Any, path: str) -> MotionSpec:
    if isinstance(v, str):
        v = {"name": v}
    n = _Node(v, path)
    name = n.string("name", None)
    params = n.raw("params")
    if params is None:
        params = {}
    if not isinstance(params, Mapping):
        raise ScenarioError(n.sub("params"), f"expected a mapping of parameter names to values, got {_show(params)}")
    dur = n.raw("duration_s")
    duration = None if dur is None else _number(dur, n.sub("duration_s"), positive=True)
    n.finish()
    _check_motion(name, params, n)
    if duration is not None and "duration_s" in params:
        raise ScenarioError(n.sub("params.duration_s"), "give duration_s once, beside name (not in params)")
    return MotionSpec(name=name, params=dict(params), duration_s=duration)


def _check_motion(name: str, params: Mapping[str, Any], n: _Node) -> None:
    """Motion names and parameter names are checked against the library here (values when it is built)."""
    from kinemesh_core.simulation.motion import MOTIONS

    if name not in MOTIONS:
        raise ScenarioError(n.sub("name"), f"unknown motion {name!r}; expected one of {', '.join(sorted(MOTIONS))}")
    known = MOTIONS[name].defaults
    for k in params:
        if k not in known:
            raise ScenarioError(
                f"{n.sub('params')}.{k}",
                f"motion {name!r} has no such parameter; parameters: {', '.join(sorted(known))}",
            )


def _parse_take(v: Any, path: str, base_dir: Path | None) -> TakeSpec:
    n = _Node(v, path)
    name = n.string("name", None)
    if not all(ch.isalnum() or ch in "-_" for ch in name):
        raise ScenarioError(n.sub("name"), f"expected letters, digits, '-' or '_' (it names files), got {name!r}")
    duration = n.number("duration_s", 0.0, positive=True)
    if not n.has("duration_s"):
        raise ScenarioError(n.sub("duration_s"), "is required (a positive number of seconds)")
    motions_raw = n.raw("motions")
    bvh_raw = n.raw("bvh")
    motions: tuple[MotionSpec, ...] = ()
    if motions_raw is not None:
        if not isinstance(motions_raw, list) or not motions_raw:
            raise ScenarioError(n.sub("motions"), f"expected a non-empty list of motions, got {_show(motions_raw)}")
        motions = tuple(_parse_motion(m, f"{n.sub('motions')}[{i}]") for i, m in enumerate(motions_raw))
        for i, m in enumerate(motions[:-1]):
            if m.duration_s is None and "duration_s" not in m.params:
                raise ScenarioError(
                    f"{n.sub('motions')}[{i}].duration_s", "is required for every motion but the last one"
                )
    bvh: BvhSpec | None = None
    if bvh_raw is not None:
        b = _Node(bvh_raw, n.sub("bvh"))
        f = Path(b.string("file", None))
        if not f.is_absolute() and base_dir is not None:
            f = base_dir / f
        jm_raw = b.raw("joint_map")
        jm: dict[str, str] | str | None = None
        if isinstance(jm_raw, str):
            jm = jm_raw  # a bundled joint-map name (cmu) or a YAML file
            if jm.endswith((".yaml", ".yml")) and not Path(jm).is_absolute() and base_dir is not None:
                jm = str(base_dir / jm)
        elif jm_raw is not None:
            if not isinstance(jm_raw, Mapping) or not all(
                isinstance(k, str) and isinstance(x, str) for k, x in jm_raw.items()
            ):
                raise ScenarioError(
                    b.sub("joint_map"), "expected a map name or a mapping of model joint names to BVH joint names"
                )
            jm = dict(jm_raw)
        sc = b.raw("scale")
        bvh = BvhSpec(
            file=f,
            joint_map=jm,
            start_s=b.number("start_s", 0.0, nonneg=True),
            scale=None if sc is None else _number(sc, b.sub("scale"), positive=True),
        )
        b.finish()
    if (motions_raw is None) == (bvh_raw is None):
        raise ScenarioError(n.sub("motions"), "give either motions (a list of named motions) or bvh, exactly one")
    n.finish()
    return TakeSpec(name=name, duration_s=duration, motions=motions, bvh=bvh)


def _grid_file(name_or_path: str, base_dir: Path | None) -> MarkerGrid:
    """``marker_grid: NAME`` (a bundled layout) or ``marker_grid: FILE.yaml`` (relative: the scenario's folder)."""
    from kinemesh_core.calibration.grids import load_grid

    if is_bundled_name(name_or_path):
        return load_grid(name_or_path)
    p = Path(name_or_path)
    return load_grid(base_dir / p if not p.is_absolute() and base_dir is not None else p)


def parse_scenario(data: Any, *, name: str = "scenario", base_dir: Path | None = None) -> Scenario:
    """Validate a parsed scenario mapping into a :class:`Scenario`.

    Raises
    ------
    ScenarioError
        naming the field path and what was expected.
    """
    n = _Node(data, "")
    seed = n.integer("seed", 0, lo=0)
    sensors = _parse_sensors(n.node("sensors"))
    subject = _parse_subject(n.node("subject"))

    cap = n.node("captures")
    cn = cap.node("calibration")
    calibration = CalibrationCapture(
        duration_s=cn.number("duration_s", 1.0, positive=True),
        person_in_view=cn.boolean("person_in_view", False),
    )
    cn.finish()
    inn = cap.node("init")
    init = InitCapture(
        duration_s=inn.number("duration_s", 2.0, positive=True),
        pose=inn.string("pose", "a_pose", choices=tuple(STATIC_POSES)),
    )
    inn.finish()
    takes_raw = cap.raw("takes")
    if not isinstance(takes_raw, list) or not takes_raw:
        raise ScenarioError(cap.sub("takes"), f"expected a non-empty list of takes, got {_show(takes_raw)}")
    takes = tuple(_parse_take(t, f"{cap.sub('takes')}[{i}]", base_dir) for i, t in enumerate(takes_raw))
    names = [t.name for t in takes]
    for i, t in enumerate(names):
        if t in names[:i]:
            raise ScenarioError(f"captures.takes[{i}].name", f"take names must be unique, {t!r} repeats")
    cap.finish()

    mg_raw = n.raw("marker_grid")
    try:
        if mg_raw is None:
            grid = MarkerGrid()
        elif isinstance(mg_raw, str):
            grid = _grid_file(mg_raw, base_dir)
        else:
            grid = MarkerGrid.from_dict(dict(_Node(mg_raw, "marker_grid").data))
    except (TypeError, ValueError) as exc:
        raise ScenarioError("marker_grid", str(exc)) from exc

    nn = n.node("network")
    dn = NetworkConfig()
    network = NetworkConfig(
        interval_s=nn.number("interval_s", dn.interval_s, positive=True),
        base_delay_ms=nn.number("base_delay_ms", dn.base_delay_ms, nonneg=True),
        jitter_ms=nn.number("jitter_ms", dn.jitter_ms, nonneg=True),
        asymmetry_ms=nn.number("asymmetry_ms", dn.asymmetry_ms, nonneg=True),
    )
    nn.finish()
    rn = n.node("render")
    mbs = rn.raw("motion_blur_samples")
    exp = rn.raw("exposure_ms")
    render = RenderConfig(
        motion_blur_samples=None if mbs is None else _integer(mbs, rn.sub("motion_blur_samples"), lo=1, hi=16),
        exposure_ms=None if exp is None else _number(exp, rn.sub("exposure_ms"), nonneg=True),
    )
    if render.exposure_ms is not None and render.exposure_ms >= 1000.0 / sensors.clock.fps:
        raise ScenarioError("render.exposure_ms", f"expected shorter than the frame interval, got {render.exposure_ms}")
    rn.finish()
    tn = n.node("truth")
    truth = TruthConfig(
        rate_hz=tn.number("rate_hz", 120.0, positive=True),
        vertex_rate_hz=tn.number("vertex_rate_hz", 30.0, positive=True),
        marker_rate_hz=tn.number("marker_rate_hz", 480.0, positive=True),
        frame_vertices=tn.boolean("frame_vertices", False),
        markers=tn.boolean("markers", True),
    )
    tn.finish()
    nm = n.raw("name")
    if nm is not None:
        if not isinstance(nm, str) or not nm:
            raise ScenarioError("name", f"expected a non-empty string, got {_show(nm)}")
        name = nm
    n.raw("description")  # free text, ignored
    n.finish()
    return Scenario(
        seed=seed,
        sensors=sensors,
        subject=subject,
        calibration=calibration,
        init=init,
        takes=takes,
        marker_grid=grid,
        network=network,
        render=render,
        truth=truth,
        name=name,
    )


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file, or a bundled scenario by name (``default``, ``sports-mix``, …).

    Relative BVH, joint-map and grid paths inside it resolve against the file's folder.

    Raises
    ------
    ScenarioError
        for a missing/unreadable file, bad YAML, or an invalid field (message names the field path).
    """
    import yaml

    try:
        p = scenario_path(path)
    except ValueError as exc:
        raise ScenarioError("", str(exc)) from None
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError("", f"cannot read scenario file {p}: {exc.strerror or exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ScenarioError("", f"{p} is not valid YAML: {exc}") from exc
    sc = parse_scenario(data, name=p.stem, base_dir=p.parent)
    return _with_source(sc, p)


def _with_source(sc: Scenario, p: Path) -> Scenario:
    from dataclasses import replace

    return replace(sc, source=p.resolve())
