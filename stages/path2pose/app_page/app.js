// dlpose app: draw paths on the field, synthesize, watch the larvae crawl them.
// Everything the page shows comes from the server (stages/path2pose/app.py); it loads nothing
// from elsewhere. Coordinates are body lengths; the field shows PX canvas pixels per body length.
"use strict";

const PX = 48; // canvas pixels per body length: one grid square (the field is 20 x 12.5)
const MIN_STEP = 0.05; // body lengths between two recorded points of a stroke
const HEAD = 11;

const state = {
  model: null,
  strokes: [], // [{points: [[x, y], ...], times: [s, ...]}], body lengths
  drawing: null,
  result: null, // the server's answer: {id, fps, n_init, warnings, paths: [{points, poses, guide}]}
  frame: 0,
  timer: null,
  clickedAt: null,
  firstFrameMs: null, // drawn path -> first frame shown, of the latest synthesis
};
window.dlpose = state; // for the browser test and the curious

const $ = (id) => document.getElementById(id);
const field = $("field");
const ctx = field.getContext("2d");

function say(text, kind = "") {
  const message = $("message");
  message.textContent = text || "";
  message.className = kind;
}

async function api(path, body) {
  const options = body === undefined ? {} : {
    method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body),
  };
  const response = await fetch(path, options);
  const doc = await response.json();
  return doc;
}

// --- the model --------------------------------------------------------------------------
function showModel(model) {
  state.model = model;
  const speed = model.speed_bl_per_s.median.toFixed(2);
  $("model").textContent = `${model.checkpoint}: ${model.fps.toFixed(2)} frames/s, pieces of ` +
    `${model.n_synth} frames, ${model.init_poses} real initial poses; its larvae crawl about ` +
    `${speed} body lengths/s`;
  $("init").max = model.init_poses - 1;
  $("checkpoint").value = model.checkpoint;
  $("max-paths").textContent = model.limits.paths;
}

async function loadModel() {
  showModel(await api("/api/model"));
}

$("load").addEventListener("click", async () => {
  const doc = await api("/api/checkpoint", {path: $("checkpoint").value});
  if (doc.error) return say(doc.error, "error");
  showModel(doc);
  say(`serving ${doc.checkpoint}`);
});

// --- drawing ------------------------------------------------------------------------------
function at(event) {
  const box = field.getBoundingClientRect();
  const x = (event.clientX - box.left) * (field.width / box.width);
  const y = (event.clientY - box.top) * (field.height / box.height);
  return [x / PX, y / PX];
}

field.addEventListener("pointerdown", (event) => {
  const limit = state.model ? state.model.limits.paths : 8;
  if (state.strokes.length >= limit) {
    return say(`${limit} paths at most: clear them to draw new ones`, "error");
  }
  field.setPointerCapture(event.pointerId);
  state.drawing = {points: [at(event)], times: [0], start: event.timeStamp};
});

field.addEventListener("pointermove", (event) => {
  const stroke = state.drawing;
  if (!stroke) return;
  const point = at(event);
  const last = stroke.points[stroke.points.length - 1];
  if (Math.hypot(point[0] - last[0], point[1] - last[1]) < MIN_STEP) return;
  stroke.points.push(point);
  stroke.times.push((event.timeStamp - stroke.start) / 1000);
  draw();
});

field.addEventListener("pointerup", () => {
  if (!state.drawing) return;
  const {points, times} = state.drawing;
  state.strokes.push({points, times}); // a one-point path too: the server says what is wrong
  state.drawing = null;
  draw();
});

$("clear").addEventListener("click", () => {
  stop();
  state.strokes = [];
  state.result = null;
  setPlayback();
  say("");
  draw();
});

async function readFile(file) {
  const doc = await api("/api/parse", {text: await file.text(), name: file.name});
  if (doc.error) return say(doc.error, "error");
  state.strokes.push({points: doc.points, times: doc.times});
  say(`${file.name}: ${doc.points.length} points`);
  draw();
}

