"""How a take starts: the one policy, offline (``kinemesh process``) and live (the studio's track of a take).

1. **Place** the initialized body on the first frame of every sensor (:meth:`TakeStart.place`): each posture of
   :func:`pose_hypotheses` (the init's, the prescribed A-pose, the T-pose) at each heading
   ``heading + heading_offsets`` is located (:func:`~kinemesh_core.initialization.locate_body`: standing height,
   the points' centre, wide correspondences), and the fit with the lowest data energy wins. Offline every
   quarter turn is tried; live only the init's heading (each hypothesis is a multi-sensor fit of a second or
   more on a loaded machine while the athlete moves, and the athlete starts a take facing about as at init).
2. **Catch up** (live only, :meth:`TakeStart.catch_up`): placing takes seconds, and the athlete moves meanwhile.
   The body is fitted again on the newest frame of every sensor together until that fit is at most
   ``catch_up_s`` old: while it is more than ``relocate_s`` old a pass places its posture again at its own
   heading; after that a pass is a few iterations from where the body is, so the gap shrinks pass by pass. A
   pass that fails keeps the last good placing and tries the next frames (a kick or a stride is a bad instant
   for a standing posture; the next one may not be).
3. **Place again** (live, :meth:`TakeStart.place_again`): a track lost for a while — the athlete is in none of
   the tracker's re-initialization postures — is placed again on every sensor's last frame as at the take's
   start, at the heading of the anchor (the body as placed at the start), then caught up.

Re-initialization of a lost track frame by frame is the tracker's own (:class:`~kinemesh_core.tracking.Tracker`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from kinemesh_core._parallel import thread_map
from kinemesh_core.body_model import BodyModel
from kinemesh_core.fitting import BodyState, FitOptions, FitResult, data_energy, fit, prepare_observations
from kinemesh_core.initialization import facing_heading, locate_body, prescribed_pose
from kinemesh_core.observations import Observation
from kinemesh_core.processing._body import AthleteBody
from kinemesh_core.typed import Array

log = logging.getLogger(__name__)

__all__ = ["QUARTER_TURNS", "CatchUp", "TakeStart", "TakeStartOptions", "pose_hypotheses", "start_take"]

#: Headings tried about the init's when a take starts offline: the athlete may face any wall.
QUARTER_TURNS: tuple[float, ...] = tuple(k * np.pi / 2 for k in range(4))


@dataclass(frozen=True)
class TakeStartOptions:
    """Options of :class:`TakeStart` (seconds, radians). :meth:`live` gives the live track's."""

    heading_offsets: tuple[float, ...] = QUARTER_TURNS
    fit: FitOptions = field(default_factory=FitOptions.take_start)
    catch_up_fit: FitOptions = field(default_factory=FitOptions.catch_up)
    catch_up_s: float = 0.15
    catch_up_passes: int = 8
    relocate_s: float = 0.4
    min_inlier_fraction: float = 0.3  # a catch-up pass below this is a failed pass
    # Threads placing the hypotheses at once (the headings of a posture, or the postures when there is one
    # heading): the placed body does not depend on it.
    workers: int = 2

    def __post_init__(self) -> None:
        if not self.heading_offsets:
            raise ValueError("heading_offsets must name at least one heading")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.catch_up_s <= 0 or self.relocate_s <= 0 or self.catch_up_passes < 0:
            raise ValueError(
                f"catch_up_s and relocate_s must be > 0 and catch_up_passes >= 0, got {self.catch_up_s}, "
                f"{self.relocate_s}, {self.catch_up_passes}"
            )

    @classmethod
    def live(cls, **changes: object) -> TakeStartOptions:
        """The live track's: only the init's heading (``changes`` replace fields)."""
        return cls(**{"heading_offsets": (0.0,), **changes})  # type: ignore[arg-type]


@dataclass(frozen=True)
class CatchUp:
    """Outcome of :meth:`TakeStart.catch_up`: the body, the frames it was last fitted to (by sensor), how many
    passes relocated / bridged / failed, and its age (seconds behind ``now`` at the end; NaN when never timed)."""

    state: BodyState
    observations: Mapping[str, Observation]
    relocated: int = 0
    bridged: int = 0
    failed: int = 0
    age_s: float = float("nan")

    def report(self) -> dict[str, float]:
        return {"relocated": self.relocated, "bridged": self.bridged, "failed": self.failed,
                "age_ms": round(1000 * self.age_s, 1)}  # fmt: skip


