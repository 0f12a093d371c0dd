"""A take of a session folder processed end to end: open, calibrate the rig, initialize, track, write."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinemesh_core.body_model import BodyModel
from kinemesh_core.initialization import InitResult
from kinemesh_core.processing._body import AthleteBody, initialize_athlete
from kinemesh_core.processing._errors import ProcessingError
from kinemesh_core.processing._rig import CalibratedRig
from kinemesh_core.processing._take import ProcessOptions, TakeProgress, process_take
from kinemesh_core.recording import RecordingError, Session, open_session
from kinemesh_core.results import TakeResult, write_result

log = logging.getLogger(__name__)

__all__ = ["ProcessOutcome", "open_for_processing", "process_session"]


@dataclass(frozen=True)
class ProcessOutcome:
    """A processed take: the result, where it was written, and the initialization it started from."""

    result: TakeResult
    result_dir: Path
    init: InitResult
    init_capture: str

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
            "init_reason": self.init.reason,
            "init_limbs": [v.to_dict() for v in self.init.limbs],
            **self.result.summary,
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


def process_session(
    session_dir: str | Path,
    take: str,
    model: BodyModel,
    *,
    init_capture: str | None = None,
    calibration: str | Path | None = None,
    options: ProcessOptions | None = None,
    progress: Callable[[TakeProgress], None] | None = None,
) -> ProcessOutcome:
    """Initialize the athlete on the init capture, track ``take``, write ``SESSION/results/<take>/``.

    The athlete's stored shape (``SESSION/athlete_shape.json``, written by the studio from the athlete's profile)
    seeds the initialization when it belongs to ``model``.

    Raises :class:`ProcessingError` with what to do when the session cannot be processed (missing take or init
    capture, no calibrated sensor, a failed initialization, no usable frame)."""
    session, init_name = open_for_processing(session_dir, take, init_capture)
    rig = CalibratedRig.from_session(session, calibration)
    for sid, why in rig.skipped.items():
        log.warning("sensor %s: %s; its frames are ignored", sid, why)
    log.info("initializing on %s with %d sensors (model %s)", init_name, len(rig.cameras), model.name)
    if progress is not None:
        progress(TakeProgress("initializing"))
    init = initialize_athlete(model, session, rig, init_name)
    if init.poor:
        log.warning("%s; tracking anyway (the tracker re-initializes lost frames), re-record the init capture "
                    "with the athlete in the A-pose if the result is wrong", init.reason)  # fmt: skip
    log.info("initialized: heading %.0f deg, betas %s", np.degrees(init.heading_rad), np.round(init.state.betas[:4], 2))
    result = process_take(model, session, rig, take, AthleteBody.from_init(init), options=options, progress=progress)
    if progress is not None:
        progress(TakeProgress("writing", result.fit_status.shape[0], result.fit_status.shape[0]))
    out = write_result(session.path, result)
    return ProcessOutcome(result, out, init, init_name)
