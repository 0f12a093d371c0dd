"""Virtual mocap markers like Berkeley MHAD's, on the true body surface (evaluated as in ``docs/simulation.md``, *Evaluation basics*).

A marker is attached to a mesh face by barycentric coordinates and sits ``skin_offset_m`` along the
interpolated (unit) vertex normal there — the marker's radius, plus whatever cloth is under it when the
mesh is the bare body. Its position on any posed surface is

    ``p = Σ_k b_k · v_{f,k} + offset · normalize(Σ_k b_k · n_{f,k})``.

:func:`mhad_marker_set` places 43 markers named after Plug-in Gait (head, C7/T10/CLAV/STRN/RBAK, shoulders,
upper arms, elbows, forearms, wrist bars, hands, ASIS/PSIS, thighs, knees (lateral and medial), shanks,
ankles, heels, toes, 5th metatarsals) on a model's rest surface: for each marker, a ray from an anatomical
anchor (built from the rest joints, in the canonical body frame of :mod:`.motion`) is cast against the
faces of the body parts the marker belongs to, and the farthest hit is kept (the outer skin).
``extremity`` flags hand and foot markers, which the paper leaves out of its RMSE.

:func:`marker_positions` evaluates the markers for many poses at once, skinning only the vertices they
need (their faces' vertices and those vertices' one-ring, for the normals), so 480 Hz trajectories of
long takes are cheap; :func:`marker_trajectories` samples a motion at 480 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.body_model import BodyModel, global_transforms, rest_joints, shaped_vertices
from kinemesh_core.simulation.motion import Motion, rig_for
from kinemesh_core.transforms import rotvec_to_matrix
from kinemesh_core.typed import Array

__all__ = [
    "DEFAULT_MARKER_RADIUS_M",
    "MHAD_MARKER_NAMES",
    "MarkerSet",
    "marker_positions",
    "marker_trajectories",
    "markers_from_surface",
    "mhad_marker_set",
]


#: Radius of a typical passive/active mocap marker (14 mm spheres), metres.
DEFAULT_MARKER_RADIUS_M = 0.007


@dataclass(frozen=True, eq=False)
class MarkerSet:
    """Markers attached to a mesh.

    Attributes
    ----------
    names : (M,) marker names.
    face_ids : (M,) int64 face each marker sits on.
    barycentric : (M, 3) float64 coordinates in that face (rows sum to 1, all >= 0).
    skin_offset_m : (M,) float64 distance along the surface normal.
    extremity : (M,) bool, hand or foot markers (excluded from the paper's RMSE).
    """

    names: tuple[str, ...]
    face_ids: NDArray[np.int64]
    barycentric: Array
    skin_offset_m: Array
    extremity: NDArray[np.bool_]

    def __post_init__(self) -> None:
        M = len(self.names)
        f = np.asarray(self.face_ids, dtype=np.int64)
        b = np.asarray(self.barycentric, dtype=np.float64)
        o = np.asarray(self.skin_offset_m, dtype=np.float64)
        e = np.asarray(self.extremity, dtype=bool)
        if f.shape != (M,) or b.shape != (M, 3) or o.shape != (M,) or e.shape != (M,):
            raise ValueError(
                f"MarkerSet arrays must be (M,), (M, 3), (M,), (M,) for M={M} names; got "
                f"{f.shape}, {b.shape}, {o.shape}, {e.shape}"
            )
        if M and (np.any(b < -1e-9) or np.abs(b.sum(axis=1) - 1.0).max() > 1e-6):
            raise ValueError("MarkerSet.barycentric rows must be >= 0 and sum to 1")
        for name, a in (("face_ids", f), ("barycentric", b), ("skin_offset_m", o), ("extremity", e)):
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        object.__setattr__(self, "names", tuple(self.names))

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)


# (name, anchor, direction, region joints, extremity). Anchors and directions use the canonical body frame
# (L = the marker's side outwards for "s"-prefixed entries, U up, F forward); see _anchor().
_Spec = tuple[str, str, tuple[float, float, float], tuple[str, ...], bool]

_CENTRE: tuple[_Spec, ...] = (
    ("C7", "neck", (0.0, 0.3, -1.0), ("neck", "spine3"), False),
    ("T10", "spine2", (0.0, 0.0, -1.0), ("spine1", "spine2", "spine3"), False),
    ("CLAV", "clav", (0.0, 0.2, 1.0), ("spine3", "neck", "left_collar", "right_collar"), False),
    ("STRN", "strn", (0.0, 0.0, 1.0), ("spine2", "spine3"), False),
    ("RBAK", "rbak", (0.0, 0.0, -1.0), ("spine3", "right_collar", "spine2"), False),
)
_SIDED: tuple[_Spec, ...] = (
    ("FHD", "head_top", (0.5, 0.3, 1.0), ("head",), False),
    ("BHD", "head_top", (0.5, 0.3, -1.0), ("head",), False),
    ("SHO", "shoulder", (0.3, 1.0, 0.0), ("shoulder", "collar"), False),
    ("UPA", "upper_arm", (1.0, 0.0, -0.3), ("shoulder",), False),
    ("ELB", "elbow", (1.0, 0.0, -0.5), ("elbow", "shoulder"), False),
    ("FRM", "forearm", (1.0, 0.0, -0.3), ("elbow",), False),
    ("WRA", "wrist", (0.0, 0.0, 1.0), ("wrist", "elbow"), True),
    ("WRB", "wrist", (0.0, 0.0, -1.0), ("wrist", "elbow"), True),
    ("FIN", "hand", (1.0, 0.0, 0.0), ("hand", "wrist"), True),
    ("ASI", "asis", (0.2, 0.0, 1.0), ("pelvis", "hip", "spine1"), False),
    ("PSI", "psis", (0.2, 0.0, -1.0), ("pelvis", "spine1", "hip"), False),
    ("THI", "thigh", (1.0, 0.0, 0.0), ("hip",), False),
    ("KNE", "knee", (1.0, 0.0, 0.0), ("knee", "hip"), False),
    ("KNM", "knee", (-1.0, 0.0, 0.0), ("knee", "hip"), False),
    ("TIB", "shank", (1.0, 0.0, 0.2), ("knee",), False),
    ("ANK", "ankle", (1.0, 0.0, 0.0), ("ankle", "knee"), True),
    ("HEE", "heel", (0.0, 0.0, -1.0), ("ankle", "foot"), True),
    ("TOE", "toe", (0.0, 1.0, 0.4), ("foot", "ankle"), True),
    ("MT5", "mt5", (1.0, 0.3, 0.0), ("foot", "ankle"), True),
)

#: The 43 marker names, in :func:`mhad_marker_set` order.
MHAD_MARKER_NAMES: tuple[str, ...] = tuple([s[0] for s in _CENTRE] + [f"{p}{s[0]}" for s in _SIDED for p in ("L", "R")])


def _ray_hits(origin: Array, direction: Array, tri: Array) -> tuple[Array, Array]:
    """Möller–Trumbore for one ray against triangles (F, 3, 3): distance (F,) (inf = miss), barycentric (F, 3)."""
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = np.cross(direction, e2)
    det = np.einsum("fc,fc->f", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - tri[:, 0]
    u = np.einsum("fc,fc->f", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = np.einsum("fc,fc->f", e2, q) * inv
    # A small tolerance: rays along a symmetric mesh's midline pass exactly through shared edges.
    tol = 1e-9
    hit = ok & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol) & (t > 0)
    return np.where(hit, t, np.inf), np.stack([1 - u - v, u, v], axis=-1)


def mhad_marker_set(
    model: BodyModel,
    betas: ArrayLike | None = None,
    *,
    marker_radius_m: float = DEFAULT_MARKER_RADIUS_M,
    max_reach_m: float = 0.3,
) -> MarkerSet:
    """Place the 43 MHAD-like markers on ``model``'s shaped rest surface (use the clothed model for
    markers on clothes). Each marker goes where a ray from its anchor meets the skin; a marker whose ray meets no
    face within ``max_reach_m`` (a shape whose anchor lies outside its part) goes on the part's vertex nearest the
    anchor. Raises ``ValueError`` when not even that is within ``max_reach_m`` (not a human-like mesh)."""
    if not 0.0 <= marker_radius_m <= 0.05:
        raise ValueError(f"marker_radius_m must be in [0, 0.05] m, got {marker_radius_m}")
    rig = rig_for(model, betas)
    J = rig.joints_rest
    ix = rig.idx
    M = rig.M
    verts = shaped_vertices(model, rig.betas)
    faces = np.asarray(model.faces)
    tri = verts[faces]
    face_w = model.weights[faces].mean(axis=1)  # (F, J) skinning of each face

    def j(name: str) -> Array:
        return np.asarray(J[ix[name]], dtype=np.float64)

    def canon(v: tuple[float, float, float], sgn: float) -> Array:
        return np.asarray(M @ np.array([sgn * v[0], v[1], v[2]]), dtype=np.float64)

    def anchor(kind: str, side: str, sgn: float) -> tuple[Array, Array | None]:
        """Anchor point and the bone it lies on (directions are made perpendicular to that bone)."""
        s = side

        def mid(a: str, b: str, f: float = 0.5) -> Array:
            return (1 - f) * j(a) + f * j(b)

        table: dict[str, tuple[Array, Array | None]] = {
            "neck": (j("neck"), None),
            "spine2": (j("spine2"), None),
            "clav": (mid("spine3", "neck", 0.6), None),
            "strn": (mid("spine2", "spine3", 0.5), None),
            "rbak": (j("spine3") + canon((-0.07, 0.0, 0.0), 1.0), None),
            "head_top": (j("head") + canon((0.0, 0.07, 0.0), 1.0), None),
            "shoulder": (j(f"{s}_shoulder"), None),
            "upper_arm": (mid(f"{s}_shoulder", f"{s}_elbow", 0.6), j(f"{s}_elbow") - j(f"{s}_shoulder")),
            "elbow": (j(f"{s}_elbow"), j(f"{s}_elbow") - j(f"{s}_shoulder")),
            "forearm": (mid(f"{s}_elbow", f"{s}_wrist", 0.5), j(f"{s}_wrist") - j(f"{s}_elbow")),
            "wrist": (j(f"{s}_wrist"), j(f"{s}_wrist") - j(f"{s}_elbow")),
            "hand": (mid(f"{s}_wrist", f"{s}_hand", 0.7), j(f"{s}_hand") - j(f"{s}_wrist")),
            "asis": (j("pelvis") + canon((0.09, 0.04, 0.0), sgn), None),
            "psis": (j("pelvis") + canon((0.04, 0.04, 0.0), sgn), None),
            "thigh": (mid(f"{s}_hip", f"{s}_knee", 0.55), j(f"{s}_knee") - j(f"{s}_hip")),
            "knee": (j(f"{s}_knee"), j(f"{s}_knee") - j(f"{s}_hip")),
            "shank": (mid(f"{s}_knee", f"{s}_ankle", 0.55), j(f"{s}_ankle") - j(f"{s}_knee")),
            "ankle": (j(f"{s}_ankle"), j(f"{s}_ankle") - j(f"{s}_knee")),
            "heel": (j(f"{s}_ankle") + canon((0.0, -0.04, 0.0), sgn), None),
            "toe": (j(f"{s}_foot"), None),
            "mt5": (mid(f"{s}_ankle", f"{s}_foot", 0.75) + canon((0.0, -0.02, 0.0), sgn), None),
        }
        return table[kind]

    names: list[str] = []
    fids: list[int] = []
    bary: list[Array] = []
    ext: list[bool] = []
    entries: list[tuple[str, _Spec, str, float]] = [(s[0], s, "left", 1.0) for s in _CENTRE]
    for s in _SIDED:
        entries += [(f"L{s[0]}", s, "left", 1.0), (f"R{s[0]}", s, "right", -1.0)]
    for name, (_, kind, direction, region, extremity), side, sgn in entries:
        a, bone = anchor(kind, side, sgn)
        d = canon(direction, sgn)
        if bone is not None:
            b = bone / np.linalg.norm(bone)
            d = d - b * float(d @ b)
        d /= np.linalg.norm(d)
        joints = []
        for r in region:
            for cand in (r, f"{side}_{r}"):
                if cand in ix:
                    joints.append(ix[cand])
        # Faces of the marker's body part: at least a quarter of their skinning on the region's joints;
        # if the ray misses those (unusual meshes), any face.
        dist = np.full(1, np.inf)
        bc = np.zeros((1, 3))
        sel = np.zeros(0, dtype=np.int64)
        own = np.flatnonzero(face_w[:, joints].sum(axis=1) >= 0.25)
        for sel in (own, np.arange(faces.shape[0])):
            dist, bc = _ray_hits(a, d, tri[sel])
            dist = np.where(dist <= max_reach_m, dist, np.inf)
            if np.any(np.isfinite(dist)):
                break
        if np.any(np.isfinite(dist)):
            k = int(np.argmax(np.where(np.isfinite(dist), dist, -1.0)))  # the outermost hit: the skin
            fid, bc_k = int(sel[k]), np.clip(bc[k], 0.0, 1.0)
        else:
            # The ray missed (a shape whose anchor lies outside the part, e.g. behind a short heel): the part's
            # vertex nearest the anchor, on one of its faces.
            part = own if own.size else np.arange(faces.shape[0])
            vid = np.unique(faces[part])
            near = vid[int(np.argmin(np.linalg.norm(verts[vid] - a, axis=1)))]
            if float(np.linalg.norm(verts[near] - a)) > max_reach_m:
                raise ValueError(
                    f"marker {name}: no surface within {max_reach_m} m of its anchor along "
                    f"{np.round(d, 3).tolist()} or around it; is {model.name!r} a closed human-like mesh?"
                )
            fid = int(part[np.flatnonzero((faces[part] == near).any(axis=1))[0]])
            bc_k = (faces[fid] == near).astype(np.float64)
        names.append(name)
        fids.append(fid)
        bary.append(bc_k / bc_k.sum())
        ext.append(extremity)
    order = [names.index(n) for n in MHAD_MARKER_NAMES]
    return MarkerSet(
        names=tuple(names[i] for i in order),
        face_ids=np.array([fids[i] for i in order], dtype=np.int64),
        barycentric=np.array([bary[i] for i in order]),
        skin_offset_m=np.full(len(order), float(marker_radius_m)),
        extremity=np.array([ext[i] for i in order], dtype=bool),
    )


def _check_markers(model: BodyModel, markers: MarkerSet) -> NDArray[np.int64]:
    if not isinstance(markers, MarkerSet):
        raise ValueError(f"markers must be a MarkerSet, got {type(markers).__name__}")
    F = model.faces.shape[0]
    if len(markers) and (markers.face_ids.min() < 0 or markers.face_ids.max() >= F):
        raise ValueError(f"marker face ids outside the model's {F} faces: was the set made for another mesh?")
    return np.asarray(model.faces[markers.face_ids], dtype=np.int64)  # (M, 3)


def markers_from_surface(faces: ArrayLike, vertices: ArrayLike, normals: ArrayLike, markers: MarkerSet) -> Array:
    """Marker positions on given posed surfaces.

    faces : (F, 3) the mesh's faces; vertices, normals : (..., V, 3) posed vertices and unit vertex
    normals (e.g. ``PosedBody.vertices``/``.normals``) -> (..., M, 3).
    """
    f = np.asarray(faces, dtype=np.int64)
    v = np.asarray(vertices, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if v.shape != n.shape or v.ndim < 2 or v.shape[-1] != 3:
        raise ValueError(f"vertices and normals must both be (..., V, 3), got {v.shape} and {n.shape}")
    if len(markers) and (markers.face_ids.max() >= f.shape[0]):
        raise ValueError("marker face ids outside the faces given")
    tri = f[markers.face_ids]  # (M, 3)
    b = markers.barycentric
    p = np.einsum("mk,...mkc->...mc", b, v[..., tri, :])
    nn = np.einsum("mk,...mkc->...mc", b, n[..., tri, :])
    nn /= np.maximum(np.linalg.norm(nn, axis=-1, keepdims=True), 1e-12)
    return np.asarray(p + markers.skin_offset_m[:, None] * nn, dtype=np.float64)


def marker_positions(
    model: BodyModel,
    betas: ArrayLike | None,
    markers: MarkerSet,
    poses: ArrayLike,
    transl: ArrayLike,
) -> Array:
    """Marker positions for T poses, skinning only the vertices the markers need.

    Parameters
    ----------
    model : the mesh the markers were placed on (the clothed model for markers on clothes).
    betas : (B,) shape.
    poses : (T, J, 3) local rotation vectors, transl : (T, 3).

    Returns
    -------
    (T, M, 3) world positions, equal to :func:`markers_from_surface` on the full posed mesh.
    """
    tri = _check_markers(model, markers)
    P = np.asarray(poses, dtype=np.float64)
    tr = np.asarray(transl, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (model.n_joints, 3) or tr.shape != (P.shape[0], 3):
        raise ValueError(f"poses must be (T, {model.n_joints}, 3) and transl (T, 3), got {P.shape}, {tr.shape}")
    rig = rig_for(model, betas)
    faces = np.asarray(model.faces, dtype=np.int64)
    # Faces touching any marker-face vertex: their normals make up those vertices' normals.
    need_v = np.unique(tri)
    ring = np.flatnonzero(np.isin(faces, need_v).any(axis=1))
    sub_v = np.unique(faces[ring])
    local = np.full(model.n_vertices, -1, dtype=np.int64)
    local[sub_v] = np.arange(sub_v.size)
    v_rest = shaped_vertices(model, rig.betas)[sub_v]
    J = rest_joints(model, rig.betas)
    G = global_transforms(model.parents, rotvec_to_matrix(P), J)
    A = G[..., :3, :].copy()
    A[..., :3, 3] -= np.einsum("tkab,kb->tka", G[..., :3, :3], J)
    Mv = np.matmul(np.ascontiguousarray(model.weights[sub_v]), A.reshape(P.shape[0], -1, 12)).reshape(
        P.shape[0], -1, 3, 4
    )
    v = np.einsum("tvab,vb->tva", Mv[..., :3], v_rest) + Mv[..., 3] + tr[:, None, :]
    rf = local[faces[ring]]  # (R, 3) local ids
    fn = np.cross(v[:, rf[:, 1]] - v[:, rf[:, 0]], v[:, rf[:, 2]] - v[:, rf[:, 0]])  # area-weighted
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, (slice(None), rf[:, k]), fn)  # type: ignore[arg-type]
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    tri_local = local[tri]
    sub_markers = MarkerSet(
        markers.names, np.arange(len(markers)), markers.barycentric, markers.skin_offset_m, markers.extremity
    )
    return markers_from_surface(tri_local, v, n, sub_markers)


def marker_trajectories(
    model: BodyModel,
    betas: ArrayLike | None,
    markers: MarkerSet,
    motion: Motion,
    *,
    rate_hz: float = 480.0,
    t_start_s: float = 0.0,
    t_end_s: float | None = None,
    chunk: int = 2048,
) -> tuple[Array, Array]:
    """Sample a motion at ``rate_hz`` (MHAD's mocap ran at 480 Hz) and return ``(t_s (T,), positions (T, M, 3))``."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    end = motion.duration_s if t_end_s is None else float(t_end_s)
    t = t_start_s + np.arange(int(np.floor((end - t_start_s) * rate_hz + 1e-9)) + 1) / rate_hz
    out = np.empty((t.shape[0], len(markers), 3))
    for i in range(0, t.shape[0], chunk):
        poses, transl = motion.sample(model, betas, t[i : i + chunk])
        out[i : i + chunk] = marker_positions(model, betas, markers, poses, transl)
    return t, out
