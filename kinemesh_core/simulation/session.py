"""Whole-session simulation: a scenario in, a session folder out (the format a real rig writes, plus ``truth/``).

:func:`simulate_session` builds the rig (true ``T_world_camera`` per sensor from the layout, one physical unit
and one free-running clock per sensor), writes ``session.json``, then renders the captures in true-time order

* ``calibration`` — the empty floor with its markers (or the subject standing in view, if the scenario asks);
* ``init`` — the subject holding the static pose on the grid centre, facing +x;
* one capture per take — the take's motions (or its BVH file) played in sequence.

Every sensor frame is rendered at its TRUE time from ``S`` sub-exposure poses inside its exposure window
(motion blur), in worker processes (:class:`~kinemesh_core.simulation.render.RenderPool`), and stamped with the
sensor's local clock and frame counter (:mod:`~kinemesh_core.simulation.clocks`). Each recording also carries
the PTP-like clock-sync exchanges of its window (plus a few seconds before: a daemon syncs continuously, so the
first frames of a capture are already covered), so the reader fits the clock model exactly as for a real rig.
Colour frames are 1920x1080 JPEG like a real Kinect v2 (rendered at ``sensors.color.scale`` and upscaled);
``sensors.color.every`` > 1 leaves colour out of some frames (documented in ``docs/simulation.md``).

The true state of the world goes to ``truth/`` (:mod:`~kinemesh_core.simulation.truth`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.simulation.clocks import (
    MASTER_EPOCH_NS,
    FrameSchedule,
    SensorClock,
    frame_schedule,
    sample_clock,
    simulate_exchanges,
)
from kinemesh_core.simulation.scenario import ExplicitLayout, RingLayout, Scenario
from kinemesh_core.transforms import make_transform, rotvec_to_matrix

log = logging.getLogger(__name__)

__all__ = [
    "CapturePlan",
    "CaptureSummary",
    "Rig",
    "RigSensor",
    "SensorCoverage",
    "SimulationSummary",
    "build_rig",
    "look_at",
    "plan_captures",
    "rig_coverage",
    "simulate_session",
]

F64 = NDArray[np.float64]
ProgressFn = Callable[[str, int, int], None]

# Gap of true time between captures (the operator walks around, presses record...).
CAPTURE_GAP_S = 3.0
# Clock-sync exchanges written into a recording start this long before the capture (continuous sync).
SYNC_PREROLL_S = 5.0
SESSION_START_S = 6.0
# Frames rendered per batch (bounds memory: S x V x 3 floats per frame).
CHUNK_FRAMES = 48


# --------------------------------------------------------------------------------------------- the rig


def look_at(eye: F64, target: F64, roll_rad: float = 0.0) -> F64:
    """``T_world_camera`` of an OpenCV camera at ``eye`` looking at ``target`` with the world z axis up.

    Camera x = right, y = down, z = forward; ``roll_rad`` turns the camera about its optical axis.
    """
    e = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - e
    n = np.linalg.norm(f)
    if not n > 1e-9:
        raise ValueError(f"look_at: eye {e} and target {target} coincide")
    f /= n
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(f, up)
    if np.linalg.norm(right) < 1e-6:
        raise ValueError("look_at: the camera looks straight up or down; no defined right direction")
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    R = np.stack([right, down, f], axis=1)
    if roll_rad:
        R = R @ rotvec_to_matrix(np.array([0.0, 0.0, roll_rad]))
    return make_transform(R, e)


@dataclass(frozen=True, eq=False)
class RigSensor:
    """One simulated sensor: id, physical unit (:class:`SensorModel`), true pose, true clock."""

    sensor_id: str
    unit: Any  # kinemesh_core.simulation.sensor.SensorModel
    T_world_camera: F64
    clock: SensorClock


@dataclass(frozen=True, eq=False)
class Rig:
    sensors: tuple[RigSensor, ...]

    @property
    def sensor_ids(self) -> tuple[str, ...]:
        return tuple(s.sensor_id for s in self.sensors)


def _rng(scenario: Scenario, *tags: int) -> np.random.Generator:
    return np.random.default_rng([scenario.seed, *tags])


def ring_poses(layout: RingLayout, count: int, grid_centre: F64, rng: np.random.Generator) -> list[F64]:
    """True ``T_world_camera`` of ``count`` sensors on a ring (with the layout's uniform jitter)."""
    centre = np.array([*(layout.centre_m or (grid_centre[0], grid_centre[1])), 0.0])
    lift = np.array([0.0, 0.0, layout.look_at_height_m])
    target0 = np.array(layout.look_at_m) if layout.look_at_m is not None else centre + lift
    j = layout.jitter
    out = []
    for i in range(count):
        a = np.radians(layout.start_angle_deg + 360.0 * i / count + rng.uniform(-j.angle_deg, j.angle_deg))
        r0 = layout.radii_m[i] if layout.radii_m is not None else layout.radius_m
        r = r0 + rng.uniform(-j.radius_m, j.radius_m)
        h = layout.height_m + rng.uniform(-j.height_m, j.height_m)
        eye = centre + np.array([r * np.cos(a), r * np.sin(a), h])
        tgt = target0 + rng.uniform(-j.look_at_m, j.look_at_m, size=3)
        out.append(look_at(eye, tgt, np.radians(rng.uniform(-j.roll_deg, j.roll_deg))))
    return out


def build_rig(scenario: Scenario) -> Rig:
    """Sensor ids ``sensor-1..N``, units from ``make_sensor(model, seed)``, poses from the layout, clocks."""
    from kinemesh_core.simulation.sensor import make_sensor

    sc = scenario.sensors
    layout = sc.layout
    if isinstance(layout, ExplicitLayout):
        poses = [np.asarray(T, dtype=np.float64) for T in layout.matrices()]
    else:
        poses = ring_poses(layout, sc.count, scenario.marker_grid.centre_world, _rng(scenario, 1))
    crng = _rng(scenario, 2)
    sensors = []
    for i, T in enumerate(poses):
        sid = f"sensor-{i + 1}"
        unit = make_sensor(sc.model, seed=int(scenario.seed * 1000 + i), name=sid)
        r = scenario.render
        if r.motion_blur_samples is not None or r.exposure_ms is not None:
            noise = unit.noise
            noise = replace(
                noise,
                n_sub_exposures=r.motion_blur_samples or noise.n_sub_exposures,
                exposure_span_s=noise.exposure_span_s if r.exposure_ms is None else r.exposure_ms * 1e-3,
            )
            unit = replace(unit, noise=noise)
        sensors.append(RigSensor(sid, unit, T, sample_clock(sc.clock, crng)))
    return Rig(tuple(sensors))


@dataclass(frozen=True)
class SensorCoverage:
    """What one sensor sees of the floor markers (in image, in depth range, in front) and of the body."""

    sensor_id: str
    markers_in_view: int
    markers_total: int
    body_points_in_view: float


def _in_view(unit: Any, T_world_camera: F64, points_world: F64) -> NDArray[np.bool_]:
    cam = unit.depth
    T_cw = np.linalg.inv(T_world_camera)
    pc = points_world @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    ok = z > 0.05
    uv = np.full((len(pc), 2), -1.0)
    uv[ok] = cam.project(pc[ok])
    rng_m = np.linalg.norm(pc, axis=1)
    return (
        ok
        & (uv[:, 0] >= 0)
        & (uv[:, 0] <= cam.width - 1)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] <= cam.height - 1)
        & (z >= cam.min_depth_m)
        & (rng_m <= cam.max_depth_m)
    )


