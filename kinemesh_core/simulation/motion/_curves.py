"""Smooth scalar building blocks of the motion drivers: quintic smootherstep ramps and windows, ``sin²`` bumps,
piecewise cubic Hermite splines (C¹ everywhere, C² almost everywhere)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.typed import Array


def smootherstep(x: ArrayLike) -> Array:
    """Quintic 0→1 ramp ``6x⁵ − 15x⁴ + 10x³`` on [0, 1] (clamped outside): C² with zero slope and
    curvature at both ends."""
    u = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return u * u * u * (u * (u * 6.0 - 15.0) + 10.0)


def window(t: Array, t0: float, t1: float, ramp: float) -> Array:
    """1 on [t0 + ramp, t1 − ramp], smoothly 0 outside [t0, t1]."""
    ramp = max(min(ramp, 0.5 * (t1 - t0)), 1e-9)
    return smootherstep((t - t0) / ramp) * (1.0 - smootherstep((t - (t1 - ramp)) / ramp))


def hermite(knots_t: Sequence[float], values: Sequence[float], slopes: Sequence[float], t: ArrayLike) -> Array:
    """Piecewise cubic Hermite spline through ``(knots_t[i], values[i])`` with the given slopes (C¹);
    constant outside the knot range. knots_t must increase strictly."""
    kt = np.asarray(knots_t, dtype=np.float64)
    kv = np.asarray(values, dtype=np.float64)
    km = np.asarray(slopes, dtype=np.float64)
    if kt.ndim != 1 or kt.shape != kv.shape or kt.shape != km.shape or kt.size < 2:
        raise ValueError(f"hermite needs >= 2 knots of equal length, got {kt.shape}, {kv.shape}, {km.shape}")
    if np.any(np.diff(kt) <= 0):
        raise ValueError(f"hermite knot times must increase strictly, got {kt.tolist()}")
    tt = np.asarray(t, dtype=np.float64)
    i = np.clip(np.searchsorted(kt, tt, side="right") - 1, 0, kt.size - 2)
    h = kt[i + 1] - kt[i]
    u = np.clip((tt - kt[i]) / h, 0.0, 1.0)
    u2, u3 = u * u, u * u * u
    out = (
        (2 * u3 - 3 * u2 + 1) * kv[i]
        + (u3 - 2 * u2 + u) * h * km[i]
        + (-2 * u3 + 3 * u2) * kv[i + 1]
        + (u3 - u2) * h * km[i + 1]
    )
    out = np.where(tt < kt[0], kv[0], out)
    return np.asarray(np.where(tt > kt[-1], kv[-1], out), dtype=np.float64)


def sin2_bump(phase: Array) -> Array:
    """``sin²(2π·phase)`` on the first half of each cycle, 0 on the second half (C¹)."""
    ph = np.mod(phase, 1.0)
    return np.where(ph < 0.5, np.sin(2.0 * np.pi * ph) ** 2, 0.0)
