"""Small generic multi-camera folders made in a test's tmp_path (synthetic depth: fast, exact)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

W, H = 64, 48
RATE_HZ = 30.0


def depth_image(cam: int, k: int) -> np.ndarray:
    """A deterministic 16-bit depth image (counts), with some zeros (no data)."""
    rng = np.random.default_rng(1000 * cam + k)
    d = rng.integers(500, 4000, size=(H, W), dtype=np.uint16)
    d[rng.random((H, W)) < 0.05] = 0
    return d


def intrinsics(**over: Any) -> dict[str, Any]:
    d: dict[str, Any] = {"width": W, "height": H, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5,
                         "distortion": [0.05, -0.01, 0.0, 0.0, 0.0], "depth_unit_m": 0.001}  # fmt: skip
    d.update(over)
    return d


def make_folder(
    root: Path,
    *,
    cameras: tuple[str, ...] = ("k1", "k2"),
    t_camera_ns: dict[str, list[int]] | None = None,
    rig: dict[str, Any] | None = None,
    depth_unit_m: float = 0.001,
    color: bool = True,
) -> Path:
    """A folder with ``cameras``; frames at ``t_camera_ns`` (default 1 s at 30 Hz from 0.01 s) and a rig.yaml."""
    root.mkdir(parents=True, exist_ok=True)
    for ci, cam in enumerate(cameras):
        (root / cam / "depth").mkdir(parents=True)
        (root / cam / INTR).write_text(json.dumps(intrinsics(depth_unit_m=depth_unit_m)))
        ts = (t_camera_ns or {}).get(cam) or [int(1e7 + k * 1e9 / RATE_HZ + ci * 3e6) for k in range(30)]
        for k, t in enumerate(ts):
            cv2.imwrite(str(root / cam / "depth" / f"{t}.png"), depth_image(ci, k))
        if color:
            (root / cam / "color").mkdir()
            img = np.zeros((H, W, 3), np.uint8)
            for k, t in enumerate(ts[::3]):
                img[:] = k
                ok, buf = cv2.imencode(".jpg", img)
                assert ok
                (root / cam / "color" / f"{t + 9_000_000}.jpg").write_bytes(buf.tobytes())
    if rig is None:
        rig = {
            "clock": {"kind": "shared"},
            "captures": [
                {"name": "init-001", "kind": "init", "start_s": 0.0, "end_s": 0.5},
                {"name": "take-001", "kind": "take", "start_s": 0.5, "end_s": 1.2},
            ],
        }
    (root / "rig.yaml").write_text(yaml.safe_dump(rig))
    return root


INTR = "intrinsics.json"
