"""The named motions (:data:`MOTIONS`): squats, jumps, forward bends, running, kicks, throws, jumping jacks, turns,
lunges and tennis serves.

Each is a drive function of its parameters that poses the rig over time (:class:`PoseBuilder`); hops put
stance and flight phases in sequence, the leg extension velocity at take-off/landing solved on the shaped model
so that the vertical velocity is continuous with the ballistic flight.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kinemesh_core.typed import Array

from ._curves import hermite, sin2_bump, smootherstep, window
from ._motion import DEFAULT_POSITION, GRAVITY_M_S2, Motion, pose_and_ground
from ._rig import DEG, ArmPosture, Drive, DriveFn, PoseBuilder, Rig


def _event_slopes(
    rig: Rig,
    pose_fn: Callable[[Array, Array], Drive],
    flights: Sequence[tuple[float, float]],
    s_event: float,
) -> list[tuple[float, float]]:
    """Squat-depth rates ds/dt at each flight's take-off (< 0, extending) and landing (> 0, flexing) that
    make the grounded vertical velocity equal the ballistic one, solved on the shaped model by central
    differences of the grounded root height in s (other drivers at the event time)."""
    eps = 1e-4
    t_ev = np.array([x for f in flights for x in f])
    n = t_ev.shape[0]
    tt = np.concatenate([t_ev, t_ev, t_ev])
    ss = np.concatenate([np.full(n, s_event), np.full(n, s_event + eps), np.full(n, s_event - eps)])
    _, tr = pose_and_ground(rig, pose_fn(tt, ss), (0.0, 0.0))
    z = tr[:n, 2]
    dz = (tr[n : 2 * n, 2] - tr[2 * n :, 2]) / (2 * eps)
    if np.any(dz >= -1e-3):
        raise ValueError("squat depth does not lower the body at the take-off depth; cannot jump")
    out = []
    for i, (t0, t1) in enumerate(flights):
        T_f = t1 - t0
        v0 = (z[2 * i + 1] - z[2 * i]) / T_f + 0.5 * GRAVITY_M_S2 * T_f
        v1 = v0 - GRAVITY_M_S2 * T_f
        out.append((float(v0 / dz[2 * i]), float(v1 / dz[2 * i + 1])))
    return out


def _flight_knots(
    flights: Sequence[tuple[float, float]], slopes: Sequence[tuple[float, float]], s_event: float, s_air: float
) -> list[tuple[float, float, float]]:
    """Knots for take-off, in-air extension to ``s_air`` and landing. The extension lasts 2·Δs/|ṡ| so the
    cubic stays monotone (no knee hyperextension), at most 30 % of the flight."""
    out: list[tuple[float, float, float]] = []
    ds = s_event - s_air
    for (t0, t1), (m0, m1) in zip(flights, slopes, strict=True):
        d_up = min(2.0 * ds / abs(m0), 0.3 * (t1 - t0))
        d_dn = min(2.0 * ds / abs(m1), 0.3 * (t1 - t0))
        out += [(t0, s_event, m0), (t0 + d_up, s_air, 0.0), (t1 - d_dn, s_air, 0.0), (t1, s_event, m1)]
    return out


def _spline(knots: list[tuple[float, float, float]], t: Array) -> Array:
    k = sorted(knots, key=lambda x: x[0])
    return hermite([x[0] for x in k], [x[1] for x in k], [x[2] for x in k], t)


def _rad(deg: float) -> float:
    return float(deg) * DEG


def _heading(p: Mapping[str, Any], t: Array) -> Array:
    return np.full(t.shape[0], _rad(p["heading_deg"]))


def _static(p: Mapping[str, Any], arms: str) -> DriveFn:
    def drive(rig: Rig, t: Array) -> Drive:
        pose = PoseBuilder(rig, t)
        if arms == "t":
            for side in ("left", "right"):
                pose.set_arm(side, abduction=np.full(t.shape[0], np.pi / 2))
        elif p.get("arm_abduction_deg") is not None:
            for side in ("left", "right"):
                pose.set_arm(side, abduction=np.full(t.shape[0], _rad(p["arm_abduction_deg"])))
        return pose.drive(_heading(p, t))

    return drive


def _reps_period(p: Mapping[str, Any], margin: float) -> tuple[float, float]:
    reps = int(p["repetitions"])
    active = float(p["duration_s"]) - 2 * margin
    if reps < 1 or active <= 0:
        raise ValueError(f"need repetitions >= 1 and duration_s > {2 * margin} s, got {reps}, {p['duration_s']}")
    return margin, active / reps


def _squat(p: Mapping[str, Any]) -> DriveFn:
    def drive(rig: Rig, t: Array) -> Drive:
        start, period = _reps_period(p, 0.3)
        u = np.mod(np.clip(t - start, 0.0, period * int(p["repetitions"]) - 1e-12), period) / period
        # Down in 45 % of a repetition, 10 % hold, up in 45 % (smootherstep each way: C²).
        s = float(p["depth"]) * np.where(u < 0.5, smootherstep(u / 0.45), smootherstep((1.0 - u) / 0.45))
        s = np.where((t < start) | (t > start + period * int(p["repetitions"])), 0.0, s)
        pose = PoseBuilder(rig, t)
        pose.squat_legs(s)
        frac = s / max(float(p["depth"]), 1e-9)
        for side in ("left", "right"):
            ab0 = rig.rest_abduction[side]
            # Arms come forward (sagittal raise) and in as the body lowers.
            pose.set_arm(side, abduction=ab0 * (1.0 - 0.8 * frac), flex=frac * _rad(p["arm_raise_deg"]))
        return pose.drive(_heading(p, t))

    return drive


def _forward_bend(p: Mapping[str, Any]) -> DriveFn:
    def drive(rig: Rig, t: Array) -> Drive:
        start, period = _reps_period(p, 0.3)
        n = int(p["repetitions"])
        u = np.mod(np.clip(t - start, 0.0, period * n - 1e-12), period) / period
        # Down in 40 % of a repetition, 20 % hold at the bottom, up in 40 %.
        s = np.where(u < 0.5, smootherstep(u / 0.4), smootherstep((1.0 - u) / 0.4))
        s = np.where((t < start) | (t > start + period * n), 0.0, s)
        pose = PoseBuilder(rig, t)
        # Legs straight and vertical: the pelvis tips forward over the hips (hip flexion = pelvis lean), the
        # spine rounds on top of it, the head follows.
        lean = _rad(p["pelvis_deg"]) * s
        pose.pitch = pose.pitch + lean
        z = pose.zeros()
        for side in ("left", "right"):
            pose.set_leg(side, lean, z, z)
        pose.set_spine(_rad(p["spine_deg"]) * s)
        pose.set_head(_rad(p["head_deg"]) * s)
        return pose.drive(_heading(p, t))

    return drive


def _cmj(p: Mapping[str, Any]) -> DriveFn:
    jump_h = float(p["jump_height_m"])
    if not 0.02 <= jump_h <= 0.8:
        raise ValueError(f"countermovement_jump.jump_height_m must be in [0.02, 0.8], got {jump_h}")
    depth = float(p["depth"])
    T_f = 2.0 * np.sqrt(2.0 * GRAVITY_M_S2 * jump_h) / GRAVITY_M_S2
    reps = int(p["repetitions"])
    # One cycle: stand 0.3, countermovement 0.5, push-off 0.3, flight T_f, absorb 0.3, rise 0.7.
    cycle = 0.3 + 0.5 + 0.3 + T_f + 0.3 + 0.7
    if cycle * reps > float(p["duration_s"]) + 1e-9:
        raise ValueError(
            f"countermovement_jump needs duration_s >= {cycle * reps:.2f} s for {reps} jump(s) of "
            f"{jump_h} m, got {p['duration_s']}"
        )
    spare = (float(p["duration_s"]) - cycle * reps) / reps

    def arms(pose: PoseBuilder, t: Array, cycles: list[float]) -> None:
        # Arm swing: back during the countermovement, forward/up through push-off, down after landing.
        flex = np.zeros_like(t)
        for c0 in cycles:
            kt = [c0 + 0.3, c0 + 0.75, c0 + 1.15, c0 + 1.1 + T_f, c0 + 1.1 + T_f + 0.9]
            flex = flex + hermite(kt, [0.0, -50 * DEG, 130 * DEG, 40 * DEG, 0.0], [0, 0, 0, -2.0, 0], t)
        for side in ("left", "right"):
            ab0 = pose.rig.rest_abduction[side]
            near = 1.0 - np.exp(-((flex / (30 * DEG)) ** 2))  # smooth in flex (no kink at 0)
            pose.set_arm(side, abduction=ab0 * (1.0 - 0.7 * near), flex=flex, elbow=15 * DEG * near)

    def drive(rig: Rig, t: Array) -> Drive:
        cycles = [i * (cycle + spare) + 0.5 * spare for i in range(reps)]
        flights = [(c0 + 1.1, c0 + 1.1 + T_f) for c0 in cycles]
        s_event = 0.35

        def pose_fn(tt: Array, s: Array) -> Drive:
            pose = PoseBuilder(rig, tt)
            pose.squat_legs(s)
            arms(pose, tt, cycles)
            return pose.drive(_heading(p, tt), flights=flights)

        slopes = _event_slopes(rig, pose_fn, flights, s_event)
        knots: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0), (float(p["duration_s"]) + 1.0, 0.0, 0.0)]
        for c0, (m0, m1) in zip(cycles, slopes, strict=True):
            # Push-off from the bottom, cubic with a rest start: monotone when it lasts >= Δs/|ṡ|·... 2.5.
            push = float(np.clip(2.5 * (depth - s_event) / abs(m0), 0.12, 0.45))
            absorb = float(np.clip(2.5 * (0.9 * depth - s_event) / abs(m1), 0.12, 0.45))
            t_land = c0 + 1.1 + T_f
            knots += [(c0 + 0.3, 0.0, 0.0), (c0 + 1.1 - push, depth, 0.0)]
            knots += [(t_land + absorb, 0.9 * depth, 0.0), (t_land + absorb + 0.8, 0.0, 0.0)]
        knots += _flight_knots(flights, slopes, s_event, 0.03)
        return pose_fn(t, _spline(knots, t))

    return drive


def _running(p: Mapping[str, Any]) -> DriveFn:
    f = float(p["cadence_hz"]) / 2.0  # stride frequency (each leg)
    lift = _rad(p["knee_lift_deg"])

    def drive(rig: Rig, t: Array) -> Drive:
        env = window(t, 0.0, float(p["duration_s"]), 0.6)
        bl = env * sin2_bump(f * t)
        br = env * sin2_bump(f * t + 0.5)
        pose = PoseBuilder(rig, t)
        pose.pitch = 8 * DEG * env
        for side, b in (("left", bl), ("right", br)):
            hip = lift * b + pose.pitch  # flexion relative to the leaning pelvis (thigh global = pitch − hip)
            knee = (lift * 1.5 + 10 * DEG) * b
            ankle = 25 * DEG * b + (hip - knee - pose.pitch) * (1.0 - b)
            pose.set_leg(side, hip, knee, ankle)
        # Arms swing opposite to the legs: the left arm forward while the right knee lifts.
        swing = 35 * DEG * env * np.sin(2 * np.pi * f * t)
        for side, sg in (("left", -1.0), ("right", 1.0)):
            ab0 = rig.rest_abduction[side]
            pose.set_arm(side, abduction=ab0 * (1.0 - 0.6 * env), flex=sg * swing, elbow=env * 90 * DEG)
        pose.set_spine(-pose.pitch * 0.5, twist=-0.3 * swing)
        anchor = 0.5 * (1.0 + br - bl)
        return pose.drive(_heading(p, t), anchor_left=anchor)

    return drive


def _kick(p: Mapping[str, Any]) -> DriveFn:
    side = str(p["side"])
    if side not in ("left", "right"):
        raise ValueError(f"kick.side must be 'left' or 'right', got {side!r}")
    other = "left" if side == "right" else "right"
    speed = float(p["speed"])
    if not 0.3 <= speed <= 2.0:
        raise ValueError(f"kick.speed must be in [0.3, 2.0] (1 = a firm instep kick), got {speed}")
    height = _rad(p["height_deg"])

    def drive(rig: Rig, t: Array) -> Drive:
        start, period = _reps_period(p, 0.2)
        reps = int(p["repetitions"])
        hip = np.zeros_like(t)
        knee = np.zeros_like(t)
        for r in range(reps):
            c0 = start + r * period
            # Backswing 0.45 s, strike (scaled by speed), follow-through, return.
            tb = c0 + 0.3
            ts = tb + 0.45
            tc = ts + 0.16 / speed  # contact: leg nearly straight, fastest
            tf = tc + 0.12 / speed
            te = min(tf + 0.7, c0 + period - 0.05)
            hip = hip + hermite(
                [c0, ts, tc, tf, te],
                [0.0, -35 * DEG, 0.35 * height, height, 0.0],
                [0.0, 0.0, 14.0 * speed, 0.0, 0.0],
                t,
            )
            # Knee: loaded to 95° in the backswing, whips open fastest around 50° and is nearly straight
            # (10°) at contact; the cubic pieces stay monotone (no hyperextension).
            tm = ts + 0.1 / speed
            knee = knee + hermite(
                [c0, ts, tm, tc, tf, te],
                [0.0, 95 * DEG, 50 * DEG, 10 * DEG, 8 * DEG, 0.0],
                [0.0, 0.0, -14.0 * speed, 0.0, 0.0, 0.0],
                t,
            )
        active = smootherstep(hip / max(height, 1e-6))
        pose = PoseBuilder(rig, t)
        pose.set_leg(side, hip, knee, -20 * DEG * np.abs(knee) / (95 * DEG) + 30 * DEG * active)
        supp_knee = 12 * DEG * smootherstep(np.abs(knee) / (60 * DEG) + active)
        pose.set_leg(other, 0.5 * supp_knee, supp_knee, -0.5 * supp_knee)
        pose.set_spine(-15 * DEG * active)
        ab = rig.rest_abduction
        balance = smootherstep(np.abs(knee) / (60 * DEG) + active)
        pose.set_arm(other, abduction=ab[other] + (70 * DEG - ab[other]) * balance)
        anchor = np.full_like(t, 1.0 if side == "right" else 0.0)
        return pose.drive(_heading(p, t), anchor_left=anchor)

    return drive


def _throw(p: Mapping[str, Any]) -> DriveFn:
    side = str(p["side"])
    if side not in ("left", "right"):
        raise ValueError(f"throw.side must be 'left' or 'right', got {side!r}")
    other = "left" if side == "right" else "right"
    speed = float(p["speed"])
    if not 0.3 <= speed <= 2.0:
        raise ValueError(f"throw.speed must be in [0.3, 2.0] (1 = a firm overarm throw), got {speed}")
    sg = 1.0 if side == "left" else -1.0  # twist towards the throwing side is +sg about up

    def drive(rig: Rig, t: Array) -> Drive:
        start, period = _reps_period(p, 0.2)
        reps = int(p["repetitions"])
        ab0 = rig.rest_abduction[side]
        abd = np.full_like(t, ab0)
        twist = np.zeros_like(t)
        plane = np.zeros_like(t)
        elbow = np.zeros_like(t)
        trunk = np.zeros_like(t)
        for r in range(reps):
            c0 = start + r * period
            tc = c0 + 0.8  # cocked
            tr = tc + 0.14 / speed  # release
            tf = tr + 0.25 / speed  # follow-through
            te = min(tf + 0.9, c0 + period - 0.05)
            kt = [c0, tc, tr, tf, te]
            abd = abd + hermite(kt, [0.0, 95 * DEG - ab0, 100 * DEG - ab0, 40 * DEG - ab0, 0.0], [0, 0, 0, 0, 0], t)
            twist = twist + hermite(kt, [0.0, 100 * DEG, 0.0, -40 * DEG, 0.0], [0.0, 0.0, -18.0 * speed, 0.0, 0.0], t)
            plane = plane + hermite(kt, [0.0, -20 * DEG, 40 * DEG, 80 * DEG, 0.0], [0.0, 0.0, 5.0 * speed, 0, 0], t)
            elbow = elbow + hermite(kt, [0.0, 95 * DEG, 25 * DEG, 30 * DEG, 0.0], [0.0, 0.0, -6.0 * speed, 0, 0], t)
            trunk = trunk + hermite(kt, [0.0, -45 * DEG, 10 * DEG, 35 * DEG, 0.0], [0.0, 0.0, 4.0 * speed, 0, 0], t)
        pose = PoseBuilder(rig, t)
        pose.set_arm(side, abduction=abd, plane=plane, twist=twist, elbow=elbow)
        # trunk > 0 rotates the chest towards the target (the throwing shoulder comes forward).
        pose.set_spine(0.3 * np.clip(trunk, 0, None), twist=-sg * trunk)
        pose.set_head(pose.zeros(), twist=sg * 0.8 * trunk)
        ab_o = rig.rest_abduction[other]
        lead = smootherstep(-trunk / (45 * DEG))
        pose.set_arm(other, abduction=ab_o + (80 * DEG - ab_o) * lead, plane=lead * np.pi / 2)
        return pose.drive(_heading(p, t))

    return drive


def _jacks(p: Mapping[str, Any]) -> DriveFn:
    rate = float(p["rate_hz"])
    hop = float(p["hop_height_m"])
    if not 0.01 <= hop <= 0.2:
        raise ValueError(f"jumping_jacks.hop_height_m must be in [0.01, 0.2], got {hop}")
    T_f = 2.0 * np.sqrt(2.0 * GRAVITY_M_S2 * hop) / GRAVITY_M_S2
    half = 0.5 / rate
    if half < T_f + 0.2:
        raise ValueError(f"jumping_jacks.rate_hz {rate} is too fast for hops of {hop} m (max {0.5 / (T_f + 0.2):.2f})")
    legs_deg = float(p["leg_abduction_deg"])

    def drive(rig: Rig, t: Array) -> Drive:
        D = float(p["duration_s"])
        n_half = int(np.floor((D - 1.0) / half))
        if n_half < 2:
            raise ValueError(f"jumping_jacks needs duration_s >= {1.0 + 2 * half:.2f} s, got {D}")
        n_half -= n_half % 2  # end with the feet together
        t_first = 0.5 + 0.5 * (D - 1.0 - n_half * half)
        # Each half cycle: stance (knees dip) then a hop in which legs/arms switch between closed and open.
        flights = [
            (t_first + i * half + (half - T_f) * 0.5, t_first + i * half + (half + T_f) * 0.5) for i in range(n_half)
        ]

        def pose_fn(tt: Array, s: Array) -> Drive:
            op = np.zeros_like(tt)  # legs open/close in the air
            arm = np.zeros_like(tt)  # arms take longer, centred on the hop
            for i, (a, b) in enumerate(flights):
                sg = 1.0 if i % 2 == 0 else -1.0
                op = op + sg * smootherstep((tt - a) / (b - a))
                w = 0.4 * half
                arm = arm + sg * smootherstep((tt - 0.5 * (a + b) + w) / (2 * w))
            pose = PoseBuilder(rig, tt)
            pose.squat_legs(s, abduction=op * _rad(legs_deg))
            for side in ("left", "right"):
                ab0 = rig.rest_abduction[side]
                pose.set_arm(side, abduction=ab0 + arm * (_rad(p["arm_abduction_deg"]) - ab0), elbow=arm * 10 * DEG)
            return pose.drive(_heading(p, tt), flights=flights)

        knots: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0), (t_first - 0.3, 0.0, 0.0)]
        for i in range(len(flights) - 1):
            mid = 0.5 * (flights[i][1] + flights[i + 1][0])
            knots.append((mid, 0.28, 0.0))
        knots += [(flights[-1][1] + 0.3, 0.0, 0.0), (D + 1.0, 0.0, 0.0)]
        slopes = _event_slopes(rig, pose_fn, flights, 0.15)
        knots += _flight_knots(flights, slopes, 0.15, 0.02)
        return pose_fn(t, _spline(knots, t))

    return drive


def _turn(p: Mapping[str, Any]) -> DriveFn:
    total = _rad(p["turn_deg"])

    def drive(rig: Rig, t: Array) -> Drive:
        D = float(p["duration_s"])
        u = smootherstep((t - 0.3) / max(D - 0.6, 1e-6))
        heading = _rad(p["heading_deg"]) + total * u
        # Small stepping rhythm while turning: alternate knee bends, as a person shuffles round.
        env = window(t, 0.3, D - 0.3, 0.4)
        f = float(p["step_rate_hz"]) / 2.0
        bl = env * sin2_bump(f * t)
        br = env * sin2_bump(f * t + 0.5)
        pose = PoseBuilder(rig, t)
        for side, b in (("left", bl), ("right", br)):
            hip = 25 * DEG * b
            knee = 45 * DEG * b
            pose.set_leg(side, hip, knee, hip - knee)
        pose.set_head(pose.zeros(), twist=0.15 * np.sign(total) * env)
        return pose.drive(heading, anchor_left=0.5 * (1.0 + br - bl))

    return drive


def _leg_ik(L1: float, L2: float, dx: Array, dz: Array) -> tuple[Array, Array]:
    """Planar two-link leg: thigh angle from the vertical (positive forward) and knee flexion (>= 0) that put
    the ankle at ``(dx, dz)`` from the hip (forward, up), the knee bending forwards. The reach is clamped to
    what the leg can do."""
    D = np.clip(np.hypot(dx, dz), abs(L1 - L2) + 1e-6, L1 + L2 - 1e-6)
    knee = np.pi - np.arccos(np.clip((L1 * L1 + L2 * L2 - D * D) / (2 * L1 * L2), -1.0, 1.0))
    alpha = np.arccos(np.clip((L1 * L1 + D * D - L2 * L2) / (2 * L1 * D), -1.0, 1.0))
    return np.arctan2(dx, -dz) + alpha, knee


def _phase_knots(name: str, duration: float, phases: Sequence[float], margin: float) -> Array:
    """Phase boundaries: ``margin`` s of standing at the start, the phases (nominal seconds) scaled to fill the
    duration less ``margin`` at each end."""
    ph = np.asarray(phases, dtype=np.float64)
    need = 2 * margin + 0.5 * ph.sum()
    if duration < need:
        raise ValueError(f"{name} needs duration_s >= {need:.2f} s, got {duration}")
    return np.asarray(margin + np.concatenate([[0.0], np.cumsum(ph * (duration - 2 * margin) / ph.sum())]))


def _feet(rig: Rig, d: Drive, front: str) -> tuple[Array, Array, Array]:
    """Lowest vertex height of the front and the rear foot (T,) and the front ankle's distance ahead of the rear
    ankle along the heading (T,), for the drive's pose (the root translation does not matter here)."""
    from kinemesh_core.body_model import global_transforms
    from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix

    rear = "left" if front == "right" else "right"
    poses = d.local.copy()
    poses[:, 0] = matrix_to_rotvec(rig.root_matrix(d.heading, d.root_c))
    G = global_transforms(rig.model.parents, rotvec_to_matrix(poses), rig.joints_rest)
    A = G[..., :3, :].copy()
    A[..., :3, 3] -= np.einsum("tkab,kb->tka", G[..., :3, :3], rig.joints_rest)
    Mv = np.matmul(rig.foot_weights, A.reshape(A.shape[0], -1, 12)).reshape(A.shape[0], -1, 3, 4)
    z = np.einsum("tvb,vb->tv", Mv[:, :, 2, :3], rig.foot_rest) + Mv[:, :, 2, 3]
    ix = rig.idx
    on_front = rig.foot_weights[:, [ix[f"{front}_ankle"], ix[f"{front}_foot"]]].sum(axis=1) > 0.5
    fwd = np.stack([np.cos(d.heading), np.sin(d.heading)], axis=-1)
    gap = np.einsum("tc,tc->t", G[:, ix[f"{front}_ankle"], :2, 3] - G[:, ix[f"{rear}_ankle"], :2, 3], fwd)
    return z[:, on_front].min(axis=1), z[:, ~on_front].min(axis=1), gap


