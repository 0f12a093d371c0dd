"""Axis identification and grid matching: label every detected marker.

The detected floor markers of one camera (3D, camera frame, on its floor plane) form a square lattice with
the grid spacing. Its in-plane direction comes from neighbour vectors (mod 90 degrees). A rough world frame
is then a choice of x direction among the four lattice directions, y = z x x (right-handed, z the floor
normal pointing up, i.e. toward the camera: a camera always sees the floor from above) and an origin on the
lattice. Every such hypothesis is scored against the layout of :class:`~kinemesh_core.marker_grid.MarkerGrid`:
+1 per detection that lands on a grid marker (+2 on an axis marker: those positions are distinctive), -1 per
detection that lands nowhere, -1 per marker the hypothesis predicts in view (inside the image, in depth range,
not behind a foreground object) that was not detected. The grid alone is periodic and
symmetric; the axis markers (half-way between grid markers, different counts on x and y) break the symmetry.
A labelling is accepted only when it is unambiguous: a clear margin over the runner-up, and at least
``min_axis_markers`` axis markers matched unless the margin is larger still (``min_margin_without_axis``). Mirrored hypotheses (y = -z x x) are scored too, only to diagnose a layout
whose axis markers are on the wrong lines.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.calibration.geometry import Plane
from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.transforms import invert_transform, make_transform
from kinemesh_core.typed import Array


@dataclass(frozen=True)
class MatchOptions:
    """Tolerances for grid matching (fractions of the grid spacing unless named otherwise)."""

    match_tolerance: float = 0.2
    refine_tolerance_m: float = 0.06
    missing_weight: float = 1.0
    unmatched_weight: float = 1.0
    axis_weight: float = 2.0
    min_margin: float = 2.0
    min_axis_markers: int = 1
    min_margin_without_axis: float = 3.0
    min_matched_fraction: float = 0.5
    n_candidates: int = 6
    max_ir_range_m: float = 8.0
    min_predicted_area_px: float = 2.0
    full_evidence_area_px: float = 5.0
    second_pass_margin: float = 8.0
    candidate_window: float = 8.0
    image_margin_px: float = 6.0
    occlusion_m: float = 0.08


@dataclass(frozen=True)
class GridMatch:
    """Outcome of matching one camera's markers to the grid.

    ``labels`` (n,) gives each detection's index into ``grid.all_points_world()`` (-1: unmatched);
    ``T_world_camera`` is the rough pose from the lattice frame refined by a rigid fit of the matched 3D
    points. On failure ``T_world_camera`` is None and ``reason`` is a code (``too_few_markers``,
    ``no_lattice``, ``spacing_mismatch``, ``axis_markers_not_seen``, ``ambiguous``, ``mirrored_layout``) with
    ``detail`` in words. ``candidates`` keeps the best few placements (score, labels, pose), best first, also
    when the match is ambiguous, so that other cameras can pick the one consistent with them.
    """

    labels: NDArray[np.int64]
    T_world_camera: Array | None
    reason: str = ""
    detail: str = ""
    n_axis_matched: int = 0
    score: float = 0.0
    runner_up_score: float = float("-inf")
    spacing_measured_m: float = float("nan")
    candidates: tuple[tuple[float, NDArray[np.int64], Array], ...] = ()

    @property
    def ok(self) -> bool:
        return self.T_world_camera is not None


def kabsch(src: Array, dst: Array) -> Array:
    """Rigid T (4, 4) minimising sum |T src_i - dst_i|^2; src, dst : (n >= 3, 3)."""
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or len(a) < 3:
        raise ValueError(f"kabsch needs two (n >= 3, 3) arrays of equal shape, got {a.shape} and {b.shape}")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)))])
    R = Vt.T @ D @ U.T
    return make_transform(R, cb - R @ ca)


def _plane_basis(n: Array) -> tuple[Array, Array]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def _best_offset(a: Array) -> float:
    """Fractional lattice offset explaining most coordinates (a in spacing units)."""
    cands = a - np.round(a)
    counts = [np.sum(np.abs((a - c) - np.round(a - c)) < 0.15) for c in cands]
    return float(cands[int(np.argmax(counts))])


def match_grid(
    points_camera: Array,
    pixels: Array,
    floor: Plane,
    grid: MarkerGrid,
    intrinsics: CameraIntrinsics,
    background_depth_m: Array | None = None,
    options: MatchOptions | None = None,
) -> GridMatch:
    """Label detected floor markers with grid/axis marker indices and estimate a rough pose.

    Parameters
    ----------
    points_camera : (n, 3) marker positions in the camera frame (on or near ``floor``).
    pixels : (n, 2) their centroids (used only for bookkeeping; predictions use ``intrinsics``).
    floor : the camera's floor plane (normal toward the camera).
    grid : the marker layout.
    background_depth_m : (H, W) static depth (metres, NaN invalid) used to excuse markers hidden behind
        a foreground object from the "predicted but missing" penalty.
    """
    opts = options or MatchOptions()
    P = np.asarray(points_camera, dtype=np.float64).reshape(-1, 3)
    n = len(P)
    empty = np.full(n, -1, dtype=np.int64)
    if n < 3:
        return GridMatch(empty, None, "too_few_markers", f"only {n} floor marker(s) detected")
    s = grid.spacing_m
    nrm = floor.normal
    e1, e2 = _plane_basis(nrm)
    q = P - (floor.distance(P))[:, None] * nrm
    q2 = np.stack([q @ e1, q @ e2], axis=1)

    from scipy.spatial import cKDTree

    tree = cKDTree(q2)
    dnn, _ = tree.query(q2, k=2)
    spacing_measured = float(np.median(dnn[:, 1]))
    pairs = np.array(sorted(tree.query_pairs(1.3 * s)), dtype=np.int64).reshape(-1, 2)
    vec = q2[pairs[:, 1]] - q2[pairs[:, 0]] if len(pairs) else np.zeros((0, 2))
    ln = np.linalg.norm(vec, axis=1)
    lattice = ((ln > 0.8 * s) & (ln < 1.2 * s)) | ((ln > 0.4 * s) & (ln < 0.6 * s))
    if not np.any(lattice):
        if np.isfinite(spacing_measured) and abs(spacing_measured - s) > 0.15 * s:
            return GridMatch(
                empty,
                None,
                "spacing_mismatch",
                f"neighbouring markers are {spacing_measured * 1000:.0f} mm apart but the grid layout says "
                f"{s * 1000:.0f} mm",
                spacing_measured_m=spacing_measured,
            )
        return GridMatch(empty, None, "no_lattice", "no two markers are one grid spacing apart")
    theta = np.arctan2(vec[lattice, 1], vec[lattice, 0])
    phi = float(np.angle(np.mean(np.exp(4j * theta)))) / 4.0
    u = np.cos(phi) * e1 + np.sin(phi) * e2
    model = grid.all_points_world()
    n_grid = grid.rows * grid.cols
    model_tree = cKDTree(model[:, :2])
    tol = opts.match_tolerance * s
    c0 = q2[0]
    origin_plane = -floor.offset * nrm  # foot of the camera centre on the floor
    c0_3d = origin_plane + c0[0] * e1 + c0[1] * e2

    lo_a, hi_a = opts.min_predicted_area_px, opts.full_evidence_area_px
    edges = np.array([lo_a, 3.0, 4.0, 6.0, 10.0, np.inf])

    def ramp(area: Array) -> Array:
        return np.clip((area - lo_a) / (hi_a - lo_a), 0.0, 1.0)

    detect_prob = ramp
    for pass_ in range(2):
        best_score = -np.inf
        best_rows: tuple[Array, NDArray[np.bool_], NDArray[np.bool_]] | None = None
        hyps: list[tuple[float, Array, Array, Array, NDArray[np.int64], NDArray[np.bool_]]] = []
        scores_proper: list[float] = []
        scores_mirror: list[float] = []
        for mirror in (False, True):
            for k in range(4):
                ang = k * np.pi / 2.0
                x_dir = np.cos(ang) * u + np.sin(ang) * np.cross(nrm, u)
                y_dir = np.cross(nrm, x_dir) * (-1.0 if mirror else 1.0)
                a = (q2 - c0) @ np.array([x_dir @ e1, x_dir @ e2]) / s
                b = (q2 - c0) @ np.array([y_dir @ e1, y_dir @ e2]) / s
                oa0, ob0 = _best_offset(a), _best_offset(b)
                ia = np.arange(np.floor(a.min() - oa0) - grid.cols, np.ceil(a.max() - oa0) + 2, 0.5)
                ib = np.arange(np.floor(b.min() - ob0) - grid.rows, np.ceil(b.max() - ob0) + 2, 0.5)
                OA2, OB2 = np.meshgrid(ia + oa0, ib + ob0, indexing="ij")
                OA, OB = OA2.ravel(), OB2.ravel()
                X = (a[None, :] - OA[:, None]) * s
                Y = (b[None, :] - OB[:, None]) * s
                dist, idx = model_tree.query(np.stack([X.ravel(), Y.ravel()], axis=1))
                dist = dist.reshape(X.shape)
                idx = idx.reshape(X.shape)
                hit = dist < tol
                matched_model = np.zeros((len(OA), len(model)), dtype=bool)
                rows = np.repeat(np.arange(len(OA)), n).reshape(X.shape)
                matched_model[rows[hit], idx[hit]] = True
                # Predicted visibility of every model marker under each hypothesis.
                pc = (
                    c0_3d[None, None, :]
                    + (OA[:, None, None] * s + model[None, :, 0:1]) * x_dir[None, None, :]
                    + (OB[:, None, None] * s + model[None, :, 1:2]) * y_dir[None, None, :]
                )
                z = pc[..., 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    uv = intrinsics.project(np.where(z[..., None] > 1e-3, pc, np.nan))
                m = opts.image_margin_px
                # A marker is detectable where its blob is big enough (it shrinks with distance and grazing view);
                # IR sees farther than the depth range.
                rng = np.linalg.norm(pc, axis=-1)
                with np.errstate(divide="ignore", invalid="ignore"):
                    cos_inc = np.abs(pc @ nrm) / rng
                    area = np.pi / 4.0 * (intrinsics.fx * grid.marker_diameter_m / z) ** 2 * cos_inc
                # Small far blobs are missed often: their absence is weak evidence. Weight = the probability of
                # detecting a blob of that size (first pass: a ramp; second: measured on this camera).
                weight = detect_prob(np.nan_to_num(area))
                vis = (
                    (z > intrinsics.min_depth_m)
                    & (z < opts.max_ir_range_m)
                    & (weight > 0)
                    & (uv[..., 0] >= m)
                    & (uv[..., 0] <= intrinsics.width - 1 - m)
                    & (uv[..., 1] >= m)
                    & (uv[..., 1] <= intrinsics.height - 1 - m)
                )
                if background_depth_m is not None:
                    uvc = np.where(vis[..., None], uv, 0.0)
                    ui = np.clip(np.round(uvc[..., 0]).astype(np.int64), 0, intrinsics.width - 1)
                    vi = np.clip(np.round(uvc[..., 1]).astype(np.int64), 0, intrinsics.height - 1)
                    bg = background_depth_m[vi, ui]
                    occluded = np.isfinite(bg) & (bg < z - opts.occlusion_m)
                    vis &= ~occluded
                missing = np.where(vis & ~matched_model, weight, 0.0).sum(axis=1)
                unexplained = n - hit.sum(axis=1)
                score = (
                    matched_model[:, :n_grid].sum(axis=1)
                    + opts.axis_weight * matched_model[:, n_grid:].sum(axis=1)
                    - opts.missing_weight * missing
                    - opts.unmatched_weight * unexplained
                )
                order = np.argsort(-score)
                (scores_mirror if mirror else scores_proper).extend(score[order[:2]].tolist())
                if not mirror and score[order[0]] > best_score:
                    jb = int(order[0])
                    best_score = float(score[jb])
                    best_rows = (np.nan_to_num(area[jb]), vis[jb] | matched_model[jb], matched_model[jb])
                if not mirror:
                    for j in order[: opts.n_candidates]:
                        hyps.append((float(score[j]), x_dir, y_dir, np.array([OA[j], OB[j]]), idx[j], hit[j]))
        if pass_ == 0:
            # A clear first-pass decision with axis markers in it cannot change: skip the second pass.
            sp = sorted(scores_proper, reverse=True)
            best_axis = best_rows is not None and bool(best_rows[2][n_grid:].any())
            if best_rows is None or (best_axis and len(sp) > 1 and sp[0] - sp[1] >= opts.second_pass_margin):
                break
            # Detection rate of grid markers by predicted blob size under the best placement (any of the
            # grid's symmetric placements gives the same rates), made non-decreasing with size.
            ar, vi_, ma = best_rows[0][:n_grid], best_rows[1][:n_grid], best_rows[2][:n_grid]
            rates = []
            for lo_e, hi_e in itertools.pairwise(edges):
                sel = vi_ & (ar >= lo_e) & (ar < hi_e)
                mid = lo_e + 1.0 if np.isinf(hi_e) else 0.5 * (lo_e + hi_e)
                rates.append(
                    (ma[sel].sum() + 0.5) / (sel.sum() + 1.0) if sel.sum() >= 3 else float(ramp(np.array(mid)))
                )
            table = np.maximum.accumulate(np.clip(np.array(rates), 0.0, 1.0))

            def measured(area: Array, table: Array = table) -> Array:
                k = np.clip(np.searchsorted(edges, area, side="right") - 1, 0, len(table) - 1)
                return np.where(area >= lo_a, table[k], 0.0)

            detect_prob = measured
    scores_proper.sort(reverse=True)
    scores_mirror.sort(reverse=True)
    hyps.sort(key=lambda h: -h[0])

    def refine(
        h: tuple[float, Array, Array, Array, NDArray[np.int64], NDArray[np.bool_]],
    ) -> tuple[NDArray[np.int64], Array]:
        """Labels and pose of a hypothesis: lattice frame, rigid fit of the matched 3D points, re-labelling."""
        _, xd, yd, ol, idx_h, hit_h = h
        lab = _dedupe(np.where(hit_h, idx_h, -1).astype(np.int64), q2, c0, xd, yd, e1, e2, ol, s, model)
        o_cam = c0_3d + ol[0] * s * xd + ol[1] * s * yd
        T_h = invert_transform(make_transform(np.stack([xd, yd, nrm], axis=1), o_cam))
        for _ in range(2):
            good = lab >= 0
            if good.sum() < 3:
                break
            T_h = kabsch(P[good], model[lab[good]])
            pw = P @ T_h[:3, :3].T + T_h[:3, 3]
            d, ii = model_tree.query(pw[:, :2])
            ok = (d < opts.refine_tolerance_m) & (np.abs(pw[:, 2]) < opts.refine_tolerance_m)
            lab = _dedupe_by_distance(np.where(ok, ii, -1).astype(np.int64), d)
        return lab, T_h

    score = hyps[0][0]
    cands = tuple((h[0], *refine(h)) for h in hyps[: opts.n_candidates] if h[0] >= score - opts.candidate_window)
    runner = scores_proper[1] if len(scores_proper) > 1 else float("-inf")
    labels, T = cands[0][1], cands[0][2]
    n_axis = int(np.sum(labels >= n_grid))
    if scores_mirror and scores_mirror[0] > score + opts.min_margin:
        return GridMatch(
            empty,
            None,
            "mirrored_layout",
            "the markers fit the layout only mirrored: the x-axis and y-axis markers seem swapped "
            f"(the x axis needs {grid.axis_x_count}, the y axis {grid.axis_y_count}; y points to the left of x "
            "seen from above)",
            n_axis,
            score,
            scores_mirror[0],
            spacing_measured,
        )
    # Without a recognised axis marker the origin can still be certain: every other placement would put
    # axis markers in view where none is seen (e.g. the origin corner is beyond the sensor's range).
    # Demand a larger margin then; the joint refinement cross-checks such a camera against the others.
    if n_axis < opts.min_axis_markers and score - runner < opts.min_margin_without_axis:
        return GridMatch(
            empty,
            None,
            "axis_markers_not_seen",
            f"only {n_axis} axis marker(s) recognised (need {opts.min_axis_markers})",
            n_axis,
            score,
            runner,
            spacing_measured,
            cands,
        )
    if score - runner < opts.min_margin:
        return GridMatch(
            empty,
            None,
            "ambiguous",
            f"the markers fit two grid placements about equally well (scores {score:.0f} and {runner:.0f})",
            n_axis,
            score,
            runner,
            spacing_measured,
            cands,
        )
    n_matched = int(np.sum(labels >= 0))
    if n_matched < 3:
        return GridMatch(empty, None, "too_few_markers", "fewer than 3 markers match the grid", n_axis, score, runner)
    if n_matched < opts.min_matched_fraction * n:
        return GridMatch(
            empty,
            None,
            "not_a_grid",
            f"only {n_matched} of {n} bright floor spots fit the grid layout",
            n_axis,
            score,
            runner,
            spacing_measured,
        )
    n_axis = int(np.sum(labels >= n_grid))
    return GridMatch(labels, T, "", "", n_axis, score, runner, spacing_measured, cands)


def _dedupe_by_distance(labels: NDArray[np.int64], dist: Array) -> NDArray[np.int64]:
    """Where two detections claim one marker, keep the closer one."""
    out = labels.copy()
    for lab in np.unique(labels[labels >= 0]):
        who = np.nonzero(labels == lab)[0]
        if len(who) > 1:
            keep = who[int(np.argmin(dist[who]))]
            out[who[who != keep]] = -1
    return out


def _dedupe(
    labels: NDArray[np.int64],
    q2: Array,
    c0: Array,
    x_dir: Array,
    y_dir: Array,
    e1: Array,
    e2: Array,
    o_lat: Array,
    s: float,
    model: Array,
) -> NDArray[np.int64]:
    X = ((q2 - c0) @ np.array([x_dir @ e1, x_dir @ e2]) / s - o_lat[0]) * s
    Y = ((q2 - c0) @ np.array([y_dir @ e1, y_dir @ e2]) / s - o_lat[1]) * s
    safe = np.clip(labels, 0, None)
    d = np.hypot(X - model[safe, 0], Y - model[safe, 1])
    return _dedupe_by_distance(labels, d)


def marker_name(grid: MarkerGrid, index: int) -> str:
    """Human name of a marker index: ``r3c4`` for grid markers, ``x1``/``y2`` for axis markers (1-based)."""
    n_grid = grid.rows * grid.cols
    if index < 0 or index >= n_grid + grid.axis_x_count + grid.axis_y_count:
        raise ValueError(f"marker index {index} is outside this grid")
    if index < n_grid:
        return f"r{index // grid.cols}c{index % grid.cols}"
    k = index - n_grid
    if k < grid.axis_x_count:
        return f"x{k + 1}"
    return f"y{k - grid.axis_x_count + 1}"
