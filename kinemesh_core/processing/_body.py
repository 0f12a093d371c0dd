"""The athlete's body as the static initialization found it, and the initialization of an init capture."""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.body_model import BodyModel, KnownShape, read_known_shape
from kinemesh_core.deformation import DeformationState
from kinemesh_core.detection import BlazePoseDetector, DetectorUnavailable, PoseDetector, PrescribedPoseDetector
from kinemesh_core.fitting import BodyState
from kinemesh_core.initialization import InitOptions, InitResult, initialize, lift_keypoints
from kinemesh_core.observations import Observation
from kinemesh_core.processing._errors import ProcessingError
from kinemesh_core.processing._region import athlete_points, rig_centre
from kinemesh_core.processing._rig import CalibratedRig
from kinemesh_core.recording import RecordingError, Session, TimedFrame
from kinemesh_core.timing import timed_iter
from kinemesh_core.triangulation import KeypointView, triangulate_keypoints
from kinemesh_core.typed import Array

__all__ = [
    "AthleteBody",
    "default_detector",
    "init_color_images",
    "init_keypoints",
    "init_observations",
    "initialize_athlete",
    "initialize_capture",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AthleteBody:
    """What a take starts from: the initialized shape, posture, heading and clothing of the athlete.

    ``pose`` (J, 3), ``transl`` (3,) and ``heading_rad`` are the body as it stood in the init capture; ``betas``
    (B,) the shape, frozen through every take; ``deformation`` the per-vertex deformation estimate the takes'
    filtering starts from; ``dress`` (V,) metres along the normals, the clothed surface every fit wears (or None);
    ``clothing`` (J,) the init's clothing layer, metres per body part (or None).
    """

    betas: Array
    pose: Array
    transl: Array
    heading_rad: float
    deformation: DeformationState
    dress: Array | None = None
    clothing: Array | None = None

    @classmethod
    def from_init(cls, init: InitResult) -> AthleteBody:
        s = init.state
        return cls(
            np.asarray(s.betas, dtype=np.float64),
            np.asarray(s.pose, dtype=np.float64),
            np.asarray(s.transl, dtype=np.float64),
            float(init.heading_rad),
            init.deformation,
            None if init.dress is None else np.asarray(init.dress, dtype=np.float64),
            None if init.clothing is None else np.asarray(init.clothing, dtype=np.float64),
        )

    @property
    def state(self) -> BodyState:
        """The body as it stood at init."""
        return BodyState(self.pose, self.transl, self.betas)


def init_observations(
    session: Session, rig: CalibratedRig, capture: str, n_steps: int = 3, frames_per_sensor: int = 30
) -> list[list[Observation]]:
    """``n_steps`` instants of the init capture, each a list with one observation per calibrated sensor: frames
    5, 15, 25 … of each sensor's first ``frames_per_sensor`` (the athlete stands still; a few instants average
    the sensor noise, the first frames may catch the athlete settling). Only the frames up to the last instant
    used are read."""
    frames_per_sensor = min(frames_per_sensor, 6 + 10 * (max(n_steps, 1) - 1))
    by_sensor: dict[str, list[TimedFrame]] = {}
    for fr in timed_iter(session.frames(capture), "decode"):
        if fr.sensor_id not in rig.cameras:
            continue
        lst = by_sensor.setdefault(fr.sensor_id, [])
        if len(lst) < frames_per_sensor:
            lst.append(fr)
        if len(by_sensor) >= len(rig.cameras) and all(len(v) >= frames_per_sensor for v in by_sensor.values()):
            break
    steps: list[list[Observation]] = []
    for k in range(n_steps):
        obs = []
        for frs in by_sensor.values():
            o = rig.observe_frame(frs[min(len(frs) - 1, 5 + k * 10)])
            if o is not None:
                obs.append(o)
        steps.append(obs)
    return steps


def init_color_images(
    session: Session, rig: CalibratedRig, capture: str, frame: int = 5
) -> dict[str, tuple[NDArray[np.uint8], int]]:
    """The colour image (H, W, 3) RGB and its master time (ns) per calibrated sensor that records colour:
    the ``frame``-th colour frame of the init capture (the athlete has settled by then). The one place the
    initialization reads colour from a session."""
    from PIL import Image

    colour = [s.sensor_id for s in session.manifest.sensors if s.color is not None and s.sensor_id in rig.cameras]
    out: dict[str, tuple[NDArray[np.uint8], int]] = {}
    recorded = set(session.sensors(capture))
    for sid in colour:
        if sid not in recorded:
            continue
        # Colour frames keep their own exposure times (Session.color_frames; old recordings give the colour slot
        # of their depth frames): the ``frame``-th readable one of this sensor.
        seen = 0
        try:
            for cf in session.color_frames(capture, sid):
                try:
                    img = np.asarray(Image.open(io.BytesIO(cf.jpeg)).convert("RGB"), dtype=np.uint8)
                except OSError as exc:
                    log.warning("sensor %s: unreadable colour frame in %s (%s)", sid, capture, exc)
                    continue
                seen += 1
                if seen > frame:
                    out[sid] = (img, int(cf.t_master_ns))
                    break
        except RecordingError as exc:
            log.warning("sensor %s: no colour for the init (%s)", sid, exc)
    return out


def default_detector(session: Session) -> PoseDetector:
    """BlazePose when a sensor of ``session`` records colour and the detector is installed (the ``detector``
    extra), else the prescribed pose (depth only)."""
    if not any(s.color is not None for s in session.manifest.sensors):
        return PrescribedPoseDetector()
    try:
        return BlazePoseDetector()
    except DetectorUnavailable as exc:
        log.info("initialization from depth only: %s", exc)
        return PrescribedPoseDetector()


def init_keypoints(
    session: Session,
    rig: CalibratedRig,
    capture: str,
    steps: list[list[Observation]],
    detector: PoseDetector,
) -> dict[str, Array] | None:
    """3D keypoints of the init capture: ``detector``'s 2D skeleton in every colour view, triangulated with
    the calibration (:func:`~kinemesh_core.triangulation.triangulate_keypoints`); a keypoint only one view
    sees is lifted with that sensor's depth (:func:`~kinemesh_core.initialization.lift_keypoints`). None when
    the detector finds nothing (or is the prescribed pose)."""
    if isinstance(detector, PrescribedPoseDetector):
        return None
    info = {s.sensor_id: s for s in session.manifest.sensors}
    views: list[KeypointView] = []
    for sid, (img, _t) in init_color_images(session, rig, capture).items():
        s = info[sid]
        if s.color is None:
            continue
        kp = detector.detect(img, sid)
        if kp is None:
            continue
        K = s.color
        if (img.shape[1], img.shape[0]) != (K.width, K.height):
            log.warning("sensor %s: colour image %dx%d, intrinsics %dx%d; not used", sid, img.shape[1],
                        img.shape[0], K.width, K.height)  # fmt: skip
            continue
        views.append(KeypointView(sid, kp, K, rig.cameras[sid].T_world_camera @ s.T_depth_color))
    if not views:
        return None
    tri = triangulate_keypoints(views)
    points = dict(tri.points)
    first = {o.sensor_id: o for o in steps[0]} if steps else {}
    for v in views:
        o = first.get(v.sensor_id)
        if o is None:
            continue
        for name, p in lift_keypoints(v.keypoints, v.intrinsics, info[v.sensor_id].T_depth_color, o).items():
            points.setdefault(name, p)
    log.info("keypoints: %d triangulated from %d colour views, %d lifted with depth", len(tri.points), len(views),
             len(points) - len(tri.points))  # fmt: skip
    return points or None


def initialize_capture(
    model: BodyModel,
    session: Session,
    rig: CalibratedRig,
    capture: str,
    *,
    n_steps: int = 3,
    options: InitOptions | None = None,
    known_shape: KnownShape | None = None,
    detector: PoseDetector | None = None,
) -> InitResult:
    """The static initialization (:func:`~kinemesh_core.initialization.initialize`) on ``n_steps`` instants of
    the init capture ``capture``, all calibrated sensors at each; ``known_shape`` (the athlete's stored shape)
    seeds the shape fit when it belongs to ``model``; ``detector`` (default :func:`default_detector`) finds the
    2D skeletons whose 3D keypoints set the heading, root, arms and legs. Raises :class:`ProcessingError` when
    the capture has no frame from a calibrated sensor; a failed fit is ``InitResult.ok`` False with its reason."""
    steps = init_observations(session, rig, capture, n_steps)
    if not any(steps):
        raise ProcessingError(
            f"the init capture {capture!r} has no depth frame from a calibrated sensor "
            f"({', '.join(rig.sensor_ids)}); record the athlete standing still again"
        )
    # Only the athlete's points: what else the sensors see (a wall, a bench, the other stands) is not the body.
    look = rig_centre([c.T_world_camera for c in rig.cameras.values()])
    steps = [athlete_points(obs, look) for obs in steps]
    det = detector if detector is not None else default_detector(session)
    kp = init_keypoints(session, rig, capture, steps, det)
    return initialize(model, steps, keypoints_3d=kp, options=options, known_shape=known_shape)


def initialize_athlete(
    model: BodyModel, session: Session, rig: CalibratedRig, capture: str, *, options: InitOptions | None = None
) -> InitResult:
    """:func:`initialize_capture` seeded by the athlete's stored shape (``SESSION/athlete_shape.json``, ignored
    with a logged reason when it cannot be read). Raises :class:`ProcessingError` when the body is not found."""
    try:
        known = read_known_shape(session.path)
    except ValueError as exc:
        log.warning("the athlete's stored shape is not used: %s", exc)
        known = None
    init = initialize_capture(model, session, rig, capture, options=options, known_shape=known)
    if not init.ok:
        raise ProcessingError(f"the initialization of {capture} failed: {init.reason}")
    return init
