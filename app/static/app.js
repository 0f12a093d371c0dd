// Kinemesh studio console: plain JavaScript, no external assets (works without internet).
"use strict";

const state = { csrf: null, user: null, view: null, sessionId: null, timers: [], clockHistory: {}, jobs: {} };
const $ = (sel) => document.querySelector(sel);
const FORMATS = ["c3d", "trc", "mot", "osim", "bvh", "glb", "ply", "csv", "json"];
const FOLDER_FORMATS = ["osim", "ply"]; // downloaded as a zip of the folder

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (v !== null && v !== undefined) e.setAttribute(k, v);
  }
  for (const c of children.flat()) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function showMessage(text, isError = false) {
  const m = $("#message");
  m.textContent = text;
  m.className = "message" + (isError ? " error" : "");
  m.hidden = !text;
  if (text && !isError) setTimeout(() => { if (m.textContent === text) m.hidden = true; }, 5000);
}

// What to say when the studio answered without a sentence of its own (never raw JSON or a stack trace).
function plainStatus(status) {
  if (status === 401) return "please log in again";
  if (status === 403) return "your account may only watch: ask an operator to do this";
  if (status === 404) return "that no longer exists: reload the page";
  if (status === 413) return "that is too large to send";
  if (status >= 500) return "something went wrong inside the studio; the details are in the studio log";
  return `the studio could not do that (error ${status})`;
}

class ApiError extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}

async function api(method, path, body) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (state.csrf && method !== "GET") headers["X-CSRF-Token"] = state.csrf;
  let r;
  try {
    r = await fetch(path, { method, headers, credentials: "same-origin", body: body === undefined ? undefined : JSON.stringify(body) });
  } catch (e) {
    throw new ApiError(0, "the studio is not answering: is `kinemesh studio` still running?");
  }
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  if (!r.ok) {
    const detail = (data && typeof data.detail === "string" && data.detail) ? data.detail : plainStatus(r.status);
    if (r.status === 401 && !path.startsWith("/api/v1/auth/")) { showView("login"); }
    throw new ApiError(r.status, detail);
  }
  return data;
}

async function guarded(fn) {
  try { return await fn(); } catch (e) { showMessage(e.message || String(e), true); return null; }
}

function clearTimers() { state.timers.forEach(clearInterval); state.timers = []; }

function showView(name) {
  clearTimers();
  state.view = name;
  document.querySelectorAll(".view").forEach((v) => { v.hidden = v.id !== `view-${name}`; });
  document.querySelectorAll("nav a").forEach((a) => a.classList.toggle("active", a.dataset.view === name));
  $("#nav").hidden = !state.user;
  if (name === "dashboard") startDashboard();
  if (name === "sessions") loadSessions();
  if (name === "session") startSession();
}

function route() {
  if (!state.user) return;
  const h = location.hash.replace(/^#/, "");
  if (h.startsWith("session/")) { state.sessionId = parseInt(h.split("/")[1], 10); showView("session"); }
  else if (h === "sessions") showView("sessions");
  else showView("dashboard");
}

// ---- accounts ----------------------------------------------------------------------------------------
async function boot() {
  const st = await guarded(() => api("GET", "/api/v1/auth/state"));
  if (!st) return;
  if (st.needs_setup) { showView("setup"); return; }
  try {
    const me = await api("GET", "/api/v1/auth/me");
    loggedIn(me, me.csrf_token);
  } catch (e) { showView("login"); }
}

function loggedIn(user, csrf) {
  state.user = user; state.csrf = csrf;
  document.body.classList.toggle("viewer", user.role === "viewer");
  document.body.classList.toggle("admin", user.role === "admin");
  const who = $("#who"); who.replaceChildren(`${user.username} (${user.role})`,
    el("button", { class: "secondary", onclick: logout }, "Log out"));
  route();
}

async function logout() {
  await guarded(() => api("POST", "/api/v1/auth/logout"));
  state.user = null; state.csrf = null; $("#who").replaceChildren(); showView("login");
}

function formData(form) { return Object.fromEntries(new FormData(form).entries()); }

$("#setup-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const r = await guarded(() => api("POST", "/api/v1/auth/setup", formData(ev.target)));
  if (r) { showMessage("Administrator created."); loggedIn(r.user, r.csrf_token); }
});
$("#login-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const r = await guarded(() => api("POST", "/api/v1/auth/login", formData(ev.target)));
  if (r) { showMessage(""); loggedIn(r.user, r.csrf_token); }
});

