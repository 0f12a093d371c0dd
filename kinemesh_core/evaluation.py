"""Errors between a result and the ground truth (``docs/simulation.md``, *Evaluation basics*).

* :func:`calibration_errors` — per-camera rotation (degrees) and camera-centre translation (mm) errors of
  estimated ``T_world_camera`` against the truth. Both are expressed in the world frame that the floor
  markers define, so no gauge alignment is done (a calibration that puts the world elsewhere is wrong).
* :func:`mpjpe` — mean per-joint position error (mm) over frames and joints.
* :func:`surface_error` — distance (mm) from **true surface points to the predicted mesh** (point-to-
  triangle), and with ``true_faces`` also the other direction; ``symmetric`` reports the mean of both.
  The first direction answers "is the real body covered by the result"; the second "is there predicted
  surface where there is no body".
* :func:`marker_rmse` — the MHAD-style protocol: each marker is attached in the first frame to the closest
  point of the fitted surface, keeping its offset in that triangle's local frame (the offset along the
  normal, for a closest point inside a face); its expected position in later frames follows that surface
  point. Per-marker RMSE over the sequence; markers flagged as hands/feet are excluded; the summary is the
  median over markers. :func:`marker_rmse_histogram_png` draws the per-marker histogram in cm (Fig. 6 of
  the paper).
* :func:`tracking_errors` — all of the above for one simulated take against ``truth/``, predictions evaluated
  at truth times.
* :func:`sample_at_times` — linear interpolation of a time series at query times (evaluate predictions or
  dense truth at common times), with a validity mask outside the source span.

All inputs are metres / seconds; outputs are millimetres.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.transforms import rotation_angle
from kinemesh_core.typed import Array

if TYPE_CHECKING:
    from kinemesh_core.body_model import BodyModel

__all__ = [
    "KEY_ANGLES",
    "CalibrationErrors",
    "MarkerAttachment",
    "MarkerRmse",
    "SurfaceError",
    "TrackingErrors",
    "attach_markers",
    "calibration_errors",
    "follow_markers",
    "joint_angle_errors",
    "marker_rmse",
    "marker_rmse_histogram_png",
    "mpjpe",
    "per_joint_error_mm",
    "point_to_mesh_distance",
    "sample_at_times",
    "sample_poses_at_times",
    "surface_error",
    "tracking_errors",
]


# --------------------------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class CalibrationErrors:
    """Per-camera errors; ``sensor_ids`` orders the arrays."""

    sensor_ids: tuple[str, ...]
    rotation_error_deg: Array
    translation_error_mm: Array

    @property
    def rotation_error_deg_max(self) -> float:
        return float(np.max(self.rotation_error_deg))

    @property
    def translation_error_mm_max(self) -> float:
        return float(np.max(self.translation_error_mm))

    def to_dict(self) -> dict[str, object]:
        return {
            "rotation_error_deg_max": self.rotation_error_deg_max,
            "translation_error_mm_max": self.translation_error_mm_max,
            "per_sensor": {
                s: {"rotation_error_deg": float(r), "translation_error_mm": float(t)}
                for s, r, t in zip(self.sensor_ids, self.rotation_error_deg, self.translation_error_mm, strict=True)
            },
        }


def _as_T(T: ArrayLike, name: str) -> Array:
    a = np.asarray(T, dtype=np.float64)
    if a.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 transform, got shape {a.shape}")
    return a


def calibration_errors(estimated: Mapping[str, ArrayLike], truth: Mapping[str, ArrayLike]) -> CalibrationErrors:
    """Rotation and translation error of each estimated ``T_world_camera``.

    Parameters
    ----------
    estimated, truth : sensor id -> (4, 4) ``T_world_camera``. Every truth sensor must be estimated
        (a camera the calibration failed on is an error the caller reports, not a silent omission).

    Returns
    -------
    CalibrationErrors with ``rotation_error_deg`` = angle of ``R_trueᵀ R_est`` and ``translation_error_mm``
    = distance between the camera centres.
    """
    if not truth:
        raise ValueError("calibration_errors needs at least one true camera pose")
    missing = sorted(set(truth) - set(estimated))
    if missing:
        raise ValueError(f"calibration_errors: no estimate for sensors {missing} (estimated: {sorted(estimated)})")
    ids = tuple(sorted(truth))
    rot = np.empty(len(ids))
    tr = np.empty(len(ids))
    for i, s in enumerate(ids):
        Te = _as_T(estimated[s], f"estimated[{s!r}]")
        Tt = _as_T(truth[s], f"truth[{s!r}]")
        rot[i] = np.degrees(float(rotation_angle(Tt[:3, :3].T @ Te[:3, :3])))
        tr[i] = 1000.0 * float(np.linalg.norm(Te[:3, 3] - Tt[:3, 3]))
    return CalibrationErrors(sensor_ids=ids, rotation_error_deg=rot, translation_error_mm=tr)


# --------------------------------------------------------------------------------------------- joints


def _pair(pred: ArrayLike, true: ArrayLike, name: str) -> tuple[Array, Array]:
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape != t.shape or p.ndim < 2 or p.shape[-1] != 3:
        raise ValueError(
            f"{name}: predictions and truth must have the same (..., 3) shape, got {p.shape} and {t.shape}"
        )
    return p, t


def per_joint_error_mm(pred_joints: ArrayLike, true_joints: ArrayLike) -> Array:
    """(T, J) Euclidean joint errors in mm for (T, J, 3) predictions and truth (metres)."""
    p, t = _pair(pred_joints, true_joints, "per_joint_error_mm")
    return np.asarray(1000.0 * np.linalg.norm(p - t, axis=-1))


def mpjpe(pred_joints: ArrayLike, true_joints: ArrayLike, *, joints: Sequence[int] | None = None) -> float:
    """Mean per-joint position error, mm.

    Parameters
    ----------
    pred_joints, true_joints : (T, J, 3) or (J, 3) metres, same shape, same joint order.
    joints : optional subset of joint indices to average over.
    """
    e = per_joint_error_mm(pred_joints, true_joints)
    if joints is not None:
        e = e[..., list(joints)]
    if e.size == 0:
        raise ValueError("mpjpe: no joints to evaluate")
    return float(np.mean(e))


# --------------------------------------------------------------------------------------------- surfaces


def _mesh(vertices: ArrayLike, faces: ArrayLike, name: str) -> tuple[Array, NDArray[np.int64]]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name} vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name} faces must be (F, 3) integers, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise ValueError(f"{name} faces index outside the {v.shape[0]} vertices")
    return v, f.astype(np.int64)


def _closest_on_mesh(
    vertices: Array, faces: NDArray[np.int64], points: Array
) -> tuple[Array, NDArray[np.int64], Array]:
    """Closest surface points (n, 3), their triangle ids (n,), and distances (n,) (open3d, float32)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(faces, dtype=np.uint32)),
    )
    q = o3d.core.Tensor.from_numpy(np.ascontiguousarray(points, dtype=np.float32))
    ans = scene.compute_closest_points(q)
    cp = ans["points"].numpy().astype(np.float64)
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    d = np.linalg.norm(cp - points, axis=1)
    return cp, tri, d


