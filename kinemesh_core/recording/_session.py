"""A session folder: manifest, per-sensor recordings, clock models, and frames merged in master time."""

from __future__ import annotations

import heapq
import logging
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kinemesh_core.clock import ClockFitOptions, ClockModel, fit_clock_model
from kinemesh_core.recording._manifest import CaptureInfo, SessionManifest, read_manifest
from kinemesh_core.recording._reader import (
    check_recording,
    iter_color,
    iter_frames,
    read_clock_exchanges,
    read_clock_models,
)
from kinemesh_core.recording._types import ColorFrame, RecordingError, RecordingReport, TimedFrame

log = logging.getLogger(__name__)

CAPTURES_DIR = "captures"
CALIBRATION_FILE = "calibration.json"  # written by `kinemesh calibrate`
RESULTS_DIR = "results"  # results/<take>/ written by `kinemesh process`
TRUTH_DIR = "truth"  # simulator ground truth; the pipeline never reads it
RECORDING_SUFFIX = ".mcap"


def recording_path(session_dir: str | os.PathLike[str], capture: str, sensor_id: str) -> Path:
    """``SESSION/captures/<capture>/<sensor_id>.mcap``."""
    return Path(session_dir) / CAPTURES_DIR / capture / f"{sensor_id}{RECORDING_SUFFIX}"


@dataclass(frozen=True)
class SensorCaptureReport:
    """One sensor in one capture: its file check and clock model (or why there is none)."""

    capture: str
    sensor_id: str
    path: str
    recording: RecordingReport | None
    clock: ClockModel | None
    clock_error: str | None = None

    @property
    def n_frames(self) -> int:
        return 0 if self.recording is None else self.recording.n_frames

    def to_dict(self) -> dict[str, Any]:
        rec = self.recording
        d: dict[str, Any] = {
            "capture": self.capture,
            "sensor_id": self.sensor_id,
            "path": self.path,
            "present": rec is not None,
            "clock": None if self.clock is None else self.clock.to_dict() | {"drift_ppm": self.clock.drift_ppm},
            "clock_error": self.clock_error,
        }
        if rec is not None:
            d |= {
                "frames": rec.n_frames,
                "first_frame_index": rec.first_frame_index,
                "last_frame_index": rec.last_frame_index,
                "dropped_frames": rec.dropped_frames,
                "duration_s": rec.duration_s,
                "rate_hz": rec.rate_hz,
                "clock_exchanges": rec.n_clock_exchanges,
                "size_bytes": rec.size_bytes,
                "complete": rec.complete,
                "truncated": rec.truncated,
                "verified": rec.verified,
                "ok": rec.ok,
                "problems": list(rec.problems),
                "error": rec.error,
            }
        return d


@dataclass(frozen=True)
class SessionReport:
    """What :meth:`Session.report` found; ``problems`` are sentences for the operator."""

    path: str
    manifest: SessionManifest
    entries: tuple[SensorCaptureReport, ...]
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.problems

    def entry(self, capture: str, sensor_id: str) -> SensorCaptureReport:
        for e in self.entries:
            if e.capture == capture and e.sensor_id == sensor_id:
                return e
        raise KeyError(f"no report for {sensor_id}/{capture}")

    def to_dict(self) -> dict[str, Any]:
        m = self.manifest
        return {
            "path": self.path,
            "session_id": m.session_id,
            "created_utc": m.created_utc,
            "software": m.software,
            "format_version": m.format_version,
            "sensors": [
                {
                    "sensor_id": s.sensor_id,
                    "model": s.model,
                    "serial": s.serial,
                    "depth": f"{s.depth.width}x{s.depth.height}",
                    "color": None if s.color is None else f"{s.color.width}x{s.color.height}",
                    "nominal_rate_hz": s.nominal_rate_hz,
                }
                for s in m.sensors
            ],
            "marker_grid": None if m.marker_grid is None else m.marker_grid.to_dict(),
            "captures": [
                {
                    "name": c.name,
                    "kind": c.kind,
                    "sensors": [e.to_dict() for e in self.entries if e.capture == c.name],
                }
                for c in m.captures
            ],
            "problems": list(self.problems),
            "ok": self.ok,
        }


