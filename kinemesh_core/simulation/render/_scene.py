"""What a renderer is given and what it returns: the static scene (floor, markers, boxes), the rendering
options that are not sensor physics, a rendered frame."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.marker_grid import MarkerGrid

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Box:
    """A static box standing in the scene (clutter, a plinth, a test target).

    ``center_world`` is the box centre, ``size_m`` its extent along its own x, y, z; ``yaw_rad`` turns it about z.
    """

    center_world: tuple[float, float, float]
    size_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    ir_albedo: float = 0.5
    color_rgb: tuple[float, float, float] = (0.55, 0.6, 0.7)

    def __post_init__(self) -> None:
        if len(self.center_world) != 3 or len(self.size_m) != 3:
            raise ValueError(f"Box needs 3 centre and 3 size values, got {self.center_world}, {self.size_m}")
        if min(self.size_m) <= 0:
            raise ValueError(f"Box.size_m must be positive, got {self.size_m}")

    def mesh_world(self) -> tuple[F64, NDArray[np.int64]]:
        """Vertices (8, 3) and triangles (12, 3) with outward winding."""
        sx, sy, sz = (0.5 * s for s in self.size_m)
        corners = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        v = corners @ R.T + np.asarray(self.center_world, dtype=np.float64)
        # corner index = 4*ix + 2*iy + iz
        f = np.array(
            [
                [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # -x, +x
                [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # -y, +y
                [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],  # -z, +z
            ],
            dtype=np.int64,
        )  # fmt: skip
        return v, f


@dataclass(frozen=True)
class StaticScene:
    """Everything that does not move: a finite floor at z = 0, retro-reflective floor markers, boxes.

    Markers are flat discs of ``marker_diameter_m`` flush with the floor, centred at ``markers_world``
    (a tuple of (x, y, z) with z = 0; build it from a :class:`~kinemesh_core.marker_grid.MarkerGrid` with
    :meth:`from_marker_grid`). The floor is a ``floor_size_m`` square centred at ``floor_center_xy``.
    """

    floor_size_m: float = 12.0
    floor_center_xy: tuple[float, float] = (1.5, 1.5)
    floor_ir_albedo: float = 0.35
    markers_world: tuple[tuple[float, float, float], ...] = ()
    marker_diameter_m: float = 0.04
    boxes: tuple[Box, ...] = ()

    def __post_init__(self) -> None:
        if not self.floor_size_m > 0:
            raise ValueError(f"StaticScene.floor_size_m must be positive, got {self.floor_size_m}")
        if not self.marker_diameter_m > 0:
            raise ValueError(f"StaticScene.marker_diameter_m must be positive, got {self.marker_diameter_m}")
        for m in self.markers_world:
            if len(m) != 3 or abs(m[2]) > 1e-9:
                raise ValueError(f"markers must be (x, y, 0) points on the floor, got {m}")

    @classmethod
    def from_marker_grid(
        cls, grid: MarkerGrid, *, boxes: Sequence[Box] = (), floor_size_m: float = 12.0, floor_ir_albedo: float = 0.35
    ) -> StaticScene:
        """Floor centred on the grid, markers at ``grid.all_points_world()`` with the grid's diameter."""
        pts = grid.all_points_world()
        c = grid.centre_world
        return cls(
            floor_size_m=floor_size_m,
            floor_center_xy=(float(c[0]), float(c[1])),
            floor_ir_albedo=floor_ir_albedo,
            markers_world=tuple((float(p[0]), float(p[1]), 0.0) for p in pts),
            marker_diameter_m=grid.marker_diameter_m,
            boxes=tuple(boxes),
        )

    @property
    def markers_array(self) -> F64:
        """Marker centres (N, 3)."""
        return np.asarray(self.markers_world, dtype=np.float64).reshape(-1, 3)

    def floor_mesh_world(self) -> tuple[F64, NDArray[np.int64]]:
        h = 0.5 * self.floor_size_m
        cx, cy = self.floor_center_xy
        v = np.array([[cx - h, cy - h, 0.0], [cx + h, cy - h, 0.0], [cx + h, cy + h, 0.0], [cx - h, cy + h, 0.0]])
        return v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)


@dataclass(frozen=True)
class RenderOptions:
    """Rendering choices that are not sensor physics.

    ``color_scale`` renders the colour image at that fraction of the colour camera's size and upscales it
    (1.0 = full 1920x1080 raycast). ``light_dir_world`` points from the scene toward the key light.
    ``threads`` is open3d's thread count for building and casting (0 = all cores; :class:`RenderPool` workers
    use 1 so that the processes do not oversubscribe the cores).
    """

    color_scale: float = 0.5
    jpeg_quality: int = 90
    marker_supersample: int = 8
    light_dir_world: tuple[float, float, float] = (0.35, -0.45, 0.82)
    ambient: float = 0.35
    psf_sigma_px: float = 0.6
    body_ir_albedo: float = 0.6
    threads: int = 0

    def __post_init__(self) -> None:
        if not 0.05 <= self.color_scale <= 1.0:
            raise ValueError(f"RenderOptions.color_scale must be in [0.05, 1], got {self.color_scale}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"RenderOptions.jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
        if self.marker_supersample < 1:
            raise ValueError(f"RenderOptions.marker_supersample must be >= 1, got {self.marker_supersample}")


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """One simulated sensor frame.

    Attributes
    ----------
    depth_mm : (H, W) uint16 z-depth in millimetres, 0 = invalid (what the sensor reports).
    ir : (H, W) uint16 IR amplitude (pixel-aligned with depth).
    color_jpeg : JPEG bytes of the colour camera's frame, or None when not rendered.
    depth_true_m : (H, W) float32 noiseless z-depth of the central sub-exposure, 0 where no surface; None when
        a :class:`RenderPool` job asked not to return it.
    body_mask : (H, W) bool, pixels where the body is the nearest surface (central sub-exposure); None likewise.
    """

    depth_mm: NDArray[np.uint16]
    ir: NDArray[np.uint16]
    color_jpeg: bytes | None
    depth_true_m: F32 | None
    body_mask: NDArray[np.bool_] | None
