"""3D keypoints from the 2D skeletons of several calibrated colour cameras (``docs/tracking.md``,
Initialization).

Each keypoint seen by two or more views is triangulated by a confidence-weighted DLT on undistorted,
normalised image coordinates. Views are gated by RANSAC: every pair of views proposes a point, the views whose
reprojection error is within ``max_reprojection_px`` are its inliers, the proposal with the most inliers (then
the lowest error) wins and is re-triangulated from its inliers. A keypoint that only one view sees (or whose
views disagree) is lifted with that view's depth (:func:`kinemesh_core.initialization.lift_keypoints`) by
the caller.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.detection import Keypoints2D
from kinemesh_core.typed import Array

__all__ = ["KeypointView", "Keypoints3D", "triangulate", "triangulate_keypoints"]


@dataclass(frozen=True)
class KeypointView:
    """One colour camera's 2D keypoints with its calibration: ``T_world_color`` (4, 4) =
    ``T_world_camera`` (the depth camera's pose) · ``T_depth_color``."""

    sensor_id: str
    keypoints: Keypoints2D
    intrinsics: CameraIntrinsics
    T_world_color: Array


@dataclass(frozen=True)
class Keypoints3D:
    """Triangulated keypoints: ``points`` name -> (3,) world; ``views`` name -> the sensors used;
    ``reprojection_px`` name -> RMS reprojection error over those views."""

    points: dict[str, Array]
    views: dict[str, tuple[str, ...]]
    reprojection_px: dict[str, float]


def triangulate(rays: Array, T_camera_world: Array, weights: Array) -> Array:
    """Weighted linear (DLT) triangulation. ``rays`` (N, 2) normalised image coordinates (x/z, y/z),
    ``T_camera_world`` (N, 4, 4), ``weights`` (N,). -> (3,) world point."""
    rows = []
    for (x, y), T, w in zip(rays, T_camera_world, weights, strict=True):
        P = T[:3, :]
        rows.append(w * (x * P[2] - P[0]))
        rows.append(w * (y * P[2] - P[1]))
    A = np.asarray(rows)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[-1]
    return np.asarray(X[:3] / X[3]) if abs(X[3]) > 1e-12 else np.full(3, np.nan)


def _reprojection_px(X: Array, view: KeypointView, uv: Array) -> float:
    T_cw = np.linalg.inv(view.T_world_color)
    pc = T_cw[:3, :3] @ X + T_cw[:3, 3]
    if pc[2] <= 0.05:
        return float("inf")
    return float(np.linalg.norm(view.intrinsics.project(pc) - uv))


def triangulate_keypoints(
    views: Sequence[KeypointView],
    *,
    min_confidence: float = 0.5,
    max_reprojection_px: float = 15.0,
) -> Keypoints3D:
    """Triangulate every keypoint name seen with ``min_confidence`` in at least two views (RANSAC over pairs
    of views, inliers within ``max_reprojection_px``, then a weighted DLT over the inliers). Names with fewer
    than two agreeing views are left out."""
    names = sorted({n for v in views for n in v.keypoints.names})
    T_cw = [np.linalg.inv(v.T_world_color) for v in views]
    points: dict[str, Array] = {}
    used: dict[str, tuple[str, ...]] = {}
    errors: dict[str, float] = {}
    for name in names:
        obs: list[tuple[int, Array, Array, float]] = []  # view index, uv, normalised ray, confidence
        for i, v in enumerate(views):
            uv = v.keypoints.get(name, min_confidence)
            if uv is None or not np.all(np.isfinite(uv)):
                continue
            conf = float(v.keypoints.confidence[v.keypoints.names.index(name)])
            ray = v.intrinsics.pixel_rays(np.asarray(uv, dtype=np.float64))
            obs.append((i, np.asarray(uv), ray[:2], conf))
        if len(obs) < 2:
            continue
        best: tuple[int, float, list[int]] | None = None
        for a, b in combinations(range(len(obs)), 2):
            sel = [a, b]
            X = triangulate(
                np.stack([obs[s][2] for s in sel]),
                np.stack([T_cw[obs[s][0]] for s in sel]),
                np.array([obs[s][3] for s in sel]),
            )
            if not np.all(np.isfinite(X)):
                continue
            err = [_reprojection_px(X, views[o[0]], o[1]) for o in obs]
            inl = [k for k, e in enumerate(err) if e <= max_reprojection_px]
            if len(inl) < 2:
                continue
            score = float(np.mean([err[k] for k in inl]))
            if best is None or len(inl) > best[0] or (len(inl) == best[0] and score < best[1]):
                best = (len(inl), score, inl)
        if best is None:
            continue
        inl = best[2]
        X = triangulate(
            np.stack([obs[k][2] for k in inl]),
            np.stack([T_cw[obs[k][0]] for k in inl]),
            np.array([obs[k][3] for k in inl]),
        )
        if not np.all(np.isfinite(X)):
            continue
        err = [_reprojection_px(X, views[obs[k][0]], obs[k][1]) for k in inl]
        points[name] = X
        used[name] = tuple(views[obs[k][0]].sensor_id for k in inl)
        errors[name] = float(np.sqrt(np.mean(np.square(err))))
    return Keypoints3D(points, used, errors)
