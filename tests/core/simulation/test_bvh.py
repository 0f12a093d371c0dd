"""BVH parsing and retargeting onto the body model."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.body_model import global_transforms, rest_joints, synthetic_smpl_like
from kinemesh_core.simulation.bvh import (
    BvhError,
    BvhMotion,
    BvhSkeleton,
    default_joint_map,
    load_joint_map,
    parse_bvh,
    write_bvh,
)
from kinemesh_core.simulation.motion import concatenate, make_motion
from kinemesh_core.transforms import quat_distance, rotvec_to_matrix, rotvec_to_quat_wxyz
from tests._paths import DATA

BVH_FILE = DATA / "cmu_style_test.bvh"

# CMU-style skeleton in centimetres, y up, facing +z, left = +x, T-pose rest (offsets only).
_SKELETON = [
    # name, parent, offset, channels
    ("Hips", None, (0, 0, 0), "Xposition Yposition Zposition Zrotation Yrotation Xrotation"),
    ("LHipJoint", "Hips", (0, 0, 0), "Zrotation Yrotation Xrotation"),
    ("LeftUpLeg", "LHipJoint", (9, -8, 0), "Zrotation Yrotation Xrotation"),
    ("LeftLeg", "LeftUpLeg", (0, -42, 0), "Xrotation Yrotation Zrotation"),  # another order on purpose
    ("LeftFoot", "LeftLeg", (0, -41, 0), "Zrotation Yrotation Xrotation"),
    ("LeftToeBase", "LeftFoot", (0, -6, 13), "Zrotation Yrotation Xrotation"),
    ("RHipJoint", "Hips", (0, 0, 0), "Zrotation Yrotation Xrotation"),
    ("RightUpLeg", "RHipJoint", (-9, -8, 0), "Zrotation Yrotation Xrotation"),
    ("RightLeg", "RightUpLeg", (0, -42, 0), "Zrotation Yrotation Xrotation"),
    ("RightFoot", "RightLeg", (0, -41, 0), "Zrotation Yrotation Xrotation"),
    ("RightToeBase", "RightFoot", (0, -6, 13), "Zrotation Yrotation Xrotation"),
    ("LowerBack", "Hips", (0, 0, 0), "Zrotation Yrotation Xrotation"),
    ("Spine", "LowerBack", (0, 12, 0), "Zrotation Yrotation Xrotation"),
    ("Spine1", "Spine", (0, 12, 0), "Zrotation Yrotation Xrotation"),
    ("Neck", "Spine1", (0, 20, 0), "Zrotation Yrotation Xrotation"),
    ("Head", "Neck", (0, 9, 3), "Zrotation Yrotation Xrotation"),
    ("LeftShoulder", "Spine1", (3, 15, 0), "Zrotation Yrotation Xrotation"),
    ("LeftArm", "LeftShoulder", (13, 0, 0), "Zrotation Yrotation Xrotation"),
    ("LeftForeArm", "LeftArm", (27, 0, 0), "Zrotation Yrotation Xrotation"),
    ("LeftHand", "LeftForeArm", (25, 0, 0), "Zrotation Yrotation Xrotation"),
    ("RightShoulder", "Spine1", (-3, 15, 0), "Zrotation Yrotation Xrotation"),
    ("RightArm", "RightShoulder", (-13, 0, 0), "Zrotation Yrotation Xrotation"),
    ("RightForeArm", "RightArm", (-27, 0, 0), "Zrotation Yrotation Xrotation"),
    ("RightHand", "RightForeArm", (-25, 0, 0), "Zrotation Yrotation Xrotation"),
]
_END_SITES = {"LeftToeBase": (0, 0, 4), "RightToeBase": (0, 0, 4), "Head": (0, 12, 0), "LeftHand": (8, 0, 0)}
_END_SITES["RightHand"] = (-8, 0, 0)


def make_test_bvh_text() -> str:
    """The generator of ``tests/data/cmu_style_test.bvh`` (5 frames at 30 Hz).

    Frame 0: T-pose at the origin. Frame 1: left knee flexed 60° (Xrotation +60: shank backwards), left
    elbow flexed 90° (Yrotation −90: forearm forwards), right hip flexed 45° (Xrotation −45). Frame 2: as 1
    with the root turned 30° about y and moved 10 cm forwards. Frames 3-4: back to the T-pose, moving on.
    """
    from kinemesh_core.simulation.bvh import BvhJoint

    names = [s[0] for s in _SKELETON]
    joints = tuple(
        BvhJoint(
            n,
            -1 if p is None else names.index(p),
            tuple(float(x) for x in off),
            tuple(ch.split()),
            None if n not in _END_SITES else tuple(float(x) for x in _END_SITES[n]),
        )
        for n, p, off, ch in _SKELETON
    )
    n_ch = sum(len(j.channels) for j in joints)
    motion = np.zeros((5, n_ch))
    sk0 = BvhSkeleton(joints, 1 / 30, motion.copy())

    def setv(frame: int, joint: str, channel: str, value: float) -> None:
        k = names.index(joint)
        motion[frame, sk0.channel_index[k][joints[k].channels.index(channel)]] = value

    for f in range(5):
        setv(f, "Hips", "Yposition", 91.0)
        setv(f, "Hips", "Zposition", 5.0 * f)
    for f in (1, 2):
        setv(f, "LeftLeg", "Xrotation", 60.0)
        setv(f, "LeftForeArm", "Yrotation", -90.0)
        setv(f, "RightUpLeg", "Xrotation", -45.0)
    setv(2, "Hips", "Yrotation", 30.0)
    return write_bvh(BvhSkeleton(joints, 1 / 30, motion))


@pytest.fixture(scope="module")
def model():
    return synthetic_smpl_like()


def test_shipped_file_is_the_generators_output_and_round_trips():
    text = BVH_FILE.read_text()
    assert text == make_test_bvh_text(), "tests/data/cmu_style_test.bvh differs from its generator"
    sk = parse_bvh(text)
    assert sk.n_frames == 5 and sk.frame_time_s == pytest.approx(1 / 30)
    assert sk.names[0] == "Hips" and len(sk.joints) == len(_SKELETON)
    again = parse_bvh(write_bvh(sk))
    assert again.names == sk.names
    assert np.array_equal(again.motion, sk.motion)
    assert [j.offset for j in again.joints] == [j.offset for j in sk.joints]
    assert [j.channels for j in again.joints] == [j.channels for j in sk.joints]


def test_channel_order_is_honoured():
    sk = parse_bvh(BVH_FILE.read_text())
    _, p = sk.global_transforms()
    k, a = sk.index("LeftLeg"), sk.index("LeftFoot")
    shank = p[1, a] - p[1, k]
    # Knee flexed 60°: the ankle moves backwards (-z) and up.
    assert np.allclose(shank / np.linalg.norm(shank), [0, -np.cos(np.pi / 3), -np.sin(np.pi / 3)], atol=1e-6)


def _model_joints(model, poses, transl):
    G = global_transforms(model.parents, rotvec_to_matrix(poses), rest_joints(model, None))
    return G[..., :3, 3] + transl[:, None, :]


def _angle(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.einsum("...c,...c->...", a, b), -1, 1)))


def test_retargeting_reproduces_the_bvh_pose_on_an_a_pose_model(model):
    bm = BvhMotion.from_file(BVH_FILE)  # default CMU joint map, automatic scale
    poses, transl = bm.frames(model)
    joints = _model_joints(model, poses, transl)
    sk = bm.skeleton
    _, p_b = sk.global_transforms()
    A = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # BVH (y up, +z fwd) -> world (z up, +x)
    ix = model.joint_names.index
    pairs = [
        ("left_knee", "left_ankle", "LeftLeg", "LeftFoot"),
        ("left_hip", "left_knee", "LeftUpLeg", "LeftLeg"),
        ("right_hip", "right_knee", "RightUpLeg", "RightLeg"),
        ("left_shoulder", "left_elbow", "LeftArm", "LeftForeArm"),
        ("left_elbow", "left_wrist", "LeftForeArm", "LeftHand"),
        ("right_shoulder", "right_elbow", "RightArm", "RightForeArm"),
        ("spine3", "neck", "Spine1", "Neck"),
    ]
    for mj, mc, bj, bc in pairs:
        d_model = joints[:, ix(mc)] - joints[:, ix(mj)]
        d_bvh = (p_b[:, sk.index(bc)] - p_b[:, sk.index(bj)]) @ A.T
        err = _angle(d_model, d_bvh)
        assert err.max() < 0.5, f"{mj}->{mc} points {err.max():.2f}° away from {bj}->{bc}"
    # Frame 0 is the BVH's T-pose: the A-pose model's upper arms become horizontal.
    ua = joints[0, ix("left_elbow")] - joints[0, ix("left_shoulder")]
    assert abs(np.degrees(np.arcsin(ua[2] / np.linalg.norm(ua)))) < 0.5
    # Frame 1: knee flexion 60°, elbow flexion 90°, right hip flexion 45° (angles between segments).
    th = joints[1, ix("left_knee")] - joints[1, ix("left_hip")]
    sh = joints[1, ix("left_ankle")] - joints[1, ix("left_knee")]
    assert abs(_angle(th, sh) - 60.0) < 1.0
    # Root: faces +x at frame 0, grounded, placed at the default position, moving 5 cm/frame forwards.
    assert abs(joints[0, 0, 0] - 1.5) < 1e-9 and abs(joints[0, 0, 1] - 1.5) < 1e-9
    step = joints[4, 0] - joints[3, 0]
    assert step[0] > 0 and abs(step[1]) < 1e-9 and abs(step[2]) < 1e-9
    lr = joints[0, ix("left_hip")] - joints[0, ix("right_hip")]
    assert lr[1] > 0.1, "facing +x, the left hip is towards +y"


def test_resampling_slerps_between_frames(model):
    bm = BvhMotion.from_file(BVH_FILE, joint_map="cmu", position=None, ground=False, scale=0.01)
    poses, transl = bm.frames(model)
    mid_p, mid_t = bm.sample(model, None, np.array([0.5 / 30]))
    knee = model.joint_names.index("left_knee")
    q0, q1, qm = (rotvec_to_quat_wxyz(x) for x in (poses[0, knee], poses[1, knee], mid_p[0, knee]))
    # On the geodesic, half-way: d(q0, qm) = d(qm, q1) = d(q0, q1) / 2.
    d01 = float(quat_distance(q0, q1))
    assert d01 > 0.5
    assert abs(float(quat_distance(q0, qm)) - d01 / 2) < 1e-6 and abs(float(quat_distance(qm, q1)) - d01 / 2) < 1e-6
    assert np.allclose(mid_t[0], 0.5 * (transl[0] + transl[1]))
    # Metres with scale 0.01: the root moves 5 cm per frame.
    assert abs(np.linalg.norm(transl[4] - transl[3]) - 0.05) < 1e-9
    # As a library Motion, concatenated with a library motion.
    take = concatenate([make_motion("static_a_pose", {"duration_s": 1.0}), bm.motion()], transition_s=0.2)
    p, _ = take.sample(model, None, np.linspace(0, take.duration_s, 50))
    assert np.all(np.isfinite(p))


def test_joint_maps_and_errors(tmp_path):
    cmu = load_joint_map("cmu")
    assert cmu == default_joint_map() and cmu["left_knee"] == "LeftLeg" and len(cmu) == 22
    with pytest.raises(ValueError, match="bundled joint maps: cmu"):
        load_joint_map("vicon_nexus_9000")
    with pytest.raises(ValueError, match="lacks"):
        BvhMotion.from_file(BVH_FILE, joint_map={"pelvis": "Pelvis"})
    bad = tmp_path / "bad.bvh"
    bad.write_text(BVH_FILE.read_text().replace("CHANNELS 3 Zrotation", "CHANNELS 3 Wrotation", 1))
    with pytest.raises(BvhError, match=r"line \d+: unknown channel 'Wrotation'"):
        BvhMotion.from_file(bad)
    short = tmp_path / "short.bvh"
    short.write_text(BVH_FILE.read_text().rsplit("\n", 3)[0])
    with pytest.raises(BvhError, match="MOTION has"):
        parse_bvh(short.read_text())
