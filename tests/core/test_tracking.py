"""Tracking asynchronous frames: follows a synthetic motion, survives a sensor dropping out, detects a lost track."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.body_model import forward, synthetic_smpl_like
from kinemesh_core.fitting import BodyState, default_joint_limits
from kinemesh_core.observations import DepthProjector, Observation
from kinemesh_core.resampling import resample_poses
from kinemesh_core.tracking import Tracker, TrackingOptions
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix
from tests._fitting_fixtures import (
    camera_ring,
    exterior_vertices,
    kinect,
    part_layer,
    render_depth_mm,
    standing_root,
    standing_transl,
    subdivided,
)


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    return subdivided(synthetic_smpl_like(), 2)


def _motion(m, t: float) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    pose = np.zeros((m.n_joints, 3))
    pose[0] = standing_root(0.3 + 0.8 * t)  # turning at 0.8 rad/s
    names = m.joint_names
    pose[names.index("left_knee"), 0] = 0.6 + 0.5 * np.sin(4.0 * t)
    pose[names.index("right_hip"), 0] = -0.4 * np.sin(4.0 * t)
    pose[names.index("left_shoulder"), 2] = 0.6 * np.sin(3.0 * t)
    pose[names.index("right_elbow"), 1] = 0.8 + 0.4 * np.sin(5.0 * t)
    return pose, standing_transl(m, 0.2 * t, 0.0)


def _frames(m, duration: float, drop_after: float | None, radius: float = 2.6):  # type: ignore[no-untyped-def]
    K = kinect()
    cams = camera_ring(4, radius=radius)
    rng = np.random.default_rng(0)
    phases = rng.uniform(0, 1 / 30, 4)
    out: list[Observation] = []
    for c, T in enumerate(cams):
        proj = DepthProjector(K, T, sensor_id=f"cam{c}")
        for t in np.arange(phases[c], duration, 1 / 30):
            if drop_after is not None and c == 3 and t > drop_after:
                break
            pose, tr = _motion(m, t)
            depth = render_depth_mm(forward(m, None, pose, tr).vertices, m.faces, K, T)
            out.append(proj(depth, round(t * 1e9)))
    return sorted(out, key=lambda o: o.t_master_ns)


def _error_mm(m, f) -> float:  # type: ignore[no-untyped-def]
    """MPJPE (mm) of a tracked frame against :func:`_motion` at its time."""
    pose, transl = _motion(m, f.t_master_ns * 1e-9)
    got = forward(m, None, f.state.pose, f.state.transl).joints
    return float(1000 * np.linalg.norm(got - forward(m, None, pose, transl).joints, axis=1).mean())


@pytest.mark.slow
def test_tracks_a_motion_and_survives_a_sensor_dropping_out(model) -> None:  # type: ignore[no-untyped-def]
    m = model
    frames = _frames(m, 0.5, drop_after=0.25)
    assert sum(f.sensor_id == "cam3" for f in frames) < 9
    p0, t0 = _motion(m, 0.0)
    tr = Tracker(m, BodyState(p0, t0, np.zeros(m.n_betas)), candidates=exterior_vertices(m)[::3])
    errs = []
    for o in frames:
        f = tr.integrate(o)
        errs.append(_error_mm(m, f))
        assert f.status in ("ok", "poor"), f"frame at {o.t_master_ns} ns: {f.status} ({f.reason})"
    errs_a = np.array(errs)
    late = errs_a[len(errs_a) // 2 :]
    assert errs_a.mean() < 12.0 and late.max() < 25.0, (
        f"MPJPE mean {errs_a.mean():.1f} mm, max after drop {late.max():.1f}"
    )
    assert not tr.lost


@pytest.mark.slow
@pytest.mark.parametrize("radius", [2.4, 3.2])
def test_tracks_at_both_ends_of_the_rig_range(model, radius: float) -> None:  # type: ignore[no-untyped-def]
    # The rigs a user brings stand 2.4-3.2 m from the athlete (the variations scenario draws that range): the
    # near rig sees the body large and partly out of the frame's top, the far one sparse.
    m = model
    frames = _frames(m, 0.3, drop_after=None, radius=radius)
    p0, t0 = _motion(m, 0.0)
    tr = Tracker(m, BodyState(p0, t0, np.zeros(m.n_betas)), candidates=exterior_vertices(m)[::3])
    errs = np.array([_error_mm(m, tr.integrate(o)) for o in frames])
    assert errs.mean() < 12.0 and errs.max() < 25.0, (
        f"{radius} m: MPJPE mean {errs.mean():.1f} mm, max {errs.max():.1f}"
    )
    assert not tr.lost


def test_a_lost_track_is_detected(model) -> None:  # type: ignore[no-untyped-def]
    m = model
    frames = _frames(m, 0.15, drop_after=None)
    p0, t0 = _motion(m, 0.0)
    opt = TrackingOptions(lost_after=3)
    tr = Tracker(m, BodyState(p0, t0, np.zeros(m.n_betas)), options=opt, candidates=exterior_vertices(m)[::3])
    assert tr.t_last_ns is None
    statuses = [tr.integrate(o).status for o in frames[:6]]
    assert all(s == "ok" for s in statuses), statuses
    # A late frame (older than the last one integrated) is fitted but moves neither the clock nor the state.
    state_before = tr.state
    late = tr.integrate(frames[2])
    assert late.status == "ok" and tr.state is state_before, late.status
    assert tr.t_last_ns == frames[5].t_master_ns
    # The subject leaves: every sensor now sees a small unrelated object 2 m away.
    rng = np.random.default_rng(1)
    blob = rng.normal([2.5, 2.0, 1.0], 0.05, (400, 3))
    t_last = frames[5].t_master_ns
    out = []
    for i in range(6):
        o = Observation(
            blob, np.zeros_like(blob), np.array([0.0, 4.0, 1.5]), t_last + (i + 1) * 8_000_000, f"cam{i % 4}"
        )
        out.append(tr.integrate(o).status)
    assert "lost" in out, f"statuses after the subject left: {out}"
    assert out[:2] == ["poor", "poor"], out
    assert tr.lost


def test_resampled_tracking_output_is_60_hz(model) -> None:  # type: ignore[no-untyped-def]
    m = synthetic_smpl_like()
    t = np.sort(np.random.default_rng(2).uniform(0, 0.5, 60))
    poses = np.stack([_motion(m, x)[0] for x in t])
    transl = np.stack([_motion(m, x)[1] for x in t])
    seq = resample_poses((t * 1e9).astype(np.int64), poses, transl, rate_hz=60.0)
    rate = 1e9 / np.diff(seq.t_master_ns).mean()
    assert abs(rate - 60.0) < 0.01, f"output rate {rate:.3f} Hz"


def _dressed_frames(m, offsets: np.ndarray) -> list[Observation]:  # type: ignore[no-untyped-def]
    """0.1 s of :func:`_motion` at 120 Hz round four cameras, the body dressed in ``offsets`` (V,) metres."""
    K = kinect()
    cams = camera_ring(4)
    frames = []
    for i, t in enumerate(np.arange(0.0, 0.1, 1 / 120)):
        pose, tr = _motion(m, float(t))
        body = forward(m, None, pose, tr)
        dressed = body.vertices + offsets[:, None] * body.normals
        T = cams[i % 4]
        frames.append(
            DepthProjector(K, T, sensor_id=f"cam{i % 4}")(render_depth_mm(dressed, m.faces, K, T), round(t * 1e9))
        )
    return frames


def test_dressed_tracking_fits_the_clothes_with_the_offsets(model) -> None:  # type: ignore[no-untyped-def]
    # A 25 mm 'jacket' on the front only, known from the init (as a deformation state): fitted bare, the body
    # leans into it; with ``fit_offsets_max_m`` the data term explains it and the joints stay right.
    from kinemesh_core.deformation import DeformationState

    m = model
    rest = forward(m, None, np.zeros((m.n_joints, 3)), np.zeros(3))
    jacket = np.where(rest.vertices[:, 2] > 0.02, 0.025, 0.0)
    frames = _dressed_frames(m, jacket)
    init = DeformationState(jacket.copy(), np.ones(m.n_vertices), jacket**2)
    p0, t0 = _motion(m, 0.0)

    def run(max_m: float | None) -> float:
        opt = TrackingOptions(fit_offsets_max_m=max_m, update_deformations=False)
        tr = Tracker(m, BodyState(p0, t0, np.zeros(m.n_betas)), options=opt, deformation=init,
                     candidates=exterior_vertices(m)[::3])  # fmt: skip
        errs = [_error_mm(m, tr.integrate(o)) for o in frames]
        return float(np.mean(errs[len(errs) // 2 :]))

    bare, dressed = run(None), run(0.03)
    assert dressed < 5.0 and bare > 2.0 * dressed, f"MPJPE dressed {dressed:.1f} mm, bare {bare:.1f} mm"
    with pytest.raises(ValueError, match="fit_offsets_max_m"):
        TrackingOptions(fit_offsets_max_m=0.0)


def test_the_init_clothing_layer_dresses_every_tracked_fit(model) -> None:  # type: ignore[no-untyped-def]
    # A shirt and shorts as the initialization finds them (one thickness per body part, FitOptions.fit_clothing):
    # the tracker fits the dressed body, and a body tracked bare sinks the pelvis and trunk into the clothes.
    from kinemesh_core.fitting import clothing_offsets

    m = model
    c = part_layer(m, {"pelvis": 25, "spine1": 20, "spine2": 12, "spine3": 8, "left_hip": 18, "right_hip": 5})
    frames = _dressed_frames(m, clothing_offsets(m, c))
    p0, t0 = _motion(m, 0.0)

    def run(clothing: np.ndarray | None) -> float:
        tr = Tracker(m, BodyState(p0, t0, np.zeros(m.n_betas)), options=TrackingOptions(update_deformations=False),
                     candidates=exterior_vertices(m)[::3], clothing=clothing)  # fmt: skip
        errs = [_error_mm(m, tr.integrate(o)) for o in frames]
        return float(np.mean(errs[len(errs) // 2 :]))

    bare, dressed = run(None), run(c)
    assert dressed < 5.0 and bare > 3.0 * dressed, f"MPJPE dressed {dressed:.1f} mm, bare {bare:.1f} mm"


def test_a_dress_that_draws_the_folds_tracks_better_than_one_thickness_per_part(model) -> None:  # type: ignore[no-untyped-def]
    # A loose shirt with folds and shorts, as the simulator dresses its athletes. The best layer (one thickness per
    # body part, least squares through the skinning weights) cannot draw the folds; the dress (V,) can, and the
    # tracker wears it in every fit (Tracker(dress=...), InitResult.dress).
    from kinemesh_core.simulation.subject import ClothingSpec
    from kinemesh_core.simulation.subject import clothing_offsets as garments

    m = model
    folds = garments(m, None, ClothingSpec(shirt=0.02, shorts=0.015), seed=5)
    layer = np.clip(np.linalg.lstsq(m.weights, folds, rcond=None)[0], 0.0, None)
    frames = _dressed_frames(m, folds)
    p0, t0 = _motion(m, 0.0)

    def run(**dressed: np.ndarray) -> float:
        tr = Tracker(m, BodyState(p0, t0, np.zeros(m.n_betas)), options=TrackingOptions(update_deformations=False),
                     candidates=exterior_vertices(m)[::3], **dressed)  # fmt: skip
        errs = [_error_mm(m, tr.integrate(o)) for o in frames]
        return float(np.mean(errs[len(errs) // 2 :]))

    per_part, dress = run(clothing=layer), run(dress=folds)
    assert dress < 0.7 * per_part, f"MPJPE with the dress {dress:.1f} mm, with the per-part layer {per_part:.1f} mm"
    start = BodyState(p0, t0, np.zeros(m.n_betas))
    with pytest.raises(ValueError, match="not both"):
        Tracker(m, start, clothing=layer, dress=folds)
    with pytest.raises(ValueError, match="dress must be"):
        Tracker(m, start, dress=folds[:-1])


def test_the_limb_check_unfolds_a_forearm_folded_onto_the_upper_arm(model) -> None:  # type: ignore[no-untyped-def]
    # A forearm folded onto the upper arm matches the upper arm's points: residual and inliers look fine, only
    # the real forearm's points are left unexplained. The limb check fits that arm again from the anchor.
    m = model
    frames = _dressed_frames(m, np.zeros(m.n_vertices))
    p0, t0 = _motion(m, 0.0)
    elbow, wrist = m.joint_names.index("right_elbow"), m.joint_names.index("right_wrist")
    # 140° of anatomical flexion (kinemesh_core.angles: R_rel = C_parentᵀ R C = Rx(a)..., flexion −a on the right).
    _, Cp, Ck, _ = next(c for c in default_joint_limits(m).carrying if c[0] == elbow)
    folded = p0.copy()
    folded[elbow] = matrix_to_rotvec(Cp @ rotvec_to_matrix(np.array([-np.radians(140.0), 0.0, 0.0])) @ Ck.T)

    def run(check: float | None) -> tuple[float, int]:
        # The frame-level check alone (the limb health check, tests/core/test_tracking_limbs.py, fixes it too).
        opt = TrackingOptions(update_deformations=False, limb_check_unexplained=check, limb_flag_points=None)
        tr = Tracker(m, BodyState(folded, t0, np.zeros(m.n_betas)), options=opt,
                     candidates=exterior_vertices(m)[::3], anchor=BodyState(p0, t0, np.zeros(m.n_betas)))  # fmt: skip
        for o in frames:
            f = tr.integrate(o)
        pose, transl = _motion(m, f.t_master_ns * 1e-9)
        got = forward(m, None, f.state.pose, f.state.transl).joints[wrist]
        return float(1000 * np.linalg.norm(got - forward(m, None, pose, transl).joints[wrist])), tr.n_limb_refits

    (err_on, n_on), (err_off, n_off) = run(TrackingOptions().limb_check_unexplained), run(None)
    assert err_on < 20.0 and err_off > 80.0, f"wrist error {err_on:.0f} mm with the check, {err_off:.0f} mm without"
    assert n_on >= 1 and n_off == 0
    with pytest.raises(ValueError, match="limb_check_unexplained"):
        TrackingOptions(limb_check_unexplained=1.5)
    with pytest.raises(ValueError, match="limb_seed_s"):
        TrackingOptions(limb_seed_s=())
    with pytest.raises(ValueError, match="limb_accept_inlier_drop"):
        TrackingOptions(limb_accept_inlier_drop=-0.1)


def test_deformation_updates_beside_the_tracking_are_the_same_updates(model) -> None:  # type: ignore[no-untyped-def]
    # ``deformation_submit``: the updates run on another thread, in order, and the fits do not wait for them; the
    # states and the deformation are the serial ones bit for bit. A tracker that fits the running deformations
    # (``fit_offsets_max_m``) cannot defer them and applies each at once.
    import threading
    from concurrent.futures import ThreadPoolExecutor

    frames = _frames(model, 0.2, None)
    start = BodyState(*_motion(model, 0.0), np.zeros(model.n_betas))
    serial = Tracker(model, start)
    calls = {"beside": 0, "dressed": 0}
    threads: set[str] = set()
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="deformation-test") as pool:

        def submitter(key: str):  # type: ignore[no-untyped-def]
            def submit(fn):  # type: ignore[no-untyped-def]
                calls[key] += 1

                def run() -> None:
                    threads.add(threading.current_thread().name)
                    fn()

                return pool.submit(run)

            return submit

        beside = Tracker(model, start, deformation_submit=submitter("beside"))
        dressed = Tracker(model, start, options=TrackingOptions(fit_offsets_max_m=0.03),
                          deformation_submit=submitter("dressed"))  # fmt: skip
        for o in frames:
            a, b = serial.integrate(o), beside.integrate(o)
            assert np.array_equal(a.state.pose, b.state.pose) and np.array_equal(a.state.transl, b.state.transl)
            dressed.integrate(o)
        for name in ("S", "W", "Q"):
            assert np.array_equal(getattr(serial.deformation, name), getattr(beside.deformation, name))
    assert np.any(serial.deformation.W > 0)
    assert calls["beside"] >= len(frames) // 2 - 1 and calls["dressed"] == 0, calls
    assert threads and all(n.startswith("deformation-test") for n in threads), threads
