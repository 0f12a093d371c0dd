"""Daemon settings (from the command line), validated with clear errors and safe defaults."""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.protocol import SENSOR_ID_RE

BackendName = Literal["sim", "playback", "realsense", "k4a"]


class DaemonSettings(BaseModel):
    """One daemon. ``udp_port`` 0 means "same number as the HTTP port"."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sensor_id: str
    backend: BackendName = "sim"
    host: str = "127.0.0.1"
    port: int = Field(default=8700, ge=0, le=65535)
    udp_port: int = Field(default=0, ge=0, le=65535)
    token: str
    data_dir: Path
    min_free_bytes_start: int = Field(default=1 << 30, ge=0)
    min_free_bytes_run: int = Field(default=256 << 20, ge=0)
    master_timeout_s: float = Field(default=30.0, ge=0)  # end a capture without word from the master (0: never)
    header_timeout_s: float = Field(default=10.0, gt=0, le=600)  # a connection's request head must arrive by then
    max_client_connections: int = Field(default=16, ge=1, le=1024)  # untrusted connections per client address
    # sim backend
    sim_index: int = Field(default=0, ge=0)
    sim_count: int = Field(default=4, ge=1)
    scenario: Path | None = None
    fps: float = Field(default=30.0, gt=0, le=120)
    resolution_scale: float = Field(default=1.0, gt=0, le=1)
    clock_offset_s: float = 0.0
    clock_drift_ppm: float = Field(default=0.0, ge=-1000, le=1000)
    clock_ref_host_ns: int = 0  # host time where the offset is clock_offset_s (0: daemon start)
    frame_jitter_ms: float = Field(default=0.4, ge=0, le=10)
    sync_inbound_jitter_ms: float = Field(default=0.0, ge=0, le=100)
    sync_outbound_jitter_ms: float = Field(default=0.0, ge=0, le=100)
    epoch_host_ns: int = 0
    seed: int = 0
    # playback backend
    playback_session: Path | None = None
    playback_capture: str | None = None
    playback_sensor: str | None = None
    playback_loop: bool = True

    @model_validator(mode="after")
    def _check(self) -> DaemonSettings:
        if not SENSOR_ID_RE.match(self.sensor_id):
            raise ValueError(f"sensor id must match {SENSOR_ID_RE.pattern}, got {self.sensor_id!r}")
        if not self.token:
            raise ValueError("a daemon needs a token (--token or KINEMESH_DAEMON_TOKEN)")
        try:
            loopback = ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            loopback = self.host == "localhost"
        if not loopback and len(self.token) < 16:
            raise ValueError(
                f"a daemon listening on {self.host} (not loopback) needs a token of at least 16 characters"
            )
        if self.min_free_bytes_run > self.min_free_bytes_start:
            raise ValueError("min_free_bytes_run must not exceed min_free_bytes_start")
        if self.backend == "playback" and self.playback_session is None:
            raise ValueError("the playback backend needs --session SESSION_DIR")
        if self.sim_index >= self.sim_count:
            raise ValueError(f"--sim-index {self.sim_index} must be below --sim-count {self.sim_count}")
        return self
