"use strict";
// The clinic console page: one websocket of clinic snapshots (10-30 per second) and four views
// chosen by the URL hash: #/ (all beds), #/bed/<id>, #/assignment, #/sessions/<id>.
// No framework and no build step: plain DOM, canvas plots, and the limb in 3D (limb3d.js, WebGL)
// or, without WebGL, a canvas drawing.

const TRACE_S = 20; // seconds of angle history kept per motion (the overview shows the last 8)
const OVERVIEW_TRACE_S = 8;
const STALE_LINK_MS = 1000; // no frame for this long: the page says the console is not live

let me = null; // {name, role, may, site}
let frame = null; // the newest snapshot
let lastFrameAt = 0;
const traces = {}; // bed -> column -> [[t_ms, deg], ...]
const view = document.getElementById("view");
const banner = document.getElementById("banner");
const linkBadge = document.getElementById("link");
let render = () => {};
let calResult = {}; // bed -> last calibration answer shown on the bed page
window.consoleStats = { frames: 0, lagMs: [], serverLagMs: [], renderMs: [] }; // for the browser tests and the load check

// --- helpers ---------------------------------------------------------------------------------
function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (v !== undefined && v !== null && v !== false) e.setAttribute(k, v);
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c);
  return e;
}
function bedName(id) { // "bed-1" -> "Bed 1": the clinic's own name, set for reading
  const s = id.replace(/[-_]+/g, " ").trim();
  return s.charAt(0).toUpperCase() + s.slice(1);
}
function deg(v) {
  if (v === null || v === undefined || Number.isNaN(v)) return "–";
  return `${v > 0 ? "+" : v < 0 ? "−" : ""}${Math.abs(v).toFixed(0)}°`;
}
function ago(s) {
  if (s === null || s === undefined) return "never";
  if (s < 0.3) return "now";
  if (s < 10) return `${s.toFixed(1)} s ago`;
  if (s < 90) return `${s.toFixed(0)} s ago`;
  return `${(s / 60).toFixed(0)} min ago`;
}
function stateLabel(s) {
  return { idle: "idle", calibrating: "calibrating", recording: "recording" }[s] || s;
}
async function api(path, body) {
  const opts = body === undefined ? {} : {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
  };
  const r = await fetch(path, opts);
  if (r.status === 401) { location.href = "/login"; throw new Error("logged out"); }
  let data = {};
  try { data = await r.json(); } catch (e) { data = {}; }
  if (!r.ok) throw new Error(data.error || `${r.status} ${r.statusText}`);
  return data;
}
// The calibration as a clinician reads it: in force (how good), being done, or why not.
function calibrationText(b) {
  const cal = b.calibration;
  const how = (c) => (c.trigger === "auto" ? "automatic" : c.trigger === "command" ? "on request" : c.trigger || "");
  let text;
  if (!cal) text = "not calibrated";
  else if (cal.status === "calibrated") {
    text = !cal.method ? "calibrated (before the console started)"
      : `calibrated, ${how(cal)}${cal.correction_max_deg !== undefined ? `: mount corrected by up to ${cal.correction_max_deg}°, gyro ≤ ${cal.gyro_max_deg_s} °/s` : ""}`;
    if (cal.reason) text += `; last request refused: ${cal.reason}`;
  } else if (cal.status === "applying") text = `calibration found (${how(cal)}), applying`;
  else if (cal.status === "refused") text = `refused: ${cal.reason}`;
  else if (cal.status === "dropped") text = "not calibrated now (a new session or new sensors)";
  else text = "not calibrated";
  if (cal && cal.status === "calibrated" && cal.functional && cal.functional.ok) text += "; elbow axes: functional calibration done";
  return text;
}
// Kinematics' calibration quality figure per joint: grade and how far the angles may be off.
function plusMinus(q) { return q.uncertainty_deg === null ? "" : `±${q.uncertainty_deg.toFixed(2)}°`; }
function qualityText(q) { return `${q.label}: ${q.grade} ${plusMinus(q)}`.trim(); }
function qualityFacts(b) { // the overview card: a span per joint, a poor one's advice beneath
  const out = [];
  for (const q of b.calibration_quality || []) {
    out.push(el("span", { class: `quality ${q.grade}`, "data-joint": q.joint, "data-grade": q.grade, title: q.notes.join("; ") }, qualityText(q)));
    if (q.advice) out.push(el("div", { class: "qadvice", "data-joint": q.joint, text: `${q.label}: ${q.advice}` }));
  }
  return out;
}
// A session as staff know it: when it started ("20261218T010310Z-…" -> local clock time).
function sessionLabel(sid) {
  const m = /^(\d{4})(\d\d)(\d\d)T(\d\d)(\d\d)(\d\d)Z/.exec(sid || "");
  if (!m) return sid || "";
  const t = new Date(Date.UTC(+m[1], +m[2] - 1, +m[3], +m[4], +m[5], +m[6]));
  return `since ${t.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: "2-digit", hour12: false })}`;
}
// The unit's battery and status (its S records; one unit carries several sensors).
function batteryText(s) {
  if (s.battery_pct === undefined) return s.battery !== undefined ? `battery ${s.battery}` : "battery ?";
  const old = s.status_age_s !== undefined && s.status_age_s > 60 ? ` (${ago(s.status_age_s)})` : "";
  return `battery ${s.battery_pct}%${old}`;
}
const BATTERY_LOW_PCT = 15;
function findBed(id) { return frame ? frame.beds.find((b) => b.id === id) : null; }

