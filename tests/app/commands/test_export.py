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


def test_the_mass_comes_from_the_option_then_the_athlete_file_then_the_densities(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--mass-kg`` wins; a studio session's ``athlete.json`` is used without it; the JSON output says which."""
    from app.athlete import write_athlete_file

    d = make_processed_take(tmp_path / "s", n_frames=3)

    def export(*extra: str) -> dict[str, object]:
        assert main(["export", str(d), "--take", "take-001", "--format", "json", "--json", *extra]) == 0
        info: dict[str, object] = json.loads(capsys.readouterr().out)
        doc = json.loads(Path(str(info["files"][0])).read_text())  # type: ignore[index]
        assert info["mass_kg"] is None or doc["segments"]["total_mass_kg"] == pytest.approx(info["mass_kg"])
        return info

    plain = export()
    assert plain["mass_source"] == "mesh volume × densities" and plain["mass_kg"] is None
    write_athlete_file(d, 3, 61.5)
    info = export()
    assert (info["mass_source"], info["mass_kg"]) == ("athlete profile", 61.5)
    info = export("--mass-kg", "80")
    assert (info["mass_source"], info["mass_kg"]) == ("--mass-kg", 80.0)
    assert main(["export", str(d), "--take", "take-001", "--format", "c3d", "--json"]) == 0
    assert "mass_source" not in json.loads(capsys.readouterr().out), "a format without masses says nothing of it"
    (d / "athlete.json").write_text('{"mass_kg": 7000}')
    assert main(["export", str(d), "--take", "take-001", "--format", "json"]) == 2
    err = capsys.readouterr().err
    assert "athlete.json" in err and "--mass-kg" in err and len(err.strip().splitlines()) == 1, err
    (d / "athlete.json").write_text("{not json")
    assert main(["export", str(d), "--take", "take-001", "--format", "json"]) == 2
    assert "cannot be read" in capsys.readouterr().err
