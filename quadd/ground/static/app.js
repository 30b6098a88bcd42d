// quadd ground: draws the map, particles, estimate, truth, the planned and flown paths and the
// height/yaw traces; a click on the map sends a go-to goal (POST /goal).
"use strict";
const view = (window.quaddView = { frames: 0, spread: null, converged: false, mapLoaded: false,
                                   goalsSent: 0, lastGoal: null, goalError: null });
let grid = null, mapImage = null, state = null;

async function loadMap() {
  grid = await (await fetch("map")).json();
  const cells = Uint8Array.from(atob(grid.cells_b64), c => c.charCodeAt(0));
  const img = new ImageData(grid.width, grid.height);
  const shade = [[255, 255, 255], [205, 205, 205], [30, 30, 30]];
  for (let r = 0; r < grid.height; r++) {
    for (let c = 0; c < grid.width; c++) {
      const v = shade[cells[r * grid.width + c]];
      const k = 4 * ((grid.height - 1 - r) * grid.width + c); // row 0 of the grid is the bottom
      img.data[k] = v[0]; img.data[k + 1] = v[1]; img.data[k + 2] = v[2]; img.data[k + 3] = 255;
    }
  }
  mapImage = await createImageBitmap(img);
  view.mapLoaded = true;
}

function toPixel(canvas, x, y) {
  const [ox, oy, yaw] = grid.origin;
  const dx = x - ox, dy = y - oy, c = Math.cos(yaw), s = Math.sin(yaw);
  const u = (c * dx + s * dy) / grid.resolution_m, v = (-s * dx + c * dy) / grid.resolution_m;
  const k = Math.min(canvas.width / grid.width, canvas.height / grid.height);
  return [u * k, canvas.height - v * k, k];
}

function toWorld(canvas, px, py) {
  // the inverse of toPixel: canvas pixel → map frame [m]
  const [ox, oy, yaw] = grid.origin;
  const k = Math.min(canvas.width / grid.width, canvas.height / grid.height);
  const u = px / k * grid.resolution_m, v = (canvas.height - py) / k * grid.resolution_m;
  const c = Math.cos(yaw), s = Math.sin(yaw);
  return [ox + c * u - s * v, oy + s * u + c * v];
}

async function sendGoal(x, y) {
  const r = await fetch("goal", { method: "POST", headers: { "Content-Type": "application/json" },
                                 body: JSON.stringify({ x_m: x, y_m: y, mode: "goto" }) });
  const answer = await r.json();
  view.lastGoal = [x, y];
  if (r.status === 202) { view.goalsSent += 1; view.goalError = null; }
  else view.goalError = answer.error || `HTTP ${r.status}`;
  document.getElementById("goal").textContent = view.goalError
    ? `goal refused: ${view.goalError}` : `goal sent: x ${x.toFixed(2)} m  y ${y.toFixed(2)} m`;
}

function polyline(ctx, canvas, pts, color, width, dash) {
  if (!pts || pts.length < 2) return;
  ctx.strokeStyle = color; ctx.lineWidth = width; ctx.setLineDash(dash || []);
  ctx.beginPath();
  pts.forEach(([x, y], i) => { const [px, py] = toPixel(canvas, x, y); i ? ctx.lineTo(px, py) : ctx.moveTo(px, py); });
  ctx.stroke(); ctx.setLineDash([]);
}

function arrow(ctx, canvas, pose, color) {
  const [px, py, k] = toPixel(canvas, pose.x, pose.y);
  const L = 0.6 / grid.resolution_m * k;
  const a = -(pose.yaw + grid.origin[2]);
  ctx.strokeStyle = color; ctx.fillStyle = color; ctx.lineWidth = 3;
  ctx.beginPath(); ctx.arc(px, py, 5, 0, 2 * Math.PI); ctx.fill();
  ctx.beginPath(); ctx.moveTo(px, py); ctx.lineTo(px + L * Math.cos(a), py + L * Math.sin(a)); ctx.stroke();
}

function ellipse(ctx, canvas, est) {
  const [[a, b], [, d]] = est.cov_xy;
  const tr = a + d, det = a * d - b * b, disc = Math.sqrt(Math.max(0, tr * tr / 4 - det));
  const l1 = tr / 2 + disc, l2 = Math.max(0, tr / 2 - disc);
  const ang = Math.atan2(l1 - a, b || 1e-12);
  const [px, py, k] = toPixel(canvas, est.x, est.y);
  const s = 2 * k / grid.resolution_m;
  ctx.strokeStyle = "#1565c0"; ctx.lineWidth = 1.5;
  ctx.beginPath();
  ctx.ellipse(px, py, Math.max(2, s * Math.sqrt(l1)), Math.max(2, s * Math.sqrt(l2)), -ang, 0, 2 * Math.PI);
  ctx.stroke();
}

