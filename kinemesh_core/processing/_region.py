"""Where the athlete stands: the body's points apart from what else the sensors see (a wall, a bench, a coach,
the other cameras' stands).

The sensors of a rig look at the capture area; the athlete is the dense cluster of points there. From the point
on the floor the cameras' optical axes pass nearest, a flat-kernel mean shift on the points' floor positions walks
to that cluster's middle (:func:`athlete_centre`); :func:`around` keeps the points within a square of it. The
static initialization and a take's start fit whole point clouds, so they get only these points; the tracker
crops each frame to the predicted body itself.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kinemesh_core.observations import Observation, crop_to_box
from kinemesh_core.typed import Array

__all__ = ["ATHLETE_HALF_WIDTH_M", "CLUTTER_MIN_FRACTION", "around", "athlete_centre", "athlete_points", "rig_centre"]

#: Half the side of the square kept around the athlete's centre: arms held out reach ~0.9 m from the body's axis.
ATHLETE_HALF_WIDTH_M = 1.0

#: The share of the points outside that square below which the observations are left as they are: a few stray
#: flying pixels are not a scene to take apart (and the fits from whole clouds change with every point).
CLUTTER_MIN_FRACTION = 0.01


def rig_centre(T_world_cameras: Sequence[Array]) -> Array | None:
    """The floor position (x, y) nearest, in least squares, to the cameras' optical axes (the lines through
    each camera's centre along its +z); None for fewer than two cameras or parallel axes."""
    if len(T_world_cameras) < 2:
        return None
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for T in T_world_cameras:
        T = np.asarray(T, dtype=np.float64)
        d = T[:3, 2] / np.linalg.norm(T[:3, 2])
        P = np.eye(3) - np.outer(d, d)  # the distance to the line is |P (x - c)|
        A += P
        b += P @ T[:3, 3]
    if np.linalg.cond(A) > 1e8:
        return None
    return np.asarray(np.linalg.solve(A, b)[:2], dtype=np.float64)


def athlete_centre(
    observations: Sequence[Observation], start_xy: Array | None, *, radius_m: float = ATHLETE_HALF_WIDTH_M
) -> Array | None:
    """The middle (x, y) of the dense cluster of points nearest ``start_xy`` (default: the points' median): the
    median floor position of the points within ``radius_m`` of the current estimate, until it moves less than a
    centimetre (at most 10 steps). None when there is no point."""
    pts = [o.points_world[:, :2] for o in observations if o.n_points > 0]
    if not pts:
        return None
    xy = np.concatenate(pts)
    c = np.median(xy, axis=0) if start_xy is None else np.asarray(start_xy, dtype=np.float64)
    for _ in range(10):
        near = xy[np.linalg.norm(xy - c, axis=1) < radius_m]
        if near.shape[0] < 50:
            return None if start_xy is None else athlete_centre(observations, None, radius_m=radius_m)
        new = np.median(near, axis=0)
        moved = float(np.linalg.norm(new - c))
        c = new
        if moved < 0.01:
            break
    return np.asarray(c, dtype=np.float64)


def around(
    observations: Sequence[Observation], centre_xy: Array, half_width_m: float = ATHLETE_HALF_WIDTH_M
) -> list[Observation]:
    """Each observation with only its points within the square of half side ``half_width_m`` about
    ``centre_xy`` (any height)."""
    lo = (centre_xy[0] - half_width_m, centre_xy[1] - half_width_m, -np.inf)
    hi = (centre_xy[0] + half_width_m, centre_xy[1] + half_width_m, np.inf)
    return [crop_to_box(o, lo, hi) for o in observations]


def athlete_points(observations: Sequence[Observation], start_xy: Array | None) -> list[Observation]:
    """The observations cropped :func:`around` the :func:`athlete_centre` found from ``start_xy``, when at least
    :data:`CLUTTER_MIN_FRACTION` of their points lie outside that square; else (or with no centre) as they are."""
    obs = list(observations)
    centre = athlete_centre(obs, start_xy)
    if centre is None:
        return obs
    kept = around(obs, centre)
    total = sum(o.n_points for o in obs)
    if total == 0 or total - sum(o.n_points for o in kept) < CLUTTER_MIN_FRACTION * total:
        return obs
    return kept
