"""End to end in a real browser: ``kinemesh studio`` (4 simulated sensors rendering the default scenario) on
loopback, driven through its console with Debian's chromium and Playwright. Screenshots go to
``test-artifacts/`` (gitignored).

1. The whole flow: first-run setup → 4 sensors healthy → calibrate (residuals in mm) → re-check the rig
   → initialize → record 3 s → transfer → process → review and export; the athlete keeps the fitted shape;
   an admin creates a viewer account, which sees no operator buttons.
2. A sensor daemon killed (SIGKILL) during a take raises the alert on the dashboard; the studio's supervisor
   restarts it and the studio recovers: the alert clears and the next take records on all four sensors.
3. During a take the session page shows the live 3D view (the viewer's page through the studio's proxy, in a
   frame) with the live track's status beside it; it goes when the take stops (2 simulated sensors).
"""

from __future__ import annotations

import io
import os
import re
import signal
import socket
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests._studio_fixtures import ARTIFACTS, CHROMIUM, CHROMIUM_ARGS, PASSWORD, Studio, running_studio, wait_for

pytestmark = [
    pytest.mark.slow,
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's /usr/bin/chromium"),
]


@pytest.fixture
def studio(tmp_path: Path) -> Iterator[Studio]:
    with running_studio(tmp_path / "studio-data") as st:
        yield st
        daemons = st.rig()["sensors"]
    # Ctrl-C (SIGINT) stopped everything: no simulated daemon outlives the studio, their ports are free.
    for d in daemons:
        assert not _alive(d["pid"]), f"daemon {d['sensor_id']} (pid {d['pid']}) outlived the studio"
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is fine, a listener is not
            s.bind(("127.0.0.1", d["port"]))  # raises if still taken


def _alive(pid: int) -> bool:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        time.sleep(0.2)
    return True


@pytest.fixture
def browser() -> Iterator[Any]:
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def _shot(page: Any, name: str) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"studio-{name}.png"), full_page=True)


def _setup_admin(page: Any, studio: Studio) -> None:
    assert studio.setup_token, "a fresh studio prints a one-time setup token"
    page.goto(studio.url + "/")
    page.wait_for_selector("#view-setup:not([hidden])")
    page.fill("#setup-form [name=setup_token]", studio.setup_token)
    page.fill("#setup-form [name=username]", "coach")
    page.fill("#setup-form [name=password]", PASSWORD)
    page.click("#setup-form button[type=submit]")
    page.wait_for_selector("#view-dashboard:not([hidden])")


def _wait_text(page: Any, selector: str, pattern: str, timeout_s: float) -> str:
    """Wait until the text of ``selector`` matches ``pattern``; fail with what it said last."""
    rx = re.compile(pattern)
    deadline = time.monotonic() + timeout_s
    text = ""
    while time.monotonic() < deadline:
        loc = page.locator(selector)
        text = loc.first.inner_text() if loc.count() else ""
        if rx.search(text):
            return text
        page.wait_for_timeout(300)
    raise AssertionError(f"{selector} never matched {pattern!r} within {timeout_s:.0f} s; it said {text!r}")


def _wait_transferred(page: Any, selector: str, idle_s: float, limit_s: float = 600.0) -> str:
    """Wait until ``selector`` says the capture is captured and transferred, while the console's transfer
    progress (``#transfer-status progress``) keeps moving: fail after ``idle_s`` seconds without a byte more,
    or after ``limit_s`` in all. A take's size follows how long it recorded, which a loaded machine stretches
    (the waits for its previews and live view before the stop), so a fixed timeout does not fit every take."""
    rx = re.compile(r"captured and transferred")
    start = time.monotonic()
    moved, last, text = start, -1.0, ""
    while time.monotonic() - start < limit_s and time.monotonic() - moved < idle_s:
        loc = page.locator(selector)
        text = loc.first.inner_text() if loc.count() else ""
        if rx.search(text):
            return text
        done = float(page.evaluate(
            "[...document.querySelectorAll('#transfer-status progress')].reduce((a, p) => a + Number(p.value), 0)"
        ))  # fmt: skip
        if done != last:
            moved, last = time.monotonic(), done
        page.wait_for_timeout(300)
    raise AssertionError(
        f"{selector} not transferred after {time.monotonic() - start:.0f} s ({time.monotonic() - moved:.0f} s "
        f"without progress); it said {text!r}, the transfers {page.inner_text('#transfer-status')!r}"
    )


def _settled(api: httpx.Client, sid: int, name: str) -> dict[str, Any] | None:
    """The capture ``name`` once it is neither recording nor transferring."""
    caps = api.get(f"/api/v1/sessions/{sid}").json()["captures"]
    return next((c for c in caps if c["name"] == name and c["state"] not in ("recording", "transferring")), None)


