"""Frames, reports and errors of the recording format."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.clock import ClockExchange, ClockModel

UInt16Image = NDArray[np.uint16]


class RecordingError(ValueError):
    """A recording (or session) that cannot be read at all; the message says what is wrong in plain words."""


def _check_image(name: str, a: Any, allow_none: bool) -> None:
    if a is None:
        if allow_none:
            return
        raise ValueError(f"Frame.{name} is required, got None")
    if not isinstance(a, np.ndarray) or a.dtype != np.uint16 or a.ndim != 2:
        got = f"{a.dtype} array of shape {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
        raise ValueError(f"Frame.{name} must be a 2-D uint16 array, got {got}")
    if a.shape[0] > 65535 or a.shape[1] > 65535 or a.size == 0:
        raise ValueError(f"Frame.{name} has an unsupported shape {a.shape}")


@dataclass(frozen=True, eq=False)
class Frame:
    """One sensor frame as recorded.

    Attributes
    ----------
    sensor_id, capture : which sensor and capture it belongs to.
    frame_index : the device's frame counter (gaps = dropped frames).
    t_sensor_ns : exposure time on the **sensor's own clock** (int64 ns, >= 0).
    depth_mm : (H, W) uint16 z-depth in millimetres, 0 = invalid.
    ir : (H, W) uint16 infrared intensity, or None.
    color_jpeg : the colour image as JPEG bytes, or None (colour may be absent on some frames).
    """

    sensor_id: str
    capture: str
    frame_index: int
    t_sensor_ns: int
    depth_mm: UInt16Image
    ir: UInt16Image | None = None
    color_jpeg: bytes | None = None

    def __post_init__(self) -> None:
        for name in ("frame_index", "t_sensor_ns"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                raise ValueError(f"Frame.{name} must be an int, got {v!r}")
            object.__setattr__(self, name, int(v))
        if self.frame_index < 0:
            raise ValueError(f"Frame.frame_index must be >= 0, got {self.frame_index}")
        if self.t_sensor_ns < 0:
            raise ValueError(f"Frame.t_sensor_ns must be >= 0 (MCAP log times are unsigned), got {self.t_sensor_ns}")
        _check_image("depth_mm", self.depth_mm, allow_none=False)
        _check_image("ir", self.ir, allow_none=True)
        if self.color_jpeg is not None and not isinstance(self.color_jpeg, bytes | bytearray | memoryview):
            raise ValueError(f"Frame.color_jpeg must be bytes or None, got {type(self.color_jpeg).__name__}")

    def same_content(self, other: Frame) -> bool:
        """True when every field, image and byte matches (dataclass ``==`` is disabled: arrays)."""
        return (
            self.sensor_id == other.sensor_id
            and self.capture == other.capture
            and self.frame_index == other.frame_index
            and self.t_sensor_ns == other.t_sensor_ns
            and np.array_equal(self.depth_mm, other.depth_mm)
            and (self.ir is None) == (other.ir is None)
            and (self.ir is None or other.ir is None or np.array_equal(self.ir, other.ir))
            and (None if self.color_jpeg is None else bytes(self.color_jpeg))
            == (None if other.color_jpeg is None else bytes(other.color_jpeg))
        )


@dataclass(frozen=True, eq=False)
class TimedFrame(Frame):
    """A :class:`Frame` with its time on the master clock (from the session's clock model)."""

    t_master_ns: int = field(kw_only=True)


@dataclass(frozen=True)
class ColorFrame:
    """One colour image with its own exposure time: ``t_sensor_ns`` on the sensor's clock, ``t_master_ns`` on
    the master clock (from the session's clock model), ``jpeg`` the image as JPEG bytes."""

    sensor_id: str
    capture: str
    t_sensor_ns: int
    t_master_ns: int
    jpeg: bytes


@dataclass(frozen=True)
class FrameGap:
    """``missing`` frames were dropped between ``after_index`` and the next recorded frame."""

    after_index: int
    missing: int


@dataclass(frozen=True)
class RecordingReport:
    """What :func:`check_recording` found in one MCAP file.

    ``ok`` is True when the file is complete and undamaged. ``problems`` are sentences for a person;
    ``error`` is set when nothing could be read at all (then the other fields are empty).
    """

    path: str
    size_bytes: int
    sensor_id: str | None = None
    capture: str | None = None
    format_version: int | None = None
    software: str | None = None
    compression: str | None = None
    complete: bool = False
    truncated: bool = False
    corrupt_chunks: int = 0
    verified: bool = False
    n_frames: int = 0
    n_frames_with_ir: int | None = None  # None: not counted (summary-only check of a complete file)
    n_frames_with_color: int | None = None
    first_frame_index: int | None = None
    last_frame_index: int | None = None
    dropped_frames: int = 0
    gaps: tuple[FrameGap, ...] = ()
    t_first_sensor_ns: int | None = None
    t_last_sensor_ns: int | None = None
    n_clock_exchanges: int = 0
    n_clock_models: int = 0
    out_of_order: int = 0
    intact_bytes: int = 0
    problems: tuple[str, ...] = ()
    error: str | None = None
    sha256: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None and self.complete and not self.problems

    @property
    def duration_s(self) -> float:
        if self.t_first_sensor_ns is None or self.t_last_sensor_ns is None:
            return 0.0
        return (self.t_last_sensor_ns - self.t_first_sensor_ns) / 1e9

    @property
    def rate_hz(self) -> float:
        """Measured frame rate: (frames - 1) / duration (0 with fewer than 2 frames)."""
        d = self.duration_s
        return (self.n_frames - 1) / d if self.n_frames >= 2 and d > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["gaps"] = [{"after_index": g.after_index, "missing": g.missing} for g in self.gaps]
        d["problems"] = list(self.problems)
        d["ok"] = self.ok
        d["duration_s"] = self.duration_s
        d["rate_hz"] = self.rate_hz
        return d


@dataclass(frozen=True, eq=False)
class RecordingContents:
    """Everything in one recording, loaded in memory (:func:`read_recording`; use iterators for long takes)."""

    frames: tuple[Frame, ...]
    clock_exchanges: tuple[ClockExchange, ...]
    clock_models: tuple[ClockModel, ...]
    report: RecordingReport