// ---- dashboard ---------------------------------------------------------------------------------------
function fmt(v, digits = 1, unit = "") { return (v === null || v === undefined || Number.isNaN(v)) ? "–" : `${Number(v).toFixed(digits)}${unit}`; }
// The API gives clock offsets, delays and jitter in int ns (`*_ns`); ms and µs exist only on the screen.
function nsToMs(ns) { return (ns === null || ns === undefined) ? null : ns / 1e6; }
function nsToUs(ns) { return (ns === null || ns === undefined) ? null : ns / 1e3; }
function clockText(c) { return { offset: fmt(nsToMs(c.offset_ns), 3, " ms"), jitterDrift: `${fmt(nsToUs(c.jitter_ns), 0, " µs")} / ${fmt(c.drift_ppm, 2, " ppm")}` }; }

function drawPlot(canvas, values) {
  const ctx = canvas.getContext("2d");
  const w = canvas.width = canvas.clientWidth || 260, h = canvas.height = 60;
  ctx.clearRect(0, 0, w, h);
  const vals = values.filter((v) => v !== null && Number.isFinite(v));
  if (vals.length < 2) return;
  const lo = Math.min(...vals), hi = Math.max(...vals), span = Math.max(hi - lo, 1e-3);
  ctx.strokeStyle = "#58a6ff"; ctx.beginPath();
  values.forEach((v, i) => {
    if (v === null || !Number.isFinite(v)) return;
    const x = (i / (values.length - 1)) * (w - 4) + 2, y = h - 4 - ((v - lo) / span) * (h - 8);
    if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
  });
  ctx.stroke();
  ctx.fillStyle = "#8b98a5"; ctx.font = "10px sans-serif";
  ctx.fillText(`offset ${lo.toFixed(3)} … ${hi.toFixed(3)} ms`, 4, 11);
}

function renderAlerts(alerts) {
  const box = $("#alerts");
  box.replaceChildren(...alerts.map((a) => el("div", { class: `alert ${a.level}` }, a.message)));
}

// One line under a sensor's numbers, in words (the alerts above say what to do).
function sensorNote(s) {
  const ago = s.last_seen_s === null || s.last_seen_s === undefined ? "" : ` (last heard ${fmt(s.last_seen_s, 0, " s")} ago; the numbers are from then)`;
  if (s.state === "offline") return `not answering${ago}`;
  if (s.state === "connecting") return "connecting …";
  if (s.state === "starting") return "the sensor is starting up …";
  if (s.state === "error") return `the sensor reports a problem: ${(s.daemon || {}).error || "see its log"}`;
  return "";
}

function sensorCard(s) {
  const d = s.daemon || {}, c = s.clock || {};
  const hist = (state.clockHistory[s.sensor_id] = state.clockHistory[s.sensor_id] || []);
  hist.push(nsToMs(c.offset_ns)); if (hist.length > 120) hist.shift();
  const ct = clockText(c);
  const healthy = s.state === "online" || s.state === "recording";
  const card = el("div", { class: `card sensor${healthy ? "" : " stale"}`, "data-sensor": s.sensor_id },
    el("h3", {}, s.sensor_id, el("span", { class: `badge ${s.state}` }, s.state)),
    el("dl", { class: "kv" },
      el("dt", {}, "frame rate"), el("dd", {}, fmt(d.fps, 1, " Hz")),
      el("dt", {}, "dropped"), el("dd", {}, d.frames_dropped ?? "–"),
      el("dt", {}, "disk free"), el("dd", {}, d.disk_free_bytes ? fmt(d.disk_free_bytes / 2 ** 30, 1, " GB") : "–"),
      el("dt", {}, "clock offset"), el("dd", {}, ct.offset),
      el("dt", {}, "jitter / drift"), el("dd", {}, ct.jitterDrift),
      el("dt", {}, "backend"), el("dd", {}, d.backend ?? "–")),
    sensorNote(s) ? el("div", { class: "status" }, sensorNote(s)) : "",
    el("canvas", { class: "plot" }),
    el("div", { class: "previews" },
      ...["depth", "ir"].map((ch) => el("img", { alt: `${ch} preview of ${s.sensor_id}`, "data-channel": ch }))));
  return card;
}