field.addEventListener("dragover", (event) => event.preventDefault());
field.addEventListener("drop", (event) => {
  event.preventDefault();
  if (event.dataTransfer.files.length) readFile(event.dataTransfer.files[0]);
});
$("file").addEventListener("change", (event) => {
  if (event.target.files.length) readFile(event.target.files[0]);
  event.target.value = "";
});

// --- the initial pose -----------------------------------------------------------------------
function initChoice() {
  const chosen = document.querySelector("input[name=init]:checked").value === "chosen";
  return chosen ? Number($("init").value) : null;
}

async function previewInit() {
  const preview = $("init-preview");
  const pc = preview.getContext("2d");
  pc.clearRect(0, 0, preview.width, preview.height);
  const index = initChoice();
  if (index === null) return;
  const doc = await api(`/api/init/${index}`);
  if (doc.error) return say(doc.error, "error");
  const scale = 22;
  doc.pose.forEach((pose, i) => {
    const shifted = pose.map(([x, y]) => [preview.width / 2 + x * scale, preview.height / 2 + y * scale]);
    outline(pc, shifted, i === doc.pose.length - 1 ? "#2e7d32" : "#c8e6c9", null);
  });
}
document.querySelectorAll("input[name=init]").forEach((input) => input.addEventListener("change", previewInit));
$("init").addEventListener("input", () => {
  document.querySelector("input[name=init][value=chosen]").checked = true;
  previewInit();
});

// --- synthesis ------------------------------------------------------------------------------
$("synthesize").addEventListener("click", synthesize);

async function synthesize() {
  if (!state.strokes.length) return say("draw a path first (drag on the field)", "error");
  stop();
  state.clickedAt = performance.now();
  const button = $("synthesize");
  const progress = $("progress");
  button.disabled = true;
  progress.hidden = false;
  progress.value = 0;
  say("synthesizing…");
  const request = {
    paths: state.strokes.map((s) => ({points: s.points, times: s.times})),
    speed: document.querySelector("input[name=speed]:checked").value,
    init: initChoice(),
    seed: Number($("seed").value),
  };
  try {
    const response = await fetch("/api/synthesize", {
      method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(request),
    });
    if ((response.headers.get("content-type") || "").startsWith("application/json")) {
      const doc = await response.json(); // refused before any work
      return say(doc.error, "error");
    }
    const reader = response.body.getReader();
    const decoder = new TextDecoder();
    let buffered = "";
    for (;;) {
      const {done, value} = await reader.read();
      if (done) break;
      buffered += decoder.decode(value, {stream: true});
      let newline;
      while ((newline = buffered.indexOf("\n")) >= 0) {
        const event = JSON.parse(buffered.slice(0, newline));
        buffered = buffered.slice(newline + 1);
        if (event.progress) {
          progress.max = event.of;
          progress.value = event.progress;
          say(`synthesizing: piece ${event.progress} of ${event.of}`);
        } else if (event.result) {
          show(event.result);
        } else if (event.error) {
          say(event.error, "error");
        }
      }
    }
  } catch (error) {
    say(`the server did not answer: ${error}`, "error");
  } finally {
    button.disabled = false;
    progress.hidden = true;
  }
}

function frames() {
  return state.result ? Math.max(...state.result.paths.map((p) => p.poses.length)) : 0;
}

function show(result) {
  state.result = result;
  state.frame = 0;
  setPlayback();
  draw();
  state.firstFrameMs = performance.now() - state.clickedAt;
  const seconds = (frames() / result.fps).toFixed(1);
  const summary = `${result.paths.length} path(s), ${frames()} frames (${seconds} s at ` +
    `${result.fps.toFixed(2)} frames/s; the first ${result.n_init} are the real initial poses)`;
  if (result.warnings.length) say(`${summary}. ${result.warnings.join(" ")}`, "warning");
  else say(summary);
  const which = $("which");
  which.innerHTML = "";
  result.paths.forEach((_, k) => which.add(new Option(`${k + 1}`, `${k}`)));
  setDownloads();
  play();
}

