"""3D marker positions from the depth map, robust to the retro-reflector's own bad depth.

Depth measured *on* a retro-reflector is often invalid or biased (the return saturates the time-of-flight
pixel). The floor around it is fine, so each marker gets a **local floor plane** fitted to the valid depth
in an annulus around its blob, and its 3D position is the intersection of the ray through the sub-pixel
centroid with that plane. The camera's **floor plane** is a RANSAC plane over all markers' annulus points
(markers lie on the floor, so their surroundings are floor even with a person or boxes in view); candidates
whose local plane disagrees with it (a reflection on a box, a shoe, a person) are rejected with a reason.

Planes are ``n . p + d = 0`` in camera coordinates with the unit normal ``n`` pointing toward the camera
(``d > 0``: the camera is on the upper side of the floor).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.typed import Array


@dataclass(frozen=True)
class Plane:
    """Plane ``normal . p + offset = 0``; ``normal`` (3,) unit, pointing to the camera side (offset > 0)."""

    normal: Array
    offset: float
    rms_m: float = 0.0
    n_points: int = 0

    def distance(self, points: Array) -> Array:
        """Signed distances (n,) of points (n, 3); positive on the camera side."""
        return np.asarray(points) @ self.normal + self.offset

    def intersect_rays(self, rays: Array) -> Array:
        """Points (n, 3) where rays (n, 3) from the camera centre meet the plane (NaN when parallel/behind)."""
        r = np.asarray(rays, dtype=np.float64)
        den = r @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -self.offset / den
        s = np.where((np.abs(den) > 1e-9) & (s > 0), s, np.nan)
        return r * s[:, None]


@dataclass(frozen=True)
class GeometryOptions:
    """Annulus and plane tolerances (metres unless named otherwise)."""

    annulus_inner_factor: float = 1.8
    annulus_inner_extra_px: float = 2.0
    annulus_width_px: float = 5.0
    min_annulus_points: int = 12
    local_inlier_m: float = 0.015
    max_foreground_fraction: float = 0.12
    foreground_m: float = 0.03
    floor_inlier_m: float = 0.02
    max_floor_angle_deg: float = 6.0
    max_floor_offset_m: float = 0.03
    ransac_iterations: int = 200
    max_ir_range_m: float = 8.0


@dataclass(frozen=True)
class MarkerPoint:
    """3D estimate of one candidate; ``position_camera`` is None with ``reason`` when rejected.

    ``from_floor_plane``: no valid depth around the marker, so it was placed on the camera's floor plane
    (its depth is then not a measurement).
    """

    position_camera: Array | None
    reason: str = ""
    local_plane: Plane | None = None
    from_floor_plane: bool = False


def fit_plane(points: Array) -> Plane:
    """Least-squares plane through points (n >= 3, 3), normal oriented toward the camera origin."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise ValueError(f"fit_plane needs (n >= 3, 3) points, got {p.shape}")
    c = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - c, full_matrices=False)
    n = vt[2]
    d = -float(n @ c)
    if d < 0:
        n, d = -n, -d
    rms = float(s[2] / np.sqrt(len(p)))
    return Plane(n, d, rms, len(p))


def fit_plane_ransac(points: Array, inlier_m: float, iterations: int, seed: int = 0) -> tuple[Plane | None, Array]:
    """RANSAC plane (then least squares on its inliers) through points (n, 3).

    Returns the plane (None when fewer than 3 points) and the boolean inlier mask (n,).
    """
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    if n < 3:
        return None, np.zeros(n, dtype=bool)
    rng = np.random.default_rng(seed)
    best = np.zeros(n, dtype=bool)
    for _ in range(iterations):
        i = rng.choice(n, 3, replace=False)
        a, b, c = p[i]
        nrm = np.cross(b - a, c - a)
        ln = np.linalg.norm(nrm)
        if ln < 1e-12:
            continue
        nrm /= ln
        inl = np.abs((p - a) @ nrm) < inlier_m
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 3:
        return None, best
    plane = fit_plane(p[best])
    for _ in range(2):
        inl = np.abs(plane.distance(p)) < inlier_m
        if inl.sum() < 3:
            break
        best = inl
        plane = fit_plane(p[best])
    return plane, best


def _annulus(
    depth_m: Array, rays: Array, centroid: Array, radius_px: float, opts: GeometryOptions
) -> tuple[Array, int]:
    """Valid back-projected points (k, 3) in the annulus around a centroid, and the annulus pixel count."""
    h, w = depth_m.shape
    r0 = opts.annulus_inner_factor * radius_px + opts.annulus_inner_extra_px
    r1 = r0 + opts.annulus_width_px
    cx, cy = float(centroid[0]), float(centroid[1])
    x0, x1 = max(int(np.floor(cx - r1)), 0), min(int(np.ceil(cx + r1)) + 1, w)
    y0, y1 = max(int(np.floor(cy - r1)), 0), min(int(np.ceil(cy + r1)) + 1, h)
    if x0 >= x1 or y0 >= y1:
        return np.zeros((0, 3)), 0
    gy, gx = np.mgrid[y0:y1, x0:x1]
    rr = np.hypot(gx - cx, gy - cy)
    ring = (rr >= r0) & (rr <= r1)
    d = depth_m[y0:y1, x0:x1][ring]
    valid = np.isfinite(d) & (d > 0)
    pts = rays[y0:y1, x0:x1][ring][valid] * d[valid][:, None]
    return pts, int(ring.sum())


def annulus_points(
    depth_m: Array, rays: Array, centroids: Array, radii_px: Array, options: GeometryOptions | None = None
) -> list[Array]:
    """Valid floor points (k_i, 3) around each candidate, for the camera's floor plane fit."""
    opts = options or GeometryOptions()
    return [_annulus(depth_m, rays, c, r, opts)[0] for c, r in zip(centroids, radii_px, strict=True)]


