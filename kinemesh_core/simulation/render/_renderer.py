"""The per-sensor renderer: :class:`FrameRenderer` raycasts the static scene once, then per frame the body's
sub-exposures (motion blur: where they agree the depth is their mean, where they disagree the pixel gets an
intermediate depth or none), applies the noise model and renders the colour frame."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.simulation.sensor import SensorModel, axial_sigma_m
from kinemesh_core.transforms import invert_transform

from ._color import build_color_static, render_color
from ._noise import corrupt, ir_amplitude, marker_coverage, marker_radiance, std_normal
from ._raycast import bbox, body_in_camera, body_scene, cast, cast_static, front_faces, scaled
from ._scene import RenderedFrame, RenderOptions, StaticScene

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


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
        st = cast_static(scene, cam, self._rays, self.T_world_camera)
        self._static_z = st["z"].astype(np.float32)
        self._static_cos = st["cos"].astype(np.float32)
        self._static_albedo = st["albedo"].astype(np.float32)
        self._static_ir = ir_amplitude(noise, self._static_z, self._static_cos, self._static_albedo, self._ray_norm)
        theta = np.arccos(np.clip(st["cos"], 0.0, 1.0))
        self._static_sigma = axial_sigma_m(noise, st["z"], theta).astype(np.float32)
        self._coverage = marker_coverage(scene, cam, self.T_world_camera, self.options.marker_supersample, st["geom"])
        self._marker_ir = marker_radiance(
            noise, self._coverage, self._static_z, self._static_cos, self._ray_norm, self.options.psf_sigma_px
        ).astype(np.float32)
        # ToF pixels that a marker covers, or that its bloom saturates, carry unreliable depth
        saturated = self._marker_ir + self._static_ir >= noise.ir_saturation
        self._marker_idx = np.flatnonzero((self._coverage > 0.3) | saturated)
        self._cos_max = np.float32(np.cos(np.radians(noise.max_incidence_deg)))
        self._color_cam = scaled(sensor.color, self.options.color_scale)
        self._color_static: dict[str, Any] | None = None  # built on the first colour frame

    def prepare_color(self) -> None:
        """Build the static colour image now (otherwise the first colour frame does it, ~0.5-1 s)."""
        if self._color_static is None:
            self._color_static = build_color_static(
                self.sensor, self.scene, self.options, self._color_cam, self.T_world_color, self.T_camera_world
            )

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
        verts_cam, faces_u32 = body_in_camera(body_vertices_world, faces, self.T_camera_world)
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
        box = None if verts_cam is None else bbox(cam, verts_cam[used].astype(np.float64))
        central_scene: tuple[Any, NDArray[np.intp]] | None = None
        eye_depth, eye_color = np.zeros(3), self.sensor.T_depth_color[:3, 3]
        if verts_cam is not None and faces_u32 is not None and (box is not None or with_color):
            zs, coss, irs, masks = [], [], [], []
            for s in used if box is not None else [central]:
                eyes = [eye_depth, eye_color] if (with_color and s == central) else [eye_depth]
                keep = front_faces(verts_cam[s], faces_u32, eyes)
                rs = body_scene(verts_cam[s], faces_u32[keep], self.options.threads)
                if s == central:
                    central_scene = (rs, keep)
                if box is None:
                    continue
                v0, v1, u0, u1 = box
                dirs = self._rays32[v0:v1, u0:u1]
                if noise.lateral_sigma_px > 0:
                    jit = std_normal(rng, (v1 - v0, u1 - u0, 2)) * self._jitter_scale
                    dirs = dirs.copy()
                    dirs[..., :2] += jit
                hit = cast(rs, eye_depth, dirs, self.options.threads)
                sz = self._static_z[v0:v1, u0:u1]
                m = np.isfinite(hit["t"]) & ((sz <= 0) | (hit["t"] < sz))
                zc = np.where(m, hit["t"], sz)
                cc = np.where(m, hit["cos"], self._static_cos[v0:v1, u0:u1])
                alb = np.where(m, np.float32(self.options.body_ir_albedo), self._static_albedo[v0:v1, u0:u1])
                zs.append(zc)
                coss.append(cc)
                irs.append(ir_amplitude(noise, zc, cc, alb, self._ray_norm[v0:v1, u0:u1]))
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

        depth_mm, ir_u16 = corrupt(
            self.sensor,
            z,
            cos,
            ir,
            body_mask,
            blur_invalid,
            box,
            rng,
            marker_ir=self._marker_ir,
            static_sigma=self._static_sigma,
            cos_max=self._cos_max,
            marker_idx=self._marker_idx,
        )
        jpeg = None
        if with_color:
            vc_central = None if verts_cam is None else verts_cam[central]
            self.prepare_color()
            assert self._color_static is not None
            jpeg = render_color(
                self.sensor,
                self.options,
                self._color_cam,
                self._color_static,
                vc_central,
                faces_u32,
                central_scene,
                vcol,
                rng,
            )
        return RenderedFrame(depth_mm, ir_u16, jpeg, z_true, body_mask)
