"""Intel RealSense depth cameras through ``pyrealsense2`` (optional: ``pip install kinemesh[realsense]``).

Frames are stamped with the daemon clock on arrival (the clock the master synchronises); the device's own
timestamp is not used, so one clock model covers every backend.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from app.daemon.backends.base import BackendUnavailable, RawFrame, SensorBackend
from app.daemon.clock import DaemonClock
from app.protocol import SensorDescription


class RealSenseBackend(SensorBackend):
    name = "realsense"

    def __init__(self, clock: DaemonClock, *, fps: float = 30.0, width: int = 640, height: int = 480) -> None:
        self.clock = clock
        self.fps, self.width, self.height = int(fps), width, height
        self.color = False
        self._pipe: Any = None
        self._scale_mm = 1.0
        self._seq = 0

    def open(self) -> SensorDescription:
        try:
            import pyrealsense2 as rs  # optional driver
        except ImportError:
            raise BackendUnavailable("pyrealsense2 is not installed: pip install kinemesh[realsense]") from None
        if len(rs.context().query_devices()) == 0:
            raise BackendUnavailable("no RealSense device found: check the USB 3 cable and `rs-enumerate-devices`")
        cfg = rs.config()
        cfg.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        cfg.enable_stream(rs.stream.infrared, 1, self.width, self.height, rs.format.y8, self.fps)
        if self.color:
            cfg.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        self._pipe = rs.pipeline()
        profile = self._pipe.start(cfg)
        depth_sensor = profile.get_device().first_depth_sensor()
        self._scale_mm = float(depth_sensor.get_depth_scale()) * 1000.0
        intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        return SensorDescription(
            model="realsense",
            depth_width=intr.width,
            depth_height=intr.height,
            fps=float(self.fps),
            has_ir=True,
            has_color=self.color,
            depth_intrinsics={
                "width": intr.width,
                "height": intr.height,
                "fx": intr.fx,
                "fy": intr.fy,
                "cx": intr.ppx,
                "cy": intr.ppy,
                "distortion": [float(c) for c in intr.coeffs][:5],
            },
        )

    def configure(self, *, fps: float | None, resolution_scale: float | None, color: bool | None) -> None:
        if resolution_scale not in (None, 1.0):
            raise ValueError("the realsense backend streams at its configured resolution; resolution_scale must be 1")
        if fps is not None:
            self.fps = int(fps)
        if color is not None:
            self.color = bool(color)

    def read(self, timeout_s: float) -> RawFrame | None:
        ok, frames = self._pipe.try_wait_for_frames(int(timeout_s * 1000))
        t_sensor = self.clock.now_ns()
        if not ok:
            return None
        depth = np.asanyarray(frames.get_depth_frame().get_data())
        if self._scale_mm != 1.0:
            depth = np.clip(depth.astype(np.float64) * self._scale_mm, 0, 65535)
        ir = np.asanyarray(frames.get_infrared_frame(1).get_data()).astype(np.uint16)
        color_jpeg = None
        if self.color:
            from PIL import Image  # only when colour is on

            buf = io.BytesIO()
            Image.fromarray(np.asanyarray(frames.get_color_frame().get_data())).save(buf, format="JPEG", quality=90)
            color_jpeg = buf.getvalue()
        self._seq = int(frames.get_frame_number())
        return RawFrame(t_sensor, depth.astype(np.uint16), ir, color_jpeg, self._seq)

    def close(self) -> None:
        if self._pipe is not None:
            self._pipe.stop()
            self._pipe = None
