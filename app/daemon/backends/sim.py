"""The ``sim`` backend: a simulated sensor that free-runs on the daemon's (offset, drifting) clock.

Frame ``k`` is exposed at ``t_sensor = t0 + k · period + jitter`` on the daemon clock — the sensor's crystal sets
the period, so a drifting clock gives a drifting frame rate seen from the master, like a real Kinect. ``read``
sleeps until the host reaches that instant, renders the scene at the host (= true) time of that instant and stamps
the frame with ``t_sensor``. When rendering cannot keep up, the late slots are skipped (the sequence number jumps,
counted as dropped) and the achieved rate is what ``status.fps`` reports: timestamps are never invented.

Scenes: ``synthetic`` (:mod:`.synthetic`, NumPy only, always available) or a scenario file rendered with
:mod:`kinemesh_core.simulation` (imported lazily, only when a scenario is given). Scene time is
:func:`ping_pong` of ``t_host − epoch`` (or of the time since a capture began) over the loop: the scenario's take
plays forward, then backward, then forward again, so the simulated athlete never jumps back to the first pose
(a live tracker follows a continuous motion; ``kinemesh simulate`` renders the take once, unchanged). Every
daemon of one host sees the same scene at the same instant.
"""

from __future__ import annotations

import logging
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.daemon.backends.base import BackendUnavailable, RawFrame, SensorBackend
from app.daemon.backends.synthetic import SyntheticScene, ring_camera_pose, scaled_kinect_v2_depth
from app.daemon.clock import DaemonClock
from app.protocol import SensorDescription

log = logging.getLogger(__name__)


def ping_pong(t_s: float, loop_s: float) -> float:
    """Scene time of elapsed time ``t_s`` when a ``loop_s`` scene plays forward, backward, forward, …

    Continuous in ``t_s`` (``|Δscene| <= |Δt|``), in ``[0, loop_s]``; ``t_s < 0`` gives 0.
    """
    if loop_s <= 0:
        raise ValueError(f"loop_s must be > 0, got {loop_s}")
    u = max(0.0, float(t_s)) % (2.0 * loop_s)
    return u if u <= loop_s else 2.0 * loop_s - u


