"""The floor-marker layout that defines the world frame (``docs/conventions.md``, ``docs/calibration.md``).

Retro-reflective markers lie on the floor (z = 0) on a regular grid of ``cols`` x ``rows`` markers with
``spacing`` metres between neighbours. The world origin is the grid's corner marker; x runs along the
first grid row and y along the first grid column. Extra **axis markers** sit half-way between grid
markers on those two lines: ``axis_x_count`` of them on the x line and ``axis_y_count`` on the y line
(different counts tell the axes apart; with the vertical they fix a right-handed frame).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class MarkerGrid:
    spacing_m: float = 0.5
    rows: int = 7
    cols: int = 7
    marker_diameter_m: float = 0.04
    axis_x_count: int = 3
    axis_y_count: int = 2

    def __post_init__(self) -> None:
        if not self.spacing_m > 0:
            raise ValueError(f"marker_grid.spacing_m must be positive, got {self.spacing_m}")
        if self.rows < 2 or self.cols < 2:
            raise ValueError(f"marker_grid needs at least 2 rows and 2 cols, got {self.rows}x{self.cols}")
        if not 0 < self.marker_diameter_m < self.spacing_m / 2:
            raise ValueError(f"marker_grid.marker_diameter_m must be in (0, spacing/2), got {self.marker_diameter_m}")
        if self.axis_x_count < 1 or self.axis_y_count < 1 or self.axis_x_count == self.axis_y_count:
            raise ValueError(
                "marker_grid needs at least one axis marker on each axis and different counts on x and y "
                f"(to tell them apart), got x={self.axis_x_count}, y={self.axis_y_count}"
            )
        if self.axis_x_count > self.cols - 1 or self.axis_y_count > self.rows - 1:
            raise ValueError("marker_grid has more axis markers than gaps on its first row/column")

    @property
    def size_m(self) -> tuple[float, float]:
        """Extent of the grid along x and y."""
        return ((self.cols - 1) * self.spacing_m, (self.rows - 1) * self.spacing_m)

    @property
    def centre_world(self) -> NDArray[np.float64]:
        sx, sy = self.size_m
        return np.array([sx / 2.0, sy / 2.0, 0.0])

    def grid_points_world(self) -> NDArray[np.float64]:
        """(rows*cols, 3) grid marker centres; index = row * cols + col, row along y, col along x."""
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        pts = np.stack([c.ravel() * self.spacing_m, r.ravel() * self.spacing_m, np.zeros(r.size)], axis=-1)
        return pts.astype(np.float64)

    def axis_points_world(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Axis marker centres on the x line (axis_x_count, 3) and the y line (axis_y_count, 3)."""
        kx = (np.arange(self.axis_x_count) + 0.5) * self.spacing_m
        ky = (np.arange(self.axis_y_count) + 0.5) * self.spacing_m
        ax = np.stack([kx, np.zeros_like(kx), np.zeros_like(kx)], axis=-1)
        ay = np.stack([np.zeros_like(ky), ky, np.zeros_like(ky)], axis=-1)
        return ax, ay

    def all_points_world(self) -> NDArray[np.float64]:
        """Grid markers then x-axis then y-axis markers, (N, 3)."""
        ax, ay = self.axis_points_world()
        return np.concatenate([self.grid_points_world(), ax, ay], axis=0)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MarkerGrid:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"marker_grid has unknown fields {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)
