"""``kinemesh bench [--json]``: fitting throughput (depth frames tracked per second, one process) and where the
time goes, on a synthetic 4-camera Kinect v2 sequence rendered here (no session needed).

``kinemesh bench --process SESSION [--take T]`` times the whole ``kinemesh process`` of a take instead, stage by
stage (:mod:`kinemesh_core.timing`), with the evaluation numbers of that same run when the session has its truth:
speed and accuracy judged together. It writes the take's result like ``kinemesh process``."""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# Stages reported from the profile: (label, module file suffix, function name).
_STAGES = (
    ("forward_kinematics_skinning", "_lbs.py", "forward"),
    ("visibility", "fitting/_correspondences.py", "visible_vertices"),
    ("association_kdtree", "fitting/_correspondences.py", "associate"),
    ("jacobian", "fitting/_solver.py", "fast_point_to_plane_jacobian"),
    ("normal_equations", "fitting/_solver.py", "normal_equations"),
    ("kdtree_build", "fitting/_correspondences.py", "prepare_observations"),
    ("deformation_update", "tracking.py", "_update_deformation"),
    ("crop", "tracking.py", "_crop"),
)


def register(sub: Any) -> None:
    p = sub.add_parser("bench", help="fitting throughput benchmark (depth frames fitted per second)")
    p.add_argument("--model", default=None,
                   help="body model: default, synthetic or a model file (default: default; with --process: the "
                   "session's)")  # fmt: skip
    p.add_argument("--seconds", type=float, default=1.0, help="length of the synthetic take (4 x 30 Hz)")
    p.add_argument("--process", type=Path, default=None, metavar="SESSION",
                   help="time the whole `kinemesh process` of a session's take, per stage (writes its result)")  # fmt: skip
    p.add_argument("--take", default=None, help="with --process: the take (default the session's first)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    from kinemesh_core.transforms import make_transform

    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return make_transform(np.stack([x, np.cross(z, x), z], axis=1), eye)


def synthetic_frames(model: Any, seconds: float, seed: int = 0) -> tuple[list[Any], list[Any], list[np.ndarray]]:
    """Observations of a walking-in-place, turning body seen by 4 ring cameras at 30 Hz with random phases,
    rendered noiselessly with open3d; returns (observations sorted by time, true states, true joints)."""
    import open3d as o3d

    from kinemesh_core.body_model import forward
    from kinemesh_core.camera import kinect_v2_depth
    from kinemesh_core.fitting import BodyState
    from kinemesh_core.initialization import prescribed_pose, standing_pelvis_height, transl_for_pelvis
    from kinemesh_core.observations import DepthProjector

    K = kinect_v2_depth()
    rng = np.random.default_rng(seed)
    cams = [_look_at(np.array([2.6 * np.cos(a), 2.6 * np.sin(a), 1.7]), np.array([0.0, 0.0, 0.9]))
            for a in np.linspace(0, 2 * np.pi, 4, endpoint=False) + 0.4]  # fmt: skip
    rays = K.pixel_grid_rays()
    names = model.joint_names
    h = standing_pelvis_height(model, np.zeros(model.n_betas))

    def state(t: float) -> Any:
        pose = prescribed_pose(model, 0.6 * t)
        for side, s in (("left", 1.0), ("right", -1.0)):
            if f"{side}_hip" in names:
                pose[names.index(f"{side}_hip"), 0] = -0.5 * s * np.sin(5.0 * t)
                pose[names.index(f"{side}_knee"), 0] = 0.6 + 0.4 * s * np.sin(5.0 * t)
                pose[names.index(f"{side}_shoulder"), 2] = 0.4 * s * np.sin(5.0 * t)
        tr = transl_for_pelvis(model, np.zeros(model.n_betas), pose, np.array([0.1 * t, 0.0, h]))
        return BodyState(pose, tr, np.zeros(model.n_betas))

    obs, states, joints = [], [], []
    for c, T in enumerate(cams):
        proj = DepthProjector(K, T, sensor_id=f"cam{c}")
        dirs = (rays @ T[:3, :3].T).astype(np.float32)
        org = np.broadcast_to(T[:3, 3].astype(np.float32), dirs.shape)
        ray_t = o3d.core.Tensor(np.ascontiguousarray(np.concatenate([org, dirs], axis=-1)))  # type: ignore[call-overload]
        for t in np.arange(rng.uniform(0, 1 / 30), seconds, 1 / 30):
            st = state(float(t))
            p = forward(model, st.betas, st.pose, st.transl, compute_normals=False)
            scene = o3d.t.geometry.RaycastingScene()
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(p.vertices.astype(np.float32))  # type: ignore[call-overload]
            mesh.triangle.indices = o3d.core.Tensor(model.faces.astype(np.int32))  # type: ignore[call-overload]
            scene.add_triangles(mesh)
            hit = scene.cast_rays(ray_t)["t_hit"].numpy()
            depth = np.round(np.where(np.isfinite(hit), hit, 0.0) * 1000).astype(np.uint16)
            obs.append(proj(depth, round(t * 1e9)))
            states.append(st)
            joints.append(p.joints)
    order = np.argsort([o.t_master_ns for o in obs], kind="stable")
    return [obs[i] for i in order], [states[i] for i in order], [joints[i] for i in order]


def run_benchmark(model: Any, seconds: float = 1.0) -> dict[str, Any]:
    from kinemesh_core.tracking import Tracker

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    obs, states, joints = synthetic_frames(model, seconds)
    # Observation building (depth -> points) is timed on its own: in `process` it runs per frame too.
    from kinemesh_core.camera import kinect_v2_depth
    from kinemesh_core.observations import DepthProjector

    proj = DepthProjector(kinect_v2_depth(), obs[0].T_world_camera)
    fake = np.full((424, 512), 2500, np.uint16)  # worst case: every pixel valid, in the volume
    t0 = time.process_time()
    for _ in range(20):
        proj(fake)
    obs_ms = (time.process_time() - t0) / 20 * 1000
    tracker = Tracker(model, states[0])
    prof = cProfile.Profile(time.process_time)  # CPU time: the machine is shared, wall time is noisy
    errs = []
    t0 = time.perf_counter()
    prof.enable()
    for o in obs:
        f = tracker.integrate(o)
        errs.append(f)
    prof.disable()
    total = time.perf_counter() - t0
    from kinemesh_core.body_model import forward

    mp = float(np.mean([np.linalg.norm(forward(model, f.state.betas, f.state.pose, f.state.transl,
                                                compute_normals=False).joints - j, axis=1).mean()
                        for f, j in zip(errs, joints, strict=True)]) * 1000)  # fmt: skip
    st = pstats.Stats(prof)
    stages: dict[str, float] = {}
    n = len(obs)
    for label, suffix, fn in _STAGES:
        cum = sum(v[3] for k, v in st.stats.items() if k[0].endswith(suffix) and k[2] == fn)  # type: ignore[attr-defined]
        stages[label] = 1000 * cum / n
    return {
        "model": str(getattr(model, "name", "")),
        "n_vertices": int(model.n_vertices),
        "depth_frames": n,
        "fits_per_second": n / total,
        "ms_per_frame": 1000 * total / n,
        "stages_note": "per-stage CPU ms per frame, cumulative under cProfile (its overhead included)",
        "stages_ms": stages,
        "observation_ms_worst_case": obs_ms,
        "mpjpe_mm_noiseless": mp,
        "frames_ok": int(sum(f.status == "ok" for f in errs)),
    }


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (user + system)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def run_process_benchmark(session: Path, take: str | None = None, model_arg: str = "auto") -> dict[str, Any]:
    """The whole ``kinemesh process`` of ``take`` (default the session's first) in this process: wall and CPU time,
    per stage and in all (body model loading included), fits per wall second and CPU ms per fit, the machine
    load before and after, and the evaluation of the result against the session's truth when it has one."""
    from app.body_model import command_body_model
    from app.commands.evaluate import evaluate_take
    from kinemesh_core.processing import ProcessingError, open_for_processing, process_session
    from kinemesh_core.timing import collect_stages, stage

    load_before = os.getloadavg()
    t0, c0 = time.perf_counter(), _cpu_s()
    if take is None:
        from kinemesh_core.recording import RecordingError, open_session

        try:
            takes = [c.name for c in open_session(session).captures("take")]
        except (RecordingError, ValueError, OSError) as exc:
            raise ProcessingError(f"cannot open session {session}: {exc}") from None
        if not takes:
            raise ProcessingError(f"session {session} has no take")
        take = takes[0]
    open_for_processing(session, take)  # the user's errors before the model loads
    with collect_stages() as st:
        with stage("model"):
            model, model_name = command_body_model(model_arg, session)
        outcome = process_session(session, take, model)
    wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
    n = int(outcome.result.fit_status.shape[0])
    out: dict[str, Any] = {
        "session": str(session),
        "take": take,
        "body_model": model_name,
        "frames_fitted": n,
        "wall_s": wall,
        "cpu_s": cpu,
        "fits_per_second_whole": n / max(wall, 1e-9),
        "cpu_ms_per_fit": 1000 * cpu / max(n, 1),
        "stages": st.as_dict(),
        "other_wall_s": wall - st.total_wall_s,
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
        "init_status": "poor" if outcome.init.poor else "ok",
        "frames_lost": int(outcome.result.summary["frames_lost"]),
    }
    if (session / "truth").is_dir():
        ev = evaluate_take(session, take, model)
        out["evaluation"] = {
            "mpjpe_mm": float(ev["mpjpe_mm"]),
            "marker_rmse_mm_median": float(ev["marker_rmse_mm_median"]),
            "surface_error_mm_mean": float(ev["surface_error_mm_mean"]),
            "joint_angles_rms_deg": {k: float(v) for k, v in ev["joint_angles_rms_deg"].items()},
        }
    return out


def _print_process(res: dict[str, Any]) -> None:
    print(f"{res['take']}: {res['frames_fitted']} frames in {res['wall_s']:.1f} s wall = "
          f"{res['fits_per_second_whole']:.1f} fits/s of the whole command, {res['cpu_ms_per_fit']:.1f} ms CPU per fit "
          f"(load {res['load_average_before'][0]:.2f} -> {res['load_average_after'][0]:.2f})")  # fmt: skip
    for name, v in res["stages"].items():
        print(f"  {name:<12} {v['wall_s']:7.2f} s wall {v['cpu_s']:7.2f} s CPU  x{int(v['count'])}")
    print(f"  {'(other)':<12} {res['other_wall_s']:7.2f} s wall")
    ev = res.get("evaluation")
    if ev:
        angles = ", ".join(f"{k.removesuffix('_rms_deg')} {v:.2f}" for k, v in ev["joint_angles_rms_deg"].items())
        print(f"  MPJPE {ev['mpjpe_mm']:.2f} mm, marker RMSE {ev['marker_rmse_mm_median']:.2f} mm, "
              f"angles RMS (deg): {angles}")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from app.body_model import command_body_model

    if args.process is not None:
        from app.errors import CommandError
        from kinemesh_core.processing import ProcessingError
        from kinemesh_core.recording import RecordingError

        try:
            pres = run_process_benchmark(args.process, args.take, args.model or "auto")
        except (ProcessingError, RecordingError) as exc:
            raise CommandError(str(exc)) from None
        if args.json:
            print(json.dumps(pres, default=float))
        else:
            _print_process(pres)
        return 0
    model, _ = command_body_model(args.model or "default")
    # Time without the profiler first (cProfile slows NumPy-heavy Python ~10-20 %).
    from kinemesh_core.tracking import Tracker

    obs, states, _ = synthetic_frames(model, args.seconds)
    tr = Tracker(model, states[0])
    t0 = time.perf_counter()
    c0 = time.process_time()
    for o in obs:
        tr.integrate(o)
    plain = len(obs) / (time.perf_counter() - t0)
    cpu = len(obs) / (time.process_time() - c0)
    res = run_benchmark(model, args.seconds)
    res["fits_per_second_profiled"] = res.pop("fits_per_second")
    res["fits_per_second"] = plain
    res["fits_per_cpu_second"] = cpu
    res["load_average_1min"] = os.getloadavg()[0]
    if args.json:
        print(json.dumps(res, default=float))
    else:
        print(
            f"{plain:.1f} depth frames/s ({res['n_vertices']} vertices, {res['depth_frames']} frames)", file=sys.stdout
        )
        for k, v in res["stages_ms"].items():
            print(f"  {k:<30} {v:7.2f} ms/frame")
    return 0