// --- live data -------------------------------------------------------------------------------
function onFrame(f) {
  frame = f;
  lastFrameAt = performance.now();
  const stats = window.consoleStats;
  stats.frames += 1;
  const present = new Set(f.beds.map((b) => b.id));
  for (const [id, t] of Object.entries(traces)) { // a bed this view is not sent: a gap
    if (present.has(id)) continue;
    for (const tr of Object.values(t)) {
      if (tr.length && tr[tr.length - 1][1] !== null) tr.push([f.t_ms, null]);
      while (tr.length && f.t_ms - tr[0][0] > TRACE_S * 1000) tr.shift();
    }
  }
  for (const b of f.beds) {
    const t = traces[b.id] || (traces[b.id] = {});
    for (const a of b.angles) {
      const tr = t[a.column] || (t[a.column] = []);
      tr.push([f.t_ms, a.deg]);
      while (tr.length && f.t_ms - tr[0][0] > TRACE_S * 1000) tr.shift();
    }
    if (b.data_t_ms && b.data_age_s !== null && b.data_age_s < 1) {
      // How old the newest sample is when the page has it (one host clock: the console's).
      stats.lagMs.push(Date.now() - b.data_t_ms);
      stats.serverLagMs.push(f.t_ms - b.data_t_ms); // of which, before the console sent it
      if (stats.lagMs.length > 20000) { stats.lagMs.splice(0, 5000); stats.serverLagMs.splice(0, 5000); }
    }
  }
  schedule();
}

// Draw at most once per display frame, always the newest snapshot: a page that draws slower
// than frames come skips frames instead of queueing them, so it never falls behind the data.
let scheduled = false;
function schedule() {
  if (scheduled) return;
  scheduled = true;
  requestAnimationFrame(() => {
    scheduled = false;
    const t0 = performance.now();
    render();
    const stats = window.consoleStats;
    stats.renderMs.push(performance.now() - t0);
    if (stats.renderMs.length > 5000) stats.renderMs.splice(0, 1000);
  });
}

// What this page shows, so that the console sends (and reads) only that: every bed on the
// overview, one on a bed page, none on the assignment and sessions pages.
let socket = null;
function liveView() {
  const h = location.hash || "#/";
  const m = h.match(/^#\/bed\/(.+)$/);
  if (m) return { view: "bed", bed: decodeURIComponent(m[1]) };
  return h === "#/" ? { view: "all" } : { view: "none" };
}
function sendView() {
  if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify(liveView()));
}

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  socket = ws;
  ws.onopen = sendView;
  ws.onmessage = (ev) => onFrame(JSON.parse(ev.data));
  ws.onclose = (ev) => {
    if (ev.code === 4401) { location.href = "/login"; return; }
    setTimeout(connect, 1000);
  };
}

setInterval(() => { // the console itself gone quiet is a red page, not a frozen one
  const live = performance.now() - lastFrameAt < STALE_LINK_MS;
  linkBadge.textContent = live ? "live" : "not live";
  linkBadge.classList.toggle("down", !live);
  const missing = frame ? ["ingest", "fusion", "kinematics", "recorder"].filter((s) => !frame.services.includes(s)) : [];
  let msg = "";
  if (!live) msg = "No live data from the console: the values shown are old.";
  else if (missing.length) msg = `Not running: ${missing.join(", ")}.`;
  banner.hidden = !msg;
  banner.textContent = msg;
}, 250);

// --- drawing ---------------------------------------------------------------------------------
// Canvas sizes come from a ResizeObserver, never from measuring while drawing: a measurement
// after the text of the cards changed would force a layout per canvas per frame.
const sizes = new WeakMap();
const resizer = new ResizeObserver((entries) => {
  for (const e of entries) sizes.set(e.target, [e.contentRect.width, e.contentRect.height]);
  schedule();
});
function canvas(attrs) {
  const c = el("canvas", attrs);
  resizer.observe(c);
  return c;
}
function fitCanvas(c) {
  const [cw, ch] = sizes.get(c) || [0, 0];
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(cw * dpr)), h = Math.max(1, Math.round(ch * dpr));
  if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
  const g = c.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  return [g, cw, ch];
}
function setText(e, text) { if (e.textContent !== text) e.textContent = text; }
function setClass(e, cls) { if (e.className !== cls) e.className = cls; }
// Replace an element's children only when what they show changed (`key`).
function setChildren(e, key, make) {
  if (e._key === key) return;
  e._key = key;
  e.replaceChildren(...make());
}

