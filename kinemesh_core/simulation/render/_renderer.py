"""Render what a virtual RGB-D sensor sees: depth (uint16 mm), IR (uint16) and a JPEG colour frame.

The scene is a floor (z = 0) carrying retro-reflective markers, optional static boxes, and one body mesh per
frame. Rendering uses open3d's ``RaycastingScene`` with one ray per pixel through the undistorted pixel centre
(rays have z = 1, so ``t_hit`` is already z-depth, the convention of ``docs/conventions.md``).

What a frame contains (see :class:`~kinemesh_core.simulation.sensor.NoiseModel` for every parameter):

* **depth** — true z-depth + axial noise ``sigma(z, theta)`` + the unit's bias, quantised to mm; flying pixels
  (depths between foreground and background) along depth edges; 0 where the incidence is grazing, the depth
  is outside the sensor's range, the IR amplitude is too low, on most saturated marker pixels (the others are
  biased away from the sensor), and where sub-exposures disagree and phase unwrapping "fails";
* **motion blur** — a frame integrates ``S`` sub-exposures (the caller passes ``(S, V, 3)`` vertex sets): where
  they agree the depth is their mean, where they disagree the pixel gets an intermediate depth or none;
* **IR** — active illumination ``gain * albedo * cos(theta) / range^2`` with a vignetting fall-off, shot and
  read noise, plus retro-reflective markers rendered with exact sub-pixel area coverage (8x8 supersampling),
  blurred by a small optical PSF and clipped at the saturation level (bright saturated blobs);
* **colour** — from the colour camera (``T_world_camera @ T_depth_color``): Lambert shading with a key light,
  per-vertex body colours, a procedural wooden floor with light-grey marker discs; optionally rendered at
  ``color_scale`` of the full size and upscaled, then JPEG-encoded.

The static part (floor, markers, boxes) is raycast once per :class:`FrameRenderer`; per frame only the body is
raycast, and only inside the bounding box of its projection. open3d holds the GIL: render in worker processes
with :class:`RenderPool` (each worker builds its renderers once from picklable :class:`RendererSpec`).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.simulation.sensor import SensorModel, axial_sigma_m
from kinemesh_core.transforms import invert_transform

__all__ = [
    "Box",
    "FrameRenderer",
    "RenderJob",
    "RenderOptions",
    "RenderPool",
    "RenderedFrame",
    "RendererSpec",
    "StaticScene",
    "render_job",
]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

_NORMAL_BANK: list[F32] = []


def _std_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> F32:
    """Standard-normal float32 samples of ``shape``: a slice at a random offset of a fixed 4M-sample bank.

    Drawing 217k fresh normals costs ~2 ms, a quarter of a frame; a slice costs ~0. Each frame's samples are
    still N(0, 1) and independent across pixels; only far-apart frames may reuse values at shifted pixels.
    """
    if not _NORMAL_BANK:
        _NORMAL_BANK.append(np.random.default_rng(0x6A55).standard_normal(1 << 22, dtype=np.float32))
    bank = _NORMAL_BANK[0]
    n = int(np.prod(shape))
    if n > bank.size:
        return rng.standard_normal(shape, dtype=np.float32)
    off = int(rng.integers(0, bank.size - n + 1))
    return bank[off : off + n].reshape(shape)


def _vertex_normals(verts: F32, faces: NDArray[np.uint32]) -> F32:
    """Area-weighted vertex normals (V, 3), unnormalised direction is fine for interpolation (normalised here)."""
    v0 = verts[faces[:, 0]]
    fn = np.cross(verts[faces[:, 1]] - v0, verts[faces[:, 2]] - v0)
    vn = np.zeros((verts.shape[0], 3), dtype=np.float64)
    for k in range(3):
        for c in range(3):
            vn[:, c] += np.bincount(faces[:, k], weights=fn[:, c], minlength=verts.shape[0])
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    return vn.astype(np.float32)


_DEFAULT_BODY_RGB = (0.78, 0.58, 0.47)  # RGB; reversed to BGR where pixels are written
_BACKGROUND_RGB = (0.22, 0.23, 0.25)


@dataclass(frozen=True)
class Box:
    """A static box standing in the scene (clutter, a plinth, a test target).

    ``center_world`` is the box centre, ``size_m`` its extent along its own x, y, z; ``yaw_rad`` turns it about z.
    """

    center_world: tuple[float, float, float]
    size_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    ir_albedo: float = 0.5
    color_rgb: tuple[float, float, float] = (0.55, 0.6, 0.7)

    def __post_init__(self) -> None:
        if len(self.center_world) != 3 or len(self.size_m) != 3:
            raise ValueError(f"Box needs 3 centre and 3 size values, got {self.center_world}, {self.size_m}")
        if min(self.size_m) <= 0:
            raise ValueError(f"Box.size_m must be positive, got {self.size_m}")

    def mesh_world(self) -> tuple[F64, NDArray[np.int64]]:
        """Vertices (8, 3) and triangles (12, 3) with outward winding."""
        sx, sy, sz = (0.5 * s for s in self.size_m)
        corners = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        v = corners @ R.T + np.asarray(self.center_world, dtype=np.float64)
        # corner index = 4*ix + 2*iy + iz
        f = np.array(
            [
                [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # -x, +x
                [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # -y, +y
                [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],  # -z, +z
            ],
            dtype=np.int64,
        )  # fmt: skip
        return v, f


@dataclass(frozen=True)
class StaticScene:
    """Everything that does not move: a finite floor at z = 0, retro-reflective floor markers, boxes.

    Markers are flat discs of ``marker_diameter_m`` flush with the floor, centred at ``markers_world``
    (a tuple of (x, y, z) with z = 0; build it from a :class:`~kinemesh_core.marker_grid.MarkerGrid` with
    :meth:`from_marker_grid`). The floor is a ``floor_size_m`` square centred at ``floor_center_xy``.
    """

    floor_size_m: float = 12.0
    floor_center_xy: tuple[float, float] = (1.5, 1.5)
    floor_ir_albedo: float = 0.35
    markers_world: tuple[tuple[float, float, float], ...] = ()
    marker_diameter_m: float = 0.04
    boxes: tuple[Box, ...] = ()

    def __post_init__(self) -> None:
        if not self.floor_size_m > 0:
            raise ValueError(f"StaticScene.floor_size_m must be positive, got {self.floor_size_m}")
        if not self.marker_diameter_m > 0:
            raise ValueError(f"StaticScene.marker_diameter_m must be positive, got {self.marker_diameter_m}")
        for m in self.markers_world:
            if len(m) != 3 or abs(m[2]) > 1e-9:
                raise ValueError(f"markers must be (x, y, 0) points on the floor, got {m}")

    @classmethod
    def from_marker_grid(
        cls, grid: MarkerGrid, *, boxes: Sequence[Box] = (), floor_size_m: float = 12.0, floor_ir_albedo: float = 0.35
    ) -> StaticScene:
        """Floor centred on the grid, markers at ``grid.all_points_world()`` with the grid's diameter."""
        pts = grid.all_points_world()
        c = grid.centre_world
        return cls(
            floor_size_m=floor_size_m,
            floor_center_xy=(float(c[0]), float(c[1])),
            floor_ir_albedo=floor_ir_albedo,
            markers_world=tuple((float(p[0]), float(p[1]), 0.0) for p in pts),
            marker_diameter_m=grid.marker_diameter_m,
            boxes=tuple(boxes),
        )

    @property
    def markers_array(self) -> F64:
        """Marker centres (N, 3)."""
        return np.asarray(self.markers_world, dtype=np.float64).reshape(-1, 3)

    def floor_mesh_world(self) -> tuple[F64, NDArray[np.int64]]:
        h = 0.5 * self.floor_size_m
        cx, cy = self.floor_center_xy
        v = np.array([[cx - h, cy - h, 0.0], [cx + h, cy - h, 0.0], [cx + h, cy + h, 0.0], [cx - h, cy + h, 0.0]])
        return v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)


