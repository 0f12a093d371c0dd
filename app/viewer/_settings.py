"""Viewer settings: sizes and rates, so a weak laptop stays responsive (``KINEMESH_VIEWER_*`` variables)."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class ViewerSettings(BaseSettings):
    """What the 3D viewer sends and how often.

    ``points_per_cloud`` caps each sensor's point cloud (random subsample, fixed seed); ``mesh_update_hz`` is the
    rate of vertex updates (deformation offsets while live, the residual overlay in review); ``live_max_hz`` caps
    the rate live poses are forwarded to browsers (newer poses replace older unsent ones); ``plot_update_hz`` is
    how often the joint-angle cursor follows playback.
    """

    model_config = SettingsConfigDict(env_prefix="KINEMESH_VIEWER_", extra="forbid", frozen=True)

    points_per_cloud: int = Field(default=3000, ge=0, le=200_000)
    mesh_update_hz: float = Field(default=5.0, gt=0, le=120)
    live_max_hz: float = Field(default=30.0, gt=0, le=240)
    plot_update_hz: float = Field(default=5.0, gt=0, le=60)
    residual_max_mm: float = Field(default=30.0, gt=0)
    residual_unseen_mm: float = Field(default=60.0, gt=0)
    raw_stride: int = Field(default=2, ge=1, le=16)
    preview_interval_s: float = Field(default=2.0, gt=0)
