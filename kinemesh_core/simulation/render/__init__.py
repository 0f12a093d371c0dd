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
  read noise, plus retro-reflective markers rendered with exact sub-pixel area coverage (supersampling, 8x8 by default),
  blurred by a small optical PSF and clipped at the saturation level (bright saturated blobs);
* **colour** — from the colour camera (``T_world_camera @ T_depth_color``): Lambert shading with a key light,
  per-vertex body colours, a procedural wooden floor with light-grey marker discs; optionally rendered at
  ``color_scale`` of the full size and upscaled, then JPEG-encoded.

The static part (floor, markers, boxes) is raycast once per :class:`FrameRenderer`; per frame only the body is
raycast, and only inside the bounding box of its projection. open3d holds the GIL: render in worker processes
with :class:`RenderPool` (each worker builds its renderers once from picklable :class:`RendererSpec`).

The modules: :mod:`._scene` (the scene, options, frame types), :mod:`._raycast` (ray casting), :mod:`._noise` (the
noise model), :mod:`._color` (the colour frame), :mod:`._renderer` (:class:`FrameRenderer`), :mod:`._pool`
(:class:`RenderPool`, :func:`render_job`).
"""

from ._pool import RendererSpec as RendererSpec
from ._pool import RenderJob as RenderJob
from ._pool import RenderPool as RenderPool
from ._pool import render_job as render_job
from ._renderer import FrameRenderer as FrameRenderer
from ._scene import Box as Box
from ._scene import RenderedFrame as RenderedFrame
from ._scene import RenderOptions as RenderOptions
from ._scene import StaticScene as StaticScene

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
