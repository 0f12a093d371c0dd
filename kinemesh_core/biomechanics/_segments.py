"""The body's segments, and the fitted watertight mesh split into closed segment meshes by skinning weights.

A face belongs to the segment whose model joints carry most of its skinning weight (the mean of its three
vertices' weights, summed per segment). Each segment's faces are then closed: every loop of cut edges gets a fan
of triangles around the loop's centroid, oriented so the segment stays outward-oriented. Two neighbouring
segments share a cut loop with opposite orientations, so their caps cancel and the segments' volumes add up to the
whole mesh's (exactly where a loop borders only two segments).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import connected_components

from kinemesh_core.body_model import BodyModel
from kinemesh_core.typed import Array

from ._mass import inertia_from_moments, tetra_moments

__all__ = ["SEGMENTS", "Segment", "SegmentedMesh", "segment_mesh"]


@dataclass(frozen=True)
class Segment:
    """One rigid segment: its name, the model joints whose skin it takes, the joint at its origin, its parent
    segment, the joint at its distal end (for its length; ``""`` for none) and its density (kg/m³)."""

    name: str
    joints: tuple[str, ...]
    origin: str
    parent: str
    distal: str
    density_kg_m3: float


# Densities: Dempster (1955) as tabulated by Winter, "Biomechanics and Motor Control of Human Movement"
# (4th ed., 2009, Table 4.1), g/cm³ × 1000: hand 1.16, forearm 1.13, upper arm 1.07, foot 1.10, leg 1.09,
# thigh 1.05, head and neck 1.11, trunk 1.03, pelvis 1.01.
SEGMENTS: tuple[Segment, ...] = (
    Segment("pelvis", ("pelvis",), "pelvis", "", "", 1010.0),
    Segment("torso", ("spine1", "spine2", "spine3", "left_collar", "right_collar"), "spine1", "pelvis", "neck", 1030.0),
    Segment("head", ("neck", "head"), "neck", "torso", "", 1110.0),
    Segment("femur_r", ("right_hip",), "right_hip", "pelvis", "right_knee", 1050.0),
    Segment("tibia_r", ("right_knee",), "right_knee", "femur_r", "right_ankle", 1090.0),
    Segment("foot_r", ("right_ankle", "right_foot"), "right_ankle", "tibia_r", "", 1100.0),
    Segment("femur_l", ("left_hip",), "left_hip", "pelvis", "left_knee", 1050.0),
    Segment("tibia_l", ("left_knee",), "left_knee", "femur_l", "left_ankle", 1090.0),
    Segment("foot_l", ("left_ankle", "left_foot"), "left_ankle", "tibia_l", "", 1100.0),
    Segment("humerus_r", ("right_shoulder",), "right_shoulder", "torso", "right_elbow", 1070.0),
    Segment("forearm_r", ("right_elbow",), "right_elbow", "humerus_r", "right_wrist", 1130.0),
    Segment("hand_r", ("right_wrist", "right_hand"), "right_wrist", "forearm_r", "", 1160.0),
    Segment("humerus_l", ("left_shoulder",), "left_shoulder", "torso", "left_elbow", 1070.0),
    Segment("forearm_l", ("left_elbow",), "left_elbow", "humerus_l", "left_wrist", 1130.0),
    Segment("hand_l", ("left_wrist", "left_hand"), "left_wrist", "forearm_l", "", 1160.0),
)


def _segment_of_joint(model: BodyModel) -> NDArray[np.int64]:
    """(J,) segment index of every model joint; ``ValueError`` when the model lacks a joint the segments name."""
    names = model.joint_names
    out = np.full(model.n_joints, -1, dtype=np.int64)
    for s, seg in enumerate(SEGMENTS):
        for j in seg.joints:
            if j not in names:
                raise ValueError(f"the body model has no joint {j!r}: segments need SMPL's joint names")
            out[names.index(j)] = s
    if np.any(out < 0):
        missing = [names[k] for k in np.flatnonzero(out < 0)]
        raise ValueError(f"joints {missing} belong to no segment")
    return out


@dataclass(frozen=True, eq=False)
class SegmentedMesh:
    """A mesh split into closed segments.

    face_segment : (F,) segment index of every face of the model
    triangles : (N, 3) closed segment triangles, indices into ``[vertices; loop centroids]`` (V + L rows)
    triangle_segment : (N,) segment of each triangle
    loop_average : (L, V) sparse matrix averaging each cut loop's vertices (its centroid)
    """

    face_segment: NDArray[np.int64]
    triangles: NDArray[np.int64]
    triangle_segment: NDArray[np.int64]
    loop_average: scipy.sparse.csr_matrix
    n_vertices: int

    @property
    def n_segments(self) -> int:
        return len(SEGMENTS)

    def corners(self, vertices: ArrayLike) -> Array:
        """Triangle corners (..., N, 3, 3) of the closed segments on vertices (..., V, 3)."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.shape[-2:] != (self.n_vertices, 3):
            raise ValueError(f"vertices must be (..., {self.n_vertices}, 3), got {v.shape}")
        cent = np.einsum("lv,...vc->...lc", self.loop_average.toarray(), v) if v.ndim > 2 else self.loop_average @ v
        aug = np.concatenate([v, cent], axis=-2)
        return np.asarray(aug[..., self.triangles, :], dtype=np.float64)

    def _onehot(self) -> Array:
        onehot = np.zeros((self.triangles.shape[0], self.n_segments))
        onehot[np.arange(self.triangles.shape[0]), self.triangle_segment] = 1.0
        return onehot

    def centroids(self, vertices: ArrayLike) -> tuple[Array, Array]:
        """Volume (..., S) and centroid (..., S, 3) of every closed segment on vertices (..., V, 3)."""
        v = np.asarray(vertices, dtype=np.float64)
        origin = v.mean(axis=-2, keepdims=True)
        vol, first, _ = tetra_moments(self.corners(v - origin), second=False)
        onehot = self._onehot()
        seg_vol = vol @ onehot
        seg_first = np.swapaxes(np.swapaxes(first, -1, -2) @ onehot, -1, -2)
        return seg_vol, seg_first / seg_vol[..., None] + origin

    def properties(self, vertices: ArrayLike) -> tuple[Array, Array, Array]:
        """Volume (S,), centroid (S, 3) and inertia per unit density about the centroid (S, 3, 3) of every closed
        segment on one mesh's vertices (V, 3)."""
        v = np.asarray(vertices, dtype=np.float64)
        origin = v.mean(axis=0)
        vol, first, second = tetra_moments(self.corners(v - origin))
        assert second is not None
        onehot = self._onehot()
        seg_vol = vol @ onehot
        seg_first = first.T @ onehot
        seg_second = np.einsum("nab,ns->sab", second, onehot)
        cents = np.zeros((self.n_segments, 3))
        inertia = np.zeros((self.n_segments, 3, 3))
        for s in range(self.n_segments):
            cents[s], inertia[s] = inertia_from_moments(float(seg_vol[s]), seg_first[:, s], seg_second[s])
        return seg_vol, cents + origin, inertia


