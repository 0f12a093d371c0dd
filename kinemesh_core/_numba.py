"""Compiled kernels shared by the core (numba), each with the NumPy code it replaces as its reference.

:func:`matrix_to_rotvec` is :func:`kinemesh_core.transforms.matrix_to_rotvec` (Shepperd's quaternion, then its
logarithm; the same operations in the same order, so the same values) for a batch of matrices: the fit converts its 24 joints' rotations several times an iteration, where
NumPy's per-call overhead, not the arithmetic, is the cost. :func:`rotvec_to_matrix` is the inverse,
:func:`kinemesh_core.transforms.rotvec_to_matrix` (Rodrigues with its small-angle series), for the same reason.

:func:`depth_to_points` is :class:`~kinemesh_core.observations.DepthProjector`'s per-pixel work — range gate,
flying-pixel test against the four neighbours, world points, floor and volume crop, normals from the grid
neighbours oriented toward the sensor — in one pass over the pixels instead of a dozen full-grid NumPy
temporaries. Without numba :data:`HAVE_NUMBA` is False and the NumPy code runs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kinemesh_core.typed import Array

__all__ = ["HAVE_NUMBA", "depth_to_points", "matrix_to_rotvec", "rotvec_to_matrix"]

numba: Any
try:
    import numba
except ImportError:  # pragma: no cover - numba is a default dependency
    numba = None

HAVE_NUMBA = numba is not None


def _depth_points(
    z: Array,
    rays: Array,
    t: Array,
    z_min: float,
    z_max: float,
    jump_m: float,
    jump_rel: float,
    floor_m: float,
    lo: Array,
    hi: Array,
    normals: bool,
    pts: Array,
    nrm: Array,
) -> int:  # pragma: no cover - compiled; tested against the NumPy path
    H, W = z.shape
    nan = np.nan
    zf = np.empty((H, W))
    thr = np.empty((H, W))
    for r in range(H):
        for c in range(W):
            v = z[r, c]
            if v > z_min and v < z_max and np.isfinite(v):
                zf[r, c] = v
                thr[r, c] = jump_m + jump_rel * v
            else:
                zf[r, c] = nan
                thr[r, c] = jump_m + jump_rel * 0.0
    n = 0
    for r in range(1, H - 1):
        for c in range(1, W - 1):
            zc = zf[r, c]
            if not zc == zc:  # invalid
                continue
            # A jump to any neighbour (NaN neighbours count: the comparison is False) drops the pixel.
            if not (abs(zc - zf[r - 1, c]) <= thr[r, c]):
                continue
            if not (abs(zf[r + 1, c] - zc) <= thr[r + 1, c]):
                continue
            if not (abs(zc - zf[r, c - 1]) <= thr[r, c]):
                continue
            if not (abs(zf[r, c + 1] - zc) <= thr[r, c + 1]):
                continue
            p0 = rays[r, c, 0] * zc + t[0]
            p1 = rays[r, c, 1] * zc + t[1]
            p2 = rays[r, c, 2] * zc + t[2]
            if not (p2 > floor_m):
                continue
            if not (p0 >= lo[0] and p0 <= hi[0] and p1 >= lo[1] and p1 <= hi[1] and p2 >= lo[2] and p2 <= hi[2]):
                continue
            if normals:
                zr, zl, zd, zu = zf[r, c + 1], zf[r, c - 1], zf[r + 1, c], zf[r - 1, c]
                gx0 = (rays[r, c + 1, 0] * zr + t[0]) - (rays[r, c - 1, 0] * zl + t[0])
                gx1 = (rays[r, c + 1, 1] * zr + t[1]) - (rays[r, c - 1, 1] * zl + t[1])
                gx2 = (rays[r, c + 1, 2] * zr + t[2]) - (rays[r, c - 1, 2] * zl + t[2])
                gy0 = (rays[r + 1, c, 0] * zd + t[0]) - (rays[r - 1, c, 0] * zu + t[0])
                gy1 = (rays[r + 1, c, 1] * zd + t[1]) - (rays[r - 1, c, 1] * zu + t[1])
                gy2 = (rays[r + 1, c, 2] * zd + t[2]) - (rays[r - 1, c, 2] * zu + t[2])
                n0 = gx1 * gy2 - gx2 * gy1
                n1 = gx2 * gy0 - gx0 * gy2
                n2 = gx0 * gy1 - gx1 * gy0
                s = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
                if not (s > 1e-12):
                    continue
                n0 /= s
                n1 /= s
                n2 /= s
                if n0 * (t[0] - p0) + n1 * (t[1] - p1) + n2 * (t[2] - p2) < 0:
                    n0, n1, n2 = -n0, -n1, -n2
                nrm[n, 0] = n0
                nrm[n, 1] = n1
                nrm[n, 2] = n2
            pts[n, 0] = p0
            pts[n, 1] = p1
            pts[n, 2] = p2
            n += 1
    return n


_compiled: Any = None


def depth_to_points(
    z: Array,
    rays_world: Array,
    t: Array,
    *,
    z_min: float,
    z_max: float,
    jump_m: float,
    jump_rel: float,
    floor_m: float,
    lo: Array,
    hi: Array,
    normals: bool,
) -> tuple[Array, Array]:
    """World points (n, 3) and unit normals (n, 3) (zeros when ``normals`` is False) of a z-depth grid ``z``
    (H, W) metres with world rays ``rays_world`` (H, W, 3) from the sensor at ``t`` (3,): what
    ``DepthProjector`` keeps, row by row. Requires :data:`HAVE_NUMBA`."""
    global _compiled
    if _compiled is None:
        _compiled = numba.njit(cache=True, nogil=True)(_depth_points)
    H, W = z.shape
    pts = np.empty((max(H - 2, 0) * max(W - 2, 0), 3))
    nrm = np.zeros_like(pts)
    n = _compiled(np.ascontiguousarray(z, dtype=np.float64), rays_world, np.asarray(t, dtype=np.float64),
                  float(z_min), float(z_max), float(jump_m), float(jump_rel), float(floor_m),
                  np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64), bool(normals), pts, nrm)  # fmt: skip
    return pts[:n].copy(), nrm[:n].copy()


def _rotvecs(R: Array, out: Array) -> None:  # pragma: no cover - compiled; tested against transforms
    small = 1e-6
    for i in range(R.shape[0]):
        m00, m11, m22 = R[i, 0, 0], R[i, 1, 1], R[i, 2, 2]
        tr = m00 + m11 + m22
        p0, p1, p2, p3 = 1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22
        best, pb = 0, p0
        if p1 > pb:
            best, pb = 1, p1
        if p2 > pb:
            best, pb = 2, p2
        if p3 > pb:
            best = 3
        if best == 0:
            q0, q1, q2, q3 = p0, R[i, 2, 1] - R[i, 1, 2], R[i, 0, 2] - R[i, 2, 0], R[i, 1, 0] - R[i, 0, 1]
        elif best == 1:
            q0, q1, q2, q3 = R[i, 2, 1] - R[i, 1, 2], p1, R[i, 0, 1] + R[i, 1, 0], R[i, 0, 2] + R[i, 2, 0]
        elif best == 2:
            q0, q1, q2, q3 = R[i, 0, 2] - R[i, 2, 0], R[i, 0, 1] + R[i, 1, 0], p2, R[i, 1, 2] + R[i, 2, 1]
        else:
            q0, q1, q2, q3 = R[i, 1, 0] - R[i, 0, 1], R[i, 0, 2] + R[i, 2, 0], R[i, 1, 2] + R[i, 2, 1], p3
        n = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        q0, q1, q2, q3 = q0 / n, q1 / n, q2 / n, q3 / n
        if q0 < 0.0:
            q0, q1, q2, q3 = -q0, -q1, -q2, -q3
        # quat_wxyz_to_rotvec: normalise again, w >= 0, angle / sin(angle / 2) with its small-angle series.
        n = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        q0, q1, q2, q3 = q0 / n, q1 / n, q2 / n, q3 / n
        if q0 < 0.0:
            q0, q1, q2, q3 = -q0, -q1, -q2, -q3
        s = np.sqrt(q1 * q1 + q2 * q2 + q3 * q3)
        if s < small:
            wm = max(q0, small)
            f = 2.0 / wm * (1.0 - s * s / (3.0 * wm * wm))
        else:
            f = 2.0 * np.arctan2(s, q0) / s
        out[i, 0] = f * q1
        out[i, 1] = f * q2
        out[i, 2] = f * q3


_rotvec_kernel: Any = None


def matrix_to_rotvec(R: Array) -> Array:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3), as :func:`kinemesh_core.transforms.matrix_to_rotvec`
    (which runs where numba is missing)."""
    global _rotvec_kernel
    if not HAVE_NUMBA:
        from kinemesh_core.transforms import matrix_to_rotvec as reference

        return reference(R)
    if _rotvec_kernel is None:
        _rotvec_kernel = numba.njit(cache=True, nogil=True)(_rotvecs)
    Ra = np.asarray(R, dtype=np.float64)
    if Ra.shape[-2:] != (3, 3):
        raise ValueError(f"R must be (..., 3, 3), got {Ra.shape}")
    flat = np.ascontiguousarray(Ra.reshape(-1, 3, 3))
    out = np.empty((flat.shape[0], 3))
    _rotvec_kernel(flat, out)
    return out.reshape(*Ra.shape[:-2], 3)


