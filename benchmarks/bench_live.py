"""Live tracking during a take, timed end to end: ``kinemesh studio`` (4 simulated sensors rendering the default
scenario live) → calibrate → init → a take, polling ``GET /api/v1/sessions/{id}`` → ``live`` meanwhile.

    .venv/bin/python benchmarks/bench_live.py [--take-s 20] [--browser] [-- extra kinemesh studio args]
    .venv/bin/python benchmarks/bench_live.py --offline [--take-s 4]
    .venv/bin/python benchmarks/bench_live.py --sync SESSION [--take-s 5] [--step 2] [--every 2 | --rate 20]
        [--dress]
        [--process-options]
    .venv/bin/python benchmarks/bench_live.py --replay SESSION [--take-s 5] [--locate] [--preview-hz 15]
        [--process-options]
    .venv/bin/python benchmarks/bench_live.py --init-beside-sims SESSION [--init-capture s1-init]
        [--sim-nice 0 10] [--repeats 1]

``--replay`` plays a processed session's take (``kinemesh simulate`` + ``kinemesh process``) as 256 px previews
(every 2nd pixel; ``--preview-hz`` per sensor, 15 by default, the protocol's most) in real time through the
tracker, started from the processed track's first pose (``--locate``: placed on the first previews as at a take's
start), and compares each pushed pose with the processed (full-resolution, every frame) track and with the
simulator's truth at the same instant (MPJPE over the pushed fits). ``--process-options`` uses the tracker options
of ``kinemesh process`` (``TrackingOptions()``) instead of the live ones, for comparison.

``--sync`` tracks the processed session's recorded frames one by one without real time (``sync``): what the
frame rate and the preview size do to the accuracy, apart from the machine's speed.

``--browser`` opens the console's session page in headless chromium (software WebGL, as the tests run it) before
the take, so the take's live 3D view renders meanwhile, and reports chromium's CPU per second of the take.

``--init-beside-sims`` times the static initialization of a studio session's init capture (``--keep`` keeps one)
in a process at this process's priority while four simulated sensors render the default scenario at the studio's
10 fps, the sensors at each ``--sim-nice`` in turn: what the sensors' priority does to the time until the live
track's body is ready.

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
from dataclasses import replace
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


def replay(
    session_dir: Path, take_s: float, locate: bool = False, preview_hz: float = 15.0, process_options: bool = False
) -> int:
    import threading

    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from app.body_model import command_body_model
    from app.studio.live import LiveOptions, LiveTracker
    from kinemesh_core.body_model import forward
    from kinemesh_core.deformation import DeformationState
    from kinemesh_core.processing import AthleteBody
    from kinemesh_core.recording import open_session
    from tests.app.studio.test_live import FakeRelay

    model, name = command_body_model(None, session_dir)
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
    step = max(1, round(30.0 / preview_hz))
    frames = {sid: lst[::step] for sid, lst in frames.items()}  # the relay's previews, ``preview_hz`` per sensor
    betas = z["betas"]
    init = AthleteBody(betas, z["fit_poses"][0], z["fit_transl"][0], 0.0, DeformationState.zeros(model.n_vertices))
    pushed: list[tuple[Any, Any, int]] = []

    class Sink:
        def start_live(self, *a: Any, **k: Any) -> None: ...
        def stop_live(self) -> None: ...
        def push_live(self, p: Any, t: Any, **k: Any) -> None:
            pushed.append((p, t, k["t_master_ns"]))

    out: dict[str, Any] = {"load_average_start": os.getloadavg()[0], "cpu_count": os.cpu_count(), "take": take}
    out["locate_at_start"] = locate
    out["preview_hz"] = 30.0 / step
    out["tracking_options"] = "process" if process_options else "live"
    relay = FakeRelay(frames, (512, 424))
    from kinemesh_core.tracking import TrackingOptions

    live = LiveTracker(
        relay,
        Sink(),  # type: ignore[arg-type]
        to_master=lambda sid, t: t,
        options=LiveOptions(locate_at_start=locate, tracking=TrackingOptions() if process_options else None),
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
    errs, errs_truth, errs_proc_truth = [], [], []
    truth = None
    if (session_dir / "truth").is_dir():
        from kinemesh_core.simulation.truth import read_truth

        tr_all = read_truth(session_dir)
        ct = tr_all.capture(take)
        truth = (tr_all, ct)

    def true_joints(t_ns: int) -> Any:
        assert truth is not None
        ts = float(truth[0].master_ns_to_s(t_ns))
        ct = truth[1]
        k = int(np.clip(np.searchsorted(ct.t_s, ts), 1, ct.t_s.size - 1))
        w = (ts - ct.t_s[k - 1]) / (ct.t_s[k] - ct.t_s[k - 1])
        return (1 - w) * ct.joints[k - 1] + w * ct.joints[k]

    for p, tr, tn in pushed:
        t_rec = tn - relay.t0_ns + t0  # the pushed fit's time on the recording's master clock
        k = int(np.argmin(np.abs(ft - t_rec)))
        a = forward(model, betas, p, tr).joints
        b = forward(model, betas, z["fit_poses"][k], z["fit_transl"][k]).joints
        errs.append(1000 * float(np.linalg.norm(a - b, axis=1).mean()))
        if truth is not None:
            tj = true_joints(t_rec)
            errs_truth.append(1000 * float(np.linalg.norm(a - tj, axis=1).mean()))
            errs_proc_truth.append(1000 * float(np.linalg.norm(b - true_joints(int(ft[k])), axis=1).mean()))
    keys = ("state", "fits", "fits_per_s", "fit_ms", "latency_ms", "last_rms_mm", "previews_dropped", "late_skipped",
            "lost_fits", "fits_by_sensor")  # fmt: skip
    out["live"] = {k: st[k] for k in keys}
    out["previews_published"] = relay.published
    content_s = max(lst[-1][0] for lst in frames.values())
    out["content_s"] = round(content_s, 2)
    out["fits_per_s_take"] = round(st["fits"] / max(content_s, 1e-3), 1)  # the take's recorded frames may end early

    def summary(x: list[float]) -> dict[str, float]:
        e = np.asarray(x)
        return {"median": round(float(np.median(e)), 1), "p90": round(float(np.percentile(e, 90)), 1),
                "max": round(float(e.max()), 1)}  # fmt: skip

    out["mpjpe_vs_processed_mm"] = summary(errs)
    if errs_truth:
        out["mpjpe_vs_truth_mm"] = summary(errs_truth)
        out["processed_vs_truth_mm"] = summary(errs_proc_truth)
    out["load_average_end"] = os.getloadavg()[0]
    print(json.dumps(out))
    return 0


def sync(
    session_dir: Path,
    take_s: float,
    step: int,
    every: int,
    process_options: bool = False,
    damping: float | None = None,
    rate_hz: float | None = None,
    dress: bool = False,
) -> int:
    """Track a processed session's recorded frames *without* real time: every ``every``-th frame of each sensor
    (30 Hz recordings: 1 = all, 2 = 15 Hz, 3 = 10 Hz), subsampled by ``step`` (2 = the 256 px previews), one
    fit each in master-time order, from the processed first pose. Separates what the frame rate and the
    resolution do to the live tracker's accuracy from what the machine's speed does. ``rate_hz`` instead keeps a
    frame (of any sensor) only when it is at least ``1 / rate_hz`` after the last one kept, as a live tracker that
    manages ``rate_hz`` fits a second. Against the truth, or the processed track when the session has none (a
    studio session). ``dress``: wear the dress of the session's ``init`` capture (``kinemesh process``'s
    initialization, as the studio's live track does); else the bare body."""
    import numpy as np

    from app.body_model import command_body_model
    from kinemesh_core.body_model import forward_batch
    from kinemesh_core.calibration import load_calibration
    from kinemesh_core.deformation import DeformationState
    from kinemesh_core.fitting import BodyState
    from kinemesh_core.processing import CalibratedRig, initialize_capture
    from kinemesh_core.recording import open_session
    from kinemesh_core.simulation.truth import read_truth
    from kinemesh_core.tracking import Tracker, TrackingOptions

    model, _ = command_body_model(None, session_dir)
    take = sorted(p.name for p in (session_dir / "results").iterdir())[0]
    z = np.load(session_dir / "results" / take / "motion.npz")
    cal = load_calibration(session_dir / "calibration.json")
    rig = CalibratedRig.from_calibration(cal)  # the previews' projection, as the live track does
    opts = TrackingOptions() if process_options else TrackingOptions.live()
    if damping is not None:
        opts = replace(opts, velocity_damping=damping)
    worn, deformation = None, DeformationState.zeros(model.n_vertices)
    if dress:
        session = open_session(session_dir)
        init = initialize_capture(model, session, CalibratedRig.from_session(session), "init")
        worn, deformation = init.dress, init.deformation
    counts: dict[str, int] = {}
    t0 = None
    tracker = None
    out = []
    t_start = time.perf_counter()
    for fr in open_session(session_dir).frames(take):
        t = int(fr.t_master_ns)
        t0 = t if t0 is None else t0
        if (t - t0) * 1e-9 > take_s:
            break
        sid = fr.sensor_id
        if sid not in rig.cameras:
            continue
        counts[sid] = counts.get(sid, 0) + 1
        if rate_hz is not None:
            if out and (t - int(out[-1].t_master_ns)) * 1e-9 < 0.95 / rate_hz:
                continue
        elif (counts[sid] - 1) % every:
            continue
        d = np.ascontiguousarray(fr.depth_mm[::step, ::step])
        if tracker is None:
            start = BodyState(z["fit_poses"][0], z["fit_transl"][0], z["betas"])
            tracker = Tracker(model, start, options=opts, deformation=deformation, t_start_ns=t, dress=worn)
        obs = rig.observe(sid, d, t)
        assert obs is not None
        out.append(tracker.integrate(obs))
    elapsed = time.perf_counter() - t_start
    _, joints = forward_batch(model, z["betas"], np.stack([f.state.pose for f in out]),
                              np.stack([f.state.transl for f in out]))  # fmt: skip
    tn = np.array([f.t_master_ns for f in out], dtype=np.int64)
    if (session_dir / "truth").is_dir():
        truth = read_truth(session_dir)
        ct = truth.capture(take)
        ref_t, ref_j, ref = truth.master_ns_to_s(tn), ct.joints, "truth"
        ref_ts = ct.t_s
    else:  # a studio session (no truth): against the processed track (full resolution, every frame)
        _, ref_j = forward_batch(model, z["betas"], z["fit_poses"], z["fit_transl"])
        ref_t, ref_ts, ref = (tn - tn[0]) * 1e-9, (z["fit_t_master_ns"] - tn[0]) * 1e-9, "processed"
    true = np.stack([np.stack([np.interp(ref_t, ref_ts, ref_j[:, j, k]) for k in range(3)], -1)
                     for j in range(ref_j.shape[1])], 1)  # fmt: skip
    e = 1000 * np.linalg.norm(joints - true, axis=2).mean(axis=1)
    statuses = [f.status for f in out]
    res = {
        "session": str(session_dir), "take_s": take_s, "step": step, "every": every, "rate_hz": rate_hz,
        "tracking_options": "process" if process_options else "live", "velocity_damping": opts.velocity_damping,
        "dress": dress,
        "fits": len(out), "fits_per_content_s": round(len(out) / take_s, 1),
        "ms_per_fit": round(1000 * elapsed / max(1, len(out)), 1),
        "against": ref,
        "mpjpe_mm": {"median": round(float(np.median(e)), 1), "p90": round(float(np.percentile(e, 90)), 1),
                              "max": round(float(e.max()), 1)},
        "poor": statuses.count("poor"), "lost": statuses.count("lost"),
        "load_average": os.getloadavg()[0],
    }  # fmt: skip
    print(json.dumps(res))
    return 0


