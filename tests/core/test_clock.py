"""Clock model: PTP formulas, int64 precision, robust fit under asymmetric jitter."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from kinemesh_core.clock import (
    ClockExchange,
    ClockFitOptions,
    ClockModel,
    exchanges_to_array,
    fit_clock_model,
    offset_and_delay,
)
from tests._recording_fixtures import synthetic_exchanges

EPOCH = 1_765_000_000_000_000_000  # ~2025 in ns: beyond float64's exact integers


def test_offset_and_delay_formulas():
    # master -> sensor 1.0 ms, sensor clock 5 s ahead, sensor -> master 3.0 ms
    ex = ClockExchange(
        t1_master_ns=1_000,
        t2_sensor_ns=1_000 + 5_000_000_000 + 1_000_000,
        t3_sensor_ns=1_000 + 5_000_000_000 + 1_100_000,
        t4_master_ns=1_000 + 100_000 + 4_000_000,
    )
    off, delay = offset_and_delay(ex)
    # ((t2-t1) - (t4-t3))/2 = ((5e9+1e6) - (4.1e6 - 5e9 - 1.1e6))/2 = 5e9 - 1e6
    assert type(off) is int and type(delay) is int
    assert off == 5_000_000_000 - 1_000_000
    assert delay == 2_000_000


def test_exchange_validation():
    with pytest.raises(ValueError, match="t4_master_ns"):
        ClockExchange(10, 0, 0, 5)
    with pytest.raises(ValueError, match="t3_sensor_ns"):
        ClockExchange(0, 10, 5, 20)
    with pytest.raises(ValueError, match="integer"):
        ClockExchange(0.5, 1, 2, 3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\(n, 4\)"):
        exchanges_to_array(np.zeros((3, 3), np.int64))


@given(
    offset_s=st.floats(-50, 50),
    drift_ppm=st.floats(-200, 200),
    t=st.integers(0, 2**62),
)
def test_to_master_to_sensor_round_trip(offset_s: float, drift_ppm: float, t: int):
    m = ClockModel(offset_ns=offset_s * 1e9, drift=drift_ppm * 1e-6, t_ref_sensor_ns=EPOCH)
    tm = m.to_master(t)
    assert isinstance(tm, int)
    assert abs(m.to_sensor(tm) - t) <= 1
    arr = np.array([t, t // 2], dtype=np.int64)
    back = m.to_sensor(m.to_master(arr))
    assert back.dtype == np.int64
    assert np.max(np.abs(back - arr)) <= 1


def test_to_master_is_exact_near_epoch():
    """At epoch-scale timestamps the mapping must not lose the ns digits (float64 would lose ~256 ns)."""
    m = ClockModel(offset_ns=2_500_000_123, drift=0.0, t_ref_sensor_ns=EPOCH)
    ts = np.array([EPOCH + 1, EPOCH + 2, EPOCH + 3], dtype=np.int64)
    tm = m.to_master(ts)
    assert np.array_equal(np.diff(tm), [1, 1]), tm
    assert int(tm[0]) == EPOCH + 1 - 2_500_000_123
    with pytest.raises(ValueError, match="integer ns"):
        m.to_master(np.array([1.0e18]))


@pytest.mark.parametrize(("offset_s", "drift_ppm"), [(3.7, 100.0), (-12.25, -100.0), (0.0, 37.0), (1500.0, 0.0)])
def test_fit_recovers_offset_and_drift_under_asymmetric_jitter(offset_s: float, drift_ppm: float):
    rng = np.random.default_rng(int(abs(offset_s) * 100 + abs(drift_ppm)))
    truth = ClockModel(offset_ns=offset_s * 1e9, drift=drift_ppm * 1e-6, t_ref_sensor_ns=EPOCH + 10**9)
    # 60 s take, 10 exchanges/s, forward jitter mean 0.4 ms, backward 1.2 ms (asymmetric, one-sided)
    ex = synthetic_exchanges(truth, EPOCH, 60.0, 10.0, rng)
    model = fit_clock_model(ex)
    t_master = EPOCH + np.arange(0, 60_000_000_000, 50_000_000, dtype=np.int64)
    t_sensor = truth.to_sensor(t_master)
    err_ms = np.abs(model.to_master(t_sensor) - t_master).max() / 1e6
    assert err_ms <= 0.05, f"max master-time error {err_ms:.4f} ms over a 60 s take (bar 0.5 ms, aim 0.1 ms)"
    assert abs(model.drift_ppm - drift_ppm) < 3.0, f"drift {model.drift_ppm:.2f} ppm vs {drift_ppm} ppm"
    assert model.n_total == 600 and model.n_used >= 590, model  # no outliers here: (nearly) all kept
    # jitter: per-exchange offset noise is of the order of the jitter means
    assert 50_000 < model.jitter_ns < 2_000_000, model.jitter_ns
    assert model.delay_min_ns >= 150_000 - 1
    for name in ("offset_ns", "t_ref_sensor_ns", "residual_rms_ns", "jitter_ns", "delay_min_ns", "delay_median_ns"):
        assert type(getattr(model, name)) is int, (name, getattr(model, name))
    assert type(model.offset_at(int(t_sensor[0]))) is int


def test_sparse_exchanges_of_a_short_take_stay_within_the_bar():
    """The simulator's default: one exchange every 0.5 s from 5 s before a 5 s take (20 exchanges)."""
    errs = []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        truth = ClockModel(rng.uniform(-5e9, 5e9), rng.uniform(-100e-6, 100e-6), EPOCH)
        ex = synthetic_exchanges(truth, EPOCH, 10.0, 2.0, rng, jitter_fwd_ns=500_000, jitter_bwd_ns=500_000)
        t_master = EPOCH + np.linspace(5e9, 10e9, 50).astype(np.int64)  # the take
        errs.append(np.abs(fit_clock_model(ex).to_master(truth.to_sensor(t_master)) - t_master).max() / 1e6)
    assert max(errs) <= 0.5, f"worst master-time error {max(errs):.3f} ms (median {np.median(errs):.3f} ms), bar 0.5 ms"


