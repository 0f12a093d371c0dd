"""Pulling recordings from the daemons: parallel downloads that resume with HTTP Range and verify sha256.

A download writes ``<dest>.part``; after a dropped link the next attempt asks for ``Range: bytes=<have>-`` and
appends (the running sha256 is re-read from the part file, so resume costs one local read). The file is renamed
to ``<dest>`` only when its size and sha256 match the daemon's listing; a mismatch discards the part file and
starts over once.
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
    state: str = "pending"  # pending | downloading | verified | failed
    error: str = ""
    seconds: float = 0.0

    @property
    def fraction(self) -> float:
        return self.done_bytes / self.size_bytes if self.size_bytes else 1.0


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
    max_attempts: int = 8,
    backoff_s: float = 0.2,
    chunk_timeout_s: float = 10.0,
    progress: TransferProgress | None = None,
    on_progress: Callable[[TransferProgress], None] | None = None,
) -> TransferResult:
    """Download ``info``'s file from ``client`` to ``dest``, resuming and verifying."""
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
    while prog.attempts < max_attempts:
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
        prog.state = "downloading"
        prog.done_bytes = have
        try:
            if have < info.size_bytes or info.size_bytes == 0:
                async with client.http.stream("GET", url, headers=headers, timeout=httpx.Timeout(chunk_timeout_s)) as r:
                    if r.status_code == 416:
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
            if isinstance(exc, DaemonCallError) and exc.kind in ("unauthorized", "incompatible"):
                last_error = exc.message
                break
            last_error = str(exc) or type(exc).__name__
            log.warning(
                "%s/%s: transfer interrupted at %d bytes (%s); retrying",
                info.sensor_id,
                info.capture,
                part.stat().st_size if part.exists() else 0,
                last_error,
            )
            await asyncio.sleep(backoff_s * min(2 ** (prog.attempts - 1), 16))
        except RuntimeError as exc:
            last_error = str(exc)
            break
    prog.state, prog.error = "failed", last_error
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

    def __init__(self, *, parallel: int = 4, max_attempts: int = 8) -> None:
        self.parallel = parallel
        self.max_attempts = max_attempts
        self.progress: dict[tuple[str, str], TransferProgress] = {}

    async def download_all(self, jobs: list[tuple[DaemonClient, CaptureFile, Path]]) -> list[TransferResult]:
        sem = asyncio.Semaphore(self.parallel)

        async def one(client: DaemonClient, info: CaptureFile, dest: Path) -> TransferResult:
            prog = TransferProgress(info.sensor_id, info.capture, info.size_bytes)
            self.progress[(info.capture, info.sensor_id)] = prog
            async with sem:
                return await download_capture(client, info, dest, max_attempts=self.max_attempts, progress=prog)

        return list(await asyncio.gather(*(one(c, i, d) for c, i, d in jobs)))
