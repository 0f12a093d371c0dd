"""The calibration pipeline: IR + depth frames of every camera -> :class:`CalibrationResult` (``docs/calibration.md``).

Per camera: detect markers in every frame and merge them (:mod:`.detection`), take the median depth of the
frames, fit the floor around the markers and place each marker on its local floor plane (:mod:`.geometry`),
label the markers from the axis markers and the grid (:mod:`.matching`), rigid fit. Then all cameras are
refined together (:mod:`.solve`), outliers are dropped, a leave-markers-out check is run, and every camera
gets a verdict with plain-language advice (:mod:`.report`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.calibration.detection import (
    DetectionOptions,
    FrameDetections,
    MergedDetections,
    detect_blobs,
    merge_frames,
)
from kinemesh_core.calibration.geometry import (
    GeometryOptions,
    Plane,
    annulus_points,
    dominant_plane,
    floor_plane_from_annuli,
    marker_positions,
    median_depth_m,
)
from kinemesh_core.calibration.matching import GridMatch, MatchOptions, kabsch, marker_name, match_grid
from kinemesh_core.calibration.report import (
    CalibrationResult,
    CameraCalibration,
    HeldOutCheck,
    MarkerObservation,
    MarkerReport,
    RejectedCandidate,
    Verdict,
    worst,
)
from kinemesh_core.calibration.solve import (
    Observations,
    SolveOptions,
    floor_residuals_mm,
    reprojection_px,
    solve_cameras,
)
from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.transforms import invert_transform
from kinemesh_core.typed import Array


@dataclass(frozen=True, eq=False)
class CameraCapture:
    """Frames of one static camera: IR and depth share pixels (time-of-flight sensor).

    ir : (F, H, W) IR intensities; depth_mm : (F, H, W) uint16 z-depth in mm, 0 = invalid.
    """

    sensor_id: str
    intrinsics: CameraIntrinsics
    ir: NDArray[np.generic]
    depth_mm: NDArray[np.generic]

    def __post_init__(self) -> None:
        ir = np.asarray(self.ir)
        dm = np.asarray(self.depth_mm)
        if ir.ndim == 2:
            ir = ir[None]
        if dm.ndim == 2:
            dm = dm[None]
        shape = (self.intrinsics.height, self.intrinsics.width)
        if ir.ndim != 3 or ir.shape[1:] != shape or ir.shape[0] < 1:
            raise ValueError(f"camera {self.sensor_id}: ir must be (F, {shape[0]}, {shape[1]}), got {ir.shape}")
        if dm.shape != ir.shape:
            raise ValueError(f"camera {self.sensor_id}: depth_mm {dm.shape} must match ir {ir.shape}")
        object.__setattr__(self, "ir", ir)
        object.__setattr__(self, "depth_mm", dm)


@dataclass(frozen=True)
class CalibrationOptions:
    """Everything tunable, with the thresholds behind each verdict (mm, degrees, counts)."""

    detection: DetectionOptions = field(default_factory=DetectionOptions)
    geometry: GeometryOptions = field(default_factory=GeometryOptions)
    matching: MatchOptions = field(default_factory=MatchOptions)
    solve: SolveOptions = field(default_factory=SolveOptions)
    min_markers: int = 4
    good_markers: int = 12
    good_rms_mm: float = 3.0
    fail_rms_mm: float = 15.0
    good_held_out_mm: float = 5.0
    outlier_mm: float = 8.0
    min_coverage: float = 0.08
    max_capture_shift_px: float = 0.6
    held_out_folds: int = 5
    joint: bool = True


@dataclass(frozen=True, eq=False)
class CameraObservation:
    """What one camera's frames say before any pose is solved (shared with check mode)."""

    sensor_id: str
    intrinsics: CameraIntrinsics
    n_frames: int
    merged: MergedDetections
    pixels: Array  # (n, 2) accepted floor markers
    points_camera: Array  # (n, 3)
    radii_px: Array
    floor: Plane | None
    view_plane: Plane | None
    background_depth_m: Array
    rejected: tuple[RejectedCandidate, ...]
    capture_shift_px: float
    depth_measured: NDArray[np.bool_]  # (n,) False where the marker was placed on the floor plane (no depth)


