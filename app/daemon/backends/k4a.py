"""Azure Kinect / Orbbec Femto (K4A-compatible) cameras through ``pyk4a`` (optional: ``pip install kinemesh[k4a]``;
it needs the Azure Kinect or Orbbec K4A SDK installed on the board).

Frames are stamped with the daemon clock on arrival, like every backend (see :mod:`.realsense`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app.daemon.backends.base import BackendUnavailable, RawFrame, SensorBackend
from app.daemon.clock import DaemonClock
from app.protocol import SensorDescription


class K4ABackend(SensorBackend):
    name = "k4a"

    def __init__(self, clock: DaemonClock, *, fps: float = 30.0, device_id: int = 0) -> None:
        self.clock = clock
        self.fps = int(fps)
        self.device_id = device_id
        self.color = False
        self._dev: Any = None
        self._seq = 0

    def open(self) -> SensorDescription:
        try:
            import pyk4a  # optional driver
        except ImportError:
            raise BackendUnavailable(
                "pyk4a is not installed: pip install kinemesh[k4a] (it needs the Azure Kinect / Orbbec K4A SDK)"
            ) from None
        except OSError as exc:  # pyk4a present but the SDK's shared library is missing
            raise BackendUnavailable(f"pyk4a cannot load the K4A SDK ({exc}): install the Azure Kinect SDK") from None
        if pyk4a.connected_device_count() == 0:
            raise BackendUnavailable("no K4A device found: check the USB 3 cable and power, then `k4aviewer`")
        fps_enum = {5: pyk4a.FPS.FPS_5, 15: pyk4a.FPS.FPS_15, 30: pyk4a.FPS.FPS_30}
        if self.fps not in fps_enum:
            raise BackendUnavailable(f"K4A runs at 5, 15 or 30 fps, not {self.fps}")
        cfg = pyk4a.Config(
            color_resolution=pyk4a.ColorResolution.RES_720P if self.color else pyk4a.ColorResolution.OFF,
            color_format=pyk4a.ImageFormat.COLOR_MJPG,
            depth_mode=pyk4a.DepthMode.NFOV_UNBINNED,
            camera_fps=fps_enum[self.fps],
            synchronized_images_only=self.color,
        )
        self._dev = pyk4a.PyK4A(cfg, device_id=self.device_id)
        self._dev.start()
        calib = self._dev.calibration
        K = calib.get_camera_matrix(pyk4a.CalibrationType.DEPTH)
        return SensorDescription(
            model="k4a",
            depth_width=640,
            depth_height=576,
            fps=float(self.fps),
            has_ir=True,
            has_color=self.color,
            depth_intrinsics={
                "width": 640,
                "height": 576,
                "fx": float(K[0, 0]),
                "fy": float(K[1, 1]),
                "cx": float(K[0, 2]),
                "cy": float(K[1, 2]),
            },
        )

    def configure(self, *, fps: float | None, resolution_scale: float | None, color: bool | None) -> None:
        if resolution_scale not in (None, 1.0):
            raise ValueError("the k4a backend streams at its depth mode's resolution; resolution_scale must be 1")
        if fps is not None:
            self.fps = int(fps)
        if color is not None:
            self.color = bool(color)

    def read(self, timeout_s: float) -> RawFrame | None:
        try:
            cap = self._dev.get_capture(timeout=int(timeout_s * 1000))
        except Exception:  # pyk4a raises K4ATimeoutException on timeout
            return None
        t_sensor = self.clock.now_ns()
        if cap.depth is None:
            return None
        self._seq += 1
        ir = cap.ir.astype(np.uint16) if cap.ir is not None else None
        color = bytes(cap.color) if (self.color and cap.color is not None) else None
        return RawFrame(t_sensor, cap.depth.astype(np.uint16), ir, color, self._seq)

    def close(self) -> None:
        if self._dev is not None:
            self._dev.stop()
            self._dev = None
