"""The viewer's side panel (viser GUI): timeline, layer toggles, compare, joint angles, export.

The panel only builds the controls; the review room, the calibration layer and the facade attach the
callbacks for the controls they own.
"""

from __future__ import annotations

from typing import Any

from app.viewer._body import BodyLayer


class ViewerPanel:
    """Handles of every control, in the order the panel shows them."""

    def __init__(self, gui: Any) -> None:
        self.status = gui.add_markdown("**Kinemesh viewer** — no take loaded")
        with gui.add_folder("Timeline"):
            self.frame = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0, disabled=True)
            self.play = gui.add_button("Play / pause", icon=None)
            self.prev = gui.add_button("◀ Frame")
            self.next = gui.add_button("Frame ▶")
            self.speed = gui.add_dropdown("Speed", ("0.25", "0.5", "1", "2"), initial_value="1")
            self.loop = gui.add_checkbox("Loop", True)
            self.range = gui.add_multi_slider("Loop range", min=0, max=1, step=1, initial_value=(0, 1))
            self.time = gui.add_markdown("t = 0.000 s")
        with gui.add_folder("Layers"):
            self.mesh = gui.add_checkbox("Body mesh", True)
            self.skeleton = gui.add_checkbox("Skeleton", True)
            self.joints = gui.add_checkbox("Joint frames", False)
            self.quality = gui.add_checkbox("Tint by fit quality", True)
            self.residuals = gui.add_checkbox("Fit residuals (per vertex)", False)
            self.frusta = gui.add_checkbox("Cameras", True)
            self.markers = gui.add_checkbox("Floor markers", True)
            self.live_clouds = gui.add_checkbox("Live sensor clouds (previews)", True)
            self.clouds_folder = gui.add_folder("Point clouds")
        with gui.add_folder("Compare"):
            self.compare = gui.add_dropdown("Second take", ("none",), initial_value="none")
            self.compare_mode = gui.add_dropdown("Placement", ("overlay", "side by side"), initial_value="overlay")
        self.plots_folder = gui.add_folder("Joint angles")
        with gui.add_folder("Export"):
            self.export = gui.add_button("Export loop range (.viser)")

    def show_layers(self, body: BodyLayer, *, residuals: bool) -> None:
        """Apply the body toggles to one body (``residuals``: whether this body may show its residual overlay)."""
        body.set_visible(
            mesh=bool(self.mesh.value),
            skeleton=bool(self.skeleton.value),
            joints=bool(self.joints.value),
            residuals=bool(self.residuals.value) and residuals,
        )
