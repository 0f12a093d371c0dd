"""``RecordingWriter``: one MCAP file per sensor and capture, safe to kill at any moment."""

from __future__ import annotations

import json
import os
import time
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Literal

import numpy as np

from kinemesh_core import __version__
from kinemesh_core.clock import ClockExchange, ClockModel
from kinemesh_core.recording import _format as F
from kinemesh_core.recording._manifest import _check_name
from kinemesh_core.recording._mcap_writer import LowCopyMcapWriter
from kinemesh_core.recording._types import Frame

Compression = Literal["lz4", "zstd", "none"]
_COMPRESSION = {"lz4": "lz4", "zstd": "zstd", "none": ""}  # name in the file ("" = uncompressed)


class RecordingWriter:
    """Write one sensor's frames and clock exchanges of one capture to an MCAP file.

    Parameters
    ----------
    path : the ``.mcap`` file to create (parent folders are created). An existing file is refused.
    sensor_id, capture : stored in the file and checked against every frame.
    compression : chunk compression, ``"lz4"`` (default: cheapest to write on an ARM daemon), ``"zstd"``
        (smaller files, ~2.5x more CPU to write) or ``"none"``.
    chunk_max_s : close the current chunk once it spans this much sensor time (default 1 s).
    chunk_max_bytes : ... or once it holds this many bytes (default 2 MiB: one or two full-size frames; chunks
        that fit in the CPU caches halve the write and read CPU against 8 MiB ones, at the same file size).
    fsync : also ``os.fsync`` after each chunk (survives power loss, not just a killed process; slower on SD cards).

    The file is written at its final path, not ``.partial`` + rename: MCAP is designed to be read after a crash,
    and a daemon that is killed mid-take must leave its frames where the master will look for them. Each chunk
    is complete on disk when written; a kill loses at most the chunk in memory (<= ``chunk_max_s``). A file
    without its footer is reported as truncated by :func:`check_recording` and still read up to the damage.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        sensor_id: str,
        capture: str,
        compression: Compression = "lz4",
        chunk_max_s: float = 1.0,
        chunk_max_bytes: int = 2 * 1024 * 1024,
        fsync: bool = False,
        software: str | None = None,
    ) -> None:
        _check_name("sensor_id", sensor_id)
        _check_name("capture", capture)
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if not chunk_max_s > 0:
            raise ValueError(f"chunk_max_s must be > 0, got {chunk_max_s}")
        if chunk_max_bytes < 1024:
            raise ValueError(f"chunk_max_bytes must be >= 1024, got {chunk_max_bytes}")
        self.path = Path(path)
        self.sensor_id = sensor_id
        self.capture = capture
        self.compression: Compression = compression
        self._chunk_max_ns = int(chunk_max_s * 1e9)
        self._chunk_max_bytes = int(chunk_max_bytes)
        self._fsync = fsync
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file: IO[bytes] = open(self.path, "xb")  # closed in close()
        except FileExistsError:
            raise FileExistsError(f"recording {self.path} already exists; refusing to overwrite it") from None
        # Chunks are closed here, on sensor time or size, then flushed to the operating system.
        self._mcap = LowCopyMcapWriter(self._file, _COMPRESSION[compression])
        self._mcap.start(profile=F.MCAP_PROFILE, library=f"kinemesh {software or __version__}")
        self._mcap.add_metadata(
            F.RECORDING_METADATA_NAME,
            {
                "format_version": str(F.FORMAT_VERSION),
                "sensor_id": sensor_id,
                "capture": capture,
                "software": f"kinemesh {software or __version__}",
                "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
                "compression": compression,
            },
        )
        frame_schema = self._mcap.register_schema(F.SCHEMA_FRAME, "text/plain", F.FRAME_SCHEMA_TEXT)
        clock_schema = self._mcap.register_schema(F.SCHEMA_CLOCK_EXCHANGE, "text/plain", F.FRAME_SCHEMA_TEXT)
        meta = {"sensor_id": sensor_id, "capture": capture}
        self._ch_frames = self._mcap.register_channel(F.TOPIC_FRAMES, F.ENCODING_FRAME, frame_schema, meta)
        self._ch_clock = self._mcap.register_channel(
            F.TOPIC_CLOCK_EXCHANGE, F.ENCODING_CLOCK_EXCHANGE, clock_schema, meta
        )
        self._ch_model = self._mcap.register_channel(F.TOPIC_CLOCK_MODEL, F.ENCODING_JSON, 0, meta)
        self._meta = meta
        self._ch_color: int | None = None  # registered with the first colour image: files without colour are as before
        self._colors_written = 0
        self._last_color_t: int | None = None
        self._index: list[tuple[int, int]] = []
        self._exchanges: list[tuple[int, int, int, int]] = []
        self._chunk_bytes = 0
        self._chunk_t0: int | None = None
        self._closed = False
        self.bytes_written_frames = 0
        self._last_index: int | None = None
        self._last_t: int | None = None
        self.flush()  # header, metadata, schemas and channels reach the disk before the first frame

    # -- writing ----------------------------------------------------------------------------------------

    @property
    def frames_written(self) -> int:
        return len(self._index)

    def write_frame(self, frame: Frame) -> None:
        """Append one frame. ``frame_index`` must increase and ``t_sensor_ns`` must not go backwards."""
        self._check_open()
        if frame.sensor_id != self.sensor_id or frame.capture != self.capture:
            raise ValueError(
                f"frame is for {frame.sensor_id}/{frame.capture}, this writer records {self.sensor_id}/{self.capture}"
            )
        if self._last_index is not None and frame.frame_index <= self._last_index:
            raise ValueError(f"frame_index must increase: got {frame.frame_index} after {self._last_index}")
        if self._last_t is not None and frame.t_sensor_ns < self._last_t:
            raise ValueError(f"t_sensor_ns went backwards: {frame.t_sensor_ns} after {self._last_t}")
        parts = F.encode_frame_parts(frame.frame_index, frame.t_sensor_ns, frame.depth_mm, frame.ir, frame.color_jpeg)
        t = frame.t_sensor_ns
        self._mcap.add_message(self._ch_frames, t, t, frame.frame_index & 0xFFFFFFFF, parts)
        self._index.append((frame.frame_index, t))
        self._last_index, self._last_t = frame.frame_index, t
        n = sum(len(p) for p in parts)
        self.bytes_written_frames += n
        self._account(n, t)

    @property
    def colors_written(self) -> int:
        return self._colors_written

    def write_color(self, t_sensor_ns: int, jpeg: bytes) -> None:
        """Append one colour image (JPEG bytes) exposed at ``t_sensor_ns`` on the sensor's clock.

        Colour cameras are not triggered with the depth camera: each image keeps its own time (channel
        ``/kinemesh/color``). ``t_sensor_ns`` must not go backwards between colour images.
        """
        self._check_open()
        if isinstance(t_sensor_ns, bool) or not isinstance(t_sensor_ns, int | np.integer) or t_sensor_ns < 0:
            raise ValueError(f"t_sensor_ns must be an int >= 0, got {t_sensor_ns!r}")
        if not isinstance(jpeg, bytes | bytearray | memoryview) or len(jpeg) == 0:
            raise ValueError("write_color needs non-empty JPEG bytes")
        t = int(t_sensor_ns)
        if self._last_color_t is not None and t < self._last_color_t:
            raise ValueError(f"colour t_sensor_ns went backwards: {t} after {self._last_color_t}")
        if self._ch_color is None:
            schema = self._mcap.register_schema(F.SCHEMA_COLOR, "text/plain", F.COLOR_SCHEMA_TEXT)
            self._ch_color = self._mcap.register_channel(F.TOPIC_COLOR, F.ENCODING_COLOR, schema, self._meta)
        parts = F.encode_color(t, bytes(jpeg))
        self._mcap.add_message(self._ch_color, t, t, self._colors_written & 0xFFFFFFFF, parts)
        self._colors_written += 1
        self._last_color_t = t
        self._account(sum(len(p) for p in parts), t)

    def write_clock_exchange(self, exchange: ClockExchange) -> None:
        """Append one clock-sync exchange (log time = its sensor receive time ``t2``)."""
        self._check_open()
        if not isinstance(exchange, ClockExchange):
            raise ValueError(f"write_clock_exchange needs a ClockExchange, got {type(exchange).__name__}")
        t = max(exchange.t2_sensor_ns, 0)
        self._mcap.add_message(self._ch_clock, t, t, 0, [F.encode_clock_exchange(exchange)])
        self._exchanges.append(
            (exchange.t1_master_ns, exchange.t2_sensor_ns, exchange.t3_sensor_ns, exchange.t4_master_ns)
        )
        self._account(F.CLOCK_HEADER.size, t)

    def write_clock_model(self, model: ClockModel, *, t_sensor_ns: int | None = None) -> None:
        """Append a clock model fitted elsewhere (e.g. by the master over a longer window), as JSON."""
        self._check_open()
        if not isinstance(model, ClockModel):
            raise ValueError(f"write_clock_model needs a ClockModel, got {type(model).__name__}")
        t = max(int(t_sensor_ns if t_sensor_ns is not None else model.t_ref_sensor_ns), 0)
        data = json.dumps(model.to_dict()).encode()
        self._mcap.add_message(self._ch_model, t, t, 0, [data])
        self._account(len(data), t)

    def _account(self, nbytes: int, t: int) -> None:
        if self._chunk_t0 is None:
            self._chunk_t0 = t
        self._chunk_bytes += nbytes
        if self._chunk_bytes >= self._chunk_max_bytes or abs(t - self._chunk_t0) >= self._chunk_max_ns:
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress and push it to the operating system (and disk with ``fsync=True``)."""
        self._check_open()
        self._mcap.flush_chunk()
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._chunk_bytes = 0
        self._chunk_t0 = None

    # -- closing ------------------------------------------------------------------------------------------

    def close(self) -> None:
        """Write the summaries (frame index, clock exchanges), the MCAP footer, and close the file. Idempotent."""
        if self._closed:
            return
        try:
            self.flush()
            now = time.time_ns()
            t_last = self._last_t or 0
            idx = np.array(self._index, dtype="<i8").reshape(-1, 2)
            self._mcap.add_attachment(now, t_last, F.ATTACHMENT_FRAME_INDEX, F.ATTACHMENT_MEDIA_TYPE, idx.tobytes())
            exa = np.array(self._exchanges, dtype="<i8").reshape(-1, 4)
            self._mcap.add_attachment(now, t_last, F.ATTACHMENT_CLOCK_EXCHANGES, F.ATTACHMENT_MEDIA_TYPE, exa.tobytes())
            self._mcap.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        finally:
            self._closed = True
            self._file.close()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"recording {self.path} is already closed")

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        # Close properly even on an exception: everything written so far stays a complete, valid file.
        self.close()