def observe_camera(capture: CameraCapture, options: CalibrationOptions | None = None) -> CameraObservation:
    """Detect, merge, and place one camera's markers in 3D (camera frame) on its floor."""
    opts = options or CalibrationOptions()
    cam = capture.intrinsics
    frames = [detect_blobs(capture.ir[i], opts.detection) for i in range(capture.ir.shape[0])]
    merged = merge_frames(frames, opts.detection)
    depth = median_depth_m(capture.depth_mm)
    rays = cam.pixel_grid_rays()
    rejected: list[RejectedCandidate] = []
    for f in frames[:1]:
        rejected += [RejectedCandidate(c, r) for c, r in f.rejected]
    if merged.transient:
        rejected.append(RejectedCandidate((float("nan"), float("nan")), f"{merged.transient} transient spot(s)"))
    cents = np.array([m.centroid_px for m in merged.markers]).reshape(-1, 2)
    radii = np.array([m.radius_px for m in merged.markers])
    capture_shift = _capture_shift_px(frames)
    floor = floor_plane_from_annuli(annulus_points(depth, rays, cents, radii, opts.geometry), opts.geometry)
    view_plane = floor if floor is not None else dominant_plane(depth, rays)
    pts = marker_positions(depth, cam, rays, cents, radii, floor, opts.geometry) if floor is not None else []
    keep = np.zeros(len(cents), dtype=bool)
    P = np.zeros((len(cents), 3))
    measured = np.zeros(len(cents), dtype=bool)
    for i, mp in enumerate(pts):
        if mp.position_camera is None:
            rejected.append(RejectedCandidate((float(cents[i, 0]), float(cents[i, 1])), mp.reason))
        else:
            keep[i] = True
            P[i] = mp.position_camera
            measured[i] = not mp.from_floor_plane
    return CameraObservation(
        capture.sensor_id,
        cam,
        capture.ir.shape[0],
        merged,
        cents[keep],
        P[keep],
        radii[keep],
        floor,
        view_plane,
        depth,
        tuple(rejected),
        capture_shift,
        measured[keep],
    )


def _capture_shift_px(frames: list[FrameDetections]) -> float:
    """Largest median shift (px) of the blobs of any frame against the first frame's nearest blobs.

    A static camera gives ~0.1 px (centroid noise); a camera bumped during the capture shifts all its markers
    coherently. Medians keep a person walking through (blobs appearing and vanishing) from counting.
    """
    from scipy.spatial import cKDTree

    ref = np.array([b.centroid_px for b in frames[0].blobs]).reshape(-1, 2)
    if len(ref) < 3:
        return 0.0
    tree = cKDTree(ref)
    worst_shift = 0.0
    for f in frames[1:]:
        c = np.array([b.centroid_px for b in f.blobs]).reshape(-1, 2)
        if len(c) < 3:
            continue
        d, _ = tree.query(c)
        worst_shift = max(worst_shift, float(np.median(d)))
    return worst_shift


@dataclass(eq=False)
class _Cam:
    obs: CameraObservation
    match: GridMatch | None = None
    T: Array | None = None
    fail: str = ""
    fail_advice: str = ""
    issues: list[str] = field(default_factory=list)
    advice: list[str] = field(default_factory=list)


