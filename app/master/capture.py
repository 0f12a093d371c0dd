"""Capture control across all daemons, and assembling the session folder the pipeline reads.

Start: the master picks ``t_start_master = now + lead`` and sends every daemon, in parallel, its own
``start_at_sensor_ns`` (the master instant mapped through that daemon's clock model), so all sensors start on the
same master-time instant even though their clocks differ by seconds. Stop works the same way. A daemon that fails
(unreachable, refused, never answers within the timeout) is reported; the others go on.

Assembly: each daemon's file is pulled into ``SESSION/captures/<capture>/<sensor_id>.mcap`` (verified), and
``session.json`` gets the rig's sensors and the capture (merged with what the folder already holds). The clock
exchanges travel inside each recording; the master's last fit is stored there as a fallback model.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from app.master.client import DaemonCallError
from app.master.sensors import SensorLink, SensorManager
from app.master.transfer import TransferManager, TransferResult
from app.protocol import CaptureFile, CaptureStartRequest, CaptureStopRequest, valid_capture_name

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SensorOutcome:
    sensor_id: str
    ok: bool
    message: str = ""
    file: CaptureFile | None = None


@dataclass(frozen=True)
class CaptureOutcome:
    capture: str
    t_master_ns: int
    sensors: tuple[SensorOutcome, ...]

    @property
    def ok(self) -> bool:
        return all(s.ok for s in self.sensors)

    @property
    def failed(self) -> tuple[str, ...]:
        return tuple(s.sensor_id for s in self.sensors if not s.ok)

    @property
    def ended_by_sensors(self) -> dict[str, str]:
        """Sensors whose capture had already ended without the master's stop (disk full, write error, their
        watchdog, a crash): sensor id → the daemon's sentence for it."""
        return {
            s.sensor_id: s.message or f"the capture ended on {s.sensor_id} ({s.file.state})"
            for s in self.sensors
            if s.file is not None and s.file.state in ("interrupted", "failed")
        }


@dataclass(frozen=True)
class AssembledCapture:
    session_dir: Path
    capture: str
    transfers: tuple[TransferResult, ...]
    missing: tuple[str, ...] = ()  # sensors whose file could not be listed
    frames: dict[str, int] = field(default_factory=dict)  # per sensor, as the daemon listed it

    @property
    def ok(self) -> bool:
        return not self.missing and all(t.ok for t in self.transfers)


class CaptureController:
    """Start/stop captures on every usable daemon of a :class:`SensorManager` and pull them."""

    def __init__(self, manager: SensorManager, *, lead_s: float = 0.5, transfers: TransferManager | None = None):
        self.manager = manager
        self.lead_s = lead_s
        self.transfers = transfers or TransferManager()

    def _usable(self, sensors: list[str] | None) -> list[SensorLink]:
        ids = sensors or list(self.manager.links)
        return [self.manager.links[i] for i in ids]

    async def start(self, capture: str, sensors: list[str] | None = None) -> CaptureOutcome:
        if not valid_capture_name(capture):
            raise ValueError(f"invalid capture name {capture!r}")
        t_start = time.time_ns() + int(self.lead_s * 1e9)

        async def one(link: SensorLink) -> SensorOutcome:
            if link.state not in ("online",):
                return SensorOutcome(link.sensor_id, False, f"not started: the sensor is {link.state} {link.message}")
            model = link.estimator.model
            req = CaptureStartRequest(
                capture=capture,
                t_master_ns=t_start,
                start_at_sensor_ns=None if model is None else int(model.to_sensor(t_start)),
            )
            try:
                resp = await link.client.start_capture(req)
            except DaemonCallError as exc:
                return SensorOutcome(link.sensor_id, False, exc.message)
            link.capture, link.capture_since_mono = capture, time.monotonic()
            link.set_state("recording")
            msg = ""
            if req.start_at_sensor_ns is not None and resp.start_at_sensor_ns > req.start_at_sensor_ns:
                late_ms = (resp.start_at_sensor_ns - req.start_at_sensor_ns) / 1e6
                msg = f"the start request arrived {late_ms:.0f} ms after the common start time: started on receipt"
                log.warning("%s: %s", link.sensor_id, msg)
            return SensorOutcome(link.sensor_id, True, msg)

        res = await asyncio.gather(*(one(link) for link in self._usable(sensors)))
        return CaptureOutcome(capture, t_start, tuple(res))

    async def stop(self, capture: str, sensors: list[str] | None = None) -> CaptureOutcome:
        t_stop = time.time_ns() + int(self.lead_s * 1e9)

        async def one(link: SensorLink) -> SensorOutcome:
            model = link.estimator.model
            req = CaptureStopRequest(
                capture=capture,
                t_master_ns=t_stop,
                stop_at_sensor_ns=None if model is None else int(model.to_sensor(t_stop)),
                clock_model=None if model is None else model.to_dict(),
            )
            if link.capture == capture:
                link.capture = None  # stopped by the master from here on: a poll finding it gone is no news
            try:
                r = await link.client.stop_capture(req)
            except DaemonCallError as exc:
                return SensorOutcome(link.sensor_id, False, exc.message)
            if link.state == "recording":
                link.set_state("online")
            return SensorOutcome(link.sensor_id, r.file.state == "complete", r.file.reason, r.file)

        res = await asyncio.gather(*(one(link) for link in self._usable(sensors)))
        return CaptureOutcome(capture, t_stop, tuple(res))

    async def assemble(
        self,
        session_dir: Path,
        capture: str,
        *,
        kind: str = "take",
        session_id: str | None = None,
        sensors: list[str] | None = None,
        started_utc: str | None = None,
        marker_grid: Any = None,
    ) -> AssembledCapture:
        """Pull ``capture`` from every daemon that has it and write/merge ``session.json`` (``marker_grid``, a
        :class:`kinemesh_core.marker_grid.MarkerGrid`, is what calibration needs to know about the floor)."""
        jobs = []
        missing: list[str] = []
        frames: dict[str, int] = {}
        listed: dict[str, CaptureFile] = {}
        links = self._usable(sensors)
        infos = await asyncio.gather(*(self._listing(link, capture) for link in links))
        for link, info in zip(links, infos, strict=True):
            if info is None:
                missing.append(link.sensor_id)
                continue
            listed[link.sensor_id] = info
            frames[link.sensor_id] = info.frames_written
            dest = Path(session_dir) / "captures" / capture / f"{link.sensor_id}.mcap"
            jobs.append((link.client, info, dest))
        results = await self.transfers.download_all(jobs)
        ok_ids = [r.sensor_id for r in results if r.ok]
        if ok_ids:
            write_session_manifest(
                Path(session_dir),
                capture=capture,
                kind=kind,
                session_id=session_id,
                links=[self.manager.links[i] for i in ok_ids],
                listed=listed,
                started_utc=started_utc,
                marker_grid=marker_grid,
            )
        return AssembledCapture(Path(session_dir), capture, tuple(results), tuple(missing), frames)

    async def _listing(self, link: SensorLink, capture: str) -> CaptureFile | None:
        """The daemon's listing of ``capture``, waiting out an unreachable daemon as a transfer does (backoff,
        up to ``transfers.retry_for_s``). None when the daemon does not hold a finished file of it."""
        tm = self.transfers
        prog = tm.track(capture, link.sensor_id)
        prog.state = "listing"
        t0 = time.monotonic()
        failures = 0
        while True:
            try:
                lst = await link.client.captures()
                break
            except DaemonCallError as exc:
                failures += 1
                waited = time.monotonic() - t0
                if exc.kind in ("unauthorized", "incompatible") or waited >= tm.retry_for_s:
                    log.error("cannot list captures of %s: %s", link.sensor_id, exc.message)
                    prog.state, prog.error, prog.retry_at = (
                        "failed",
                        f"{link.sensor_id} unreachable: {exc.message}",
                        None,
                    )
                    return None
                delay = min(tm.backoff_s * 2 ** (failures - 1), tm.max_backoff_s, tm.retry_for_s - waited)
                prog.state, prog.error, prog.retry_at = "waiting", exc.message, time.monotonic() + delay
                await asyncio.sleep(delay)
        info = next((c for c in lst.captures if c.capture == capture), None)
        if info is None or info.state in ("armed", "recording") or not info.sha256:
            what = "does not hold" if info is None else f"has not finished ({info.state})"
            prog.state, prog.error, prog.retry_at = "failed", f"{link.sensor_id} {what} {capture}", None
            return None
        prog.state, prog.error, prog.retry_at, prog.size_bytes = "pending", "", None, info.size_bytes
        return info


