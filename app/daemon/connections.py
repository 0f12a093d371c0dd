"""Keep the daemon's HTTP server answering the master while strangers hold connections open.

uvicorn on its own either lets idle connections pile up (no deadline for a request's headers: a client that
connects and sends nothing, or sends its headers a byte at a time, holds a connection forever) or, with
``limit_concurrency``, answers 503 to *everyone* once the cap is reached, the master included. Here instead:

- a connection must deliver a complete request head within ``header_timeout_s`` of connecting (and of each new
  request on a kept-alive connection), else it is closed (idle and slow-header clients);
- connections that have not yet carried a request with the daemon's token are *untrusted*; at most
  ``max_untrusted_per_client`` of them per client address and ``max_untrusted`` in all. When a new connection
  would pass either cap, the **oldest** untrusted connection is closed to make room, never the new one: the
  master's fresh connection sends its request at once, so a flood cannot keep it out;
- a connection that carried an authorized request is *trusted* and never counted or evicted (the master's
  kept-alive connection is its reserved slot); it still closes after ``timeout_keep_alive`` of idleness.

:class:`ConnectionGuard` holds the bookkeeping; :func:`guarded_h11_protocol` is the uvicorn protocol class that
reports to it, :class:`GuardMiddleware` the ASGI middleware that tells it which connections carry the token.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
from collections.abc import Awaitable, Callable, MutableMapping
from dataclasses import dataclass
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger(__name__)

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


@dataclass(frozen=True)
class ConnectionLimits:
    """Deadlines and caps of :class:`ConnectionGuard` (seconds, connection counts)."""

    header_timeout_s: float = 10.0
    max_untrusted_per_client: int = 16
    max_untrusted: int = 128

    def __post_init__(self) -> None:
        if self.header_timeout_s <= 0 or self.max_untrusted_per_client < 1 or self.max_untrusted < 1:
            raise ValueError(f"connection limits must be positive, got {self}")


class _Conn:
    """One TCP connection as the guard sees it."""

    __slots__ = ("client", "in_app", "timer", "transport", "trusted")

    def __init__(self, transport: asyncio.Transport, client: tuple[str, int] | None) -> None:
        self.transport = transport
        self.client = client
        self.trusted = False
        self.in_app = 0
        self.timer: asyncio.TimerHandle | None = None


class ConnectionGuard:
    """Per-connection deadlines and untrusted-connection caps; all methods run on the server's event loop."""

    def __init__(self, token: str, limits: ConnectionLimits | None = None) -> None:
        self.limits = limits or ConnectionLimits()
        self._expected = f"Bearer {token}".encode()
        self._conns: dict[tuple[str, int], _Conn] = {}  # by client (host, port): unique per open connection
        self._order: list[_Conn] = []  # untrusted, oldest first
        self.closed_slow = 0  # connections closed for not sending a request head in time
        self.evicted = 0  # untrusted connections closed to make room

    # -- from the protocol ---------------------------------------------------------------------------------------
    def opened(self, transport: asyncio.Transport, client: tuple[str, int] | None) -> _Conn:
        self._prune()
        conn = _Conn(transport, client)
        if client is not None:
            self._conns[client] = conn
        host = client[0] if client else ""
        same = [c for c in self._order if (c.client[0] if c.client else "") == host]
        while same and len(same) >= self.limits.max_untrusted_per_client:
            self._evict(same.pop(0))
        while self._order and len(self._order) >= self.limits.max_untrusted:
            self._evict(self._order[0])
        self._order.append(conn)
        self._arm(conn)
        return conn

    def data(self, conn: _Conn) -> None:
        """Bytes arrived: a new request on an idle kept-alive connection starts its header deadline."""
        if conn.in_app == 0 and conn.timer is None:
            self._arm(conn)

    def lost(self, conn: _Conn) -> None:
        self._disarm(conn)
        if conn.client is not None and self._conns.get(conn.client) is conn:
            del self._conns[conn.client]
        if conn in self._order:
            self._order.remove(conn)

    # -- from the app --------------------------------------------------------------------------------------------
    def request_began(self, client: tuple[str, int] | None, authorization: bytes | None) -> _Conn | None:
        conn = self._conns.get(client) if client is not None else None
        if conn is None:
            return None
        self._disarm(conn)
        conn.in_app += 1
        if not conn.trusted and authorization is not None and hmac.compare_digest(authorization, self._expected):
            conn.trusted = True
            if conn in self._order:
                self._order.remove(conn)
        return conn

    def request_ended(self, conn: _Conn) -> None:
        conn.in_app = max(0, conn.in_app - 1)

    # -- internals -----------------------------------------------------------------------------------------------
    def _arm(self, conn: _Conn) -> None:
        self._disarm(conn)
        loop = asyncio.get_running_loop()
        conn.timer = loop.call_later(self.limits.header_timeout_s, self._too_slow, conn)

    @staticmethod
    def _disarm(conn: _Conn) -> None:
        if conn.timer is not None:
            conn.timer.cancel()
            conn.timer = None

    def _too_slow(self, conn: _Conn) -> None:
        conn.timer = None
        if conn.in_app == 0 and not conn.transport.is_closing():
            self.closed_slow += 1
            log.debug("closed %s: no request head within %.1f s", conn.client, self.limits.header_timeout_s)
            conn.transport.close()

    def _evict(self, conn: _Conn) -> None:
        if conn in self._order:
            self._order.remove(conn)
        self._disarm(conn)
        if not conn.transport.is_closing():
            self.evicted += 1
            log.debug("closed untrusted connection %s to make room", conn.client)
            conn.transport.close()

    def _prune(self) -> None:
        # A connection upgraded to a WebSocket ends in another protocol object: drop it when its socket closes.
        for conn in [c for c in self._conns.values() if c.transport.is_closing()]:
            self.lost(conn)


def guarded_h11_protocol(guard: ConnectionGuard) -> type[H11Protocol]:
    """uvicorn's h11 protocol, reporting each connection's life to ``guard`` (pass as ``uvicorn.Config(http=)``)."""

    class GuardedH11Protocol(H11Protocol):
        _guard_conn: _Conn | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._guard_conn = guard.opened(transport, self.client)

        def data_received(self, data: bytes) -> None:
            if self._guard_conn is not None:
                guard.data(self._guard_conn)
            super().data_received(data)

        def connection_lost(self, exc: Exception | None) -> None:
            if self._guard_conn is not None:
                guard.lost(self._guard_conn)
            super().connection_lost(exc)

    return GuardedH11Protocol


class GuardMiddleware:
    """ASGI middleware: tells the guard a request head arrived (and whether it carried the token) and when the
    request ended. Authentication itself stays in the routes."""

    def __init__(self, app: ASGIApp, guard: ConnectionGuard) -> None:
        self.app = app
        self.guard = guard

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        auth = next((v for k, v in scope.get("headers", []) if k == b"authorization"), None)
        client = scope.get("client")
        conn = self.guard.request_began(tuple(client) if client else None, auth)
        try:
            await self.app(scope, receive, send)
        finally:
            if conn is not None:
                self.guard.request_ended(conn)