def init_beside_sims(session_dir: Path, init_capture: str, nices: list[int], repeats: int) -> int:
    """The static initialization of ``init_capture`` (as the live tracker's worker runs it) while four simulated
    sensors render the default scenario at the studio's rate on the same cores, each sensors' niceness in turn
    (interleaved ``repeats`` times, so the machine's load drifts over all of them alike)."""
    import subprocess

    from app.studio.launcher import DEFAULT_SCENARIO, SIM_FPS, SimulatedRig

    out: dict[str, Any] = {"load_average_start": os.getloadavg()[0], "session": str(session_dir), "runs": []}
    for _ in range(repeats):
        for nice in nices:
            with tempfile.TemporaryDirectory() as tmp:
                rig = SimulatedRig(4, Path(tmp), DEFAULT_SCENARIO, fps=SIM_FPS, nice=nice)
                rig.start()
                try:
                    time.sleep(3.0)  # rendering
                    code = (
                        "import time; from app.studio.live import _initialize_session as f; t = time.perf_counter(); "
                        f"f({str(session_dir)!r}, {init_capture!r}, 'default'); print(time.perf_counter() - t)"
                    )
                    cpu0 = os.times()
                    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
                    cpu1 = os.times()
                finally:
                    rig.stop()
            out["runs"].append({
                "sim_nice": nice, "init_s": round(float(r.stdout.split()[-1]), 1),
                "init_cpu_s": round(cpu1.children_user + cpu1.children_system - cpu0.children_user - cpu0.children_system, 1),
                "load_average": round(os.getloadavg()[0], 2),
            })  # fmt: skip
            print(json.dumps(out["runs"][-1]), file=sys.stderr)
    print(json.dumps(out))
    return 0


