"""Free-running sensor clocks, frame schedules and PTP-like clock-sync exchanges (``docs/recording_format.md``, *Clock model*).

True time is the simulation's time ``t_true_s`` (seconds from the start of the session). The master's
clock reads ``t_master_ns = master_epoch_ns + t_true`` exactly (the master is the time reference). Each
sensor's clock reads::

    t_sensor = master_epoch + t_true + offset + drift · (t_true − t0)

with ``offset`` up to seconds (units started together differ by seconds), ``drift`` in ppm and
``t0 = 0`` (session start). A sensor emits frames at its nominal period **in its own clock**, from a random
phase, with a per-frame timestamp jitter whose successive differences have σ = ``jitter`` (so the frame
*interval* jitter is the configured σ), and drops frames at random (the frame counter keeps counting, so
drops leave gaps). Frames are rendered at their TRUE time and stamped with the local time.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.simulation.scenario import ClockConfig, NetworkConfig

__all__ = [
    "MASTER_EPOCH_NS",
    "FrameSchedule",
    "SensorClock",
    "SyncExchanges",
    "frame_schedule",
    "sample_clock",
    "simulate_exchanges",
]

# 2026-01-01T00:00:00Z: a plausible wall-clock epoch for the master (any value works; int64 ns).
MASTER_EPOCH_NS = 1_767_225_600_000_000_000


@dataclass(frozen=True)
class SensorClock:
    """One sensor's true clock parameters (ground truth; the pipeline must estimate them).

    Attributes
    ----------
    offset_s : sensor minus master clock at session start.
    drift_ppm : rate error; the sensor clock runs ``1 + drift·1e-6`` times as fast as the master's.
    phase_s : first frame's true time (random in one frame interval).
    frame_interval_s : nominal frame period in the sensor's own clock.
    jitter_s : σ of the frame-interval jitter.
    drop_rate : probability that a frame is dropped.
    master_epoch_ns : master clock reading at true time 0.
    """

    offset_s: float
    drift_ppm: float
    phase_s: float
    frame_interval_s: float
    jitter_s: float
    drop_rate: float
    master_epoch_ns: int = MASTER_EPOCH_NS

    @property
    def rate(self) -> float:
        return 1.0 + self.drift_ppm * 1e-6

    def sensor_time_s(self, t_true_s: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """Sensor clock reading minus the master epoch, seconds (float64 keeps ~1 ns over hours)."""
        t = np.asarray(t_true_s, dtype=np.float64)
        return t * self.rate + self.offset_s

    def to_sensor_ns(self, t_true_s: NDArray[np.float64] | float) -> NDArray[np.int64]:
        """Sensor clock readings (int64 ns) at true times."""
        return self.master_epoch_ns + np.round(self.sensor_time_s(t_true_s) * 1e9).astype(np.int64)

    def to_master_ns(self, t_true_s: NDArray[np.float64] | float) -> NDArray[np.int64]:
        t = np.asarray(t_true_s, dtype=np.float64)
        return self.master_epoch_ns + np.round(t * 1e9).astype(np.int64)

    def true_time_s(self, t_sensor_ns: NDArray[np.int64] | int) -> NDArray[np.float64]:
        """Inverse of :meth:`to_sensor_ns` (to rounding)."""
        ts = (np.asarray(t_sensor_ns, dtype=np.int64) - self.master_epoch_ns).astype(np.float64) * 1e-9
        return (ts - self.offset_s) / self.rate

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SensorClock:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})


def sample_clock(config: ClockConfig, rng: np.random.Generator) -> SensorClock:
    """Draw one sensor's clock from the scenario's ranges (offset and drift uniform, phase uniform)."""
    period = 1.0 / config.fps
    return SensorClock(
        offset_s=float(rng.uniform(*config.offset_s)),
        drift_ppm=float(rng.uniform(*config.drift_ppm)),
        phase_s=float(rng.uniform(0.0, period)),
        frame_interval_s=period,
        jitter_s=config.jitter_ms * 1e-3,
        drop_rate=config.drop_rate,
    )


@dataclass(frozen=True)
class FrameSchedule:
    """The frames one sensor delivers inside a time window.

    Attributes
    ----------
    t_true_s : (n,) float64 true (master) exposure-centre times, increasing.
    t_sensor_ns : (n,) int64 sensor-clock stamps.
    frame_index : (n,) int64 frame counter (gaps where frames were dropped).
    dropped : number of frames dropped in the window.
    """

    t_true_s: NDArray[np.float64]
    t_sensor_ns: NDArray[np.int64]
    frame_index: NDArray[np.int64]
    dropped: int

    def __len__(self) -> int:
        return int(self.t_true_s.shape[0])


def frame_schedule(
    clock: SensorClock, t_start_s: float, t_end_s: float, rng: np.random.Generator | None = None
) -> FrameSchedule:
    """Frames whose true time lies in ``[t_start_s, t_end_s)``.

    The sensor's frame k is nominally at sensor time ``s_k = s_phase + k·period`` (its own clock, counting
    since true time 0, so the counter continues across captures), plus a timestamp jitter with σ = jitter/√2
    (differences have σ = jitter). Dropped frames are removed; their counter values are skipped. With
    ``rng=None`` there is no jitter and no drop (deterministic schedule).
    """
    if not t_end_s > t_start_s:
        raise ValueError(f"frame window must have t_end_s > t_start_s, got [{t_start_s}, {t_end_s})")
    period = clock.frame_interval_s
    s0 = clock.sensor_time_s(clock.phase_s)
    s_lo = float(clock.sensor_time_s(t_start_s))
    s_hi = float(clock.sensor_time_s(t_end_s))
    k0 = int(np.ceil((s_lo - s0) / period))
    k1 = int(np.ceil((s_hi - s0) / period))
    k = np.arange(max(k0, 0), max(k1, 0), dtype=np.int64)
    s = s0 + k.astype(np.float64) * period
    if rng is not None and clock.jitter_s > 0:
        s = s + rng.normal(0.0, clock.jitter_s / np.sqrt(2.0), size=s.shape)
    t_true = (s - clock.offset_s) / clock.rate
    keep = (t_true >= t_start_s) & (t_true < t_end_s)
    if rng is not None and clock.drop_rate > 0:
        drop = rng.random(size=s.shape) < clock.drop_rate
    else:
        drop = np.zeros(s.shape, dtype=bool)
    dropped = int(np.count_nonzero(drop & keep))
    keep &= ~drop
    t_true = t_true[keep]
    order = np.argsort(t_true, kind="stable")
    t_true = t_true[order]
    return FrameSchedule(
        t_true_s=t_true,
        t_sensor_ns=clock.to_sensor_ns(t_true),
        frame_index=k[keep][order],
        dropped=dropped,
    )


@dataclass(frozen=True)
class SyncExchanges:
    """PTP-like exchanges of one sensor: (n,) int64 each, names as in ``docs/recording_format.md`` (t1..t4).

    ``t1`` master sends SYNC (master clock), ``t2`` sensor receives (sensor clock), ``t3`` sensor sends
    DELAY_REQ (sensor clock), ``t4`` master receives (master clock).
    """

    t1_master_ns: NDArray[np.int64]
    t2_sensor_ns: NDArray[np.int64]
    t3_sensor_ns: NDArray[np.int64]
    t4_master_ns: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.t1_master_ns.shape[0])


def simulate_exchanges(
    clock: SensorClock,
    network: NetworkConfig,
    t_start_s: float,
    t_end_s: float,
    rng: np.random.Generator,
    *,
    turnaround_s: float = 50e-6,
) -> SyncExchanges:
    """Exchanges every ``network.interval_s`` in ``[t_start_s, t_end_s]`` (true time).

    Each one-way delay is ``base + Exponential(jitter)``; the return leg is on average ``asymmetry`` slower.
    The exponential tail (queues, scheduling) is asymmetric per exchange, which is what minimum-delay
    filtering removes; a constant asymmetry biases the offset by half of it (no method can see it).
    """
    if not t_end_s > t_start_s:
        raise ValueError(f"exchange window must have t_end_s > t_start_s, got [{t_start_s}, {t_end_s}]")
    n = int(np.floor((t_end_s - t_start_s) / network.interval_s)) + 1
    t1 = t_start_s + np.arange(n) * network.interval_s + rng.uniform(0, 0.01, size=n)
    base = network.base_delay_ms * 1e-3
    jit = network.jitter_ms * 1e-3
    d_fwd = base + (rng.exponential(jit, size=n) if jit > 0 else 0.0)
    d_back = base + network.asymmetry_ms * 1e-3 + (rng.exponential(jit, size=n) if jit > 0 else 0.0)
    t2 = t1 + d_fwd
    t3 = t2 + turnaround_s + rng.uniform(0, 20e-6, size=n)
    t4 = t3 + d_back
    return SyncExchanges(
        t1_master_ns=clock.to_master_ns(t1),
        t2_sensor_ns=clock.to_sensor_ns(t2),
        t3_sensor_ns=clock.to_sensor_ns(t3),
        t4_master_ns=clock.to_master_ns(t4),
    )
