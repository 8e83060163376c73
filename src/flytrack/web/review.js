"use strict";
// The review page: views of the current frame with the model drawn, the kinematics
// plots, and correction by clicked landmarks (see flytrack/review.py for the API).
let track = null;
let idx = 0;
let clicks = {};
let counts = {};
const $ = (id) => document.getElementById(id);

function frame() { return track.frames[idx]; }

async function api(path, payload) {
  const opts = payload === undefined ? {} : {
    method: "POST", headers: {"Content-Type": "application/json"},
    body: JSON.stringify(payload)};
  const r = await fetch(path, opts);
  const data = await r.json();
  if (!r.ok) throw new Error(data.error || r.statusText);
  return data;
}

function say(text) { $("message").textContent = text; }

function buildViews() {
  const box = $("views");
  box.innerHTML = "";
  track.cameras.forEach((cam, c) => {
    const div = document.createElement("div");
    div.className = "view";
    div.dataset.camera = c;
    const bar = document.createElement("div");
    const zoom = document.createElement("button");
    zoom.textContent = "zoom";
    zoom.className = "zoom";
    zoom.addEventListener("click", () => div.classList.toggle("zoomed"));
    bar.append(cam.name + " ", zoom);
    const img = document.createElement("img");
    img.id = "view" + c;
    img.alt = cam.name;
    img.draggable = false;
    img.addEventListener("click", (ev) => place(c, ev, img));
    const dots = document.createElement("div");
    dots.className = "dots";
    div.append(bar, img, dots);
    box.append(div);
  });
}

function landmarks() { return track.clicks[$("part").value]; }

function place(c, ev, img) {
  const cam = track.cameras[c];
  const u = ev.offsetX / img.clientWidth * cam.width - 0.5;
  const v = ev.offsetY / img.clientHeight * cam.height - 0.5;
  const n = counts[c] || 0;
  const name = landmarks()[n % landmarks().length];
  (clicks[name] = clicks[name] || {})[c] = [u, v];
  counts[c] = n + 1;
  drawDots();
}

function drawDots() {
  document.querySelectorAll(".view").forEach((div) => {
    const c = +div.dataset.camera;
    const cam = track.cameras[c];
    const img = div.querySelector("img");
    const box = div.querySelector(".dots");
    box.innerHTML = "";
    landmarks().forEach((name, j) => {
      const uv = (clicks[name] || {})[c];
      if (!uv) return;
      const d = document.createElement("span");
      d.className = "dot l" + j;
      d.title = name;
      d.style.left = ((uv[0] + 0.5) / cam.width * img.clientWidth) + "px";
      d.style.top = (img.offsetTop + (uv[1] + 0.5) / cam.height * img.clientHeight) + "px";
      box.append(d);
    });
  });
  const seen = landmarks().map((n) => `${n} in ${Object.keys(clicks[n] || {}).length}`);
  $("prompt").textContent = `click ${landmarks().join(" then ")} in two or more views ` +
    `(${seen.join(", ")} views)`;
}

function clearClicks() { clicks = {}; counts = {}; drawDots(); }

function showImages() {
  const k = frame();
  const ov = $("overlay").checked ? 1 : 0;
  const stamp = Date.now();
  track.cameras.forEach((cam, c) => {
    $("view" + c).src = `/api/view/${c}/${k}.png?overlay=${ov}&t=${stamp}`;
  });
}

function setFrame(k, keep) {
  let i = track.frames.indexOf(k);
  if (i < 0) i = Math.max(0, Math.min(track.frames.length - 1, k - track.frames[0]));
  if (i !== idx && !keep) clearClicks();
  idx = i;
  const f = frame();
  $("slider").value = idx;
  $("frame").textContent = f;
  $("time").textContent = (1000 * f / track.fps).toFixed(2) + " ms";
  const q = track.quality[idx];
  $("status").textContent = track.status[idx] +
    (q && !["ok", "predicted", "lost", track.status[idx]].includes(q) ? ": " + q : "");
  const r = track.residual[idx];
  $("residual").textContent = r === null ? "-" : r.toFixed(2);
  $("kfmark").textContent = track.pending.includes(f) ? "correction not saved" :
    track.keyframes.includes(f) ? "keyframe" : "";
  showImages();
  const plots = $("plots");
  if (plots.layout) {
    const n = plots.layout.shapes.length - 1;
    Plotly.relayout(plots, {[`shapes[${n}].x0`]: f, [`shapes[${n}].x1`]: f});
  }
}

function flaggedShapes() {
  const shapes = [];
  let start = null;
  track.frames.forEach((f, i) => {
    const bad = track.status[i] !== "ok";
    if (bad && start === null) start = f;
    if ((!bad || i === track.frames.length - 1) && start !== null) {
      shapes.push({type: "rect", xref: "x", yref: "paper", x0: start - 0.5,
        x1: (bad ? f : f - 1) + 0.5, y0: 0, y1: 1, fillcolor: "rgba(255,120,0,0.18)",
        line: {width: 0}, layer: "below"});
      start = null;
    }
  });
  return shapes;
}