def point_to_mesh_distance(points: ArrayLike, vertices: ArrayLike, faces: ArrayLike) -> Array:
    """(n,) distances in metres from points (n, 3) to the triangle mesh (vertices (V, 3), faces (F, 3))."""
    v, f = _mesh(vertices, faces, "point_to_mesh_distance")
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"point_to_mesh_distance: points must be (n, 3), got {p.shape}")
    return _closest_on_mesh(v, f, p)[2]


@dataclass(frozen=True)
class SurfaceError:
    """Surface distances in mm. ``truth_to_pred`` is from true surface points to the predicted mesh;
    ``pred_to_truth`` (NaN when the true faces were not given) from predicted vertices to the true mesh."""

    mean_mm: float
    median_mm: float
    p95_mm: float
    truth_to_pred_mean_mm: float
    pred_to_truth_mean_mm: float
    frames: int


def surface_error(
    pred_vertices: ArrayLike,
    pred_faces: ArrayLike,
    true_points: ArrayLike,
    *,
    true_faces: ArrayLike | None = None,
    symmetric: bool = False,
) -> SurfaceError:
    """Surface error of a predicted mesh (sequence) against the true surface.

    Parameters
    ----------
    pred_vertices : (V, 3) or (T, V, 3) metres.
    pred_faces : (F, 3) triangle indices of the predicted mesh.
    true_points : (N, 3) or (T, N, 3) true surface vertices or samples (same frames as ``pred_vertices``).
    true_faces : (G, 3) triangles of the true surface; needed for ``symmetric``.
    symmetric : if True, ``mean/median/p95`` pool both directions; else they are truth -> prediction only.
    """
    pv = np.asarray(pred_vertices, dtype=np.float64)
    tp = np.asarray(true_points, dtype=np.float64)
    if pv.ndim == 2:
        pv = pv[None]
    if tp.ndim == 2:
        tp = tp[None]
    if pv.ndim != 3 or tp.ndim != 3 or pv.shape[0] != tp.shape[0] or pv.shape[-1] != 3 or tp.shape[-1] != 3:
        raise ValueError(f"surface_error: need (T, V, 3) and (T, N, 3) with the same T, got {pv.shape} and {tp.shape}")
    if symmetric and true_faces is None:
        raise ValueError("surface_error: symmetric=True needs true_faces")
    fwd: list[Array] = []
    back: list[Array] = []
    for k in range(pv.shape[0]):
        v, f = _mesh(pv[k], pred_faces, "predicted")
        fwd.append(_closest_on_mesh(v, f, tp[k])[2])
        if true_faces is not None:
            tv, tf = _mesh(tp[k], true_faces, "true")
            back.append(_closest_on_mesh(tv, tf, pv[k])[2])
    d_f = 1000.0 * np.concatenate(fwd)
    d_b = 1000.0 * np.concatenate(back) if back else np.full(1, np.nan)
    pool = np.concatenate([d_f, d_b]) if symmetric else d_f
    return SurfaceError(
        mean_mm=float(np.mean(pool)),
        median_mm=float(np.median(pool)),
        p95_mm=float(np.percentile(pool, 95)),
        truth_to_pred_mean_mm=float(np.mean(d_f)),
        pred_to_truth_mean_mm=float(np.mean(d_b)),
        frames=int(pv.shape[0]),
    )


