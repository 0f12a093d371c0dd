"""Sensor health (``docs/studio.md``), previews and alerts."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import Response

from app.protocol import PROTOCOL_VERSION
from app.studio.deps import ViewerDep
from app.studio.previews import to_image_bytes

router = APIRouter(prefix="/api/v1", tags=["sensors"])

DISK_LOW_BYTES = 2 << 30


def sensor_alerts(sensors: list[dict[str, Any]]) -> list[dict[str, str]]:
    """Plain-language alerts for the dashboard."""
    alerts = []
    for s in sensors:
        sid, state = s["sensor_id"], s["state"]
        if state == "offline":
            alerts.append(
                {
                    "level": "error",
                    "sensor_id": sid,
                    "message": f"sensor {sid} is not answering: check its power and network cable",
                }
            )
        elif state == "unauthorized":
            alerts.append(
                {
                    "level": "error",
                    "sensor_id": sid,
                    "message": f"sensor {sid} refuses the studio's token: check the rig configuration",
                }
            )
        elif state == "incompatible":
            alerts.append(
                {
                    "level": "error",
                    "sensor_id": sid,
                    "message": f"sensor {sid} runs another Kinemesh version: {s.get('message', '')}",
                }
            )
        d = s.get("daemon") or {}
        free = d.get("disk_free_bytes")
        if isinstance(free, int | float) and free < DISK_LOW_BYTES:
            alerts.append(
                {
                    "level": "warning",
                    "sensor_id": sid,
                    "message": f"sensor {sid} has only {free / 2**30:.1f} GB of disk left",
                }
            )
        if d.get("error"):
            alerts.append({"level": "warning", "sensor_id": sid, "message": f"sensor {sid}: {d['error']}"})
        if d.get("alert"):  # the last capture ended by itself: disk full, write error, no word from the studio
            alerts.append(
                {"level": "error", "sensor_id": sid, "message": f"sensor {sid}: {d['alert']}{_advice(sid, d['alert'])}"}
            )
        refused: dict[str, int] = {}  # the studio's count and the daemon's, by reason
        for part in (s.get("sync_refused"), d.get("sync_refused")):
            for k, v in (part or {}).items():
                refused[k] = refused.get(k, 0) + int(v)
        n_bad = sum(refused.values())
        if n_bad:
            alerts.append(
                {
                    "level": "warning",
                    "sensor_id": sid,
                    "message": f"sensor {sid}: {n_bad} clock-sync packets refused ("
                    + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in refused.items() if v)
                    + "): something on the network sends them; the clock was not changed",
                }
            )
    return alerts


def _advice(sid: str, alert: str) -> str:
    """What the operator does about a capture a daemon ended by itself (the alert stays until its next take)."""
    if alert.startswith("disk full on"):
        return (
            f": free space on {sid}'s disk (captures the studio has transferred can be removed from its recordings "
            "folder) before the next take"
        )
    if alert.startswith("write error on"):
        return f": check {sid}'s disk; the next take on it may fail the same way"
    if "no word from the master" in alert:
        return f": check the network between the studio and {sid}"
    return ""


@router.get("/health")
async def health(request: Request) -> dict[str, Any]:
    """Public liveness probe (no details beyond counts)."""
    states = [link.state for link in request.app.state.sensor_manager.links.values()]
    return {
        "ok": True,
        "protocol_version": PROTOCOL_VERSION,
        "sensors_total": len(states),
        "sensors_online": sum(s in ("online", "recording") for s in states),
    }


def _with_daemon_state(s: dict[str, Any]) -> dict[str, Any]:
    """A daemon that answers but whose sensor is not streaming yet (``starting``) or has failed (``error``)
    is not healthy: show that state instead of ``online`` (it cannot record)."""
    d = s.get("daemon") or {}
    if s["state"] == "online" and d.get("state") in ("starting", "error"):
        return {**s, "state": d["state"]}
    return s


@router.get("/sensors")
async def sensors(request: Request, user: ViewerDep) -> dict[str, Any]:
    items = [_with_daemon_state(s) for s in request.app.state.sensor_manager.sensors()]
    return {"sensors": items, "alerts": sensor_alerts(items)}


@router.get("/sensors/{sensor_id}/preview/{channel}")
async def preview(sensor_id: str, channel: str, request: Request, user: ViewerDep) -> Response:
    relay = request.app.state.previews
    if sensor_id not in request.app.state.sensor_manager.links:
        raise HTTPException(404, f"no sensor {sensor_id!r} in this rig")
    if channel not in ("depth", "ir", "color"):
        raise HTTPException(404, "preview channels are depth, ir and color")
    img = relay.get(sensor_id, channel) if relay else None
    if img is None:
        raise HTTPException(404, f"no {channel} preview from {sensor_id} yet")
    data, media = to_image_bytes(img)
    return Response(data, media_type=media, headers={"Cache-Control": "no-store"})
