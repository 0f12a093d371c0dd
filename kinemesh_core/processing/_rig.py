"""A calibrated rig: per sensor the depth camera and its pose, and the one way depth images become points.

Full-resolution frames (a recording) and the daemons' previews (every ``step``-th pixel of the full frame, as the
daemon's ``downsample_preview`` keeps them) go through the same :class:`CalibratedRig`: the pinhole of a preview is
the full one divided by ``step`` (:meth:`~kinemesh_core.camera.CameraIntrinsics.subsampled`), and the depth-edge
threshold between neighbouring pixels grows with ``step`` (they are ``step`` full pixels apart).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.calibration import CalibrationResult, load_calibration
from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.observations import DepthProjector, Observation, ObservationOptions
from kinemesh_core.processing._background import SceneBackground
from kinemesh_core.processing._errors import ProcessingError
from kinemesh_core.recording import Session, TimedFrame
from kinemesh_core.timing import stage
from kinemesh_core.typed import Array

__all__ = [
    "FLOOR_NOISE_MARGIN",
    "FLOOR_TILT_TOLERANCE_RAD",
    "FLOOR_TOLERANCE_M",
    "CalibratedRig",
    "FloorPlane",
    "RigCamera",
    "find_floor",
    "floor_noise_m",
    "preview_step",
]

#: A floor found farther than this from z = 0 of the calibration's world, or tilted by more than
#: :data:`FLOOR_TILT_TOLERANCE_RAD` from level, is a calibration whose world is not the floor's (off in height,
#: tilted, or another "up"): the processing moves the world onto the floor (:meth:`CalibratedRig.moved`,
#: :meth:`FloorPlane.T_level_world`).
FLOOR_TOLERANCE_M = 0.01
FLOOR_TILT_TOLERANCE_RAD = float(np.radians(0.3))

#: The floor cut is at least this many standard deviations of the floor's depth noise where the athlete stands
#: (:func:`floor_noise_m`) above the floor, and never below ``ObservationOptions.floor_margin_m`` (2 cm): a noisy
#: sensor's floor points must not stand for feet.
FLOOR_NOISE_MARGIN = 2.3


def preview_step(full_width: int, width: int) -> int:
    """The pixel step of a preview ``width`` pixels wide cut from a ``full_width`` frame.

    The daemon keeps every ``step``-th pixel with ``step = ceil(full_width / max_width)``, so the preview is
    ``ceil(full_width / step)`` wide, and ``ceil(full_width / width)`` gives ``step`` back.
    """
    if width < 1 or full_width < 1:
        raise ValueError(f"preview_step: widths must be >= 1, got full_width={full_width}, width={width}")
    return max(1, -(-int(full_width) // int(width)))


@dataclass(frozen=True)
class RigCamera:
    """One calibrated sensor: its depth camera (full resolution), ``T_world_camera`` (4, 4) and the depth bias
    the calibration estimated (mm, measured minus true z; 0 when none was estimated)."""

    sensor_id: str
    intrinsics: CameraIntrinsics
    T_world_camera: Array
    depth_bias_mm: float = 0.0


@dataclass(frozen=True)
class CalibratedRig:
    """The calibrated sensors of a session, and depth → world points for their frames and previews.

    Build it with :meth:`from_session` (the recording's depth cameras, the calibration's poses) or
    :meth:`from_calibration` (the calibration's own cameras: the live track before the take is on disk).
    ``skipped`` names the sensors left out and why (not in the calibration, failed calibration).
    """

    cameras: Mapping[str, RigCamera]
    skipped: Mapping[str, str] = field(default_factory=dict)
    options: ObservationOptions = field(default_factory=ObservationOptions)
    background: SceneBackground | None = None  # the static scene blanked in every full frame (observe)
    _projectors: dict[tuple[str, int, int], DepthProjector] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ProcessingError(
                "no calibrated sensor: run the calibration again (`kinemesh calibrate SESSION`)"
                + (f"; left out: {dict(self.skipped)}" if self.skipped else "")
            )

    @classmethod
    def from_calibration(
        cls,
        calibration: CalibrationResult,
        *,
        intrinsics: Mapping[str, CameraIntrinsics] | None = None,
        sensors: tuple[str, ...] | None = None,
        options: ObservationOptions | None = None,
    ) -> CalibratedRig:
        """The sensors ``sensors`` (default: every calibrated one) with their poses from ``calibration`` and
        their depth cameras from ``intrinsics`` (default: the calibration's). Raises :class:`ProcessingError`
        when none is calibrated."""
        by_id = {c.sensor_id: c for c in calibration.cameras}
        wanted = sensors if sensors is not None else tuple(by_id)
        cams: dict[str, RigCamera] = {}
        skipped: dict[str, str] = {}
        for sid in wanted:
            cam = by_id.get(sid)
            if cam is None:
                skipped[sid] = "not in the calibration"
                continue
            if cam.T_world_camera is None:
                skipped[sid] = "failed calibration"
                continue
            K = intrinsics[sid] if intrinsics is not None and sid in intrinsics else cam.intrinsics
            raw = getattr(cam, "depth_bias_mm", None)  # None: a camera record without the estimate
            bias = float(raw) if raw is not None and np.isfinite(raw) else 0.0
            cams[sid] = RigCamera(sid, K, np.asarray(cam.T_world_camera, dtype=np.float64), bias)
        return cls(cams, skipped, options or ObservationOptions())

    @classmethod
    def from_session(
        cls,
        session: Session,
        calibration: CalibrationResult | str | Path | None = None,
        *,
        options: ObservationOptions | None = None,
    ) -> CalibratedRig:
        """The session's sensors with the depth cameras its recording names and the poses of ``calibration``
        (a result, a path, or default ``SESSION/calibration.json``). Raises :class:`ProcessingError` when the
        calibration cannot be read or calibrates none of the session's sensors."""
        if not isinstance(calibration, CalibrationResult):
            path = Path(calibration) if calibration is not None else Path(session.path) / "calibration.json"
            try:
                calibration = load_calibration(path)
            except ValueError as exc:
                raise ProcessingError(str(exc)) from None
        sensors = tuple(s.sensor_id for s in session.manifest.sensors)
        intrinsics = {s.sensor_id: s.depth for s in session.manifest.sensors}
        return cls.from_calibration(calibration, intrinsics=intrinsics, sensors=sensors, options=options)

    @property
    def sensor_ids(self) -> tuple[str, ...]:
        return tuple(self.cameras)

    def projector(self, sensor_id: str, width: int | None = None, height: int | None = None) -> DepthProjector | None:
        """The projector of ``sensor_id``'s full frames, or (``width``, ``height``) of its previews; None for a
        sensor not in the rig."""
        cam = self.cameras.get(sensor_id)
        if cam is None:
            return None
        K = cam.intrinsics
        w, h = (K.width, K.height) if width is None or height is None else (int(width), int(height))
        key = (sensor_id, w, h)
        proj = self._projectors.get(key)
        if proj is None:
            if (w, h) == (K.width, K.height):
                proj = DepthProjector(K, cam.T_world_camera, self.options, sensor_id)
            else:
                step = preview_step(K.width, w)
                opts = replace(self.options, edge_jump_m=self.options.edge_jump_m * step)
                proj = DepthProjector(K.subsampled(step, w, h), cam.T_world_camera, opts, sensor_id)
            self._projectors[key] = proj
        return proj

    def moved(self, T_new_world: Array) -> CalibratedRig:
        """The rig in another world, ``T_new_world`` (4, 4, rigid) from this one: every camera's pose becomes
        ``T_new_world @ T_world_camera``. A floor found off z = 0 or tilted (:func:`find_floor`) is at z = 0,
        level, in the world :meth:`FloorPlane.T_level_world` gives, where the floor cut, the capture volume and
        the body's standing direction expect it."""
        T = np.asarray(T_new_world, dtype=np.float64)
        cams = {sid: replace(c, T_world_camera=T @ c.T_world_camera) for sid, c in self.cameras.items()}
        return replace(self, cameras=cams)

    def observe(
        self,
        sensor_id: str,
        depth_mm: NDArray[np.uint16],
        t_master_ns: int,
        box: tuple[Array, Array] | None = None,
    ) -> Observation | None:
        """World points (with normals) of one depth image (H, W) uint16 mm of ``sensor_id``, full frame or
        preview; None for a sensor not in the rig.

        The camera's calibrated depth bias is subtracted from every valid pixel first (0 stays "no data"), so the
        points agree with the poses the calibration fitted with that bias removed. With a ``background``, the
        pixels that still see the static scene of the init are blanked first (:meth:`SceneBackground.cut`).

        ``box`` (lo, hi), a world box (the predicted body widened by a margin): only the pixels whose rays pass
        through it become points (:meth:`~kinemesh_core.observations.DepthProjector.window_for_box`), the same
        points as the whole frame's there; the whole frame when the box is partly behind the camera."""
        d = np.asarray(depth_mm)
        if d.ndim != 2:
            raise ValueError(f"depth image must be (H, W), got {d.shape}")
        proj = self.projector(sensor_id, d.shape[1], d.shape[0])
        if proj is None:
            return None
        if self.background is not None:
            d = self.background.cut(sensor_id, d)
        window = None
        if box is not None:
            with stage("crop"):
                window = proj.window_for_box(box[0], box[1])
        with stage("points"):
            return proj(d, int(t_master_ns), window=window, depth_bias_mm=self.cameras[sensor_id].depth_bias_mm)

    def observe_frame(self, frame: TimedFrame, box: tuple[Array, Array] | None = None) -> Observation | None:
        """:meth:`observe` of a recorded frame at its master time (``box``: as there)."""
        return self.observe(frame.sensor_id, frame.depth_mm, int(frame.t_master_ns), box)


@dataclass(frozen=True)
class FloorPlane:
    """The floor in a rig's world: its upward unit ``normal`` (3,), its ``height_m`` along it (``normal · p`` of
    its points) and how many points it was fitted to."""

    normal: Array
    height_m: float
    n_points: int

    @property
    def tilt_rad(self) -> float:
        """The angle between the floor's normal and the world's +z."""
        return float(np.arccos(np.clip(self.normal[2], -1.0, 1.0)))

    def T_level_world(self) -> Array:
        """The rigid (4, 4) from the rig's world into a level one: the smallest rotation that takes ``normal`` to
        +z, then the floor lowered to z = 0 (for a z-up world the rotation is the identity: it is only lowered)."""
        n = np.asarray(self.normal, dtype=np.float64)
        axis = np.cross(n, [0.0, 0.0, 1.0])
        s, c = float(np.linalg.norm(axis)), float(n[2])
        if s < 1e-12:
            R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
        else:
            k = axis / s
            Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
            R = np.eye(3) + s * Kx + (1.0 - c) * (Kx @ Kx)
        T = np.eye(4)
        T[:3, :3] = R
        T[2, 3] = -float(self.height_m)
        return T


def _unit(v: Array) -> Array:
    return np.asarray(v, dtype=np.float64) / max(float(np.linalg.norm(v)), 1e-12)


def _floor_along(pts: Array, nrm: Array, up: Array, min_points: int) -> tuple[Array, float, int] | None:
    """The floor seen from ``up``'s side: the mode of the normals within 35° of ``up`` (a mean shift in 10°
    windows), the densest 1 cm band of heights along it among the points facing it (within 18°) below the median
    height, then a plane fitted to the band (±2 cm) twice, its normal and height refined each time. None when the
    band has fewer than ``min_points`` points."""
    u = _unit(up)
    cand = nrm[nrm @ u > np.cos(np.radians(35.0))]
    for _ in range(6):  # the floor's normal is the dominant upward one
        w = cand[cand @ u > np.cos(np.radians(10.0))]
        if w.shape[0] < min_points:
            return None
        u = _unit(w.sum(axis=0))
    facing = nrm @ u > np.cos(np.radians(18.0))
    h_all = pts @ u
    h = h_all[facing & (h_all < np.median(h_all))]
    if h.size < min_points:
        return None
    counts, edges = np.histogram(h, bins=np.arange(h.min(), h.max() + 0.02, 0.01))
    height = float(0.5 * (edges[np.argmax(counts)] + edges[np.argmax(counts) + 1]))
    n_band = 0
    for _ in range(2):
        band = pts[facing & (np.abs(pts @ u - height) <= 0.02)]
        n_band = int(band.shape[0])
        if n_band < min_points:
            return None
        normal = np.linalg.eigh(np.cov((band - band.mean(axis=0)).T))[1][:, 0]
        u = normal if normal @ u > 0 else -normal
        height = float(np.median(band @ u))
        facing = nrm @ u > np.cos(np.radians(18.0))
    return u, height, n_band


def _raw_points(rig: CalibratedRig, frames: list[TimedFrame]) -> tuple[Array, Array, list[Array], list[Array]] | None:
    """World points and normals of ``frames`` without the floor cut or the capture volume (the depth bias removed
    as everywhere; every fourth pixel of every fourth row), and each frame's camera up (−y) and centre; None when
    no frame is of a calibrated sensor."""
    opts = replace(rig.options, floor_margin_m=-1e9, volume_min=(-np.inf,) * 3, volume_max=(np.inf,) * 3, stride=4)
    pts, nrm, cam_up, centres = [], [], [], []
    for fr in frames:
        cam = rig.cameras.get(fr.sensor_id)
        if cam is None:
            continue
        o = DepthProjector(cam.intrinsics, cam.T_world_camera, opts, fr.sensor_id)(
            fr.depth_mm, int(fr.t_master_ns), depth_bias_mm=cam.depth_bias_mm
        )
        pts.append(o.points_world)
        nrm.append(o.normals_world)
        cam_up.append(-np.asarray(cam.T_world_camera)[:3, 1])
        centres.append(np.asarray(cam.T_world_camera)[:3, 3])
    if not pts:
        return None
    return np.concatenate(pts), np.concatenate(nrm), cam_up, centres


def find_floor(rig: CalibratedRig, frames: list[TimedFrame], *, min_points: int = 1500) -> FloorPlane | None:
    """The floor plane in the rig's world, of any orientation, from one frame or a few of its sensors.

    Two guesses of "up" are tried: the world's +z, and the mean of the cameras' own up (their −y axes; Kinect-class
    sensors stand upright, so a y-up world, or one camera's own frame with y down, is found too). From each, the
    floor is the dominant upward surface below the scene's median height (:func:`_floor_along`), and it must lie
    at least 0.2 m below every camera. Of the guesses that find one, the plane with the most points is the floor.
    None when neither does (the floor not in view).

    The points are made without the floor cut or the capture volume (the depth bias removed as everywhere), from
    every fourth pixel of every fourth row."""
    raw = _raw_points(rig, frames)
    if raw is None:
        return None
    P, N, cam_up, centres = raw
    guesses = [np.array([0.0, 0.0, 1.0])]
    mean_up = np.sum(cam_up, axis=0)
    if np.linalg.norm(mean_up) > 1e-6 and _unit(mean_up)[2] < np.cos(np.radians(10.0)):
        guesses.append(_unit(mean_up))
    best: FloorPlane | None = None
    for g in guesses:
        found = _floor_along(P, N, g, min_points)
        if found is None:
            continue
        u, height, n = found
        if min(float(c @ u) for c in centres) - height < 0.2:  # a camera at or under it: not the floor
            continue
        if best is None or n > best.n_points:
            best = FloorPlane(u, height, n)
    return best


def floor_noise_m(rig: CalibratedRig, frames: list[TimedFrame], *, min_points: int = 500) -> float | None:
    """The depth noise of the floor where the athlete stands, in a level world (z up, floor at 0): the robust
    standard deviation (1.4826 × the median absolute deviation) of the heights of the points within 8 cm of the
    floor and 0.4–1.5 m (on the floor) from where the cameras look (:func:`~kinemesh_core.processing._region.rig_centre`;
    the athlete's feet inside 0.4 m are left out). A Kinect v2 at 2.5–3 m reads 2–3 mm there, a structured-light
    Kinect v1 12–16 mm: enough of its floor points rise above a fixed 2 cm floor cut to stand for feet. None with
    fewer than ``min_points`` such points."""
    from kinemesh_core.processing._region import rig_centre

    raw = _raw_points(rig, frames)
    if raw is None:
        return None
    P = raw[0]
    centre = rig_centre([c.T_world_camera for c in rig.cameras.values()])
    if centre is None:
        centre = np.median(P[np.abs(P[:, 2]) < 0.08, :2], axis=0) if np.any(np.abs(P[:, 2]) < 0.08) else None
    if centre is None:
        return None
    r = np.linalg.norm(P[:, :2] - np.asarray(centre)[None, :2], axis=1)
    z = P[(r > 0.4) & (r < 1.5) & (np.abs(P[:, 2]) < 0.08), 2]
    if z.size < min_points:
        return None
    return float(1.4826 * np.median(np.abs(z - np.median(z))))
