"""The named motions (:data:`MOTIONS`): squats, jumps, forward bends, running, kicks, throws, jumping jacks, turns.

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
    )
}
