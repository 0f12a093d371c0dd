"""On-disk constants and the binary layout of kinemesh messages inside MCAP (see docs/recording_format.md).

All integers are little-endian. A frame message is a fixed 48-byte header followed by the depth image,
the IR image (optional) and the colour JPEG (optional), back to back::

    offset size  field
    0      4     magic b"KMF1"
    4      2     header_size (uint16, = 48; readers skip to this offset, so the header can grow)
    6      2     flags (uint16): bit 0 = IR present, bit 1 = colour present
    8      8     frame_index (int64, the device's frame counter)
    16     8     t_sensor_ns (int64, the sensor's own clock)
    24     2     depth width  (uint16)    26  2  depth height (uint16)
    28     2     IR width     (uint16)    30  2  IR height    (uint16)  (0 when absent)
    32     4     depth bytes  (uint32, = 2*W*H)
    36     4     IR bytes     (uint32)
    40     4     colour bytes (uint32)
    44     4     reserved (0)

A clock-exchange message is ``b"KMC1"``, uint16 header_size (= 40), uint16 flags (0), then t1, t2, t3, t4 as int64.
"""

from __future__ import annotations

import struct

import numpy as np

from kinemesh_core.clock import ClockExchange

FORMAT_VERSION = 1
MCAP_PROFILE = "kinemesh"
RECORDING_METADATA_NAME = "kinemesh.recording"

TOPIC_FRAMES = "/kinemesh/frames"
TOPIC_CLOCK_EXCHANGE = "/kinemesh/clock/exchange"
TOPIC_CLOCK_MODEL = "/kinemesh/clock/model"
TOPIC_COLOR = "/kinemesh/color"

ENCODING_FRAME = "kinemesh.frame.v1"
ENCODING_CLOCK_EXCHANGE = "kinemesh.clock_exchange.v1"
ENCODING_COLOR = "kinemesh.color.v1"
ENCODING_JSON = "json"

SCHEMA_FRAME = "kinemesh.Frame"
SCHEMA_CLOCK_EXCHANGE = "kinemesh.ClockExchange"
SCHEMA_COLOR = "kinemesh.Color"

# Written by RecordingWriter.close(): summaries that make reading an intact file cheap.
ATTACHMENT_FRAME_INDEX = "kinemesh.frame_index.i64"  # (n, 2) int64: frame_index, t_sensor_ns
ATTACHMENT_CLOCK_EXCHANGES = "kinemesh.clock_exchanges.i64"  # (n, 4) int64: t1, t2, t3, t4
ATTACHMENT_MEDIA_TYPE = "application/x-kinemesh-int64-le"

FRAME_MAGIC = b"KMF1"
CLOCK_MAGIC = b"KMC1"
FRAME_HEADER = struct.Struct("<4sHHqqHHHHIIII")
CLOCK_HEADER = struct.Struct("<4sHHqqqq")
COLOR_MAGIC = b"KMJ1"
COLOR_HEADER = struct.Struct("<4sHHqII")
FLAG_IR = 1
FLAG_COLOR = 2

assert FRAME_HEADER.size == 48
assert CLOCK_HEADER.size == 40
assert COLOR_HEADER.size == 24

FRAME_SCHEMA_TEXT = (__doc__ or "").encode()
# The module docstring is the frame schema stored in every file; the colour message (channel ``/kinemesh/color``:
# colour images with their own exposure time) has its own, shorter one.
COLOR_SCHEMA_TEXT = (
    b'colour message: b"KMJ1", uint16 header_size (24), uint16 flags (0), int64 t_sensor_ns, uint32 JPEG bytes, '
    b"uint32 reserved, then the JPEG (little-endian; docs/recording_format.md)"
)


class FormatError(ValueError):
    """A message or file that does not follow the kinemesh recording format."""


def encode_frame(
    frame_index: int,
    t_sensor_ns: int,
    depth_mm: np.ndarray,
    ir: np.ndarray | None,
    color_jpeg: bytes | None,
) -> bytes:
    """Serialise one frame (arrays already validated as 2-D uint16)."""
    return b"".join(encode_frame_parts(frame_index, t_sensor_ns, depth_mm, ir, color_jpeg))