def rig_coverage(rig: Rig, marker_points_world: F64, body_points_world: F64) -> tuple[SensorCoverage, ...]:
    """Per sensor: floor markers inside the depth image and range, and the fraction of body points in view
    (projection only; occlusion by the body is not counted)."""
    out = []
    for s in rig.sensors:
        m = _in_view(s.unit, s.T_world_camera, marker_points_world)
        b = _in_view(s.unit, s.T_world_camera, body_points_world)
        out.append(SensorCoverage(s.sensor_id, int(m.sum()), len(marker_points_world), float(b.mean())))
    return tuple(out)


# --------------------------------------------------------------------------------------------- captures


@dataclass(frozen=True)
class CapturePlan:
    """One capture in true time: ``kind`` calibration | init | take; ``take`` index into scenario.takes."""

    name: str
    kind: str
    t_start_s: float
    t_end_s: float
    person_in_view: bool
    take: int | None = None

    @property
    def duration_s(self) -> float:
        return round(self.t_end_s - self.t_start_s, 9)


def plan_captures(scenario: Scenario) -> tuple[CapturePlan, ...]:
    """Calibration, init, then the takes, separated by :data:`CAPTURE_GAP_S` of true time."""
    t = SESSION_START_S
    plans = []
    cal = scenario.calibration
    plans.append(CapturePlan("calibration", "calibration", t, t + cal.duration_s, cal.person_in_view))
    t += cal.duration_s + CAPTURE_GAP_S
    plans.append(CapturePlan("init", "init", t, t + scenario.init.duration_s, True))
    t += scenario.init.duration_s + CAPTURE_GAP_S
    for i, take in enumerate(scenario.takes):
        plans.append(CapturePlan(take.name, "take", t, t + take.duration_s, True, take=i))
        t += take.duration_s + CAPTURE_GAP_S
    return tuple(plans)


