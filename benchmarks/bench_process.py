"""The whole `kinemesh process` of a take, per stage, with the evaluation of the same run (speed and accuracy
judged together), for this checkout and optionally other checkouts in the same run.

    .venv/bin/python benchmarks/bench_process.py SESSION [--take T] [--baseline /path/to/other/checkout] [--json]

SESSION must be calibrated (``kinemesh simulate default --out S && kinemesh calibrate S``). Each checkout runs as
its own command in a subprocess (``python -m app.cli``, that checkout on ``PYTHONPATH``), timed from outside:
wall time of the whole command (interpreter start and imports included) and its CPU time (``RUSAGE_CHILDREN``).
This checkout runs ``kinemesh bench --process`` (per-stage times and the evaluation in the same process); a
baseline without it runs ``kinemesh process`` and then this checkout's ``kinemesh evaluate`` on its result. The
runs alternate ``--repeat`` times (baseline first) so that both see the same machine load; the load average is
recorded with every run. Each run overwrites ``SESSION/results/<take>``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parents[1]


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _cli(root: Path, args: list[str]) -> tuple[subprocess.CompletedProcess[str], float, float]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    t0, c0 = time.perf_counter(), _children_cpu_s()
    proc = subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=root, env=env, capture_output=True,
                          text=True, check=False)  # fmt: skip
    return proc, time.perf_counter() - t0, _children_cpu_s() - c0


def _has_bench_process(root: Path) -> bool:
    return "run_process_benchmark" in (root / "app" / "commands" / "bench.py").read_text(encoding="utf-8")


def run_one(root: Path, session: Path, take: str) -> dict[str, Any]:
    """One whole command of checkout ``root`` on ``take``: wall, CPU, fits/s, stages (when it has them), evaluation."""
    load = os.getloadavg()
    if _has_bench_process(root):
        proc, wall, cpu = _cli(root, ["bench", "--process", str(session), "--take", take, "--json"])
        if proc.returncode != 0:
            raise SystemExit(f"{root}: bench --process failed: {proc.stderr[-2000:]}")
        inner = json.loads(proc.stdout)
        n = int(inner["frames_fitted"])
        ev = inner.get("evaluation")
        stages = inner["stages"]
    else:
        proc, wall, cpu = _cli(root, ["process", str(session), "--take", take, "--json"])
        if proc.returncode != 0:
            raise SystemExit(f"{root}: process failed: {proc.stderr[-2000:]}")
        n = int(json.loads(proc.stdout)["frames_fitted"])
        stages = None
        ev = None
        epr, _, _ = _cli(HERE, ["evaluate", str(session), "--take", take, "--json"])
        if epr.returncode == 0:
            tr = json.loads(epr.stdout)["tracking"]
            ev = {k: tr[k] for k in ("mpjpe_mm", "marker_rmse_mm_median", "surface_error_mm_mean")}
            ev["joint_angles_rms_deg"] = tr["joint_angles_rms_deg"]
    return {
        "checkout": str(root),
        "frames_fitted": n,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "fits_per_second_whole": round(n / wall, 2),
        "cpu_ms_per_fit": round(1000 * cpu / max(n, 1), 1),
        "load_average_before": [round(x, 2) for x in load],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "stages": stages,
        "evaluation": ev,
    }


def _print(r: dict[str, Any]) -> None:
    print(f"{r['checkout']}: {r['frames_fitted']} frames, {r['wall_s']:.1f} s wall, "
          f"{r['fits_per_second_whole']:.1f} fits/s of the whole command, {r['cpu_ms_per_fit']:.0f} ms CPU/fit, "
          f"load {r['load_average_before'][0]:.2f} -> {r['load_average_after'][0]:.2f}")  # fmt: skip
    for name, v in (r["stages"] or {}).items():
        print(f"    {name:<12} {v['wall_s']:7.2f} s wall {v['cpu_s']:7.2f} s CPU  x{int(v['count'])}")
    ev = r["evaluation"]
    if ev:
        angles = " ".join(
            f"{k.removesuffix('_flexion_rms_deg')}={v:.2f}" for k, v in ev["joint_angles_rms_deg"].items()
        )
        print(f"    MPJPE {ev['mpjpe_mm']:.2f} mm, marker RMSE {ev['marker_rmse_mm_median']:.2f} mm, "
              f"surface {ev['surface_error_mm_mean']:.2f} mm; angles RMS deg: {angles}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("--take", default="take-001")
    ap.add_argument("--baseline", type=Path, action="append", default=[], help="another checkout to time first")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    runs = []
    for _ in range(args.repeat):
        for root in (*args.baseline, HERE):
            r = run_one(root.resolve(), args.session.resolve(), args.take)
            runs.append(r)
            if not args.json:
                _print(r)
    if args.json:
        print(json.dumps({"session": str(args.session), "take": args.take, "runs": runs}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