async function refreshSensors() {
  const r = await api("GET", "/api/v1/sensors").catch((e) => { showMessage(e.message, true); return null; });
  if (!r) return;
  renderAlerts(r.alerts);
  const online = r.sensors.filter((s) => s.state === "online" || s.state === "recording").length;
  $("#sensor-summary").textContent = `${online} of ${r.sensors.length} healthy`;
  const grid = $("#sensors");
  grid.replaceChildren(...r.sensors.map(sensorCard));
  grid.querySelectorAll(".sensor").forEach((card) => {
    const sid = card.dataset.sensor;
    drawPlot(card.querySelector("canvas"), state.clockHistory[sid]);
    card.querySelectorAll("img").forEach((img) => {
      img.onerror = () => { img.style.visibility = "hidden"; };
      img.onload = () => { img.style.visibility = "visible"; };
      img.src = `/api/v1/sensors/${sid}/preview/${img.dataset.channel}?t=${Date.now()}`;
    });
  });
}

function startDashboard() {
  refreshSensors();
  state.timers.push(setInterval(refreshSensors, 1500));
}

// ---- sessions ----------------------------------------------------------------------------------------
async function loadSessions() {
  const [a, s] = await Promise.all([guarded(() => api("GET", "/api/v1/athletes")), guarded(() => api("GET", "/api/v1/sessions"))]);
  if (!a || !s) return;
  const names = Object.fromEntries(a.athletes.map((x) => [x.id, x.name + (x.mass_kg != null ? ` (${x.mass_kg} kg)` : "")]));
  $("#athlete-select").replaceChildren(el("option", { value: "" }, "(none)"),
    ...a.athletes.map((x) => el("option", { value: x.id }, x.name + (x.betas ? " · shape known" : ""))));
  $("#session-table tbody").replaceChildren(...s.sessions.map((x) => el("tr", {},
    el("td", {}, el("a", { href: `#session/${x.id}` }, x.name)),
    el("td", {}, names[x.athlete_id] || "–"),
    el("td", {}, new Date(x.created * 1000).toLocaleString()))));
}

$("#athlete-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const f = formData(ev.target);
  const body = { name: f.name, notes: f.notes, mass_kg: f.mass_kg ? parseFloat(f.mass_kg) : null };
  if (await guarded(() => api("POST", "/api/v1/athletes", body))) { ev.target.reset(); loadSessions(); }
});
$("#user-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const f = formData(ev.target);
  if (await guarded(() => api("POST", "/api/v1/auth/users", f))) {
    showMessage(`Account ${f.username} (${f.role}) created: give them the password in person.`);
    ev.target.reset();
  }
});
$("#session-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const f = formData(ev.target);
  const body = { name: f.name, athlete_id: f.athlete_id ? parseInt(f.athlete_id, 10) : null };
  const s = await guarded(() => api("POST", "/api/v1/sessions", body));
  if (s) location.hash = `#session/${s.id}`;
});

// ---- one session: the wizard -------------------------------------------------------------------------
function capture(detail, name) { return detail.captures.find((c) => c.name === name); }
// Capture names carry their session ("s3-take-001": sensors keep every session's captures); show "take-001".
function shortName(name) { return String(name).replace(/^s\d+-/, ""); }
// The most recent capture of a kind (a redone calibration or initialization replaces the earlier one).
function latestCapture(detail, kind) { return detail.captures.filter((c) => c.kind === kind).pop(); }
function latestJob(detail, kind, target) { return detail.jobs.find((j) => j.kind === kind && (target === undefined || j.target === target)); }

