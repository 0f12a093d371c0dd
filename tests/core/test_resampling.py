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


def _noisy_sequence(rate: float = 60.0, seconds: float = 3.0, noise_rad: float = 0.04, seed: int = 0):  # type: ignore[no-untyped-def]
    from kinemesh_core.resampling import ResampledSequence

    rng = np.random.default_rng(seed)
    t = np.arange(0, seconds, 1 / rate)
    truth = np.zeros((t.size, 3, 3))
    truth[:, 0, 0] = 1.2 * np.sin(2 * np.pi * 1.0 * t)  # a 1 Hz swing of 70°
    truth[:, 1, 2] = 3.0 + 0.3 * np.sin(2 * np.pi * 0.5 * t)  # near π: the quaternion's sign flips along the way
    truth[:, 2, 1] = 0.5
    seq = ResampledSequence(
        (t * 1e9).astype(np.int64),
        truth + noise_rad * rng.standard_normal(truth.shape),
        np.stack([t, 0 * t, 0.9 + 0 * t], axis=1) + 0.003 * rng.standard_normal((t.size, 3)),
        np.arange(t.size, dtype=np.int64),
        np.zeros(t.size),
        rate,
    )
    return seq, truth


def _angle_error_rad(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return quat_distance(rotvec_to_quat_wxyz(a), rotvec_to_quat_wxyz(b))


def test_smoothing_removes_fit_noise_without_lag() -> None:
    from kinemesh_core.resampling import smooth_sequence

    seq, truth = _noisy_sequence()
    out = smooth_sequence(seq, 10.0)
    core = slice(10, -10)
    raw = float(np.sqrt(np.mean(_angle_error_rad(seq.poses, truth)[core] ** 2)))
    smooth = float(np.sqrt(np.mean(_angle_error_rad(out.poses, truth)[core] ** 2)))
    assert smooth < 0.6 * raw, f"rms rotation error {np.degrees(smooth):.2f}° smoothed, {np.degrees(raw):.2f}° raw"
    # Zero phase: the 1 Hz swing keeps its timing and amplitude (a one-pass filter would lag by ~20 ms).
    lag = np.argmax(np.correlate(out.poses[:, 0, 0], truth[:, 0, 0], "full")) - (truth.shape[0] - 1)
    assert lag == 0, f"smoothed swing lags by {lag} frames"
    assert np.abs(out.poses[:, 0, 0]).max() == pytest.approx(1.2, abs=0.05)
    assert float(np.abs(out.transl - seq.transl).max()) < 0.02
    assert out.t_master_ns is seq.t_master_ns and out.rate_hz == seq.rate_hz


def test_smoothing_leaves_unsupported_stretches_alone() -> None:
    from dataclasses import replace

    from kinemesh_core.resampling import smooth_sequence

    seq, _ = _noisy_sequence()
    gap = seq.gap_s.copy()
    gap[60:90] = 0.5  # a lost stretch: frames 60-89 are far from any fit
    gap[95] = 0.5  # a short stretch 90-94 between two unsupported frames
    seq = replace(seq, gap_s=gap)
    out = smooth_sequence(seq, 10.0)
    np.testing.assert_array_equal(out.poses[60:96], seq.poses[60:96])
    assert not np.allclose(out.poses[:60], seq.poses[:60]) and not np.allclose(out.poses[96:], seq.poses[96:])
    with pytest.raises(ValueError, match="cutoff_hz"):
        smooth_sequence(seq, 30.0)
    with pytest.raises(ValueError, match="cutoff_hz"):
        smooth_sequence(seq, 0.0)


@pytest.mark.parametrize("wn", [0.05, 1 / 3, 0.9])
def test_the_low_pass_is_scipys_butterworth_and_filtfilt(wn: float) -> None:
    """The smoothing's own 2nd-order Butterworth and zero-phase pass give scipy.signal's numbers (to rounding),
    on multi-channel frames and on the shortest stretch the pass accepts."""
    from scipy.signal import butter
    from scipy.signal import filtfilt as scipy_filtfilt

    from kinemesh_core.resampling import butter2_lowpass, filtfilt

    b, a = butter2_lowpass(wn)
    sb, sa = butter(2, wn)
    np.testing.assert_allclose(b, sb, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a, sa, rtol=0, atol=1e-15)
    rng = np.random.default_rng(3)
    for shape in ((300, 24, 4), (10, 3)):
        x = np.cumsum(rng.standard_normal(shape), axis=0)
        np.testing.assert_allclose(filtfilt(b, a, x), scipy_filtfilt(sb, sa, x, axis=0), rtol=0, atol=1e-11)
    with pytest.raises(ValueError, match="more than 9 samples"):
        filtfilt(b, a, np.zeros((9, 3)))
    with pytest.raises(ValueError, match="wn"):
        butter2_lowpass(1.0)
