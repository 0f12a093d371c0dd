"""Every use of viser's private API, in one module (``tests/app/viewer/test_viser_adapter.py`` checks each name).

viser's public handles cover the scene; three things need its internals:

- :func:`set_bones` moves a skinned mesh's bones with one vectorised change test and one message per changed
  bone, instead of the public setters' per-bone ``np.allclose`` (about half the server CPU per frame for 24
  bones). It falls back to the public setters when the internals differ, so a viser upgrade slows the viewer
  down rather than breaking it; the adapter test is what notices.
- :func:`refuse_share_links` unregisters the share-URL request handlers, so a crafted client cannot open viser's
  tunnel through an outside server (the public theme only hides the button).
- :func:`scene_node_names`, :func:`accepts_share_requests` and :func:`pending_broadcast_messages` read the
  server's state for tests and benchmarks.

The pin in ``pyproject.toml`` (``viser==1.1.*``) is :data:`PINNED_VISER`; the adapter test fails when the
installed viser is another series.
"""

from __future__ import annotations

import contextlib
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
