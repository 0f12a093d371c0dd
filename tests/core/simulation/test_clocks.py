"""Simulated sensor clocks: stamps follow the model; the reader's fitted clock recovers master time."""

from __future__ import annotations

import numpy as np

from kinemesh_core.clock import fit_clock_model
from kinemesh_core.simulation.clocks import SensorClock, frame_schedule, sample_clock, simulate_exchanges
from kinemesh_core.simulation.scenario import ClockConfig, NetworkConfig


def _clock() -> SensorClock:
    return SensorClock(
        offset_s=2.345678, drift_ppm=37.0, phase_s=0.011, frame_interval_s=1 / 30, jitter_s=4e-4, drop_rate=0.01
    )


def test_stamps_follow_the_clock_model() -> None:
    c = _clock()
    s = frame_schedule(c, 10.0, 20.0, np.random.default_rng(0))
    # Stamps are exactly the model applied to the true times (to the ns rounding).
    t_rel = (s.t_sensor_ns - c.master_epoch_ns).astype(np.float64) * 1e-9
    model = s.t_true_s + c.offset_s + c.drift_ppm * 1e-6 * s.t_true_s
    assert np.max(np.abs(t_rel - model)) < 2e-9, np.max(np.abs(t_rel - model))
    # Frame interval: the nominal period in the sensor clock; jitter sigma ~ 0.4 ms; drops leave counter gaps.
    steps = np.diff(s.frame_index)
    d = np.diff(t_rel)[steps == 1]
    assert abs(np.mean(d) - 1 / 30) < 1e-4, np.mean(d)
    assert 0.3e-3 < np.std(d) < 0.5e-3, np.std(d)
    assert s.dropped == int(np.sum(steps - 1)), (s.dropped, steps.max())
    assert 0 < s.dropped < 12, s.dropped  # 300 frames at 1 %
    assert len(s) + s.dropped in (299, 300, 301)
    assert np.all(np.diff(s.t_true_s) > 0) and s.t_true_s[0] >= 10.0 and s.t_true_s[-1] < 20.0
    # The counter continues across windows: the next window starts where this one ended.
    s2 = frame_schedule(c, 20.0, 21.0, None)
    assert s2.frame_index[0] >= s.frame_index[-1] + 1
    assert np.allclose(c.true_time_s(c.to_sensor_ns(np.array([1.0, 100.0]))), [1.0, 100.0], atol=1e-9)


def test_sample_clock_in_ranges() -> None:
    rng = np.random.default_rng(1)
    cfg = ClockConfig(offset_s=(-3.0, 3.0), drift_ppm=(-40.0, 40.0), jitter_ms=0.4, drop_rate=0.0, fps=30.0)
    clocks = [sample_clock(cfg, rng) for _ in range(50)]
    assert all(-3 <= c.offset_s <= 3 and -40 <= c.drift_ppm <= 40 for c in clocks)
    assert all(0 <= c.phase_s < 1 / 30 for c in clocks)
    assert np.ptp([c.offset_s for c in clocks]) > 3.0  # offsets of seconds between units


def test_fitted_clock_recovers_master_time_within_half_a_millisecond() -> None:
    c = _clock()
    rng = np.random.default_rng(2)
    net = NetworkConfig(interval_s=0.5, base_delay_ms=0.15, jitter_ms=0.8, asymmetry_ms=0.0)
    ex = simulate_exchanges(c, net, 0.0, 30.0, rng)
    arr = np.stack([ex.t1_master_ns, ex.t2_sensor_ns, ex.t3_sensor_ns, ex.t4_master_ns], axis=1)
    model = fit_clock_model(arr)
    s = frame_schedule(c, 5.0, 25.0, rng)
    t_master = np.asarray(model.to_master(s.t_sensor_ns))
    err_ms = np.abs((t_master - c.to_master_ns(s.t_true_s)).astype(np.float64)) * 1e-6
    assert err_ms.max() <= 0.5, f"max master-time error {err_ms.max():.3f} ms > 0.5 ms"
    assert abs(model.drift_ppm - c.drift_ppm) < 10.0, model.drift_ppm  # same sign convention as the fit
    # Single exchanges scatter by the injected network jitter: the filtering fit is what reaches 0.5 ms.
    raw = ((ex.t2_sensor_ns - ex.t1_master_ns) - (ex.t4_master_ns - ex.t3_sensor_ns)) / 2.0
    t1_s = (ex.t1_master_ns - c.master_epoch_ns) * 1e-9
    true_offset = (c.offset_s + c.drift_ppm * 1e-6 * t1_s) * 1e9
    assert np.std(raw - true_offset) > 0.4e6, np.std(raw - true_offset)
