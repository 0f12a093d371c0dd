"""A small MCAP writer that copies frame bytes as little as possible.

Why not ``mcap.writer.Writer``: it registers schemas and channels *inside* the first chunk, so a damaged
first chunk would orphan every later message of a crashed file; here they are written in the data section
before any chunk (the spec allows it), so each chunk decodes on its own. It also builds each chunk in a
growing ``BytesIO`` and copies it three to four times; this writer keeps the open chunk as a list of byte
strings, joins it once, compresses it and writes header and payload straight to the file
(``benchmarks/recording_throughput.py`` compares the two). Small records (header, schemas, channels, indexes, summary, footer) reuse the ``mcap.records``
classes; the output is a standard chunked, indexed MCAP file (tests read it with ``mcap.reader.make_reader``).
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from collections.abc import Callable, Sequence
from typing import IO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_PREFIX = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start time, end time, uncompressed size, crc


def _compressor(name: str) -> Callable[[bytes], bytes] | None:
    if name == "lz4":
        import lz4.frame

        return lambda b: bytes(lz4.frame.compress(b))
    if name == "zstd":
        import zstandard

        c = zstandard.ZstdCompressor(level=3)
        return c.compress
    if name == "":
        return None
    raise ValueError(f"unknown MCAP chunk compression {name!r}")


class LowCopyMcapWriter:
    """Chunked, indexed MCAP output to a binary file; see the module docstring."""

    def __init__(self, file: IO[bytes], compression: str) -> None:
        self._f = file
        self._compression = compression
        self._compress = _compressor(compression)
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = defaultdict(int)
        self._n_messages = 0
        self._t_start = 0
        self._t_end = 0
        self._reset_chunk()

    def _reset_chunk(self) -> None:
        self._parts: list[bytes] = []
        self._chunk_len = 0
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_t0 = 0
        self._chunk_t1 = 0

    @property
    def chunk_bytes(self) -> int:
        """Uncompressed bytes in the open chunk."""
        return self._chunk_len

    def _write_record(self, rec: Header | Schema | Channel | Metadata | Attachment | DataEnd) -> tuple[int, int]:
        b = RecordBuilder()
        rec.write(b)
        data = b.end()
        offset = self._f.tell()
        self._f.write(data)
        return offset, len(data)

    def start(self, profile: str, library: str) -> None:
        self._f.write(MCAP_MAGIC)
        self._write_record(Header(profile=profile, library=library))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset, length = self._write_record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        s = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(s)
        self._write_record(s)
        return s.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        c = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata),
        )
        self._channels.append(c)
        self._write_record(c)
        return c.id

    def add_message(self, channel_id: int, log_time: int, publish_time: int, sequence: int, parts: list[bytes]) -> None:
        """Append one message whose payload is ``b"".join(parts)`` (the parts are not copied until the chunk closes)."""
        size = sum(len(p) for p in parts)
        prefix = _MESSAGE_PREFIX.pack(Opcode.MESSAGE, 22 + size, channel_id, sequence, log_time, publish_time)
        if not self._parts:
            self._chunk_t0 = self._chunk_t1 = log_time
        else:
            self._chunk_t0 = min(self._chunk_t0, log_time)
            self._chunk_t1 = max(self._chunk_t1, log_time)
        if self._n_messages == 0:
            self._t_start = self._t_end = log_time
        else:
            self._t_start = min(self._t_start, log_time)
            self._t_end = max(self._t_end, log_time)
        self._chunk_index.setdefault(channel_id, []).append((log_time, self._chunk_len))
        self._parts.append(prefix)
        self._parts.extend(parts)
        self._chunk_len += len(prefix) + size
        self._message_counts[channel_id] += 1
        self._n_messages += 1

    def flush_chunk(self) -> None:
        """Write the open chunk (if any) and its message indexes to the file."""
        if not self._parts:
            return
        raw = b"".join(self._parts)
        crc = zlib.crc32(raw)
        payload = self._compress(raw) if self._compress is not None else raw
        name = self._compression.encode()
        start = self._f.tell()
        body_len = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(payload)
        head = _CHUNK_HEAD.pack(Opcode.CHUNK, body_len, self._chunk_t0, self._chunk_t1, len(raw), crc)
        self._f.write(head + struct.pack("<I", len(name)) + name + struct.pack("<Q", len(payload)))
        self._f.write(payload)
        chunk_length = 9 + body_len
        idx_start = self._f.tell()
        b = RecordBuilder()
        offsets: dict[int, int] = {}
        for ch, recs in self._chunk_index.items():
            offsets[ch] = idx_start + b.count
            MessageIndex(channel_id=ch, records=recs).write(b)
        index_bytes = b.end()
        self._f.write(index_bytes)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_t0,
                message_end_time=self._chunk_t1,
                chunk_start_offset=start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=len(index_bytes),
                compression=self._compression,
                compressed_size=len(payload),
                uncompressed_size=len(raw),
            )
        )
        self._reset_chunk()

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self.flush_chunk()
        att = Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data)
        offset, length = self._write_record(att)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                log_time=log_time,
                create_time=create_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    def finish(self) -> None:
        """Close the last chunk, write DataEnd, the summary section, the footer and the closing magic."""
        self.flush_chunk()
        self._write_record(DataEnd(data_section_crc=0))
        summary_start = self._f.tell()
        b = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(
            opcode: Opcode,
            records: Sequence[Schema | Channel | Statistics | ChunkIndex | AttachmentIndex | MetadataIndex],
        ) -> None:
            if not records:
                return
            g0 = b.count
            for r in records:
                r.write(b)
            offsets.append(
                SummaryOffset(group_opcode=opcode, group_start=summary_start + g0, group_length=b.count - g0)
            )

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        stats = Statistics(
            message_count=self._n_messages,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._t_start,
            message_end_time=self._t_end,
            channel_message_counts=dict(self._message_counts),
        )
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._f.write(summary)
        fb = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(fb)
        self._f.write(fb.end())
        self._f.write(MCAP_MAGIC)
