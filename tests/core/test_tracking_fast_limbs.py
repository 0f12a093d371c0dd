"""A limb faster than its fit: the ``reach`` hypothesis and the fold guard of the limb re-fit.

A forearm extending at ~1000°/s outruns a frame-by-frame fit that started from rest (no velocity to predict
with), and its points, smeared by the time-of-flight sub-exposures, are partly missing. The ``reach`` hypothesis
turns the limb at its shoulder toward its unexplained points; the fold guard refuses a refit that folds the
hinge without bringing the limb's points any closer (it only hides or lays its vertices on what is left).
"""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.body_model import BodyModel, forward, synthetic_smpl_like
from kinemesh_core.fitting import BodyState
from kinemesh_core.tracking import Tracker, TrackingOptions
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix


@pytest.fixture(scope="module")
def arm():  # type: ignore[no-untyped-def]
    m = synthetic_smpl_like()
    rest = BodyState(np.zeros((m.n_joints, 3)), np.zeros(3), np.zeros(m.n_betas))
    tr = Tracker(m, rest)
    li = [name for name, _, _ in tr._limbs].index("right arm")
    return m, tr, li


def _posed_arm(m: BodyModel, tr: Tracker, li: int, shoulder_deg: float, elbow_deg: float) -> BodyState:
    """The rest body with the right upper arm turned by ``shoulder_deg`` about the model's x axis (forward/back
    swing) and the elbow at ``elbow_deg`` of anatomical flexion."""
    geo = tr._limb_geometry[li]
    assert geo.hinge is not None
    pose = np.zeros((m.n_joints, 3))
    pose[geo.proximal] = matrix_to_rotvec(rotvec_to_matrix(np.array([np.radians(shoulder_deg), 0.0, 0.0])))
    pose[geo.hinge] = geo.hinge_at(np.radians(elbow_deg))
    return BodyState(pose, np.zeros(3), np.zeros(m.n_betas))


def _distal_centroid(m: BodyModel, tr: Tracker, li: int, s: BodyState) -> np.ndarray:
    distal = np.isin(tr._part, tr._limbs[li][1][1:])
    return forward(m, s.betas, s.pose, s.transl, compute_normals=False).vertices[distal].mean(axis=0)


def test_the_reach_hypothesis_turns_a_lagging_arm_toward_its_points(arm) -> None:  # type: ignore[no-untyped-def]
    m, tr, li = arm
    truth = _posed_arm(m, tr, li, shoulder_deg=-60.0, elbow_deg=45.0)  # the arm swung up and extending
    fitted = _posed_arm(m, tr, li, shoulder_deg=0.0, elbow_deg=100.0)  # the fit still where it started
    mask = tr._limbs[li][2]
    points = forward(m, None, truth.pose, truth.transl).vertices[mask]
    hyps = dict(tr._limb_postures(li, fitted, [fitted], points))
    assert {"reach", "reach 45 deg"} <= set(hyps), sorted(hyps)
    c_true = _distal_centroid(m, tr, li, truth)
    before = float(np.linalg.norm(_distal_centroid(m, tr, li, fitted) - c_true))
    after = float(np.linalg.norm(_distal_centroid(m, tr, li, hyps["reach 45 deg"]) - c_true))
    assert before > 0.1, f"this test can fail: the lagging forearm is only {1000 * before:.0f} mm off"
    assert after < 0.3 * before, f"reach 45 deg: forearm centroid {1000 * after:.0f} mm off (was {1000 * before:.0f})"
    # The other hypotheses keep the shoulder: none brings the forearm as close.
    others = [k for k in hyps if not k.startswith("reach")]
    closest = min(float(np.linalg.norm(_distal_centroid(m, tr, li, hyps[k]) - c_true)) for k in others)
    assert after < closest, f"reach {1000 * after:.0f} mm, best other hypothesis {1000 * closest:.0f} mm"
    # No unexplained points (the fit is where the points are): no reach hypothesis.
    on_fit = forward(m, None, fitted.pose, fitted.transl).vertices[mask]
    assert not [k for k, _ in tr._limb_postures(li, fitted, [fitted], on_fit) if k.startswith("reach")]


def test_a_fold_that_explains_no_more_of_the_points_is_refused(arm) -> None:  # type: ignore[no-untyped-def]
    m, tr, li = arm
    straight = _posed_arm(m, tr, li, shoulder_deg=-30.0, elbow_deg=5.0)
    folded = _posed_arm(m, tr, li, shoulder_deg=-30.0, elbow_deg=70.0)
    part = tr._part
    names = m.joint_names
    upper = part == names.index("right_shoulder")
    distal = np.isin(part, [names.index(j) for j in ("right_elbow", "right_wrist", "right_hand")])
    v_true = forward(m, None, straight.pose, straight.transl).vertices
    # A smeared forearm: only the upper arm's points are in the frame. Folding the straight (right) fit
    # explains them no better.
    assert tr._unsupported_fold(li, straight, folded, v_true[upper])
    # The forearm's points are there and the fit lags folded: unfolding brings them back onto the body.
    pts = v_true[upper | distal]
    assert not tr._unsupported_fold(li, folded, straight, pts)
    # A hinge turned by less than limb_fold_deg is not a fold; without the guard nothing is refused.
    slightly = _posed_arm(m, tr, li, shoulder_deg=-30.0, elbow_deg=20.0)
    assert not tr._unsupported_fold(li, straight, slightly, v_true[upper])
    off = Tracker(m, straight, options=TrackingOptions(limb_fold_deg=None))
    assert not off._unsupported_fold(li, straight, folded, v_true[upper])


def test_the_fold_options_are_checked() -> None:
    with pytest.raises(ValueError, match="limb_fold_deg"):
        TrackingOptions(limb_fold_deg=0.0)
    with pytest.raises(ValueError, match="limb_fold_points_ratio"):
        TrackingOptions(limb_fold_points_ratio=1.5)
