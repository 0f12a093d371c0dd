"""A simulated session written out as another rig's recording, imported, processed and scored against its truth.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_import_roundtrip.py SESSION --take NAME
        [--depth-unit-m 0.0001] [--keep DIR] [--json]

What an independent evaluation does with a recording of its own rig, on data whose truth we have: every calibrated
camera of ``SESSION`` (a calibrated simulated session) becomes a camera folder of the generic format
(``docs/import.md``) — 16-bit depth PNGs in ``depth_unit_m`` counts and the colour JPEGs, each named by its time
on a *declared* free-running camera clock (``t_camera = (1 + drift)·t_master + offset``, a different offset and
drift per camera), the calibration's poses and depth biases in ``rig.yaml`` — with the init capture and the take.
Then ``kinemesh import``, ``kinemesh process`` and ``kinemesh evaluate`` (the truth copied beside), and the same
take's evaluation of the original session (``--process-native`` processes it first, else its existing result is
used). Both evaluations are printed: the import path must not cost accuracy.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: Declared clocks of the written cameras, in turn: (offset_ns, drift_ppm).
CLOCKS = ((2_500_000_000, 40.0), (1_200_000_000, -25.5), (700_000_000, 12.0), (3_100_000_000, -48.0))


def _camera_ns(t_master_ns: int, offset_ns: int, drift_ppm: float) -> int:
    return int(t_master_ns) + round(int(t_master_ns) * drift_ppm * 1e-6) + offset_ns


def write_folder(session_dir: Path, take: str, out: Path, depth_unit_m: float) -> dict[str, int]:
    """Write ``session_dir``'s init capture and ``take`` as a generic folder in ``out``; frames written per kind."""
    import cv2
    import yaml

    from kinemesh_core.calibration import load_calibration
    from kinemesh_core.recording import open_session

    s = open_session(session_dir)
    cal = load_calibration(session_dir / "calibration.json")
    init = s.captures("init")[0].name
    sensors = [i for i in s.manifest.sensors if i.sensor_id in {c.sensor_id for c in cal.cameras}]
    clocks = {info.sensor_id: CLOCKS[k % len(CLOCKS)] for k, info in enumerate(sensors)}
    rig: dict = {"clock": {"kind": "per_camera", "cameras": {}}, "cameras": {}, "captures": []}
    counts = {"depth": 0, "color": 0}
    scale = 1e-3 / depth_unit_m
    for info in sensors:
        sid = info.sensor_id
        off, drift = clocks[sid]
        rig["clock"]["cameras"][sid] = {"offset_ns": off, "drift_ppm": drift}
        intr = {**info.depth.to_dict(), "depth_unit_m": depth_unit_m, "model": info.model}
        if info.color is not None:
            intr["color"] = info.color.to_dict()
            intr["T_depth_color"] = np.asarray(info.T_depth_color).tolist()
        (out / sid / "depth").mkdir(parents=True)
        (out / sid / "color").mkdir()
        (out / sid / "intrinsics.json").write_text(json.dumps(intr))
        c = cal.camera(sid)
        rig["cameras"][sid] = {"T_world_camera": np.asarray(c.T_world_camera).tolist(),
                               "depth_bias_mm": float(c.depth_bias_mm)}  # fmt: skip
    for cap in (init, take):
        t_lo: int | None = None
        t_hi: int | None = None
        for f in s.frames(cap, [i.sensor_id for i in sensors]):
            t_lo = f.t_master_ns if t_lo is None else t_lo
            t_hi = f.t_master_ns
            counts_img = np.rint(f.depth_mm.astype(np.float64) * scale)
            counts_img[counts_img > 65535] = 0  # beyond what the unit can hold: no data
            name = f"{_camera_ns(f.t_master_ns, *clocks[f.sensor_id])}.png"
            cv2.imwrite(str(out / f.sensor_id / "depth" / name), counts_img.astype(np.uint16))
            counts["depth"] += 1
        for info in sensors:
            for cf in s.color_frames(cap, info.sensor_id):
                name = f"{_camera_ns(cf.t_master_ns, *clocks[info.sensor_id])}.jpg"
                (out / info.sensor_id / "color" / name).write_bytes(bytes(cf.jpeg))
                counts["color"] += 1
        assert t_lo is not None and t_hi is not None, f"capture {cap} has no frames"
        rig["captures"].append({"name": cap, "kind": s.manifest.capture(cap).kind,
                                "start_s": (t_lo - 1_000_000) / 1e9, "end_s": (t_hi + 1_000_000) / 1e9})  # fmt: skip
    (out / "rig.yaml").write_text(yaml.safe_dump(rig))
    return counts


def _kinemesh(*args: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "app.cli", *args, "--json"], capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise SystemExit(f"kinemesh {' '.join(args)} failed ({r.returncode}): {r.stderr[-2000:]}")
    return json.loads(r.stdout)


def _scores(ev: dict) -> dict:
    tr = ev["tracking"]
    keep = ("mpjpe_mm", "marker_rmse_mm_median", "surface_error_mm_mean", "joint_angles_rms_deg", "frames_lost")
    out = {k: tr[k] for k in keep if k in tr}
    if tr.get("init"):
        out["init"] = {k: tr["init"][k] for k in ("status", "joint_error_mm_mean", "wrong_limbs") if k in tr["init"]}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("session", type=Path)
    ap.add_argument("--take", required=True)
    ap.add_argument("--depth-unit-m", type=float, default=0.0001)
    ap.add_argument("--process-native", action="store_true", help="process the original session's take first")
    ap.add_argument("--keep", type=Path, help="keep the written folder and the imported session here")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    root = args.keep or Path(tempfile.mkdtemp(prefix="kinemesh-roundtrip-"))
    try:
        src, out = root / "recording", root / "imported"
        t0 = time.perf_counter()
        counts = write_folder(args.session, args.take, src, args.depth_unit_m)
        t_write = time.perf_counter() - t0
        imp = _kinemesh("import", str(src), "--out", str(out))
        proc = _kinemesh("process", str(out), "--take", args.take)
        shutil.copytree(args.session / "truth", out / "truth")
        imported = _kinemesh("evaluate", str(out), "--take", args.take)
        if args.process_native:
            _kinemesh("process", str(args.session), "--take", args.take)
        native = _kinemesh("evaluate", str(args.session), "--take", args.take)
        report = {
            "session": str(args.session),
            "take": args.take,
            "depth_unit_m": args.depth_unit_m,
            "written": counts,
            "write_s": round(t_write, 1),
            "import_frames_per_s": imp.get("frames_per_s"),
            "frames_fitted": proc.get("frames_fitted"),
            "frames_lost": proc.get("frames_lost"),
            "init_status": proc.get("init_status"),
            "imported": _scores(imported),
            "native": _scores(native),
            "loadavg_1min": os.getloadavg()[0],
        }
        print(json.dumps(report, indent=None if args.json else 1))
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
