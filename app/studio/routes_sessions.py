"""Athletes, sessions, captures (record → transfer), calibration, processing and exports."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field

from app.athlete import MASS_MAX_KG, MASS_MIN_KG, write_athlete_file
from app.studio.deps import MAX_ID, OperatorDep, RowId, StoreDep, ViewerDep
from app.studio.jobs import CalibrateTask, CheckTask, ExportTask, ProcessTask

log = logging.getLogger(__name__)
router = APIRouter(prefix="/api/v1", tags=["sessions"])

_NAME = r"^[\w .,'()-]{1,80}$"
TAKE_NAME = r"^(s\d{1,9}-)?take-\d{3}$"  # s<session id>-take-NNN (see _next_capture_name)
#: What a capture's detail keeps when it is transferred again (a retry, a restart): how it was recorded and ended.
DETAIL_KEPT = ("sensors", "not_started", "stopped", "restarted", "ended_by_sensor")
EXPORT_FORMATS = ("c3d", "trc", "mot", "osim", "bvh", "glb", "ply", "csv", "json")


# The athlete's body mass (kg), optional: the exports scale the segment masses to it (app.athlete).
MassKg = Annotated[float, Field(ge=MASS_MIN_KG, le=MASS_MAX_KG, allow_inf_nan=False)]


class AthleteCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=_NAME)
    notes: str = Field(default="", max_length=2000)
    mass_kg: MassKg | None = None


class AthleteUpdate(BaseModel):
    """The fields to change; ``mass_kg: null`` clears the mass."""

    model_config = ConfigDict(extra="forbid")
    name: str | None = Field(default=None, pattern=_NAME)
    notes: str | None = Field(default=None, max_length=2000)
    mass_kg: MassKg | None = None


class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=_NAME)
    athlete_id: int | None = Field(default=None, ge=1, le=MAX_ID)


class CaptureStart(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["calibration", "init", "take", "check"]  # check: has a camera moved since calibration?
    duration_s: float | None = Field(default=None, gt=0, le=600, description="stop automatically after this long")


class ProcessRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    take: str = Field(pattern=TAKE_NAME)


class ExportRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    take: str = Field(pattern=TAKE_NAME)
    format: Literal["c3d", "trc", "mot", "osim", "bvh", "glb", "ply", "csv", "json"]


def _session(store: StoreDep, session_id: int) -> tuple[dict[str, Any], Path]:
    s = store.get_session(session_id)
    return s, Path(s["directory"])


def _marker_grid(app: Any) -> Any:
    """The rig's floor-marker layout (settings ``marker_grid`` or ``grid``), written into every session."""
    cached = getattr(app.state, "marker_grid_layout", None)
    if cached is not None:
        return cached
    from kinemesh_core.calibration.grids import load_grid
    from kinemesh_core.marker_grid import MarkerGrid

    settings = app.state.settings
    grid = MarkerGrid.from_dict(dict(settings.marker_grid)) if settings.marker_grid else load_grid(settings.grid)
    app.state.marker_grid_layout = grid
    return grid


def _safe_dir_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-")[:40] or "session"


# athletes ------------------------------------------------------------------------------------------
@router.get("/athletes")
async def athletes(store: StoreDep, user: ViewerDep) -> dict[str, Any]:
    return {"athletes": store.list_athletes()}


@router.post("/athletes", status_code=201)
async def add_athlete(body: AthleteCreate, store: StoreDep, user: OperatorDep) -> dict[str, Any]:
    return store.add_athlete(body.name, body.notes, body.mass_kg)


@router.patch("/athletes/{athlete_id}")
async def edit_athlete(athlete_id: RowId, body: AthleteUpdate, store: StoreDep, user: OperatorDep) -> dict[str, Any]:
    """Change the athlete's name, notes or body mass; a new mass is written into every session of the athlete
    (``SESSION/athlete.json``), so later exports of those sessions use it."""
    fields = {k: getattr(body, k) for k in body.model_fields_set}
    for k in ("name", "notes"):
        if k in fields and fields[k] is None:
            raise HTTPException(422, f"{k} cannot be null")
    athlete = store.update_athlete(athlete_id, **fields)
    if "mass_kg" in fields:
        for s in store.athlete_sessions(athlete_id):
            seed_session_athlete(store, s)
    return athlete