function buildPlots() {
  const kin = track.kinematics;
  const rows = [
    ["body (deg)", [["body_roll_deg", "roll"], ["body_pitch_deg", "pitch"],
      ["body_yaw_deg", "yaw"]]],
    ["stroke (deg)", [["left_stroke_deg", "left"], ["right_stroke_deg", "right"]]],
    ["deviation (deg)", [["left_deviation_deg", "left"], ["right_deviation_deg", "right"]]],
    ["angle of attack (deg)", [["left_aoa_deg", "left"], ["right_aoa_deg", "right"]]],
  ];
  const colours = {left: "#3c8cff", right: "#e63232", roll: "#ffd700", pitch: "#7fdc7f",
    yaw: "#c080ff"};
  const traces = [];
  const layout = {paper_bgcolor: "#1e1e1e", plot_bgcolor: "#262626", font: {color: "#ddd"},
    margin: {l: 60, r: 20, t: 10, b: 40}, showlegend: false, hovermode: "x",
    xaxis: {title: {text: "frame"}, anchor: "y4"}};
  rows.forEach(([title, series], r) => {
    const ax = r === 0 ? "y" : "y" + (r + 1);
    const top = 1 - r / rows.length, bottom = 1 - (r + 1) / rows.length + 0.04;
    layout["yaxis" + (r === 0 ? "" : r + 1)] = {title: {text: title}, domain: [bottom, top]};
    series.forEach(([col, name]) => {
      if (!kin[col]) return;
      traces.push({x: track.frames, y: kin[col], name: name, yaxis: ax, xaxis: "x",
        mode: "lines", line: {color: colours[name], width: 1.2}});
    });
  });
  const shapes = flaggedShapes();
  shapes.push({type: "line", xref: "x", yref: "paper", x0: frame(), x1: frame(), y0: 0,
    y1: 1, line: {color: "#fff", width: 1}});
  layout.shapes = shapes;
  const plots = $("plots");
  Plotly.newPlot(plots, traces, layout, {displaylogo: false, responsive: true});
  plots.on("plotly_click", (ev) => { if (ev.points.length) setFrame(ev.points[0].x); });
}

async function load() {
  track = await api("/api/track");
  $("where").textContent = `${track.out} (recording ${track.recording})`;
  $("slider").max = track.frames.length - 1;
  const part = $("part");
  if (!part.options.length) {
    track.parts.forEach((p) => part.add(new Option(p.replace("_", " "), p)));
  }
  buildViews();
  buildPlots();
  setFrame(track.frames[Math.min(idx, track.frames.length - 1)], true);
  drawDots();
}

async function apply() {
  try {
    const r = await api("/api/correct", {frame: frame(), part: $("part").value, clicks});
    if (!track.pending.includes(r.frame)) track.pending.push(r.frame);
    say(`${r.parts.join(", ")} set at frame ${r.frame} (not saved)`);
    clearClicks();
    setFrame(frame(), true);
  } catch (e) { say(e.message); }
}

async function save() {
  try {
    const r = await api("/api/keyframe", {frame: frame()});
    track.keyframes = r.keyframes;
    track.pending = track.pending.filter((f) => f !== frame());
    say(`keyframe saved to ${r.path}`);
    setFrame(frame(), true);
  } catch (e) { say(e.message); }
}

async function discard() {
  await api("/api/discard", {frame: frame()});
  track.pending = track.pending.filter((f) => f !== frame());
  clearClicks();
  setFrame(frame(), true);
  say("correction discarded");
}

async function retrack() {
  try {
    const r = await api("/api/retrack", {});
    say(`re-tracking into ${r.output} ...`);
    const bar = $("progress");
    bar.hidden = false;
    const poll = async () => {
      const p = await api("/api/progress");
      bar.max = Math.max(p.total, 1);
      bar.value = p.done;
      if (p.running) { setTimeout(poll, 300); return; }
      bar.hidden = true;
      if (p.error) { say("re-track failed: " + p.error); return; }
      await load();
      say(`re-tracked: showing ${p.output}`);
    };
    setTimeout(poll, 300);
  } catch (e) { say(e.message); }
}

function key(ev) {
  if (ev.target.tagName === "SELECT" || !track) return;
  const steps = {ArrowLeft: -1, ArrowRight: 1, PageUp: -10, PageDown: 10};
  let i = null;
  if (ev.key in steps) i = idx + steps[ev.key];
  else if (ev.key === "Home") i = 0;
  else if (ev.key === "End") i = track.frames.length - 1;
  if (i === null) return;
  ev.preventDefault();
  setFrame(track.frames[Math.max(0, Math.min(track.frames.length - 1, i))]);
}

$("slider").addEventListener("input", (ev) => setFrame(track.frames[+ev.target.value]));
$("prev").addEventListener("click", () => setFrame(track.frames[Math.max(0, idx - 1)]));
$("next").addEventListener("click",
  () => setFrame(track.frames[Math.min(track.frames.length - 1, idx + 1)]));
$("overlay").addEventListener("change", showImages);
$("part").addEventListener("change", clearClicks);
$("apply").addEventListener("click", apply);
$("save").addEventListener("click", save);
$("discard").addEventListener("click", discard);
$("retrack").addEventListener("click", retrack);
document.addEventListener("keydown", key);
window.review = {frame: () => frame(), setFrame, track: () => track, ready: load()};