# --------------------------------------------------------------------------------------------- summary


@dataclass(frozen=True)
class CaptureSummary:
    name: str
    kind: str
    duration_s: float
    frames: dict[str, int]
    dropped: dict[str, int]


@dataclass(frozen=True)
class SimulationSummary:
    """What :func:`simulate_session` wrote."""

    session_dir: Path
    scenario: str
    sensors: tuple[str, ...]
    captures: tuple[CaptureSummary, ...]
    frames_rendered: int
    wall_s: float
    render_s: float
    coverage: tuple[SensorCoverage, ...] = field(default_factory=tuple)

    @property
    def frames_per_second(self) -> float:
        return self.frames_rendered / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "session_dir": str(self.session_dir),
            "scenario": self.scenario,
            "sensors": list(self.sensors),
            "captures": [
                {"name": c.name, "kind": c.kind, "duration_s": c.duration_s, "frames": c.frames, "dropped": c.dropped}
                for c in self.captures
            ],
            "frames_rendered": self.frames_rendered,
            "wall_s": self.wall_s,
            "render_s": self.render_s,
            "frames_per_second": self.frames_per_second,
            "coverage": [
                {
                    "sensor_id": c.sensor_id,
                    "markers_in_view": c.markers_in_view,
                    "markers_total": c.markers_total,
                    "body_points_in_view": c.body_points_in_view,
                }
                for c in self.coverage
            ],
        }


# --------------------------------------------------------------------------------------------- the body