def seed_session_athlete(store: StoreDep, session: dict[str, Any]) -> None:
    """Write the athlete's body mass into the session folder (``athlete.json``, none without a mass), for the
    session's exports; a session folder that is gone is left alone."""
    if session.get("athlete_id") is None:
        return
    d = Path(session["directory"])
    if not d.is_dir():
        return
    athlete = store.get_athlete(int(session["athlete_id"]))
    try:
        write_athlete_file(d, int(athlete["id"]), athlete.get("mass_kg"))
    except OSError as exc:
        log.warning("could not write the athlete's mass into %s: %s", d, exc)


# sessions ------------------------------------------------------------------------------------------
@router.get("/sessions")
async def sessions(store: StoreDep, user: ViewerDep) -> dict[str, Any]:
    return {"sessions": store.list_sessions()}


@router.post("/sessions", status_code=201)
async def add_session(body: SessionCreate, request: Request, store: StoreDep, user: OperatorDep) -> dict[str, Any]:
    root: Path = request.app.state.settings.sessions_dir
    n = len(store.list_sessions()) + 1
    directory = root / f"{n:04d}-{_safe_dir_name(body.name)}"
    while directory.exists():
        n += 1
        directory = root / f"{n:04d}-{_safe_dir_name(body.name)}"
    if body.athlete_id is not None:
        store.get_athlete(body.athlete_id)  # a refused request leaves no folder behind
    directory.mkdir(parents=True)
    try:
        session = store.add_session(body.name, str(directory.resolve()), body.athlete_id)
    except BaseException:
        directory.rmdir()
        raise
    from app.studio.routes_body import seed_session_shape

    seed_session_shape(store, session)  # the athlete's shape from earlier sessions seeds this one's initialization
    seed_session_athlete(store, session)  # the athlete's mass, for the exports' segment masses
    return session


@router.get("/sessions/{session_id}")
async def session_detail(session_id: RowId, request: Request, store: StoreDep, user: ViewerDep) -> dict[str, Any]:
    s, d = _session(store, session_id)
    calib = None
    path = d / "calibration.json"
    if path.exists():
        try:
            calib = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            calib = {"error": f"calibration.json cannot be read: {exc}"}
    results = sorted(p.name for p in (d / "results").iterdir() if p.is_dir()) if (d / "results").is_dir() else []
    return {
        "session": s,
        "captures": store.list_captures(session_id),
        "recording": request.app.state.recording.get(session_id),
        "calibration": calib,
        "results": results,
        "jobs": store.list_jobs(session_id),
        "live": _live_status(request.app, session_id, d),
    }


def _live_status(app: Any, session_id: int, session_dir: Path) -> dict[str, Any]:
    """The live track of the take being recorded (``app.studio.live``): state, fits/s, last RMS."""
    live = getattr(app.state, "live", None)
    if live is None:
        return {"state": "off", "reason": "live tracking runs with the studio's 3D viewer"}
    status: dict[str, Any] = live.status(session_id, session_dir)
    return status


def _start_live(app: Any, store: Any, session_id: int, session_dir: Path, take: str) -> None:
    live = getattr(app.state, "live", None)
    if live is None:
        return
    inits = [
        c["name"]
        for c in store.list_captures(session_id)
        if c["kind"] == "init" and c["state"] in ("transferred", "transfer_incomplete")
    ]
    live.start(session_id, session_dir, take, inits[-1] if inits else None)


# captures ------------------------------------------------------------------------------------------
def _next_capture_name(store: StoreDep, session_id: RowId, kind: str) -> str:
    """``s<session>-take-001``, ``…-take-002``; ``s<session>-calibration`` then ``…-calibration-2`` (a redo after
    a failed calibration or a moved camera, or a new init: daemons never overwrite a capture)."""
    n = sum(1 for c in store.list_captures(session_id) if c["kind"] == kind)
    if kind == "take":
        base = f"take-{n + 1:03d}"
    elif kind == "check":  # a calibration capture checked against calibration.json
        base = f"calibration-check-{n + 1}"
    else:
        base = kind if n == 0 else f"{kind}-{n + 1}"
    # A sensor keeps every capture it recorded under its name, for every session: the session prefix keeps
    # the names of different sessions apart on the sensors (and the exported file names too).
    return f"s{session_id}-{base}"