@dataclass(frozen=True)
class RenderOptions:
    """Rendering choices that are not sensor physics.

    ``color_scale`` renders the colour image at that fraction of the colour camera's size and upscales it
    (1.0 = full 1920x1080 raycast). ``light_dir_world`` points from the scene toward the key light.
    ``threads`` is open3d's thread count for building and casting (0 = all cores; :class:`RenderPool` workers
    use 1 so that the processes do not oversubscribe the cores).
    """

    color_scale: float = 0.5
    jpeg_quality: int = 90
    marker_supersample: int = 8
    light_dir_world: tuple[float, float, float] = (0.35, -0.45, 0.82)
    ambient: float = 0.35
    psf_sigma_px: float = 0.6
    body_ir_albedo: float = 0.6
    threads: int = 0

    def __post_init__(self) -> None:
        if not 0.05 <= self.color_scale <= 1.0:
            raise ValueError(f"RenderOptions.color_scale must be in [0.05, 1], got {self.color_scale}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"RenderOptions.jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
        if self.marker_supersample < 1:
            raise ValueError(f"RenderOptions.marker_supersample must be >= 1, got {self.marker_supersample}")


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """One simulated sensor frame.

    Attributes
    ----------
    depth_mm : (H, W) uint16 z-depth in millimetres, 0 = invalid (what the sensor reports).
    ir : (H, W) uint16 IR amplitude (pixel-aligned with depth).
    color_jpeg : JPEG bytes of the colour camera's frame, or None when not rendered.
    depth_true_m : (H, W) float32 noiseless z-depth of the central sub-exposure, 0 where no surface; None when
        a :class:`RenderPool` job asked not to return it.
    body_mask : (H, W) bool, pixels where the body is the nearest surface (central sub-exposure); None likewise.
    """

    depth_mm: NDArray[np.uint16]
    ir: NDArray[np.uint16]
    color_jpeg: bytes | None
    depth_true_m: F32 | None
    body_mask: NDArray[np.bool_] | None


def _scaled(cam: CameraIntrinsics, s: float) -> CameraIntrinsics:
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


def _floor_texture(p_world: F64) -> F32:
    """Procedural wooden sports floor: planks along x (0.14 m wide) with per-plank tone, grain and seams."""
    x, y = p_world[..., 0], p_world[..., 1]
    plank = np.floor(y / 0.14)
    tone = np.modf(np.abs(np.sin(plank * 12.9898 + 78.233) * 43758.5453))[0]
    grain = 0.05 * np.sin(2 * np.pi * (x * 2.7 + 0.37 * plank)) + 0.03 * np.sin(2 * np.pi * (x * 11.0 + plank))
    seam = np.modf(np.abs(y / 0.14))[0] < 0.05
    k = (0.82 + 0.3 * tone + grain) * np.where(seam, 0.6, 1.0)
    base = np.array([0.66, 0.5, 0.33])
    return np.clip(k[..., None] * base, 0.0, 1.0).astype(np.float32)


class FrameRenderer:
    """Renders frames of one sensor at a fixed pose.

    Parameters
    ----------
    sensor : the unit (intrinsics, colour-camera offset, noise, bias).
    T_world_camera : (4, 4) pose of its depth camera.
    scene : the static scene (built once here, in the depth and the colour camera).
    options : :class:`RenderOptions`.
    """

    def __init__(
        self,
        sensor: SensorModel,
        T_world_camera: ArrayLike,
        scene: StaticScene,
        options: RenderOptions | None = None,
    ) -> None:
        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_camera must be a finite (4, 4) matrix, got shape {T.shape}")
        if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) or np.linalg.det(T[:3, :3]) < 0:
            raise ValueError("T_world_camera must be a rigid transform (orthonormal rotation, det +1)")
        self.sensor = sensor
        self.scene = scene
        self.options = options if options is not None else RenderOptions()
        self.T_world_camera = T
        self.T_camera_world = invert_transform(T)
        self.T_world_color = T @ sensor.T_depth_color
        self.T_color_world = invert_transform(self.T_world_color)
        cam = sensor.depth
        noise = sensor.noise
        self._rays = np.ascontiguousarray(cam.pixel_grid_rays())  # (H, W, 3) float64, z = 1
        self._rays32 = self._rays.astype(np.float32)
        self._ray_norm = np.linalg.norm(self._rays, axis=-1).astype(np.float32)
        self._jitter_scale = (noise.lateral_sigma_px / np.array([cam.fx, cam.fy])).astype(np.float32)
        st = self._cast_static(cam, self._rays, self.T_world_camera)
        self._static_z = st["z"].astype(np.float32)
        self._static_cos = st["cos"].astype(np.float32)
        self._static_albedo = st["albedo"].astype(np.float32)
        self._static_ir = self._ir_amplitude(self._static_z, self._static_cos, self._static_albedo, self._ray_norm)
        theta = np.arccos(np.clip(st["cos"], 0.0, 1.0))
        self._static_sigma = axial_sigma_m(noise, st["z"], theta).astype(np.float32)
        self._coverage = self._marker_coverage(cam, st["geom"])
        self._marker_ir = self._marker_radiance().astype(np.float32)
        # ToF pixels that a marker covers, or that its bloom saturates, carry unreliable depth
        saturated = self._marker_ir + self._static_ir >= noise.ir_saturation
        self._marker_idx = np.flatnonzero((self._coverage > 0.3) | saturated)
        self._cos_max = np.float32(np.cos(np.radians(noise.max_incidence_deg)))
        self._color_cam = _scaled(sensor.color, self.options.color_scale)
        self._color_static: dict[str, Any] | None = None  # built on the first colour frame

    def prepare_color(self) -> None:
        """Build the static colour image now (otherwise the first colour frame does it, ~0.5-1 s)."""
        if self._color_static is None:
            self._color_static = self._build_color_static()

    # ------------------------------------------------------------------ static part
    def _static_geometry_camera(self, T_camera_world: F64) -> list[tuple[F32, NDArray[np.uint32], float]]:
        """Floor then boxes, in the camera frame, as (vertices, triangles, ir_albedo)."""
        out = []
        meshes = [(*self.scene.floor_mesh_world(), self.scene.floor_ir_albedo)]
        meshes += [(*b.mesh_world(), b.ir_albedo) for b in self.scene.boxes]
        R, t = T_camera_world[:3, :3], T_camera_world[:3, 3]
        for v, f, albedo in meshes:
            vc = np.ascontiguousarray(v @ R.T + t, dtype=np.float32)
            out.append((vc, np.ascontiguousarray(f, dtype=np.uint32), albedo))
        return out

    def _cast_static(self, cam: CameraIntrinsics, rays: F64, T_world_cam: F64) -> dict[str, Any]:
        import open3d as o3d

        geo = self._static_geometry_camera(invert_transform(T_world_cam))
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

    def _ir_amplitude(self, z: F32, cos: F32, albedo: F32, ray_norm: F32) -> F32:
        """Active illumination: gain * albedo * cos / range^2, with a cos^2 (1/|ray|^2) illuminator fall-off."""
        r2 = (z * ray_norm) ** 2 * ray_norm**2
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.float32(self.sensor.noise.ir_gain) * albedo * cos / r2
        return np.where(z > 0, a, np.float32(0.0)).astype(np.float32)

    def _marker_coverage(self, cam: CameraIntrinsics, geom: NDArray[np.int64]) -> F64:
        """Fraction (H, W) of each pixel's area covered by a marker disc, by N x N supersampling per pixel."""
        H, W = cam.height, cam.width
        cov = np.zeros((H, W))
        markers = self.scene.markers_array
        if markers.shape[0] == 0:
            return cov
        r = 0.5 * self.scene.marker_diameter_m
        R_wc, o_w = self.T_world_camera[:3, :3], self.T_world_camera[:3, 3]
        if o_w[2] <= 0:
            return cov
        n_ss = self.options.marker_supersample
        offs = (np.arange(n_ss) + 0.5) / n_ss - 0.5
        ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=-1) * r
        for m in markers:
            pc = (np.concatenate([m[None], m + ring]) - self.T_world_camera[:3, 3]) @ R_wc
            if np.any(pc[:, 2] <= cam.min_depth_m * 0.5):
                continue
            uv = cam.project(pc)
            u0, v0 = np.floor(uv.min(axis=0) - 1.5).astype(int)
            u1, v1 = np.ceil(uv.max(axis=0) + 1.5).astype(int)
            u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W - 1), min(v1, H - 1)
            if u1 < u0 or v1 < v0:
                continue
            uu, vv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
            su = uu[..., None, None] + offs[None, None, None, :]
            sv = vv[..., None, None] + offs[None, None, :, None]
            su, sv = np.broadcast_arrays(su, sv)
            rays = cam.pixel_rays(np.stack([su, sv], axis=-1))
            d_w = rays @ R_wc.T
            with np.errstate(divide="ignore", invalid="ignore"):
                s = -o_w[2] / d_w[..., 2]
            p = o_w[:2] + s[..., None] * d_w[..., :2]
            inside = (s > 0) & (np.sum((p - m[:2]) ** 2, axis=-1) < r * r)
            frac = inside.reshape(*uu.shape, -1).mean(axis=-1)
            on_floor = geom[v0 : v1 + 1, u0 : u1 + 1] == 0
            win = cov[v0 : v1 + 1, u0 : u1 + 1]
            np.maximum(win, np.where(on_floor, frac, 0.0), out=win)
        return cov

    def _marker_radiance(self) -> F64:
        """Retro-reflected IR (H, W) of the markers, blurred by the optics' PSF (core + faint halo)."""
        import cv2

        cov = self._coverage
        if not np.any(cov > 0):
            return np.zeros_like(cov)
        rng2 = (self._static_z.astype(np.float64) * self._ray_norm) ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            # Retro-reflective sheeting returns light toward the source almost regardless of incidence
            # (mild sqrt(cos) fall-off), hence far brighter than the diffuse floor.
            rad = self.sensor.noise.marker_gain * cov * np.sqrt(self._static_cos) / np.where(rng2 > 0, rng2, np.inf)
        rad = np.where(cov > 0, rad, 0.0).astype(np.float32)
        s = self.options.psf_sigma_px
        if s > 0:
            core = cv2.GaussianBlur(rad, (0, 0), s, borderType=cv2.BORDER_CONSTANT)
            halo = cv2.GaussianBlur(rad, (0, 0), 4 * s, borderType=cv2.BORDER_CONSTANT)
            rad = 0.95 * core + 0.05 * halo
        return rad.astype(np.float64)

    def _build_color_static(self) -> dict[str, Any]:
        """Static colour image (uint8, with a fixed sensor-noise pattern) and the colour rays in the depth frame."""
        from scipy.spatial import cKDTree

        cam = self._color_cam
        rays = cam.pixel_grid_rays()
        st = self._cast_static(cam, rays, self.T_world_color)
        H, W = cam.height, cam.width
        rgb = np.empty((H, W, 3), dtype=np.float32)
        rgb[:] = np.asarray(_BACKGROUND_RGB, dtype=np.float32)
        geom = st["geom"]
        floor = geom == 0
        tex = _floor_texture(st["p_world"][floor])
        markers = self.scene.markers_array
        if markers.shape[0]:
            dist, _ = cKDTree(markers[:, :2]).query(st["p_world"][floor][:, :2])
            tex[dist < 0.5 * self.scene.marker_diameter_m] = 0.82
        light_world = np.asarray(self.options.light_dir_world, dtype=np.float64)
        light_world /= np.linalg.norm(light_world)
        light_color = self.T_color_world[:3, :3] @ light_world
        shade = self.options.ambient + (1 - self.options.ambient) * np.clip(st["n_cam"] @ light_color, 0.0, 1.0)
        rgb[floor] = tex * shade[floor][:, None].astype(np.float32)
        for i, b in enumerate(self.scene.boxes):
            sel = geom == i + 1
            rgb[sel] = (np.asarray(b.color_rgb)[None] * shade[sel][:, None]).astype(np.float32)
        img = rgb[..., ::-1] * 255.0  # BGR, as OpenCV encodes
        sigma = self.sensor.noise.color_noise_sigma
        if sigma > 0:  # a fixed noise pattern on the static background; the body gets fresh noise per frame
            img = img + sigma * np.random.default_rng(0xC010).standard_normal(img.shape).astype(np.float32)
        R_dc = self.sensor.T_depth_color[:3, :3]
        import cv2

        rgb8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        full = self.sensor.color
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
            "light_depth": (self.T_camera_world[:3, :3] @ light_world).astype(np.float32),
        }

    # ------------------------------------------------------------------ per frame
    @staticmethod
    def _bbox(cam: CameraIntrinsics, verts_cam: F64, pad: int = 3) -> tuple[int, int, int, int] | None:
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

    @staticmethod
    def _front_faces(verts: F32, faces: NDArray[np.uint32], eyes: Sequence[F64]) -> NDArray[np.intp]:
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

    def _body_scene(self, verts: F32, faces: NDArray[np.uint32]) -> Any:
        import open3d as o3d

        rs = o3d.t.geometry.RaycastingScene(nthreads=self.options.threads)
        rs.add_triangles(o3d.core.Tensor.from_numpy(verts), o3d.core.Tensor.from_numpy(np.ascontiguousarray(faces)))
        return rs

    def _cast(self, rs: Any, origin: F64, dirs: F32) -> dict[str, Any]:
        """Cast rays (h, w) from ``origin`` along ``dirs`` (h, w, 3) (z = 1 in the camera that owns them).

        Returns ``t`` (h, w) float32 (inf = miss; = that camera's z-depth), ``cos`` |cos incidence|, ``n``
        normals turned toward the ray (h, w, 3), ``prim`` triangle ids (h, w) and ``uv`` barycentrics (h, w, 2).
        """
        import open3d as o3d

        h, w = dirs.shape[:2]
        r6 = np.empty((h, w, 6), dtype=np.float32)
        r6[..., :3] = origin.astype(np.float32)
        r6[..., 3:] = dirs
        ans = rs.cast_rays(o3d.core.Tensor.from_numpy(r6), nthreads=self.options.threads)
        n = ans["primitive_normals"].numpy()
        ndotd = np.einsum("hwi,hwi->hw", n, dirs) / np.linalg.norm(dirs, axis=-1)
        return {
            "t": ans["t_hit"].numpy(),
            "cos": np.abs(ndotd),
            "n": n * np.where(ndotd > 0, np.float32(-1.0), np.float32(1.0))[..., None],
            "prim": ans["primitive_ids"].numpy(),
            "uv": ans["primitive_uvs"].numpy(),
        }

    def render(
        self,
        body_vertices_world: ArrayLike | None,
        faces: ArrayLike | None,
        *,
        rng: np.random.Generator,
        with_color: bool = True,
        vertex_colors: ArrayLike | None = None,
    ) -> RenderedFrame:
        """Render one frame.

        Parameters
        ----------
        body_vertices_world : (S, V, 3) vertex sets of the S sub-exposures (in time order), or (V, 3) for one;
            None (or ``faces`` None) renders the static scene only. The ideal sensor uses only the central set
            (no motion blur); the colour frame always shows the central set.
        faces : (F, 3) triangle indices into the vertices (a closed, consistently wound surface).
        rng : the only source of randomness (same state -> same frame).
        with_color : also render and JPEG-encode the colour frame.
        vertex_colors : (V, 3) body colours in [0, 1] for the colour frame (default: one skin tone).
        """
        noise = self.sensor.noise
        cam = self.sensor.depth
        H, W = cam.height, cam.width
        verts_cam, faces_u32 = self._body_in_camera(body_vertices_world, faces, self.T_camera_world)
        vcol = None
        if vertex_colors is not None and verts_cam is not None:
            vcol = np.asarray(vertex_colors, dtype=np.float32)
            if vcol.shape != (verts_cam.shape[1], 3):
                raise ValueError(f"vertex_colors must be ({verts_cam.shape[1]}, 3), got {vcol.shape}")
        n_sub = 0 if verts_cam is None else verts_cam.shape[0]
        central = n_sub // 2
        used = [] if verts_cam is None else ([central] if noise.is_ideal else list(range(n_sub)))

        z_true = self._static_z.copy()
        z = self._static_z.copy()
        cos = self._static_cos.copy()
        ir = self._static_ir.copy()
        body_mask = np.zeros((H, W), dtype=bool)
        blur_invalid = np.zeros((H, W), dtype=bool)
        box = None if verts_cam is None else self._bbox(cam, verts_cam[used].astype(np.float64))
        central_scene: tuple[Any, NDArray[np.intp]] | None = None
        eye_depth, eye_color = np.zeros(3), self.sensor.T_depth_color[:3, 3]
        if verts_cam is not None and faces_u32 is not None and (box is not None or with_color):
            zs, coss, irs, masks = [], [], [], []
            for s in used if box is not None else [central]:
                eyes = [eye_depth, eye_color] if (with_color and s == central) else [eye_depth]
                keep = self._front_faces(verts_cam[s], faces_u32, eyes)
                rs = self._body_scene(verts_cam[s], faces_u32[keep])
                if s == central:
                    central_scene = (rs, keep)
                if box is None:
                    continue
                v0, v1, u0, u1 = box
                dirs = self._rays32[v0:v1, u0:u1]
                if noise.lateral_sigma_px > 0:
                    jit = _std_normal(rng, (v1 - v0, u1 - u0, 2)) * self._jitter_scale
                    dirs = dirs.copy()
                    dirs[..., :2] += jit
                hit = self._cast(rs, eye_depth, dirs)
                sz = self._static_z[v0:v1, u0:u1]
                m = np.isfinite(hit["t"]) & ((sz <= 0) | (hit["t"] < sz))
                zc = np.where(m, hit["t"], sz)
                cc = np.where(m, hit["cos"], self._static_cos[v0:v1, u0:u1])
                alb = np.where(m, np.float32(self.options.body_ir_albedo), self._static_albedo[v0:v1, u0:u1])
                zs.append(zc)
                coss.append(cc)
                irs.append(self._ir_amplitude(zc, cc, alb, self._ray_norm[v0:v1, u0:u1]))
                masks.append(m)
            if box is not None:
                v0, v1, u0, u1 = box
                ci = used.index(central)
                z_true[v0:v1, u0:u1] = zs[ci]
                body_mask[v0:v1, u0:u1] = masks[ci]
                cos[v0:v1, u0:u1] = coss[ci]
                ir[v0:v1, u0:u1] = irs[0] if len(irs) == 1 else np.mean(irs, axis=0)
                if len(zs) > 1:
                    zstack = np.stack(zs)
                    all_hit = np.all(zstack > 0, axis=0)
                    spread = zstack.max(axis=0) - zstack.min(axis=0)
                    smeared = all_hit & (spread > noise.blur_disagree_m)
                    # Phase mixing: the frame reports the mean of its sub-exposures (an intermediate depth on a
                    # moving edge); where they disagree a lot, unwrapping fails for some pixels.
                    z[v0:v1, u0:u1] = np.where(all_hit, zstack.mean(axis=0), 0.0)
                    bad = ~all_hit & np.any(zstack > 0, axis=0)
                    idx = np.flatnonzero(smeared)
                    bad.flat[idx[rng.random(idx.size) < noise.blur_invalid_prob]] = True
                    blur_invalid[v0:v1, u0:u1] = bad
                else:
                    z[v0:v1, u0:u1] = zs[0]

        depth_mm, ir_u16 = self._corrupt(z, cos, ir, body_mask, blur_invalid, box, rng)
        jpeg = None
        if with_color:
            vc_central = None if verts_cam is None else verts_cam[central]
            jpeg = self._render_color(vc_central, faces_u32, central_scene, vcol, rng)
        return RenderedFrame(depth_mm, ir_u16, jpeg, z_true, body_mask)

    @staticmethod
    def _body_in_camera(
        body_vertices_world: ArrayLike | None, faces: ArrayLike | None, T_camera_world: F64
    ) -> tuple[F32 | None, NDArray[np.uint32] | None]:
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

    def _corrupt(
        self,
        z: F32,
        cos: F32,
        ir: F32,
        body_mask: NDArray[np.bool_],
        blur_invalid: NDArray[np.bool_],
        box: tuple[int, int, int, int] | None,
        rng: np.random.Generator,
    ) -> tuple[NDArray[np.uint16], NDArray[np.uint16]]:
        """Noise-free depth/IR (float32) -> what the sensor reports (uint16 mm, uint16 IR)."""
        noise, cam = self.sensor.noise, self.sensor.depth
        H, W = z.shape
        ir_clean = ir + (np.where(body_mask, np.float32(0.0), self._marker_ir) if box is not None else self._marker_ir)
        if noise.ir_shot_noise > 0 or noise.ir_read_noise > 0:
            sd = np.sqrt(np.float32(noise.ir_shot_noise) * ir_clean + np.float32(noise.ir_read_noise**2))
            ir_out = ir_clean + sd * _std_normal(rng, (H, W))
        else:
            ir_out = ir_clean
        ir_u16 = np.clip(np.rint(ir_out), 0, noise.ir_saturation).astype(np.uint16)

        hit = z > 0
        valid = hit & (cos >= self._cos_max) & (cos > 0) & ~blur_invalid
        if noise.min_ir_amplitude > 0:
            valid &= ir >= noise.min_ir_amplitude
        zn = z
        if not noise.is_ideal:
            sigma = self._static_sigma.copy()
            if box is not None:
                v0, v1, u0, u1 = box
                zw, cw = z[v0:v1, u0:u1], cos[v0:v1, u0:u1]
                sigma[v0:v1, u0:u1] = axial_sigma_m(noise, zw, np.arccos(np.clip(cw, 0.0, 1.0)))
            zn = z + sigma * _std_normal(rng, (H, W)) + np.float32(1e-3 * self.sensor.bias_mm)
            if noise.flying_pixel_prob > 0:
                self._flying_pixels(z, zn, hit, rng)
            idx = self._marker_idx
            if idx.size:
                idx = idx[valid.flat[idx] & ~body_mask.flat[idx]]
                lo, hi = noise.marker_bias_mm
                u = rng.random(idx.size)
                zn.flat[idx] += (1e-3 * (lo + (hi - lo) * rng.random(idx.size))).astype(np.float32)
                valid.flat[idx[u < noise.marker_invalid_prob]] = False
        valid &= (zn >= cam.min_depth_m) & (zn <= cam.max_depth_m)
        mm = np.clip(np.rint(zn * np.float32(1000.0)), 0, 65535) * valid  # (a multiply beats np.where here)
        return mm.astype(np.uint16), ir_u16

    def _flying_pixels(self, z: F32, zn: F32, hit: NDArray[np.bool_], rng: np.random.Generator) -> None:
        """In place: pixels next to a depth jump take a depth between the local foreground and background."""
        import cv2

        noise = self.sensor.noise
        k = 2 * noise.flying_pixel_width_px + 1
        kernel = np.ones((k, k), np.uint8)
        zmax = cv2.dilate(z, kernel)
        zmin = cv2.erode(np.where(hit, z, np.float32(1e3)), kernel)
        edge = hit & (zmax - zmin > noise.edge_threshold_m) & (zmin < 1e3)
        idx = np.flatnonzero(edge)
        if idx.size == 0:
            return
        idx = idx[rng.random(idx.size) < noise.flying_pixel_prob]
        a = rng.random(idx.size).astype(np.float32)
        lo, hi = zmin.flat[idx], zmax.flat[idx]
        zn.flat[idx] = lo + a * (hi - lo)

    def _render_color(
        self,
        verts_depth_cam: F32 | None,
        faces_u32: NDArray[np.uint32] | None,
        central_scene: tuple[Any, NDArray[np.intp]] | None,
        vcol: F32 | None,
        rng: np.random.Generator,
    ) -> bytes:
        """Colour frame of the central sub-exposure, raycast in the depth camera's frame from the colour centre."""

        self.prepare_color()
        cs = self._color_static
        assert cs is not None
        cam = self._color_cam
        drawn: tuple[tuple[int, int, int, int], NDArray[np.uint8]] | None = None
        if verts_depth_cam is not None and faces_u32 is not None and central_scene is not None:
            R_dc, t_dc = self.sensor.T_depth_color[:3, :3], self.sensor.T_depth_color[:3, 3]
            v_color = (verts_depth_cam.astype(np.float64) - t_dc) @ R_dc  # colour-camera frame
            box = self._bbox(cam, v_color)
            if box is not None:
                v0, v1, u0, u1 = box
                rs, keep = central_scene
                hit = self._cast(rs, t_dc, cs["dirs_depth"][v0:v1, u0:u1])
                sz = cs["z"][v0:v1, u0:u1]
                m = np.isfinite(hit["t"]) & ((sz <= 0) | (hit["t"] < sz))
                if np.any(m):
                    tri = faces_u32[keep[hit["prim"][m].astype(np.intp)]]
                    w = hit["uv"][m]
                    w1, w2 = w[:, :1], w[:, 1:2]
                    w0 = 1 - w1 - w2
                    # smooth (Phong-interpolated) normals, turned toward the ray
                    vn = _vertex_normals(verts_depth_cam, faces_u32)
                    n = w0 * vn[tri[:, 0]] + w1 * vn[tri[:, 1]] + w2 * vn[tri[:, 2]]
                    d = cs["dirs_depth"][v0:v1, u0:u1][m]
                    n *= np.where(np.einsum("ij,ij->i", n, d) > 0, -1.0, 1.0).astype(np.float32)[:, None]
                    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
                    amb = np.float32(self.options.ambient)
                    shade = amb + (1 - amb) * np.clip(n @ cs["light_depth"], 0.0, 1.0)
                    if vcol is None:
                        base = np.broadcast_to(np.asarray(_DEFAULT_BODY_RGB, dtype=np.float32), (int(m.sum()), 3))
                    else:
                        base = w0 * vcol[tri[:, 0]] + w1 * vcol[tri[:, 1]] + w2 * vcol[tri[:, 2]]
                    px = base[:, ::-1] * (255.0 * shade)[:, None]  # RGB -> BGR
                    sigma = self.sensor.noise.color_noise_sigma
                    if sigma > 0:
                        px = px + np.float32(sigma) * _std_normal(rng, px.shape)
                    win = cs["rgb8"][v0:v1, u0:u1].copy()
                    win[m] = np.clip(np.rint(px), 0, 255).astype(np.uint8)
                    drawn = (box, win)
        return self._encode_color(drawn)

    def _encode_color(self, drawn: tuple[tuple[int, int, int, int], NDArray[np.uint8]] | None) -> bytes:
        """Upscale to the colour camera's size and JPEG-encode, touching only the body's window per frame.

        The upscaled static image is cached; with an integer scale factor only the window (plus 2 px of
        context) is upscaled, pasted into the cache for the encoder, and restored — bit-identical to upscaling
        the whole composite, ~3 ms cheaper.
        """
        import cv2

        cs = self._color_static
        assert cs is not None
        params = [int(cv2.IMWRITE_JPEG_QUALITY), self.options.jpeg_quality]
        full8: NDArray[np.uint8] = cs["full8"]
        k: int | None = cs["k"]
        if drawn is None:
            ok, buf = cv2.imencode(".jpg", full8, params)
        elif k is None:  # non-integer scale: compose and upscale the whole image
            (v0, v1, u0, u1), win = drawn
            img = cs["rgb8"].copy()
            img[v0:v1, u0:u1] = win
            full = self.sensor.color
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


