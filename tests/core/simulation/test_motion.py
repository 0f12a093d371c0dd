"""Motion library: smoothness, grounding, joint limits, flight physics, sports speeds."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.body_model import forward_batch, global_transforms, rest_joints, synthetic_smpl_like
from kinemesh_core.simulation.motion import (
    DEFAULT_POSITION,
    GRAVITY_M_S2,
    MOTIONS,
    blend,
    concatenate,
    hermite,
    make_motion,
    smootherstep,
)
from kinemesh_core.simulation.motion import rig_for as motion_rig
from kinemesh_core.transforms import quat_distance, rotvec_to_matrix, rotvec_to_quat_wxyz

RATE = 480.0


@pytest.fixture(scope="module")
def model():
    return synthetic_smpl_like()


@pytest.fixture(scope="module")
def betas(model):
    b = np.zeros(model.n_betas)
    b[0] = 0.8  # a taller-than-mean subject: grounding must use the shaped feet
    return b


_CACHE: dict[str, tuple] = {}


def _joints(model, betas, poses, transl):
    G = global_transforms(model.parents, rotvec_to_matrix(poses), rest_joints(model, betas))
    return G[..., :3, 3] + transl[:, None, :]


def _run(model, betas, name):
    if name not in _CACHE:
        motion = make_motion(name)
        t = np.arange(0.0, motion.duration_s, 1.0 / RATE)
        poses, transl = motion.sample(model, betas, t)
        joints = _joints(model, betas, poses, transl)
        # Full skinning at 60 Hz (every 8th sample) for the floor checks keeps the tests fast.
        verts, _ = forward_batch(model, betas, poses[::8], transl[::8])
        _CACHE[name] = (motion, t, poses, transl, verts, joints)
    return _CACHE[name]


def test_library_has_the_required_motions():
    required = {
        "squat",
        "countermovement_jump",
        "running_in_place",
        "kick",
        "throw",
        "jumping_jacks",
        "turn_on_spot",
        "static_a_pose",
        "t_pose",
    }
    assert required <= set(MOTIONS), f"missing {required - set(MOTIONS)}"


@pytest.mark.parametrize("name", sorted(MOTIONS))
def test_motion_is_smooth_grounded_and_finite(model, betas, name):
    motion, t, poses, transl, verts, joints = _run(model, betas, name)
    assert np.all(np.isfinite(poses)) and np.all(np.isfinite(transl))
    acc = np.linalg.norm(np.diff(joints, 2, axis=0), axis=-1) * RATE**2
    # Sports motions reach a few hundred m/s² at the foot/hand; a pose jump would give > 10⁴ at 480 Hz.
    assert acc.max() < 2500.0, f"{name}: max joint acceleration {acc.max():.0f} m/s² (bound 2500)"
    # Velocity continuity: no sample-to-sample velocity jump beyond what the acceleration bound allows.
    vel = np.diff(joints, axis=0) * RATE
    assert np.abs(np.diff(vel, axis=0)).max() < 2500.0 / RATE * 1.01
    zmin = verts[..., 2].min(axis=1)
    assert zmin.min() > -0.01, f"{name}: body penetrates the floor by {-zmin.min() * 1000:.1f} mm (bound 10)"
    flights = np.zeros(t.shape, dtype=bool)
    d = motion._drive(motion_rig(model, betas), t) if motion._drive is not None else None
    if d is not None:
        for t0, t1 in d.flights:
            flights |= (t > t0) & (t < t1)
    stance = ~flights[::8]
    assert np.abs(zmin[stance]).max() < 1e-6, (
        f"{name}: lowest point off the floor in stance by {np.abs(zmin[stance]).max()}"
    )


@pytest.mark.parametrize("name", sorted(MOTIONS))
def test_knees_and_elbows_stay_in_anatomical_range(model, betas, name):
    _, _, poses, _, _, joints = _run(model, betas, name)
    rig = motion_rig(model, betas)
    idx = rig.idx
    left = rig.M[:, 0]
    for side in ("left", "right"):
        knee = poses[:, idx[f"{side}_knee"]]
        ang = knee @ left
        assert np.abs(knee - ang[:, None] * left).max() < 1e-9, f"{name}: {side} knee is not a hinge"
        assert ang.min() > -1e-9 and ang.max() < np.radians(150), (
            f"{name}: {side} knee flexion in [{np.degrees(ang.min()):.1f}, {np.degrees(ang.max()):.1f}] deg"
        )
        axis = rig.M @ (rig.arm_corr[side].T @ np.array([-1.0, 0.0, 0.0]))
        elbow = poses[:, idx[f"{side}_elbow"]]
        ea = elbow @ axis
        assert np.abs(elbow - ea[:, None] * axis).max() < 1e-9
        assert ea.min() > -1e-9 and ea.max() < np.radians(150), f"{name}: {side} elbow {np.degrees(ea.max()):.1f}"
        # Geometric check, independent of the parametrisation: thigh/shank angle.
        th = joints[:, idx[f"{side}_knee"]] - joints[:, idx[f"{side}_hip"]]
        sh = joints[:, idx[f"{side}_ankle"]] - joints[:, idx[f"{side}_knee"]]
        cos = np.einsum("tc,tc->t", th, sh) / np.linalg.norm(th, axis=1) / np.linalg.norm(sh, axis=1)
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 155.0


def test_countermovement_jump_flight_obeys_gravity(model, betas):
    motion, t, _, transl, verts, _ = _run(model, betas, "countermovement_jump")
    d = motion._drive(motion_rig(model, betas), t)
    assert len(d.flights) == 1
    t0, t1 = d.flights[0]
    inside = (t > t0 + 0.01) & (t < t1 - 0.01)
    c = np.polyfit(t[inside], transl[inside, 2], 2)
    g = -2.0 * c[0]
    assert abs(g - GRAVITY_M_S2) / GRAVITY_M_S2 < 0.05, f"fitted g = {g:.3f} m/s²"
    # Off the floor during the flight, landing on it.
    assert verts[inside[::8]][..., 2].min() > 0.0
    apex = transl[inside, 2].max() - transl[np.searchsorted(t, t0), 2]
    assert abs(apex - 0.25) < 0.02, f"root rises {apex:.3f} m above take-off (jump_height_m 0.25)"
    # Vertical velocity continuous at take-off and landing (C¹): compare across the event.
    vz = np.diff(transl[:, 2]) * RATE
    for te in (t0, t1):
        i = np.searchsorted(t, te)
        assert abs(vz[i + 1] - vz[i - 2]) < 0.1, (
            f"vertical velocity jumps at {te:.3f}: {vz[i - 2]:.2f} -> {vz[i + 1]:.2f}"
        )
    # Take-off and landing with bent knees.
    rig = motion_rig(model, betas)
    knee = _run(model, betas, "countermovement_jump")[2][:, rig.idx["left_knee"]] @ rig.M[:, 0]
    for te in (t0, t1):
        assert np.degrees(knee[np.searchsorted(t, te)]) > 20.0


def test_kick_reaches_sport_speeds(model, betas):
    _, _, _, _, _, joints = _run(model, betas, "kick")
    j = model.joint_names.index("right_ankle")
    speed = np.linalg.norm(np.diff(joints[:, j], axis=0), axis=-1) * RATE
    # ~30 cm between 30 Hz frames = 9 m/s; instep kicks reach 15-20 m/s at the foot.
    assert 9.0 < speed.max() < 25.0, f"peak ankle speed {speed.max():.1f} m/s"
    moved = np.linalg.norm(joints[16:, j] - joints[:-16, j], axis=-1).max()  # 1/30 s apart
    assert moved > 0.3, f"the foot moves at most {moved:.2f} m between 30 Hz frames"


def test_motion_stands_at_position_facing_heading(model, betas):
    motion = make_motion("static_a_pose", {"heading_deg": 90.0, "position": [2.0, 1.0]})
    poses, transl = motion.sample(model, betas, np.array([0.0, 1.0]))
    joints = _joints(model, betas, poses, transl)
    idx = model.joint_names
    mid = 0.5 * (joints[:, idx.index("left_ankle")] + joints[:, idx.index("right_ankle")])
    assert np.allclose(mid[:, :2], [2.0, 1.0], atol=1e-9)
    # Facing +y: the left hip is towards -x.
    lr = joints[0, idx.index("left_hip")] - joints[0, idx.index("right_hip")]
    assert lr[0] < -0.1 and abs(lr[1]) < 1e-9
    j0 = _joints(model, betas, *make_motion("static_a_pose").sample(model, betas, np.array([0.0])))
    m0 = 0.5 * (j0[0, idx.index("left_ankle")] + j0[0, idx.index("right_ankle")])
    assert np.allclose(m0[:2], DEFAULT_POSITION)
    # Zero local rotations below the root: the model's rest (A-)pose.
    assert np.abs(poses[:, 1:]).max() < 1e-12


def test_unknown_names_and_params_are_reported():
    with pytest.raises(ValueError, match=r"valid:.*squat"):
        make_motion("moonwalk")
    with pytest.raises(ValueError, match=r"no parameter\(s\) \['dept'\]; valid:.*depth"):
        make_motion("squat", {"dept": 0.5})
    with pytest.raises(ValueError, match="duration_s"):
        make_motion("countermovement_jump", {"duration_s": 1.0})
    with pytest.raises(ValueError, match="position"):
        make_motion("squat", {"position": [1.0]})


def test_concatenation_is_continuous(model, betas):
    take = concatenate([make_motion("squat", {"duration_s": 3.0, "repetitions": 1}), make_motion("kick")])
    assert take.duration_s == pytest.approx(6.0)
    t = np.arange(0.0, take.duration_s, 1.0 / RATE)
    joints = _joints(model, betas, *take.sample(model, betas, t))
    acc = np.linalg.norm(np.diff(joints, 2, axis=0), axis=-1) * RATE**2
    assert acc.max() < 2500.0


def test_spline_helpers():
    t = np.linspace(-1, 3, 401)
    y = hermite([0.0, 1.0, 2.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0], t)
    assert y[0] == 0.0 and y[-1] == 0.0 and abs(y[np.argmin(abs(t - 1.0))] - 1.0) < 1e-12
    assert np.abs(np.diff(y)).max() < 0.02
    s = smootherstep(np.array([0.0, 0.5, 1.0]))
    assert np.allclose(s, [0.0, 0.5, 1.0])
    with pytest.raises(ValueError):
        hermite([0.0, 0.0], [0.0, 1.0], [0.0, 0.0], t)


def test_default_model_jump_is_grounded_and_ballistic():
    from kinemesh_core.body_model import load_default

    m = load_default()
    b = m.betas_from_phenotype({"height": 0.8}) if m.phenotype_to_betas is not None else np.zeros(m.n_betas)
    motion = make_motion("countermovement_jump", {"jump_height_m": 0.3})
    t = np.arange(0.0, motion.duration_s, 1.0 / RATE)
    poses, transl = motion.sample(m, b, t)
    joints = _joints(m, b, poses, transl)
    acc = np.linalg.norm(np.diff(joints, 2, axis=0), axis=-1) * RATE**2
    assert acc.max() < 2500.0, f"max joint acceleration {acc.max():.0f} m/s²"
    (t0, t1) = motion._drive(motion_rig(m, b), t).flights[0]
    stand = t < t0 - 0.8
    verts, _ = forward_batch(m, b, poses[stand][::48], transl[stand][::48])
    assert np.abs(verts[..., 2].min(axis=1)).max() < 1e-6, "default model not standing on the floor"
    inside = (t > t0 + 0.01) & (t < t1 - 0.01)
    g = -2.0 * np.polyfit(t[inside], transl[inside, 2], 2)[0]
    assert abs(g - GRAVITY_M_S2) < 0.05 * GRAVITY_M_S2, f"fitted g = {g:.3f}"
    apex = transl[inside, 2].max() - transl[np.searchsorted(t, t0), 2]
    assert abs(apex - 0.3) < 0.02, f"rise {apex:.3f} m for jump_height_m 0.3"


def test_blend_mixes_two_motions(model, betas):
    a = make_motion("static_a_pose")
    b = make_motion("t_pose")
    half = blend(a, b, 0.5)
    t = np.array([1.0])
    pa, _ = a.sample(model, betas, t)
    pb, _ = b.sample(model, betas, t)
    ph, _ = half.sample(model, betas, t)
    k = model.joint_names.index("left_shoulder")
    qa, qb, qh = (rotvec_to_quat_wxyz(p[0, k]) for p in (pa, pb, ph))
    d = float(quat_distance(qa, qb))
    assert d > 0.5 and abs(float(quat_distance(qa, qh)) - d / 2) < 1e-6