def _latest_capture(store: StoreDep, session_id: RowId, kind: str) -> str:
    """The name of the session's most recent capture of ``kind`` (what calibrate and process use)."""
    names = [c["name"] for c in store.list_captures(session_id) if c["kind"] == kind]
    if not names:
        what = {"calibration": "calibration", "init": "initialization"}.get(kind, kind)
        raise HTTPException(404, f"this session has no {what} capture: record it first")
    return names[-1]


@router.post("/sessions/{session_id}/captures", status_code=201)
async def start_capture(
    session_id: RowId, body: CaptureStart, request: Request, store: StoreDep, user: OperatorDep
) -> dict[str, Any]:
    _, d = _session(store, session_id)
    state = request.app.state
    if body.kind == "check" and not (d / "calibration.json").exists():
        raise HTTPException(409, "calibrate the rig first: a re-check compares with the calibration")
    if state.recording.get(session_id):
        raise HTTPException(409, f"{state.recording[session_id]} is still recording: stop it first")
    if any(state.recording.values()):
        raise HTTPException(409, "another session is recording on the sensors right now")
    name = _next_capture_name(store, session_id, body.kind)
    outcome = await state.captures.start(name)
    started = [o.sensor_id for o in outcome.sensors if o.ok]
    failed = {o.sensor_id: o.message for o in outcome.sensors if not o.ok}
    if not started:
        detail = "; ".join(f"{k}: {v}" for k, v in failed.items()) or "the rig has no sensors"
        raise HTTPException(409, f"no sensor could start recording ({detail})")
    state.recording[session_id] = name
    store.upsert_capture(session_id, name, body.kind, "recording", {"sensors": started, "not_started": failed})
    if body.kind == "take":
        _start_live(request.app, store, session_id, d, name)
    if body.duration_s:
        asyncio.get_running_loop().call_later(
            body.duration_s,
            lambda: asyncio.ensure_future(_stop_and_transfer(request.app, store, session_id, name, body.kind)),
        )
    return {"capture": name, "sensors": started, "not_started": failed}


def _spawn(app: Any, coro: Any) -> None:
    """Run a background coroutine, keeping a reference so it is not garbage-collected mid-flight."""
    task = asyncio.ensure_future(coro)
    app.state.background.add(task)
    task.add_done_callback(app.state.background.discard)


def ended_note(ended: dict[str, str]) -> str:
    """The daemons' own sentences for captures that ended without the studio's stop, each naming its sensor."""
    return "; ".join(why if sid in why else f"{sid}: {why}" for sid, why in sorted(ended.items()))


async def _stop_and_transfer(
    app: Any, store: Any, session_id: RowId, name: str, kind: str, ended: dict[str, str] | None = None
) -> dict[str, Any]:
    """Stop ``name`` on every sensor and transfer it. ``ended`` (sensor id → the daemon's sentence) names sensors
    that ended it by themselves; any other sensor whose stop answers with such an ending joins them, and the
    capture's message starts with their sentences ("disk full on k3 at 12:04:31, 209 frames kept; …")."""
    state = app.state
    if state.recording.get(session_id) != name:
        return {"capture": name, "state": "already stopped"}
    state.recording.pop(session_id, None)
    if kind == "take" and getattr(state, "live", None) is not None:
        state.live.stop()
    outcome = await state.captures.stop(name)
    stopped = {o.sensor_id: (o.message or "complete") for o in outcome.sensors}
    ended = {**outcome.ended_by_sensors, **(ended or {})}
    detail: dict[str, Any] = {"stopped": stopped}
    note = ""
    if ended:
        others = sorted(set(stopped) - set(ended))
        at = datetime.now(UTC).strftime("%H:%M:%S UTC")
        note = ended_note(ended) + (f"; the studio stopped {', '.join(others)} at {at}" if others else "")
        detail["ended_by_sensor"] = ended
    start_transfer(app, store, session_id, name, kind, detail, note=note)
    return {"capture": name, "state": "transferring", "stopped": stopped}


