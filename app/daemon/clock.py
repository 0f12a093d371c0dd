"""The daemon's clock: the time base every frame and every sync reply is stamped on.

A real daemon's clock is its board's system clock (``time.time_ns``), free-running against the master's. The
simulated daemon adds an offset and a drift so the master has something real to estimate:

``t_sensor = t_host + offset_ns + drift_ppm · 1e-6 · (t_host − t_ref)``

with ``t_ref`` the host time when the clock was made. On one host the master's clock *is* ``t_host``, so tests
know the truth exactly (:meth:`DaemonClock.sensor_to_host`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass(frozen=True)
class DaemonClock:
    """A host clock seen through a fixed offset and drift (both zero for a real daemon)."""

    offset_ns: int = 0
    drift_ppm: float = 0.0
    host_ns: Callable[[], int] = time.time_ns
    t_ref_host_ns: int = field(default_factory=time.time_ns)

    def __post_init__(self) -> None:
        if abs(self.drift_ppm) > 1000.0:
            raise ValueError(f"drift_ppm must be within ±1000 ppm, got {self.drift_ppm}")

    def host_to_sensor(self, t_host_ns: int) -> int:
        dt = t_host_ns - self.t_ref_host_ns
        return int(t_host_ns + self.offset_ns + round(self.drift_ppm * 1e-6 * dt))

    def sensor_to_host(self, t_sensor_ns: int) -> int:
        """Exact inverse of :meth:`host_to_sensor` (to the nanosecond)."""
        k = 1.0 + self.drift_ppm * 1e-6
        return round((t_sensor_ns - self.offset_ns + self.drift_ppm * 1e-6 * self.t_ref_host_ns) / k)

    def now_ns(self) -> int:
        return self.host_to_sensor(self.host_ns())