def _no_raw_errors(page: Any) -> None:
    body = page.inner_text("body")
    for bad in ("Traceback", '{"detail"', "[object Object]", "undefined"):
        assert bad not in body, f"the console shows {bad!r} to the coach:\n{body[:2000]}"


def test_whole_session_flow_in_the_browser(studio: Studio, browser: Any) -> None:
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(30_000)
    _setup_admin(page, studio)

    text = _wait_text(page, "#sensor-summary", r"4 of 4 healthy", 60)
    page.wait_for_function("document.querySelectorAll('.sensor img[data-channel=depth]').length === 4")
    # Previews arrive and the clock plots have history before the screenshot.
    page.wait_for_function(
        "[...document.querySelectorAll('.sensor img[data-channel=depth]')].every(i => i.naturalWidth > 0)",
        timeout=30_000,
    )
    page.wait_for_timeout(3000)
    _shot(page, "1-dashboard")
    assert page.locator(".sensor .badge.online").count() == 4, text

    # A session for a new athlete.
    page.click("nav a[data-view=sessions]")
    page.fill("#athlete-form [name=name]", "Alex Runner")
    page.fill("#athlete-form [name=mass_kg]", "72.5")  # the exports' segment masses are scaled to it
    page.click("#athlete-form button[type=submit]")
    page.wait_for_selector("#athlete-select option:has-text('Alex Runner')", state="attached")
    page.fill("#session-form [name=name]", "Monday squats")
    page.select_option("#athlete-select", label="Alex Runner")
    page.click("#session-form button[type=submit]")
    page.wait_for_selector("#view-session:not([hidden])")

    # 1 · calibration: capture (2 s, the floor empty), calibrate, residuals per camera in mm.
    page.click("#btn-capture-calibration")
    _wait_text(page, "#calibration-status", r"captured and transferred", 60)
    page.wait_for_selector("#btn-calibrate:not([disabled])")
    page.click("#btn-calibrate")
    page.wait_for_selector("#calibration-table tbody tr", timeout=240_000)
    rows = page.locator("#calibration-table tbody tr")
    assert rows.count() == 4, f"residuals for {rows.count()} cameras, expected 4"
    cells = [rows.nth(i).inner_text() for i in range(4)]
    residuals = [float(m.group(1)) for c in cells for m in [re.search(r"(\d+\.\d+) mm", c)] if m]
    assert len(residuals) == 4, f"a residual in mm for every camera: {cells}"
    assert all(r < 5.0 for r in residuals), f"calibration residuals {residuals} mm, expected < 5 mm each"
    result = page.inner_text("#calibration-result")
    assert "good" in result or "poor" in result, result
    _shot(page, "2-calibration")

    # Re-check during the session: a short capture compared with the calibration (nobody moved a camera).
    page.wait_for_selector("#btn-check:not([disabled])")
    page.click("#btn-check")
    _wait_text(page, "#check-status", r"every camera is where it was calibrated", 240)

    # 2 · initialization (A-pose, 2 s).
    page.click("#btn-capture-init")
    _wait_text(page, "#init-status", r"captured and transferred", 60)
    page.wait_for_selector("#steps li[data-step=init].done")

    # 3 · a 3 s take, then its transfer.
    page.click("#btn-record")
    page.wait_for_selector("#btn-stop:not([disabled])")
    # The live depth of all four sensors on the session page during the take. Within 10 s: in CI the core tests
    # run beside this studio, whose live track (placing the body, then fitting with the limb health check) shares
    # the process with the preview relay; 3 s timed out once (a clean-clone run, 2026-12-25) and passed alone.
    page.wait_for_function(
        "[...document.querySelectorAll('#take-previews img')].filter(i => i.naturalWidth > 0).length === 4",
        timeout=10_000,
    )
    # The live 3D view of the take (the viewer through the studio's proxy) with the live status beside it (as
    # generous: 5 s timed out once beside the core tests, the iframe visible a moment too late).
    page.wait_for_selector("#live-box:not([hidden]) #live-frame[src='/viewer/']", timeout=15_000)
    _wait_text(page, "#live-status", r"live track", 15)
    page.wait_for_timeout(2500)
    page.click("#btn-stop")
    row = "#take-table tr[data-take$=take-001]"
    # 60 s without progress: in CI a take once recorded 22 s instead of ~5 (slow previews beside the core
    # tests), and its ~880 MB took longer than a fixed 60 s to come in (2026-12-25).
    _wait_transferred(page, row, idle_s=60)
    frames = int(page.locator(f"{row} td").nth(2).inner_text())
    # 10 fps nominal; on a heavily loaded 2-core machine the sims achieve ~5 fps (drops are counted, not faked).
    assert frames >= 4 * 8, f"{frames} frames from 4 sensors in a 3 s take, expected >= 32 (>= 2.7 fps each)"
    _shot(page, "3-take")

    # Processing with progress, then the review.
    page.click(f"{row} button:has-text('Process')")
    _wait_text(page, f"{row} td:nth-child(4)", r"Processing", 30)
    page.wait_for_selector("#review-list .review-take[data-take$=take-001]", timeout=420_000)
    _wait_text(page, f"{row} td:nth-child(4)", r"Processing: done", 10)
    page.click("#review-list button:has-text('bvh')")
    page.wait_for_selector("#review-list a:has-text('bvh')", timeout=120_000)
    href = page.get_attribute("#review-list a:has-text('bvh')", "href")
    assert href
    cookies = {c["name"]: c["value"] for c in page.context.cookies()}
    r = httpx.get(studio.url + href, cookies=cookies, timeout=30)
    assert r.status_code == 200 and r.text.startswith("HIERARCHY"), f"the BVH export: {r.status_code} {r.text[:80]!r}"
    # The OpenSim folder, downloaded as a zip; its model weighs the athlete's mass from the profile.
    page.click("#review-list button:has-text('osim')")
    page.wait_for_selector("#review-list a:has-text('osim (zip)')", timeout=180_000)
    href = page.get_attribute("#review-list a:has-text('osim (zip)')", "href")
    assert href and href.endswith("/opensim.zip"), href
    r = httpx.get(studio.url + href, cookies=cookies, timeout=60)
    assert r.status_code == 200, r.status_code
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        model_xml = next(z.read(n).decode() for n in z.namelist() if n.endswith(".osim"))
    masses = [float(m) for m in re.findall(r"<mass>([^<]+)</mass>", model_xml)]
    assert len(masses) == 15 and abs(sum(masses) - 72.5) < 1e-3, masses
    _no_raw_errors(page)
    assert page.locator("#steps li.done").count() == 4, page.inner_text("#steps")
    page.click("#review-list button.view-3d")
    _wait_text(page, "#viewer-status", r"take-001: \d+ frames", 60)
    page.wait_for_timeout(3000)  # let the embedded 3D viewer draw (software WebGL: slow on a loaded machine)
    page.screenshot(path=str(ARTIFACTS / "studio-4-review.png"), full_page=True, timeout=120_000)
    page.evaluate("document.querySelector('#viewer-frame').src = 'about:blank'")  # stop its rendering

    # The admin creates a viewer account (read-only, remote monitoring) from the console.
    page.click("nav a[data-view=sessions]")
    # The athlete's profile kept the body shape fitted in this session.
    page.wait_for_selector("#athlete-select option:has-text('Alex Runner · shape known')", state="attached")
    _wait_text(page, "#session-table tbody", r"Alex Runner \(72\.5 kg\)", 10)
    page.fill("#user-form [name=username]", "parent")
    page.fill("#user-form [name=password]", "another-long-passphrase")
    page.select_option("#user-form [name=role]", "viewer")
    page.click("#user-form button[type=submit]")
    _wait_text(page, "#message", r"Account parent \(viewer\) created", 10)
    viewer = browser.new_page(viewport={"width": 1280, "height": 900})
    viewer.goto(studio.url + "/")
    viewer.fill("#login-form [name=username]", "parent")
    viewer.fill("#login-form [name=password]", "another-long-passphrase")
    viewer.click("#login-form button[type=submit]")
    viewer.wait_for_selector("#view-dashboard:not([hidden])")
    viewer.goto(studio.url + "/#session/1")
    viewer.wait_for_selector("#calibration-table tbody tr")
    visible = viewer.locator(".operator-only:visible, button:visible:has-text('Process')").count()
    assert visible == 0, f"the viewer sees {visible} operator controls"
    assert viewer.locator("#review-list .review-take").count() == 1
    _shot(viewer, "5-viewer")
    viewer.goto(studio.url + "/#sessions")
    viewer.wait_for_selector("#session-table tbody tr")
    hidden = viewer.locator("#session-form:visible, #athlete-form:visible, #user-form:visible").count()
    assert hidden == 0, f"the viewer sees {hidden} forms to change things"