def capture_ended_by_sensor(app: Any, sensor_id: str, capture: str, reason: str) -> None:
    """The sensor manager's hook: a daemon ended ``capture`` by itself (disk full, write error, its watchdog).
    The take it belongs to is stopped on every sensor and transferred, its message the daemon's sentence."""
    session_id = next((sid for sid, cap in app.state.recording.items() if cap == capture), None)
    if session_id is None:
        return  # already being stopped, or not this studio's
    store = app.state.store
    kind = next((c["kind"] for c in store.list_captures(session_id) if c["name"] == capture), "take")
    log.error("%s ended on %s by itself (%s): stopping it on every sensor", capture, sensor_id, reason)
    _spawn(app, _stop_and_transfer(app, store, session_id, capture, kind, {sensor_id: reason}))


def _running_transfers(app: Any) -> set[tuple[int, str]]:
    """(session id, capture) of the transfers in flight in this studio process."""
    try:
        running: set[tuple[int, str]] = app.state.running_transfers
    except AttributeError:
        running = app.state.running_transfers = set()
    return running


def transfer_message(assembled: Any, progress: dict[tuple[str, str], Any]) -> str:
    """One sentence for the console: which sensors' files are missing and why, and what to do."""
    parts = []
    retry = False
    for sid in assembled.missing:
        p = progress.get((assembled.capture, sid))
        why = p.error if p is not None and p.error else f"nothing came from {sid}"
        retry = retry or "unreachable" in why
        parts.append(why)
    failed = [f"{t.sensor_id}: {t.error}" for t in assembled.transfers if not t.ok]
    parts += failed
    if not parts:
        return "transferred and verified"
    return "; ".join(parts) + (": retry the transfer when the sensor is back" if retry or failed else "")


def start_transfer(
    app: Any,
    store: Any,
    session_id: int,
    name: str,
    kind: str,
    detail: dict[str, Any],
    note: str = "",
    *,
    stop_first: bool = False,
) -> bool:
    """Pull ``name`` from the daemons in the background (resuming any ``.part`` file, skipping files already
    verified) and record the outcome on the capture. ``note`` says why it runs (a restart, a retry) and stays
    in the capture's message; ``stop_first`` first stops ``name`` on any daemon still recording it (a daemon
    that was unreachable when the studio stopped it; a stop of a finished capture only returns its file).
    False when a transfer of it already runs."""
    running = _running_transfers(app)
    if (session_id, name) in running:
        return False
    running.add((session_id, name))
    state = app.state
    message = note or "transferring from the sensors"
    store.upsert_capture(session_id, name, kind, "transferring", {**detail, "message": message})
    session_dir = Path(store.get_session(session_id)["directory"])

    async def transfer() -> None:
        try:
            if stop_first:
                await state.captures.stop(name)
            assembled = await state.captures.assemble(
                session_dir,
                name,
                kind="calibration" if kind == "check" else kind,
                session_id=str(session_id),
                marker_grid=_marker_grid(app),
            )
        except Exception as exc:
            log.exception("transfer of %s failed", name)
            store.upsert_capture(
                session_id,
                name,
                kind,
                "transfer_failed",
                {**detail, "error": str(exc), "message": f"the transfer failed ({exc}): retry the transfer"},
            )
            return
        finally:
            running.discard((session_id, name))
        done = {
            **detail,
            "frames": assembled.frames,
            "missing": list(assembled.missing),
            "failed": {t.sensor_id: t.error for t in assembled.transfers if not t.ok},
            "resumed": {t.sensor_id: list(t.resumed_from) for t in assembled.transfers if t.ok and t.resumed_from},
            "message": (f"{note}; " if note else "") + transfer_message(assembled, state.captures.transfers.progress),
        }
        store.upsert_capture(session_id, name, kind, "transferred" if assembled.ok else "transfer_incomplete", done)
        if kind == "init" and assembled.frames and getattr(state, "live", None) is not None:
            state.live.prepare(session_dir, name)  # the athlete's body for the live track, fitted ahead of the take
        if kind == "check" and assembled.frames:  # the re-check runs by itself once its capture is in
            state.jobs.submit(session_id, "check", name, CheckTask(str(session_dir), name))

    _spawn(app, transfer())
    return True


