"""What the viewer shows, as plain arrays (no viser here): the skinned body, bone poses, colours, raw clouds.

The skinned mesh the browser draws is the model's shaped rest mesh bound to bones whose rest poses are
``[I | J_k]`` (identity orientation at the rest joint). With the bones moved to ``T_world_joint`` of a frame,
the browser computes ``Σ_k w_ik · T_world_joint_k · [I | −J_k] · v_i`` — exactly the model's linear blend
skinning (``PosedBody.skinning``), except that viser keeps only the 4 largest weights per vertex (renormalised
here so each vertex's weights still sum to one).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.body_model import BodyModel, global_transforms, rest_joints, shaped_vertices, vertex_normals
from kinemesh_core.transforms import matrix_to_quat_wxyz, rotvec_to_matrix
from kinemesh_core.typed import Array

log = logging.getLogger(__name__)


#: Sensor colours (RGB), in the order sensors appear in the session manifest.
SENSOR_COLORS: tuple[tuple[int, int, int], ...] = (
    (230, 85, 60),
    (60, 150, 230),
    (80, 190, 90),
    (235, 180, 40),
    (170, 90, 220),
    (40, 200, 200),
    (240, 120, 180),
    (140, 140, 140),
)

#: Colour of body vertices with no raw point within ``residual_unseen_mm`` (not observed at this time).
UNSEEN_COLOR = (150, 150, 150)

#: Joint-angle curves the review room plots (columns of ``kinemesh_core.angles.joint_angles``).
PLOTTED_ANGLES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Knee flexion (deg)", ("knee_l_flexion", "knee_r_flexion")),
    ("Hip flexion (deg)", ("hip_l_flexion", "hip_r_flexion")),
    ("Elbow flexion (deg)", ("elbow_l_flexion", "elbow_r_flexion")),
    ("Shoulder flexion (deg)", ("shoulder_l_flexion", "shoulder_r_flexion")),
)


def sensor_color(index: int) -> tuple[int, int, int]:
    return SENSOR_COLORS[index % len(SENSOR_COLORS)]


@dataclass(frozen=True)
class SkinnedBody:
    """A body ready for ``add_mesh_skinned``.

    rest_vertices : (V, 3) float32 shaped rest mesh (model frame), plus the deformation offsets along the
        rest normals when given; faces : (F, 3) uint32; skin_weights : (V, J) float32 with at most 4
        non-zero weights per vertex, rows summing to 1; rest_bone_positions : (J, 3) rest joints;
        parents : (J,) int64.
    """

    rest_vertices: NDArray[np.float32]
    faces: NDArray[np.uint32]
    skin_weights: NDArray[np.float32]
    rest_bone_positions: Array
    parents: NDArray[np.int64]

    @property
    def n_bones(self) -> int:
        return int(self.rest_bone_positions.shape[0])


def top4_weights(weights: Array) -> NDArray[np.float32]:
    """Keep each row's 4 largest weights, renormalised to sum 1 (what the browser's skinning can use)."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2:
        raise ValueError(f"weights must be (V, J), got {w.shape}")
    if w.shape[1] <= 4:
        out = w
    else:
        idx = np.argpartition(w, -4, axis=1)[:, -4:]
        out = np.zeros_like(w)
        rows = np.arange(w.shape[0])[:, None]
        out[rows, idx] = w[rows, idx]
    s = out.sum(axis=1, keepdims=True)
    return (out / np.where(s > 0, s, 1.0)).astype(np.float32)


def rest_offset_vertices(model: BodyModel, betas: Array | None, offsets: Array | None) -> Array:
    """Shaped rest vertices (V, 3) moved by ``offsets`` (V,) metres along the rest normals (None: none)."""
    v = shaped_vertices(model, betas)
    if offsets is None:
        return v
    off = np.asarray(offsets, dtype=np.float64)
    if off.shape != (model.n_vertices,):
        raise ValueError(f"offsets must be ({model.n_vertices},) for this model, got {off.shape}")
    return v + off[:, None] * vertex_normals(v, model.faces)


