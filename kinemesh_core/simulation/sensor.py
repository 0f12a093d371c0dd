"""Virtual RGB-D sensor units: intrinsics per unit, depth/IR noise model, colour camera offset.

The facts modelled here (Kinect v2 / v1 specifications and published noise models):

* **Kinect v2** (time of flight, the paper's camera): depth/IR 512x424, fx ~ fy ~ 365 px, 0.5-4.5 m; axial
  noise after Fankhauser et al. (2015) ``sigma_z = 1.5 - 0.5 z + 0.3 z^2 + 0.1 z^1.5 theta^2 / (pi/2 - theta)^2``
  mm (z in m, theta the incidence angle), i.e. ~1.3/1.7/2.7/4.3 mm at 1/2/3/4 m face-on; flying pixels at depth
  edges; invalid pixels near grazing incidence; a few mm of per-unit bias; each frame integrates several
  sub-exposures (motion smears edges); colour camera 1920x1080, fx ~ 1081.37, a few cm beside the depth camera.
* **Kinect v1** (structured light, Berkeley MHAD): 640x480, 57 x 43 deg, 0.8-4 m,
  ``sigma_z ~ 1.2 + 1.9 (z - 0.4)^2`` mm.
* **ideal**: the nominal Kinect v2 geometry with no noise, no bias, no distortion, no motion blur.

:func:`make_sensor` draws one physical unit (intrinsics varied by 1-2 %, lens distortion, colour-camera pose,
depth bias) from a seed, so the same seed always gives the same unit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.camera import (
    CameraIntrinsics,
    DepthColorPair,
    kinect_v1_color,
    kinect_v1_depth,
    kinect_v2_color,
    kinect_v2_depth,
)
from kinemesh_core.transforms import make_transform, rotvec_to_matrix

__all__ = [
    "SENSOR_KINDS",
    "NoiseModel",
    "SensorKind",
    "SensorModel",
    "axial_sigma_m",
    "look_at",
    "make_sensor",
    "noise_model",
]

SensorKind = Literal["kinect_v2", "kinect_v1", "ideal"]
SENSOR_KINDS: tuple[str, ...] = ("kinect_v2", "kinect_v1", "ideal")


@dataclass(frozen=True)
class NoiseModel:
    """How one sensor kind corrupts depth and IR. Build it with :func:`noise_model`.

    Attributes
    ----------
    kind : ``"kinect_v2" | "kinect_v1" | "ideal"``; selects the axial-noise formula (:func:`axial_sigma_m`).
    lateral_sigma_px : per-pixel jitter of the ray direction (pixels, 1 sigma): edges wander by a fraction of
        a pixel from frame to frame.
    flying_pixel_prob : probability that a pixel on a depth edge takes a depth between foreground and background.
    flying_pixel_width_px : half-width (pixels) of the band around a depth edge where flying pixels occur.
    edge_threshold_m : depth jump within a pixel's 3x3 neighbourhood that makes it an edge pixel.
    max_incidence_deg : pixels seen at a larger incidence angle (surface normal vs. ray) are invalid.
    bias_sigma_mm : spread of the per-unit depth bias drawn by :func:`make_sensor`.
    ir_gain : IR amplitude of a white Lambertian surface seen face-on at 1 m on the optical axis.
    ir_saturation : largest IR value (the sensor clips there).
    ir_shot_noise : IR noise variance per unit of amplitude (shot noise); ``ir_read_noise`` adds a floor (1 sigma).
    min_ir_amplitude : pixels darker than this (noise-free amplitude) carry no depth (too little signal).
    marker_gain : IR amplitude of a retro-reflective marker at 1 m (before clipping); the default saturates the blob core out to ~6 m.
    marker_invalid_prob : probability that a pixel on a saturated marker has no depth; otherwise its depth is
        biased by ``marker_bias_mm`` (uniform range) away from the sensor (multipath / saturation).
    n_sub_exposures : how many sub-exposures the simulator should render per frame (1 = no motion blur).
    exposure_span_s : time spanned by the sub-exposures of one frame (centred on the frame time).
    blur_disagree_m : sub-exposure depths spreading more than this (5 cm) are "smeared": averaged (an intermediate
        depth) or, with ``blur_invalid_prob``, invalid (phase unwrapping fails).
    color_noise_sigma : Gaussian noise of the colour image (8-bit levels, before JPEG).
    """

    kind: str = "kinect_v2"
    lateral_sigma_px: float = 0.25
    flying_pixel_prob: float = 0.35
    flying_pixel_width_px: int = 1
    edge_threshold_m: float = 0.05
    max_incidence_deg: float = 80.0
    bias_sigma_mm: float = 3.0
    ir_gain: float = 20000.0
    ir_saturation: int = 65535
    ir_shot_noise: float = 2.0
    ir_read_noise: float = 4.0
    min_ir_amplitude: float = 15.0
    marker_gain: float = 4.0e6
    marker_invalid_prob: float = 0.7
    marker_bias_mm: tuple[float, float] = (5.0, 30.0)
    n_sub_exposures: int = 3
    exposure_span_s: float = 0.012
    blur_disagree_m: float = 0.05
    blur_invalid_prob: float = 0.3
    color_noise_sigma: float = 2.0

    def __post_init__(self) -> None:
        if self.kind not in SENSOR_KINDS:
            raise ValueError(f"noise kind must be one of {SENSOR_KINDS}, got {self.kind!r}")
        for name in ("flying_pixel_prob", "marker_invalid_prob", "blur_invalid_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"NoiseModel.{name} must be in [0, 1], got {p}")
        if not 0.0 < self.max_incidence_deg <= 90.0:
            raise ValueError(f"NoiseModel.max_incidence_deg must be in (0, 90], got {self.max_incidence_deg}")
        if self.n_sub_exposures < 1:
            raise ValueError(f"NoiseModel.n_sub_exposures must be >= 1, got {self.n_sub_exposures}")
        if self.ir_saturation < 1 or self.ir_saturation > 65535:
            raise ValueError(f"NoiseModel.ir_saturation must be in [1, 65535], got {self.ir_saturation}")

    @property
    def is_ideal(self) -> bool:
        return self.kind == "ideal"

    def sub_exposure_offsets_s(self) -> NDArray[np.float64]:
        """Times (n_sub_exposures,) of the sub-exposures relative to the frame time, centred on 0."""
        n = self.n_sub_exposures
        if n == 1:
            return np.zeros(1)
        return np.linspace(-self.exposure_span_s / 2.0, self.exposure_span_s / 2.0, n)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["marker_bias_mm"] = list(self.marker_bias_mm)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NoiseModel:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"noise model has unknown fields {sorted(unknown)}; known: {sorted(known)}")
        d = dict(d)
        if "marker_bias_mm" in d:
            lo, hi = d["marker_bias_mm"]
            d["marker_bias_mm"] = (float(lo), float(hi))
        return cls(**d)


def noise_model(kind: str) -> NoiseModel:
    """The default :class:`NoiseModel` of a sensor kind (``kinect_v2``, ``kinect_v1`` or ``ideal``)."""
    if kind == "kinect_v2":
        return NoiseModel(kind="kinect_v2")
    if kind == "kinect_v1":
        # Structured light: one exposure (no sub-exposure mixing), wider edge artefacts, holes on shiny markers.
        return NoiseModel(
            kind="kinect_v1",
            lateral_sigma_px=0.4,
            flying_pixel_prob=0.3,
            flying_pixel_width_px=1,
            max_incidence_deg=75.0,
            bias_sigma_mm=5.0,
            ir_gain=12000.0,
            ir_saturation=1023 * 64,
            marker_invalid_prob=0.9,
            n_sub_exposures=1,
            exposure_span_s=0.0,
        )
    if kind == "ideal":
        return NoiseModel(
            kind="ideal",
            lateral_sigma_px=0.0,
            flying_pixel_prob=0.0,
            max_incidence_deg=90.0,
            bias_sigma_mm=0.0,
            ir_shot_noise=0.0,
            ir_read_noise=0.0,
            min_ir_amplitude=0.0,
            marker_invalid_prob=0.0,
            marker_bias_mm=(0.0, 0.0),
            n_sub_exposures=1,
            exposure_span_s=0.0,
            blur_invalid_prob=0.0,
            color_noise_sigma=0.0,
        )
    raise ValueError(f"sensor kind must be one of {SENSOR_KINDS}, got {kind!r}")


def axial_sigma_m(noise: NoiseModel, z_m: ArrayLike, incidence_rad: ArrayLike = 0.0) -> NDArray[np.float64]:
    """Axial (along-ray) depth noise, 1 sigma in metres, broadcast over ``z_m`` and ``incidence_rad``.

    Kinect v2: Fankhauser et al. 2015, ``1.5 - 0.5 z + 0.3 z^2 + 0.1 z^1.5 theta^2 / (pi/2 - theta)^2`` mm.
    Kinect v1: ``1.2 + 1.9 (z - 0.4)^2`` mm, scaled by ``1 / cos(theta)`` (the disparity of a tilted surface
    is spread over the correlation window). Ideal: 0. Incidence is clipped just below 90 degrees.
    """
    z = np.asarray(z_m, dtype=np.float64)
    th = np.clip(np.abs(np.asarray(incidence_rad, dtype=np.float64)), 0.0, np.pi / 2 - 1e-3)
    if noise.kind == "kinect_v2":
        zz = np.maximum(z, 0.0)
        mm = 1.5 - 0.5 * zz + 0.3 * zz**2 + 0.1 * zz**1.5 * th**2 / (np.pi / 2 - th) ** 2
        return np.asarray(mm * 1e-3, dtype=np.float64)
    if noise.kind == "kinect_v1":
        mm = (1.2 + 1.9 * (z - 0.4) ** 2) / np.cos(th)
        return np.asarray(mm * 1e-3, dtype=np.float64)
    return np.zeros(np.broadcast_shapes(z.shape, th.shape))


@dataclass(frozen=True, eq=False)
class SensorModel:
    """One physical RGB-D unit: its cameras, their relative pose, its noise and its depth bias.

    ``T_depth_color`` (4, 4) maps colour-camera coordinates into the depth camera's frame. ``bias_mm`` is added
    to every valid depth the unit reports (positive = farther).
    """

    name: str
    kind: str
    depth: CameraIntrinsics
    color: CameraIntrinsics
    T_depth_color: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    noise: NoiseModel = field(default_factory=NoiseModel)
    bias_mm: float = 0.0
    seed: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in SENSOR_KINDS:
            raise ValueError(f"sensor kind must be one of {SENSOR_KINDS}, got {self.kind!r}")
        T = np.asarray(self.T_depth_color, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_depth_color must be (4, 4), got {T.shape}")
        object.__setattr__(self, "T_depth_color", T)

    @property
    def pair(self) -> DepthColorPair:
        """The unit's cameras as :class:`~kinemesh_core.camera.DepthColorPair` (what a recording stores)."""
        return DepthColorPair(self.depth, self.color, self.T_depth_color.copy())

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "kind": self.kind,
            "depth": self.depth.to_dict(),
            "color": self.color.to_dict(),
            "T_depth_color": self.T_depth_color.tolist(),
            "noise": self.noise.to_dict(),
            "bias_mm": self.bias_mm,
            "seed": self.seed,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SensorModel:
        try:
            return cls(
                name=str(d["name"]),
                kind=str(d["kind"]),
                depth=CameraIntrinsics.from_dict(d["depth"]),
                color=CameraIntrinsics.from_dict(d["color"]),
                T_depth_color=np.asarray(d["T_depth_color"], dtype=np.float64),
                noise=NoiseModel.from_dict(d["noise"]),
                bias_mm=float(d.get("bias_mm", 0.0)),
                seed=None if d.get("seed") is None else int(d["seed"]),
            )
        except KeyError as exc:
            raise ValueError(f"sensor model is missing the field {exc.args[0]!r}") from None


