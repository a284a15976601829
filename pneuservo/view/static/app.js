// pneuservo live view: the stream from /api/stream into uPlot charts, commands to /api/command.
// Units on the wire are SI (m, Pa, V, s); the page shows mm, bar, V and us.
"use strict";

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "pneuservo-token";
const REDRAW_MS = 100;
const PLOT_HEIGHT = 125;

// Each chart: its series as [label, wire column, scale factor, colour, y scale].
const CHARTS = [
  {id: "plot-position", title: "position [mm]", series: [
    ["position", "x", 1e3, "#1f6feb", "y"], ["reference", "x_ref", 1e3, "#57606a", "y", [5, 4]]]},
  {id: "plot-error", title: "tracking error x - x_ref [mm]", series: [["error", "e", 1e3, "#d1242f", "y"]]},
  {id: "plot-command", title: "command u [bar] / regulator voltage [V]", series: [
    ["u [bar]", "u", 1e-5, "#8250df", "y"], ["voltage [V]", "voltage", 1, "#bf8700", "V"]]},
  {id: "plot-pressure", title: "chamber pressures [bar abs]", series: [
    ["p1", "p1", 1e-5, "#1a7f37", "y"], ["p2", "p2", 1e-5, "#cf222e", "y"]]},
  {id: "plot-loop", title: "loop: wake latency and compute time, max per row [us]", series: [
    ["wake latency", "wake", 1e6, "#0969da", "y"], ["compute", "compute", 1e6, "#9a6700", "y"]]},
];

const view = {
  token: "", commanding: false, paused: false, history: 60, epoch: -1,
  t: [], cols: {}, charts: [], draws: 0, rows: 0, status: {}, faults: {}, replies: [], nextId: 1,
};
window.pneuview = view; // for the browser tests and the curious

function resetData() {
  view.t = [];
  for (const c of CHARTS) for (const s of c.series) view.cols[s[1]] = [];
  view.rows = 0;
}

function append(cols) {
  const n = cols.t.length;
  for (let i = 0; i < n; i++) view.t.push(cols.t[i]);
  for (const c of CHARTS) for (const [, key, k] of c.series) {
    const dst = view.cols[key], src = cols[key];
    for (let i = 0; i < n; i++) dst.push(src[i] === null ? null : src[i] * k);
  }
  view.rows += n;
  const tEnd = view.t[view.t.length - 1];
  let drop = 0;
  while (drop < view.t.length && view.t[drop] < tEnd - view.history) drop++;
  if (drop > 1024 || drop > view.t.length / 4) {
    view.t.splice(0, drop);
    for (const key in view.cols) view.cols[key].splice(0, drop);
  }
}

function lowerBound(a, x) {
  let lo = 0, hi = a.length;
  while (lo < hi) { const m = (lo + hi) >> 1; if (a[m] < x) lo = m + 1; else hi = m; }
  return lo;
}

function makeCharts() {
  const width = Math.max(320, $("plots").clientWidth - 8);
  for (const c of CHARTS) {
    const scales = {x: {time: false}, y: {}};
    const axes = [{size: 28}, {scale: "y", size: 60, space: 18}];
    if (c.series.some((s) => s[4] === "V")) {
      scales.V = {};
      axes.push({scale: "V", side: 1, grid: {show: false}, size: 45, space: 18});
    }
    const opts = {
      title: c.title, width, height: PLOT_HEIGHT, scales, axes, legend: {live: true},
      cursor: {sync: {key: "pneuview"}, drag: {x: false, y: false}},
      series: [{label: "t [s]"}].concat(c.series.map(([label, , , stroke, scale, dash]) =>
        ({label, stroke, scale, dash, width: 1.25, spanGaps: false}))),
    };
    view.charts.push(new uPlot(opts, [[], ...c.series.map(() => [])], $(c.id)));
  }
  window.addEventListener("resize", () => {
    const w = Math.max(320, $("plots").clientWidth - 8);
    for (const u of view.charts) u.setSize({width: w, height: PLOT_HEIGHT});
  });
}