def first_exposure_host_ns(now_host_ns: int, fps: float, index: int, count: int) -> int:
    """Host time of sensor ``index``'s first exposure after ``now_host_ns``: the sensors of one host expose
    ``index / count`` of a period apart.

    Free-running sensors have arbitrary phases. Simulated ones started together all exposed within a few ms,
    the worst case for a tracker (four views of one instant, then nothing for a period); an even stagger is
    the best case, and a real rig's phases fall in between. The phase is set on the host's clock, which all
    simulated sensors share.
    """
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    period = round(1e9 / fps)  # integer ns: epoch times (~1.8e18) are beyond float64's exact integers
    n = max(int(count), 1)
    phase = period * (int(index) % n) // n
    return ((int(now_host_ns) - phase) // period + 2) * period + phase


class SimBackend(SensorBackend):
    """Simulated sensor ``index`` of ``count``.

    Parameters
    ----------
    clock : DaemonClock
        The daemon clock frames are stamped on.
    index, count : int
        Place on the camera ring (synthetic scene) or which scenario sensor to render.
    scenario : Path or None
        A scenario file for :mod:`kinemesh_core.simulation`; ``None`` uses the synthetic scene.
    fps : float
        Nominal frame rate (on the sensor clock).
    resolution_scale : float
        Fraction of the full depth resolution to render (to keep up on a small CPU).
    frame_jitter_ns : float
        σ of the exposure-time jitter (a Kinect v2's is ≈0.4 ms, ``docs/sensor_rendering.md``).
    epoch_host_ns : int
        Host time of scene time 0.
    """

    name = "sim"

    def __init__(
        self,
        clock: DaemonClock,
        *,
        index: int = 0,
        count: int = 4,
        scenario: Path | None = None,
        fps: float = 30.0,
        resolution_scale: float = 1.0,
        frame_jitter_ns: float = 400_000.0,
        epoch_host_ns: int = 0,
        seed: int = 0,
    ) -> None:
        if not 0 <= index < count:
            raise ValueError(f"sim sensor index must be in [0, {count}), got {index}")
        self.clock = clock
        self.index, self.count = index, count
        self.scenario = scenario
        self.fps = float(fps)
        self.scale = float(resolution_scale)
        self.jitter_ns = float(frame_jitter_ns)
        self.epoch_host_ns = int(epoch_host_ns)
        self._rng = np.random.default_rng(seed + 7919 * index)
        self._seed = seed
        self._scene: Any = None
        self._t0_sensor_ns = 0
        self._k = 0
        self._loop_s = 3600.0
        self._phase = "idle"  # what the simulated athlete does (scenario scenes): see on_capture
        self._phase_origin_host_ns: int | None = None

    def on_capture(self, capture: str | None, start_at_sensor_ns: int | None) -> None:
        """The simulated athlete follows the studio's wizard: off the floor while ``calibration*`` records,
        in the scenario's init pose for ``init*``, the take's motion from its first frame for anything else
        (played forward and backward, :func:`ping_pong`); back to the take's motion between captures (the live
        preview). The studio's session prefix
        (``s12-calibration``) is ignored."""
        if capture is None or start_at_sensor_ns is None:
            self._phase, self._phase_origin_host_ns = "idle", None
            return
        name = re.sub(r"^s\d+-", "", capture)
        self._phase = "calibration" if name.startswith("calibration") else "init" if name.startswith("init") else "take"
        self._phase_origin_host_ns = self.clock.sensor_to_host(start_at_sensor_ns)

    def _build(self) -> SensorDescription:
        if self.scenario is not None:
            return self._build_scenario()
        intr = scaled_kinect_v2_depth(self.scale)
        self._scene = SyntheticScene(intr, ring_camera_pose(self.index, self.count), seed=self._seed + self.index)
        self._loop_s = 3600.0
        return SensorDescription(
            model="synthetic-kinect_v2",
            depth_width=intr.width,
            depth_height=intr.height,
            fps=self.fps,
            has_ir=True,
            has_color=False,
            depth_intrinsics=intr.to_dict(),
        )

    def _build_scenario(self) -> SensorDescription:
        assert self.scenario is not None
        if self._scene is not None and getattr(self._scene, "scale", None) == self.scale:
            d0: SensorDescription = self._scene.description().model_copy(update={"fps": self.fps})
            return d0
        try:  # lazy: the body model and the open3d raycaster, only for scenario scenes
            from app.daemon.backends.scenario_scene import ScenarioScene
        except ImportError as exc:
            raise BackendUnavailable(f"the simulator cannot be imported ({exc}); run without --scenario") from exc
        try:
            scene = ScenarioScene(self.scenario, self.index, resolution_scale=self.scale, seed=self._seed)
        except (ValueError, OSError) as exc:
            raise BackendUnavailable(f"cannot simulate {self.scenario}: {exc}") from exc
        self._scene = scene
        self._loop_s = scene.duration_s
        # The daemon's --fps is the frame rate (the scenario's 30 fps is more than a small host renders live).
        return scene.description().model_copy(update={"fps": self.fps})

    def open(self) -> SensorDescription:
        """Start free-running: the first exposure is in the next period, at this sensor's phase."""
        desc = self._build()
        self._t0_sensor_ns = self.clock.host_to_sensor(
            first_exposure_host_ns(self.clock.host_ns(), self.fps, self.index, self.count)
        )
        self._k = 0
        return desc

    def configure(self, *, fps: float | None, resolution_scale: float | None, color: bool | None) -> None:
        if color:
            raise ValueError("the sim backend renders no colour stream")
        if fps is not None:
            self.fps = float(fps)
        if resolution_scale is not None:
            self.scale = float(resolution_scale)

    def read(self, timeout_s: float) -> RawFrame | None:
        period = 1e9 / self.fps
        deadline = time.monotonic() + timeout_s
        now_sensor = self.clock.now_ns()
        # Skip slots we are already too late for (more than half a period): honest drops, not re-stamped frames.
        k = self._k
        # Integer ns throughout: epoch times (~1.8e18) are beyond float64's exact integers.
        late = now_sensor - self._t0_sensor_ns
        if late > (k + 0.5) * period:
            k = int(late / period - 0.5) + 1
        t_sensor = self._t0_sensor_ns + round(k * period + self.jitter_ns * float(self._rng.standard_normal()))
        wait_s = (t_sensor - now_sensor) / 1e9 / (1.0 + self.clock.drift_ppm * 1e-6)
        if wait_s > timeout_s:
            time.sleep(max(0.0, deadline - time.monotonic()))
            return None
        if wait_s > 0:
            time.sleep(wait_s)
        self._k = k + 1
        t_host = self.clock.sensor_to_host(t_sensor)
        t_scene = ping_pong((t_host - self.epoch_host_ns) / 1e9, self._loop_s)
        if self.scenario is None:
            depth, ir = self._scene.render(t_scene)
            return RawFrame(t_sensor_ns=t_sensor, depth_mm=depth, ir=ir, sequence=k)
        if self._phase_origin_host_ns is not None:  # a capture: its motion starts with the capture
            t_scene = ping_pong((t_host - self._phase_origin_host_ns) / 1e9, self._loop_s)
        depth, ir, color = self._scene.render(t_scene, self._phase)
        return RawFrame(t_sensor_ns=t_sensor, depth_mm=depth, ir=ir, color_jpeg=color, sequence=k)