def test_naive_mean_would_be_biased():
    """Sanity check that the test is meaningful: averaging all exchanges is off by ~0.4 ms here."""
    rng = np.random.default_rng(5)
    truth = ClockModel(offset_ns=2e9, drift=0.0, t_ref_sensor_ns=EPOCH)
    ex = exchanges_to_array(synthetic_exchanges(truth, EPOCH, 60.0, 10.0, rng))
    naive = np.mean(((ex[:, 1] - ex[:, 0]) - (ex[:, 3] - ex[:, 2])) / 2.0)
    assert abs(naive - 2e9) > 300_000, naive - 2e9
    assert abs(fit_clock_model(ex).offset_ns - 2e9) < 100_000


def test_fit_short_span_fixes_drift_and_too_few_exchanges_raise():
    truth = ClockModel(offset_ns=1e9, drift=50e-6, t_ref_sensor_ns=EPOCH)
    rng = np.random.default_rng(1)
    ex = synthetic_exchanges(truth, EPOCH, 0.3, 20.0, rng)
    m = fit_clock_model(ex)
    assert not m.drift_fitted and m.drift == 0.0
    assert abs(m.offset_ns - 1e9) < 1e6
    with pytest.raises(ValueError, match="at least 2 usable"):
        fit_clock_model(ex[:1])
    with pytest.raises(ValueError, match="at least 2 usable"):
        fit_clock_model([])
    bad = ClockExchange(0, 100, 10_000_000, 5_000_000)  # sensor turnaround longer than the round trip
    with pytest.raises(ValueError, match="got 1 of 2"):
        fit_clock_model([bad, ex[0]])


def test_fit_is_robust_to_outliers():
    truth = ClockModel(offset_ns=-4e9, drift=-20e-6, t_ref_sensor_ns=EPOCH)
    rng = np.random.default_rng(9)
    ex = synthetic_exchanges(truth, EPOCH, 30.0, 10.0, rng)
    arr = exchanges_to_array(ex).copy()
    # 5 % wild exchanges: sensor timestamps off by +-50 ms (a stalled daemon thread)
    idx = rng.choice(len(arr), 15, replace=False)
    arr[idx, 1] += rng.choice([-50_000_000, 50_000_000], 15)
    arr[idx, 2] = np.maximum(arr[idx, 2], arr[idx, 1])
    model = fit_clock_model(arr)
    t_sensor = truth.to_sensor(EPOCH + np.arange(0, 30_000_000_000, 10**9, dtype=np.int64))
    err = np.abs(model.to_master(t_sensor) - truth.to_master(t_sensor)).max()
    assert err < 100_000, f"{err / 1e6:.3f} ms with 5 % outliers"
    assert model.n_used <= len(arr) - 10, f"only {len(arr) - model.n_used} of 15 outliers rejected"


