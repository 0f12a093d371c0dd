"""A simulated session's calibration in another world, processed and scored against the truth moved the same way.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_world.py SESSION TAKE OUT WORLD    # WORLD: yup | cam0 | tilt3 | none

OUT gets SESSION's captures and truth (symlinked) and its calibration with every ``T_world_camera`` moved by the
world change: ``yup`` a y-up world with its origin elsewhere, ``cam0`` the first camera's own frame, ``tilt3`` a 3°
tilt. Then ``kinemesh process`` (the ``kinemesh`` beside this interpreter; ``PYTHONPATH`` picks the checkout it
runs), and one JSON line: its exit status and warnings, MPJPE, lost fits and the flexion RMS of knees, hips and
elbows over the resampled output.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from kinemesh_core.angles import joint_angles
from kinemesh_core.body_model import load_default
from kinemesh_core.results import read_result
from kinemesh_core.simulation.truth import read_truth
from kinemesh_core.transforms import invert_transform, rotvec_to_matrix

ANGLES = ("knee_l", "knee_r", "hip_l", "hip_r", "elbow_l", "elbow_r")


def world_change(kind: str, T_cam0: np.ndarray) -> np.ndarray:
    """The rigid (4, 4) from the simulated z-up world into the ``kind`` world."""
    W = np.eye(4)
    if kind == "yup":
        W[:3, :3] = rotvec_to_matrix(np.array([-np.pi / 2, 0.0, 0.0]))
        W[:3, 3] = [0.3, 0.9, -0.2]
    elif kind == "cam0":
        W = invert_transform(T_cam0)
    elif kind == "tilt3":
        W[:3, :3] = rotvec_to_matrix(np.radians(3.0) * np.array([0.6, 0.8, 0.0]))
    elif kind != "none":
        raise SystemExit(f"unknown world {kind!r}: yup, cam0, tilt3 or none")
    return W


def session_copy(session: Path, out: Path) -> None:
    """``out`` (emptied first) with ``session``'s captures and truth symlinked and its ``session.json`` copied: a
    session to calibrate or process again without copying its recordings."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for name in ("captures", "truth"):
        (out / name).symlink_to(session.resolve() / name)
    shutil.copy(session / "session.json", out / "session.json")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("session", type=Path)
    ap.add_argument("take")
    ap.add_argument("out", type=Path)
    ap.add_argument("world")
    a = ap.parse_args(argv)
    cal = json.loads((a.session / "calibration.json").read_text())
    W = world_change(a.world, np.array(cal["cameras"][0]["T_world_camera"]))
    for c in cal["cameras"]:
        c["T_world_camera"] = (W @ np.array(c["T_world_camera"])).tolist()
    session_copy(a.session, a.out)
    (a.out / "calibration.json").write_text(json.dumps(cal))
    t0 = time.monotonic()
    kinemesh = str(Path(sys.executable).with_name("kinemesh"))
    p = subprocess.run([kinemesh, "process", str(a.out), "--take", a.take], capture_output=True, text=True)
    report: dict[str, object] = {
        "world": a.world,
        "process_rc": p.returncode,
        "process_s": round(time.monotonic() - t0, 1),
        "warnings": [line for line in p.stderr.splitlines() if "WARNING" in line or "error" in line][:4],
    }
    if p.returncode == 0:
        res, truth = read_result(a.out, a.take), read_truth(a.session)
        ct = truth.capture(a.take)
        tp = truth.master_ns_to_s(res.t_master_ns)
        ok = (tp >= ct.t_s[0]) & (tp <= ct.t_s[-1])
        tj = np.stack(
            [
                np.stack([np.interp(tp, ct.t_s, ct.joints[:, j, k]) for k in range(3)], -1)
                for j in range(ct.joints.shape[1])
            ],
            1,
        )
        tj = tj @ W[:3, :3].T + W[:3, 3]
        model = load_default()
        pa, ta = joint_angles(model, res.betas, res.poses), joint_angles(model, truth.betas, ct.poses)
        rms = {}
        for n in ANGLES:
            i = pa.names.index(f"{n}_flexion")
            tv = np.interp(tp[ok], ct.t_s, ta.values_deg[:, i])
            rms[n] = round(float(np.sqrt(np.mean((pa.values_deg[ok, i] - tv) ** 2))), 2)
        report |= {
            "mpjpe_mm": round(float(1000 * np.linalg.norm(res.joints - tj, axis=2)[ok].mean()), 2),
            "lost": int(np.sum(res.fit_status == "lost")),
            "flexion_rms_deg": rms,
        }
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