function redraw() {
  if (view.paused || !view.t.length) return;
  const win = Number($("window").value);
  const tEnd = view.t[view.t.length - 1];
  const i0 = lowerBound(view.t, tEnd - win);
  const t = view.t.slice(i0);
  CHARTS.forEach((c, j) => {
    view.charts[j].setData([t, ...c.series.map((s) => view.cols[s[1]].slice(i0))]);
  });
  view.draws++;
}

// --- status, faults, loop statistics ------------------------------------------------------

function fmt(v, k = 1, digits = 3) {
  if (v === null || v === undefined || v === "" || v === "nan") return "-";
  if (typeof v === "number") return (v * k).toFixed(digits);
  return String(v);
}

function setRows(tbody, rows) {
  tbody.replaceChildren(...rows.map((cells) => {
    const tr = document.createElement("tr");
    for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
    return tr;
  }));
}

function showStatus(st) {
  view.status = st;
  const daemon = st.daemon || "unreachable";
  const badge = $("daemon");
  badge.textContent = daemon === "connected" ? "daemon connected" : `daemon ${daemon}`;
  badge.className = "badge " + (daemon === "connected" ? "ok" : "bad");
  badge.title = st.error || st.telemetry_error || "";
  const state = $("state");
  state.textContent = st.state || "-";
  state.className = "badge state-" + (st.state || "none");
  const items = [["controller", st.controller], ["mode", st.mode], ["x [mm]", fmt(st.x, 1e3)],
    ["x_ref [mm]", fmt(st.x_ref, 1e3)], ["target [mm]", fmt(st.target, 1e3)], ["u [bar]", fmt(st.u, 1e-5)],
    ["motion done", st.motion_done === undefined ? "-" : String(st.motion_done)],
    ["fault", st.fault ? `${st.fault}: ${st.fault_message}` : "none"]];
  // an enable outside the end positions: nothing but a move inside is accepted until it is there
  if (st.recovering) items.splice(2, 0, ["recovering", "outside the end positions: move inside"]);
  const rig = st.rig || {};
  items.push(["rig", rig.state || "-"], ["voltage [V]", fmt(rig.voltage, 1, 2)]);
  $("drive").replaceChildren(...items.flatMap(([k, v]) => {
    const dt = document.createElement("dt"), dd = document.createElement("dd");
    dt.textContent = k; dd.textContent = v === undefined ? "-" : v;
    return [dt, dd];
  }));
  const active = st.active_faults || [];
  $("active").replaceChildren(...(active.length ? active : ["none"]).map((name) => {
    const li = document.createElement("li"); li.textContent = name;
    if (!active.length) li.className = "none";
    return li;
  }));
  const loop = st.loop || {};
  setRows($("loop").tBodies[0], [
    ["cycles", fmt(loop.cycles, 1, 0)], ["overruns", fmt(loop.overruns, 1, 0)], ["missed", fmt(loop.missed, 1, 0)],
    ["wake p50 [us]", fmt(loop.wake_p50, 1e6, 0)], ["wake p99 [us]", fmt(loop.wake_p99, 1e6, 0)],
    ["wake p99.9 [us]", fmt(loop.wake_p999, 1e6, 0)], ["wake max [us]", fmt(loop.wake_max, 1e6, 0)],
    ["cycle p99 [us]", fmt(loop.cycle_p99, 1e6, 0)], ["cycle max [us]", fmt(loop.cycle_max, 1e6, 0)],
    ["status age [s]", fmt(st.age, 1, 2)]]);
}

function showFaults(f) {
  view.faults = f;
  const rows = (f.faults || []).slice(-20).reverse().map((r) => [fmt(r.t, 1, 3), r.name, r.level, r.message]);
  setRows($("faults").tBodies[0], rows.length ? rows : [["-", "none", "", ""]]);
}

// --- commands ---------------------------------------------------------------------------

function logReply(text, ok) {
  view.replies.push({text, ok});
  const li = document.createElement("li");
  li.textContent = text;
  li.className = ok ? "ok" : "bad";
  const ol = $("replies");
  ol.prepend(li);
  while (ol.children.length > 8) ol.lastChild.remove();
}

