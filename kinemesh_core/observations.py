"""Depth frames to world-frame observations for the body fit.

One depth map (uint16 millimetres of z-depth, 0 = invalid) from one calibrated sensor becomes an
:class:`Observation`: world points, their normals estimated on the depth grid, the sensor's centre in the world
(kept for visibility tests of the model) and the frame's master time.

The steps, all vectorised over the pixel grid:

1. **Downsample** by a pixel stride (default 1: every pixel, ~4-6k body points a frame for a Kinect v2 at
   2.7 m; ``stride=2`` keeps one pixel in four, which measurably hurts tracking in deep squats where few
   pixels see each limb).
2. **Range gate** to the sensor's valid range.
3. **Flying pixels**: a pixel whose depth differs from any of its four grid neighbours by more than
   ``edge_jump_m + edge_jump_rel * z`` is dropped. Time-of-flight sensors mix foreground and background at
   depth edges, producing points floating between the two surfaces; dropping the one-pixel rim of every depth
   edge removes them together with a few genuine edge points (edge points are also the noisiest ones).
4. **World frame** with ``T_world_camera``; **crop** to the capture volume (an axis-aligned box) and remove the
   **floor** (points below ``floor_margin_m``, and points whose normal is near-vertical close to the floor).
5. **Normals** from the cross product of the grid neighbours' differences, oriented toward the sensor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core._numba import HAVE_NUMBA, depth_to_points
from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.typed import Array

__all__ = [
    "DepthProjector",
    "Observation",
    "ObservationOptions",
    "crop_to_box",
    "merge_observations",
]


@dataclass(frozen=True)
class ObservationOptions:
    """How depth frames become observations. Distances in metres.

    ``volume_min``/``volume_max`` bound the capture volume in the world frame (z up, floor at 0).
    """

    stride: int = 1
    edge_jump_m: float = 0.03
    edge_jump_rel: float = 0.02
    floor_margin_m: float = 0.02
    volume_min: tuple[float, float, float] = (-np.inf, -np.inf, -np.inf)
    volume_max: tuple[float, float, float] = (np.inf, np.inf, 2.6)
    compute_normals: bool = True

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}")
        if self.edge_jump_m <= 0 or self.edge_jump_rel < 0:
            raise ValueError(
                f"edge_jump_m must be > 0 and edge_jump_rel >= 0, got {self.edge_jump_m}, {self.edge_jump_rel}"
            )
        if len(self.volume_min) != 3 or len(self.volume_max) != 3:
            raise ValueError("volume_min and volume_max must have 3 coordinates")


@dataclass(frozen=True)
class Observation:
    """Measured points of one depth frame in the world frame.

    points_world : (n, 3) float64; normals_world : (n, 3) float64 unit normals oriented toward the sensor
    (zeros where unknown); viewpoint_world : (3,) the sensor's optical centre.
    """

    points_world: Array
    normals_world: Array
    viewpoint_world: Array
    t_master_ns: int = 0
    sensor_id: str = ""
    T_world_camera: Array = field(default_factory=lambda: np.eye(4))

    @property
    def n_points(self) -> int:
        return int(self.points_world.shape[0])


class DepthProjector:
    """Per-sensor precomputed rays: ``projector(depth_mm, t_master_ns)`` -> :class:`Observation`.

    Parameters
    ----------
    intrinsics : the depth camera's intrinsics (its valid range gates the depth).
    T_world_camera : (4, 4) the depth camera's pose from the calibration.
    options : :class:`ObservationOptions`.
    sensor_id : a name carried into each observation.
    """

    def __init__(
        self,
        intrinsics: CameraIntrinsics,
        T_world_camera: ArrayLike,
        options: ObservationOptions | None = None,
        sensor_id: str = "",
    ) -> None:
        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_world_camera must be (4, 4), got {T.shape}")
        self.intrinsics = intrinsics
        self.T_world_camera = T
        self.options = options or ObservationOptions()
        self.sensor_id = sensor_id
        s = self.options.stride
        rays = intrinsics.pixel_grid_rays()[::s, ::s]
        self._rays = np.ascontiguousarray(rays)
        # Rays in world axes, precomputed: a point is then ``t + z * ray_world`` (no per-frame rotation).
        self._rays_world = np.ascontiguousarray(rays @ T[:3, :3].T)
        self._shape = rays.shape[:2]
        # The range of the rays' normalised coordinates per grid column (x) and row (y): a conservative window
        # for a world box (:meth:`window_for_box`) in O(H + W), distortion included.
        self._col_x = (rays[..., 0].min(axis=0), rays[..., 0].max(axis=0))
        self._row_y = (rays[..., 1].min(axis=1), rays[..., 1].max(axis=1))

    def window_for_box(self, lo: ArrayLike, hi: ArrayLike) -> tuple[int, int, int, int] | None:
        """The grid window ``(row0, row1, col0, col1)`` (half-open, in the strided grid) holding every pixel whose
        ray passes through the world box [lo, hi]: the box's corners in normalised camera coordinates bound the
        rays of its points (a point is on its pixel's ray, and the box is convex). None when a corner is not in
        front of the camera (the whole frame is then needed) or the box misses the image (an empty window is
        ``row0 == row1``)."""
        lo_a = np.asarray(lo, dtype=np.float64)
        hi_a = np.asarray(hi, dtype=np.float64)
        if lo_a.shape != (3,) or hi_a.shape != (3,) or not (np.all(np.isfinite(lo_a)) and np.all(np.isfinite(hi_a))):
            return None
        corners = np.stack(np.meshgrid(*zip(lo_a, hi_a, strict=True), indexing="ij"), axis=-1).reshape(8, 3)
        T = self.T_world_camera
        pc = (corners - T[:3, 3]) @ T[:3, :3]  # camera frame: Rᵀ (p − t)
        if not np.all(pc[:, 2] > 1e-3):
            return None
        xn, yn = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
        cols = np.flatnonzero((self._col_x[1] >= xn.min()) & (self._col_x[0] <= xn.max()))
        rows = np.flatnonzero((self._row_y[1] >= yn.min()) & (self._row_y[0] <= yn.max()))
        if cols.size == 0 or rows.size == 0:
            return (0, 0, 0, 0)
        return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1

    @property
    def viewpoint_world(self) -> Array:
        return self.T_world_camera[:3, 3].copy()

    def __call__(
        self,
        depth_mm: ArrayLike,
        t_master_ns: int = 0,
        window: tuple[int, int, int, int] | None = None,
        depth_bias_mm: float = 0.0,
    ) -> Observation:
        """Turn one depth frame (H, W) uint16 mm (or float mm) into an :class:`Observation`.

        ``window`` (:meth:`window_for_box`) keeps only the points of that grid window: the same points (same
        values, same order) as the whole frame's inside it, for a cost that grows with the window, not the frame.
        The window is widened by one pixel for the neighbour tests and normals, whose ring is then dropped.
        ``depth_bias_mm`` is subtracted from every valid pixel first (0 stays "no data"; float32 millimetres).
        """
        d = np.asarray(depth_mm)
        K = self.intrinsics
        if d.shape != (K.height, K.width):
            raise ValueError(f"depth frame must be {K.height}x{K.width}, got {d.shape}")
        o = self.options
        s = o.stride
        grid = d[::s, ::s]
        rays_world = self._rays_world
        if window is not None:
            H, W = grid.shape
            r0, r1 = max(0, int(window[0]) - 1), min(H, int(window[1]) + 1)
            c0, c1 = max(0, int(window[2]) - 1), min(W, int(window[3]) + 1)
            r1, c1 = max(r0, r1), max(c0, c1)
            grid = grid[r0:r1, c0:c1]
            rays_world = rays_world[r0:r1, c0:c1]
            if min(grid.shape) < 3:  # no pixel with four neighbours in the window
                empty = np.zeros((0, 3))
                return Observation(empty, empty.copy(), self.T_world_camera[:3, 3].copy(), int(t_master_ns),
                                   self.sensor_id, self.T_world_camera)  # fmt: skip
        if depth_bias_mm != 0.0:
            grid = np.where(grid > 0, grid.astype(np.float32) - np.float32(depth_bias_mm), np.float32(0.0))
        z = grid.astype(np.float64) * 1e-3
        if HAVE_NUMBA:  # the same steps in one compiled pass over the pixels (kinemesh_core._numba)
            pw, nw = depth_to_points(z, rays_world, self.T_world_camera[:3, 3], z_min=max(K.min_depth_m, 1e-6),
                                     z_max=K.max_depth_m, jump_m=o.edge_jump_m, jump_rel=o.edge_jump_rel,
                                     floor_m=o.floor_margin_m, lo=np.asarray(o.volume_min, dtype=np.float64),
                                     hi=np.asarray(o.volume_max, dtype=np.float64),
                                     normals=o.compute_normals)  # fmt: skip
            return Observation(pw, nw, self.T_world_camera[:3, 3].copy(), int(t_master_ns), self.sensor_id,
                               self.T_world_camera)  # fmt: skip
        valid = (z > max(K.min_depth_m, 1e-6)) & (z < K.max_depth_m) & np.isfinite(z)
        zf = np.where(valid, z, np.nan)
        # Flying pixels and depth edges: compare with the four grid neighbours (NaN neighbours count as edges).
        thr = o.edge_jump_m + o.edge_jump_rel * np.nan_to_num(zf, nan=0.0)
        bad = np.zeros(zf.shape, dtype=bool)
        with np.errstate(invalid="ignore"):
            dv = np.abs(np.diff(zf, axis=0))
            dh = np.abs(np.diff(zf, axis=1))
            jv = ~(dv <= thr[1:, :])
            jh = ~(dh <= thr[:, 1:])
        bad[1:, :] |= jv
        bad[:-1, :] |= jv
        bad[:, 1:] |= jh
        bad[:, :-1] |= jh
        # World coordinates on the whole grid are cheap (one 3x3 product); the crop and the floor test then
        # leave only the body's pixels, and normals are computed for those alone.
        t = self.T_world_camera[:3, 3]
        pw_grid = rays_world * zf[..., None] + t
        keep = valid & ~bad
        # The frame's border has no four neighbours; a window's ring (outside the window asked for) is dropped.
        keep[0, :] = keep[-1, :] = False
        keep[:, 0] = keep[:, -1] = False
        with np.errstate(invalid="ignore"):
            keep &= pw_grid[..., 2] > o.floor_margin_m
            lo = np.asarray(o.volume_min, dtype=np.float64)
            hi = np.asarray(o.volume_max, dtype=np.float64)
            keep &= np.all((pw_grid >= lo) & (pw_grid <= hi), axis=-1)
        ii, jj = np.nonzero(keep)
        pw = pw_grid[ii, jj]
        if o.compute_normals and ii.size:
            # Central differences on the grid (the edge test guarantees the four neighbours are valid).
            gx = pw_grid[ii, jj + 1] - pw_grid[ii, jj - 1]
            gy = pw_grid[ii + 1, jj] - pw_grid[ii - 1, jj]
            nw = np.cross(gx, gy)
            nrm = np.linalg.norm(nw, axis=1)
            okn = nrm > 1e-12
            pw, nw = pw[okn], nw[okn] / nrm[okn, None]
            flip = np.einsum("ij,ij->i", nw, t - pw) < 0  # orient toward the sensor
            nw[flip] *= -1.0
        else:
            nw = np.zeros_like(pw)
        return Observation(
            points_world=np.ascontiguousarray(pw),
            normals_world=np.ascontiguousarray(nw),
            viewpoint_world=t.copy(),
            t_master_ns=int(t_master_ns),
            sensor_id=self.sensor_id,
            T_world_camera=self.T_world_camera,
        )


def _box_mask(points: Array, lo: ArrayLike, hi: ArrayLike) -> NDArray[np.bool_]:
    lo_a = np.asarray(lo, dtype=np.float64)
    hi_a = np.asarray(hi, dtype=np.float64)
    return np.all((points >= lo_a) & (points <= hi_a), axis=1)


def crop_to_box(obs: Observation, lo: ArrayLike, hi: ArrayLike) -> Observation:
    """Keep the points of ``obs`` inside the axis-aligned box [lo, hi] (world frame)."""
    m = _box_mask(obs.points_world, lo, hi)
    return Observation(
        points_world=obs.points_world[m],
        normals_world=obs.normals_world[m],
        viewpoint_world=obs.viewpoint_world,
        t_master_ns=obs.t_master_ns,
        sensor_id=obs.sensor_id,
        T_world_camera=obs.T_world_camera,
    )


def merge_observations(observations: list[Observation]) -> tuple[Array, Array]:
    """Concatenate points and normals of several observations: (n, 3), (n, 3)."""
    if not observations:
        raise ValueError("merge_observations needs at least one observation")
    return (
        np.concatenate([o.points_world for o in observations]),
        np.concatenate([o.normals_world for o in observations]),
    )
