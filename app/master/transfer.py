"""Pulling recordings from the daemons: parallel downloads that resume with HTTP Range and verify sha256.

A download writes ``<dest>.part``; after a dropped link the next attempt asks for ``Range: bytes=<have>-`` and
appends (the running sha256 is re-read from the part file, so resume costs one local read). The file is renamed
to ``<dest>`` only when its size and sha256 match the daemon's listing; a mismatch discards the part file and
starts over once.

A daemon or network outage is waited out: attempts back off exponentially (``backoff_s`` doubling up to
``max_backoff_s``) and the download gives up only after ``retry_for_s`` seconds without a byte arriving (default
10 minutes), so a sensor rebooting or a cable re-plugged mid-transfer costs time, not the take. While it waits
the progress says so (``state`` ``waiting``, :meth:`TransferProgress.message`: "waiting for k3 (retry in 8 s)").
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from app.master.client import DaemonCallError, DaemonClient
from app.protocol import CaptureFile

log = logging.getLogger(__name__)


@dataclass
class TransferProgress:
    """Progress of one file (updated while it downloads)."""

    sensor_id: str
    capture: str
    size_bytes: int
    done_bytes: int = 0
    attempts: int = 0
    resumed_from: list[int] = field(default_factory=list)
    state: str = "pending"  # pending | downloading | waiting | verified | failed
    error: str = ""
    seconds: float = 0.0
    retry_at: float | None = None  # time.monotonic() of the next attempt while ``waiting``

    @property
    def fraction(self) -> float:
        return self.done_bytes / self.size_bytes if self.size_bytes else 1.0

    def message(self, now: float | None = None) -> str:
        """What the console shows for this file: progress, the wait for an unreachable sensor, or the failure."""
        if self.state == "waiting" and self.retry_at is not None:
            left = max(0.0, self.retry_at - (time.monotonic() if now is None else now))
            return f"waiting for {self.sensor_id} (retry in {left:.0f} s): {self.error}"
        if self.state == "failed":
            return f"{self.sensor_id}: {self.error}; retry the transfer when the sensor is back"
        if self.state == "verified":
            return f"{self.sensor_id}: transferred and verified"
        return f"{self.sensor_id}: {self.state} {100 * self.fraction:.1f} %"


@dataclass(frozen=True)
class TransferResult:
    sensor_id: str
    capture: str
    path: Path | None
    ok: bool
    sha256: str
    size_bytes: int
    attempts: int
    resumed_from: tuple[int, ...]
    seconds: float
    error: str = ""

    @property
    def throughput_mb_s(self) -> float:
        return self.size_bytes / 2**20 / self.seconds if self.seconds > 0 else 0.0


def _sha256_of(path: Path) -> hashlib._Hash:
    h = hashlib.sha256()
    if path.exists():
        with path.open("rb") as f:
            while b := f.read(1 << 20):
                h.update(b)
    return h


async def download_capture(
    client: DaemonClient,
    info: CaptureFile,
    dest: Path,
    *,
    max_attempts: int | None = None,
    backoff_s: float = 0.2,
    max_backoff_s: float = 30.0,
    retry_for_s: float = 600.0,
    chunk_timeout_s: float = 10.0,
    progress: TransferProgress | None = None,
    on_progress: Callable[[TransferProgress], None] | None = None,
) -> TransferResult:
    """Download ``info``'s file from ``client`` to ``dest``, resuming and verifying.

    Gives up after ``retry_for_s`` seconds without progress (or after ``max_attempts`` attempts when given);
    a refused token, another protocol version or a capture the daemon does not hold end it at once."""
    prog = progress or TransferProgress(info.sensor_id, info.capture, info.size_bytes)
    part = dest.with_name(dest.name + ".part")
    dest.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    restarted = False
    last_error = ""
    if dest.exists() and dest.stat().st_size == info.size_bytes and _sha256_of(dest).hexdigest() == info.sha256:
        prog.state, prog.done_bytes = "verified", info.size_bytes
        return TransferResult(info.sensor_id, info.capture, dest, True, info.sha256, info.size_bytes, 0, (), 0.0)
    url = f"/captures/{info.capture}/file"
    last_progress = time.monotonic()
    failures = 0  # consecutive attempts that brought no byte
    while max_attempts is None or prog.attempts < max_attempts:
        prog.attempts += 1
        have = part.stat().st_size if part.exists() else 0
        if have > info.size_bytes:
            part.unlink()
            have = 0
        h = _sha256_of(part)
        headers = {}
        if have:
            headers["Range"] = f"bytes={have}-"
            prog.resumed_from.append(have)
        prog.state, prog.retry_at = "downloading", None
        prog.done_bytes = have
        try:
            if have < info.size_bytes or info.size_bytes == 0:
                async with client.http.stream("GET", url, headers=headers, timeout=httpx.Timeout(chunk_timeout_s)) as r:
                    if r.status_code == 416:  # our part file does not match the daemon's: start it again
                        part.unlink(missing_ok=True)
                        raise DaemonCallError(info.sensor_id, "refused", "the daemon refused our byte range", 416)
                    if r.status_code >= 400:
                        await r.aread()
                        raise client._error(r)
                    if have and r.status_code != 206:
                        have = 0  # the daemon ignored the range: start again from the first byte
                        h = hashlib.sha256()
                    with part.open("r+b" if have else "wb") as f:
                        f.seek(have)
                        f.truncate()
                        async for b in r.aiter_bytes():  # as received: a cut keeps every byte that arrived
                            f.write(b)
                            h.update(b)
                            prog.done_bytes += len(b)
                            if on_progress is not None:
                                on_progress(prog)
                        f.flush()
                        os.fsync(f.fileno())
            got = part.stat().st_size
            if got != info.size_bytes:
                raise DaemonCallError(
                    info.sensor_id, "unreachable", f"transfer ended at {got} of {info.size_bytes} bytes"
                )
            digest = h.hexdigest()
            if digest != info.sha256:
                part.unlink()
                if restarted:
                    raise RuntimeError(f"sha256 mismatch twice for {info.sensor_id}/{info.capture}")
                restarted = True
                last_error = "sha256 mismatch: downloading again from the start"
                log.warning("%s/%s: %s", info.sensor_id, info.capture, last_error)
                continue
            os.replace(part, dest)
            prog.state = "verified"
            prog.seconds = time.monotonic() - t0
            return TransferResult(
                info.sensor_id,
                info.capture,
                dest,
                True,
                digest,
                info.size_bytes,
                prog.attempts,
                tuple(prog.resumed_from),
                prog.seconds,
            )
        except (httpx.TransportError, httpx.TimeoutException, DaemonCallError) as exc:
            if isinstance(exc, DaemonCallError) and (
                exc.kind in ("unauthorized", "incompatible") or exc.status in (400, 403, 404)
            ):
                last_error = exc.message
                break
            last_error = (exc.message if isinstance(exc, DaemonCallError) else str(exc)) or type(exc).__name__
            now = time.monotonic()
            if prog.done_bytes > have:  # this attempt brought bytes: the outage clock starts again
                last_progress, failures = now, 0
            failures += 1
            if now - last_progress >= retry_for_s:
                last_error = f"no byte from {info.sensor_id} for {now - last_progress:.0f} s ({last_error})"
                break
            delay = min(backoff_s * 2 ** (failures - 1), max_backoff_s, max(0.0, retry_for_s - (now - last_progress)))
            prog.state, prog.error, prog.retry_at = "waiting", last_error, now + delay
            log.warning(
                "%s/%s: transfer interrupted at %d bytes (%s); retrying in %.1f s",
                info.sensor_id,
                info.capture,
                part.stat().st_size if part.exists() else 0,
                last_error,
                delay,
            )
            await asyncio.sleep(delay)
        except RuntimeError as exc:
            last_error = str(exc)
            break
    prog.state, prog.error, prog.retry_at = "failed", last_error, None
    prog.seconds = time.monotonic() - t0
    return TransferResult(
        info.sensor_id,
        info.capture,
        None,
        False,
        "",
        info.size_bytes,
        prog.attempts,
        tuple(prog.resumed_from),
        prog.seconds,
        last_error,
    )


class TransferManager:
    """Downloads many files at once (at most ``parallel``), keeping a progress table for the UI."""

    def __init__(
        self,
        *,
        parallel: int = 4,
        max_attempts: int | None = None,
        retry_for_s: float = 600.0,
        backoff_s: float = 0.5,
        max_backoff_s: float = 30.0,
    ) -> None:
        self.parallel = parallel
        self.max_attempts = max_attempts
        self.retry_for_s = retry_for_s
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.progress: dict[tuple[str, str], TransferProgress] = {}

    def track(self, capture: str, sensor_id: str, size_bytes: int = 0) -> TransferProgress:
        """A fresh progress entry for ``sensor_id``'s file of ``capture`` (replacing an earlier one)."""
        prog = TransferProgress(sensor_id, capture, size_bytes)
        self.progress[(capture, sensor_id)] = prog
        return prog

    async def download_all(self, jobs: list[tuple[DaemonClient, CaptureFile, Path]]) -> list[TransferResult]:
        sem = asyncio.Semaphore(self.parallel)

        async def one(client: DaemonClient, info: CaptureFile, dest: Path) -> TransferResult:
            prog = self.progress.get((info.capture, info.sensor_id))
            if prog is None or prog.state in ("verified", "failed"):
                prog = self.track(info.capture, info.sensor_id, info.size_bytes)
            prog.size_bytes = info.size_bytes
            async with sem:
                return await download_capture(
                    client,
                    info,
                    dest,
                    max_attempts=self.max_attempts,
                    backoff_s=self.backoff_s,
                    max_backoff_s=self.max_backoff_s,
                    retry_for_s=self.retry_for_s,
                    progress=prog,
                )

        return list(await asyncio.gather(*(one(c, i, d) for c, i, d in jobs)))
