"""Live tracking during a take, timed end to end: ``kinemesh studio`` (4 simulated sensors rendering the default
scenario live) → calibrate → init → a take, polling ``GET /api/v1/sessions/{id}`` → ``live`` meanwhile.

    .venv/bin/python benchmarks/bench_live.py [--take-s 20] [-- extra kinemesh studio args]
    .venv/bin/python benchmarks/bench_live.py --offline [--take-s 4]
    .venv/bin/python benchmarks/bench_live.py --replay SESSION [--take-s 2]

``--replay`` plays a processed session's take (``kinemesh simulate`` + ``kinemesh process``) as 256 px, 15 Hz
previews in real time through the tracker, started from the processed track's first pose, and compares each pushed pose
with the processed (full-resolution, every frame) track at the same instant.

``--offline`` runs the tracker in this process on pre-rendered synthetic previews (the tests' fake relay, 4 sensors
at 10 Hz, 256 px) while an asyncio loop measures how late its 10 ms sleeps wake (the GIL held by the fit thread),
with and without the tracker running.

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


def loop_lag_ms(seconds: float) -> list[float]:
    """How late an asyncio loop's 10 ms sleeps wake, for ``seconds`` (ms each)."""
    import asyncio

    async def probe() -> list[float]:
        out = []
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            t = time.perf_counter()
            await asyncio.sleep(0.01)
            out.append(1000 * (time.perf_counter() - t - 0.01))
        return out

    return asyncio.run(probe())


def offline(take_s: float) -> int:
    import threading

    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from _fitting_fixtures import subdivided
    from _viewer_fixtures import write_calibration
    from test_studio_live import FakeRelay, render_previews, truth_init

    from app.studio.live import LiveOptions, LiveTracker
    from kinemesh_core.body_model import synthetic_smpl_like

    m = subdivided(synthetic_smpl_like(), 2)
    out: dict[str, Any] = {"load_average_start": os.getloadavg()[0], "cpu_count": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        write_calibration(d)
        frames = render_previews(m, d, take_s, 10.0)
        lag0 = loop_lag_ms(2.0)
        relay = FakeRelay(frames, (512, 424))
        live = LiveTracker(
            relay,
            None,
            to_master=lambda sid, t: t,
            options=LiveOptions(locate_at_start=False),
            initializer=lambda *_: truth_init(m),
            model_loader=lambda _: (m, "synthetic"),
        )
        player = threading.Thread(target=relay.play, args=(take_s,), daemon=True)
        live.start(1, d, "take", "init")
        player.start()
        lag1 = loop_lag_ms(take_s - 0.5)
        st = live.status(1)
        player.join()
        live.stop()
    out["live"] = {k: st[k] for k in ("fits", "fits_per_s", "fit_ms", "latency_ms", "last_rms_mm")}
    out["previews_published"] = relay.published
    out["previews_dropped"] = st["previews_dropped"]
    for name, lag in (("loop_lag_ms_idle", lag0), ("loop_lag_ms_tracking", lag1)):
        a = np.asarray(lag)
        out[name] = {"median": round(float(np.median(a)), 2), "p99": round(float(np.percentile(a, 99)), 1),
                     "max": round(float(a.max()), 1)}  # fmt: skip
    out["load_average_end"] = os.getloadavg()[0]
    print(json.dumps(out))
    return 0


def replay(session_dir: Path, take_s: float, locate: bool = False) -> int:
    import threading

    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_studio_live import FakeRelay

    from app.commands.process import body_model_for_session
    from app.studio.live import LiveInit, LiveOptions, LiveTracker
    from kinemesh_core.body_model import forward
    from kinemesh_core.deformation import DeformationState
    from kinemesh_core.recording import open_session

    model, name = body_model_for_session(session_dir, None)
    take = sorted(p.name for p in (session_dir / "results").iterdir())[0]
    z = np.load(session_dir / "results" / take / "motion.npz")
    frames: dict[str, list[Any]] = {}
    t0 = None
    for fr in open_session(session_dir).frames(take):
        t = int(fr.t_master_ns)
        t0 = t if t0 is None else t0
        if (t - t0) * 1e-9 > take_s:
            break
        frames.setdefault(fr.sensor_id, []).append(((t - t0) * 1e-9, np.ascontiguousarray(fr.depth_mm[::2, ::2])))
    assert t0 is not None
    frames = {sid: lst[::2] for sid, lst in frames.items()}  # the relay's previews: at most 15 Hz per sensor
    betas = z["betas"]
    init = LiveInit(betas, z["fit_poses"][0], z["fit_transl"][0], 0.0, DeformationState.zeros(model.n_vertices))
    pushed: list[tuple[Any, Any, int]] = []

    class Sink:
        def start_live(self, *a: Any, **k: Any) -> None: ...
        def stop_live(self) -> None: ...
        def push_live(self, p: Any, t: Any, **k: Any) -> None:
            pushed.append((p, t, k["t_master_ns"]))

    out: dict[str, Any] = {"load_average_start": os.getloadavg()[0], "cpu_count": os.cpu_count(), "take": take}
    out["locate_at_start"] = locate
    relay = FakeRelay(frames, (512, 424))
    live = LiveTracker(
        relay,
        Sink(),  # type: ignore[arg-type]
        to_master=lambda sid, t: t,
        options=LiveOptions(locate_at_start=locate),
        initializer=lambda *_: init,
        model_loader=lambda _: (model, name),
    )
    player = threading.Thread(target=relay.play, args=(take_s,), daemon=True)
    live.start(1, session_dir, take, "init")
    player.start()
    player.join()
    time.sleep(0.2)
    st = live.status(1)
    live.stop()
    ft = z["fit_t_master_ns"]
    errs = []
    for p, tr, tn in pushed:
        k = int(np.argmin(np.abs(ft - (tn - relay.t0_ns + t0))))
        a = forward(model, betas, p, tr).joints
        b = forward(model, betas, z["fit_poses"][k], z["fit_transl"][k]).joints
        errs.append(1000 * float(np.linalg.norm(a - b, axis=1).mean()))
    keys = ("state", "fits", "fits_per_s", "fit_ms", "latency_ms", "last_rms_mm", "previews_dropped", "lost_fits")
    out["live"] = {k: st[k] for k in keys}
    out["previews_published"] = relay.published
    e = np.asarray(errs)
    out["mpjpe_vs_processed_mm"] = {"median": round(float(np.median(e)), 1), "p90": round(float(np.percentile(e, 90)), 1),
                                    "max": round(float(e.max()), 1)}  # fmt: skip
    out["load_average_end"] = os.getloadavg()[0]
    print(json.dumps(out))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--take-s", type=float, default=20.0)
    ap.add_argument("--offline", action="store_true")
    ap.add_argument("--replay", type=Path, default=None, metavar="SESSION")
    ap.add_argument("--locate", action="store_true", help="with --replay: place the body as at a take's start")
    ap.add_argument("studio_args", nargs="*")
    a = ap.parse_args()
    if a.offline:
        return offline(a.take_s)
    if a.replay is not None:
        return replay(a.replay, a.take_s, a.locate)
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
        t_body = time.monotonic()
        body = wait_for(
            lambda: (lambda b: b if b in ("ready", "failed") else None)(
                c.get(f"/api/v1/sessions/{sid}").json()["live"].get("body")
            ),
            600,
            "the athlete's body for the live track",
            1.0,
        )
        out["body"] = body
        out["body_fit_s_after_init_transfer"] = round(time.monotonic() - t_body, 1)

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
