// The page `speech-hand view` serves. It connects to the Foxglove WebSocket server of the
// host that served it (foxglove.sdk.v1, the subprotocol foxglove-sdk accepts), decodes
// the CDR messages with their advertised ros2msg schemas, and draws the hand, the words,
// the health and the plot; parameters and the test gesture go back over the same socket.
import { FoxgloveClient } from "@foxglove/ws-protocol";
import { parse } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";
import uPlot from "uplot";
import "uplot/dist/uPlot.min.css";
import "./style.css";

const FINGERS = ["thumb", "index", "middle", "ring", "pinky"];
const COLORS = ["#c0504d", "#4f81bd", "#9bbb59", "#8064a2", "#f79646"];
const PLOT_WINDOW_S = 30;
const TOPICS = ["/hand/joint_states", "/hand/trajectory", "/traj_cnn/utterance", "/diagnostics"];
const SUBSCRIBE_RETRIES = 10;
const DECISIONS = {
  command: "moved the hand",
  uncertain_relaxed: "not sure: relaxed the hand",
  uncertain_ignored: "not sure: ignored",
  speaker_rejected_relaxed: "not the user's voice: relaxed",
  speaker_rejected_ignored: "not the user's voice: ignored",
  stale_dropped: "too late: dropped",
};
const GESTURES = {
  open: [0, 0, 0, 0, 0],
  fist: [1, 1, 1, 1, 1],
  point: [1, 0, 1, 1, 1],
  pinch: [0.6, 0.6, 0, 0, 0],
};

const $ = (id) => document.getElementById(id);
const el = (tag, attrs = {}, ...children) => {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === null || v === undefined) continue;
    if (k === "class") node.className = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c);
  return node;
};
const fmt = (v, digits = 2) => (Number.isFinite(v) ? v.toFixed(digits) : "—");

// --- the hand (2D SVG: a palm and five three-segment fingers) ------------------------
const SVG = "http://www.w3.org/2000/svg";
const svgEl = (tag, attrs) => {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  return node;
};
const FINGER_GEOMETRY = {
  // base x, base y, segment lengths, base angle (deg, 0 = up)
  thumb: { x: 80, y: 250, seg: [38, 30, 24], angle: -55 },
  index: { x: 110, y: 160, seg: [48, 30, 24], angle: -6 },
  middle: { x: 150, y: 150, seg: [54, 34, 26], angle: 0 },
  ring: { x: 190, y: 158, seg: [50, 32, 24], angle: 5 },
  pinky: { x: 226, y: 175, seg: [38, 26, 20], angle: 12 },
};
const fingerJoints = {};

function drawHand() {
  // The palm seen from the front: a finger closing folds toward the viewer, so each
  // segment is drawn foreshortened (length x cos of its total bend) and, once bent past
  // 90 degrees, folded back down over the palm, darker (its back is now seen).
  const svg = $("hand");
  svg.append(svgEl("rect", { x: 92, y: 150, width: 150, height: 150, rx: 34, class: "palm" }));
  for (const name of FINGERS) {
    const g = FINGER_GEOMETRY[name];
    const root = svgEl("g", { class: "finger", "data-finger": name, "data-position": "0",
      transform: `translate(${g.x} ${g.y}) rotate(${g.angle})` });
    const segments = g.seg.map((len, i) => {
      const rect = svgEl("rect", { class: "segment", rx: (name === "thumb" ? 13 : 12) - 1.5 * i });
      root.append(rect);
      return rect;
    });
    svg.append(root);
    fingerJoints[name] = { root, segments, geometry: g };
  }
}

function setFinger(name, position) {
  const f = fingerJoints[name];
  if (!f) return;
  const p = Math.min(1, Math.max(0, position));
  // 0 = straight; 1 = closed: about 80, 95 and 60 degrees at the three joints
  const bends = name === "thumb" ? [45, 40, 30] : [80, 95, 60];
  let y = 0;
  let total = 0;
  f.geometry.seg.forEach((len, i) => {
    total += p * bends[i];
    const width = (name === "thumb" ? 26 : 24) - 3 * i;
    const along = len * Math.cos((total * Math.PI) / 180); // < 0: folded down
    const top = along >= 0 ? y - along : y;
    const height = Math.max(Math.abs(along), width * 0.6);
    const rect = f.segments[i];
    rect.setAttribute("x", -width / 2);
    rect.setAttribute("width", width);
    rect.setAttribute("y", along >= 0 ? top - (height - along) / 2 : top);
    rect.setAttribute("height", height);
    rect.classList.toggle("folded", total > 90);
    y -= along;
  });
  f.root.setAttribute("data-position", p.toFixed(3));
}

