"""Calibration time for a simulated 4-camera Kinect v2 rig (target < 5 s), per stage.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_calibration.py [--frames 8] [--repeat 3]

Renders the calibration frames once (not timed), then times ``calibrate`` (wall and CPU) and its stages.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kinemesh_core.calibration import calibrate
from kinemesh_core.calibration.pipeline import observe_camera
from kinemesh_core.marker_grid import MarkerGrid
from tests._calibration_fixtures import pose_errors, render_captures, ring_rig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    grid = MarkerGrid()
    cams = ring_rig(grid, seed=1)
    caps = render_captures(grid, cams, n_frames=a.frames, person_xy=(1.5, 1.5))
    walls, cpus = [], []
    for _ in range(a.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        res = calibrate(caps, grid)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    t0, c0 = time.perf_counter(), time.process_time()
    for c in caps:
        observe_camera(c)
    obs_cpu = time.process_time() - c0
    errs = [pose_errors(cs.T_world_camera, res.camera(cs.name).T_world_camera) for cs in cams]  # type: ignore[arg-type]
    print(
        json.dumps(
            {
                "cameras": len(caps),
                "frames_per_camera": a.frames,
                "calibrate_wall_s_min": round(min(walls), 3),
                "calibrate_cpu_s_min": round(min(cpus), 3),
                "observe_cpu_s_all_cameras": round(obs_cpu, 3),
                "verdict": res.verdict,
                "rotation_error_deg_max": round(max(e[0] for e in errs), 4),
                "translation_error_mm_max": round(max(e[1] for e in errs), 3),
                "residual_rms_mm": round(res.residual_rms_mm, 3),
                "load_note": "wall clock on a shared 2-core machine; CPU time is the code's cost",
                "numpy": np.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
