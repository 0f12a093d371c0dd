"""The daemon ↔ master protocol, versioned in this one module.

Every HTTP request from the master carries ``X-Kinemesh-Protocol: <PROTOCOL_VERSION>`` and
``Authorization: Bearer <token>``. A daemon refuses any other version with HTTP 409 and a message naming both
versions; the master refuses a daemon whose ``/api/v1/status`` (or ``/api/v1/health``) reports another version.
UDP sync packets carry the version too; a daemon answers an authentic packet of another version with a ``REJECT``
packet naming its own, so the master can report the mismatch instead of timing out.

HTTP endpoints (daemon; all under ``/api/v1``; all but ``health`` need the token):

==========================  ======  ===============================================================
path                        method  body → answer
==========================  ======  ===============================================================
``/health``                 GET     → :class:`Health` (no token: a minimal liveness probe)
``/status``                 GET     → :class:`DaemonStatus`
``/configure``              POST    :class:`ConfigureRequest` → :class:`DaemonStatus`
``/captures/start``         POST    :class:`CaptureStartRequest` → :class:`CaptureStartResponse`
``/captures/stop``          POST    :class:`CaptureStopRequest` → :class:`CaptureStopResponse`
``/captures``               GET     → :class:`CaptureList`
``/captures/{name}/file``   GET     the capture's MCAP file; ``Range: bytes=a-b`` answers 206
``/preview`` (WebSocket)    WS      master sends :class:`PreviewSubscribe` (JSON text); daemon sends
                                    binary preview messages (:func:`encode_preview`)
==========================  ======  ===============================================================

UDP sync (PTP-like, ``docs/daemon.md``): the master sends ``SYNC`` stamped ``t1`` on its clock; the daemon stamps
``t2`` on receipt and ``t3`` just before it replies, both on the daemon's clock; the master stamps ``t4`` on
receipt. The next ``SYNC`` carries the previous exchange's ``t4`` (a follow-up) so the daemon can write complete
exchanges into its recording for the pipeline's own clock fit.

Every sync packet ends with an HMAC-SHA256 (:func:`sync_key` of the daemon's token) over all bytes before it, and
carries the master's random ``session`` (one per sync client) and an increasing ``seq``; each side drops a packet
whose MAC does not verify (forged) or whose ``(session, seq)`` it has already seen (replayed), counts it and never
applies it. Replies echo the daemon's random boot ``epoch``; the daemon records a follow-up exchange only from a
packet carrying its current epoch, so packets captured before a daemon restart cannot feed its recordings.

Units: every timestamp, offset and delay on the wire is an int64 number of nanoseconds and says so in its name
(``*_ns``); drift is in ppm, rates in Hz; only durations of the daemon's own (uptime, timeouts) are float seconds.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import re
import struct
from dataclasses import dataclass
from enum import Enum, StrEnum
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

#: v3: sync packets are authenticated (HMAC-SHA256 with the daemon token, session + sequence against replay) and
#: the status reports refused sync packets and the capture's last alert. v2: times are int ns throughout.
PROTOCOL_VERSION = 3
PROTOCOL_HEADER = "X-Kinemesh-Protocol"
API_PREFIX = "/api/v1"

#: Largest request body a daemon accepts (bytes); requests are small JSON documents.
MAX_REQUEST_BYTES = 64 * 1024
#: Largest text message the daemon accepts on the preview WebSocket (bytes).
MAX_WS_MESSAGE_BYTES = 4 * 1024

#: Capture names: a safe file-name component (no separators, no leading dot).
CAPTURE_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
#: Sensor ids: same rule, shorter.
SENSOR_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$")


def valid_capture_name(name: str) -> bool:
    """Whether ``name`` is a capture name a daemon accepts (no path separators, no ``..``)."""
    return bool(CAPTURE_NAME_RE.match(name)) and ".." not in name


def version_mismatch_message(*, ours: int, theirs: object, peer: str) -> str:
    """The one message both sides print when the protocol versions differ."""
    return (
        f"protocol version mismatch: this side speaks kinemesh protocol v{ours}, the {peer} speaks v{theirs}; "
        "install the same kinemesh version on the master and every daemon"
    )


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DaemonState(StrEnum):
    """What a daemon is doing."""

    starting = "starting"  # backend opening
    idle = "idle"  # streaming, not recording
    armed = "armed"  # capture accepted, waiting for its start time on the sensor clock
    recording = "recording"
    error = "error"  # backend failed; ``status.error`` says why (the daemon keeps retrying)


class Health(_Model):
    ok: bool
    protocol_version: int


class SensorDescription(_Model):
    """What the backend delivers (intrinsics as ``CameraIntrinsics.to_dict()``)."""

    model: str
    depth_width: int
    depth_height: int
    fps: float
    has_ir: bool
    has_color: bool
    depth_intrinsics: dict[str, object] | None = None
    color_intrinsics: dict[str, object] | None = None
    T_depth_color: list[list[float]] | None = None


class PreviewSettings(_Model):
    """Preview stream settings chosen by the master."""

    rate_hz: float = Field(default=2.0, gt=0.0, le=15.0)
    max_width: int = Field(default=128, ge=16, le=640)
    channels: tuple[Literal["depth", "ir", "color"], ...] = ("depth",)


class CaptureSummary(_Model):
    name: str
    state: Literal["armed", "recording", "complete", "interrupted", "failed"]
    frames_written: int
    frames_durable: int = 0  # written and flushed to the OS: survives a kill of the daemon
    reason: str = ""


class DaemonStatus(_Model):
    """``GET /api/v1/status`` (``docs/daemon.md``)."""

    protocol_version: int
    sensor_id: str
    backend: str
    state: DaemonState
    fps: float  # frames per second actually delivered by the backend over the last second
    nominal_fps: float
    frames_total: int  # frames received from the backend since the daemon started
    frames_dropped: int  # backend gaps + frames that could not be recorded
    disk_free_bytes: int
    sensor_time_ns: int  # the daemon clock when this status was made
    uptime_s: float
    sensor: SensorDescription | None = None
    capture: CaptureSummary | None = None
    last_stop_reason: str = ""
    error: str = ""
    #: Why the last capture ended by itself (disk full, write error, no word from the master); "" after a clean
    #: stop and once the next capture starts. The studio shows it as an alert.
    alert: str = ""
    sync_forged: int = 0  # sync packets whose MAC did not verify (dropped, never answered)
    sync_replayed: int = 0  # authentic sync packets seen before (dropped)


class ConfigureRequest(_Model):
    """``POST /api/v1/configure``; fields left out stay as they are. Refused (409) while recording."""

    fps: float | None = Field(default=None, gt=0.0, le=120.0)
    resolution_scale: float | None = Field(default=None, gt=0.0, le=1.0)
    color: bool | None = None
    preview: PreviewSettings | None = None


class CaptureStartRequest(_Model):
    """Start recording ``capture``. ``start_at_sensor_ns`` (from the master's clock model) lets every daemon
    start at the same instant; without it the daemon starts on receipt."""

    capture: str
    t_master_ns: int
    start_at_sensor_ns: int | None = None

    @field_validator("capture")
    @classmethod
    def _name(cls, v: str) -> str:
        if not valid_capture_name(v):
            raise ValueError(f"capture name must match {CAPTURE_NAME_RE.pattern} without '..', got {v!r}")
        return v


class CaptureStartResponse(_Model):
    capture: str
    state: Literal["armed", "recording"]
    t_sensor_received_ns: int
    start_at_sensor_ns: int


class CaptureStopRequest(_Model):
    """Stop ``capture`` (at ``stop_at_sensor_ns`` when given). ``clock_model`` (``ClockModel.to_dict()``: int ns,
    drift dimensionless), the master's current fit, is stored in the recording as a fallback for the pipeline's
    own fit."""

    capture: str
    t_master_ns: int
    stop_at_sensor_ns: int | None = None
    clock_model: dict[str, int | float | bool] | None = None


class CaptureFile(_Model):
    """One capture as a daemon lists it."""

    capture: str
    sensor_id: str
    file_name: str
    size_bytes: int
    sha256: str  # "" while the capture is still being written
    frames_written: int
    frames_durable: int = 0
    state: Literal["armed", "recording", "complete", "interrupted", "failed"]
    reason: str = ""
    t_master_start_ns: int | None = None
    t_master_stop_ns: int | None = None
    first_t_sensor_ns: int | None = None
    last_t_sensor_ns: int | None = None


class CaptureStopResponse(_Model):
    capture: str
    file: CaptureFile


class CaptureList(_Model):
    sensor_id: str
    captures: list[CaptureFile]


class PreviewSubscribe(_Model):
    """First (and any later) text message on the preview WebSocket."""

    protocol_version: int
    settings: PreviewSettings


class PreviewHeader(_Model):
    """JSON header of a binary preview message; ``payload`` bytes follow it."""

    sensor_id: str
    channel: Literal["depth", "ir", "color"]
    frame_index: int
    t_sensor_ns: int
    t_sent_sensor_ns: int
    width: int
    height: int
    encoding: Literal["u16le", "u8", "jpeg"]
    full_width: int
    full_height: int


def encode_preview(header: PreviewHeader, payload: bytes) -> bytes:
    """Binary preview message: ``u32 header_len (big-endian) | header JSON | payload``."""
    head = header.model_dump_json().encode()
    return struct.pack("!I", len(head)) + head + payload


def decode_preview(message: bytes) -> tuple[PreviewHeader, bytes]:
    """Inverse of :func:`encode_preview`; raises ``ValueError`` on a malformed message."""
    if len(message) < 4:
        raise ValueError(f"preview message too short: {len(message)} bytes")
    (n,) = struct.unpack("!I", message[:4])
    if n > len(message) - 4 or n > MAX_WS_MESSAGE_BYTES:
        raise ValueError(f"preview header length {n} does not fit a {len(message)}-byte message")
    header = PreviewHeader.model_validate(json.loads(message[4 : 4 + n]))
    return header, message[4 + n :]


# ---------------------------------------------------------------------------------------------------------------
# UDP sync packets
# ---------------------------------------------------------------------------------------------------------------

SYNC_MAGIC = b"KMSY"
SYNC_MAC_BYTES = 32


def sync_key(token: str) -> bytes:
    """The HMAC key of the sync packets: derived from the daemon token (never the token itself on the wire)."""
    return hmac.new(token.encode(), b"kinemesh clock sync", hashlib.sha256).digest()


class SyncAuthError(ValueError):
    """A sync packet whose MAC does not verify: forged, corrupted, or made with another token."""


class SyncKind(int, Enum):
    SYNC = 1  # master → daemon
    REPLY = 2  # daemon → master
    REJECT = 3  # daemon → master: version mismatch (``version`` carries the daemon's)


# magic(4) version(u16) kind(u8) pad(1) seq(u32) session(u64) epoch(u64) t1(i64) t2(i64) t3(i64) prev_seq(u32)
# pad(4) prev_t4(i64), then the MAC
_SYNC_STRUCT = struct.Struct("!4sHBxIQQqqqI4xq")
SYNC_PACKET_BYTES = _SYNC_STRUCT.size + SYNC_MAC_BYTES


@dataclass(frozen=True)
class SyncPacket:
    """One UDP sync packet (fixed size :data:`SYNC_PACKET_BYTES`, network byte order, HMAC-SHA256 at the end).

    ``t1`` is on the master clock; ``t2``/``t3`` on the daemon clock (0 in a ``SYNC``); ``prev_seq``/``prev_t4``
    carry the master's receive time of the previous exchange (0/0 when there is none). ``session`` is the
    master's random id of this run of its sync client; ``epoch`` the daemon's random boot id (0 in a ``SYNC``
    until the master has heard it).
    """

    kind: SyncKind
    seq: int
    t1_master_ns: int
    t2_sensor_ns: int = 0
    t3_sensor_ns: int = 0
    prev_seq: int = 0
    prev_t4_master_ns: int = 0
    version: int = PROTOCOL_VERSION
    session: int = 0
    epoch: int = 0

    def pack(self, key: bytes) -> bytes:
        body = _SYNC_STRUCT.pack(
            SYNC_MAGIC,
            self.version,
            int(self.kind),
            self.seq & 0xFFFFFFFF,
            self.session & 0xFFFFFFFFFFFFFFFF,
            self.epoch & 0xFFFFFFFFFFFFFFFF,
            self.t1_master_ns,
            self.t2_sensor_ns,
            self.t3_sensor_ns,
            self.prev_seq & 0xFFFFFFFF,
            self.prev_t4_master_ns,
        )
        return body + hmac.new(key, body, hashlib.sha256).digest()

    @classmethod
    def unpack(cls, data: bytes, key: bytes) -> SyncPacket:
        """Parse and authenticate a packet; raises :class:`SyncAuthError` when the MAC does not verify and
        ``ValueError`` for a wrong size, magic or kind (the version is checked by the caller so it can answer
        ``REJECT``)."""
        if len(data) != SYNC_PACKET_BYTES:
            raise ValueError(f"sync packet must be {SYNC_PACKET_BYTES} bytes, got {len(data)}")
        body, mac = data[:-SYNC_MAC_BYTES], data[-SYNC_MAC_BYTES:]
        magic, version, kind, seq, session, epoch, t1, t2, t3, prev_seq, prev_t4 = _SYNC_STRUCT.unpack(body)
        if magic != SYNC_MAGIC:
            raise ValueError(f"bad sync magic {magic!r}")
        if not hmac.compare_digest(mac, hmac.new(key, body, hashlib.sha256).digest()):
            raise SyncAuthError("sync packet MAC does not verify (forged, or another token)")
        try:
            k = SyncKind(kind)
        except ValueError:
            raise ValueError(f"unknown sync packet kind {kind}") from None
        return cls(k, seq, t1, t2, t3, prev_seq, prev_t4, version, session, epoch)
