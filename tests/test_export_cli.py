"""`kinemesh export` on a processed take: every format written, read back, bad requests explained."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from kinemesh_core.body_model import Y_UP_TO_Z_UP_ROTVEC, forward_batch, synthetic_smpl_like
from kinemesh_core.results import TakeResult, write_result

T = 8


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("session")
    (d / "session.json").write_text("{}")
    model = synthetic_smpl_like()
    rng = np.random.default_rng(0)
    poses = 0.2 * rng.normal(size=(T, model.n_joints, 3))
    poses[:, 0] = Y_UP_TO_Z_UP_ROTVEC
    transl = np.tile([1.5, 1.5, 0.0], (T, 1))
    _, joints = forward_batch(model, None, poses, transl)
    t = (np.arange(T) * 1e9 / 60).astype(np.int64) + 10**15
    K = 2 * T
    write_result(
        d,
        TakeResult(
            take="take-001",
            body_model_id=model.name,
            joint_names=model.joint_names,
            rate_hz=60.0,
            t_master_ns=t,
            poses=poses,
            transl=transl,
            joints=joints,
            nearest_fit=np.arange(T) * 2,
            gap_s=np.zeros(T),
            betas=np.zeros(model.n_betas),
            offsets=np.full(model.n_vertices, 0.01),
            fit_t_master_ns=np.linspace(t[0], t[-1], K).astype(np.int64),
            fit_sensor=np.array(["k1", "k2"] * T),
            fit_status=np.array(["ok"] * K),
            fit_rms_mm=np.full(K, 4.0),
            fit_inlier_fraction=np.full(K, 0.8),
            fit_poses=np.repeat(poses, 2, axis=0),
            fit_transl=np.repeat(transl, 2, axis=0),
        ),
    )
    return d


@pytest.mark.parametrize("fmt", ["c3d", "trc", "mot", "bvh", "glb", "ply", "csv", "json", "report"])
def test_every_format_is_written(session: Path, fmt: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", str(session), "--take", "take-001", "--format", fmt, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == T and info["rate_hz"] == 60.0
    files = [Path(p) for p in info["files"]]
    assert files and all(p.is_file() and p.stat().st_size > 0 for p in files)
    if fmt == "c3d":
        import ezc3d

        c = ezc3d.c3d(str(files[0]))
        labels = c["parameters"]["POINT"]["LABELS"]["value"]
        assert "J_pelvis" in labels and len(labels) > 24, "virtual surface markers + joint centres"
        assert c["data"]["points"].shape[2] == T
    if fmt == "ply":
        import trimesh

        assert len(files) == T
        assert trimesh.load(files[0], process=False).is_watertight
    if fmt == "json":
        doc = json.loads(files[0].read_text())
        assert len(doc["angles_deg"]["knee_r_flexion"]) == T
    if fmt == "report":
        assert {p.suffix for p in files} == {".png", ".pdf"}


def test_bad_requests_are_explained(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", str(session), "--take", "take-404", "--format", "c3d"]) == 2
    assert "no result for take 'take-404'" in capsys.readouterr().err
    assert main(["export", str(tmp_path), "--take", "take-001", "--format", "c3d"]) == 2
    assert "not a session folder" in capsys.readouterr().err
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    assert main(["export", str(session), "--take", "take-001", "--format", "bvh", "--out", str(blocker / "x.bvh")]) == 2
    assert "cannot" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["export", str(session), "--take", "take-001", "--format", "fbx"])