async function send(cmd, args) {
  const id = view.nextId++;
  const headers = {"Content-Type": "application/json"};
  if (view.token) headers["X-Pneuservo-Token"] = view.token;
  let reply;
  try {
    const r = await fetch("/api/command", {method: "POST", headers, body: JSON.stringify({id, cmd, args})});
    reply = await r.json();
    reply.http = r.status;
  } catch (e) {
    reply = {ok: false, error: `the view did not answer: ${e}`, http: 0};
  }
  const what = args && Object.keys(args).length ? `${cmd} ${JSON.stringify(args)}` : cmd;
  logReply(reply.ok ? `${what}: ok${reply.result && reply.result.state ? " (" + reply.result.state + ")" : ""}`
                    : `${what}: ${reply.error}`, reply.ok);
  return reply;
}
view.send = send;

function setCommanding(on, why) {
  view.commanding = on;
  const a = $("access");
  a.textContent = on ? "commanding" : "read-only";
  a.className = "badge " + (on ? "ok" : "ro");
  a.title = why || "";
  for (const el of $("controls").querySelectorAll("button, input, select")) el.disabled = !on;
}

async function authenticate(token) {
  view.token = token;
  if (!token) { setCommanding(false, "no token"); return false; }
  const r = await fetch("/api/auth", {method: "POST", headers: {"Content-Type": "application/json",
    "X-Pneuservo-Token": token}, body: "{}"});
  const reply = await r.json();
  if (reply.ok) sessionStorage.setItem(TOKEN_KEY, token);
  else { sessionStorage.removeItem(TOKEN_KEY); logReply(`token: ${reply.error}`, false); }
  setCommanding(reply.ok, reply.error);
  return reply.ok;
}

function parseGains(text) {
  const values = {};
  for (const part of text.split(/[,\s]+/).filter(Boolean)) {
    const [k, v] = part.split("=");
    const num = Number(v);
    values[k] = v !== undefined && v !== "" && !Number.isNaN(num) ? num : v;
  }
  return values;
}

function wireControls() {
  for (const b of document.querySelectorAll("button[data-cmd]")) {
    b.addEventListener("click", () => send(b.dataset.cmd, {}));
  }
  $("move").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const args = {position: Number($("move-position").value) / 1e3};
    if ($("move-vmax").value !== "") args.vmax = Number($("move-vmax").value);
    send("move", args);
  });
  $("trajectory").addEventListener("submit", (ev) => {
    ev.preventDefault();
    send("trajectory", {spec: $("trajectory-spec").value});
  });
  $("gains").addEventListener("submit", (ev) => {
    ev.preventDefault();
    send("gains", {kind: $("gains-kind").value, values: parseGains($("gains-values").value)});
  });
  $("auth").addEventListener("submit", (ev) => {
    ev.preventDefault();
    authenticate($("token").value.trim());
    $("token").value = "";
  });
  $("pause").addEventListener("click", () => {
    view.paused = !view.paused;
    $("pause").textContent = view.paused ? "resume" : "pause";
  });
}

// --- the stream ---------------------------------------------------------------------------

function connect() {
  const es = new EventSource("/api/stream");
  es.addEventListener("hello", (ev) => { view.history = JSON.parse(ev.data).history; });
  es.addEventListener("reset", (ev) => { view.epoch = JSON.parse(ev.data).epoch; resetData(); });
  es.addEventListener("data", (ev) => {
    const d = JSON.parse(ev.data);
    if (d.epoch === view.epoch) append(d.cols);
  });
  es.addEventListener("status", (ev) => showStatus(JSON.parse(ev.data)));
  es.addEventListener("faults", (ev) => showFaults(JSON.parse(ev.data)));
  es.onerror = () => showStatus({daemon: "view unreachable (retrying)"});
}

function start() {
  resetData();
  makeCharts();
  wireControls();
  let token = sessionStorage.getItem(TOKEN_KEY) || "";
  const m = location.hash.match(/token=([^&]+)/);
  if (m) {
    token = decodeURIComponent(m[1]);
    history.replaceState(null, "", location.pathname); // keep the token out of the address bar
  }
  setCommanding(false, "no token");
  if (token) authenticate(token);
  connect();
  setInterval(redraw, REDRAW_MS);
}

document.addEventListener("DOMContentLoaded", start);
