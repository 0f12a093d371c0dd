"""The static scene around the athlete: what the init capture saw standing still that is not the athlete.

A bench's end, a wall or a coach within a metre of the athlete stays inside the square the init and a take's start
keep (:mod:`kinemesh_core.processing._region`) and inside the tracker's crop around the predicted body: its points
belong to no body part, pull the limbs and lose the track. The init capture shows the scene with the athlete
standing still in a known place: every pixel that saw the same depth at the init's instants (within
:data:`STATIC_SPREAD_MM`), whose point is above the floor and farther than :data:`CLEAR_OF_BODY_M` from the
initialized body, saw the background there. :func:`static_background` collects them per sensor (a
:class:`SceneBackground`); :meth:`SceneBackground.cut` blanks those pixels in a take's frame where they still see
that depth (within :data:`MATCH_MM`): where the athlete passes in front of the bench the pixel is nearer and stays.

Within a limb's reach a static point must also be apart from the athlete's own cloud (not joined to the points on
the body through occupied voxels): the points of an arm the init fitted wrongly are the athlete, not background,
and stay for the tracker to find. What stood behind the athlete at the init is not known and is not cut; neither
is clutter that moves, or clutter the athlete touches (a hand on the wall joins it to the body). A scene with fewer
than :data:`MIN_PIXELS` such pixels within reach of the athlete is left as it is (the clean sessions: their few
stable pixels off the body are flying pixels at its outline).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.recording import TimedFrame
from kinemesh_core.typed import Array

__all__ = ["CLEAR_OF_BODY_M", "MATCH_MM", "MIN_PIXELS", "STATIC_SPREAD_MM", "SceneBackground", "static_background"]

#: A pixel is static when its depth varies by at most this across the init's instants (sensor noise at 4 m is
#: ~10 mm peak to peak on a Kinect v2).
STATIC_SPREAD_MM = 30
#: How far from the initialized body's surface a static point must lie to be background, not the athlete (the
#: init's fit is within a centimetre; loose clothes stand off a few).
CLEAR_OF_BODY_M = 0.15
#: A take's pixel within this of its background depth is still the background and is blanked.
MATCH_MM = 40
#: Fewer background pixels than this within :data:`REACH_M` of the athlete (all sensors): the scene is left whole.
MIN_PIXELS = 500
#: How far (on the floor) from the athlete's root a background pixel counts toward :data:`MIN_PIXELS`.
REACH_M = 1.5
#: Background points below this height are the floor, which the floor cut removes anyway (and would join the
#: athlete's feet to everything standing on it).
ABOVE_FLOOR_M = 0.05
#: Within this distance of the root (on the floor) a static point must be apart from the athlete's cloud to be
#: background (:func:`_attached_to_body`); beyond it no limb reaches.
ATTACH_RADIUS_M = 2.0
#: Static points this close to the initialized body are on it: they seed the athlete's cloud.
ON_BODY_M = 0.03
#: The voxel of the connectivity test: the athlete's cloud is continuous at it (a full-resolution Kinect's points
#: lie < 1 cm apart at 4 m), and clutter more than one voxel (2–4 cm) from the athlete is apart.
VOXEL_M = 0.02


@dataclass(frozen=True)
class SceneBackground:
    """Per sensor, the full-resolution pixels (flat indices, row-major) that saw the static background at the
    init, and their raw depth there (mm, as recorded: the depth bias not removed)."""

    pixels: Mapping[str, NDArray[np.int64]]
    depth_mm: Mapping[str, NDArray[np.int32]]
    shapes: Mapping[str, tuple[int, int]]

    @property
    def n_pixels(self) -> int:
        return int(sum(p.size for p in self.pixels.values()))

    def cut(self, sensor_id: str, depth_mm: NDArray[np.uint16]) -> NDArray[np.uint16]:
        """``depth_mm`` with the pixels that still see ``sensor_id``'s background (within :data:`MATCH_MM`) set to
        0, "no data"; the image itself when none does, it is a preview (another shape) or the sensor has none."""
        idx = self.pixels.get(sensor_id)
        if idx is None or idx.size == 0 or depth_mm.shape != self.shapes[sensor_id]:
            return depth_mm
        seen = depth_mm.reshape(-1)[idx].astype(np.int32)
        hit = np.abs(seen - self.depth_mm[sensor_id]) <= MATCH_MM
        if not hit.any():
            return depth_mm
        out = depth_mm.copy()
        out.reshape(-1)[idx[hit]] = 0
        return out


def _attached_to_body(points: Array, on_body: NDArray[np.bool_], voxel_m: float) -> NDArray[np.bool_]:
    """Which ``points`` are joined to the ``on_body`` ones through occupied ``voxel_m`` voxels (26-neighbours): the
    athlete's surface is one connected cloud, so a limb the init fitted wrongly stays joined to the torso through
    the shoulder or hip, while a bench or a person standing by is apart from it across free space."""
    from scipy import ndimage

    if not on_body.any():
        return np.zeros(points.shape[0], dtype=bool)
    lo = points.min(axis=0)
    ijk = np.floor((points - lo) / voxel_m).astype(np.int64)
    grid = np.zeros(tuple(int(n) for n in ijk.max(axis=0) + 1), dtype=bool)
    grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    labels, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    lab = labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    body_labels = np.unique(lab[on_body])
    return np.isin(lab, body_labels)


def static_background(
    cameras: Mapping[str, tuple[Array, Array, float]],
    frames: Sequence[TimedFrame],
    body_vertices: Array,
    root_xy: Array,
) -> SceneBackground | None:
    """The static background of the init capture's ``frames`` (a few instants per sensor) around the body.

    ``cameras``: per sensor ``(rays (H, W, 3) at z = 1, T_world_camera (4, 4), depth bias mm)``; ``body_vertices``
    (V, 3) the initialized body in the same world (z up, floor at 0); ``root_xy`` its root on the floor. A pixel
    is background when it has depth at every instant of its sensor (two at least), varies by at most
    :data:`STATIC_SPREAD_MM`, and its point (the median depth) lies above :data:`ABOVE_FLOOR_M`, farther than
    :data:`CLEAR_OF_BODY_M` from every body vertex and apart from the athlete: within :data:`ATTACH_RADIUS_M` of
    the root, not joined to the points on the body (:func:`_attached_to_body`, all sensors' points together), so
    the points of a limb the init got wrong are never taken for background. None when fewer than
    :data:`MIN_PIXELS` lie within :data:`REACH_M` of ``root_xy``."""
    from scipy.spatial import cKDTree

    by_sensor: dict[str, list[NDArray[np.uint16]]] = {}
    for fr in frames:
        if fr.sensor_id in cameras:
            by_sensor.setdefault(fr.sensor_id, []).append(np.asarray(fr.depth_mm))
    root = np.asarray(root_xy, dtype=np.float64)[:2]
    sids, idxs, meds, pts = [], [], [], []
    shapes: dict[str, tuple[int, int]] = {}
    for sid, imgs in by_sensor.items():
        rays, T, bias = cameras[sid]
        if len(imgs) < 2 or any(im.shape != rays.shape[:2] for im in imgs):
            continue
        stack = np.stack(imgs).astype(np.int32)
        med = np.median(stack, axis=0).astype(np.int32).reshape(-1)
        static = np.all(stack > 0, axis=0) & (stack.max(axis=0) - stack.min(axis=0) <= STATIC_SPREAD_MM)
        idx = np.flatnonzero(static)
        z = (med[idx] - bias) * 1e-3
        pw = (rays.reshape(-1, 3)[idx] * z[:, None]) @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
        keep = pw[:, 2] > ABOVE_FLOOR_M
        sids.append(np.full(int(keep.sum()), len(shapes)))
        idxs.append(idx[keep])
        meds.append(med[idx[keep]])
        pts.append(pw[keep])
        shapes[sid] = (int(rays.shape[0]), int(rays.shape[1]))
    if not pts:
        return None
    P = np.concatenate(pts)
    flat = np.linalg.norm(P[:, :2] - root[None], axis=1)
    background = np.ones(P.shape[0], dtype=bool)
    near = flat < ATTACH_RADIUS_M  # farther out, beyond any limb's reach: background as it is
    if near.any():
        dist, _ = cKDTree(np.asarray(body_vertices, dtype=np.float64)).query(P[near], distance_upper_bound=1.0)
        attached = _attached_to_body(P[near], dist < ON_BODY_M, VOXEL_M)
        background[near] = (dist > CLEAR_OF_BODY_M) & ~attached
    if int(np.count_nonzero(background & (flat < REACH_M))) < MIN_PIXELS:
        return None
    which, pix, dep = np.concatenate(sids), np.concatenate(idxs), np.concatenate(meds)
    pixels = {sid: pix[(which == k) & background].astype(np.int64) for k, sid in enumerate(shapes)}
    depth = {sid: dep[(which == k) & background].astype(np.int32) for k, sid in enumerate(shapes)}
    return SceneBackground(pixels, depth, shapes)
