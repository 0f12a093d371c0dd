"""The Kinect-like noise model of a frame (see :class:`~kinemesh_core.simulation.sensor.NoiseModel` for every
parameter).

* **depth** — true z-depth + axial noise ``sigma(z, theta)`` + the unit's bias, quantised to mm; flying pixels
  (depths between foreground and background) along depth edges; 0 where the incidence is grazing, the depth
  is outside the sensor's range, the IR amplitude is too low, on most saturated marker pixels (the others are
  biased away from the sensor), and where sub-exposures disagree and phase unwrapping "fails";
* **IR** — active illumination ``gain * albedo * cos(theta) / range^2`` with a vignetting fall-off, shot and
  read noise, plus retro-reflective markers rendered with exact sub-pixel area coverage (supersampling),
  blurred by a small optical PSF and clipped at the saturation level (bright saturated blobs).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.camera import CameraIntrinsics
from kinemesh_core.simulation.sensor import NoiseModel, SensorModel, axial_sigma_m

from ._scene import StaticScene

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


_NORMAL_BANK: list[F32] = []


def std_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> F32:
    """Standard-normal float32 samples of ``shape``: a slice at a random offset of a fixed 4M-sample bank.

    A slice costs next to nothing where drawing fresh normals for every pixel of every frame does not. Each
    frame's samples are still N(0, 1) and independent across pixels; only far-apart frames may reuse values at
    shifted pixels.
    """
    if not _NORMAL_BANK:
        _NORMAL_BANK.append(np.random.default_rng(0x6A55).standard_normal(1 << 22, dtype=np.float32))
    bank = _NORMAL_BANK[0]
    n = int(np.prod(shape))
    if n > bank.size:
        return rng.standard_normal(shape, dtype=np.float32)
    off = int(rng.integers(0, bank.size - n + 1))
    return bank[off : off + n].reshape(shape)


def ir_amplitude(noise: NoiseModel, z: F32, cos: F32, albedo: F32, ray_norm: F32) -> F32:
    """Active illumination: gain * albedo * cos / range^2, with a cos^2 (1/|ray|^2) illuminator fall-off."""
    r2 = (z * ray_norm) ** 2 * ray_norm**2
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.float32(noise.ir_gain) * albedo * cos / r2
    return np.where(z > 0, a, np.float32(0.0)).astype(np.float32)


def marker_coverage(
    scene: StaticScene, cam: CameraIntrinsics, T_world_camera: F64, supersample: int, geom: NDArray[np.int64]
) -> F64:
    """Fraction (H, W) of each pixel's area covered by a marker disc, by N x N supersampling per pixel."""
    H, W = cam.height, cam.width
    cov = np.zeros((H, W))
    markers = scene.markers_array
    if markers.shape[0] == 0:
        return cov
    r = 0.5 * scene.marker_diameter_m
    R_wc, o_w = T_world_camera[:3, :3], T_world_camera[:3, 3]
    if o_w[2] <= 0:
        return cov
    n_ss = supersample
    offs = (np.arange(n_ss) + 0.5) / n_ss - 0.5
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=-1) * r
    for m in markers:
        pc = (np.concatenate([m[None], m + ring]) - T_world_camera[:3, 3]) @ R_wc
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


def marker_radiance(
    noise: NoiseModel, coverage: F64, static_z: F32, static_cos: F32, ray_norm: F32, psf_sigma_px: float
) -> F64:
    """Retro-reflected IR (H, W) of the markers, blurred by the optics' PSF (core + faint halo)."""
    import cv2

    cov = coverage
    if not np.any(cov > 0):
        return np.zeros_like(cov)
    rng2 = (static_z.astype(np.float64) * ray_norm) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        # Retro-reflective sheeting returns light toward the source almost regardless of incidence
        # (mild sqrt(cos) fall-off), hence far brighter than the diffuse floor.
        rad = noise.marker_gain * cov * np.sqrt(static_cos) / np.where(rng2 > 0, rng2, np.inf)
    rad = np.where(cov > 0, rad, 0.0).astype(np.float32)
    s = psf_sigma_px
    if s > 0:
        core = cv2.GaussianBlur(rad, (0, 0), s, borderType=cv2.BORDER_CONSTANT)
        halo = cv2.GaussianBlur(rad, (0, 0), 4 * s, borderType=cv2.BORDER_CONSTANT)
        rad = 0.95 * core + 0.05 * halo
    return rad.astype(np.float64)


def corrupt(
    sensor: SensorModel,
    z: F32,
    cos: F32,
    ir: F32,
    body_mask: NDArray[np.bool_],
    blur_invalid: NDArray[np.bool_],
    box: tuple[int, int, int, int] | None,
    rng: np.random.Generator,
    *,
    marker_ir: F32,
    static_sigma: F32,
    cos_max: np.float32,
    marker_idx: NDArray[np.intp],
) -> tuple[NDArray[np.uint16], NDArray[np.uint16]]:
    """Noise-free depth/IR (float32) -> what the sensor reports (uint16 mm, uint16 IR).

    ``marker_ir``, ``static_sigma``, ``cos_max`` and ``marker_idx`` are the renderer's per-pixel fields of the
    static scene: the markers' IR, the axial noise sigma, the grazing-incidence cut and the marker pixels.
    """
    noise, cam = sensor.noise, sensor.depth
    H, W = z.shape
    ir_clean = ir + (np.where(body_mask, np.float32(0.0), marker_ir) if box is not None else marker_ir)
    if noise.ir_shot_noise > 0 or noise.ir_read_noise > 0:
        sd = np.sqrt(np.float32(noise.ir_shot_noise) * ir_clean + np.float32(noise.ir_read_noise**2))
        ir_out = ir_clean + sd * std_normal(rng, (H, W))
    else:
        ir_out = ir_clean
    ir_u16 = np.clip(np.rint(ir_out), 0, noise.ir_saturation).astype(np.uint16)

    hit = z > 0
    valid = hit & (cos >= cos_max) & (cos > 0) & ~blur_invalid
    if noise.min_ir_amplitude > 0:
        valid &= ir >= noise.min_ir_amplitude
    zn = z
    if not noise.is_ideal:
        sigma = static_sigma.copy()
        if box is not None:
            v0, v1, u0, u1 = box
            zw, cw = z[v0:v1, u0:u1], cos[v0:v1, u0:u1]
            sigma[v0:v1, u0:u1] = axial_sigma_m(noise, zw, np.arccos(np.clip(cw, 0.0, 1.0)))
        zn = z + sigma * std_normal(rng, (H, W)) + np.float32(1e-3 * sensor.bias_mm)
        if noise.flying_pixel_prob > 0:
            flying_pixels(noise, z, zn, hit, rng)
        idx = marker_idx
        if idx.size:
            idx = idx[valid.flat[idx] & ~body_mask.flat[idx]]
            lo, hi = noise.marker_bias_mm
            u = rng.random(idx.size)
            zn.flat[idx] += (1e-3 * (lo + (hi - lo) * rng.random(idx.size))).astype(np.float32)
            valid.flat[idx[u < noise.marker_invalid_prob]] = False
    valid &= (zn >= cam.min_depth_m) & (zn <= cam.max_depth_m)
    mm = np.clip(np.rint(zn * np.float32(1000.0)), 0, 65535) * valid  # (a multiply beats np.where here)
    return mm.astype(np.uint16), ir_u16


def flying_pixels(noise: NoiseModel, z: F32, zn: F32, hit: NDArray[np.bool_], rng: np.random.Generator) -> None:
    """In place: pixels next to a depth jump take a depth between the local foreground and background."""
    import cv2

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
