"""The master's sensor manager: one link per daemon, health polling, reconnect with backoff, clock sync.

Per-daemon state machine (``SensorLink.state``)::

    connecting ──status ok──► online ◄──► recording
        ▲                       │
        └──backoff── offline ◄──┘ (unreachable / timeout)
    unauthorized   (wrong token: polled slowly, never used for captures until fixed)
    incompatible   (protocol version mismatch, by HTTP or UDP: idem)

A failed poll moves the link to ``offline`` and the next poll waits ``backoff_s`` (doubling to ``max_backoff_s``,
with jitter). A daemon whose uptime went backwards restarted: its clock estimate is reset.

A daemon can end a capture by itself (disk full, a write error, no word from the master for its watchdog's time).
``SensorLink.capture`` names the capture the master has it recording (set once a start succeeded, cleared before a
stop is sent); a poll sent after that start that finds no such capture and an ``alert`` in the status calls
``SensorManager.on_capture_ended(link, capture, alert)``, so the master can end the take everywhere and say why.
A daemon that restarted lost its capture to the crash, says nothing in ``alert`` and is left alone: the take goes
on with the others.
"""

from __future__ import annotations

import asyncio
import logging
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from app.master.client import DaemonCallError, DaemonClient
from app.master.clock_sync import ClockSyncEstimator, SyncClient
from app.master.rig import DaemonEndpoint, RigConfig
from app.protocol import PROTOCOL_VERSION, DaemonStatus

log = logging.getLogger(__name__)

#: ``on_capture_ended(link, capture, reason)``: the daemon ended ``capture`` by itself, ``reason`` its sentence.
CaptureEndedHook = Callable[["SensorLink", str, str], None]

LINK_STATES = ("connecting", "online", "recording", "offline", "unauthorized", "incompatible")


@dataclass
class SensorLink:
    """Everything the master knows about one daemon."""

    endpoint: DaemonEndpoint
    client: DaemonClient
    estimator: ClockSyncEstimator
    sync: SyncClient | None = None
    state: str = "connecting"
    message: str = ""
    status: DaemonStatus | None = None
    last_ok_mono: float = 0.0
    failures: int = 0
    backoff_s: float = 0.0
    capture: str | None = None  # the capture the master started here and has not stopped yet
    capture_since_mono: float = 0.0  # when that start had been answered
    transitions: list[tuple[float, str]] = field(default_factory=list)

    @property
    def sensor_id(self) -> str:
        return self.endpoint.sensor_id

    def set_state(self, state: str, message: str = "") -> None:
        if state != self.state:
            log.info("sensor %s: %s → %s %s", self.sensor_id, self.state, state, message)
            self.transitions.append((time.monotonic(), state))
            del self.transitions[:-50]
        self.state = state
        self.message = message

    def mark_incompatible(self, message: str) -> None:
        self.set_state("incompatible", message)

    def health(self) -> dict[str, Any]:
        """The sensor-list entry of ``GET /api/v1/sensors``."""
        st = self.status
        est = self.estimator.estimate()
        return {
            "sensor_id": self.sensor_id,
            "url": self.endpoint.base_url,
            "state": self.state,
            "message": self.message,
            "last_seen_s": round(time.monotonic() - self.last_ok_mono, 3) if self.last_ok_mono else None,
            "daemon": None
            if st is None
            else {
                "backend": st.backend,
                "state": st.state.value,
                "fps": st.fps,
                "frames_dropped": st.frames_dropped,
                "disk_free_bytes": st.disk_free_bytes,
                "protocol_version": st.protocol_version,
                "capture": None if st.capture is None else st.capture.model_dump(),
                "last_stop_reason": st.last_stop_reason,
                "error": st.error,
                "alert": st.alert,
                "sync_refused": {"forged": st.sync_forged, "replayed": st.sync_replayed},
            },
            "clock": est.to_dict(),
            # Clock-sync datagrams this master refused from the daemon's side (never applied to the estimate).
            "sync_refused": None if self.sync is None else self.sync.refused(),
        }


async def cancel_all(tasks: list[asyncio.Task[None]]) -> None:
    """Cancel background tasks, wait until each has finished (whatever it raised) and empty the list."""
    for t in tasks:
        t.cancel()
    for t in tasks:
        try:
            await t
        except (asyncio.CancelledError, Exception):
            pass
    tasks.clear()


