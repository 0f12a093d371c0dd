"""A processed take written without running the pipeline (synthetic body model), for export/viewer tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinemesh_core.body_model import Y_UP_TO_Z_UP_ROTVEC, forward_batch, synthetic_smpl_like
from kinemesh_core.results import TakeResult, write_result


def make_processed_take(session_dir: Path, *, n_frames: int = 8, take: str = "take-001", seed: int = 0) -> Path:
    """Write ``session.json`` (a stand-in) and ``results/<take>/`` of a random synthetic-model motion."""
    (session_dir / "session.json").write_text("{}")
    model = synthetic_smpl_like()
    rng = np.random.default_rng(seed)
    T = n_frames
    poses = 0.2 * rng.normal(size=(T, model.n_joints, 3))
    poses[:, 0] = Y_UP_TO_Z_UP_ROTVEC
    transl = np.tile([1.5, 1.5, 0.0], (T, 1))
    _, joints = forward_batch(model, None, poses, transl)
    t = (np.arange(T) * 1e9 / 60).astype(np.int64) + 10**15
    K = 2 * T
    write_result(
        session_dir,
        TakeResult(
            take=take,
            body_model_id=model.name,
            joint_names=model.joint_names,
            rate_hz=60.0,
            t_master_ns=t,
            poses=poses,
            transl=transl,
            joints=joints,
            nearest_fit=np.arange(T) * 2,
            gap_s=np.zeros(T),
            betas=np.zeros(model.n_betas),
            offsets=np.full(model.n_vertices, 0.01),
            fit_t_master_ns=np.linspace(t[0], t[-1], K).astype(np.int64),
            fit_sensor=np.array(["k1", "k2"] * T),
            fit_status=np.array(["ok"] * K),
            fit_rms_mm=np.full(K, 4.0),
            fit_inlier_fraction=np.full(K, 0.8),
            fit_poses=np.repeat(poses, 2, axis=0),
            fit_transl=np.repeat(transl, 2, axis=0),
        ),
    )
    return session_dir