def _lunge(p: Mapping[str, Any]) -> DriveFn:
    side = str(p["side"])
    if side not in ("left", "right"):
        raise ValueError(f"lunge.side must be 'left' or 'right', got {side!r}")
    other = "left" if side == "right" else "right"
    kappa = _rad(p["knee_deg"])
    if not 60 * DEG <= kappa <= 120 * DEG:
        raise ValueError(f"lunge.knee_deg must be in [60, 120], got {p['knee_deg']}")
    step = float(p["step_length"])
    if not 0.7 <= step <= 1.2:
        raise ValueError(f"lunge.step_length must be in [0.7, 1.2] leg lengths, got {step}")
    # Step forward, descend, hold, rise, step back (nominal seconds, scaled to the duration).
    knots = _phase_knots("lunge", float(p["duration_s"]), (0.5, 0.7, 0.3, 0.7, 0.5), 0.25)

    def drive(rig: Rig, t: Array) -> Drive:
        ix, J = rig.idx, rig.joints_rest

        def seg(a: str, b: str) -> float:
            return float(np.linalg.norm(J[ix[a]] - J[ix[b]]))

        L1f, L2f = seg(f"{side}_hip", f"{side}_knee"), seg(f"{side}_knee", f"{side}_ankle")
        L1b, L2b = seg(f"{other}_hip", f"{other}_knee"), seg(f"{other}_knee", f"{other}_ankle")
        k0, k1, k2, k3, k4, k5 = (float(k) for k in knots)
        # Sagittal geometry from the rear ankle (forward x, up z, ankle heights): the front ankle lands
        # ``step`` leg lengths ahead; the hip sits between the feet with both legs nearly straight, then lowers
        # (depth s) until the front shank is vertical and the front knee at ``knee_deg``; the rear heel rises.
        xf = step * 0.5 * (L1f + L2f + L1b + L2b)
        xh0 = 0.45 * xf
        zh0 = min(
            float(np.sqrt((0.97 * (L1b + L2b)) ** 2 - xh0**2)),
            float(np.sqrt((0.97 * (L1f + L2f)) ** 2 - (xf - xh0) ** 2)),
        )
        xh1 = xf - L1f * np.sin(kappa)
        zh1 = L2f + L1f * np.cos(kappa)

        def build(tt: Array, s: Array, q: Array, swing: Array, dx: Array, dz: Array) -> Drive:
            xh = xh0 + (xh1 - xh0) * s
            zh = zh0 + (zh1 - zh0) * s
            hip_f, knee_f = _leg_ik(L1f, L2f, xf + dx - xh, -zh)
            hip_b, knee_b = _leg_ik(L1b, L2b, -xh, 0.06 * s + dz - zh)
            # The rear foot: flat in the split stance, on its toes (ankle dorsiflexed 30°) at the bottom.
            ank_b = (hip_b - knee_b) * (1.0 - s) - 30 * DEG * s
            pose = PoseBuilder(rig, tt)
            pose.set_leg(side, q * hip_f + 20 * DEG * swing, q * knee_f + 45 * DEG * swing, q * (hip_f - knee_f))
            pose.set_leg(other, q * hip_b, q * knee_b, q * ank_b)
            pose.set_spine(8 * DEG * s)  # a slightly forward trunk at the bottom, the gaze level
            pose.set_head(-8 * DEG * s)
            # The rear foot carries the floor anchor: it never moves.
            return pose.drive(_heading(p, tt), anchor_left=np.full_like(tt, 1.0 if other == "left" else 0.0))

        q = smootherstep((t - k0) / (k1 - k0)) - smootherstep((t - k4) / (k5 - k4))
        s = smootherstep((t - k1) / (k2 - k1)) - smootherstep((t - k3) / (k4 - k3))
        # The planar geometry ignores the model's hip width and rest leg angles: correct, on the model itself
        # (fixed-point steps, both feet planted), the rear ankle's height so that both feet touch the floor and
        # the front ankle's reach so that the front foot stays where it landed (the last sample: s = 0).
        ss = np.concatenate([s, [0.0]])
        one, zero = np.ones_like(ss), np.zeros_like(ss)
        dx, dz = zero.copy(), zero.copy()
        for _ in range(3):
            low_f, low_b, gap = _feet(rig, build(ss, ss, one, zero, dx, dz), side)
            dz = dz + (low_f - low_b)
            dx = dx - (gap - gap[-1])
        # Stepping out and back the angles blend from standing to the split stance, the front foot swinging
        # clear of the floor (hip and knee lift, zero at both ends of the step).
        swing = np.sin(np.pi * q) * ((t < k1) | (t > k4))
        return build(t, s, q, swing, q * dx[:-1], q * dz[:-1])

    return drive


