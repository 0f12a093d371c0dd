"""Master side of the PTP-like clock sync: one UDP client thread per daemon and a filtered estimate.

The thread sends a ``SYNC`` every ``interval_s``, stamps ``t1``/``t4`` on the master clock and waits at most
``timeout_s`` for the reply; each exchange goes to a :class:`ClockSyncEstimator`, which refits
:func:`kinemesh_core.clock.fit_clock_model` (lowest-delay exchanges per window, robust offset + drift line) over
a sliding window. The fit is the one the pipeline uses on the exchanges stored in each recording.

Only authentic replies are applied: the socket is bound to the local address that routes to the daemon (not every
interface), a datagram from any other address is counted as ``wrong_source``, one whose HMAC does not verify as
``forged``, and an authentic one for another session or for an exchange already applied as ``replayed``; none of
them moves the estimate, and only an authentic ``REJECT`` for the outstanding SYNC marks the daemon incompatible.
"""

from __future__ import annotations

import collections
import logging
import secrets
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from app.protocol import (
    PROTOCOL_VERSION,
    SYNC_PACKET_BYTES,
    SyncAuthError,
    SyncKind,
    SyncPacket,
    sync_key,
    version_mismatch_message,
)
from kinemesh_core.clock import ClockExchange, ClockFitOptions, ClockModel, fit_clock_model

log = logging.getLogger(__name__)


#: Exchange jitter (int ns) up to which a sync is ``good`` (with enough exchanges) and ``fair``.
GOOD_JITTER_NS = 500_000
FAIR_JITTER_NS = 2_000_000


@dataclass(frozen=True)
class SyncEstimate:
    """What the operator sees for one daemon: offsets, delays and jitter in int ns, drift in ppm.

    ``offset_ns`` is the sensor minus master clock *now* (the model's offset moved along its drift).
    ``quality``: ``good`` (jitter ≤ 0.5 ms and ≥ 20 exchanges), ``fair`` (≤ 2 ms), ``poor``, or ``none``.
    :meth:`to_dict` (the ``clock`` of ``GET /api/v1/sensors``) keeps the names and units; the console converts
    to ms and µs for display. Without a fit (``model`` None) the numbers are zeros here and ``null`` in the JSON.
    """

    offset_ns: int
    drift_ppm: float
    jitter_ns: int
    delay_min_ns: int
    delay_median_ns: int
    n_exchanges: int
    n_used: int
    lost: int
    quality: str
    model: ClockModel | None
    age_s: float  # since the last exchange

    def to_dict(self) -> dict[str, object]:
        """JSON of the estimate; before the first fit (``quality`` ``none``) the clock numbers are ``null``."""
        fitted = self.model is not None
        return {
            "offset_ns": int(self.offset_ns) if fitted else None,
            "drift_ppm": self.drift_ppm if fitted else None,
            "jitter_ns": int(self.jitter_ns) if fitted else None,
            "delay_min_ns": int(self.delay_min_ns) if fitted else None,
            "delay_median_ns": int(self.delay_median_ns) if fitted else None,
            "n_exchanges": self.n_exchanges,
            "n_used": self.n_used,
            "lost": self.lost,
            "quality": self.quality,
            "age_s": self.age_s,
        }


