"""Speed of ``kinemesh import`` on the generic multi-camera folder, as one JSON object.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_import.py [--cameras 4] [--frames 150] [--workers 2]
        [--width 512 --height 424] [--keep DIR]

Writes a folder of ``cameras`` × ``frames`` 16-bit depth PNGs (a smooth body-like surface with Kinect-like noise
and holes, so the PNGs compress like real ones) plus a colour JPEG every depth frame, then imports it and
reports depth frames per wall second (PNG decoding, depth conversion, MCAP writing; the folder's making is not
counted). CPU time is this process's (threads included).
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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def make_folder(root: Path, cameras: int, frames: int, w: int, h: int) -> int:
    import cv2
    import yaml

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w]
    n_bytes = 0
    for c in range(cameras):
        cam = root / f"k{c + 1}"
        (cam / "depth").mkdir(parents=True)
        (cam / "color").mkdir()
        intr = {"width": w, "height": h, "fx": 365.0, "fy": 365.0, "cx": (w - 1) / 2, "cy": (h - 1) / 2,
                "distortion": [0.09, -0.27, 0.0, 0.0, 0.09], "depth_unit_m": 0.001}  # fmt: skip
        (cam / "intrinsics.json").write_text(json.dumps(intr))
        _, jpg = cv2.imencode(".jpg", rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        for k in range(frames):
            cx = w / 2 + 40 * np.sin(k / 15)
            body = 2500 - 300 * np.exp(-((xx - cx) ** 2 / 2000 + (yy - h / 2) ** 2 / 8000))
            d = (body + rng.normal(0, 2, (h, w))).astype(np.uint16)
            d[rng.random((h, w)) < 0.03] = 0
            t = int(k * 1e9 / 30 + c * 7e6)
            p = cam / "depth" / f"{t}.png"
            cv2.imwrite(str(p), d)
            n_bytes += p.stat().st_size
            (cam / "color" / f"{t + 9_000_000}.jpg").write_bytes(jpg.tobytes())
    dur = frames / 30
    rig = {"clock": {"kind": "shared"},
           "captures": [{"name": "init-001", "kind": "init", "start_s": 0.0, "end_s": dur / 3},
                        {"name": "take-001", "kind": "take", "start_s": dur / 3, "end_s": dur + 1}]}  # fmt: skip
    (root / "rig.yaml").write_text(yaml.safe_dump(rig))
    return n_bytes


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--frames", type=int, default=150, help="depth frames per camera")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=424)
    ap.add_argument("--keep", metavar="DIR", help="keep the folder and the session here")
    args = ap.parse_args()

    from kinemesh_core.importing import import_source

    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-import-"))
    try:
        src = tmp / "folder"
        png_bytes = make_folder(src, args.cameras, args.frames, args.width, args.height)
        os.sync()
        load0 = os.getloadavg()
        cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        res = import_source(src, tmp / "session", workers=args.workers)
        wall = time.perf_counter() - t0
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
        out = {
            "cameras": args.cameras,
            "frames_per_camera": args.frames,
            "image": f"{args.width}x{args.height}",
            "workers": args.workers,
            "depth_frames": res.depth_frames,
            "png_mb": round(png_bytes / 1e6, 1),
            "wall_s": round(wall, 3),
            "frames_per_s": round(res.depth_frames / wall, 1),
            "cpu_s": round(cpu, 3),
            "frames_per_cpu_s": round(res.depth_frames / cpu, 1) if cpu > 0 else None,
            "loadavg_1min_before": round(load0[0], 2),
            "cpu_count": os.cpu_count(),
        }
        print(json.dumps(out))
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    raise SystemExit(main())