@dataclass(frozen=True, eq=False)
class SimBody:
    """The subject: body model, betas, clothing, arm posture, and the clothed model used for rendering.

    Clothing offsets are applied along the normals of the shaped rest mesh and skinned with the body
    (a garment that follows the skin): ``clothed`` is the model with ``v_template`` displaced accordingly, so the
    true clothed surface at any pose is ``forward(clothed, betas, pose)``. With ``surface_mesh == "subdivided"``
    ``clothed`` is also Loop-subdivided (another mesh density than the fitting model's); ``clothing_offsets`` and
    ``faces`` are those of the rendered mesh. Joints come from the bare ``model`` (the subdivided mesh keeps its
    skeleton). ``posture`` (None = the model's rest arms) is the neutral arm posture of every motion.
    """

    model: Any  # BodyModel
    clothed: Any  # BodyModel
    betas: F64
    clothing_offsets: F64
    grid_centre: F64
    posture: Any = None  # ArmPosture | None
    surface_mesh: str = "model"

    @property
    def faces(self) -> NDArray[np.int64]:
        """Triangles of the rendered (true) surface."""
        return np.asarray(self.clothed.faces, dtype=np.int64)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.model.joint_names)

    @property
    def model_id(self) -> str:
        return str(self.model.name)

    @classmethod
    def from_scenario(cls, scenario: Scenario, body_model: Any | None = None) -> SimBody:
        from kinemesh_core.body_model import load_model, synthetic_smpl_like

        sub = scenario.subject
        if body_model is not None:
            model = body_model
        elif sub.body_model == "default":
            from kinemesh_core.body_model import load_default

            model = load_default()
        elif sub.body_model == "synthetic":
            model = synthetic_smpl_like()
        else:
            p = Path(sub.body_model)
            if not p.is_absolute() and scenario.source is not None:
                p = scenario.source.parent / p
            model = load_model(p)
        betas = np.zeros(model.n_betas)
        if sub.betas is not None:
            b = np.asarray(sub.betas, dtype=np.float64)[: model.n_betas]
            betas[: b.size] = b
        elif sub.phenotype is not None:
            try:
                betas = np.asarray(model.betas_from_phenotype(dict(sub.phenotype)), dtype=np.float64)
            except ValueError as exc:
                raise ValueError(f"subject.phenotype: {exc}") from None
        offsets = clothing_offsets_for(model, betas, sub.clothing.as_dict())
        clothed = model
        if np.any(offsets != 0):
            from kinemesh_core.body_model import shaped_vertices, vertex_normals

            n_rest = vertex_normals(shaped_vertices(model, betas), model.faces)
            clothed = replace(model, v_template=model.v_template + offsets[:, None] * n_rest)
        if sub.mesh == "subdivided":
            from kinemesh_core.simulation.subject import subdivide_model

            clothed, S = subdivide_model(clothed)
            offsets = np.asarray(S @ offsets, dtype=np.float64)
        posture = None
        if sub.posture is not None:
            from kinemesh_core.simulation.subject import draw_arm_posture

            pc = sub.posture
            posture = draw_arm_posture(pc.shoulder_abduction_deg, pc.elbow_flexion_deg, _rng(scenario, 5))
        return cls(
            model,
            clothed,
            betas,
            offsets,
            np.asarray(scenario.marker_grid.centre_world),
            posture=posture,
            surface_mesh=sub.mesh,
        )

    def motion_params(self, spec_params: dict[str, Any]) -> dict[str, Any]:
        p = dict(spec_params)
        p.setdefault("position", [float(self.grid_centre[0]), float(self.grid_centre[1])])
        return p

    def static_motion(self, pose: str, duration_s: float) -> Any:
        from kinemesh_core.simulation.motion import make_motion
        from kinemesh_core.simulation.scenario import STATIC_POSES

        return make_motion(STATIC_POSES[pose], self.motion_params({"duration_s": duration_s}), posture=self.posture)

    def take_motion(self, scenario: Scenario, take_index: int) -> Any:
        from kinemesh_core.simulation.motion import concatenate, make_motion

        take = scenario.takes[take_index]
        if take.bvh is not None:
            return bvh_motion(take, self)
        motions = []
        used = 0.0
        for i, m in enumerate(take.motions):
            # The spec's duration, else one in its params, else (the last motion) the rest of the take.
            given = m.duration_s if m.duration_s is not None else m.params.get("duration_s")
            dur = float(given) if given is not None else max(take.duration_s - used, 0.5)
            params = self.motion_params({**dict(m.params), "duration_s": dur})
            try:
                motions.append(make_motion(m.name, params, posture=self.posture))
            except ValueError as exc:
                raise ValueError(f"captures.takes[{take_index}].motions[{i}]: {exc}") from None
            used += dur
        return motions[0] if len(motions) == 1 else concatenate(motions)

    def state(self, motion: Any, t_local_s: F64) -> tuple[F64, F64]:
        """Poses (T, J, 3) and translations (T, 3) at motion-local times."""
        poses, transl = motion.sample(self.model, self.betas, np.asarray(t_local_s, dtype=np.float64))
        return np.asarray(poses, dtype=np.float64), np.asarray(transl, dtype=np.float64)

    def surface(self, poses: F64, transl: F64) -> F64:
        """Clothed surface vertices (T, V, 3)."""
        from kinemesh_core.body_model import forward_batch

        return forward_batch(self.clothed, self.betas, poses, transl)[0]

    def joints(self, poses: F64, transl: F64) -> F64:
        """Joints (T, J, 3) of the bare model: the kinematic chain only (no skinning of vertices)."""
        from kinemesh_core.body_model import joints_batch

        if len(poses) == 0:
            return np.zeros((0, self.model.n_joints, 3))
        return joints_batch(self.model, self.betas, poses, transl)


def clothing_offsets_for(model: Any, betas: F64, clothing: dict[str, float]) -> F64:
    """Per-vertex clothing offsets (V,) metres for garment thicknesses ``clothing`` (subject module)."""
    if not any(v > 0 for v in clothing.values()):
        return np.zeros(model.n_vertices)
    from kinemesh_core.simulation.subject import ClothingSpec, clothing_offsets

    spec = ClothingSpec(
        shirt=clothing.get("shirt", 0.0),
        shorts=clothing.get("shorts", 0.0),
        trousers=clothing.get("trousers", 0.0),
        hair=clothing.get("hair", 0.0),
    )
    return np.asarray(clothing_offsets(model, betas, spec), dtype=np.float64)