def _serve(p: Mapping[str, Any]) -> DriveFn:
    side = str(p["side"])
    if side not in ("left", "right"):
        raise ValueError(f"tennis_serve.side must be 'left' or 'right', got {side!r}")
    other = "left" if side == "right" else "right"
    speed = float(p["speed"])
    if not 0.5 <= speed <= 1.5:
        raise ValueError(f"tennis_serve.speed must be in [0.5, 1.5] (1 = a firm first serve), got {speed}")
    sg = 1.0 if side == "left" else -1.0  # twist towards the hitting side is +sg about up
    D = float(p["duration_s"])
    # Ready, toss and backswing to the trophy position, cocking (maximal external rotation), acceleration to
    # contact, follow-through across the body, recovery (nominal seconds; the fast part scales with speed).
    t0 = 0.3
    tt = t0 + 0.9  # trophy
    tm = tt + 0.25 / speed  # maximal external rotation
    tc = tm + 0.1 / speed  # contact
    tf = tc + 0.3 / speed  # follow-through
    te = D - 0.3  # back to neutral
    if te < tf + 0.6:
        raise ValueError(f"tennis_serve needs duration_s >= {tf + 0.9:.2f} s at speed {speed}, got {D}")
    kt = [t0, tt, tm, tc, tf, te]

    def curve(values: Sequence[float], slopes: Sequence[float] | None = None) -> Callable[[Array], Array]:
        def f(t: Array) -> Array:
            return hermite(kt, [v * DEG for v in values], [0.0] * len(kt) if slopes is None else slopes, t)

        return f

    # The hitting arm (degrees): abduction from hanging (the arm above the head at contact), swing towards the
    # front, humeral rotation (external +: the racket drops behind the back), elbow flexion, forearm pronation.
    abd = curve([0.0, 95.0, 105.0, 150.0, 60.0, 0.0])
    plane = curve([0.0, -25.0, -15.0, 25.0, 85.0, 0.0])
    twist = curve([0.0, 60.0, 130.0, 10.0, -45.0, 0.0], [0.0, 0.0, 0.0, -12.0 * speed, 0.0, 0.0])
    elbow = curve([0.0, 95.0, 100.0, 15.0, 40.0, 0.0], [0.0, 0.0, 0.0, -6.0 * speed, 0.0, 0.0])
    pron = curve([0.0, -10.0, -20.0, 30.0, 70.0, 0.0])
    # Trunk: turned away (sideways to the net) and arched at the trophy, rotating through to face the target,
    # a side bend away from the hitting arm at contact; the knees load at the trophy and drive up to contact.
    trunk = curve([0.0, -50.0, -30.0, 20.0, 40.0, 0.0], [0.0, 0.0, 0.0, 4.0 * speed, 0.0, 0.0])
    arch = curve([0.0, -15.0, -18.0, 5.0, 20.0, 0.0])
    bend = curve([0.0, 5.0, 0.0, -20.0, -10.0, 0.0])

    def legs(t: Array) -> Array:  # squat depth (0.3 = knees ~36°)
        return hermite(kt, [0.0, 0.3, 0.18, 0.0, 0.1, 0.0], [0.0] * len(kt), t)

    # The tossing arm: up towards the ball at the trophy, then tucked in front of the chest.
    toss_abd = curve([0.0, 160.0, 150.0, 70.0, 40.0, 0.0])
    toss_plane = curve([0.0, 60.0, 70.0, 90.0, 90.0, 0.0])
    toss_elbow = curve([0.0, 5.0, 10.0, 80.0, 60.0, 0.0])

    def drive(rig: Rig, t: Array) -> Drive:
        pose = PoseBuilder(rig, t)
        pose.squat_legs(legs(t))
        ab0 = rig.rest_abduction[side]
        rest_w = 1.0 - np.clip(abd(t) / (95 * DEG), 0.0, 1.0)  # leave the neutral arm as the arm rises
        pose.set_arm(side, abduction=ab0 * rest_w + abd(t), plane=plane(t), twist=twist(t), elbow=elbow(t))
        ab_o = rig.rest_abduction[other]
        rest_o = 1.0 - np.clip(toss_abd(t) / (95 * DEG), 0.0, 1.0)
        pose.set_arm(other, abduction=ab_o * rest_o + toss_abd(t), plane=toss_plane(t), elbow=toss_elbow(t))
        # Pronation: the hand turns about the forearm's long axis at the wrist.
        wrist = f"{side}_wrist"
        if wrist in rig.idx:
            ix = rig.idx
            axis = rig.joints_rest[ix[f"{side}_wrist"]] - rig.joints_rest[ix[f"{side}_elbow"]]
            axis = axis / np.linalg.norm(axis)
            pose.local[:, ix[wrist]] = (-sg * pron(t))[:, None] * axis
        tr = trunk(t)
        # Knee flexion already adds a lean; the spine carries the arch (negative = extension) and the turn.
        pose.set_spine(arch(t), twist=-sg * tr, bend=-sg * bend(t))
        pose.set_head(pose.zeros(), twist=sg * 0.7 * tr)
        return pose.drive(_heading(p, t))

    return drive


