"""Holding the limbs during a take: the limb health check and its hypotheses, the upper arm's twist.

A take that starts with one forearm folded, or the upper arm twisted about its long axis, fits well by its
residuals (the wrong forearm lies on the upper arm's points, the twisted upper arm is round): the limb health
check finds the limb's points unexplained and fits it again from its hypotheses.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kinemesh_core.angles import joint_angles
from kinemesh_core.body_model import BodyModel, forward, load_default, synthetic_smpl_like
from kinemesh_core.fitting import BodyState, FitResult, fast_point_to_plane_jacobian
from kinemesh_core.observations import DepthProjector, Observation
from kinemesh_core.tracking import LIMB_HYPOTHESES, LIMBS, TrackedFrame, Tracker, TrackingOptions
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix
from tests._fitting_fixtures import camera_ring, kinect, render_depth_mm

T0_S, DURATION_S = 0.3, 0.3  # a third of a second of jumping jacks, arms rising: 4 sensors, ~36 frames
#: Frames within which a wrong limb start is fitted again (the first frame flags it, the next confirms it).
RECOVER_WITHIN = 4


@pytest.fixture(scope="module")
def take():  # type: ignore[no-untyped-def]
    from kinemesh_core.simulation import make_motion

    m = load_default()
    b = np.zeros(m.n_betas)
    motion = make_motion("jumping_jacks")
    p0, tr0 = (a[0] for a in motion.sample(m, b, np.array([T0_S])))
    pelvis = forward(m, b, p0, tr0).joints[0]
    cams = camera_ring(4, centre=np.array([pelvis[0], pelvis[1], 0.0]))
    K = kinect()
    phases = np.random.default_rng(0).uniform(0, 1 / 30, 4)
    frames: list[Observation] = []
    truth: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for c, T in enumerate(cams):
        proj = DepthProjector(K, T, sensor_id=f"cam{c}")
        ts = np.arange(T0_S + phases[c], T0_S + DURATION_S, 1 / 30)
        poses, transl = motion.sample(m, b, ts)
        for t, p, tr in zip(ts, poses, transl, strict=True):
            ns = round(t * 1e9)
            frames.append(proj(render_depth_mm(forward(m, b, p, tr).vertices, m.faces, K, T), ns))
            truth[ns] = (p, tr)
    frames.sort(key=lambda o: o.t_master_ns)
    return m, BodyState(p0, tr0, b), frames, truth


def _elbow_r(m: BodyModel, pose: np.ndarray) -> float:
    return float(np.degrees(joint_angles(m, None, pose).column("elbow_r_flexion")[0]))


def _run(m, start: BodyState, frames, truth, options: TrackingOptions, n: int | None = None):  # type: ignore[no-untyped-def]
    """Track; per frame the right elbow's flexion error (degrees) and the right arm's vertex error (mm)."""
    tr = Tracker(m, start, options=options)
    arm = np.isin(np.argmax(m.weights, axis=1), [m.joint_names.index(j) for j in LIMBS["right arm"]])
    out: list[tuple[TrackedFrame, float, float]] = []
    for o in frames[:n]:
        f = tr.integrate(o)
        p, t = truth[o.t_master_ns]
        v_fit = forward(m, start.betas, f.state.pose, f.state.transl).vertices[arm]
        v_true = forward(m, start.betas, p, t).vertices[arm]
        out.append(
            (
                f,
                abs(_elbow_r(m, f.state.pose) - _elbow_r(m, p)),
                1000 * float(np.linalg.norm(v_fit - v_true, axis=1).mean()),
            )
        )
    return out, tr


def _wrong_start(m: BodyModel, good: BodyState, kind: str) -> BodyState:
    tr = Tracker(m, good)
    geo = tr._limb_geometry[[name for name, _, _ in tr._limbs].index("right arm")]
    pose = good.pose.copy()
    if kind == "fold":  # the forearm folded 85 degrees past the truth's flexion
        assert geo.hinge is not None
        pose[geo.hinge] = geo.hinge_at(np.radians(_elbow_r(m, good.pose) + 85.0))
    else:  # the upper arm twisted 120 degrees about its long axis
        assert geo.twist_axis is not None
        R = rotvec_to_matrix(pose[geo.proximal])
        pose[geo.proximal] = matrix_to_rotvec(R @ rotvec_to_matrix(np.radians(120.0) * geo.twist_axis))
    return good.with_(pose=pose)


# The generic hypotheses alone (no mirrored other arm, which a symmetric motion would make too easy).
GENERIC = TrackingOptions(limb_hypotheses=("seeds", "anchor", "straight", "bent", "twist"))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["fold", "twist"])
def test_a_wrong_arm_start_is_flagged_and_fitted_again(take, kind: str) -> None:  # type: ignore[no-untyped-def]
    m, good, frames, truth = take
    wrong = _wrong_start(m, good, kind)
    first, _ = _run(m, wrong, frames, truth, GENERIC, n=1)
    assert first[0][2] > 100.0, f"this test can fail: the {kind} start is {first[0][2]:.0f} mm off at the arm"
    assert first[0][0].status == "ok" and "right arm" in first[0][0].limbs_flagged, first[0][0]
    out, tr = _run(m, wrong, frames, truth, GENERIC)
    refit = next((i for i, (f, _, _) in enumerate(out) if f.limb_refit == "right arm"), None)
    assert refit is not None and refit < RECOVER_WITHIN, f"{kind}: refit at frame {refit}"
    after = out[refit:]
    worst_el, worst_arm = max(e for _, e, _ in after), max(a for _, _, a in after)
    assert worst_el <= 5.0 and worst_arm <= 20.0, (
        f"{kind}: after the refit at frame {refit}, elbow flexion error up to {worst_el:.1f} deg, right arm "
        f"{worst_arm:.1f} mm"
    )
    assert tr.n_limb_refits == 1 and all(f.status == "ok" for f, _, _ in out)
    # Without the check the wrong start stays (folded) or takes many frames to unwind (twisted).
    off, _ = _run(m, wrong, frames, truth, TrackingOptions(limb_flag_points=None, limb_check_unexplained=None),
                  n=2 * RECOVER_WITHIN)  # fmt: skip
    assert max(a for _, _, a in off[RECOVER_WITHIN:]) > 50.0, f"without the check: {[round(a) for _, _, a in off]}"


@pytest.mark.slow
def test_a_limb_off_in_every_other_view_is_fitted_again(take, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # The sensors take turns: a limb that one view shows off and the next cannot tell (its health unflagged
    # there) must still be fitted again. Flags that had to come in a row never did (serve: a forearm 70° past
    # its stop for 0.1 s, flagged by one sensor of four).
    m, good, frames, truth = take
    wrong = _wrong_start(m, good, "fold")
    health = Tracker._health

    def every_other(self, obs, prepared, state):  # type: ignore[no-untyped-def]
        h = health(self, obs, prepared, state)
        if obs.sensor_id in ("cam1", "cam3"):  # these views cannot tell
            h = dataclasses.replace(h, flagged=np.zeros_like(h.flagged))
        return h

    monkeypatch.setattr(Tracker, "_health", every_other)
    n = 3 * RECOVER_WITHIN
    out, _ = _run(m, wrong, frames, truth, GENERIC, n=n)
    refit = next((i for i, (f, _, _) in enumerate(out) if f.limb_refit == "right arm"), None)
    assert refit is not None and refit < 2 * RECOVER_WITHIN, f"refit at frame {refit}"
    assert max(e for _, e, _ in out[refit:]) <= 5.0
    # Counted in a row (a window of 2), the alternating flags never call the hypotheses.
    in_a_row = dataclasses.replace(GENERIC, limb_flag_window=2, limb_check_unexplained=None)
    off, _ = _run(m, wrong, frames, truth, in_a_row, n=n)
    assert all(f.limb_refit is None for f, _, _ in off), [f.limb_refit for f, _, _ in off]


@pytest.mark.slow
def test_the_check_does_not_fire_on_a_normal_take(take) -> None:  # type: ignore[no-untyped-def]
    m, good, frames, truth = take
    out, tr = _run(m, good, frames, truth, TrackingOptions())
    flagged = sum(bool(f.limbs_flagged) for f, _, _ in out)
    assert flagged <= 1 and tr.n_limb_refits == 0, f"{flagged} of {len(out)} frames flagged, {tr.n_limb_refits} refits"
    assert max(e for _, e, _ in out) < 3.0 and max(a for _, _, a in out) < 15.0


def test_forearm_and_hand_residuals_drive_the_upper_arm_twist() -> None:
    # The twist about the upper arm's long axis barely moves the upper arm's round surface; with the elbow bent
    # it swings the forearm and the hand. The analytic Jacobian of their point-to-plane residuals along the
    # shoulder's twist direction matches central differences and dwarfs the upper arm's own.
    m = synthetic_smpl_like()
    tr = Tracker(m, BodyState(np.zeros((m.n_joints, 3)), np.zeros(3), np.zeros(m.n_betas)))
    li = [name for name, _, _ in tr._limbs].index("right arm")
    geo = tr._limb_geometry[li]
    assert geo.hinge is not None and geo.twist_axis is not None
    pose = np.zeros((m.n_joints, 3))
    pose[geo.proximal] = [0.1, 0.2, -0.3]
    pose[geo.hinge] = geo.hinge_at(np.radians(60.0))
    posed = forward(m, None, pose, np.zeros(3))
    part = np.argmax(m.weights, axis=1)
    names = m.joint_names
    distal = np.flatnonzero(np.isin(part, [names.index(j) for j in ("right_elbow", "right_wrist", "right_hand")]))
    upper = np.flatnonzero(part == names.index("right_shoulder"))
    ids = np.concatenate([distal, upper])
    normals = posed.normals[ids]
    Jt = fast_point_to_plane_jacobian(m, posed, ids, normals)[:, 3 + 3 * geo.proximal : 6 + 3 * geo.proximal]
    analytic = Jt @ geo.twist_axis  # the increment R_k <- R_k exp(eps u) is the twist about the rest bone axis
    eps = 1e-6
    R = rotvec_to_matrix(pose[geo.proximal])

    def residual(e: float) -> np.ndarray:
        p = pose.copy()
        p[geo.proximal] = matrix_to_rotvec(R @ rotvec_to_matrix(e * geo.twist_axis))
        return np.einsum("ij,ij->i", normals, forward(m, None, p, np.zeros(3)).vertices[ids])

    numeric = (residual(eps) - residual(-eps)) / (2 * eps)
    np.testing.assert_allclose(analytic, numeric, atol=1e-6)
    n = distal.shape[0]
    d_rms, u_rms = float(np.sqrt(np.mean(analytic[:n] ** 2))), float(np.sqrt(np.mean(analytic[n:] ** 2)))
    assert d_rms > 0.1 and d_rms > 3 * u_rms, (
        f"twist sensitivity: forearm+hand {d_rms:.3f} m/rad, upper arm {u_rms:.3f}"
    )


def test_the_limb_options_are_checked() -> None:
    assert set(TrackingOptions().limb_hypotheses) <= set(LIMB_HYPOTHESES)
    live = TrackingOptions.live()
    assert live.limb_flag_points is not None and live.limb_fits == 2 and live.limb_check_unexplained is None
    with pytest.raises(ValueError, match="lost_window"):
        TrackingOptions(lost_after=5, lost_window=4)
    with pytest.raises(ValueError, match="limb_refit_max_unexplained"):
        TrackingOptions(limb_refit_max_unexplained=0.0)
    with pytest.raises(ValueError, match="limb_hypotheses"):
        TrackingOptions(limb_hypotheses=("elbow sideways",))
    with pytest.raises(ValueError, match="limb_flag_points"):
        TrackingOptions(limb_flag_points=0)
    with pytest.raises(ValueError, match="limb_flag_window"):
        TrackingOptions(limb_flag_frames=3, limb_flag_window=2)
    with pytest.raises(ValueError, match="limb_energy_accept_ratio"):
        TrackingOptions(limb_energy_accept_ratio=1.5)


def _both_folded(m: BodyModel, good: BodyState) -> BodyState:
    """``good`` with both forearms folded 85° past the truth's flexion."""
    tr = Tracker(m, good)
    pose = good.pose.copy()
    for side, column in (("right arm", "elbow_r_flexion"), ("left arm", "elbow_l_flexion")):
        geo = tr._limb_geometry[[name for name, _, _ in tr._limbs].index(side)]
        assert geo.hinge is not None
        flexion = float(np.degrees(joint_angles(m, None, good.pose).column(column)[0]))
        pose[geo.hinge] = geo.hinge_at(np.radians(flexion + 85.0))
    return good.with_(pose=pose)


