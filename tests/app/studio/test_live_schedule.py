"""Which preview the live tracker fits next, and the tracker options it uses for previews."""

from __future__ import annotations

from typing import Any

import pytest

from app.studio.live import LiveOptions, next_sensor


def _simulate(phases_ms: dict[str, float], period_ms: float, fit_ms: float, n_fits: int) -> dict[str, int]:
    """Fit ``n_fits`` previews of sensors publishing every ``period_ms`` at ``phases_ms``, one fit taking
    ``fit_ms``: each fit picks ``next_sensor`` of the newest unfitted preview of each sensor newer than the track."""
    now, t_track = 0.0, -1.0
    fitted: dict[str, float] = {}
    turn: dict[str, int] = {}
    counts = dict.fromkeys(phases_ms, 0)
    for i in range(n_fits):
        pending: dict[str, tuple[int, Any]] = {}
        for sid, ph in phases_ms.items():
            k = (now - ph) // period_ms
            t = ph + k * period_ms  # the newest preview of this sensor at ``now``
            if k >= 0 and t > t_track and fitted.get(sid) != t:
                pending[sid] = (round(t * 1e6), None)
        if not pending:
            now += 1.0
            continue
        sid = next_sensor(pending, turn)
        t_track = pending[sid][0] / 1e6
        fitted[sid] = t_track
        turn[sid] = i + 1
        counts[sid] += 1
        now += fit_ms
    return counts


@pytest.mark.parametrize("fit_ms", [20.0, 33.0, 45.0, 70.0])
def test_sensors_take_turns(fit_ms: float) -> None:
    # 4 sensors at 15 Hz with fixed phases: picking the oldest (or the newest) preview alone lets the phases
    # choose the same sensors again and again when a fit is slower than the preview interval.
    counts = _simulate({"a": 0.0, "b": 5.0, "c": 31.0, "d": 50.0}, 1000 / 15, fit_ms, 200)
    lo, hi = min(counts.values()), max(counts.values())
    assert lo >= 0.2 * 200 / 4 and hi <= 1.6 * 200 / 4, f"fits per sensor at {fit_ms} ms a fit: {counts}"


def test_next_sensor_prefers_the_longest_waiting_then_the_oldest() -> None:
    pending = {"a": (300, None), "b": (100, None), "c": (200, None)}
    assert next_sensor(pending, {"a": 1, "b": 5, "c": 3}) == "a"
    assert next_sensor(pending, {}) == "b", "never fitted sensors tie: the oldest preview first"
    with pytest.raises(ValueError, match="no pending"):
        next_sensor({}, {})


def test_live_tracking_options_damp_the_prediction_more() -> None:
    from kinemesh_core.tracking import TrackingOptions

    base, live = TrackingOptions(), TrackingOptions.live()
    assert live.velocity_damping <= 0.6 < base.velocity_damping, (live.velocity_damping, base.velocity_damping)
    assert live.fit == base.fit, "the per-fit options stay those of kinemesh process (the fit cost too)"
    n_live = len(live.reinit_headings) * len(live.reinit_postures)
    n_base = len(base.reinit_headings) * len(base.reinit_postures)
    assert n_live <= 2 < n_base, f"a lost live track tries {n_live} hypotheses (offline: {n_base})"
    assert TrackingOptions.live(lost_after=9).lost_after == 9
    assert TrackingOptions.live(velocity_damping=0.7).velocity_damping == 0.7
    assert LiveOptions().tracking is None and LiveOptions(tracking=base).tracking is base


def test_clock_for_maps_sensor_time_with_the_managers_estimate() -> None:
    from types import SimpleNamespace

    from app.master.clock_sync import ClockSyncEstimator
    from app.studio.live import clock_for
    from kinemesh_core.clock import ClockExchange

    est = ClockSyncEstimator()
    offset, delay = 7_000_000, 200_000  # the sensor clock is 7 ms ahead; 0.2 ms each way
    m0 = 1_800_000_000_000_000_000
    for k in range(60):  # 3 s of exchanges every 50 ms
        t1 = m0 + k * 50_000_000
        t2 = t1 + delay + offset
        est.add(ClockExchange(t1, t2, t2 + 10_000, t2 + 10_000 - offset + delay))
    manager = SimpleNamespace(links={"k1": SimpleNamespace(estimator=est)})
    to_master = clock_for(manager)
    t_sensor = m0 + 2_000_000_000 + offset
    got = to_master("k1", t_sensor)
    assert got is not None, "an estimate exists: the preview must be timed with it, not by its receipt"
    assert abs(got - (t_sensor - offset)) < 100_000, f"master time off by {(got - t_sensor + offset) / 1e6:.3f} ms"
    assert to_master("k9", t_sensor) is None, "an unknown sensor has no estimate"
    assert clock_for(SimpleNamespace(links={"k1": SimpleNamespace(estimator=ClockSyncEstimator())}))("k1", 5) is None


def test_place_body_finds_the_athlete_on_the_first_previews(tmp_path: Any) -> None:
    import numpy as np

    from kinemesh_core.body_model import forward, synthetic_smpl_like
    from kinemesh_core.calibration import load_calibration
    from kinemesh_core.deformation import DeformationState
    from kinemesh_core.processing import AthleteBody, CalibratedRig, TakeStart, TakeStartOptions
    from tests._fitting_fixtures import subdivided
    from tests._viewer_fixtures import write_calibration
    from tests.app.studio.test_live import motion, render_previews

    m = subdivided(synthetic_smpl_like(), 2)
    write_calibration(tmp_path)
    frames = render_previews(m, tmp_path, 0.05, 10.0)  # the first preview of each sensor (256 px)
    rig = CalibratedRig.from_calibration(load_calibration(tmp_path / "calibration.json"))
    obs = [rig.observe(sid, d, round(t * 1e9)) for sid, [(t, d)] in frames.items()]
    pose, tr = motion(m, 0.0)
    true = forward(m, None, pose, tr).joints
    # The init's heading (as the catch-up measures it: forward = left-hip axis x up), 0.2 rad off; the arms in
    # the rest posture: the take's start is placed anew.
    names = m.joint_names
    left = true[names.index("left_hip")] - true[names.index("right_hip")]
    f = np.cross(left, [0.0, 0.0, 1.0])
    heading = float(np.arctan2(f[1], f[0]))
    init_pose = np.zeros_like(pose)
    init_pose[0] = pose[0]
    body = AthleteBody(np.zeros(m.n_betas), init_pose, tr, heading + 0.2, DeformationState.zeros(m.n_vertices))
    starter = TakeStart(m, body, TakeStartOptions.live())
    state = starter.place(obs)
    assert state is not None, "no posture hypothesis converged"
    got = forward(m, None, state.pose, state.transl).joints
    err = 1000 * float(np.linalg.norm(got - true, axis=1).mean())
    assert err < 40.0, f"placed body MPJPE {err:.1f} mm"
    assert starter.place([]) is None
