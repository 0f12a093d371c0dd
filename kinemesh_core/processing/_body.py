"""The athlete's body as the static initialization found it, and the initialization of an init capture."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from kinemesh_core.body_model import BodyModel, KnownShape, read_known_shape
from kinemesh_core.deformation import DeformationState
from kinemesh_core.fitting import BodyState
from kinemesh_core.initialization import InitOptions, InitResult, initialize
from kinemesh_core.observations import Observation
from kinemesh_core.processing._errors import ProcessingError
from kinemesh_core.processing._rig import CalibratedRig
from kinemesh_core.recording import Session, TimedFrame
from kinemesh_core.timing import timed_iter
from kinemesh_core.typed import Array

__all__ = ["AthleteBody", "init_observations", "initialize_athlete", "initialize_capture"]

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


def initialize_capture(
    model: BodyModel,
    session: Session,
    rig: CalibratedRig,
    capture: str,
    *,
    n_steps: int = 3,
    options: InitOptions | None = None,
    known_shape: KnownShape | None = None,
) -> InitResult:
    """The static initialization (:func:`~kinemesh_core.initialization.initialize`) on ``n_steps`` instants of
    the init capture ``capture``, all calibrated sensors at each; ``known_shape`` (the athlete's stored shape)
    seeds the shape fit when it belongs to ``model``. Raises :class:`ProcessingError` when the capture has no
    frame from a calibrated sensor; a failed fit is ``InitResult.ok`` False with its reason."""
    steps = init_observations(session, rig, capture, n_steps)
    if not any(steps):
        raise ProcessingError(
            f"the init capture {capture!r} has no depth frame from a calibrated sensor "
            f"({', '.join(rig.sensor_ids)}); record the athlete standing still again"
        )
    return initialize(model, steps, options=options, known_shape=known_shape)


def initialize_athlete(model: BodyModel, session: Session, rig: CalibratedRig, capture: str) -> InitResult:
    """:func:`initialize_capture` seeded by the athlete's stored shape (``SESSION/athlete_shape.json``, ignored
    with a logged reason when it cannot be read). Raises :class:`ProcessingError` when the body is not found."""
    try:
        known = read_known_shape(session.path)
    except ValueError as exc:
        log.warning("the athlete's stored shape is not used: %s", exc)
        known = None
    init = initialize_capture(model, session, rig, capture, known_shape=known)
    if not init.ok:
        raise ProcessingError(f"the initialization of {capture} failed: {init.reason}")
    return init
