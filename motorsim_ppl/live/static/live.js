// motorsim live: the page half of the protocol in motorsim_ppl/live/server.py.
// Pointer positions (metres) go to the server 25 times a second; posteriors come back.
"use strict";
const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                "#bcbd22", "#17becf"];
const START_RADIUS = 0.025;   // metres: the model's start prior has sigma_0 = 2 cm
const LEAVE_RADIUS = 0.1;     // leaving this far and coming back to the start starts a new movement

const canvas = document.getElementById("canvas");
const context = canvas.getContext("2d");
const live = window.live = {
  config: null, state: "connecting", frame: 0, pointer: null, path: [], goal: null, intention: null,
  decision: null, decisionAt: null, latencies: [], stepMs: [], errors: [], left: false, replies: 0, sentTotal: 0,
};

function scale() {
  const [x0, x1, y0, y1] = live.config.bounds;
  return Math.min(canvas.width / (x1 - x0), canvas.height / (y1 - y0));
}
live.worldToPx = function (x, y) {
  const [x0, , , y1] = live.config.bounds, s = scale(), r = canvas.getBoundingClientRect();
  return [r.left + (x - x0) * s, r.top + (y1 - y) * s];
};
function pxToWorld(px, py) {
  const [x0, , , y1] = live.config.bounds, s = scale(), r = canvas.getBoundingClientRect();
  return [x0 + (px - r.left) / s, y1 - (py - r.top) / s];
}
function canvasPoint(x, y) {
  const [x0, , , y1] = live.config.bounds, s = scale();
  return [(x - x0) * s, (y1 - y) * s];
}

function bars(container, names, prefix) {
  container.innerHTML = "";
  names.forEach((name, k) => {
    const row = document.createElement("div");
    row.className = "row";
    row.innerHTML = `<span class="name">${name}</span><span class="track"><span class="fill" id="${prefix}-${k}"
      style="background:${COLORS[k % COLORS.length]}"></span><span class="threshold"
      style="left:${100 * live.config.threshold}%"></span></span><span class="value" id="${prefix}-value-${k}">-</span>`;
    container.appendChild(row);
  });
}
function setBars(prefix, values) {
  values.forEach((p, k) => {
    const fill = document.getElementById(`${prefix}-${k}`);
    if (fill) fill.style.width = `${100 * Math.max(0, Math.min(1, p))}%`;
    const text = document.getElementById(`${prefix}-value-${k}`);
    if (text) text.textContent = p.toFixed(2);
  });
}

function draw() {
  if (!live.config) return;
  context.clearRect(0, 0, canvas.width, canvas.height);
  const s = scale();
  const [sx, sy] = canvasPoint(...live.config.start);
  context.fillStyle = live.state === "tracking" ? "#bbb" : "#ddd";
  context.beginPath(); context.arc(sx, sy, START_RADIUS * s, 0, 2 * Math.PI); context.fill();
  live.config.targets.forEach(([x, y], k) => {
    const [px, py] = canvasPoint(x, y);
    const p = live.goal ? live.goal[k] : 1 / live.config.targets.length;
    context.fillStyle = COLORS[k % COLORS.length];
    context.globalAlpha = 0.25 + 0.75 * p;
    context.beginPath(); context.arc(px, py, 0.03 * s, 0, 2 * Math.PI); context.fill();
    context.globalAlpha = 1;
    if (live.decision && live.decision.goal === k) {
      context.lineWidth = 4; context.strokeStyle = "#111";
      context.beginPath(); context.arc(px, py, 0.04 * s, 0, 2 * Math.PI); context.stroke();
    }
    context.fillStyle = "#222"; context.font = "13px sans-serif";
    context.fillText(live.config.labels[k], px + 0.035 * s, py - 0.035 * s);
  });
  context.strokeStyle = "#333"; context.lineWidth = 1.5; context.beginPath();
  live.path.forEach(([x, y], i) => { const [px, py] = canvasPoint(x, y); i ? context.lineTo(px, py) : context.moveTo(px, py); });
  context.stroke();
}

function distanceToStart(point) {
  const [x, y] = live.config.start;
  return Math.hypot(point[0] - x, point[1] - y);
}
function startMovement() {
  live.movement = (live.movement || 0) + 1;
  live.socket.send(JSON.stringify({type: "reset"}));
  Object.assign(live, {state: "tracking", frame: 0, path: [], goal: null, intention: null, decision: null,
                       decisionAt: null, left: false});
  const box = document.getElementById("decision");
  box.textContent = "undecided"; delete box.dataset.goal; delete box.dataset.frame;
  document.getElementById("status").textContent = "tracking: move toward a target";
}

canvas.addEventListener("mousemove", (event) => {
  if (!live.config) return;
  live.pointer = pxToWorld(event.clientX, event.clientY);
  const distance = distanceToStart(live.pointer);
  if (distance > LEAVE_RADIUS) live.left = true;
  if (distance < START_RADIUS && (live.state === "ready" || (live.state === "tracking" && live.left))) startMovement();
});

function sendFrame() {
  if (live.state !== "tracking" || !live.pointer || live.socket.readyState !== WebSocket.OPEN) return;
  live.path.push(live.pointer.slice());
  live.socket.send(JSON.stringify({type: "frame", z: live.pointer, sent: performance.now(), movement: live.movement}));
  live.frame += 1;
  live.sentTotal += 1;
}

function onPosterior(message) {
  live.replies += 1;
  if (message.movement !== live.movement) return;   // a reply still in flight from the previous movement
  live.goal = message.goal; live.intention = message.intention;
  setBars("goal", message.goal);
  if (message.intention) setBars("intention", message.intention);
  if (message.sent !== null) live.latencies.push(performance.now() - message.sent);
  live.stepMs.push(message.step_ms);
  if (message.decision && !live.decision) {
    live.decision = message.decision; live.decisionAt = performance.now();
    const box = document.getElementById("decision");
    box.dataset.goal = message.decision.goal; box.dataset.frame = message.decision.frame;
    box.textContent = `decided: ${message.decision.label} at frame ${message.decision.frame} ` +
                      `(${Math.round(message.decision.ms)} ms)`;
  }
  const latency = live.latencies.length ? live.latencies[live.latencies.length - 1] : NaN;
  document.getElementById("stats").textContent = `frame ${message.frame} · server step ${message.step_ms.toFixed(1)} ms` +
    ` · end-to-end ${latency.toFixed(1)} ms · ${live.config.method}, ${live.config.particles} particles`;
  draw();
}

function connect() {
  const socket = live.socket = new WebSocket(`ws://${location.host}/ws`);
  socket.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "config") {
      live.config = message; live.state = "ready";
      bars(document.getElementById("goal-bars"), message.labels, "goal");
      if (message.intentions) {
        document.getElementById("intention-block").hidden = false;
        bars(document.getElementById("intention-bars"), message.intentions, "intention");
      }
      document.getElementById("status").textContent = "ready: rest the pointer on the start disc";
      document.body.dataset.ready = "1";
      draw();
      setInterval(sendFrame, 1000 / message.fps);
    } else if (message.type === "posterior") {
      onPosterior(message);
    } else if (message.type === "error") {
      live.errors.push(message.message);
      document.getElementById("status").textContent = `error: ${message.message}`;
    }
  };
  socket.onclose = () => { live.state = "closed"; document.getElementById("status").textContent = "disconnected"; };
}
connect();
