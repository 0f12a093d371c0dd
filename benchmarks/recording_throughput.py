"""Write/read throughput of the recording format with full-size Kinect v2 frames.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/recording_throughput.py [--frames 90] [--no-color] [--repeat 3]

Frames: 512x424 depth (a floor plane and a body-sized blob with 1-3 mm noise and 3 % invalid pixels, like a
Kinect v2 frame), 512x424 IR, and a 1920x1080 JPEG (quality 90) of a textured image. Prints one JSON line
per codec, with wall-clock rates and CPU time per frame (process time: less sensitive to a loaded machine).
Real depth compresses better than this noise-dominated synthetic frame.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from kinemesh_core.recording import Frame, RecordingWriter, check_recording, iter_frames


def synthetic_frames(n: int, color: bool, seed: int = 0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    h, w = 424, 512
    v, u = np.mgrid[0:h, 0:w]
    floor = 2000.0 + (v - 212) * 4.0
    jpeg = None
    if color:
        import cv2

        img = (rng.integers(0, 255, (1080 // 8, 1920 // 8, 3), dtype=np.uint8)).repeat(8, 0).repeat(8, 1)
        img = cv2.GaussianBlur(img, (15, 15), 4)
    frames = []
    for i in range(n):
        if color:
            # a different JPEG per frame (an identical one would compress across frames of a chunk)
            noisy = np.clip(img.astype(np.int16) + rng.integers(-6, 7, img.shape), 0, 255).astype(np.uint8)
            ok, buf = cv2.imencode(".jpg", np.roll(noisy, 7 * i, axis=1), [cv2.IMWRITE_JPEG_QUALITY, 90])
            assert ok
            jpeg = buf.tobytes()
        cx = 256 + 40 * np.sin(i / 10)
        body = ((u - cx) ** 2 / 60**2 + (v - 200) ** 2 / 150**2) < 1
        z = np.where(body, 1800.0, floor) + rng.normal(0, 2.0, (h, w))
        z[rng.random((h, w)) < 0.03] = 0
        ir = np.clip(rng.gamma(2.0, 300.0, (h, w)), 0, 65535)
        frames.append(
            Frame("k1", "take-001", i, 10**18 + i * 33_333_333, z.astype(np.uint16), ir.astype(np.uint16), jpeg)
        )
    return frames


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--no-color", action="store_true")
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs per codec")
    args = ap.parse_args()
    frames = synthetic_frames(args.frames, not args.no_color)
    raw = sum(f.depth_mm.nbytes + (f.ir.nbytes if f.ir is not None else 0) + len(f.color_jpeg or b"") for f in frames)
    with tempfile.TemporaryDirectory() as d:
        for codec in ("lz4", "zstd", "none"):
            best: dict[str, float] = {}
            for rep in range(args.repeat):  # best of N: the machine is shared
                p = Path(d) / f"{codec}-{rep}.mcap"
                t = time.perf_counter()
                c = time.process_time()
                with RecordingWriter(p, sensor_id="k1", capture="take-001", compression=codec) as w:  # type: ignore[arg-type]
                    for f in frames:
                        w.write_frame(f)
                m = {"t_write": time.perf_counter() - t, "c_write": time.process_time() - c}
                t = time.perf_counter()
                c = time.process_time()
                n = 0
                for f in iter_frames(p):
                    n += int(f.depth_mm[0, 0] >= 0)
                m |= {"t_read": time.perf_counter() - t, "c_read": time.process_time() - c}
                t = time.perf_counter()
                rep_ok = check_recording(p, verify=True).ok
                m["t_check"] = time.perf_counter() - t
                assert n == len(frames) and rep_ok
                best = {k: min(v, best.get(k, v)) for k, v in m.items()}
                size = p.stat().st_size
                p.unlink()
            t_write, c_write, t_read, c_read, t_check = (
                best[k] for k in ("t_write", "c_write", "t_read", "c_read", "t_check")
            )
            print(
                json.dumps(
                    {
                        "codec": codec,
                        "frames": len(frames),
                        "color": not args.no_color,
                        "raw_MB_per_frame": round(raw / len(frames) / 1e6, 3),
                        "file_MB_per_frame": round(size / len(frames) / 1e6, 3),
                        "ratio": round(raw / size, 2),
                        "write_fps": round(len(frames) / t_write, 1),
                        "write_MBps_raw": round(raw / t_write / 1e6, 1),
                        "write_cpu_ms_per_frame": round(c_write / len(frames) * 1e3, 2),
                        "read_fps": round(len(frames) / t_read, 1),
                        "read_MBps_raw": round(raw / t_read / 1e6, 1),
                        "read_cpu_ms_per_frame": round(c_read / len(frames) * 1e3, 2),
                        "verify_fps": round(len(frames) / t_check, 1),
                    }
                )
            )


if __name__ == "__main__":
    main()
