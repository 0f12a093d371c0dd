"""Local recording of one capture: a writer thread, disk-space guards and the capture's metadata file.

Layout under the daemon's data folder::

    captures/<capture>/<sensor_id>.mcap   frames + clock exchanges (kinemesh_core.recording, chunked MCAP)
    captures/<capture>/<sensor_id>.json   CaptureFile metadata (written atomically; sha256 once complete)

Crash safety: the MCAP writer flushes every chunk, so a SIGKILL or power loss loses at most the chunk being
filled; on restart :func:`recover_interrupted` marks a capture left in ``recording`` as ``interrupted``, counts
the frames that are readable and hashes the file so the master can still fetch and verify it.

Write failures: any ``OSError`` while writing (``ENOSPC`` or ``EDQUOT``: "disk full"; anything else: "write
error") ends the capture. The file is then cut back to the end of the last chunk that was flushed completely, so it
is a valid MCAP file without its footer (the reader reads those) holding every frame counted durable, and the
reason says when and how many: ``disk full on k3 at 12:04:31, 209 frames kept``. A metadata file that cannot be
written (the disk is full) is kept in memory by the daemon and written again later.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.daemon.backends.base import RawFrame
from app.protocol import CaptureFile, valid_capture_name
from kinemesh_core.clock import ClockExchange, ClockModel

log = logging.getLogger(__name__)

DiskFree = Callable[[Path], int]


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` says the file system (or the user's quota) is full."""
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def clock_hms() -> str:
    """The daemon's local wall-clock time as ``HH:MM:SS``: when a problem happened, for the operator."""
    return time.strftime("%H:%M:%S")


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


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


#: Size the metadata file of a running capture is padded to (with JSON whitespace): its blocks are allocated at
#: the start, so the final metadata can still be written over them when the disk has filled up meanwhile.
META_RESERVE_BYTES = 16 * 1024


def write_meta(path: Path, meta: _Meta, *, pad_to: int = 0) -> None:
    """Write ``meta`` atomically (temporary file + rename), padded with trailing spaces to ``pad_to`` bytes.

    When the disk is full (the temporary file cannot be written) and the current file is large enough, the
    metadata is written over it in place instead: that needs no new block.
    """
    text = json.dumps(meta.__dict__, indent=1).encode()
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        with tmp.open("wb") as f:
            f.write(text + b" " * max(0, pad_to - len(text)))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        try:
            size = path.stat().st_size
        except OSError:
            raise exc from None
        if not is_disk_full(exc) or size < len(text):
            raise
    with path.open("r+b") as f:  # over the blocks the padded file already holds
        f.write(text + b" " * (size - len(text)))
        f.flush()
        os.fsync(f.fileno())


def count_readable_frames(path: Path) -> tuple[int, int | None, int | None]:
    """Frames readable in an MCAP file (also one that was never closed): count, first and last ``t_sensor_ns``."""
    from kinemesh_core.recording import check_recording

    report = check_recording(path)
    if report.error is not None:
        raise ValueError(report.error)
    return report.n_frames, report.t_first_sensor_ns, report.t_last_sensor_ns


def recover_interrupted(
    data_dir: Path, sensor_id: str, unsaved: dict[Path, _Meta] | None = None, errors: list[str] | None = None
) -> list[str]:
    """Mark captures left ``recording``/``armed`` by a crash as ``interrupted``; returns their names. Metadata
    that cannot be written (full disk) goes to ``unsaved`` (path → metadata) and the reason to ``errors`` instead
    of failing the start."""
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
        try:
            write_meta(meta_path, meta)
        except OSError as exc:  # a full disk: the daemon keeps the metadata in memory and says so
            log.error("cannot update the metadata of capture %s: %s", meta.capture, exc)
            if unsaved is not None:
                unsaved[meta_path] = meta
            if errors is not None:
                errors.append(f"{meta.capture}: {exc.strerror or exc}")
        recovered.append(meta.capture)
        log.warning("capture %s was interrupted: %d frames kept", meta.capture, meta.frames_written)
    return recovered


@dataclass(frozen=True)
class _Problem:
    """Why a capture ended by itself: ``kind`` ``disk_full`` / ``write_error`` (the file was cut back to its last
    complete chunk) or ``reserve`` (free space below the reserve: the file was closed normally)."""

    kind: str
    at: str  # HH:MM:SS, the daemon's local time
    detail: str = ""