# --------------------------------------------------------------------------------------------- markers


@dataclass(frozen=True)
class MarkerAttachment:
    """Markers bound to a mesh: triangle ids (M,), barycentric coordinates (M, 3), and the marker's
    offset from its surface point in the triangle's local frame (M, 3): (along edge 0->1, in-plane
    perpendicular, along the face normal)."""

    triangle: NDArray[np.int64]
    barycentric: Array
    local_offset: Array


def _tri_frames(v: Array, f: NDArray[np.int64], tri: NDArray[np.int64]) -> tuple[Array, Array]:
    """Corner positions (M, 3, 3) and orthonormal frames (M, 3, 3) (rows: e1, e2, n) of the triangles."""
    c = v[f[tri]]
    e1 = c[:, 1] - c[:, 0]
    n = np.cross(e1, c[:, 2] - c[:, 0])
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-15)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)
    e2 = np.cross(n, e1)
    return c, np.stack([e1, e2, n], axis=1)


def _barycentric(c: Array, p: Array) -> Array:
    a, b, cc = c[:, 0], c[:, 1], c[:, 2]
    v0, v1, v2 = b - a, cc - a, p - a
    d00 = np.einsum("ni,ni->n", v0, v0)
    d01 = np.einsum("ni,ni->n", v0, v1)
    d11 = np.einsum("ni,ni->n", v1, v1)
    d20 = np.einsum("ni,ni->n", v2, v0)
    d21 = np.einsum("ni,ni->n", v2, v1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-30)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - w1 - w2, w1, w2], axis=1)


