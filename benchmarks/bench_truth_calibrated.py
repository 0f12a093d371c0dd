"""A simulated session processed with its calibration taken from the truth (poses and depth biases), and scored.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_truth_calibrated.py SESSION TAKE OUT

Separates the tracking from the floor-marker calibration: a rig whose sensors cannot all calibrate from the markers
(a Kinect v1's narrower view misses the axis markers) or whose calibration error would mask the tracking's. OUT gets
SESSION's captures and truth (symlinked), ``kinemesh calibrate OUT --from`` a cameras file of the true
``T_world_camera`` and depth bias per sensor, then ``kinemesh process`` and ``kinemesh evaluate`` (the ``kinemesh``
beside this interpreter; ``PYTHONPATH`` picks the checkout). Prints one JSON line: the process summary's status,
the floor-noise note it logged, and the scores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from benchmarks.bench_world import session_copy
from kinemesh_core.simulation.truth import read_truth


def _cli(*args: str) -> tuple[int, dict[str, Any], str]:
    kinemesh = str(Path(sys.executable).with_name("kinemesh"))
    p = subprocess.run([kinemesh, *args, "--json"], capture_output=True, text=True)
    try:
        out = json.loads(p.stdout) if p.stdout.strip() else {}
    except json.JSONDecodeError:
        out = {}
    return p.returncode, out, p.stderr


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("session", type=Path)
    ap.add_argument("take")
    ap.add_argument("out", type=Path)
    a = ap.parse_args(argv)
    truth = read_truth(a.session)
    session_copy(a.session, a.out)
    cams = {
        sid: {"T_world_camera": np.asarray(st.T_world_camera).tolist(), "depth_bias_mm": float(st.unit["bias_mm"])}
        for sid, st in truth.sensors.items()
    }
    cal_file = a.out / "truth_cameras.yaml"
    cal_file.write_text(yaml.safe_dump({"cameras": cams}))
    rc, _, err = _cli("calibrate", str(a.out), "--from", str(cal_file))
    if rc != 0:
        raise SystemExit(f"calibrate --from failed: {err}")
    rc, proc, err = _cli("process", str(a.out), "--take", a.take)
    _, ev, _ = _cli("evaluate", str(a.out), "--take", a.take)
    t = ev.get("tracking", ev)
    noise = [line.split(": ", 1)[-1] for line in err.splitlines() if "depth noise" in line]
    print(json.dumps({
        "process_rc": rc, "floor_noise": noise[0] if noise else None,
        **{k: proc.get(k) for k in ("init_status", "frames_lost", "frames_poor")},
        "init_joint_error_mm": (t.get("init") or {}).get("joint_error_mm_mean"), "mpjpe_mm": t.get("mpjpe_mm"),
        "angles_rms_deg": t.get("joint_angles_rms_deg"),
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