def _direction_hint(obs: CameraObservation, grid: MarkerGrid, T: Array | None) -> str:
    """Which way to turn the camera so it sees more of the grid, in words."""
    cam = obs.intrinsics
    if T is not None:
        T_cw = invert_transform(T)
        c = T_cw[:3, :3] @ grid.centre_world + T_cw[:3, 3]
        if c[2] <= 0:
            return "turn it toward the marker grid (the grid is behind it)"
        u, v = cam.project(c[None])[0]
    elif len(obs.pixels):
        u, v = obs.pixels.mean(axis=0)
    else:
        return "turn it down toward the marker grid on the floor"
    du, dv = (u - cam.cx) / cam.width, (v - cam.cy) / cam.height
    if abs(dv) >= abs(du) and dv > 0.15:
        return "turn it down toward the floor"
    if abs(dv) >= abs(du) and dv < -0.15:
        return "tilt it up a little toward the grid"
    if du > 0.15:
        return "turn it to the right, toward the grid"
    if du < -0.15:
        return "turn it to the left, toward the grid"
    return "move it back or higher so more of the grid is in view"


def _no_marker_advice(obs: CameraObservation) -> tuple[str, str]:
    sid = obs.sensor_id
    plane = obs.view_plane
    if plane is None:
        return (
            "faces_away",
            f"camera {sid} sees no floor and no markers: it appears to face away from the floor (or its view is "
            "blocked). Point it down toward the middle of the marker grid",
        )
    # Floor normal in camera coordinates: "up" in the image is -y.
    up = -float(plane.normal[1])
    if up < -0.3:
        return (
            "upside_down",
            f"camera {sid} sees the floor at the top of its image: it appears upside down. Mount it upright "
            "and point it at the marker grid",
        )
    return (
        "no_markers",
        f"camera {sid} sees the floor but no markers: turn it toward the marker grid and check that nothing "
        "covers the markers",
    )


