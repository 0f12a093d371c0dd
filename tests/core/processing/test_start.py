"""The take-start policy's control flow and the fit presets it and the tracker use."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from kinemesh_core.body_model import BodyModel, synthetic_smpl_like
from kinemesh_core.deformation import DeformationState
from kinemesh_core.fitting import FitOptions
from kinemesh_core.initialization import InitOptions, prescribed_pose
from kinemesh_core.observations import Observation
from kinemesh_core.processing import QUARTER_TURNS, AthleteBody, TakeStart, TakeStartOptions, pose_hypotheses
from kinemesh_core.tracking import TrackingOptions

PRESETS = ("tracking", "reinit", "take_start", "catch_up", "init_rough", "init_shape", "init_shape_one_sided",
           "init_root_shape", "init_arms")  # fmt: skip


def test_every_fit_uses_a_named_preset() -> None:
    made = {name: getattr(FitOptions, name)() for name in PRESETS}
    assert len({repr(v) for v in made.values()}) == len(PRESETS), "each preset is its own set of options"
    assert TrackingOptions().fit == made["tracking"] and TrackingOptions().reinit_fit == made["reinit"]
    init = InitOptions()
    assert init.rough_fit == made["init_rough"] and init.shape_fit == made["init_shape"]
    assert init.root_shape_fit == made["init_root_shape"] and init.one_sided_shape_fit == made["init_shape_one_sided"]
    assert init.arm_fit == made["init_arms"]
    start = TakeStartOptions()
    assert start.fit == made["take_start"] and start.catch_up_fit == made["catch_up"]
    assert made["take_start"].prune_schedule[0] < made["init_rough"].prune_schedule[0], "narrower than the init's"
    for name, opt in made.items():
        assert all(s > 0 for s in opt.prune_schedule), name


def test_live_presets_try_the_init_heading_only() -> None:
    assert TakeStartOptions().heading_offsets == QUARTER_TURNS
    live = TakeStartOptions.live(catch_up_s=0.2)
    assert live.heading_offsets == (0.0,) and live.catch_up_s == 0.2
    names = {f.name for f in fields(TakeStartOptions)}
    assert {"catch_up_s", "catch_up_passes", "relocate_s"} <= names
    with pytest.raises(ValueError, match="heading"):
        TakeStartOptions(heading_offsets=())


def _body(model: BodyModel) -> AthleteBody:
    return AthleteBody(np.zeros(model.n_betas), prescribed_pose(model), np.zeros(3), 0.0,
                       DeformationState.zeros(model.n_vertices))  # fmt: skip


def _obs(t_ns: int) -> Observation:
    pts = np.zeros((10, 3))
    return Observation(pts, pts.copy(), np.zeros(3), t_ns, "k1")


def test_pose_hypotheses_are_the_init_the_a_pose_and_the_t_pose() -> None:
    m = synthetic_smpl_like()
    init = prescribed_pose(m, 0.7)
    hyp = pose_hypotheses(m, init)
    assert len(hyp) == 3 and np.array_equal(hyp[0], init) and all(h.shape == (m.n_joints, 3) for h in hyp)
    arms = m.joint_names.index("left_shoulder")
    assert not np.allclose(hyp[1][arms], hyp[2][arms]), "the A-pose and the T-pose differ at the shoulders"
    assert len(pose_hypotheses(m)) == 2


def test_catch_up_stops_at_once_on_a_fresh_body_and_waits_for_frames() -> None:
    m = synthetic_smpl_like()
    body = _body(m)
    starter = TakeStart(m, body, TakeStartOptions.live(catch_up_passes=4))
    first = {"k1": _obs(1_000_000_000)}
    start = body.state
    fresh = starter.catch_up(start, first, lambda: {}, lambda: 1_100_000_000)
    assert fresh.state is start and (fresh.relocated, fresh.bridged, fresh.failed) == (0, 0, 0)
    assert fresh.age_s == pytest.approx(0.1), "0.1 s old: within catch_up_s, no pass"
    waits: list[float] = []
    stale = starter.catch_up(start, first, lambda: {}, lambda: 3_000_000_000, wait=waits.append)
    assert len(waits) == 4 and stale.state is start, "no new frame: every pass waits, nothing is refitted"
    assert stale.age_s == pytest.approx(2.0) and stale.report()["age_ms"] == 2000.0
    stopped = starter.catch_up(start, first, lambda: {}, lambda: 3_000_000_000, should_stop=lambda: True)
    assert stopped.state is start and not waits[4:]


@pytest.mark.parametrize("live", [False, True])
def test_placing_on_threads_gives_the_serial_body(live: bool) -> None:
    from kinemesh_core.body_model import forward
    from kinemesh_core.initialization import transl_for_pelvis
    from kinemesh_core.observations import DepthProjector
    from tests._fitting_fixtures import camera_ring, kinect, render_depth_mm

    m = synthetic_smpl_like()
    pose = prescribed_pose(m, 0.4)
    truth = forward(m, None, pose, transl_for_pelvis(m, np.zeros(m.n_betas), pose, np.array([0.2, 0.0, 0.9])))
    K = kinect()
    obs = [DepthProjector(K, T)(render_depth_mm(truth.vertices, m.faces, K, T)) for T in camera_ring(3)]
    placed = []
    for workers in (1, 2):
        opt = TakeStartOptions.live(workers=workers) if live else TakeStartOptions(workers=workers)
        placed.append(TakeStart(m, _body(m), opt).place(obs))
    assert placed[0] is not None and placed[1] is not None
    assert np.array_equal(placed[0].pose, placed[1].pose) and np.array_equal(placed[0].transl, placed[1].transl)
    with pytest.raises(ValueError, match="workers"):
        TakeStartOptions(workers=0)
