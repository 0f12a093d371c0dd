"""A light synthetic depth scene in pure NumPy — *not* the studio simulator.

A sphere (radius 0.3 m) circles over a floor plane, seen by a Kinect-v2-like camera placed on a ring around the
origin. It exists so the daemon, the master link and their tests run on a small board, or before a scenario is
given, with frames whose content changes over time; the :mod:`kinemesh_core.simulation` renderer (a body with
Kinect v2 noise) is what the ``sim`` backend uses when a scenario file is given.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.camera import CameraIntrinsics, kinect_v2_depth


def ring_camera_pose(index: int, count: int, *, radius_m: float = 2.5, height_m: float = 1.2) -> NDArray[np.float64]:
    """``T_world_camera`` (4, 4) of camera ``index`` of ``count`` on a ring, looking at (0, 0, 1)."""
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"need 0 <= index < count, got index={index}, count={count}")
    a = 2.0 * np.pi * index / count
    c = np.array([radius_m * np.cos(a), radius_m * np.sin(a), height_m])
    z = np.array([0.0, 0.0, 1.0]) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # OpenCV: y down
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = c
    return T


class SyntheticScene:
    """Renders the synthetic scene's z-depth (uint16 mm) and IR for one camera.

    Parameters
    ----------
    intrinsics : CameraIntrinsics
        The depth camera (``resolution_scale`` is applied by the caller).
    T_world_camera : (4, 4) float64
    seed : int
        Noise seed.
    """

    sphere_radius_m = 0.3
    period_s = 4.0

    def __init__(self, intrinsics: CameraIntrinsics, T_world_camera: NDArray[np.float64], seed: int = 0) -> None:
        self.intrinsics = intrinsics
        R = T_world_camera[:3, :3]
        self._C = T_world_camera[:3, 3].copy()
        rays = intrinsics.pixel_grid_rays()  # (H, W, 3), z = 1 → the ray parameter is the z-depth
        self._D = (rays.reshape(-1, 3) @ R.T).reshape(rays.shape)
        self._a = np.einsum("hwk,hwk->hw", self._D, self._D)
        dz = self._D[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            floor = np.where(dz < -1e-9, -self._C[2] / dz, np.inf)
        self._floor = floor
        self._rng = np.random.default_rng(seed)

    def sphere_centre(self, t_s: float) -> NDArray[np.float64]:
        w = 2.0 * np.pi / self.period_s
        return np.array([0.6 * np.cos(w * t_s), 0.6 * np.sin(w * t_s), 1.0])

    def render(self, t_s: float) -> tuple[NDArray[np.uint16], NDArray[np.uint16]]:
        """Depth (H, W) uint16 mm and IR (H, W) uint16 at scene time ``t_s`` seconds."""
        oc = self._C - self.sphere_centre(t_s)
        b = 2.0 * (self._D @ oc)
        c = float(oc @ oc) - self.sphere_radius_m**2
        disc = b * b - 4.0 * self._a * c
        with np.errstate(invalid="ignore"):
            s_sphere = np.where(disc >= 0.0, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * self._a), np.inf)
        s_sphere = np.where(s_sphere > 0.0, s_sphere, np.inf)
        z = np.minimum(s_sphere, self._floor)
        # Kinect v2 axial noise, face-on part of Fankhauser et al. 2015 (mm, z in m).
        sigma_mm = 1.5 - 0.5 * np.minimum(z, 10.0) + 0.3 * np.minimum(z, 10.0) ** 2
        z_mm = z * 1000.0 + sigma_mm * self._rng.standard_normal(z.shape)
        valid = np.isfinite(z) & (z >= self.intrinsics.min_depth_m) & (z <= self.intrinsics.max_depth_m)
        depth = np.where(valid, np.clip(z_mm, 1.0, 65535.0), 0.0).astype(np.uint16)
        ir = np.where(valid, np.clip(4.0e6 / np.maximum(z_mm, 1.0) ** 1.5, 0.0, 65535.0), 0.0).astype(np.uint16)
        return depth, ir


def scaled_kinect_v2_depth(scale: float) -> CameraIntrinsics:
    """Kinect v2 depth intrinsics at ``scale`` × 512×424 (``scale`` in (0, 1])."""
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"resolution scale must be in (0, 1], got {scale}")
    full = kinect_v2_depth()
    w, h = max(8, round(full.width * scale)), max(8, round(full.height * scale))
    sx, sy = w / full.width, h / full.height
    return CameraIntrinsics(
        w,
        h,
        full.fx * sx,
        full.fy * sy,
        (full.cx + 0.5) * sx - 0.5,
        (full.cy + 0.5) * sy - 0.5,
        min_depth_m=full.min_depth_m,
        max_depth_m=full.max_depth_m,
    )
