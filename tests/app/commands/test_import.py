"""`kinemesh import` and `kinemesh calibrate --from` on small folders; one slow end-to-end `kinemesh process`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from app.cli import main
from kinemesh_core.calibration import load_calibration
from tests._e2e_session import E2ESession, kinemesh
from tests.core.importing._folders import make_folder


def _err_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("kinemesh ")]
    assert len(lines) == 1, err
    return lines[0]


def test_import_json_then_inspect(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = make_folder(tmp_path / "rec")
    assert main(["import", str(src), "--out", str(tmp_path / "s"), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["depth_frames"] == 60 and [c["name"] for c in d["captures"]] == ["init-001", "take-001"]
    assert d["captures"][0]["depth_frames"] == {"k1": 15, "k2": 15}
    assert main(["inspect", str(tmp_path / "s"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True


def test_import_bad_input_is_exit_2_one_line_and_no_session(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = make_folder(tmp_path / "rec")
    rig = yaml.safe_load((src / "rig.yaml").read_text())
    del rig["clock"]
    rig["captures"][0]["kind"] = "warmup"
    (src / "rig.yaml").write_text(yaml.safe_dump(rig))
    assert main(["import", str(src), "--out", str(tmp_path / "s")]) == 2
    line = _err_line(capsys.readouterr().err)
    assert line.startswith("kinemesh import: rig.yaml: missing field clock;") and "captures[0].kind" in line, line
    assert not (tmp_path / "s").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".s.")]


def test_calibrate_from_both_formats(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_folder(tmp_path / "rec")
    assert main(["import", str(tmp_path / "rec"), "--out", str(tmp_path / "s")]) == 0
    capsys.readouterr()
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 1.5]
    f1 = tmp_path / "poses.yaml"
    f1.write_text(
        yaml.safe_dump(
            {
                "cameras": {
                    "k1": {"T_world_camera": T.tolist()},
                    "k2": {"T_world_camera": T.tolist(), "depth_bias_mm": 3.5},
                }
            }
        )
    )
    assert main(["calibrate", str(tmp_path / "s"), "--from", str(f1), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["verdict"] == "good" and d["grid"] is None
    cal = load_calibration(tmp_path / "s" / "calibration.json")
    assert np.allclose(cal.camera("k1").T_world_camera, T) and cal.camera("k2").depth_bias_mm == 3.5
    f2 = tmp_path / "opencv.json"
    f2.write_text(
        json.dumps(
            {
                "k1": {"rvec": [[0.1], [0.2], [0.3]], "tvec": [0.5, 0.0, 2.0]},
                "k2": {"rvec": [0, 0, 0], "tvec": [0, 0, 3]},
            }
        )
    )
    assert main(["calibrate", str(tmp_path / "s"), "--from", str(f2)]) == 0
    capsys.readouterr()
    T2 = np.asarray(load_calibration(tmp_path / "s" / "calibration.json").camera("k2").T_world_camera)
    assert np.allclose(T2[:3, 3], [0, 0, -3])  # world -> camera inverted: the camera sits at -tvec


def test_calibrate_from_a_bad_file_names_every_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_folder(tmp_path / "rec")
    assert main(["import", str(tmp_path / "rec"), "--out", str(tmp_path / "s")]) == 0
    bad = tmp_path / "bad.yaml"
    skew = np.eye(4)
    skew[0, 1] = 0.3
    bad.write_text(
        yaml.safe_dump({"cameras": {"k1": {"rvec": [0, 0, 0]}, "k2": {"T_world_camera": skew.tolist()}, "k9": {}}})
    )
    capsys.readouterr()
    assert main(["calibrate", str(tmp_path / "s"), "--from", str(bad)]) == 2
    line = _err_line(capsys.readouterr().err)
    for w in (str(bad), "cameras.k1.tvec: missing", "cameras.k2.T_world_camera", "rigid", "cameras.k9: unknown camera"):
        assert w in line, (w, line)
    assert not (tmp_path / "s" / "calibration.json").exists()


def test_process_without_any_clock_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A recording with neither clock exchanges nor a stored clock model: a sentence, not a traceback."""
    from kinemesh_core.recording import (
        CaptureInfo,
        Frame,
        RecordingWriter,
        SensorInfo,
        SessionManifest,
        recording_path,
        write_manifest,
    )
    from tests._recording_fixtures import tiny_intrinsics

    s = tmp_path / "s"
    caps = (CaptureInfo("init-001", "init"), CaptureInfo("take-001", "take"))
    write_manifest(s, SessionManifest("s", (SensorInfo("k1", "other", tiny_intrinsics()),), caps))
    for c in ("init-001", "take-001"):
        with RecordingWriter(recording_path(s, c, "k1"), sensor_id="k1", capture=c) as w:
            w.write_frame(Frame("k1", c, 0, 10, np.zeros((48, 64), np.uint16)))
    assert main(["process", str(s), "--take", "take-001", "--model", "synthetic"]) == 2
    line = _err_line(capsys.readouterr().err)
    assert "k1/init-001: cannot map its frames to master time" in line and "clock" in line, line