function drawTrace(c, tr, nowMs, spanS, { axes = false } = {}) {
  const [g, w, h] = fitCanvas(c);
  g.clearRect(0, 0, w, h);
  const pts = tr ? tr.filter((p) => nowMs - p[0] <= spanS * 1000) : [];
  let lo = -10, hi = 40;
  for (const p of pts) if (p[1] !== null) { lo = Math.min(lo, p[1]); hi = Math.max(hi, p[1]); }
  const step = hi - lo > 120 ? 45 : 30;
  lo = Math.floor(lo / step) * step; hi = Math.ceil(hi / step) * step;
  const left = axes ? 44 : 0;
  const x = (t) => left + (w - left) * (1 - (nowMs - t) / (spanS * 1000));
  const y = (v) => h - 6 - (h - 14) * (v - lo) / (hi - lo);
  g.strokeStyle = "#d5dbe2"; g.fillStyle = "#5b6675"; g.lineWidth = 1;
  g.font = "13px system-ui, sans-serif";
  for (let v = lo; v <= hi; v += step) {
    if (!axes && v !== 0) continue;
    g.beginPath(); g.moveTo(left, y(v)); g.lineTo(w, y(v)); g.stroke();
    if (axes) g.fillText(`${v}°`, 2, y(v) + 4);
  }
  g.strokeStyle = "#1f5fa8"; g.lineWidth = 2.5; g.beginPath();
  let pen = false; // lifted at a gap (null: the bed was not sent while another page showed)
  for (const p of pts) {
    if (p[1] === null) { pen = false; continue; }
    if (pen) g.lineTo(x(p[0]), y(p[1])); else g.moveTo(x(p[0]), y(p[1]));
    pen = true;
  }
  g.stroke();
}

// Quaternion w,x,y,z (segment -> ENU) applied to a vector.
function rotate(q, v) {
  const [w, x, y, z] = q;
  const [vx, vy, vz] = v;
  const tx = 2 * (y * vz - z * vy), ty = 2 * (z * vx - x * vz), tz = 2 * (x * vy - y * vx);
  return [vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)];
}
// Segment lengths (m) and the direction each runs from its proximal end, in its ISB frame
// (Y towards proximal, X anterior).
const CHAINS = [
  ["upper_arm", 0.3, [0, -1, 0]], ["forearm", 0.26, [0, -1, 0]], ["hand", 0.09, [0, -1, 0]],
  ["thigh", 0.44, [0, -1, 0]], ["shank", 0.42, [0, -1, 0]], ["foot", 0.2, [1, 0, 0]],
];
const limbView = { yaw: 0.5, facing: null };

function drawLimb(c, bed) {
  const [g, w, h] = fitCanvas(c);
  g.clearRect(0, 0, w, h);
  const segs = bed.segments || {};
  const names = Object.keys(segs);
  if (!names.length) {
    g.fillStyle = "#5b6675"; g.font = "16px system-ui"; g.fillText("no segment data yet", 12, 24);
    return;
  }
  if (!limbView.facing) { // face the patient: anterior (X) of the first segment, horizontal
    const a = rotate(segs[names[0]], [1, 0, 0]);
    const n = Math.hypot(a[0], a[1]) || 1;
    limbView.facing = [a[0] / n, a[1] / n];
  }
  const cy = Math.cos(limbView.yaw), sy = Math.sin(limbView.yaw);
  const f = [limbView.facing[0] * cy - limbView.facing[1] * sy, limbView.facing[0] * sy + limbView.facing[1] * cy, 0];
  const right = [f[1], -f[0], 0]; // facing x up
  const scale = Math.min(w, h) / 1.9;
  // Orthographic view from in front of the patient, turned by the drag angle.
  const proj = (p) => [w / 2 - scale * (p[0] * right[0] + p[1] * right[1]) - scale * 0.25 * (p[0] * f[0] + p[1] * f[1]), h * 0.08 + scale * (1.55 - p[2])];
  const at = (side, up) => [right[0] * side, right[1] * side, up];
  g.lineCap = "round";
  // The trunk, head and the limbs without sensors, in grey.
  g.strokeStyle = "#c3cad3"; g.lineWidth = 10;
  const line = (a, b) => { const [x1, y1] = proj(a), [x2, y2] = proj(b); g.beginPath(); g.moveTo(x1, y1); g.lineTo(x2, y2); g.stroke(); };
  line(at(-0.18, 1.42), at(0.18, 1.42)); line(at(0, 1.42), at(0, 0.95)); line(at(-0.1, 0.95), at(0.1, 0.95));
  const [hx, hy] = proj(at(0, 1.56)); g.beginPath(); g.arc(hx, hy, scale * 0.08, 0, 2 * Math.PI); g.stroke();
  for (const side of ["right", "left"]) {
    const s = side === "right" ? 1 : -1;
    for (const [first, root] of [["upper_arm", at(0.18 * s, 1.42)], ["thigh", at(0.1 * s, 0.95)]]) {
      const chain = first === "upper_arm" ? CHAINS.slice(0, 3) : CHAINS.slice(3);
      let p = root;
      for (const [seg, len, dir] of chain) {
        const q = segs[`${side}_${seg}`];
        if (!q) break;
        const d = rotate(q, dir);
        const e = [p[0] + len * d[0], p[1] + len * d[1], p[2] + len * d[2]];
        g.strokeStyle = seg.includes("arm") || seg === "thigh" || seg === "shank" ? "#1f5fa8" : "#4a8fd8";
        g.lineWidth = 12; line(p, e);
        const [jx, jy] = proj(p); g.fillStyle = "#1b2430"; g.beginPath(); g.arc(jx, jy, 6, 0, 2 * Math.PI); g.fill();
        p = e;
      }
    }
  }
}

