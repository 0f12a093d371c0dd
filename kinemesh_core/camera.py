"""Pinhole camera intrinsics with Brown-Conrady distortion, and the pixel <-> ray maps.

Pixel convention: OpenCV, the centre of the top-left pixel is (0, 0); camera frame x right, y down,
z forward (see ``docs/conventions.md``). Depth maps store z (not range) in uint16 millimetres, 0 = invalid.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.typed import Array


@dataclass(frozen=True)
class CameraIntrinsics:
    """Intrinsics of one camera.

    ``distortion`` holds OpenCV's (k1, k2, p1, p2, k3); all zeros means an ideal pinhole.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    min_depth_m: float = 0.0
    max_depth_m: float = float("inf")

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if len(self.distortion) != 5:
            raise ValueError(f"distortion must have 5 coefficients (k1, k2, p1, p2, k3), got {len(self.distortion)}")

    @property
    def K(self) -> Array:
        """3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["distortion"] = list(self.distortion)
        if not np.isfinite(self.max_depth_m):
            d["max_depth_m"] = None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraIntrinsics:
        try:
            return cls(
                width=int(d["width"]),
                height=int(d["height"]),
                fx=float(d["fx"]),
                fy=float(d["fy"]),
                cx=float(d["cx"]),
                cy=float(d["cy"]),
                distortion=tuple(float(c) for c in d.get("distortion", (0.0,) * 5)),  # type: ignore[arg-type]
                min_depth_m=float(d.get("min_depth_m", 0.0)),
                max_depth_m=float("inf") if d.get("max_depth_m") is None else float(d["max_depth_m"]),
            )
        except KeyError as exc:
            raise ValueError(f"camera intrinsics are missing the field {exc.args[0]!r}") from None

    def subsampled(self, step: int, width: int, height: int) -> CameraIntrinsics:
        """The camera of an image that keeps every ``step``-th pixel (rows and columns) of this one.

        Pixel (u, v) of the small image is pixel (step·u, step·v) here: the focal lengths and principal
        point divide by ``step``; the distortion acts on normalised coordinates and stays the same.
        """
        if step < 1:
            raise ValueError(f"step must be >= 1, got {step}")
        return CameraIntrinsics(
            width=width,
            height=height,
            fx=self.fx / step,
            fy=self.fy / step,
            cx=self.cx / step,
            cy=self.cy / step,
            distortion=self.distortion,
            min_depth_m=self.min_depth_m,
            max_depth_m=self.max_depth_m,
        )

    def _distort(self, xn: Array, yn: Array) -> tuple[Array, Array]:
        k1, k2, p1, p2, k3 = self.distortion
        r2 = xn * xn + yn * yn
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
        return xd, yd

    def project(self, points_camera: ArrayLike) -> Array:
        """Project camera-frame points (..., 3) to pixels (..., 2). Points need z > 0."""
        p = np.asarray(points_camera, dtype=np.float64)
        if p.shape[-1] != 3:
            raise ValueError(f"points_camera must have shape (..., 3), got {p.shape}")
        z = p[..., 2]
        xn = p[..., 0] / z
        yn = p[..., 1] / z
        if self.has_distortion:
            xn, yn = self._distort(xn, yn)
        return np.stack([self.fx * xn + self.cx, self.fy * yn + self.cy], axis=-1)

    def pixel_rays(self, pixels: ArrayLike) -> Array:
        """Normalised-plane rays (x, y, 1) (..., 3) through pixels (..., 2), distortion removed.

        Undistortion uses fixed-point iteration (converges in a few steps for Kinect-class lenses).
        """
        uv = np.asarray(pixels, dtype=np.float64)
        if uv.shape[-1] != 2:
            raise ValueError(f"pixels must have shape (..., 2), got {uv.shape}")
        xd = (uv[..., 0] - self.cx) / self.fx
        yd = (uv[..., 1] - self.cy) / self.fy
        xn, yn = xd.copy(), yd.copy()
        if self.has_distortion:
            k1, k2, p1, p2, k3 = self.distortion
            for _ in range(20):
                r2 = xn * xn + yn * yn
                radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                dx = 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
                dy = p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
                xn = (xd - dx) / radial
                yn = (yd - dy) / radial
        return np.stack([xn, yn, np.ones_like(xn)], axis=-1)

    def pixel_grid_rays(self) -> Array:
        """Rays (H, W, 3) through every pixel centre, z = 1: one read-only array per camera model, computed once
        (undistorting a 512 × 424 grid costs ~50 ms, and every projector, floor search and background needs it)."""
        return _grid_rays(self)

    def depth_to_points(self, depth_m: ArrayLike, rays: ArrayLike | None = None) -> Array:
        """Back-project a z-depth image (H, W) in metres to camera-frame points (H, W, 3).

        Invalid pixels (depth <= 0 or not finite) come out as NaN. Pass ``rays`` from
        :meth:`pixel_grid_rays` to avoid recomputing them per frame.
        """
        d = np.asarray(depth_m, dtype=np.float64)
        if d.shape != (self.height, self.width):
            raise ValueError(f"depth image must be {self.height}x{self.width}, got {d.shape}")
        r = self.pixel_grid_rays() if rays is None else np.asarray(rays, dtype=np.float64)
        valid = np.isfinite(d) & (d > 0)
        out = r * np.where(valid, d, np.nan)[..., None]
        return out


@dataclass(frozen=True)
class DepthColorPair:
    """A depth (+IR) camera and a colour camera on one device, with their relative pose.

    ``T_depth_color`` maps colour-camera coordinates into depth-camera coordinates.
    """

    depth: CameraIntrinsics
    color: CameraIntrinsics
    T_depth_color: Array = field(default_factory=lambda: np.eye(4))


@functools.lru_cache(maxsize=32)
def _grid_rays(K: CameraIntrinsics) -> Array:
    u, v = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
    rays = K.pixel_rays(np.stack([u, v], axis=-1))
    rays.setflags(write=False)
    return rays


def kinect_v2_depth(fx: float = 365.0, fy: float = 365.0, cx: float = 255.5, cy: float = 211.5) -> CameraIntrinsics:
    """Kinect v2 depth/IR camera: 512x424, valid range 0.5-4.5 m."""
    return CameraIntrinsics(512, 424, fx, fy, cx, cy, min_depth_m=0.5, max_depth_m=4.5)


def kinect_v2_color() -> CameraIntrinsics:
    """Kinect v2 colour camera: 1920x1080."""
    return CameraIntrinsics(1920, 1080, 1081.37, 1081.37, 959.5, 539.5)


def kinect_v1_depth() -> CameraIntrinsics:
    """Kinect v1 depth camera: 640x480, 57 x 43 degrees, 0.8-4 m."""
    fx = 320.0 / np.tan(np.radians(57.0) / 2.0)
    fy = 240.0 / np.tan(np.radians(43.0) / 2.0)
    return CameraIntrinsics(640, 480, float(fx), float(fy), 319.5, 239.5, min_depth_m=0.8, max_depth_m=4.0)


def kinect_v1_color() -> CameraIntrinsics:
    """Kinect v1 colour camera: 640x480."""
    return CameraIntrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)
