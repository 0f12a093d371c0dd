"""A take of a session folder processed end to end: open, calibrate the rig, initialize, track, write."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from kinemesh_core.body_model import BodyModel, forward, rest_joints
from kinemesh_core.initialization import InitOptions, InitResult
from kinemesh_core.processing._background import SceneBackground, static_background
from kinemesh_core.processing._body import AthleteBody, initialize_athlete
from kinemesh_core.processing._errors import ProcessingError
from kinemesh_core.processing._rig import (
    FLOOR_NOISE_MARGIN,
    FLOOR_TILT_TOLERANCE_RAD,
    FLOOR_TOLERANCE_M,
    CalibratedRig,
    FloorPlane,
    find_floor,
    floor_noise_m,
)
from kinemesh_core.processing._take import ProcessOptions, TakeProgress, process_take
from kinemesh_core.recording import RecordingError, Session, TimedFrame, check_recording, open_session
from kinemesh_core.results import TakeResult, moved_body, moved_result, write_init_record, write_result
from kinemesh_core.timing import stage
from kinemesh_core.transforms import invert_transform
from kinemesh_core.typed import Array

log = logging.getLogger(__name__)

__all__ = ["MIN_SENSORS", "ProcessOutcome", "check_recordings", "open_for_processing", "process_session"]

MIN_SENSORS = 2  # a take goes on without a damaged sensor only while this many good ones remain


@dataclass(frozen=True)
class ProcessOutcome:
    """A processed take: the result, where it was written, and the initialization it started from."""

    result: TakeResult
    result_dir: Path
    init: InitResult
    init_capture: str
    skipped_sensors: Mapping[str, str] = field(default_factory=dict)  # damaged recordings left out, and why

    def summary(self) -> dict[str, object]:
        """What ``kinemesh process --json`` prints: the take, where it went, the init's status, the take summary."""
        cov = self.init.coverage
        return {
            "take": self.result.take,
            "result_dir": str(self.result_dir),
            "body_model": self.result.body_model_id,
            "init_capture": self.init_capture,
            "init_status": "poor" if self.init.poor else "ok",
            "init_unexplained_fraction": None if cov is None else cov.unexplained_fraction,
            "init_shape_seed": self.init.shape_seed,
            "skipped_sensors": dict(self.skipped_sensors),
            "init_reason": self.init.reason,
            "init_limbs": [v.to_dict() for v in self.init.limbs],
            **self.result.summary,
        }


def init_record(model: BodyModel, init: InitResult, capture: str) -> dict[str, object]:
    """What ``results/<take>/init.json`` keeps of the initialization: enough to review it and to score it."""
    st = init.state
    joints = forward(model, st.betas, st.pose, st.transl, compute_normals=False).joints
    return {
        "init_capture": capture,
        "status": "poor" if init.poor else ("ok" if init.ok else "failed"),
        "reason": init.reason,
        "limbs": [v.to_dict() for v in init.limbs],
        "heading_rad": init.heading_rad,
        "joint_names": list(model.joint_names),
        "betas": st.betas.tolist(),
        "pose": st.pose.tolist(),
        "transl": st.transl.tolist(),
        "joints": joints.tolist(),
    }


def open_for_processing(session_dir: str | Path, take: str, init_capture: str | None = None) -> tuple[Session, str]:
    """The session and the init capture to start ``take`` from (default the session's first). Raises
    :class:`ProcessingError` naming the takes or what to record when the session, the take or an init is missing."""
    try:
        session = open_session(session_dir)
    except (RecordingError, ValueError, OSError) as exc:
        raise ProcessingError(f"cannot open session {session_dir}: {exc}") from None
    takes = [c.name for c in session.captures("take")]
    if take not in takes:
        raise ProcessingError(f"session has no take {take!r}; takes: {takes}")
    inits = [c.name for c in session.captures("init")]
    name = init_capture or (inits[0] if inits else None)
    if name is None:
        raise ProcessingError("session has no init capture; record the athlete in the static pose first")
    if name not in inits:
        raise ProcessingError(f"session has no init capture {name!r}; init captures: {inits}")
    return session, name


