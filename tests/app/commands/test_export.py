"""`kinemesh export` on a processed take: every format written, read back, bad requests explained."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from tests._take_fixtures import make_processed_take

T = 8


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_processed_take(tmp_path_factory.mktemp("session"), n_frames=T)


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
