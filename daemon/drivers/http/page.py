"""The status page (one self-contained HTML document, no external assets, served at /).

The live image is the server's MJPEG stream (the overlay is drawn server-side, so what the
technician sees is exactly what the tracker used); the numbers come from polling
/api/status. A click on the image maps display coordinates to frame pixels (pixel centres at
integers) and POSTs /api/acquire. The stream is dropped while the tab is hidden, so an idle
browser costs the daemon nothing.

The target table's rows are the calibrated features of ``daemon.features.FEATURES``
(``TABLE_FEATURES``, also the feature keys of /api/status's targets).
"""

import json

from daemon.features import FEATURES, Feature

#: the target table: (key in /api/status, feature) for every calibrated feature; the angle
#: keeps the key "theta_deg" that the page and /api/status have always used
TABLE_FEATURES: tuple[tuple[str, Feature], ...] = tuple(
    ("theta_deg" if f.name == "theta_mm_deg" else f.name, f) for f in FEATURES if f.frame == "mm"
)
_DIGITS = {"mm2": 1, "deg": 1}  # decimals shown (others: 2)
_SHOWN_UNIT = {"mm2": "mm\u00b2", "deg": "\u00b0"}


def _rows() -> str:
    """The page's ROWS: [label, key in a target of /api/status, decimals, unit]."""
    rows: list[list[object]] = [["status", "status", None, ""]]
    rows += [[f.label, key, _DIGITS.get(f.unit, 2), _SHOWN_UNIT.get(f.unit, f.unit)]
             for key, f in TABLE_FEATURES]
    rows += [["centre px", "centre_px", None, ""], ["iterations", "iterations", 0, ""],
             ["quality", "quality", 2, ""]]
    return json.dumps(rows)

