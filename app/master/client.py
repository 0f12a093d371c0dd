"""HTTP client of one daemon's control API (async, httpx), with typed failures."""

from __future__ import annotations

from typing import Any

import httpx

from app.master.rig import DaemonEndpoint
from app.protocol import (
    API_PREFIX,
    PROTOCOL_HEADER,
    PROTOCOL_VERSION,
    CaptureList,
    CaptureStartRequest,
    CaptureStartResponse,
    CaptureStopRequest,
    CaptureStopResponse,
    ConfigureRequest,
    DaemonStatus,
    version_mismatch_message,
)


class DaemonCallError(Exception):
    """A call to a daemon failed; ``kind`` is ``unreachable``, ``timeout``, ``unauthorized``, ``incompatible``
    or ``refused`` (the daemon answered with an error; ``status`` holds the HTTP status)."""

    def __init__(self, sensor_id: str, kind: str, message: str, status: int = 0) -> None:
        super().__init__(f"{sensor_id}: {message}")
        self.sensor_id = sensor_id
        self.kind = kind
        self.status = status
        self.message = message


class DaemonClient:
    """Calls one daemon. ``timeout_s`` bounds every call (a daemon that never answers fails in that time)."""

    def __init__(self, endpoint: DaemonEndpoint, *, timeout_s: float = 3.0, version: int = PROTOCOL_VERSION) -> None:
        self.endpoint = endpoint
        self.version = version
        self._http = httpx.AsyncClient(
            base_url=endpoint.base_url + API_PREFIX,
            headers={"Authorization": f"Bearer {endpoint.token}", PROTOCOL_HEADER: str(version)},
            timeout=httpx.Timeout(timeout_s),
        )

    async def aclose(self) -> None:
        await self._http.aclose()

    @property
    def http(self) -> httpx.AsyncClient:
        return self._http

    def _error(self, r: httpx.Response) -> DaemonCallError:
        sid = self.endpoint.sensor_id
        try:
            detail = str(r.json().get("detail", r.text))
        except ValueError:
            detail = r.text[:200]
        if r.status_code == 401:
            return DaemonCallError(sid, "unauthorized", f"the daemon refused our token ({detail})", 401)
        if r.status_code == 409 and "protocol version mismatch" in detail:
            return DaemonCallError(sid, "incompatible", detail, 409)
        return DaemonCallError(sid, "refused", detail, r.status_code)

    async def request(self, method: str, path: str, json: Any = None, timeout_s: float | None = None) -> Any:
        sid = self.endpoint.sensor_id
        try:
            kw: dict[str, Any] = {} if timeout_s is None else {"timeout": httpx.Timeout(timeout_s)}
            r = await self._http.request(method, path, json=json, **kw)
        except httpx.TimeoutException:
            raise DaemonCallError(
                sid, "timeout", f"no answer from {self.endpoint.base_url} within the timeout"
            ) from None
        except httpx.TransportError as exc:
            raise DaemonCallError(sid, "unreachable", f"cannot reach {self.endpoint.base_url}: {exc}") from None
        if r.status_code >= 400:
            raise self._error(r)
        return r.json()

    async def status(self) -> DaemonStatus:
        st = DaemonStatus.model_validate(await self.request("GET", "/status"))
        if st.protocol_version != self.version:
            raise DaemonCallError(
                self.endpoint.sensor_id,
                "incompatible",
                version_mismatch_message(ours=self.version, theirs=st.protocol_version, peer="daemon"),
            )
        return st

    async def configure(self, req: ConfigureRequest) -> DaemonStatus:
        return DaemonStatus.model_validate(await self.request("POST", "/configure", req.model_dump(exclude_none=True)))

    async def start_capture(self, req: CaptureStartRequest) -> CaptureStartResponse:
        return CaptureStartResponse.model_validate(await self.request("POST", "/captures/start", req.model_dump()))

    async def stop_capture(self, req: CaptureStopRequest) -> CaptureStopResponse:
        return CaptureStopResponse.model_validate(
            await self.request("POST", "/captures/stop", req.model_dump(), timeout_s=60.0)
        )

    async def captures(self) -> CaptureList:
        return CaptureList.model_validate(await self.request("GET", "/captures"))
