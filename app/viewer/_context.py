"""What the viewer's parts share: the viser server, its lock, the settings, the panel and the counters."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

from app.viewer._panel import ViewerPanel
from app.viewer._settings import ViewerSettings


@dataclass
class ViewerStats:
    """Counters for tests and benchmarks."""

    frames_shown: int = 0
    live_pushed: int = 0
    live_sent: int = 0
    live_replaced: int = 0
    mesh_vertex_updates: int = 0
    live_send_s: float = 0.0
    """Wall time spent preparing and queueing live frames (server-side cost; divide by ``live_sent``)."""
    writes_refused: int = 0
    """Exports a read-only (viewer role) browser asked for and was refused."""


@dataclass
class SceneContext:
    """One per viewer; every part changes the scene under ``lock`` (the GUI callbacks run on viser's threads).

    ``clouds`` holds the ``/clouds/<sensor>`` point clouds: the review's raw frames, or the clouds a live frame
    brings, whichever made them last.
    """

    server: Any
    settings: ViewerSettings
    panel: ViewerPanel
    lock: threading.RLock = field(default_factory=threading.RLock)
    stop: threading.Event = field(default_factory=threading.Event)
    stats: ViewerStats = field(default_factory=ViewerStats)
    clouds: dict[str, Any] = field(default_factory=dict)
