"""On studio start, bring every capture the store left unfinished in line with what the daemons hold.

A studio that died (killed, power cut) mid-take or mid-transfer leaves captures ``recording`` or ``transferring``
in its store, ``.part`` files in the session folders and, on a real rig, daemons still recording. Once the sensor
links are up, :func:`reconcile` goes through them:

- a capture still ``recording`` is **stopped** on its daemons, then transferred. The studio does not adopt it:
  its live track, its automatic stop and the operator's view of it died with the old process, and a daemon's own
  watchdog would end it anyway; stopping gives a take that ends at a known instant, with every durable frame.
  The message says so ("the studio restarted during this take: stopped at 12:04:31 UTC"). A daemon that had ended
  it by itself meanwhile (its watchdog, after ``--master-timeout-s`` without word from the studio; a full disk)
  answers the stop with its own sentence, and the message gives that instead ("the sensors ended this take while
  the studio was down: k1: capture ended by the daemon: no word from the master for 30 s; 209 frames kept");
- a daemon recording a capture nobody is recording any more (the studio died between starting it and writing it
  down) is stopped too, so the next take is not refused;
- a capture ``transferring`` is transferred again: ``.part`` files resume byte-identical from where they stopped,
  files already verified are kept ("transfer resumed after the studio restarted");
- ``.part`` files of captures that will not be resumed (transferred, or unknown to the store) are removed.

A daemon that stays unreachable is waited for with the transfer's backoff; if it never comes back the capture ends
``transfer_incomplete`` with "k2 unreachable: … retry the transfer when the sensor is back" (the console's
"Retry transfer" button, ``POST …/captures/{name}/retry-transfer``, which first stops the capture on a daemon
that came back still recording it).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from app.master.client import DaemonCallError

log = logging.getLogger(__name__)

UNFINISHED = ("recording", "transferring")
ONLINE_WAIT_S = 10.0  # how long reconcile waits for the links before going on (listings then keep retrying)


def install(app: Any) -> None:
    """Run :func:`reconcile` in the background once ``app``'s lifespan has started its sensor links, and apply
    the settings' ``transfer_retry_s`` to the transfers."""
    settings = app.state.settings
    retry = getattr(settings, "transfer_retry_s", None)
    if retry is not None:
        app.state.captures.transfers.retry_for_s = float(retry)
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a: Any) -> AsyncIterator[Any]:
        async with inner(a) as st:
            task = asyncio.ensure_future(reconcile(a))
            a.state.background.add(task)
            task.add_done_callback(a.state.background.discard)
            try:
                yield st
            finally:
                task.cancel()

    app.router.lifespan_context = lifespan


def remove_stale_parts(sessions: list[dict[str, Any]], captures: dict[int, list[dict[str, Any]]]) -> list[Path]:
    """Delete the ``.part`` files under each session's ``captures/`` whose capture will not be resumed."""
    removed: list[Path] = []
    for s in sessions:
        keep = {c["name"] for c in captures.get(int(s["id"]), []) if c["state"] in (*UNFINISHED, "transfer_incomplete")}
        root = Path(s["directory"]) / "captures"
        if not root.is_dir():
            continue
        for part in root.glob("*/*.part"):
            final = part.with_name(part.name.removesuffix(".part"))
            if part.parent.name in keep and not final.exists():
                continue
            try:
                part.unlink()
            except OSError as exc:
                log.warning("cannot remove %s: %s", part, exc)
                continue
            removed.append(part)
    return removed


async def _stop_orphans(app: Any) -> dict[str, list[str]]:
    """Stop every daemon still recording a capture this studio does not record: {capture: [sensor ids]}."""
    ctl = app.state.captures
    stopped: dict[str, list[str]] = {}
    for link in ctl.manager.links.values():
        try:
            st = await link.client.status()
        except DaemonCallError:
            continue
        cap = st.capture  # app.state.recording is read now: a take started since the restart is left alone
        if cap is None or cap.state not in ("armed", "recording") or cap.name in app.state.recording.values():
            continue
        out = await ctl.stop(cap.name, [link.sensor_id])
        if out.sensors and out.sensors[0].file is not None:
            stopped.setdefault(cap.name, []).append(link.sensor_id)
            log.warning("sensor %s was still recording %s after the studio restarted: stopped it", link.sensor_id,
                        cap.name)  # fmt: skip
        else:
            log.error("sensor %s records %s and refused to stop: %s", link.sensor_id, cap.name,
                      out.sensors[0].message if out.sensors else "")  # fmt: skip
    return stopped


async def reconcile(app: Any) -> dict[str, Any]:
    """Stop, resume and clean what the last studio process left unfinished (see the module docstring).

    Returns what it did: ``stopped`` {capture: sensors}, ``resumed`` [(session id, capture)], ``removed_parts``."""
    from app.studio.routes_sessions import DETAIL_KEPT, ended_note, start_transfer

    store = app.state.store
    manager = app.state.captures.manager
    sessions = store.list_sessions()
    captures = {int(s["id"]): store.list_captures(int(s["id"])) for s in sessions}
    removed = remove_stale_parts(sessions, captures)
    if removed:
        log.warning("removed %d partial download(s) that will not be resumed", len(removed))
    if manager.links:
        await manager.wait_online(ONLINE_WAIT_S)
    stopped = await _stop_orphans(app)
    resumed: list[tuple[int, str]] = []
    now = datetime.now(UTC).strftime("%H:%M:%S UTC")
    for sid, caps in captures.items():
        for c in caps:
            if c["state"] not in UNFINISHED or c["name"] in app.state.recording.values():
                continue
            detail = {k: v for k, v in c["detail"].items() if k in DETAIL_KEPT and k != "restarted"}
            if c["state"] == "recording":
                outcome = await app.state.captures.stop(c["name"])
                ended = outcome.ended_by_sensors
                stopped_now = sorted({o.sensor_id for o in outcome.sensors if o.file is not None} - set(ended))
                detail["stopped"] = {o.sensor_id: (o.message or "complete") for o in outcome.sensors}
                if ended:
                    detail["ended_by_sensor"] = ended
                if ended and not stopped_now:
                    note = f"the sensors ended this take while the studio was down: {ended_note(ended)}"
                elif ended:
                    note = (
                        f"the studio restarted during this take: stopped {', '.join(stopped_now)} at {now}; "
                        + ended_note(ended)
                    )
                else:
                    note = f"the studio restarted during this take: stopped at {now}"
                detail["restarted"] = "stopped"
            else:
                note = "transfer resumed after the studio restarted"
                if c["detail"].get("ended_by_sensor"):
                    note = f"{ended_note(c['detail']['ended_by_sensor'])}; {note}"
                detail["restarted"] = "resumed"
            log.warning("%s: %s", c["name"], note)
            if start_transfer(app, store, sid, c["name"], c["kind"], detail, note=note):
                resumed.append((sid, c["name"]))
    return {"stopped": stopped, "resumed": resumed, "removed_parts": [str(p) for p in removed]}
