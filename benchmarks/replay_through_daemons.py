"""End to end through the distributed half: replay a recorded session's sensors through playback daemons (one
process each, in lockstep), record the captures again over the network, pull and assemble them on the master,
then run the tracking pipeline on the assembled session.

Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/replay_through_daemons.py SRC_SESSION OUT_SESSION \\
        [--captures init,take-001] [--process-take take-001] [--max-frames 200]

``SRC_SESSION`` is e.g. the output of ``kinemesh simulate``. Its ``calibration.json`` (if present) is passed to
``kinemesh process`` (the rig did not move). Prints one JSON object: per capture, frames recorded by each daemon
vs frames assembled, and the pipeline's summary.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import secrets
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.master import CaptureController, DaemonEndpoint, RigConfig, SensorManager  # noqa: E402
from kinemesh_core.recording import check_recording, open_session, read_manifest  # noqa: E402
from tests._daemon_fixtures import free_port  # noqa: E402


def spawn(
    src: Path, capture: str, sensor: str, port: int, token: str, epoch: int, data: Path, log: Path
) -> subprocess.Popen[bytes]:
    args = [
        sys.executable, "-m", "app.daemon", "--backend", "playback", "--session", str(src), "--capture", capture,
        "--sensor", sensor, "--id", sensor, "--port", str(port), "--token", token, "--data-dir", str(data),
        "--epoch-ns", str(epoch), "--no-loop", "--min-free-mb", "64", "--reserve-mb", "32",
    ]  # fmt: skip
    with log.open("ab") as f:
        return subprocess.Popen(args, cwd=ROOT, env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=f, stderr=f)


async def record_capture(src: Path, out: Path, capture: str, kind: str, work: Path) -> dict[str, object]:
    m = read_manifest(src)
    session = open_session(src)
    sensors = list(session.sensors(capture))
    dur = float(m.capture(capture).duration_s or 0.0) or max(
        check_recording(session.recording_path(capture, s), verify=False).duration_s for s in sensors
    )
    token = secrets.token_urlsafe(18)
    epoch = time.time_ns() + int(12e9)  # daemons start meanwhile
    ports = {s: free_port() for s in sensors}
    procs = [
        spawn(src, capture, s, ports[s], token, epoch, work / capture / s, work / f"{capture}-{s}.log") for s in sensors
    ]
    rig = RigConfig(sensors=tuple(DaemonEndpoint(sensor_id=s, port=p, token=token) for s, p in ports.items()))
    try:
        async with SensorManager(rig, poll_interval_s=0.5, sync_interval_s=0.05) as mgr:
            if not await mgr.wait_online(20):
                raise RuntimeError(f"daemons not online: {[(k, v.state, v.message) for k, v in mgr.links.items()]}")
            await mgr.wait_synced(6, min_exchanges=40)
            ctl = CaptureController(mgr, lead_s=0.5)
            await asyncio.sleep(max(0.0, (epoch - time.time_ns()) / 1e9 - 0.7))
            start = await ctl.start(capture)
            await asyncio.sleep(max(0.0, (epoch - time.time_ns()) / 1e9) + dur + 0.3)
            stop = await ctl.stop(capture)
            asm = await ctl.assemble(out, capture, kind=kind, marker_grid=m.marker_grid)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=10)
    src_frames = {s: check_recording(session.recording_path(capture, s), verify=False).n_frames for s in sensors}
    got = {s: check_recording(out / "captures" / capture / f"{s}.mcap").n_frames for s in sensors if s in asm.frames}
    return {
        "capture": capture,
        "start_ok": start.ok,
        "start_notes": {s.sensor_id: s.message for s in start.sensors if s.message},
        "stop_ok": stop.ok,
        "assembled_ok": asm.ok,
        "source_frames": src_frames,
        "daemon_frames_written": asm.frames,
        "assembled_frames": got,
        "transfer_mib_s": {t.sensor_id: round(t.throughput_mb_s, 1) for t in asm.transfers},
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("src", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--captures", default="", help="comma-separated (default: the first init and the first take)")
    ap.add_argument("--process-take", default="")
    ap.add_argument("--max-frames", type=int, default=0)
    a = ap.parse_args()
    m = read_manifest(a.src)
    if a.captures:
        caps = [c for c in a.captures.split(",") if c]
    else:
        caps = [next(c.name for c in m.captures if c.kind == k) for k in ("init", "take")]
    work = a.out.parent / (a.out.name + "-daemons")
    work.mkdir(parents=True, exist_ok=True)
    result: dict[str, object] = {"captures": []}
    for c in caps:
        result["captures"].append(asyncio.run(record_capture(a.src, a.out, c, m.capture(c).kind, work)))  # type: ignore[attr-defined]
    take = a.process_take or next((c for c in caps if m.capture(c).kind == "take"), "")
    if take:
        cmd = [sys.executable, "-m", "app.cli", "process", str(a.out), "--take", take, "--json"]
        if (a.src / "calibration.json").exists():
            cmd += ["--calibration", str(a.src / "calibration.json")]
        if a.max_frames:
            cmd += ["--max-frames", str(a.max_frames)]
        t0 = time.monotonic()
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
        result["process"] = {
            "returncode": r.returncode,
            "seconds": round(time.monotonic() - t0, 1),
            "summary": json.loads(r.stdout) if r.returncode == 0 and r.stdout.strip() else r.stderr[-1500:],
        }
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
