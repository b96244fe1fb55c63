// rtloop dashboard: plots of the stream, the status, the live settings as a form (see server.py).
"use strict";
const WINDOW = 1000;            // samples shown: 5 s of the 200 Hz stream
const token = new URLSearchParams(location.search).get("token");
const q = token ? "?token=" + encodeURIComponent(token) : "";
const buf = { t_s: [], ref_um: [], xm_um: [], x_um: [], e_um: [], u_v: [] };
let reqId = 0;
let fieldsBuilt = false;

function mkPlot(el, series, height) {
  return new uPlot({
    width: el.clientWidth || 480, height: height || 200, legend: { show: true },
    scales: { x: { time: false } }, axes: [{ label: "t (s)" }, {}],
    series: [{ label: "t" }].concat(series),
  }, [[]].concat(series.map(() => [])), el);
}
const plots = {
  x: mkPlot(document.getElementById("plot_x"), [
    { label: "x_d", stroke: "#888", width: 1 }, { label: "x_m", stroke: "#2f6fb0", width: 1, dash: [4, 3] },
    { label: "x", stroke: "#c0392b", width: 1.5 }]),
  e: mkPlot(document.getElementById("plot_e"), [{ label: "e", stroke: "#8e44ad", width: 1 }]),
  u: mkPlot(document.getElementById("plot_u"), [{ label: "u", stroke: "#2e8b57", width: 1 }]),
};
const hEl = document.getElementById("plot_h");
const hist = new uPlot({
  width: hEl.clientWidth || 480, height: 200, scales: { x: { time: false }, y: { distr: 3 } },
  axes: [{ label: "latency (µs)" }, { label: "ticks" }],
  series: [{ label: "µs" }, { label: "ticks", stroke: "#2f6fb0", fill: "#2f6fb055", paths: uPlot.paths.bars({ size: [0.9, 40] }) }],
}, [[], []], hEl);

function redraw() {
  const t = buf.t_s;
  plots.x.setData([t, buf.ref_um, buf.xm_um, buf.x_um]);
  plots.e.setData([t, buf.e_um]);
  plots.u.setData([t, buf.u_v]);
}
let dirty = false;
setInterval(() => { if (dirty) { redraw(); dirty = false; } }, 100);

function fmt(v, d) { return v === null || v === undefined ? "-" : (typeof v === "number" ? v.toFixed(d === undefined ? 1 : d) : String(v)); }
function setText(id, v) { document.getElementById(id).textContent = v; }

function showStatus(s) {
  const st = document.getElementById("state");
  st.textContent = s.state || "?";
  st.className = "badge " + (s.state || "");
  setText("rig", s.name || s.rig || "");
  setText("t_s", fmt(s.t_s, 2));
  setText("ticks", String(s.ticks || 0));
  setText("controller", s.controller || "-");
  const lat = s.latency_us || {};
  setText("lat_p50", fmt(lat.p50)); setText("lat_p99", fmt(lat.p99)); setText("lat_max", fmt(lat.max));
  setText("overruns", String(s.overruns || 0));
  setText("faults", (s.faults && s.faults.length) ? s.faults.join(", ") : "none");
  if (s.latency_histogram) {
    const h = s.latency_histogram;
    hist.setData([h.lo_us.map((lo, i) => lo + h.width_us[i] / 2), h.count]);
  }
  if (s.settings && !fieldsBuilt) buildFields(s.settings, s.live_keys || {}, s.controllers || []);
  if (s.settings) updateFields(s.settings);
  if (s.recent_events) showEvents(s.recent_events);
}

function buildFields(settings, rules, controllers) {
  const box = document.getElementById("fields");
  for (const [key, value] of Object.entries(settings)) {
    const div = document.createElement("div");
    div.className = "field";
    const label = document.createElement("label");
    label.textContent = key;
    let input;
    if (key === "reference.kind" || key === "controller.kind" || key === "controller.lead") {
      input = document.createElement("select");
      const opts = key === "reference.kind" ? ["constant", "sine", "triangle"] :
        key === "controller.kind" ? controllers : ["true", "false"];
      for (const o of opts) { const op = document.createElement("option"); op.value = op.textContent = o; input.appendChild(op); }
    } else {
      input = document.createElement("input");
      input.type = "number"; input.step = "any";
    }
    input.id = "f_" + key.replace(".", "__");
    input.dataset.key = key;
    // an edit in progress is not overwritten by the live values: typed ("input"), or emptied or picked
    // without typing ("change": a cleared field lost its focus before the new value was typed)
    for (const ev of ["input", "change"]) input.addEventListener(ev, () => div.classList.add("changed"));
    label.htmlFor = input.id;
    const rule = document.createElement("div");
    rule.className = "rule"; rule.textContent = rules[key] || ""; label.title = rules[key] || "";
    div.append(label, input, rule);
    box.appendChild(div);
  }
  fieldsBuilt = true;
}

function updateFields(settings) {
  for (const [key, value] of Object.entries(settings)) {
    const input = document.getElementById("f_" + key.replace(".", "__"));
    if (!input || input.parentElement.classList.contains("changed") || document.activeElement === input) continue;
    input.value = String(value);
  }
}

function showEvents(events) {
  const ol = document.getElementById("events");
  ol.innerHTML = "";
  for (const e of events.slice().reverse()) {
    const li = document.createElement("li");
    li.className = e.accepted ? "accepted" : "refused";
    const what = e.key === "mark" ? "mark “" + e.new + "”" : e.key + " = " + JSON.stringify(e.new);
    li.textContent = "t " + fmt(e.t_s, 3) + " s: " + what + (e.accepted ? "" : " — refused: " + e.why);
    ol.appendChild(li);
  }
}

function showResult(r) {
  const el = document.getElementById("result");
  el.className = "result " + (r.ok ? "ok" : "bad");
  el.textContent = r.ok ? (r.what + ": done" + (r.applied ? " at tick " + r.applied.tick : "")) : (r.what + " refused: " + r.error);
  if (r.ok && r.what === "set") document.querySelectorAll(".field.changed").forEach((d) => d.classList.remove("changed"));
}

let ws;
function send(msg) { msg.id = ++reqId; if (ws && ws.readyState === 1) ws.send(JSON.stringify(msg)); }
function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  ws = new WebSocket(proto + "//" + location.host + "/ws" + q);
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "samples") {
      for (const k of Object.keys(buf)) {
        const col = m.cols[k] || [];
        for (const v of col) buf[k].push(v);
        if (buf[k].length > WINDOW) buf[k].splice(0, buf[k].length - WINDOW);
      }
      setText("lost", String(m.lost || 0));
      dirty = true;
    } else if (m.type === "status") {
      showStatus(m.status);
    } else if (m.type === "result") {
      showResult(m);
    }
  };
  ws.onclose = () => { document.getElementById("state").textContent = "disconnected"; setTimeout(connect, 1000); };
}
connect();

document.querySelectorAll("button[data-cmd]").forEach((b) => b.addEventListener("click", () => send({ type: "cmd", cmd: b.dataset.cmd })));
document.getElementById("settings").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const changes = {};
  document.querySelectorAll(".field.changed").forEach((d) => {
    const input = d.querySelector("input, select");
    const key = input.dataset.key;
    let v = input.value;
    if (key === "controller.lead") v = v === "true";
    else if (input.type === "number") v = Number(v);
    changes[key] = v;
  });
  if (Object.keys(changes).length) send({ type: "set", changes });
});
document.getElementById("mark_form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const t = document.getElementById("mark_text");
  if (t.value) send({ type: "mark", text: t.value });
  t.value = "";
});