// --- overview --------------------------------------------------------------------------------
function overview() {
  const grid = el("div", { class: "beds", id: "beds" });
  view.replaceChildren(el("h1", { text: `All beds — ${me.site}` }), grid);
  const cards = {};
  render = () => {
    if (!frame) return;
    const draws = [];
    for (const b of frame.beds) {
      let c = cards[b.id];
      if (!c) {
        c = cards[b.id] = {
          root: el("a", { class: "bed", href: `#/bed/${encodeURIComponent(b.id)}`, "data-bed": b.id }),
          angles: {},
        };
        c.name = el("span", { class: "name", text: bedName(b.id) });
        c.patient = el("span", { class: "patient" });
        c.state = el("span", { class: "state" });
        c.problem = el("div", { class: "problem" });
        c.anglesBox = el("div");
        c.facts = el("div", { class: "facts" });
        c.sensors = el("div", { class: "sensors" });
        c.root.append(el("div", { class: "top" }, el("span", {}, c.name, " ", c.patient), c.state), c.problem, c.anglesBox, c.facts, c.sensors);
        grid.append(c.root);
      }
      setClass(c.root, `bed ${b.status}`);
      setText(c.patient, `patient ${b.patient}`);
      setText(c.state, stateLabel(b.state) + (b.state === "calibrating" && b.recording ? " · recording" : ""));
      setClass(c.state, `state ${b.state}`);
      c.state.title = b.calibrating ? `calibrating ${b.calibrating.text}` : "";
      setText(c.problem, b.status === "waiting" ? "waiting for the sensors" : b.status === "unassigned" ? "no sensors assigned" : b.problems.join("; "));
      for (const a of b.angles) {
        let ac = c.angles[a.column];
        if (!ac) {
          ac = c.angles[a.column] = { label: el("span", { class: "label" }), value: el("span", { class: "value" }), canvas: canvas() };
          c.anglesBox.append(el("div", { class: "angle", "data-column": a.column }, ac.label, ac.value, ac.canvas));
        }
        setText(ac.label, `${a.label} (+ = ${a.positive})`);
        setText(ac.value, deg(a.deg));
        setClass(ac.value, b.status === "alarm" ? "value old" : "value");
        draws.push([ac.canvas, traces[b.id] && traces[b.id][a.column]]);
      }
      setChildren(c.facts, JSON.stringify([b.exercise, b.calibration, b.calibrating, b.calibration_quality]), () => {
      const facts = [];
      for (const m of b.exercise) {
        const reps = m.reps.map((r) => `${r.count} ${r.exercise}`).join(", ");
        facts.push(el("span", {}, `${m.label.split(" ").slice(1).join(" ")}: ROM `, el("b", { text: `${m.rom_deg.toFixed(0)}°` }), reps ? ` · ${reps}` : ""));
      }
      const cal = b.calibration;
      const calShort = b.calibrating ? b.calibrating.text : !cal ? "not calibrated"
        : cal.status === "calibrated" ? `ok${cal.correction_max_deg !== undefined ? ` (mount ±${cal.correction_max_deg}°)` : ""}`
          : cal.status === "refused" ? `refused: ${cal.reason}` : calibrationText(b);
      facts.push(el("span", { class: "calfact" }, "calibration: ", el("b", { text: calShort })));
      facts.push(...qualityFacts(b));
      return facts;
      });
      const lines = b.sensors.map((s) => [s.problem ? "bad" : s.battery_pct !== undefined && s.battery_pct <= BATTERY_LOW_PCT ? "low" : "", s.segment_label,
        `${s.rate_hz.toFixed(0)}/s · loss ${s.loss_pct.toFixed(1)}% · ${batteryText(s)} · ${ago(s.last_seen_s)}`]);
      setChildren(c.sensors, JSON.stringify(lines), () => lines.map(([cls, name, text]) =>
        el("div", { class: cls }, el("span", { text: name }), el("span", { text }))));
    }
    // All text first, then all drawing: no layout between canvases.
    for (const [cv, tr] of draws) drawTrace(cv, tr, frame.t_ms, OVERVIEW_TRACE_S);
  };
  render();
}

