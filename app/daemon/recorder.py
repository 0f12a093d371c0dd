"""Local recording of one capture: a writer thread, disk-space guards and the capture's metadata file.

Layout under the daemon's data folder::

    captures/<capture>/<sensor_id>.mcap   frames + clock exchanges (kinemesh_core.recording, chunked MCAP)
    captures/<capture>/<sensor_id>.json   CaptureFile metadata (written atomically; sha256 once complete)

Crash safety: the MCAP writer flushes every chunk, so a SIGKILL or power loss loses at most the chunk being
filled; on restart :func:`recover_interrupted` marks a capture left in ``recording`` as ``interrupted``, counts
the frames that are readable and hashes the file so the master can still fetch and verify it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.daemon.backends.base import RawFrame
from app.protocol import CaptureFile, valid_capture_name
from kinemesh_core.clock import ClockExchange, ClockModel

log = logging.getLogger(__name__)

DiskFree = Callable[[Path], int]


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w") as f:
        json.dump(data, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def capture_dir(data_dir: Path, capture: str) -> Path:
    """The folder of ``capture``; ``ValueError`` for a name that could leave the recordings folder."""
    if not valid_capture_name(capture):
        raise ValueError(f"invalid capture name {capture!r}")
    root = (data_dir / "captures").resolve()
    d = (root / capture).resolve()
    if d.parent != root:
        raise ValueError(f"capture {capture!r} resolves outside the recordings folder")
    return d


@dataclass
class _Meta:
    capture: str
    sensor_id: str
    state: str = "armed"
    reason: str = ""
    frames_written: int = 0
    frames_durable: int = 0
    sha256: str = ""
    size_bytes: int = 0
    t_master_start_ns: int | None = None
    t_master_stop_ns: int | None = None
    first_t_sensor_ns: int | None = None
    last_t_sensor_ns: int | None = None
    start_at_sensor_ns: int = 0
    t_sensor_received_ns: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_file(self) -> CaptureFile:
        return CaptureFile(
            capture=self.capture,
            sensor_id=self.sensor_id,
            file_name=f"{self.sensor_id}.mcap",
            size_bytes=self.size_bytes,
            sha256=self.sha256,
            frames_written=self.frames_written,
            frames_durable=self.frames_durable,
            state=self.state,  # type: ignore[arg-type]
            reason=self.reason,
            t_master_start_ns=self.t_master_start_ns,
            t_master_stop_ns=self.t_master_stop_ns,
            first_t_sensor_ns=self.first_t_sensor_ns,
            last_t_sensor_ns=self.last_t_sensor_ns,
        )


#: Fields that metadata files of older daemons hold and this one no longer writes (read and dropped).
_LEGACY_META_FIELDS = ("clock_offset_ns", "clock_drift_ppm")


def read_meta(path: Path) -> _Meta | None:
    try:
        d = json.loads(path.read_text())
        if not isinstance(d, dict):
            raise ValueError(f"expected a JSON object, got {type(d).__name__}")
        for k in _LEGACY_META_FIELDS:
            d.pop(k, None)
        return _Meta(**d)
    except (OSError, ValueError, TypeError) as exc:
        log.warning("unreadable capture metadata %s: %s", path, exc)
        return None


def write_meta(path: Path, meta: _Meta) -> None:
    _write_json_atomic(path, meta.__dict__)


def count_readable_frames(path: Path) -> tuple[int, int | None, int | None]:
    """Frames readable in an MCAP file (also one that was never closed): count, first and last ``t_sensor_ns``."""
    from kinemesh_core.recording import check_recording

    report = check_recording(path)
    if report.error is not None:
        raise ValueError(report.error)
    return report.n_frames, report.t_first_sensor_ns, report.t_last_sensor_ns


def recover_interrupted(data_dir: Path, sensor_id: str) -> list[str]:
    """Mark captures left ``recording``/``armed`` by a crash as ``interrupted``; returns their names."""
    root = data_dir / "captures"
    recovered: list[str] = []
    if not root.is_dir():
        return recovered
    for meta_path in sorted(root.glob(f"*/{sensor_id}.json")):
        meta = read_meta(meta_path)
        if meta is None or meta.state not in ("recording", "armed"):
            continue
        mcap = meta_path.with_suffix(".mcap")
        meta.state = "interrupted"
        meta.reason = "the daemon stopped during the capture (crash or power loss); frames written are kept"
        if mcap.exists():
            try:
                meta.frames_written, first, last = count_readable_frames(mcap)
                meta.frames_durable = meta.frames_written
                meta.first_t_sensor_ns = first if first is not None else meta.first_t_sensor_ns
                meta.last_t_sensor_ns = last if last is not None else meta.last_t_sensor_ns
            except Exception as exc:  # a torn file: keep what the metadata said, report it
                meta.reason += f"; the file could not be checked: {exc}"
            meta.size_bytes = mcap.stat().st_size
            meta.sha256 = sha256_file(mcap)
        write_meta(meta_path, meta)
        recovered.append(meta.capture)
        log.warning("capture %s was interrupted: %d frames kept", meta.capture, meta.frames_written)
    return recovered


class CaptureRecorder:
    """Writes one capture on a background thread. Frames arrive through :meth:`offer` (never blocks)."""

    def __init__(
        self,
        *,
        data_dir: Path,
        sensor_id: str,
        meta: _Meta,
        disk_free: DiskFree,
        min_free_bytes: int,
        queue_frames: int = 300,
        on_stopped: Callable[[str], None] | None = None,
        sensor_info: dict[str, Any] | None = None,
    ) -> None:
        self.dir = capture_dir(data_dir, meta.capture)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / f"{sensor_id}.mcap"
        self.meta_path = self.dir / f"{sensor_id}.json"
        if self.path.exists():
            raise FileExistsError(f"capture {meta.capture!r} already exists on this daemon; choose another name")
        self.sensor_id = sensor_id
        self.meta = meta
        self.disk_free = disk_free
        self.min_free_bytes = int(min_free_bytes)
        self.dropped = 0
        self.flush_every = 6  # 0.2 s at 30 Hz: what a kill can lose
        self._finish_lock = threading.Lock()
        self._result: CaptureFile | None = None
        self._q: queue.Queue[tuple[str, Any] | None] = queue.Queue(maxsize=queue_frames)
        self._on_stopped = on_stopped
        self._stop_reason = ""
        self._failed = threading.Event()
        self._sensor_info = sensor_info or {}
        from kinemesh_core.recording import RecordingWriter  # kinemesh_core.recording: mcap + numpy only

        self._writer = RecordingWriter(self.path, sensor_id=sensor_id, capture=meta.capture, chunk_max_s=1.0)
        # A second descriptor on the same file: fsync through it flushes the writer's pages (power loss).
        self._sync_fd = os.open(self.path, os.O_RDONLY)
        self.meta.state = "recording"
        write_meta(self.meta_path, self.meta)
        self._thread = threading.Thread(target=self._run, name=f"recorder-{meta.capture}", daemon=True)
        self._thread.start()

    @property
    def failed(self) -> bool:
        return self._failed.is_set()

    def offer_frame(self, frame: RawFrame) -> bool:
        """Queue a frame for writing; ``False`` (and counted as dropped) when the queue is full or writing failed."""
        if self._failed.is_set():
            return False
        try:
            self._q.put_nowait(("frame", frame))
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def offer_exchange(self, ex: ClockExchange) -> None:
        if not self._failed.is_set():
            try:
                self._q.put_nowait(("clock", ex))
            except queue.Full:
                pass  # exchanges are redundant; frames have priority

    def _fail(self, reason: str) -> None:
        if not self._failed.is_set():
            self._stop_reason = reason
            self._failed.set()
            log.error("capture %s stopped: %s", self.meta.capture, reason)
            if self._on_stopped is not None:
                self._on_stopped(reason)

    def _run(self) -> None:
        from kinemesh_core.recording import Frame

        index = 0
        since_check = 0
        while True:
            item = self._q.get()
            if item is None:
                break
            if self._failed.is_set():
                continue  # drain without writing
            kind, obj = item
            try:
                if kind == "clock":
                    self._writer.write_clock_exchange(obj)
                    continue
                since_check += 1
                if since_check >= 15:  # ~0.5 s at 30 Hz: cheap statvfs, and push the page cache to the card
                    since_check = 0
                    os.fsync(self._sync_fd)
                    free = self.disk_free(self.dir)
                    if free < self.min_free_bytes:
                        self._fail(
                            f"disk full: {free / 2**20:.0f} MiB free < {self.min_free_bytes / 2**20:.0f} MiB "
                            f"reserve; {index} frames were recorded and kept"
                        )
                        continue
                f: RawFrame = obj
                self._writer.write_frame(
                    Frame(
                        sensor_id=self.sensor_id,
                        capture=self.meta.capture,
                        frame_index=f.sequence,
                        t_sensor_ns=f.t_sensor_ns,
                        depth_mm=f.depth_mm,
                        ir=f.ir,
                        color_jpeg=f.color_jpeg,
                    )
                )
                if index == 0:
                    self.meta.first_t_sensor_ns = f.t_sensor_ns
                self.meta.last_t_sensor_ns = f.t_sensor_ns
                index += 1
                self.meta.frames_written = index
                if index % self.flush_every == 0 or self._q.empty():
                    # Close the chunk: everything counted in frames_durable survives a kill from now on.
                    self._writer.flush()
                    self.meta.frames_durable = index
            except OSError as exc:
                self._fail(f"writing failed ({exc.strerror or exc}); {index} frames were recorded and kept")
            except Exception as exc:
                log.exception("recording %s failed", self.meta.capture)
                self._fail(f"writing failed ({exc}); {index} frames were recorded and kept")

    def finish(self, *, t_master_stop_ns: int | None, clock_model: ClockModel | None = None) -> CaptureFile:
        """Drain the queue, close the file, hash it and write the final metadata (once; later calls wait for and
        return the same result)."""
        with self._finish_lock:
            if self._result is None:
                self._result = self._finish(t_master_stop_ns, clock_model)
            return self._result

    def _finish(self, t_master_stop_ns: int | None, clock_model: ClockModel | None) -> CaptureFile:
        self._q.put(None)
        self._thread.join()
        try:
            if clock_model is not None and not self._failed.is_set():
                self._writer.write_clock_model(clock_model)
            self._writer.close()
            os.fsync(self._sync_fd)
        except Exception as exc:  # a full disk can fail the footer; the chunks written are still readable
            log.error("closing %s failed: %s", self.path, exc)
            self._stop_reason = self._stop_reason or f"closing the file failed ({exc})"
            self._failed.set()
        finally:
            os.close(self._sync_fd)
        m = self.meta
        if not self._failed.is_set():
            m.frames_durable = m.frames_written
        m.t_master_stop_ns = t_master_stop_ns
        if self._failed.is_set():
            m.state = "failed" if m.frames_written == 0 else "interrupted"
            m.reason = self._stop_reason
        else:
            m.state = "complete"
            if self.dropped:
                m.reason = f"{self.dropped} frames could not be queued for writing (disk too slow)"
        m.size_bytes = self.path.stat().st_size if self.path.exists() else 0
        m.sha256 = sha256_file(self.path) if self.path.exists() else ""
        write_meta(self.meta_path, m)
        return m.to_file()