def calibrate(
    captures: Sequence[CameraCapture], grid: MarkerGrid, options: CalibrationOptions | None = None
) -> CalibrationResult:
    """Calibrate a rig from each camera's calibration frames.

    Parameters
    ----------
    captures : one :class:`CameraCapture` per camera (a few frames each; more frames average noise down).
    grid : the floor layout (a bundled layout or a YAML file, ``kinemesh_core.calibration.grids``).
    options : thresholds and tolerances.

    Returns
    -------
    CalibrationResult with a verdict per camera and overall. Expected failures (too few markers, no axis
    markers, a camera facing away, a moved camera...) are verdicts with advice, never exceptions.
    """
    t_start = time.perf_counter()
    opts = options or CalibrationOptions()
    if not captures:
        raise ValueError("calibrate needs at least one camera capture")
    ids = [c.sensor_id for c in captures]
    if len(set(ids)) != len(ids):
        raise ValueError(f"camera ids must be unique, got {ids}")
    model = grid.all_points_world()
    n_grid = grid.rows * grid.cols
    cams = [_Cam(observe_camera(c, opts)) for c in captures]
    min_pts = max(3, opts.min_markers)

    for st in cams:
        ob, sid = st.obs, st.obs.sensor_id
        n_bright = len(ob.merged.markers)
        if n_bright == 0:
            st.fail, st.fail_advice = _no_marker_advice(ob)
            continue
        if ob.capture_shift_px > opts.max_capture_shift_px:
            st.fail = "moved_during_capture"
            st.fail_advice = (
                f"camera {sid} moved during the calibration capture (markers shifted {ob.capture_shift_px:.1f} px "
                "from one frame to another): fix its mount and capture again"
            )
            continue
        if ob.floor is None:
            st.fail = "no_floor"
            st.fail_advice = (
                f"camera {sid} sees {n_bright} bright spot(s) but no valid floor depth around them: "
                "check that the floor is within 0.5-4.5 m of the camera and the markers lie flat on it"
            )
            continue
        if len(ob.pixels) < min_pts:
            st.fail = "too_few_markers"
            st.fail_advice = (
                f"camera {sid} sees only {len(ob.pixels)} marker(s) (needs at least {opts.min_markers}, "
                f"{opts.good_markers}+ for a good calibration): {_direction_hint(ob, grid, None)}"
            )
            continue
        m = match_grid(ob.points_camera, ob.pixels, ob.floor, grid, ob.intrinsics, ob.background_depth_m,
                       opts.matching)  # fmt: skip
        st.match = m
        if not m.ok:
            st.fail = m.reason
            st.fail_advice = _match_advice(sid, m, grid, len(ob.pixels))
            continue
        n_used = int(np.sum(m.labels >= 0))
        if n_used < opts.min_markers:
            st.fail = "too_few_markers"
            st.fail_advice = (
                f"camera {sid} sees only {n_used} marker(s) that fit the grid (needs at least {opts.min_markers}): "
                f"{_direction_hint(ob, grid, m.T_world_camera)}"
            )
            continue
        st.T = m.T_world_camera

    _confirm_unanchored(cams, grid)

    # Joint refinement of every camera that has a rough pose.
    live = [i for i, st in enumerate(cams) if st.T is not None]
    sol_T: dict[int, Array] = {}
    markers_est = model.copy()
    bias: dict[int, float] = {}
    obs_all: Observations | None = None
    outlier: dict[tuple[int, int], str] = {}
    if live:
        cam_l, mk_l, px_l, dz_l = [], [], [], []
        for k, i in enumerate(live):
            st = cams[i]
            assert st.match is not None
            lab = st.match.labels
            sel = lab >= 0
            cam_l.append(np.full(int(sel.sum()), k))
            mk_l.append(lab[sel])
            px_l.append(st.obs.pixels[sel])
            dz_l.append(np.where(st.obs.depth_measured[sel], st.obs.points_camera[sel, 2], np.nan))
        obs_all = Observations(
            np.concatenate(cam_l).astype(np.int64),
            np.concatenate(mk_l).astype(np.int64),
            np.concatenate(px_l),
            np.concatenate(dz_l),
            np.ones(sum(len(c) for c in cam_l)),
        )
        # Per-camera rigid refinement first (fixed markers), then jointly with marker positions free.
        T_init = np.stack([cams[i].T for i in live])  # type: ignore[misc]
        intr = [cams[i].obs.intrinsics for i in live]
        keep = np.ones(len(obs_all.camera), dtype=bool)
        sol = solve_cameras(T_init, intr, obs_all, model, free_markers=False, options=opts.solve)
        for _ in range(2):
            sub = obs_all.subset(keep)
            sol = solve_cameras(sol.T_world_camera, intr, sub, model, free_markers=opts.joint, options=opts.solve)
            res = np.concatenate([
                floor_residuals_mm(sol.T_world_camera[k], intr[k], obs_all.pixel[obs_all.camera == k],
                                   sol.markers_world[obs_all.marker[obs_all.camera == k]])
                for k in range(len(live))
            ])  # fmt: skip
            # Observations are ordered by camera, so ``res`` lines up with obs_all.
            new_keep = res < opts.outlier_mm
            if np.array_equal(new_keep, keep) or new_keep.sum() < 3:
                break
            keep = new_keep
        for j in np.nonzero(~keep)[0]:
            outlier[(int(obs_all.camera[j]), int(obs_all.marker[j]))] = (
                f"disagrees with the fit by {res[j]:.0f} mm (a moved marker or a reflection?)"
            )
        markers_est = sol.markers_world
        for k, i in enumerate(live):
            sol_T[i] = sol.T_world_camera[k]
            bias[i] = float(sol.depth_bias_m[k])
        obs_used = obs_all.subset(keep)
        held = _held_out(live, cams, obs_used, sol.T_world_camera, intr, model, opts)
    else:
        held = {}

    # Per-camera report.
    results: list[CameraCalibration] = []
    all_res: list[Array] = []
    per_marker: dict[int, list[float]] = {}
    for i, st in enumerate(cams):
        ob, sid = st.obs, st.obs.sensor_id
        rej = list(ob.rejected)
        if i not in sol_T:
            results.append(_failed_camera(st, rej))
            continue
        assert st.match is not None and obs_all is not None
        k = live.index(i)
        T = sol_T[i]
        lab = st.match.labels
        for j in np.nonzero(lab < 0)[0]:
            rej.append(RejectedCandidate((float(ob.pixels[j, 0]), float(ob.pixels[j, 1])), "not at a grid position"))
        g = np.nonzero(lab >= 0)[0]
        mk = lab[g]
        res = floor_residuals_mm(T, ob.intrinsics, ob.pixels[g], markers_est[mk])
        rpx = reprojection_px(T, ob.intrinsics, ob.pixels[g], markers_est[mk])
        T_cw = invert_transform(T)
        zpred = (markers_est[mk] @ T_cw[:3, :3].T + T_cw[:3, 3])[:, 2]
        dres = (ob.points_camera[g, 2] - zpred - bias[i]) * 1000.0
        used = np.array([(k, int(m)) not in outlier for m in mk], dtype=bool)
        observations = tuple(
            MarkerObservation(
                marker_name(grid, int(mk[q])),
                int(mk[q]),
                (float(ob.pixels[g[q], 0]), float(ob.pixels[g[q], 1])),
                float(res[q]),
                float(rpx[q]),
                float(dres[q]),
                bool(used[q]),
                outlier.get((k, int(mk[q])), ""),
            )
            for q in range(len(g))
        )
        ru = res[used]
        all_res.append(ru)
        for q in np.nonzero(used)[0]:
            per_marker.setdefault(int(mk[q]), []).append(float(res[q]))
        n_used = int(used.sum())
        rms = float(np.sqrt(np.mean(ru**2))) if n_used else float("nan")
        n_axis = int(np.sum(mk[used] >= n_grid))
        hull = _coverage(ob.pixels[g[used]], ob.intrinsics)
        R = T[:3, :3]
        tilt = float(np.degrees(np.arcsin(np.clip(-R[2, 2], -1.0, 1.0))))
        upside = _roll_deg(R) > 120.0
        issues: list[str] = []
        advice: list[str] = []
        verdict: Verdict = "good"
        ho = held.get(i)
        if rms > opts.fail_rms_mm:
            verdict = "failed"
            issues.append("residual_too_high")
            advice.append(
                f"camera {sid}: markers disagree with the grid by {rms:.0f} mm RMS: check the grid layout "
                "file (spacing, rows, cols) and that no marker was moved; then capture again"
            )
        if n_used < opts.min_markers:
            verdict = "failed"
            issues.append("too_few_markers")
            advice.append(f"camera {sid} sees only {n_used} usable marker(s): {_direction_hint(ob, grid, T)}")
        elif n_used < opts.good_markers:
            verdict = worst([verdict, "poor"])
            issues.append("few_markers")
            advice.append(
                f"camera {sid} sees only {n_used} markers (a good calibration wants {opts.good_markers}+): "
                f"{_direction_hint(ob, grid, T)}"
            )
        if verdict != "failed" and np.isfinite(rms) and rms > opts.good_rms_mm:
            verdict = worst([verdict, "poor"])
            issues.append("high_residual")
            advice.append(
                f"camera {sid}: residual {rms:.1f} mm RMS (good is under {opts.good_rms_mm:.0f} mm): check that it "
                "is firmly mounted and that its markers are clean and flat"
            )
        if ho is not None and verdict != "failed" and ho.rms_mm > opts.good_held_out_mm:
            verdict = worst([verdict, "poor"])
            issues.append("held_out_high")
            advice.append(
                f"camera {sid}: markers left out of the fit are predicted {ho.rms_mm:.1f} mm off: the pose is "
                "poorly constrained; make it see more of the grid, spread over its image"
            )
        if verdict != "failed" and hull < opts.min_coverage:
            verdict = worst([verdict, "poor"])
            issues.append("low_coverage")
            advice.append(
                f"camera {sid}: its markers cover only {100 * hull:.0f}% of the image: {_direction_hint(ob, grid, T)}"
            )
        if upside:
            verdict = worst([verdict, "poor"])
            issues.append("upside_down")
            advice.append(
                f"camera {sid} appears upside down (its image is rotated {_roll_deg(R):.0f} degrees): the "
                "calibration is valid, but mount it upright (body detection expects upright images)"
            )
        results.append(
            CameraCalibration(
                sensor_id=sid,
                verdict=verdict,
                T_world_camera=T if verdict != "failed" else None,
                intrinsics=ob.intrinsics,
                n_frames=ob.n_frames,
                n_candidates=len(ob.merged.markers),
                n_markers_used=n_used,
                n_axis_markers=n_axis,
                residual_rms_mm=rms,
                residual_max_mm=float(ru.max()) if n_used else float("nan"),
                reprojection_rms_px=float(np.sqrt(np.mean(rpx[used] ** 2))) if n_used else float("nan"),
                held_out=ho,
                depth_bias_mm=bias[i] * 1000.0,
                height_m=float(T[2, 3]),
                view_tilt_deg=tilt,
                upside_down=upside,
                image_coverage=hull,
                observations=observations,
                rejected=tuple(rej),
                issues=tuple(issues),
                advice=tuple(advice),
            )
        )

    markers = []
    for idx, rs in sorted(per_marker.items()):
        p = markers_est[idx]
        markers.append(
            MarkerReport(
                marker_name(grid, idx),
                idx,
                (float(p[0]), float(p[1]), float(p[2])),
                float(np.linalg.norm(p[:2] - model[idx, :2]) * 1000.0),
                len(rs),
                float(np.sqrt(np.mean(np.square(rs)))),
            )
        )
    overall = worst([c.verdict for c in results])
    allr = np.concatenate(all_res) if all_res else np.zeros(0)
    ho_all = [c.held_out for c in results if c.held_out is not None and c.verdict != "failed"]
    ho_rms = (
        float(np.sqrt(sum(h.rms_mm**2 * h.n_markers for h in ho_all) / max(1, sum(h.n_markers for h in ho_all))))
        if ho_all
        else float("nan")
    )
    advice = _overall_advice(results, grid, markers)
    return CalibrationResult(
        verdict=overall,
        cameras=tuple(results),
        markers=tuple(markers),
        grid=grid,
        residual_rms_mm=float(np.sqrt(np.mean(allr**2))) if len(allr) else float("nan"),
        held_out_rms_mm=ho_rms,
        advice=tuple(advice),
        elapsed_s=time.perf_counter() - t_start,
    )


