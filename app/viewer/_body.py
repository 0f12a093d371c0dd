"""One body in the viewer's scene: skinned mesh, skeleton segments, joint frames and a fit-residual overlay."""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.viewer._scene import SkinnedBody, bone_wxyz_positions, skeleton_segments
from app.viewer._viser_adapter import set_bones
from kinemesh_core.typed import Array


class BodyLayer:
    """The scene nodes of one body under ``root`` (``/review``, ``/compare``, ``/live``)."""

    def __init__(self, server: Any, root: str, body: SkinnedBody, color: tuple[int, int, int]) -> None:
        self.server = server
        self.root = root
        self.body = body
        self.color = color
        J = body.n_bones
        self.frame = server.scene.add_frame(root, show_axes=False)
        self.mesh = server.scene.add_mesh_skinned(
            f"{root}/mesh",
            body.rest_vertices,
            body.faces,
            bone_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (J, 1)),
            bone_positions=body.rest_bone_positions,
            skin_weights=body.skin_weights,
            color=color,
        )
        segs = skeleton_segments(body.rest_bone_positions, body.parents)
        self.skeleton = server.scene.add_line_segments(f"{root}/skeleton", segs, (30, 30, 30), thickness=0.012)
        self.joint_frames = server.scene.add_batched_axes(
            f"{root}/joints",
            np.tile([1.0, 0.0, 0.0, 0.0], (J, 1)),
            body.rest_bone_positions,
            axes_length=0.07,
            axes_radius=0.006,
        )
        self.residuals = server.scene.add_point_cloud(
            f"{root}/residuals",
            np.zeros((1, 3), dtype=np.float32),
            (150, 150, 150),
            point_size=0.012,
            precision="float32",
            visible=False,
        )
        self.T_world_joint: Array | None = None

    def show(self, T_world_joint: Array) -> None:
        """Move the bones, skeleton and joint frames to one frame's ``T_world_joint`` (J, 4, 4).

        Hidden parts are not sent (a skeleton-only view costs no bone messages); they catch up when shown.
        """
        self.T_world_joint = np.asarray(T_world_joint, dtype=np.float64).copy()
        wxyz, pos = bone_wxyz_positions(self.T_world_joint)
        if self.mesh.visible:
            set_bones(self.mesh, wxyz, pos)
        if self.skeleton.visible:
            self.skeleton.points = skeleton_segments(pos, self.body.parents)
        if self.joint_frames.visible:
            self.joint_frames.batched_wxyzs = wxyz
            self.joint_frames.batched_positions = pos

    def set_rest_vertices(self, vertices: NDArray[np.float32]) -> None:
        self.mesh.vertices = np.asarray(vertices, dtype=np.float32)

    def bone_state(self) -> tuple[Array, Array]:
        """Server-side bone orientations (J, 4) wxyz and positions (J, 3), as last sent to browsers."""
        return (
            np.stack([np.asarray(b.wxyz, dtype=np.float64) for b in self.mesh.bones]),
            np.stack([np.asarray(b.position, dtype=np.float64) for b in self.mesh.bones]),
        )

    def set_visible(self, *, mesh: bool, skeleton: bool, joints: bool, residuals: bool) -> None:
        shown_more = (
            (mesh and not self.mesh.visible)
            or (skeleton and not self.skeleton.visible)
            or (joints and not self.joint_frames.visible)
        )
        self.mesh.visible = mesh
        self.skeleton.visible = skeleton
        self.joint_frames.visible = joints
        self.residuals.visible = residuals
        if shown_more and self.T_world_joint is not None:
            self.show(self.T_world_joint)

    def remove(self) -> None:
        for h in (self.mesh, self.skeleton, self.joint_frames, self.residuals, self.frame):
            with contextlib.suppress(Exception):
                h.remove()