def test_a_killed_sensor_raises_the_alert_and_the_studio_recovers(studio: Studio, browser: Any) -> None:
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(30_000)
    _setup_admin(page, studio)
    _wait_text(page, "#sensor-summary", r"4 of 4 healthy", 60)

    cookies = {c["name"]: c["value"] for c in page.context.cookies()}
    api = httpx.Client(
        base_url=studio.url, cookies=cookies, headers={"X-CSRF-Token": page.evaluate("state.csrf")}, timeout=30
    )
    sid = api.post("/api/v1/sessions", json={"name": "dropout"}).json()["id"]
    r = api.post(f"/api/v1/sessions/{sid}/captures", json={"kind": "take"})
    assert r.status_code == 201, r.text
    take1 = r.json()["capture"]

    victim = next(s for s in studio.rig()["sensors"] if s["sensor_id"] == "k2")
    os.kill(victim["pid"], signal.SIGKILL)  # mid-take, as a power cut would
    page.wait_for_selector("#alerts .alert:has-text('sensor k2 is not answering')", timeout=30_000)
    page.wait_for_selector(".sensor[data-sensor=k2] .badge.offline")
    _shot(page, "6-sensor-lost")
    assert api.post(f"/api/v1/sessions/{sid}/captures/{take1}/stop").status_code == 200

    # The supervisor restarts the daemon (same port and token); the studio reconnects and clears the alert.
    wait_for(lambda: studio.rig()["sensors"][1]["restarts"] >= 1, 30, "the supervisor restarts k2")
    _wait_text(page, "#sensor-summary", r"4 of 4 healthy", 90)
    page.wait_for_function("document.querySelectorAll('#alerts .alert').length === 0", timeout=30_000)
    _shot(page, "7-sensor-back")

    take = wait_for(lambda: _settled(api, sid, take1), 60, "the interrupted take is settled")
    assert take["state"] in ("transferred", "transfer_incomplete"), take
    r = api.post(f"/api/v1/sessions/{sid}/captures", json={"kind": "take", "duration_s": 1.5})
    assert r.status_code == 201, r.text
    assert sorted(r.json()["sensors"]) == ["k1", "k2", "k3", "k4"], f"after recovery: {r.json()}"
    take2 = wait_for(lambda: _settled(api, sid, r.json()["capture"]), 60, "the second take transferred")
    assert take2["state"] == "transferred", take2
    assert min(take2["detail"]["frames"].values()) >= 5, f"frames per sensor after recovery: {take2['detail']}"

    # Every session has its own capture names on the sensors: a second session calibrates as well.
    sid2 = api.post("/api/v1/sessions", json={"name": "second"}).json()["id"]
    r = api.post(f"/api/v1/sessions/{sid2}/captures", json={"kind": "calibration", "duration_s": 1.0})
    assert r.status_code == 201 and len(r.json()["sensors"]) == 4, r.text
    first = api.post(f"/api/v1/sessions/{sid}/captures", json={"kind": "calibration", "duration_s": 1.0})
    assert first.status_code == 409 and "another session is recording" in first.json()["detail"], first.text
    cal = wait_for(lambda: _settled(api, sid2, r.json()["capture"]), 60, "the second session's calibration")
    assert cal["state"] == "transferred", cal