const STEP_NAMES = { calibrate: "Calibration", check: "Rig check", process: "Processing", export: "Export" };
const STAGE_WORDS = { initializing: "fitting the athlete's body", tracking: "tracking", resampling: "finishing", writing: "finishing" };
// A processing job's estimated time left (`eta_s`, from the frames fitted so far; null: not known yet).
function timeLeft(etaS) {
  if (etaS === null || etaS === undefined) return "";
  if (etaS < 1) return " · almost done";
  if (etaS < 90) return ` · about ${Math.ceil(etaS)} s left`;
  return ` · about ${Math.round(etaS / 60)} min left`;
}
function jobText(j) {
  if (!j) return "";
  const step = STEP_NAMES[j.kind] || j.kind;
  if (j.state === "queued") return `${step}: waiting for the previous job`;
  if (j.state === "running") return `${step}: ${Math.round(j.progress * 100)} %${j.stage ? ` · ${STAGE_WORDS[j.stage] || j.stage}` : ""}${timeLeft(j.eta_s)}`;
  if (j.state === "failed") return j.message ? `${j.message.charAt(0).toUpperCase()}${j.message.slice(1)}` : `${step} failed`;
  return `${step}: done`;
}

function sensorList(obj) {
  return Object.entries(obj || {}).map(([sid, why]) => (why ? `${sid} (${why})` : sid)).join(", ");
}

function captureText(c) {
  if (!c) return "not captured yet";
  const d = c.detail || {};
  if (c.state === "transferred") {
    // How the take ended when it was not the operator's stop (a sensor's full disk, a studio restart) stays visible.
    const how = (d.message || "").replace(/;? ?transferred and verified$/, "");
    return `captured and transferred (${Object.values(d.frames || {}).reduce((a, b) => a + b, 0)} frames)${how ? ": " + how : ""}`;
  }
  if ((c.state === "transfer_incomplete" || c.state === "transfer_failed" || c.state === "transferring") && d.message) {
    return c.state === "transfer_incomplete" ? `transferred, but ${d.message}` : d.message;
  }
  if (c.state === "transfer_incomplete") {
    const parts = [];
    if (d.missing && d.missing.length) parts.push(`nothing came from ${d.missing.join(", ")}`);
    if (d.failed && Object.keys(d.failed).length) parts.push(`the download failed from ${sensorList(d.failed)}`);
    return `transferred, but ${parts.join("; ") || "some sensors are missing"}: the other sensors' data is kept`;
  }
  if (c.state === "transfer_failed") return `the transfer failed (${d.error || "see the studio log"}): check the sensors, then record again`;
  if (c.state === "recording") return "recording …";
  if (c.state === "transferring") return "transferring from the sensors …";
  return c.state;
}

function renderCalibration(calib) {
  const box = $("#calibration-result");
  if (!calib) { box.replaceChildren(); drawRig(null); return; }
  if (calib.error) { box.replaceChildren(el("p", { class: "verdict failed" }, calib.error)); return; }
  const rows = calib.cameras.map((c) => el("tr", {},
    el("td", {}, c.sensor_id), el("td", { class: `verdict ${c.verdict}` }, c.verdict),
    el("td", {}, c.n_markers_used), el("td", {}, fmt(c.residual_rms_mm, 2, " mm")),
    el("td", {}, c.held_out ? fmt(c.held_out.rms_mm, 2, " mm") : "–")));
  const advice = [...new Set([...(calib.advice || []), ...calib.cameras.flatMap((c) => c.advice || [])])];
  box.replaceChildren(
    el("p", {}, "Result: ", el("span", { class: `verdict ${calib.verdict}` }, calib.verdict),
      ` · residual ${fmt(calib.residual_rms_mm, 2, " mm")} RMS · held-out markers ${fmt(calib.held_out_rms_mm, 2, " mm")}`),
    el("table", { class: "table", id: "calibration-table" },
      el("thead", {}, el("tr", {}, ...["Camera", "Verdict", "Markers", "Residual", "Held-out"].map((h) => el("th", {}, h)))),
      el("tbody", {}, ...rows)),
    advice.length ? el("ul", { class: "advice" }, ...advice.map((a) => el("li", {}, a))) : "");
  drawRig(calib);
}

