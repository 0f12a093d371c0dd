"""The init's colour images and 3D keypoints from a session: one colour frame per sensor, the detector's
2D skeletons triangulated with the calibration (``T_world_camera · T_depth_color``)."""

from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from kinemesh_core.body_model import load_default
from kinemesh_core.detection import PrescribedPoseDetector, ProjectedJointsDetector
from kinemesh_core.processing import default_detector, init_color_images, init_keypoints
from kinemesh_core.processing._rig import RigCamera
from kinemesh_core.recording import TimedFrame
from kinemesh_core.recording._manifest import SensorInfo
from kinemesh_core.simulation.sensor import make_sensor
from tests.core._arm_captures import a_pose, render_capture


@pytest.fixture(scope="module")
def session_like():  # type: ignore[no-untyped-def]
    """A session's view of a rendered straight-arm capture: sensors with colour, 8 frames each (a grey JPEG
    whose size is the colour camera's), and the calibrated rig."""
    m = load_default()
    cap = render_capture(m, a_pose(m, (40.0, 50.0), (5.0, 10.0)), n_steps=1)
    sensors, frames, cams = [], [], {}
    for i, (sid, (K, T_wc)) in enumerate(cap.color.items()):
        unit = make_sensor("kinect_v2", seed=i, name=sid)
        sensors.append(SensorInfo(sid, "kinect_v2", unit.depth, K, unit.T_depth_color))
        T_world_depth = T_wc @ np.linalg.inv(unit.T_depth_color)
        cams[sid] = RigCamera(sid, unit.depth, T_world_depth)
        buf = io.BytesIO()
        Image.fromarray(np.full((K.height, K.width, 3), 128, np.uint8)).save(buf, format="JPEG")
        for k in range(8):
            frames.append(TimedFrame(sid, "init-001", k, k * 33_000_000, np.zeros((4, 4), np.uint16),
                                     color_jpeg=buf.getvalue(), t_master_ns=k * 33_000_000))  # fmt: skip
    session = SimpleNamespace(manifest=SimpleNamespace(sensors=sensors), frames=lambda capture: iter(frames))
    return m, cap, session, SimpleNamespace(cameras=cams)


def test_one_colour_image_per_sensor(session_like) -> None:  # type: ignore[no-untyped-def]
    _, cap, session, rig = session_like
    imgs = init_color_images(session, rig, "init-001")
    assert sorted(imgs) == sorted(cap.color)
    for sid, (img, t) in imgs.items():
        K = cap.color[sid][0]
        assert img.shape == (K.height, K.width, 3) and img.dtype == np.uint8
        assert t == 5 * 33_000_000, "the sixth colour frame (the athlete has settled)"


def test_keypoints_are_triangulated_with_the_calibration(session_like) -> None:  # type: ignore[no-untyped-def]
    m, cap, session, rig = session_like
    det = ProjectedJointsDetector(cap.joints, m.joint_names, cap.color, noise_px=2.0, seed=3)
    kp = init_keypoints(session, rig, "init-001", cap.frames, det)
    assert kp is not None and set(kp) == set(m.joint_names)
    err = np.array([np.linalg.norm(kp[n] - cap.joints[i]) for i, n in enumerate(m.joint_names)])
    assert 1000 * np.median(err) < 10.0 and 1000 * err.max() < 30.0, f"{1000 * err.max():.1f} mm at worst"
    assert init_keypoints(session, rig, "init-001", cap.frames, PrescribedPoseDetector()) is None


def test_depth_only_sessions_use_the_prescribed_pose(session_like) -> None:  # type: ignore[no-untyped-def]
    _, _, session, _ = session_like
    bare = [SensorInfo(s.sensor_id, s.model, s.depth) for s in session.manifest.sensors]
    assert isinstance(default_detector(SimpleNamespace(manifest=SimpleNamespace(sensors=bare))), PrescribedPoseDetector)
