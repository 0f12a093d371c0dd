"""The centre of mass over a take and the jump detected from its flight."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.biomechanics import (
    GRAVITY_M_S2,
    CentreOfMass,
    body_segment_parameters,
    centre_of_mass,
    detect_jump,
)
from kinemesh_core.body_model import Y_UP_TO_Z_UP_ROTVEC, load_default, rest_joints


def test_the_com_follows_a_translated_body() -> None:
    model = load_default()
    bsip = body_segment_parameters(model, None)
    T = 5
    poses = np.zeros((T, model.n_joints, 3))
    poses[:, 0] = Y_UP_TO_Z_UP_ROTVEC
    transl = np.stack([np.linspace(0, 0.4, T), np.zeros(T), np.linspace(0, 0.2, T)], axis=1)
    t = np.arange(T) / 10.0
    com = centre_of_mass(model, None, poses, transl, t, bsip, chunk=2)
    np.testing.assert_allclose(com.position_m - com.position_m[0], transl - transl[0], atol=1e-9)
    np.testing.assert_allclose(com.velocity_m_s, np.tile([1.0, 0.0, 0.5], (T, 1)), atol=1e-9)
    # At rest the y-up model's CoM, turned about the pelvis into the z-up world.
    c = bsip.com_m() - rest_joints(model, None)[0]
    np.testing.assert_allclose(com.position_m[0] - rest_joints(model, None)[0], [c[0], -c[2], c[1]], atol=1e-9)
    assert np.all(com.feet_lowest_m < com.position_m[:, 2] - 0.5)


def _ballistic(h: float, rate: float = 60.0) -> CentreOfMass:
    """Stand, crouch, fly (a CoM rise of h), land: the feet leave the floor at take-off."""
    v0 = np.sqrt(2 * GRAVITY_M_S2 * h)
    tf = 2 * v0 / GRAVITY_M_S2
    t = np.arange(0, 1.0 + tf + 1.0, 1 / rate)
    z = np.full_like(t, 1.0)
    feet = np.zeros_like(t)
    fly = (t >= 1.0) & (t <= 1.0 + tf)
    u = t[fly] - 1.0
    z[fly] = 1.0 + v0 * u - 0.5 * GRAVITY_M_S2 * u * u
    feet[fly] = z[fly] - 1.0
    pre = (t > 0.7) & (t < 1.0)
    z[pre] = 1.0 - 0.2 * np.sin(np.pi * (t[pre] - 0.7) / 0.3)  # the countermovement
    pos = np.zeros((len(t), 3))
    pos[:, 2] = z
    return CentreOfMass(t, pos, np.gradient(pos, t, axis=0), feet)


@pytest.mark.parametrize("h", [0.1, 0.3])
def test_the_jump_height_of_a_ballistic_flight(h: float) -> None:
    com = _ballistic(h)
    jump = detect_jump(com, clearance_m=0.0)
    assert jump is not None
    assert jump.height_m == pytest.approx(h, abs=0.003)
    assert jump.takeoff_s == pytest.approx(1.0, abs=1 / 60) and jump.landing_s > jump.apex_s > jump.takeoff_s
    # With a clearance the take-off is later and the rise counted from there smaller.
    later = detect_jump(com, clearance_m=0.02)
    assert later is not None and h - 0.025 < later.height_m < h


def test_no_jump_without_a_flight() -> None:
    com = _ballistic(0.2)
    grounded = CentreOfMass(com.times_s, com.position_m, com.velocity_m_s, np.zeros_like(com.times_s))
    assert detect_jump(grounded) is None