function showPositions(names, positions) {
  const box = $("positions");
  box.replaceChildren(...FINGERS.map((f, i) => {
    const k = names.indexOf(f);
    const v = k >= 0 ? positions[k] : NaN;
    return el("span", { class: "pos", style: `border-color:${COLORS[i]}` }, `${f} ${fmt(v)}`);
  }));
}

// --- the plot -------------------------------------------------------------------------
const series = { t: [], traj: FINGERS.map(() => []), pos: FINGERS.map(() => []) };
let lastTrajectory = FINGERS.map(() => null);
let plot = null;

function makePlot() {
  const width = Math.max(320, $("plot").clientWidth - 10);
  const opts = {
    width, height: 260,
    scales: { x: { time: false }, y: { range: [-0.05, 1.05] } },
    axes: [{ label: "s ago", incrs: [1, 2, 5, 10], values: (u, ticks) => ticks.map((t) => fmt(-t, 0)) }, { label: "0 open .. 1 closed" }],
    legend: { show: true, live: false },
    series: [
      { label: "s" },
      ...FINGERS.map((f, i) => ({ label: `${f} target`, stroke: COLORS[i], dash: [8, 6], width: 2, points: { show: false } })),
      ...FINGERS.map((f, i) => ({ label: f, stroke: COLORS[i], width: 2.5, points: { show: false } })),
    ],
  };
  plot = new uPlot(opts, [[], ...FINGERS.map(() => []), ...FINGERS.map(() => [])], $("plot"));
  window.addEventListener("resize", () => plot.setSize({ width: Math.max(320, $("plot").clientWidth - 10), height: 260 }));
}

let lastPlotSample = 0;
function addSample(names, positions) {
  const now = performance.now() / 1000;
  if (now - lastPlotSample < 0.05) return; // 20 Hz is plenty for the eye
  lastPlotSample = now;
  series.t.push(now);
  FINGERS.forEach((f, i) => {
    const k = names.indexOf(f);
    series.pos[i].push(k >= 0 ? positions[k] : null);
    series.traj[i].push(lastTrajectory[i]);
  });
  while (series.t.length && now - series.t[0] > PLOT_WINDOW_S) {
    series.t.shift();
    series.pos.forEach((s) => s.shift());
    series.traj.forEach((s) => s.shift());
  }
}

function redrawPlot() {
  if (!plot) return;
  const now = performance.now() / 1000;
  plot.setData([series.t.map((t) => t - now), ...series.traj, ...series.pos]);
}

// --- words ----------------------------------------------------------------------------
function stampSeconds(stamp) {
  return stamp ? stamp.sec + stamp.nanosec / 1e9 : NaN;
}

function showUtterance(msg) {
  const list = $("utterances");
  list.querySelector(".empty")?.remove();
  const ok = msg.decision === "command";
  const when = new Date(stampSeconds(msg.header?.stamp) * 1000);
  const speaker = Number.isFinite(msg.speaker_score_normalised)
    ? `speaker score ${fmt(msg.speaker_score_normalised, 1)}` : "speaker gate off";
  const item = el("li", { class: `utterance ${ok ? "ok" : "warn"}`, "data-decision": msg.decision, "data-word": msg.nearest_word },
    el("div", { class: "word" }, msg.nearest_word || "?"),
    el("div", { class: "decision" }, DECISIONS[msg.decision] || msg.decision),
    el("div", { class: "details" },
      `nearest word ${msg.nearest_word || "?"} · distance ${fmt(msg.nearest_distance)} · ${speaker} · ${fmt(msg.latency_ms, 0)} ms · ${Number.isNaN(when.getTime()) ? "" : when.toLocaleTimeString()}`));
  list.prepend(item);
  while (list.children.length > 8) list.lastElementChild.remove();
}

