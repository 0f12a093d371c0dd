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

SCENARIO = Path(__file__).resolve().parents[1] / "configs" / "scenarios" / "default.yaml"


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


def test_sim_nice_from_env_and_the_child_setup(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import subprocess
    import sys

    from app.studio.launcher import SIM_NICE_ENV, SimulatedRig, sim_nice_from_env

    monkeypatch.delenv(SIM_NICE_ENV, raising=False)
    assert sim_nice_from_env() == 0
    monkeypatch.setenv(SIM_NICE_ENV, "10")
    assert sim_nice_from_env() == 10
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