def test_the_live_3d_view_is_on_the_session_page_during_a_take(tmp_path: Path, browser: Any) -> None:
    with running_studio(tmp_path / "studio-data", "--sim", "2") as studio:
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.set_default_timeout(30_000)
        _setup_admin(page, studio)
        _wait_text(page, "#sensor-summary", r"2 of 2 healthy", 60)
        # The simulated sensors go after the studio (a real rig's sensors run on their own boards).
        studio_nice = os.getpriority(os.PRIO_PROCESS, studio.proc.pid)
        for d in studio.rig()["sensors"]:
            nice = os.getpriority(os.PRIO_PROCESS, d["pid"])
            assert nice == min(19, studio_nice + 10), f"{d['sensor_id']} at niceness {nice}, the studio {studio_nice}"
        page.click("nav a[data-view=sessions]")
        page.fill("#session-form [name=name]", "live view")
        page.click("#session-form button[type=submit]")
        page.wait_for_selector("#view-session:not([hidden])")
        assert page.locator("#live-box").is_hidden(), "no live view before a take"

        page.click("#btn-record")
        page.wait_for_selector("#btn-stop:not([disabled])")
        page.wait_for_selector("#live-box:not([hidden]) #live-frame[src='/viewer/']", timeout=5000)
        # The viewer's own page loaded in the frame through the proxy (the login cookie went with it) and drew.
        page.frame_locator("#live-frame").locator("canvas").first.wait_for(state="attached", timeout=60_000)
        # No calibration in this session: the status beside the view says why there is no body, in words.
        status = _wait_text(page, "#live-status", r"no live track — calibrate the rig first", 10)
        assert page.locator("#live-box .live-side").is_visible(), status
        _wait_text(page, "#live-numbers", r"fits", 5)
        _shot(page, "8-live-view")
        _no_raw_errors(page)

        page.click("#btn-stop")
        page.wait_for_selector("#live-box", state="hidden", timeout=10_000)
        assert page.get_attribute("#live-frame", "src") == "about:blank", "the view stops rendering after the take"
