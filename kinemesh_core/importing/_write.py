"""Write a validated source as an ordinary session folder, all or nothing.

The session is written into a hidden temporary folder next to ``out`` and renamed into place at the end: an
import that fails (an unreadable PNG in the middle of a take) leaves nothing behind.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.calibration.external import external_calibration
from kinemesh_core.calibration.report import save_calibration
from kinemesh_core.importing._errors import ImportFailure
from kinemesh_core.importing._folder import CameraSource, FolderRecording
from kinemesh_core.recording import (
    CALIBRATION_FILE,
    CaptureInfo,
    Frame,
    RecordingWriter,
    SensorInfo,
    SessionManifest,
    recording_path,
    write_manifest,
)

T = TypeVar("T")
R = TypeVar("R")


@dataclass(frozen=True)
class ImportedCapture:
    """One capture as written: its depth frames and colour images per camera."""

    name: str
    kind: str
    duration_s: float
    depth_frames: dict[str, int]
    color_frames: dict[str, int]


@dataclass(frozen=True)
class ImportResult:
    """What :func:`import_source` wrote: the session folder, its captures, and how fast."""

    session_dir: Path
    source: str
    sensors: tuple[str, ...]
    captures: tuple[ImportedCapture, ...]
    calibration_written: bool
    clock_kind: str
    depth_frames: int
    elapsed_s: float

    @property
    def frames_per_s(self) -> float:
        return self.depth_frames / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def to_dict(self) -> dict[str, object]:
        return {
            "session_dir": str(self.session_dir),
            "source": self.source,
            "sensors": list(self.sensors),
            "clock": self.clock_kind,
            "calibration_written": self.calibration_written,
            "depth_frames": self.depth_frames,
            "elapsed_s": round(self.elapsed_s, 3),
            "frames_per_s": round(self.frames_per_s, 1),
            "captures": [
                {
                    "name": c.name,
                    "kind": c.kind,
                    "duration_s": c.duration_s,
                    "depth_frames": c.depth_frames,
                    "color_frames": c.color_frames,
                }
                for c in self.captures
            ],
        }


def ordered_map(fn: Callable[[T], R], items: Iterable[T], workers: int, window: int = 8) -> Iterator[R]:
    """``map(fn, items)`` on ``workers`` threads, in order, with at most ``window`` results in flight (memory stays
    bounded on long takes). PNG and JPEG decoding release the GIL, so threads overlap."""
    if workers <= 1:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(workers) as pool:
        pending: deque[Future[R]] = deque()
        for it in items:
            pending.append(pool.submit(fn, it))
            if len(pending) >= window:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def prepare_out(out: Path) -> Path:
    """A fresh temporary folder next to ``out``; ImportFailure when ``out`` exists and is not an empty folder."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ImportFailure(str(out), "--out: already exists and is not empty; choose a new session folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.importing-", dir=out.parent))


def finish_out(tmp: Path, out: Path) -> None:
    """Move the finished session into place (an empty ``out`` folder is replaced)."""
    if out.is_dir():
        out.rmdir()
    os.replace(tmp, out)


def depth_to_mm(depth: NDArray[np.uint16], unit_m: float) -> NDArray[np.uint16]:
    """Depth in ``unit_m`` per count as uint16 millimetres (0 stays 0; beyond 65.535 m becomes 0, no data)."""
    if unit_m == 0.001:
        return depth
    mm = np.rint(depth.astype(np.float64) * (unit_m * 1000.0))
    mm[mm > 65535] = 0
    return mm.astype(np.uint16)


def _read_png16(path: Path, rel: str, what: str, shape: tuple[int, int]) -> NDArray[np.uint16]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImportFailure(rel, f"{what}: not a readable PNG")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise ImportFailure(
            rel, f"{what}: must be a 16-bit single-channel PNG, got {img.dtype} with shape {tuple(img.shape)}"
        )
    if img.shape != shape:
        raise ImportFailure(
            rel, f"{what}: image is {img.shape[1]}x{img.shape[0]}, intrinsics.json says {shape[1]}x{shape[0]}"
        )
    return np.ascontiguousarray(img)


def _read_jpeg(path: Path, rel: str) -> bytes:
    data = path.read_bytes()
    if not data.startswith(b"\xff\xd8"):
        raise ImportFailure(rel, "color: not a JPEG file")
    return data


