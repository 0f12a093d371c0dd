"""The daemon's engine: acquisition thread, capture control, preview hub, status (no HTTP here).

One acquisition thread reads the backend; each frame updates the rate counters and the preview slot and, while a
capture is on and the frame's sensor time is inside ``[start_at, stop_at)``, goes to the capture's writer queue.
A backend that fails is closed, logged and reopened with backoff; the HTTP server keeps answering meanwhile.

Capture invariant: the state is ``armed``/``recording`` exactly while a :class:`CaptureRecorder` is current, and
every way a capture ends (the master's stop, a write failure, the master watchdog, shutdown) goes through
:meth:`Daemon._finish_capture`, which always leaves the daemon idle with the file closed, whatever failed on the
way; a later stop of that capture answers its final file. The watchdog ends a capture the master has not spoken
to (an authorized request or an authentic sync packet) for ``master_timeout_s``.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from app.daemon.backends.base import BackendUnavailable, RawFrame, SensorBackend
from app.daemon.clock import DaemonClock
from app.daemon.recorder import (
    CaptureRecorder,
    DiskFree,
    _Meta,
    capture_dir,
    is_disk_full,
    read_meta,
    recover_interrupted,
    write_meta,
)
from app.protocol import (
    PROTOCOL_VERSION,
    CaptureFile,
    CaptureList,
    CaptureStartRequest,
    CaptureStartResponse,
    CaptureStopRequest,
    CaptureStopResponse,
    CaptureSummary,
    ConfigureRequest,
    DaemonState,
    DaemonStatus,
    PreviewSettings,
    SensorDescription,
)
from kinemesh_core.clock import ClockExchange, ClockModel

log = logging.getLogger(__name__)


def disk_free_bytes(path: Path) -> int:
    """Free bytes on the file system holding ``path`` (what an unprivileged writer can use)."""
    return int(shutil.disk_usage(path).free)


class DaemonError(Exception):
    """A request the daemon refuses; ``status`` is the HTTP status the server answers with."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class DaemonConfig:
    """Everything the engine needs besides the backend and the clock."""

    sensor_id: str
    data_dir: Path
    backend_name: str
    min_free_bytes_start: int = 1 << 30  # refuse to start a capture below 1 GiB free
    min_free_bytes_run: int = 256 << 20  # stop a capture below 256 MiB free
    writer_queue_frames: int = 300  # 10 s at 30 Hz of slack for a slow SD card
    max_stop_wait_s: float = 3.0
    master_timeout_s: float = 30.0  # end a capture after this long without word from the master (0: never)