def bvh_motion(take: Any, body: SimBody) -> Any:
    """The take's BVH file as a motion (bvh module)."""
    from kinemesh_core.simulation.bvh import BvhMotion

    spec = take.bvh
    bm = BvhMotion.from_file(
        spec.file,
        joint_map=spec.joint_map,
        start_s=spec.start_s,
        scale=spec.scale,
        position=(float(body.grid_centre[0]), float(body.grid_centre[1])),
    )
    return bm.motion()


# --------------------------------------------------------------------------------------------- rendering


class _Renderers:
    """The rig's renderers: a :class:`RenderPool` of worker processes, or in-process (``workers=0``)."""

    def __init__(self, rig: Rig, scenario: Scenario, faces: NDArray[np.int64], workers: int) -> None:
        from kinemesh_core.simulation.render import RendererSpec, RenderOptions, RenderPool, StaticScene

        scene = StaticScene.from_marker_grid(scenario.marker_grid)
        col = scenario.sensors.color
        opts = RenderOptions(color_scale=col.scale, jpeg_quality=col.jpeg_quality)
        self.specs = [RendererSpec(s.unit, s.T_world_camera, scene, opts) for s in rig.sensors]
        self.faces = faces
        self.pool: Any = None
        self.local: list[Any] = []
        if workers > 0:
            self.pool = RenderPool(self.specs, faces=faces, processes=workers)
        else:
            self.local = [sp.build() for sp in self.specs]

    def render(self, jobs: list[Any]) -> list[Any]:
        if self.pool is not None:
            return list(self.pool.render_many(jobs))
        from kinemesh_core.simulation.render import render_job

        return [render_job(self.local[j.renderer], j, self.faces) for j in jobs]

    def __enter__(self) -> _Renderers:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.pool is not None:
            self.pool.__exit__(*exc)


@dataclass(frozen=True)
class _CaptureResult:
    frames: dict[str, int]
    dropped: dict[str, int]
    render_s: float
    truth_entry: dict[str, Any]


