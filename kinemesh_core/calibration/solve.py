"""Pose estimation: per-camera rigid fit, then joint refinement of all cameras.

Joint refinement is a small bundle adjustment with scipy's ``least_squares`` (sparse finite-difference
Jacobian, soft-L1 loss). Unknowns: each camera's pose (6), each camera's depth bias (1, a time-of-flight
unit reads a few mm long or short), and each observed marker's floor position (x, y; z = 0 since markers lie
on the floor). Residuals, in units of their expected noise:

* reprojection of every marker in every camera that sees it (sub-pixel IR centroids, unbiased);
* the marker's depth from the local floor plane (z in the camera frame), minus the camera's depth bias;
* each marker's offset from its nominal grid position (``placement_sigma_m``): the **gauge** (where the world
  origin is, which way x points) is fixed by the grid, while cameras that see the same markers are pulled to
  agree on where those markers actually lie, and a marker laid a few mm off is found rather than forced;
* a weak prior on the depth biases.

:func:`solve_cameras` with ``free_markers=False`` is the per-camera fit against fixed marker positions
(held-out checks, check mode).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.transforms import invert_transform, make_transform, rotvec_to_matrix
from kinemesh_core.typed import Array


@dataclass(frozen=True)
class SolveOptions:
    """Noise levels and robust-loss scale of the joint refinement."""

    pixel_sigma: float = 0.1
    depth_sigma_m: float = 0.004
    placement_sigma_m: float = 0.002
    bias_sigma_m: float = 0.01
    loss_scale: float = 3.0
    max_nfev: int = 60


@dataclass(frozen=True)
class Observations:
    """Marker observations of all cameras, flattened.

    camera : (o,) camera index; marker : (o,) marker index into ``markers_nominal``;
    pixel : (o, 2) sub-pixel centroid; depth_m : (o,) z of the depth-derived 3D point (NaN when absent);
    weight : (o,) relative weight (e.g. from the number of frames averaged).
    """

    camera: NDArray[np.int64]
    marker: NDArray[np.int64]
    pixel: Array
    depth_m: Array
    weight: Array

    def __post_init__(self) -> None:
        o = len(self.camera)
        if not (len(self.marker) == o and self.pixel.shape == (o, 2) and self.depth_m.shape == (o,)):
            raise ValueError(
                f"Observations arrays disagree: camera {self.camera.shape}, marker {self.marker.shape}, "
                f"pixel {self.pixel.shape}, depth_m {self.depth_m.shape}"
            )

    def subset(self, keep: NDArray[np.bool_]) -> Observations:
        return Observations(
            self.camera[keep], self.marker[keep], self.pixel[keep], self.depth_m[keep], self.weight[keep]
        )


@dataclass(frozen=True)
class Solution:
    """Refined poses ``T_world_camera`` (C, 4, 4), marker positions (M, 3), depth biases (C,) in metres."""

    T_world_camera: Array
    markers_world: Array
    depth_bias_m: Array
    success: bool
    cost: float
    message: str = ""


def solve_cameras(
    T_world_camera_init: Array,
    intrinsics: Sequence[CameraIntrinsics],
    obs: Observations,
    markers_nominal: Array,
    *,
    free_markers: bool = True,
    options: SolveOptions | None = None,
    max_nfev: int | None = None,
) -> Solution:
    """Refine camera poses (and optionally marker positions) by robust least squares.

    Parameters
    ----------
    T_world_camera_init : (C, 4, 4) initial poses (from the per-camera rigid fit).
    intrinsics : C cameras.
    obs : observations whose ``camera`` index into the C cameras and ``marker`` into ``markers_nominal``.
    markers_nominal : (M, 3) nominal marker positions (z = 0).
    free_markers : estimate each observed marker's (x, y) with a prior toward its nominal position.
    """
    from scipy.optimize import least_squares
    from scipy.sparse import coo_matrix

    opts = options or SolveOptions()
    T0 = np.asarray(T_world_camera_init, dtype=np.float64)
    C = T0.shape[0]
    if T0.shape != (C, 4, 4) or len(intrinsics) != C:
        raise ValueError(f"need (C, 4, 4) poses and C intrinsics, got {T0.shape} and {len(intrinsics)}")
    M0 = np.asarray(markers_nominal, dtype=np.float64)
    if len(obs.camera) == 0:
        raise ValueError("solve_cameras needs at least one observation")
    T_cw0 = invert_transform(T0)
    R0, t0 = T_cw0[:, :3, :3], T_cw0[:, :3, 3]
    used = np.unique(obs.marker)
    slot = -np.ones(len(M0), dtype=np.int64)
    slot[used] = np.arange(len(used))
    n_m = len(used) if free_markers else 0
    o = len(obs.camera)
    has_depth = np.isfinite(obs.depth_m)
    dep = np.nan_to_num(obs.depth_m)
    w = np.sqrt(obs.weight)
    cam_groups = [np.nonzero(obs.camera == c)[0] for c in range(C)]
    n_cam_par = 7 * C

    def unpack(x: Array) -> tuple[Array, Array, Array, Array]:
        dr = x[: 3 * C].reshape(C, 3)
        dt = x[3 * C : 6 * C].reshape(C, 3)
        b = x[6 * C : 7 * C]
        R = rotvec_to_matrix(dr) @ R0
        t = t0 + dt
        M = M0.copy()
        if free_markers:
            M[used, :2] = M0[used, :2] + x[n_cam_par:].reshape(-1, 2)
        return R, t, b, M

    def fun(x: Array) -> Array:
        R, t, b, M = unpack(x)
        X = M[obs.marker]
        pc = np.einsum("oij,oj->oi", R[obs.camera], X) + t[obs.camera]
        uv = np.empty((o, 2))
        for c, g in enumerate(cam_groups):
            if len(g):
                uv[g] = intrinsics[c].project(pc[g])
        r_px = (uv - obs.pixel) / opts.pixel_sigma * w[:, None]
        r_z = np.where(has_depth, (dep - pc[:, 2] - b[obs.camera]) / opts.depth_sigma_m, 0.0) * w
        parts = [r_px.ravel(), r_z, b / opts.bias_sigma_m]
        if free_markers:
            parts.append(x[n_cam_par:] / opts.placement_sigma_m)
        return np.concatenate(parts)

    n_par = n_cam_par + 2 * n_m
    n_res = 3 * o + C + 2 * n_m
    rows: list[NDArray[np.int64]] = []
    cols: list[NDArray[np.int64]] = []
    oi = np.arange(o)
    cam6 = np.concatenate([3 * obs.camera[:, None] + np.arange(3), 3 * C + 3 * obs.camera[:, None] + np.arange(3)], 1)
    for r in (2 * oi, 2 * oi + 1, 2 * o + oi):
        rows.append(np.repeat(r, 6))
        cols.append(cam6.ravel())
    rows.append(2 * o + oi)
    cols.append(6 * C + obs.camera)
    if free_markers:
        k = n_cam_par + 2 * slot[obs.marker]
        for r in (2 * oi, 2 * oi + 1, 2 * o + oi):
            rows.append(np.repeat(r, 2))
            cols.append(np.stack([k, k + 1], 1).ravel())
    rows.append(3 * o + np.arange(C))
    cols.append(6 * C + np.arange(C))
    rows.append(3 * o + C + np.arange(2 * n_m))
    cols.append(n_cam_par + np.arange(2 * n_m))
    r_all, c_all = np.concatenate(rows), np.concatenate(cols)
    sp = coo_matrix((np.ones(len(r_all), dtype=np.int8), (r_all, c_all)), shape=(n_res, n_par)).tocsr()
    sp.data[:] = 1
    x0 = np.zeros(n_par)
    res = least_squares(
        fun,
        x0,
        jac_sparsity=sp,
        loss="soft_l1",
        f_scale=opts.loss_scale,
        x_scale="jac",
        max_nfev=opts.max_nfev if max_nfev is None else max_nfev,
        method="trf",
    )
    R, t, b, M = unpack(res.x)
    T_cw = make_transform(R, t)
    return Solution(invert_transform(T_cw), M, b, bool(res.success), float(res.cost), str(res.message))


def floor_residuals_mm(
    T_world_camera: Array, intrinsics: CameraIntrinsics, pixels: Array, markers_world: Array
) -> Array:
    """Distances (n,) in mm on the floor between where each pixel's ray meets z = 0 and its marker.

    This is what "the cameras agree to within N mm" means to an operator, independent of depth bias.
    pixels : (n, 2); markers_world : (n, 3).
    """
    rays = intrinsics.pixel_rays(np.asarray(pixels, dtype=np.float64).reshape(-1, 2))
    d = rays @ T_world_camera[:3, :3].T
    o = T_world_camera[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -o[2] / d[:, 2]
    p = o[None, :2] + s[:, None] * d[:, :2]
    err = np.linalg.norm(p - np.asarray(markers_world)[:, :2], axis=1) * 1000.0
    return np.where(s > 0, err, np.inf)


def reprojection_px(T_world_camera: Array, intrinsics: CameraIntrinsics, pixels: Array, markers_world: Array) -> Array:
    """Reprojection errors (n,) in pixels of markers (n, 3) against detected pixels (n, 2)."""
    T_cw = invert_transform(T_world_camera)
    pc = np.asarray(markers_world) @ T_cw[:3, :3].T + T_cw[:3, 3]
    return np.linalg.norm(intrinsics.project(pc) - np.asarray(pixels), axis=1)