def skinned_body(model: BodyModel, betas: Array | None = None, offsets: Array | None = None) -> SkinnedBody:
    """The rest mesh, faces, top-4 skin weights and rest bone positions of one subject."""
    return SkinnedBody(
        rest_vertices=rest_offset_vertices(model, betas, offsets).astype(np.float32),
        faces=np.asarray(model.faces, dtype=np.uint32),
        skin_weights=top4_weights(model.weights),
        rest_bone_positions=rest_joints(model, betas),
        parents=np.asarray(model.parents, dtype=np.int64),
    )


def bone_transforms(model: BodyModel, betas: Array | None, poses: Array, transl: Array | None = None) -> Array:
    """``T_world_joint`` for every frame: (T, J, 3) poses and (T, 3) translations -> (T, J, 4, 4).

    Equal to ``forward(model, betas, poses[t], transl[t]).T_world_joint`` per frame (one vectorised pass).
    """
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim == 2:
        P = P[None]
    if P.ndim != 3 or P.shape[1:] != (model.n_joints, 3):
        raise ValueError(f"poses must be (T, {model.n_joints}, 3), got {np.shape(poses)}")
    G = global_transforms(model.parents, rotvec_to_matrix(P), rest_joints(model, betas))
    if transl is not None:
        t = np.asarray(transl, dtype=np.float64).reshape(-1, 3)
        if t.shape[0] != P.shape[0]:
            raise ValueError(f"transl must be ({P.shape[0]}, 3), got {np.shape(transl)}")
        G[..., :3, 3] += t[:, None, :]
    return G


def bone_wxyz_positions(T_world_joint: Array) -> tuple[Array, Array]:
    """(…, J, 4, 4) -> quaternions wxyz (…, J, 4) and positions (…, J, 3) for viser's bones."""
    T = np.asarray(T_world_joint, dtype=np.float64)
    return matrix_to_quat_wxyz(T[..., :3, :3]), T[..., :3, 3].copy()


def skeleton_segments(joints: Array, parents: NDArray[np.int64]) -> NDArray[np.float32]:
    """Bones as line segments: (J, 3) joints -> (J-1, 2, 3) parent→child pairs."""
    j = np.asarray(joints, dtype=np.float64)
    child = np.flatnonzero(np.asarray(parents) >= 0)
    return np.stack([j[parents[child]], j[child]], axis=1).astype(np.float32)


def ramp_colors(x: Array) -> NDArray[np.uint8]:
    """Green (0) → yellow (0.5) → red (1) for values in [0, 1] (clipped): (n,) -> (n, 3) uint8."""
    t = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    r = np.clip(2.0 * t, 0.0, 1.0)
    g = np.clip(2.0 * (1.0 - t), 0.0, 1.0)
    return (np.stack([40 + 200 * r, 60 + 150 * g, 50 + 0 * t], axis=-1)).astype(np.uint8)


def quality_color(rms_mm: float, max_mm: float) -> tuple[int, int, int]:
    """Body tint from a fit's point-to-plane rms residual: green at 0, red at ``max_mm`` or worse; grey if NaN."""
    if not np.isfinite(rms_mm):
        return UNSEEN_COLOR
    c = ramp_colors(np.array([rms_mm / max_mm]))[0]
    return (int(c[0]), int(c[1]), int(c[2]))


@dataclass(frozen=True)
class Residuals:
    """Per-vertex distance to the nearest raw point (metres, inf where none) and the colours drawn."""

    distance_m: Array
    colors: NDArray[np.uint8]
    observed: NDArray[np.bool_]

    @property
    def observed_fraction(self) -> float:
        return float(self.observed.mean()) if self.observed.size else 0.0