function setDownloads() {
  const result = state.result;
  for (const [id, name] of [["csv", "poses.csv"], ["npy", "poses.npy"], ["gif", "animation.gif"]]) {
    if (result) $(id).href = `/api/results/${result.id}/${$("which").value}/${name}`;
    else $(id).removeAttribute("href");
  }
}
$("which").addEventListener("change", setDownloads);

// --- playback -------------------------------------------------------------------------------
function setPlayback() {
  const scrub = $("scrub");
  scrub.max = Math.max(frames() - 1, 0);
  scrub.value = state.frame;
  scrub.disabled = $("play").disabled = !state.result;
  setDownloads();
}

function play() {
  if (!state.result) return;
  if (state.frame >= frames() - 1) state.frame = 0;
  $("play").textContent = "pause";
  state.timer = setInterval(() => {
    if (state.frame >= frames() - 1) return stop();
    state.frame += 1;
    $("scrub").value = state.frame;
    draw();
  }, 1000 / state.result.fps);
}

function stop() {
  clearInterval(state.timer);
  state.timer = null;
  $("play").textContent = "play";
}

$("play").addEventListener("click", () => (state.timer ? stop() : play()));
$("scrub").addEventListener("input", (event) => {
  stop();
  state.frame = Number(event.target.value);
  draw();
});

// --- drawing the field ----------------------------------------------------------------------
function outline(c, points, fill, line) {
  c.beginPath();
  points.forEach(([x, y], i) => (i ? c.lineTo(x, y) : c.moveTo(x, y)));
  c.closePath();
  if (fill) { c.fillStyle = fill; c.fill(); }
  if (line) { c.strokeStyle = line; c.lineWidth = 1.5; c.stroke(); }
}

function polyline(points, colour, width, dash = []) {
  if (points.length < 1) return;
  ctx.beginPath();
  points.forEach(([x, y], i) => (i ? ctx.lineTo(x * PX, y * PX) : ctx.moveTo(x * PX, y * PX)));
  ctx.setLineDash(dash);
  ctx.strokeStyle = colour;
  ctx.lineWidth = width;
  ctx.stroke();
  ctx.setLineDash([]);
}

function draw() {
  ctx.clearRect(0, 0, field.width, field.height);
  ctx.strokeStyle = "#eee";
  ctx.lineWidth = 1;
  for (let x = 0; x <= field.width; x += PX) { ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, field.height); ctx.stroke(); }
  for (let y = 0; y <= field.height; y += PX) { ctx.beginPath(); ctx.moveTo(0, y); ctx.lineTo(field.width, y); ctx.stroke(); }
  const drawn = state.drawing ? [...state.strokes, state.drawing] : state.strokes;
  drawn.forEach((stroke) => {
    polyline(stroke.points, "#9e9e9e", 2);
    if (stroke.points.length === 1) {
      const [x, y] = stroke.points[0];
      ctx.fillStyle = "#9e9e9e";
      ctx.fillRect(x * PX - 3, y * PX - 3, 6, 6);
    }
  });
  const result = state.result;
  if (result) {
    result.paths.forEach((path) => {
      const i = Math.min(state.frame, path.poses.length - 1);
      polyline(path.guide, "#1e88e5", 1.5, [6, 4]);
      polyline(path.poses.slice(0, i + 1).map((pose) => pose[HEAD]), "#e53935", 1);
      const pose = path.poses[i].map(([x, y]) => [x * PX, y * PX]);
      outline(ctx, pose, "rgba(76, 175, 80, 0.55)", "#1b5e20");
      ctx.fillStyle = "#c62828";
      ctx.beginPath();
      ctx.arc(pose[HEAD][0], pose[HEAD][1], 3, 0, 2 * Math.PI);
      ctx.fill();
    });
    const t = (state.frame / result.fps).toFixed(1);
    const initial = state.frame < result.n_init ? " (initial poses)" : "";
    $("frame").textContent = `frame ${state.frame + 1} / ${frames()}, ${t} s${initial}`;
  } else {
    $("frame").textContent = "no sequence yet";
  }
}

draw();
loadModel().catch((error) => say(`cannot reach the server: ${error}`, "error"));