// --- health ---------------------------------------------------------------------------
const health = {};
const LEVEL = ["ok", "warn", "error", "stale"];

function showDiagnostics(msg) {
  for (const s of msg.status) {
    const level = typeof s.level === "number" ? s.level : s.level.charCodeAt?.(0) ?? 0;
    const values = Object.fromEntries(s.values.map((kv) => [kv.key, kv.value]));
    health[s.name] = { level, message: s.message, values, seen: Date.now() };
  }
  renderHealth();
}

function healthLines() {
  const lines = [];
  const find = (prefix) => Object.entries(health).find(([name]) => name.startsWith(prefix))?.[1];
  const driver = find("hand_driver");
  if (driver) {
    const safe = driver.values.safe_state === "True";
    lines.push({ level: safe ? 2 : driver.level, key: "safe", text: safe ? `Hand in its safe state: ${driver.message.replace(/^safe state: /, "")}` : `Hand: ${driver.message}` });
  }
  const cnn = find("traj_cnn");
  if (cnn) {
    const gate = cnn.values.speaker_gate;
    lines.push({ level: cnn.level, key: "speaker", text: gate === "on" ? "Speaker gate on: only the user's voice moves the hand" : "Speaker gate off: any voice moves the hand" });
  }
  const audio = find("audio_capture");
  if (audio) {
    const dropped = ["dropped_chunks", "dropped_blocks", "input_overflows"].reduce((n, k) => n + (Number(audio.values[k]) || 0), 0);
    lines.push({ level: audio.level, key: "audio", text: dropped ? `Audio: ${dropped} pieces of sound lost since start` : `Audio: ${audio.message}, nothing lost` });
  }
  const sim = find("hand_sim");
  if (sim) lines.push({ level: sim.level, key: "sim", text: `Simulated hand: ${sim.message || "running"}` });
  for (const [name, s] of Object.entries(health)) {
    if (!/^(hand_driver|traj_cnn|audio_capture|hand_sim)/.test(name)) lines.push({ level: s.level, key: name, text: `${name}: ${s.message}` });
  }
  return lines;
}

function renderHealth() {
  const lines = healthLines();
  const now = Date.now();
  $("health").replaceChildren(...lines.map((l) => {
    const stale = Object.values(health).every((h) => now - h.seen > 5000);
    return el("li", { class: `health ${LEVEL[stale ? 3 : l.level] || "warn"}`, "data-health": l.key }, l.text);
  }));
}

// --- parameters -----------------------------------------------------------------------
const params = new Map();
let client = null;
let config = { tokenRequired: false, readOnly: false };
const token = new URLSearchParams(location.search).get("token");
let paramRequest = 0;

const num = (x) => (typeof x === "number" ? String(+x.toPrecision(6)) : String(x));
const shown = (v) => (Array.isArray(v) ? v.map(num).join(", ") : v === null || v === undefined ? "" : num(v));

function parseInput(text, current, type) {
  if (Array.isArray(current) || type === "float64_array") return text.split(/[,\s]+/).filter(Boolean).map(Number);
  if (typeof current === "number" || type === "float64") return Number(text);
  if (typeof current === "boolean") return text.trim() === "true";
  return text;
}

function renderParams() {
  // rows are made once per name; later values only update them (a value being typed stays)
  const box = $("params");
  const names = [...params.keys()].filter((n) => n.startsWith("/")).sort();
  if (!names.length) return;
  if (!box.querySelector(".param")) box.replaceChildren();
  for (const name of names) {
    const node = name.split(".")[0];
    let group = box.querySelector(`[data-node="${CSS.escape(node)}"]`);
    if (!group) {
      group = el("div", { class: "param-group", "data-node": node }, el("h3", {}, node));
      box.append(group);
    }
    let row = rowOf(name);
    if (!row) {
      const input = el("input", { type: "text", class: "value", spellcheck: "false", placeholder: "default" });
      const button = el("button", { onclick: () => setParam(name, input.value) }, "Set");
      button.disabled = config.readOnly;
      row = el("div", { class: "param", "data-param": name },
        el("label", {}, name.slice(node.length + 1)), input, button, el("span", { class: "message" }));
      input.addEventListener("input", () => { row.dataset.editing = "1"; });
      input.addEventListener("keydown", (e) => { if (e.key === "Enter") setParam(name, input.value); });
      const rows = [...group.querySelectorAll(".param")];
      const after = rows.find((r) => r.dataset.param > name);
      if (after) group.insertBefore(row, after); else group.append(row);
    }
    const input = row.querySelector("input");
    const value = shown(params.get(name).value);
    if (document.activeElement !== input && !row.dataset.editing) input.value = value;
    row.dataset.value = value;
  }
}

