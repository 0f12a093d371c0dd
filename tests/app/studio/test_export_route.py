"""The studio's export of a processed take as OpenSim's folder: a job that uses the athlete's mass from the
profile, downloaded as a zip (streamed) that OpenSim opens."""

from __future__ import annotations

import io
import sys
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.studio.jobs import ExportTask, JobFailed
from app.studio.server import create_app
from app.studio.settings import StudioSettings
from tests._take_fixtures import make_processed_take

SETUP = "one-time-setup-token"
TAKE = "take-001"


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    app = create_app(StudioSettings(data_dir=tmp_path / "data", port=0, viewer_port=0), setup_token=SETUP,
                     preview_relay=False)  # fmt: skip
    with TestClient(app) as c:
        yield c


def _wait(client: TestClient, job_id: int, timeout_s: float = 240.0) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        job: dict[str, Any] = client.get(f"/api/v1/jobs/{job_id}").json()
        if job["state"] in ("done", "failed"):
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not finish")


def test_the_osim_export_downloads_as_a_zip_opensim_opens(client: TestClient, tmp_path: Path) -> None:
    import opensim as osim

    osim.Logger.removeFileSink()  # loading a model here must not leave opensim.log in the working directory
    r = client.post("/api/v1/auth/setup", json={"setup_token": SETUP, "username": "coach",
                                                "password": "a-strong-passphrase"})  # fmt: skip
    csrf = {"X-CSRF-Token": r.json()["csrf_token"]}
    athlete = client.post("/api/v1/athletes", json={"name": "Ana", "mass_kg": 61.5}, headers=csrf).json()
    s = client.post("/api/v1/sessions", json={"name": "Mon", "athlete_id": athlete["id"]}, headers=csrf).json()
    d = Path(s["directory"])
    make_processed_take(d, n_frames=5, take=TAKE)

    r = client.post(f"/api/v1/sessions/{s['id']}/export", json={"take": TAKE, "format": "osim"}, headers=csrf)
    assert r.status_code == 202, r.text
    job = _wait(client, r.json()["job_id"])
    assert job["state"] == "done", job
    assert job["result"]["mass_source"] == "athlete profile" and job["result"]["mass_kg"] == 61.5
    assert job["result"]["download"] == "opensim.zip"

    r = client.get(f"/api/v1/sessions/{s['id']}/exports/{TAKE}/opensim.zip")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    assert f'filename="{TAKE}_opensim.zip"' in r.headers["content-disposition"]
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        assert z.testzip() is None, "every entry's CRC checks"
        names = set(z.namelist())
        expected = {f"{TAKE}_opensim/{TAKE}{x}" for x in (".osim", ".trc", "_ik_setup.xml", "_ik.mot",
                                                          "_ik_marker_errors.sto")}  # fmt: skip
        assert names == expected, names
        z.extractall(tmp_path / "unzipped")
    model = osim.Model(str(tmp_path / "unzipped" / f"{TAKE}_opensim" / f"{TAKE}.osim"))
    model.initSystem()
    bodies = model.getBodySet()
    total = sum(bodies.get(i).getMass() for i in range(bodies.getSize()))
    assert bodies.getSize() == 15 and total == pytest.approx(61.5, rel=1e-6), "the segments weigh the athlete's mass"
    # Zipped while sent: nothing but the export's own folder is left in the session.
    assert sorted(p.name for p in (d / "exports" / TAKE).iterdir()) == ["opensim"]
    assert not list(d.rglob("*.zip")) and not list(d.rglob("*.tmp"))
    for bad in ("nothing.zip", "..%2F..%2Fresults.zip", "opensim"):
        assert client.get(f"/api/v1/sessions/{s['id']}/exports/{TAKE}/{bad}").status_code == 404, bad


def test_without_opensim_the_export_job_fails_naming_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """What the job's worker process runs, here: a one-line failure the console shows, nothing written."""
    d = make_processed_take(tmp_path / "s", n_frames=3, take=TAKE)
    monkeypatch.setitem(sys.modules, "opensim", None)
    with pytest.raises(JobFailed) as err:
        ExportTask(str(d), TAKE, "osim").run(lambda p: None)
    msg = err.value.message
    assert "kinemesh[opensim]" in msg and "\n" not in msg and msg.startswith("the export failed"), msg
    assert not (d / "exports" / TAKE / "opensim").exists()


def test_a_folder_is_zipped_in_pieces_while_it_is_sent(tmp_path: Path) -> None:
    """The zip comes out chunk by chunk as the files are read (never whole in memory, never on disk) and reads
    back byte for byte; a link out of the folder is left out."""
    import numpy as np

    from app.studio.routes_sessions import _zip_stream

    folder = tmp_path / "take-001"
    (folder / "sub").mkdir(parents=True)
    big = np.random.default_rng(0).bytes(600_000)  # incompressible: the chunks are the file's own size
    (folder / "a.bin").write_bytes(big)
    (folder / "sub" / "b.txt").write_text("knee_angle_r\n" * 1000)
    secret = tmp_path / "secret.txt"
    secret.write_text("not for download")
    (folder / "link.txt").symlink_to(secret)
    chunks = list(_zip_stream(folder, "take-001"))
    assert sum(1 for c in chunks if c) >= 5 and max(len(c) for c in chunks) < 200_000, [len(c) for c in chunks]
    with zipfile.ZipFile(io.BytesIO(b"".join(chunks))) as z:
        assert sorted(z.namelist()) == ["take-001/a.bin", "take-001/sub/b.txt"]
        assert z.read("take-001/a.bin") == big and z.read("take-001/sub/b.txt").startswith(b"knee_angle_r")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["secret.txt", "take-001"], "no temporary file"
