"""Studio settings (pydantic-settings: arguments, then ``KINEMESH_*`` environment variables, then defaults)."""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Any

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from app.master.rig import RigConfig


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class StudioSettings(BaseSettings):
    """Everything the studio server needs.

    Authentication is always on (there is no switch to turn it off), so binding beyond loopback is
    allowed; the launcher warns when that happens without ``cookie_secure`` (HTTPS in front).
    """

    model_config = SettingsConfigDict(env_prefix="KINEMESH_", extra="forbid", frozen=True)

    data_dir: Path = Path("kinemesh-data")
    host: str = "127.0.0.1"
    port: int = Field(default=8600, ge=0, le=65535)
    viewer_port: int = Field(default=8610, ge=0, le=65535)
    rig: RigConfig | None = None
    session_ttl_s: float = Field(default=12 * 3600.0, gt=0)
    cookie_secure: bool = False
    poll_interval_s: float = Field(default=1.0, gt=0)
    sync_interval_s: float = Field(default=0.05, gt=0)
    max_request_bytes: int = Field(default=1 << 20, gt=0)
    job_workers: int = Field(default=1, ge=1, le=16)
    # A transfer waits out a sensor or network outage this long without a byte before it gives up (then: retry it).
    transfer_retry_s: float = Field(default=600.0, gt=0)
    dask_scheduler: str | None = None  # run pipeline jobs on this Dask cluster instead of locally
    # The floor markers calibration looks for: a grid layout YAML or a bundled name (kinemesh_core.resources), or the
    # layout itself (MarkerGrid.to_dict(): what the launcher passes for a simulated scenario).
    grid: str = "default"
    marker_grid: dict[str, Any] | None = None

    @property
    def database_path(self) -> Path:
        return self.data_dir / "studio.sqlite3"

    @property
    def sessions_dir(self) -> Path:
        return self.data_dir / "sessions"
