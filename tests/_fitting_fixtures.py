"""Shared helpers for the fitting / tracking tests: a camera ring and open3d depth rendering of a posed mesh."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.body_model import Y_UP_TO_Z_UP_MATRIX
from kinemesh_core.camera import CameraIntrinsics, kinect_v2_depth
from kinemesh_core.transforms import make_transform, matrix_to_rotvec, rotvec_to_matrix

Array = NDArray[np.float64]


def look_at(eye: Array, target: Array) -> Array:
    """T_world_camera (OpenCV axes: z toward the target, y down) for a camera at ``eye``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)


def camera_ring(n: int = 4, radius: float = 2.6, height: float = 1.6, centre: Array | None = None) -> list[Array]:
    c = np.array([0.0, 0.0, 0.0]) if centre is None else centre
    out = []
    for i in range(n):
        a = 2.0 * np.pi * i / n + 0.3
        eye = c + np.array([radius * np.cos(a), radius * np.sin(a), height])
        out.append(look_at(eye, c + np.array([0.0, 0.0, 1.0])))
    return out


def render_depth_mm(
    vertices: Array, faces: NDArray[np.int64], K: CameraIntrinsics, T_world_camera: Array
) -> NDArray[np.uint16]:
    """Noiseless z-depth (uint16 mm) of a mesh seen by a pinhole camera (open3d RaycastingScene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.int32))
    scene.add_triangles(mesh)
    rays_cam = K.pixel_grid_rays()  # (H, W, 3), z = 1
    R = T_world_camera[:3, :3]
    d_world = rays_cam @ R.T
    o = np.broadcast_to(T_world_camera[:3, 3], d_world.shape)
    rays = np.concatenate([o, d_world], axis=-1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()  # in units of the ray length: z-depth
    z = np.where(np.isfinite(hit), hit, 0.0)
    return np.round(z * 1000.0).astype(np.uint16)


def standing_root(heading: float = 0.0) -> Array:
    """Root rotation vector: y-up model turned into the z-up world, then by ``heading`` about z."""
    Rz = rotvec_to_matrix(np.array([0.0, 0.0, heading]))
    return matrix_to_rotvec(Rz @ Y_UP_TO_Z_UP_MATRIX)


def kinect() -> CameraIntrinsics:
    return kinect_v2_depth()


def standing_transl(model: object, x: float = 0.0, y: float = 0.0, pelvis_height: float | None = None) -> Array:
    """Root translation putting the pelvis above (x, y) at its rest height (feet near the floor)."""
    from kinemesh_core.body_model import rest_joints

    j0 = rest_joints(model, None)[0]  # type: ignore[arg-type]
    h = float(j0[1]) if pelvis_height is None else pelvis_height
    return np.array([x, y, h]) - j0


def exterior_vertices(model: object) -> NDArray[np.int64]:
    """Vertices of the rest mesh not buried inside another part (the synthetic model's parts overlap).

    Real body meshes are one closed surface; the synthetic model's ellipsoids intersect, and their buried
    vertices would pair with the surface of the part around them. Tests pass these ids as ``candidates``.
    """
    import open3d as o3d

    from kinemesh_core.body_model import forward

    posed = forward(model, None, None, None)  # type: ignore[arg-type]
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(posed.vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(model.faces, dtype=np.int32))  # type: ignore[attr-defined]
    scene.add_triangles(mesh)
    probe = (posed.vertices + 0.003 * posed.normals).astype(np.float32)
    occ = scene.compute_occupancy(o3d.core.Tensor(probe)).numpy()
    return np.nonzero(occ == 0)[0].astype(np.int64)


def subdivided(model: object, levels: int = 1) -> object:
    """The model with every triangle split in four ``levels`` times (midpoints; weights and blendshapes averaged).

    The surface stays the same; vertices get denser (the synthetic model's 40 mm edges are far coarser than the
    default model's ~15 mm, and point-to-plane fitting assumes the surface is near-planar between vertices).
    """
    from kinemesh_core.body_model import BodyModel

    m = model
    for _ in range(levels):
        v = m.v_template  # type: ignore[attr-defined]
        f = m.faces  # type: ignore[attr-defined]
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.reshape(3, -1).T + v.shape[0]  # (F, 3): midpoint ids of edges 01, 12, 20
        V = v.shape[0]

        def mid(a: Array, uniq: NDArray[np.int64] = uniq) -> Array:
            return np.concatenate([a, 0.5 * (a[uniq[:, 0]] + a[uniq[:, 1]])])

        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        ab, bc, ca = inv[:, 0], inv[:, 1], inv[:, 2]
        nf = np.concatenate(
            [np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)]
        )
        sd = m.shapedirs  # type: ignore[attr-defined]
        m = BodyModel(
            v_template=mid(v),
            shapedirs=mid(sd.reshape(V, -1)).reshape(-1, 3, sd.shape[2]),
            posedirs=None,
            J_regressor=None,
            J_template=m.J_template,  # type: ignore[attr-defined]
            J_shapedirs=m.J_shapedirs,  # type: ignore[attr-defined]
            weights=mid(m.weights),  # type: ignore[attr-defined]
            parents=m.parents,  # type: ignore[attr-defined]
            faces=nf.astype(np.int64),
            joint_names=m.joint_names,  # type: ignore[attr-defined]
            up_axis="y",
            name=m.name + " (subdivided)",  # type: ignore[attr-defined]
        )
    return m


#: A shirt and shorts as a per-part clothing layer, millimetres (see :func:`part_layer`).
SHIRT_AND_SHORTS = {"pelvis": 18, "spine1": 15, "spine2": 12, "spine3": 12, "left_hip": 10, "right_hip": 10}


def part_layer(model: object, mm: dict[str, float]) -> Array:
    """A clothing layer (J,) in metres from thicknesses in millimetres by joint name (others 0)."""
    names = list(model.joint_names)  # type: ignore[attr-defined]
    c = np.zeros(len(names))
    for name, v in mm.items():
        c[names.index(name)] = v / 1000
    return c