// The latest re-check of the rig (has a camera moved since calibration?).
function renderCheck(detail) {
  const box = $("#check-status"), cap = latestCapture(detail, "check"), j = latestJob(detail, "check");
  $("#btn-check").disabled = !detail.calibration || !!detail.recording;
  if (!cap) { box.replaceChildren(); return; }
  if (!j) { box.replaceChildren(`Rig check: ${captureText(cap)}`); return; }
  const r = j.result || {};
  if (j.state === "queued" || j.state === "running") { box.replaceChildren("Rig check: comparing with the calibration …"); return; }
  if (!Array.isArray(r.cameras)) { box.replaceChildren(el("span", { class: "verdict failed" }, jobText(j))); return; }
  const moved = r.cameras.filter((c) => c.status !== "ok");
  const summary = r.status === "ok" ? el("span", { class: "verdict good" }, "Rig check: every camera is where it was calibrated")
    : el("span", { class: "verdict failed" }, `Rig check: ${moved.map((c) => `${c.sensor_id} ${c.status === "moved" ? `moved (${fmt(c.rotation_change_deg, 2, "°")}, ${fmt(c.translation_change_mm, 0, " mm")})` : "could not be checked"}`).join(", ")}: calibrate again before the next take`);
  box.replaceChildren(summary, ...(r.advice || []).slice(0, 3).map((a) => el("div", { class: "advice" }, a)));
}

function drawRig(calib) {
  const cv = $("#rig-canvas"), ctx = cv.getContext("2d");
  ctx.clearRect(0, 0, cv.width, cv.height);
  if (!calib) return;
  const pts = calib.markers.map((m) => m.position_world);
  const cams = calib.cameras.filter((c) => c.T_world_camera).map((c) => ({ id: c.sensor_id, T: c.T_world_camera }));
  const xs = pts.map((p) => p[0]).concat(cams.map((c) => c.T[0][3])), ys = pts.map((p) => p[1]).concat(cams.map((c) => c.T[1][3]));
  const minx = Math.min(...xs) - 0.5, maxx = Math.max(...xs) + 0.5, miny = Math.min(...ys) - 0.5, maxy = Math.max(...ys) + 0.5;
  const s = Math.min(cv.width / (maxx - minx), cv.height / (maxy - miny));
  const P = (x, y) => [(x - minx) * s, cv.height - (y - miny) * s];
  ctx.fillStyle = "#8b98a5";
  pts.forEach((p) => { const [u, v] = P(p[0], p[1]); ctx.fillRect(u - 2, v - 2, 4, 4); });
  ctx.strokeStyle = "#f85149"; ctx.beginPath(); ctx.moveTo(...P(0, 0)); ctx.lineTo(...P(1, 0)); ctx.stroke();
  ctx.strokeStyle = "#3fb950"; ctx.beginPath(); ctx.moveTo(...P(0, 0)); ctx.lineTo(...P(0, 1)); ctx.stroke();
  ctx.font = "12px sans-serif";
  cams.forEach((c) => {
    const [u, v] = P(c.T[0][3], c.T[1][3]); const [du, dv] = [c.T[0][2], c.T[1][2]];
    ctx.fillStyle = "#58a6ff"; ctx.beginPath(); ctx.arc(u, v, 6, 0, 2 * Math.PI); ctx.fill();
    ctx.strokeStyle = "#58a6ff"; ctx.beginPath(); ctx.moveTo(u, v); ctx.lineTo(u + du * 30, v - dv * 30); ctx.stroke();
    ctx.fillStyle = "#e6edf3"; ctx.fillText(c.id, u + 8, v - 8);
  });
}

function setStep(detail) {
  const cal = detail.calibration && detail.calibration.verdict && detail.calibration.verdict !== "failed";
  const init = latestCapture(detail, "init") && latestCapture(detail, "init").state === "transferred";
  const takes = detail.captures.some((c) => c.kind === "take");
  const done = { calibration: cal, init, takes, review: detail.results.length > 0 };
  let current = null;
  document.querySelectorAll("#steps li").forEach((li) => {
    const k = li.dataset.step;
    li.classList.toggle("done", !!done[k]);
    const isCurrent = !done[k] && current === null;
    if (isCurrent) current = k;
    li.classList.toggle("current", isCurrent);
  });
}

// A capture whose files did not all arrive (a sensor or the network was down): pull them again.
function canRetry(c) { return c.state === "transfer_incomplete" || c.state === "transfer_failed"; }
async function retryTransfer(name) {
  if (await guarded(() => api("POST", `/api/v1/sessions/${state.sessionId}/captures/${name}/retry-transfer`))) showMessage("Transferring again …");
}