def _elbow_errors(m: BodyModel, pose: np.ndarray, truth: np.ndarray) -> list[float]:
    a, b = joint_angles(m, None, pose), joint_angles(m, None, truth)
    return [abs(float(np.degrees(a.column(c)[0] - b.column(c)[0]))) for c in ("elbow_l_flexion", "elbow_r_flexion")]


@pytest.mark.slow
def test_both_arms_off_on_one_frame_are_both_fitted_again_on_it(take) -> None:  # type: ignore[no-untyped-def]
    # A jump's arm swing at a low frame rate leaves both arms off their points on one frame, and more than
    # ``lost_unexplained_fraction`` of the frame unexplained (both forearms here: 11 %). Both are fitted again
    # on that frame, one after the other; a frame that had to be below the lost fraction waited a frame,
    # "poor", and a limb chosen alone left the other for the next frames.
    m, good, frames, truth = take
    wrong = _both_folded(m, good)
    at_once = dataclasses.replace(GENERIC, limb_flag_frames=1)
    tr = Tracker(m, wrong, options=at_once)
    f = tr.integrate(frames[0])
    assert f.status == "ok" and f.limb_refit == "left arm, right arm", (f.status, f.reason)
    assert max(_elbow_errors(m, f.state.pose, truth[frames[0].t_master_ns][0])) <= 5.0
    old = Tracker(m, wrong, options=dataclasses.replace(at_once, limb_refit_max_unexplained=0.08))
    f = old.integrate(frames[0])
    assert f.status == "poor" and f.unexplained_fraction > 0.08 and f.limb_refit is None, (f.status, f.reason)
    assert min(_elbow_errors(m, f.state.pose, truth[frames[0].t_master_ns][0])) > 50.0


