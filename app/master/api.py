"""The master's minimal HTTP API (DESIGN section 6): ``GET /api/v1/health`` and ``GET /api/v1/sensors``.

``create_router(manager)`` is what the studio app mounts and extends; ``create_app(settings)`` builds a
standalone app whose lifespan starts and stops the :class:`SensorManager`.
"""

from __future__ import annotations

import hmac
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException
from pydantic import BaseModel, ConfigDict

from app.master.rig import RigConfig, load_rig
from app.master.sensors import SensorManager
from app.protocol import API_PREFIX, PROTOCOL_VERSION


class MasterSettings(BaseModel):
    """The standalone master app: the rig (inline or a YAML path) and the token browsers/tools must send."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rig: RigConfig | None = None
    rig_file: Path | None = None
    token: str
    poll_interval_s: float = 1.0
    sync_interval_s: float = 0.05

    def load_rig(self) -> RigConfig:
        if self.rig is not None:
            return self.rig
        if self.rig_file is None:
            raise ValueError("MasterSettings needs rig or rig_file")
        return load_rig(self.rig_file)


def create_router(manager: SensorManager, *, token: str) -> APIRouter:
    """``/api/v1/health`` (no token) and ``/api/v1/sensors`` (``Authorization: Bearer <token>``)."""
    if not token:
        raise ValueError("the master API needs a non-empty token")

    def authorized(authorization: Annotated[str | None, Header()] = None) -> None:
        if authorization is None or not hmac.compare_digest(authorization.encode(), f"Bearer {token}".encode()):
            raise HTTPException(401, "missing or wrong token: send 'Authorization: Bearer <studio token>'")

    r = APIRouter(prefix=API_PREFIX)

    @r.get("/health")
    async def health() -> dict[str, Any]:
        states = [link.state for link in manager.links.values()]
        return {
            "ok": True,
            "protocol_version": PROTOCOL_VERSION,
            "sensors_total": len(states),
            "sensors_online": sum(s in ("online", "recording") for s in states),
        }

    @r.get("/sensors", dependencies=[Depends(authorized)])
    async def sensors() -> dict[str, Any]:
        return {"sensors": manager.sensors()}

    return r


def create_app(settings: MasterSettings) -> FastAPI:
    manager = SensorManager(
        settings.load_rig(), poll_interval_s=settings.poll_interval_s, sync_interval_s=settings.sync_interval_s
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await manager.start()
        try:
            yield
        finally:
            await manager.close()

    app = FastAPI(title="kinemesh master", lifespan=lifespan)
    app.state.sensor_manager = manager
    app.include_router(create_router(manager, token=settings.token))
    return app
