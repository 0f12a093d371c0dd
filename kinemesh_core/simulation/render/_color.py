"""The colour frame: Lambert shading with a key light, per-vertex body colours, a procedural wooden floor with
light-grey marker discs, rendered at :attr:`RenderOptions.color_scale` of the full size, upscaled and JPEG-encoded."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.simulation.sensor import SensorModel
from kinemesh_core.transforms import invert_transform

from ._noise import std_normal
from ._raycast import bbox, cast, cast_static, vertex_normals
from ._scene import RenderOptions, StaticScene

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


_DEFAULT_BODY_RGB = (0.78, 0.58, 0.47)  # RGB; reversed to BGR where pixels are written
_BACKGROUND_RGB = (0.22, 0.23, 0.25)


def floor_texture(p_world: F64) -> F32:
    """Procedural wooden sports floor: planks along x (0.14 m wide) with per-plank tone, grain and seams."""
    x, y = p_world[..., 0], p_world[..., 1]
    plank = np.floor(y / 0.14)
    tone = np.modf(np.abs(np.sin(plank * 12.9898 + 78.233) * 43758.5453))[0]
    grain = 0.05 * np.sin(2 * np.pi * (x * 2.7 + 0.37 * plank)) + 0.03 * np.sin(2 * np.pi * (x * 11.0 + plank))
    seam = np.modf(np.abs(y / 0.14))[0] < 0.05
    k = (0.82 + 0.3 * tone + grain) * np.where(seam, 0.6, 1.0)
    base = np.array([0.66, 0.5, 0.33])
    return np.clip(k[..., None] * base, 0.0, 1.0).astype(np.float32)


def build_color_static(
    sensor: SensorModel,
    scene: StaticScene,
    options: RenderOptions,
    cam: CameraIntrinsics,
    T_world_color: F64,
    T_camera_world: F64,
) -> dict[str, Any]:
    """Static colour image (uint8, with a fixed sensor-noise pattern) and the colour rays in the depth frame.

    ``cam`` is the colour camera as rendered (:attr:`RenderOptions.color_scale`), ``T_world_color`` its pose.
    """
    from scipy.spatial import cKDTree

    rays = cam.pixel_grid_rays()
    st = cast_static(scene, cam, rays, T_world_color)
    H, W = cam.height, cam.width
    rgb = np.empty((H, W, 3), dtype=np.float32)
    rgb[:] = np.asarray(_BACKGROUND_RGB, dtype=np.float32)
    geom = st["geom"]
    floor = geom == 0
    tex = floor_texture(st["p_world"][floor])
    markers = scene.markers_array
    if markers.shape[0]:
        dist, _ = cKDTree(markers[:, :2]).query(st["p_world"][floor][:, :2])
        tex[dist < 0.5 * scene.marker_diameter_m] = 0.82
    light_world = np.asarray(options.light_dir_world, dtype=np.float64)
    light_world /= np.linalg.norm(light_world)
    light_color = invert_transform(T_world_color)[:3, :3] @ light_world
    shade = options.ambient + (1 - options.ambient) * np.clip(st["n_cam"] @ light_color, 0.0, 1.0)
    rgb[floor] = tex * shade[floor][:, None].astype(np.float32)
    for i, b in enumerate(scene.boxes):
        sel = geom == i + 1
        rgb[sel] = (np.asarray(b.color_rgb)[None] * shade[sel][:, None]).astype(np.float32)
    img = rgb[..., ::-1] * 255.0  # BGR, as OpenCV encodes
    sigma = sensor.noise.color_noise_sigma
    if sigma > 0:  # a fixed noise pattern on the static background; the body gets fresh noise per frame
        img = img + sigma * np.random.default_rng(0xC010).standard_normal(img.shape).astype(np.float32)
    R_dc = sensor.T_depth_color[:3, :3]
    import cv2

    rgb8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    full = sensor.color
    k: int | None = None
    if full.width % W == 0 and full.height % H == 0 and full.width // W == full.height // H:
        k = full.width // W
    full8 = rgb8 if k == 1 else cv2.resize(rgb8, (full.width, full.height), interpolation=cv2.INTER_LINEAR)
    return {
        "rgb8": rgb8,
        "full8": np.ascontiguousarray(full8),
        "k": k,
        "z": st["z"].astype(np.float32),
        "dirs_depth": np.ascontiguousarray(rays @ R_dc.T, dtype=np.float32),
        "light_depth": (T_camera_world[:3, :3] @ light_world).astype(np.float32),
    }


def render_color(
    sensor: SensorModel,
    options: RenderOptions,
    cam: CameraIntrinsics,
    cs: dict[str, Any],
    verts_depth_cam: F32 | None,
    faces_u32: NDArray[np.uint32] | None,
    central_scene: tuple[Any, NDArray[np.intp]] | None,
    vcol: F32 | None,
    rng: np.random.Generator,
) -> bytes:
    """Colour frame of the central sub-exposure, raycast in the depth camera's frame from the colour centre.

    ``cam`` is the colour camera as rendered, ``cs`` the static colour image of :func:`build_color_static`.
    """
    drawn: tuple[tuple[int, int, int, int], NDArray[np.uint8]] | None = None
    if verts_depth_cam is not None and faces_u32 is not None and central_scene is not None:
        R_dc, t_dc = sensor.T_depth_color[:3, :3], sensor.T_depth_color[:3, 3]
        v_color = (verts_depth_cam.astype(np.float64) - t_dc) @ R_dc  # colour-camera frame
        box = bbox(cam, v_color)
        if box is not None:
            v0, v1, u0, u1 = box
            rs, keep = central_scene
            hit = cast(rs, t_dc, cs["dirs_depth"][v0:v1, u0:u1], options.threads)
            sz = cs["z"][v0:v1, u0:u1]
            m = np.isfinite(hit["t"]) & ((sz <= 0) | (hit["t"] < sz))
            if np.any(m):
                tri = faces_u32[keep[hit["prim"][m].astype(np.intp)]]
                w = hit["uv"][m]
                w1, w2 = w[:, :1], w[:, 1:2]
                w0 = 1 - w1 - w2
                # smooth (Phong-interpolated) normals, turned toward the ray
                vn = vertex_normals(verts_depth_cam, faces_u32)
                n = w0 * vn[tri[:, 0]] + w1 * vn[tri[:, 1]] + w2 * vn[tri[:, 2]]
                d = cs["dirs_depth"][v0:v1, u0:u1][m]
                n *= np.where(np.einsum("ij,ij->i", n, d) > 0, -1.0, 1.0).astype(np.float32)[:, None]
                n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
                amb = np.float32(options.ambient)
                shade = amb + (1 - amb) * np.clip(n @ cs["light_depth"], 0.0, 1.0)
                if vcol is None:
                    base = np.broadcast_to(np.asarray(_DEFAULT_BODY_RGB, dtype=np.float32), (int(m.sum()), 3))
                else:
                    base = w0 * vcol[tri[:, 0]] + w1 * vcol[tri[:, 1]] + w2 * vcol[tri[:, 2]]
                px = base[:, ::-1] * (255.0 * shade)[:, None]  # RGB -> BGR
                sigma = sensor.noise.color_noise_sigma
                if sigma > 0:
                    px = px + np.float32(sigma) * std_normal(rng, px.shape)
                win = cs["rgb8"][v0:v1, u0:u1].copy()
                win[m] = np.clip(np.rint(px), 0, 255).astype(np.uint8)
                drawn = (box, win)
    return encode_color(cs, sensor.color, options.jpeg_quality, drawn)


def encode_color(
    cs: dict[str, Any],
    full: CameraIntrinsics,
    jpeg_quality: int,
    drawn: tuple[tuple[int, int, int, int], NDArray[np.uint8]] | None,
) -> bytes:
    """Upscale to the colour camera's size (``full``) and JPEG-encode, touching only the body's window per frame.

    The upscaled static image is cached; with an integer scale factor only the window (plus 2 px of
    context) is upscaled, pasted into the cache for the encoder, and restored — bit-identical to upscaling
    the whole composite, and cheaper.
    """
    import cv2

    params = [int(cv2.IMWRITE_JPEG_QUALITY), jpeg_quality]
    full8: NDArray[np.uint8] = cs["full8"]
    k: int | None = cs["k"]
    if drawn is None:
        ok, buf = cv2.imencode(".jpg", full8, params)
    elif k is None:  # non-integer scale: compose and upscale the whole image
        (v0, v1, u0, u1), win = drawn
        img = cs["rgb8"].copy()
        img[v0:v1, u0:u1] = win
        ok, buf = cv2.imencode(
            ".jpg", cv2.resize(img, (full.width, full.height), interpolation=cv2.INTER_LINEAR), params
        )
    else:
        (v0, v1, u0, u1), win = drawn
        small: NDArray[np.uint8] = cs["rgb8"]
        h, w = small.shape[:2]
        pv0, pv1, pu0, pu1 = max(v0 - 2, 0), min(v1 + 2, h), max(u0 - 2, 0), min(u1 + 2, w)
        src = small[pv0:pv1, pu0:pu1].copy()
        src[v0 - pv0 : v1 - pv0, u0 - pu0 : u1 - pu0] = win
        if k > 1:
            size = ((pu1 - pu0) * k, (pv1 - pv0) * k)
            src = np.asarray(cv2.resize(src, size, interpolation=cv2.INTER_LINEAR), dtype=np.uint8)
        patch = src[(v0 - pv0) * k : (v1 - pv0) * k, (u0 - pu0) * k : (u1 - pu0) * k]
        region = (slice(v0 * k, v1 * k), slice(u0 * k, u1 * k))
        saved = full8[region].copy()
        full8[region] = patch
        try:
            ok, buf = cv2.imencode(".jpg", full8, params)
        finally:
            full8[region] = saved
    if not ok:
        raise RuntimeError("cv2.imencode failed to encode the colour frame as JPEG")
    return bytes(buf.tobytes())
