"""Rendering in worker processes: open3d holds the GIL, so a :class:`RenderPool` renders frames of several sensors
in processes that each build their renderers once from picklable :class:`RendererSpec`."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.simulation.sensor import SensorModel

from ._renderer import FrameRenderer
from ._scene import RenderedFrame, RenderOptions, StaticScene

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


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
