"""Every use of viser's private API, in one module (``tests/app/viewer/test_viser_adapter.py`` checks each name).

viser's public handles cover the scene; three things need its internals:

- :func:`set_bones` moves a skinned mesh's bones with one vectorised change test and one message per changed
  bone, instead of the public setters' per-bone ``np.allclose`` (about half the server CPU per frame for 24
  bones). It falls back to the public setters when the internals differ, so a viser upgrade slows the viewer
  down rather than breaking it; the adapter test is what notices.
- :func:`refuse_share_links` unregisters the share-URL request handlers, so a crafted client cannot open viser's
  tunnel through an outside server (the public theme only hides the button).
- :func:`guard_handshakes` puts a check in front of viser's HTTP and websocket handshakes (the studio lets
  only its own authenticated proxy through); :func:`client_request_headers` reads the headers a client's
  websocket opened with (the proxy names the logged-in user's role there).
- :func:`scene_node_names`, :func:`accepts_share_requests` and :func:`pending_broadcast_messages` read the
  server's state for tests and benchmarks.

The pin in ``pyproject.toml`` (``viser==1.1.*``) is :data:`PINNED_VISER`; the adapter test fails when the
installed viser is another series.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from kinemesh_core.typed import Array

#: The viser series these internals were read from (``pyproject.toml`` pins the same).
PINNED_VISER = "1.1"


def set_bones(mesh: Any, wxyz: Array, positions: Array) -> bool:
    """Set every bone of a ``MeshSkinnedHandle`` to ``wxyz`` (J, 4) and ``positions`` (J, 3).

    Sends the same messages and leaves the same server-side state as ``bone.wxyz = …; bone.position = …`` for
    each bone. Returns True on the fast path, False when viser's internals differ and the public setters ran.
    """
    bones = mesh.bones
    try:
        from viser import _messages

        queue = mesh._impl.api._queue_scene_message
        orientation_msg = _messages.SetBoneOrientationMessage
        position_msg = _messages.SetBonePositionMessage
        cur_q = np.stack([b._impl.wxyz for b in bones])
        cur_p = np.stack([b._impl.position for b in bones])
    except (AttributeError, ImportError):
        for i, bone in enumerate(bones):
            bone.wxyz = wxyz[i]
            bone.position = positions[i]
        return False
    name = mesh.name
    dq = ~np.isclose(wxyz, cur_q).all(axis=1)
    dp = ~np.isclose(positions, cur_p).all(axis=1)
    for iq in np.flatnonzero(dq).tolist():
        w, x, y, z = (float(v) for v in wxyz[iq])
        q = (w, x, y, z)
        bones[iq]._impl.wxyz[:] = q
        queue(orientation_msg(name, iq, q))
    for ip in np.flatnonzero(dp).tolist():
        px, py, pz = (float(v) for v in positions[ip])
        t = (px, py, pz)
        bones[ip]._impl.position[:] = t
        queue(position_msg(name, ip, t))
    return True


def refuse_share_links(server: Any) -> None:
    """Hide viser's share button and drop its share-URL request handlers (no tunnel to an outside server)."""
    server.gui.configure_theme(show_share_button=False)
    from viser import _messages

    for msg in (_messages.ShareUrlRequest, _messages.ShareUrlDisconnect):
        with contextlib.suppress(AssertionError, KeyError, AttributeError):
            server._websock_server.unregister_handler(msg)


def accepts_share_requests(server: Any) -> bool:
    """Whether a client's share-URL request would still reach a handler."""
    from viser import _messages

    return _messages.ShareUrlRequest in server._websock_server._incoming_handlers


def scene_node_names(server: Any) -> list[str]:
    """Names of the scene nodes the server holds (what a newly connected browser receives)."""
    return sorted(server.scene._handle_from_node_name.keys())


def pending_broadcast_messages(server: Any) -> int:
    """Messages held in the broadcast buffer (pending updates replace older ones with the same key)."""
    return len(server._websock_server._broadcast_buffer.message_from_id)


def _on_server_loop(server: Any, fn: Callable[[], Any], timeout_s: float = 5.0) -> Any:
    """Run ``fn()`` on viser's event-loop thread and return its result."""
    loop = server._websock_server._background_event_loop

    async def call() -> Any:
        return fn()

    return asyncio.run_coroutine_threadsafe(call(), loop).result(timeout=timeout_s)


def _websockets_server(server: Any) -> Any:
    """The ``websockets`` server object viser listens with (a local of its serving coroutine), or None."""
    loop = server._websock_server._background_event_loop
    for task in asyncio.all_tasks(loop):
        frame = getattr(task.get_coro(), "cr_frame", None)
        found = frame.f_locals.get("serve_future") if frame is not None else None
        if found is not None and hasattr(found, "process_request"):
            return found
    return None


def guard_handshakes(server: Any, allow: Callable[[Mapping[str, str]], bool], refusal: str) -> None:
    """Answer 401 ``refusal`` to every HTTP request and websocket upgrade whose headers ``allow`` refuses.

    viser serves its page and its websocket on one port through ``websockets``' ``process_request`` hook; this
    wraps that hook. Raises ``RuntimeError`` when viser's internals differ (fail closed: a viewer that should
    be guarded never runs unguarded).
    """

    def install() -> bool:
        ws_server = _websockets_server(server)
        if ws_server is None:
            return False
        original = ws_server.process_request

        def guarded(connection: Any, request: Any) -> Any:
            if not allow(request.headers):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, refusal + "\n")
            return original(connection, request) if original is not None else None

        ws_server.process_request = guarded
        return True

    try:
        ok = _on_server_loop(server, install)
    except (AttributeError, TypeError) as exc:
        raise RuntimeError(f"cannot guard the viser server (its internals changed: {exc})") from None
    if not ok:
        raise RuntimeError("cannot guard the viser server: its websockets server was not found")


def client_request_headers(server: Any, client_id: int) -> Mapping[str, str] | None:
    """The HTTP headers client ``client_id``'s websocket opened with (None: no such live client)."""
    try:
        connection = server._websock_server._live_connections.get(client_id)
        return None if connection is None else connection.request.headers
    except AttributeError:
        return None