def _frame_seed(scenario: Scenario, capture_index: int, sensor_index: int, frame_index: int) -> int:
    ss = np.random.SeedSequence([scenario.seed, 7, capture_index, sensor_index, frame_index])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def _render_capture(
    out: Path,
    scenario: Scenario,
    rig: Rig,
    body: SimBody,
    plan: CapturePlan,
    ci: int,
    renderers: _Renderers,
    progress: ProgressFn | None,
) -> _CaptureResult:
    from kinemesh_core.clock import ClockExchange
    from kinemesh_core.recording import Frame, RecordingWriter, recording_path
    from kinemesh_core.simulation.render import RenderJob

    if plan.kind == "take":
        assert plan.take is not None
        motion = body.take_motion(scenario, plan.take)
    elif plan.person_in_view:
        motion = body.static_motion(scenario.init.pose, plan.duration_s + 1.0)
    else:
        motion = None
    schedules = [
        frame_schedule(s.clock, plan.t_start_s, plan.t_end_s, _rng(scenario, 3, ci, i))
        for i, s in enumerate(rig.sensors)
    ]
    exchanges = [
        simulate_exchanges(
            s.clock, scenario.network, plan.t_start_s - SYNC_PREROLL_S, plan.t_end_s + 0.5, _rng(scenario, 4, ci, i)
        )
        for i, s in enumerate(rig.sensors)
    ]
    ex_next = [0] * len(rig.sensors)
    items = sorted((float(t), i, k) for i, sch in enumerate(schedules) for k, t in enumerate(sch.t_true_s))
    total = len(items)
    col = scenario.sensors.color
    writers = [
        RecordingWriter(recording_path(out, plan.name, s.sensor_id), sensor_id=s.sensor_id, capture=plan.name)
        for s in rig.sensors
    ]

    def flush_exchanges(i: int, upto_ns: int | None) -> None:
        ex = exchanges[i]
        while ex_next[i] < len(ex) and (upto_ns is None or int(ex.t2_sensor_ns[ex_next[i]]) <= upto_ns):
            k = ex_next[i]
            writers[i].write_clock_exchange(
                ClockExchange(
                    int(ex.t1_master_ns[k]), int(ex.t2_sensor_ns[k]), int(ex.t3_sensor_ns[k]), int(ex.t4_master_ns[k])
                )
            )
            ex_next[i] += 1

    def make_jobs(chunk: list[tuple[float, int, int]]) -> list[Any]:
        verts_per_item: list[Any] = [None] * len(chunk)
        if motion is not None:
            offs = [rig.sensors[i].unit.noise.sub_exposure_offsets_s() for _, i, _ in chunk]
            times = np.concatenate([t + o for (t, _, _), o in zip(chunk, offs, strict=True)])
            poses, transl = body.state(motion, times - plan.t_start_s)
            verts = body.surface(poses, transl).astype(np.float32)
            pos = 0
            for j, o in enumerate(offs):
                verts_per_item[j] = verts[pos : pos + len(o)]
                pos += len(o)
        jobs = []
        for j, (_, i, k) in enumerate(chunk):
            fidx = int(schedules[i].frame_index[k])
            jobs.append(
                RenderJob(
                    renderer=i,
                    body_vertices_world=verts_per_item[j],
                    seed=_frame_seed(scenario, ci, i, fidx),
                    with_color=col.enabled and fidx % col.every == 0,
                    keep_truth=False,
                )
            )
        return jobs

    def write(chunk: list[tuple[float, int, int]], rendered: list[Any]) -> None:
        for (_, i, k), fr in zip(chunk, rendered, strict=True):
            stamp = int(schedules[i].t_sensor_ns[k])
            flush_exchanges(i, stamp)
            writers[i].write_frame(
                Frame(
                    sensor_id=rig.sensors[i].sensor_id,
                    capture=plan.name,
                    frame_index=int(schedules[i].frame_index[k]),
                    t_sensor_ns=stamp,
                    depth_mm=fr.depth_mm,
                    ir=fr.ir,
                    color_jpeg=fr.color_jpeg,
                )
            )

    # Double buffering: while the workers render chunk n+1, this process writes chunk n (MCAP + lz4) and
    # poses the body for the chunk after; the workers never wait for the writer.
    chunks = [items[c0 : c0 + CHUNK_FRAMES] for c0 in range(0, total, CHUNK_FRAMES)]
    t_r = time.perf_counter()
    done = 0
    try:
        with ThreadPoolExecutor(max_workers=1) as ex:
            pending = ex.submit(renderers.render, make_jobs(chunks[0])) if chunks else None
            for n, chunk in enumerate(chunks):
                assert pending is not None
                rendered = pending.result()
                pending = ex.submit(renderers.render, make_jobs(chunks[n + 1])) if n + 1 < len(chunks) else None
                write(chunk, rendered)
                done += len(chunk)
                if progress is not None:
                    progress(plan.name, done, total)
        for i in range(len(rig.sensors)):
            flush_exchanges(i, None)
    finally:
        for w in writers:
            w.close()
    render_s = time.perf_counter() - t_r
    truth_entry = _write_capture_truth(out / "truth", scenario, rig, body, plan, motion, schedules)
    return _CaptureResult(
        frames={s.sensor_id: len(sch) for s, sch in zip(rig.sensors, schedules, strict=True)},
        dropped={s.sensor_id: sch.dropped for s, sch in zip(rig.sensors, schedules, strict=True)},
        render_s=render_s,
        truth_entry=truth_entry,
    )


def _regular_times(t0: float, t1: float, rate_hz: float) -> F64:
    n = int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1
    return t0 + np.arange(n) / rate_hz