def _write_camera_capture(
    rec: FolderRecording, cam: CameraSource, cap_name: str, di: NDArray[np.int64], ci: NDArray[np.int64],
    path: Path, workers: int,
) -> None:  # fmt: skip
    shape = (cam.depth.height, cam.depth.width)
    root = rec.root

    def load(k: int) -> Frame:
        p = cam.depth_files[k]
        t = int(cam.depth_t_ns[k])
        rel = p.relative_to(root).as_posix()
        depth = depth_to_mm(_read_png16(p, rel, "depth", shape), cam.depth_unit_m)
        ir = None
        irp = cam.ir_files.get(t)
        if irp is not None:
            ir = _read_png16(irp, irp.relative_to(root).as_posix(), "ir", shape)
        return Frame(cam.name, cap_name, k, t, depth, ir)

    col_t = cam.color_t_ns[ci]
    with RecordingWriter(path, sensor_id=cam.name, capture=cap_name) as w:
        t0 = int(cam.depth_t_ns[di[0]]) if di.size else int(col_t[0])
        w.write_clock_model(cam.clock, t_sensor_ns=max(t0, 0))
        j = 0
        for frame in ordered_map(load, di.tolist(), workers):
            while j < ci.size and int(col_t[j]) <= frame.t_sensor_ns:
                p = cam.color_files[int(ci[j])]
                w.write_color(int(col_t[j]), _read_jpeg(p, p.relative_to(root).as_posix()))
                j += 1
            w.write_frame(frame)
        while j < ci.size:
            p = cam.color_files[int(ci[j])]
            w.write_color(int(col_t[j]), _read_jpeg(p, p.relative_to(root).as_posix()))
            j += 1


def write_folder_session(
    rec: FolderRecording,
    out: str | Path,
    *,
    workers: int = 2,
    progress: Callable[[int], None] | None = None,
    source: str | None = None,
) -> ImportResult:
    """Write ``rec`` as the session folder ``out`` (recordings, ``session.json``, ``calibration.json`` when the
    rig gave poses). All or nothing: ``out`` appears only when everything was written.

    ``progress`` is called with the number of depth frames written after each camera's capture; ``source`` names
    the source in the session's description (default ``rec.root``).
    """
    label = source or str(rec.root)
    t_start = time.perf_counter()
    out_p = Path(out)
    tmp = prepare_out(out_p)
    try:
        caps: list[CaptureInfo] = []
        done: list[ImportedCapture] = []
        n_total = 0
        for cap in rec.captures:
            sensors: list[str] = []
            nd: dict[str, int] = {}
            nc: dict[str, int] = {}
            for cam in rec.cameras:
                di, ci = rec.depth_in(cam, cap), rec.color_in(cam, cap)
                if di.size == 0:
                    continue  # this camera recorded nothing of the capture: it is left out of it
                _write_camera_capture(rec, cam, cap.name, di, ci, recording_path(tmp, cap.name, cam.name), workers)
                sensors.append(cam.name)
                nd[cam.name], nc[cam.name] = int(di.size), int(ci.size)
                n_total += int(di.size)
                if progress is not None:
                    progress(n_total)
            all_cams = len(sensors) == len(rec.cameras)
            caps.append(CaptureInfo(cap.name, cap.kind, () if all_cams else tuple(sensors), duration_s=cap.duration_s,
                                    notes=f"imported from {Path(label).name}"))  # fmt: skip
            done.append(ImportedCapture(cap.name, cap.kind, cap.duration_s, nd, nc))
        sensors_info = tuple(
            SensorInfo(
                sensor_id=c.name,
                model=c.model,
                depth=c.depth,
                color=c.color,
                T_depth_color=c.T_depth_color,
                serial=c.serial,
                nominal_rate_hz=c.nominal_rate_hz,
            )
            for c in rec.cameras
        )
        write_manifest(
            tmp,
            SessionManifest(
                session_id=rec.session_id,
                sensors=sensors_info,
                captures=tuple(caps),
                description=f"imported from {label} (clock: {rec.clock_kind})",
            ),
        )
        have_poses = all(c.pose is not None for c in rec.cameras)
        if have_poses:
            poses = {c.name: c.pose for c in rec.cameras if c.pose is not None}
            result = external_calibration(poses, {c.name: c.depth for c in rec.cameras}, source="rig.yaml")
            save_calibration(tmp / CALIBRATION_FILE, result)
        finish_out(tmp, out_p)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ImportResult(
        session_dir=out_p,
        source=label,
        sensors=tuple(c.name for c in rec.cameras),
        captures=tuple(done),
        calibration_written=have_poses,
        clock_kind=rec.clock_kind,
        depth_frames=n_total,
        elapsed_s=time.perf_counter() - t_start,
    )
