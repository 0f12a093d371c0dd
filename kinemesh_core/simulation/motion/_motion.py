"""The :class:`Motion` type and the grounding of a drive: the root translation is computed, not scripted.

With the pose fixed, the lowest foot vertex of the shaped model is put on the floor (``z = 0``) and a weighted
ankle midpoint at the motion's floor ``position`` (so feet do not skate). In flight phases the root height
follows a ballistic parabola with ``g = 9.81 m/s²`` between the take-off and landing heights.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.body_model import BodyModel
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.transforms import matrix_to_rotvec
from kinemesh_core.typed import Array

from ._rig import ArmPosture, Drive, DriveFn, Rig, rig_for

#: Standard gravity used for flight phases.
GRAVITY_M_S2 = 9.81


#: Default floor position of a motion: the centre of the default marker grid.
DEFAULT_POSITION: tuple[float, float] = (float(MarkerGrid().centre_world[0]), float(MarkerGrid().centre_world[1]))


@dataclass(frozen=True, eq=False)
class Motion:
    """A motion that can be sampled at any time in ``[0, duration_s]`` (clamped outside).

    Attributes
    ----------
    name : library name (or ``"concatenation"``/``"blend"``/``"bvh"``).
    params : the parameters it was made with (defaults filled in).
    duration_s : length in seconds.
    posture : the subject's neutral arm posture the motion starts from and returns to (None: the model's
        rest arms).
    """

    name: str
    params: Mapping[str, Any]
    duration_s: float
    _drive: DriveFn | None = field(default=None, repr=False)
    _sampler: Callable[[BodyModel, Array, Array], tuple[Array, Array]] | None = field(default=None, repr=False)
    posture: ArmPosture | None = None

    def sample(self, model: BodyModel, betas: ArrayLike | None, t_s: ArrayLike) -> tuple[Array, Array]:
        """Poses and root translations at times ``t_s``.

        Parameters
        ----------
        model : BodyModel with SMPL joint names.
        betas : (B,) the subject's shape (grounding uses the shaped feet).
        t_s : (T,) seconds from the motion's start.

        Returns
        -------
        poses : (T, J, 3) local rotation vectors, ``poses[:, 0]`` the root's world orientation.
        transl : (T, 3) root translation, metres (world, z up).
        """
        t = np.asarray(t_s, dtype=np.float64)
        if t.ndim != 1 or not np.all(np.isfinite(t)):
            raise ValueError(f"t_s must be a finite (T,) array of seconds, got shape {t.shape}")
        t = np.clip(t, 0.0, self.duration_s)
        rig = rig_for(model, betas, self.posture)
        if self._sampler is not None:
            return self._sampler(model, rig.betas, t)
        if self._drive is None:  # pragma: no cover - constructed only by this module
            raise ValueError(f"motion {self.name!r} has nothing to sample")
        pos = self.params.get("position", DEFAULT_POSITION)
        return ground_drive(rig, self._drive, t, (float(pos[0]), float(pos[1])))


def pose_and_ground(rig: Rig, d: Drive, position: tuple[float, float]) -> tuple[Array, Array]:
    poses = d.local.copy()
    poses[:, 0] = matrix_to_rotvec(rig.root_matrix(d.heading, d.root_c))
    zmin, ank_l, ank_r = rig.ground(poses)
    # Fore-aft: the weighted (stance) ankle stays put; sideways: the ankle midpoint (no lateral sway
    # of a whole hip width when the support switches feet).
    w = d.anchor_left[:, None]
    mid = 0.5 * (ank_l + ank_r)
    fwd = np.stack([np.cos(d.heading), np.sin(d.heading), np.zeros_like(d.heading)], axis=-1)
    dev = w * ank_l + (1.0 - w) * ank_r - mid
    anchor = mid + fwd * np.einsum("tc,tc->t", dev, fwd)[:, None]
    transl = np.zeros((poses.shape[0], 3))
    transl[:, 0] = position[0] - anchor[:, 0]
    transl[:, 1] = position[1] - anchor[:, 1]
    transl[:, 2] = -zmin
    return poses, transl


def ground_drive(rig: Rig, drive: DriveFn, t: Array, position: tuple[float, float]) -> tuple[Array, Array]:
    d = drive(rig, t)
    poses, transl = pose_and_ground(rig, d, position)
    flights = [f for f in d.flights if np.any((t > f[0]) & (t < f[1]))]
    if not flights:
        return poses, transl
    # Heights at take-off and landing with the pose exactly at those instants (one batched call).
    t_ev = np.array([x for f in flights for x in f])
    _, tr_ev = pose_and_ground(rig, drive(rig, t_ev), position)
    for i, (t0, t1) in enumerate(flights):
        inside = (t > t0) & (t < t1)
        z0, z1 = tr_ev[2 * i, 2], tr_ev[2 * i + 1, 2]
        T_f = t1 - t0
        v0 = (z1 - z0) / T_f + 0.5 * GRAVITY_M_S2 * T_f
        tau = t[inside] - t0
        transl[inside, 2] = z0 + v0 * tau - 0.5 * GRAVITY_M_S2 * tau * tau
    return poses, transl
