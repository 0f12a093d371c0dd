"""The initialization wizard's result: the athlete's fitted body, shown in 3D, accepted into the profile.

The profile keeps the betas with the :class:`~kinemesh_core.body_model.ModelId` of the session's model; a later
session of that athlete gets them as ``SESSION/athlete_shape.json`` (:func:`seed_session_shape`), which the
session's initialization starts its shape fit from when the model is the same.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, Request

from app.studio.deps import OperatorDep, RowId, StoreDep, ViewerDep

router = APIRouter(prefix="/api/v1", tags=["initialization"])


def _latest_init(store: StoreDep, session_id: int) -> str | None:
    inits = [c["name"] for c in store.list_captures(session_id) if c["kind"] == "init" and c["state"] == "transferred"]
    return inits[-1] if inits else None


def _body(request: Request, store: StoreDep, session_id: int) -> tuple[Path, str, Any, str]:
    live = getattr(request.app.state, "live", None)
    d = Path(store.get_session(session_id)["directory"])
    if live is None:
        raise HTTPException(409, "the body preview needs the 3D viewer, which is off in this studio")
    state, body, reason = live.body_result(d)
    if state == "none":
        init = _latest_init(store, session_id)
        if init is None:
            raise HTTPException(409, "capture the initialization first: the athlete stands still in the A-pose")
        if not (d / "calibration.json").is_file():
            raise HTTPException(409, "calibrate the rig first: fitting the body needs the camera positions")
        live.prepare(d, init)
        state, body, reason = live.body_result(d)
    return d, state, body, reason


def _model(d: Path) -> Any:
    """The session's body model, chosen as every command chooses it (``app.body_model``)."""
    from app.body_model import app_body_model
    from kinemesh_core.body_model import ModelFileError

    try:
        return app_body_model(None, d)[0]
    except ModelFileError as exc:
        raise HTTPException(409, str(exc)) from None


def seed_session_shape(store: StoreDep, session: dict[str, Any]) -> bool:
    """Write the athlete's kept shape (with its model id) into the session folder as ``athlete_shape.json``, for
    the session's initialization to start from. False when the session has no athlete or the athlete no shape
    stored with its model."""
    from kinemesh_core.body_model import write_known_shape

    if session.get("athlete_id") is None:
        return False
    shape = store.athlete_shape(int(session["athlete_id"]))
    if shape is None:
        return False
    write_known_shape(Path(session["directory"]), shape, source=f"athlete {session['athlete_id']}")
    return True


@router.get("/sessions/{session_id}/body")
async def body(session_id: RowId, request: Request, store: StoreDep, user: ViewerDep) -> dict[str, Any]:
    """``{state: fitting|ready|failed, reason, height_m, betas}`` of the session's static initialization."""
    from kinemesh_core.body_model import forward

    d, state, fitted, reason = _body(request, store, session_id)
    out: dict[str, Any] = {"state": state, "reason": reason, "height_m": None, "betas": None}
    if fitted is not None:
        model = _model(d)
        rest = forward(model, fitted.betas).vertices  # rest pose, model frame (y up)
        up = 1 if model.up_axis == "y" else 2
        out["height_m"] = round(float(np.ptp(rest[:, up])), 3)
        out["betas"] = [round(float(b), 5) for b in fitted.betas]
        out["heading_deg"] = round(float(np.degrees(fitted.heading_rad)), 1)
        out["body_model"] = str(model.identity)
    return out


@router.post("/sessions/{session_id}/body/view")
async def view_body(session_id: RowId, request: Request, store: StoreDep, user: ViewerDep) -> dict[str, Any]:
    """Show the fitted body, in the pose the athlete held, in the 3D viewer."""
    d, state, fitted, reason = _body(request, store, session_id)
    if fitted is None:
        raise HTTPException(409, f"the body is not fitted yet ({state}{': ' + reason if reason else ''})")
    viewer = request.app.state.viewer
    viewer.start_live(_model(d), fitted.betas)
    viewer.push_live(np.asarray(fitted.pose), np.asarray(fitted.transl))
    return {"ok": True}


@router.post("/sessions/{session_id}/body/accept")
async def accept_body(session_id: RowId, request: Request, store: StoreDep, user: OperatorDep) -> dict[str, Any]:
    """Keep the fitted shape, with its model's id, in the athlete's profile (later sessions of that athlete with
    the same model start their initialization from it)."""
    s = store.get_session(session_id)
    _, state, fitted, reason = _body(request, store, session_id)
    if fitted is None:
        raise HTTPException(409, f"the body is not fitted yet ({state}{': ' + reason if reason else ''})")
    if s["athlete_id"] is None:
        raise HTTPException(409, "this session has no athlete: create the session for an athlete to keep the shape")
    model = _model(Path(s["directory"]))
    store.set_athlete_shape(int(s["athlete_id"]), [float(b) for b in fitted.betas], model.identity)
    return {"ok": True, "athlete_id": s["athlete_id"], "body_model": str(model.identity)}
