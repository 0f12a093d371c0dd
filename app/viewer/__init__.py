"""The 3D viewer (viser): live skeletons and meshes during a take, and the review room after it.

:class:`ViewerServer` is the one object the studio talks to; the other names here are the types in its
signatures and the scene maths (plain arrays, no viser) that tests and benchmarks check. The only package of the
app that imports viser (lazily, inside :class:`ViewerServer`); viser's private API only in ``_viser_adapter``.
See ``docs/viewer.md``.
"""

from app.viewer._calibration import CalibrationSource as CalibrationSource
from app.viewer._calibration import DepthSource as DepthSource
from app.viewer._calibration import PreviewSource as PreviewSource
from app.viewer._context import ViewerStats as ViewerStats
from app.viewer._review import ReviewInfo as ReviewInfo
from app.viewer._scene import RawClouds as RawClouds
from app.viewer._scene import Residuals as Residuals
from app.viewer._scene import ReviewTake as ReviewTake
from app.viewer._scene import SkinnedBody as SkinnedBody
from app.viewer._scene import bone_transforms as bone_transforms
from app.viewer._scene import load_raw_clouds as load_raw_clouds
from app.viewer._scene import load_review_take as load_review_take
from app.viewer._scene import skinned_body as skinned_body
from app.viewer._scene import top4_weights as top4_weights
from app.viewer._scene import vertex_residuals as vertex_residuals
from app.viewer._server import PROXY_KEY_HEADER as PROXY_KEY_HEADER
from app.viewer._server import ROLE_HEADER as ROLE_HEADER
from app.viewer._server import ViewerServer as ViewerServer
from app.viewer._settings import ViewerSettings as ViewerSettings

__all__ = [
    "PROXY_KEY_HEADER",
    "ROLE_HEADER",
    "CalibrationSource",
    "DepthSource",
    "PreviewSource",
    "RawClouds",
    "Residuals",
    "ReviewInfo",
    "ReviewTake",
    "SkinnedBody",
    "ViewerServer",
    "ViewerSettings",
    "ViewerStats",
    "bone_transforms",
    "load_raw_clouds",
    "load_review_take",
    "skinned_body",
    "top4_weights",
    "vertex_residuals",
]