// --- bed page --------------------------------------------------------------------------------
function bedPage(id) {
  const may = (a) => me.may.includes(a);
  const title = el("h1", { text: bedName(id) });
  const stateBox = el("span", { class: "state" });
  const calPill = el("div", { class: "calnote", id: "calibrating", role: "status", hidden: true });
  const poorBox = el("div", { class: "qadvice", id: "cal-poor", role: "alert", hidden: true });
  const problem = el("div", { class: "problem", role: "status" });
  const patientIn = el("input", { id: "patient", value: "", "aria-label": "patient pseudonym", size: 14 });
  const patientMsg = el("span", { class: "muted", id: "patient-msg" });
  const calBtn = el("button", { class: "primary", id: "calibrate", disabled: !may("calibrate") }, "Calibrate now");
  const startBtn = el("button", { id: "start", disabled: !may("session") }, "Start session");
  const stopBtn = el("button", { id: "stop", class: "danger", disabled: !may("session") }, "Stop session");
  const calBox = el("div", { id: "cal-result" });
  const bigBox = el("div", { id: "big" });
  const plots = el("div");
  // The limb in 3D (WebGL, limb3d.js); the 2D drawing where WebGL is not available.
  const limb = el("canvas", { class: "limb", id: "limb", "aria-label": "3D view of the patient's limbs" });
  resizer.observe(limb);
  let limb3d = null;
  try { limb3d = typeof Limb3D === "undefined" ? null : Limb3D.create(limb); }
  catch (e) { console.warn("no 3D view:", e); limb3d = null; }
  window.limb3d = limb3d || { mode: "2d" }; // what the browser test reads
  if (limb3d) limb3d.onchange = schedule;
  const viewBtn = (label, yaw) => el("button", { class: "small", onclick: () => {
    if (limb3d) limb3d.reset(yaw);
    else { limbView.yaw = typeof yaw === "number" ? yaw : yaw === "side" ? -Math.PI / 2 : 0.5; limbView.facing = null; schedule(); } } }, label);
  const facts = el("div", { id: "bed-facts" });
  const sensorTable = el("table", { id: "bed-sensors" });
  const panel = el("div", { class: "panel" }, el("div", { class: "row" }, title, stateBox), calPill, poorBox, problem,
    el("div", { class: "row" }, el("label", { for: "patient", text: "Patient pseudonym" }), patientIn,
      el("button", { class: "small", id: "save-patient", disabled: !may("patient"), onclick: savePatient }, "Save"), patientMsg),
    el("div", { class: "actions" }, calBtn, startBtn, stopBtn, el("a", { class: "button", href: `#/sessions/${encodeURIComponent(id)}` }, "Recorded sessions")),
    calBox, bigBox, plots);
  view.replaceChildren(el("div", { class: "bedpage" }, panel,
    el("div", {}, el("div", { class: "panel" }, el("div", { class: "row" }, el("h2", { text: "Limb" }),
        viewBtn("Front", 0), viewBtn("Side", "side"), viewBtn("Oblique", null)), limb,
      el("div", { class: "muted small", text: limb3d ? "drag to turn, pinch or scroll to zoom; blue: sensor data, grey: no sensor" : "drag to turn (2D drawing: this browser has no WebGL)" })), el("div", { class: "panel" }, el("h2", { text: "Exercise and calibration" }), facts),
      el("div", { class: "panel" }, el("h2", { text: "Sensors" }), sensorTable))));
  let patientSet = false;
  limbView.facing = null;
  let drag = null;
  if (!limb3d) {
    limb.addEventListener("pointerdown", (e) => { drag = e.clientX; limb.setPointerCapture(e.pointerId); });
    limb.addEventListener("pointermove", (e) => { if (drag !== null) { limbView.yaw += (e.clientX - drag) / 120; drag = e.clientX; schedule(); } });
    limb.addEventListener("pointerup", () => { drag = null; });
  }

  async function savePatient() {
    patientMsg.textContent = "saving…";
    try {
      await api(`/api/beds/${encodeURIComponent(id)}/patient`, { patient: patientIn.value.trim() });
      patientMsg.textContent = "saved";
      patientMsg.className = "muted";
    } catch (e) { patientMsg.textContent = e.message; patientMsg.className = "error"; }
  }
  function showCal(r) {
    if (!r) { calBox.replaceChildren(); return; }
    if (r.pending) { calBox.replaceChildren(el("div", { class: "result" }, "Calibrating: the patient holds still in the calibration pose (arms at the sides, palms to the body)…")); return; }
    if (r.ok) {
      const lines = (r.sensors || []).map((s) => el("li", { text: `${s.segment.replace(/_/g, " ")}: mount corrected by ${s.correction_deg.toFixed(1)}°, still (gyro ≤ ${(s.gyr_norm_max * 180 / Math.PI).toFixed(1)} °/s)` }));
      calBox.replaceChildren(el("div", { class: "result ok", id: "cal-ok" }, el("b", { text: "Calibrated." }), ` Stillness check passed over ${((r.window_end_ns - r.window_start_ns) / 1e9).toFixed(1)} s.`, el("ul", {}, ...lines)));
    } else {
      calBox.replaceChildren(el("div", { class: "result refused", id: "cal-refused" }, el("b", { text: "Calibration refused: " }), r.reason || "no reason given"));
    }
  }
  showCal(calResult[id]);
  calBtn.onclick = async () => {
    calBtn.disabled = true;
    calResult[id] = { pending: true }; showCal(calResult[id]);
    try { calResult[id] = await api(`/api/beds/${encodeURIComponent(id)}/calibrate`, { duration_s: 2 }); }
    catch (e) { calResult[id] = { ok: false, reason: e.message }; }
    calBtn.disabled = !may("calibrate");
    if (location.hash === `#/bed/${encodeURIComponent(id)}`) showCal(calResult[id]);
  };
  const command = async (action) => {
    try { await api(`/api/beds/${encodeURIComponent(id)}/session`, { action }); problem.textContent = ""; }
    catch (e) { problem.textContent = e.message; }
  };
  startBtn.onclick = () => command("start");
  stopBtn.onclick = () => command("stop");

  const bigs = {}, canv = {};
  render = () => {
    const b = findBed(id);
    if (!b) { problem.textContent = frame ? `no bed ${id} in the clinic` : "waiting for data…"; return; }
    panel.className = `panel ${b.status === "alarm" ? "alarm" : ""}`;
    // The session (recording or not) and, beside it, a calibration under way.
    const session = b.recording ? "recording" : "idle";
    setText(stateBox, session + (b.recording && b.session_id ? ` · ${sessionLabel(b.session_id)}` : ""));
    stateBox.title = b.recording && b.session_id ? `session ${b.session_id}` : "";
    setClass(stateBox, `state ${session}`);
    stateBox.dataset.session = b.recording && b.session_id ? b.session_id : "";
    calPill.hidden = !b.calibrating;
    setText(calPill, b.calibrating ? `Calibrating — ${b.calibrating.text}` : "");
    // The answer to a request shown here is over once that calibration is no longer in force.
    if (calResult[id] && calResult[id].ok && b.calibration && !b.calibration.ok) { calResult[id] = null; showCal(null); }
    calPill.dataset.trigger = b.calibrating ? b.calibrating.trigger : "";
    // A poor calibration says so at the top of the page, before a session is recorded.
    const poor = (b.calibration_quality || []).filter((q) => q.advice);
    poorBox.hidden = !poor.length;
    setChildren(poorBox, JSON.stringify(poor), () => poor.map((q) => el("div", { "data-joint": q.joint, text: `${q.label}: calibration poor${plusMinus(q) ? ` (${plusMinus(q)})` : ""}. ${q.advice}` })));
    if (!patientSet) { patientIn.value = b.patient; patientSet = true; }
    problem.textContent = b.status === "waiting" ? "waiting for the sensors" : b.problems.join("; ");
    startBtn.disabled = !may("session") || b.recording;
    stopBtn.disabled = !may("session") || !b.recording;
    for (const a of b.angles) {
      if (!bigs[a.column]) {
        bigs[a.column] = el("div", { class: "big" });
        canv[a.column] = canvas({ class: "plot" });
        bigBox.append(el("div", { "data-column": a.column }, el("div", { class: "muted", text: `${a.label} (+ ${a.positive}, − ${a.negative})` }), bigs[a.column]));
        plots.append(el("div", {}, el("div", { class: "muted", text: `${a.label}, last ${TRACE_S} s` }), canv[a.column]));
      }
      bigs[a.column].textContent = deg(a.deg);
      bigs[a.column].classList.toggle("old", b.status === "alarm");
      drawTrace(canv[a.column], traces[id] && traces[id][a.column], frame.t_ms, TRACE_S, { axes: true });
    }
    if (limb3d) limb3d.render(b, sizes.get(limb) || [0, 0]);
    else drawLimb(limb, b);
    const rows = b.exercise.map((m) => el("p", {}, el("b", { text: m.label }), `: range ${deg(m.min_deg)} to ${deg(m.max_deg)} (ROM ${m.rom_deg.toFixed(0)}°)`,
      ...m.reps.map((r) => el("div", { text: `${r.count} ${r.exercise}` }))));
    rows.push(el("p", { id: "cal-state" }, el("b", { text: "Calibration: " }), calibrationText(b)));
    rows.push(el("div", { id: "cal-quality" }, ...(b.calibration_quality || []).map((q) => el("p", { "data-joint": q.joint, "data-grade": q.grade },
      el("b", { text: "Calibration quality: " }), el("span", { class: `quality ${q.grade}`, text: qualityText(q) }),
      q.notes.length ? el("div", { class: "muted small", text: q.notes.join("; ") }) : null,
      q.advice ? el("div", { class: "qadvice", text: q.advice }) : null))));
    if (b.data_t_ms) rows.push(el("p", { class: "muted", text: `data ${Math.max(0, frame.t_ms - b.data_t_ms)} ms old when sent` }));
    facts.replaceChildren(...rows);
    sensorTable.replaceChildren(el("tr", {}, ...["Segment", "Last seen", "Rate", "Loss", "Battery"].map((t) => el("th", { text: t }))),
      ...b.sensors.map((s) => el("tr", { class: s.problem ? "problem" : "" }, el("td", {}, s.segment_label, el("div", { class: "muted small", text: `${s.unit} · sensor ${s.sensor}` })),
        el("td", { text: s.problem || ago(s.last_seen_s) }), el("td", { class: "num", text: `${s.rate_hz.toFixed(0)}/s` }),
        el("td", { class: "num", text: `${s.loss_pct.toFixed(1)}% (${s.lost})` }), el("td", { class: "num", text: batteryText(s).replace("battery ", "") }))));
  };
  render();
}

