"""Export the free default body model from anny into Kinemesh's SMPL-format ``.npz``.

Run under the ``model-build`` extra (anny 0.6.2 + torch 2.13.0), with anny's cache outside the repo::

    ANNY_CACHE_DIR=/tmp/anny_cache OMP_NUM_THREADS=1 .venv-model/bin/python scripts/build_body_model.py

Writes ``kinemesh_core/body_model/data/default_model.npz`` and ``tests/data/body_model_golden.npz``.
The output is byte-for-byte reproducible (fixed seeds, deterministic decimation, fixed zip timestamps).

What it does (see ``docs/body_model.md``):

1. anny's default model (MakeHuman topology, 104-bone ``anny`` rig, 6 phenotypes), float64.
2. Outer surface only: keep the largest connected component (drops the eyeballs and tongue), drop the
   mouth cavity (anny's own face segmentation), close the holes that leaves with triangles between
   existing vertices (no new vertices).
3. Decimate to ~7k vertices by quadric half-edge collapses: the kept vertices are a *subset* of anny's,
   so blendshapes and skinning weights carry over exactly and posed vertices equal anny's output.
4. Merge the 104 bones into SMPL's 24 joints (skinning weights summed per group); joint centres are
   bone heads (or means of bone heads), hence linear in anny's blendshape coefficients.
5. PCA of the shapes 20k uniformly sampled phenotypes reach — done exactly in anny's 136-dimensional
   blendshape-coefficient space — gives ``v_template`` + unit-variance ``shapedirs`` and the matching
   ``J_template`` + ``J_shapedirs``; a least-squares affine map phenotype → betas.
6. anny's COCO keypoint regressor, moved onto the kept vertices.
7. Rotate from anny's frame (z up, −y forward) into SMPL's (y up, +z forward).
8. A golden file: anny's own forward pass for a few shapes × poses, for the tests.
"""

from __future__ import annotations

import argparse
import heapq
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kinemesh_core.body_model import (  # noqa: E402
    SMPL_JOINT_NAMES,
    SMPL_PARENTS,
    BodyModel,
    forward,
    save_model,
    write_npz_deterministic,
)
from kinemesh_core.transforms import rotvec_to_matrix  # noqa: E402

# anny (z up, −y forward, x left) -> SMPL (y up, +z forward, x left): (x, y, z) -> (x, z, −y).
C_ANNY_TO_SMPL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# SMPL joint -> anny bones merged into it. The first bone's head is the joint centre unless
# _CENTRE_FROM lists bones whose heads are averaged.
_GROUPS: dict[str, list[str]] = {
    "pelvis": ["root", "pelvis.L", "pelvis.R", "spine05"],
    "left_hip": ["upperleg01.L", "upperleg02.L"],
    "right_hip": ["upperleg01.R", "upperleg02.R"],
    "spine1": ["spine04"],
    "left_knee": ["lowerleg01.L", "lowerleg02.L"],
    "right_knee": ["lowerleg01.R", "lowerleg02.R"],
    "spine2": ["spine03"],
    "left_ankle": ["foot.L"],
    "right_ankle": ["foot.R"],
    "spine3": ["spine02", "spine01"],
    "left_foot": ["toe*.L"],
    "right_foot": ["toe*.R"],
    "neck": ["neck01", "neck02", "neck03"],
    "left_collar": ["clavicle.L", "shoulder01.L"],
    "right_collar": ["clavicle.R", "shoulder01.R"],
    "head": ["head", "eye.L", "eye.R"],
    "left_shoulder": ["upperarm01.L", "upperarm02.L"],
    "right_shoulder": ["upperarm01.R", "upperarm02.R"],
    "left_elbow": ["lowerarm01.L", "lowerarm02.L"],
    "right_elbow": ["lowerarm01.R", "lowerarm02.R"],
    "left_wrist": ["wrist.L", "metacarpal*.L"],
    "right_wrist": ["wrist.R", "metacarpal*.R"],
    "left_hand": ["finger*.L"],
    "right_hand": ["finger*.R"],
}
_CENTRE_FROM: dict[str, list[str]] = {
    "left_foot": [f"toe{i}-1.L" for i in range(1, 6)],
    "right_foot": [f"toe{i}-1.R" for i in range(1, 6)],
    "left_hand": [f"finger{i}-1.L" for i in range(2, 6)],
    "right_hand": [f"finger{i}-1.R" for i in range(2, 6)],
}
AGE_RANGE = (0.55, 1.0)
GOLDEN_VERTEX_STRIDE = 5  # the golden file keeps every 5th vertex (small file, still every body part)
_REMOVE_SEGMENTS = ["mouth_cavity", "tongue", "eye_front.L", "eye_back.L", "eye_front.R", "eye_back.R"]


