"""Static initialization from rendered depth (prescribed pose, no detector) and the take result format."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.body_model import KnownShape, forward, synthetic_smpl_like
from kinemesh_core.detection import Keypoints2D, PrescribedPoseDetector, ProjectedJointsDetector
from kinemesh_core.initialization import (
    InitOptions,
    heading_from_keypoints,
    initialize,
    prescribed_pose,
    standing_pelvis_height,
    transl_for_pelvis,
)
from kinemesh_core.observations import DepthProjector, Observation
from kinemesh_core.results import TakeResult, read_result, write_result
from tests._fitting_fixtures import (
    SHIRT_AND_SHORTS,
    camera_ring,
    exterior_vertices,
    kinect,
    part_layer,
    render_depth_mm,
    subdivided,
)


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    return subdivided(synthetic_smpl_like(), 2)


def test_prescribed_pose_faces_plus_x() -> None:
    m = synthetic_smpl_like()
    j = forward(m, None, prescribed_pose(m, 0.0)).joints
    left = j[m.joint_names.index("left_hip")] - j[m.joint_names.index("right_hip")]
    fwd = np.cross(left, [0.0, 0.0, 1.0])
    assert fwd[0] > 0.9 * np.linalg.norm(fwd), f"facing {fwd}"
    assert j[m.joint_names.index("head")][2] > j[0][2] + 0.3, "head is not above the pelvis"


@pytest.mark.slow
def test_initialization_finds_the_body_shape_and_heading(model) -> None:  # type: ignore[no-untyped-def]
    m = model
    betas = np.zeros(m.n_betas)
    betas[:2] = [0.8, -0.5]
    pose = prescribed_pose(m, 0.15)  # the subject stands roughly as asked
    h = standing_pelvis_height(m, betas)
    tr = transl_for_pelvis(m, betas, pose, np.array([0.3, -0.2, h]))
    truth = forward(m, betas, pose, tr)
    K = kinect()
    frames = [[DepthProjector(K, T)(render_depth_mm(truth.vertices, m.faces, K, T)) for T in camera_ring(4)]]
    res = initialize(m, frames, options=InitOptions(n_headings=4, shape_rounds=1), candidates=exterior_vertices(m)[::2])
    assert res.ok, res.reason
    got = forward(m, res.state.betas, res.state.pose, res.state.transl)
    mpjpe = 1000 * np.linalg.norm(got.joints - truth.joints, axis=1).mean()
    v_err = 1000 * np.linalg.norm(got.vertices - truth.vertices, axis=1).mean()
    assert abs(np.angle(np.exp(1j * (res.heading_rad - 0.15)))) < 0.15, f"heading {res.heading_rad:.2f} rad, true 0.15"
    assert mpjpe < 15.0 and v_err < 15.0, f"init MPJPE {mpjpe:.1f} mm, vertex error {v_err:.1f} mm"
    assert (res.deformation.W > 0).mean() > 0.3, "no first deformation estimate"
    # The sanity check: the chosen hypothesis explains the measured points (data→model side).
    assert res.coverage is not None and not res.poor, res.reason
    assert res.coverage.unexplained_fraction < 0.01, (
        f"{res.coverage.unexplained_fraction:.3f} of the points unexplained"
    )
    assert len(res.attempts) >= 2, res.attempts
    # The first hypothesis stands unless another is clearly better (InitOptions.hypothesis_margin_m).
    margin = InitOptions().hypothesis_margin_m
    assert res.coverage.mean_distance_m <= min(d for _, d in res.attempts) + margin + 1e-12, res.attempts


def test_too_few_points_is_a_typed_failure() -> None:
    m = synthetic_smpl_like()
    res = initialize(m, [[]])
    assert not res.ok and "too few measured points" in res.reason


def test_detectors_and_keypoint_heading() -> None:
    m = synthetic_smpl_like()
    assert PrescribedPoseDetector().detect(np.zeros((4, 4, 3), np.uint8)) is None
    j = forward(m, None, prescribed_pose(m, 1.0)).joints
    pts = {n: j[m.joint_names.index(n)] for n in ("left_hip", "right_hip", "left_shoulder", "right_shoulder")}
    hk = heading_from_keypoints(pts)
    assert hk is not None and abs(hk[0] - 1.0) < 0.05, hk
    from kinemesh_core.camera import kinect_v2_color

    T = camera_ring(1)[0]
    det = ProjectedJointsDetector(j, m.joint_names, {"c": (kinect_v2_color(), T)}, noise_px=0.0)
    kp = det.detect(np.zeros((2, 2, 3), np.uint8), "c")
    assert isinstance(kp, Keypoints2D) and np.all(kp.confidence == 1.0)


def test_result_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    T, J, K, V = 5, 24, 7, 100
    rng = np.random.default_rng(0)
    r = TakeResult(
        take="take-001", body_model_id="m", joint_names=tuple(f"j{i}" for i in range(J)), rate_hz=60.0,
        t_master_ns=np.arange(T, dtype=np.int64) * 16_666_667, poses=rng.standard_normal((T, J, 3)),
        transl=rng.standard_normal((T, 3)), joints=rng.standard_normal((T, J, 3)), nearest_fit=np.arange(T),
        gap_s=np.zeros(T), betas=np.zeros(10), offsets=np.zeros(V), fit_t_master_ns=np.arange(K, dtype=np.int64),
        fit_sensor=np.array(["a"] * K), fit_status=np.array(["ok"] * K), fit_rms_mm=np.ones(K),
        fit_inlier_fraction=np.ones(K), fit_poses=np.zeros((K, J, 3)), fit_transl=np.zeros((K, 3)),
        summary={"frames_fitted": K},
    )  # fmt: skip
    write_result(tmp_path, r)
    back = read_result(tmp_path, "take-001")
    assert np.array_equal(back.poses, r.poses) and back.joint_names == r.joint_names and back.summary == r.summary
    with pytest.raises(ValueError, match="kinemesh process"):
        read_result(tmp_path, "other")


def _standing_athlete(m):  # type: ignore[no-untyped-def]
    """Betas, pose and posed body of an athlete standing roughly as asked (heading 0.15 rad) off the origin."""
    betas = np.zeros(m.n_betas)
    betas[:2] = [0.8, -0.5]
    pose = prescribed_pose(m, 0.15)
    tr = transl_for_pelvis(m, betas, pose, np.array([0.3, -0.2, standing_pelvis_height(m, betas)]))
    return betas, pose, forward(m, betas, pose, tr)


def _init_capture(m, offsets: np.ndarray) -> list[list[Observation]]:  # type: ignore[no-untyped-def]
    """One instant of four ring cameras seeing :func:`_standing_athlete` dressed in ``offsets`` (V,) metres."""
    truth = _standing_athlete(m)[2]
    dressed = truth.vertices + offsets[:, None] * truth.normals
    K = kinect()
    return [[DepthProjector(K, T)(render_depth_mm(dressed, m.faces, K, T)) for T in camera_ring(4)]]


@pytest.mark.slow
def test_posture_prior_keeps_the_spine_straight_under_a_jacket(model) -> None:  # type: ignore[no-untyped-def]
    # 30 mm of clothing on the front of the torso: the free shape + pose fit bends the spine into it; the
    # "stand straight" prior of InitOptions.posture_sigma_rad keeps the spine near the rest pose.
    m = model
    betas, pose, _ = _standing_athlete(m)
    rest = forward(m, betas, np.zeros_like(pose), np.zeros(3))
    jacket = np.where((rest.vertices[:, 2] > 0.02) & (rest.vertices[:, 1] > rest.joints[0, 1]), 0.03, 0.0)
    frames = _init_capture(m, jacket)
    spine = [m.joint_names.index(n) for n in ("spine1", "spine2", "spine3", "neck")]
    bend = {}
    for sigma in (None, 0.02):
        opt = InitOptions(n_headings=4, shape_rounds=1, posture_sigma_rad=sigma)
        res = initialize(m, frames, options=opt, candidates=exterior_vertices(m)[::2])
        assert res.ok, res.reason
        bend[sigma] = float(np.degrees(np.linalg.norm(res.state.pose[spine], axis=1)).max())
    assert bend[0.02] < 0.6 * bend[None], (
        f"largest spine/neck rotation: {bend[0.02]:.1f} deg with the prior, {bend[None]:.1f} without"
    )
    with pytest.raises(ValueError, match="posture_sigma_rad"):
        InitOptions(posture_sigma_rad=-1.0)


@pytest.mark.slow
def test_the_clothing_layer_keeps_shape_and_posture_out_of_the_clothes(model) -> None:  # type: ignore[no-untyped-def]
    # A shirt and shorts (one thickness per body part): fitted bare, the shape and posture absorb them; with the
    # clothing layer (the default) the joints stay nearer the athlete's and the layer is the clothes. (On this
    # synthetic body the bare fit is off by 2.9 mm; on the default model's clothed sessions the bare fit tilted
    # the pelvis by 7° — docs/tracking.md.)
    from kinemesh_core.fitting import clothing_offsets

    m = model
    betas, _, truth = _standing_athlete(m)
    c_true = part_layer(m, SHIRT_AND_SHORTS)
    frames = _init_capture(m, clothing_offsets(m, c_true))
    out = {}
    for label, sd in (("layer", InitOptions().clothing_sigma_data_m), ("bare", None)):
        opt = InitOptions(n_headings=4, shape_rounds=1, clothing_sigma_data_m=sd)
        res = initialize(m, frames, options=opt, candidates=exterior_vertices(m)[::2])
        assert res.ok, res.reason
        got = forward(m, res.state.betas, res.state.pose, res.state.transl)
        out[label] = (
            float(1000 * np.linalg.norm(got.joints - truth.joints, axis=1).mean()),
            float(np.linalg.norm(res.state.betas[:4] - betas[:4])),
            res.clothing,
        )
    (mp_l, db_l, c_l), (mp_b, db_b, c_b) = out["layer"], out["bare"]
    msg = f"MPJPE {mp_l:.1f} mm with the layer, {mp_b:.1f} bare; betas off by {db_l:.2f} / {db_b:.2f}"
    assert c_b is None and c_l is not None
    assert mp_l < 3.0 and mp_l < 0.75 * mp_b, msg
    worn = c_true > 0
    assert 1000 * c_l[worn].mean() > 5.0, f"layer on the garments {np.round(1000 * c_l[worn], 1)} mm"
    assert 1000 * c_l[~worn].max() < 3.0, f"layer on bare skin {np.round(1000 * c_l[~worn], 1)} mm"
    with pytest.raises(ValueError, match="clothing_sigma_data_m"):
        InitOptions(clothing_sigma_data_m=0.0)


@pytest.mark.slow
def test_the_dress_draws_the_folds_that_the_layer_cannot(model) -> None:  # type: ignore[no-untyped-def]
    # A loose shirt with folds and shorts, as the simulator dresses its athletes: the layer has one thickness per
    # body part, the dress (InitResult.dress: the init's deformations smoothed over the mesh, in [0, 5 cm] and at
    # most twice the layer + 3 mm) follows the folds: the measured points lie nearer the dressed body.
    from scipy.spatial import cKDTree

    from kinemesh_core.fitting import clothing_offsets
    from kinemesh_core.simulation.subject import ClothingSpec
    from kinemesh_core.simulation.subject import clothing_offsets as garments

    m = model
    betas, _, _ = _standing_athlete(m)
    frames = _init_capture(m, garments(m, betas, ClothingSpec(shirt=0.014, shorts=0.012), seed=3))
    res = initialize(m, frames, options=InitOptions(n_headings=4, shape_rounds=1), candidates=exterior_vertices(m)[::2])
    assert res.ok and res.dress is not None and res.clothing is not None, res.reason
    layer = clothing_offsets(m, res.clothing)
    assert res.dress.shape == (m.n_vertices,) and res.dress.min() >= 0.0
    assert np.all(res.dress <= np.minimum(0.05, 2 * layer + 0.003) + 1e-12)
    body = forward(m, res.state.betas, res.state.pose, res.state.transl)

    points = np.concatenate([o.points_world for o in frames[0]])

    def point_to_model_mm(offsets: np.ndarray) -> float:
        # Median point-to-plane distance at the nearest vertex (a point-to-vertex distance is mostly the mesh's
        # vertex spacing; a mean would be the few points of a wrongly placed hand).
        v = body.vertices + offsets[:, None] * body.normals
        i = cKDTree(v).query(points)[1]
        return 1000 * float(np.median(np.abs(np.sum((points - v[i]) * body.normals[i], axis=1))))

    dress_mm, layer_mm = point_to_model_mm(res.dress), point_to_model_mm(layer)
    assert dress_mm < 0.8 * layer_mm, f"points off the dressed body by {dress_mm:.2f} mm, {layer_mm:.2f} with the layer"
    with pytest.raises(ValueError, match="dress_max_m"):
        InitOptions(dress_max_m=0.0)
    with pytest.raises(ValueError, match="dress_margin_m"):
        InitOptions(dress_margin_m=-0.001)


# ---------------------------------------------------------------- a known shape seeds the next session

# One shape + pose hypothesis (no one-sided, no prescribed-limbs retry): the shape fits are the coarse root + shape
# rounds and one fine round, so the iteration counts compare like with like.
_LEAN = InitOptions(
    n_headings=4, shape_rounds=1, one_sided_shape_fit=None, always_prescribed_limbs=False, max_unexplained_fraction=1.0
)


def _counted_init(m, frames, monkeypatch, known=None):  # type: ignore[no-untyped-def]
    """``initialize`` with the Gauss-Newton iterations of its shape fits counted -> (result, shape iterations)."""
    import kinemesh_core.initialization as ini

    counts: list[int] = []
    real_fit = ini.fit

    def counting_fit(*a, **k):  # type: ignore[no-untyped-def]
        r = real_fit(*a, **k)
        if k["options"].fit_shape:
            counts.append(r.iterations)
        return r

    monkeypatch.setattr(ini, "fit", counting_fit)
    res = initialize(m, frames, options=_LEAN, candidates=exterior_vertices(m)[::2], known_shape=known)
    monkeypatch.undo()
    return res, sum(counts)


_ATHLETE = np.array([0.8, -0.5, 0.4, 0, 0, 0, 0, 0, 0, 0], dtype=np.float64)  # synthetic_smpl_like()'s 10 betas


def _session_capture(m, betas, heading, xy):  # type: ignore[no-untyped-def]
    pose = prescribed_pose(m, heading)
    tr = transl_for_pelvis(m, betas, pose, np.array([*xy, standing_pelvis_height(m, betas)]))
    truth = forward(m, betas, pose, tr)
    K = kinect()
    return truth, [[DepthProjector(K, T)(render_depth_mm(truth.vertices, m.faces, K, T)) for T in camera_ring(4)]]


@pytest.fixture(scope="module")
def two_sessions():  # type: ignore[no-untyped-def]
    """One athlete in two sessions: the first's init (cold) is the shape the profile keeps; the second's capture
    (standing elsewhere, facing another way) with its cold init."""
    mp = pytest.MonkeyPatch()
    m = synthetic_smpl_like()
    betas = _ATHLETE
    _, frames1 = _session_capture(m, betas, 0.15, (0.3, -0.2))
    first, _ = _counted_init(m, frames1, mp)
    assert first.ok and first.model_id == m.identity, first.reason
    truth2, frames2 = _session_capture(m, betas, 0.05, (-0.2, 0.3))
    cold, cold_iters = _counted_init(m, frames2, mp)
    assert cold.ok and cold.shape_seed == "", cold.reason
    return m, KnownShape(first.state.betas, first.model_id), truth2, frames2, cold, cold_iters


def _errors_mm(m, res, truth, betas) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """(MPJPE, mean rest-shape vertex error) of an init against the athlete's truth, mm."""
    got = forward(m, res.state.betas, res.state.pose, res.state.transl)
    rest_err = np.linalg.norm(forward(m, res.state.betas).vertices - forward(m, betas).vertices, axis=1).mean()
    return float(1000 * np.linalg.norm(got.joints - truth.joints, axis=1).mean()), float(1000 * rest_err)


