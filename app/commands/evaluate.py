"""``kinemesh evaluate SESSION --take NAME [--json]``: a processed take against the simulated ground truth.

Prints the keys documented in ``docs/tracking.md`` (evaluation): calibration errors (estimated vs true ``T_world_camera``), tracking MPJPE,
MHAD-style marker RMSE median, surface error of the deformed mesh (and of the bare model, to show what the
deformations buy), output rate and frames fitted; writes the per-marker RMSE histogram PNG next to the result.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import CommandError

log = logging.getLogger(__name__)


def register(sub: Any) -> None:
    p = sub.add_parser("evaluate", help="compare a processed take with the simulated ground truth")
    p.add_argument("session", type=Path)
    p.add_argument("--take", required=True)
    p.add_argument("--model", default="auto", help="body model used by `process` (auto: from the truth header)")
    p.add_argument("--surface-frames", type=int, default=12, help="frames sampled for the surface error")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def _calibration_part(session: Path, truth: Any) -> dict[str, float]:
    nan = float("nan")
    out = {"rotation_error_deg_max": nan, "translation_error_mm_max": nan, "residual_rms_mm": nan}
    try:
        from kinemesh_core.calibration import load_calibration
        from kinemesh_core.evaluation import calibration_errors

        cal = load_calibration(session / "calibration.json")
    except (ImportError, ValueError) as exc:
        log.warning("no calibration to evaluate: %s", exc)
        return out
    est = {c.sensor_id: c.T_world_camera for c in cal.cameras if c.T_world_camera is not None}
    true = {k: v for k, v in truth.T_world_camera.items() if k in est}
    if est:
        ce = calibration_errors(est, true)
        out["rotation_error_deg_max"] = float(ce.rotation_error_deg_max)
        out["translation_error_mm_max"] = float(ce.translation_error_mm_max)
    out["residual_rms_mm"] = float(cal.residual_rms_mm)
    return out


def evaluate_take(session: Path, take: str, model: Any, *, surface_frames: int = 12) -> dict[str, Any]:
    """The tracking metrics of a processed take (mm), plus the histogram path."""
    from kinemesh_core.body_model import forward, forward_batch
    from kinemesh_core.evaluation import (
        marker_rmse,
        marker_rmse_histogram_png,
        mpjpe,
        sample_at_times,
        sample_poses_at_times,
        surface_error,
    )
    from kinemesh_core.results import read_result
    from kinemesh_core.simulation.truth import read_truth

    try:
        res = read_result(session, take)
        truth = read_truth(session)
        ct = truth.capture(take)
    except (ValueError, OSError) as exc:
        raise CommandError(str(exc)) from None
    t_out = truth.master_ns_to_s(res.t_master_ns)
    # MPJPE at the output times (truth interpolated from its regular-rate samples).
    tj, ok = sample_at_times(ct.t_s, ct.joints, t_out)
    if not ok.any():
        raise CommandError("the result and the truth do not overlap in time")
    mp = mpjpe(res.joints[ok], tj[ok])
    out: dict[str, Any] = {"mpjpe_mm": mp}
    # Surface error of the deformed and bare model against the true clothed surface, on a few frames.
    vt = ct.vertex_t_s
    inside = (vt >= t_out[0]) & (vt <= t_out[-1])
    idx = np.flatnonzero(inside)
    if idx.size:
        pick = idx[np.linspace(0, idx.size - 1, min(surface_frames, idx.size)).round().astype(int)]
        deformed, bare = [], []
        for u in pick:
            k = int(np.argmin(np.abs(t_out - vt[u])))
            p = forward(model, res.betas, res.poses[k], res.transl[k])
            bare.append(p.vertices)
            deformed.append(p.vertices + res.offsets[:, None] * p.normals)
        true_pts = ct.vertices[pick].astype(np.float64)
        se = surface_error(np.stack(deformed), model.faces, true_pts)
        sb = surface_error(np.stack(bare), model.faces, true_pts)
        out["surface_error_mm_mean"] = se.mean_mm
        out["surface_error_bare_mm_mean"] = sb.mean_mm
    else:
        out["surface_error_mm_mean"] = float("nan")
    # Marker RMSE (MHAD protocol) at the markers' times, when the truth has markers.
    if ct.markers is not None:
        mt = truth.master_ns_to_s(ct.markers.t_master_ns)
        sel = (mt >= t_out[0]) & (mt <= t_out[-1])
        sel_idx = np.flatnonzero(sel)[:: max(1, int(np.flatnonzero(sel).size // 240) or 1)]
        if sel_idx.size:
            P, _ = sample_poses_at_times(t_out, res.poses, mt[sel_idx])  # SLERP: a turn passes ±180°
            Tr, _ = sample_at_times(t_out, res.transl, mt[sel_idx])
            verts, _ = forward_batch(model, res.betas, P, Tr)
            mr = marker_rmse(verts, model.faces, ct.markers.positions[sel_idx], exclude=ct.markers.extremity,
                             names=ct.markers.names)  # fmt: skip
            out["marker_rmse_mm_median"] = mr.median_mm
            png = marker_rmse_histogram_png(mr, session / "results" / take / "marker_rmse_histogram.png")
            out["marker_histogram_png"] = str(png)
    out.setdefault("marker_rmse_mm_median", float("nan"))
    # Anatomical joint angles (knee/hip/elbow flexion) against the truth's, RMS in degrees.
    from kinemesh_core.evaluation import joint_angle_errors

    out["joint_angles_rms_deg"] = joint_angle_errors(model, res.betas, res.poses, t_out, truth.betas, ct.poses, ct.t_s)
    init = _init_part(session, take, truth, model.joint_names)
    if init is not None:
        out["init"] = init
    out["output_rate_hz"] = float(res.rate_hz)
    out["frames_fitted"] = int(res.fit_t_master_ns.shape[0])
    out["frames_lost"] = int(np.sum(res.fit_status == "lost"))
    out["_fits_per_second"] = float(res.summary.get("fits_per_second", float("nan")))
    out["_truth"] = truth
    return out


#: The joints whose error says whether a limb started right (the distal joints: a folded forearm or a bent wrist
#: moves them by centimetres while the shoulder and hip hardly move).
_LIMB_JOINTS = {
    "left_arm": ("left_elbow", "left_wrist", "left_hand"),
    "right_arm": ("right_elbow", "right_wrist", "right_hand"),
    "left_leg": ("left_knee", "left_ankle", "left_foot"),
    "right_leg": ("right_knee", "right_ankle", "right_foot"),
}
#: A limb whose distal joints are farther than this from the truth at init started wrong.
WRONG_START_MM = 30.0


def _init_part(session: Path, take: str, truth: Any, names: tuple[str, ...] | list[str]) -> dict[str, Any] | None:
    """The initialization the take started from (``results/<take>/init.json``) against the init capture's truth:
    joint error at the middle of the (static) init capture, per limb the worst distal joint, the limbs that
    started wrong (> ``WRONG_START_MM``) and whether the init's own gate flagged each of them."""
    from kinemesh_core.results import read_init_record

    rec = read_init_record(session, take)
    if rec is None:
        return None
    try:
        ct = truth.capture(str(rec["init_capture"]))
    except (KeyError, ValueError, OSError):
        return None
    if ct.joints.shape[0] == 0 or list(rec.get("joint_names", [])) != list(names):
        return None
    err = 1000 * np.linalg.norm(np.asarray(rec["joints"]) - ct.joints[ct.joints.shape[0] // 2], axis=1)
    per_limb = {
        limb: round(float(max(err[names.index(j)] for j in joints if j in names)), 1)
        for limb, joints in _LIMB_JOINTS.items()
        if any(j in names for j in joints)
    }
    flagged = {v["limb"].replace(" ", "_") for v in rec.get("limbs", []) if not v.get("ok", True)}
    wrong = sorted(limb for limb, e in per_limb.items() if e > WRONG_START_MM)
    return {
        "init_capture": rec["init_capture"],
        "status": rec.get("status"),
        "joint_error_mm_mean": float(err.mean()),
        "joint_error_mm_max": float(err.max()),
        "worst_joint": names[int(np.argmax(err))],
        "limb_error_mm": per_limb,
        "wrong_limbs": wrong,
        "wrong_limbs_flagged": sorted(set(wrong) & flagged),
        "wrong_limbs_unflagged": sorted(set(wrong) - flagged),
    }


def run(args: argparse.Namespace) -> int:
    from app.body_model import command_body_model

    session = Path(args.session)
    model, _ = command_body_model(args.model, session)
    tr = evaluate_take(session, args.take, model, surface_frames=args.surface_frames)
    truth = tr.pop("_truth")
    fps = tr.pop("_fits_per_second")
    report = {
        "calibration": _calibration_part(session, truth),
        "tracking": tr,
        "processing": {"fits_per_second": fps},
    }
    if args.json:
        print(json.dumps(report, default=float))
    else:
        t = report["tracking"]
        print(f"MPJPE {t['mpjpe_mm']:.1f} mm, surface {t['surface_error_mm_mean']:.1f} mm, "
              f"marker RMSE median {t['marker_rmse_mm_median']:.1f} mm, {t['frames_fitted']} frames")  # fmt: skip
        if "init" in t:
            i = t["init"]
            wrong = ", ".join(i["wrong_limbs"]) or "none"
            print(f"init ({i['status']}): joint error {i['joint_error_mm_mean']:.1f} mm mean, "
                  f"{i['joint_error_mm_max']:.0f} mm at worst ({i['worst_joint']}); limbs started wrong: {wrong}"
                  + (f" (not flagged: {', '.join(i['wrong_limbs_unflagged'])})" if i["wrong_limbs_unflagged"] else ""))  # fmt: skip
    return 0