def _sensor_info(link: SensorLink, listed: CaptureFile | None) -> Any:
    from kinemesh_core.camera import CameraIntrinsics, kinect_v2_depth
    from kinemesh_core.recording import SENSOR_MODELS, SensorInfo

    desc = link.status.sensor if link.status is not None else None
    depth = kinect_v2_depth()
    color = None
    T = np.eye(4)
    model = "other"
    if desc is not None:
        if desc.depth_intrinsics:
            depth = CameraIntrinsics.from_dict(dict(desc.depth_intrinsics))
        if desc.color_intrinsics:
            color = CameraIntrinsics.from_dict(dict(desc.color_intrinsics))
        if desc.T_depth_color:
            T = np.asarray(desc.T_depth_color, dtype=np.float64)
        name = desc.model.removeprefix("synthetic-").removeprefix("playback-")
        model = name if name in SENSOR_MODELS else "other"
    return SensorInfo(
        sensor_id=link.sensor_id,
        model=model,
        depth=depth,
        color=color,
        T_depth_color=T,
        nominal_rate_hz=desc.fps if desc is not None else 30.0,
    )


def write_session_manifest(
    session_dir: Path,
    *,
    capture: str,
    kind: str,
    session_id: str | None,
    links: list[SensorLink],
    listed: dict[str, CaptureFile],
    started_utc: str | None = None,
    marker_grid: Any = None,
) -> Path:
    """Create or extend ``SESSION/session.json`` with the sensors of ``links`` and ``capture``."""
    from kinemesh_core.recording import (
        MANIFEST_NAME,
        CaptureInfo,
        SessionManifest,
        read_manifest,
        write_manifest,
    )

    infos = {link.sensor_id: _sensor_info(link, listed.get(link.sensor_id)) for link in links}
    durations = [
        (f.last_t_sensor_ns - f.first_t_sensor_ns) / 1e9
        for f in listed.values()
        if f.first_t_sensor_ns is not None and f.last_t_sensor_ns is not None
    ]
    cap = CaptureInfo(
        name=capture,
        kind=kind,
        sensors=tuple(sorted(infos)),
        started_utc=started_utc or datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        duration_s=max(durations) if durations else None,
    )
    if (session_dir / MANIFEST_NAME).exists():
        m = read_manifest(session_dir)
        sensors = list(m.sensors) + [s for sid, s in infos.items() if sid not in m.sensor_ids]
        m = SessionManifest(
            session_id=m.session_id,
            sensors=tuple(sensors),
            captures=m.captures,
            marker_grid=m.marker_grid if m.marker_grid is not None else marker_grid,
            created_utc=m.created_utc,
            description=m.description,
        ).with_capture(cap)
    else:
        m = SessionManifest(
            session_id=session_id or session_dir.name,
            sensors=tuple(infos.values()),
            captures=(cap,),
            marker_grid=marker_grid,
        )
    return write_manifest(session_dir, m)
