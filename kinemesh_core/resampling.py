"""Resampling the asynchronous fitted poses at a regular rate (``docs/tracking.md``).

The tracker produces one pose per depth frame, at each frame's own master time (about 120 irregular samples a
second with four 30 Hz sensors). The output is a regular sequence: every joint's local rotation interpolated by
SLERP between the two fitted frames around each output time, the root translation linearly. Output times lie in
``[t_first, t_last]`` on the grid ``t_first + k / rate`` (no extrapolation). Beside each output frame the result
keeps the gap to the nearest fitted frame and that frame's index, so consumers can grey out poorly supported
stretches (e.g. a lost track).

:func:`smooth_sequence` then low-passes the regular sequence, as motion-capture pipelines do before joint angles
are read off it: each fit carries its own sensor's noise (a few degrees at the elbows), and the fits of four
sensors alternate.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.transforms import quat_slerp, quat_wxyz_to_rotvec, rotvec_to_quat_wxyz
from kinemesh_core.typed import Array

__all__ = ["ResampledSequence", "resample_poses", "smooth_sequence"]


@dataclass(frozen=True)
class ResampledSequence:
    """A pose sequence on a regular time grid.

    t_master_ns : (T,) int64; poses : (T, J, 3) local rotation vectors; transl : (T, 3);
    nearest_fit : (T,) int64 index of the nearest fitted frame; gap_s : (T,) seconds to it; rate_hz.
    """

    t_master_ns: NDArray[np.int64]
    poses: Array
    transl: Array
    nearest_fit: NDArray[np.int64]
    gap_s: Array
    rate_hz: float

    @property
    def n_frames(self) -> int:
        return int(self.t_master_ns.shape[0])


def resample_poses(
    t_master_ns: ArrayLike,
    poses: ArrayLike,
    transl: ArrayLike,
    *,
    rate_hz: float = 60.0,
    t_start_ns: int | None = None,
) -> ResampledSequence:
    """SLERP per joint and linear translation onto a regular grid.

    Parameters
    ----------
    t_master_ns : (K,) int64 fitted frames' times (strictly increasing after sorting; duplicates are dropped).
    poses : (K, J, 3) local rotation vectors; transl : (K, 3).
    rate_hz : output rate in (0, 1000].
    t_start_ns : first output time (default: the first fitted time).
    """
    t = np.asarray(t_master_ns, dtype=np.int64)
    P = np.asarray(poses, dtype=np.float64)
    tr = np.asarray(transl, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 1:
        raise ValueError(f"t_master_ns must be a non-empty (K,) array, got shape {t.shape}")
    if P.ndim != 3 or P.shape[0] != t.shape[0] or P.shape[2] != 3:
        raise ValueError(f"poses must be (K={t.shape[0]}, J, 3), got {P.shape}")
    if tr.shape != (t.shape[0], 3):
        raise ValueError(f"transl must be (K={t.shape[0]}, 3), got {tr.shape}")
    if not 0 < rate_hz <= 1000:
        raise ValueError(f"rate_hz must be in (0, 1000], got {rate_hz}")
    order = np.argsort(t, kind="stable")
    t, P, tr = t[order], P[order], tr[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, P, tr = t[keep], P[keep], tr[keep]
    t0 = int(t[0]) if t_start_ns is None else int(t_start_ns)
    step_ns = 1e9 / rate_hz
    n = int(np.floor((int(t[-1]) - t0) / step_ns + 1e-9)) + 1 if t[-1] >= t0 else 0
    out_t = (t0 + np.round(np.arange(max(n, 0)) * step_ns)).astype(np.int64)
    if out_t.shape[0] == 0:
        raise ValueError("no output time lies within the fitted frames' span")
    if t.shape[0] == 1:
        J = P.shape[1]
        return ResampledSequence(
            out_t,
            np.broadcast_to(P[0], (out_t.shape[0], J, 3)).copy(),
            np.broadcast_to(tr[0], (out_t.shape[0], 3)).copy(),
            np.zeros(out_t.shape[0], dtype=np.int64),
            np.abs(out_t - t[0]) * 1e-9,
            float(rate_hz),
        )
    hi = np.clip(np.searchsorted(t, out_t, side="right"), 1, t.shape[0] - 1)
    lo = hi - 1
    # Relative times in float seconds from t0 (int64 differences first: exact).
    dt = (t[hi] - t[lo]).astype(np.float64)
    u = np.clip((out_t - t[lo]).astype(np.float64) / dt, 0.0, 1.0)
    q = rotvec_to_quat_wxyz(P)  # (K, J, 4)
    qi = quat_slerp(q[lo], q[hi], u[:, None])
    poses_out = quat_wxyz_to_rotvec(qi)
    transl_out = tr[lo] + u[:, None] * (tr[hi] - tr[lo])
    near = np.where(u < 0.5, lo, hi)
    gap = np.abs(out_t - t[near]).astype(np.float64) * 1e-9
    return ResampledSequence(out_t, poses_out, transl_out, order[keep][near].astype(np.int64), gap, float(rate_hz))


def smooth_sequence(seq: ResampledSequence, cutoff_hz: float, *, max_gap_s: float = 0.1) -> ResampledSequence:
    """Zero-phase low-pass (2nd-order Butterworth, forward and backward: 4th order, no lag) of a regular sequence.

    Each joint's rotation is filtered as its unit quaternion (signs made continuous, renormalised after), the
    translation as is. Only stretches of frames supported by a fit (``gap_s <= max_gap_s``) are filtered, each on
    its own, so a lost stretch neither leaks into its neighbours nor is smoothed over; stretches too short for the
    filter (under 10 frames) are left as they are. ``cutoff_hz`` in (0, rate/2).
    """
    nyquist = seq.rate_hz / 2.0
    if not 0 < cutoff_hz < nyquist:
        raise ValueError(f"cutoff_hz must be in (0, {nyquist:g}) at {seq.rate_hz:g} Hz, got {cutoff_hz}")
    b, a = butter2_lowpass(cutoff_hz / nyquist)
    pad = 3 * max(len(a), len(b))
    poses = seq.poses.copy()
    transl = seq.transl.copy()
    ok = seq.gap_s <= max_gap_s
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    for lo, hi in zip(edges[::2], edges[1::2], strict=True):
        if hi - lo <= pad:
            continue
        q = rotvec_to_quat_wxyz(poses[lo:hi])  # (n, J, 4)
        # q and −q are one rotation: flip each so that it continues its predecessor.
        dots = np.einsum("tjk,tjk->tj", q[1:], q[:-1])
        sign = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
        q[1:] *= sign[..., None]
        qf = filtfilt(b, a, q)
        qf /= np.linalg.norm(qf, axis=-1, keepdims=True)
        poses[lo:hi] = quat_wxyz_to_rotvec(qf)
        transl[lo:hi] = filtfilt(b, a, transl[lo:hi])
    return replace(seq, poses=poses, transl=transl)


def butter2_lowpass(wn: float) -> tuple[Array, Array]:
    """The 2nd-order digital Butterworth low-pass at ``wn`` (cut-off over Nyquist, in (0, 1)): ``(b, a)`` as
    ``scipy.signal.butter(2, wn)`` gives them (pre-warped bilinear transform), without importing scipy.signal
    (~0.7 s, a twentieth of a whole ``kinemesh process``)."""
    if not 0 < wn < 1:
        raise ValueError(f"wn must be in (0, 1), got {wn}")
    k = np.tan(np.pi * wn / 2.0)
    norm = 1.0 / (1.0 + np.sqrt(2.0) * k + k * k)
    b = np.array([1.0, 2.0, 1.0]) * k * k * norm
    a = np.array([1.0, 2.0 * (k * k - 1.0) * norm, (1.0 - np.sqrt(2.0) * k + k * k) * norm])
    return b, a


def _lfilter(b: Array, a: Array, x: Array, z: Array) -> Array:
    """Direct form II transposed IIR filter of ``x`` along axis 0 from state ``z`` (order, ...) (order 2 here:
    the loop over samples runs on whole frames at once)."""
    y = np.empty_like(x)
    z = z.copy()
    n = b.shape[0] - 1
    for t in range(x.shape[0]):
        xt = x[t]
        yt = b[0] * xt + z[0]
        for i in range(n - 1):
            z[i] = b[i + 1] * xt - a[i + 1] * yt + z[i + 1]
        z[n - 1] = b[n] * xt - a[n] * yt
        y[t] = yt
    return y


def filtfilt(b: Array, a: Array, x: Array) -> Array:
    """Zero-phase filtering of ``x`` along axis 0, as ``scipy.signal.filtfilt(b, a, x, axis=0)`` with its defaults
    (odd extension by ``3·max(len(a), len(b))`` samples, steady-state initial conditions scaled by the first
    sample of each pass). ``a[0]`` must be 1; ``x`` needs more samples than the extension."""
    pad = 3 * max(a.shape[0], b.shape[0])
    if x.shape[0] <= pad:
        raise ValueError(f"filtfilt needs more than {pad} samples, got {x.shape[0]}")
    ext = np.concatenate([2.0 * x[0] - x[pad:0:-1], x, 2.0 * x[-1] - x[-2 : -pad - 2 : -1]])
    n = max(a.shape[0], b.shape[0]) - 1
    # Steady-state state for a unit step (scipy.signal.lfilter_zi): (I - companion(a)^T) zi = b[1:] - a[1:] b[0].
    comp = np.zeros((n, n))
    comp[0] = -a[1:]
    comp[1:, :-1] += np.eye(n - 1)
    zi = np.linalg.solve(np.eye(n) - comp.T, b[1:] - a[1:] * b[0])
    shape = (n,) + (1,) * (x.ndim - 1)
    y = _lfilter(b, a, ext, zi.reshape(shape) * ext[0])
    y = _lfilter(b, a, y[::-1], zi.reshape(shape) * y[-1])[::-1]
    return np.ascontiguousarray(y[pad:-pad])
