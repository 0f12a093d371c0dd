"""Subjects unlike the fitting model: an arm posture, a Loop-subdivided mesh, the lunge and tennis serve, and the
bundled ``variations`` scenario simulated end to end (tiny)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from kinemesh_core.body_model import forward, global_transforms, rest_joints, synthetic_smpl_like
from kinemesh_core.evaluation import point_to_mesh_distance
from kinemesh_core.resources import scenario_path
from kinemesh_core.simulation.motion import ArmPosture, make_motion
from kinemesh_core.simulation.scenario import RingLayout, ScenarioError, load_scenario, parse_scenario
from kinemesh_core.simulation.session import SimBody, build_rig, simulate_session
from kinemesh_core.simulation.subject import draw_arm_posture, loop_subdivision, subdivide_model
from kinemesh_core.simulation.truth import read_truth
from kinemesh_core.transforms import rotvec_to_matrix

RATE = 240.0

BASE: dict[str, Any] = {
    "seed": 5,
    "sensors": {"count": 1},
    "subject": {"body_model": "synthetic", "posture": {"shoulder_abduction_deg": [30, 60]}},
    "captures": {"takes": [{"name": "t", "duration_s": 1.0, "motions": ["squat"]}]},
}


@pytest.fixture(scope="module")
def model():
    return synthetic_smpl_like()


def _joints(model, poses, transl):
    G = global_transforms(model.parents, rotvec_to_matrix(poses), rest_joints(model, None))
    return G[..., :3, 3] + transl[:, None, :]


def _angle_deg(a, b):
    cos = np.einsum("...c,...c->...", a, b) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _arm_angles(model, joints, side):
    """Shoulder abduction (upper arm from the vertical) and elbow flexion, degrees, from posed joints."""
    ix = {n: i for i, n in enumerate(model.joint_names)}
    upper = joints[..., ix[f"{side}_elbow"], :] - joints[..., ix[f"{side}_shoulder"], :]
    fore = joints[..., ix[f"{side}_wrist"], :] - joints[..., ix[f"{side}_elbow"], :]
    return _angle_deg(upper, np.array([0.0, 0.0, -1.0])), _angle_deg(upper, fore)


# --------------------------------------------------------------------------------------------- scenario


@pytest.mark.parametrize(
    ("subject", "field", "expect"),
    [
        ({"posture": {"shoulder_abduction_deg": [60, 30]}}, "subject.posture.shoulder_abduction_deg", "low <= high"),
        ({"posture": {"elbow_flexion_deg": [-5, 10]}}, "subject.posture.elbow_flexion_deg", "non-negative"),
        ({"posture": {"shoulder_abduction_deg": [30, 170]}}, "subject.posture.shoulder_abduction_deg", "[0, 120]"),
        ({"posture": {"elbow_flexion_deg": "straight"}}, "subject.posture.elbow_flexion_deg", "a number or"),
        ({"posture": {"elbows": [0, 10]}}, "subject.posture.elbows", "unknown key"),
        ({"posture": [30, 60]}, "subject.posture", "expected a mapping"),
        ({"mesh": "decimated"}, "subject.mesh", "expected one of model, subdivided"),
    ],
)
def test_bad_subject_variations_name_the_path(subject: dict[str, Any], field: str, expect: str) -> None:
    d = copy.deepcopy(BASE)
    d["subject"] = {"body_model": "synthetic", **subject}
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(d)
    assert ei.value.path == field, str(ei.value)
    assert expect in str(ei.value), str(ei.value)


def test_variations_scenario_parses_with_all_of_it() -> None:
    sc = load_scenario("variations")
    assert sc.subject.mesh == "subdivided" and sc.subject.posture is not None
    assert sc.subject.posture.shoulder_abduction_deg == (30.0, 60.0)
    assert sc.subject.posture.elbow_flexion_deg == (0.0, 20.0)
    assert {m.name for t in sc.takes for m in t.motions} == {"lunge", "tennis_serve", "jumping_jacks", "squat"}
    assert all(2.0 <= t.duration_s <= 3.0 for t in sc.takes)
    layout = sc.sensors.layout
    assert layout.radii_m == (2.67, 3.2, 2.4, 2.93)  # type: ignore[union-attr]
    assert parse_scenario(BASE).subject.mesh == "model"
    assert parse_scenario(BASE).subject.posture.elbow_flexion_deg == (0.0, 20.0)  # type: ignore[union-attr]


def test_variations_rig_stands_at_both_ends_of_2_4_to_3_2_m() -> None:
    # The rigs of real studios stand 2.4-3.2 m from the athlete: the variations rig has a camera at each end.
    sc = load_scenario("variations")
    rig = build_rig(sc)
    layout = sc.sensors.layout
    assert isinstance(layout, RingLayout)
    centre = np.asarray(layout.centre_m or sc.marker_grid.centre_world[:2], dtype=np.float64)
    radii = sorted(float(np.linalg.norm(s.T_world_camera[:2, 3] - centre)) for s in rig.sensors)
    np.testing.assert_allclose(radii, [2.4, 2.67, 2.93, 3.2], atol=1e-9)
    heights = [float(s.T_world_camera[2, 3]) for s in rig.sensors]
    assert all(1.9 - 1e-9 <= h <= 2.5 + 1e-9 for h in heights), heights


def test_ring_radii_are_one_per_sensor() -> None:
    d = copy.deepcopy(BASE)
    d.setdefault("sensors", {})["layout"] = {"kind": "ring", "radii_m": [2.4, 3.2]}
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(d)
    assert ei.value.path == "sensors.layout.radii_m", str(ei.value)
    d["sensors"]["layout"] = {"kind": "ring", "radii_m": [2.4, 3.2, 2.6, 2.8], "jitter": {"radius_m": 2.5}}
    d["sensors"]["count"] = 4
    with pytest.raises(ScenarioError, match=r"less than the ring radius 2\.4"):
        parse_scenario(d)


# --------------------------------------------------------------------------------------------- posture


def test_drawn_postures_stay_in_their_ranges_and_differ_per_seed(model) -> None:
    got = []
    for seed in range(12):
        p = draw_arm_posture((30.0, 60.0), (0.0, 20.0), np.random.default_rng(seed))
        poses, transl = make_motion("static_a_pose", posture=p).sample(model, None, np.array([0.0]))
        joints = _joints(model, poses, transl)
        for side in ("left", "right"):
            ab, el = _arm_angles(model, joints, side)
            # Measured from the posed joints, independent of the parametrisation.
            assert 30.0 - 1e-6 <= ab[0] <= 60.0 + 1e-6, (seed, side, ab)
            assert -1e-6 <= el[0] <= 20.0 + 1e-6, (seed, side, el)
            assert abs(ab[0] - p.abduction_deg(side)) < 1e-6 and abs(el[0] - p.elbow_deg(side)) < 1e-4
        got.append(p)
    assert len({p.left_abduction_deg for p in got}) == len(got)
    with pytest.raises(ValueError, match="abduction_deg"):
        draw_arm_posture((50.0, 40.0), (0.0, 20.0), np.random.default_rng(0))


def test_motions_start_from_the_posture_and_return_to_it(model) -> None:
    p = ArmPosture(50.0, 35.0, 5.0, 15.0)
    for name in ("squat", "lunge", "tennis_serve", "jumping_jacks"):
        m = make_motion(name, {"duration_s": 3.0}, posture=p)
        poses, transl = m.sample(model, None, np.array([0.0, 3.0]))
        joints = _joints(model, poses, transl)
        for side in ("left", "right"):
            ab, el = _arm_angles(model, joints, side)
            assert np.allclose(ab, p.abduction_deg(side), atol=0.5), (name, side, ab)
            assert np.allclose(el, p.elbow_deg(side), atol=0.5), (name, side, el)
    # Without a posture the model's own rest arms (the synthetic model: abduction 45°).
    poses, transl = make_motion("static_a_pose").sample(model, None, np.array([0.0]))
    assert abs(_arm_angles(model, _joints(model, poses, transl), "left")[0][0] - 45.0) < 1.0


def test_sim_body_draws_the_posture_from_the_seed() -> None:
    a = SimBody.from_scenario(parse_scenario(BASE))
    b = SimBody.from_scenario(parse_scenario({**BASE, "seed": 6}))
    assert a.posture is not None and b.posture is not None and a.posture != b.posture
    assert a.posture == SimBody.from_scenario(parse_scenario(BASE)).posture
    assert SimBody.from_scenario(parse_scenario({**BASE, "subject": {"body_model": "synthetic"}})).posture is None


# --------------------------------------------------------------------------------------------- mesh density


def test_loop_subdivision_map_is_convex_and_keeps_orientation(model) -> None:
    S, faces = loop_subdivision(model.faces, model.n_vertices)
    E = S.shape[0] - model.n_vertices
    assert faces.shape == (4 * model.faces.shape[0], 3) and E > 0
    assert np.allclose(np.asarray(S.sum(axis=1)).ravel(), 1.0) and S.data.min() >= 0.0
    v = S @ model.v_template
    vol = np.einsum("ij,ij->i", v[faces[:, 0]], np.cross(v[faces[:, 1]], v[faces[:, 2]])).sum() / 6
    v0 = model.v_template
    f0 = model.faces
    vol0 = np.einsum("ij,ij->i", v0[f0[:, 0]], np.cross(v0[f0[:, 1]], v0[f0[:, 2]])).sum() / 6
    assert vol > 0 and 0.8 < vol / vol0 < 1.0  # outward normals; Loop smoothing shrinks a little


def test_subdivided_body_keeps_skeleton_and_stays_near_the_surface(model) -> None:
    dense, _ = subdivide_model(model)
    assert dense.n_vertices > 3 * model.n_vertices
    b = np.zeros(model.n_betas)
    b[0] = 0.5
    pose = np.zeros((model.n_joints, 3))
    pose[model.joint_names.index("left_knee")] = [0.9, 0.0, 0.0]
    pose[model.joint_names.index("right_elbow")] = [0.0, 0.8, 0.0]
    pm, pd = forward(model, b, pose), forward(dense, b, pose)
    assert np.array_equal(pm.joints, pd.joints)
    # No true vertex is a model vertex, yet the surfaces agree within the coarse mesh's curvature.
    d = 1000 * point_to_mesh_distance(pd.vertices, pm.vertices, model.faces)
    assert np.median(d) < 3.0 and d.max() < 20.0, (np.median(d), d.max())
    moved = np.linalg.norm(pd.vertices[: model.n_vertices] - pm.vertices, axis=1)
    assert (moved > 1e-5).mean() > 0.99, (moved > 1e-5).mean()


# --------------------------------------------------------------------------------------------- motions


def _posed(model, name, posture=None):
    m = make_motion(name, posture=posture)
    t = np.arange(0.0, m.duration_s, 1.0 / RATE)
    poses, transl = m.sample(model, None, t)
    return t, poses, transl, _joints(model, poses, transl)


@pytest.mark.parametrize("name", ["lunge", "tennis_serve"])
def test_new_motions_are_smooth(model, name) -> None:
    _, poses, _, joints = _posed(model, name, ArmPosture(40.0, 45.0, 10.0, 5.0))
    # Joint angles: no jump between samples (a 2000 °/s limb moves 8° per 240 Hz sample).
    from kinemesh_core.transforms import quat_distance, rotvec_to_quat_wxyz

    q = rotvec_to_quat_wxyz(poses)
    step = np.degrees(quat_distance(q[1:], q[:-1]))
    assert step.max() < 10.0, f"{name}: a joint turns {step.max():.1f}° in one sample"
    acc = np.linalg.norm(np.diff(joints, 2, axis=0), axis=-1) * RATE**2
    assert acc.max() < 2500.0, f"{name}: {acc.max():.0f} m/s²"


def test_lunge_reaches_a_90_degree_front_knee_with_both_feet_planted(model) -> None:
    t, _, _, joints = _posed(model, "lunge")
    ix = {n: i for i, n in enumerate(model.joint_names)}

    def knee(side):
        return _angle_deg(
            joints[:, ix[f"{side}_knee"]] - joints[:, ix[f"{side}_hip"]],
            joints[:, ix[f"{side}_ankle"]] - joints[:, ix[f"{side}_knee"]],
        )

    front, rear = knee("right"), knee("left")
    assert 80.0 <= front.max() <= 100.0, front.max()
    assert rear.max() > 60.0  # the rear knee drops towards the floor
    # Starts and ends standing: the knees as in the model's rest pose.
    _, _, _, rest = _posed(model, "static_a_pose")
    rest_knee = _angle_deg(
        rest[0, ix["right_knee"]] - rest[0, ix["right_hip"]], rest[0, ix["right_ankle"]] - rest[0, ix["right_knee"]]
    )
    assert abs(front[0] - rest_knee) < 1e-6 and abs(front[-1] - rest_knee) < 1e-6, (front[0], front[-1], rest_knee)
    # The rear ankle never moves; the front ankle steps forward about a leg length and stays put while planted.
    rear_ank = joints[:, ix["left_ankle"], :2]
    assert np.linalg.norm(rear_ank - rear_ank[0], axis=1).max() < 1e-6
    bottom = np.argmax(front)
    step = joints[bottom, ix["right_ankle"], 0] - joints[bottom, ix["left_ankle"], 0]
    assert 0.5 < step < 1.2, step
    planted = (t > t[bottom] - 0.5) & (t < t[bottom] + 0.5)
    assert np.ptp(joints[planted, ix["right_ankle"], 0]) < 0.005


def test_serve_arm_goes_above_the_head_and_the_trunk_rotates(model) -> None:
    _, poses, _, joints = _posed(model, "tennis_serve")
    ix = {n: i for i, n in enumerate(model.joint_names)}
    above = joints[:, ix["right_wrist"], 2] - joints[:, ix["head"], 2]
    assert above.max() > 0.15, above.max()
    contact = int(np.argmax(above))
    ab, el = _arm_angles(model, joints[contact], "right")
    assert ab > 130.0 and el < 40.0, (ab, el)  # a nearly straight arm reaching up at contact
    # Trophy position before contact: the elbow bent ~90° or more with the hand behind the head.
    pre = slice(0, contact)
    _, el_pre = _arm_angles(model, joints[pre], "right")
    assert el_pre.max() > 85.0
    # The shoulder line turns away (sideways) before contact and through towards the target after it.
    sh = joints[:, ix["left_shoulder"], :2] - joints[:, ix["right_shoulder"], :2]
    turn = np.degrees(np.arctan2(sh[:, 1], sh[:, 0]))
    turn = turn - turn[0]
    assert turn[pre].min() < -30.0 and turn[contact:].max() > 25.0, (turn[pre].min(), turn[contact:].max())
    # Pronation turns the hand about the forearm: the wrist carries a rotation in the follow-through.
    assert np.degrees(np.linalg.norm(poses[contact:, ix["right_wrist"]], axis=1)).max() > 40.0


# --------------------------------------------------------------------------------------------- a session


def test_tiny_variations_session_runs_and_truth_is_consistent(tmp_path: Path) -> None:
    import yaml

    d = yaml.safe_load(scenario_path("variations").read_text(encoding="utf-8"))
    d["sensors"]["count"] = 1
    d["sensors"]["layout"]["radii_m"] = d["sensors"]["layout"]["radii_m"][1:2]  # the far end: 3.2 m
    d["sensors"]["color"] = {"scale": 0.1}
    d["subject"]["body_model"] = "synthetic"
    d["subject"].pop("phenotype")
    d["captures"] = {
        "calibration": {"duration_s": 0.1},
        "init": {"duration_s": 0.2},
        "takes": [{"name": "lunge", "duration_s": 0.3, "motions": [{"name": "lunge", "duration_s": 2.0}]}],
    }
    d["truth"] = {"markers": False}
    sc = parse_scenario(d, name="tiny-variations")
    out = tmp_path / "s"
    simulate_session(sc, out, workers=0)
    truth = read_truth(out)
    model = synthetic_smpl_like()
    assert truth.surface_mesh == "subdivided" and truth.posture is not None
    init = truth.capture("init")
    assert init.vertices.shape[1] == truth.faces.max() + 1 > 3 * model.n_vertices
    assert truth.clothing_offsets.shape == (init.vertices.shape[1],)
    # The init truth holds the drawn posture; its joints are the bare model's skeleton at the true pose.
    ab, el = _arm_angles(model, init.joints[0], "left")
    assert abs(ab - truth.posture["left_abduction_deg"]) < 1e-6 and abs(el - truth.posture["left_elbow_deg"]) < 1e-4
    p = forward(model, truth.betas, init.poses[0], init.transl[0])
    assert np.allclose(p.joints, init.joints[0], atol=1e-9)
    # The true (denser, clothed) surface lies on or just outside the model surface of the true pose.
    k = int(np.argmin(np.abs(init.vertex_t_s - init.t_s[0])))
    dd = 1000 * point_to_mesh_distance(init.vertices[k].astype(np.float64), p.vertices, model.faces)
    assert np.median(dd) < 15.0, np.median(dd)