def encode_frame_parts(
    frame_index: int,
    t_sensor_ns: int,
    depth_mm: np.ndarray,
    ir: np.ndarray | None,
    color_jpeg: bytes | None,
) -> list[bytes]:
    """The frame message as a list of byte strings (header, depth, IR, colour) to be joined by the writer."""
    h, w = depth_mm.shape
    depth_b = np.ascontiguousarray(depth_mm, dtype="<u2").tobytes()
    flags = 0
    ir_b = b""
    ih = iw = 0
    if ir is not None:
        flags |= FLAG_IR
        ih, iw = ir.shape
        ir_b = np.ascontiguousarray(ir, dtype="<u2").tobytes()
    col_b = b""
    if color_jpeg is not None:
        flags |= FLAG_COLOR
        col_b = bytes(color_jpeg)
    header = FRAME_HEADER.pack(
        FRAME_MAGIC,
        FRAME_HEADER.size,
        flags,
        frame_index,
        t_sensor_ns,
        w,
        h,
        iw,
        ih,
        len(depth_b),
        len(ir_b),
        len(col_b),
        0,
    )
    return [header, depth_b, ir_b, col_b]


def decode_frame(data: bytes | memoryview) -> tuple[int, int, np.ndarray, np.ndarray | None, bytes | None]:
    """Parse a frame message into (frame_index, t_sensor_ns, depth (H, W) uint16, IR or None, JPEG or None).

    The arrays are read-only views of ``data`` (no copy).
    """
    if len(data) < FRAME_HEADER.size:
        raise FormatError(f"frame message is {len(data)} bytes, shorter than its {FRAME_HEADER.size}-byte header")
    magic, hsize, flags, fi, ts, w, h, iw, ih, nd, ni, nc, _ = FRAME_HEADER.unpack_from(data, 0)
    if magic != FRAME_MAGIC:
        raise FormatError(f"frame message starts with {magic!r}, expected {FRAME_MAGIC!r}")
    if hsize < FRAME_HEADER.size:
        raise FormatError(f"frame header_size {hsize} is below {FRAME_HEADER.size}")
    if nd != 2 * w * h or ni != 2 * iw * ih:
        raise FormatError(f"frame {fi}: image sizes {w}x{h}/{iw}x{ih} disagree with byte counts {nd}/{ni}")
    if len(data) != hsize + nd + ni + nc:
        raise FormatError(f"frame {fi}: message is {len(data)} bytes, header announces {hsize + nd + ni + nc}")
    depth = np.frombuffer(data, dtype="<u2", count=w * h, offset=hsize).reshape(h, w).astype(np.uint16, copy=False)
    ir = None
    if flags & FLAG_IR:
        ir = np.frombuffer(data, dtype="<u2", count=iw * ih, offset=hsize + nd).reshape(ih, iw)
        ir = ir.astype(np.uint16, copy=False)
    color = None
    if flags & FLAG_COLOR:
        color = bytes(memoryview(data)[hsize + nd + ni : hsize + nd + ni + nc])
    return int(fi), int(ts), depth, ir, color


def peek_frame_header(data: bytes | memoryview) -> tuple[int, int]:
    """(frame_index, t_sensor_ns) of a frame message without decoding its images."""
    if len(data) < FRAME_HEADER.size or data[:4] != FRAME_MAGIC:
        raise FormatError("not a kinemesh frame message")
    _, _, _, fi, ts, *_ = FRAME_HEADER.unpack_from(data, 0)
    return int(fi), int(ts)


def encode_clock_exchange(ex: ClockExchange) -> bytes:
    return CLOCK_HEADER.pack(
        CLOCK_MAGIC, CLOCK_HEADER.size, 0, ex.t1_master_ns, ex.t2_sensor_ns, ex.t3_sensor_ns, ex.t4_master_ns
    )


def decode_clock_exchange(data: bytes | memoryview) -> ClockExchange:
    if len(data) < CLOCK_HEADER.size or data[:4] != CLOCK_MAGIC:
        raise FormatError(f"clock exchange message of {len(data)} bytes is malformed")
    _, _, _, t1, t2, t3, t4 = CLOCK_HEADER.unpack_from(data, 0)
    return ClockExchange(int(t1), int(t2), int(t3), int(t4))


def encode_color(t_sensor_ns: int, jpeg: bytes) -> list[bytes]:
    """A colour message as (header, JPEG) parts."""
    return [COLOR_HEADER.pack(COLOR_MAGIC, COLOR_HEADER.size, 0, t_sensor_ns, len(jpeg), 0), bytes(jpeg)]


def decode_color(data: bytes | memoryview) -> tuple[int, bytes]:
    """Parse a colour message into (t_sensor_ns, JPEG bytes)."""
    if len(data) < COLOR_HEADER.size or bytes(data[:4]) != COLOR_MAGIC:
        raise FormatError(f"colour message of {len(data)} bytes is malformed")
    _, hsize, _, ts, n, _ = COLOR_HEADER.unpack_from(data, 0)
    if hsize < COLOR_HEADER.size or len(data) != hsize + n:
        raise FormatError(f"colour message is {len(data)} bytes, its header announces {hsize + n}")
    return int(ts), bytes(memoryview(data)[hsize : hsize + n])