function rowOf(name) {
  return $("params").querySelector(`[data-param="${CSS.escape(name)}"]`);
}

function setParam(name, text) {
  const p = params.get(name);
  const value = parseInput(text, p?.value, p?.type);
  const row = rowOf(name);
  if ((typeof value === "number" && !Number.isFinite(value)) || (Array.isArray(value) && !value.every(Number.isFinite))) {
    row?.querySelector(".message").replaceChildren("type a number (arrays: numbers separated by commas)");
    return;
  }
  row?.querySelector(".message").replaceChildren("setting…");
  if (row) { row.querySelector(".message").className = "message"; delete row.dataset.editing; }
  const out = { name, value };
  if (p?.type === "float64" || p?.type === "float64_array") out.type = p.type;
  pendingSet.set(name, Date.now());
  client.setParameters([out], `set-${++paramRequest}`);
}

const pendingSet = new Map();

function onParameterValues(event) {
  for (const p of event.parameters) {
    params.set(p.name, p);
  }
  renderParams();
  for (const p of event.parameters) {
    const row = rowOf(p.name);
    if (row && pendingSet.has(p.name)) {
      // the refusal, if any, arrives as a status before the values; keep it shown
      const msg = row.querySelector(".message");
      if (!msg.classList.contains("error")) msg.replaceChildren(`set to ${shown(p.value)}`);
      row.querySelector("input").value = shown(p.value);
      pendingSet.delete(p.name);
    }
  }
}

function onStatus(event) {
  const id = event.id || "";
  if (id.startsWith("param:")) {
    const row = rowOf(id.slice(6));
    if (row) {
      const msg = row.querySelector(".message");
      msg.className = "message error";
      msg.replaceChildren(event.message.replace(/^setting \S+ refused: /, "refused: "));
    }
  } else if (id === "publish") {
    $("gesture-message").className = "message error";
    $("gesture-message").replaceChildren(event.message);
  } else {
    $("params-note").className = "note error";
    $("params-note").replaceChildren(event.message);
  }
}

function onRemoveStatus(event) {
  for (const id of event.statusIds) {
    if (id.startsWith("param:")) {
      const msg = rowOf(id.slice(6))?.querySelector(".message");
      if (msg) msg.className = "message";
    }
  }
}

// --- test gesture ---------------------------------------------------------------------
let gestureChannel = null;

function buildGesture() {
  const inputs = FINGERS.map((f) => el("input", { type: "text", value: "0", class: "finger-value", "data-finger": f, "aria-label": f, inputmode: "decimal" }));
  const send = (values) => {
    if (!gestureChannel) gestureChannel = client.advertise({ topic: "/hand/trajectory", encoding: "json", schemaName: "std_msgs/msg/Float32MultiArray" });
    client.sendMessage(gestureChannel, new TextEncoder().encode(JSON.stringify({ data: values })));
    $("gesture-message").className = "message";
    $("gesture-message").replaceChildren(`sent ${values.join(", ")}`);
  };
  $("gesture").replaceChildren(
    ...FINGERS.map((f, i) => el("label", {}, f, inputs[i])),
    el("button", { id: "send-gesture", onclick: () => send(inputs.map((x) => Number(x.value))), disabled: config.readOnly ? "" : null }, "Send"),
    ...Object.entries(GESTURES).map(([name, v]) => el("button", { class: "preset", onclick: () => { v.forEach((x, i) => { inputs[i].value = x; }); send(v); }, disabled: config.readOnly ? "" : null }, name)));
  if (config.readOnly) for (const b of $("gesture").querySelectorAll("button")) b.disabled = true;
}

