"""SLERP resampling: exact on constant angular velocity, validation, quality kept."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.resampling import resample_poses
from kinemesh_core.transforms import quat_distance, rotvec_to_matrix, rotvec_to_quat_wxyz


def test_slerp_resampling_is_exact_on_constant_velocity_motion() -> None:
    rng = np.random.default_rng(0)
    J = 24
    axes = rng.standard_normal((J, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    omega = rng.uniform(0.5, 4.0, J)  # rad/s about a fixed axis per joint
    R0 = rotvec_to_matrix(rng.standard_normal((J, 3)) * 0.5)
    v = np.array([0.8, -0.3, 0.1])
    # Irregular fitted times, as four free-running 30 Hz cameras give.
    t_s = np.sort(rng.uniform(0.0, 2.0, 240))
    t_ns = np.round(t_s * 1e9).astype(np.int64)

    def pose_at(ts: np.ndarray) -> np.ndarray:
        from kinemesh_core.transforms import matrix_to_rotvec

        Rt = rotvec_to_matrix(axes[None] * (omega[None, :, None] * ts[:, None, None]))
        return matrix_to_rotvec(R0[None] @ Rt)

    seq = resample_poses(t_ns, pose_at(t_ns * 1e-9), t_ns[:, None] * 1e-9 * v, rate_hz=60.0)
    assert seq.rate_hz == 60.0
    dt = np.diff(seq.t_master_ns)
    assert np.all(np.abs(dt - 1e9 / 60) <= 1), f"output steps {dt.min()}..{dt.max()} ns"
    want = pose_at(seq.t_master_ns * 1e-9)
    ang = quat_distance(rotvec_to_quat_wxyz(seq.poses), rotvec_to_quat_wxyz(want))
    assert float(ang.max()) < 1e-9, f"SLERP error {ang.max():.2e} rad on constant-velocity motion"
    terr = np.abs(seq.transl - seq.t_master_ns[:, None] * 1e-9 * v).max()
    assert terr < 1e-9, f"translation error {terr:.2e} m"
    assert seq.gap_s.max() < 0.1 and seq.nearest_fit.shape == (seq.n_frames,)


def test_resampling_at_120_hz_and_unsorted_input() -> None:
    t = np.array([3, 1, 2], dtype=np.int64) * 10_000_000
    poses = np.zeros((3, 2, 3))
    poses[:, 0, 2] = [0.3, 0.1, 0.2]
    seq = resample_poses(t, poses, np.zeros((3, 3)), rate_hz=120.0)
    assert seq.n_frames == 3  # 10 ms .. 30 ms at 8.33 ms steps: 10, 18.3, 26.7
    assert np.allclose(seq.poses[:, 0, 2], [0.1, 0.1 + 0.1 * (1 / 1.2), 0.1 + 0.2 * (1 / 1.2)], atol=1e-9)
    assert seq.nearest_fit[0] == 1  # index into the caller's (unsorted) arrays


def test_resampling_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        resample_poses(np.array([0, 1]), np.zeros((2, 1, 3)), np.zeros((2, 3)), rate_hz=0)
    with pytest.raises(ValueError, match="poses"):
        resample_poses(np.array([0, 1]), np.zeros((3, 1, 3)), np.zeros((2, 3)))
