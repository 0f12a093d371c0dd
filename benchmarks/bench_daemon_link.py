"""Daemon ↔ master link on loopback: transfer throughput, preview latency, clock-sync error statistics.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_daemon_link.py [--quick]`` (prints one JSON object).
Daemons run in this process (HTTP on threads); the synthetic sim scene at full 512×424 for the transfer.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

from app.daemon.runner import RunningDaemon, start_in_thread
from app.daemon.settings import DaemonSettings
from app.master import ClockSyncEstimator, DaemonClient, DaemonEndpoint, SyncClient, TransferManager
from app.protocol import PROTOCOL_VERSION, CaptureFile, PreviewSettings, PreviewSubscribe, decode_preview

TOKEN = "bench-token-0123456789"
H = {"Authorization": f"Bearer {TOKEN}", "X-Kinemesh-Protocol": str(PROTOCOL_VERSION)}


def _daemon(tmp: Path, sid: str, **kw: Any) -> RunningDaemon:
    s = DaemonSettings(
        sensor_id=sid,
        token=TOKEN,
        data_dir=tmp / sid,
        port=0,
        udp_port=0,
        min_free_bytes_start=0,
        min_free_bytes_run=0,
        **kw,
    )
    rd = start_in_thread(s)
    end = time.monotonic() + 10
    while rd.daemon.status().state.value != "idle" and time.monotonic() < end:
        time.sleep(0.02)
    return rd


def bench_transfer(tmp: Path, seconds: float, repeats: int) -> dict[str, object]:
    rd = _daemon(tmp, "xfer", resolution_scale=1.0)
    try:
        base = f"http://127.0.0.1:{rd.port}/api/v1"
        httpx.post(base + "/captures/start", headers=H, json={"capture": "t", "t_master_ns": 1})
        time.sleep(seconds)
        f = CaptureFile.model_validate(
            httpx.post(base + "/captures/stop", headers=H, json={"capture": "t", "t_master_ns": 2}, timeout=60).json()[
                "file"
            ]
        )
        ep = DaemonEndpoint(sensor_id="xfer", port=rd.port, token=TOKEN)
        rates = []
        par_rates = []

        async def once(i: int) -> None:
            c = DaemonClient(ep)
            tm = TransferManager(parallel=1)
            r = (await tm.download_all([(c, f, tmp / f"dl{i}" / "x.mcap")]))[0]
            await c.aclose()
            assert r.ok, r
            rates.append(r.throughput_mb_s)

        async def parallel(i: int) -> None:
            clients = [DaemonClient(ep) for _ in range(4)]
            tm = TransferManager(parallel=4)
            t0 = time.perf_counter()
            res = await tm.download_all([(c, f, tmp / f"p{i}-{k}" / "x.mcap") for k, c in enumerate(clients)])
            dt = time.perf_counter() - t0
            for c in clients:
                await c.aclose()
            assert all(r.ok for r in res)
            par_rates.append(4 * f.size_bytes / 2**20 / dt)

        for i in range(repeats):
            asyncio.run(once(i))
            asyncio.run(parallel(i))
        return {
            "file_mib": round(f.size_bytes / 2**20, 2),
            "frames": f.frames_written,
            "single_mib_s_median": round(statistics.median(rates), 1),
            "four_parallel_total_mib_s_median": round(statistics.median(par_rates), 1),
            "repeats": repeats,
        }
    finally:
        rd.stop()


def bench_preview(tmp: Path, n: int, scale: float) -> dict[str, object]:
    rd = _daemon(tmp, f"prev{int(scale * 100)}", resolution_scale=scale)
    try:

        async def go() -> list[tuple[float, float]]:
            out: list[tuple[float, float]] = []
            uri = f"ws://127.0.0.1:{rd.port}/api/v1/preview"
            async with websockets.connect(uri, additional_headers=H) as ws:
                await ws.send(
                    PreviewSubscribe(
                        protocol_version=PROTOCOL_VERSION, settings=PreviewSettings(rate_hz=10, max_width=128)
                    ).model_dump_json()
                )
                while len(out) < n:
                    m = await ws.recv()
                    t_recv = time.time_ns()
                    assert isinstance(m, bytes)
                    h, _ = decode_preview(m)
                    clk = rd.daemon.clock
                    out.append(
                        (
                            (t_recv - clk.sensor_to_host(h.t_sensor_ns)) / 1e6,
                            (t_recv - clk.sensor_to_host(h.t_sent_sensor_ns)) / 1e6,
                        )
                    )
            return out

        lat = asyncio.run(go())
        cap = np.array([a for a, _ in lat])
        wire = np.array([b for _, b in lat])
        return {
            "messages": n,
            "size": "128 px wide depth (u16)",
            "sensor_resolution_scale": scale,
            "capture_to_receive_ms_median": round(float(np.median(cap)), 2),
            "capture_to_receive_ms_p95": round(float(np.percentile(cap, 95)), 2),
            "send_to_receive_ms_median": round(float(np.median(wire)), 2),
        }
    finally:
        rd.stop()


def bench_sync(tmp: Path, seconds: float, jitter_in: float, jitter_out: float) -> dict[str, object]:
    rd = _daemon(
        tmp,
        f"sync{int(jitter_in * 10)}",
        resolution_scale=0.1,
        clock_offset_s=12.345,
        clock_drift_ppm=-100.0,
        sync_inbound_jitter_ms=jitter_in,
        sync_outbound_jitter_ms=jitter_out,
    )
    est = ClockSyncEstimator()
    sc = SyncClient("127.0.0.1", rd.udp_port, est, token=TOKEN, interval_s=0.02)
    sc.start()
    errs = []
    try:
        t_end = time.monotonic() + seconds
        time.sleep(3.0)  # warm-up: drift becomes observable after ~2 s
        while time.monotonic() < t_end:
            time.sleep(0.25)
            m = est.model
            if m is None:
                continue
            now = time.time_ns()
            errs.append(abs(m.to_sensor(now) - rd.daemon.clock.host_to_sensor(now)) / 1e6)
    finally:
        sc.stop()
        rd.stop()
    e = np.array(errs)
    m = est.model
    return {
        "injected": {"offset_s": 12.345, "drift_ppm": -100.0, "jitter_in_ms": jitter_in, "jitter_out_ms": jitter_out},
        "samples": len(errs),
        "offset_error_ms_median": round(float(np.median(e)), 4),
        "offset_error_ms_p95": round(float(np.percentile(e, 95)), 4),
        "offset_error_ms_max": round(float(e.max()), 4),
        "estimated_drift_ppm": round(m.drift_ppm, 2) if m else None,
        "exchange_jitter_ms": round(m.jitter_ns / 1e6, 3) if m else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        out = {
            "transfer": bench_transfer(tmp, 2.0 if a.quick else 4.0, 2 if a.quick else 3),
            "preview_full_res": bench_preview(tmp, 30 if a.quick else 100, 1.0),
            "preview_quarter_res": bench_preview(tmp, 30 if a.quick else 100, 0.25),
            "sync_no_jitter": bench_sync(tmp, 8.0 if a.quick else 20.0, 0.0, 0.0),
            "sync_asymmetric_jitter": bench_sync(tmp, 8.0 if a.quick else 20.0, 1.5, 0.3),
        }
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
