"""The daemon's UDP responder for the PTP-like clock sync (protocol in :mod:`app.protocol`).

``t2`` is stamped right after ``recvfrom`` returns and ``t3`` right before ``sendto``, both on the daemon clock.
For tests and the simulated rig, :class:`NetworkFaults` adds one-sided random delays *outside* the stamps — before
``t2`` (the master→daemon path) and after ``t3`` (daemon→master) — i.e. asymmetric network jitter, which the
master's filter must reject. An authentic packet of another protocol version gets a ``REJECT`` naming ours.

Authentication (:mod:`app.protocol`): a packet whose HMAC does not verify is counted as ``forged`` and dropped
unanswered, so the responder is no reflector; an authentic ``SYNC`` whose ``(session, seq)`` is not above the
highest seen for that master session is counted as ``replayed`` and dropped. A follow-up is recorded only from a
packet that carries this responder's boot ``epoch`` and names an exchange this responder answered in the same
session. Sessions are remembered up to :data:`MAX_SESSIONS`; forgetting one also draws a new epoch, so that no
packet of a forgotten session can feed a recording.
"""

from __future__ import annotations

import collections
import logging
import random
import secrets
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from app.daemon.clock import DaemonClock
from app.protocol import PROTOCOL_VERSION, SYNC_PACKET_BYTES, SyncAuthError, SyncKind, SyncPacket
from kinemesh_core.clock import ClockExchange

log = logging.getLogger(__name__)

#: Master sessions whose highest sequence number the responder remembers (one per studio start).
MAX_SESSIONS = 256


@dataclass(frozen=True)
class NetworkFaults:
    """Injected network behaviour of the sync path (exponential one-sided delays, in ms; drop probability)."""

    inbound_mean_ms: float = 0.0
    outbound_mean_ms: float = 0.0
    drop_fraction: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.inbound_mean_ms < 0 or self.outbound_mean_ms < 0:
            raise ValueError(f"jitter means must be >= 0 ms, got {self.inbound_mean_ms}, {self.outbound_mean_ms}")
        if not 0.0 <= self.drop_fraction < 1.0:
            raise ValueError(f"drop_fraction must be in [0, 1), got {self.drop_fraction}")

    @property
    def active(self) -> bool:
        return self.inbound_mean_ms > 0 or self.outbound_mean_ms > 0 or self.drop_fraction > 0