def floor_plane_from_annuli(annuli: list[Array], options: GeometryOptions | None = None) -> Plane | None:
    """RANSAC floor plane over all candidates' annulus points (None when there are too few)."""
    opts = options or GeometryOptions()
    pts = [a for a in annuli if len(a)]
    if not pts:
        return None
    allp = np.concatenate(pts, axis=0)
    if len(allp) > 6000:
        allp = allp[np.random.default_rng(0).choice(len(allp), 6000, replace=False)]
    plane, inl = fit_plane_ransac(allp, opts.floor_inlier_m, opts.ransac_iterations)
    # A plane supported by a single marker's annulus says nothing about the floor.
    if plane is None or inl.sum() < 2 * opts.min_annulus_points:
        return None
    return plane


def dominant_plane(depth_m: Array, rays: Array, *, stride: int = 8, inlier_m: float = 0.03) -> Plane | None:
    """The largest plane in a depth image (diagnostics: is the floor in view at all?)."""
    d = depth_m[::stride, ::stride]
    r = rays[::stride, ::stride]
    valid = np.isfinite(d) & (d > 0)
    if valid.sum() < 30:
        return None
    pts = r[valid] * d[valid][:, None]
    plane, inl = fit_plane_ransac(pts, inlier_m, 100)
    if plane is None or inl.sum() < 0.2 * valid.sum():
        return None
    return plane


def marker_positions(
    depth_m: Array,
    intrinsics: CameraIntrinsics,
    rays: Array,
    centroids: Array,
    radii_px: Array,
    floor: Plane | None,
    options: GeometryOptions | None = None,
) -> list[MarkerPoint]:
    """3D positions (camera frame) of candidates: ray through the centroid meets the local floor plane.

    Parameters
    ----------
    depth_m : (H, W) z-depth in metres, NaN or 0 where invalid (a median over static frames is best).
    intrinsics : the IR/depth camera (IR and depth share pixels on a time-of-flight sensor).
    rays : (H, W, 3) pixel rays with z = 1 (``intrinsics.pixel_grid_rays()``).
    centroids : (n, 2) sub-pixel marker centroids; radii_px : (n,) blob radii.
    floor : the camera's floor plane; candidates whose local plane leaves it are rejected.
    """
    opts = options or GeometryOptions()
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 2)
    out: list[MarkerPoint] = []
    cos_max = np.cos(np.radians(opts.max_floor_angle_deg))
    for centroid, radius in zip(c, np.asarray(radii_px, dtype=np.float64), strict=True):
        ray = intrinsics.pixel_rays(centroid[None])[0]
        pts, _ = _annulus(depth_m, rays, centroid, float(radius), opts)
        local: Plane | None = None
        if len(pts) >= opts.min_annulus_points:
            local = fit_plane(pts)
            for _ in range(2):
                inl = np.abs(local.distance(pts)) < max(opts.local_inlier_m, 3.0 * local.rms_m)
                if inl.sum() < opts.min_annulus_points:
                    break
                local = fit_plane(pts[inl])
            res = local.distance(pts)
            # Points well in front of the local floor: something (a foot, a hand) stands at the marker.
            fg = float(np.mean(res > opts.foreground_m))
            if floor is not None:
                fg = max(fg, float(np.mean(floor.distance(pts) > opts.foreground_m)))
            if fg > opts.max_foreground_fraction:
                out.append(MarkerPoint(None, "partly covered: something stands next to it", local))
                continue
        from_floor = False
        if local is None:
            if floor is None:
                out.append(MarkerPoint(None, "no valid depth around it", None))
                continue
            # No depth around it (beyond the sensor's depth range, or a dark floor): the IR centroid is still
            # good, and the camera's floor plane places it.
            local = floor
            from_floor = True
        if floor is not None:
            if abs(float(local.normal @ floor.normal)) < cos_max:
                out.append(MarkerPoint(None, "not on the floor (tilted surface: a reflection?)", local))
                continue
        p = local.intersect_rays(ray[None])[0]
        if not np.all(np.isfinite(p)):
            out.append(MarkerPoint(None, "its ray misses the floor", local))
            continue
        if floor is not None and abs(float(floor.distance(p[None])[0])) > opts.max_floor_offset_m:
            out.append(MarkerPoint(None, "not on the floor (a reflection on an object?)", local))
            continue
        if not (
            intrinsics.min_depth_m <= p[2] <= (opts.max_ir_range_m if from_floor else intrinsics.max_depth_m + 0.5)
        ):
            out.append(MarkerPoint(None, f"out of range ({p[2]:.1f} m)", local))
            continue
        out.append(MarkerPoint(p, "", local, from_floor))
    return out


def median_depth_m(depth_mm_frames: NDArray[np.generic]) -> Array:
    """Per-pixel median of the valid depths over frames (F, H, W) uint16 mm -> (H, W) metres, NaN if none."""
    d = np.asarray(depth_mm_frames)
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3:
        raise ValueError(f"depth frames must be (F, H, W) or (H, W), got {d.shape}")
    f = np.sort(np.where(d == 0, np.inf, d.astype(np.float64)), axis=0)  # invalid (0) sorts last
    n = np.sum(d != 0, axis=0)
    lo = np.clip((n - 1) // 2, 0, None)[None]
    hi = np.clip(n // 2, 0, None)[None]
    med = 0.5 * (np.take_along_axis(f, lo, axis=0)[0] + np.take_along_axis(f, hi, axis=0)[0])
    return np.where(n > 0, med, np.nan) / 1000.0