def _confirm_unanchored(cams: list[_Cam], grid: MarkerGrid) -> None:
    """Decide about cameras that recognised no axis marker.

    Such a camera is labelled from the grid's edges and from where axis markers are *not* seen. That is right
    when the origin corner is out of its view, and wrong when the axis markers are missing or covered; other
    cameras cannot cross-check it (a wrongly labelled camera agrees with the grid as well as a right one: the
    grid is periodic and symmetric). So it is accepted only when its own placement is clear
    (``MatchOptions.min_margin_without_axis``, checked in :func:`match_grid`) *and* at least one other camera
    sees axis markers, which shows that they are on the floor and uncovered. Otherwise it fails with advice.
    """
    anchored = any(st.T is not None and st.match is not None and st.match.n_axis_matched > 0 for st in cams)
    for st in cams:
        m = st.match
        if m is None:
            continue
        unanchored_ok = st.T is not None and m.n_axis_matched == 0
        if not (unanchored_ok and not anchored) and st.fail not in ("ambiguous", "axis_markers_not_seen"):
            continue
        sid = st.obs.sensor_id
        st.T = None
        st.fail = "axis_markers_not_seen"
        hint = _axis_hint(st.obs, grid, m.candidates[0][2] if m.candidates else None)
        seen = "no axis marker" if m.n_axis_matched == 0 else f"only {m.n_axis_matched} axis marker(s), ambiguously"
        st.fail_advice = (
            f"camera {sid} sees {len(st.obs.pixels)} markers but {seen}, so it cannot tell for sure where "
            f"the origin is: {hint}make sure it sees some of the {grid.axis_x_count} x-axis and "
            f"{grid.axis_y_count} y-axis markers at the origin corner, and that they are not covered"
        )


