"""The studio's session store: one SQLite file with numbered migrations.

Tables: users and their login sessions, athletes (with their body mass and the body shape kept between
sessions), sessions
(one folder on disk each), captures/takes, calibrations and processing jobs. Every call opens its own
connection (SQLite connections are not shared across threads); WAL mode lets the job runner write while
the web server reads.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinemesh_core.body_model import KnownShape, ModelId

MIGRATIONS: tuple[str, ...] = (
    # 1: the initial schema
    """
    CREATE TABLE users (
        id INTEGER PRIMARY KEY,
        username TEXT NOT NULL UNIQUE,
        password_hash TEXT NOT NULL,
        role TEXT NOT NULL CHECK (role IN ('admin', 'operator', 'viewer')),
        created REAL NOT NULL
    );
    CREATE TABLE login_sessions (
        token_hash TEXT PRIMARY KEY,
        user_id INTEGER NOT NULL REFERENCES users(id) ON DELETE CASCADE,
        csrf_token TEXT NOT NULL,
        created REAL NOT NULL,
        expires REAL NOT NULL
    );
    CREATE TABLE athletes (
        id INTEGER PRIMARY KEY,
        name TEXT NOT NULL,
        notes TEXT NOT NULL DEFAULT '',
        betas TEXT,
        created REAL NOT NULL
    );
    CREATE TABLE sessions (
        id INTEGER PRIMARY KEY,
        name TEXT NOT NULL,
        athlete_id INTEGER REFERENCES athletes(id) ON DELETE SET NULL,
        directory TEXT NOT NULL UNIQUE,
        created REAL NOT NULL
    );
    CREATE TABLE captures (
        id INTEGER PRIMARY KEY,
        session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
        name TEXT NOT NULL,
        kind TEXT NOT NULL CHECK (kind IN ('calibration', 'init', 'take')),
        state TEXT NOT NULL,
        detail TEXT NOT NULL DEFAULT '{}',
        created REAL NOT NULL,
        UNIQUE (session_id, name)
    );
    CREATE TABLE calibrations (
        id INTEGER PRIMARY KEY,
        session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
        verdict TEXT NOT NULL,
        report TEXT NOT NULL,
        created REAL NOT NULL
    );
    CREATE TABLE jobs (
        id INTEGER PRIMARY KEY,
        session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
        kind TEXT NOT NULL,
        target TEXT NOT NULL,
        state TEXT NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed')),
        progress REAL NOT NULL DEFAULT 0,
        message TEXT NOT NULL DEFAULT '',
        result TEXT NOT NULL DEFAULT '{}',
        created REAL NOT NULL,
        updated REAL NOT NULL
    );
    """,
    # 2: captures of kind 'check' (a calibration capture that re-checks the rig: has a camera moved?)
    """
    CREATE TABLE captures_v2 (
        id INTEGER PRIMARY KEY,
        session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
        name TEXT NOT NULL,
        kind TEXT NOT NULL CHECK (kind IN ('calibration', 'init', 'take', 'check')),
        state TEXT NOT NULL,
        detail TEXT NOT NULL DEFAULT '{}',
        created REAL NOT NULL,
        UNIQUE (session_id, name)
    );
    INSERT INTO captures_v2 SELECT id, session_id, name, kind, state, detail, created FROM captures;
    DROP TABLE captures;
    ALTER TABLE captures_v2 RENAME TO captures;
    """,
    # 3: the athlete's body mass (kg, optional; the segment masses of the exports are scaled to it)
    """
    ALTER TABLE athletes ADD COLUMN mass_kg REAL CHECK (mass_kg IS NULL OR (mass_kg >= 20 AND mass_kg <= 250));
    """,
    # 4: a running job's stage and its estimated time left (seconds, as of ``updated``; NULL: unknown)
    """
    ALTER TABLE jobs ADD COLUMN stage TEXT NOT NULL DEFAULT '';
    ALTER TABLE jobs ADD COLUMN eta_s REAL;
    """,
)


class StoreError(Exception):
    """A request the store cannot satisfy (unknown id, duplicate name); the message is for the user."""


@dataclass(frozen=True)
class User:
    id: int
    username: str
    password_hash: str
    role: str


class Store:
    """Typed access to the studio database at ``path`` (created and migrated on first use)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._migrate()

    @contextmanager
    def _conn(self) -> Iterator[sqlite3.Connection]:
        conn = sqlite3.connect(self.path, timeout=10.0)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA foreign_keys = ON")
        try:
            with conn:
                yield conn
        finally:
            conn.close()

    def _migrate(self) -> None:
        with self._lock, self._conn() as c:
            c.execute("PRAGMA journal_mode = WAL")
            c.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
            row = c.execute("SELECT version FROM schema_version").fetchone()
            current = int(row[0]) if row else 0
            if current > len(MIGRATIONS):
                raise StoreError(
                    f"the studio database {self.path} was written by a newer Kinemesh "
                    f"(schema {current}, this version knows {len(MIGRATIONS)}): upgrade Kinemesh"
                )
            for version in range(current, len(MIGRATIONS)):
                c.executescript(MIGRATIONS[version])
            if row is None:
                c.execute("INSERT INTO schema_version VALUES (?)", (len(MIGRATIONS),))
            else:
                c.execute("UPDATE schema_version SET version = ?", (len(MIGRATIONS),))

    @property
    def schema_version(self) -> int:
        with self._conn() as c:
            return int(c.execute("SELECT version FROM schema_version").fetchone()[0])

    # users ---------------------------------------------------------------------------------------
    def user_count(self) -> int:
        with self._conn() as c:
            return int(c.execute("SELECT COUNT(*) FROM users").fetchone()[0])

    def add_user(self, username: str, password_hash: str, role: str) -> User:
        try:
            with self._conn() as c:
                cur = c.execute(
                    "INSERT INTO users (username, password_hash, role, created) VALUES (?, ?, ?, ?)",
                    (username, password_hash, role, time.time()),
                )
        except sqlite3.IntegrityError:
            raise StoreError(f"a user named {username!r} already exists") from None
        return User(int(cur.lastrowid or 0), username, password_hash, role)

    def get_user(self, username: str) -> User | None:
        with self._conn() as c:
            r = c.execute(
                "SELECT id, username, password_hash, role FROM users WHERE username = ?", (username,)
            ).fetchone()
        return User(r["id"], r["username"], r["password_hash"], r["role"]) if r else None

    def list_users(self) -> list[dict[str, Any]]:
        with self._conn() as c:
            return [dict(r) for r in c.execute("SELECT id, username, role, created FROM users ORDER BY id")]

    def add_login(self, token_hash: str, user_id: int, csrf_token: str, ttl_s: float) -> None:
        now = time.time()
        with self._conn() as c:
            c.execute("DELETE FROM login_sessions WHERE expires < ?", (now,))
            c.execute(
                "INSERT INTO login_sessions VALUES (?, ?, ?, ?, ?)", (token_hash, user_id, csrf_token, now, now + ttl_s)
            )

    def get_login(self, token_hash: str) -> tuple[User, str] | None:
        with self._conn() as c:
            r = c.execute(
                "SELECT u.id, u.username, u.password_hash, u.role, l.csrf_token FROM login_sessions l "
                "JOIN users u ON u.id = l.user_id WHERE l.token_hash = ? AND l.expires > ?",
                (token_hash, time.time()),
            ).fetchone()
        if r is None:
            return None
        return User(r["id"], r["username"], r["password_hash"], r["role"]), r["csrf_token"]

    def delete_login(self, token_hash: str) -> None:
        with self._conn() as c:
            c.execute("DELETE FROM login_sessions WHERE token_hash = ?", (token_hash,))

    # athletes ------------------------------------------------------------------------------------
    def add_athlete(self, name: str, notes: str = "", mass_kg: float | None = None) -> dict[str, Any]:
        with self._conn() as c:
            cur = c.execute(
                "INSERT INTO athletes (name, notes, mass_kg, created) VALUES (?, ?, ?, ?)",
                (name, notes, mass_kg, time.time()),
            )
        return self.get_athlete(int(cur.lastrowid or 0))

    def update_athlete(self, athlete_id: int, **fields: Any) -> dict[str, Any]:
        """Change the athlete's ``name``, ``notes`` and/or ``mass_kg`` (None clears the mass); the others stay."""
        unknown = set(fields) - {"name", "notes", "mass_kg"}
        if unknown:
            raise StoreError(f"an athlete has no field {', '.join(sorted(unknown))}")
        self.get_athlete(athlete_id)
        if fields:
            sets = ", ".join(f"{k} = ?" for k in fields)
            with self._conn() as c:
                c.execute(f"UPDATE athletes SET {sets} WHERE id = ?", (*fields.values(), athlete_id))
        return self.get_athlete(athlete_id)

    def get_athlete(self, athlete_id: int) -> dict[str, Any]:
        with self._conn() as c:
            r = c.execute("SELECT * FROM athletes WHERE id = ?", (athlete_id,)).fetchone()
        if r is None:
            raise StoreError(f"no athlete with id {athlete_id}")
        d = dict(r)
        # The betas column holds {"betas": [...], "body_model": {"name", "version"}}; a bare list (written before
        # shapes named their model) reads with body_model None, and is never used to seed a fit.
        shape = json.loads(d["betas"]) if d["betas"] else None
        if isinstance(shape, dict):
            d["betas"], d["body_model"] = shape.get("betas"), shape.get("body_model")
        else:
            d["betas"], d["body_model"] = shape, None
        return d

    def list_athletes(self) -> list[dict[str, Any]]:
        with self._conn() as c:
            ids = [r[0] for r in c.execute("SELECT id FROM athletes ORDER BY name, id")]
        return [self.get_athlete(i) for i in ids]

    def set_athlete_shape(self, athlete_id: int, betas: list[float], model_id: ModelId | None = None) -> None:
        """Keep the athlete's shape with the model it belongs to (``model_id``: ``BodyModel.identity``)."""
        body = {"betas": [float(b) for b in betas], "body_model": None if model_id is None else model_id.to_dict()}
        with self._conn() as c:
            n = c.execute("UPDATE athletes SET betas = ? WHERE id = ?", (json.dumps(body), athlete_id)).rowcount
        if n == 0:
            raise StoreError(f"no athlete with id {athlete_id}")

    def athlete_shape(self, athlete_id: int) -> KnownShape | None:
        """The athlete's kept shape with its model id, or None (no shape, or one stored without its model)."""
        a = self.get_athlete(athlete_id)
        if not a["betas"] or not a["body_model"]:
            return None
        return KnownShape(np.asarray(a["betas"], dtype=np.float64), ModelId.from_dict(a["body_model"]))

    # sessions, captures --------------------------------------------------------------------------
    def add_session(self, name: str, directory: str, athlete_id: int | None) -> dict[str, Any]:
        if athlete_id is not None:
            self.get_athlete(athlete_id)
        try:
            with self._conn() as c:
                cur = c.execute(
                    "INSERT INTO sessions (name, athlete_id, directory, created) VALUES (?, ?, ?, ?)",
                    (name, athlete_id, directory, time.time()),
                )
        except sqlite3.IntegrityError:
            raise StoreError(f"the folder {directory} already belongs to another session") from None
        return self.get_session(int(cur.lastrowid or 0))

    def get_session(self, session_id: int) -> dict[str, Any]:
        with self._conn() as c:
            r = c.execute("SELECT * FROM sessions WHERE id = ?", (session_id,)).fetchone()
        if r is None:
            raise StoreError(f"no session with id {session_id}")
        return dict(r)

    def list_sessions(self) -> list[dict[str, Any]]:
        with self._conn() as c:
            return [dict(r) for r in c.execute("SELECT * FROM sessions ORDER BY created DESC")]

    def athlete_sessions(self, athlete_id: int) -> list[dict[str, Any]]:
        with self._conn() as c:
            return [
                dict(r) for r in c.execute("SELECT * FROM sessions WHERE athlete_id = ? ORDER BY id", (athlete_id,))
            ]

    def upsert_capture(self, session_id: int, name: str, kind: str, state: str, detail: dict[str, Any]) -> None:
        self.get_session(session_id)
        with self._conn() as c:
            c.execute(
                "INSERT INTO captures (session_id, name, kind, state, detail, created) VALUES (?, ?, ?, ?, ?, ?) "
                "ON CONFLICT (session_id, name) DO UPDATE SET state = excluded.state, detail = excluded.detail",
                (session_id, name, kind, state, json.dumps(detail), time.time()),
            )

    def list_captures(self, session_id: int) -> list[dict[str, Any]]:
        with self._conn() as c:
            rows = [
                dict(r) for r in c.execute("SELECT * FROM captures WHERE session_id = ? ORDER BY id", (session_id,))
            ]
        for r in rows:
            r["detail"] = json.loads(r["detail"])
        return rows

    def add_calibration(self, session_id: int, verdict: str, report: dict[str, Any]) -> int:
        with self._conn() as c:
            cur = c.execute(
                "INSERT INTO calibrations (session_id, verdict, report, created) VALUES (?, ?, ?, ?)",
                (session_id, verdict, json.dumps(report), time.time()),
            )
        return int(cur.lastrowid or 0)

    def latest_calibration(self, session_id: int) -> dict[str, Any] | None:
        with self._conn() as c:
            r = c.execute(
                "SELECT * FROM calibrations WHERE session_id = ? ORDER BY id DESC LIMIT 1", (session_id,)
            ).fetchone()
        if r is None:
            return None
        d = dict(r)
        d["report"] = json.loads(d["report"])
        return d

    # jobs ----------------------------------------------------------------------------------------
    def add_job(self, session_id: int, kind: str, target: str) -> int:
        now = time.time()
        with self._conn() as c:
            cur = c.execute(
                "INSERT INTO jobs (session_id, kind, target, state, created, updated) VALUES (?, ?, ?, 'queued', ?, ?)",
                (session_id, kind, target, now, now),
            )
        return int(cur.lastrowid or 0)

    def update_job(
        self,
        job_id: int,
        *,
        state: str | None = None,
        progress: float | None = None,
        message: str | None = None,
        result: dict[str, Any] | None = None,
        stage: str | None = None,
        eta_s: float | None = None,
    ) -> None:
        """Change the given columns (None: unchanged). A ``stage`` comes with its ``eta_s`` (None there: unknown),
        an end state (``done``/``failed``) clears the estimate."""
        sets: list[str] = ["updated = ?"]
        args: list[Any] = [time.time()]
        res = None if result is None else json.dumps(result)
        for col, val in (("state", state), ("progress", progress), ("message", message), ("result", res),
                         ("stage", stage)):  # fmt: skip
            if val is not None:
                sets.append(f"{col} = ?")
                args.append(val)
        if stage is not None or state in ("done", "failed"):
            sets.append("eta_s = ?")
            args.append(None if eta_s is None or state in ("done", "failed") else float(eta_s))
        with self._conn() as c:
            c.execute(f"UPDATE jobs SET {', '.join(sets)} WHERE id = ?", (*args, job_id))

    def get_job(self, job_id: int) -> dict[str, Any]:
        with self._conn() as c:
            r = c.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if r is None:
            raise StoreError(f"no job with id {job_id}")
        return self._job(r)

    @staticmethod
    def _job(r: sqlite3.Row) -> dict[str, Any]:
        """The job as the API shows it; ``eta_s`` counts down from its last estimate (made at ``updated``)."""
        d = dict(r)
        d["result"] = json.loads(d["result"])
        eta = d.get("eta_s")
        if eta is not None:
            d["eta_s"] = round(max(0.0, float(eta) - max(0.0, time.time() - float(d["updated"]))), 1)
        return d

    def list_jobs(self, session_id: int | None = None) -> list[dict[str, Any]]:
        with self._conn() as c:
            if session_id is None:
                rows = c.execute("SELECT * FROM jobs ORDER BY id DESC LIMIT 200")
            else:
                rows = c.execute("SELECT * FROM jobs WHERE session_id = ? ORDER BY id DESC", (session_id,))
            return [self._job(r) for r in rows]

    def fail_interrupted_jobs(self) -> int:
        """Jobs left 'running' by a previous process that died: mark them failed with a reason."""
        with self._conn() as c:
            return c.execute(
                "UPDATE jobs SET state = 'failed', message = 'interrupted: the studio stopped while this job ran; "
                "start it again' WHERE state IN ('running', 'queued')"
            ).rowcount
