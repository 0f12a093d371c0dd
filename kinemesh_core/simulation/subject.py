"""Simulated subjects: a body shape, clothing offsets along the surface normals, an arm posture and a mesh density.

The true surface of a simulated subject is the posed body plus a per-vertex offset along the vertex
normals, ``v'_i = v_i + d_i · n_i`` (as the fit's deformations), so that the fitted bare model never matches the data
exactly, as with real clothes. :func:`clothing_offsets` builds ``d`` (V,) in metres from a
:class:`ClothingSpec`:

* garment regions come from the skinning weights (shirt: torso, collars and the upper part of the upper
  arms; shorts: pelvis below the waist and the upper thighs; trousers: pelvis, thighs and shanks down to
  the ankles; hair: the top and back of the head), gated along each bone by the rest joints;
* the region masks are smoothed over mesh neighbours and pass through a smootherstep, so offsets are
  exactly 0 on bare skin and rise smoothly at hems;
* a loose garment gets folds: a few random smooth plane waves (seeded) plus horizontal bands of the
  configured frequency, with amplitude ``fold_amplitude_m``; a loose shirt also hangs further from the
  body towards its hem. Offsets are never negative.

:func:`clothing_offsets_over_time` adds a slow sway of the folds (nice-to-have: garments that move).

Two more ways a subject differs from the fitting model, so the pipeline is tested on bodies it was not built from:

* :func:`draw_arm_posture` draws the subject's neutral arm posture (a straight-arm A-pose: shoulder abduction and
  elbow flexion per side, uniform in configured ranges, seeded) that the init capture holds and the motions start
  from (:class:`~kinemesh_core.simulation.motion.ArmPosture`);
* :func:`subdivide_model` renders the subject with a mesh of another density: one Loop subdivision of the model's
  mesh (every vertex moves, new ones on every edge) with the blendshapes and skinning weights carried by the same
  linear map, the joints (``J_template``) unchanged, so no fitted vertex coincides with a true one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.body_model import BodyModel, shaped_vertices
from kinemesh_core.simulation.motion import ArmPosture, rig_for, smootherstep
from kinemesh_core.typed import Array

__all__ = [
    "GARMENTS",
    "ArmPosture",
    "ClothingSpec",
    "Garment",
    "Subject",
    "clothing_offsets",
    "clothing_offsets_over_time",
    "draw_arm_posture",
    "loop_subdivision",
    "subdivide_model",
    "subject_from_phenotype",
]


#: Garment kinds understood by :class:`Garment`.
GARMENTS = ("loose_shirt", "tight_shirt", "shorts", "trousers", "hair")
#: A shirt looser than this (metres) is a ``loose_shirt`` when built from a thickness.
LOOSE_SHIRT_MIN_M = 0.012
#: Approximate width of a garment's edge (hem), metres: offsets ramp from 0 over about this distance.
HEM_WIDTH_M = 0.05


@dataclass(frozen=True)
class Garment:
    """One garment: its kind, mean distance from the skin and folds.

    Attributes
    ----------
    kind : one of :data:`GARMENTS`.
    looseness_m : mean offset along the normal over the covered region, metres (0 ≤ … ≤ 0.1).
    fold_amplitude_m : peak extra offset of the folds (0 = none), metres.
    fold_frequency_per_m : spatial frequency of the fold bands (cycles per metre, along the height).
    """

    kind: str
    looseness_m: float
    fold_amplitude_m: float = 0.0
    fold_frequency_per_m: float = 8.0

    def __post_init__(self) -> None:
        if self.kind not in GARMENTS:
            raise ValueError(f"unknown garment kind {self.kind!r}; valid: {list(GARMENTS)}")
        if not 0.0 <= self.looseness_m <= 0.1:
            raise ValueError(f"garment {self.kind}: looseness_m must be in [0, 0.1] m, got {self.looseness_m}")
        if not 0.0 <= self.fold_amplitude_m <= 0.05:
            raise ValueError(
                f"garment {self.kind}: fold_amplitude_m must be in [0, 0.05] m, got {self.fold_amplitude_m}"
            )
        if not 0.0 < self.fold_frequency_per_m <= 50.0:
            raise ValueError(
                f"garment {self.kind}: fold_frequency_per_m must be in (0, 50], got {self.fold_frequency_per_m}"
            )


@dataclass(frozen=True, init=False)
class ClothingSpec:
    """What the subject wears: a tuple of :class:`Garment` (empty = bare skin).

    Build it from garments, ``ClothingSpec(garments=(Garment("loose_shirt", 0.03, 0.01), ...))``, or from
    thicknesses as scenario files give them, ``ClothingSpec(shirt=0.03, shorts=0.01)`` (metres; 0 =
    absent): a shirt of at least 12 mm is a loose shirt with folds (a third of its looseness), thinner
    is a tight shirt; shorts/trousers get small folds (a fifth), hair none.
    """

    garments: tuple[Garment, ...] = field(default=())

    def __init__(
        self,
        garments: tuple[Garment, ...] | list[Garment] = (),
        *,
        shirt: float = 0.0,
        shorts: float = 0.0,
        trousers: float = 0.0,
        hair: float = 0.0,
    ) -> None:
        out = list(garments)
        for g in out:
            if not isinstance(g, Garment):
                raise ValueError(f"garments must be Garment objects, got {type(g).__name__}")
        for name, v in (("shirt", shirt), ("shorts", shorts), ("trousers", trousers), ("hair", hair)):
            if not isinstance(v, int | float) or not 0.0 <= float(v) <= 0.1:
                raise ValueError(f"clothing.{name} must be a thickness in [0, 0.1] m, got {v!r}")
        if shirt > 0:
            kind = "loose_shirt" if shirt >= LOOSE_SHIRT_MIN_M else "tight_shirt"
            out.append(Garment(kind, float(shirt), float(shirt) / 3.0 if kind == "loose_shirt" else 0.0))
        if shorts > 0:
            out.append(Garment("shorts", float(shorts), float(shorts) / 5.0))
        if trousers > 0:
            out.append(Garment("trousers", float(trousers), float(trousers) / 5.0))
        if hair > 0:
            out.append(Garment("hair", float(hair), 0.0))
        object.__setattr__(self, "garments", tuple(out))

    @property
    def is_bare(self) -> bool:
        return all(g.looseness_m == 0 and g.fold_amplitude_m == 0 for g in self.garments)

    def max_offset_m(self) -> float:
        """Upper bound of the offsets this spec can produce (loose shirts hang up to 1.5× at the hem)."""
        return max((1.5 * g.looseness_m + g.fold_amplitude_m for g in self.garments), default=0.0)

    def to_dict(self) -> dict[str, Any]:
        return {"garments": [g.__dict__.copy() for g in self.garments]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ClothingSpec:
        """Either ``{"garments": [{kind, looseness_m, ...}, ...]}`` or thicknesses ``{"shirt": 0.02, ...}``."""
        d = dict(d)
        garments = d.pop("garments", [])
        known = {"shirt", "shorts", "trousers", "hair"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"clothing has unknown fields {unknown}; known: garments, {sorted(known)}")
        gs = []
        for i, g in enumerate(garments):
            try:
                gs.append(Garment(**g))
            except TypeError as exc:
                raise ValueError(f"clothing.garments[{i}]: {exc}") from None
        return cls(tuple(gs), **{k: float(v) for k, v in d.items()})


@dataclass(frozen=True, eq=False)
class Subject:
    """A simulated person: shape coefficients, clothing and a name.

    betas : (B,) float64 shape coefficients of the body model.
    """

    betas: Array
    clothing: ClothingSpec = field(default_factory=ClothingSpec)
    name: str = "subject"

    def __post_init__(self) -> None:
        b = np.array(self.betas, dtype=np.float64)
        if b.ndim != 1 or not np.all(np.isfinite(b)):
            raise ValueError(f"Subject.betas must be a finite (B,) vector, got shape {b.shape}")
        b.setflags(write=False)
        object.__setattr__(self, "betas", b)
        if not isinstance(self.clothing, ClothingSpec):
            raise ValueError(f"Subject.clothing must be a ClothingSpec, got {type(self.clothing).__name__}")


# anny encodes gender as 0 = male, 1 = female (measured: gender 0 is 1.90 m tall, gender 1 is 1.76 m).
_GENDER_WORDS = {"male": 0.0, "man": 0.0, "female": 1.0, "woman": 1.0}


def subject_from_phenotype(
    model: BodyModel,
    phenotype: Mapping[str, float | str],
    *,
    clothing: ClothingSpec | None = None,
    name: str = "subject",
) -> Subject:
    """A subject from a small phenotype description through the model's affine phenotype → betas map.

    phenotype : the model's ``phenotype_names`` (anny's: gender, age, muscle, weight, height,
        proportions), values in [0, 1] (missing ones 0.5); ``gender`` may also be ``"female"`` (0) or
        ``"male"`` (1), MakeHuman's convention.

    Raises ``ValueError`` when the model has no phenotype map, or a name or value is invalid.
    """
    if model.phenotype_to_betas is None:
        raise ValueError(
            f"body model {model.name!r} has no phenotype map (phenotype_to_betas); give the subject betas "
            "instead, or use the default model, which has one"
        )
    values: dict[str, float] = {}
    for k, v in phenotype.items():
        if k == "gender" and isinstance(v, str):
            if v.lower() not in _GENDER_WORDS:
                raise ValueError(f"phenotype gender {v!r} must be a number in [0, 1] or one of {sorted(_GENDER_WORDS)}")
            values[k] = _GENDER_WORDS[v.lower()]
            continue
        if not isinstance(v, int | float) or not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"phenotype {k} must be a number in [0, 1], got {v!r}")
        values[k] = float(v)
    betas = model.betas_from_phenotype(values)
    return Subject(betas=np.asarray(betas, dtype=np.float64), clothing=clothing or ClothingSpec(), name=name)


# ----------------------------------------------------------------------------------------------------
# Clothing offsets
# ----------------------------------------------------------------------------------------------------


def _adjacency(faces: NDArray[np.int64], n: int) -> scipy.sparse.csr_matrix:
    i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2], faces[:, 1], faces[:, 2], faces[:, 0]])
    j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0], faces[:, 0], faces[:, 1], faces[:, 2]])
    A = scipy.sparse.csr_matrix((np.ones(i.size), (i, j)), shape=(n, n))
    A.data[:] = 1.0  # duplicate edges count once
    return A


def _smooth(A: scipy.sparse.csr_matrix, x: Array, iterations: int) -> Array:
    """Mesh-neighbour averaging ``x_i ← (x_i + Σ_{j∈N(i)} x_j) / (1 + |N(i)|)``."""
    deg = np.asarray(A.sum(axis=1)).ravel() + 1.0
    for _ in range(iterations):
        x = (x + A @ x) / deg
    return x


def _bone_param(v: Array, a: Array, b: Array) -> Array:
    """Position of points along the segment a→b, 0 at a, 1 at b (unclamped)."""
    ab = b - a
    return np.asarray((v - a) @ ab / float(ab @ ab), dtype=np.float64)


def _regions(model: BodyModel, betas: Array, verts: Array) -> dict[str, Array]:
    """Raw (unsmoothed) region masks in [0, 1] per garment kind, from weights and bone gates."""
    rig = rig_for(model, betas)
    W = model.weights
    ix = rig.idx
    J = rig.joints_rest
    up = rig.M[:, 1]
    fwd = rig.M[:, 2]
    h = verts @ up

    def w(*names: str) -> Array:
        return np.asarray(W[:, [ix[n] for n in names if n in ix]].sum(axis=1), dtype=np.float64)

    def gate(x: Array, lo: float, hi: float, width: float = 0.03) -> Array:
        """Soft window: 1 inside [lo, hi], smootherstep ramps of ``width`` outside (hems, not cliffs)."""
        return smootherstep((x - lo) / width + 1.0) * smootherstep((hi - x) / width + 1.0)

    waist = float(J[ix["spine1"]] @ up)
    hip_h = 0.5 * float((J[ix["left_hip"]] + J[ix["right_hip"]]) @ up)
    torso = w("spine1", "spine2", "spine3", "left_collar", "right_collar")
    pelvis = w("pelvis")
    neck = float(J[ix["neck"]] @ up)
    sleeves = np.zeros(verts.shape[0])
    thighs = np.zeros(verts.shape[0])
    thighs_full = np.zeros(verts.shape[0])
    shanks = np.zeros(verts.shape[0])
    for side in ("left", "right"):
        u = _bone_param(verts, J[ix[f"{side}_shoulder"]], J[ix[f"{side}_elbow"]])
        sleeves += W[:, ix[f"{side}_shoulder"]] * gate(u, -1.0, 0.55, 0.15)
        u = _bone_param(verts, J[ix[f"{side}_hip"]], J[ix[f"{side}_knee"]])
        thighs += W[:, ix[f"{side}_hip"]] * gate(u, -1.0, 0.55, 0.15)
        thighs_full += W[:, ix[f"{side}_hip"]] + W[:, ix[f"{side}_knee"]] * gate(u, -1.0, 1.2, 0.15)
        u = _bone_param(verts, J[ix[f"{side}_knee"]], J[ix[f"{side}_ankle"]])
        shanks += W[:, ix[f"{side}_knee"]] * gate(u, -0.2, 0.85, 0.15)
    # The shirt covers the torso up to just below the neck joint, and the pelvis above the hip joints.
    shirt = (torso + pelvis * gate(h, hip_h + 0.04, np.inf) + sleeves) * gate(h, -np.inf, neck - 0.04, 0.07)
    lower = pelvis * gate(h, -np.inf, waist + 0.01)
    shorts = lower + thighs
    trousers = lower + thighs_full + shanks
    head_c = J[ix["head"]]
    # Hair: the top of the skull (well above the head joint, which sits at the skull base) and the back.
    hc = float(head_c @ up)
    top = gate(h, hc + 0.07, np.inf)
    back = gate((verts - head_c) @ fwd, -np.inf, -0.03) * gate(h, hc - 0.02, np.inf)
    hair = w("head") * np.maximum(top, back)
    shirt_all = np.clip(shirt, 0.0, 1.0)
    return {
        "loose_shirt": shirt_all,
        "tight_shirt": shirt_all,
        "shorts": np.clip(shorts, 0.0, 1.0),
        "trousers": np.clip(trousers, 0.0, 1.0),
        "hair": np.clip(hair, 0.0, 1.0),
    }


def _fold_field(verts: Array, up: Array, freq: float, rng: np.random.Generator, phase: float = 0.0) -> Array:
    """Smooth pattern in [0, 1]: horizontal bands of ``freq`` cycles/m, modulated by random plane waves."""
    bands = 0.5 + 0.5 * np.sin(2 * np.pi * freq * (verts @ up) + rng.uniform(0, 2 * np.pi) + phase)
    waves = np.zeros(verts.shape[0])
    for _ in range(4):
        k = rng.normal(size=3)
        k *= 2 * np.pi * freq * rng.uniform(0.4, 1.0) / np.linalg.norm(k)
        waves += np.sin(verts @ k + rng.uniform(0, 2 * np.pi) + 0.5 * phase)
    return np.asarray(np.clip(0.5 * bands + 0.5 * (0.5 + 0.125 * waves), 0.0, 1.0), dtype=np.float64)


def _masks(model: BodyModel, betas: Array, verts: Array) -> dict[str, Array]:
    A = _adjacency(np.asarray(model.faces), model.n_vertices)
    raw = _regions(model, betas, verts)
    # Smooth the region over mesh neighbours (diffusion spreads ~sqrt(n) edges: n is chosen so hems are
    # ~HEM_WIDTH_M wide whatever the mesh resolution), then a smootherstep: exactly 0 where the smoothed
    # mask is below 0.3 (bare skin), 1 above 0.9, C² in between (a soft hem).
    f = np.asarray(model.faces)
    edge = float(np.median(np.linalg.norm(verts[f[:, 0]] - verts[f[:, 1]], axis=1)))
    n_iter = int(np.clip(round(2.0 * (HEM_WIDTH_M / max(edge, 1e-6)) ** 2), 6, 80))
    return {k: smootherstep((_smooth(A, m, n_iter) - 0.3) / 0.6) for k, m in raw.items()}


def _offsets(
    model: BodyModel,
    betas: Array,
    spec: ClothingSpec,
    seed: int,
    phase: float,
    masks: dict[str, Array] | None = None,
) -> tuple[Array, Array]:
    verts = shaped_vertices(model, betas)
    up = rig_for(model, betas).M[:, 1]
    if masks is None:
        masks = _masks(model, betas, verts)
    rng = np.random.default_rng(seed)
    d = np.zeros(model.n_vertices)
    covered = np.zeros(model.n_vertices)
    h = verts @ up
    for g in spec.garments:
        m = masks[g.kind]
        base = np.full(model.n_vertices, g.looseness_m)
        if g.kind == "loose_shirt":
            # Hangs further from the body towards the hem (up to 1.5x), as a loose shirt does.
            sel = m > 0
            if np.any(sel):
                lo, hi = float(h[sel].min()), float(h[sel].max())
                base = g.looseness_m * (1.0 + 0.5 * np.clip((hi - h) / max(hi - lo, 1e-6), 0.0, 1.0))
        folds = g.fold_amplitude_m * _fold_field(verts, up, g.fold_frequency_per_m, rng, phase)
        d = np.maximum(d, m * (base + folds))
        covered = np.maximum(covered, m)
    return d, covered


def clothing_offsets(model: BodyModel, betas: ArrayLike | None, spec: ClothingSpec, *, seed: int = 0) -> Array:
    """Per-vertex clothing offsets along the vertex normals.

    Parameters
    ----------
    model : BodyModel with SMPL joint names.
    betas : (B,) the subject's shape (regions follow the shaped rest mesh).
    spec : the garments.
    seed : fold pattern seed (deterministic).

    Returns
    -------
    (V,) float64 metres, ``0 <= d <= spec.max_offset_m()``, exactly 0 outside the garments. The true
    surface is ``posed_vertices + d[:, None] * posed_normals``.
    """
    if not isinstance(spec, ClothingSpec):
        raise ValueError(f"spec must be a ClothingSpec, got {type(spec).__name__}")
    b = rig_for(model, betas).betas
    if spec.is_bare:
        return np.zeros(model.n_vertices)
    return _offsets(model, b, spec, seed, 0.0)[0]


def clothing_offsets_over_time(
    model: BodyModel,
    betas: ArrayLike | None,
    spec: ClothingSpec,
    t_s: ArrayLike,
    *,
    seed: int = 0,
    sway_hz: float = 0.4,
    sway_fraction: float = 0.3,
) -> Array:
    """Offsets that move slowly: the fold pattern drifts with time (phase ``2π·sway_hz·t``) and the fold
    amplitude breathes by ``± sway_fraction``. Same regions, bounds and zero skin as
    :func:`clothing_offsets`; at ``t = 0`` with ``sway_fraction = 0`` they equal it.

    t_s : (T,) seconds -> (T, V) metres.
    """
    t = np.asarray(t_s, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"t_s must be (T,), got {t.shape}")
    if not 0.0 <= sway_fraction <= 1.0:
        raise ValueError(f"sway_fraction must be in [0, 1], got {sway_fraction}")
    b = rig_for(model, betas).betas
    if spec.is_bare:
        return np.zeros((t.shape[0], model.n_vertices))
    out = np.empty((t.shape[0], model.n_vertices))
    masks = _masks(model, b, shaped_vertices(model, b))
    static, covered = _offsets(model, b, spec, seed, 0.0, masks)
    for i, ti in enumerate(t):
        phase = 2 * np.pi * sway_hz * ti
        moving, _ = _offsets(model, b, spec, seed, phase, masks)
        # Breathing of the folds around the static pattern, bounded in [0, static + fold].
        out[i] = np.maximum(static + sway_fraction * np.sin(phase) * (moving - static), 0.0) * (covered > 0)
    return out


# ----------------------------------------------------------------------------------------------------
# Arm posture and mesh density
# ----------------------------------------------------------------------------------------------------


def draw_arm_posture(
    abduction_deg: tuple[float, float], elbow_deg: tuple[float, float], rng: np.random.Generator
) -> ArmPosture:
    """A subject's neutral arm posture: per side, shoulder abduction and elbow flexion drawn uniformly from the
    ``[low, high]`` ranges (degrees) with ``rng`` (each side its own draw: people are not symmetric)."""
    for name, (lo, hi), top in (("abduction_deg", abduction_deg, 120.0), ("elbow_deg", elbow_deg, 140.0)):
        if not 0.0 <= lo <= hi <= top:
            raise ValueError(f"{name} must be a range 0 <= low <= high <= {top:g}, got [{lo}, {hi}]")
    ab = rng.uniform(abduction_deg[0], abduction_deg[1], size=2)
    el = rng.uniform(elbow_deg[0], elbow_deg[1], size=2)
    return ArmPosture(float(ab[0]), float(ab[1]), float(el[0]), float(el[1]))


def loop_subdivision(faces: ArrayLike, n_vertices: int) -> tuple[scipy.sparse.csr_matrix, NDArray[np.int64]]:
    """One step of Loop subdivision as a linear map.

    Returns ``S`` ((V + E), V) sparse, rows summing to 1 with non-negative entries (so skinning weights stay
    weights), and the new faces (4F, 3), same orientation. Rows ``0..V-1`` are the moved original vertices
    (Warren's weights ``β = 3/(8n)``, ``3/16`` for valence 3), rows ``V..`` one vertex per edge (3/8 of each end,
    1/8 of the two opposite vertices). Boundary or non-manifold edges take their midpoint and their end vertices
    stay put.
    """
    f = np.asarray(faces, dtype=np.int64)
    V = int(n_vertices)
    if f.ndim != 2 or f.shape[1] != 3 or f.size == 0 or f.min() < 0 or f.max() >= V:
        raise ValueError(f"faces must be (F, 3) indices into {V} vertices, got {f.shape}")
    F = f.shape[0]
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # half-edges, face k's edges at k, F+k, 2F+k
    opp = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    key = np.sort(he, axis=1)
    edges, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    E = edges.shape[0]
    interior = counts == 2
    rows: list[NDArray[np.int64]] = []
    cols: list[NDArray[np.int64]] = []
    vals: list[NDArray[np.float64]] = []
    # Edge vertices.
    e_ids = np.arange(E)
    w_end = np.where(interior, 3.0 / 8.0, 0.5)
    for k in (0, 1):
        rows.append(V + e_ids)
        cols.append(edges[:, k])
        vals.append(w_end)
    sel = interior[inv]
    rows.append(V + inv[sel])
    cols.append(opp[sel])
    vals.append(np.full(int(sel.sum()), 1.0 / 8.0))
    # Original vertices.
    on_boundary = np.zeros(V, dtype=bool)
    on_boundary[edges[~interior].ravel()] = True
    valence = np.bincount(edges.ravel(), minlength=V).astype(np.float64)
    beta = np.where(valence > 3, 3.0 / (8.0 * np.maximum(valence, 1.0)), 3.0 / 16.0)
    beta = np.where(on_boundary | (valence == 0), 0.0, beta)
    rows.append(np.arange(V))
    cols.append(np.arange(V))
    vals.append(1.0 - valence * beta)
    for a, b in ((0, 1), (1, 0)):
        rows.append(edges[:, a])
        cols.append(edges[:, b])
        vals.append(beta[edges[:, a]])
    S = scipy.sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(V + E, V))
    m01, m12, m20 = (V + inv[k * F : (k + 1) * F] for k in range(3))
    new_faces = np.concatenate(
        [
            np.stack([f[:, 0], m01, m20], axis=1),
            np.stack([f[:, 1], m12, m01], axis=1),
            np.stack([f[:, 2], m20, m12], axis=1),
            np.stack([m01, m12, m20], axis=1),
        ]
    )
    return S, new_faces


def subdivide_model(model: BodyModel) -> tuple[BodyModel, scipy.sparse.csr_matrix]:
    """``model`` with its mesh Loop-subdivided once (:func:`loop_subdivision`) and the map ``S`` used.

    The template, shape blendshapes, pose correctives and skinning weights go through ``S`` (weights stay convex
    combinations: rows sum to 1); ``J_template``/``J_shapedirs`` are kept, so the skeleton is the model's exactly
    (a regressor model gets its regressor on the moved original vertices: joints within a fraction of a
    millimetre). The keypoint regressor is dropped (the subdivided body is only rendered and sampled for truth).
    """
    from dataclasses import replace

    S, faces = loop_subdivision(model.faces, model.n_vertices)
    V2 = S.shape[0]

    def lift(a: Array) -> Array:
        flat = np.asarray(a, dtype=np.float64).reshape(model.n_vertices, -1)
        return np.asarray(S @ flat, dtype=np.float64).reshape((V2, *np.asarray(a).shape[1:]))

    weights = lift(model.weights)
    weights = np.clip(weights, 0.0, None)
    weights /= weights.sum(axis=1, keepdims=True)
    reg = model.J_regressor
    if reg is not None:
        reg = scipy.sparse.hstack(
            [scipy.sparse.csr_matrix(reg), scipy.sparse.csr_matrix((reg.shape[0], V2 - model.n_vertices))]
        ).tocsr()
    dense = replace(
        model,
        v_template=lift(model.v_template),
        shapedirs=lift(model.shapedirs),
        posedirs=None if model.posedirs is None else lift(model.posedirs),
        weights=weights,
        faces=faces,
        J_regressor=reg,
        keypoint_regressor=None,
        keypoint_names=(),
        name=f"{model.name} (Loop-subdivided, {V2} vertices)",
    )
    return dense, S