def log(msg: str) -> None:
    print(f"[build_body_model {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _match(label: str, pattern: str) -> bool:
    if "*" in pattern:
        head, tail = pattern.split("*")
        return label.startswith(head) and label.endswith(tail)
    return label == pattern


# ---------------------------------------------------------------- mesh clean-up


def largest_component(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    import scipy.sparse
    import scipy.sparse.csgraph

    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    g = scipy.sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    _, label = scipy.sparse.csgraph.connected_components(g, directed=False)
    used = np.unique(faces)
    counts = np.bincount(label[used])
    best = int(np.argmax(counts))
    return faces[label[faces[:, 0]] == best]


def boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """Boundary edges (a, b) appear in one face only, oriented as in that face; chain them into loops."""
    directed = {}
    for f in faces:
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            directed[(int(a), int(b))] = True
    nxt: dict[int, int] = {}
    for a, b in directed:
        if (b, a) not in directed:
            if a in nxt:
                raise RuntimeError(f"non-manifold boundary at vertex {a}")
            nxt[a] = b
    loops, seen = [], set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(loop)
    return loops


def fill_hole(loop: list[int], verts: np.ndarray) -> list[tuple[int, int, int]]:
    """Close a boundary loop by ear clipping between its own vertices (no new vertex).

    The loop runs along the boundary as the existing faces orient it, so the filling faces are
    (b, a, c)-oriented to match. Ears are clipped shortest-new-edge first, which keeps slits (the
    closed lips) and small round holes well shaped.
    """
    tris = []
    poly = list(loop)
    while len(poly) > 3:
        best, best_i = np.inf, 0
        n = len(poly)
        for i in range(n):
            a, b = verts[poly[i - 1]], verts[poly[(i + 1) % n]]
            d = float(np.linalg.norm(a - b))
            if d < best:
                best, best_i = d, i
        i = best_i
        a, b, c = poly[i - 1], poly[i], poly[(i + 1) % n]
        tris.append((b, a, c))
        poly.pop(i)
    a, b, c = poly
    tris.append((b, a, c))
    return tris


# ---------------------------------------------------------------- decimation (half-edge collapse, QEM)


def decimate(verts: np.ndarray, faces: np.ndarray, target_vertices: int, length_weight: float) -> np.ndarray:
    """Collapse edges u -> v (v keeps its position) until ``target_vertices`` remain.

    Cost = quadric error of v against u's and v's planes + ``length_weight`` · |u − v|² (favours
    short edges: even density). Link condition and a normal-flip test keep the mesh manifold and
    oriented. Ties break on vertex indices, so the result is deterministic. Returns the new faces
    (indices into ``verts``; removed vertices appear in none).
    """
    V = len(verts)
    F = [list(map(int, f)) for f in faces]
    alive_f = [True] * len(F)
    vf: list[set[int]] = [set() for _ in range(V)]
    for i, f in enumerate(F):
        for x in f:
            vf[x].add(i)
    p0, p1, p2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    nrm = np.cross(p1 - p0, p2 - p0)
    area = 0.5 * np.linalg.norm(nrm, axis=1)
    n_unit = nrm / np.maximum(2 * area, 1e-300)[:, None]
    plane = np.c_[n_unit, -np.einsum("fa,fa->f", n_unit, p0)]
    K = area[:, None, None] * plane[:, :, None] * plane[:, None, :]
    Q = np.zeros((V, 4, 4))
    for c in range(3):
        np.add.at(Q, faces[:, c], K)
    vh = np.c_[verts, np.ones(V)]
    alive_v = np.zeros(V, dtype=bool)
    alive_v[np.unique(faces)] = True
    version = [0] * V

    def neighbours(u: int) -> set[int]:
        s: set[int] = set()
        for fi in vf[u]:
            s.update(F[fi])
        s.discard(u)
        return s

    def cost(u: int, v: int) -> float:
        q = Q[u] + Q[v]
        d = verts[u] - verts[v]
        return float(vh[v] @ q @ vh[v]) + length_weight * float(d @ d)

    heap: list[tuple[float, int, int, int, int]] = []
    for u in range(V):
        if alive_v[u]:
            for v in sorted(neighbours(u)):
                heap.append((cost(u, v), u, v, 0, 0))
    heapq.heapify(heap)
    n_alive = int(alive_v.sum())
    while n_alive > target_vertices and heap:
        c, u, v, vu, vv = heapq.heappop(heap)
        if not (alive_v[u] and alive_v[v]) or version[u] != vu or version[v] != vv:
            continue
        shared = vf[u] & vf[v]
        if len(shared) != 2:
            continue
        opposite = set()
        for fi in shared:
            opposite.update(F[fi])
        opposite -= {u, v}
        if neighbours(u) & neighbours(v) != opposite:
            continue  # link condition: the collapse would pinch the surface
        ok = True
        for fi in vf[u] - shared:
            f = F[fi]
            a, b, cc = (verts[x] for x in f)
            n_old = np.cross(b - a, cc - a)
            g = [v if x == u else x for x in f]
            a, b, cc = (verts[x] for x in g)
            n_new = np.cross(b - a, cc - a)
            ln, lo = np.linalg.norm(n_new), np.linalg.norm(n_old)
            if ln < 1e-12 or float(n_new @ n_old) < 0.3 * ln * lo:
                ok = False
                break
        if not ok:
            continue
        for fi in shared:
            alive_f[fi] = False
            for x in F[fi]:
                vf[x].discard(fi)
        for fi in list(vf[u]):
            F[fi] = [v if x == u else x for x in F[fi]]
            vf[v].add(fi)
        vf[u].clear()
        alive_v[u] = False
        Q[v] += Q[u]
        n_alive -= 1
        version[v] += 1  # invalidates every queued collapse involving v; requeue v's edges
        for w in sorted(neighbours(v)):
            heapq.heappush(heap, (cost(w, v), w, v, version[w], version[v]))
            heapq.heappush(heap, (cost(v, w), v, w, version[v], version[w]))
    return np.array([F[i] for i in range(len(F)) if alive_f[i]], dtype=np.int64)


# ---------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "kinemesh_core/body_model/data/default_model.npz")
    ap.add_argument("--golden", type=Path, default=ROOT / "tests/data/body_model_golden.npz")
    ap.add_argument("--vertices", type=int, default=7000)
    ap.add_argument("--betas", type=int, default=32)
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import anny
    import torch
    from anny.face_segmentation import get_face_segmentation_mask
    from anny.models.rigged_model import RiggedModelWithLinearBlendShapes

    torch.set_grad_enabled(False)
    torch.set_num_threads(1)
    log(f"anny {anny.__version__}, torch {torch.__version__}: building the model (minutes on first run)")
    m = anny.Anny()
    if m.dtype != torch.float64:
        m = m.double()
    labels = list(m.bone_labels)
    parents_b = list(m.bone_parents)
    template = m.template_vertices.numpy().copy()  # (Vfull, 3) anny frame
    Bs = m.blendshapes.numpy().reshape(m.blendshapes.shape[0], -1, 3)  # (A, Vfull, 3)
    heads_t = m.template_bone_heads.numpy()
    heads_bs = m.bone_heads_blendshapes.numpy()  # (A, 104, 3)
    faces_full = m.faces.numpy().astype(np.int64)
    Vfull, A = template.shape[0], Bs.shape[0]
    log(f"anny mesh {Vfull} vertices, {len(faces_full)} faces, {len(labels)} bones, {A} blendshape coefficients")

    # -- outer surface
    seg_mask = get_face_segmentation_mask(m, _REMOVE_SEGMENTS).numpy().astype(bool)
    faces = largest_component(faces_full[~seg_mask], Vfull)
    log(f"outer surface: {len(faces)} faces after removing eyes, tongue and mouth cavity")
    mean_c = None  # filled below; hole filling and decimation use anny's default (mean-phenotype) rest shape
    rng = np.random.default_rng(args.seed)
    phen = rng.uniform(0.0, 1.0, (args.samples, len(m.phenotype_labels)))
    # Adults only (a capture studio's subjects): anny's age anchors are newborn -1/3, baby 0, child 1/3,
    # young 2/3, old 1; 0.55 is a teenager.
    age = list(m.phenotype_labels).index("age")
    phen[:, age] = AGE_RANGE[0] + (AGE_RANGE[1] - AGE_RANGE[0]) * phen[:, age]
    coeffs = (
        m._get_phenotype_blendshape_coefficients(
            torch.from_numpy(phen), torch.zeros(args.samples, 0, dtype=torch.float64), torch.zeros(args.samples, 0)
        )
        .numpy()
        .astype(np.float64)
    )
    mean_c = coeffs.mean(axis=0)
    rest_mean = template + np.einsum("a,avc->vc", mean_c, Bs)
    loops = boundary_loops(faces)
    added = []
    for loop in loops:
        added += fill_hole(loop, rest_mean)
    log(f"closed {len(loops)} holes (sizes {sorted(len(lp) for lp in loops)}) with {len(added)} triangles")
    faces = np.concatenate([faces, np.array(added, dtype=np.int64).reshape(-1, 3)])
    assert not boundary_loops(faces), "mesh still has holes"

    # -- decimation
    t0 = time.time()
    faces_d = decimate(rest_mean, faces, args.vertices, length_weight=0.05)
    keep = np.unique(faces_d)
    remap = -np.ones(Vfull, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    faces_k = remap[faces_d]
    log(f"decimated to {len(keep)} vertices, {len(faces_k)} faces in {time.time() - t0:.1f} s")
    assert not boundary_loops(faces_k), "decimation opened the mesh"

    # -- skeleton: groups and joint centres (as combinations of bone heads)
    group_of = np.full(len(labels), -1)
    for j, name in enumerate(SMPL_JOINT_NAMES):
        for pattern in _GROUPS[name]:
            for b, lab in enumerate(labels):
                if _match(lab, pattern):
                    assert group_of[b] < 0, f"bone {lab} in two groups"
                    group_of[b] = j
    missing = [labels[b] for b in range(len(labels)) if group_of[b] < 0]
    assert not missing, f"bones in no group: {missing}"
    for b, p in enumerate(parents_b):  # the groups must respect SMPL's tree
        if p >= 0 and group_of[p] != group_of[b]:
            assert SMPL_PARENTS[group_of[b]] == group_of[p], f"{labels[b]} -> {labels[p]} crosses groups wrongly"
    Jmap = np.zeros((24, len(labels)))
    for j, name in enumerate(SMPL_JOINT_NAMES):
        centre = _CENTRE_FROM.get(name, [_GROUPS[name][0]])
        idx = [labels.index(x) for x in centre]
        Jmap[j, idx] = 1.0 / len(idx)
    W_full = np.zeros((Vfull, 24))
    vbw, vbi = m.vertex_bone_weights.numpy(), m.vertex_bone_indices.numpy()
    for s in range(vbw.shape[1]):
        np.add.at(W_full, (np.arange(Vfull), group_of[vbi[:, s]]), vbw[:, s])
    weights = W_full[keep]
    weights /= weights.sum(axis=1, keepdims=True)

    # -- PCA in coefficient space: X(c) = template + c·Bs is linear, so the population covariance of
    # the stacked (vertices, weighted joints) is Bsᵀ Σ_c Bs; with Σ_c = L Lᵀ, SVD of Lᵀ Bs_w gives it.
    joint_w = 5.0  # joint coordinates count 5x a vertex coordinate in the PCA
    Bs_v = Bs[:, keep, :].reshape(A, -1)
    Bs_j = np.einsum("jb,abc->ajc", Jmap, heads_bs).reshape(A, -1)
    Bs_w = np.concatenate([Bs_v, joint_w * Bs_j], axis=1)
    Sigma = np.cov(coeffs, rowvar=False, bias=True)
    evals, evecs = np.linalg.eigh(Sigma)
    L = evecs * np.sqrt(np.clip(evals, 0.0, None))  # Σ = L Lᵀ
    U, S, _ = np.linalg.svd(L.T @ Bs_w, full_matrices=False)
    B = args.betas
    # Sign convention (determinism across LAPACK builds): the largest |entry| of each direction positive.
    coef_dirs = L @ U[:, :B]  # (A, B): coefficient change per unit beta
    dirs_w = coef_dirs.T @ Bs_w
    signs = np.sign(dirs_w[np.arange(B), np.argmax(np.abs(dirs_w), axis=1)])
    coef_dirs *= signs
    log(f"PCA: std of the first betas {np.round(S[:6], 4).tolist()} (weighted units), kept {B}")

    def conv(x: np.ndarray) -> np.ndarray:  # (..., 3) anny -> SMPL frame
        return x @ C_ANNY_TO_SMPL.T

    v_template = conv(template[keep] + np.einsum("a,avc->vc", mean_c, Bs[:, keep]))
    shapedirs = conv(np.einsum("ab,avc->vcb", coef_dirs, Bs[:, keep]).transpose(0, 2, 1)).transpose(0, 2, 1)
    heads_mean = heads_t + np.einsum("a,abc->bc", mean_c, heads_bs)
    J_template = conv(Jmap @ heads_mean)
    J_shapedirs = conv(np.einsum("jb,kbc->jkc", Jmap, np.einsum("ak,abc->kbc", coef_dirs, heads_bs))).transpose(0, 2, 1)

    # betas of each sample (projection onto the unit-variance basis) and the affine phenotype map
    G = Bs_w @ Bs_w.T
    proj = (coeffs - mean_c) @ G @ (coef_dirs / (S[:B] ** 2))
    X = np.c_[np.ones(args.samples), phen]
    phen_to_betas, *_ = np.linalg.lstsq(X, proj, rcond=None)
    fit_err = proj - X @ phen_to_betas
    log(
        f"betas std over samples {np.round(proj.std(axis=0)[:4], 3).tolist()}; affine phenotype fit rms {fit_err.std():.3f}"
    )

    # shape error of the truncated basis, on 300 samples (metres)
    sub = slice(0, 300)
    true_v = np.einsum("na,avc->nvc", coeffs[sub] - mean_c, Bs[:, keep])
    rec_v = np.einsum("na,avc->nvc", proj[sub] @ coef_dirs.T, Bs[:, keep])
    err = np.linalg.norm(true_v - rec_v, axis=-1)
    log(f"shape error with {B} betas: mean {err.mean() * 1e3:.2f} mm, max {err.max() * 1e3:.2f} mm")
    for b_few in (8, 16):
        rec_f = np.einsum("na,avc->nvc", proj[sub, :b_few] @ coef_dirs[:, :b_few].T, Bs[:, keep])
        err_f = np.linalg.norm(true_v - rec_f, axis=-1)
        log(f"shape error with {b_few} betas: mean {err_f.mean() * 1e3:.2f} mm, max {err_f.max() * 1e3:.2f} mm")
    r2 = 1.0 - fit_err.var(axis=0) / proj.var(axis=0)
    log(f"phenotype -> betas affine fit R² of the first 8 betas: {np.round(r2[:8], 3).tolist()}")

    # -- keypoints: anny's COCO regressor, each removed vertex's weight moved to its nearest kept vertex
    import scipy.spatial

    kp = anny.KeypointsRegressor.coco(m)
    kp_w = kp.regression_weights.numpy()  # (K, Vfull)
    tree = scipy.spatial.cKDTree(rest_mean[keep])
    _, nearest = tree.query(rest_mean)
    kp_k = np.zeros((kp_w.shape[0], len(keep)))
    for k in range(kp_w.shape[0]):
        np.add.at(kp_k[k], nearest, kp_w[k])

    model = BodyModel(
        v_template=v_template,
        shapedirs=shapedirs,
        posedirs=None,
        J_regressor=None,
        J_template=J_template,
        J_shapedirs=J_shapedirs,
        weights=weights,
        parents=np.array(SMPL_PARENTS),
        faces=faces_k,
        joint_names=SMPL_JOINT_NAMES,
        keypoint_regressor=kp_k,
        keypoint_names=tuple(kp.labels),
        up_axis="y",
        name=f"kinemesh-default (anny {anny.__version__}, {len(keep)} vertices, {B} betas)",
        phenotype_names=tuple(m.phenotype_labels),
        phenotype_to_betas=phen_to_betas,
        phenotype_default=np.where(np.arange(len(m.phenotype_labels)) == age, 0.5 * sum(AGE_RANGE), 0.5),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, args.out, float_dtype=np.float32)
    log(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)")

    # -- golden: anny's own forward pass for shapes × poses, with each group's bones moved rigidly
    from kinemesh_core.body_model import load_model

    saved = load_model(args.out)  # what users get (float32 on disk)
    g_rng = np.random.default_rng(args.seed + 1)
    n_shapes, n_poses = 3, 3
    betas_g = np.r_[np.zeros((1, B)), g_rng.normal(0, 1.0, (n_shapes - 1, B))]
    poses_g = np.zeros((n_poses, 24, 3))
    poses_g[1:] = g_rng.normal(0, 0.35, (n_poses - 1, 24, 3))
    poses_g[2, 0] = [np.pi / 2, 0.3, 0.1]
    transl_g = np.array([[0.0, 0.0, 0.0], [0.1, -0.2, 0.3], [1.0, 0.9, -0.5]])
    Cinv = np.eye(4)
    Cinv[:3, :3] = C_ANNY_TO_SMPL.T
    Cfwd = np.eye(4)
    Cfwd[:3, :3] = C_ANNY_TO_SMPL
    verts_g = np.zeros((n_shapes, n_poses, len(keep), 3))
    joints_g = np.zeros((n_shapes, n_poses, 24, 3))
    kps_g = np.zeros((n_shapes, n_poses, kp_k.shape[0], 3))
    max_err = 0.0
    for s in range(n_shapes):
        # anny's coefficients for these betas, as saved (float32 rounding of the basis included)
        c = mean_c + coef_dirs @ betas_g[s]
        rest = RiggedModelWithLinearBlendShapes.get_rest_model(m, torch.from_numpy(c[None]))
        P = rest["rest_bone_poses"][0].numpy()
        for p in range(n_poses):
            ours = forward(saved, betas_g[s], poses_g[p], transl_g[p])
            A_anny = Cinv @ ours.skinning @ Cfwd  # (24, 4, 4) group transforms in anny's frame
            D = A_anny[group_of] @ P  # world bone poses: every bone of a group moves rigidly with it
            out = RiggedModelWithLinearBlendShapes.forward(
                m, torch.from_numpy(D[None]), torch.from_numpy(c[None]), pose_parameterization="world"
            )
            v_anny = conv(out["vertices"][0].numpy())
            verts_g[s, p] = v_anny[keep]
            joints_g[s, p] = ours.joints
            kps_g[s, p] = conv(kp({"vertices": out["vertices"]})[0].numpy())
            max_err = max(max_err, float(np.abs(verts_g[s, p] - ours.vertices).max()))
    log(f"golden: our posed vertices vs anny's forward, max error {max_err:.2e} m")
    kp_err = np.linalg.norm(np.einsum("kv,spvc->spkc", saved.keypoint_regressor, verts_g) - kps_g, axis=-1)
    log(
        f"keypoints on kept vertices vs anny's regressor: mean {kp_err.mean() * 1e3:.2f} mm, max {kp_err.max() * 1e3:.2f} mm"
    )
    args.golden.parent.mkdir(parents=True, exist_ok=True)
    subset = np.arange(0, len(keep), GOLDEN_VERTEX_STRIDE)
    write_npz_deterministic(
        args.golden,
        {
            "betas": betas_g,
            "poses": poses_g,
            "transl": transl_g,
            "vertex_ids": subset,
            "vertices": verts_g[:, :, subset],
            "joints": joints_g,
            "anny_coefficients": np.stack([mean_c + coef_dirs @ b for b in betas_g]),
            "keypoints_anny": kps_g,
            "vertex_ids_in_anny": keep[subset],
            "anny_version": np.array(anny.__version__),
        },
    )
    log(f"wrote {args.golden} ({args.golden.stat().st_size / 1e6:.2f} MB)")
    # sanity: the rest pose stands where anny puts it (report for the docs)
    rest0 = forward(saved)
    lo, hi = rest0.vertices.min(axis=0), rest0.vertices.max(axis=0)
    log(f"mean shape bounds (y-up): min {np.round(lo, 3).tolist()}, max {np.round(hi, 3).tolist()}")
    _ = rotvec_to_matrix  # imported for interactive use of this script


if __name__ == "__main__":
    main()