def _axis_hint(obs: CameraObservation, grid: MarkerGrid, T: Array | None) -> str:
    """Where the axis markers probably are relative to the camera's view (from its best placement)."""
    if T is None:
        return ""
    ax, ay = grid.axis_points_world()
    T_cw = invert_transform(T)
    pc = np.concatenate([ax, ay]) @ T_cw[:3, :3].T + T_cw[:3, 3]
    cam = obs.intrinsics
    if np.any(pc[:, 2] <= 0.1):
        return ""
    if float(np.max(pc[:, 2])) > cam.max_depth_m:
        return f"they are probably beyond its {cam.max_depth_m:.1f} m range (move it closer to the origin corner); "
    uv = cam.project(pc).mean(axis=0)
    if uv[1] > cam.height:
        return "they are probably just below its view (tilt it down a little); "
    if uv[1] < 0:
        return "they are probably above its view (tilt it up a little); "
    if uv[0] < 0:
        return "they are probably left of its view (turn it left a little); "
    if uv[0] > cam.width:
        return "they are probably right of its view (turn it right a little); "
    return ""


def _roll_deg(R: Array) -> float:
    """Roll of the image about the optical axis: angle between the image's up and the world's up seen in it."""
    z_c = R[:, 2]
    up = np.array([0.0, 0.0, 1.0])
    up_p = up - (up @ z_c) * z_c
    if np.linalg.norm(up_p) < 1e-6:  # looking straight down or up: roll is undefined
        return 0.0
    up_p /= np.linalg.norm(up_p)
    img_up = -R[:, 1]
    return float(np.degrees(np.arccos(np.clip(img_up @ up_p, -1.0, 1.0))))


