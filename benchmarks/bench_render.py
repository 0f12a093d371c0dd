"""Simulated sensor rendering throughput: depth(+IR) frames per second for a 4-sensor rig.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_render.py [--frames 30] [--processes 2] [--json]

Renders ``--frames`` frames per sensor of a ~7k-vertex body (the default body model when it is installed,
else the synthetic SMPL-like model subdivided to a similar size) walking through the capture volume, with
3 sub-exposures per frame (Kinect v2 motion blur), in-process and with :class:`RenderPool`, each with and
without the colour frame. Prints a table (or one JSON object with ``--json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def body_mesh() -> tuple[np.ndarray, np.ndarray, str]:
    """Rest-pose body in the world (feet on the floor, centred on the grid), its faces and a description."""
    from kinemesh_core.body_model import Y_UP_TO_Z_UP_ROTVEC, forward, load_default, synthetic_smpl_like

    try:
        model = load_default()
        name = "default body model"
        subdivide = False
    except Exception:  # the default model file is not built yet
        model = synthetic_smpl_like()
        name = "synthetic_smpl_like, subdivided once"
        subdivide = True
    pose = np.zeros((model.n_joints, 3))
    pose[0] = Y_UP_TO_Z_UP_ROTVEC
    v = forward(model, None, pose, None, compute_normals=False).vertices
    f = np.asarray(model.faces)
    if subdivide:
        import trimesh

        v, f = trimesh.remesh.subdivide(v, f)
    v = v - [v[:, 0].mean(), v[:, 1].mean(), v[:, 2].min()]
    return np.asarray(v), np.asarray(f), f"{name}: {v.shape[0]} vertices, {f.shape[0]} faces"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30, help="frames per sensor")
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--sensors", type=int, default=4)
    ap.add_argument("--color-scale", type=float, default=0.5)
    ap.add_argument("--sub-exposures", type=int, default=None, help="vertex sets per frame (default: the sensor's, 3)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    load = os.getloadavg()[0]

    from kinemesh_core.marker_grid import MarkerGrid
    from kinemesh_core.simulation.render import RendererSpec, RenderJob, RenderOptions, RenderPool, StaticScene
    from kinemesh_core.simulation.sensor import look_at, make_sensor

    grid = MarkerGrid()
    scene = StaticScene.from_marker_grid(grid)
    centre = grid.centre_world
    opts = RenderOptions(color_scale=args.color_scale, threads=1)  # in-process runs measure one core
    specs = []
    for i in range(args.sensors):
        a = 2 * np.pi * i / args.sensors + 0.3
        eye = centre + np.array([3.2 * np.cos(a), 3.2 * np.sin(a), 1.9])
        specs.append(
            RendererSpec(make_sensor("kinect_v2", seed=i), look_at(eye, centre + np.array([0, 0, 0.9])), scene, opts)
        )
    v_rest, faces, body_desc = body_mesh()
    noise = specs[0].sensor.noise
    if args.sub_exposures is not None:
        from dataclasses import replace

        noise = replace(noise, n_sub_exposures=args.sub_exposures)
    n_sub = noise.n_sub_exposures
    offsets = noise.sub_exposure_offsets_s()

    def vertices_at(t: float) -> np.ndarray:
        """Body walking in a 1 m circle and turning: (S, V, 3) float32 for the sub-exposures around t."""
        out = []
        for dt in offsets:
            tt = t + dt
            yaw = 0.8 * tt
            c, s = np.cos(yaw), np.sin(yaw)
            R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            pos = centre + np.array([0.5 * np.cos(tt), 0.5 * np.sin(tt), 0.0])
            out.append(v_rest @ R.T + pos)
        return np.asarray(out, dtype=np.float32)

    jobs_depth, jobs_color = [], []
    for k in range(args.frames):
        for i in range(args.sensors):
            t = k / 30.0 + i * 0.008
            verts = vertices_at(t)
            jobs_depth.append(RenderJob(i, verts, seed=1000 * k + i, with_color=False, keep_truth=False))
            jobs_color.append(RenderJob(i, verts, seed=1000 * k + i, with_color=True, keep_truth=False))
    n = len(jobs_depth)
    results: dict[str, float] = {}

    from kinemesh_core.simulation.render import render_job

    t0 = time.perf_counter()
    renderers = [s.build() for s in specs]
    results["build_s_per_renderer"] = (time.perf_counter() - t0) / len(specs)
    t0 = time.perf_counter()
    for r in renderers:
        r.prepare_color()
    results["color_build_s_per_renderer"] = (time.perf_counter() - t0) / len(specs)
    for label, jobs in (("in_process_depth", jobs_depth), ("in_process_color", jobs_color)):
        t0, c0 = time.perf_counter(), time.process_time()
        for j in jobs:
            render_job(renderers[j.renderer], j, faces)
        results[f"{label}_fps"] = n / (time.perf_counter() - t0)
        # CPU time per frame: robust on a shared, busy machine; 2 idle cores give ~2000 / this frames/s
        results[f"{label}_cpu_ms_per_frame"] = 1e3 * (time.process_time() - c0) / n

    with RenderPool(specs, faces=faces, processes=args.processes) as pool:
        pool.render_many([RenderJob(i, None, seed=0) for i in range(args.sensors)] * args.processes)  # started
        for label, jobs in (("pool_depth", jobs_depth), ("pool_color", jobs_color)):
            t0, c0 = time.perf_counter(), time.process_time()
            for b in range(0, n, 4 * args.sensors):
                pool.render_many(jobs[b : b + 4 * args.sensors])
            results[f"{label}_fps"] = n / (time.perf_counter() - t0)
            # what the pool costs the calling process (pickling jobs and results)
            results[f"{label}_parent_cpu_ms_per_frame"] = 1e3 * (time.process_time() - c0) / n

    info = {
        "body": body_desc,
        "sensors": args.sensors,
        "frames": n,
        "sub_exposures": n_sub,
        "processes": args.processes,
        "color_scale": args.color_scale,
        "load_average_1min_at_start": round(load, 2),
        **{k: round(v, 3) for k, v in results.items()},
    }
    if args.json:
        print(json.dumps(info))
    else:
        print(f"{body_desc}; {args.sensors} Kinect v2 sensors, {n} frames, {n_sub} sub-exposures", file=sys.stderr)
        for k, v in results.items():
            print(f"  {k:28s} {v:8.2f}")
        take = 10 * 30 * args.sensors
        print(f"  10 s take, {args.sensors} sensors, depth+IR with the pool: {take / results['pool_depth_fps']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