class _Scripted(Tracker):
    """A tracker whose fits are poor or not as scripted, and whose re-initialization only records the loss."""

    script: list[bool]
    n_lost_declared: int
    lost_at: list[int]

    def _is_poor(self, res: FitResult, unexplained: float) -> bool:
        return self.script[self._n_integrated + self.n_lost_declared]

    def _try_reinit(self, obs: Observation) -> TrackedFrame:
        self.lost_at.append(self._n_integrated + self.n_lost_declared)
        self.n_lost_declared += 1
        self.lost = False
        return TrackedFrame(int(obs.t_master_ns), obs.sensor_id, self.state, "lost", 0.0, 0.0, 0, 0, "")


def test_a_track_poor_on_every_other_frame_is_lost_with_a_window() -> None:
    # One sensor of four sees a limb stuck off its points after a jump: its fit is poor, the others' are not,
    # and "5 poor in a row" never comes. With ``lost_window`` the track is declared lost (and re-initialized)
    # when ``lost_after`` of the last ``lost_window`` fits were poor.
    m = load_default()
    start = BodyState(np.zeros((m.n_joints, 3)), np.array([0.0, 0.0, 0.95]), np.zeros(m.n_betas))
    K, T = kinect(), camera_ring(1)[0]
    depth = render_depth_mm(forward(m, start.betas, start.pose, start.transl).vertices, m.faces, K, T)
    obs = DepthProjector(K, T, sensor_id="cam0")(depth, 0)

    def lost_at(options: TrackingOptions, script: list[bool]) -> list[int]:
        tr = _Scripted(m, start, options=options)
        tr.script, tr.n_lost_declared, tr.lost_at = script, 0, []
        for k in range(len(script)):
            tr.integrate(dataclasses.replace(obs, t_master_ns=(k + 1) * 8_000_000))
        return tr.lost_at

    alternating = [k % 2 == 1 for k in range(12)]
    assert lost_at(TrackingOptions(lost_after=4, limb_flag_points=None), alternating) == []
    windowed = TrackingOptions(lost_after=4, lost_window=8, limb_flag_points=None)
    assert lost_at(windowed, alternating) == [7]  # the 4th poor fit of the last 8; the window starts again after
    assert lost_at(windowed, [False, True, True, True, True, False]) == [4]  # in a row counts as before


