"""Render what a virtual RGB-D sensor sees (see :mod:`._renderer`)."""

from ._renderer import Box as Box
from ._renderer import FrameRenderer as FrameRenderer
from ._renderer import RenderedFrame as RenderedFrame
from ._renderer import RendererSpec as RendererSpec
from ._renderer import RenderJob as RenderJob
from ._renderer import RenderOptions as RenderOptions
from ._renderer import RenderPool as RenderPool
from ._renderer import StaticScene as StaticScene
from ._renderer import render_job as render_job
