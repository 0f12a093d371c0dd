"""Live tracking during a take, timed end to end: ``kinemesh studio`` (4 simulated sensors rendering the default
scenario live) → calibrate → init → a take, polling ``GET /api/v1/sessions/{id}`` → ``live`` meanwhile.

    .venv/bin/python benchmarks/bench_live.py [--take-s 20] [-- extra kinemesh studio args]

Prints one JSON object: the live states seen, fits/s, fit time, preview→push latency, previews offered and
dropped during the take, and the API's response time before and during the take (the fit runs in a thread of
the studio process: a slow answer means it held the event loop). The machine's load average is reported
(the development machine is shared): compare runs only at a similar load.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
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
    ap.add_argument("--take-s", type=float, default=20.0)
    ap.add_argument("studio_args", nargs="*")
    a = ap.parse_args()
    out: dict[str, Any] = {"load_average_start": os.getloadavg()[0], "cpu_count": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp, running_studio(Path(tmp) / "data", *a.studio_args) as st:
        c = httpx.Client(base_url=st.url, timeout=30)
        r = c.post(
            "/api/v1/auth/setup", json={"setup_token": st.setup_token, "username": "bench", "password": PASSWORD}
        )
        c.headers["Authorization"] = "Bearer " + r.json()["access_token"]
        wait_for(lambda: all(s["state"] == "online" for s in c.get("/api/v1/sensors").json()["sensors"]), 60, "up")
        time.sleep(3.0)
        sid = c.post("/api/v1/sessions", json={"name": "bench-live"}).json()["id"]

        def settled(name: str) -> dict[str, Any] | None:
            caps = c.get(f"/api/v1/sessions/{sid}").json()["captures"]
            return next(
                (x for x in caps if x["name"] == name and x["state"] not in ("recording", "transferring")), None
            )

        def job(j: int) -> dict[str, Any] | None:
            x: dict[str, Any] = c.get(f"/api/v1/jobs/{j}").json()
            return x if x["state"] in ("done", "failed") else None

        name = c.post(f"/api/v1/sessions/{sid}/captures", json={"kind": "calibration", "duration_s": 2}).json()
        wait_for(lambda: settled(name["capture"]), 60, "calibration transfer")
        jid = c.post(f"/api/v1/sessions/{sid}/calibrate").json()["job_id"]
        out["calibrate"] = wait_for(lambda: job(jid), 600, "calibrate", 1.0)["state"]
        name = c.post(f"/api/v1/sessions/{sid}/captures", json={"kind": "init", "duration_s": 2}).json()
        wait_for(lambda: settled(name["capture"]), 60, "init")

        def api_ms(n: int = 10) -> float:
            ts = []
            for _ in range(n):
                t = time.perf_counter()
                c.get(f"/api/v1/sessions/{sid}")
                ts.append(1000 * (time.perf_counter() - t))
                time.sleep(0.05)
            return round(statistics.median(ts), 1)

        out["api_ms_before_take"] = api_ms()
        t0 = time.monotonic()
        take = c.post(f"/api/v1/sessions/{sid}/captures", json={"kind": "take"}).json()["capture"]
        samples: list[dict[str, Any]] = []
        api_during: list[float] = []
        first_tracking = None
        while time.monotonic() - t0 < a.take_s:
            t = time.perf_counter()
            live = c.get(f"/api/v1/sessions/{sid}").json()["live"]
            api_during.append(1000 * (time.perf_counter() - t))
            live["t_s"] = round(time.monotonic() - t0, 2)
            samples.append(live)
            if first_tracking is None and live["state"] == "tracking":
                first_tracking = live["t_s"]
            time.sleep(0.5)
        c.post(f"/api/v1/sessions/{sid}/captures/{take}/stop")
        last = samples[-1]
        tracking = [s for s in samples if s["state"] in ("tracking", "lost")]
        out["live"] = {
            "states_seen": sorted({s["state"] for s in samples}),
            "reason_last": last.get("reason"),
            "s_until_tracking": first_tracking,
            "fits": last.get("fits"),
            "fits_per_s_median": statistics.median([s["fits_per_s"] for s in tracking]) if tracking else None,
            "fit_ms_last": last.get("fit_ms"),
            "latency_ms_last": last.get("latency_ms"),
            "last_rms_mm": last.get("last_rms_mm"),
            "previews_offered": last.get("previews_offered"),
            "previews_dropped": last.get("previews_dropped"),
            "lost_fits": last.get("lost_fits"),
        }
        out["api_ms_during_take_median"] = round(statistics.median(api_during), 1)
        out["api_ms_during_take_max"] = round(max(api_during), 1)
        out["after_stop"] = c.get(f"/api/v1/sessions/{sid}").json()["live"]["state"]
    out["load_average_end"] = os.getloadavg()[0]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