# ---------------------------------------------------------------------- worker processes


@dataclass(frozen=True, eq=False)
class RendererSpec:
    """Everything a worker process needs to build one :class:`FrameRenderer` (picklable)."""

    sensor: SensorModel
    T_world_camera: F64
    scene: StaticScene
    options: RenderOptions = field(default_factory=RenderOptions)

    def build(self) -> FrameRenderer:
        return FrameRenderer(self.sensor, self.T_world_camera, self.scene, self.options)


@dataclass(frozen=True, eq=False)
class RenderJob:
    """One frame to render: which renderer (index into the pool's specs), the body's vertices, a seed.

    ``body_vertices_world`` is (S, V, 3) or (V, 3), float32 is enough on the wire (None: static scene only).
    ``keep_truth`` False drops ``depth_true_m`` and ``body_mask`` from the result (smaller replies).
    """

    renderer: int
    body_vertices_world: NDArray[np.floating[Any]] | None
    seed: int
    with_color: bool = True
    keep_truth: bool = True


def render_job(
    renderer: FrameRenderer,
    job: RenderJob,
    faces: ArrayLike | None,
    vertex_colors: ArrayLike | None = None,
) -> RenderedFrame:
    """Render ``job`` with ``renderer`` exactly as a :class:`RenderPool` worker does (same seed, same frame)."""
    rng = np.random.default_rng(job.seed)
    fr = renderer.render(
        job.body_vertices_world, faces, rng=rng, with_color=job.with_color, vertex_colors=vertex_colors
    )
    if not job.keep_truth:
        fr = replace(fr, depth_true_m=None, body_mask=None)
    return fr