FLOOR_AT_M = 0.06  # the imported rig's floor height in its own world


@pytest.mark.slow
def test_process_an_imported_session_end_to_end(e2e_session: E2ESession, tmp_path: Path) -> None:
    """The shared simulated session written out as a generic folder (PNG depth named by master time, a shared
    clock, the calibration's poses and depth biases in rig.yaml, the init and the first 0.8 s of the take), imported,
    then `kinemesh process`: the imported session is an ordinary one. The rig's world has its origin 6 cm under the
    floor (a calibration from another tool): the processing finds the floor, says so, and gives the joints in
    that world, on the truth raised by 6 cm."""
    import cv2

    from kinemesh_core.recording import open_session

    s = open_session(e2e_session.path)
    cal = load_calibration(e2e_session.path / "calibration.json")
    src = tmp_path / "rec"
    init = s.captures("init")[0].name
    rig: dict = {"clock": {"kind": "shared"}, "cameras": {}, "captures": []}
    for cap, keep_s in ((init, 10.0), (e2e_session.take, 0.8)):
        t_lo = t_hi = None
        for f in s.frames(cap):
            if t_lo is not None and f.t_master_ns > t_lo + keep_s * 1e9:
                break
            t_lo = f.t_master_ns if t_lo is None else t_lo
            t_hi = f.t_master_ns
            (src / f.sensor_id / "depth").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(src / f.sensor_id / "depth" / f"{f.t_master_ns}.png"), f.depth_mm)
        assert t_lo is not None and t_hi is not None
        rig["captures"].append({"name": cap, "kind": s.manifest.capture(cap).kind, "start_s": (t_lo - 1e6) / 1e9,
                                "end_s": (t_hi + 1e6) / 1e9})  # fmt: skip
    for info in s.manifest.sensors:
        d = info.depth.to_dict()
        (src / info.sensor_id / "intrinsics.json").write_text(json.dumps({**d, "depth_unit_m": 0.001}))
        c = cal.camera(info.sensor_id)
        T = np.asarray(c.T_world_camera, dtype=np.float64).copy()
        T[2, 3] += FLOOR_AT_M
        rig["cameras"][info.sensor_id] = {"T_world_camera": T.tolist(), "depth_bias_mm": float(c.depth_bias_mm)}
    (src / "rig.yaml").write_text(yaml.safe_dump(rig))
    out = tmp_path / "imported"
    r = kinemesh("import", str(src), "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    p = kinemesh("process", str(out), "--take", e2e_session.take, "--json")
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout)
    assert summary["frames_fitted"] >= 60 and summary["frames_lost"] == 0, summary
    import re

    said = re.search(r"the floor is (\d+) mm above z = 0 of the calibration and tilted 0.0 deg", p.stderr)
    assert said is not None and abs(int(said.group(1)) - 1000 * FLOOR_AT_M) <= 5, p.stderr[-3000:]
    from kinemesh_core.results import read_result
    from kinemesh_core.simulation.truth import read_truth

    res = read_result(out, e2e_session.take)
    truth = read_truth(e2e_session.path)
    ct = truth.capture(e2e_session.take)
    tp = truth.master_ns_to_s(res.t_master_ns)
    inside = (tp >= ct.t_s[0]) & (tp <= ct.t_s[-1])
    true = np.stack([np.stack([np.interp(tp, ct.t_s, ct.joints[:, j, k]) for k in range(3)], -1)
                     for j in range(ct.joints.shape[1])], 1)  # fmt: skip
    true[..., 2] += FLOOR_AT_M
    err_mm = 1000 * np.linalg.norm(res.joints - true, axis=2)[inside]
    assert float(err_mm.mean()) < 15.0, float(err_mm.mean())
