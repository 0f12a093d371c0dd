"""The interface every sensor backend implements, and the errors it raises."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from app.protocol import SensorDescription


class BackendUnavailable(RuntimeError):
    """The backend cannot run here: a driver is not installed or no device is connected.

    The message says what to do (``pip install kinemesh[realsense]``, plug the camera in, …).
    """


@dataclass(frozen=True)
class RawFrame:
    """One frame as a backend delivers it.

    Attributes
    ----------
    t_sensor_ns : int
        Capture time on the daemon's clock (:class:`app.daemon.clock.DaemonClock`).
    depth_mm : (H, W) uint16
        z-depth in millimetres, 0 = invalid.
    ir : (H, W) uint16 or None
    color_jpeg : bytes or None
    sequence : int
        The backend's own frame counter; a jump of more than one is a frame the sensor dropped.
    """

    t_sensor_ns: int
    depth_mm: NDArray[np.uint16]
    ir: NDArray[np.uint16] | None = None
    color_jpeg: bytes | None = None
    sequence: int = 0


class SensorBackend(ABC):
    """A source of depth frames. ``read`` is called from one acquisition thread only."""

    name: str = "base"

    @abstractmethod
    def open(self) -> SensorDescription:
        """Open the device (or source); raises :class:`BackendUnavailable` when it cannot."""

    @abstractmethod
    def read(self, timeout_s: float) -> RawFrame | None:
        """Block until the next frame (``None`` after ``timeout_s`` without one)."""

    def configure(self, *, fps: float | None, resolution_scale: float | None, color: bool | None) -> None:
        """Change the stream (only between captures). Backends that cannot, raise ``ValueError``."""
        if fps is not None or resolution_scale is not None or color is not None:
            raise ValueError(f"the {self.name} backend cannot be reconfigured")

    def on_capture(self, capture: str | None, start_at_sensor_ns: int | None) -> None:  # noqa: B027
        """A capture named ``capture`` was armed to start at ``start_at_sensor_ns`` (``None``: it finished).

        Real sensors ignore this; the ``sim`` backend's simulated athlete follows the studio's wizard with it
        (off the floor for ``calibration*``, A-pose for ``init*``, the take's motion from its start otherwise).
        """

    def close(self) -> None:  # noqa: B027 - optional hook: most backends hold nothing to release
        """Release the device."""
