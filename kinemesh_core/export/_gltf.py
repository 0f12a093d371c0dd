"""glTF 2.0 binary (GLB): the athlete's mesh skinned to the skeleton, with the take as an animation.

* glTF is y-up with metres. A root node ``kinemesh_world`` rotates Kinemesh's z-up world into y-up; the
  skeleton's root joint node carries the studio placement (``rest_joint_0 + transl``) and ``pose[0]``.
* The mesh is the shaped rest mesh with the (static) deformation offsets baked along the rest normals,
  skinned with the model's four largest weights per vertex (renormalised), as glTF allows four.
* Rotations are sampled at the take's rate with LINEAR interpolation (slerp in glTF).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from ..body_model import BodyModel, rest_joints, shaped_vertices, vertex_normals
from ..transforms import matrix_to_rotvec, quat_wxyz_to_xyzw, rotvec_to_quat_wxyz
from ._bvh import Z_UP_TO_Y_UP
from ._common import writable


def _top4(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = np.argsort(-weights, axis=1)[:, :4]
    w = np.take_along_axis(weights, idx, axis=1)
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
    return idx.astype(np.uint16), w.astype(np.float32)


def write_glb(
    path: str | Path,
    model: BodyModel,
    betas: ArrayLike | None,
    poses: ArrayLike,
    transl: ArrayLike,
    times_s: ArrayLike,
    *,
    offsets: ArrayLike | None = None,
) -> Path:
    """Write a skinned, animated GLB. poses (T, J, 3), transl (T, 3), times_s (T,), offsets (V,) metres."""
    import pygltflib as g

    p = np.asarray(poses, dtype=np.float64)
    tr = np.asarray(transl, dtype=np.float64)
    t = np.asarray(times_s, dtype=np.float64)
    J, V = model.n_joints, model.n_vertices
    if p.ndim != 3 or p.shape[1:] != (J, 3):
        raise ValueError(f"poses must have shape (T, {J}, 3), got {p.shape}")
    if tr.shape != (p.shape[0], 3) or t.shape != (p.shape[0],):
        raise ValueError(f"transl must be ({p.shape[0]}, 3) and times_s ({p.shape[0]},)")
    if p.shape[0] > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("times_s must be strictly increasing")
    rest_v = shaped_vertices(model, betas)
    if offsets is not None:
        d = np.asarray(offsets, dtype=np.float64)
        if d.shape != (V,):
            raise ValueError(f"offsets must have shape ({V},), got {d.shape}")
        rest_v = rest_v + d[:, None] * vertex_normals(rest_v, model.faces)
    rest_j = rest_joints(model, betas)
    normals = vertex_normals(rest_v, model.faces)
    joints_idx, weights = _top4(model.weights)

    blob = bytearray()
    views: list[g.BufferView] = []
    accessors: list[g.Accessor] = []

    def add(data: np.ndarray, ctype: int, atype: str, target: int | None = None, minmax: bool = False) -> int:
        raw = np.ascontiguousarray(data).tobytes()
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(raw), target=target))
        blob.extend(raw)
        flat = data.reshape(data.shape[0], -1)
        acc = g.Accessor(bufferView=len(views) - 1, componentType=ctype, count=int(data.shape[0]), type=atype)
        if minmax:
            acc.min = [float(x) for x in flat.min(axis=0)]
            acc.max = [float(x) for x in flat.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    a_pos = add(rest_v.astype(np.float32), g.FLOAT, g.VEC3, g.ARRAY_BUFFER, minmax=True)
    a_nrm = add(normals.astype(np.float32), g.FLOAT, g.VEC3, g.ARRAY_BUFFER)
    a_jnt = add(joints_idx, g.UNSIGNED_SHORT, g.VEC4, g.ARRAY_BUFFER)
    a_wgt = add(weights, g.FLOAT, g.VEC4, g.ARRAY_BUFFER)
    a_idx = add(model.faces.astype(np.uint32).reshape(-1), g.UNSIGNED_INT, g.SCALAR, g.ELEMENT_ARRAY_BUFFER, True)
    ibm = np.tile(np.eye(4, dtype=np.float32), (J, 1, 1))
    ibm[:, :3, 3] = -rest_j
    # glTF matrices are column-major.
    a_ibm = add(np.transpose(ibm, (0, 2, 1)).reshape(J, 16), g.FLOAT, g.MAT4)

    # Nodes: 0 = world root, 1..J = joints, J+1 = mesh.
    nodes: list[g.Node] = []
    world_q = quat_wxyz_to_xyzw(rotvec_to_quat_wxyz(matrix_to_rotvec(Z_UP_TO_Y_UP)))
    nodes.append(g.Node(name="kinemesh_world", rotation=[float(x) for x in world_q], children=[1]))
    quats = quat_wxyz_to_xyzw(rotvec_to_quat_wxyz(p)).astype(np.float32)  # (T, J, 4) xyzw
    for k in range(J):
        parent = int(model.parents[k])
        trans = rest_j[k] + tr[0] if parent < 0 else rest_j[k] - rest_j[parent]
        kids = [c + 1 for c in range(J) if int(model.parents[c]) == k]
        nodes.append(
            g.Node(
                name=model.joint_names[k],
                translation=[float(x) for x in trans],
                rotation=[float(x) for x in quats[0, k]],
                children=kids,
            )
        )
    nodes.append(g.Node(name="body", mesh=0, skin=0))

    a_time = add((t - t[0]).astype(np.float32), g.FLOAT, g.SCALAR, minmax=True)
    samplers: list[g.AnimationSampler] = []
    channels: list[g.AnimationChannel] = []
    for k in range(J):
        a_rot = add(np.ascontiguousarray(quats[:, k]), g.FLOAT, g.VEC4)
        samplers.append(g.AnimationSampler(input=a_time, output=a_rot, interpolation="LINEAR"))
        channels.append(
            g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=k + 1, path="rotation"))
        )
    a_tr = add((rest_j[0] + tr).astype(np.float32), g.FLOAT, g.VEC3)
    samplers.append(g.AnimationSampler(input=a_time, output=a_tr, interpolation="LINEAR"))
    channels.append(
        g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=1, path="translation"))
    )

    gltf = g.GLTF2(
        asset=g.Asset(generator="kinemesh", version="2.0"),
        scene=0,
        scenes=[g.Scene(nodes=[0, J + 1])],
        nodes=nodes,
        meshes=[
            g.Mesh(
                name="athlete",
                primitives=[
                    g.Primitive(
                        attributes=g.Attributes(POSITION=a_pos, NORMAL=a_nrm, JOINTS_0=a_jnt, WEIGHTS_0=a_wgt),
                        indices=a_idx,
                    )
                ],
            )
        ],
        skins=[g.Skin(name="skeleton", joints=list(range(1, J + 1)), skeleton=1, inverseBindMatrices=a_ibm)],
        animations=[g.Animation(name="take", samplers=samplers, channels=channels)],
        accessors=accessors,
        bufferViews=views,
        buffers=[g.Buffer(byteLength=len(blob))],
    )
    gltf.set_binary_blob(bytes(blob))
    out = writable(path)
    gltf.save_binary(str(out))
    return out