class SensorManager:
    """Links to every daemon of a rig. Use as ``async with SensorManager(rig) as m: ...``."""

    def __init__(
        self,
        rig: RigConfig,
        *,
        poll_interval_s: float = 1.0,
        request_timeout_s: float = 3.0,
        max_backoff_s: float = 8.0,
        sync_interval_s: float = 0.05,
        clock_sync: bool = True,
        version: int = PROTOCOL_VERSION,
    ) -> None:
        self.rig = rig
        self.poll_interval_s = poll_interval_s
        self.max_backoff_s = max_backoff_s
        self.version = version
        self.links: dict[str, SensorLink] = {}
        for ep in rig.sensors:
            est = ClockSyncEstimator()
            link = SensorLink(ep, DaemonClient(ep, timeout_s=request_timeout_s, version=version), est)
            if clock_sync:
                link.sync = SyncClient(
                    ep.host,
                    ep.sync_port,
                    est,
                    token=ep.token,
                    interval_s=sync_interval_s,
                    on_incompatible=link.mark_incompatible,
                    version=version,
                )
            self.links[ep.sensor_id] = link
        self.on_capture_ended: CaptureEndedHook | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._rng = random.Random(0)

    async def __aenter__(self) -> SensorManager:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def start(self) -> None:
        for link in self.links.values():
            if link.sync is not None:
                link.sync.start()
            self._tasks.append(asyncio.create_task(self._poll_forever(link), name=f"poll-{link.sensor_id}"))

    async def close(self) -> None:
        await cancel_all(self._tasks)
        for link in self.links.values():
            if link.sync is not None:
                await asyncio.to_thread(link.sync.stop)
            await link.client.aclose()

    async def poll_once(self, link: SensorLink) -> None:
        """One health poll of ``link`` (state transitions included)."""
        if link.sync is not None and link.sync.incompatible:
            link.set_state("incompatible", link.sync.incompatible)
            return
        sent_mono = time.monotonic()
        try:
            st = await link.client.status()
        except DaemonCallError as exc:
            link.failures += 1
            if exc.kind in ("unauthorized", "incompatible"):
                link.set_state(exc.kind, exc.message)
            else:
                link.set_state("offline", exc.message)
            link.backoff_s = min(self.max_backoff_s, 0.5 * 2 ** min(link.failures - 1, 10))
            return
        except ValueError as exc:  # the answer is not a DaemonStatus: another program on that port?
            link.failures += 1
            link.set_state("incompatible", f"the answer is not a kinemesh daemon status: {exc}"[:300])
            link.backoff_s = self.max_backoff_s
            return
        prev = link.status
        restarted = prev is not None and st.uptime_s + 0.5 < prev.uptime_s
        if prev is not None and restarted:
            log.warning("sensor %s restarted (uptime %.1f s → %.1f s)", link.sensor_id, prev.uptime_s, st.uptime_s)
            link.estimator.reset()
        link.status = st
        self._check_capture(link, st, sent_mono, restarted)
        link.last_ok_mono = time.monotonic()
        link.failures = 0
        link.backoff_s = 0.0
        if st.state.value in ("armed", "recording"):
            link.set_state("recording", "")
        else:
            link.set_state("online", st.error)

    def _check_capture(self, link: SensorLink, st: DaemonStatus, sent_mono: float, restarted: bool) -> None:
        """Notice a capture the daemon no longer records although the master never stopped it."""
        cap = link.capture
        if cap is None or sent_mono < link.capture_since_mono:
            return  # nothing started here, or this status may predate the start
        if st.capture is not None and st.capture.name == cap:
            return
        link.capture = None
        if restarted or not st.alert:
            log.warning("sensor %s no longer records %s (%s)", link.sensor_id, cap,
                        "it restarted" if restarted else st.last_stop_reason or "no reason given")  # fmt: skip
            return
        log.error("sensor %s ended capture %s by itself: %s", link.sensor_id, cap, st.alert)
        if self.on_capture_ended is not None:
            try:
                self.on_capture_ended(link, cap, st.alert)
            except Exception:
                log.exception("the capture-ended hook failed for %s", link.sensor_id)

    async def _poll_forever(self, link: SensorLink) -> None:
        while True:
            await self.poll_once(link)
            wait = self.poll_interval_s if link.backoff_s == 0 else link.backoff_s * (0.75 + 0.5 * self._rng.random())
            await asyncio.sleep(wait)

    async def wait_online(self, timeout_s: float = 10.0, sensors: list[str] | None = None) -> bool:
        """Wait until the given (default all) links are online or recording."""
        ids = sensors or list(self.links)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if all(self.links[i].state in ("online", "recording") for i in ids):
                return True
            await asyncio.sleep(0.05)
        return False

    async def wait_synced(self, timeout_s: float = 10.0, min_exchanges: int = 40) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            ok = True
            for link in self.links.values():
                e = link.estimator.estimate()
                if e.model is None or e.n_exchanges < min_exchanges:
                    ok = False
            if ok:
                return True
            await asyncio.sleep(0.05)
        return False

    def sensors(self) -> list[dict[str, Any]]:
        return [link.health() for link in self.links.values()]
