"""A calibrated simulated session with static clutter composited into its depth, imported, processed, scored.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_clutter.py SESSION --take T --out DIR [--bench-x 1.3]
        [--scene all|objects|wall] [--checkout /other/checkout]

Boxes rendered into every camera's depth by z-buffer (open3d ray casting, the calibration's poses): a 0.1 x 8 x 3 m
wall 3.6 m from the grid centre (1.5, 1.5), a 1.2 x 0.4 x 0.45 m bench ``--bench-x`` m off, a 0.4 x 0.3 x 1.75 m
standing "coach" 1.56 m off and a 6 cm stand under each camera. The init capture and the take are written as a
generic folder (``bench_import_roundtrip.write_folder``), imported, processed and evaluated against the session's
truth with ``--checkout`` (default this one). Prints one JSON object: the process summary's status and the scores.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CENTRE = (1.5, 1.5)


def _box(c: tuple[float, float, float], size: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    h = np.asarray(size, dtype=np.float64) / 2
    v = np.array([[c[0] + sx * h[0], c[1] + sy * h[1], c[2] + sz * h[2]]
                  for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)])  # fmt: skip
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return v, np.array([f for a, b, c_, d in quads for f in ((a, b, c_), (a, c_, d))], dtype=np.int64)


def clutter_mesh(cameras: list[np.ndarray], scene: str, bench_x: float) -> tuple[np.ndarray, np.ndarray]:
    """The clutter as one triangle mesh (world frame, z up, floor at 0)."""
    cx, cy = CENTRE
    parts = []
    if scene in ("all", "objects"):
        parts += [
            _box((cx + bench_x, cy, 0.225), (1.2, 0.4, 0.45)),
            _box((cx - 1.0, cy + 1.2, 0.875), (0.4, 0.3, 1.75)),
        ]
        for T in cameras:
            p = T[:3, 3]
            parts.append(_box((p[0], p[1], (p[2] - 0.1) / 2), (0.06, 0.06, p[2] - 0.1)))
    if scene in ("all", "wall"):
        parts.append(_box((cx - 3.6, cy, 1.5), (0.1, 8.0, 3.0)))
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return np.concatenate([v for v, _ in parts]), np.concatenate(
        [f + o for (_, f), o in zip(parts, offsets, strict=True)]
    )


def _cli(checkout: Path, *args: str) -> tuple[int, dict[str, Any], str]:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    p = subprocess.run([sys.executable, "-m", "app.cli", *args, "--json"], capture_output=True, text=True,
                       cwd=checkout, env=env, check=False)  # fmt: skip
    try:
        out = json.loads(p.stdout) if p.stdout.strip() else {}
    except json.JSONDecodeError:
        out = {}
    return p.returncode, out, p.stderr[-1500:]


def main(argv: list[str] | None = None) -> int:
    import kinemesh_core.recording as rec
    from benchmarks.bench_import_roundtrip import write_folder
    from kinemesh_core.calibration import load_calibration
    from tests._fitting_fixtures import render_depth_mm

    ap = argparse.ArgumentParser()
    ap.add_argument("session", type=Path)
    ap.add_argument("--take", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--bench-x", type=float, default=1.3)
    ap.add_argument("--scene", choices=("all", "objects", "wall"), default="all")
    ap.add_argument("--checkout", type=Path, default=ROOT)
    a = ap.parse_args(argv)
    cal = load_calibration(a.session / "calibration.json")
    session = rec.open_session(a.session)
    poses = {c.sensor_id: np.asarray(c.T_world_camera) for c in cal.cameras if c.T_world_camera is not None}
    verts, faces = clutter_mesh(list(poses.values()), a.scene, a.bench_x)
    clutter = {i.sensor_id: render_depth_mm(verts, faces, i.depth, poses[i.sensor_id])
               for i in session.manifest.sensors if i.sensor_id in poses}  # fmt: skip

    class Cluttered:
        """The session whose frames carry the clutter (nearer than the scene, or where it had no depth)."""

        def __init__(self, inner: rec.Session) -> None:
            self._inner = inner

        def __getattr__(self, name: str) -> Any:
            return getattr(self._inner, name)

        def frames(self, capture: str, sensors: list[str] | None = None) -> Iterator[rec.TimedFrame]:
            for f in self._inner.frames(capture, sensors):
                c, d = clutter[f.sensor_id], f.depth_mm
                near = (c > 0) & ((d == 0) | (c < d))
                yield replace(f, depth_mm=np.where(near, c, d).astype(np.uint16))

    real_open = rec.open_session
    if a.out.exists():
        shutil.rmtree(a.out)
    src, imported = a.out / "recording", a.out / "imported"
    rec.open_session = lambda p: Cluttered(real_open(p))  # type: ignore[assignment,return-value]
    try:
        write_folder(a.session, a.take, src, 0.001)
    finally:
        rec.open_session = real_open
    rc, _, err = _cli(a.checkout, "import", str(src), "--out", str(imported))
    if rc != 0:
        raise SystemExit(f"import failed: {err}")
    rc, proc, err = _cli(a.checkout, "process", str(imported), "--take", a.take)
    shutil.copytree(a.session / "truth", imported / "truth")
    _, ev, _ = _cli(ROOT, "evaluate", str(imported), "--take", a.take)
    t = ev.get("tracking", ev)
    print(json.dumps({
        "scene": a.scene, "bench_x_m": a.bench_x, "process_rc": rc,
        **{k: proc.get(k) for k in ("init_status", "frames_lost", "frames_poor", "median_unexplained_fraction")},
        "init_joint_error_mm": (t.get("init") or {}).get("joint_error_mm_mean"), "mpjpe_mm": t.get("mpjpe_mm"),
        "angles_rms_deg": t.get("joint_angles_rms_deg"), "loadavg_1min": os.getloadavg()[0],
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