class ClockSyncEstimator:
    """Sliding-window offset/drift/jitter estimate from exchanges (thread-safe)."""

    def __init__(self, *, window: int = 1200, refit_every: int = 10, options: ClockFitOptions | None = None) -> None:
        self._ex: collections.deque[ClockExchange] = collections.deque(maxlen=window)
        self._refit_every = refit_every
        self._options = options or ClockFitOptions(window_s=2.0, keep_fraction=0.25, min_span_s=2.0)
        self._model: ClockModel | None = None
        self._since_fit = 0
        self._lock = threading.Lock()
        self._last_mono = 0.0
        self.lost = 0

    def add(self, ex: ClockExchange) -> None:
        with self._lock:
            self._ex.append(ex)
            self._last_mono = time.monotonic()
            self._since_fit += 1
            if self._model is None or self._since_fit >= self._refit_every:
                self._refit()

    def _refit(self) -> None:
        self._since_fit = 0
        if len(self._ex) < 2:
            return
        try:
            self._model = fit_clock_model(list(self._ex), self._options)
        except ValueError as exc:
            log.debug("clock fit failed: %s", exc)

    def reset(self) -> None:
        """Forget everything (the daemon restarted: its clock may have jumped)."""
        with self._lock:
            self._ex.clear()
            self._model = None

    @property
    def model(self) -> ClockModel | None:
        with self._lock:
            return self._model

    def exchanges(self) -> list[ClockExchange]:
        with self._lock:
            return list(self._ex)

    def estimate(self) -> SyncEstimate:
        with self._lock:
            m = self._model
            n = len(self._ex)
            age = time.monotonic() - self._last_mono if self._last_mono else float("inf")
        if m is None:
            return SyncEstimate(0, 0.0, 0, 0, 0, n, 0, self.lost, "none", None, age)
        if m.jitter_ns <= GOOD_JITTER_NS and n >= 20:
            q = "good"
        elif m.jitter_ns <= FAIR_JITTER_NS:
            q = "fair"
        else:
            q = "poor"
        now_sensor = m.to_sensor(time.time_ns())
        return SyncEstimate(
            m.offset_at(now_sensor),
            m.drift_ppm,
            m.jitter_ns,
            m.delay_min_ns,
            m.delay_median_ns,
            n,
            m.n_used,
            self.lost,
            q,
            m,
            age,
        )


def _route_to(host: str, port: int) -> tuple[str, tuple[str, int]]:
    """``(local address, daemon address)``: the IPv4 address of this host's interface towards ``host`` (what the
    sync socket binds to) and the daemon's resolved address (the only source a reply is accepted from)."""
    info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    peer = info[0][4]
    peer_addr = (str(peer[0]), int(peer[1]))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.connect(peer_addr)  # no packet is sent: the kernel only picks the route
        local = str(probe.getsockname()[0])
    return local, peer_addr