@router.post("/sessions/{session_id}/captures/{name}/stop")
async def stop_capture(
    session_id: RowId, name: str, request: Request, store: StoreDep, user: OperatorDep
) -> dict[str, Any]:
    _session(store, session_id)
    if request.app.state.recording.get(session_id) != name:
        raise HTTPException(409, f"{name} is not recording")
    kind = next(c["kind"] for c in store.list_captures(session_id) if c["name"] == name)
    return await _stop_and_transfer(request.app, store, session_id, name, kind)


@router.post("/sessions/{session_id}/captures/{name}/retry-transfer", status_code=202)
async def retry_transfer(
    session_id: RowId, name: str, request: Request, store: StoreDep, user: OperatorDep
) -> dict[str, Any]:
    """Pull the capture's files again from the daemons (after an outage): verified files are kept, ``.part``
    files resume where they stopped."""
    _session(store, session_id)
    caps = {c["name"]: c for c in store.list_captures(session_id)}
    if name not in caps:
        raise HTTPException(404, f"this session has no capture {name!r}")
    c = caps[name]
    if c["state"] == "recording":
        raise HTTPException(409, f"{name} is still recording: stop it first")
    if (session_id, name) in _running_transfers(request.app):
        raise HTTPException(409, f"{name} is being transferred right now")
    keep = {k: v for k, v in c["detail"].items() if k in DETAIL_KEPT}
    note = "transfer retried by the operator"
    if c["detail"].get("ended_by_sensor"):
        note = f"{ended_note(c['detail']['ended_by_sensor'])}; {note}"
    start_transfer(request.app, store, session_id, name, c["kind"], keep, note=note, stop_first=True)
    return {"capture": name, "state": "transferring"}


@router.get("/sessions/{session_id}/transfers")
async def transfers(session_id: RowId, request: Request, store: StoreDep, user: ViewerDep) -> dict[str, Any]:
    _session(store, session_id)
    names = {c["name"] for c in store.list_captures(session_id)}
    prog = request.app.state.captures.transfers.progress
    return {
        "transfers": [
            {
                "capture": cap,
                "sensor_id": sid,
                "state": p.state,
                "fraction": round(p.fraction, 4),
                "error": p.error,
                "message": p.message(),
                "retry_in_s": None if p.retry_at is None else round(max(0.0, p.retry_at - time.monotonic()), 1),
            }
            for (cap, sid), p in prog.items()
            if cap in names
        ]
    }


# pipeline jobs --------------------------------------------------------------------------------------
def _require_capture(store: StoreDep, session_id: RowId, name: str) -> None:
    caps = {c["name"]: c for c in store.list_captures(session_id)}
    if name not in caps:
        raise HTTPException(404, f"this session has no capture {name!r}: record it first")
    if caps[name]["state"] not in ("transferred", "transfer_incomplete"):
        raise HTTPException(409, f"{name} is {caps[name]['state']}: wait until its transfer has finished")


@router.post("/sessions/{session_id}/calibrate", status_code=202)
async def calibrate(session_id: RowId, request: Request, store: StoreDep, user: OperatorDep) -> dict[str, Any]:
    _, d = _session(store, session_id)
    name = _latest_capture(store, session_id, "calibration")
    _require_capture(store, session_id, name)
    job = request.app.state.jobs.submit(session_id, "calibrate", name, CalibrateTask(str(d), name))
    return {"job_id": job}


