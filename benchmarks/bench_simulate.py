"""Wall and CPU time of a whole simulated session (what ``kinemesh simulate`` does), as one JSON object.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_simulate.py [SCENARIO: a file or bundled name, default long-take-benchmark]
        [--workers 2] [--keep DIR]

CPU time is counted for this process (body posing, recording writer, truth) and for the render workers
(children); on a busy machine the wall clock mostly measures other processes, CPU / cores is the code's cost.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="long-take-benchmark")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep", metavar="DIR", help="write the session here (default: a temporary folder, removed)")
    args = ap.parse_args()

    from kinemesh_core.simulation.scenario import load_scenario
    from kinemesh_core.simulation.session import simulate_session

    sc = load_scenario(args.scenario)
    tmp = None if args.keep else tempfile.mkdtemp(prefix="bench-sim-")
    out = Path(args.keep) if args.keep else Path(tmp) / "session"  # type: ignore[arg-type]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    summary = simulate_session(sc, out, workers=args.workers)
    wall = time.perf_counter() - t0
    me = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_main = me.ru_utime + me.ru_stime
    cpu_workers = ch.ru_utime + ch.ru_stime
    take_frames = sum(sum(c.frames.values()) for c in summary.captures if c.kind == "take")
    cpu_per_frame = (cpu_main + cpu_workers) / max(summary.frames_rendered, 1)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    result = {
        "scenario": sc.name,
        "sensors": len(summary.sensors),
        "frames": summary.frames_rendered,
        "take_frames": take_frames,
        "wall_s": round(wall, 2),
        "cpu_main_s": round(cpu_main, 2),
        "cpu_workers_s": round(cpu_workers, 2),
        "cpu_ms_per_frame": round(1000 * cpu_per_frame, 1),
        "estimated_wall_s_on_2_idle_cores": round((cpu_main + cpu_workers) / 2, 1),
        "estimated_take_wall_s_on_2_idle_cores": round(cpu_per_frame * take_frames / 2, 1),
        "session_mb": round(size / 2**20, 1),
        "loadavg_before": [round(x, 1) for x in load0],
        "loadavg_after": [round(x, 1) for x in os.getloadavg()],
    }
    print(json.dumps(result))
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
