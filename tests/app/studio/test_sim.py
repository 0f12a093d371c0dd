"""The studio's simulated athlete follows the wizard: empty floor for calibration, a still init pose, the take."""

from __future__ import annotations

import numpy as np

from app.daemon.backends.scenario_scene import ScenarioScene
from app.daemon.backends.sim import SimBackend
from app.daemon.clock import DaemonClock
from kinemesh_core.resources import scenario_path

SCENARIO = scenario_path("default")


def _body(depth: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Valid pixels more than 10 cm in front of / away from the empty floor: the body's silhouette."""
    d, f = depth.astype(np.int32), floor.astype(np.int32)
    return np.asarray((np.abs(d - f) > 100) & (d > 0) & (f > 0))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_scenario_scene_phases() -> None:
    scene = ScenarioScene(SCENARIO, 0, resolution_scale=0.5)
    floor, _, _ = scene.render(1.0, "calibration")
    later, _, _ = scene.render(3.0, "calibration")
    n = floor.size
    empty = int(_body(later, floor).sum())
    assert empty < 0.001 * n, f"the calibration floor stays empty ({empty} px differ)"
    init_0, init_3 = (_body(scene.render(t, "init")[0], floor) for t in (0.0, 3.0))
    take_0, take_4 = (_body(scene.render(t, "take")[0], floor) for t in (0.0, 4.0))
    assert init_0.sum() > 0.005 * n, f"the init capture shows the athlete ({init_0.sum()} px of {n})"
    assert _iou(init_0, init_3) > 0.65, f"the init pose is held still: silhouette IoU {_iou(init_0, init_3):.2f}"
    assert _iou(take_0, take_4) < 0.6, f"the take moves (jump at 4 s): silhouette IoU {_iou(take_0, take_4):.2f}"


def test_sim_backend_reads_the_wizard_from_capture_names() -> None:
    sim = SimBackend(DaemonClock(), scenario=SCENARIO)
    for name, phase in (
        ("s3-calibration", "calibration"),
        ("s3-calibration-check-2", "calibration"),
        ("calibration-2", "calibration"),
        ("s12-init-2", "init"),
        ("s3-take-001", "take"),
        ("warmup", "take"),
    ):
        sim.on_capture(name, sim.clock.now_ns())
        assert sim._phase == phase, f"{name} -> {sim._phase}, expected {phase}"
    sim.on_capture(None, None)
    assert sim._phase == "idle" and sim._phase_origin_host_ns is None