def test_the_points_of_an_arm_left_far_behind_are_given_to_it_within_its_reach(take) -> None:  # type: ignore[no-untyped-def]
    """An arm swung 150° away from its points (farther than 0.2 m from every limb): with ``limb_reach_points`` its
    points are the right arm's (flagged, and the ``reach`` hypotheses aim at them); without, they are no limb's."""
    from kinemesh_core.fitting import prepare_observations

    m, _, frames, truth = take
    obs = frames[5]  # a view of the right arm
    pose, transl = truth[int(obs.t_master_ns)]
    wrong = pose.copy()
    sh = m.joint_names.index("right_shoulder")
    wrong[sh] = matrix_to_rotvec(rotvec_to_matrix(pose[sh]) @ rotvec_to_matrix(np.array([0.0, 0.0, np.radians(150)])))
    state = BodyState(wrong, transl, np.zeros(m.n_betas))
    prepared = prepare_observations([obs])
    arm = list(LIMBS).index("right arm")
    counts, legs = {}, {}
    for on in (False, True):
        tr = Tracker(m, state, options=dataclasses.replace(GENERIC, limb_reach_points=on))
        h = tr._health(obs, prepared, state)
        counts[on] = h.points[arm].shape[0]
        legs[on] = [h.points[list(LIMBS).index(leg)].shape[0] for leg in ("left leg", "right leg")]
        if on:
            assert h.flagged[arm], h.flagged
            true_arm = forward(m, np.zeros(m.n_betas), pose, transl).joints[m.joint_names.index("right_wrist")]
            # The points given to the arm lie around the true forearm, not the swung one.
            assert float(np.linalg.norm(h.points[arm].mean(axis=0) - true_arm)) < 0.35
    assert counts[True] >= counts[False] + 15, counts
    assert legs[True] == legs[False], legs  # only the arms reach