def check_recordings(
    session: Session, captures: tuple[str, ...], sensors: tuple[str, ...], *, verify: bool = True
) -> dict[str, str]:
    """The ``sensors`` whose recording of any of ``captures`` cannot be used, with the reason: missing, empty,
    not an MCAP file, no readable frame, or no clock model. ``verify`` reads every chunk (CRCs) of every recording
    once; without it a complete file's summary is trusted (its frame index, instant) and only files without one
    are read through. A truncated file or one with corrupt chunks keeps its readable frames and is not listed."""
    bad: dict[str, str] = {}
    for cap in captures:
        recorded = set(session.sensors(cap))
        for sid in sensors:
            if sid in bad:
                continue
            if sid not in recorded:
                bad[sid] = f"it did not record {cap}"
                continue
            path = session.recording_path(cap, sid)
            if not path.is_file():
                bad[sid] = f"its recording of {cap} is missing ({path.name})"
                continue
            rep = check_recording(path, verify=verify)
            if rep.error is not None:
                bad[sid] = f"its recording of {cap} is unreadable: {rep.error}"
            elif rep.n_frames == 0:
                bad[sid] = f"its recording of {cap} holds no readable frame"
            else:
                for problem in rep.problems:
                    log.warning("sensor %s, %s: %s (its readable frames are used)", sid, cap, problem)
                try:
                    session.clock_model(cap, sid)
                except RecordingError as exc:
                    bad[sid] = (
                        f"its recording of {cap} has no usable clock: {exc}; record clock exchanges, or store the "
                        "sensor's clock model in its recording (docs/recording_format.md, 'Clocks without exchanges')"
                    )
    return bad


def _enough_sensors(sensors: tuple[str, ...], bad: Mapping[str, str], min_sensors: int) -> None:
    """Raise :class:`ProcessingError` naming every bad recording when fewer than ``min_sensors`` good ones remain."""
    need = min(min_sensors, len(sensors))
    if len(sensors) - len(bad) < need:
        why = "; ".join(f"{sid}: {r}" for sid, r in bad.items())
        raise ProcessingError(
            f"only {len(sensors) - len(bad)} of {len(sensors)} sensors have usable recordings ({need} needed): {why}"
        )


def _left_out(rig: CalibratedRig, bad: Mapping[str, str]) -> CalibratedRig:
    """The rig without the ``bad`` sensors' cameras, each listed as skipped with its reason."""
    if not bad:
        return rig
    cams = {sid: cam for sid, cam in rig.cameras.items() if sid not in bad}
    return replace(rig, cameras=cams, skipped={**rig.skipped, **bad})


def _first_frames(session: Session, rig: CalibratedRig, capture: str) -> list[TimedFrame]:
    """The first frame of each of ``rig``'s sensors in ``capture``."""
    first: dict[str, TimedFrame] = {}
    for fr in session.frames(capture):
        if fr.sensor_id in rig.cameras:
            first.setdefault(fr.sensor_id, fr)
        if len(first) == len(rig.cameras):
            break
    return list(first.values())


def _off_level(floor: FloorPlane | None) -> bool:
    """Whether the world must move onto ``floor``: more than :data:`FLOOR_TOLERANCE_M` from z = 0 or tilted by
    more than :data:`FLOOR_TILT_TOLERANCE_RAD` (a floor not found leaves the world as it is)."""
    return floor is not None and (abs(floor.height_m) > FLOOR_TOLERANCE_M or floor.tilt_rad > FLOOR_TILT_TOLERANCE_RAD)


