"""Where the athlete stands: the rig's centre, the mean shift to the body's points, the crop around them."""

from __future__ import annotations

import numpy as np

from kinemesh_core.observations import Observation
from kinemesh_core.processing._region import around, athlete_centre, athlete_points, rig_centre
from tests._fitting_fixtures import camera_ring


def _obs(points: np.ndarray, sid: str = "k0") -> Observation:
    return Observation(points, np.zeros_like(points), np.zeros(3), 0, sid, np.eye(4))


def _scene(rng: np.random.Generator, body_xy: tuple[float, float]) -> np.ndarray:
    """A body (a 0.5 m wide, 1.7 m tall column of points at ``body_xy``), a wall 3 m away (three times as many
    points), a bench 1.6 m away and a coach-sized column 2 m away."""
    bx, by = body_xy
    body = np.c_[rng.normal(bx, 0.15, 3000), rng.normal(by, 0.12, 3000), rng.uniform(0.05, 1.7, 3000)]
    wall = np.c_[np.full(9000, bx - 3.0), rng.uniform(by - 4, by + 4, 9000), rng.uniform(0.05, 2.5, 9000)]
    bench = np.c_[
        rng.uniform(bx + 1.0, bx + 2.2, 2000), rng.uniform(by - 0.2, by + 0.2, 2000), rng.uniform(0.05, 0.45, 2000)
    ]
    coach = np.c_[rng.normal(bx - 0.6, 0.15, 3000), rng.normal(by + 1.9, 0.12, 3000), rng.uniform(0.05, 1.75, 3000)]
    return np.concatenate([body, wall, bench, coach])


def test_the_rig_centre_is_where_the_cameras_look() -> None:
    centre = np.array([1.5, -0.7, 0.0])
    cams = camera_ring(4, centre=centre)  # each looks at centre + 1 m up
    c = rig_centre(cams)
    assert c is not None and np.linalg.norm(c - centre[:2]) < 1e-6, c
    assert rig_centre(cams[:1]) is None


def test_the_athlete_is_found_among_a_wall_a_bench_and_a_coach_and_kept_alone() -> None:
    rng = np.random.default_rng(4)
    body_xy = (1.2, 0.4)
    pts = _scene(rng, body_xy)
    obs = [_obs(pts[::2], "k0"), _obs(pts[1::2], "k1")]
    # From where the cameras look: 0.6 m and 0.9 m off the athlete (the wall holds the most points of all).
    for start in (np.array([1.6, 0.9]), np.array([0.3, 0.5])):
        c = athlete_centre(obs, start)
        assert c is not None and np.linalg.norm(c - body_xy) < 0.05, (start, c)
        kept = around(obs, c)
        k = np.concatenate([o.points_world for o in kept])
        assert np.all(np.abs(k[:, :2] - c) <= 1.0)
        near_body = np.linalg.norm(k[:, :2] - body_xy, axis=1) < 0.6
        assert near_body.mean() > 0.9, near_body.mean()  # the wall, the coach and most of the bench are gone
        assert sum(o.n_points for o in kept) >= 2900  # and the body's points are all there
    assert athlete_centre([_obs(np.zeros((0, 3)))], None) is None


def test_a_scene_of_the_body_alone_is_left_as_it_is() -> None:
    """A few stray points (flying pixels) outside the square are not clutter: the observations stay whole; with
    the wall and the rest they are cropped."""
    rng = np.random.default_rng(5)
    body = _scene(rng, (0.0, 0.0))[:3000]
    stray = np.array([[2.5, 0.0, 1.0], [0.0, -2.2, 0.3]])
    alone = [_obs(np.concatenate([body, stray]))]
    assert athlete_points(alone, np.zeros(2))[0] is alone[0]
    busy = [_obs(_scene(rng, (0.0, 0.0)))]
    assert athlete_points(busy, np.zeros(2))[0].n_points < 0.5 * busy[0].n_points