function retryButton(c) {
  return c && canRetry(c) ? el("button", { class: "operator-only btn-retry-transfer", onclick: () => retryTransfer(c.name) }, " Retry transfer") : "";
}

function renderTakes(detail) {
  const takes = detail.captures.filter((c) => c.kind === "take");
  $("#take-table tbody").replaceChildren(...takes.map((c) => {
    const j = latestJob(detail, "process", c.name);
    const frames = Object.values((c.detail || {}).frames || {}).reduce((a, b) => a + b, 0);
    const canProcess = (c.state === "transferred" || c.state === "transfer_incomplete") && (!j || j.state === "failed");
    return el("tr", { "data-take": c.name },
      el("td", {}, shortName(c.name)), el("td", {}, captureText(c)), el("td", {}, frames || "–"),
      el("td", {}, j ? jobText(j) : "–"),
      el("td", {}, canProcess ? el("button", { class: "operator-only", onclick: () => processTake(c.name) }, "Process") : "",
        retryButton(c)));
  }));
  const rec = detail.recording;
  $("#btn-record").disabled = !!rec; $("#btn-stop").disabled = !rec;
  state.recordingName = rec;
  renderLive(detail.live, rec);
}

// The live track during a take (app/studio/live.py): the 3D view (the studio's viewer at /viewer/, the same
// origin, so the login cookie applies) with the state, fits per second and last residual beside it.
function isTake(name) { return /take-\d+$/.test(String(name || "")); }
const LIVE_WORDS = {
  idle: "live track: idle", no_calibration: "no live track", no_init: "no live track",
  initializing: "live track: fitting the athlete's body …", waiting: "live track: waiting for the sensors …",
  tracking: "live track", lost: "live track: body lost, searching …", failed: "live track failed",
};

