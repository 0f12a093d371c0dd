"""The options of a fit (:class:`FitOptions`)."""

from __future__ import annotations

from dataclasses import dataclass

#: The initialization's prior on the betas (their standard deviation, ``‖β‖² / σ²``): wide enough for bodies far
#: from the mean (a short, light athlete's first betas are 2–3), narrow enough that what the depth cannot tell
#: (the betas the clothes and the noise would move) stays near the mean.
SHAPE_PRIOR_SIGMA = 1.0


@dataclass(frozen=True)
class FitOptions:
    """Options of :func:`fit`. Distances in metres, angles in radians.

    The schedules are indexed by ICP iteration (the last value repeats). ``visibility_iterations``: ICP iterations
    that recompute the visible set; later ones reuse the last (the pose changes by millimetres by then). ``sigma_*`` are the standard deviations
    that weigh each term against the data term (``sigma_data``); ``None`` switches a prior off.

    ``two_sided`` adds data→model pairs to the data term: up to ``data_to_model_points`` measured points per
    observation, each paired with its nearest visible model vertex (point-to-plane on that vertex's normal). The
    one-sided model→data term lets a body shrink or fold its arms onto the torso (every model vertex still finds a
    point); measured points that the model leaves unexplained pull it back. Used for the initialization's shape fit.

    ``sigma_posture`` (radians) pulls the local rotations of ``posture_joints`` (by name; the model's missing ones
    are skipped) toward the rest pose, ``‖log R_k‖² / σ_p²``. The torso's surface barely tells a tilted pelvis
    with a bent lumbar spine from an upright pelvis with a straight one, least of all while the shape is free
    and the body is clothed. Off by default (``benchmarks/README.md``, joint angles, has its ablation).

    ``fit_clothing`` estimates a clothing layer with the pose (and shape): one outward thickness ``c_k`` per body
    part, spread over the surface by the skinning weights, ``d_i = Σ_k W_ik c_k`` along the vertex normals
    (:func:`clothing_offsets`). Its prior ``‖c‖² / σ_c²`` (``sigma_clothing_m``) and the box
    ``[0, max_clothing_m]`` keep it a garment; without it the shape and the posture absorb the clothes.
    """

    max_iterations: int = 8
    tukey_schedule: tuple[float, ...] = (0.08, 0.05, 0.035, 0.025)
    prune_schedule: tuple[float, ...] = (0.15, 0.10, 0.07, 0.05)
    normal_agreement: float = 0.3
    sigma_data: float = 0.01
    sigma_translation: float | None = 0.05
    sigma_rotation: float | None = 0.35
    sigma_shape: float = 1.5
    sigma_limits: float = 0.01
    fit_shape: bool = False
    n_shape: int = 10
    max_step_rad: float = 0.4
    max_step_m: float = 0.15
    damping: float = 1e-6
    converge_step: float = 5e-4
    min_correspondences: int = 40
    occlusion_cell_rad: float = 0.012
    occlusion_depth_tol_m: float = 0.05
    min_view_cos: float = 0.3
    visibility_iterations: int = 1000
    two_sided: bool = False
    data_to_model_points: int = 1500
    sigma_posture: float | None = None
    posture_joints: tuple[str, ...] = ("spine1", "spine2", "spine3", "neck")
    fit_clothing: bool = False
    sigma_clothing_m: float = 0.02
    max_clothing_m: float = 0.05

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if not self.tukey_schedule or not self.prune_schedule:
            raise ValueError("tukey_schedule and prune_schedule need at least one value")
        if min(self.tukey_schedule) <= 0 or min(self.prune_schedule) <= 0:
            raise ValueError("schedule values must be positive")
        if self.sigma_data <= 0 or self.sigma_shape <= 0 or self.sigma_limits <= 0:
            raise ValueError("sigma_data, sigma_shape and sigma_limits must be positive")
        if self.sigma_posture is not None and self.sigma_posture <= 0:
            raise ValueError(f"sigma_posture must be positive or None, got {self.sigma_posture}")
        if not self.sigma_clothing_m > 0 or not self.max_clothing_m > 0:
            raise ValueError(
                f"sigma_clothing_m and max_clothing_m must be positive, got {self.sigma_clothing_m}, "
                f"{self.max_clothing_m}"
            )

    # ---- the presets: every fit Kinemesh makes uses one of these (``dataclasses.replace`` to vary one) ----
    @classmethod
    def tracking(cls) -> FitOptions:
        """One depth frame of a take, from the predicted pose. ``sigma_rotation`` 0.1 rad: at ~120 frames/s a
        joint turns a few hundredths of a radian between frames, and a tight pull toward the prediction keeps
        the limbs this sensor does not see from being dragged by wrong matches."""
        return cls(max_iterations=5, tukey_schedule=(0.05, 0.035, 0.025), prune_schedule=(0.10, 0.07, 0.05),
                   sigma_rotation=0.1, visibility_iterations=2)  # fmt: skip

    @classmethod
    def reinit(cls) -> FitOptions:
        """Re-initializing a lost track on every sensor's latest frame: wide correspondences, no temporal prior."""
        return cls(max_iterations=12, tukey_schedule=(0.15, 0.1, 0.07, 0.05, 0.035, 0.025),
                   prune_schedule=(0.3, 0.2, 0.15, 0.1, 0.07, 0.05), sigma_rotation=None,
                   sigma_translation=None)  # fmt: skip

    @classmethod
    def take_start(cls) -> FitOptions:
        """Placing the initialized body at a take's start: narrower than the init's rough fit (the shape is
        known, and 0.3 m correspondences can fold arms onto the torso), a loose pull toward the posture tried."""
        return cls(max_iterations=10, tukey_schedule=(0.10, 0.07, 0.05, 0.035, 0.025),
                   prune_schedule=(0.15, 0.12, 0.10, 0.07, 0.05), sigma_rotation=0.5,
                   sigma_translation=None)  # fmt: skip

    @classmethod
    def catch_up(cls) -> FitOptions:
        """A live take start's catch-up pass: a few iterations with correspondences as wide as a take start's
        first ones, a loose pull toward the previous pass (the body moved since)."""
        return cls(max_iterations=5, tukey_schedule=(0.10, 0.07, 0.05, 0.035),
                   prune_schedule=(0.15, 0.10, 0.07, 0.05), sigma_rotation=0.5,
                   sigma_translation=None)  # fmt: skip

    @classmethod
    def init_rough(cls) -> FitOptions:
        """The static initialization's rough pose (a heading hypothesis): wide correspondences, pose only."""
        return cls(max_iterations=10, tukey_schedule=(0.15, 0.10, 0.07, 0.05, 0.035),
                   prune_schedule=(0.30, 0.20, 0.15, 0.10, 0.07), sigma_rotation=1.0,
                   sigma_translation=None)  # fmt: skip

    @classmethod
    def init_shape(cls) -> FitOptions:
        """The static initialization's shape + pose fit to every sensor and instant: two-sided (data→model
        too), the first ten betas, small shapes preferred."""
        return cls(max_iterations=10, tukey_schedule=(0.05, 0.035, 0.025), prune_schedule=(0.10, 0.07, 0.05),
                   fit_shape=True, n_shape=10, sigma_shape=SHAPE_PRIOR_SIGMA, sigma_rotation=None,
                   sigma_translation=None, two_sided=True)  # fmt: skip

    @classmethod
    def init_shape_one_sided(cls) -> FitOptions:
        """The plain model→data shape + pose fit: a second hypothesis (better on some bodies, folds arms on
        others)."""
        return cls(max_iterations=10, tukey_schedule=(0.05, 0.035, 0.025), prune_schedule=(0.10, 0.07, 0.05),
                   fit_shape=True, n_shape=10, sigma_rotation=None, sigma_translation=None)  # fmt: skip

    @classmethod
    def init_root_shape(cls) -> FitOptions:
        """The static initialization's coarse stage: root + shape only (the limbs held in the prescribed pose),
        wider correspondences."""
        return cls(max_iterations=10, tukey_schedule=(0.10, 0.07, 0.05, 0.035),
                   prune_schedule=(0.20, 0.15, 0.10, 0.07), fit_shape=True, n_shape=10,
                   sigma_shape=SHAPE_PRIOR_SIGMA, sigma_rotation=None, sigma_translation=None,
                   two_sided=True)  # fmt: skip

    @classmethod
    def init_arms(cls) -> FitOptions:
        """The static initialization's cheap fit of one arm hypothesis (pose only, one instant): narrower
        than the rough fit, whose 0.3 m correspondences would pull every hypothesis into the same posture,
        and two-sided, so that the measured arm points the hypothesis leaves unexplained pull it over."""
        return cls(max_iterations=6, tukey_schedule=(0.08, 0.05, 0.035), prune_schedule=(0.15, 0.10, 0.07),
                   sigma_rotation=None, sigma_translation=None, two_sided=True)  # fmt: skip

    def tukey_c(self, it: int) -> float:
        return self.tukey_schedule[min(it, len(self.tukey_schedule) - 1)]

    def prune(self, it: int) -> float:
        return self.prune_schedule[min(it, len(self.prune_schedule) - 1)]