def _coverage(pixels: Array, cam: CameraIntrinsics) -> float:
    """Fraction of the image inside the convex hull of the markers."""
    if len(pixels) < 3:
        return 0.0
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(pixels).volume / (cam.width * cam.height))
    except QhullError:
        return 0.0


def _match_advice(sid: str, m: GridMatch, grid: MarkerGrid, n: int) -> str:
    axes = f"the {grid.axis_x_count} x-axis and {grid.axis_y_count} y-axis markers"
    if m.reason == "spacing_mismatch":
        return f"camera {sid}: {m.detail}: check the grid layout file (--grid) against the floor"
    if m.reason == "mirrored_layout":
        return (
            f"camera {sid}: {m.detail}. Put {grid.axis_x_count} markers between the first grid markers along x "
            f"and {grid.axis_y_count} along y, with y 90 degrees counter-clockwise from x seen from above"
        )
    if m.reason in ("axis_markers_not_seen", "ambiguous"):
        return (
            f"camera {sid} sees {n} markers but cannot tell where the origin is ({m.detail}): make sure it sees "
            f"{axes} at the origin corner, and that they are not covered"
        )
    return f"camera {sid}: the markers do not form the grid ({m.detail}): check the layout and the camera's view"


def _failed_camera(st: _Cam, rej: list[RejectedCandidate]) -> CameraCalibration:
    ob = st.obs
    return CameraCalibration(
        sensor_id=ob.sensor_id,
        verdict="failed",
        T_world_camera=None,
        intrinsics=ob.intrinsics,
        n_frames=ob.n_frames,
        n_candidates=len(ob.merged.markers),
        n_markers_used=0,
        n_axis_markers=0 if st.match is None else st.match.n_axis_matched,
        residual_rms_mm=float("nan"),
        residual_max_mm=float("nan"),
        reprojection_rms_px=float("nan"),
        held_out=None,
        depth_bias_mm=float("nan"),
        height_m=float(ob.floor.offset) if ob.floor is not None else float("nan"),
        view_tilt_deg=float("nan"),
        upside_down=st.fail == "upside_down",
        image_coverage=_coverage(ob.pixels, ob.intrinsics),
        observations=(),
        rejected=tuple(rej),
        issues=(st.fail or "failed",),
        advice=(st.fail_advice,) if st.fail_advice else (),
    )


