"""Body-model speed: forward pass (shape + LBS + normals) and Jacobians of the default model.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_body_model.py [--json] [--repeats N]

Prints the median, 10th percentile and minimum time in milliseconds of each operation. On a shared,
loaded machine the median is mostly other processes; the minimum is the uncontended cost.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kinemesh_core import body_model as bm


def _time(fn: Callable[[], object], repeats: int) -> dict[str, float]:
    fn()  # warm caches (per-model precomputations happen on the first call)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    a = np.array(ts)
    return {"median_ms": float(np.median(a)), "p10_ms": float(np.percentile(a, 10)), "min_ms": float(a.min())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--visible", type=int, default=3000, help="vertices in the Jacobian")
    args = ap.parse_args()

    model = bm.load_default()
    rng = np.random.default_rng(0)
    betas = rng.normal(0, 1, model.n_betas)
    pose = rng.normal(0, 0.3, (model.n_joints, 3))
    transl = np.array([1.0, 2.0, 0.9])
    posed = bm.forward(model, betas, pose, transl)
    ids = np.sort(rng.choice(model.n_vertices, args.visible, replace=False))
    normals = posed.normals[ids]
    T = 120
    poses = rng.normal(0, 0.3, (T, model.n_joints, 3))
    transls = rng.normal(0, 1, (T, 3))
    r = args.repeats
    buf_pose = np.empty((args.visible, 3, 3 + 3 * model.n_joints))
    buf_p2p = np.empty((args.visible, 3 + 3 * model.n_joints))
    results = {
        "model": {"name": model.name, "vertices": model.n_vertices, "joints": model.n_joints, "betas": model.n_betas},
        "forward (shape + LBS + normals)": _time(lambda: bm.forward(model, betas, pose, transl), r),
        "forward without normals": _time(lambda: bm.forward(model, betas, pose, transl, compute_normals=False), r),
        f"pose_jacobian ({args.visible} vertices)": _time(lambda: bm.pose_jacobian(model, posed, ids), r),
        f"point_to_plane_jacobian ({args.visible} vertices)": _time(
            lambda: bm.point_to_plane_jacobian(model, posed, ids, normals), r
        ),
        f"pose_jacobian ({args.visible} vertices, out= buffer)": _time(
            lambda: bm.pose_jacobian(model, posed, ids, out=buf_pose), r
        ),
        f"point_to_plane_jacobian ({args.visible} vertices, out= buffer)": _time(
            lambda: bm.point_to_plane_jacobian(model, posed, ids, normals, out=buf_p2p), r
        ),
        f"shape_jacobian ({args.visible} vertices)": _time(lambda: bm.shape_jacobian(model, posed, ids), r),
        f"forward_batch ({T} frames), per frame": {
            k: v / T for k, v in _time(lambda: bm.forward_batch(model, betas, poses, transls), max(3, r // 20)).items()
        },
    }
    if args.json:
        print(json.dumps(results))
        return
    print(f"{results['model']}")
    for k, v in results.items():
        if k != "model":
            print(f"{k:62s} median {v['median_ms']:7.3f}   p10 {v['p10_ms']:7.3f}   min {v['min_ms']:7.3f} ms")


if __name__ == "__main__":
    main()