def _vary(cam: CameraIntrinsics, rng: np.random.Generator, distortion: tuple[float, ...]) -> CameraIntrinsics:
    """Per-unit intrinsics: focal lengths within +-2 %, principal point within +-1.5 % of the image size."""
    f_scale = 1.0 + np.clip(rng.normal(0.0, 0.01), -0.02, 0.02)
    aspect = 1.0 + np.clip(rng.normal(0.0, 0.002), -0.005, 0.005)
    dcx = np.clip(rng.normal(0.0, 0.006), -0.015, 0.015) * cam.width
    dcy = np.clip(rng.normal(0.0, 0.006), -0.015, 0.015) * cam.height
    return CameraIntrinsics(
        cam.width,
        cam.height,
        float(cam.fx * f_scale),
        float(cam.fy * f_scale * aspect),
        float(cam.cx + dcx),
        float(cam.cy + dcy),
        distortion=tuple(float(c) for c in distortion),  # type: ignore[arg-type]
        min_depth_m=cam.min_depth_m,
        max_depth_m=cam.max_depth_m,
    )


def make_sensor(kind: str, *, seed: int, name: str | None = None, distortion: bool = True) -> SensorModel:
    """Draw one sensor unit of ``kind`` (``kinect_v2``, ``kinect_v1`` or ``ideal``) from ``seed``.

    Per unit (not for ``ideal``): focal lengths vary by ~1 % (clipped at 2 %), the principal point by up to
    1.5 % of the image size, lens distortion around the kind's typical coefficients (when ``distortion``), the
    colour camera sits ~5.2 cm (Kinect v2) / ~2.5 cm (Kinect v1) along +x of the depth camera with a few mm and
    a few tenths of a degree of spread, and the depth bias is drawn from N(0, bias_sigma_mm) clipped at 2 sigma.
    ``ideal`` returns the nominal Kinect v2 unit: no distortion, identity rotation, 5.2 cm offset, no bias.
    """
    if kind not in SENSOR_KINDS:
        raise ValueError(f"sensor kind must be one of {SENSOR_KINDS}, got {kind!r}")
    if not isinstance(seed, int | np.integer):
        raise ValueError(f"seed must be an int, got {type(seed).__name__}")
    noise = noise_model(kind)
    label = name if name is not None else f"{kind}-{int(seed)}"
    if kind == "ideal":
        T = make_transform(np.eye(3), np.array([0.052, 0.0, 0.0]))
        return SensorModel(label, kind, kinect_v2_depth(), kinect_v2_color(), T, noise, 0.0, int(seed))
    rng = np.random.default_rng([int(seed), 0x5E450])
    if kind == "kinect_v2":
        depth0, color0, baseline = kinect_v2_depth(), kinect_v2_color(), 0.052
        # Typical Kinect v2 factory coefficients (libfreenect2 reports k1~0.09, k2~-0.27, k3~0.09 for depth).
        d_depth = (0.09, -0.27, 0.0, 0.0, 0.09)
        d_color = (0.02, -0.03, 0.0, 0.0, 0.0)
    else:
        depth0, color0, baseline = kinect_v1_depth(), kinect_v1_color(), 0.025
        d_depth = (-0.02, 0.05, 0.0, 0.0, 0.0)
        d_color = (0.18, -0.45, 0.0, 0.0, 0.3)

    def unit_distortion(base: tuple[float, ...]) -> tuple[float, ...]:
        if not distortion:
            return (0.0,) * 5
        k = [c * (1.0 + rng.normal(0.0, 0.05)) for c in base]
        k[2] = float(rng.normal(0.0, 2e-4))
        k[3] = float(rng.normal(0.0, 2e-4))
        return tuple(k)

    depth = _vary(depth0, rng, unit_distortion(d_depth))
    color = _vary(color0, rng, unit_distortion(d_color))
    R = rotvec_to_matrix(rng.normal(0.0, np.radians(0.3), 3))
    t = np.array([baseline, 0.0, 0.0]) + rng.normal(0.0, 0.002, 3)
    bias = float(np.clip(rng.normal(0.0, noise.bias_sigma_mm), -2 * noise.bias_sigma_mm, 2 * noise.bias_sigma_mm))
    return SensorModel(label, kind, depth, color, make_transform(R, t), noise, bias, int(seed))


def look_at(
    eye_world: ArrayLike, target_world: ArrayLike, up_world: ArrayLike = (0.0, 0.0, 1.0)
) -> NDArray[np.float64]:
    """``T_world_camera`` (4, 4) of an OpenCV camera at ``eye_world`` looking at ``target_world``.

    The image's "up" (-y of the camera) is as close to ``up_world`` as possible (no roll).
    """
    eye = np.asarray(eye_world, dtype=np.float64)
    tgt = np.asarray(target_world, dtype=np.float64)
    up = np.asarray(up_world, dtype=np.float64)
    if eye.shape != (3,) or tgt.shape != (3,) or up.shape != (3,):
        raise ValueError(f"look_at needs three 3-vectors, got {eye.shape}, {tgt.shape}, {up.shape}")
    z = tgt - eye
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up_world")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)