def segment_mesh(model: BodyModel) -> SegmentedMesh:
    """Split the model's watertight mesh into :data:`SEGMENTS` (argmax of the faces' skinning weights per
    segment) and close every cut with a fan around each loop's centroid."""
    seg_of_joint = _segment_of_joint(model)
    faces = np.asarray(model.faces, dtype=np.int64)
    V = model.n_vertices
    S = len(SEGMENTS)
    to_seg = np.zeros((model.n_joints, S))
    to_seg[np.arange(model.n_joints), seg_of_joint] = 1.0
    face_seg = np.argmax(model.weights[faces].mean(axis=1) @ to_seg, axis=1).astype(np.int64)

    # Directed edges a->b of every face; an edge is cut when its reverse lies in another segment (or nowhere).
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    edge_face = np.repeat(np.arange(faces.shape[0]), 3)
    key = a * V + b
    rkey = b * V + a
    order = np.argsort(key)
    pos = np.searchsorted(key[order], rkey)
    pos = np.clip(pos, 0, len(key) - 1)
    found = key[order][pos] == rkey
    rev_face = np.where(found, edge_face[order][pos], -1)
    mine = face_seg[edge_face]
    cut = ~found | (face_seg[np.maximum(rev_face, 0)] != mine)

    tris: list[NDArray[np.int64]] = [faces]
    tri_seg: list[NDArray[np.int64]] = [face_seg]
    rows: list[NDArray[np.int64]] = []
    cols: list[NDArray[np.int64]] = []
    n_loops = 0
    for s in range(S):
        sel = cut & (mine == s)
        ea, eb = a[sel], b[sel]
        if ea.size == 0:
            continue
        graph = scipy.sparse.coo_matrix((np.ones(ea.size), (ea, eb)), shape=(V, V))
        _, comp = connected_components(graph, directed=False)
        verts = np.unique(np.concatenate([ea, eb]))
        loop_ids, loop_of_vert = np.unique(comp[verts], return_inverse=True)
        loop_index = {int(c): n_loops + i for i, c in enumerate(loop_ids)}
        rows.append(n_loops + loop_of_vert)
        cols.append(verts)
        centre = V + np.array([loop_index[int(c)] for c in comp[ea]], dtype=np.int64)
        tris.append(np.stack([eb, ea, centre], axis=1))  # reversed edge: the cap closes the segment outward
        tri_seg.append(np.full(ea.size, s, dtype=np.int64))
        n_loops += len(loop_ids)
    r = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
    counts = np.bincount(r, minlength=n_loops).astype(np.float64)
    avg = scipy.sparse.csr_matrix((1.0 / counts[r], (r, c)), shape=(n_loops, V))
    return SegmentedMesh(face_seg, np.concatenate(tris), np.concatenate(tri_seg), avg, V)
