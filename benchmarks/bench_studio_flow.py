"""The studio's whole flow through its API, timed: ``kinemesh studio`` (4 simulated sensors rendering the default
scenario live) → calibrate → init → a take → process → export.

    .venv/bin/python benchmarks/bench_studio_flow.py [--take-s 3] [-- extra kinemesh studio args]

Prints one JSON object: seconds per step, the sensors' achieved frame rate and drops, frames per capture, the
calibration residuals and the processing summary. The machine's load average is reported (the development
machine is shared): compare runs only at a similar load.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests._studio_fixtures import PASSWORD, running_studio, wait_for


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--take-s", type=float, default=3.0)
    ap.add_argument("studio_args", nargs="*")
    a = ap.parse_args()
    out: dict[str, Any] = {"load_average_start": os.getloadavg()[0]}
    t0 = time.monotonic()

    def lap(name: str, since: float) -> float:
        now = time.monotonic()
        out.setdefault("seconds", {})[name] = round(now - since, 1)
        return now

    with tempfile.TemporaryDirectory() as tmp, running_studio(Path(tmp) / "data", *a.studio_args) as st:
        t = lap("start", t0)
        c = httpx.Client(base_url=st.url, timeout=30)
        r = c.post(
            "/api/v1/auth/setup", json={"setup_token": st.setup_token, "username": "bench", "password": PASSWORD}
        )
        c.headers["Authorization"] = "Bearer " + r.json()["access_token"]
        wait_for(lambda: all(s["state"] == "online" for s in c.get("/api/v1/sensors").json()["sensors"]), 60, "up")
        time.sleep(5.0)  # let the frame rate settle
        sensors = c.get("/api/v1/sensors").json()["sensors"]
        out["sensor_fps"] = [s["daemon"]["fps"] for s in sensors]
        sid = c.post("/api/v1/sessions", json={"name": "bench"}).json()["id"]

        def settled(name: str) -> dict[str, Any] | None:
            caps = c.get(f"/api/v1/sessions/{sid}").json()["captures"]
            return next(
                (x for x in caps if x["name"] == name and x["state"] not in ("recording", "transferring")), None
            )

        def job(j: int) -> dict[str, Any] | None:
            x: dict[str, Any] = c.get(f"/api/v1/jobs/{j}").json()
            return x if x["state"] in ("done", "failed") else None

        t = time.monotonic()
        name = c.post(f"/api/v1/sessions/{sid}/captures", json={"kind": "calibration", "duration_s": 2}).json()
        cap = wait_for(lambda: settled(name["capture"]), 60, "calibration transfer")
        out["frames"] = {"calibration": cap["detail"]["frames"]}
        t = lap("calibration_capture_2s_and_transfer", t)
        jid = c.post(f"/api/v1/sessions/{sid}/calibrate").json()["job_id"]
        jr = wait_for(lambda: job(jid), 600, "calibrate", 1.0)
        calib = c.get(f"/api/v1/sessions/{sid}").json()["calibration"] or {}
        out["calibration"] = {
            "job": jr["state"],
            "verdict": calib.get("verdict"),
            "residual_mm": {x["sensor_id"]: x["residual_rms_mm"] for x in calib.get("cameras", [])},
        }
        t = lap("calibrate", t)
        name = c.post(f"/api/v1/sessions/{sid}/captures", json={"kind": "init", "duration_s": 2}).json()
        out["frames"]["init"] = wait_for(lambda: settled(name["capture"]), 60, "init")["detail"]["frames"]
        t = lap("init_capture_2s_and_transfer", t)
        name = c.post(f"/api/v1/sessions/{sid}/captures", json={"kind": "take"}).json()["capture"]
        time.sleep(a.take_s)
        c.post(f"/api/v1/sessions/{sid}/captures/{name}/stop")
        out["frames"]["take"] = wait_for(lambda: settled(name), 60, "take")["detail"]["frames"]
        t = lap("take_capture_and_transfer", t)
        jid = c.post(f"/api/v1/sessions/{sid}/process", json={"take": name}).json()["job_id"]
        jr = wait_for(lambda: job(jid), 900, "process", 1.0)
        res = jr.get("result") or {}
        keys = ("frames_fitted", "frames_ok", "frames_lost", "fits_per_second", "processing_s", "median_rms_mm")
        out["process"] = {"job": jr["state"], **{k: res.get(k) for k in keys}}
        t = lap("process", t)
        jid = c.post(f"/api/v1/sessions/{sid}/export", json={"take": name, "format": "bvh"}).json()["job_id"]
        out["export_bvh"] = wait_for(lambda: job(jid), 300, "export", 1.0)["state"]
        lap("export_bvh", t)
    lap("total", t0)
    out["load_average_end"] = os.getloadavg()[0]
    out["cpu_count"] = os.cpu_count()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