def test_clock_model_dict_round_trip_and_validation():
    m = ClockModel(1_500_000_000, 12e-6, EPOCH, n_used=3, n_total=9, jitter_ns=10)
    d = m.to_dict()
    assert type(d["offset_ns"]) is int and type(d["jitter_ns"]) is int and type(d["delay_min_ns"]) is int, d
    assert ClockModel.from_dict(json.loads(json.dumps(d))) == m
    with pytest.raises(ValueError, match="offset_ns"):
        ClockModel(float("nan"), 0.0, 0)
    with pytest.raises(ValueError, match="jitter_ns"):
        ClockModel(0, 0.0, 0, jitter_ns=True)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown fields"):
        ClockModel.from_dict(m.to_dict() | {"bogus": 1})
    with pytest.raises(ValueError, match="drift"):
        ClockModel(0.0, 0.5, 0)
    with pytest.raises(ValueError, match="window_s"):
        ClockFitOptions(window_s=0)
    ident = ClockModel.identity()
    assert ident.to_master(EPOCH) == EPOCH


def test_a_clock_model_written_with_float_ns_still_loads():
    """Recordings written before clock models were int ns hold float ns (e.g. a half-ns offset): they load,
    rounded to the nanosecond, and map times as before to within 1 ns."""
    old = {
        "offset_ns": 2_500_000_123.25,
        "drift": 12e-6,
        "t_ref_sensor_ns": EPOCH,
        "n_used": 40,
        "n_total": 50,
        "residual_rms_ns": 1234.5,
        "jitter_ns": 98765.4,
        "delay_min_ns": 150000.0,
        "delay_median_ns": 210000.5,
        "span_s": 9.5,
        "drift_fitted": True,
    }
    m = ClockModel.from_dict(json.loads(json.dumps(old)))
    assert (m.offset_ns, m.jitter_ns, m.residual_rms_ns, m.delay_min_ns, m.delay_median_ns) == (
        2_500_000_123,
        98_765,
        1_234,
        150_000,
        210_000,
    )
    assert all(type(m.to_dict()[k]) is int for k in ("offset_ns", "jitter_ns", "delay_median_ns"))
    u = 7_000_000_000  # ns after the reference; the old float mapping, relative to EPOCH (float64 keeps its ns)
    old_master = u - (old["offset_ns"] + old["drift"] * u)
    assert abs((m.to_master(EPOCH + u) - EPOCH) - old_master) <= 1


class _FloatNsModel(ClockModel):
    """A clock model as older writers stored it: its ns fields as float JSON numbers."""

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        return d | {k: float(d[k]) + 0.25 for k in ("offset_ns", "jitter_ns", "delay_min_ns", "residual_rms_ns")}


def test_a_recording_holding_a_float_ns_clock_model_still_reads(tmp_path):
    from kinemesh_core.recording import RecordingWriter, read_clock_models
    from tests._recording_fixtures import make_frame

    path = tmp_path / "old.mcap"
    with RecordingWriter(path, sensor_id="k1", capture="take-001") as w:
        w.write_frame(make_frame("k1", "take-001", 0, EPOCH, np.random.default_rng(0)))
        w.write_clock_model(_FloatNsModel(1_000_000_000, 3e-6, EPOCH, jitter_ns=4_000, delay_min_ns=150_000))
    (m,) = read_clock_models(path)
    assert type(m) is ClockModel and type(m.offset_ns) is int and type(m.jitter_ns) is int, m
    assert (m.offset_ns, m.jitter_ns, m.delay_min_ns) == (1_000_000_000, 4_000, 150_000), m


@pytest.mark.parametrize("offset_ns", [0, 2_500_000_000, -7_000_000, 1_734_000_000_123_456_789])
@pytest.mark.parametrize("drift_ppm", [0.0, 40.0, -25.5, 999.9])
def test_declared_clock_matches_rig_yaml_convention_exactly(offset_ns: int, drift_ppm: float) -> None:
    """``t_camera = (1 + drift_ppm·1e-6)·t_master + offset`` as a ClockModel, both ways, to 1 ns, epochs included."""
    from fractions import Fraction

    from kinemesh_core.clock import declared_clock_model

    m = declared_clock_model(offset_ns, drift_ppm)
    d = Fraction(drift_ppm * 1e-6)
    t_master = [0, 1, 33_333_333, 10**12, 1_734_000_000_000_000_000, 4 * 10**18]
    for tm in t_master:
        tc = round((1 + d) * tm + offset_ns)  # exact rational arithmetic
        assert abs(m.to_sensor(tm) - tc) <= 1, f"to_sensor({tm}) = {m.to_sensor(tm)}, exact {tc}"
        assert abs(m.to_master(tc) - tm) <= 1, f"to_master({tc}) = {m.to_master(tc)}, exact {tm}"
    arr = np.array(t_master, dtype=np.int64)
    exact = np.array([round((1 + d) * tm + offset_ns) for tm in t_master], dtype=np.int64)
    assert np.max(np.abs(m.to_master(exact) - arr)) <= 1
    assert np.max(np.abs(m.to_sensor(arr) - exact)) <= 1
    again = type(m).from_dict(m.to_dict())
    assert again == m