def pose_hypotheses(model: BodyModel, init_pose: Array | None = None) -> list[Array]:
    """Generic body postures tried at the start of a take (the athlete need not stand as at init), each (J, 3):
    the posture found at init, the prescribed A-pose and the T-pose (the motion library's canonical T-pose)."""
    from kinemesh_core.simulation.motion import make_motion

    out = [] if init_pose is None else [np.asarray(init_pose, dtype=np.float64)]
    out.append(prescribed_pose(model))
    try:
        poses, _ = make_motion("t_pose").sample(model, np.zeros(model.n_betas), np.array([0.0]))
    except (KeyError, ValueError) as exc:  # a model without the SMPL joint names: the other postures still work
        log.debug("T-pose hypothesis unavailable: %s", exc)
    else:
        out.append(np.asarray(poses[0], dtype=np.float64))
    return out


class TakeStart:
    """The take-start policy for one athlete's body (see the module docstring)."""

    def __init__(self, model: BodyModel, body: AthleteBody, options: TakeStartOptions | None = None) -> None:
        self.model = model
        self.body = body
        self.options = options or TakeStartOptions()
        self._postures = pose_hypotheses(model, body.pose)

    def place(self, observations: Sequence[Observation], heading_rad: float | None = None) -> BodyState | None:
        """The body placed on ``observations`` (one frame per sensor): postures × headings about ``heading_rad``
        (default the init's), lowest data energy. None when no hypothesis fits or there is no observation."""
        obs = list(observations)
        if not obs:
            return None
        h0 = self.body.heading_rad if heading_rad is None else heading_rad
        heads = [h0 + d for d in self.options.heading_offsets]
        prepared = prepare_observations(obs)
        dress = self.body.dress
        best, best_e = None, np.inf
        w = self.options.workers
        inner = w if len(heads) > 1 else 1  # several headings: on the threads; else the postures are

        def one(base: Array) -> FitResult | None:
            return locate_body(self.model, obs, self.body.betas, base_pose=base, headings=heads,
                               options=self.options.fit, offsets=dress, workers=inner)[0]  # fmt: skip

        for res in thread_map(one, self._postures, 1 if inner > 1 else w):
            if res is None:
                continue
            e, _ = data_energy(self.model, prepared, res.state, offsets=dress)
            if e < best_e:
                best, best_e = res.state, e
        return best

    def start_or_init(self, observations: Sequence[Observation]) -> BodyState:
        """:meth:`place`, or the body as it stood at init when placing fails."""
        placed = self.place(observations)
        return placed if placed is not None else self.body.state

    def catch_up(
        self,
        start: BodyState,
        first: Mapping[str, Observation],
        newest: Callable[[], Mapping[str, Observation]],
        now_ns: Callable[[], int],
        should_stop: Callable[[], bool] = lambda: False,
        wait: Callable[[float], object] | None = None,
    ) -> CatchUp:
        """Fit ``start`` again on the newest frames until the fit is fresh (see the module docstring).

        ``first``: the frames ``start`` was fitted to, by sensor; ``newest()``: the frames that arrived since
        the last call, by sensor (a sensor without one keeps its last); ``now_ns()``: the master clock now;
        ``wait(s)`` pauses when nothing new arrived (default: none)."""
        o = self.options
        frames = dict(first)
        counts = {"relocated": 0, "bridged": 0, "failed": 0}
        state = start
        age_s = float("nan")
        for _ in range(o.catch_up_passes):
            age_s = (now_ns() - max(int(x.t_master_ns) for x in frames.values())) * 1e-9
            if age_s <= o.catch_up_s or should_stop():
                break
            fresh = newest()
            if not fresh:
                if wait is not None:
                    wait(0.01)
                continue
            merged = {**frames, **fresh}
            if age_s > o.relocate_s:
                res, _ = locate_body(self.model, list(merged.values()), state.betas, base_pose=state.pose,
                                     headings=[facing_heading(self.model, state)], options=o.fit,
                                     offsets=self.body.dress)  # fmt: skip
                counts["relocated"] += 1
            else:
                res = fit(self.model, prepare_observations(list(merged.values())), state, options=o.catch_up_fit,
                          offsets=self.body.dress)  # fmt: skip
                counts["bridged"] += 1
            if res is None or res.inlier_fraction < o.min_inlier_fraction:
                counts["failed"] += 1
                continue
            state, frames = res.state, merged
        else:
            age_s = (now_ns() - max(int(x.t_master_ns) for x in frames.values())) * 1e-9
        return CatchUp(state, frames, age_s=age_s, **counts)

    def place_again(self, latest: Sequence[Observation], anchor: BodyState) -> BodyState | None:
        """Place the body again on every sensor's ``latest`` frame, at the heading of ``anchor``."""
        return self.place(latest, facing_heading(self.model, anchor))


def start_take(
    model: BodyModel,
    body: AthleteBody,
    first_frames: Sequence[Observation],
    options: TakeStartOptions | None = None,
) -> BodyState:
    """Where a take starts offline: the body placed on the first frame of every sensor (:meth:`TakeStart.place`),
    or as it stood at init when no hypothesis fits. The live track uses :class:`TakeStart` itself (it also
    catches up and places again)."""
    return TakeStart(model, body, options).start_or_init(first_frames)