class SyncClient:
    """Sends authenticated SYNC packets to one daemon from a thread and feeds an estimator.

    ``token`` is the daemon's token (the packets' HMAC key is derived from it). ``on_incompatible(message)`` is
    called once when the daemon answers an authentic ``REJECT`` (protocol mismatch). :attr:`forged`,
    :attr:`replayed` and :attr:`wrong_source` count the datagrams refused.
    """

    def __init__(
        self,
        host: str,
        port: int,
        estimator: ClockSyncEstimator,
        *,
        token: str,
        interval_s: float = 0.05,
        timeout_s: float = 0.2,
        master_ns: Callable[[], int] = time.time_ns,
        on_incompatible: Callable[[str], None] | None = None,
        version: int = PROTOCOL_VERSION,
    ) -> None:
        self.addr = (host, port)
        self.key = sync_key(token)
        self.estimator = estimator
        self.interval_s = interval_s
        self.timeout_s = timeout_s
        self.master_ns = master_ns
        self.on_incompatible = on_incompatible
        self.version = version
        self.incompatible = ""
        self.session = secrets.randbits(64)
        self.epoch = 0  # the daemon's, from its first authentic reply
        self._applied: collections.deque[int] = collections.deque(maxlen=256)  # seqs of exchanges applied
        self._run = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.bound: tuple[str, int] | None = None  # the socket's local address, once open
        self.forged = 0
        self.replayed = 0
        self.wrong_source = 0

    def start(self) -> None:
        self._run.set()
        self._thread = threading.Thread(target=self._loop, name=f"sync-{self.addr[1]}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._run.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def refused(self) -> dict[str, int]:
        """Datagrams refused so far, by reason (shown in the sensor's health)."""
        return {"forged": self.forged, "replayed": self.replayed, "wrong_source": self.wrong_source}

    def _open(self) -> tuple[socket.socket, tuple[str, int]] | None:
        try:
            local, peer = _route_to(*self.addr)
        except OSError as exc:  # no route / unknown host yet: try again next interval
            log.debug("sync to %s: no route: %s", self.addr, exc)
            return None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((local, 0))
        self.bound = (str(sock.getsockname()[0]), int(sock.getsockname()[1]))
        return sock, peer

    def _loop(self) -> None:
        opened = None
        while self._run.is_set() and opened is None:
            opened = self._open()
            if opened is None:
                self.estimator.lost += 1
                time.sleep(max(self.interval_s, 0.5))
        if opened is None:
            return
        sock, peer = opened
        sock.settimeout(self.timeout_s)
        seq = 0
        prev: tuple[int, int] = (0, 0)  # (seq, t4) of the last completed exchange: the follow-up
        try:
            while self._run.is_set():
                seq = (seq + 1) & 0xFFFFFFFF
                t1 = self.master_ns()
                pkt = SyncPacket(
                    SyncKind.SYNC,
                    seq,
                    t1,
                    prev_seq=prev[0],
                    prev_t4_master_ns=prev[1],
                    version=self.version,
                    session=self.session,
                    epoch=self.epoch,
                )
                try:
                    sock.sendto(pkt.pack(self.key), peer)
                    self.sent += 1
                    reply = self._await_reply(sock, peer, seq, t1)
                except OSError as exc:  # a local problem (the interface's address went away): bind again
                    log.debug("sync to %s failed: %s", self.addr, exc)
                    reply = None
                    reopened = self._open()
                    if reopened is not None:
                        sock.close()
                        sock, peer = reopened
                        sock.settimeout(self.timeout_s)
                if reply is None:
                    self.estimator.lost += 1
                elif reply[0].kind == SyncKind.REJECT:
                    msg = version_mismatch_message(ours=self.version, theirs=reply[0].version, peer="daemon")
                    if not self.incompatible:
                        log.error("%s:%d: %s", *self.addr, msg)
                        self.incompatible = msg
                        if self.on_incompatible is not None:
                            self.on_incompatible(msg)
                else:
                    r, t4 = reply
                    try:
                        self.estimator.add(ClockExchange(r.t1_master_ns, r.t2_sensor_ns, r.t3_sensor_ns, t4))
                        prev = (r.seq, t4)
                        self._applied.append(r.seq)
                        self.epoch = r.epoch
                    except ValueError as exc:
                        log.debug("dropped an inconsistent exchange: %s", exc)
                time.sleep(self.interval_s)
        finally:
            sock.close()

    def _await_reply(
        self, sock: socket.socket, peer: tuple[str, int], seq: int, t1: int
    ) -> tuple[SyncPacket, int] | None:
        deadline = time.monotonic() + self.timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            sock.settimeout(left)
            try:
                data, addr = sock.recvfrom(SYNC_PACKET_BYTES + 1)
            except TimeoutError:
                return None
            t4 = self.master_ns()
            if (str(addr[0]), int(addr[1])) != peer:
                self.wrong_source += 1
                log.warning("sync %s:%d: ignored a datagram from %s:%d", *self.addr, *addr)
                continue
            try:
                p = SyncPacket.unpack(data, self.key)
            except SyncAuthError:
                self.forged += 1
                log.warning("sync %s:%d: refused a forged reply", *self.addr)
                continue
            except ValueError:
                continue
            if p.kind not in (SyncKind.REPLY, SyncKind.REJECT):
                self.replayed += 1  # our own SYNC sent back at us
                continue
            if p.session != self.session or p.seq in self._applied or (p.seq == seq and p.t1_master_ns != t1):
                self.replayed += 1
                log.warning("sync %s:%d: refused a replayed reply (seq %d)", *self.addr, p.seq)
                continue
            if p.seq != seq:
                continue  # a late reply to an earlier SYNC: its delay is unknown-biased, skip it
            if p.kind == SyncKind.REJECT or p.version == self.version:
                return p, t4