class Session:
    """A session folder opened for reading (see :func:`open_session`). Clock models are cached per recording."""

    def __init__(self, path: str | os.PathLike[str], manifest: SessionManifest) -> None:
        self.path = Path(path)
        self.manifest = manifest
        self._clock_cache: dict[tuple[str, str], ClockModel] = {}

    def __repr__(self) -> str:
        return f"Session({str(self.path)!r}, sensors={list(self.manifest.sensor_ids)}, captures={[c.name for c in self.captures()]})"

    def captures(self, kind: str | None = None) -> tuple[CaptureInfo, ...]:
        """Captures in manifest order, optionally only one ``kind`` (calibration, init, take)."""
        return tuple(c for c in self.manifest.captures if kind is None or c.kind == kind)

    def sensors(self, capture: str) -> tuple[str, ...]:
        """Sensor ids that recorded ``capture`` (from the manifest)."""
        return self.manifest.capture_sensors(capture)

    def recording_path(self, capture: str, sensor_id: str) -> Path:
        return recording_path(self.path, capture, sensor_id)

    def clock_model(self, capture: str, sensor_id: str, options: ClockFitOptions | None = None) -> ClockModel:
        """The sensor's clock model for this capture, fitted from the exchanges in its recording.

        Falls back to a model the writer stored in the file when there are too few exchanges.
        Raises :class:`RecordingError` when neither exists.
        """
        key = (capture, sensor_id)
        if options is None and key in self._clock_cache:
            return self._clock_cache[key]
        self.manifest.capture(capture)
        if sensor_id not in self.sensors(capture):
            raise RecordingError(f"sensor {sensor_id!r} did not record capture {capture!r}")
        path = self.recording_path(capture, sensor_id)
        exchanges = read_clock_exchanges(path)
        try:
            model = fit_clock_model(exchanges, options)
        except ValueError as exc:
            stored = read_clock_models(path)
            if not stored:
                raise RecordingError(f"{sensor_id}/{capture}: cannot map its frames to master time: {exc}") from None
            model = stored[-1]
        if options is None:
            self._clock_cache[key] = model
        return model

    def frames(
        self,
        capture: str,
        sensors: Iterable[str] | None = None,
        *,
        clock_models: dict[str, ClockModel] | None = None,
        start_master_ns: int | None = None,
        end_master_ns: int | None = None,
    ) -> Iterator[TimedFrame]:
        """Frames of ``capture`` from all (or the given) sensors, merged lazily in master-time order.

        Each recording is streamed (one chunk in memory per sensor). Ties in master time are broken by the
        sensor's order in the manifest. A missing recording is skipped with a warning; pass ``clock_models``
        to override the fitted ones (e.g. for tests or a master-side model). ``start_master_ns`` /
        ``end_master_ns`` keep only frames in that closed master-time interval (each file stops at its end).
        """
        chosen = tuple(sensors) if sensors is not None else self.sensors(capture)
        known = self.sensors(capture)
        for s in chosen:
            if s not in known:
                raise RecordingError(
                    f"sensor {s!r} did not record capture {capture!r}; it was recorded by {list(known)}"
                )
        streams: list[Iterator[tuple[int, int, TimedFrame]]] = []
        for rank, sid in enumerate(chosen):
            path = self.recording_path(capture, sid)
            if not path.is_file():
                log.warning("%s/%s: recording %s is missing; merging the other sensors", sid, capture, path)
                continue
            model = (clock_models or {}).get(sid) or self.clock_model(capture, sid)
            streams.append(_timed(path, model, rank, sid, capture, start_master_ns, end_master_ns))
        if not streams:
            raise RecordingError(f"capture {capture!r} has no recordings under {self.path / CAPTURES_DIR / capture}")
        for _, _, tf in heapq.merge(*streams, key=lambda x: (x[0], x[1])):
            yield tf

    def color_frames(self, capture: str, sensor_id: str) -> Iterator[ColorFrame]:
        """The colour images of one sensor in one capture, each with its own sensor and master time.

        Reads the ``/kinemesh/color`` channel (colour with its own timestamps); a recording without it (written
        before the channel existed) gives the colour slot of its depth frames instead, at the depth frame's time.
        Yields in sensor-time order.
        """
        if sensor_id not in self.sensors(capture):
            raise RecordingError(f"sensor {sensor_id!r} did not record capture {capture!r}")
        path = self.recording_path(capture, sensor_id)
        if not path.is_file():
            raise RecordingError(f"{sensor_id}/{capture}: the recording {path} is missing")
        model = self.clock_model(capture, sensor_id)
        any_color = False
        for t, jpeg in iter_color(path):
            any_color = True
            yield ColorFrame(sensor_id, capture, t, model.to_master(t), jpeg)
        if any_color:
            return
        for f in iter_frames(path):
            if f.color_jpeg is not None:
                yield ColorFrame(sensor_id, capture, f.t_sensor_ns, model.to_master(f.t_sensor_ns), bytes(f.color_jpeg))

    def report(self, *, verify: bool = False) -> SessionReport:
        """Check every recording of every capture; ``verify=True`` reads every chunk of complete files too."""
        entries: list[SensorCaptureReport] = []
        problems: list[str] = []
        for cap in self.manifest.captures:
            cap_entries: list[SensorCaptureReport] = []
            for sid in self.sensors(cap.name):
                path = self.recording_path(cap.name, sid)
                rel = f"{sid}/{cap.name}{RECORDING_SUFFIX}"
                if not path.is_file():
                    cap_entries.append(SensorCaptureReport(cap.name, sid, str(path), None, None, "no recording"))
                    problems.append(f"{rel}: the recording {path.relative_to(self.path)} is missing")
                    continue
                rec = check_recording(path, verify=verify)
                clock: ClockModel | None = None
                clock_error: str | None = None
                if rec.error is None and (rec.sensor_id, rec.capture) != (sid, cap.name):
                    problems.append(
                        f"{rel}: the file holds sensor {rec.sensor_id!r}'s recording of capture {rec.capture!r} "
                        "(misplaced or renamed file)"
                    )
                if rec.error is None:
                    try:
                        clock = self.clock_model(cap.name, sid)
                    except RecordingError as exc:
                        clock_error = str(exc)
                        problems.append(clock_error)
                else:
                    clock_error = "unreadable recording"
                    problems.append(f"{rel}: {rec.error}")
                cap_entries.append(SensorCaptureReport(cap.name, sid, str(path), rec, clock, clock_error))
            # Truncation is described against the longest sensor of the capture (what the take should have been).
            durations = [e.recording.duration_s for e in cap_entries if e.recording and e.recording.error is None]
            full = max(durations, default=0.0)
            if cap.duration_s:
                full = max(full, cap.duration_s)
            for e in cap_entries:
                r = e.recording
                if r is None or r.error is not None:
                    continue
                rel = f"{e.sensor_id}/{cap.name}{RECORDING_SUFFIX}"
                if r.truncated and r.n_frames:
                    problems.append(
                        f"{rel} is truncated after frame {r.last_frame_index} ({r.duration_s:.1f} s of {full:.1f} s); "
                        "frames up to there are usable"
                    )
                elif r.truncated:
                    problems.append(f"{rel} is truncated before its first frame; it holds no usable frames")
                if r.corrupt_chunks:
                    problems.append(f"{rel} has {r.corrupt_chunks} corrupt chunk(s) whose frames were skipped")
                if r.dropped_frames:
                    n, g = r.dropped_frames, len(r.gaps)
                    problems.append(
                        f"{rel}: {n} frame{'s' if n != 1 else ''} dropped in {g} gap{'s' if g != 1 else ''}"
                    )
                for p in r.problems:
                    if "truncated" not in p and "corrupt chunk" not in p and "intact and usable" not in p:
                        problems.append(p)
            entries.extend(cap_entries)
        listed = {c.name for c in self.manifest.captures}
        cap_root = self.path / CAPTURES_DIR
        if cap_root.is_dir():
            for d in sorted(cap_root.iterdir()):
                if d.is_dir() and d.name not in listed:
                    problems.append(f"{CAPTURES_DIR}/{d.name}/ is not listed in session.json (ignored)")
        return SessionReport(str(self.path), self.manifest, tuple(entries), tuple(problems))