_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>sonotrack - tracking</title>
<style>
  :root { --bg:#101418; --panel:#1a2028; --line:#2c3642; --text:#dfe6ee; --dim:#8896a5;
          --ok:#4fdc50; --warn:#ffc800; --bad:#ff4646; --stale:#ff8c00; --paused:#3ca0ff;
          --sim:#c86bff; --accent:#3ca0ff; }
  /* the layout is fixed: nothing the status says can move or resize the image (a click
     must land on the frame pixel it was aimed at) */
  html { overflow-y:scroll; }
  * { box-sizing: border-box; }
  body { margin:0; background:var(--bg); color:var(--text);
         font:14px/1.35 system-ui, -apple-system, "Segoe UI", sans-serif; }
  header { display:flex; align-items:center; gap:14px; padding:0 14px; height:46px;
           white-space:nowrap; overflow:hidden;
           background:var(--panel); border-bottom:1px solid var(--line); }
  header h1 { font-size:17px; margin:0; font-weight:600; letter-spacing:.5px; flex:none; }
  #badge { padding:3px 0; border-radius:4px; font-weight:700; letter-spacing:1px; flex:none;
           background:#333; color:#000; width:150px; text-align:center; }
  #badge.valid { background:var(--ok); } #badge.paused { background:var(--paused); }
  #badge.stale { background:var(--stale); } #badge.lost { background:var(--bad); color:#fff; }
  #badge.invalid { background:#7a2626; color:#fff; } #badge.nodata { background:#444; color:#fff; }
  .side-badge { padding:3px 8px; border-radius:4px; font-weight:700; letter-spacing:1px;
                flex:none; visibility:hidden; font-size:12px; }
  .side-badge.on { visibility:visible; }
  #simulated { background:var(--sim); color:#000; }
  #uncalibrated { background:var(--warn); color:#000; }
  #logfail { background:var(--bad); color:#fff; }
  .hdr-val { color:var(--dim); flex:none; }
  .hdr-val b { color:var(--text); font-variant-numeric:tabular-nums; display:inline-block;
               text-align:right; width:4.5ch; }
  #source { width:4.5ch; text-align:left; }
  #btn-token { margin-left:auto; padding:3px 10px; flex:none; }
  main { display:grid; grid-template-columns:minmax(0, 1fr) 440px; gap:14px; padding:14px;
         align-items:start; }
  @media (max-width: 900px) { main { grid-template-columns:minmax(0, 1fr); } }
  #left { min-width:0; display:flex; flex-direction:column; gap:6px; }
  #view { position:relative; background:#000; border:1px solid var(--line); line-height:0;
          aspect-ratio:4 / 3; overflow:hidden; }
  #frame { width:100%; height:100%; display:block; cursor:crosshair; }
  #click-mark { position:absolute; width:18px; height:18px; margin:-9px 0 0 -9px;
                border:2px solid var(--accent); border-radius:50%; pointer-events:none;
                display:none; }
  #hint { font-size:12px; color:var(--dim); height:1.4em; overflow:hidden;
          white-space:nowrap; text-overflow:ellipsis; }
  aside { min-width:0; display:flex; flex-direction:column; gap:12px; }
  section { background:var(--panel); border:1px solid var(--line); border-radius:6px;
            padding:10px 12px; }
  section h2 { font-size:12px; text-transform:uppercase; letter-spacing:1px; color:var(--dim);
               margin:0 0 8px; font-weight:600; }
  table { border-collapse:collapse; width:100%; font-variant-numeric:tabular-nums;
          table-layout:fixed; }
  td, th { padding:2px 4px; text-align:right; white-space:nowrap; overflow:hidden;
           text-overflow:ellipsis; }
  td:first-child, th:first-child { text-align:left; color:var(--dim); font-weight:normal; }
  #targets col.label { width:128px; }
  #loop col.label { width:128px; }
  th { color:var(--text); border-bottom:1px solid var(--line); }
  .st-tracking { color:var(--ok); } .st-acquiring { color:var(--warn); }
  .st-lost { color:var(--bad); } .st-idle { color:var(--dim); }
  .buttons { display:flex; flex-wrap:wrap; gap:8px; }
  button, select { background:#26303b; color:var(--text); border:1px solid var(--line);
                   border-radius:4px; padding:6px 12px; font:inherit; cursor:pointer; }
  button.release { padding:1px 6px; font-size:12px; width:100%; }
  button:hover:not(:disabled) { border-color:var(--accent); }
  button:disabled, select:disabled { opacity:.4; cursor:not-allowed; }
  #msg { height:1.4em; color:var(--dim); margin-top:8px; font-size:13px; overflow:hidden;
         white-space:nowrap; text-overflow:ellipsis; }
  #msg.err { color:var(--bad); }
  #flags { white-space:normal; font-size:12px; }
  footer { padding:0 14px 14px; color:var(--dim); font-size:12px; }
  footer a { color:var(--accent); }
  #token-dialog { position:fixed; inset:0; background:rgba(0,0,0,.6); display:none;
                  align-items:center; justify-content:center; z-index:10; }
  #token-dialog.open { display:flex; }
  #token-dialog form { background:var(--panel); border:1px solid var(--line); border-radius:6px;
                       padding:16px 18px; width:420px; display:flex; flex-direction:column;
                       gap:10px; }
  #token-dialog input { font:inherit; padding:6px 8px; background:#0c1014; color:var(--text);
                        border:1px solid var(--line); border-radius:4px; }
  #token-why { color:var(--dim); font-size:13px; }
</style>
</head>
<body>
<header>
  <h1>sonotrack</h1>
  <span id="badge" class="nodata">NO DATA</span>
  <span id="simulated" class="side-badge"
        title="the frames come from the built-in simulator, not a scanner">SIMULATED</span>
  <span id="uncalibrated" class="side-badge"
        title="the mm values use the built-in placeholder pixel spacing: calibrate this depth
setting (sonotrackd calibrate ... --activate)">UNCALIBRATED</span>
  <span id="logfail" class="side-badge"
        title="the feature log cannot write: lines are being lost">LOG FAILED</span>
  <span class="hdr-val">rate <b id="fps">-</b> fps</span>
  <span class="hdr-val">latency <b id="latency">-</b> ms</span>
  <span class="hdr-val">tracker <b id="proc">-</b> ms</span>
  <span class="hdr-val">source <b id="source">-</b></span>
  <button id="btn-token" title="the token this page sends (kept for this browser tab only)">
    token</button>