def _open_console(url: str, session_id: int) -> tuple[Any, Any, Any]:
    """Chromium (headless, software WebGL) logged in on the session page, as a coach watches a take:
    (browser, page, playwright)."""
    from playwright.sync_api import sync_playwright

    from tests._studio_fixtures import CHROMIUM, CHROMIUM_ARGS

    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.goto(url + "/")
    page.wait_for_selector("#view-login:not([hidden])")
    page.fill("#login-form [name=username]", "bench")
    page.fill("#login-form [name=password]", PASSWORD)
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("#view-dashboard:not([hidden])")
    page.goto(f"{url}/#session/{session_id}")
    page.wait_for_selector("#view-session:not([hidden])")
    return browser, page, pw


def _browser_cpu_s() -> float:
    """CPU seconds so far of the chromium processes this benchmark started (its descendants, from ``/proc``)."""
    tick = os.sysconf("SC_CLK_TCK")
    procs: dict[int, tuple[int, str, float]] = {}  # pid → (parent, name, CPU s)
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:  # the process ended meanwhile
            continue
        comm, rest = text[text.index("(") + 1 : text.rindex(")")], text[text.rindex(")") + 2 :].split()
        # fields 4 (parent), 14 and 15 (user and system time, in clock ticks)
        procs[int(stat.parent.name)] = (int(rest[1]), comm, (int(rest[11]) + int(rest[12])) / tick)

    def ours(pid: int) -> bool:
        while pid > 1:
            if pid == os.getpid():
                return True
            pid = procs[pid][0] if pid in procs else 0
        return False

    return sum(cpu for pid, (_, comm, cpu) in procs.items() if "chrom" in comm and ours(pid))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--take-s", type=float, default=20.0)
    ap.add_argument("--offline", action="store_true")
    ap.add_argument("--replay", type=Path, default=None, metavar="SESSION")
    ap.add_argument("--locate", action="store_true", help="with --replay: place the body as at a take's start")
    ap.add_argument("--preview-hz", type=float, default=15.0, help="with --replay: previews per second per sensor")
    ap.add_argument("--process-options", action="store_true", help="with --replay: kinemesh process's tracker options")
    ap.add_argument("--sync", type=Path, default=None, metavar="SESSION", help="track recorded frames, no real time")
    ap.add_argument("--step", type=int, default=2, help="with --sync: keep every step-th pixel (2: 256 px)")
    ap.add_argument("--every", type=int, default=1, help="with --sync: every n-th frame of each 30 Hz sensor")
    ap.add_argument("--damping", type=float, default=None, help="with --sync: the tracker's velocity_damping")
    ap.add_argument("--rate", type=float, default=None, help="with --sync: fit a frame at most every 1/RATE s")
    ap.add_argument("--dress", action="store_true", help="with --sync: wear the dress of the session's init")
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR", help="studio flow: keep the data dir here")
    ap.add_argument("--browser", action="store_true", help="studio flow: the console open in chromium meanwhile")
    ap.add_argument(
        "--init-beside-sims",
        type=Path,
        default=None,
        metavar="SESSION",
        help="time the init of SESSION's --init-capture beside 4 rendering simulated sensors",
    )
    ap.add_argument("--init-capture", default="s1-init")
    ap.add_argument("--sim-nice", type=int, nargs="+", default=[0, 10], help="with --init-beside-sims")
    ap.add_argument("--repeats", type=int, default=1, help="with --init-beside-sims")
    ap.add_argument("studio_args", nargs="*")
    a = ap.parse_args()
    if a.init_beside_sims is not None:
        return init_beside_sims(a.init_beside_sims, a.init_capture, a.sim_nice, a.repeats)
    if a.offline:
        return offline(a.take_s)
    if a.sync is not None:
        return sync(a.sync, a.take_s, a.step, a.every, a.process_options, a.damping, a.rate, a.dress)
    if a.replay is not None:
        return replay(a.replay, a.take_s, a.locate, a.preview_hz, a.process_options)
    out: dict[str, Any] = {"load_average_start": os.getloadavg()[0], "cpu_count": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp, running_studio(a.keep or Path(tmp) / "data", *a.studio_args) as st:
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
        console = _open_console(st.url, sid) if a.browser else None
        cpu_browser0 = _browser_cpu_s() if console is not None else 0.0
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
            if console is not None and "browser_live_frame" not in out and live["t_s"] > 5:
                out["browser_live_frame"] = console[1].get_attribute("#live-frame", "src")  # the view is shown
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
            "late_skipped": last.get("late_skipped"),
            "fits_by_sensor": last.get("fits_by_sensor"),
            "fit_statuses": last.get("fit_statuses"),
            "body_replaced": last.get("body_replaced"),
            "starts": last.get("starts"),
            "last_fits": [s.get("last_fit") for s in samples[::4] if s.get("last_fit")],
            "timed_by_clock_receipt": (last.get("previews_timed_by_clock"), last.get("previews_timed_by_receipt")),
            "preview_age_ms": last.get("preview_age_ms"),  # receipt − exposure mapped to master time (clock check)
            "series": [(s["t_s"], s["state"], s.get("fits"), s.get("lost_fits")) for s in samples[::4]],
        }
        if console is not None:
            # chromium's CPU during the take, per second: the console's live 3D view (software WebGL here).
            out["browser_cpu_per_s"] = round((_browser_cpu_s() - cpu_browser0) / (time.monotonic() - t0), 2)
            console[0].close()
            console[2].stop()
        out["api_ms_during_take_median"] = round(statistics.median(api_during), 1)
        out["api_ms_during_take_max"] = round(max(api_during), 1)
        out["after_stop"] = c.get(f"/api/v1/sessions/{sid}").json()["live"]["state"]
        # What the sensors recorded meanwhile (the simulated sensors drop the frames they cannot render in time).
        recorded = wait_for(lambda: settled(take), 120, "the take's transfer", 1.0)
        out["take_frames_by_sensor"] = (recorded.get("detail") or {}).get("frames")
        out["sim_nice"] = os.environ.get("KINEMESH_SIM_NICE", "default")
    out["load_average_end"] = os.getloadavg()[0]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