@pytest.mark.slow
def test_the_stored_shape_seeds_the_next_sessions_init(two_sessions, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    m, stored, truth2, frames2, cold, cold_iters = two_sessions
    seeded, seeded_iters = _counted_init(m, frames2, monkeypatch, known=stored)
    assert seeded.ok and seeded.shape_seed == "known shape", (seeded.reason, seeded.shape_seed)
    assert seeded.model_id == m.identity
    (j_cold, s_cold), (j_seeded, s_seeded) = (_errors_mm(m, r, truth2, _ATHLETE) for r in (cold, seeded))
    msg = (
        f"shape-fit iterations {seeded_iters} seeded, {cold_iters} cold; MPJPE {j_seeded:.1f} / {j_cold:.1f} mm, "
        f"rest-shape error {s_seeded:.1f} / {s_cold:.1f} mm"
    )
    # One coarse root + shape round instead of two (measured: 16 iterations against 21), no less accurate.
    assert seeded_iters <= 0.8 * cold_iters, msg
    assert j_seeded < j_cold + 1.0 and s_seeded < s_cold + 1.0, msg


@pytest.mark.slow
def test_a_shape_of_another_model_is_not_used(two_sessions, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from kinemesh_core.body_model import ModelId, load_default

    m, stored, _, frames2, cold, cold_iters = two_sessions
    foreign = KnownShape(stored.betas, load_default().identity)  # same numbers, another model's
    res, iters = _counted_init(m, frames2, monkeypatch, known=foreign)
    assert res.ok and "not used" in res.shape_seed and "kinemesh-default" in res.shape_seed, res.shape_seed
    assert iters == cold_iters and np.array_equal(res.state.betas, cold.state.betas), "the foreign shape was used"
    unversioned = initialize(m, [[]], known_shape=KnownShape(stored.betas, ModelId(m.name)))
    assert "no model version" in unversioned.shape_seed and not np.any(unversioned.state.betas)


def test_result_files_carry_the_model_version_and_old_ones_still_load(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    from kinemesh_core.body_model import ModelId

    m = synthetic_smpl_like()
    T, J, K = 3, m.n_joints, 2
    r = TakeResult(
        take="t", body_model_id=m.name, body_model_version=m.identity.version, joint_names=m.joint_names,
        rate_hz=60.0, t_master_ns=np.arange(T, dtype=np.int64), poses=np.zeros((T, J, 3)), transl=np.zeros((T, 3)),
        joints=np.zeros((T, J, 3)), nearest_fit=np.zeros(T, dtype=np.int64), gap_s=np.zeros(T),
        betas=np.zeros(m.n_betas), offsets=np.zeros(m.n_vertices), fit_t_master_ns=np.arange(K, dtype=np.int64),
        fit_sensor=np.array(["a"] * K), fit_status=np.array(["ok"] * K), fit_rms_mm=np.ones(K),
        fit_inlier_fraction=np.ones(K), fit_poses=np.zeros((K, J, 3)), fit_transl=np.zeros((K, 3)),
    )  # fmt: skip
    d = write_result(tmp_path, r)
    back = read_result(tmp_path, "t")
    assert back.model_id == m.identity and back.model_id.same_model(m.identity)
    header = json.loads((d / "result.json").read_text())
    del header["body_model_version"]  # a result written before model versions
    (d / "result.json").write_text(json.dumps(header))
    old = read_result(tmp_path, "t")
    assert old.model_id == ModelId(m.name, "") and not old.model_id.same_model(m.identity)


def test_threaded_hypotheses_give_the_serial_result() -> None:
    # The headings, arm and shape + pose hypotheses fitted on two threads: the same body, bit for bit.
    m = synthetic_smpl_like()
    betas = np.zeros(m.n_betas)
    betas[0] = 0.5
    pose = prescribed_pose(m, 0.2)
    truth = forward(m, betas, pose, transl_for_pelvis(m, betas, pose, np.array([0.1, 0.2, 0.9])))
    K = kinect()
    frames = [[DepthProjector(K, T)(render_depth_mm(truth.vertices, m.faces, K, T)) for T in camera_ring(3)]]
    runs = []
    for workers in (1, 2):
        opt = InitOptions(n_headings=4, shape_rounds=1, root_shape_rounds=1, workers=workers)
        runs.append(initialize(m, frames, options=opt, candidates=exterior_vertices(m)[::3]))
    serial, threaded = runs
    assert serial.ok and threaded.ok, (serial.reason, threaded.reason)
    assert serial.hypotheses == threaded.hypotheses and serial.attempts == threaded.attempts
    assert serial.arms == threaded.arms
    for a, b in ((serial.state.pose, threaded.state.pose), (serial.state.betas, threaded.state.betas)):
        assert np.array_equal(a, b), f"threaded differs by up to {np.abs(a - b).max():.2e}"