class Daemon:
    """A sensor daemon's engine; thread-safe public methods, called by the HTTP server and the UDP responder."""

    def __init__(
        self,
        config: DaemonConfig,
        backend: SensorBackend,
        clock: DaemonClock,
        *,
        disk_free: DiskFree = disk_free_bytes,
    ) -> None:
        self.config = config
        self.backend = backend
        self.clock = clock
        self.disk_free = disk_free
        self.preview_settings = PreviewSettings()
        self._lock = threading.RLock()
        self._state = DaemonState.starting
        self._error = ""
        self._sensor: SensorDescription | None = None
        self._frames_total = 0
        self._backend_gaps = 0
        self._dropped_closed = 0  # drops of captures already finished
        self._last_seq: int | None = None
        self._seq_base = 0
        self._arrivals: collections.deque[float] = collections.deque(maxlen=256)
        self._latest: RawFrame | None = None
        self._latest_index = 0
        self._frame_event = threading.Condition()
        self._recorder: CaptureRecorder | None = None
        self._stop_at_sensor_ns: int | None = None
        self._last_stop_reason = ""
        self._started_mono = time.monotonic()
        self._run = threading.Event()
        self._thread: threading.Thread | None = None
        self._reopen = threading.Event()
        self._alert = ""
        self._last_master_mono = time.monotonic()
        self._sync_refused = {"forged": 0, "replayed": 0}
        self._watchdog: threading.Thread | None = None
        self._unsaved: dict[Path, _Meta] = {}  # metadata a full disk could not take (written again later)
        config.data_dir.mkdir(parents=True, exist_ok=True)
        (config.data_dir / "captures").mkdir(exist_ok=True)
        errors: list[str] = []
        recovered = recover_interrupted(config.data_dir, config.sensor_id, self._unsaved, errors)
        if recovered:
            self._last_stop_reason = f"captures interrupted by a restart: {', '.join(recovered)}"
        if errors:
            self._alert = (
                f"{config.sensor_id} cannot update the metadata of interrupted captures ({'; '.join(errors)}); "
                "they are listed from memory: free space on the daemon's disk"
            )

    # -- lifecycle ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        self._run.set()
        self._thread = threading.Thread(target=self._acquire, name="acquisition", daemon=True)
        self._thread.start()
        self._watchdog = threading.Thread(target=self._watch_master, name="master-watchdog", daemon=True)
        self._watchdog.start()

    def close(self) -> None:
        with self._lock:
            rec = self._recorder
        if rec is not None:
            self._finish_capture(rec, t_master_stop_ns=None, ended_by="the daemon was shut down")
        self._run.clear()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._watchdog is not None:
            self._watchdog.join(timeout=2.0)
        try:
            self.backend.close()
        except Exception as exc:
            log.warning("closing the backend failed: %s", exc)

    def _acquire(self) -> None:
        backoff = 0.5
        while self._run.is_set():
            try:
                sensor = self.backend.open()
            except BackendUnavailable as exc:
                self._set_error(str(exc))
                log.error("backend %s unavailable: %s (retrying in %.0f s)", self.backend.name, exc, backoff)
                self._sleep(backoff)
                backoff = min(backoff * 2, 30.0)
                continue
            except Exception as exc:
                self._set_error(f"backend failed to open: {exc}")
                log.exception("backend %s failed to open (retrying in %.0f s)", self.backend.name, backoff)
                self._sleep(backoff)
                backoff = min(backoff * 2, 30.0)
                continue
            with self._lock:
                self._sensor = sensor
                self._error = ""
                if self._state in (DaemonState.starting, DaemonState.error):
                    self._state = DaemonState.idle
            log.info("backend %s open: %s", self.backend.name, sensor.model_dump_json())
            backoff = 0.5
            try:
                while self._run.is_set() and not self._reopen.is_set():
                    frame = self.backend.read(timeout_s=1.0)
                    if frame is not None:
                        self._on_frame(frame)
            except Exception as exc:
                self._set_error(f"backend failed while streaming: {exc}")
                log.exception("backend %s failed while streaming; reopening", self.backend.name)
                self._sleep(backoff)
            finally:
                self._reopen.clear()
                try:
                    self.backend.close()
                except Exception as exc:
                    log.warning("closing the backend failed: %s", exc)

    # -- the master --------------------------------------------------------------------------------------------
    def heard_from_master(self) -> None:
        """An authorized request or an authentic sync packet arrived: the master is alive."""
        self._last_master_mono = time.monotonic()

    def count_sync_refused(self, kind: str) -> None:
        """A forged or replayed sync packet was dropped (shown in the status)."""
        with self._lock:
            self._sync_refused[kind] = self._sync_refused.get(kind, 0) + 1

    def _watch_master(self) -> None:
        timeout = self.config.master_timeout_s
        while self._run.is_set():
            time.sleep(0.2)
            if timeout <= 0:
                continue
            with self._lock:
                rec = self._recorder
                silent_s = time.monotonic() - self._last_master_mono
            if rec is not None and silent_s > timeout:
                log.error("no word from the master for %.0f s: ending capture %s", silent_s, rec.meta.capture)
                self._finish_capture(
                    rec, None, ended_by=f"capture ended by the daemon: no word from the master for {timeout:g} s"
                )

    def _sleep(self, s: float) -> None:
        end = time.monotonic() + s
        while self._run.is_set() and time.monotonic() < end:
            time.sleep(min(0.1, end - time.monotonic()))

    def _set_error(self, message: str) -> None:
        with self._lock:
            self._error = message
            if self._state in (DaemonState.starting, DaemonState.idle):
                self._state = DaemonState.error

    # -- frames ------------------------------------------------------------------------------------------------
    def _on_frame(self, frame: RawFrame) -> None:
        with self._lock:
            self._frames_total += 1
            # The device counter restarts when the backend reopens: keep the daemon's counter increasing.
            if self._last_seq is not None and frame.sequence + self._seq_base <= self._last_seq:
                self._seq_base = self._last_seq + 1 - frame.sequence
            seq = frame.sequence + self._seq_base
            if self._last_seq is not None and seq > self._last_seq + 1:
                self._backend_gaps += seq - self._last_seq - 1
            self._last_seq = seq
            if seq != frame.sequence:
                frame = dataclasses.replace(frame, sequence=seq)
            self._arrivals.append(time.monotonic())
            rec = self._recorder
            if rec is not None:
                if self._state == DaemonState.armed and frame.t_sensor_ns >= rec.meta.start_at_sensor_ns:
                    self._state = DaemonState.recording
                stop_at = self._stop_at_sensor_ns
                if (
                    self._state == DaemonState.recording
                    and (stop_at is None or frame.t_sensor_ns < stop_at)
                    and not rec.failed
                ):
                    rec.offer_frame(frame)
        with self._frame_event:
            self._latest = frame
            self._latest_index += 1
            self._frame_event.notify_all()

    def latest_frame(self) -> tuple[int, RawFrame | None]:
        with self._frame_event:
            return self._latest_index, self._latest

    def wait_frame(self, after_index: int, timeout_s: float) -> tuple[int, RawFrame | None]:
        with self._frame_event:
            self._frame_event.wait_for(lambda: self._latest_index > after_index, timeout=timeout_s)
            return self._latest_index, self._latest

    def on_clock_exchange(self, ex: ClockExchange) -> None:
        """A complete sync exchange (the follow-up brought t4): recorded into the running capture."""
        rec = self._recorder
        if rec is not None:
            rec.offer_exchange(ex)

    # -- status and configuration --------------------------------------------------------------------------------
    def fps(self) -> float:
        with self._lock:
            now = time.monotonic()
            recent = [t for t in self._arrivals if now - t <= 2.0]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9)

    def status(self) -> DaemonStatus:
        fps = self.fps()
        with self._lock:
            rec = self._recorder
            capture = None
            dropped = self._backend_gaps + self._dropped_closed
            if rec is not None:
                dropped += rec.dropped
                capture = CaptureSummary(
                    name=rec.meta.capture,
                    state="armed" if self._state == DaemonState.armed else "recording",
                    frames_written=rec.meta.frames_written,
                    frames_durable=rec.meta.frames_durable,
                )
            return DaemonStatus(
                protocol_version=PROTOCOL_VERSION,
                sensor_id=self.config.sensor_id,
                backend=self.config.backend_name,
                state=self._state,
                fps=round(fps, 2),
                nominal_fps=self._sensor.fps if self._sensor else 0.0,
                frames_total=self._frames_total,
                frames_dropped=dropped,
                disk_free_bytes=self._disk_free_or_zero(),
                sensor_time_ns=self.clock.now_ns(),
                uptime_s=round(time.monotonic() - self._started_mono, 3),
                sensor=self._sensor,
                capture=capture,
                last_stop_reason=self._last_stop_reason,
                error=self._error,
                alert=self._alert,
                sync_forged=self._sync_refused.get("forged", 0),
                sync_replayed=self._sync_refused.get("replayed", 0),
            )

    def _disk_free_or_zero(self) -> int:
        try:
            return self.disk_free(self.config.data_dir)
        except OSError as exc:  # the recordings folder's disk failed or vanished: the status still answers
            log.warning("cannot read the free space of %s: %s", self.config.data_dir, exc)
            return 0

    def configure(self, req: ConfigureRequest) -> DaemonStatus:
        with self._lock:
            if self._recorder is not None:
                raise DaemonError(409, "cannot reconfigure during a capture; stop it first")
            if req.preview is not None:
                self.preview_settings = req.preview
            if req.fps is not None or req.resolution_scale is not None or req.color is not None:
                try:
                    self.backend.configure(fps=req.fps, resolution_scale=req.resolution_scale, color=req.color)
                except ValueError as exc:
                    raise DaemonError(422, str(exc)) from None
                self._reopen.set()  # the acquisition thread reopens the backend with the new settings
        return self.status()

    # -- captures ----------------------------------------------------------------------------------------------
    def start_capture(self, req: CaptureStartRequest) -> CaptureStartResponse:
        t_recv = self.clock.now_ns()
        with self._lock:
            if self._recorder is not None:
                raise DaemonError(409, f"capture {self._recorder.meta.capture!r} is already running; stop it first")
            if self._state not in (DaemonState.idle,):
                raise DaemonError(503, f"the sensor is not streaming ({self._state.value}): {self._error}")
            free = self.disk_free(self.config.data_dir)
            if free < self.config.min_free_bytes_start:
                raise DaemonError(
                    507,
                    f"not enough disk space to record: {free / 2**20:.0f} MiB free, "
                    f"{self.config.min_free_bytes_start / 2**20:.0f} MiB needed; download and delete old captures",
                )
            try:
                d = capture_dir(self.config.data_dir, req.capture)
            except ValueError as exc:
                raise DaemonError(400, str(exc)) from None
            if (d / f"{self.config.sensor_id}.mcap").exists():
                raise DaemonError(409, f"capture {req.capture!r} already exists on this daemon; choose another name")
            start_at = max(req.start_at_sensor_ns or t_recv, t_recv)
            meta = _Meta(
                capture=req.capture,
                sensor_id=self.config.sensor_id,
                t_master_start_ns=req.t_master_ns,
                start_at_sensor_ns=start_at,
                t_sensor_received_ns=t_recv,
                extra={"sensor": self._sensor.model_dump() if self._sensor else None},
            )
            try:
                rec = CaptureRecorder(
                    data_dir=self.config.data_dir,
                    sensor_id=self.config.sensor_id,
                    meta=meta,
                    disk_free=self.disk_free,
                    min_free_bytes=self.config.min_free_bytes_run,
                    queue_frames=self.config.writer_queue_frames,
                    on_stopped=self._on_recorder_failed,
                )
            except OSError as exc:
                if is_disk_full(exc):
                    raise DaemonError(
                        507, f"disk full on {self.config.sensor_id}: cannot create the capture file"
                    ) from None
                raise DaemonError(500, f"cannot create the capture file: {exc}") from None
            self._recorder = rec
            self._stop_at_sensor_ns = None
            self._state = DaemonState.armed
            self._alert = ""
            self._last_master_mono = time.monotonic()
            refused = ""
            try:
                self.backend.on_capture(req.capture, start_at)
            except Exception as exc:
                log.exception("the backend refused the capture")
                refused = str(exc) or type(exc).__name__
            else:
                log.info("capture %s armed, starts at sensor %d", req.capture, start_at)
        if refused:
            f = self._finish_capture(rec, None, ended_by=f"the sensor backend refused the capture ({refused})")
            raise DaemonError(500, f"the sensor backend refused the capture: {refused}; {f.reason}")
        return CaptureStartResponse(
            capture=req.capture, state="armed", t_sensor_received_ns=t_recv, start_at_sensor_ns=start_at
        )

    def _on_recorder_failed(self, kind: str) -> None:
        # Called from the writer thread: finish on another thread so the writer can be joined.
        with self._lock:
            rec = self._recorder
        if rec is not None:
            threading.Thread(target=self._finish_capture, args=(rec, None), name="recorder-stop", daemon=True).start()

    def _finish_capture(
        self,
        rec: CaptureRecorder,
        t_master_stop_ns: int | None,
        clock_model: ClockModel | None = None,
        ended_by: str = "",
    ) -> CaptureFile:
        """End ``rec`` (idempotent: a second caller waits for and gets the same file). Whatever happens on the
        way, the daemon ends idle with no current capture and the status saying how the capture ended."""
        with self._lock:
            if self._recorder is rec:
                self._stop_at_sensor_ns = -1  # no more frames; the capture stays current until its file is final
        f = rec.meta.to_file()
        try:
            f = rec.finish(t_master_stop_ns=t_master_stop_ns, clock_model=clock_model, ended_by=ended_by)
        finally:
            with self._lock:
                if self._recorder is rec:
                    self._recorder = None
                    self._stop_at_sensor_ns = None
                    self._state = DaemonState.idle if not self._error else DaemonState.error
                    self._dropped_closed += rec.dropped
                    if not rec.meta_saved:
                        self._unsaved[rec.meta_path] = rec.meta
                    self._last_stop_reason = f.reason or f"capture {f.capture} {f.state}"
                    if f.state != "complete":
                        self._alert = f.reason or f"capture {f.capture} {f.state}"
                    log.info("capture %s %s: %d frames, %s", f.capture, f.state, f.frames_written, f.reason)
                    try:
                        self.backend.on_capture(None, None)
                    except Exception as exc:
                        log.warning("the backend failed to leave the capture: %s", exc)
        return f

    def _read_meta(self, path: Path) -> _Meta | None:
        """A capture's metadata: from memory when a full disk refused it (and written again when it can be)."""
        m = self._unsaved.get(path)
        if m is None:
            return read_meta(path)
        try:
            write_meta(path, m)
            self._unsaved.pop(path, None)
        except OSError:
            pass
        return m

    def stop_capture(self, req: CaptureStopRequest) -> CaptureStopResponse:
        with self._lock:
            rec = self._recorder
            if rec is None or rec.meta.capture != req.capture:
                # Idempotent: a stop for a capture already finished (by a stop, a write failure, the watchdog)
                # returns its file and how it ended.
                try:
                    d = capture_dir(self.config.data_dir, req.capture)
                except ValueError as exc:
                    raise DaemonError(400, str(exc)) from None
                m = self._read_meta(d / f"{self.config.sensor_id}.json")
                if m is None:
                    raise DaemonError(404, f"no capture {req.capture!r} on this daemon")
                return CaptureStopResponse(capture=req.capture, file=m.to_file())
            now = self.clock.now_ns()
            stop_at = req.stop_at_sensor_ns if req.stop_at_sensor_ns is not None else now
            if self._stop_at_sensor_ns is None:  # not already finishing (e.g. a disk-full stop)
                self._stop_at_sensor_ns = stop_at
        wait_s = min(max(0.0, (stop_at - now) / 1e9), self.config.max_stop_wait_s)
        if wait_s > 0:
            time.sleep(wait_s)
        model = None
        if req.clock_model is not None:
            try:
                model = ClockModel.from_dict(dict(req.clock_model))
            except (TypeError, ValueError) as exc:
                log.warning("ignored the master's clock model: %s", exc)
        f = self._finish_capture(rec, req.t_master_ns, clock_model=model)
        return CaptureStopResponse(capture=req.capture, file=f)

    def list_captures(self) -> CaptureList:
        root = self.config.data_dir / "captures"
        out: list[CaptureFile] = []
        with self._lock:
            rec = self._recorder
        for p in sorted(root.glob(f"*/{self.config.sensor_id}.json")):
            if rec is not None and p == rec.meta_path:
                m = rec.meta
                f = m.to_file().model_copy(
                    update={"size_bytes": rec.path.stat().st_size if rec.path.exists() else 0, "sha256": ""}
                )
                out.append(f)
                continue
            meta = self._read_meta(p)
            if meta is not None:
                out.append(meta.to_file())
        return CaptureList(sensor_id=self.config.sensor_id, captures=out)

    def capture_file(self, capture: str) -> tuple[Path, CaptureFile]:
        """The MCAP file of a finished capture, checked to lie inside the recordings folder."""
        try:
            d = capture_dir(self.config.data_dir, capture)
        except ValueError as exc:
            raise DaemonError(400, str(exc)) from None
        with self._lock:
            rec = self._recorder
        if rec is not None and rec.meta.capture == capture:
            raise DaemonError(409, f"capture {capture!r} is still recording; stop it before downloading")
        meta = self._read_meta(d / f"{self.config.sensor_id}.json")
        path = d / f"{self.config.sensor_id}.mcap"
        if meta is None or not path.is_file():
            raise DaemonError(404, f"no capture {capture!r} on this daemon")
        root = (self.config.data_dir / "captures").resolve()
        real = path.resolve(strict=True)
        if not real.is_relative_to(root) or path.is_symlink():
            raise DaemonError(403, "refusing a file outside the recordings folder")
        return real, meta.to_file()


CaptureListener = Callable[[CaptureFile], None]