def _rodrigues(rv: Array, out: Array) -> None:  # pragma: no cover - compiled; tested against transforms
    small = 1e-6
    for i in range(rv.shape[0]):
        x, y, z = rv[i, 0], rv[i, 1], rv[i, 2]
        t2 = x * x + y * y + z * z
        t = np.sqrt(t2)
        if t < small:
            a = 1.0 - t2 / 6.0
            b = 0.5 - t2 / 24.0
        else:
            a = np.sin(t) / t
            b = (1.0 - np.cos(t)) / (t * t)
        # R = I + a K + b K², K = [rv]×: rows (0, −z, y), (z, 0, −x), (−y, x, 0).
        k00, k01, k02 = 0.0, -z, y
        k10, k11, k12 = z, 0.0, -x
        k20, k21, k22 = -y, x, 0.0
        out[i, 0, 0] = (1.0 + a * k00) + b * (k00 * k00 + k01 * k10 + k02 * k20)
        out[i, 0, 1] = (0.0 + a * k01) + b * (k00 * k01 + k01 * k11 + k02 * k21)
        out[i, 0, 2] = (0.0 + a * k02) + b * (k00 * k02 + k01 * k12 + k02 * k22)
        out[i, 1, 0] = (0.0 + a * k10) + b * (k10 * k00 + k11 * k10 + k12 * k20)
        out[i, 1, 1] = (1.0 + a * k11) + b * (k10 * k01 + k11 * k11 + k12 * k21)
        out[i, 1, 2] = (0.0 + a * k12) + b * (k10 * k02 + k11 * k12 + k12 * k22)
        out[i, 2, 0] = (0.0 + a * k20) + b * (k20 * k00 + k21 * k10 + k22 * k20)
        out[i, 2, 1] = (0.0 + a * k21) + b * (k20 * k01 + k21 * k11 + k22 * k21)
        out[i, 2, 2] = (1.0 + a * k22) + b * (k20 * k02 + k21 * k12 + k22 * k22)


_rodrigues_kernel: Any = None


def rotvec_to_matrix(rotvec: Array) -> Array:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3), as :func:`kinemesh_core.transforms.rotvec_to_matrix`
    (which runs where numba is missing)."""
    global _rodrigues_kernel
    if not HAVE_NUMBA:
        from kinemesh_core.transforms import rotvec_to_matrix as reference

        return reference(rotvec)
    if _rodrigues_kernel is None:
        _rodrigues_kernel = numba.njit(cache=True, nogil=True)(_rodrigues)
    rv = np.asarray(rotvec, dtype=np.float64)
    if rv.ndim < 1 or rv.shape[-1] != 3:
        raise ValueError(f"rotvec must be (..., 3), got {rv.shape}")
    flat = np.ascontiguousarray(rv.reshape(-1, 3))
    out = np.empty((flat.shape[0], 3, 3))
    _rodrigues_kernel(flat, out)
    return out.reshape(*rv.shape[:-1], 3, 3)