def _held_out(
    live: list[int],
    cams: list[_Cam],
    obs: Observations,
    T_world_camera: Array,
    intr: list[CameraIntrinsics],
    model: Array,
    opts: CalibrationOptions,
) -> dict[int, HeldOutCheck]:
    """K-fold leave-markers-out: refit each camera without a fold's markers, measure them (mm, floor)."""
    out: dict[int, HeldOutCheck] = {}
    folds = max(2, opts.held_out_folds)
    ids = np.unique(obs.marker)
    fold_of = {int(m): q % folds for q, m in enumerate(np.random.default_rng(0).permutation(ids))}
    for k, i in enumerate(live):
        sel = obs.camera == k
        sub = obs.subset(sel)
        if len(sub.camera) < max(opts.min_markers + 2, 6):
            continue
        sub = Observations(np.zeros(len(sub.camera), np.int64), sub.marker, sub.pixel, sub.depth_m, sub.weight)
        errs: list[float] = []
        f_of = np.array([fold_of[int(m)] for m in sub.marker])
        for f in range(folds):
            test = f_of == f
            train = ~test
            if not test.any() or train.sum() < opts.min_markers:
                continue
            s = solve_cameras(T_world_camera[k : k + 1], [intr[k]], sub.subset(train), model, free_markers=False,
                              options=opts.solve, max_nfev=12)  # fmt: skip
            e = floor_residuals_mm(s.T_world_camera[0], intr[k], sub.pixel[test], model[sub.marker[test]])
            errs += e.tolist()
        if errs:
            ea = np.asarray(errs)
            out[i] = HeldOutCheck(float(np.sqrt(np.mean(ea**2))), float(ea.max()), len(ea), folds)
    return out


def _overall_advice(results: list[CameraCalibration], grid: MarkerGrid, markers: list[MarkerReport]) -> list[str]:
    advice: list[str] = []
    axis_fail = [c for c in results if set(c.issues) & {"axis_markers_not_seen", "ambiguous"}]
    if axis_fail and len(axis_fail) == len(results):
        advice.append(
            f"axis markers not found in any camera: check that the {grid.axis_x_count} x-axis and "
            f"{grid.axis_y_count} y-axis markers are on the floor (half-way between the first grid markers from "
            "the origin corner) and not covered"
        )
        for c in results:
            advice += [a for a in c.advice if "origin" not in a]
    else:
        for c in results:
            advice += list(c.advice)
    for m in markers:
        if m.n_cameras >= 2 and m.offset_from_nominal_mm > 10.0:
            advice.append(
                f"marker {m.marker} appears {m.offset_from_nominal_mm:.0f} mm from where the layout puts it: "
                "check that it has not been kicked"
            )
    if not advice and all(c.verdict == "good" for c in results):
        return []
    return advice


def captures_from_arrays(
    sensor_id: str, intrinsics: CameraIntrinsics, ir_frames: ArrayLike, depth_frames_mm: ArrayLike
) -> CameraCapture:
    """Convenience: a :class:`CameraCapture` from stacked frames (F, H, W)."""
    return CameraCapture(sensor_id, intrinsics, np.asarray(ir_frames), np.asarray(depth_frames_mm))


__all__ = ["CalibrationOptions", "CameraCapture", "CameraObservation", "calibrate", "kabsch", "observe_camera"]
