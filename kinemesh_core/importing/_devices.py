"""Device recordings (Intel RealSense ``.bag``/``.db3``, Azure Kinect / Orbbec ``.mkv``) unpacked into one camera
of the generic folder (``intrinsics.json``, ``depth/<t_ns>.png``, ``color/<t_ns>.jpg``), which the folder reader
then validates and imports like any other. The drivers are imported only here, behind a one-line error naming
what to install.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from kinemesh_core.importing._errors import ImportFailure

log = logging.getLogger(__name__)


def _png_params() -> list[int]:
    """Fast PNG compression: the unpacked PNGs are read once by the importer, then deleted."""
    import cv2

    return [cv2.IMWRITE_PNG_COMPRESSION, 1]


def _write_camera(dest: Path, intrinsics: dict[str, Any]) -> None:
    (dest / "depth").mkdir(parents=True, exist_ok=True)
    (dest / "intrinsics.json").write_text(json.dumps(intrinsics, indent=1))


def _rs_intrinsics(i: Any, rs: Any, where: str) -> dict[str, Any]:
    coeffs = [float(c) for c in i.coeffs][:5]
    if i.model == rs.distortion.inverse_brown_conrady and any(coeffs):
        raise ImportFailure(where, "distortion: inverse Brown-Conrady coefficients are not supported (only forward)")
    if i.model == rs.distortion.none:
        coeffs = [0.0] * 5
    return {"width": int(i.width), "height": int(i.height), "fx": float(i.fx), "fy": float(i.fy),
            "cx": float(i.ppx), "cy": float(i.ppy), "distortion": coeffs}  # fmt: skip


def unpack_realsense(bag: Path, dest: Path) -> tuple[int, int]:
    """Unpack a RealSense recording into the camera folder ``dest``; returns its first and last frame time (ns).

    Depth (z16) keeps the recording's depth units; colour (rgb8/bgr8/rgba8/bgra8/yuyv) is re-encoded as JPEG
    with its own timestamp. Timestamps are the frames' own (``get_timestamp``, ms) as integer ns.
    """
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise ImportFailure(
            str(bag), "reading RealSense recordings needs pyrealsense2: pip install pyrealsense2"
        ) from None
    import cv2

    try:
        dev = rs.context().load_device(str(bag))
    except RuntimeError as exc:
        raise ImportFailure(str(bag), f"not a readable RealSense recording ({exc})") from None
    pb = dev.as_playback()
    pb.set_real_time(False)
    sensors = list(dev.query_sensors())
    depth_p = color_p = None
    unit = 0.001
    for s in sensors:
        for p in s.get_stream_profiles():
            if p.stream_type() == rs.stream.depth and p.format() == rs.format.z16 and depth_p is None:
                depth_p = p.as_video_stream_profile()
                if s.supports(rs.option.depth_units):
                    # Stored as float32 (1e-4 reads 9.9999997e-05): 6 significant digits give the intended unit.
                    unit = float(f"{float(s.get_option(rs.option.depth_units)):.6g}")
            elif p.stream_type() == rs.stream.color and color_p is None:
                color_p = p.as_video_stream_profile()
    if depth_p is None:
        raise ImportFailure(str(bag), "depth: the recording has no z16 depth stream")
    intr = _rs_intrinsics(depth_p.get_intrinsics(), rs, str(bag))
    intr["depth_unit_m"] = unit
    intr["model"] = "realsense"
    if color_p is not None:
        intr["color"] = _rs_intrinsics(color_p.get_intrinsics(), rs, str(bag))
        try:
            ex = color_p.get_extrinsics_to(depth_p)  # colour -> depth (column-major rotation)
        except RuntimeError:
            log.warning(
                "%s: no colour-to-depth extrinsics recorded; the colour camera is taken at the depth camera", bag
            )
        else:
            T = np.eye(4)
            T[:3, :3] = np.asarray(ex.rotation, dtype=np.float64).reshape(3, 3).T
            T[:3, 3] = ex.translation
            intr["T_depth_color"] = T.tolist()
    try:
        intr["serial"] = str(dev.get_info(rs.camera_info.serial_number))
    except RuntimeError:
        pass
    _write_camera(dest, intr)
    (dest / "color").mkdir(exist_ok=True)
    conv = {rs.format.rgb8: cv2.COLOR_RGB2BGR, rs.format.rgba8: cv2.COLOR_RGBA2BGR, rs.format.bgra8: cv2.COLOR_BGRA2BGR,
            rs.format.yuyv: cv2.COLOR_YUV2BGR_YUYV}  # fmt: skip
    q = rs.frame_queue(256, keep_frames=True)
    wanted = {depth_p.unique_id()} | ({color_p.unique_id()} if color_p is not None else set())
    # Playback runs from the first sensor's start: paused until every sensor is started, so that no stream's
    # first frames are played before its sensor listens.
    started = [s for s in sensors if any(p.unique_id() in wanted for p in s.get_stream_profiles())]
    for s in started:
        s.open([p for p in s.get_stream_profiles() if p.unique_id() in wanted])
    pb.pause()
    for s in started:
        s.start(q)
    pb.resume()
    params = _png_params()
    times: list[int] = []
    color_times: list[int] = []
    idle_since = time.monotonic()
    try:
        while True:
            ok, f = q.try_wait_for_frame(50)
            if not ok:
                if pb.current_status() == rs.playback_status.stopped or time.monotonic() - idle_since > 10.0:
                    break
                continue
            idle_since = time.monotonic()
            t = round(float(f.get_timestamp()) * 1e6)
            st = f.profile.stream_type()
            a = np.asanyarray(f.get_data())
            if st == rs.stream.depth:
                cv2.imwrite(str(dest / "depth" / f"{t}.png"), np.ascontiguousarray(a, dtype=np.uint16), params)
                times.append(t)
            elif st == rs.stream.color:
                fmt = f.profile.format()
                img = a if fmt == rs.format.bgr8 else cv2.cvtColor(a, conv[fmt]) if fmt in conv else None
                if img is None:
                    raise ImportFailure(str(bag), f"color: stream format {fmt} is not supported")
                _, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
                (dest / "color" / f"{t}.jpg").write_bytes(jpg.tobytes())
                color_times.append(t)
    finally:
        for s in sensors:
            try:
                s.stop()
                s.close()
            except RuntimeError:
                pass
    if not times:
        raise ImportFailure(str(bag), "depth: the recording holds no depth frame")
    return min(times + color_times), max(times + color_times)


def unpack_k4a(mkv: Path, dest: Path) -> tuple[int, int]:
    """Unpack an Azure Kinect / Orbbec ``.mkv`` into the camera folder ``dest`` through pyk4a's playback.

    Depth is in mm; colour (MJPG as recorded, or BGRA re-encoded) keeps its own device timestamp. The depth
    camera's first five distortion coefficients (k1, k2, p1, p2, k3 of K4A's rational model) are carried.
    """
    try:
        from pyk4a import CalibrationType, PyK4APlayback
    except ImportError:
        raise ImportFailure(
            str(mkv),
            "reading .mkv needs pyk4a and the Azure Kinect / Orbbec K4A SDK: install the SDK, then pip install pyk4a",
        ) from None
    import cv2

    pb = PyK4APlayback(str(mkv))
    try:
        pb.open()
    except Exception as exc:  # pyk4a raises its own K4AException
        raise ImportFailure(str(mkv), f"not a readable K4A recording ({exc})") from None
    try:
        cal = pb.calibration
        K = cal.get_camera_matrix(CalibrationType.DEPTH)
        dist = cal.get_distortion_coefficients(CalibrationType.DEPTH)
        k1, k2, p1, p2, k3 = (float(dist[i]) for i in (0, 1, 2, 3, 4))
        params = _png_params()
        times: list[int] = []
        color_times: list[int] = []
        (dest / "color").mkdir(parents=True, exist_ok=True)
        size: tuple[int, int] | None = None
        while True:
            try:
                cap = pb.get_next_capture()
            except EOFError:
                break
            if cap.depth is not None:
                t = int(cap.depth_timestamp_usec) * 1000
                d = np.ascontiguousarray(cap.depth, dtype=np.uint16)
                size = (d.shape[1], d.shape[0])
                (dest / "depth").mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(dest / "depth" / f"{t}.png"), d, params)
                times.append(t)
            if cap.color is not None:
                t = int(cap.color_timestamp_usec) * 1000
                c = cap.color
                data = c.tobytes() if c.ndim == 1 else cv2.imencode(".jpg", c[..., :3])[1].tobytes()
                (dest / "color" / f"{t}.jpg").write_bytes(data)
                color_times.append(t)
    finally:
        pb.close()
    if not times or size is None:
        raise ImportFailure(str(mkv), "depth: the recording holds no depth frame")
    intr = {"width": size[0], "height": size[1], "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
            "cy": float(K[1, 2]), "distortion": [k1, k2, p1, p2, k3], "depth_unit_m": 0.001, "model": "azure_kinect"}  # fmt: skip
    _write_camera(dest, intr)
    return min(times + color_times), max(times + color_times)