_COMMON: dict[str, Any] = {"duration_s": 5.0, "heading_deg": 0.0, "position": DEFAULT_POSITION}


@dataclass(frozen=True)
class MotionFactory:
    """Builds a named motion from parameters (``defaults`` lists every accepted one)."""

    name: str
    description: str
    defaults: Mapping[str, Any]
    build: Callable[[Mapping[str, Any]], DriveFn] = field(repr=False)

    def __call__(self, params: Mapping[str, Any] | None = None, *, posture: ArmPosture | None = None) -> Motion:
        params = dict(params or {})
        unknown = sorted(set(params) - set(self.defaults))
        if unknown:
            raise ValueError(f"motion {self.name!r} has no parameter(s) {unknown}; valid: {sorted(self.defaults)}")
        full = {**self.defaults, **params}
        dur = full["duration_s"]
        if not isinstance(dur, int | float) or not np.isfinite(dur) or dur <= 0:
            raise ValueError(f"motion {self.name!r}: duration_s must be a positive number, got {dur!r}")
        pos = full["position"]
        try:
            pos_t = (float(pos[0]), float(pos[1]))
            if len(pos) != 2:
                raise TypeError
        except (TypeError, ValueError, IndexError):
            raise ValueError(f"motion {self.name!r}: position must be [x, y] metres, got {pos!r}") from None
        full["position"] = pos_t
        for k, v in full.items():
            if k not in ("position", "side", "arm_abduction_deg") and not isinstance(v, int | float):
                raise ValueError(f"motion {self.name!r}: parameter {k} must be a number, got {v!r}")
        if "repetitions" in full and (int(full["repetitions"]) != full["repetitions"] or full["repetitions"] < 1):
            raise ValueError(
                f"motion {self.name!r}: repetitions must be a positive integer, got {full['repetitions']!r}"
            )
        drive = self.build(full)
        return Motion(name=self.name, params=full, duration_s=float(dur), _drive=drive, posture=posture)