</header>
<main>
  <div id="left">
    <div id="view">
      <img id="frame" alt="live ultrasound frame with the tracked contour">
      <div id="click-mark"></div>
    </div>
    <div id="hint">click on a target to acquire it</div>
  </div>
  <aside>
    <section>
      <h2>Targets</h2>
      <table id="targets">
        <colgroup id="targets-cols"><col class="label"></colgroup>
        <thead><tr id="targets-head"><th>feature</th></tr></thead>
        <tbody id="targets-body"></tbody>
      </table>
      <div id="no-targets" style="color:var(--dim)">no target: click on one in the image</div>
    </section>
    <section>
      <h2>Controls</h2>
      <div class="buttons">
        <button id="btn-pause">Pause</button>
        <button id="btn-resume">Resume</button>
        <button id="btn-release">Release all</button>
        <label style="align-self:center;color:var(--dim)">click acquires
          <select id="slot"><option value="">a new target</option></select></label>
      </div>
      <div class="buttons" style="margin-top:8px">
        <button id="btn-rec-start">Start recording</button>
        <button id="btn-rec-stop">Stop recording</button>
      </div>
      <div class="buttons" style="margin-top:8px">
        <button id="btn-servo-on" title="enable the servo law: the robot may move">Servo on</button>
        <button id="btn-servo-off">Servo off</button>
      </div>
      <div id="msg"></div>
    </section>
    <section>
      <h2>Loop</h2>
      <table id="loop">
        <colgroup><col class="label"><col></colgroup>
        <tr><td>frame seq</td><td id="seq">-</td></tr>
        <tr><td>heartbeat</td><td id="heartbeat">-</td></tr>
        <tr><td>dropped frames</td><td id="dropped">-</td></tr>
        <tr><td>deadline misses</td><td id="misses">-</td></tr>
        <tr><td>calibration</td><td id="profile">-</td></tr>
        <tr><td>error code</td><td id="error">-</td></tr>
        <tr><td>flags</td><td id="flags">-</td></tr>
        <tr><td>recording</td><td id="recording">off</td></tr>
        <tr><td>servo</td><td id="servo">-</td></tr>
        <tr><td>feature log</td><td id="featurelog">-</td></tr>
        <tr><td>viewers</td><td id="viewers">-</td></tr>
      </table>
    </section>
  </aside>
</main>
<footer>
  <a href="/api/status">/api/status</a> &middot; <a href="/api/features">/api/features</a>
  &middot; <a href="/metrics">/metrics</a> &middot; <span id="identity"></span>
</footer>
<div id="token-dialog" role="dialog" aria-modal="true" aria-labelledby="token-title">
  <form id="token-form">
    <b id="token-title">Token</b>
    <div id="token-why">this page needs the daemon's token (http.token)</div>
    <input id="token-input" type="password" autocomplete="off" spellcheck="false"
           placeholder="http.token of the daemon's configuration">
    <div class="buttons">
      <button id="token-ok" type="submit">Use this token</button>
      <button id="token-cancel" type="button">Cancel</button>
    </div>
  </form>
</div>
<script>
"use strict";
const $ = (id) => document.getElementById(id);
const ROWS = /*ROWS*/;
const TOKEN_KEY = "sonotrack.token";
let last = null;
let streamWanted = false;
let readsNeedToken = false;
let asking = null;

