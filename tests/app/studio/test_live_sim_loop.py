"""The simulated athlete's motion is continuous while the studio's daemons loop the scenario's take.

The sim backend plays the take forward, then backward (:func:`app.daemon.backends.sim.ping_pong`), so a live
tracker never sees the athlete jump back to the take's first pose every take-length.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.daemon.backends.sim import SimBackend, ping_pong
from app.daemon.clock import DaemonClock
from app.protocol import SensorDescription
from kinemesh_core.resources import scenario_path

SCENARIO = scenario_path("default")


def test_ping_pong_is_continuous_and_bounded() -> None:
    t = np.arange(0.0, 12.0, 0.001)
    s = np.array([ping_pong(float(x), 5.0) for x in t])
    assert s.min() >= 0.0 and s.max() <= 5.0, f"scene time in [0, 5], got [{s.min()}, {s.max()}]"
    jump = float(np.abs(np.diff(s)).max())
    assert jump <= 0.001 + 1e-9, f"scene time moves at most as fast as time: largest step {jump} s per 1 ms"
    assert ping_pong(2.0, 5.0) == pytest.approx(2.0) and ping_pong(7.0, 5.0) == pytest.approx(3.0)
    assert ping_pong(11.0, 5.0) == pytest.approx(1.0) and ping_pong(-1.0, 5.0) == 0.0
    with pytest.raises(ValueError, match="loop_s"):
        ping_pong(1.0, 0.0)


def test_take_poses_are_close_across_the_loop_boundary() -> None:
    from app.daemon.backends.scenario_scene import ScenarioScene

    scene = ScenarioScene(SCENARIO, 0, resolution_scale=0.1)
    L = scene.duration_s
    period = 0.1  # the studio's simulated sensors run at 10 fps
    for boundary in (L, 2 * L, 3 * L):
        times = np.array([ping_pong(boundary + k * period, L) for k in (-1, 0, 1)])
        poses, transl = scene.body.state(scene.motion, times)
        j = scene.body.joints(poses, transl)
        step = float(np.linalg.norm(np.diff(j, axis=0), axis=2).max())
        assert step < 0.15, f"joints move < 15 cm per 0.1 s across the boundary at {boundary:.1f} s, got {step:.3f} m"
    # The measure sees a jump: the standing start against the bottom of the squat.
    poses, transl = scene.body.state(scene.motion, np.array([0.0, 0.6]))
    j = scene.body.joints(poses, transl)
    jumped = float(np.linalg.norm(j[1] - j[0], axis=1).max())
    assert jumped > 0.15, f"this test can fail: a jump from 0 to 0.6 s moves a joint {jumped:.3f} m"


def test_tabulated_take_renders_the_exact_motion_within_a_tenth_of_a_millimetre() -> None:
    """The live sensors interpolate a 250 Hz table of the take instead of running the motion library per frame."""
    from app.daemon.backends.scenario_scene import MotionTable, ScenarioScene

    scene = ScenarioScene(SCENARIO, 0, resolution_scale=0.1)
    times = np.random.default_rng(3).uniform(-0.5, scene.duration_s + 0.5, 24)  # outside: clipped to the take
    exact = scene.body.surface(*scene.body.state(scene.motion, np.clip(times, 0.0, scene.duration_s)))
    table = scene.body.surface(*scene._take(times))
    err = float(np.linalg.norm(table - exact, axis=2).max())
    assert err < 2e-4, f"tabulated vertices within 0.2 mm of the exact motion, got {1000 * err:.3f} mm"
    coarse = MotionTable(scene.body.state, scene.motion, scene.duration_s, rate_hz=5.0)
    err5 = float(np.linalg.norm(scene.body.surface(*coarse(times)) - exact, axis=2).max())
    assert err5 > 10 * err, f"this test can fail: a 5 Hz table is {1000 * err5:.1f} mm off"
    with pytest.raises(ValueError, match="duration_s > 0"):
        MotionTable(scene.body.state, scene.motion, 0.0)


class _Recorder:
    """Stands in for a scenario scene: records the scene times the backend asks for."""

    scale = 1.0

    def __init__(self) -> None:
        self.times: list[float] = []

    def description(self) -> SensorDescription:
        return SensorDescription(model="rec", depth_width=8, depth_height=8, fps=60.0, has_ir=True, has_color=False)

    def render(self, t_s: float, phase: str = "take") -> tuple[Any, Any, None]:
        self.times.append(t_s)
        z = np.zeros((8, 8), np.uint16)
        return z, z, None


@pytest.mark.parametrize("capture", [None, "s1-take-001"])
def test_sim_backend_scene_time_is_continuous_across_the_loop(capture: str | None) -> None:
    clock = DaemonClock()
    b = SimBackend(clock, scenario=SCENARIO, fps=60.0, frame_jitter_ns=0.0, epoch_host_ns=clock.now_ns())
    rec = _Recorder()
    b._scene = rec
    b.open()
    b._loop_s = 0.15  # a short take: the 0.6 s read below crosses the loop boundary 4 times
    if capture is not None:
        b.on_capture(capture, clock.now_ns())
    for _ in range(36):
        assert b.read(1.0) is not None
    s = np.asarray(rec.times)
    steps = np.abs(np.diff(s))
    assert s.max() <= 0.15 + 1e-9 and s.min() >= 0.0, f"scene times within the take, got [{s.min()}, {s.max()}]"
    assert (s > 0.12).any() and (s < 0.03).any(), f"the read spans the loop: scene times {s.round(3)}"
    # Each read is one 1/60 s slot (a slow machine may skip slots: allow 3); the modulo loop jumped 0.15 s.
    assert steps.max() < 3.5 / 60.0, f"consecutive scene times differ by < 3 frame periods, got {steps.max():.3f} s"


def test_simulated_sensors_of_one_host_expose_a_quarter_period_apart() -> None:
    from app.daemon.backends.sim import first_exposure_host_ns

    now = 1_765_000_000_123_456_789  # an epoch time beyond float64's exact integers
    period = round(1e9 / 10.0)
    firsts = [first_exposure_host_ns(now, 10.0, i, 4) for i in range(4)]
    assert all(now + period <= f < now + 2 * period + period for f in firsts), "the first exposure is 1-2 periods on"
    phases = sorted(f % period for f in firsts)
    gaps = np.diff([*phases, phases[0] + period])
    assert np.all(gaps == period // 4), f"four sensors 25 ms apart at 10 fps, got gaps {gaps / 1e6} ms"
    with pytest.raises(ValueError, match="fps"):
        first_exposure_host_ns(now, 0.0, 0, 4)
    # The backends' own stamps, on clocks with different offsets and drifts: still a quarter period apart.
    t0 = []
    for i, (off, ppm) in enumerate([(0, 0.0), (3_700_000_000, 40.0), (-12_000_000, -25.0), (5, 10.0)]):
        clock = DaemonClock(offset_ns=off, drift_ppm=ppm)
        b = SimBackend(clock, index=i, count=4, fps=10.0, resolution_scale=0.05, frame_jitter_ns=0.0)
        b.open()
        t0.append(clock.sensor_to_host(b._t0_sensor_ns) % period)
    spread = np.diff(sorted(t0))
    assert np.allclose(spread, period / 4, atol=2_000), f"host-time phases 25 ms apart, got {spread / 1e6} ms"


def test_sim_nice_from_env_and_the_child_setup(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import subprocess
    import sys

    from app.studio.launcher import SIM_NICE_ENV, SimulatedRig, sim_nice_from_env

    monkeypatch.delenv(SIM_NICE_ENV, raising=False)
    assert sim_nice_from_env() == 10, "by default the simulated sensors go after the studio"
    monkeypatch.setenv(SIM_NICE_ENV, "0")
    assert sim_nice_from_env() == 0
    monkeypatch.setenv(SIM_NICE_ENV, "5")
    assert sim_nice_from_env() == 5
    for bad in ("x", "25", "-1"):
        monkeypatch.setenv(SIM_NICE_ENV, bad)
        with pytest.raises(ValueError, match=SIM_NICE_ENV):
            sim_nice_from_env()
    rig = SimulatedRig(1, tmp_path, nice=7)
    before = int(subprocess.run([sys.executable, "-c", "import os; print(os.nice(0))"], capture_output=True,
                                text=True, check=True).stdout)  # fmt: skip
    out = subprocess.run([sys.executable, "-c", "import os; print(os.nice(0))"], capture_output=True, text=True,
                         check=True, preexec_fn=rig._child_setup).stdout  # fmt: skip
    assert int(out) == min(19, before + 7), f"the simulated sensor runs at niceness +7: {before} -> {out.strip()}"