def _init_background(
    model: BodyModel, session: Session, rig: CalibratedRig, capture: str, init: InitResult
) -> SceneBackground | None:
    """The static scene of the init ``capture`` around the initialized body (:func:`static_background` on frames
    5, 15 and 25 of each sensor, the instants the init fitted, or as many of them as it has), in ``rig``'s world;
    None when there is little."""
    first: dict[str, list[TimedFrame]] = {}
    for fr in session.frames(capture):
        if fr.sensor_id not in rig.cameras:
            continue
        lst = first.setdefault(fr.sensor_id, [])
        if len(lst) < 26:
            lst.append(fr)
        if len(first) == len(rig.cameras) and all(len(v) >= 26 for v in first.values()):
            break
    picked = [v[k] for v in first.values() for k in sorted({min(len(v) - 1, i) for i in (5, 15, 25)})]
    st = init.state
    body = forward(model, st.betas, st.pose, st.transl, compute_normals=False)
    cams = {sid: (c.intrinsics.pixel_grid_rays(), c.T_world_camera, c.depth_bias_mm) for sid, c in rig.cameras.items()}
    return static_background(cams, picked, body.vertices, body.joints[0, :2])


def _in_calibration_world(
    model: BodyModel, result: TakeResult, init: InitResult, T_level_world: Array
) -> tuple[TakeResult, InitResult]:
    """``result`` and ``init`` (tracked in the level world) moved back into the calibration's world
    (:func:`~kinemesh_core.results.moved_result` by the inverse of ``T_level_world``, the transform from the
    calibration's world into the level one); the result's summary keeps ``T_level_world`` for the exports."""
    back = invert_transform(T_level_world)
    result = moved_result(result, back, rest_joints(model, result.betas)[0])
    result = replace(result, summary={**result.summary, "T_level_world": np.asarray(T_level_world).tolist()})
    st = init.state
    pose, tr = moved_body(st.pose[None], st.transl[None], rest_joints(model, st.betas)[0], back)
    return result, replace(init, state=st.with_(pose=pose[0], transl=tr[0]))


def _without(session: Session, bad: Mapping[str, str], captures: tuple[str, ...]) -> Session:
    """The session with the ``bad`` sensors taken out of ``captures``."""
    manifest = session.manifest
    for cap in captures:
        c = manifest.capture(cap)
        manifest = manifest.with_capture(replace(c, sensors=tuple(s for s in session.sensors(cap) if s not in bad)))
    return Session(session.path, manifest)


