"""``kinemesh process SESSION --take NAME``: initialize the body on the init capture, track the take, resample,
write ``SESSION/results/<take>/`` (format: ``docs/tracking.md``)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import CommandError

log = logging.getLogger(__name__)


def register(sub: Any) -> None:
    p = sub.add_parser("process", help="fit the body model to a take: init, track, deform, resample")
    p.add_argument("session", type=Path, help="session folder")
    p.add_argument("--take", required=True, help="take (capture) name")
    p.add_argument("--init", default=None, help="init capture name (default: the session's first init capture)")
    p.add_argument("--model", default="default", help="body model: default, synthetic or a model file")
    p.add_argument("--calibration", type=Path, default=None, help="calibration JSON (default SESSION/calibration.json)")
    p.add_argument("--rate", type=float, default=60.0, help="output rate in Hz (60 default, up to 120)")
    p.add_argument("--smooth-hz", type=float, default=SMOOTH_HZ,
                   help=f"zero-phase low-pass of the output motion, Hz ({SMOOTH_HZ:g} default; 0: none)")  # fmt: skip
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many depth frames (debugging)")
    p.add_argument("--drop-sensor", default=None, help="(testing) ignore this sensor's frames after --drop-after-s")
    p.add_argument("--drop-after-s", type=float, default=0.0, help="(testing) seconds into the take of the dropout")
    p.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    p.set_defaults(func=run)


def load_body_model(name: str) -> Any:
    from kinemesh_core.body_model import ModelFileError, load_default, load_model, synthetic_smpl_like

    try:
        if name == "default":
            return load_default()
        if name == "synthetic":
            return synthetic_smpl_like()
        return load_model(Path(name).expanduser())
    except (ModelFileError, ValueError, OSError) as exc:
        raise CommandError(f"cannot load the body model {name!r}: {exc}") from None


def body_model_for_session(session_dir: Path, name: str | None) -> tuple[Any, str]:
    """The model named, or (for simulated sessions) the one the truth header says; else the default."""
    if name not in (None, "", "auto"):
        return load_body_model(str(name)), str(name)
    hp = session_dir / "truth" / "truth.json"
    if hp.is_file():
        try:
            mid = str(json.loads(hp.read_text()).get("body_model_id", ""))
        except (OSError, ValueError):
            mid = ""
        if "synthetic" in mid:
            return load_body_model("synthetic"), "synthetic"
    return load_body_model("default"), "default"


@dataclass
class Rig:
    """The calibrated sensors of a session: per sensor a depth projector."""

    projectors: dict[str, Any] = field(default_factory=dict)


def load_rig(session: Any, calibration_path: Path | None) -> Rig:
    from kinemesh_core.calibration import load_calibration
    from kinemesh_core.observations import DepthProjector, ObservationOptions

    path = calibration_path or (Path(session.path) / "calibration.json")
    try:
        cal = load_calibration(path)
    except ValueError as exc:
        raise CommandError(f"{exc}") from None
    rig = Rig()
    for s in session.manifest.sensors:
        try:
            cam = cal.camera(s.sensor_id)
        except (KeyError, ValueError):
            log.warning("sensor %s is not in the calibration; its frames are ignored", s.sensor_id)
            continue
        if cam.T_world_camera is None:
            log.warning("sensor %s failed calibration; its frames are ignored", s.sensor_id)
            continue
        rig.projectors[s.sensor_id] = DepthProjector(s.depth, cam.T_world_camera, ObservationOptions(), s.sensor_id)
    if not rig.projectors:
        raise CommandError(f"no calibrated sensor in {path}; run `kinemesh calibrate {session.path}` again")
    return rig


def _observation(rig: Rig, frame: Any) -> Any | None:
    proj = rig.projectors.get(frame.sensor_id)
    if proj is None:
        return None
    return proj(frame.depth_mm, int(frame.t_master_ns))


def initialize_from_capture(model: Any, session: Any, rig: Rig, capture: str, n_steps: int = 3) -> Any:
    """Initialize on ``n_steps`` instants of the init capture (all sensors each), spread over its first second."""
    from kinemesh_core.initialization import initialize

    by_sensor: dict[str, list[Any]] = {}
    for fr in session.frames(capture):
        lst = by_sensor.setdefault(fr.sensor_id, [])
        if len(lst) < 30:
            lst.append(fr)
        if all(len(v) >= 30 for v in by_sensor.values()) and len(by_sensor) >= len(rig.projectors):
            break
    steps = []
    for k in range(n_steps):
        obs = []
        for frs in by_sensor.values():
            i = min(len(frs) - 1, 5 + k * 10)
            o = _observation(rig, frs[i])
            if o is not None:
                obs.append(o)
        steps.append(obs)
    return initialize(model, steps)


def pose_hypotheses(model: Any, init_pose: Any | None = None) -> list[Any]:
    """Generic body postures tried at the start of a take (the subject need not stand as at init): the posture
    found at init, the prescribed A-pose and the T-pose (the motion library's canonical T-pose)."""
    from kinemesh_core.initialization import prescribed_pose

    out = [] if init_pose is None else [np.asarray(init_pose)]
    out.append(prescribed_pose(model))
    try:
        from kinemesh_core.simulation.motion import make_motion

        poses, _ = make_motion("t_pose").sample(model, np.zeros(model.n_betas), np.array([0.0]))
        out.append(np.asarray(poses[0]))
    except Exception as exc:  # the library may not know the name: the other postures still work
        log.debug("T-pose hypothesis unavailable: %s", exc)
    return out


def _take_start_fit() -> Any:
    from kinemesh_core.fitting import FitOptions

    # Narrower than the init's rough fit: the shape is known, and 0.3 m correspondences can fold arms onto the torso.
    return FitOptions(
        max_iterations=10,
        tukey_schedule=(0.10, 0.07, 0.05, 0.035, 0.025),
        prune_schedule=(0.15, 0.12, 0.10, 0.07, 0.05),
        sigma_rotation=0.5,
        sigma_translation=None,
    )


TAKE_START_HEADINGS = tuple(k * np.pi / 2 for k in range(4))
#: Default low-pass of the output motion (``--smooth-hz``): above what a body segment does in sport (joint angles
#: are commonly filtered at 6-12 Hz), below the fits' alternating sensor noise.
SMOOTH_HZ = 10.0


def start_of_take(
    model: Any,
    first_obs: list[Any],
    betas: Any,
    heading: float,
    init_pose: Any | None = None,
    heading_offsets: tuple[float, ...] = TAKE_START_HEADINGS,
    dress: Any | None = None,
) -> Any | None:
    """Place the initialized shape (wearing its ``dress``, (V,) offsets along the normals, when given) on the first
    frame of every sensor: postures x headings (``heading + heading_offsets``, default the four quarter turns),
    lowest data energy."""
    from kinemesh_core.fitting import data_energy, prepare_observations
    from kinemesh_core.initialization import locate_body

    if not first_obs:
        return None
    prepared = prepare_observations(first_obs)
    heads = [heading + d for d in heading_offsets]
    offsets = dress
    best, best_e = None, np.inf
    for base in pose_hypotheses(model, init_pose):
        res, _ = locate_body(model, first_obs, betas, base_pose=base, headings=heads, options=_take_start_fit(),
                             offsets=offsets)  # fmt: skip
        if res is None:
            continue
        e, _ = data_energy(model, prepared, res.state, offsets=offsets)
        if e < best_e:
            best, best_e = res.state, e
    return best


def process_take(
    model: Any,
    session: Any,
    rig: Rig,
    take: str,
    init: Any,
    *,
    rate_hz: float = 60.0,
    max_frames: int | None = None,
    progress: Callable[[int], None] | None = None,
    drop: tuple[str, float] | None = None,
    smooth_hz: float = SMOOTH_HZ,
) -> tuple[Any, dict[str, Any]]:
    """Track ``take`` from the initialized shape; returns the :class:`TakeResult` and timing. ``smooth_hz`` > 0
    low-passes the resampled motion (:func:`kinemesh_core.resampling.smooth_sequence`); the fits stay raw."""
    from kinemesh_core.body_model import forward_batch
    from kinemesh_core.deformation import mesh_neighbours, smooth_offsets
    from kinemesh_core.fitting import BodyState
    from kinemesh_core.resampling import resample_poses, smooth_sequence
    from kinemesh_core.results import TakeResult
    from kinemesh_core.tracking import Tracker

    frames = session.frames(take)
    t0 = time.perf_counter()
    # Start the take: the first frame of every sensor together, heading hypotheses around the init heading.
    first: dict[str, Any] = {}
    pending = []
    for fr in frames:
        pending.append(fr)
        if fr.sensor_id in rig.projectors:
            first.setdefault(fr.sensor_id, fr)
        if len(first) == len(rig.projectors) or len(pending) > 4 * len(rig.projectors):
            break
    first_obs = [o for o in (_observation(rig, f) for f in first.values()) if o is not None]
    betas = init.state.betas
    h0 = init.heading_rad
    start = start_of_take(model, first_obs, betas, h0, init.state.pose, dress=init.dress) or BodyState(
        init.state.pose, init.state.transl, betas
    )
    tracker = Tracker(model, start, deformation=init.deformation, dress=init.dress)
    fitted = []
    n = 0
    fit_time = 0.0

    def all_frames() -> Any:
        yield from pending
        yield from frames

    t_take0 = int(first_obs[0].t_master_ns) if first_obs else 0
    for fr in all_frames():
        if drop is not None and fr.sensor_id == drop[0] and (int(fr.t_master_ns) - t_take0) * 1e-9 > drop[1]:
            continue  # simulated dropout of one sensor mid-take
        o = _observation(rig, fr)
        if o is None:
            continue
        t1 = time.perf_counter()
        fitted.append(tracker.integrate(o))
        fit_time += time.perf_counter() - t1
        n += 1
        if progress is not None:
            progress(n)
        if max_frames is not None and n >= max_frames:
            break
    if not fitted:
        raise CommandError(f"take {take!r} has no depth frame from a calibrated sensor")
    keep = [f for f in fitted if f.status != "lost"]
    if len(keep) < 2:
        raise CommandError(f"the track of {take!r} was lost from the start; check the calibration and the init capture")
    seq = resample_poses(
        np.array([f.t_master_ns for f in keep], dtype=np.int64),
        np.stack([f.state.pose for f in keep]),
        np.stack([f.state.transl for f in keep]),
        rate_hz=rate_hz,
    )
    if smooth_hz > 0:
        seq = smooth_sequence(seq, smooth_hz)
    # nearest_fit indexes ``keep``: map it to the index among all fitted frames.
    keep_idx = np.array([i for i, f in enumerate(fitted) if f.status != "lost"], dtype=np.int64)
    _, joints = forward_batch(model, betas, seq.poses, seq.transl)
    offsets = smooth_offsets(tracker.deformation, mesh_neighbours(model.faces, model.n_vertices))
    statuses = np.array([f.status for f in fitted])
    summary = {
        "frames_fitted": len(fitted),
        "frames_ok": int(np.sum(statuses == "ok")),
        "frames_poor": int(np.sum(statuses == "poor")),
        "frames_lost": int(np.sum(statuses == "lost")),
        "reinitializations": int(tracker.n_reinit),
        "limb_refits": int(tracker.n_limb_refits),
        "output_frames": seq.n_frames,
        "output_rate_hz": rate_hz,
        "smoothing_hz": smooth_hz if smooth_hz > 0 else None,
        "fits_per_second": len(fitted) / max(fit_time, 1e-9),
        "processing_s": time.perf_counter() - t0,
        "median_rms_mm": float(np.nanmedian([f.rms_residual_m * 1000 for f in fitted])),
        "median_unexplained_fraction": float(np.nanmedian([f.unexplained_fraction for f in fitted])),
        "p95_unexplained_fraction": float(np.nanpercentile([f.unexplained_fraction for f in fitted], 95)),
        # The clothing layer the init found (millimetres per body part, the worn ones), and the dress every fit
        # wore (its per-vertex offsets: median, 95th percentile and largest, millimetres).
        "clothing_mm": None
        if init.clothing is None
        else {n: round(1000 * float(c), 1) for n, c in zip(model.joint_names, init.clothing, strict=True) if c >= 5e-4},
        "dress_mm": None
        if init.dress is None
        else {
            k: round(1000 * float(np.percentile(init.dress, q)), 1) for k, q in (("p50", 50), ("p95", 95), ("max", 100))
        },
    }
    res = TakeResult(
        take=take,
        body_model_id=str(getattr(model, "name", "")),
        joint_names=tuple(model.joint_names),
        rate_hz=rate_hz,
        t_master_ns=seq.t_master_ns,
        poses=seq.poses,
        transl=seq.transl,
        joints=joints,
        nearest_fit=keep_idx[seq.nearest_fit],
        gap_s=seq.gap_s,
        betas=betas,
        offsets=offsets,
        fit_t_master_ns=np.array([f.t_master_ns for f in fitted], dtype=np.int64),
        fit_sensor=np.array([f.sensor_id for f in fitted]),
        fit_status=statuses,
        fit_rms_mm=np.array([f.rms_residual_m * 1000 for f in fitted]),
        fit_inlier_fraction=np.array([f.inlier_fraction for f in fitted]),
        fit_poses=np.stack([f.state.pose for f in fitted]),
        fit_transl=np.stack([f.state.transl for f in fitted]),
        summary=summary,
    )
    return res, summary


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from kinemesh_core.recording import RecordingError, open_session
    from kinemesh_core.results import write_result

    if not 0 < args.rate <= 120:
        raise CommandError(f"--rate must be in (0, 120] Hz, got {args.rate}")
    if args.smooth_hz != 0 and not 0 < args.smooth_hz < args.rate / 2:
        raise CommandError(f"--smooth-hz must be 0 (off) or in (0, {args.rate / 2:g}) Hz at --rate {args.rate:g}")
    try:
        session = open_session(args.session)
    except (RecordingError, ValueError, OSError) as exc:
        raise CommandError(f"cannot open session {args.session}: {exc}") from None
    takes = [c.name for c in session.captures("take")]
    if args.take not in takes:
        raise CommandError(f"session has no take {args.take!r}; takes: {takes}")
    inits = [c.name for c in session.captures("init")]
    init_name = args.init or (inits[0] if inits else None)
    if init_name is None:
        raise CommandError("session has no init capture; record the subject in the static pose first")
    model, model_name = body_model_for_session(Path(args.session), None if args.model == "default" else args.model)
    rig = load_rig(session, args.calibration)
    log.info("initializing on %s with %d sensors (model %s)", init_name, len(rig.projectors), model_name)
    init = initialize_from_capture(model, session, rig, init_name)
    if not init.ok:
        raise CommandError(f"initialization failed: {init.reason}")
    if init.poor:
        log.warning("%s; tracking anyway (the tracker re-initializes lost frames), re-record the init capture "
                    "with the subject in the A-pose if the result is wrong", init.reason)  # fmt: skip
    log.info("initialized: heading %.0f deg, betas %s", np.degrees(init.heading_rad), np.round(init.state.betas[:4], 2))
    cap = next(c for c in session.captures("take") if c.name == args.take)
    rates = {s.sensor_id: float(s.nominal_rate_hz or 30.0) for s in session.manifest.sensors}
    est = int((cap.duration_s or 0) * sum(rates.get(sid, 30.0) for sid in rig.projectors)) or None
    with tqdm(total=est, desc=f"tracking {args.take}", unit="frame", file=sys.stderr, mininterval=1.0) as bar:
        last = [0]

        def progress(n: int) -> None:
            bar.update(n - last[0])
            last[0] = n

        drop = (args.drop_sensor, args.drop_after_s) if args.drop_sensor else None
        res, summary = process_take(
            model, session, rig, args.take, init, rate_hz=args.rate, max_frames=args.max_frames, progress=progress,
            drop=drop, smooth_hz=args.smooth_hz,
        )  # fmt: skip
    out = write_result(args.session, res)
    cov = init.coverage
    summary = {
        "take": args.take, "result_dir": str(out), "body_model": model_name,
        "init_status": "poor" if init.poor else "ok",
        "init_unexplained_fraction": None if cov is None else cov.unexplained_fraction,
        **summary,
    }  # fmt: skip
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        print(f"wrote {out}: {summary['frames_fitted']} frames fitted ({summary['fits_per_second']:.1f}/s), "
              f"{summary['output_frames']} output frames at {args.rate:g} Hz, {summary['frames_lost']} lost")  # fmt: skip
    return 0