// --- sensor assignment -----------------------------------------------------------------------
async function assignmentPage() {
  render = () => {};
  view.replaceChildren(el("h1", { text: "Sensors" }), el("p", { class: "muted", text: "loading…" }));
  let data;
  try { data = await api("/api/assignment"); } catch (e) { view.append(el("p", { class: "error", text: e.message })); return; }
  if (!data.config) { view.replaceChildren(el("h1", { text: "Sensors" }), el("p", { class: "error", text: "The assignment in force is not known yet (is fusion running?)." })); return; }
  const beds = JSON.parse(JSON.stringify(data.config.beds));
  const msg = el("div", { id: "assign-msg", role: "status" });
  const units = el("table", { id: "units" });
  const editor = el("div", { id: "editor" });
  const apply = el("button", { class: "primary", id: "apply", disabled: !data.editable }, "Apply assignment");
  view.replaceChildren(el("h1", { text: "Sensors" }),
    el("div", { class: "panel" }, el("h2", { text: "Units the site receives" }), units),
    el("div", { class: "panel" }, el("h2", { text: "Which sensor is on which segment" }), data.editable ? null : el("p", { class: "muted", text: "Only a clinic admin can change the assignment." }), editor,
      el("div", { class: "actions" }, apply), msg));
  const unitIds = new Set(data.units.map((u) => u.unit));
  beds.forEach((b) => b.sensors.forEach((s) => unitIds.add(s.unit)));
  units.replaceChildren(el("tr", {}, ...["Unit", "Sensors", "Battery", "On bed"].map((t) => el("th", { text: t }))),
    ...data.units.map((u) => el("tr", { class: u.unassigned ? "unassigned" : "", "data-unit": u.unit }, el("td", { text: u.unit }),
      el("td", { text: u.sensors.map((s) => `${s.sensor}${s.rate_hz !== null ? ` (${s.rate_hz.toFixed(0)}/s)` : ""}`).join(", ") }),
      el("td", { text: u.battery_pct !== undefined ? `${u.battery_pct}%` : "?" }),
      el("td", { text: u.unassigned ? "not assigned" : [...new Set(u.sensors.map((s) => s.bed).filter(Boolean))].map(bedName).join(", ") }))));
  const presetFor = (m) => data.presets.findIndex((p) => p.mount_deg.every((v, i) => Math.abs(v - m[i]) < 1e-9));
  function draw() {
    editor.replaceChildren(...beds.map((b, bi) => {
      const rows = b.sensors.map((s, si) => {
        const unitSel = el("select", { "aria-label": "unit", "data-field": "unit", disabled: !data.editable, onchange: (e) => { s.unit = e.target.value; } },
          ...[...unitIds].sort().map((u) => el("option", { value: u, selected: u === s.unit }, u)));
        const sensorIn = el("input", { type: "number", min: 0, max: 15, value: s.sensor, size: 3, "aria-label": "sensor", "data-field": "sensor", disabled: !data.editable, onchange: (e) => { s.sensor = Number(e.target.value); } });
        const segSel = el("select", { "aria-label": "segment", "data-field": "segment", disabled: !data.editable, onchange: (e) => { s.segment = e.target.value; } },
          ...data.segments.map((g) => el("option", { value: g.name, selected: g.name === s.segment }, g.label)));
        const p = presetFor(s.mount_deg);
        const mountSel = el("select", { "aria-label": "mount", "data-field": "mount", disabled: !data.editable, onchange: (e) => { if (e.target.value !== "custom") { s.mount_deg = [...data.presets[Number(e.target.value)].mount_deg]; draw(); } } },
          ...data.presets.map((pr, i) => el("option", { value: i, selected: i === p }, pr.name)), el("option", { value: "custom", selected: p < 0 }, `custom [${s.mount_deg.join(", ")}]°`));
        const remove = el("button", { class: "small", disabled: !data.editable, onclick: () => { b.sensors.splice(si, 1); draw(); } }, "Remove");
        return el("tr", { "data-bed": b.id, "data-row": si }, el("td", {}, unitSel), el("td", {}, sensorIn), el("td", {}, segSel), el("td", {}, mountSel), el("td", {}, remove));
      });
      const add = el("button", { class: "small", disabled: !data.editable, onclick: () => { b.sensors.push({ unit: [...unitIds][0] || "", sensor: 0, segment: data.segments[0].name, mount_deg: [0, 0, 0] }); draw(); } }, "Add a sensor");
      return el("div", { "data-bed": b.id }, el("h2", { text: `${bedName(b.id)} · patient ${b.patient}` }),
        el("table", {}, el("tr", {}, ...["Unit", "Sensor", "Segment", "Mount", ""].map((t) => el("th", { text: t }))), ...rows), add);
    }));
  }
  draw();
  apply.onclick = async () => {
    msg.className = "muted"; msg.textContent = "sending to fusion…";
    try {
      const r = await api("/api/assignment", { beds });
      msg.className = "result ok"; msg.textContent = `Assignment in force (${r.workers} fusion worker${r.workers > 1 ? "s" : ""} took it).`;
    } catch (e) { msg.className = "error"; msg.textContent = e.message; }
  };
}

