"""The studio's FastAPI app: ``create_app(settings)``.

Routers per domain (``routes_auth``, ``routes_sensors``, ``routes_sessions``, ``routes_body``, ``routes_viewer``
and its ``/viewer/`` proxy); the SQLite store, the sensor manager (daemon links, clock sync), capture control, the
job runner, the password hasher and the login throttles live on ``app.state``. Two pure ASGI middlewares wrap
every route: :class:`BodyLimit` (outermost) and :class:`SecurityHeaders`.
Errors reach the browser as ``{"detail": "<plain sentence>"}``; an unexpected exception is logged with
its traceback and answered with a 500 that says where to look, never the traceback itself.
"""

from __future__ import annotations

import json
import logging
import secrets
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import httpx
from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.studio.auth import LoginThrottle, PasswordHasher
from app.studio.deps import ViewerDep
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


class RequestTooLarge(HTTPException):
    """The body went past the limit while it was being received (an HTTP 413 wherever it surfaces)."""

    def __init__(self, max_bytes: int) -> None:
        super().__init__(413, f"request too large (limit {max_bytes} bytes)")


class BodyLimit:
    """ASGI middleware: HTTP request bodies of at most ``max_bytes``, with or without a ``Content-Length``.

    A declared length over the limit is answered 413 before anything is read. A streamed (chunked) body is
    counted as its chunks arrive and cut off with 413 at the first byte past the limit, so no more than
    ``max_bytes`` of it is ever held, whatever the client sends.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or ())
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            await self._refuse(send)
            return
        received = 0
        response_started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise RequestTooLarge(self.max_bytes)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal response_started
            if message["type"] == "http.response.start":
                response_started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except RequestTooLarge:
            if not response_started:
                await self._refuse(send)

    async def _refuse(self, send: Send) -> None:
        body = json.dumps({"detail": f"request too large (limit {self.max_bytes} bytes)"}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                # The rest of the body is never read: close the connection rather than drain it.
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


_SECURITY_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"SAMEORIGIN"),
    (b"referrer-policy", b"no-referrer"),
)


class SecurityHeaders:
    """ASGI middleware: the browser-hardening headers on every HTTP response (unless the response set them)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", ()))
                present = {k.lower() for k, _ in headers}
                headers += [(k, v) for k, v in _SECURITY_HEADERS if k not in present]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)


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
        app.state.viewer_http = httpx.AsyncClient(timeout=30.0, trust_env=False)
        await manager.start()
        if previews is not None:
            previews.start()
        if viewer:
            from app.studio.routes_viewer import depth_source_for, latest_calibration_for, preview_source_for
            from app.viewer import ViewerServer

            # Loopback only, whatever the studio's host: browsers reach it through the authenticated /viewer/
            # proxy on the studio's port, which alone holds the key viser checks.
            app.state.viewer = ViewerServer(
                "127.0.0.1",
                settings.viewer_port,
                proxy_key=secrets.token_urlsafe(32),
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
            await app.state.viewer_http.aclose()
            jobs.shutdown()
            app.state.password_hasher.close()
            if previews is not None:
                await previews.close()
            await manager.close()

    # No /docs or /redoc (they load scripts from an outside CDN); the OpenAPI schema needs a login like the rest.
    app = FastAPI(
        title="Kinemesh studio", version="1", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None
    )
    app.state.settings = settings
    app.state.store = store
    app.state.sensor_manager = manager
    app.state.captures = CaptureController(manager)
    app.state.jobs = jobs
    app.state.previews = previews
    app.state.viewer_http = None  # httpx.AsyncClient of the /viewer/ proxy while the app runs
    app.state.viewer = None  # the 3D viewer (app.viewer.ViewerServer) while the app runs with viewer=True
    app.state.live = None  # app.studio.live.LiveTracker while the app runs with live tracking
    app.state.setup_token = setup_token
    app.state.password_hasher = PasswordHasher(settings.password_hash_workers)
    lockout = (settings.login_lockout_s, settings.login_lockout_max_s, settings.login_failure_window_s)
    app.state.login_throttle_users = LoginThrottle(
        free=settings.login_free_failures, base_s=lockout[0], max_s=lockout[1], window_s=lockout[2]
    )
    app.state.login_throttle_addresses = LoginThrottle(
        free=settings.login_free_failures_per_address, base_s=lockout[0], max_s=lockout[1], window_s=lockout[2]
    )
    app.state.recording = {}  # session id -> capture name being recorded
    app.state.background = set()  # transfer tasks in flight
    # A daemon that ends a capture by itself (disk full, write error, its watchdog) ends the take everywhere.
    manager.on_capture_ended = lambda link, capture, reason: routes_sessions.capture_ended_by_sensor(
        app, link.sensor_id, capture, reason
    )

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

    app.add_middleware(SecurityHeaders)
    # Outermost: refuses an oversized body before any route (or the other middleware) reads it.
    app.add_middleware(BodyLimit, max_bytes=settings.max_request_bytes)

    app.include_router(routes_auth.router)
    app.include_router(routes_sensors.router)
    app.include_router(routes_sessions.router)
    app.include_router(routes_body.router)
    app.include_router(routes_viewer.router)
    app.include_router(routes_viewer.proxy)

    @app.get("/api/v1/openapi.json", include_in_schema=False)
    async def openapi(user: ViewerDep) -> JSONResponse:
        return JSONResponse(app.openapi())

    # StaticFiles refuses a missing folder: an install without the console fails here, not as a blank page.
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html")

    return app
