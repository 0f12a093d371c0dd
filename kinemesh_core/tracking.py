"""Tracking the body through asynchronous depth frames, one frame at a time (``docs/tracking.md``).

Frames from all sensors are integrated in master-time order, each on its own:

1. **Predict** the pose at the frame's time with a constant-velocity model: per joint a local angular velocity
   ``ω_k = log(R_prev,kᵀ R_k) / Δt`` from the last two fitted frames, ``R̂_k = R_k exp(γ ω_k Δt)``; the translation
   likewise (``γ`` = :attr:`TrackingOptions.velocity_damping`, < 1 to keep overshoots small after a sudden stop).
   Gaps longer than ``max_prediction_s`` reset the velocity (a long dropout must not fling the body away).
2. **Fit** that frame alone (:func:`kinemesh_core.fitting.fit`, shape frozen) from the prediction, with the temporal
   priors pulling toward the prediction. The measured points are first cropped to a box around the predicted body
   (``crop_margin_m``), which removes background and other people cheaply.
3. **Update the deformations** (:mod:`kinemesh_core.deformation`) with that frame's visible vertices.

A frame older than the last integrated one (a late frame) is fitted from the current state without prediction and
does not update the velocity. A sensor dropping out simply stops contributing frames.

**Lost track.** A fit is *poor* when its inlier fraction is below ``lost_inlier_fraction``, its rms residual is
above ``lost_rms_m`` or it failed. After ``lost_after`` poor fits in a row the track is declared lost: the tracker
re-initializes from the latest frame of every sensor together (wide correspondence schedule, velocity reset,
several heading hypotheses about the last good pose); the frames it could not fit are marked ``lost`` and are left
out of the resampled output instead of drifting silently.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.body_model import BodyModel, forward, rest_joints
from kinemesh_core.deformation import (
    DeformationOptions,
    DeformationState,
    mean_edge_length,
    mesh_neighbours,
    smooth_offsets,
    update_deformation,
)
from kinemesh_core.fitting import (
    BodyState,
    FitOptions,
    FitResult,
    JointLimits,
    PreparedObservation,
    build_kdtree,
    clamp_to_limits,
    clothing_offsets,
    coverage,
    default_joint_limits,
    fit,
    prepare_observations,
    visible_vertices,
)
from kinemesh_core.observations import Observation, crop_to_box
from kinemesh_core.timing import stage
from kinemesh_core.transforms import matrix_to_rotvec, rotation_angle, rotvec_to_matrix
from kinemesh_core.typed import Array

__all__ = ["TrackedFrame", "Tracker", "TrackingOptions", "track"]


#: Re-initialization postures: the last good state, the model's rest limbs at its heading, the tracker's anchor.
REINIT_POSTURES = ("last", "prescribed", "anchor")

#: The limbs the limb check fits again, by SMPL joint names (a model's missing joints are skipped).
LIMBS: dict[str, tuple[str, ...]] = {
    "left arm": ("left_shoulder", "left_elbow", "left_wrist", "left_hand"),
    "right arm": ("right_shoulder", "right_elbow", "right_wrist", "right_hand"),
    "left leg": ("left_hip", "left_knee", "left_ankle", "left_foot"),
    "right leg": ("right_hip", "right_knee", "right_ankle", "right_foot"),
}


#: The postures a flagged limb is fitted again from (``TrackingOptions.limb_hypotheses``), each replacing only
#: that limb's joints in the frame's fit: ``seeds`` its postures ``limb_seed_s`` ago; ``anchor`` the anchor's;
#: ``straight`` / ``bent`` the elbow (knee) at 0° / 45° and 90° of anatomical flexion; ``twist`` the upper arm (thigh)
#: turned about its own long axis by ±90° — the twist the upper arm's round surface barely shows, which
#: only the forearm's and hand's points tell; ``mirror`` the other side's limb mirrored; ``reach`` the limb turned
#: at its proximal joint so that its distal segments point at its unexplained points — where a limb that outran
#: its fit is (its proximal joint moved too: a hinge hypothesis alone leaves it off).
LIMB_HYPOTHESES: dict[str, str] = {
    "seeds": "the limb's recent good postures",
    "anchor": "the anchor's limb",
    "straight": "elbow / knee straight",
    "bent": "elbow / knee at 45 and 90 degrees",
    "twist": "upper arm / thigh twisted about its long axis by +-90 degrees",
    "mirror": "the other side's limb, mirrored",
    "reach": "the limb turned at its shoulder / hip toward its unexplained points (elbow / knee as fitted, 45 deg)",
}


@dataclass(frozen=True)
class TrackingOptions:
    """Options of :class:`Tracker` (seconds, metres)."""

    fit: FitOptions = field(default_factory=FitOptions.tracking)
    reinit_fit: FitOptions = field(default_factory=FitOptions.reinit)
    velocity_damping: float = 0.9
    max_prediction_s: float = 0.15
    velocity_baseline_s: float = 0.03
    crop_margin_m: float = 0.3
    n_candidates: int = 2000
    lost_inlier_fraction: float = 0.3
    lost_rms_m: float = 0.03
    lost_after: int = 5
    # Lost also when ``lost_after`` of the last ``lost_window`` fits were poor (None: only in a row). A limb stuck
    # off its points after a jump leaves one sensor's fit poor in four (the one that sees it), never five in a row.
    lost_window: int | None = None
    coverage_threshold_m: float = 0.05
    lost_unexplained_fraction: float = 0.08
    reinit_headings: tuple[float, ...] = (0.0, np.pi / 2, np.pi, -np.pi / 2)
    reinit_accept_inlier_fraction: float = 0.45
    reinit_postures: tuple[str, ...] = ("last", "prescribed")  # and/or "anchor" (see Tracker)
    reinit_every: int = 3  # while lost, every n-th frame tries to re-initialize (each try is ~8 full fits)
    update_deformations: bool = True
    deformation_every: int = 2
    deformation: DeformationOptions = field(default_factory=DeformationOptions)
    # Fit the dressed body: the data term uses the running clothing offsets, kept to [0, this] (clothes only add
    # thickness). None (default) fits the bare body, as the paper does; see docs/tracking.md for the measurements.
    fit_offsets_max_m: float | None = None
    # Limb check: a frame that leaves more than ``limb_check_unexplained`` of its points unexplained has the limb
    # nearest those points fitted again, from its postures ``limb_seed_s`` ago and from the anchor's; a fit that
    # leaves at most ``limb_accept_ratio`` as many points unexplained replaces the frame's. A forearm folded onto
    # the upper arm fits the upper arm's points well (residual and inliers as usual) and only the real forearm's
    # points, unexplained, tell it. None: off.
    limb_check_unexplained: float | None = 0.01
    # The seeds' ages: just before an overshoot began (a forearm carried past a stop by the velocity prediction:
    # 129° read as 149°, kick take), and before a fold had begun (sports-mix: 1 s to unfold from the fold).
    limb_seed_s: tuple[float, ...] = (0.06, 0.25)
    limb_accept_ratio: float = 0.6
    # ... and whose model→data inlier fraction is at most this much below the frame's: a forearm swung into empty
    # space can leave fewer points unexplained (its real points within 5 cm of the upper arm) while half its own
    # vertices find no point (kick take: 129° read as 38°, inliers 0.85 against 0.95).
    limb_accept_inlier_drop: float = 0.03
    # Limb health, every frame: a limb is *flagged* on a frame when at least ``limb_flag_points`` of the frame's
    # (subsampled, ≤ 1500) points near it are unexplained, or when at least ``limb_flag_unmatched`` of its
    # visible model vertices (≥ 20) find no point within ``coverage_threshold_m``. A limb flagged on
    # ``limb_flag_frames`` of the last ``limb_flag_window`` frames (one per sensor of a four-sensor rig: a limb
    # that one view shows off and another cannot tell is off all the same; serve: a forearm carried 70° past its
    # stop, seen by one sensor of four, stayed 0.1 s when the flags had to come in a row) is fitted again from
    # the hypotheses ``limb_hypotheses`` (see
    # :data:`LIMB_HYPOTHESES`), each scored first by the limb's chamfer energy as it stands; the
    # ``limb_fits`` best are fitted and the fit with the lowest limb energy replaces the frame's when that is at
    # most ``limb_accept_ratio`` of the frame's (and the frame's inliers hold, ``limb_accept_inlier_drop``).
    # None (``limb_flag_points``): the health check is off (the frame-level check above still runs).
    # ``limb_reach_points``: an unexplained point 0.2 m from every limb and 0.1 m from the whole body (an arm a
    # fast swing left behind, its real points above the head) belongs to the arm whose shoulder can reach it
    # (the chain's segments end to end + 0.1 m), the nearer one; off, it belongs to no limb. On in the live
    # preset: at 10 previews a second per sensor it brought back the arms a jump's swing left 1.3 m off (the default
    # take's joint-error p90 102 -> 38 mm, no loss); off in ``kinemesh process`` (30 fps takes unchanged, 10-15
    # fps and one held-out kick mixed: benchmarks/README.md).
    limb_flag_points: int | None = 15
    limb_reach_points: bool = False
    limb_flag_unmatched: float = 0.35
    limb_flag_frames: int = 2
    limb_flag_window: int = 4
    limb_hypotheses: tuple[str, ...] = ("seeds", "anchor", "straight", "bent", "twist", "mirror", "reach")
    limb_fits: int = 3
    # A refit is taken when it brings the limb's energy to at most this share of the frame's (a partial gain
    # is taken: the next flagged frames go on from it); a limb whose hypotheses all failed waits
    # ``limb_retry_after`` frames before it is tried again (each try is ``limb_fits`` more fits).
    limb_energy_accept_ratio: float = 0.8
    limb_retry_after: int = 8
    # A refit that turns the limb's hinge (elbow, knee) by more than ``limb_fold_deg`` must also bring its points
    # closer to the body (their mean capped distance to at most ``limb_fold_points_ratio`` of the frame's): a fast
    # limb smears out of a time-of-flight frame (its sub-exposures disagree), so the true posture leaves its
    # vertices unmatched too, and a fold that hides them from the sensor or lays them on the points that remain
    # scores better by its vertices alone (serve: a straight arm folded to 45-90° after contact). None: no test.
    limb_fold_deg: float | None = 20.0
    limb_fold_points_ratio: float = 0.9
    # The limb hypotheses run on a frame that leaves up to this share of its points unexplained (beyond it the
    # frame is off as a whole: the lost-track logic's). Both arms behind in a jump's swing at 10 frames/s per
    # sensor leave 10-18 % of a frame unexplained; held to ``lost_unexplained_fraction`` the frame stayed poor.
    limb_refit_max_unexplained: float = 0.3

    def __post_init__(self) -> None:
        if not 0.0 <= self.velocity_damping <= 1.0:
            raise ValueError(f"velocity_damping must be in [0, 1], got {self.velocity_damping}")
        if self.lost_after < 1 or self.n_candidates < 10 or self.reinit_every < 1:
            raise ValueError(
                f"lost_after and reinit_every must be >= 1 and n_candidates >= 10, got {self.lost_after}, "
                f"{self.reinit_every}, {self.n_candidates}"
            )
        if self.fit_offsets_max_m is not None and not self.fit_offsets_max_m > 0:
            raise ValueError(f"fit_offsets_max_m must be positive or None, got {self.fit_offsets_max_m}")
        if self.limb_check_unexplained is not None and not 0 < self.limb_check_unexplained < 1:
            raise ValueError(f"limb_check_unexplained must be in (0, 1) or None, got {self.limb_check_unexplained}")
        if not self.limb_seed_s or min(self.limb_seed_s) <= 0 or not 0 < self.limb_accept_ratio < 1:
            raise ValueError(
                f"limb_seed_s must be positive ages and limb_accept_ratio in (0, 1), got {self.limb_seed_s}, "
                f"{self.limb_accept_ratio}"
            )
        if not 0 <= self.limb_accept_inlier_drop <= 1:
            raise ValueError(f"limb_accept_inlier_drop must be in [0, 1], got {self.limb_accept_inlier_drop}")
        if self.limb_flag_points is not None and self.limb_flag_points < 1:
            raise ValueError(f"limb_flag_points must be >= 1 or None, got {self.limb_flag_points}")
        if (self.limb_fold_deg is not None and not self.limb_fold_deg > 0) or not 0 < self.limb_fold_points_ratio <= 1:
            raise ValueError(
                f"limb_fold_deg must be positive or None and limb_fold_points_ratio in (0, 1], got "
                f"{self.limb_fold_deg}, {self.limb_fold_points_ratio}"
            )
        if self.lost_window is not None and self.lost_window < self.lost_after:
            raise ValueError(f"lost_window must be >= lost_after or None, got {self.lost_window} < {self.lost_after}")
        if not 0 < self.limb_refit_max_unexplained <= 1:
            raise ValueError(f"limb_refit_max_unexplained must be in (0, 1], got {self.limb_refit_max_unexplained}")
        if not 0 < self.limb_energy_accept_ratio < 1 or self.limb_retry_after < 0:
            raise ValueError(
                f"limb_energy_accept_ratio must be in (0, 1) and limb_retry_after >= 0, got "
                f"{self.limb_energy_accept_ratio}, {self.limb_retry_after}"
            )
        if not 0 < self.limb_flag_unmatched <= 1 or self.limb_flag_frames < 1 or self.limb_fits < 1:
            raise ValueError(
                f"limb_flag_unmatched must be in (0, 1], limb_flag_frames and limb_fits >= 1, got "
                f"{self.limb_flag_unmatched}, {self.limb_flag_frames}, {self.limb_fits}"
            )
        if self.limb_flag_window < self.limb_flag_frames:
            raise ValueError(
                f"limb_flag_window must be >= limb_flag_frames, got {self.limb_flag_window} < {self.limb_flag_frames}"
            )
        bad_h = [h for h in self.limb_hypotheses if h not in LIMB_HYPOTHESES]
        if bad_h or not self.limb_hypotheses:
            raise ValueError(
                f"limb_hypotheses must be a non-empty subset of {tuple(LIMB_HYPOTHESES)}, got {self.limb_hypotheses}"
            )
        bad = [p for p in self.reinit_postures if p not in REINIT_POSTURES]
        if bad or not self.reinit_postures:
            raise ValueError(
                f"reinit_postures must be a non-empty subset of {REINIT_POSTURES}, got {self.reinit_postures}"
            )

    @classmethod
    def live(cls, **changes: object) -> TrackingOptions:
        """The options for tracking the daemons' previews during a take (``changes`` replace fields).

        ``kinemesh process`` integrates every frame (4 sensors × 30 Hz: a fit every ~8 ms); a live track gets a
        few tens of previews a second, so the body moves 3-5 times farther between two fits, each from one
        sensor. The constant-velocity prediction is damped more (``velocity_damping`` 0.5 instead of 0.9): a
        limb that one sensor barely sees gets a wrong velocity from its fit, and the predictions the next fits
        are pulled toward would carry it on. A lost track is searched for around the last heading only
        (``reinit_headings`` (0,)): the athlete does not turn 90° within the few tenths of a second a live
        track is lost for, and eight multi-sensor fits would stall the track for seconds. Its postures are the
        last good one and the *anchor* (the body as placed at the take's start, with its own heading and
        height): a track that began wrong has no right heading to keep. The frame-level limb check is off (each
        check is 2-4 more fits on a loop that has none to spare); the limb health runs, with the 2 best
        hypotheses fitted instead of 3: without it an arm a jump left off its points stayed off for the rest of
        the take, one sensor's fit in four poor. Such a pattern also counts as lost (``lost_after`` 4 of the last
        ``lost_window`` 8 fits poor), so the body is placed again instead of refitted frame after frame. The
        health gives an arm the points within its reach (``limb_reach_points``): an arm a swing left far behind
        finds its points again.
        """
        defaults: dict[str, object] = {
            "velocity_damping": 0.5,
            "reinit_headings": (0.0,),
            "reinit_postures": ("last", "anchor"),
            "limb_check_unexplained": None,
            "limb_fits": 2,
            "limb_reach_points": True,
            "lost_after": 4,
        }
        # Twice as many fits as the poor ones that declare the track lost (4 of 8), whatever ``lost_after`` is.
        lost_after = changes.get("lost_after", defaults["lost_after"])
        defaults["lost_window"] = 2 * lost_after if isinstance(lost_after, int) else None
        return replace(cls(), **{**defaults, **changes})  # type: ignore[arg-type]


@dataclass(frozen=True)
class TrackedFrame:
    """One integrated depth frame: the fitted state and its quality.

    status: ``"ok"``, ``"poor"`` (kept, but below the quality bar), ``"lost"`` (not used for the output) or
    ``"reinit"`` (the track was re-initialized on this frame).
    """

    t_master_ns: int
    sensor_id: str
    state: BodyState
    status: str
    rms_residual_m: float
    inlier_fraction: float
    n_correspondences: int
    iterations: int
    reason: str
    unexplained_fraction: float = float("nan")  # share of this frame's points > coverage_threshold_m from the body
    limbs_flagged: tuple[str, ...] = ()  # limbs the health check found off their points on this frame
    limb_refit: str | None = None  # the limbs fitted again on this frame, ", "-separated (the hypotheses: ``reason``)


class Tracker:
    """Stateful frame-by-frame tracker. Call :meth:`integrate` with observations in master-time order.

    ``deformation_submit`` (``fn -> Future``, e.g. a one-thread executor's ``submit``): where the fits do not wear
    the running deformations (``fit_offsets_max_m`` None), each deformation update runs through it, beside the
    next fits; :attr:`deformation` waits for them. The updates and their order are the same as without it.
    """

    def __init__(
        self,
        model: BodyModel,
        start: BodyState,
        *,
        options: TrackingOptions | None = None,
        limits: JointLimits | None = None,
        deformation: DeformationState | None = None,
        candidates: NDArray[np.int64] | None = None,
        t_start_ns: int | None = None,
        anchor: BodyState | None = None,
        clothing: Array | None = None,
        dress: Array | None = None,
        deformation_submit: Callable[[Callable[[], None]], Future[None]] | None = None,
    ) -> None:
        if clothing is not None and dress is not None:
            raise ValueError("give the clothing layer (J,) or the dress (V,), not both")
        self.model = model
        self.options = options or TrackingOptions()
        self.limits = limits if limits is not None else default_joint_limits(model)
        self.state = start
        self._good = start  # the last state fitted "ok" (or re-initialized): what a lost track restarts from
        # A posture known to be right (default: the start), tried by the "anchor" re-initialization posture with
        # its own heading and height: a way back when the track was lost long ago or began wrong.
        self.anchor = anchor if anchor is not None else start
        self._history: list[tuple[int, BodyState]] = []
        self._box: tuple[Array, Array] | None = None
        self._n_integrated = 0
        self._t: int | None = t_start_ns
        self._omega = np.zeros((model.n_joints, 3))
        self._vel = np.zeros(3)
        self._poor = 0
        self._poor_window: list[bool] = []  # poor or not, the last ``lost_window`` fits (newest last)
        self.lost = False
        self._lost_frames = 0
        self._last_by_sensor: dict[str, Observation] = {}
        self._deformation_submit = deformation_submit
        self._deformation_pending: Future[None] | None = None
        self._deformation = deformation if deformation is not None else DeformationState.zeros(model.n_vertices)
        self._sigma_def = self.options.deformation.sigma_m or mean_edge_length(model.v_template, model.faces)
        dressed = self.options.fit_offsets_max_m is not None
        self._neighbours = mesh_neighbours(model.faces, model.n_vertices) if dressed else None
        # The dress found at init (``InitResult.dress``, (V,) metres along the normals) or its clothing layer (J,):
        # every fit is of the dressed body, or the posture soaks up the garments (a pelvis tilted by 5-10° under
        # a loose shirt, docs/tracking.md).
        self.clothing = None if clothing is None else np.asarray(clothing, dtype=np.float64)
        self._layer = None if self.clothing is None else clothing_offsets(model, self.clothing)
        if dress is not None:
            self._layer = np.asarray(dress, dtype=np.float64)
            if self._layer.shape != (model.n_vertices,):
                raise ValueError(f"dress must be ({model.n_vertices},), got {self._layer.shape}")
        self._fit_offsets: Array | None = self._layer
        self._refresh_fit_offsets()
        if candidates is None:
            step = max(1, model.n_vertices // self.options.n_candidates)
            candidates = np.arange(0, model.n_vertices, step, dtype=np.int64)
        self.candidates = candidates
        self.n_reinit = 0
        self.n_limb_refits = 0  # frames whose fit the limb check replaced
        self._recent: list[tuple[int, BodyState]] = []  # good states of the last ~2 max(limb_seed_s) (limb check seeds)
        names = model.joint_names
        part = np.argmax(model.weights, axis=1)
        self._limbs = []  # (name, joint ids, vertex mask)
        for limb, joints in LIMBS.items():
            ids = np.array([names.index(n) for n in joints if n in names], dtype=np.int64)
            if ids.size:
                self._limbs.append((limb, ids, np.isin(part, ids)))
        self._part = part
        self._limb_of_part = np.full(model.n_joints, -1, dtype=np.int64)
        for li, (_, ids, _) in enumerate(self._limbs):
            self._limb_of_part[ids] = li
        # Per limb, whether it was flagged on each of the last ``limb_flag_window`` frames (newest last).
        self._limb_flags = np.zeros((self.options.limb_flag_window, len(self._limbs)), dtype=bool)
        self._limb_cooldown = np.zeros(len(self._limbs), dtype=np.int64)  # frames before a limb is tried again
        self.n_limb_flags = 0  # frames on which some limb was flagged
        self._limb_geometry = _limb_geometry(model, [name for name, _, _ in self._limbs])

    @property
    def t_last_ns(self) -> int | None:
        """Master time (ns) of :attr:`state`: the last frame that moved it on (a late frame, one older than this,
        does not), the :meth:`restart` time or ``t_start_ns``; None before any. Read-only."""
        return self._t

    def _refresh_fit_offsets(self) -> None:
        # The surface the data term fits (``fit_offsets_max_m``): the body plus its clothing offsets, smoothed as
        # for display; negative offsets (measured points inside the body) are pose errors, not clothes.
        hi = self.options.fit_offsets_max_m
        if hi is None or self._neighbours is None or not np.any(self.deformation.W > 0):
            self._fit_offsets = self._layer
            return
        running = np.clip(smooth_offsets(self.deformation, self._neighbours), 0.0, hi)
        self._fit_offsets = running if self._layer is None else np.maximum(running, self._layer)

    # ---- prediction ----
    def predict(self, t_ns: int) -> BodyState:
        """Constant-velocity prediction of the pose at ``t_ns`` (no change for late frames or long gaps)."""
        if self._t is None or t_ns <= self._t:
            return self.state
        dt = (t_ns - self._t) * 1e-9
        if dt > self.options.max_prediction_s:
            return self.state
        g = self.options.velocity_damping * dt
        R = rotvec_to_matrix(self.state.pose) @ rotvec_to_matrix(self._omega * g)
        return self.state.with_(pose=matrix_to_rotvec(R), transl=self.state.transl + self._vel * g)

    def _update_velocity(self, t_ns: int, new: BodyState) -> None:
        # Velocities from consecutive frames (often 1-10 ms apart, from different sensors) would amplify each
        # fit's noise: differentiate over a baseline of at least ``velocity_baseline_s`` instead.
        self._history.append((t_ns, new))
        base = self.options.velocity_baseline_s
        while len(self._history) > 2 and (t_ns - self._history[1][0]) * 1e-9 >= base:
            self._history.pop(0)
        t_old, old = self._history[0]
        dt = (t_ns - t_old) * 1e-9
        if dt < 0.5 * base or dt > self.options.max_prediction_s + base:
            self._omega[:] = 0.0
            self._vel[:] = 0.0
            if dt > self.options.max_prediction_s + base:
                self._history = [(t_ns, new)]
            return
        dR = np.swapaxes(rotvec_to_matrix(old.pose), -1, -2) @ rotvec_to_matrix(new.pose)
        self._omega = matrix_to_rotvec(dR) / dt
        self._vel = (new.transl - old.transl) / dt

    def crop_box(self) -> tuple[Array, Array] | None:
        """The world box (lo, hi) the next frame's points are cropped to — the last fitted body's box widened by
        ``crop_margin_m`` — so that a caller can make only those points (``CalibratedRig.observe(box=...)``).
        None while there is no such box (before the first deformation update, after a restart) or while the track
        is lost (a re-initialization fits every sensor's whole frame)."""
        if self._box is None or self.lost:
            return None
        m = self.options.crop_margin_m
        return self._box[0] - m, self._box[1] + m

    def _crop(self, obs: Observation, state: BodyState) -> Observation:
        m = self.options.crop_margin_m
        if self._box is not None:
            lo, hi = self._box  # the last fitted body's box (computed with the deformation update)
        else:
            v = forward(self.model, state.betas, state.pose, state.transl, compute_normals=False).vertices
            lo, hi = v.min(axis=0), v.max(axis=0)
        return crop_to_box(obs, lo - m, hi + m)

    def _is_poor(self, res: FitResult, unexplained: float) -> bool:
        o = self.options
        return (
            (not res.converged)
            or res.inlier_fraction < o.lost_inlier_fraction
            or res.rms_residual_m > o.lost_rms_m
            or unexplained > o.lost_unexplained_fraction
        )

    def _unexplained(self, obs: Observation | list[Observation], state: BodyState) -> float:
        c = coverage(self.model, obs if isinstance(obs, list) else [obs], state,
                     threshold_m=self.options.coverage_threshold_m, max_points=1500)  # fmt: skip
        return c.unexplained_fraction if c.n_points else float("nan")

    # ---- integration ----
    def integrate(self, obs: Observation) -> TrackedFrame:
        """Integrate one depth frame; returns the fitted state and its status."""
        t = int(obs.t_master_ns)
        self._last_by_sensor[obs.sensor_id] = obs
        if self.lost:
            self._lost_frames += 1
            if self._lost_frames % self.options.reinit_every != 0:
                return TrackedFrame(t, obs.sensor_id, self.state, "lost", float("nan"), 0.0, 0, 0,
                                    "track lost; waiting for the next re-initialization attempt")  # fmt: skip
            return self._try_reinit(obs)
        late = self._t is not None and t < self._t
        pred = self.predict(t)
        with stage("crop"):
            cropped = self._crop(obs, pred)
        prepared = prepare_observations([cropped])
        res = fit(
            self.model,
            prepared,
            pred,
            prior=pred,
            limits=self.limits,
            options=self.options.fit,
            candidates=self.candidates,
            offsets=self._fit_offsets,
        )
        o = self.options
        health = self._health(cropped, prepared, res.state) if o.limb_flag_points is not None and prepared else None
        unexpl = health.unexplained if health is not None else self._unexplained(cropped, res.state)
        limb = None
        check = o.limb_check_unexplained
        flagged: tuple[str, ...] = ()
        # A frame off as a whole (more than limb_refit_max_unexplained) is the lost-track logic's, not a limb's.
        whole_ok = res.converged and unexpl <= o.limb_refit_max_unexplained
        if not late and health is not None:
            self._limb_flags = np.vstack([self._limb_flags[1:], health.flagged[None]])
            flagged = tuple(self._limbs[int(i)][0] for i in np.flatnonzero(health.flagged))
            self.n_limb_flags += bool(flagged)
            self._limb_cooldown = np.maximum(self._limb_cooldown - 1, 0)
            # A failed try waits, unless the frame leaves more of its points unexplained than the frame-level
            # check allows: new evidence (a fast limb back in the data after a smear) is not to wait 8 frames.
            ready = (self._limb_cooldown == 0) | (check is not None and unexpl > check)
            due = np.flatnonzero((self._limb_flags.sum(axis=0) >= o.limb_flag_frames) & ready)
            if whole_ok and due.size:
                checked = self._limb_hypotheses_fit(cropped, prepared, res, unexpl, health, [int(i) for i in due])
                if checked is not None:
                    res, unexpl, limb = checked
                    self._limb_flags[:] = 0
        if limb is None and not late and check is not None and check < unexpl and whole_ok:
            checked = self._limb_check(cropped, prepared, res, unexpl)
            if checked is not None:
                res, unexpl, limb = checked
        poor = self._is_poor(res, unexpl)
        self._poor = self._poor + 1 if poor else 0
        self._poor_window = [*self._poor_window, poor][-(o.lost_window or 1) :]
        if self._poor >= o.lost_after or (o.lost_window is not None and sum(self._poor_window) >= o.lost_after):
            self._poor_window = []
            self.lost = True
            self._lost_frames = 0
            return self._try_reinit(obs)
        new = res.state if res.converged else pred
        if not late:
            if limb is not None:
                # A limb moved to where the data are, not as fast: no velocity from the jump.
                self._history.clear()
                self.n_limb_refits += 1
            self._update_velocity(t, new)
            self.state = new
            self._t = t
            if not poor:
                self._good = new
                self._recent.append((t, new))
                horizon = int(2e9 * max(o.limb_seed_s))
                while len(self._recent) > 1 and t - self._recent[0][0] > horizon:
                    self._recent.pop(0)
        self._n_integrated += 1
        if (
            self.options.update_deformations
            and not poor
            and prepared
            and (self._n_integrated % self.options.deformation_every == 0 or self._box is None)
        ):
            with stage("deformation"):
                self._update_deformation(new, cropped, prepared[0].tree)
        return TrackedFrame(
            t, obs.sensor_id, new, "poor" if poor else "ok", res.rms_residual_m, res.inlier_fraction,
            res.n_correspondences, res.iterations, _reason(res.reason, limb, flagged), unexpl,
            flagged, None if limb is None else _limb_names(limb),
        )  # fmt: skip

    def _limb_check(
        self, obs: Observation, prepared: list[PreparedObservation], res: FitResult, unexpl: float
    ) -> tuple[FitResult, float, str] | None:
        """Fit the limb nearest this frame's unexplained points again (see ``TrackingOptions.limb_check_*``).
        Returns the better fit, its unexplained fraction and the limb, or None when no seed does better."""
        o = self.options
        state = res.state
        verts = forward(self.model, state.betas, state.pose, state.transl, compute_normals=False).vertices
        d, _ = build_kdtree(verts).query(obs.points_world, k=1)  # type: ignore[attr-defined]
        far = obs.points_world[np.asarray(d) > o.coverage_threshold_m]
        if far.shape[0] < 10 or not self._limbs:
            return None
        seeds = self._seeds(int(obs.t_master_ns))
        # Each unexplained point votes for the limb whose surface in the oldest seed posture is nearest (within
        # 0.2 m).
        seed_v = forward(self.model, seeds[-1].betas, seeds[-1].pose, seeds[-1].transl, compute_normals=False).vertices
        dist = np.stack([build_kdtree(seed_v[mask]).query(far, k=1)[0] for _, _, mask in self._limbs])  # type: ignore[attr-defined]
        vote = np.where(dist.min(axis=0) < 0.2, np.argmin(dist, axis=0), -1)
        best: tuple[FitResult, float, str] | None = None
        best_u = unexpl * o.limb_accept_ratio
        counts = np.bincount(vote[vote >= 0], minlength=len(self._limbs))
        for li in np.flatnonzero(counts >= max(10, 0.25 * far.shape[0])):
            name, ids, _ = self._limbs[int(li)]
            for source in (*seeds, self.anchor):
                pose = state.pose.copy()
                pose[ids] = source.pose[ids]
                start = state.with_(pose=pose)
                r = fit(self.model, prepared, start, prior=start, limits=self.limits, options=o.fit,
                        candidates=self.candidates, offsets=self._fit_offsets)  # fmt: skip
                if not r.converged:
                    continue
                u = self._unexplained(obs, r.state)
                if u < best_u and r.inlier_fraction >= res.inlier_fraction - o.limb_accept_inlier_drop:
                    best, best_u = (r, u, name), u
        return best

    def _seeds(self, t: int) -> list[BodyState]:
        """The limb check's seed postures: for each ``limb_seed_s`` age, the newest good state at least that old
        (else the oldest kept), oldest last."""
        seeds: list[BodyState] = []
        for age in sorted(self.options.limb_seed_s):
            seed = self._recent[0][1] if self._recent else self._good
            for tk, sk in reversed(self._recent):
                if (t - tk) * 1e-9 >= age:
                    seed = sk
                    break
            if not any(seed is s for s in seeds):
                seeds.append(seed)
        return seeds

    # ---- limb health ----
    def _health(self, obs: Observation, prepared: list[PreparedObservation], state: BodyState) -> _Health:
        """The frame's unexplained fraction (as :meth:`_unexplained`) and each limb's flag, its points and energy.

        One forward pass, one k-d query of the subsampled points into the posed vertices (the same subsample and
        cap as :func:`~kinemesh_core.fitting.coverage`) and one of the limbs' visible vertices into the points.
        An unexplained point belongs to the limb whose surface is nearest (within 0.2 m), the others to the limb
        of their nearest vertex's body part.
        """
        o = self.options
        thr = o.coverage_threshold_m
        posed = forward(self.model, state.betas, state.pose, state.transl)
        pts = obs.points_world
        sub = pts[:: max(1, pts.shape[0] // 1500)]
        d, idx = build_kdtree(posed.vertices).query(sub, k=1)  # type: ignore[attr-defined]
        d = np.minimum(np.asarray(d, dtype=np.float64), 0.1)
        far = d > thr
        owner = self._limb_of_part[self._part[np.asarray(idx, dtype=np.int64)]]
        if far.any():
            dl = np.stack([np.asarray(build_kdtree(posed.vertices[mask]).query(sub[far], k=1)[0])  # type: ignore[attr-defined]
                           for _, _, mask in self._limbs])  # fmt: skip
            # The others: no limb's, or (``limb_reach_points``) the arm's whose shoulder can reach them.
            reach = self._arm_within_reach(sub[far], d[far], posed.joints) if o.limb_reach_points else -1
            owner[far] = np.where(dl.min(axis=0) < 0.2, np.argmin(dl, axis=0), reach)
        L = len(self._limbs)
        n_far = np.bincount(owner[far & (owner >= 0)], minlength=L)
        flag_pts = o.limb_flag_points if o.limb_flag_points is not None else np.iinfo(np.int64).max
        flagged = n_far >= flag_pts
        vis, dv = self._visible_limb_distances(obs, prepared, posed.vertices, posed.normals)
        for li, (_, _, mask) in enumerate(self._limbs):
            on = mask[vis]
            # A limb with hardly a point near any of its vertices is not in this frame's data (out of the view
            # or the crop): that says nothing about its pose.
            matched = np.count_nonzero(dv[on] <= thr)
            if on.sum() >= 20 and matched >= 10 and 1 - matched / on.sum() >= o.limb_flag_unmatched:
                flagged[li] = True
        points = [sub[owner == li] for li in range(L)]
        return _Health(float(np.mean(far)) if sub.shape[0] else float("nan"), flagged, points)

    def _arm_within_reach(self, points: Array, body_dist: Array, joints: Array) -> NDArray[np.int64]:
        """Per point, the limb whose proximal joint (``joints``) is nearest among those within their
        ``reach_m`` (-1: none, or the point within 0.1 m of the body: ``body_dist``, capped)."""
        prox = np.stack([joints[g.proximal] for g in self._limb_geometry])
        dp = np.linalg.norm(points[:, None] - prox[None], axis=2)
        reach_m = np.array([np.inf if g.reach_m is None else g.reach_m for g in self._limb_geometry])
        dp[(dp > reach_m[None]) | ~np.isfinite(reach_m)[None] | (body_dist < 0.1)[:, None]] = np.inf
        return np.where(np.isfinite(dp.min(axis=1)), np.argmin(dp, axis=1), -1)

    def _visible_limb_distances(
        self, obs: Observation, prepared: list[PreparedObservation], vertices: Array, normals: Array
    ) -> tuple[NDArray[np.int64], Array]:
        """The candidate vertices this sensor sees (as the fit's visibility) and their distance to the points."""
        f = self.options.fit
        vis = visible_vertices(vertices, normals, obs.viewpoint_world, obs.T_world_camera[:3, 2],
                               cell_rad=f.occlusion_cell_rad, depth_tol_m=f.occlusion_depth_tol_m,
                               candidates=self.candidates, min_view_cos=f.min_view_cos)  # fmt: skip
        dv, _ = prepared[0].tree.query(vertices[vis], k=1)  # type: ignore[attr-defined]
        return vis, np.minimum(np.asarray(dv, dtype=np.float64), 0.1)

    def _limb_energy(
        self, li: int, state: BodyState, obs: Observation, prepared: list[PreparedObservation], points: Array
    ) -> float:
        """Limb ``li``'s two-sided data energy at ``state`` (metres): the mean distance (capped at 0.1 m) of the
        frame's points that belong to the limb to the body, plus that of the limb's visible vertices to the
        points (0.1 m when fewer than 10 are visible: a limb hidden from a sensor that saw it explains nothing)."""
        posed = forward(self.model, state.betas, state.pose, state.transl)
        e = 0.0
        if points.shape[0]:
            d, _ = build_kdtree(posed.vertices).query(points, k=1)  # type: ignore[attr-defined]
            e += float(np.mean(np.minimum(np.asarray(d, dtype=np.float64), 0.1)))
        vis, dv = self._visible_limb_distances(obs, prepared, posed.vertices, posed.normals)
        on = self._limbs[li][2][vis]
        return e + (float(np.mean(dv[on])) if np.count_nonzero(on) >= 10 else 0.1)

    def _limb_postures(
        self, li: int, state: BodyState, seeds: list[BodyState], points: Array | None = None
    ) -> list[tuple[str, BodyState]]:
        """``state`` with limb ``li``'s joints replaced by each of ``limb_hypotheses`` (see :data:`LIMB_HYPOTHESES`);
        ``points`` (the frame's points of the limb) aim the ``reach`` hypotheses."""
        ids = self._limbs[li][1]
        geo = self._limb_geometry[li]
        out: list[tuple[str, Array]] = []
        for h in self.options.limb_hypotheses:
            if h == "seeds":
                out.extend((f"seed {k + 1}", sd.pose) for k, sd in enumerate(seeds))
            elif h == "anchor":
                out.append(("anchor", self.anchor.pose))
            elif h in ("straight", "bent") and geo.hinge is not None:
                for deg in (0.0,) if h == "straight" else (45.0, 90.0):
                    pose = state.pose.copy()
                    pose[geo.hinge] = geo.hinge_at(np.radians(deg))
                    out.append((f"{deg:.0f} deg flexion" if deg else "straight", pose))
            elif h == "twist" and geo.twist_axis is not None:
                R = rotvec_to_matrix(state.pose[geo.proximal])
                # Not 180°: half a turn about the long axis is the end of the shoulder's range, and taken on one
                # view where the forearm smeared it threw a good arm's wrist 0.5-0.7 m off (default and
                # sports-mix takes: the only refits that made a limb worse); ±90° and the fit reach 120° off.
                for a in (np.pi / 2, -np.pi / 2):
                    pose = state.pose.copy()
                    pose[geo.proximal] = matrix_to_rotvec(R @ rotvec_to_matrix(a * geo.twist_axis))
                    out.append((f"twist {np.degrees(a):+.0f}", pose))
            elif h == "mirror" and geo.mirror is not None:
                other = self._limbs[geo.mirror][1]
                if other.shape == ids.shape:
                    pose = state.pose.copy()
                    pose[ids] = state.pose[other] * np.array([1.0, -1.0, -1.0])  # reflection x -> -x of the model
                    out.append(("mirror", pose))
            elif h == "reach" and points is not None and geo.hinge is not None:
                out.extend(self._reach_postures(li, state, points))
        states = []
        for label, src in out:
            pose = state.pose.copy()
            pose[ids] = src[ids]
            states.append((label, state.with_(pose=clamp_to_limits(pose, self.limits))))
        return states

    def _reach_postures(self, li: int, state: BodyState, points: Array) -> list[tuple[str, Array]]:
        """The ``reach`` hypotheses of limb ``li`` (:data:`REACH_VARIANTS`): with its hinge as fitted and at 45°, its proximal
        joint turned (the smallest rotation) so that the centroid of its distal segments' vertices lies on the
        line from the joint to the centroid of the limb's unexplained ``points`` (none when fewer than 10)."""
        ids = self._limbs[li][1]
        geo = self._limb_geometry[li]
        assert geo.hinge is not None
        posed = forward(self.model, state.betas, state.pose, state.transl, compute_normals=False)
        d, _ = build_kdtree(posed.vertices).query(points, k=1)  # type: ignore[attr-defined]
        far = points[np.asarray(d) > self.options.coverage_threshold_m]
        if far.shape[0] < 10:
            return []
        distal = np.isin(self._part, ids[1:])
        k, parent = geo.proximal, int(self.model.parents[geo.proximal])
        out = []
        for label, hinge in REACH_VARIANTS:
            pose = state.pose.copy()
            if hinge is not None:
                pose[geo.hinge] = geo.hinge_at(np.radians(hinge))
            p = forward(self.model, state.betas, pose, state.transl, compute_normals=False)
            u = p.vertices[distal].mean(axis=0) - p.joints[k]
            w = far.mean(axis=0) - p.joints[k]
            Rw = _rotation_between(u, w)
            G_parent = p.T_world_joint[parent][:3, :3]
            pose[k] = matrix_to_rotvec(G_parent.T @ Rw @ p.T_world_joint[k][:3, :3])
            out.append((label, pose))
        return out

    def _limb_hypotheses_fit(
        self,
        obs: Observation,
        prepared: list[PreparedObservation],
        res: FitResult,
        unexpl: float,
        health: _Health,
        limbs: list[int],
    ) -> tuple[FitResult, float, str] | None:
        """Fit each flagged limb again from its hypotheses (``TrackingOptions.limb_hypotheses``); the best fit
        by the limb's energy replaces ``res`` when it beats it by ``limb_accept_ratio`` without losing the
        frame's inliers or explaining fewer of its points. Returns (fit, unexplained, label) or None."""
        o = self.options
        seeds = self._seeds(int(obs.t_master_ns))
        cur, cur_u = res, unexpl
        labels: list[str] = []
        for li in limbs:
            # Each limb from the frame as the limbs before it left it: two arms off on one frame (a jump's arm
            # swing) are both brought back.
            pts = health.points[li]
            current = self._limb_energy(li, cur.state, obs, prepared, pts)
            hyps = self._limb_postures(li, cur.state, seeds, pts)
            scored = sorted(((self._limb_energy(li, s, obs, prepared, pts), k) for k, (_, s) in enumerate(hyps)))
            best_e = current * o.limb_energy_accept_ratio
            best: tuple[FitResult, float, str] | None = None
            for _, k in scored[: o.limb_fits]:
                label, start = hyps[k]
                r = fit(self.model, prepared, start, prior=start, limits=self.limits, options=o.fit,
                        candidates=self.candidates, offsets=self._fit_offsets)  # fmt: skip
                if not r.converged:
                    continue
                if self._unsupported_fold(li, cur.state, r.state, pts):
                    continue
                e = self._limb_energy(li, r.state, obs, prepared, pts)
                u = self._unexplained(obs, r.state)
                if (
                    e < best_e
                    and u <= cur_u + 0.002
                    and r.inlier_fraction >= res.inlier_fraction - o.limb_accept_inlier_drop
                ):
                    best, best_e = (r, u, f"{self._limbs[li][0]} ({label})"), e
            if best is None:
                self._limb_cooldown[li] = o.limb_retry_after  # no hypothesis did better: not again at once
            else:
                cur, cur_u = best[0], best[1]
                labels.append(best[2])
        return (cur, cur_u, ", ".join(labels)) if labels else None

    def _unsupported_fold(self, li: int, current: BodyState, state: BodyState, points: Array) -> bool:
        """Whether ``state`` turns limb ``li``'s hinge by more than ``limb_fold_deg`` from ``current`` without
        bringing the limb's ``points`` closer to the body (see ``TrackingOptions.limb_fold_deg``)."""
        o = self.options
        hinge = self._limb_geometry[li].hinge
        if o.limb_fold_deg is None or hinge is None or points.shape[0] < 10:
            return False
        R = rotvec_to_matrix(np.stack([current.pose[hinge], state.pose[hinge]]))
        if float(rotation_angle(R[0].T @ R[1])) <= np.radians(o.limb_fold_deg):
            return False
        return self._points_energy(state, points) > o.limb_fold_points_ratio * self._points_energy(current, points)

    def _points_energy(self, state: BodyState, points: Array) -> float:
        """The mean distance (capped at 0.1 m) of ``points`` to the body posed at ``state``."""
        v = forward(self.model, state.betas, state.pose, state.transl, compute_normals=False).vertices
        d, _ = build_kdtree(v).query(points, k=1)  # type: ignore[attr-defined]
        return float(np.mean(np.minimum(np.asarray(d, dtype=np.float64), 0.1)))

    @property
    def deformation(self) -> DeformationState:
        """The running deformation estimate, every update so far applied (waits for a background one)."""
        self._drain_deformation()
        return self._deformation

    @deformation.setter
    def deformation(self, value: DeformationState) -> None:
        self._drain_deformation()
        self._deformation = value

    def _drain_deformation(self) -> None:
        pending, self._deformation_pending = self._deformation_pending, None
        if pending is not None:
            pending.result()  # an update's error is raised here, in the caller's thread

    def _update_deformation(self, state: BodyState, obs: Observation, tree: object) -> None:
        posed = forward(self.model, state.betas, state.pose, state.transl)
        # The body box for the next frame's crop (widened by the crop margin there; the motion between two
        # frames, a few cm, is far below the 0.3 m margin).
        self._box = (posed.vertices.min(axis=0), posed.vertices.max(axis=0))
        vis = visible_vertices(posed.vertices, posed.normals, obs.viewpoint_world, obs.T_world_camera[:3, 2],
                               min_view_cos=self.options.fit.min_view_cos)  # fmt: skip
        before = self._deformation_pending

        def apply() -> None:
            if before is not None:
                before.result()  # the updates chain: each starts from the one before
            self._deformation = update_deformation(
                self._deformation,
                posed.vertices,
                posed.normals,
                vis,
                obs.points_world,
                tree=tree,
                sigma_m=self._sigma_def,
                options=self.options.deformation,
            )

        if self._deformation_submit is not None and self.options.fit_offsets_max_m is None:
            # Nothing the next fit uses waits for it: the update runs beside the tracking (its k-d tree query
            # releases the GIL).
            self._deformation_pending = self._deformation_submit(apply)
            return
        self._drain_deformation()
        apply()
        self._refresh_fit_offsets()

    def _try_reinit(self, obs: Observation) -> TrackedFrame:
        """Re-initialize from the latest frame of every sensor around the last good pose and heading hypotheses."""
        t = int(obs.t_master_ns)
        # The last good state, not the current one: the poor fits before the loss may have dragged it anywhere
        # (a twisted heading, the pelvis in the floor), and every hypothesis takes its heading and height.
        base = self._good
        # Only the points within a metre (horizontally) of where the body last was: not a wall, a bench or a coach.
        v0 = forward(self.model, base.betas, base.pose, base.transl, compute_normals=False).vertices
        reach = np.array([1.0, 1.0, np.inf])
        lo, hi = v0.min(axis=0) - reach, v0.max(axis=0) + reach
        recent = [crop_to_box(o, lo, hi) for o in self._last_by_sensor.values() if abs(o.t_master_ns - t) < 200_000_000]
        recent = [o for o in recent if o.n_points > 0]
        pts = np.concatenate([o.points_world for o in recent]) if recent else np.zeros((0, 3))
        best: FitResult | None = None
        best_u = np.inf
        if pts.shape[0] > 0:
            prepared = prepare_observations(recent)
            for source, limbs in self._reinit_postures(base):
                posed0 = forward(self.model, source.betas, source.pose, source.transl, compute_normals=False)
                target = _moved_pelvis(posed0.vertices, posed0.joints[0], pts)
                for h in self.options.reinit_headings:
                    Rz = rotvec_to_matrix(np.array([0.0, 0.0, h]))
                    pose = limbs.copy()
                    pose[0] = matrix_to_rotvec(Rz @ rotvec_to_matrix(source.pose[0]))
                    start = source.with_(pose=pose)
                    start = start.with_(transl=self._transl_for_pelvis(start, target))
                    res = fit(self.model, prepared, start, limits=self.limits, options=self.options.reinit_fit,
                              candidates=self.candidates, offsets=self._fit_offsets)  # fmt: skip
                    if not res.converged or res.inlier_fraction < self.options.reinit_accept_inlier_fraction:
                        continue
                    # Two-sided choice: the hypothesis that leaves the fewest measured points unexplained.
                    # Judged on this frame alone: the other sensors' latest frames may be up to 0.2 s old.
                    v = forward(self.model, res.state.betas, res.state.pose, res.state.transl,
                                compute_normals=False).vertices  # fmt: skip
                    m = self.options.crop_margin_m
                    u = self._unexplained(crop_to_box(obs, v.min(axis=0) - m, v.max(axis=0) + m), res.state)
                    if u < best_u:
                        best, best_u = res, u
        if best is not None and best_u <= self.options.lost_unexplained_fraction:
            self.restart(best.state, t)
            self.n_reinit += 1
            return TrackedFrame(t, obs.sensor_id, best.state, "reinit", best.rms_residual_m, best.inlier_fraction,
                                best.n_correspondences, best.iterations, "re-initialized", best_u)  # fmt: skip
        q = best if best is not None else None
        return TrackedFrame(
            t, obs.sensor_id, self.state, "lost",
            q.rms_residual_m if q else float("nan"), q.inlier_fraction if q else 0.0,
            q.n_correspondences if q else 0, q.iterations if q else 0, "track lost; re-initialization failed",
        )  # fmt: skip

    def restart(self, state: BodyState, t_ns: int) -> None:
        """Continue from ``state`` at ``t_ns`` (found by the caller, e.g. placed again on all sensors): not lost,
        no velocity, no history."""
        self.lost = False
        self._poor = 0
        self._poor_window = []
        self.state = self._good = state
        self._t = int(t_ns)
        self._omega[:] = 0.0
        self._vel[:] = 0.0
        self._history = [(int(t_ns), state)]
        self._recent = [(int(t_ns), state)]
        self._box = None

    def latest_observations(self) -> list[Observation]:
        """The last frame integrated from every sensor (what a re-initialization fits)."""
        return list(self._last_by_sensor.values())

    def _reinit_postures(self, base: BodyState) -> list[tuple[BodyState, Array]]:
        """(state whose root, heading and height a hypothesis takes, its limbs) per ``reinit_postures`` name."""
        out = []
        for name in self.options.reinit_postures:
            if name == "last":
                out.append((base, base.pose))
            elif name == "prescribed":
                out.append((base, np.zeros_like(base.pose)))  # the model's rest (A-pose) limbs
            else:  # "anchor" (the options checked the names)
                out.append((self.anchor, self.anchor.pose))
        return out

    def _transl_for_pelvis(self, s: BodyState, target: Array) -> Array:
        j0 = forward(self.model, s.betas, s.pose, s.transl, compute_normals=False).joints[0]
        return np.asarray(s.transl + (target - j0))


def _limb_names(label: str) -> str:
    """The limbs a refit label names, without their hypotheses: ``"left arm (reach), right arm (mirror)"`` ->
    ``"left arm, right arm"``."""
    return re.sub(r" \([^)]*\)", "", label)


def _reason(fit_reason: str, limb: str | None, flagged: tuple[str, ...]) -> str:
    """A tracked frame's reason: the fit's, or the limb fitted again (and the hypothesis it came from); the limbs
    the health check flagged are named after it."""
    out = fit_reason if limb is None else f"{limb} fitted again"
    return out if not flagged else f"{out}; off their points: {', '.join(flagged)}"


@dataclass(frozen=True)
class _Health:
    """One frame's limb health (:meth:`Tracker._health`): its unexplained fraction, the flagged limbs (L,) and
    each limb's points (its share of the subsampled frame)."""

    unexplained: float
    flagged: NDArray[np.bool_]
    points: list[Array]


@dataclass(frozen=True)
class _LimbGeometry:
    """What a limb's hypotheses need: its proximal joint (shoulder, hip) and the rest direction of its segment
    (the twist axis, in the proximal joint's local frame at rest), its hinge (elbow, knee) with the neutral
    corrections and flexion sign of :mod:`kinemesh_core.angles`, and the other side's limb index."""

    proximal: int
    reach_m: float | None
    twist_axis: Array | None
    hinge: int | None
    C_parent: Array
    C_hinge: Array
    flex_sign: float
    mirror: int | None

    def hinge_at(self, flexion_rad: float) -> Array:
        """The hinge's local rotation vector at ``flexion_rad`` of anatomical flexion, no ab/adduction or twist."""
        a = flexion_rad / self.flex_sign
        return matrix_to_rotvec(self.C_parent @ rotvec_to_matrix(np.array([a, 0.0, 0.0])) @ self.C_hinge.T)


def _limb_geometry(model: BodyModel, limbs: list[str]) -> list[_LimbGeometry]:
    from kinemesh_core.angles import ANGLE_JOINTS, neutral_corrections

    names = model.joint_names
    rest = rest_joints(model, None)
    C = neutral_corrections(model)
    signs = {joint: sign for _, joint, _, sign in ANGLE_JOINTS}
    out = []
    for limb in limbs:
        chain = [n for n in LIMBS[limb] if n in names]
        ids = [names.index(n) for n in chain]
        prox = ids[0]
        axis = None
        hinge = ids[1] if len(ids) > 1 and int(model.parents[ids[1]]) == prox else None
        if hinge is not None:
            u = rest[hinge] - rest[prox]
            axis = u / max(float(np.linalg.norm(u)), 1e-12)
        side, kind = limb.split(" ")
        other = ("right" if side == "left" else "left") + " " + kind
        # How far an arm's points can be from its shoulder: the chain's segments end to end, plus a hand's
        # half-width. Legs have none: within a leg's reach of the hip lie the hanging hand's points too.
        arm = limb.endswith("arm") and len(ids) > 1
        reach = float(np.linalg.norm(np.diff(rest[ids], axis=0), axis=1).sum()) + 0.1 if arm else None
        out.append(_LimbGeometry(
            proximal=prox, reach_m=reach, twist_axis=axis, hinge=hinge, C_parent=C[prox],
            C_hinge=C[hinge] if hinge is not None else np.eye(3),
            flex_sign=float(signs.get(names[hinge], 1.0)) if hinge is not None else 1.0,
            mirror=limbs.index(other) if other in limbs else None,
        ))  # fmt: skip
    return out


#: The ``reach`` hypotheses' hinges (label, anatomical flexion in degrees; None: as fitted). Not straight: a limb
#: whose shoulder is off while its elbow is right was straightened by it (a 56° elbow read as 0° for 0.05 s).
REACH_VARIANTS: tuple[tuple[str, float | None], ...] = (("reach", None), ("reach 45 deg", 45.0))


def _rotation_between(u: Array, w: Array) -> Array:
    """The smallest rotation (3, 3) turning direction ``u`` onto direction ``w`` (identity when either is ~0)."""
    nu, nw = float(np.linalg.norm(u)), float(np.linalg.norm(w))
    if nu < 1e-9 or nw < 1e-9:
        return np.eye(3)
    a, b = u / nu, w / nw
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    angle = float(np.arctan2(s, float(a @ b)))
    if s < 1e-9:
        if angle < 1.0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return rotvec_to_matrix(np.pi * perp / np.linalg.norm(perp))
    return rotvec_to_matrix(axis / s * angle)


def _moved_pelvis(vertices: Array, pelvis: Array, points: Array, iterations: int = 12) -> Array:
    """Where a body's pelvis goes when the body moves by as much as the measured ``points`` near it (1 m
    around the pelvis, horizontally) are off its ``vertices``: a horizontal translation-only ICP (the median
    offset of each point from its nearest vertex, repeated) — zero when the body is where the points are. The
    height is kept.

    (Centring the pelvis on the points' centre, as before, put the body 20-25 cm too far forward in a squat,
    where the knees and arms are in front of the pelvis; no re-initialization of a 10 Hz take found it again.)
    """
    target = np.array(pelvis, dtype=np.float64)
    near = points[np.linalg.norm(points[:, :2] - target[:2], axis=1) < 1.0]
    if near.shape[0] < 50:
        return target
    tree = build_kdtree(vertices)
    shift = np.zeros(3)
    for _ in range(iterations):  # translation-only ICP: nearest vertices are not the moved ones at first
        _, idx = tree.query(near - shift, k=1)  # type: ignore[attr-defined]
        step = np.median(near[:, :2] - shift[:2] - vertices[np.asarray(idx, dtype=np.int64), :2], axis=0)
        shift[:2] += step
        if np.linalg.norm(step) < 0.002:
            break
    target[:2] += shift[:2]
    return target


def track(
    model: BodyModel,
    observations: Iterable[Observation],
    start: BodyState,
    *,
    options: TrackingOptions | None = None,
    deformation: DeformationState | None = None,
    progress: Callable[[int], None] | None = None,
    clothing: Array | None = None,
    dress: Array | None = None,
) -> tuple[list[TrackedFrame], Tracker]:
    """Track through ``observations`` (sorted here by master time, stable). Returns the frames and the tracker."""
    obs = sorted(observations, key=lambda o: o.t_master_ns)
    tr = Tracker(model, start, options=options, deformation=deformation, clothing=clothing, dress=dress)
    out = []
    for i, o in enumerate(obs):
        out.append(tr.integrate(o))
        if progress is not None:
            progress(i + 1)
    return out, tr


def with_fit_options(options: TrackingOptions, **kw: object) -> TrackingOptions:
    """A copy of ``options`` with fields of its :class:`FitOptions` replaced."""
    return replace(options, fit=replace(options.fit, **kw))  # type: ignore[arg-type]