function fmt(v, digits) {
  if (v === null || v === undefined || Number.isNaN(v)) return "-";
  return Number(v).toFixed(digits);
}
function say(text, isError) {
  const m = $("msg"); m.textContent = text; m.title = text; m.className = isError ? "err" : "";
}
// ------------------------------------------------------------------ the token (this tab only)
function token() { return sessionStorage.getItem(TOKEN_KEY) || ""; }
function authHeaders() { const t = token(); return t ? { Authorization: "Bearer " + t } : {}; }
function askToken(why) {
  if (asking) return asking;
  asking = new Promise((resolve) => {
    const dlg = $("token-dialog"), input = $("token-input");
    $("token-why").textContent = why;
    input.value = "";
    dlg.className = "open";
    input.focus();
    const done = (value) => {
      dlg.className = ""; asking = null;
      $("token-form").onsubmit = null; $("token-cancel").onclick = null;
      if (value) { sessionStorage.setItem(TOKEN_KEY, value); startStream(); }
      resolve(value);
    };
    $("token-form").onsubmit = (ev) => { ev.preventDefault(); done(input.value.trim()); };
    $("token-cancel").onclick = () => done(null);
  });
  return asking;
}
// ------------------------------------------------------------------ rendering
function badge(s) {
  if (!s.have_data) return ["NO DATA", "nodata"];
  if (s.expired || s.source.stale || s.age_s > 1.0) return ["STALE", "stale"];
  if (!s.source.ok) return ["SOURCE LOST", "lost"];
  if (s.paused) return ["PAUSED", "paused"];
  if (s.valid) return ["VALID", "valid"];
  return ["NOT VALID", "invalid"];
}
function cellText(t, key, digits) {
  if (key === "status") return t.status + (t.valid || !t.reason ? "" : " (" + t.reason + ")");
  if (key === "centre_px") return t.valid ? fmt(t.cx_px, 1) + ", " + fmt(t.cy_px, 1) : "-";
  if (!t.valid && key !== "iterations" && key !== "quality") return "-";
  return fmt(t[key], digits);
}
function buildTargets(targets) {
  const head = $("targets-head"), body = $("targets-body"), cols = $("targets-cols");
  cols.innerHTML = '<col class="label">';
  head.innerHTML = "<th>feature</th>";
  for (const t of targets) {
    cols.appendChild(document.createElement("col"));
    const th = document.createElement("th"); th.textContent = "#" + t.target_id;
    head.appendChild(th);
  }
  body.innerHTML = "";
  for (const [label, key, , unit] of ROWS) {
    const tr = document.createElement("tr");
    const td0 = document.createElement("td");
    td0.textContent = label + (unit ? " [" + unit + "]" : ""); tr.appendChild(td0);
    for (const t of targets) {
      const td = document.createElement("td");
      td.dataset.target = t.target_id; td.dataset.field = key; tr.appendChild(td);
    }
    body.appendChild(tr);
  }
  const tr = document.createElement("tr");
  tr.appendChild(document.createElement("td"));
  for (const t of targets) {
    const td = document.createElement("td"), b = document.createElement("button");
    b.className = "release"; b.id = "btn-release-" + t.target_id; b.textContent = "release";
    b.title = "stop tracking target #" + t.target_id;
    b.onclick = () => post("/api/release", { target_id: t.target_id });
    td.appendChild(b); tr.appendChild(td);
  }
  body.appendChild(tr);
}
function renderTargets(targets, ro) {
  const head = $("targets-head"), body = $("targets-body");
  const ids = targets.map((t) => t.target_id).join(",");
  if (head.dataset.ids !== ids) { head.dataset.ids = ids; buildTargets(targets); }
  for (const t of targets) {
    for (const [, key, digits] of ROWS) {
      const td = body.querySelector('td[data-target="' + t.target_id + '"][data-field="' +
                                    key + '"]');
      if (!td) continue;
      td.textContent = cellText(t, key, digits);
      if (key === "status") { td.className = "st-" + t.status; td.title = td.textContent; }
    }
    const b = $("btn-release-" + t.target_id);
    if (b) b.disabled = ro;
  }
  $("no-targets").style.display = targets.length ? "none" : "block";
}
function renderSlots(n) {
  const sel = $("slot");
  if (sel.options.length === n + 1) return;
  const keep = sel.value;
  sel.innerHTML = '<option value="">a new target</option>';
  for (let i = 0; i < n; i++) {
    const o = document.createElement("option"); o.value = String(i);
    o.textContent = "target #" + i; sel.appendChild(o);
  }
  sel.value = keep;
}
function recordingText(r) {
  if (!r || (!r.active && !r.frames_written && !r.last_error)) return "off";
  return (r.active ? "on, " : "off, ") + r.frames_written + " written, " + r.frames_dropped +
      " dropped" + (r.last_error ? " (" + r.last_error + ")" : "");
}
function servoText(v) {
  if (!v) return "-";
  if (!v.active) return "off";
  if (!v.valid) return "on, not valid" + (v.reason ? " (" + v.reason + ")" : "");
  return "on, " + fmt(v.vx_mm_s, 2) + ", " + fmt(v.vy_mm_s, 2) + " mm/s, " +
      fmt(v.wz_deg_s, 2) + " \u00b0/s" + (v.limited ? " (limited)" : "");
}
function render(s) {
  last = s;
  readsNeedToken = !!(s.auth && s.auth.reads);
  const [text, cls] = badge(s);
  const b = $("badge"); b.textContent = text; b.className = cls;
  const fl = s.feature_log || { failed: false, lost_lines: 0 };
  $("simulated").className = "side-badge" + (s.have_data && s.simulated ? " on" : "");
  $("uncalibrated").className = "side-badge" + (s.have_data && !s.calibrated ? " on" : "");
  $("logfail").className = "side-badge" + (s.have_data && fl.failed ? " on" : "");
  $("featurelog").textContent = !s.have_data ? "-" : (fl.failed ? "FAILING, " : "ok, ") +
      fl.lost_lines + " lines lost";
  $("fps").textContent = fmt(s.fps, 1);
  $("latency").textContent = fmt(s.latency_ms, 1);
  $("proc").textContent = fmt(s.proc_ms, 1);
  $("source").textContent = !s.have_data ? "-" : (s.source.stale ? "stale"
                                                                : (s.source.ok ? "ok" : "lost"));
  $("seq").textContent = s.have_data ? s.seq : "-";
  $("heartbeat").textContent = s.have_data ? s.heartbeat : "-";
  $("dropped").textContent = s.have_data ? s.dropped_frames : "-";
  $("misses").textContent = s.have_data ? s.deadline_misses : "-";
  $("profile").textContent = !s.profile ? "-" : s.profile + (s.calibrated ? "" : " (placeholder)");
  $("error").textContent = s.have_data ? s.error_code : "-";
  $("flags").textContent = s.have_data ? s.flag_names.join(" ") : "-";
  $("viewers").textContent = s.viewers;
  if (s.frame_size) $("view").style.aspectRatio = s.frame_size[0] + " / " + s.frame_size[1];
  const id = s.identity || {};
  $("identity").textContent = (id.product || "sonotrack") + " " + (id.version || "") +
      (id.config_checksum !== undefined ? ", configuration " +
       (id.config_checksum >>> 0).toString(16).padStart(8, "0") : "");
  $("recording").textContent = recordingText(s.recording);
  $("servo").textContent = s.have_data ? servoText(s.servo) : "-";
  const ro = !s.allow_writes;
  renderTargets(s.targets || [], ro);
  renderSlots(Math.max(4, (s.targets || []).length));
  for (const id of ["btn-pause", "btn-resume", "btn-release", "btn-rec-start", "btn-rec-stop",
                    "slot"]) { $(id).disabled = ro; }
  const servoOn = !!(s.servo && s.servo.active);
  $("btn-servo-on").disabled = ro || servoOn;
  $("btn-servo-off").disabled = ro || !servoOn;
  $("btn-pause").disabled = ro || !!s.paused;
  $("btn-resume").disabled = ro || !s.paused;
  $("btn-token").style.visibility = s.auth && (s.auth.writes || s.auth.reads) ? "visible"
                                                                            : "hidden";
  $("hint").textContent = ro ? "read-only: writes are disabled" : "click on a target to acquire it";
}
// ------------------------------------------------------------------ the API
async function poll() {
  try {
    const r = await fetch("/api/status", { cache: "no-store", headers: authHeaders() });
    if (r.status === 401) {
      readsNeedToken = true;
      const b = $("badge"); b.textContent = "TOKEN NEEDED"; b.className = "nodata";
      const j = await r.json().catch(() => ({}));
      await askToken(token() ? "wrong token: " + (j.error || "refused")
                             : "reading this page needs the daemon's token (http.token)");
    } else {
      if (!r.ok) throw new Error("HTTP " + r.status);
      render(await r.json());
    }
  } catch (e) {
    const b = $("badge"); b.textContent = "NO CONNECTION"; b.className = "lost";
  }
  setTimeout(poll, 250);
}
async function post(path, body, attempt) {
  const tries = attempt || 0;
  try {
    const headers = { "Content-Type": "application/json", ...authHeaders() };
    const r = await fetch(path, { method: "POST", headers, body: JSON.stringify(body || {}) });
    const j = await r.json().catch(() => ({}));
    if (r.status === 401 && tries < 3) {
      const wrong = !!token();
      if (wrong) sessionStorage.removeItem(TOKEN_KEY);
      const t = await askToken(wrong ? "wrong token: try again"
                                     : "changes need the daemon's token (http.token)");
      if (t) return post(path, body, tries + 1);
      say(path.replace("/api/", "") + ": not sent (no token)", true);
    } else if (r.ok) say(path.replace("/api/", "") + ": sent", false);
    else say(j.error || ("HTTP " + r.status), true);
  } catch (e) { say(path + ": " + e, true); }
}
function frameSize(img) {
  if (last && last.frame_size) return last.frame_size;
  return [img.naturalWidth, img.naturalHeight];
}
$("frame").addEventListener("click", (ev) => {
  if (last && !last.allow_writes) { say("read-only: writes are disabled", true); return; }
  const img = ev.currentTarget, rect = img.getBoundingClientRect();
  const [w, h] = frameSize(img);
  if (!w || !h || !rect.width || !rect.height) { say("no frame yet", true); return; }
  // display -> frame: a display position u covers frame coordinate u * w / width, whose
  // pixel centres sit at integers (hence -0.5). A mouse reports whole CSS pixels: the
  // pointer is in that pixel, so the centre of its part inside the image is the best
  // estimate of where it points
  const at = (v, start, size) => {
    const a = v - start;
    return Number.isInteger(v) ? (Math.max(a, 0) + Math.min(a + 1, size)) / 2 : a;
  };
  const clamp = (v, hi) => Math.min(Math.max(v, -0.5), hi);
  const x = clamp(at(ev.clientX, rect.left, rect.width) * w / rect.width - 0.5, w - 0.5);
  const y = clamp(at(ev.clientY, rect.top, rect.height) * h / rect.height - 0.5, h - 0.5);
  const mark = $("click-mark");
  mark.style.left = (ev.clientX - rect.left) + "px";
  mark.style.top = (ev.clientY - rect.top) + "px";
  mark.style.display = "block"; setTimeout(() => { mark.style.display = "none"; }, 1200);
  const body = { x_px: Math.round(x * 100) / 100, y_px: Math.round(y * 100) / 100 };
  const slot = $("slot").value;
  if (slot !== "") body.target_id = Number(slot);
  post("/api/acquire", body);
});
$("btn-pause").onclick = () => post("/api/pause");
$("btn-resume").onclick = () => post("/api/resume");
$("btn-release").onclick = () => post("/api/release");
$("btn-rec-start").onclick = () => post("/api/record", { action: "start" });
$("btn-rec-stop").onclick = () => post("/api/record", { action: "stop" });
$("btn-servo-on").onclick = () => post("/api/servo", { action: "enable" });
$("btn-servo-off").onclick = () => post("/api/servo", { action: "disable" });
$("btn-token").onclick = () => askToken("the token this tab sends (kept until the tab closes)");

function startStream() {
  streamWanted = true;
  const t = token();
  $("frame").src = "/stream.mjpg?t=" + Date.now() +
      (readsNeedToken && t ? "&access_token=" + encodeURIComponent(t) : "");
}
function stopStream() {
  streamWanted = false;
  $("frame").removeAttribute("src");
}
$("frame").addEventListener("error", () => {
  if (!streamWanted) return;
  setTimeout(() => { if (streamWanted && !document.hidden) startStream(); }, 2000);
});
document.addEventListener("visibilitychange", () => {
  if (document.hidden) stopStream(); else startStream();
});
window.addEventListener("load", () => { if (!document.hidden) startStream(); poll(); });
</script>
</body>
</html>
"""

PAGE_HTML = _PAGE.replace("/*ROWS*/", _rows())