def attach_markers(vertices: ArrayLike, faces: ArrayLike, markers: ArrayLike) -> MarkerAttachment:
    """Bind markers (M, 3) to the closest points of a mesh (vertices (V, 3), faces (F, 3))."""
    v, f = _mesh(vertices, faces, "attach_markers")
    m = np.asarray(markers, dtype=np.float64)
    if m.ndim != 2 or m.shape[1] != 3:
        raise ValueError(f"attach_markers: markers must be (M, 3), got {m.shape}")
    cp, tri, _ = _closest_on_mesh(v, f, m)
    c, frames = _tri_frames(v, f, tri)
    bary = _barycentric(c, cp)
    # Recompute the surface point from the barycentrics (float64) so that follow() reproduces it exactly.
    sp = np.einsum("nk,nki->ni", bary, c)
    local = np.einsum("nij,nj->ni", frames, m - sp)
    return MarkerAttachment(triangle=tri, barycentric=bary, local_offset=local)


def follow_markers(attachment: MarkerAttachment, vertices: ArrayLike, faces: ArrayLike) -> Array:
    """Expected marker positions (M, 3) or (T, M, 3) for a mesh frame (V, 3) or sequence (T, V, 3)."""
    vv = np.asarray(vertices, dtype=np.float64)
    single = vv.ndim == 2
    if single:
        vv = vv[None]
    out = np.empty((vv.shape[0], attachment.triangle.shape[0], 3))
    for k in range(vv.shape[0]):
        v, f = _mesh(vv[k], faces, "follow_markers")
        c, frames = _tri_frames(v, f, attachment.triangle)
        sp = np.einsum("nk,nki->ni", attachment.barycentric, c)
        out[k] = sp + np.einsum("nji,nj->ni", frames, attachment.local_offset)
    return out[0] if single else out


@dataclass(frozen=True)
class MarkerRmse:
    """Per-marker RMSE (mm) over the sequence; ``evaluated`` flags the markers in the summary (hands and
    feet excluded). ``median_mm`` is the median over evaluated markers."""

    names: tuple[str, ...]
    rmse_mm: Array
    evaluated: NDArray[np.bool_]
    median_mm: float
    mean_mm: float
    frames: int