// --- connection -----------------------------------------------------------------------
function connect() {
  const url = `ws://${location.hostname.includes(":") ? `[${location.hostname}]` : location.hostname}:${config.wsPort}`;
  // foxglove-sdk 0.30 accepts only foxglove.sdk.v1 (the same protocol as foxglove.websocket.v1)
  client = new FoxgloveClient({ ws: new WebSocket(url, ["foxglove.sdk.v1"]) });
  const readers = new Map();
  const subs = new Map();
  client.on("open", () => {
    $("connection").className = "badge ok";
    $("connection").replaceChildren(`live: ${location.hostname}`);
    if (config.tokenRequired && token) client.setParameters([{ name: "view.token", value: token }], "token");
    client.getParameters([], "all");
    buildGesture();
  });
  client.on("close", () => {
    $("connection").className = "badge error";
    $("connection").replaceChildren("disconnected: retrying…");
    gestureChannel = null;
    setTimeout(connect, 2000);
  });
  client.on("error", () => {});
  const retries = new Map();
  const subscribe = (channelId) => {
    for (const [sub, ch] of subs) if (ch === channelId) { subs.delete(sub); client.unsubscribe(sub); }
    subs.set(client.subscribe(channelId), channelId);
  };
  client.on("advertise", (channels) => {
    for (const c of channels) {
      if (!TOPICS.includes(c.topic) || c.encoding !== "cdr") continue;
      readers.set(c.id, { topic: c.topic, reader: new MessageReader(parse(c.schema, { ros2: true })) });
      subscribe(c.id);
    }
  });
  client.on("unadvertise", (ids) => { for (const id of ids) readers.delete(id); });
  // foxglove-sdk sends an advertisement before it records the channel, so a quick
  // subscribe can be refused as an unknown channel: ask again for a channel it advertised
  const retrySubscription = (event) => {
    const m = /^Unknown channel ID: (\d+)$/.exec(event.message || "");
    const id = m && Number(m[1]);
    if (!m || !readers.has(id)) return false;
    const tries = (retries.get(id) || 0) + 1;
    retries.set(id, tries);
    if (tries <= SUBSCRIBE_RETRIES) setTimeout(() => { if (readers.has(id)) subscribe(id); }, 250 * tries);
    return true;
  };
  client.on("message", ({ subscriptionId, data }) => {
    const r = readers.get(subs.get(subscriptionId));
    if (!r) return;
    const msg = r.reader.readMessage(data);
    if (r.topic === "/hand/joint_states") {
      const names = [...msg.name];
      const positions = [...msg.position];
      document.body.dataset.jointStamp = String(stampSeconds(msg.header.stamp)); // for the lag check
      FINGERS.forEach((f) => { const k = names.indexOf(f); if (k >= 0) setFinger(f, positions[k]); });
      showPositions(names, positions);
      addSample(names, positions);
    } else if (r.topic === "/hand/trajectory") {
      lastTrajectory = FINGERS.map((_, i) => (msg.data.length > i ? msg.data[i] : null));
    } else if (r.topic === "/traj_cnn/utterance") {
      showUtterance(msg);
    } else if (r.topic === "/diagnostics") {
      showDiagnostics(msg);
    }
  });
  client.on("parameterValues", onParameterValues);
  client.on("status", (event) => { if (!retrySubscription(event)) onStatus(event); });
  client.on("removeStatus", onRemoveStatus);
}

async function main() {
  drawHand();
  FINGERS.forEach((f) => setFinger(f, 0));
  makePlot();
  config = await (await fetch("config.json", { cache: "no-store" })).json();
  $("params-note").replaceChildren(config.readOnly
    ? "This view is read-only (--read-only): nothing can be changed from here."
    : config.tokenRequired
      ? (token ? "Changes are allowed with the token in this page's address." : "Changes need the token `speech-hand view` printed: open the link it printed.")
      : "A set goes to the node, which checks it: a refused value shows the node's reason.");
  connect();
  setInterval(redrawPlot, 200);
  setInterval(renderHealth, 2000);
  setInterval(() => client?.getParameters([], "all"), 5000);
}

main();