function drawMap() {
  const canvas = document.getElementById("map"), ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!mapImage) return;
  const k = Math.min(canvas.width / grid.width, canvas.height / grid.height);
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(mapImage, 0, canvas.height - grid.height * k, grid.width * k, grid.height * k);
  if (!state) return;
  if (state.particles) {
    ctx.fillStyle = "rgba(230, 81, 0, 0.55)";
    for (const [x, y] of state.particles) {
      const [px, py] = toPixel(canvas, x, y);
      ctx.fillRect(px - 1.5, py - 1.5, 3, 3);
    }
  }
  polyline(ctx, canvas, state.path, "#6a1b9a", 2, [8, 5]);
  polyline(ctx, canvas, state.flown, "#1565c0", 2);
  const goal = (state.nav && state.nav.goal) || state.goal;
  if (goal) {
    const [gx, gy] = toPixel(canvas, goal[0], goal[1]);
    ctx.strokeStyle = "#6a1b9a"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(gx, gy, 8, 0, 2 * Math.PI); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(gx - 12, gy); ctx.lineTo(gx + 12, gy); ctx.moveTo(gx, gy - 12); ctx.lineTo(gx, gy + 12); ctx.stroke();
  }
  if (state.truth) arrow(ctx, canvas, state.truth, "#2e7d32");
  if (state.estimate) { ellipse(ctx, canvas, state.estimate); arrow(ctx, canvas, state.estimate, "#1565c0"); }
}

function drawTrace(id, series, colors, lo, hi, band) {
  const canvas = document.getElementById(id), ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, T = 40;
  ctx.clearRect(0, 0, W, H);
  const X = t => W * (1 + t / T), Y = v => H - (v - lo) / (hi - lo) * H;
  if (band) { ctx.fillStyle = "rgba(46,125,50,0.15)"; ctx.fillRect(0, Y(band[1]), W, Y(band[0]) - Y(band[1])); }
  ctx.strokeStyle = "#ddd"; ctx.beginPath(); ctx.moveTo(0, Y(0)); ctx.lineTo(W, Y(0)); ctx.stroke();
  series.forEach((pts, i) => {
    if (!pts || !pts.length) return;
    ctx.strokeStyle = colors[i]; ctx.lineWidth = 1.5; ctx.beginPath();
    pts.forEach(([t, v], j) => (j ? ctx.lineTo(X(t), Y(v)) : ctx.moveTo(X(t), Y(v))));
    ctx.stroke();
  });
}

function render() {
  drawMap();
  if (!state) return;
  drawTrace("height", [state.height], ["#1565c0"], 0, 1.2, [0.5, 0.7]);
  drawTrace("yaw", [state.yaw, state.truth_yaw], ["#1565c0", "#2e7d32"], -60, 60, null);
  const e = state.estimate;
  document.getElementById("estimate").textContent = e
    ? `x ${e.x.toFixed(2)} m  y ${e.y.toFixed(2)} m  yaw ${(e.yaw * 180 / Math.PI).toFixed(1)}°  σ ${e.sigma_xy_m.toFixed(2)} m  ${e.n} particles`
    : "no estimate yet";
  const st = document.getElementById("status");
  st.textContent = e && e.converged ? "localized" : "localizing…";
  st.className = e && e.converged ? "ok" : "";
  const n = state.nav, pos = state.position;
  view.nav = n ? n.state : null;
  view.remaining = n ? n.remaining_m : null;
  view.positionMode = pos ? pos.mode : null;
  document.getElementById("nav").textContent = n
    ? (n.state === "following" ? `going to (${n.goal[0].toFixed(2)}, ${n.goal[1].toFixed(2)}): ${n.remaining_m.toFixed(2)} m left at ≤ ${n.speed_mps.toFixed(2)} m/s`
      : n.state === "reached" ? `goal (${n.goal[0].toFixed(2)}, ${n.goal[1].toFixed(2)}) reached — holding`
      : `goal unreachable (${n.reason}) — holding`)
    : (pos ? `position ${pos.mode}${pos.engaged ? " (engaged)" : ""}` : "");
  if (e && state.truth) {
    const err = Math.hypot(e.x - state.truth.x, e.y - state.truth.y);
    document.getElementById("error").textContent = `error vs truth ${err.toFixed(2)} m`;
  }
}

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onmessage = ev => {
    state = JSON.parse(ev.data);
    view.frames += 1;
    view.spread = state.spread_m ?? null;
    view.converged = !!(state.estimate && state.estimate.converged);
    view.updates = state.updates;
    render();
  };
  ws.onopen = () => { document.getElementById("status").textContent = "connected"; };
  ws.onclose = () => { document.getElementById("status").textContent = "disconnected — retrying"; setTimeout(connect, 1000); };
}

loadMap().then(() => {
  const canvas = document.getElementById("map");
  canvas.addEventListener("click", ev => {
    const r = canvas.getBoundingClientRect();
    const [x, y] = toWorld(canvas, (ev.clientX - r.left) * canvas.width / r.width,
                           (ev.clientY - r.top) * canvas.height / r.height);
    sendGoal(x, y);
  });
  render(); connect();
});
