"""Small synthetic recordings and sessions for the recording tests (tiny images keep them fast)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.clock import ClockExchange, ClockModel
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.recording import (
    CaptureInfo,
    Frame,
    RecordingWriter,
    SensorInfo,
    SessionManifest,
    recording_path,
    write_manifest,
)

W, H = 32, 24
PERIOD_NS = 33_333_333


def tiny_intrinsics() -> CameraIntrinsics:
    return CameraIntrinsics(W, H, 20.0, 20.0, 15.5, 11.5, min_depth_m=0.5, max_depth_m=4.5)


def make_frame(sensor_id: str, capture: str, i: int, t_ns: int, rng: np.random.Generator) -> Frame:
    depth = rng.integers(0, 65535, (H, W), dtype=np.uint16)  # full range: catches byte-order bugs
    ir = rng.integers(0, 65535, (H, W), dtype=np.uint16) if i % 4 != 1 else None
    jpeg = bytes(rng.integers(0, 256, int(rng.integers(50, 300)), dtype=np.uint8)) if i % 3 != 2 else None
    return Frame(sensor_id, capture, i, t_ns, depth, ir, jpeg)


def synthetic_exchanges(
    model_true: ClockModel,
    t_master_start_ns: int,
    duration_s: float,
    rate_hz: float,
    rng: np.random.Generator,
    *,
    base_delay_ns: float = 150_000.0,
    jitter_fwd_ns: float = 400_000.0,
    jitter_bwd_ns: float = 1_200_000.0,
) -> list[ClockExchange]:
    """PTP exchanges through a network with a fixed symmetric base delay and asymmetric exponential jitter."""
    n = int(duration_s * rate_hz)
    t1 = t_master_start_ns + (np.arange(n) * (1e9 / rate_hz)).astype(np.int64) + rng.integers(0, 1000, n)
    fwd = (base_delay_ns + rng.exponential(jitter_fwd_ns, n)).astype(np.int64)
    bwd = (base_delay_ns + rng.exponential(jitter_bwd_ns, n)).astype(np.int64)
    turnaround = rng.integers(20_000, 200_000, n)
    t2 = model_true.to_sensor(t1 + fwd)
    t3 = t2 + turnaround
    t4 = model_true.to_master(t3) + bwd
    return [ClockExchange(int(a), int(b), int(c), int(d)) for a, b, c, d in zip(t1, t2, t3, t4, strict=True)]


def write_recording(
    path: Path,
    sensor_id: str,
    capture: str,
    n_frames: int,
    *,
    t0_sensor_ns: int,
    seed: int = 0,
    drop: tuple[int, ...] = (),
    exchanges: list[ClockExchange] | None = None,
    chunk_max_s: float = 0.25,
    compression: str = "lz4",
) -> list[Frame]:
    rng = np.random.default_rng(seed)
    frames: list[Frame] = []
    with RecordingWriter(
        path,
        sensor_id=sensor_id,
        capture=capture,
        chunk_max_s=chunk_max_s,
        compression=compression,  # type: ignore[arg-type]
    ) as w:
        ex = list(exchanges or [])
        for i in range(n_frames):
            t = t0_sensor_ns + i * PERIOD_NS + int(rng.normal(0, 400_000))
            if frames and t <= frames[-1].t_sensor_ns:
                t = frames[-1].t_sensor_ns + 1
            if i in drop:
                continue
            f = make_frame(sensor_id, capture, i, t, rng)
            w.write_frame(f)
            frames.append(f)
            while ex and ex[0].t2_sensor_ns <= t:
                w.write_clock_exchange(ex.pop(0))
        for e in ex:
            w.write_clock_exchange(e)
    return frames


def write_session(
    root: Path, sensors: dict[str, ClockModel], *, n_frames: int = 30, t_master0_ns: int = 1_765_000_000_000_000_000
) -> SessionManifest:
    """A session with a calibration capture and one take; each sensor's clock follows its true model."""
    rng = np.random.default_rng(42)
    infos = tuple(
        SensorInfo(
            sensor_id=s,
            model="ideal",
            depth=tiny_intrinsics(),
            color=CameraIntrinsics(64, 48, 40.0, 40.0, 31.5, 23.5),
            T_depth_color=np.array([[1, 0, 0, 0.052], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
            serial=f"SN-{s}",
        )
        for s in sensors
    )
    caps = (CaptureInfo("calibration", "calibration"), CaptureInfo("take-001", "take", duration_s=n_frames / 30))
    manifest = SessionManifest("test-session", infos, caps, marker_grid=MarkerGrid())
    write_manifest(root, manifest)
    for k, (sid, model) in enumerate(sensors.items()):
        for cap, n in (("calibration", 4), ("take-001", n_frames)):
            ex = synthetic_exchanges(model, t_master0_ns - 2_000_000_000, 2 + n / 30 + 1, 10.0, rng)
            t0 = model.to_sensor(t_master0_ns + k * 7_000_000)
            write_recording(recording_path(root, cap, sid), sid, cap, n, t0_sensor_ns=t0, seed=k, exchanges=ex)
    return manifest