function renderLive(live, rec) {
  const p = $("#live-status"), box = $("#live-box");
  const show = !!live && live.state !== "off" && isTake(rec);
  showLiveFrame(show);
  if (!live || live.state === "off" || (!rec && live.state === "idle")) { p.textContent = ""; delete p.dataset.state; return; }
  const parts = [LIVE_WORDS[live.state] || `live track: ${live.state}`];
  if (live.state === "tracking" || live.state === "lost") {
    parts.push(`${live.fits_per_s.toFixed(1)} fits/s`);
    if (live.last_rms_mm != null) parts.push(`RMS ${live.last_rms_mm.toFixed(1)} mm`);
    if (live.latency_ms != null) parts.push(`latency ${Math.round(live.latency_ms)} ms`);
  }
  p.textContent = parts.join(" · ") + (live.reason ? ` — ${live.reason}` : "");
  p.dataset.state = live.state;
  if (!show) return;
  const rows = [["fits", live.fits ?? "–"], ["fits/s (last 3 s)", fmt(live.fits_per_s, 1)],
    ["lost fits", live.lost_fits ?? "–"], ["last RMS", fmt(live.last_rms_mm, 1, " mm")],
    ["latency", fmt(live.latency_ms, 0, " ms")], ["previews dropped", live.previews_dropped ?? "–"]];
  $("#live-numbers").replaceChildren(...rows.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
  box.dataset.state = live.state;
}

// The live 3D view appears when a take starts and goes when it stops (its rendering costs the browser's CPU).
// One viewer page at a time: the review frame is emptied while the take's is shown.
async function showLiveFrame(show) {
  const box = $("#live-box"), frame = $("#live-frame");
  if (!show) {
    if (!box.hidden) { box.hidden = true; frame.setAttribute("src", "about:blank"); }
    return;
  }
  if (!box.hidden) return;
  box.hidden = false;
  if (!state.viewerUrl) {
    const v = await api("GET", "/api/v1/viewer").catch(() => null);
    state.viewerUrl = v ? v.embed_url : null;
  }
  if (!state.viewerUrl || box.hidden) return;
  const review = $("#viewer-frame");
  if (review.getAttribute("src")) { review.setAttribute("src", "about:blank"); $("#viewer-box").hidden = true; }
  frame.setAttribute("src", state.viewerUrl);
}

function renderReview(detail) {
  const box = $("#review-list");
  if (!detail.results.length) { box.replaceChildren(el("p", { class: "status" }, "Processed takes appear here.")); return; }
  box.replaceChildren(...detail.results.map((take) => el("div", { class: "review-take", "data-take": take },
    el("h3", {}, shortName(take)),
    el("p", {}, el("button", { class: "view-3d", onclick: () => reviewTake(take) }, "View in 3D")),
    el("p", {}, "Export: ", ...FORMATS.map((f) => {
      const j = latestJob(detail, "export", `${take}.${f}`);
      if (j && j.state === "done") {
        const file = (j.result && j.result.download) || `${take}.${f}`;
        const what = FOLDER_FORMATS.includes(f) ? `${f} (zip)` : f;
        return el("a", { href: `/api/v1/sessions/${detail.session.id}/exports/${take}/${file}`, download: "" }, ` ${what} ⬇ `);
      }
      return el("button", { class: "secondary operator-only", onclick: () => exportTake(take, f), disabled: j && j.state === "running" ? "" : null }, f);
    })))));
}

// The 3D viewer (viser) is served by the studio at /viewer/ (page and websocket, behind the login).
async function reviewTake(take) {
  $("#viewer-status").textContent = `Loading ${shortName(take)} into the 3D viewer …`;
  $("#viewer-box").hidden = false;
  const r = await guarded(() => api("POST", `/api/v1/sessions/${state.sessionId}/review`, { take }));
  if (!r) { $("#viewer-status").textContent = ""; return; }
  $("#viewer-status").textContent = `${shortName(r.take)}: ${r.n_frames} frames at ${r.rate_hz} Hz · ${r.clouds}`;
  const frame = $("#viewer-frame");
  if (frame.getAttribute("src") !== r.embed_url) frame.setAttribute("src", r.embed_url);
}

// The initialization's fitted body: shown, then accepted into the athlete's profile or redone.
async function renderInitBody(d) {
  const box = $("#init-body");
  const init = latestCapture(d, "init");
  if (!init || init.state !== "transferred" || !d.calibration || d.calibration.verdict === "failed") { box.replaceChildren(); return; }
  const b = await api("GET", `/api/v1/sessions/${state.sessionId}/body`).catch((e) => ({ state: "unavailable", reason: e.message }));
  if (b.state === "fitting") { box.replaceChildren("Fitting the athlete's body …"); return; }
  if (b.state !== "ready") { box.replaceChildren(el("span", { class: "verdict failed" }, `The body could not be fitted: ${b.reason || b.state}. Capture the initialization again.`)); return; }
  const athlete = d.session.athlete_id;
  box.replaceChildren(
    el("span", { class: "verdict good" }, `Body fitted: ${b.height_m.toFixed(2)} m tall, facing ${Math.round(b.heading_deg)}°. `),
    el("button", { class: "secondary", onclick: viewInitBody }, "Show in 3D"), " ",
    athlete ? el("button", { class: "operator-only", onclick: acceptInitBody }, "Accept shape for the athlete") : "", " ",
    el("button", { class: "secondary operator-only", onclick: () => startCapture("init", 2) }, "Redo"));
}

async function viewInitBody() {
  if (!(await guarded(() => api("POST", `/api/v1/sessions/${state.sessionId}/body/view`)))) return;
  const v = await guarded(() => api("GET", "/api/v1/viewer"));
  if (!v) return;
  $("#viewer-box").hidden = false;
  $("#viewer-status").textContent = "the fitted body in the pose the athlete held";
  const frame = $("#viewer-frame");
  if (frame.getAttribute("src") !== v.embed_url) frame.setAttribute("src", v.embed_url);
}

async function acceptInitBody() {
  if (await guarded(() => api("POST", `/api/v1/sessions/${state.sessionId}/body/accept`))) showMessage("Shape kept in the athlete's profile.");
}

async function refreshSession() {
  const d = await api("GET", `/api/v1/sessions/${state.sessionId}`).catch((e) => { showMessage(e.message, true); return null; });
  if (!d) return;
  $("#session-title").textContent = `Session · ${d.session.name}`;
  const calCap = latestCapture(d, "calibration"), calJob = latestJob(d, "calibrate");
  $("#calibration-status").replaceChildren([captureText(calCap), jobText(calJob)].filter(Boolean).join(" · "), retryButton(calCap));
  $("#btn-calibrate").disabled = !(calCap && (calCap.state === "transferred" || calCap.state === "transfer_incomplete"))
    || !!(calJob && (calJob.state === "running" || calJob.state === "queued"));
  const initCap = latestCapture(d, "init");
  $("#init-status").replaceChildren(captureText(initCap), retryButton(initCap));
  renderInitBody(d);
  renderCheck(d);
  renderCalibration(d.calibration);
  renderTakes(d);
  renderReview(d);
  setStep(d);
  const t = await api("GET", `/api/v1/sessions/${state.sessionId}/transfers`).catch(() => null);
  if (t) {
    const active = t.transfers.filter((x) => x.state !== "verified");
    $("#transfer-status").replaceChildren(...active.map((x) => el("div", {}, `${x.capture} from ${x.sensor_id}: `,
      el("progress", { max: 1, value: x.fraction }), ` ${x.state === "waiting" ? x.message : x.state + (x.error ? " – " + x.error : "")}`)));
  }
}

// Live depth from every sensor on the session page (position the athlete, watch the take).
async function refreshTakePreviews() {
  const box = $("#take-previews");
  if (!state.sensorIds) {
    const r = await api("GET", "/api/v1/sensors").catch(() => null);
    if (!r) return;
    state.sensorIds = r.sensors.map((s) => s.sensor_id);
    box.replaceChildren(...state.sensorIds.map((sid) => el("img", { alt: `live depth of ${sid}`, title: sid, "data-sensor": sid })));
    box.querySelectorAll("img").forEach((img) => {
      img.onerror = () => { img.style.visibility = "hidden"; };
      img.onload = () => { img.style.visibility = "visible"; };
    });
  }
  box.querySelectorAll("img").forEach((img) => { img.src = `/api/v1/sensors/${img.dataset.sensor}/preview/depth?t=${Date.now()}`; });
}

function startSession() {
  refreshSession();
  refreshTakePreviews();
  state.timers.push(setInterval(refreshTakePreviews, 1000));
  state.timers.push(setInterval(refreshSession, 1000));
}

async function startCapture(kind, duration_s) {
  const r = await guarded(() => api("POST", `/api/v1/sessions/${state.sessionId}/captures`, duration_s ? { kind, duration_s } : { kind }));
  if (r) {
    const missing = Object.keys(r.not_started || {});
    showMessage(`Recording ${shortName(r.capture)} on ${r.sensors.join(", ")}` + (missing.length ? ` (not started: ${missing.join(", ")})` : ""));
    if (kind === "take") startTimer();
    refreshSession();
  }
}

function startTimer() {
  const t0 = Date.now();
  const id = setInterval(() => {
    if (!state.recordingName) { $("#record-timer").textContent = ""; clearInterval(id); return; }
    $("#record-timer").textContent = `recording ${((Date.now() - t0) / 1000).toFixed(1)} s`;
  }, 100);
  state.timers.push(id);
}

async function processTake(take) {
  if (await guarded(() => api("POST", `/api/v1/sessions/${state.sessionId}/process`, { take }))) showMessage(`Processing ${shortName(take)} …`);
  refreshSession();
}

async function exportTake(take, format) {
  if (await guarded(() => api("POST", `/api/v1/sessions/${state.sessionId}/export`, { take, format }))) showMessage(`Exporting ${shortName(take)} as ${format} …`);
  refreshSession();
}

$("#btn-capture-calibration").addEventListener("click", () => startCapture("calibration", 2));
$("#btn-capture-init").addEventListener("click", () => startCapture("init", 2));
$("#btn-check").addEventListener("click", () => startCapture("check", 1.5));
$("#btn-record").addEventListener("click", () => startCapture("take"));
$("#btn-stop").addEventListener("click", async () => {
  if (!state.recordingName) return;
  if (await guarded(() => api("POST", `/api/v1/sessions/${state.sessionId}/captures/${state.recordingName}/stop`))) showMessage("Stopped; transferring …");
  refreshSession();
});
$("#btn-calibrate").addEventListener("click", async () => {
  if (await guarded(() => api("POST", `/api/v1/sessions/${state.sessionId}/calibrate`))) showMessage("Calibrating …");
  refreshSession();
});

window.addEventListener("hashchange", route);
boot();