def marker_rmse(
    pred_vertices: ArrayLike,
    faces: ArrayLike,
    markers: ArrayLike,
    *,
    exclude: ArrayLike | None = None,
    names: Sequence[str] | None = None,
    valid: ArrayLike | None = None,
) -> MarkerRmse:
    """MHAD-style marker RMSE (the Berkeley MHAD protocol).

    Parameters
    ----------
    pred_vertices : (T, V, 3) fitted surface at the marker sample times (see :func:`sample_at_times`).
    faces : (F, 3) triangles of the fitted surface.
    markers : (T, M, 3) measured (true) marker positions, same times; NaN = marker not seen.
    exclude : (M,) bool, markers left out of the summary (hands and feet); default none.
    names : M marker names (for reports).
    valid : (T,) bool, frames to use (default all); the attachment uses the first valid frame.
    """
    pv = np.asarray(pred_vertices, dtype=np.float64)
    mk = np.asarray(markers, dtype=np.float64)
    if pv.ndim != 3 or mk.ndim != 3 or pv.shape[0] != mk.shape[0] or mk.shape[-1] != 3:
        raise ValueError(f"marker_rmse: need (T, V, 3) vertices and (T, M, 3) markers, got {pv.shape} and {mk.shape}")
    T, M = mk.shape[:2]
    ok = np.ones(T, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != (T,) or not ok.any():
        raise ValueError(f"marker_rmse: valid must be (T,) bool with at least one True, got {ok.shape}")
    ex = np.zeros(M, dtype=bool) if exclude is None else np.asarray(exclude, dtype=bool)
    if ex.shape != (M,):
        raise ValueError(f"marker_rmse: exclude must be ({M},) bool, got {ex.shape}")
    nm = tuple(names) if names is not None else tuple(f"m{i:02d}" for i in range(M))
    if len(nm) != M:
        raise ValueError(f"marker_rmse: {len(nm)} names for {M} markers")
    idx = np.flatnonzero(ok)
    first = idx[0]
    seen0 = np.all(np.isfinite(mk[first]), axis=1)
    att = attach_markers(pv[first], faces, np.where(seen0[:, None], mk[first], 0.0))
    expected = follow_markers(att, pv[idx], faces)
    err2 = np.sum((expected - mk[idx]) ** 2, axis=-1)  # (t, M)
    fin = np.isfinite(err2)
    cnt = fin.sum(axis=0)
    rmse = 1000.0 * np.sqrt(np.where(cnt > 0, np.nansum(np.where(fin, err2, 0.0), axis=0) / np.maximum(cnt, 1), np.nan))
    rmse = np.where(seen0, rmse, np.nan)
    evaluated = ~ex & np.isfinite(rmse)
    if not evaluated.any():
        raise ValueError("marker_rmse: no marker left to evaluate (all excluded or never seen)")
    return MarkerRmse(
        names=nm,
        rmse_mm=rmse,
        evaluated=evaluated,
        median_mm=float(np.median(rmse[evaluated])),
        mean_mm=float(np.mean(rmse[evaluated])),
        frames=int(idx.size),
    )


def marker_rmse_histogram_png(result: MarkerRmse, path: str | Path, *, title: str | None = None) -> Path:
    """Histogram of per-marker RMSE in cm (evaluated markers only), as in the paper's Fig. 6. Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vals_cm = result.rmse_mm[result.evaluated] / 10.0
    top = max(float(np.ceil(vals_cm.max())) if vals_cm.size else 1.0, 1.0)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    try:
        ax.hist(vals_cm, bins=[float(b) for b in np.arange(0.0, top + 0.25, 0.25)], color="#3b7dd8", edgecolor="white")
        ax.axvline(result.median_mm / 10.0, color="#d83b3b", linestyle="--", label=f"median {result.median_mm:.1f} mm")
        ax.set_xlabel("per-marker RMSE (cm)")
        ax.set_ylabel("markers")
        ax.set_title(title or f"Marker RMSE ({int(result.evaluated.sum())} markers, {result.frames} frames)")
        ax.legend()
        fig.tight_layout()
        out = Path(path)
        fig.savefig(out)
    finally:
        plt.close(fig)
    return out


# --------------------------------------------------------------------------------------------- time alignment


def sample_at_times(
    t_src_s: ArrayLike, values: ArrayLike, t_query_s: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Linearly interpolate a time series at query times.

    Parameters
    ----------
    t_src_s : (T,) increasing source times.
    values : (T, ...) samples (joints, vertices, markers).
    t_query_s : (Q,) query times.

    Returns
    -------
    (Q, ...) interpolated values (NaN outside the source span) and (Q,) bool validity.
    """
    ts = np.asarray(t_src_s, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    tq = np.asarray(t_query_s, dtype=np.float64)
    if ts.ndim != 1 or v.shape[:1] != ts.shape or ts.size < 1:
        raise ValueError(f"sample_at_times: need (T,) times and (T, ...) values, got {ts.shape} and {v.shape}")
    if ts.size > 1 and np.any(np.diff(ts) <= 0):
        raise ValueError("sample_at_times: source times must be strictly increasing")
    if tq.ndim != 1:
        raise ValueError(f"sample_at_times: query times must be (Q,), got {tq.shape}")
    eps = 1e-9
    ok = (tq >= ts[0] - eps) & (tq <= ts[-1] + eps)
    if ts.size == 1:
        out = np.broadcast_to(v[:1], (tq.size, *v.shape[1:])).copy()
    else:
        i = np.clip(np.searchsorted(ts, tq, side="right") - 1, 0, ts.size - 2)
        w = np.clip((tq - ts[i]) / (ts[i + 1] - ts[i]), 0.0, 1.0)
        w = w.reshape((-1,) + (1,) * (v.ndim - 1))
        out = (1.0 - w) * v[i] + w * v[i + 1]
    out[~ok] = np.nan
    return out, ok


def sample_poses_at_times(
    t_src_s: ArrayLike, poses: ArrayLike, t_query_s: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """SLERP each joint of a pose sequence at query times: (T,) times, (T, J, 3) rotation vectors, (Q,) queries ->
    (Q, J, 3) (NaN outside the source span) and (Q,) validity. Rotation vectors must not be interpolated
    linearly: a heading passing ±180° (a turn on the spot) gives a vector near 0 halfway, the body facing the
    other way for a frame, and the markers of that frame are a body width off."""
    from kinemesh_core.transforms import quat_slerp, quat_wxyz_to_rotvec, rotvec_to_quat_wxyz

    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[-1] != 3:
        raise ValueError(f"sample_poses_at_times: poses must be (T, J, 3), got {P.shape}")
    T = P.shape[0]
    q = rotvec_to_quat_wxyz(P)
    idx, ok = sample_at_times(t_src_s, np.arange(T, dtype=np.float64), t_query_s)  # fractional sample index
    u = np.nan_to_num(idx)
    i = np.clip(np.floor(u).astype(np.int64), 0, max(T - 2, 0))
    w = np.clip(u - i, 0.0, 1.0)[:, None]
    out = quat_wxyz_to_rotvec(quat_slerp(q[i], q[np.minimum(i + 1, T - 1)], w))
    out[~ok] = np.nan
    return out, ok


# --------------------------------------------------------------------------------------------- tracking vs truth


@dataclass(frozen=True)
class TrackingErrors:
    """Tracking result of one take against the simulator's truth (``kinemesh evaluate``'s ``tracking``).

    ``mpjpe_mm`` over the truth's regular-rate samples inside the prediction span; ``per_joint_mm`` (J,);
    ``surface`` / ``markers`` None (and the summary numbers NaN) when no vertices were given or truth has none.
    """

    mpjpe_mm: float
    per_joint_mm: Array
    surface: SurfaceError | None
    markers: MarkerRmse | None
    frames_evaluated: int
    span_s: tuple[float, float]

    @property
    def surface_error_mm_mean(self) -> float:
        return float("nan") if self.surface is None else self.surface.mean_mm

    @property
    def marker_rmse_mm_median(self) -> float:
        return float("nan") if self.markers is None else self.markers.median_mm

    def to_dict(self) -> dict[str, object]:
        return {
            "mpjpe_mm": self.mpjpe_mm,
            "marker_rmse_mm_median": self.marker_rmse_mm_median,
            "surface_error_mm_mean": self.surface_error_mm_mean,
            "frames_evaluated": self.frames_evaluated,
        }


def tracking_errors(
    truth: Any,
    take: str,
    pred_t_master_ns: ArrayLike,
    pred_joints: ArrayLike,
    *,
    pred_vertices: ArrayLike | None = None,
    pred_faces: ArrayLike | None = None,
    marker_rate_hz: float = 60.0,
    max_surface_frames: int = 120,
) -> TrackingErrors:
    """Compare a tracked sequence with the truth of ``take`` (a :class:`~kinemesh_core.simulation.truth.Truth`).

    Predictions are evaluated **at truth times**: each truth sample inside ``[pred_t[0], pred_t[-1]]`` gets the
    prediction linearly interpolated there (:func:`sample_at_times`).

    Parameters
    ----------
    truth : ``read_truth(session)``.
    take : capture name.
    pred_t_master_ns : (P,) increasing master-clock times of the predictions.
    pred_joints : (P, J, 3) joints in the world frame, the truth model's joint order.
    pred_vertices, pred_faces : (P, V, 3) fitted (deformed) surface and its (F, 3) faces, for the surface
        error (true clothed surface -> predicted mesh, :func:`surface_error`) and the MHAD marker RMSE.
    marker_rate_hz : the 480 Hz truth markers are subsampled to about this rate for the marker RMSE.
    max_surface_frames : at most this many (evenly spaced) truth surface frames for the surface error.
    """
    ct = truth.capture(take)
    tp = truth.master_ns_to_s(np.asarray(pred_t_master_ns, dtype=np.int64))
    pj = np.asarray(pred_joints, dtype=np.float64)
    if tp.ndim != 1 or tp.size < 2 or pj.shape[0] != tp.size:
        raise ValueError(f"tracking_errors: need (P >= 2,) times and (P, J, 3) joints, got {tp.shape} and {pj.shape}")
    if ct.t_s.size == 0:
        raise ValueError(f"tracking_errors: capture {take!r} has no person in view (no truth poses)")
    if pj.shape[1:] != ct.joints.shape[1:]:
        raise ValueError(f"tracking_errors: predicted joints {pj.shape[1:]} vs truth joints {ct.joints.shape[1:]}")
    sel = (ct.t_s >= tp[0]) & (ct.t_s <= tp[-1])
    if not sel.any():
        raise ValueError(
            f"tracking_errors: predictions span [{tp[0]:.3f}, {tp[-1]:.3f}] s, truth [{ct.t_s[0]:.3f}, "
            f"{ct.t_s[-1]:.3f}] s: no overlap (are the times master-clock ns?)"
        )
    pj_at, _ = sample_at_times(tp, pj, ct.t_s[sel])
    per = per_joint_error_mm(pj_at, ct.joints[sel])
    surface = None
    markers = None
    if pred_vertices is not None:
        if pred_faces is None:
            raise ValueError("tracking_errors: pred_vertices need pred_faces")
        pv = np.asarray(pred_vertices, dtype=np.float64)
        if pv.ndim != 3 or pv.shape[0] != tp.size:
            raise ValueError(f"tracking_errors: pred_vertices must be (P={tp.size}, V, 3), got {pv.shape}")
        vsel = np.flatnonzero((ct.vertex_t_s >= tp[0]) & (ct.vertex_t_s <= tp[-1]))
        if vsel.size:
            vsel = vsel[np.unique(np.linspace(0, vsel.size - 1, min(vsel.size, max_surface_frames)).astype(int))]
            pv_at, _ = sample_at_times(tp, pv, ct.vertex_t_s[vsel])
            surface = surface_error(pv_at, pred_faces, ct.vertices[vsel].astype(np.float64))
        mk = ct.markers
        if mk is not None:
            msel = np.flatnonzero((mk.t_s >= tp[0]) & (mk.t_s <= tp[-1]))
            step = max(1, round((1.0 / marker_rate_hz) / np.median(np.diff(mk.t_s)))) if mk.t_s.size > 1 else 1
            msel = msel[::step]
            if msel.size:
                pv_m, _ = sample_at_times(tp, pv, mk.t_s[msel])
                markers = marker_rmse(pv_m, pred_faces, mk.positions[msel], exclude=mk.extremity, names=mk.names)
    return TrackingErrors(
        mpjpe_mm=float(np.mean(per)),
        per_joint_mm=per.mean(axis=0),
        surface=surface,
        markers=markers,
        frames_evaluated=int(sel.sum()),
        span_s=(float(tp[0]), float(tp[-1])),
    )


# --------------------------------------------------------------------------------------------- joint angles

#: The angles the exports' acceptance compares with the truth.
KEY_ANGLES: tuple[str, ...] = (
    "knee_l_flexion",
    "knee_r_flexion",
    "hip_l_flexion",
    "hip_r_flexion",
    "elbow_l_flexion",
    "elbow_r_flexion",
)


def joint_angle_errors(
    model: BodyModel,
    pred_betas: ArrayLike,
    pred_poses: ArrayLike,
    pred_t_s: ArrayLike,
    true_betas: ArrayLike,
    true_poses: ArrayLike,
    true_t_s: ArrayLike,
    *,
    names: tuple[str, ...] = KEY_ANGLES,
) -> dict[str, float]:
    """RMS difference in degrees between the anatomical angles of a predicted and a true pose sequence.

    Angles (``kinemesh_core.angles``) are computed on each sequence with its own shape, then the true
    angles are interpolated linearly at the predicted times; predictions outside the truth's span are left
    out. Returns ``{"<angle>_rms_deg": ...}`` for each requested angle.
    """
    from .angles import joint_angles

    tp = np.asarray(pred_t_s, dtype=np.float64)
    tt = np.asarray(true_t_s, dtype=np.float64)
    pa = joint_angles(model, pred_betas, pred_poses)
    ta = joint_angles(model, true_betas, true_poses)
    if tp.shape[0] != pa.values_deg.shape[0] or tt.shape[0] != ta.values_deg.shape[0]:
        raise ValueError("joint_angle_errors: times and poses must have the same length")
    inside = (tp >= tt[0]) & (tp <= tt[-1])
    if not inside.any():
        raise ValueError("joint_angle_errors: the prediction does not overlap the truth in time")
    out: dict[str, float] = {}
    for name in names:
        i = pa.names.index(name)
        truth = np.interp(tp[inside], tt, ta.values_deg[:, i])
        err = pa.values_deg[inside, i] - truth
        out[f"{name}_rms_deg"] = float(np.sqrt(np.mean(err * err)))
    return out
