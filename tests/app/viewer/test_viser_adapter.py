"""viser's private names the viewer relies on (``app/viewer/_viser_adapter.py``): each check names what changed.

A failure here after a viser upgrade means the adapter needs rewriting for the new internals (or the pin in
``pyproject.toml`` moved without it); the viewer itself would fall back to slower public setters or, for share
links, stop refusing a client's tunnel request.
"""

from __future__ import annotations

import inspect
import re
import socket
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from app.viewer._viser_adapter import (
    PINNED_VISER,
    accepts_share_requests,
    pending_broadcast_messages,
    refuse_share_links,
    scene_node_names,
    set_bones,
)
from tests._paths import ROOT

viser = pytest.importorskip("viser")

ADAPTER = "app/viewer/_viser_adapter.py"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def server() -> Iterator[Any]:
    s = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    yield s
    s.stop()


def test_installed_viser_is_the_pinned_series() -> None:
    pin = re.search(r'"viser==([0-9.]+)\.\*"', (ROOT / "pyproject.toml").read_text())
    assert pin is not None, "pyproject.toml no longer pins viser as viser==X.Y.*"
    assert pin.group(1) == PINNED_VISER, (
        f"pyproject pins viser {pin.group(1)}.*, {ADAPTER} was read from {PINNED_VISER}"
    )
    assert viser.__version__.startswith(PINNED_VISER + "."), (
        f"viser {viser.__version__} is installed, {ADAPTER} was written against {PINNED_VISER}.*: re-check its internals"
    )


def test_private_messages_exist_with_the_fields_the_adapter_sends() -> None:
    from viser import _messages

    want = {
        "SetBoneOrientationMessage": ["name", "bone_index", "wxyz"],
        "SetBonePositionMessage": ["name", "bone_index", "position"],
        "ShareUrlRequest": None,
        "ShareUrlDisconnect": None,
    }
    for name, fields in want.items():
        cls = getattr(_messages, name, None)
        assert cls is not None, f"viser._messages.{name} is gone (used by {ADAPTER})"
        if fields is not None:
            got = list(inspect.signature(cls).parameters)
            assert got == fields, f"viser._messages.{name}{tuple(got)}: {ADAPTER} constructs it as {tuple(fields)}"


def test_websocket_server_internals(server: Any) -> None:
    ws = getattr(server, "_websock_server", None)
    assert ws is not None, f"ViserServer._websock_server is gone (used by {ADAPTER})"
    assert isinstance(getattr(ws, "_incoming_handlers", None), dict), "_websock_server._incoming_handlers is not a dict"
    params = list(inspect.signature(ws.unregister_handler).parameters)
    assert params[:1] == ["message_cls"], f"_websock_server.unregister_handler{tuple(params)} takes no message_cls"
    buf = getattr(ws, "_broadcast_buffer", None)
    assert isinstance(getattr(buf, "message_from_id", None), dict), "_broadcast_buffer.message_from_id is gone"
    assert isinstance(getattr(server.scene, "_handle_from_node_name", None), dict), (
        "SceneApi._handle_from_node_name is gone (scene_node_names)"
    )


def test_share_requests_are_refused(server: Any) -> None:
    assert accepts_share_requests(server), "a fresh viser server answers share requests (else this test proves nothing)"
    refuse_share_links(server)
    assert not accepts_share_requests(server), "refuse_share_links left the share-URL handler registered"


def test_set_bones_takes_the_fast_path_and_matches_the_public_setters(server: Any) -> None:
    from viser import _messages

    J = 3
    mesh = server.scene.add_mesh_skinned(
        "/adapter/mesh",
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32),
        np.array([[0, 1, 2]], dtype=np.uint32),
        bone_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (J, 1)),
        bone_positions=np.zeros((J, 3)),
        skin_weights=np.eye(J, dtype=np.float32),
    )
    impl = mesh._impl
    assert hasattr(impl, "api") and hasattr(impl.api, "_queue_scene_message"), (
        "MeshSkinnedHandle._impl.api._queue_scene_message is gone"
    )
    for b in mesh.bones:
        assert isinstance(getattr(b._impl, "wxyz", None), np.ndarray), "bone._impl.wxyz is no longer an array"
        assert isinstance(getattr(b._impl, "position", None), np.ndarray), "bone._impl.position is no longer an array"
    sent: list[Any] = []
    queue = impl.api._queue_scene_message
    impl.api._queue_scene_message = lambda m: (sent.append(m), queue(m))
    try:
        wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (J, 1))
        wxyz[1] = [np.cos(0.3), np.sin(0.3), 0.0, 0.0]
        pos = np.zeros((J, 3))
        pos[2] = [0.1, 0.2, 0.3]
        assert set_bones(mesh, wxyz, pos), f"set_bones fell back to the public setters: {ADAPTER} needs updating"
    finally:
        impl.api._queue_scene_message = queue
    assert [type(m) for m in sent] == [_messages.SetBoneOrientationMessage, _messages.SetBonePositionMessage], (
        f"only the two changed bones are sent, got {sent}"
    )
    assert (sent[0].bone_index, sent[1].bone_index) == (1, 2)
    assert np.allclose(mesh.bones[1].wxyz, wxyz[1]) and np.allclose(mesh.bones[2].position, pos[2]), (
        "the public getters read what set_bones wrote"
    )
    assert "/adapter/mesh" in scene_node_names(server)
    assert pending_broadcast_messages(server) > 0


def test_guard_handshakes_refuses_http_and_websockets_and_client_headers_are_read() -> None:
    import asyncio

    import httpx
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus
    from websockets.typing import Subprotocol

    from app.viewer._viser_adapter import client_request_headers, guard_handshakes

    s = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        guard_handshakes(s, lambda h: h.get("X-Key") == "k", "go away")
        url = f"http://127.0.0.1:{s.get_port()}/"
        r = httpx.get(url, timeout=5)
        assert r.status_code == 401 and "go away" in r.text, f"unguarded page: {r.status_code}"
        assert httpx.get(url, headers={"X-Key": "k"}, timeout=5).status_code == 200, "the guard let nothing through"
        sub = [Subprotocol(f"viser-v{viser.__version__}")]

        async def refused() -> int:
            try:
                async with connect(url.replace("http:", "ws:"), subprotocols=sub, open_timeout=5):
                    return 0
            except InvalidStatus as exc:
                return int(exc.response.status_code)

        assert asyncio.run(refused()) == 401, "the websocket opened without the header"

        async def headers_seen() -> str | None:
            async with connect(
                url.replace("http:", "ws:"), subprotocols=sub, additional_headers={"X-Key": "k", "X-Role": "viewer"}
            ) as ws:
                await ws.recv()
                (cid,) = s._websock_server._live_connections.keys()
                h = client_request_headers(s, cid)
                return None if h is None else h.get("x-role")

        assert asyncio.run(headers_seen()) == "viewer", "client_request_headers did not return the handshake's"
        assert client_request_headers(s, 10**6) is None
    finally:
        s.stop()