def _write_capture_truth(
    root: Path,
    scenario: Scenario,
    rig: Rig,
    body: SimBody,
    plan: CapturePlan,
    motion: Any,
    schedules: list[FrameSchedule],
) -> dict[str, Any]:
    from kinemesh_core.simulation.truth import CaptureTruth, FrameTruth, MarkerTruth, write_capture_truth

    tr = scenario.truth
    J = body.model.n_joints
    V = body.clothed.n_vertices
    sensor_col = np.concatenate(
        [np.full(len(sch), s.sensor_id) for s, sch in zip(rig.sensors, schedules, strict=True)]
    ).astype(np.str_)
    f_t = np.concatenate([sch.t_true_s for sch in schedules])
    order = np.argsort(f_t, kind="stable")
    f_t = f_t[order]
    f_idx = np.concatenate([sch.frame_index for sch in schedules])[order]
    f_stamp = np.concatenate([sch.t_sensor_ns for sch in schedules])[order]
    sensor_col = sensor_col[order]
    epoch = MASTER_EPOCH_NS

    def master(t: F64) -> NDArray[np.int64]:
        return epoch + np.round(np.asarray(t) * 1e9).astype(np.int64)

    markers = None
    if motion is None:
        t_s = np.zeros(0)
        poses, transl, joints = np.zeros((0, J, 3)), np.zeros((0, 3)), np.zeros((0, J, 3))
        vt = np.zeros(0)
        verts = np.zeros((0, V, 3), dtype=np.float32)
        fp = np.full((len(f_t), J, 3), np.nan)
        ftr = np.full((len(f_t), 3), np.nan)
        fj = np.full((len(f_t), J, 3), np.nan)
        fv = None
    else:
        t_s = _regular_times(plan.t_start_s, plan.t_end_s, tr.rate_hz)
        poses, transl = body.state(motion, t_s - plan.t_start_s)
        joints = body.joints(poses, transl)
        vt = _regular_times(plan.t_start_s, plan.t_end_s, tr.vertex_rate_hz)
        vp, vtr = body.state(motion, vt - plan.t_start_s)
        verts = body.surface(vp, vtr).astype(np.float32)
        fp, ftr = body.state(motion, f_t - plan.t_start_s)
        fj = body.joints(fp, ftr)
        fv = body.surface(fp, ftr).astype(np.float32) if tr.frame_vertices else None
        markers = _marker_truth(scenario, body, motion, plan, master) if tr.markers else None
    ct = CaptureTruth(
        name=plan.name,
        kind=plan.kind,
        t_start_s=plan.t_start_s,
        t_end_s=plan.t_end_s,
        t_s=t_s,
        t_master_ns=master(t_s),
        poses=poses,
        transl=transl,
        joints=joints,
        vertex_t_s=vt,
        vertices=verts,
        frames=FrameTruth(
            sensor=sensor_col,
            frame_index=f_idx,
            t_s=f_t,
            t_master_ns=master(f_t),
            t_sensor_ns=f_stamp,
            poses=fp,
            transl=ftr,
            joints=fj,
            vertices=fv,
        ),
        markers=markers if isinstance(markers, MarkerTruth) else None,
        person_in_view=motion is not None,
    )
    fname = f"{plan.name}.npz"
    write_capture_truth(root, fname, ct)
    return {
        "kind": plan.kind,
        "file": fname,
        "t_start_s": plan.t_start_s,
        "t_end_s": plan.t_end_s,
        "t_start_master_ns": int(master(np.array([plan.t_start_s]))[0]),
        "person_in_view": motion is not None,
        "motion": None if motion is None else str(motion.name),
    }


def _marker_truth(
    scenario: Scenario, body: SimBody, motion: Any, plan: CapturePlan, master: Callable[[F64], NDArray[np.int64]]
) -> Any:
    """Virtual MHAD-like markers on the clothed surface at ``truth.marker_rate_hz`` (markers module)."""
    from kinemesh_core.simulation.markers import marker_positions, mhad_marker_set
    from kinemesh_core.simulation.truth import MarkerTruth

    t = _regular_times(plan.t_start_s, plan.t_end_s, scenario.truth.marker_rate_hz)
    poses, transl = body.state(motion, t - plan.t_start_s)
    mset = mhad_marker_set(body.clothed, body.betas)
    pos = marker_positions(body.clothed, body.betas, mset, poses, transl)
    return MarkerTruth(
        t_s=t,
        t_master_ns=master(t),
        positions=np.asarray(pos, dtype=np.float64),
        names=tuple(mset.names),
        extremity=np.asarray(mset.extremity, dtype=bool),
    )


# --------------------------------------------------------------------------------------------- simulate


