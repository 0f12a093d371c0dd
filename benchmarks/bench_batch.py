"""Takes per minute of `kinemesh batch` with 1 and 2 LocalCluster workers (docs/scaling.md).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_batch.py [--sessions 4] [--json]

Simulates one small session (3 Kinect v2 sensors, synthetic body, 1 s take), copies it into N session
folders, calibrates them once, then times `kinemesh batch --force` over all of them with 1 and 2 workers.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from app.batch import run_batch, run_cli
from kinemesh_core.simulation import parse_scenario, simulate_session

SCENARIO = {
    "name": "bench-batch",
    "seed": 5,
    "sensors": {"model": "kinect_v2", "count": 3, "layout": {"radius_m": 2.7, "height_m": 1.8}},
    "subject": {"body_model": "synthetic", "betas": [0.2, -0.1]},
    "captures": {
        "calibration": {"duration_s": 0.3},
        "init": {"duration_s": 0.3},
        "takes": [{"name": "take-001", "duration_s": 1.0, "motions": [{"name": "running_in_place"}]}],
    },
}


def main_(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    root = Path(tempfile.mkdtemp(prefix="kinemesh-bench-batch-"))
    try:
        src = root / "src"
        simulate_session(parse_scenario(SCENARIO), src, workers=1)
        if run_cli(["calibrate", str(src), "--json"])[0] != 0:
            raise SystemExit("calibration of the benchmark session failed")
        sessions = []
        for i in range(args.sessions):
            d = root / f"s{i}"
            shutil.copytree(src, d)
            sessions.append(d)
        out = {}
        for workers in (1, 2):
            t0 = time.perf_counter()
            rep = run_batch(sessions, workers=workers, force=True)
            dt = time.perf_counter() - t0
            ok = sum(o.ok for o in rep.outcomes)
            out[f"workers_{workers}"] = {
                "seconds": round(dt, 1),
                "takes": len(sessions),
                "ok": ok,
                "takes_per_minute": round(60 * len(sessions) / dt, 2),
            }
        out["speedup"] = round(out["workers_2"]["takes_per_minute"] / out["workers_1"]["takes_per_minute"], 2)
        print(json.dumps(out) if args.json else json.dumps(out, indent=1))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main_())