def _f(name: str, description: str, build: Callable[[Mapping[str, Any]], DriveFn], **defaults: Any) -> MotionFactory:
    return MotionFactory(name, description, {**_COMMON, **defaults}, build)


MOTIONS: dict[str, MotionFactory] = {
    f.name: f
    for f in (
        _f(
            "static_a_pose",
            "initialization pose: the model's rest arms (A-pose), standing",
            lambda p: _static(p, "a"),
            arm_abduction_deg=None,
        ),
        _f("t_pose", "arms horizontal, standing", lambda p: _static(p, "t")),
        _f("squat", "bodyweight squats, arms forward", _squat, repetitions=3, depth=0.8, arm_raise_deg=90.0),
        _f(
            "countermovement_jump",
            "counter-movement jump(s) with arm swing; ballistic flight",
            _cmj,
            duration_s=4.0,
            repetitions=1,
            jump_height_m=0.25,
            depth=0.6,
        ),
        _f(
            "forward_bend",
            "forward bend toward the toes: pelvis over straight legs, rounded spine",
            _forward_bend,
            duration_s=4.0,
            repetitions=2,
            pelvis_deg=55.0,
            spine_deg=40.0,
            head_deg=10.0,
        ),
        _f("running_in_place", "jogging on the spot with arm swing", _running, cadence_hz=2.8, knee_lift_deg=55.0),
        _f(
            "kick",
            "instep kick with backswing and follow-through",
            _kick,
            duration_s=3.0,
            repetitions=1,
            side="right",
            speed=1.0,
            height_deg=80.0,
        ),
        _f(
            "throw", "overarm throw with trunk rotation", _throw, duration_s=3.0, repetitions=1, side="right", speed=1.0
        ),
        _f(
            "jumping_jacks",
            "jumping jacks: hops opening legs and raising arms",
            _jacks,
            duration_s=6.0,
            rate_hz=0.9,
            hop_height_m=0.05,
            leg_abduction_deg=16.0,
            arm_abduction_deg=165.0,
        ),
        _f("turn_on_spot", "turning on the spot with small steps", _turn, turn_deg=360.0, step_rate_hz=2.0),
        _f(
            "lunge",
            "forward lunge: step out, front knee to ~90° over the ankle, rear heel up, push back to standing",
            _lunge,
            duration_s=3.0,
            side="right",
            knee_deg=90.0,
            step_length=1.0,
        ),
        _f(
            "tennis_serve",
            "tennis serve: toss and trophy position, racket arm external rotation then extension and pronation "
            "to contact above the head, trunk rotation, follow-through across the body",
            _serve,
            duration_s=3.0,
            side="right",
            speed=1.0,
        ),
    )
}