def simulate_session(
    scenario: Scenario,
    out_dir: str | Path,
    *,
    progress: ProgressFn | None = None,
    workers: int = 2,
    body_model: Any | None = None,
) -> SimulationSummary:
    """Render a whole session of ``scenario`` into ``out_dir`` (created; must be empty or absent).

    Parameters
    ----------
    scenario : a validated :class:`~kinemesh_core.simulation.scenario.Scenario`.
    out_dir : the session folder to write.
    progress : called as ``progress(capture_name, frames_done, frames_total)`` after each batch.
    workers : render worker processes (0 = render in this process; tests and debugging).
    body_model : a :class:`~kinemesh_core.body_model.BodyModel` overriding ``subject.body_model``.

    Returns
    -------
    SimulationSummary with per-capture frame and drop counts, wall and render time.
    """
    from kinemesh_core.simulation.truth import SensorTruth, write_truth_header

    t_wall = time.perf_counter()
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"session folder {out} exists and is not empty; choose a new folder")
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")

    rig = build_rig(scenario)
    body = SimBody.from_scenario(scenario, body_model)
    plans = plan_captures(scenario)
    # Build and sample every take's motion once before rendering anything: parameter errors surface now.
    for i, take in enumerate(scenario.takes):
        try:
            m = body.take_motion(scenario, i)
            body.state(m, np.array([0.0, 0.5 * take.duration_s, take.duration_s]))
        except ValueError as exc:
            msg = str(exc)
            prefix = f"captures.takes[{i}]"
            raise ValueError(msg if msg.startswith(prefix) else f"{prefix} ({take.name}): {msg}") from None
    standing_motion = body.static_motion(scenario.init.pose, 1.0)
    standing = body.surface(*body.state(standing_motion, np.zeros(1)))[0]
    coverage = rig_coverage(rig, scenario.marker_grid.all_points_world(), standing)
    for c in coverage:
        log.info(
            "%s sees %d/%d floor markers and %.0f %% of the standing body",
            c.sensor_id,
            c.markers_in_view,
            c.markers_total,
            100 * c.body_points_in_view,
        )
    out.mkdir(parents=True, exist_ok=True)
    _write_manifest(out, scenario, rig, plans)

    summaries: list[CaptureSummary] = []
    truth_captures: dict[str, dict[str, Any]] = {}
    frames_rendered = 0
    render_s = 0.0
    with _Renderers(rig, scenario, body.faces, workers) as renderers:
        for ci, plan in enumerate(plans):
            res = _render_capture(out, scenario, rig, body, plan, ci, renderers, progress)
            summaries.append(CaptureSummary(plan.name, plan.kind, plan.duration_s, res.frames, res.dropped))
            truth_captures[plan.name] = res.truth_entry
            frames_rendered += sum(res.frames.values())
            render_s += res.render_s
    write_truth_header(
        out / "truth",
        scenario=scenario.name,
        seed=scenario.seed,
        master_epoch_ns=MASTER_EPOCH_NS,
        body_model_id=body.model_id,
        betas=body.betas,
        clothing=scenario.subject.clothing.as_dict(),
        clothing_offsets=body.clothing_offsets,
        faces=body.faces,
        joint_names=body.joint_names,
        surface_mesh=body.surface_mesh,
        model_vertices=int(body.model.n_vertices),
        posture=None if body.posture is None else body.posture.to_dict(),
        sensors={
            s.sensor_id: SensorTruth(s.sensor_id, s.T_world_camera, s.clock, s.unit.to_dict()) for s in rig.sensors
        },
        captures=truth_captures,
    )
    return SimulationSummary(
        session_dir=out,
        scenario=scenario.name,
        sensors=rig.sensor_ids,
        captures=tuple(summaries),
        frames_rendered=frames_rendered,
        wall_s=time.perf_counter() - t_wall,
        render_s=render_s,
        coverage=coverage,
    )


def _write_manifest(out: Path, scenario: Scenario, rig: Rig, plans: tuple[CapturePlan, ...]) -> None:
    from kinemesh_core.recording import CaptureInfo, SensorInfo, SessionManifest, write_manifest

    sensors = tuple(
        SensorInfo(
            sensor_id=s.sensor_id,
            model=scenario.sensors.model,
            depth=s.unit.depth,
            color=s.unit.color if scenario.sensors.color.enabled else None,
            T_depth_color=s.unit.T_depth_color,
            serial=f"SIM-{scenario.seed:04d}-{i + 1:02d}",
            nominal_rate_hz=scenario.sensors.clock.fps,
        )
        for i, s in enumerate(rig.sensors)
    )
    captures = tuple(
        CaptureInfo(name=p.name, kind=p.kind, sensors=rig.sensor_ids, duration_s=p.duration_s) for p in plans
    )
    session_id = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in scenario.name)[:64] or "session"
    write_manifest(
        out,
        SessionManifest(
            session_id=session_id,
            sensors=sensors,
            captures=captures,
            marker_grid=scenario.marker_grid,
            description=f"simulated from scenario {scenario.name!r} (seed {scenario.seed})",
        ),
    )
