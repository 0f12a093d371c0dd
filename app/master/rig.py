"""The rig configuration: which daemons the master drives (YAML, validated at the app edge)."""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from app.protocol import SENSOR_ID_RE


class DaemonEndpoint(BaseModel):
    """One daemon: where it listens and its token. ``udp_port`` 0 = the HTTP port number."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sensor_id: str
    host: str = "127.0.0.1"
    port: int = Field(ge=1, le=65535)
    udp_port: int = Field(default=0, ge=0, le=65535)
    token: str = Field(min_length=1)

    @model_validator(mode="after")
    def _check(self) -> DaemonEndpoint:
        if not SENSOR_ID_RE.match(self.sensor_id):
            raise ValueError(f"sensor id must match {SENSOR_ID_RE.pattern}, got {self.sensor_id!r}")
        return self

    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def sync_port(self) -> int:
        return self.udp_port or self.port


class RigConfig(BaseModel):
    """``sensors:`` list of :class:`DaemonEndpoint` (unique ids)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sensors: tuple[DaemonEndpoint, ...]

    @model_validator(mode="after")
    def _unique(self) -> RigConfig:
        ids = [s.sensor_id for s in self.sensors]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"duplicate sensor ids in the rig: {dup}")
        if not ids:
            raise ValueError("the rig needs at least one sensor")
        return self


def load_rig(path: Path) -> RigConfig:
    """Read a rig YAML file; ``ValueError`` with every problem in one message."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"cannot read the rig config {path}: {exc}") from None
    try:
        return RigConfig.model_validate(data)
    except ValidationError as exc:
        msgs = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ValueError(f"rig config {path}: {msgs}") from None
