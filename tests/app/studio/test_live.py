"""Live tracking during a take: synthetic depth previews of a known motion through :class:`LiveTracker`.

A fake relay publishes the newest preview per sensor (every 2nd pixel of a rendered 512x424 Kinect v2 frame,
as the daemon downsamples for ``max_width=256``) on a wall-clock schedule; a fake viewer records what is pushed.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.studio.live import LiveOptions, LiveTracker
from kinemesh_core.body_model import forward, synthetic_smpl_like
from kinemesh_core.calibration import load_calibration
from kinemesh_core.deformation import DeformationState
from kinemesh_core.processing import AthleteBody
from tests._fitting_fixtures import render_depth_mm, standing_root, standing_transl, subdivided
from tests._viewer_fixtures import write_calibration

CENTRE = (1.5, 1.5)  # the fixture calibration's ring looks at (1.5, 1.5, 1.0)
STEP = 2  # 512 px → 256 px previews


@pytest.fixture(scope="module")
def model() -> Any:
    return subdivided(synthetic_smpl_like(), 2)


def motion(m: Any, t: float) -> tuple[np.ndarray, np.ndarray]:
    pose = np.zeros((m.n_joints, 3))
    pose[0] = standing_root(0.3 + 0.6 * t)  # turning at 0.6 rad/s
    names = m.joint_names
    pose[names.index("left_knee"), 0] = 0.5 + 0.4 * np.sin(3.0 * t)
    pose[names.index("right_hip"), 0] = -0.3 * np.sin(3.0 * t)
    pose[names.index("left_shoulder"), 2] = 0.5 * np.sin(2.5 * t)
    return pose, standing_transl(m, CENTRE[0] + 0.15 * t, CENTRE[1])


@dataclass
class Preview:
    channel: str
    width: int
    height: int
    encoding: str
    payload: bytes
    frame_index: int
    received_mono_ns: int  # time.monotonic_ns() at receipt (latency)
    t_sensor_ns: int
    full_width: int
    full_height: int
    received_ns: int
    seq: int


class FakeRelay:
    """Publishes pre-rendered previews on schedule: at wall time ``t`` the newest frame with ``t_k <= t``."""

    def __init__(self, frames: dict[str, list[tuple[float, np.ndarray]]], full: tuple[int, int]) -> None:
        self.frames = frames
        self.full = full
        self.latest: dict[str, Preview] = {}
        self.t0 = 0.0
        self.t0_ns = 0
        self._stop = threading.Event()
        self.published = 0
        self.settings_calls: list[Any] = []

    def get(self, sensor_id: str, channel: str) -> Preview | None:
        return self.latest.get(sensor_id) if channel == "depth" else None

    def play(self, loop_s: float, slowdown: float = 1.0) -> None:
        """Publish for ``loop_s`` of content time; ``slowdown`` > 1 plays it slower than real time (the time
        stamps stay content time, so a loaded test machine still sees several previews per sensor)."""
        self.t0, self.t0_ns = time.monotonic(), time.time_ns()
        nxt = dict.fromkeys(self.frames, 0)
        seq = dict.fromkeys(self.frames, 0)
        while not self._stop.is_set():
            t = (time.monotonic() - self.t0) / slowdown
            if t > loop_s:
                break
            for sid, lst in self.frames.items():
                k = nxt[sid]
                if k >= len(lst) or lst[k][0] > t:
                    continue
                while k + 1 < len(lst) and lst[k + 1][0] <= t:
                    k += 1  # frames due while this loop slept are never seen by a reader
                nxt[sid] = k + 1
                seq[sid] += 1
                tk, d = lst[k]
                self.latest[sid] = Preview(
                    "depth", d.shape[1], d.shape[0], "u16le", d.astype("<u2").tobytes(), k,
                    time.monotonic_ns(), self.t0_ns + round(tk * 1e9), self.full[0], self.full[1],
                    time.time_ns(), seq[sid],
                )  # fmt: skip
                self.published += 1
            time.sleep(0.002)

    def stop(self) -> None:
        self._stop.set()


class FakeViewer:
    def __init__(self) -> None:
        self.pushed: list[tuple[np.ndarray, np.ndarray, int | None, bool]] = []
        self.started = 0
        self.stopped = 0

    def start_live(self, model: Any, betas: Any = None) -> None:
        self.started += 1

    def push_live(self, poses: Any, transl: Any, *, offsets: Any = None, clouds: Any = None, t_master_ns: Any = None):  # type: ignore[no-untyped-def]
        self.pushed.append((np.array(poses), np.array(transl), t_master_ns, offsets is not None))

    def stop_live(self) -> None:
        self.stopped += 1


def render_previews(m: Any, session: Path, duration_s: float, rate_hz: float) -> dict[str, list[Any]]:
    cal = load_calibration(session / "calibration.json")
    out: dict[str, list[Any]] = {}
    for i, cam in enumerate(cal.cameras):
        lst = []
        for t in np.arange(i * 0.013, duration_s, 1.0 / rate_hz):
            pose, tr = motion(m, float(t))
            d = render_depth_mm(forward(m, None, pose, tr).vertices, m.faces, cam.intrinsics, cam.T_world_camera)
            lst.append((float(t), np.ascontiguousarray(d[::STEP, ::STEP])))
        out[cam.sensor_id] = lst
    return out


def truth_init(m: Any) -> AthleteBody:
    pose, tr = motion(m, 0.0)
    return AthleteBody(np.zeros(m.n_betas), pose, tr, 0.3, DeformationState.zeros(m.n_vertices))


@pytest.fixture(scope="module")
def rendered(model: Any, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list[Any]]]:
    """A session folder with a calibration and 1.2 s of 10 Hz previews per sensor."""
    d = tmp_path_factory.mktemp("live-session")
    write_calibration(d)
    return d, render_previews(model, d, 1.2, 10.0)


def run_live(
    m: Any,
    session: Path,
    frames: dict[str, list[Any]],
    duration_s: float,
    slowdown: float = 1.0,
    options: LiveOptions | None = None,
    init: AthleteBody | None = None,
) -> tuple[FakeRelay, FakeViewer, dict]:  # type: ignore[type-arg]
    relay = FakeRelay(frames, (512, 424))
    viewer = FakeViewer()
    live = LiveTracker(
        relay,
        viewer,
        to_master=lambda sid, t: t,  # the fake sensors share the master clock
        options=options or LiveOptions(locate_at_start=False, mesh_every_s=0.2),
        initializer=lambda d, cap, name: init or truth_init(m),
        model_loader=lambda d: (m, "synthetic"),
    )
    player = threading.Thread(target=relay.play, args=(duration_s + 0.1, slowdown), daemon=True)
    live.start(7, session, "s7-take-001", "s7-init")
    player.start()
    player.join(timeout=60)
    during = live.status(7)
    live.stop()
    deadline = time.monotonic() + 20.0  # the thread finishes the fit it was in (seconds on a loaded machine)
    while viewer.stopped == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    status = {**live.status(7, session), "state_during": during["state"]}
    return relay, viewer, status


@pytest.mark.slow
def test_live_poses_follow_the_motion(model: Any, rendered: Any) -> None:
    m = model
    session, frames = rendered
    relay, viewer, st = run_live(m, session, frames, duration_s=1.2, slowdown=4.0)
    assert st["state_during"] == "tracking" and st["state"] == "idle", st
    assert viewer.started == 1 and viewer.stopped == 1
    assert st["body"] == "ready", st
    assert len(viewer.pushed) >= 6, f"only {len(viewer.pushed)} poses pushed ({st})"
    errs = []
    for pose, tr, t_ns, _ in viewer.pushed:
        assert t_ns is not None
        tp, tt = motion(m, (t_ns - relay.t0_ns) * 1e-9)
        got = forward(m, None, pose, tr).joints
        errs.append(1000 * np.linalg.norm(got - forward(m, None, tp, tt).joints, axis=1).mean())
    e = np.array(errs)
    assert np.median(e) < 30.0 and e.max() < 60.0, f"MPJPE median {np.median(e):.1f} mm, max {e.max():.1f} mm"
    assert any(off for *_, off in viewer.pushed), "mesh offsets were never pushed"
    assert st["fits"] == len(viewer.pushed) and st["last_rms_mm"] is not None and st["last_rms_mm"] < 30.0, st


@pytest.mark.slow
def test_a_track_lost_for_long_is_placed_again(model: Any, rendered: Any) -> None:
    """A track that began 60 cm off, with re-initializations that never accept: after ``replace_after_s`` lost,
    the body is placed on every sensor's last preview as at a take's start, and the track goes on."""
    from kinemesh_core.tracking import TrackingOptions

    m = model
    session, frames = rendered
    good = truth_init(m)
    off = AthleteBody(
        good.betas, good.pose, good.transl + np.array([0.6, 0.0, 0.0]), good.heading_rad, good.deformation
    )
    opts = LiveOptions(
        locate_at_start=False, mesh_every_s=0.2, replace_after_s=0.2, warmup_fits=0, catch_up_passes=1,
        tracking=TrackingOptions.live(reinit_accept_inlier_fraction=1.01, lost_after=2),
    )  # fmt: skip
    relay, viewer, st = run_live(m, session, frames, duration_s=1.2, slowdown=5.0, options=opts, init=off)
    assert st["body_replaced"] >= 1, st
    assert st["starts"] and {"relocated", "bridged", "failed", "age_ms"} <= set(st["starts"][-1]), st["starts"]
    assert st["fit_statuses"].get("lost", 0) >= 1 and st["fit_statuses"].get("ok", 0) >= 3, st
    pose, tr, t_ns, _ = viewer.pushed[-1]
    assert t_ns is not None
    tp, tt = motion(m, (t_ns - relay.t0_ns) * 1e-9)
    err = 1000 * np.linalg.norm(forward(m, None, pose, tr).joints - forward(m, None, tp, tt).joints, axis=1).mean()
    assert err < 40.0, f"last pushed pose {err:.1f} mm from the truth after placing the body again ({st})"


def test_stale_previews_are_dropped_not_queued(model: Any, rendered: Any) -> None:
    # 4 sensors x 60 Hz = 240 previews/s (the 10 Hz renders, each published 6 times with new time stamps): far
    # more than one core fits. The tracker must skip stale previews, not fall behind.
    session, frames = rendered
    fast = {
        sid: [(float(k) / 60.0 + i * 0.003, lst[k // 6][1]) for k in range(6 * len(lst))]
        for i, (sid, lst) in enumerate(frames.items())
    }
    relay, viewer, st = run_live(model, session, fast, duration_s=1.2)
    assert st["previews_dropped"] > 0, st
    assert st["fits"] < relay.published, f"{st['fits']} fits of {relay.published} previews: nothing dropped"
    # A queue would make the latency grow with the take (~0.6 s median here); skipping keeps it near one fit
    # of each of the 4 sensors at most.
    assert st["latency_ms"] is not None and st["fit_ms"] is not None
    assert st["latency_ms"] < 2.5 * st["fit_ms"] + 100.0, f"median preview→push latency vs fit time: {st}"
    # Each pushed pose is newer than the one before it (master-time order, late frames skipped).
    ts = [t for *_, t, _ in viewer.pushed]
    assert all(b > a for a, b in itertools.pairwise(ts)), "pushed poses out of master-time order"


def test_clear_state_without_calibration_or_init(tmp_path: Path) -> None:
    relay = FakeRelay({}, (512, 424))
    live = LiveTracker(relay, FakeViewer(), initializer=lambda *a: pytest.fail("must not initialize"))
    st = live.start(3, tmp_path, "s3-take-001", "s3-init")
    assert st["state"] == "no_calibration" and "calibrate" in st["reason"], st
    assert live.status(3, tmp_path)["body"] == "none"
    write_calibration(tmp_path)
    st = live.start(3, tmp_path, "s3-take-001", None)
    assert st["state"] == "no_init" and "initialization" in st["reason"], st
    assert live.status(4)["state"] == "idle", "another session must not see this session's live state"
    (tmp_path / "calibration.json").write_text("{not json")
    st = live.start(3, tmp_path, "s3-take-001", "s3-init")
    assert st["state"] == "no_calibration" and "cannot be used" in st["reason"], st
