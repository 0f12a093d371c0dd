"""The init's colour images and 3D keypoints from a session: one colour frame per sensor, the detector's
2D skeletons triangulated with the calibration (``T_world_camera · T_depth_color``)."""

from __future__ import annotations

import io
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from kinemesh_core.body_model import load_default
from kinemesh_core.detection import PrescribedPoseDetector, ProjectedJointsDetector
from kinemesh_core.processing import default_detector, init_color_images, init_keypoints
from kinemesh_core.processing._rig import RigCamera
from kinemesh_core.recording import ColorFrame
from kinemesh_core.recording._manifest import SensorInfo
from kinemesh_core.simulation.sensor import make_sensor
from tests.core._arm_captures import a_pose, render_capture


@pytest.fixture(scope="module")
def session_like():  # type: ignore[no-untyped-def]
    """A session's view of a rendered straight-arm capture: sensors with colour, 8 frames each (a grey JPEG
    whose size is the colour camera's), and the calibrated rig."""
    m = load_default()
    cap = render_capture(m, a_pose(m, (40.0, 50.0), (5.0, 10.0)), n_steps=1)
    sensors, colour, cams = [], {}, {}
    for i, (sid, (K, T_wc)) in enumerate(cap.color.items()):
        unit = make_sensor("kinect_v2", seed=i, name=sid)
        sensors.append(SensorInfo(sid, "kinect_v2", unit.depth, K, unit.T_depth_color))
        T_world_depth = T_wc @ np.linalg.inv(unit.T_depth_color)
        cams[sid] = RigCamera(sid, unit.depth, T_world_depth)
        buf = io.BytesIO()
        Image.fromarray(np.full((K.height, K.width, 3), 128, np.uint8)).save(buf, format="JPEG")
        colour[sid] = [ColorFrame(sid, "init-001", k * 33_000_000, k * 33_000_000, buf.getvalue()) for k in range(8)]
    session = SimpleNamespace(
        manifest=SimpleNamespace(sensors=sensors),
        sensors=lambda capture: tuple(colour),
        color_frames=lambda capture, sid: iter(colour[sid]),
    )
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


def test_the_init_reads_colour_at_its_own_timestamps(tmp_path: Path) -> None:
    """On a recording with a colour channel the init's image is the sixth colour frame at the colour frame's
    own master time, not a depth frame's."""
    from kinemesh_core.camera import CameraIntrinsics
    from kinemesh_core.clock import ClockModel
    from kinemesh_core.recording import (
        CaptureInfo,
        Frame,
        RecordingWriter,
        SessionManifest,
        open_session,
        recording_path,
        write_manifest,
    )
    from tests._recording_fixtures import H, W, tiny_intrinsics

    color = CameraIntrinsics(width=32, height=24, fx=30.0, fy=30.0, cx=15.5, cy=11.5)
    write_manifest(
        tmp_path,
        SessionManifest("s", (SensorInfo("k1", "other", tiny_intrinsics(), color),), (CaptureInfo("init", "init"),)),
    )
    jpegs = []
    for k in range(8):
        buf = io.BytesIO()
        Image.fromarray(np.full((24, 32, 3), 20 * k, np.uint8)).save(buf, format="JPEG")
        jpegs.append(buf.getvalue())
    with RecordingWriter(recording_path(tmp_path, "init", "k1"), sensor_id="k1", capture="init") as w:
        w.write_clock_model(ClockModel.identity())
        for k in range(8):
            w.write_frame(Frame("k1", "init", k, 1_000_000 + k * 33_000_000, np.zeros((H, W), np.uint16)))
            w.write_color(1_000_000 + k * 33_000_000 + 11_000_000, jpegs[k])
    session = open_session(tmp_path)
    rig = SimpleNamespace(cameras={"k1": None})
    imgs = init_color_images(session, rig, "init")  # type: ignore[arg-type]
    img, t = imgs["k1"]
    assert t == 1_000_000 + 5 * 33_000_000 + 11_000_000
    assert abs(float(img.mean()) - 100.0) < 3.0, "the sixth image (grey level 100)"