def _timed(
    path: Path,
    model: ClockModel,
    rank: int,
    sensor_id: str,
    capture: str,
    start_master_ns: int | None = None,
    end_master_ns: int | None = None,
) -> Iterator[tuple[int, int, TimedFrame]]:
    frames = iter_frames(path)
    for f in frames:
        if f.sensor_id != sensor_id or f.capture != capture:
            raise RecordingError(
                f"{path} holds sensor {f.sensor_id!r}'s recording of capture {f.capture!r}, "
                f"expected {sensor_id!r}/{capture!r} (misplaced or renamed file)"
            )
        t_master = model.to_master(f.t_sensor_ns)
        if start_master_ns is not None and t_master < start_master_ns:
            continue
        if end_master_ns is not None and t_master > end_master_ns:
            frames.close()  # sensor time is monotonic in a file: nothing later can be in range
            return
        yield (
            t_master,
            rank,
            TimedFrame(
                f.sensor_id,
                f.capture,
                f.frame_index,
                f.t_sensor_ns,
                f.depth_mm,
                f.ir,
                f.color_jpeg,
                t_master_ns=t_master,
            ),
        )


def open_session(session_dir: str | os.PathLike[str]) -> Session:
    """Open a session folder (reads and validates ``session.json``; recordings are opened lazily)."""
    return Session(Path(session_dir), read_manifest(session_dir))