def _problem_of(exc: BaseException) -> _Problem:
    kind = "disk_full" if is_disk_full(exc) else "write_error"
    detail = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    return _Problem(kind, clock_hms(), detail or type(exc).__name__)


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
        self.meta_saved = True  # False once the final metadata could not be written (the daemon keeps it)
        self._finish_lock = threading.Lock()
        self._result: CaptureFile | None = None
        self._q: queue.Queue[tuple[str, Any] | None] = queue.Queue(maxsize=queue_frames)
        self._on_stopped = on_stopped
        self._problem: _Problem | None = None
        self._failed = threading.Event()
        self._sensor_info = sensor_info or {}
        self._durable_size = 0  # file size after the last complete flush: what a write failure cuts back to
        from kinemesh_core.recording import RecordingWriter  # kinemesh_core.recording: mcap + numpy only

        writer: RecordingWriter | None = None
        sync_fd: int | None = None
        try:
            writer = RecordingWriter(self.path, sensor_id=sensor_id, capture=meta.capture, chunk_max_s=1.0)
            # A second descriptor on the same file: fsync through it flushes the writer's pages (power loss).
            sync_fd = os.open(self.path, os.O_RDONLY)
            self._durable_size = os.fstat(sync_fd).st_size
            self.meta.state = "recording"
            write_meta(self.meta_path, self.meta, pad_to=META_RESERVE_BYTES)
        except BaseException:
            # Nothing was recorded: leave no half-made capture behind (its name stays free for a retry).
            if writer is not None:
                try:
                    writer.close()
                except Exception:
                    pass
            if sync_fd is not None:
                os.close(sync_fd)
            for p in (self.path, self.meta_path, self.meta_path.with_suffix(".json.tmp")):
                try:
                    p.unlink(missing_ok=True)
                except OSError:
                    pass
            try:
                self.dir.rmdir()
            except OSError:
                pass
            raise
        self._writer = writer
        self._sync_fd = sync_fd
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

    def _fail(self, problem: _Problem) -> None:
        if not self._failed.is_set():
            self._problem = problem
            self._failed.set()
            log.error("capture %s stopped: %s at %s %s", self.meta.capture, problem.kind, problem.at, problem.detail)
            if self._on_stopped is not None:
                self._on_stopped(problem.kind)

    def _fail_on(self, exc: BaseException) -> None:
        self._fail(_problem_of(exc))

    def _reason(self, frames_kept: int, ended_by: str) -> str:
        """The one sentence the status, the capture list and the studio show for how this capture ended."""
        p = self._problem
        sid = self.sensor_id
        if p is not None and p.kind in ("disk_full", "reserve"):
            extra = f" ({p.detail})" if p.kind == "reserve" else ""
            return f"disk full on {sid} at {p.at}, {frames_kept} frames kept{extra}"
        if p is not None:
            return f"write error on {sid} at {p.at} ({p.detail}), {frames_kept} frames kept"
        if ended_by:
            return f"{ended_by}; {frames_kept} frames kept"
        return ""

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
                            _Problem(
                                "reserve",
                                clock_hms(),
                                f"{free / 2**20:.0f} MiB free, below the {self.min_free_bytes / 2**20:.0f} MiB reserve",
                            )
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
                    self._durable_size = os.fstat(self._sync_fd).st_size
                    self.meta.frames_durable = index
            except Exception as exc:
                if not isinstance(exc, OSError):
                    log.exception("recording %s failed", self.meta.capture)
                self._fail_on(exc)

    def finish(
        self, *, t_master_stop_ns: int | None, clock_model: ClockModel | None = None, ended_by: str = ""
    ) -> CaptureFile:
        """Drain the queue, close the file, hash it and write the final metadata (once; later calls wait for and
        return the same result). Never raises: whatever fails is reported in the result's ``reason``.

        ``ended_by`` names who ended the capture when it was not the master's stop (e.g. the daemon's watchdog).
        """
        with self._finish_lock:
            if self._result is None:
                try:
                    self._result = self._finish(t_master_stop_ns, clock_model, ended_by)
                except Exception as exc:  # last resort: the capture still ends, with the truth in its reason
                    log.exception("finishing capture %s failed", self.meta.capture)
                    m = self.meta
                    m.state = "interrupted" if m.frames_durable else "failed"
                    m.frames_written = m.frames_durable
                    m.reason = f"finishing the capture failed ({exc}); {m.frames_durable} frames kept"
                    self.meta_saved = False
                    self._result = m.to_file()
            return self._result

    def _close_file(self, clock_model: ClockModel | None) -> None:
        """Close the MCAP file: with its footer when writing works, else cut back to its last complete chunk."""
        if self._problem is None or self._problem.kind == "reserve":
            try:
                if clock_model is not None and self._problem is None:
                    self._writer.write_clock_model(clock_model)
                self._writer.close()
                return
            except Exception as exc:  # the disk filled while closing: the chunks written are still good
                log.error("closing %s failed: %s", self.path, exc)
                # (below the reserve and now failing too: reported as the write failure it is)
                self._problem = _problem_of(exc)
                self._failed.set()
        try:
            self._writer.close()  # releases the file; whatever it still tries to write is cut away below
        except Exception:
            pass
        try:
            os.truncate(self.path, self._durable_size)  # never needs space
        except OSError as exc:
            log.error("cannot cut %s back to its last complete chunk: %s", self.path, exc)
        self.meta.frames_written = self.meta.frames_durable

    def _finish(self, t_master_stop_ns: int | None, clock_model: ClockModel | None, ended_by: str) -> CaptureFile:
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join()
        self._close_file(clock_model)
        try:
            os.fsync(self._sync_fd)
        except OSError as exc:
            log.error("fsync of %s failed: %s", self.path, exc)
        finally:
            os.close(self._sync_fd)
        m = self.meta
        if self._problem is None or self._problem.kind == "reserve":
            m.frames_durable = m.frames_written
        m.t_master_stop_ns = t_master_stop_ns
        m.reason = self._reason(m.frames_durable, ended_by)
        if self._problem is not None or ended_by:
            m.state = "failed" if m.frames_durable == 0 else "interrupted"
        else:
            m.state = "complete"
            if self.dropped:
                m.reason = f"{self.dropped} frames could not be queued for writing (disk too slow)"
        try:
            m.size_bytes = self.path.stat().st_size
            m.sha256 = sha256_file(self.path)
        except OSError as exc:
            log.error("cannot hash %s: %s", self.path, exc)
        try:
            write_meta(self.meta_path, m)
        except OSError as exc:
            log.error("cannot write the metadata of capture %s: %s", m.capture, exc)
            self.meta_saved = False
        return m.to_file()
