"""The generic multi-camera folder: depth, clocks, captures and colour come in exactly; bad input is one line."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from kinemesh_core.calibration import load_calibration
from kinemesh_core.importing import ImportFailure, depth_to_mm, import_source
from kinemesh_core.recording import open_session, read_recording
from tests.core.importing._folders import depth_image, make_folder


def _leftovers(parent: Path, out: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith(f".{out.name}.") or p == out)


def test_shared_clock_round_trips_depth_timestamps_captures_and_colour(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "rec")
    res = import_source(src, tmp_path / "s")
    assert res.depth_frames == 60 and res.clock_kind == "shared" and not res.calibration_written
    s = open_session(tmp_path / "s")
    assert [c.name for c in s.captures()] == ["init-001", "take-001"]
    assert s.manifest.sensor("k1").depth.distortion == (0.05, -0.01, 0.0, 0.0, 0.0)
    for ci, cam in enumerate(("k1", "k2")):
        ts = sorted(int(p.stem) for p in (src / cam / "depth").iterdir())
        got = {}
        for cap, lo, hi in (("init-001", 0, 5e8), ("take-001", 5e8, 1.2e9)):
            rec = read_recording(s.recording_path(cap, cam))
            want = [t for t in ts if lo <= t < hi]
            assert [f.t_sensor_ns for f in rec.frames] == want, f"{cam}/{cap}: frames not split at {lo / 1e9} s"
            for f in rec.frames:
                got[f.t_sensor_ns] = f.depth_mm
            assert len(rec.clock_exchanges) == 0 and len(rec.clock_models) == 1
        for k, t in enumerate(ts):
            assert np.array_equal(got[t], depth_image(ci, k)), f"{cam} frame {k}: depth differs after import"
        tf = next(iter(s.frames("init-001", [cam])))
        assert tf.t_master_ns == tf.t_sensor_ns  # shared clock: identity
        col = list(s.color_frames("take-001", cam))
        want_c = sorted(int(p.stem) for p in (src / cam / "color").iterdir())
        assert [c.t_sensor_ns for c in col] == [t for t in want_c if 5e8 <= t < 1.2e9]
        assert all(c.t_master_ns == c.t_sensor_ns and c.jpeg[:2] == b"\xff\xd8" for c in col)
    assert _leftovers(tmp_path, tmp_path / "s") == ["s"]


def test_per_camera_clock_with_drift_maps_to_master_time(tmp_path: Path) -> None:
    clocks = {"k1": (2_500_000_000, 40.0), "k2": (-7_000_000, -25.5)}
    t_master = {cam: [int(1e7 + k * 1e9 / 30 + i * 4e6) for k in range(36)] for i, cam in enumerate(clocks)}
    t_cam = {}
    for cam, (off, ppm) in clocks.items():
        d = Fraction(ppm) * Fraction(1, 10**6)
        t_cam[cam] = [round((1 + d) * t + off) for t in t_master[cam]]
    t_cam["k2"] = [t + 10_000_000 for t in t_cam["k2"]]  # keep every k2 timestamp >= 0
    clocks["k2"] = (clocks["k2"][0] + 10_000_000, clocks["k2"][1])
    rig = {
        "clock": {"kind": "per_camera", "cameras": {c: {"offset_ns": o, "drift_ppm": p} for c, (o, p) in clocks.items()}},
        "captures": [{"name": "init-001", "kind": "init", "start_s": 0.0, "end_s": 0.6},
                     {"name": "take-001", "kind": "take", "start_s": 0.6, "end_s": 2.0}],
    }  # fmt: skip
    src = make_folder(tmp_path / "rec", t_camera_ns=t_cam, rig=rig, color=False)
    import_source(src, tmp_path / "s")
    s = open_session(tmp_path / "s")
    for cap, lo, hi in (("init-001", 0, 6e8), ("take-001", 6e8, 2e9)):
        for cam in clocks:
            got = [(f.t_sensor_ns, f.t_master_ns) for f in s.frames(cap, [cam])]
            want = [(tc, tm) for tc, tm in zip(t_cam[cam], t_master[cam], strict=True) if lo <= tm < hi]
            assert [g[0] for g in got] == [w[0] for w in want], f"{cam}/{cap}: wrong frames in the capture"
            err = max(abs(g[1] - w[1]) for g, w in zip(got, want, strict=True))
            assert err <= 1, f"{cam}/{cap}: master time off by {err} ns (bound 1 ns)"


def test_depth_unit_is_converted_to_mm() -> None:
    d = np.array([[0, 1, 4, 5, 6, 12345]], dtype=np.uint16)
    assert depth_to_mm(d, 0.0001).tolist() == [[0, 0, 0, 0, 1, 1234]]  # 100 um counts, half to even
    assert depth_to_mm(d, 0.002).tolist() == [[0, 2, 8, 10, 12, 24690]]
    assert depth_to_mm(np.array([[40000]], np.uint16), 0.002).tolist() == [[0]]  # beyond 65.5 m: no data
    assert depth_to_mm(d, 0.001) is d


def test_poses_in_rig_yaml_become_calibration_json(tmp_path: Path) -> None:
    T = np.eye(4)
    T[:3, 3] = [2.0, 0.5, 1.4]
    rig = yaml.safe_load((make_folder(tmp_path / "tmp") / "rig.yaml").read_text())
    rig["cameras"] = {"k1": {"T_world_camera": T.tolist()}, "k2": {"rvec": [0.0, 0.0, 0.3], "tvec": [0.1, 0.2, 3.0]}}
    src = make_folder(tmp_path / "rec", rig=rig)
    res = import_source(src, tmp_path / "s")
    assert res.calibration_written
    cal = load_calibration(tmp_path / "s" / "calibration.json")
    assert cal.grid is None and cal.verdict == "good"
    assert np.allclose(cal.camera("k1").T_world_camera, T)
    T2 = np.asarray(cal.camera("k2").T_world_camera)
    p_world = np.array([0.3, -0.2, 1.0, 1.0])
    p_cam = np.linalg.inv(T2) @ p_world
    R = cv2.Rodrigues(np.array([0.0, 0.0, 0.3]))[0]
    assert np.allclose(p_cam[:3], R @ p_world[:3] + [0.1, 0.2, 3.0], atol=1e-12)  # rvec/tvec: world -> camera


def _rig(src: Path) -> dict:
    return yaml.safe_load((src / "rig.yaml").read_text())


def _set_rig(src: Path, rig: dict) -> None:
    (src / "rig.yaml").write_text(yaml.safe_dump(rig))


def _drop_fields(src: Path) -> None:
    rig = _rig(src)
    del rig["captures"][0]["end_s"]
    del rig["captures"][1]["kind"]
    _set_rig(src, rig)


def _intr_missing(src: Path) -> None:
    p = src / "k2" / "intrinsics.json"
    d = json.loads(p.read_text())
    del d["fx"], d["cy"], d["distortion"]
    p.write_text(json.dumps(d))


def _bad_png(src: Path) -> None:
    p = sorted((src / "k2" / "depth").iterdir(), key=lambda q: int(q.stem))[20]
    p.write_bytes(b"not a png")


def _eight_bit(src: Path) -> None:
    p = sorted((src / "k1" / "depth").iterdir(), key=lambda q: int(q.stem))[3]
    cv2.imwrite(str(p), np.zeros((48, 64), np.uint8))


def _repeat(src: Path) -> None:
    p = sorted((src / "k1" / "depth").iterdir(), key=lambda q: int(q.stem))[4]
    (p.parent / f"0{p.name}").write_bytes(p.read_bytes())


def _unknown_camera(src: Path) -> None:
    rig = _rig(src)
    rig["cameras"] = {"k1": None, "k2": None, "k3": None}
    _set_rig(src, rig)


def _empty_capture(src: Path) -> None:
    rig = _rig(src)
    rig["captures"].append({"name": "take-002", "kind": "take", "start_s": 5.0, "end_s": 6.0})
    _set_rig(src, rig)


def _clock_missing(src: Path) -> None:
    rig = _rig(src)
    rig["clock"] = {"kind": "per_camera", "cameras": {"k1": {"offset_ns": 0}}}
    _set_rig(src, rig)


def _non_rigid(src: Path) -> None:
    rig = _rig(src)
    rig["cameras"] = {"k1": {"T_world_camera": (2 * np.eye(4)).tolist()}, "k2": {"T_world_camera": np.eye(4).tolist()}}
    _set_rig(src, rig)


def _bad_name(src: Path) -> None:
    p = next((src / "k1" / "depth").iterdir())
    p.rename(p.parent / "frame_1.png")


BAD = {
    "missing rig fields": (_drop_fields, "rig.yaml", ["captures[0].end_s", "captures[1].kind"]),
    "missing intrinsics": (_intr_missing, "k2/intrinsics.json", ["fx", "cy", "distortion"]),
    "unreadable png": (_bad_png, "k2/depth/", ["not a readable PNG"]),
    "8-bit png": (_eight_bit, "k1/depth/", ["16-bit"]),
    "repeated timestamp": (_repeat, "k1/depth/", ["timestamp", "repeats k1/depth/"]),
    "unknown camera": (_unknown_camera, "rig.yaml", ["cameras.k3", "unknown camera"]),
    "capture without frames": (_empty_capture, "rig.yaml", ["captures[2]", "take-002", "no depth frame"]),
    "clock fields": (_clock_missing, "rig.yaml", ["clock.cameras.k1.drift_ppm", "clock.cameras.k2"]),
    "non-rigid pose": (_non_rigid, "rig.yaml", ["cameras.k1.T_world_camera", "rigid"]),
    "file name": (_bad_name, "k1/depth/frame_1.png", ["timestamp"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_one_line_naming_file_and_field_and_leaves_nothing(tmp_path: Path, case: str) -> None:
    mutate, file, words = BAD[case]
    src = make_folder(tmp_path / "rec")
    mutate(src)
    out = tmp_path / "s"
    with pytest.raises(ImportFailure) as ei:
        import_source(src, out, workers=2)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(file), f"{case}: {msg!r} does not start with {file!r}"
    for w in words:
        assert w in msg, f"{case}: {w!r} not in {msg!r}"
    assert _leftovers(tmp_path, out) == [], f"{case}: left {_leftovers(tmp_path, out)} behind"


def test_existing_non_empty_out_is_refused(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "rec")
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "keep.txt").write_text("x")
    with pytest.raises(ImportFailure, match="already exists"):
        import_source(src, tmp_path / "s")
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == ["keep.txt"]
