"""Ray casting with open3d's ``RaycastingScene``: the static scene once per camera, the body per frame inside the
bounding box of its projection, back faces culled; one ray per pixel through the undistorted pixel centre
(rays have z = 1, so ``t_hit`` is already z-depth)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.transforms import invert_transform

from ._scene import StaticScene

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


def scaled(cam: CameraIntrinsics, s: float) -> CameraIntrinsics:
    """Intrinsics of the same camera rendered at ``s`` times its size (pixel-centre convention kept)."""
    if s == 1.0:
        return cam
    w, h = max(1, round(cam.width * s)), max(1, round(cam.height * s))
    sx, sy = w / cam.width, h / cam.height
    return CameraIntrinsics(
        w,
        h,
        cam.fx * sx,
        cam.fy * sy,
        (cam.cx + 0.5) * sx - 0.5,
        (cam.cy + 0.5) * sy - 0.5,
        distortion=cam.distortion,
        min_depth_m=cam.min_depth_m,
        max_depth_m=cam.max_depth_m,
    )


def vertex_normals(verts: F32, faces: NDArray[np.uint32]) -> F32:
    """Area-weighted vertex normals (V, 3), unnormalised direction is fine for interpolation (normalised here)."""
    v0 = verts[faces[:, 0]]
    fn = np.cross(verts[faces[:, 1]] - v0, verts[faces[:, 2]] - v0)
    vn = np.zeros((verts.shape[0], 3), dtype=np.float64)
    for k in range(3):
        for c in range(3):
            vn[:, c] += np.bincount(faces[:, k], weights=fn[:, c], minlength=verts.shape[0])
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    return vn.astype(np.float32)


def static_geometry_camera(scene: StaticScene, T_camera_world: F64) -> list[tuple[F32, NDArray[np.uint32], float]]:
    """Floor then boxes, in the camera frame, as (vertices, triangles, ir_albedo)."""
    out = []
    meshes = [(*scene.floor_mesh_world(), scene.floor_ir_albedo)]
    meshes += [(*b.mesh_world(), b.ir_albedo) for b in scene.boxes]
    R, t = T_camera_world[:3, :3], T_camera_world[:3, 3]
    for v, f, albedo in meshes:
        vc = np.ascontiguousarray(v @ R.T + t, dtype=np.float32)
        out.append((vc, np.ascontiguousarray(f, dtype=np.uint32), albedo))
    return out


def cast_static(scene: StaticScene, cam: CameraIntrinsics, rays: F64, T_world_cam: F64) -> dict[str, Any]:
    """Raycast the static scene through ``rays`` (H, W, 3) of a camera at ``T_world_cam``: z-depth, |cos incidence|,
    IR albedo, geometry id (0 floor, 1.. boxes, -1 miss), normals toward the camera and world points per pixel."""
    import open3d as o3d

    geo = static_geometry_camera(scene, invert_transform(T_world_cam))
    rs = o3d.t.geometry.RaycastingScene()
    for v, f, _ in geo:
        rs.add_triangles(o3d.core.Tensor.from_numpy(v), o3d.core.Tensor.from_numpy(f))
    H, W = cam.height, cam.width
    r6 = np.zeros((H, W, 6), dtype=np.float32)
    r6[..., 3:] = rays
    ans = rs.cast_rays(o3d.core.Tensor.from_numpy(r6))
    t = ans["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    gid = np.where(hit, ans["geometry_ids"].numpy().astype(np.int64), -1)
    n = ans["primitive_normals"].numpy().astype(np.float64)
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    ndotd = np.sum(n * d, axis=-1)
    cos = np.where(hit, np.abs(ndotd), 0.0)
    n_facing = n * np.where(ndotd > 0, -1.0, 1.0)[..., None]
    albedos = np.array([a for _, _, a in geo] + [0.0])
    z = np.where(hit, t, 0.0)
    p_cam = rays * z[..., None]
    p_world = p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    return {"z": z, "cos": cos, "albedo": albedos[gid], "geom": gid, "n_cam": n_facing, "p_world": p_world}


def bbox(cam: CameraIntrinsics, verts_cam: F64, pad: int = 3) -> tuple[int, int, int, int] | None:
    """Pixel window (v0, v1, u0, u1) (end exclusive) holding the projection of ``verts_cam`` (..., 3)."""
    p = verts_cam.reshape(-1, 3)
    if p.shape[0] == 0:
        return None
    if np.any(p[:, 2] < 0.05):
        return (0, cam.height, 0, cam.width)  # body at/behind the camera plane: cast everything
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    xmin, xmax, ymin, ymax = x.min(), x.max(), y.min(), y.max()
    # project the normalised-plane bounding box corners (plus edge midpoints) to be distortion-safe
    xs = np.array([xmin, xmax, xmin, xmax, 0.5 * (xmin + xmax), 0.5 * (xmin + xmax), xmin, xmax])
    ys = np.array([ymin, ymin, ymax, ymax, ymin, ymax, 0.5 * (ymin + ymax), 0.5 * (ymin + ymax)])
    if cam.has_distortion:
        uv = cam.project(np.concatenate([p, np.stack([xs, ys, np.ones_like(xs)], -1)]))
    else:
        uv = np.stack([cam.fx * xs + cam.cx, cam.fy * ys + cam.cy], axis=-1)
    u0 = int(np.floor(uv[:, 0].min())) - pad
    u1 = int(np.ceil(uv[:, 0].max())) + pad + 1
    v0 = int(np.floor(uv[:, 1].min())) - pad
    v1 = int(np.ceil(uv[:, 1].max())) + pad + 1
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, cam.width), min(v1, cam.height)
    if u1 <= u0 or v1 <= v0:
        return None
    return (v0, v1, u0, u1)


def front_faces(verts: F32, faces: NDArray[np.uint32], eyes: Sequence[F64]) -> NDArray[np.intp]:
    """Indices of the triangles facing at least one of ``eyes`` (back-face culling, halves the BVH).

    The first surface a ray meets on a closed mesh faces it, so culling the others changes no hit. The
    winding's orientation is read from the mesh's signed volume, so inward-wound meshes work too.
    """
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    a, b = v1 - v0, v2 - v0
    n = np.empty_like(a)  # a x b, written out (np.cross is 3x slower on (F, 3))
    n[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    n[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    n[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    sign = 1.0 if float(np.einsum("ij,ij->", v0, n, dtype=np.float64)) >= 0 else -1.0
    keep = np.zeros(faces.shape[0], dtype=bool)
    for eye in eyes:
        keep |= sign * np.einsum("ij,ij->i", n, v0 - eye.astype(np.float32)) < 0
    return np.flatnonzero(keep)


def body_scene(verts: F32, faces: NDArray[np.uint32], threads: int) -> Any:
    """An open3d raycasting scene of one body mesh (camera frame), built with ``threads`` threads (0: all)."""
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene(nthreads=threads)
    rs.add_triangles(o3d.core.Tensor.from_numpy(verts), o3d.core.Tensor.from_numpy(np.ascontiguousarray(faces)))
    return rs


def cast(rs: Any, origin: F64, dirs: F32, threads: int) -> dict[str, Any]:
    """Cast rays (h, w) from ``origin`` along ``dirs`` (h, w, 3) (z = 1 in the camera that owns them).

    Returns ``t`` (h, w) float32 (inf = miss; = that camera's z-depth), ``cos`` |cos incidence|, ``n``
    normals turned toward the ray (h, w, 3), ``prim`` triangle ids (h, w) and ``uv`` barycentrics (h, w, 2).
    """
    import open3d as o3d

    h, w = dirs.shape[:2]
    r6 = np.empty((h, w, 6), dtype=np.float32)
    r6[..., :3] = origin.astype(np.float32)
    r6[..., 3:] = dirs
    ans = rs.cast_rays(o3d.core.Tensor.from_numpy(r6), nthreads=threads)
    n = ans["primitive_normals"].numpy()
    ndotd = np.einsum("hwi,hwi->hw", n, dirs) / np.linalg.norm(dirs, axis=-1)
    return {
        "t": ans["t_hit"].numpy(),
        "cos": np.abs(ndotd),
        "n": n * np.where(ndotd > 0, np.float32(-1.0), np.float32(1.0))[..., None],
        "prim": ans["primitive_ids"].numpy(),
        "uv": ans["primitive_uvs"].numpy(),
    }


def body_in_camera(
    body_vertices_world: ArrayLike | None, faces: ArrayLike | None, T_camera_world: F64
) -> tuple[F32 | None, NDArray[np.uint32] | None]:
    """The sub-exposures' vertices (S, V, 3) float32 in the camera frame and the faces (F, 3) uint32, validated;
    (None, None) without a body."""
    if body_vertices_world is None or faces is None:
        return None, None
    v = np.asarray(body_vertices_world)
    if v.ndim == 2:
        v = v[None]
    if v.ndim != 3 or v.shape[-1] != 3 or v.shape[0] < 1 or v.shape[1] < 3:
        raise ValueError(f"body_vertices_world must be (V, 3) or (S, V, 3), got {np.shape(body_vertices_world)}")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer (F, 3), got {f.dtype} {f.shape}")
    if f.min() < 0 or f.max() >= v.shape[1]:
        raise ValueError(f"faces index vertices 0..{v.shape[1] - 1}, got indices {f.min()}..{f.max()}")
    if not np.all(np.isfinite(v)):
        raise ValueError("body_vertices_world contains NaN or inf")
    R, t = T_camera_world[:3, :3], T_camera_world[:3, 3]
    vc = np.ascontiguousarray(v.astype(np.float64) @ R.T + t, dtype=np.float32)
    return vc, np.ascontiguousarray(f, dtype=np.uint32)
