"""RealSense recordings (made here with pyrealsense2's software device and recorder) and the .mkv error."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from kinemesh_core.importing import ImportFailure, import_source
from kinemesh_core.recording import open_session, read_recording

W, H = 64, 48


def make_realsense_recording(path: Path, n: int = 12, unit_m: float = 0.0001) -> list[tuple[float, np.ndarray]]:
    """A recording of a software RealSense: z16 depth (``unit_m`` per count) and rgb8 colour 5 ms after it.

    librealsense 2.59 records ROS 2 bags (``.db3``); older versions wrote ROS 1 ``.bag`` files (both play back)."""
    rs = pytest.importorskip("pyrealsense2")
    dev = rs.software_device()
    ds, cs = dev.add_sensor("Depth"), dev.add_sensor("Color")

    def stream(kind: object, fmt: object, bpp: int, uid: int, coeffs: list[float]) -> object:
        i = rs.intrinsics()
        i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = W, H, 50.0, 51.0, 31.5, 23.5
        i.model, i.coeffs = rs.distortion.brown_conrady, coeffs
        v = rs.video_stream()
        v.type, v.index, v.uid, v.width, v.height, v.fps, v.bpp, v.fmt, v.intrinsics = (
            kind,
            0,
            uid,
            W,
            H,
            30,
            bpp,
            fmt,
            i,
        )
        return v

    dp = ds.add_video_stream(stream(rs.stream.depth, rs.format.z16, 2, 0, [0.02, -0.01, 0.0, 0.0, 0.0]))
    cp = cs.add_video_stream(stream(rs.stream.color, rs.format.rgb8, 3, 1, [0.0] * 5))
    ds.add_read_only_option(rs.option.depth_units, unit_m)
    ex = rs.extrinsics()
    ex.rotation, ex.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.015, 0.0, 0.0]
    cp.register_extrinsics_to(dp, ex)
    rec = rs.recorder(str(path), dev)
    ds.open(dp)
    cs.open(cp)
    q = rs.frame_queue(100)
    ds.start(q)
    cs.start(q)
    keep, out = [], []
    rng = np.random.default_rng(3)
    for k in range(n):
        t_ms = 1000.0 + k * 100.0 / 3.0
        d = rng.integers(5000, 30000, (H, W), dtype=np.uint16)
        c = np.full((H, W, 3), 10 * k, np.uint8)
        keep += [d, c]
        for sensor, prof, img, bpp, t in ((ds, dp, d, 2, t_ms), (cs, cp, c, 3, t_ms + 5.0)):
            f = rs.software_video_frame()
            f.pixels, f.stride, f.bpp, f.timestamp = img, W * bpp, bpp, t
            f.domain, f.frame_number, f.profile = rs.timestamp_domain.hardware_clock, k, prof.as_video_stream_profile()
            sensor.on_video_frame(f)
        out.append((t_ms, d))
    time.sleep(0.2)
    for s in (ds, cs):
        s.stop()
        s.close()
    del rec
    return out


def test_realsense_recording_imports_depth_in_mm_and_colour_on_its_own_clock(tmp_path: Path) -> None:
    frames = make_realsense_recording(tmp_path / "cam1.db3")
    res = import_source(tmp_path / "cam1.db3", tmp_path / "s")
    assert res.sensors == ("cam1",) and res.depth_frames == len(frames)
    s = open_session(tmp_path / "s")
    info = s.manifest.sensor("cam1")
    assert (
        info.model == "realsense"
        and info.depth.fy == 51.0
        and info.depth.distortion[:2] == pytest.approx((0.02, -0.01))
    )
    assert np.allclose(info.T_depth_color[:3, 3], [0.015, 0.0, 0.0])
    rec = read_recording(s.recording_path("take-001", "cam1"))
    assert [f.t_sensor_ns for f in rec.frames] == [round(t * 1e6) for t, _ in frames]
    for f, (_, d) in zip(rec.frames, frames, strict=True):
        want = np.rint(d.astype(np.float64) / 10.0).astype(np.uint16)  # 100 um counts -> mm
        assert np.array_equal(f.depth_mm, want)
    col = list(s.color_frames("take-001", "cam1"))
    assert [c.t_sensor_ns for c in col] == [round((t + 5.0) * 1e6) for t, _ in frames]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".s.")]


def test_realsense_recordings_in_a_rig_folder(tmp_path: Path) -> None:
    """Device files beside a rig.yaml are cameras of the rig, with its clock and captures."""
    src = tmp_path / "rig"
    src.mkdir()
    make_realsense_recording(src / "k1.db3")
    rig = {"clock": {"kind": "shared"},
           "captures": [{"name": "init-001", "kind": "init", "start_s": 0.9, "end_s": 1.15},
                        {"name": "take-001", "kind": "take", "start_s": 1.15, "end_s": 2.0}]}  # fmt: skip
    (src / "rig.yaml").write_text(yaml.safe_dump(rig))
    res = import_source(src, tmp_path / "s")
    assert [sum(c.depth_frames.values()) for c in res.captures] == [5, 7]


def test_mkv_without_pyk4a_is_a_one_line_install_hint(tmp_path: Path) -> None:
    try:
        import pyk4a  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("pyk4a is installed here")
    (tmp_path / "a.mkv").write_bytes(b"\x1a\x45\xdf\xa3")
    with pytest.raises(ImportFailure, match=r"a\.mkv: reading \.mkv needs pyk4a and the Azure Kinect / Orbbec K4A SDK"):
        import_source(tmp_path / "a.mkv", tmp_path / "s")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mkv"]