def vertex_residuals(vertices: Array, points: Array, *, max_mm: float, unseen_mm: float) -> Residuals:
    """Colour each body vertex by its distance to the nearest measured point.

    vertices : (V, 3), points : (n, 3) world. Vertices farther than ``unseen_mm`` from every point were not
    observed at this time (e.g. the side facing away from all sensors, or a gap in the data): they get
    :data:`UNSEEN_COLOR`, never a "good" colour. The others go green (0 mm) → red (``max_mm`` and beyond).
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    p = np.ascontiguousarray(points, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"vertices and points must be (n, 3), got {v.shape} and {p.shape}")
    if p.shape[0] == 0:
        d = np.full(v.shape[0], np.inf)
    else:
        from pykdtree.kdtree import KDTree

        d, _ = KDTree(p).query(v, k=1)
        d = np.asarray(d, dtype=np.float64)
    observed = d <= unseen_mm * 1e-3
    colors = ramp_colors(d * 1e3 / max_mm)
    colors[~observed] = UNSEEN_COLOR
    return Residuals(distance_m=d, colors=colors, observed=observed)


def subsample(points: Array, n: int, seed: int = 0) -> NDArray[np.float32]:
    """At most ``n`` points (a fixed-seed random subset, order kept) as float32."""
    p = np.asarray(points)
    if n <= 0:
        return np.zeros((0, 3), dtype=np.float32)
    if p.shape[0] > n:
        idx = np.sort(np.random.default_rng(seed).choice(p.shape[0], n, replace=False))
        p = p[idx]
    return np.ascontiguousarray(p, dtype=np.float32)


@dataclass(frozen=True)
class ReviewTake:
    """A processed take prepared for playback.

    T_world_joint : (T, J, 4, 4) per output frame; t_s : (T,) seconds from the first frame;
    angle_names / angles_deg : (A,), (T, A) joint angles; frame_rms_mm : (T,) the nearest fit's residual.
    """

    session_dir: Path
    take: str
    result: Any
    model: BodyModel
    T_world_joint: Array
    t_s: Array
    angle_names: tuple[str, ...]
    angles_deg: Array
    frame_rms_mm: Array

    @property
    def n_frames(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def rate_hz(self) -> float:
        return float(self.result.rate_hz)

    def deformed_vertices(self, k: int) -> Array:
        """World vertices (V, 3) of output frame ``k`` with the offsets (as ``docs/tracking.md`` defines them)."""
        from kinemesh_core.body_model import forward

        r = self.result
        body = forward(self.model, r.betas, r.poses[k], r.transl[k])
        off = np.asarray(r.offsets, dtype=np.float64)
        if off.shape == (self.model.n_vertices,):
            return body.vertices + off[:, None] * body.normals
        return body.vertices


def load_review_take(session_dir: str | Path, take: str, model: BodyModel | None = None) -> ReviewTake:
    """Read ``results/<take>`` and precompute bone poses and joint angles. ``ValueError`` when missing."""
    from kinemesh_core.angles import joint_angles
    from kinemesh_core.results import read_result

    d = Path(session_dir)
    r = read_result(d, take)
    if model is None:
        from app.body_model import model_for_result

        model = model_for_result(r, d)
    assert model is not None
    if r.poses.shape[1:] != (model.n_joints, 3):
        raise ValueError(f"{take}: poses are {r.poses.shape}, the body model has {model.n_joints} joints")
    G = bone_transforms(model, r.betas, r.poses, r.transl)
    ang = joint_angles(model, r.betas, r.poses)
    t_s = (r.t_master_ns - r.t_master_ns[0]).astype(np.float64) / 1e9
    rms = np.asarray(r.fit_rms_mm, dtype=np.float64)
    nf = np.asarray(r.nearest_fit, dtype=np.int64)
    frame_rms = np.where((nf >= 0) & (nf < rms.shape[0]), rms[np.clip(nf, 0, max(rms.shape[0] - 1, 0))], np.nan)
    if rms.shape[0] == 0:
        frame_rms = np.full(r.n_frames, np.nan)
    return ReviewTake(d, take, r, model, G, t_s, ang.names, ang.values_deg, frame_rms)


@dataclass
class RawClouds:
    """Subsampled world points of every raw depth frame of a take, per sensor, for the review cursor."""

    sensors: tuple[str, ...] = ()
    times_ns: dict[str, NDArray[np.int64]] = field(default_factory=dict)
    points: dict[str, list[NDArray[np.float32]]] = field(default_factory=dict)
    thumbnails: dict[str, list[NDArray[np.uint8]]] = field(default_factory=dict)
    """Per frame a small colour-mapped depth image (h, w, 3) for the camera frusta (may be empty)."""
    reason: str = ""

    def nearest_index(self, sensor: str, t_ns: int, max_gap_ns: int) -> int | None:
        """Index of the frame of ``sensor`` nearest ``t_ns`` (None when none lies within ``max_gap_ns``)."""
        t = self.times_ns.get(sensor)
        if t is None or t.shape[0] == 0:
            return None
        i = int(np.searchsorted(t, t_ns))
        cand = [j for j in (i - 1, i) if 0 <= j < t.shape[0]]
        j = min(cand, key=lambda c: abs(int(t[c]) - t_ns))
        if abs(int(t[j]) - t_ns) > max_gap_ns:
            return None
        return j

    def nearest(self, sensor: str, t_ns: int, max_gap_ns: int) -> NDArray[np.float32] | None:
        """The points of the frame of ``sensor`` nearest ``t_ns`` (None when none lies within ``max_gap_ns``)."""
        j = self.nearest_index(sensor, t_ns, max_gap_ns)
        return None if j is None else self.points[sensor][j]

    def nearest_thumbnail(self, sensor: str, t_ns: int, max_gap_ns: int) -> NDArray[np.uint8] | None:
        j = self.nearest_index(sensor, t_ns, max_gap_ns)
        thumbs = self.thumbnails.get(sensor, [])
        return None if j is None or j >= len(thumbs) else thumbs[j]


def depth_thumbnail(depth_mm: NDArray[np.uint16], step: int = 4) -> NDArray[np.uint8]:
    """A small colour-mapped depth image (near bright orange, far dark blue, invalid black): (H/step, W/step, 3)."""
    a = np.asarray(depth_mm)[::step, ::step].astype(np.float64)
    valid = a > 0
    g = np.where(valid, np.clip(255.0 * (4500.0 - a) / 4000.0, 20, 255), 0)
    return np.stack([g, 0.6 * g, (255 - g) * valid], axis=-1).astype(np.uint8)


def load_raw_clouds(session_dir: str | Path, take: str, *, points_per_cloud: int, stride: int = 2) -> RawClouds:
    """Project every depth frame of ``take`` with the session's calibration (``kinemesh_core.observations``).

    A session without recordings or calibration gives an empty :class:`RawClouds` whose ``reason`` says why
    (the review room then shows the body without clouds).
    """
    from kinemesh_core.observations import ObservationOptions
    from kinemesh_core.processing import CalibratedRig, ProcessingError
    from kinemesh_core.recording import RecordingError, open_session

    d = Path(session_dir)
    try:
        session = open_session(d)
    except (ValueError, OSError, RecordingError) as exc:
        return RawClouds(reason=f"no raw point clouds: {exc}")
    try:
        rig = CalibratedRig.from_session(session, options=ObservationOptions(stride=stride, compute_normals=False))
    except ProcessingError as exc:
        return RawClouds(reason=f"no raw point clouds: {exc}")
    sensors = rig.sensor_ids
    out = RawClouds(sensors=sensors)
    times: dict[str, list[int]] = {s: [] for s in sensors}
    out.points = {s: [] for s in sensors}
    out.thumbnails = {s: [] for s in sensors}
    try:
        for fr in session.frames(take, sensors=list(sensors)):
            obs = rig.observe_frame(fr)
            if obs is None:
                continue
            times[fr.sensor_id].append(int(fr.t_master_ns))
            out.points[fr.sensor_id].append(subsample(obs.points_world, points_per_cloud, seed=len(times)))
            out.thumbnails[fr.sensor_id].append(depth_thumbnail(fr.depth_mm))
    except (RecordingError, ValueError, OSError) as exc:
        return RawClouds(reason=f"no raw point clouds for {take}: {exc}")
    out.times_ns = {s: np.asarray(v, dtype=np.int64) for s, v in times.items()}
    return out
