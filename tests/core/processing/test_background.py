"""The static scene of the init capture: a bench beside the athlete is background, the athlete (also a limb the
init got wrong) is not, and a take's frame loses the bench's pixels only where they still see the bench."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.body_model import forward, load_default
from kinemesh_core.camera import kinect_v2_depth
from kinemesh_core.initialization import prescribed_pose
from kinemesh_core.processing._background import MATCH_MM, static_background
from kinemesh_core.recording import TimedFrame
from tests._fitting_fixtures import camera_ring, render_depth_mm

_FLOOR = (
    np.array([(-4, -4, 0), (4, -4, 0), (4, 4, 0), (-4, 4, 0)], dtype=np.float64),
    np.array([(0, 1, 2), (0, 2, 3)]),
)


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([(x, y, z) for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])], dtype=np.float64)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return v, np.array([f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))], dtype=np.int64)


def _mesh(*parts: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return np.concatenate([v for v, _ in parts]), np.concatenate(
        [f + o for (_, f), o in zip(parts, offsets, strict=True)]
    )


@pytest.fixture(scope="module")
def scene() -> dict[str, object]:
    """The model's body standing at the origin, a 1.2 × 0.4 × 0.45 m bench whose end is 0.6 m from it, four
    cameras around; the init's frames (two identical instants: the athlete stands still) with and without it."""
    model = load_default()
    standing = prescribed_pose(model)
    body = forward(model, None, standing, np.zeros(3), compute_normals=False)
    lift = np.array([0.0, 0.0, -body.vertices[:, 2].min()])  # feet on the floor
    body = forward(model, None, standing, lift, compute_normals=False)
    bench = _box((0.6, -0.2, 0.0), (1.8, 0.2, 0.45))
    K = kinect_v2_depth()
    cams = camera_ring(4, radius=2.6, height=1.6)
    person = (body.vertices, model.faces.astype(np.int64))

    def frames(*parts: tuple[np.ndarray, np.ndarray]) -> list[TimedFrame]:
        v, f = _mesh(*parts)
        out = []
        for i, T in enumerate(cams):
            d = render_depth_mm(v, f, K, T)
            out += [TimedFrame(f"k{i}", "init", k, 0, d, None, None, t_master_ns=k) for k in range(2)]
        return out

    rigcams = {f"k{i}": (K.pixel_grid_rays(), T, 0.0) for i, T in enumerate(cams)}
    return {
        "model": model, "body": body, "cams": rigcams, "K": K, "T": cams, "person": person, "bench": bench,
        "cluttered": frames(_FLOOR, person, bench), "clean": frames(_FLOOR, person),
    }  # fmt: skip


def test_a_bench_beside_the_athlete_is_background_the_athlete_is_not(scene: dict) -> None:
    body, cams = scene["body"], scene["cams"]
    root = body.joints[0, :2]
    assert static_background(cams, scene["clean"], body.vertices, root) is None, "a clean scene is left whole"
    bg = static_background(cams, scene["cluttered"], body.vertices, root)
    assert bg is not None and bg.n_pixels > 2000, bg
    for i, T in enumerate(scene["T"]):
        sid = f"k{i}"
        # Every background pixel sees the bench (its point within the box), none the body.
        d = next(f.depth_mm for f in scene["cluttered"] if f.sensor_id == sid).reshape(-1)
        idx = bg.pixels[sid]
        rays = cams[sid][0].reshape(-1, 3)[idx] * (d[idx] * 1e-3)[:, None]
        pw = rays @ T[:3, :3].T + T[:3, 3]
        inside = np.all((pw >= [0.59, -0.21, 0.0]) & (pw <= [1.81, 0.21, 0.46]), axis=1)
        assert inside.all(), f"{sid}: {np.count_nonzero(~inside)} background pixels off the bench"


def test_a_limb_the_init_got_wrong_is_not_background(scene: dict) -> None:
    """The init's body with its left arm 60° off: the real arm's points are > 0.15 m from that body, but joined to
    the torso's, so they stay; the bench, apart from the athlete, is still background."""
    model, cams, body = scene["model"], scene["cams"], scene["body"]
    pose = np.array(body.pose, copy=True)
    pose[list(model.joint_names).index("left_shoulder")] += [0.0, 0.0, 1.05]
    wrong = forward(model, None, pose, body.transl, compute_normals=False)
    assert np.linalg.norm(wrong.vertices - body.vertices, axis=1).max() > 0.4
    bg = static_background(cams, scene["cluttered"], wrong.vertices, wrong.joints[0, :2])
    right = static_background(cams, scene["cluttered"], body.vertices, body.joints[0, :2])
    assert bg is not None and right is not None
    for sid in cams:
        assert np.setdiff1d(bg.pixels[sid], right.pixels[sid]).size == 0, f"{sid}: the real arm taken for background"
    assert bg.n_pixels >= 0.95 * right.n_pixels


def test_a_frame_loses_the_bench_only_where_it_is_still_seen(scene: dict) -> None:
    """In a take's frame the athlete has stepped in front of the bench: those pixels are nearer and stay; the
    pixels that still see the bench are blanked; a preview (another shape) is left as it is."""
    model, cams, body = scene["model"], scene["cams"], scene["body"]
    bg = static_background(cams, scene["cluttered"], body.vertices, body.joints[0, :2])
    assert bg is not None
    moved = forward(model, None, body.pose, body.transl + np.array([0.8, 0.0, 0.0]), compute_normals=False)
    v, f = _mesh(_FLOOR, (moved.vertices, scene["person"][1]), scene["bench"])
    kept_body = blanked = 0
    for i, T in enumerate(scene["T"]):
        sid = f"k{i}"
        d = render_depth_mm(v, f, scene["K"], T)
        cut = bg.cut(sid, d)
        gone = (cut == 0) & (d > 0)
        idx = bg.pixels[sid]
        still = np.zeros(d.size, dtype=bool)
        still[idx] = np.abs(d.reshape(-1)[idx].astype(np.int32) - bg.depth_mm[sid]) <= MATCH_MM
        assert np.array_equal(gone.reshape(-1), still), sid
        blanked += int(still.sum())
        kept_body += int(np.count_nonzero(d.reshape(-1)[idx].astype(np.int32) < bg.depth_mm[sid] - MATCH_MM))
        small = d[::4, ::4]
        assert bg.cut(sid, small) is small
    assert blanked > 1000 and kept_body > 200, (blanked, kept_body)