// --- sessions --------------------------------------------------------------------------------
async function sessionsPage(id) {
  render = () => {};
  const list = el("table", { id: "sessions" });
  view.replaceChildren(el("h1", { text: `${bedName(id)} — recorded sessions` }), el("p", {}, el("a", { href: `#/bed/${encodeURIComponent(id)}` }, `back to ${bedName(id)}`)), el("div", { class: "panel" }, list));
  let data;
  try { data = await api(`/api/beds/${encodeURIComponent(id)}/sessions`); } catch (e) { list.replaceWith(el("p", { class: "error", text: e.message })); return; }
  if (!data.sessions.length) { list.replaceWith(el("p", { text: "No recorded sessions for this bed yet." })); return; }
  const base = (s) => `/files/${encodeURIComponent(id)}/${encodeURIComponent(s.session)}`;
  const validation = (s) => s.validation && s.validation.length
    ? s.validation.map((v) => `${v.motion} ${v.rmse_deg.toFixed(1)}° RMSE`).join(", ")
    : "not validated";
  list.replaceChildren(el("tr", {}, ...["Started (UTC)", "Size", "Report", "Export", "Recording", "Against optical capture"].map((t) => el("th", { text: t }))),
    ...data.sessions.map((s) => el("tr", { "data-session": s.session },
      el("td", { text: s.started ? s.started.replace("T", " ").replace("Z", "") : s.session }),
      el("td", { class: "num", text: `${(s.size_bytes / 1e6).toFixed(1)} MB${s.torn ? " (recovered)" : ""}${s.reprocessed ? " · reprocessed copy beside it" : ""}` }),
      el("td", {}, el("a", { class: "button", href: `${base(s)}/report.html`, target: "_blank", "data-link": "report" }, "Report"), " ",
        el("a", { class: "button", href: `${base(s)}/report.png`, target: "_blank", "data-link": "png" }, "PNG")),
      el("td", {}, el("a", { class: "button", href: `${base(s)}/export.csv`, "data-link": "csv" }, "CSV"), " ",
        el("a", { class: "button", href: `${base(s)}/export.mot`, "data-link": "mot", title: "OpenSim joint angles" }, "OpenSim .mot"), " ",
        el("a", { class: "button", href: `${base(s)}/export.sto`, "data-link": "sto", title: "OpenSim segment orientations" }, ".sto")),
      el("td", {}, el("a", { class: "button", href: `${base(s)}/recording.mcap`, "data-link": "mcap" }, "MCAP")),
      el("td", { "data-validation": "", text: validation(s) }))));
}

// --- routing ---------------------------------------------------------------------------------
function route() {
  const h = location.hash || "#/";
  let m;
  document.getElementById("nav-overview").classList.toggle("active", h === "#/");
  document.getElementById("nav-assignment").classList.toggle("active", h === "#/assignment");
  if ((m = h.match(/^#\/bed\/(.+)$/))) bedPage(decodeURIComponent(m[1]));
  else if ((m = h.match(/^#\/sessions\/(.+)$/))) sessionsPage(decodeURIComponent(m[1]));
  else if (h === "#/assignment") assignmentPage();
  else overview();
  sendView();
}

document.getElementById("logout").onclick = async () => {
  await fetch("/api/logout", { method: "POST", headers: { "Content-Type": "application/json" } });
  location.href = "/login";
};

(async () => {
  me = await api("/api/me");
  document.getElementById("who").textContent = `${me.name} (${me.role})`;
  window.addEventListener("hashchange", route);
  route();
  connect();
})();
