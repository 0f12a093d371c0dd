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

    Every route but ``/api/v1/health``, the login page and its assets needs a login, the 3D viewer included (it
    listens on loopback only and is reached through the studio's authenticated ``/viewer/`` proxy). Binding
    beyond loopback is allowed; the launcher warns when that happens without ``cookie_secure`` (HTTPS in front).

    ``cookie_secure`` (``KINEMESH_COOKIE_SECURE``) marks the login cookie ``Secure``: the browser then sends it
    over HTTPS only. Turn it on whenever the console is reached through TLS (a reverse proxy in front).
    Logins: a user name may fail ``login_free_failures`` times (an address ``login_free_failures_per_address``
    times) within ``login_failure_window_s``; each further failure locks it out for ``login_lockout_s``,
    doubling up to ``login_lockout_max_s`` (429 with ``Retry-After``).
    """

    model_config = SettingsConfigDict(env_prefix="KINEMESH_", extra="forbid", frozen=True)

    data_dir: Path = Path("kinemesh-data")
    host: str = "127.0.0.1"
    port: int = Field(default=8600, ge=0, le=65535)
    viewer_port: int = Field(default=8610, ge=0, le=65535)
    rig: RigConfig | None = None
    session_ttl_s: float = Field(default=12 * 3600.0, gt=0)
    cookie_secure: bool = False
    login_free_failures: int = Field(default=5, ge=1)
    login_free_failures_per_address: int = Field(default=20, ge=1)
    login_lockout_s: float = Field(default=2.0, gt=0)
    login_lockout_max_s: float = Field(default=900.0, gt=0)
    login_failure_window_s: float = Field(default=900.0, gt=0)
    password_hash_workers: int = Field(default=2, ge=1, le=16)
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
