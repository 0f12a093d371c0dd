"""Robustness of initialization and tracking: the data→model coverage exposes arms folded onto the torso.

A model→data fit with the arms folded onto the torso looks fine by its own residuals (every model vertex finds a
point); the measured points of the real arms are what the model leaves unexplained.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from kinemesh_core.body_model import forward, synthetic_smpl_like
from kinemesh_core.fitting import BodyState, coverage
from kinemesh_core.initialization import InitOptions, prescribed_pose, standing_pelvis_height, transl_for_pelvis
from kinemesh_core.observations import DepthProjector
from kinemesh_core.tracking import Tracker, TrackingOptions
from tests._fitting_fixtures import camera_ring, exterior_vertices, kinect, render_depth_mm, subdivided


@pytest.fixture(scope="module")
def scene():  # type: ignore[no-untyped-def]
    m = subdivided(synthetic_smpl_like(), 2)
    b = np.zeros(m.n_betas)
    pose = prescribed_pose(m, 0.0)
    tr = transl_for_pelvis(m, b, pose, np.array([0.0, 0.0, standing_pelvis_height(m, b)]))
    truth = forward(m, b, pose, tr)
    K = kinect()
    obs = [
        replace(DepthProjector(K, T)(render_depth_mm(truth.vertices, m.faces, K, T)), sensor_id=f"cam{i}")
        for i, T in enumerate(camera_ring(4))
    ]
    folded = pose.copy()
    n = m.joint_names
    folded[n.index("left_shoulder"), 2] = -1.2  # both arms across the front of the torso
    folded[n.index("right_shoulder"), 2] = 1.2
    return m, BodyState(pose, tr, b), BodyState(folded, tr, b), truth, obs


def test_coverage_rejects_a_folded_arms_init(scene) -> None:  # type: ignore[no-untyped-def]
    m, good, folded, _, obs = scene
    limit = InitOptions().max_unexplained_fraction
    c_good = coverage(m, obs, good, threshold_m=InitOptions().coverage_threshold_m)
    c_bad = coverage(m, obs, folded, threshold_m=InitOptions().coverage_threshold_m)
    assert c_good.n_points > 1000, c_good
    assert c_good.unexplained_fraction < 0.25 * limit, f"true pose leaves {c_good.unexplained_fraction:.3f} unexplained"
    assert c_bad.unexplained_fraction > 2 * limit, (
        f"folded arms leave only {c_bad.unexplained_fraction:.3f} unexplained"
    )
    assert c_bad.mean_distance_m > c_good.mean_distance_m + 0.005, (c_good, c_bad)


def test_coverage_validates_its_inputs(scene) -> None:  # type: ignore[no-untyped-def]
    m, good, _, _, obs = scene
    with pytest.raises(ValueError, match="threshold_m"):
        coverage(m, obs, good, threshold_m=0.0)
    assert coverage(m, [], good).n_points == 0


def test_tracker_flags_a_wrong_pose_that_its_residuals_accept_and_recovers(scene) -> None:  # type: ignore[no-untyped-def]
    m, _, folded, truth, obs = scene
    opt = TrackingOptions(lost_after=2)
    tr = Tracker(m, folded, options=opt, candidates=exterior_vertices(m)[::3])
    frames = []
    for k in range(2):
        for i, o in enumerate(obs):
            frames.append(tr.integrate(replace(o, t_master_ns=(4 * k + i) * 8_000_000)))
    first = frames[0]
    # The old criteria alone (rms, inlier fraction) would have accepted the folded arms.
    assert first.rms_residual_m < opt.lost_rms_m and first.inlier_fraction > opt.lost_inlier_fraction, first
    assert first.unexplained_fraction > opt.lost_unexplained_fraction, first
    assert first.status == "poor", first.status
    assert any(f.status == "reinit" for f in frames), [f.status for f in frames]
    assert frames[-1].status == "ok" and frames[-1].unexplained_fraction < 0.02, frames[-1]
    got = forward(m, tr.state.betas, tr.state.pose, tr.state.transl).joints
    mpjpe = 1000 * np.linalg.norm(got - truth.joints, axis=1).mean()
    assert mpjpe < 25.0, f"MPJPE after re-initialization {mpjpe:.1f} mm"


def test_moved_pelvis_follows_the_points_not_their_centre(scene) -> None:  # type: ignore[no-untyped-def]
    from kinemesh_core.tracking import _moved_pelvis

    m, good, _, truth, obs = scene
    pts = np.concatenate([o.points_world for o in obs])
    pelvis = truth.joints[0]
    centre_off = float(np.linalg.norm(np.median(pts[:, :2], axis=0) - pelvis[:2]))
    stay = _moved_pelvis(truth.vertices, pelvis, pts)
    assert np.linalg.norm(stay - pelvis) < 0.01, f"a body where its points are stays: moved {stay - pelvis}"
    shift = np.array([0.3, -0.2, 0.0])
    moved = _moved_pelvis(truth.vertices, pelvis, pts + shift)
    assert np.linalg.norm(moved - pelvis - shift) < 0.03, f"follows a 36 cm move within 3 cm: {moved - pelvis}"
    assert moved[2] == pelvis[2], "the height is kept"
    assert np.array_equal(_moved_pelvis(truth.vertices, pelvis, pts[:10]), pelvis), "too few points: no move"
    # With the arms in front, the points' centre is off the pelvis; the nearest-vertex offset is not fooled.
    arms = m.joint_names
    pose = good.pose.copy()
    pose[arms.index("left_shoulder"), 2] = pose[arms.index("right_shoulder"), 2] = 0.0
    pose[arms.index("left_shoulder"), 1] = -1.4  # both arms forward
    pose[arms.index("right_shoulder"), 1] = 1.4
    fwd = forward(m, good.betas, pose, good.transl)
    centre_fwd = float(np.linalg.norm(np.median(fwd.vertices[:, :2], axis=0) - fwd.joints[0, :2]))
    stay2 = _moved_pelvis(fwd.vertices, fwd.joints[0], fwd.vertices[::3])
    assert np.linalg.norm(stay2 - fwd.joints[0]) < 0.005, stay2 - fwd.joints[0]
    assert centre_fwd > 0.005 or centre_off > 0.005, "this test can fail: the centre differs from the pelvis"


@pytest.mark.slow
def test_a_track_that_began_wrong_comes_back_through_its_anchor(scene) -> None:  # type: ignore[no-untyped-def]
    from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix

    m, good, _, truth, obs = scene
    # Started facing 100 degrees off and 25 cm away: "last" and "prescribed" keep that heading.
    wrong_pose = good.pose.copy()
    wrong_pose[0] = matrix_to_rotvec(rotvec_to_matrix(np.array([0.0, 0.0, 1.75])) @ rotvec_to_matrix(good.pose[0]))
    wrong = BodyState(wrong_pose, good.transl + np.array([0.25, 0.0, 0.0]), good.betas)

    def run(postures: tuple[str, ...]) -> tuple[list[str], float]:
        opt = TrackingOptions(lost_after=2, reinit_every=1, reinit_headings=(0.0,), reinit_postures=postures)
        tr = Tracker(m, wrong, options=opt, candidates=exterior_vertices(m)[::3], anchor=good)
        st = [tr.integrate(replace(o, t_master_ns=(4 * k + i) * 8_000_000)).status
              for k in range(3) for i, o in enumerate(obs)]  # fmt: skip
        got = forward(m, tr.state.betas, tr.state.pose, tr.state.transl).joints
        return st, float(1000 * np.linalg.norm(got - truth.joints, axis=1).mean())

    st_anchor, e_anchor = run(("last", "anchor"))
    assert "reinit" in st_anchor and st_anchor[-1] == "ok", st_anchor
    assert e_anchor < 25.0, f"MPJPE after coming back through the anchor {e_anchor:.1f} mm"
    st_last, e_last = run(("last", "prescribed"))
    assert e_last > 3 * e_anchor, f"this test can fail: without the anchor {e_last:.1f} mm ({st_last})"
    with pytest.raises(ValueError, match="reinit_postures"):
        TrackingOptions(reinit_postures=("last", "standing"))
    with pytest.raises(ValueError, match="reinit_postures"):
        TrackingOptions(reinit_postures=())
