"""The ``playback`` backend: replays one sensor of a recorded session as if it were live.

Frames come out at their recorded intervals (paced on the host clock) and are stamped with the daemon clock at
the moment they are delivered — a replayed frame is a new observation of the daemon, so its time is the daemon's
time; the recorded sensor times only set the pacing. In lockstep mode (``epoch_host_ns``) frame *k* is scheduled
at ``epoch + (t_master(k) − t0)`` from the recording's own clock model, and stamped with that scheduled instant
(on the daemon clock): several playback daemons with one epoch replay the rig with its cross-sensor timing. ``sequence`` follows the recorded frame index (a recorded
gap stays a gap). Reads with :mod:`kinemesh_core.recording` (numpy + mcap only).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from app.daemon.backends.base import BackendUnavailable, RawFrame, SensorBackend
from app.daemon.clock import DaemonClock
from app.protocol import SensorDescription


class PlaybackBackend(SensorBackend):
    name = "playback"

    def __init__(
        self,
        clock: DaemonClock,
        session_dir: Path,
        *,
        capture: str | None = None,
        sensor_id: str,
        loop: bool = True,
        epoch_host_ns: int = 0,
    ) -> None:
        self.clock = clock
        self.session_dir = Path(session_dir)
        self.capture = capture
        self.sensor_id = sensor_id
        self.loop = loop
        self._frames: Iterator[Any] | None = None
        self._path: Path | None = None
        self._prev_t_rec: int | None = None
        self._next_host: float = 0.0
        self._seq_base = 0
        self._last_seq = -1
        # Lockstep: with an epoch, frame times follow the recording's master time, so several playback daemons
        # started with the same epoch replay the rig as it was recorded (cross-sensor timing kept).
        self.epoch_host_ns = int(epoch_host_ns)
        self._model: Any = None
        self._t0_master = 0
        self._loop_ns = 0
        self._loops = 0
        self._pending: Any = None

    def open(self) -> SensorDescription:
        from kinemesh_core.recording import RecordingError, open_session

        try:
            session = open_session(self.session_dir)
        except RecordingError as exc:
            raise BackendUnavailable(f"cannot replay {self.session_dir}: {exc}") from None
        m = session.manifest
        if self.sensor_id not in m.sensor_ids:
            raise BackendUnavailable(
                f"session {self.session_dir} has no sensor {self.sensor_id!r}; it has {list(m.sensor_ids)} "
                "(choose with --sensor)"
            )
        if self.capture is None:
            caps = [c.name for c in m.captures if c.kind == "take"] or [c.name for c in m.captures]
            if not caps:
                raise BackendUnavailable(f"session {self.session_dir} has no captures to replay")
            self.capture = caps[0]
        path = session.recording_path(self.capture, self.sensor_id)
        if not path.is_file():
            raise BackendUnavailable(f"{path} does not exist: sensor {self.sensor_id} did not record {self.capture}")
        self._path = path
        if self.epoch_host_ns:
            from kinemesh_core.recording import read_frame_index

            try:
                models = {s: session.clock_model(self.capture, s) for s in session.sensors(self.capture)}
            except RecordingError as exc:
                raise BackendUnavailable(f"lockstep playback needs clock models: {exc}") from None
            spans = []
            for s, mdl in models.items():
                idx = read_frame_index(session.recording_path(self.capture, s))
                if len(idx):
                    spans.append((int(mdl.to_master(int(idx[0, 1]))), int(mdl.to_master(int(idx[-1, 1])))))
            self._model = models[self.sensor_id]
            self._t0_master = min(a for a, _ in spans)
            self._loop_ns = max(b for _, b in spans) - self._t0_master + 33_000_000
        info = m.sensor(self.sensor_id)
        self._restart()
        return SensorDescription(
            model=f"playback-{info.model}",
            depth_width=info.depth.width,
            depth_height=info.depth.height,
            fps=float(info.nominal_rate_hz),
            has_ir=True,
            has_color=info.color is not None,
            depth_intrinsics=info.depth.to_dict(),
            color_intrinsics=info.color.to_dict() if info.color is not None else None,
            T_depth_color=info.T_depth_color.tolist(),
        )

    def _restart(self) -> None:
        from kinemesh_core.recording import iter_frames

        assert self._path is not None
        self._frames = iter_frames(self._path)
        self._prev_t_rec = None
        self._seq_base = self._last_seq + 1 - self._first_index()

    def _first_index(self) -> int:
        from kinemesh_core.recording import read_frame_index

        assert self._path is not None
        idx = read_frame_index(self._path)
        return int(idx[0, 0]) if len(idx) else 0

    def read(self, timeout_s: float) -> RawFrame | None:
        assert self._frames is not None, "open() first"
        f = self._pending if self._pending is not None else next(self._frames, None)
        self._pending = None
        if f is None:
            if not self.loop:
                time.sleep(timeout_s)
                return None
            self._restart()
            self._loops += 1
            f = next(self._frames, None)
            if f is None:
                raise BackendUnavailable(f"{self._path} holds no frames")
        if self._model is not None:
            target = (
                self.epoch_host_ns
                + self._loops * self._loop_ns
                + int(self._model.to_master(f.t_sensor_ns))
                - self._t0_master
            )
            wait_s = (target - time.time_ns()) / 1e9
            if wait_s > timeout_s:  # not yet: keep the frame for the next call
                time.sleep(timeout_s)
                self._pending = f
                return None
            if wait_s > 0:
                time.sleep(wait_s)
            seq = self._seq_base + f.frame_index
            self._last_seq = seq
            # Stamped with its scheduled exposure instant on the daemon clock: the content *is* the scene at that
            # instant, whatever the wake-up latency of this (possibly busy) process.
            return RawFrame(self.clock.host_to_sensor(target), f.depth_mm, f.ir, f.color_jpeg, seq)
        now = time.monotonic()
        if self._prev_t_rec is None:
            self._next_host = now
        else:
            self._next_host += max(0, f.t_sensor_ns - self._prev_t_rec) / 1e9
        self._prev_t_rec = f.t_sensor_ns
        wait = self._next_host - now
        if wait > 0:
            time.sleep(min(wait, 1.0))
        elif wait < -0.5:  # fell far behind (slow disk): resynchronise rather than burst
            self._next_host = now
        seq = self._seq_base + f.frame_index
        self._last_seq = seq
        return RawFrame(self.clock.now_ns(), f.depth_mm, f.ir, f.color_jpeg, seq)
