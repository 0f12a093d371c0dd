"""The studio's FastAPI app: ``create_app(settings)``.

Routers per domain (``routes_auth``, ``routes_sensors``, ``routes_sessions``, ``routes_body``, ``routes_viewer``);
the SQLite store, the sensor manager (daemon links, clock sync), capture control and the job runner live on
``app.state``.
Errors reach the browser as ``{"detail": "<plain sentence>"}``; an unexpected exception is logged with
its traceback and answered with a 500 that says where to look, never the traceback itself.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.studio.jobs import JobRunner
from app.studio.previews import PreviewRelay
from app.studio.settings import StudioSettings
from app.studio.store import Store, StoreError

log = logging.getLogger(__name__)

# The console (index.html, app.js, style.css): package data of ``app``, so an installed studio serves it too.
STATIC_DIR = Path(__file__).resolve().parents[1] / "static"


def _validation_message(exc: RequestValidationError) -> str:
    parts = []
    for e in exc.errors()[:5]:
        loc = ".".join(str(x) for x in e.get("loc", ()) if x not in ("body", "query", "path"))
        parts.append(f"{loc}: {e.get('msg', 'invalid')}" if loc else str(e.get("msg", "invalid")))
    return "invalid request: " + "; ".join(parts)


def create_app(
    settings: StudioSettings,
    *,
    setup_token: str | None = None,
    preview_relay: bool = True,
    viewer: bool = False,
    live: bool | None = None,
) -> FastAPI:
    """Build the studio app. ``setup_token`` (printed by the launcher) lets the first admin be created;
    ``viewer`` starts the 3D viewer (viser, ``settings.viewer_port``) with the app's lifespan; ``live``
    (default: with the viewer) tracks each take from the depth previews (:mod:`app.studio.live`)."""
    from app.master.capture import CaptureController
    from app.master.rig import RigConfig
    from app.master.sensors import SensorManager
    from app.studio import routes_auth, routes_body, routes_sensors, routes_sessions, routes_viewer

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    settings.sessions_dir.mkdir(parents=True, exist_ok=True)
    store = Store(settings.database_path)
    interrupted = store.fail_interrupted_jobs()
    if interrupted:
        log.warning("%d job(s) were interrupted by the last shutdown and are marked failed", interrupted)
    rig = settings.rig or RigConfig.model_construct(sensors=())
    manager = SensorManager(rig, poll_interval_s=settings.poll_interval_s, sync_interval_s=settings.sync_interval_s)
    jobs = JobRunner(store, workers=settings.job_workers, scheduler=settings.dask_scheduler)

    previews = PreviewRelay(rig.sensors) if preview_relay else None

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await manager.start()
        if previews is not None:
            previews.start()
        if viewer:
            from app.studio.routes_viewer import depth_source_for, latest_calibration_for, preview_source_for
            from app.viewer import ViewerServer

            app.state.viewer = ViewerServer(
                settings.host,
                settings.viewer_port,
                preview_source=preview_source_for(previews),
                depth_source=depth_source_for(previews),
                calibration_source=latest_calibration_for(settings.sessions_dir),
            )
        if previews is not None and (viewer if live is None else live):
            from app.studio.live import LiveTracker, clock_for

            app.state.live = LiveTracker(
                previews,
                app.state.viewer,
                to_master=clock_for(manager),
                set_preview_settings=previews.set_settings,
                preview_settings=lambda: previews.settings,
            )
        try:
            yield
        finally:
            if app.state.live is not None:
                app.state.live.close()
                app.state.live = None
            if app.state.viewer is not None:
                app.state.viewer.close()
                app.state.viewer = None
            jobs.shutdown()
            if previews is not None:
                await previews.close()
            await manager.close()

    app = FastAPI(title="Kinemesh studio", version="1", lifespan=lifespan)
    app.state.settings = settings
    app.state.store = store
    app.state.sensor_manager = manager
    app.state.captures = CaptureController(manager)
    app.state.jobs = jobs
    app.state.previews = previews
    app.state.viewer = None  # the 3D viewer (app.viewer.ViewerServer) while the app runs with viewer=True
    app.state.live = None  # app.studio.live.LiveTracker while the app runs with live tracking
    app.state.setup_token = setup_token
    app.state.recording = {}  # session id -> capture name being recorded
    app.state.background = set()  # transfer tasks in flight
    # A daemon that ends a capture by itself (disk full, write error, its watchdog) ends the take everywhere.
    manager.on_capture_ended = lambda link, capture, reason: routes_sessions.capture_ended_by_sensor(
        app, link.sensor_id, capture, reason
    )

    @app.middleware("http")
    async def limit_body(request: Request, call_next: Any) -> Response:
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > settings.max_request_bytes):
            return JSONResponse({"detail": f"request too large (limit {settings.max_request_bytes} bytes)"}, 413)
        response: Response = await call_next(request)
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("X-Frame-Options", "SAMEORIGIN")
        response.headers.setdefault("Referrer-Policy", "no-referrer")
        return response

    @app.exception_handler(StoreError)
    async def store_error(_: Request, exc: StoreError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, 404 if str(exc).startswith("no ") else 409)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": _validation_message(exc)}, 422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error in %s %s", request.method, request.url.path)
        return JSONResponse(
            {"detail": "something went wrong inside the studio; the details are in the studio log"}, 500
        )

    app.include_router(routes_auth.router)
    app.include_router(routes_sensors.router)
    app.include_router(routes_sessions.router)
    app.include_router(routes_body.router)
    app.include_router(routes_viewer.router)

    # StaticFiles refuses a missing folder: an install without the console fails here, not as a blank page.
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html")

    return app
