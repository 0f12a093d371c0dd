"""The studio's SQLite store (a real file) and the account primitives."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from app.studio.auth import (
    PasswordPolicyError,
    check_password_policy,
    hash_password,
    role_allows,
    token_hash,
    verify_password,
)
from app.studio.store import MIGRATIONS, Store, StoreError


def test_password_hash_is_salted_scrypt_and_verifies() -> None:
    h1, h2 = hash_password("correct horse battery"), hash_password("correct horse battery")
    assert h1.startswith("scrypt$") and h1 != h2, "each hash has its own salt"
    assert verify_password("correct horse battery", h1)
    assert not verify_password("correct horse batterz", h1)
    assert not verify_password("x", "not-a-hash")
    with pytest.raises(PasswordPolicyError, match="at least"):
        check_password_policy("short", "coach")
    with pytest.raises(PasswordPolicyError, match="differ"):
        check_password_policy("coachcoach", "CoachCoach")
    assert (
        role_allows("admin", "viewer") and role_allows("operator", "operator") and not role_allows("viewer", "operator")
    )


def test_store_migrates_once_and_keeps_data(tmp_path: Path) -> None:
    db = tmp_path / "studio.sqlite3"
    s = Store(db)
    assert s.schema_version == len(MIGRATIONS)
    user = s.add_user("coach", hash_password("a-long-password"), "admin")
    with pytest.raises(StoreError, match="already exists"):
        s.add_user("coach", "x", "viewer")
    s.add_login(token_hash("tok"), user.id, "csrf", ttl_s=60)
    again = Store(db)  # reopening runs no migration twice and loses nothing
    assert again.user_count() == 1
    found = again.get_login(token_hash("tok"))
    assert found is not None and found[0].username == "coach" and found[1] == "csrf"
    again.add_login(token_hash("old"), user.id, "c2", ttl_s=-1)
    assert again.get_login(token_hash("old")) is None, "expired sessions are refused"


def test_newer_schema_is_refused_with_advice(tmp_path: Path) -> None:
    db = tmp_path / "studio.sqlite3"
    Store(db)
    with sqlite3.connect(db) as c:
        c.execute("UPDATE schema_version SET version = 99")
    with pytest.raises(StoreError, match="newer Kinemesh"):
        Store(db)


def test_athletes_sessions_captures_jobs(tmp_path: Path) -> None:
    s = Store(tmp_path / "db.sqlite3")
    a = s.add_athlete("Ana", "sprinter")
    s.set_athlete_shape(a["id"], [0.1, -0.2])
    assert s.get_athlete(a["id"])["betas"] == [0.1, -0.2]
    assert s.athlete_shape(a["id"]) is None, "a shape without its model id seeds nothing"
    with pytest.raises(StoreError, match="no athlete"):
        s.add_session("x", str(tmp_path / "x"), 999)
    sess = s.add_session("Monday", str(tmp_path / "s1"), a["id"])
    with pytest.raises(StoreError, match="already belongs"):
        s.add_session("again", str(tmp_path / "s1"), None)
    s.upsert_capture(sess["id"], "take-001", "take", "recording", {})
    s.upsert_capture(sess["id"], "take-001", "take", "transferred", {"frames": 90})
    caps = s.list_captures(sess["id"])
    assert len(caps) == 1 and caps[0]["state"] == "transferred" and caps[0]["detail"] == {"frames": 90}
    job = s.add_job(sess["id"], "process", "take-001")
    s.update_job(job, state="running", progress=0.5)
    assert s.get_job(job)["progress"] == 0.5
    assert s.fail_interrupted_jobs() == 1
    assert "interrupted" in s.get_job(job)["message"] and s.get_job(job)["state"] == "failed"


def test_schema_1_databases_migrate_to_check_captures(tmp_path: Path) -> None:
    import sqlite3

    db = tmp_path / "old.sqlite3"
    c = sqlite3.connect(db)
    c.executescript(MIGRATIONS[0])
    c.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
    c.execute("INSERT INTO schema_version VALUES (1)")
    c.execute("INSERT INTO sessions (name, directory, created) VALUES ('a', '/x', 1)")
    c.execute(
        "INSERT INTO captures (session_id, name, kind, state, created) VALUES (1, 'calibration', 'calibration', 'ok', 1)"
    )
    c.commit()
    c.close()
    s = Store(db)
    assert s.schema_version == len(MIGRATIONS) >= 2
    assert [x["name"] for x in s.list_captures(1)] == ["calibration"], "migration 2 kept the captures"
    s.upsert_capture(1, "s1-calibration-check-1", "check", "recording", {})
    assert [x["kind"] for x in s.list_captures(1)] == ["calibration", "check"]


def test_the_athletes_shape_keeps_its_model_id(tmp_path: Path) -> None:
    import json

    from kinemesh_core.body_model import ModelId, synthetic_smpl_like

    db = tmp_path / "db.sqlite3"
    s = Store(db)
    a = s.add_athlete("Ana")
    assert s.athlete_shape(a["id"]) is None and s.get_athlete(a["id"])["body_model"] is None
    mid = synthetic_smpl_like().identity
    s.set_athlete_shape(a["id"], [0.1, -0.2], mid)
    got = s.get_athlete(a["id"])
    assert got["betas"] == [0.1, -0.2] and ModelId.from_dict(got["body_model"]) == mid
    shape = s.athlete_shape(a["id"])
    assert shape is not None and shape.model == mid and list(shape.betas) == [0.1, -0.2]
    with sqlite3.connect(db) as c:  # a profile written before shapes named their model: a bare list
        c.execute("UPDATE athletes SET betas = ? WHERE id = ?", (json.dumps([0.3]), a["id"]))
    assert s.get_athlete(a["id"])["betas"] == [0.3] and s.athlete_shape(a["id"]) is None


def test_a_schema_2_database_gains_the_athletes_mass_and_keeps_its_rows(tmp_path: Path) -> None:
    """A studio database written before athletes had a mass (schema 2, a real file) opens, migrates once and
    keeps its athletes, shapes and sessions; the mass is then stored, checked by SQLite too, and cleared."""
    import json

    db = tmp_path / "old.sqlite3"
    c = sqlite3.connect(db)
    for script in MIGRATIONS[:2]:
        c.executescript(script)
    c.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
    c.execute("INSERT INTO schema_version VALUES (2)")
    shape = json.dumps({"betas": [0.2], "body_model": {"name": "synthetic", "version": "1"}})
    c.execute("INSERT INTO athletes (name, notes, betas, created) VALUES ('Ana', 'sprinter', ?, 1)", (shape,))
    c.execute("INSERT INTO sessions (name, athlete_id, directory, created) VALUES ('Mon', 1, '/x', 1)")
    c.execute(
        "INSERT INTO jobs (session_id, kind, target, state, created, updated) VALUES (1, 'process', 't', 'done', 1, 1)"
    )
    c.commit()
    c.close()
    s = Store(db)
    assert s.schema_version == len(MIGRATIONS) >= 4
    job = s.get_job(1)
    assert (job["state"], job["stage"], job["eta_s"]) == ("done", "", None), "an old job gains an unknown estimate"
    a = s.get_athlete(1)
    assert (a["name"], a["notes"], a["betas"], a["mass_kg"]) == ("Ana", "sprinter", [0.2], None)
    assert [x["name"] for x in s.athlete_sessions(1)] == ["Mon"]
    assert s.update_athlete(1, mass_kg=72.5)["mass_kg"] == 72.5
    assert Store(db).get_athlete(1)["mass_kg"] == 72.5, "reopening migrates nothing twice"
    with pytest.raises(sqlite3.IntegrityError):  # the database refuses a mass no person has
        s.update_athlete(1, mass_kg=400.0)
    assert s.update_athlete(1, mass_kg=None)["mass_kg"] is None
    assert s.add_athlete("Ben", mass_kg=80.0)["mass_kg"] == 80.0
    with pytest.raises(StoreError, match="no field"):
        s.update_athlete(1, betas="[]")
