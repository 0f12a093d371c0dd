"""A tiny processed session for the viewer tests and benchmark: synthetic model, two takes, fake raw clouds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.viewer import RawClouds
from kinemesh_core.body_model import Y_UP_TO_Z_UP_ROTVEC, forward_batch, synthetic_smpl_like
from kinemesh_core.results import TakeResult, write_result

T0_NS = 10**15


def write_take(session_dir: Path, take: str, n_frames: int = 30, rate_hz: float = 30.0, seed: int = 0) -> TakeResult:
    """A processed take of the synthetic model walking along x with random limb motion."""
    model = synthetic_smpl_like()
    rng = np.random.default_rng(seed)
    poses = 0.25 * np.sin(np.linspace(0, 2 * np.pi, n_frames))[:, None, None] * rng.normal(size=(1, model.n_joints, 3))
    poses[:, 0] = Y_UP_TO_Z_UP_ROTVEC
    transl = np.stack([np.linspace(1.0, 2.0, n_frames), np.full(n_frames, 1.5), np.full(n_frames, 0.9)], axis=1)
    _, joints = forward_batch(model, None, poses, transl)
    t = (np.arange(n_frames) * 1e9 / rate_hz).astype(np.int64) + T0_NS
    K = 2 * n_frames
    result = TakeResult(
        take=take,
        body_model_id=model.name,
        joint_names=model.joint_names,
        rate_hz=rate_hz,
        t_master_ns=t,
        poses=poses,
        transl=transl,
        joints=joints,
        nearest_fit=np.arange(n_frames) * 2,
        gap_s=np.zeros(n_frames),
        betas=np.zeros(model.n_betas),
        offsets=np.full(model.n_vertices, 0.005),
        fit_t_master_ns=np.linspace(t[0], t[-1], K).astype(np.int64),
        fit_sensor=np.array(["k1", "k2"] * n_frames),
        fit_status=np.array(["ok"] * K),
        fit_rms_mm=np.linspace(2.0, 25.0, K),
        fit_inlier_fraction=np.full(K, 0.8),
        fit_poses=np.repeat(poses, 2, axis=0),
        fit_transl=np.repeat(transl, 2, axis=0),
    )
    write_result(session_dir, result)
    return result


def make_session(root: Path, n_frames: int = 30) -> Path:
    d = root / "session"
    d.mkdir(parents=True, exist_ok=True)
    (d / "session.json").write_text("{}")
    write_take(d, "take-001", n_frames, seed=0)
    write_take(d, "take-002", n_frames, seed=1)
    return d


def fake_clouds(result: TakeResult, n_sensors: int = 4, n_points: int = 3000, rate_hz: float = 30.0) -> RawClouds:
    """Clouds of points scattered around each frame's joints, one stream per sensor (staggered clocks)."""
    rng = np.random.default_rng(5)
    sensors = tuple(f"k{i + 1}" for i in range(n_sensors))
    out = RawClouds(sensors=sensors)
    t0, t1 = int(result.t_master_ns[0]), int(result.t_master_ns[-1])
    for i, s in enumerate(sensors):
        times = np.arange(t0 + int(i * 1e9 / rate_hz / n_sensors), t1, int(1e9 / rate_hz), dtype=np.int64)
        out.times_ns[s] = times
        pts = []
        for tt in times:
            k = int(np.argmin(np.abs(result.t_master_ns - tt)))
            j = result.joints[k][rng.integers(0, result.joints.shape[1], n_points)]
            pts.append((j + 0.05 * rng.normal(size=j.shape)).astype(np.float32))
        out.points[s] = pts
    return out


def write_calibration(session_dir: Path, n_cameras: int = 4) -> Path:
    """A ``calibration.json`` (read by the real loader) with a ring of cameras around (1.5, 1.5) looking at the body."""
    import json

    from kinemesh_core.camera import kinect_v2_depth
    from kinemesh_core.marker_grid import MarkerGrid
    from kinemesh_core.transforms import make_transform

    centre = np.array([1.5, 1.5, 1.0])
    cams = []
    for i in range(n_cameras):
        a = 2 * np.pi * i / n_cameras + 0.4
        eye = centre + np.array([2.6 * np.cos(a), 2.6 * np.sin(a), 0.8])
        z = (centre - eye) / np.linalg.norm(centre - eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        T = make_transform(np.stack([x, np.cross(z, x), z], axis=1), eye)
        cams.append(
            {
                "sensor_id": f"k{i + 1}",
                "verdict": "good",
                "T_world_camera": T.tolist(),
                "intrinsics": kinect_v2_depth().to_dict(),
                "n_markers_used": 12,
            }
        )
    grid = MarkerGrid()
    markers = [
        {"marker": f"m{j}", "index": j, "position_world": [float(v) for v in p], "offset_from_nominal_mm": 0.5,
         "n_cameras": n_cameras, "residual_rms_mm": 0.6}
        for j, p in enumerate(grid.all_points_world())
    ]  # fmt: skip
    doc = {
        "format": "kinemesh.calibration",
        "version": 1,
        "verdict": "good",
        "cameras": cams,
        "markers": markers,
        "grid": grid.to_dict(),
        "residual_rms_mm": 0.6,
        "held_out_rms_mm": 0.8,
    }
    path = session_dir / "calibration.json"
    path.write_text(json.dumps(doc))
    return path