_WORKER: dict[str, Any] = {}


def _worker_init(
    specs: Sequence[RendererSpec], faces: Any, vertex_colors: Any, prepare_color: bool, threads: int
) -> None:
    _WORKER["faces"] = None if faces is None else np.ascontiguousarray(faces, dtype=np.uint32)
    _WORKER["vertex_colors"] = vertex_colors
    renderers = [replace(s, options=replace(s.options, threads=threads)).build() for s in specs]
    if prepare_color:
        for r in renderers:
            r.prepare_color()
    _WORKER["renderers"] = renderers


def _worker_render(job: RenderJob) -> RenderedFrame:
    renderer: FrameRenderer = _WORKER["renderers"][job.renderer]
    return render_job(renderer, job, _WORKER["faces"], _WORKER["vertex_colors"])


class RenderPool:
    """Render frames of several sensors in worker processes (open3d holds the GIL).

    Each worker builds every renderer once at start (from ``specs``; with ``prepare_color`` also their static
    colour images, ~0.5-1 s each) and keeps them. ``faces`` and ``vertex_colors`` are sent once at start; jobs
    carry only vertices and a seed. Results come back in job order and equal in-process :func:`render_job`
    with the same seed.

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        specs: Sequence[RendererSpec],
        *,
        faces: ArrayLike | None,
        vertex_colors: ArrayLike | None = None,
        processes: int = 2,
        start_method: str = "spawn",
        prepare_color: bool = True,
        threads_per_worker: int = 1,
    ) -> None:
        if not specs:
            raise ValueError("RenderPool needs at least one RendererSpec")
        if processes < 1:
            raise ValueError(f"RenderPool needs processes >= 1, got {processes}")
        if start_method not in ("spawn", "forkserver"):
            raise ValueError(
                f"start_method must be 'spawn' or 'forkserver' (fork is unsafe with open3d), got {start_method!r}"
            )
        self.n_renderers = len(specs)
        f = None if faces is None else np.ascontiguousarray(faces, dtype=np.uint32)
        vc = None if vertex_colors is None else np.asarray(vertex_colors, dtype=np.float64)
        ctx = mp.get_context(start_method)
        self._pool = ctx.Pool(
            processes, initializer=_worker_init, initargs=(list(specs), f, vc, prepare_color, threads_per_worker)
        )

    def render_many(self, jobs: Sequence[RenderJob]) -> list[RenderedFrame]:
        """Render ``jobs`` in parallel; results in the same order."""
        for j in jobs:
            if not 0 <= j.renderer < self.n_renderers:
                raise ValueError(f"job renderer index must be in [0, {self.n_renderers}), got {j.renderer}")
        return self._pool.map(_worker_render, list(jobs), chunksize=1)

    def close(self) -> None:
        self._pool.close()
        self._pool.join()

    def __enter__(self) -> RenderPool:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is not None:
            self._pool.terminate()
            self._pool.join()
        else:
            self.close()