class SyncResponder:
    """Answers authentic SYNC packets on ``(host, port)`` from a thread; :attr:`port` is the bound port (0 picks
    one). ``key`` is :func:`app.protocol.sync_key` of the daemon token. ``on_master()`` is called for every
    authentic, fresh SYNC (the master is alive); ``on_refused(kind)`` for every forged or replayed packet."""

    def __init__(
        self,
        clock: DaemonClock,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        key: bytes,
        faults: NetworkFaults | None = None,
        on_exchange: Callable[[ClockExchange], None] | None = None,
        on_master: Callable[[], None] | None = None,
        on_refused: Callable[[str], None] | None = None,
    ) -> None:
        self.clock = clock
        self.key = key
        self.faults = faults or NetworkFaults()
        self._rng = random.Random(self.faults.seed)
        self._on_exchange = on_exchange
        self._on_master = on_master
        self._on_refused = on_refused
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError:
            self.sock.close()
            raise
        self.sock.settimeout(0.25)
        self.port = int(self.sock.getsockname()[1])
        self.epoch = secrets.randbits(63) | 1
        self._sessions: collections.OrderedDict[int, int] = collections.OrderedDict()  # session → highest seq
        self._pending: collections.OrderedDict[tuple[int, int], tuple[int, int, int]] = collections.OrderedDict()
        self._run = threading.Event()
        self._thread: threading.Thread | None = None
        self.answered = 0
        self.rejected = 0
        self.forged = 0
        self.replayed = 0

    def start(self) -> None:
        self._run.set()
        self._thread = threading.Thread(target=self._serve, name="sync-udp", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._run.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.sock.close()

    def _delay(self, mean_ms: float) -> None:
        if mean_ms > 0:
            time.sleep(self._rng.expovariate(1.0 / mean_ms) / 1000.0)

    def _refuse(self, kind: str, addr: object, why: str) -> None:
        if kind == "forged":
            self.forged += 1
        else:
            self.replayed += 1
        log.warning("refused a %s sync packet from %s: %s", kind, addr, why)
        if self._on_refused is not None:
            self._on_refused(kind)

    def _fresh(self, pkt: SyncPacket) -> bool:
        """Whether ``pkt`` is above its session's highest sequence number (and remember it)."""
        last = self._sessions.get(pkt.session)
        if last is not None and pkt.seq <= last:
            return False
        self._sessions[pkt.session] = pkt.seq
        self._sessions.move_to_end(pkt.session)
        if len(self._sessions) > MAX_SESSIONS:
            self._sessions.popitem(last=False)
            self.epoch = secrets.randbits(63) | 1  # a forgotten session's packets must not carry a live epoch
            self._pending.clear()
        return True

    def _serve(self) -> None:
        while self._run.is_set():
            try:
                data, addr = self.sock.recvfrom(SYNC_PACKET_BYTES + 1)
            except TimeoutError:
                continue
            except OSError as exc:
                if self._run.is_set():
                    log.warning("sync socket error: %s", exc)
                    time.sleep(0.05)
                continue
            f = self.faults
            if f.active:
                if f.drop_fraction and self._rng.random() < f.drop_fraction:
                    continue
                self._delay(f.inbound_mean_ms)  # the packet is "still on the wire"
            t2 = self.clock.now_ns()
            try:
                pkt = SyncPacket.unpack(data, self.key)
            except SyncAuthError as exc:
                self._refuse("forged", addr, str(exc))
                continue
            except ValueError as exc:
                log.debug("ignored a bad sync packet from %s: %s", addr, exc)
                continue
            if pkt.kind != SyncKind.SYNC:
                continue
            if not self._fresh(pkt):
                self._refuse("replayed", addr, f"session {pkt.session:x} seq {pkt.seq} was seen before")
                continue
            if self._on_master is not None:
                self._on_master()
            if pkt.version != PROTOCOL_VERSION:
                self.rejected += 1
                log.warning("sync packet of protocol v%d refused (we speak v%d)", pkt.version, PROTOCOL_VERSION)
                reject = SyncPacket(SyncKind.REJECT, pkt.seq, pkt.t1_master_ns, session=pkt.session, epoch=self.epoch)
                self.sock.sendto(reject.pack(self.key), addr)
                continue
            self._follow_up(pkt)
            t3 = self.clock.now_ns()
            reply = SyncPacket(
                SyncKind.REPLY, pkt.seq, pkt.t1_master_ns, t2, t3, session=pkt.session, epoch=self.epoch
            ).pack(self.key)
            if f.active:
                self._delay(f.outbound_mean_ms)  # the reply's trip back, after t3 was stamped
            try:
                self.sock.sendto(reply, addr)
                self.answered += 1
            except OSError as exc:
                log.warning("sync reply to %s failed: %s", addr, exc)
            self._pending[(pkt.session, pkt.seq)] = (pkt.t1_master_ns, t2, t3)
            while len(self._pending) > 64:
                self._pending.popitem(last=False)

    def _follow_up(self, pkt: SyncPacket) -> None:
        if pkt.prev_t4_master_ns <= 0 or self._on_exchange is None or pkt.epoch != self.epoch:
            return
        prev = self._pending.pop((pkt.session, pkt.prev_seq), None)
        if prev is None:
            return
        t1, t2, t3 = prev
        try:
            ex = ClockExchange(t1, t2, t3, pkt.prev_t4_master_ns)
        except ValueError:
            return
        try:
            self._on_exchange(ex)
        except Exception as exc:
            log.warning("recording a clock exchange failed: %s", exc)
