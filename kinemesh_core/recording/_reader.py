"""Reading recordings: a sequential MCAP scanner that survives truncation and corrupt chunks.

The scanner walks the file record by record (never trusting the summary), so a file that lost its footer
(a killed daemon) or was cut anywhere (a failed copy) is read up to the damage; a chunk whose CRC or
decompression fails is skipped and reported, and reading resumes at the next record. Intact files also have a
summary (frame index, clock exchanges) that :func:`check_recording` uses when ``verify=False``.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import struct
import zlib
from collections.abc import Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, AttachmentIndex, Channel, Footer, Header, Message, Metadata

from kinemesh_core.clock import ClockExchange, ClockModel
from kinemesh_core.recording import _format as F
from kinemesh_core.recording._types import Frame, FrameGap, RecordingContents, RecordingError, RecordingReport

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_CHUNK_FIXED = struct.Struct("<QQQII")  # start time, end time, uncompressed size, crc, compression name length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


class _Msg(NamedTuple):
    """A message as the scanner yields it; ``data`` is a zero-copy view into the decompressed chunk."""

    channel_id: int
    log_time: int
    data: memoryview | bytes


def _decompress(name: str, payload: memoryview, size: int) -> bytes | memoryview:
    if name == "lz4":
        import lz4.frame

        return bytes(lz4.frame.decompress(payload))
    if name == "zstd":
        import zstandard

        return bytes(zstandard.ZstdDecompressor().decompress(payload, max_output_size=size))
    if name == "":
        return payload
    raise ValueError(f"unsupported chunk compression {name!r}")


_MAX_RECORD = 1 << 32  # a larger record length means the bytes are garbage


@dataclass
class _ScanState:
    path: str
    size: int
    header: Header | None = None
    info: dict[str, str] = field(default_factory=dict)
    channels: dict[int, str] = field(default_factory=dict)
    complete: bool = False
    data_end: bool = False
    truncated: bool = False
    corrupt_chunks: int = 0
    intact_bytes: int = 0
    problems: list[str] = field(default_factory=list)


def _human_bytes(n: int) -> str:
    return f"{n / 1e6:.1f} MB" if n >= 1e6 else f"{n} bytes"


class _Scanner:
    """Yield ``(topic, _Msg)`` of a kinemesh MCAP file in file order; damage is recorded in ``state``."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        p = Path(path)
        if not p.exists():
            raise RecordingError(f"recording {p} does not exist")
        if p.is_dir():
            raise RecordingError(f"recording {p} is a folder, not an .mcap file")
        self.path = p
        self.state = _ScanState(str(p), p.stat().st_size)

    def _where(self, offset: int) -> str:
        return f"at byte {offset} of {self.state.size}"

    def messages(self) -> Generator[tuple[str, _Msg], None, None]:
        st = self.state
        with open(self.path, "rb") as f:
            magic = f.read(8)
            if len(magic) == 0:
                raise RecordingError(f"recording {self.path} is empty (0 bytes)")
            if magic != MCAP_MAGIC:
                if MCAP_MAGIC.startswith(magic):
                    st.truncated = True
                    st.problems.append(f"{self.path.name} is truncated inside the file header; it holds no frames")
                    return
                raise RecordingError(f"{self.path} is not an MCAP recording (its first bytes are {magic[:8]!r})")
            offset = 8
            while True:
                head = f.read(_RECORD_HEAD.size)
                if len(head) < _RECORD_HEAD.size:
                    self._truncated(offset, "between records")
                    return
                opcode, length = _RECORD_HEAD.unpack(head)
                if length > _MAX_RECORD or opcode == 0:
                    st.problems.append(
                        f"{self.path.name} is corrupt {self._where(offset)} (a record of {length} bytes, "
                        f"opcode {opcode:#x}); nothing after it can be read"
                    )
                    st.truncated = True
                    return
                if offset + 9 + length > st.size:
                    what = "inside a chunk of frames" if opcode == Opcode.CHUNK else "inside a record"
                    self._truncated(offset, what)
                    return
                body = f.read(length)
                rec_end = offset + 9 + length
                if opcode == Opcode.CHUNK:
                    yield from self._chunk(body, offset)
                else:
                    try:
                        item = self._small_record(opcode, body, length, f)
                    except RecordingError:
                        raise
                    except (McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
                        st.problems.append(
                            f"{self.path.name} has a corrupt record {self._where(offset)} "
                            f"({type(exc).__name__}: {exc}); skipped"
                        )
                        item = None
                    if item == "end":
                        return
                    if isinstance(item, tuple):
                        yield item
                offset = rec_end
                st.intact_bytes = offset

    def _small_record(
        self, opcode: int, body: bytes, length: int, f: io.BufferedReader
    ) -> tuple[str, _Msg] | str | None:
        """Parse one record outside a chunk; returns a message to yield, ``"end"`` after the footer, or None."""
        st = self.state
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.MESSAGE:
            m = Message.read(stream, length)
            topic = st.channels.get(m.channel_id)
            return None if topic is None else (topic, _Msg(m.channel_id, m.log_time, m.data))
        if opcode == Opcode.CHANNEL:
            ch = Channel.read(stream)
            st.channels[ch.id] = ch.topic
        elif opcode == Opcode.HEADER:
            st.header = Header.read(stream)
            if st.header.profile != F.MCAP_PROFILE:
                raise RecordingError(
                    f"{self.path} is an MCAP file but not a kinemesh recording "
                    f"(profile {st.header.profile!r}, expected {F.MCAP_PROFILE!r})"
                )
        elif opcode == Opcode.METADATA:
            md = Metadata.read(stream)
            if md.name == F.RECORDING_METADATA_NAME:
                st.info = dict(md.metadata)
                v = st.info.get("format_version", "?")
                if v != str(F.FORMAT_VERSION):
                    raise RecordingError(
                        f"{self.path} has recording format version {v}; this kinemesh reads version "
                        f"{F.FORMAT_VERSION} (upgrade kinemesh)"
                    )
        elif opcode == Opcode.DATA_END:
            st.data_end = True
        elif opcode == Opcode.FOOTER:
            Footer.read(stream)
            rec_end = f.tell()
            tail = f.read(8)
            if tail == MCAP_MAGIC:
                st.complete = True
                st.intact_bytes = rec_end + 8
            else:
                st.intact_bytes = rec_end
                st.problems.append(f"{self.path.name} lacks its closing magic bytes (the copy was cut short)")
                st.truncated = True
            return "end"
        return None

    def _truncated(self, offset: int, what: str) -> None:
        st = self.state
        st.truncated = True
        if st.data_end:
            st.problems.append(
                f"{self.path.name} lost part of its summary {self._where(offset)}; all frames are intact"
            )
        else:
            lost = st.size - offset
            st.problems.append(
                f"{self.path.name} is truncated {self._where(offset)} {what} ({_human_bytes(lost)} unreadable)"
            )

    def _chunk(self, body: bytes, offset: int) -> Iterator[tuple[str, _Msg]]:
        """Messages of one chunk record; a chunk that fails any check is skipped whole and reported."""
        st = self.state
        try:
            out = self._parse_chunk(memoryview(body))
        except Exception as exc:  # CRC mismatch, bad lz4/zstd stream, malformed records
            st.corrupt_chunks += 1
            st.problems.append(
                f"{self.path.name} has a corrupt chunk {self._where(offset)} ({type(exc).__name__}: {exc}); "
                "its frames were skipped"
            )
            return
        yield from out

    def _parse_chunk(self, mv: memoryview) -> list[tuple[str, _Msg]]:
        _t0, _t1, usize, crc, name_len = _CHUNK_FIXED.unpack_from(mv, 0)
        p = _CHUNK_FIXED.size
        name = bytes(mv[p : p + name_len]).decode()
        p += name_len
        (dlen,) = struct.unpack_from("<Q", mv, p)
        p += 8
        if p + dlen > len(mv):
            raise ValueError(f"chunk payload of {dlen} bytes overruns its record")
        raw = _decompress(name, mv[p : p + dlen], usize)
        if len(raw) != usize:
            raise ValueError(f"chunk decompressed to {len(raw)} bytes, its header says {usize}")
        if crc != 0 and zlib.crc32(raw) != crc:
            raise ValueError("chunk CRC mismatch")
        rv = memoryview(raw)
        out: list[tuple[str, _Msg]] = []
        pos, n = 0, len(rv)
        channels = self.state.channels
        while pos < n:
            op, ln = _RECORD_HEAD.unpack_from(rv, pos)
            end = pos + 9 + ln
            if end > n:
                raise ValueError("a record overruns its chunk")
            if op == Opcode.MESSAGE:
                ch, _seq, log_time, _pub = _MESSAGE_HEAD.unpack_from(rv, pos + 9)
                topic = channels.get(ch)
                if topic is not None:
                    out.append((topic, _Msg(ch, log_time, rv[pos + 9 + _MESSAGE_HEAD.size : end])))
            elif op == Opcode.CHANNEL:
                c = Channel.read(ReadDataStream(io.BytesIO(bytes(rv[pos + 9 : end]))))
                channels[c.id] = c.topic
            pos = end
        return out


def _frame_from(msg: _Msg, sensor_id: str, capture: str) -> Frame:
    fi, ts, depth, ir, color = F.decode_frame(msg.data)
    return Frame(sensor_id, capture, fi, ts, depth, ir, color)


def _ids(st: _ScanState, path: Path) -> tuple[str, str]:
    sensor_id = st.info.get("sensor_id")
    capture = st.info.get("capture")
    if sensor_id is None or capture is None:
        raise RecordingError(f"{path} has no kinemesh recording metadata (sensor id, capture)")
    return sensor_id, capture


def iter_frames(path: str | os.PathLike[str], *, strict: bool = False) -> Generator[Frame, None, None]:
    """Frames of one recording, lazily, in file order (= sensor-time order).

    A damaged file yields every intact frame, then logs a warning (``strict=True``: raises
    :class:`RecordingError` at the damage instead). Memory: one decompressed chunk (~2 MB) at a time.
    """
    sc = _Scanner(path)
    ids: tuple[str, str] | None = None
    for topic, msg in sc.messages():
        if topic != F.TOPIC_FRAMES:
            continue
        if ids is None:
            ids = _ids(sc.state, sc.path)
        try:
            yield _frame_from(msg, *ids)
        except ValueError as exc:
            sc.state.problems.append(f"{sc.path.name}: a frame message is malformed ({exc}); skipped")
    if sc.state.problems:
        if strict:
            raise RecordingError("; ".join(sc.state.problems))
        log.warning("%s", "; ".join(sc.state.problems))


def iter_color(path: str | os.PathLike[str]) -> Generator[tuple[int, bytes], None, None]:
    """``(t_sensor_ns, jpeg)`` of every colour image of the ``/kinemesh/color`` channel, in file order.

    Files written before that channel existed have none (their colour sits in the frames' own slot).
    """
    sc = _Scanner(path)
    for topic, msg in sc.messages():
        if topic != F.TOPIC_COLOR:
            continue
        try:
            yield F.decode_color(msg.data)
        except ValueError as exc:
            sc.state.problems.append(f"{sc.path.name}: a colour message is malformed ({exc}); skipped")
    if sc.state.problems:
        log.warning("%s", "; ".join(sc.state.problems))


def read_clock_exchanges(path: str | os.PathLike[str]) -> tuple[ClockExchange, ...]:
    """All clock-sync exchanges in a recording (from its summary when intact, else by scanning)."""
    arr = _summary_attachment(Path(path), F.ATTACHMENT_CLOCK_EXCHANGES)
    if arr is not None:
        return tuple(ClockExchange(*map(int, row)) for row in arr.reshape(-1, 4))
    return tuple(_scan_clock(path)[0])


def read_clock_models(path: str | os.PathLike[str]) -> tuple[ClockModel, ...]:
    """Clock models stored in a recording by its writer (often none)."""
    return tuple(_scan_clock(path)[1])


def _scan_clock(path: str | os.PathLike[str]) -> tuple[list[ClockExchange], list[ClockModel]]:
    sc = _Scanner(path)
    exchanges: list[ClockExchange] = []
    models: list[ClockModel] = []
    for topic, msg in sc.messages():
        if topic == F.TOPIC_CLOCK_EXCHANGE:
            try:
                exchanges.append(F.decode_clock_exchange(msg.data))
            except ValueError:
                continue
        elif topic == F.TOPIC_CLOCK_MODEL:
            try:
                models.append(ClockModel.from_dict(json.loads(bytes(msg.data))))
            except (ValueError, TypeError):
                continue
    return exchanges, models


# -- summary (fast path for intact files) ------------------------------------------------------------------


def _read_summary_attachments(path: Path) -> dict[str, bytes] | None:
    """Attachments listed in the summary of a complete file, or None when the footer/summary is unusable."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            if size < 8 + 29 + 8:
                return None
            f.seek(size - 8 - 29)
            tail = f.read(29 + 8)
            if tail[-8:] != MCAP_MAGIC:
                return None
            opcode, length = _RECORD_HEAD.unpack_from(tail, 0)
            if opcode != Opcode.FOOTER or length != 20:
                return None
            footer = Footer.read(ReadDataStream(io.BytesIO(tail[9:29])))
            if footer.summary_start == 0:
                return None
            f.seek(footer.summary_start)
            summary = f.read(size - 8 - 29 - footer.summary_start)
            if footer.summary_crc != 0:
                crc = zlib.crc32(summary)
                crc = zlib.crc32(tail[:25], crc)  # opcode, length, summary_start, summary_offset_start
                if crc != footer.summary_crc:
                    return None
            out: dict[str, bytes] = {}
            pos = 0
            while pos + 9 <= len(summary):
                op, ln = _RECORD_HEAD.unpack_from(summary, pos)
                if op == Opcode.ATTACHMENT_INDEX:
                    ai = AttachmentIndex.read(ReadDataStream(io.BytesIO(summary[pos + 9 : pos + 9 + ln])))
                    f.seek(ai.offset)
                    raw = f.read(ai.length)
                    (crc_att,) = struct.unpack_from("<I", raw, len(raw) - 4)
                    if crc_att != 0 and zlib.crc32(raw[9:-4]) != crc_att:
                        return None  # damaged summary data: the caller scans the file instead
                    att = Attachment.read(ReadDataStream(io.BytesIO(raw[9:])))
                    out[att.name] = att.data
                pos += 9 + ln
            return out
    except (OSError, ValueError, struct.error, UnicodeDecodeError):
        return None


def _summary_attachment(path: Path, name: str) -> np.ndarray | None:
    if not path.is_file():
        raise RecordingError(f"recording {path} does not exist")
    atts = _read_summary_attachments(path)
    if atts is None or name not in atts:
        return None
    return np.frombuffer(atts[name], dtype="<i8").astype(np.int64)


def read_frame_index(path: str | os.PathLike[str]) -> np.ndarray:
    """(n, 2) int64 (frame_index, t_sensor_ns) of every frame (summary when intact, else a scan)."""
    p = Path(path)
    arr = _summary_attachment(p, F.ATTACHMENT_FRAME_INDEX)
    if arr is not None:
        return arr.reshape(-1, 2)
    sc = _Scanner(p)
    rows = [F.peek_frame_header(m.data) for t, m in sc.messages() if t == F.TOPIC_FRAMES]
    return np.array(rows, dtype=np.int64).reshape(-1, 2)


# -- checks --------------------------------------------------------------------------------------------------


def _gaps(index: np.ndarray) -> tuple[tuple[FrameGap, ...], int, int]:
    if index.shape[0] < 2:
        return (), 0, 0
    fi = index[:, 0]
    d = np.diff(fi)
    gaps = tuple(FrameGap(int(fi[i]), int(d[i] - 1)) for i in np.flatnonzero(d > 1))
    out_of_order = int(np.sum(d <= 0) + np.sum(np.diff(index[:, 1]) < 0))
    return gaps, int(sum(g.missing for g in gaps)), out_of_order


def check_recording(path: str | os.PathLike[str], *, verify: bool = True, sha256: bool = False) -> RecordingReport:
    """Check one recording and describe it; never raises for a damaged file (see ``error``/``problems``).

    Parameters
    ----------
    verify : read every chunk (CRCs, decompression, every frame header). ``False`` trusts the summary of a
        complete file (instant); damaged files are always scanned.
    sha256 : also hash the whole file.
    """
    p = Path(path)
    size = p.stat().st_size if p.is_file() else 0
    digest = None
    if sha256 and p.is_file():
        h = hashlib.sha256()
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        digest = h.hexdigest()
    try:
        if not verify:
            fast = _fast_report(p, size, digest)
            if fast is not None:
                return fast
        return _scan_report(p, size, digest)
    except RecordingError as exc:
        return RecordingReport(path=str(p), size_bytes=size, error=str(exc), sha256=digest)


def _fast_report(p: Path, size: int, digest: str | None) -> RecordingReport | None:
    atts = _read_summary_attachments(p)
    if atts is None or F.ATTACHMENT_FRAME_INDEX not in atts:
        return None
    # Header + metadata come first: read them with the scanner, stopping at the first message.
    sc = _Scanner(p)
    it = sc.messages()
    for _ in it:
        break
    it.close()
    sensor_id, capture = _ids(sc.state, p)
    index = np.frombuffer(atts[F.ATTACHMENT_FRAME_INDEX], "<i8").astype(np.int64).reshape(-1, 2)
    n_ex = len(atts.get(F.ATTACHMENT_CLOCK_EXCHANGES, b"")) // 32
    gaps, dropped, ooo = _gaps(index)
    problems = []
    if ooo:
        problems.append(f"{p.name}: {ooo} frames have a frame index or timestamp that goes backwards")
    return RecordingReport(
        path=str(p),
        size_bytes=size,
        sensor_id=sensor_id,
        capture=capture,
        format_version=int(sc.state.info.get("format_version", "0")),
        software=sc.state.info.get("software"),
        compression=sc.state.info.get("compression"),
        complete=True,
        verified=False,
        n_frames=int(index.shape[0]),
        first_frame_index=int(index[0, 0]) if len(index) else None,
        last_frame_index=int(index[-1, 0]) if len(index) else None,
        dropped_frames=dropped,
        gaps=gaps,
        t_first_sensor_ns=int(index[0, 1]) if len(index) else None,
        t_last_sensor_ns=int(index[-1, 1]) if len(index) else None,
        n_clock_exchanges=n_ex,
        out_of_order=ooo,
        intact_bytes=size,
        problems=tuple(problems),
        sha256=digest,
    )


@dataclass
class _Collected:
    frames: list[Frame] = field(default_factory=list)
    exchanges: list[ClockExchange] = field(default_factory=list)
    models: list[ClockModel] = field(default_factory=list)


def _scan_report(p: Path, size: int, digest: str | None, collect: _Collected | None = None) -> RecordingReport:
    """Scan the whole file for its report; with ``collect``, also keep every frame, exchange and model."""
    sc = _Scanner(p)
    rows: list[tuple[int, int]] = []
    n_ir = n_col = n_ex = n_models = 0
    for topic, msg in sc.messages():
        if topic == F.TOPIC_FRAMES:
            try:
                fi, ts, depth, ir, col = F.decode_frame(msg.data)
            except ValueError as exc:
                sc.state.problems.append(f"{p.name}: a frame message is malformed ({exc}); skipped")
                continue
            rows.append((fi, ts))
            n_ir += ir is not None
            n_col += col is not None
            if collect is not None:
                collect.frames.append(Frame(*_ids(sc.state, p), fi, ts, depth, ir, col))
        elif topic == F.TOPIC_CLOCK_EXCHANGE:
            n_ex += 1
            if collect is not None:
                try:
                    collect.exchanges.append(F.decode_clock_exchange(msg.data))
                except ValueError as exc:
                    sc.state.problems.append(f"{p.name}: a clock exchange is malformed ({exc}); skipped")
        elif topic == F.TOPIC_CLOCK_MODEL:
            n_models += 1
            if collect is not None:
                try:
                    collect.models.append(ClockModel.from_dict(json.loads(bytes(msg.data))))
                except (ValueError, TypeError) as exc:
                    sc.state.problems.append(f"{p.name}: a stored clock model is malformed ({exc}); skipped")
    st = sc.state
    index = np.array(rows, dtype=np.int64).reshape(-1, 2)
    gaps, dropped, ooo = _gaps(index)
    problems = list(st.problems)
    if ooo:
        problems.append(f"{p.name}: {ooo} frames have a frame index or timestamp that goes backwards")
    if not st.complete and not st.truncated:
        problems.append(f"{p.name} ends without its MCAP footer")
    if st.truncated and not st.data_end and rows:
        dur = (index[-1, 1] - index[0, 1]) / 1e9
        problems.append(
            f"{p.name}: frames up to frame {index[-1, 0]} ({len(rows)} frames, {dur:.1f} s) are intact and usable"
        )
    sensor_id = st.info.get("sensor_id")
    capture = st.info.get("capture")
    return RecordingReport(
        path=str(p),
        size_bytes=size,
        sensor_id=sensor_id,
        capture=capture,
        format_version=int(st.info["format_version"]) if "format_version" in st.info else None,
        software=st.info.get("software"),
        compression=st.info.get("compression"),
        complete=st.complete,
        truncated=st.truncated or not st.complete,
        corrupt_chunks=st.corrupt_chunks,
        verified=True,
        n_frames=len(rows),
        n_frames_with_ir=n_ir,
        n_frames_with_color=n_col,
        first_frame_index=int(index[0, 0]) if rows else None,
        last_frame_index=int(index[-1, 0]) if rows else None,
        dropped_frames=dropped,
        gaps=gaps,
        t_first_sensor_ns=int(index[0, 1]) if rows else None,
        t_last_sensor_ns=int(index[-1, 1]) if rows else None,
        n_clock_exchanges=n_ex,
        n_clock_models=n_models,
        out_of_order=ooo,
        intact_bytes=st.intact_bytes,
        problems=tuple(problems),
        sha256=digest,
    )


def read_recording(path: str | os.PathLike[str]) -> RecordingContents:
    """Load a whole recording in memory (frames, clock exchanges and models, and its verified report) in one pass.

    For tests and short clips; stream long takes with :func:`iter_frames`. Raises :class:`RecordingError` when
    the file cannot be read at all; a damaged file gives what is intact (see ``report.problems``).
    """
    p = Path(path)
    collected = _Collected()
    report = _scan_report(p, p.stat().st_size if p.is_file() else 0, None, collected)
    return RecordingContents(tuple(collected.frames), tuple(collected.exchanges), tuple(collected.models), report)