@router.post("/sessions/{session_id}/process", status_code=202)
async def process(
    session_id: RowId, body: ProcessRequest, request: Request, store: StoreDep, user: OperatorDep
) -> dict[str, Any]:
    s, d = _session(store, session_id)
    _require_capture(store, session_id, body.take)
    if not (d / "calibration.json").exists():
        raise HTTPException(409, "calibrate the rig first: processing needs the camera positions")
    init = _latest_capture(store, session_id, "init")
    _require_capture(store, session_id, init)
    athlete_id = s.get("athlete_id")

    def keep_shape(result: dict[str, Any]) -> None:
        """The athlete's profile keeps the body shape fitted at initialization (for later sessions)."""
        if not athlete_id:
            return
        import numpy as np

        from app.body_model import app_body_model
        from kinemesh_core.body_model import ModelId

        folder = Path(str(result.get("result_dir") or d / "results" / body.take))
        with np.load(folder / "motion.npz") as z:
            betas = [round(float(b), 6) for b in np.asarray(z["betas"]).ravel()]
        header = json.loads((folder / "result.json").read_text())
        mid = ModelId(str(header.get("body_model_id", "")), str(header.get("body_model_version", "") or ""))
        if not mid.version:  # a result that names only its model: the session's model, if that is the one named
            model = app_body_model(None, d)[0]
            mid = model.identity if model.name == mid.name else mid
        store.set_athlete_shape(int(athlete_id), betas, mid)

    task = ProcessTask(str(d), body.take, init)
    job = request.app.state.jobs.submit(session_id, "process", body.take, task, on_done=keep_shape)
    return {"job_id": job}


@router.post("/sessions/{session_id}/export", status_code=202)
async def export(
    session_id: RowId, body: ExportRequest, request: Request, store: StoreDep, user: OperatorDep
) -> dict[str, Any]:
    s, d = _session(store, session_id)
    if not (d / "results" / body.take).is_dir():
        raise HTTPException(409, f"{body.take} has not been processed yet")
    seed_session_athlete(store, s)  # the profile's mass as it is now
    # Where `kinemesh export` writes by default (a folder for osim and ply); the job's result names the download.
    task = ExportTask(str(d), body.take, body.format)
    job = request.app.state.jobs.submit(session_id, "export", f"{body.take}.{body.format}", task)
    return {"job_id": job}


_ZIP_CHUNK = 1 << 16


class _ZipSink:
    """A write-only stream zipfile writes into (it then writes data descriptors, needing no seek); the bytes
    written so far are taken out with :meth:`take`."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def write(self, b: bytes) -> int:
        self._parts.append(bytes(b))
        return len(b)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass

    def take(self) -> bytes:
        out = b"".join(self._parts)
        self._parts.clear()
        return out


def _zip_stream(folder: Path, arc_root: str) -> Iterator[bytes]:
    """The files of ``folder`` as a zip, produced while it is sent: no temporary file, at most a chunk of a file
    and its compressed bytes in memory. Entries are ``arc_root/<relative path>``; links out of the folder are
    left out."""
    import zipfile

    sink = _ZipSink()
    root = folder.resolve()
    with zipfile.ZipFile(sink, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        for f in sorted(p for p in folder.rglob("*") if p.is_file()):
            if not f.resolve().is_relative_to(root):
                continue
            info = zipfile.ZipInfo.from_file(f, f"{arc_root}/{f.relative_to(folder).as_posix()}")
            info.compress_type = zipfile.ZIP_DEFLATED
            with f.open("rb") as src, zf.open(info, "w") as dst:
                while chunk := src.read(_ZIP_CHUNK):
                    dst.write(chunk)
                    if data := sink.take():
                        yield data
            if data := sink.take():
                yield data
    yield sink.take()


@router.get("/sessions/{session_id}/exports/{take}/{file_name}", response_model=None)
async def download_export(
    session_id: RowId, take: str, file_name: str, store: StoreDep, user: ViewerDep
) -> FileResponse | StreamingResponse:
    """One exported file, or an exported folder (``opensim`` of the osim format, the mesh sequences) as
    ``<folder>.zip``, zipped while it is sent."""
    _, d = _session(store, session_id)
    root = (d / "exports").resolve()
    path = (root / take / file_name).resolve()
    if not path.is_relative_to(root):
        raise HTTPException(404, "no such export")
    if path.is_file():
        return FileResponse(path, filename=file_name)
    folder = path.with_suffix("") if path.suffix == ".zip" else None
    if folder is None or not folder.is_dir() or folder == root or not folder.is_relative_to(root):
        raise HTTPException(404, "no such export")
    arc = _safe_dir_name(folder.name if folder.name.startswith(take) else f"{take}_{folder.name}")
    return StreamingResponse(
        _zip_stream(folder, arc),
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="{arc}.zip"'},
    )


@router.get("/jobs/{job_id}")
async def job(job_id: RowId, store: StoreDep, user: ViewerDep) -> dict[str, Any]:
    return store.get_job(job_id)