def process_session(
    session_dir: str | Path,
    take: str,
    model: BodyModel,
    *,
    init_capture: str | None = None,
    calibration: str | Path | None = None,
    options: ProcessOptions | None = None,
    progress: Callable[[TakeProgress], None] | None = None,
    min_sensors: int = MIN_SENSORS,
) -> ProcessOutcome:
    """Initialize the athlete on the init capture, track ``take``, write ``SESSION/results/<take>/``.

    The athlete's stored shape (``SESSION/athlete_shape.json``, written by the studio from the athlete's profile)
    seeds the initialization when it belongs to ``model``.

    Raises :class:`ProcessingError` with what to do when the session cannot be processed (missing take or init
    capture, no calibrated sensor, a failed initialization, no usable frame).

    Every recording is checked before any work starts (:func:`check_recordings`): the init capture's read
    through, the take's by their summaries (the tracking reads every chunk of the take anyway, and a damaged one is
    skipped there with a warning). A damaged sensor is left out with a warning while ``min_sensors`` good ones
    remain, else :class:`ProcessingError`.

    A floor more than :data:`~kinemesh_core.processing.FLOOR_TOLERANCE_M` from z = 0 of the calibration's world,
    or tilted by more than :data:`~kinemesh_core.processing.FLOOR_TILT_TOLERANCE_RAD` (a world that is not z up,
    one camera's own frame; :func:`~kinemesh_core.processing.find_floor` on the init capture) is warned of; the
    take is processed in a world moved onto the floor, level, and the results are written in the calibration's
    world. The floor cut rises to :data:`~kinemesh_core.processing.FLOOR_NOISE_MARGIN` times the floor's depth
    noise (:func:`~kinemesh_core.processing.floor_noise_m`) where that is more than 2 cm. The init capture's static
    scene off the athlete (:mod:`kinemesh_core.processing._background`), where there is some, is blanked in every
    frame, and the init fitted again without it."""
    session, init_name = open_for_processing(session_dir, take, init_capture)
    captures = (init_name, take)
    sensors = tuple(dict.fromkeys(sid for cap in captures for sid in session.sensors(cap)))
    with stage("check"):
        bad = check_recordings(session, (init_name,), sensors)
        bad.update(check_recordings(session, (take,), tuple(s for s in sensors if s not in bad), verify=False))
    _enough_sensors(sensors, bad, min_sensors)
    for sid, why in bad.items():
        log.warning("sensor %s: %s; it is left out of %s", sid, why, take)
    if bad:
        session = _without(session, bad, captures)
    rig = _left_out(CalibratedRig.from_session(session, calibration), bad)
    for sid, why in rig.skipped.items():
        if sid not in bad:
            log.warning("sensor %s: %s; its frames are ignored", sid, why)
    with stage("floor"):
        first = _first_frames(session, rig, init_name)
        floor = find_floor(rig, first)
        if not _off_level(floor):
            floor = None
        if floor is not None:
            rig = rig.moved(floor.T_level_world())
        noise = floor_noise_m(rig, first)
    if floor is not None:
        log.warning(
            "the floor is %.0f mm %s z = 0 of the calibration and tilted %.1f deg from its +z (check its floor and "
            "up): %s is processed in a world moved onto the floor, level, and its results are given in the "
            "calibration's world",
            abs(1000 * floor.height_m), "above" if floor.height_m > 0 else "below", np.degrees(floor.tilt_rad), take,
        )  # fmt: skip
    if noise is not None and FLOOR_NOISE_MARGIN * noise > rig.options.floor_margin_m:
        margin = FLOOR_NOISE_MARGIN * noise
        log.info(
            "the floor's depth noise is %.1f mm (1 sigma) where the athlete stands: points up to %.0f mm above it "
            "are taken for the floor in %s", 1000 * noise, 1000 * margin, take,
        )  # fmt: skip
        rig = replace(rig, options=replace(rig.options, floor_margin_m=margin))
    log.info("initializing on %s with %d sensors (model %s)", init_name, len(rig.cameras), model.name)
    if progress is not None:
        progress(TakeProgress("initializing"))
    with stage("init"):
        threads = (options or ProcessOptions()).threads
        init = initialize_athlete(model, session, rig, init_name, options=InitOptions(workers=threads))
    with stage("background"):
        background = _init_background(model, session, rig, init_name, init)
    if background is not None:
        log.info(
            "the init capture shows %d pixels of static scene off the athlete (a bench, a wall, a person standing "
            "by): they are left out of the init, fitted again, and of %s where they still see it",
            background.n_pixels, take,
        )  # fmt: skip
        rig = replace(rig, background=background)
        with stage("init"):  # its verdict then judges the athlete, not the bench beside them
            init = initialize_athlete(model, session, rig, init_name, options=InitOptions(workers=threads))
    if init.poor:
        log.warning("%s; tracking anyway (the tracker re-initializes lost frames), re-record the init capture "
                    "with the athlete in the A-pose if the result is wrong", init.reason)  # fmt: skip
    log.info("initialized: heading %.0f deg, betas %s", np.degrees(init.heading_rad), np.round(init.state.betas[:4], 2))
    result = process_take(model, session, rig, take, AthleteBody.from_init(init), options=options, progress=progress)
    if floor is not None:
        result, init = _in_calibration_world(model, result, init, floor.T_level_world())
    if progress is not None:
        progress(TakeProgress("writing", result.fit_status.shape[0], result.fit_status.shape[0]))
    with stage("writing"):
        out = write_result(session.path, result)
        write_init_record(out, init_record(model, init, init_name))
    return ProcessOutcome(result, out, init, init_name, dict(bad))
