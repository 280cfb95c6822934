// incise live view: a Foxglove WebSocket protocol client (spec: github.com/foxglove/ws-protocol,
// docs/spec.md; the SDK server's subprotocol "foxglove.sdk.v1") drawing the surface and the
// tools on a 2D canvas (painter's order; no WebGL needed, so it runs in any browser, headless
// ones included) and the force against time. No library, no CDN: labs are often offline.
"use strict";

const view = (window.inciseView = {
  connected: false, surfaces: 0, triangles: 0, forces: 0, frames: 0, log: [],
});

// ---- protobuf wire format (protobuf.dev/programming-guides/encoding): just what the foxglove
// schemas we read use. Field numbers from the foxglove schemas (SceneUpdate.proto etc.).
function* fields(dv, start, end) {
  let i = start;
  const varint = () => {
    let v = 0, mul = 1, b;
    do { b = dv.getUint8(i++); v += (b & 0x7f) * mul; mul *= 128; } while (b & 0x80);
    return v;
  };
  while (i < end) {
    const key = varint(), no = Math.floor(key / 8), wt = key & 7;
    if (wt === 0) yield [no, wt, varint()];
    else if (wt === 1) { yield [no, wt, dv.getFloat64(i, true)]; i += 8; }
    else if (wt === 2) { const n = varint(); yield [no, wt, [i, i + n]]; i += n; }
    else if (wt === 5) { yield [no, wt, dv.getUint32(i, true)]; i += 4; }
    else throw new Error("wire type " + wt);
  }
}
const text = (dv, [a, b]) => new TextDecoder().decode(new Uint8Array(dv.buffer, dv.byteOffset + a, b - a));
function xyz(dv, r, names) { // Vector3, Point3, Quaternion, Color: doubles numbered 1..n
  const o = {}; names.forEach((n) => (o[n] = n === "w" || n === "a" ? 1 : 0));
  for (const [no, wt, v] of fields(dv, r[0], r[1])) if (wt === 1 && no <= names.length) o[names[no - 1]] = v;
  return o;
}
function pose(dv, r) {
  const p = { position: { x: 0, y: 0, z: 0 }, orientation: { x: 0, y: 0, z: 0, w: 1 } };
  for (const [no, , v] of fields(dv, r[0], r[1])) {
    if (no === 1) p.position = xyz(dv, v, ["x", "y", "z"]);
    if (no === 2) p.orientation = xyz(dv, v, ["x", "y", "z", "w"]);
  }
  return p;
}
function triangleList(dv, r) { // TriangleListPrimitive: 1 pose, 2 points, 3 color, 5 indices
  const t = { points: [], color: { r: 1, g: 1, b: 1, a: 1 }, indices: null };
  for (const [no, wt, v] of fields(dv, r[0], r[1])) {
    if (no === 2) t.points.push(xyz(dv, v, ["x", "y", "z"]));
    else if (no === 3) t.color = xyz(dv, v, ["r", "g", "b", "a"]);
    else if (no === 5 && wt === 2) {
      const n = (v[1] - v[0]) / 4, idx = new Uint32Array(n);
      for (let k = 0; k < n; k++) idx[k] = dv.getUint32(v[0] + 4 * k, true);
      t.indices = idx;
    }
  }
  return t;
}
function shape(dv, r) { // Sphere/Cube/Cylinder primitives: 1 pose, 2 size, colour 3 (5 for a cylinder)
  const s = { pose: null, size: { x: 0, y: 0, z: 0 }, color: null };
  for (const [no, wt, v] of fields(dv, r[0], r[1])) {
    if (no === 1) s.pose = pose(dv, v);
    else if (no === 2) s.size = xyz(dv, v, ["x", "y", "z"]);
    else if ((no === 3 || no === 5) && wt === 2) s.color = xyz(dv, v, ["r", "g", "b", "a"]);
  }
  return s;
}
function sceneUpdate(dv) { // SceneUpdate: 2 entities; SceneEntity: 2 frame_id 3 id 8 cubes 9 spheres 10 cylinders 12 triangles
  const out = [];
  for (const [no, , r] of fields(dv, 0, dv.byteLength)) {
    if (no !== 2) continue;
    const e = { id: "", frame: "", triangles: [], spheres: [], cubes: [], cylinders: [] };
    for (const [f, , v] of fields(dv, r[0], r[1])) {
      if (f === 2) e.frame = text(dv, v);
      else if (f === 3) e.id = text(dv, v);
      else if (f === 8) e.cubes.push(shape(dv, v));
      else if (f === 9) e.spheres.push(shape(dv, v));
      else if (f === 10) e.cylinders.push(shape(dv, v));
      else if (f === 12) e.triangles.push(triangleList(dv, v));
    }
    out.push(e);
  }
  return out;
}
function frameTransforms(dv) { // FrameTransforms: 1 transforms; FrameTransform: 3 child, 4 translation, 5 rotation
  const out = [];
  for (const [no, , r] of fields(dv, 0, dv.byteLength)) {
    if (no !== 1) continue;
    const t = { child: "", t: { x: 0, y: 0, z: 0 }, q: { x: 0, y: 0, z: 0, w: 1 } };
    for (const [f, , v] of fields(dv, r[0], r[1])) {
      if (f === 3) t.child = text(dv, v);
      else if (f === 4) t.t = xyz(dv, v, ["x", "y", "z"]);
      else if (f === 5) t.q = xyz(dv, v, ["x", "y", "z", "w"]);
    }
    out.push(t);
  }
  return out;
}
function logLine(dv) { // Log: 2 level, 3 message
  let msg = "";
  for (const [no, , v] of fields(dv, 0, dv.byteLength)) if (no === 3) msg = text(dv, v);
  return msg;
}

// ---- state
let surface = null; // {pos: Float32Array, tris: [{a,b,c, color}]}
const tools = new Map(); // frame -> entity
const tf = new Map(); // frame -> {t, q}
const force = new Map(); // tool id -> [{t, norm}]
let hapticRate = { seq: null, t: null, hz: null };
let dirty = true;

function setSurface(ents) {
  const e = ents.find((x) => x.id === "surface");
  if (!e) return;
  const pos = [], tris = [];
  for (const list of e.triangles) {
    const base = pos.length / 3;
    for (const p of list.points) pos.push(p.x, p.y, p.z);
    const idx = list.indices || [...list.points.keys()];
    for (let k = 0; k + 2 < idx.length; k += 3) tris.push([base + idx[k], base + idx[k + 1], base + idx[k + 2], list.color]);
  }
  surface = { pos: Float64Array.from(pos), tris };
  view.surfaces++; view.triangles = tris.length; dirty = true;
  document.getElementById("tris").textContent = tris.length;
}

// ---- camera: orbit about the surface's centre; REP 103, z up
const cam = { yaw: -2.2, pitch: 0.45, dist: null, centre: [0, 0, 0] };
const sceneCanvas = document.getElementById("scene");
let drag = null;
sceneCanvas.addEventListener("mousedown", (e) => (drag = [e.clientX, e.clientY]));
window.addEventListener("mouseup", () => (drag = null));
window.addEventListener("mousemove", (e) => {
  if (!drag) return;
  cam.yaw -= (e.clientX - drag[0]) * 0.01; cam.pitch = Math.max(-1.5, Math.min(1.5, cam.pitch + (e.clientY - drag[1]) * 0.01));
  drag = [e.clientX, e.clientY]; dirty = true;
});
sceneCanvas.addEventListener("wheel", (e) => { e.preventDefault(); if (cam.dist) cam.dist *= Math.exp(e.deltaY * 0.001); dirty = true; }, { passive: false });

function rotate(q, v) { // v rotated by unit quaternion q
  const { x, y, z, w } = q, [vx, vy, vz] = v;
  const tx = 2 * (y * vz - z * vy), ty = 2 * (z * vx - x * vz), tz = 2 * (x * vy - y * vx);
  return [vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)];
}

function draw() {
  view.frames++;
  const c = sceneCanvas, g = c.getContext("2d");
  const W = (c.width = c.clientWidth), H = (c.height = c.clientHeight);
  g.fillStyle = "#14171c"; g.fillRect(0, 0, W, H);
  if (!surface) {
    g.fillStyle = "#8a96a3"; g.font = "16px sans-serif";
    g.fillText(view.connected ? "waiting for the fem's surface…" : "not connected to the incise view server", 20, 30);
    return;
  }
  const P = surface.pos, n = P.length / 3;
  if (cam.dist === null) { // frame the body once
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < n; i++) for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], P[3 * i + k]); hi[k] = Math.max(hi[k], P[3 * i + k]); }
    cam.centre = [0, 1, 2].map((k) => (lo[k] + hi[k]) / 2);
    cam.dist = 2.2 * Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2 || 0.2;
  }
  const d = [Math.cos(cam.yaw) * Math.cos(cam.pitch), Math.sin(cam.yaw) * Math.cos(cam.pitch), Math.sin(cam.pitch)];
  const eye = cam.centre.map((x, k) => x + cam.dist * d[k]);
  const f = d.map((x) => -x);
  let r = [f[1], -f[0], 0]; const rn = Math.hypot(r[0], r[1]) || 1; r = r.map((x) => x / rn);
  const u = [r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0]];
  const fpx = 0.9 * Math.min(W, H);
  const project = (p) => {
    const q = [p[0] - eye[0], p[1] - eye[1], p[2] - eye[2]];
    const z = q[0] * f[0] + q[1] * f[1] + q[2] * f[2];
    const zz = Math.max(z, 1e-4);
    return [W / 2 + (fpx * (q[0] * r[0] + q[1] * r[1] + q[2] * r[2])) / zz, H / 2 - (fpx * (q[0] * u[0] + q[1] * u[1] + q[2] * u[2])) / zz, z];
  };
  const S = new Float64Array(3 * n);
  for (let i = 0; i < n; i++) { const s = project([P[3 * i], P[3 * i + 1], P[3 * i + 2]]); S[3 * i] = s[0]; S[3 * i + 1] = s[1]; S[3 * i + 2] = s[2]; }
  const T = surface.tris, depth = new Float64Array(T.length), order = new Uint32Array(T.length);
  for (let k = 0; k < T.length; k++) { const [a, b, cc] = T[k]; depth[k] = S[3 * a + 2] + S[3 * b + 2] + S[3 * cc + 2]; order[k] = k; }
  order.sort((x, y) => depth[y] - depth[x]); // far first
  for (const k of order) {
    const [a, b, cc, col] = T[k];
    // headlight shading from the triangle's normal (world frame), both sides lit: cuts show both
    const e1 = [P[3 * b] - P[3 * a], P[3 * b + 1] - P[3 * a + 1], P[3 * b + 2] - P[3 * a + 2]];
    const e2 = [P[3 * cc] - P[3 * a], P[3 * cc + 1] - P[3 * a + 1], P[3 * cc + 2] - P[3 * a + 2]];
    const nx = e1[1] * e2[2] - e1[2] * e2[1], ny = e1[2] * e2[0] - e1[0] * e2[2], nz = e1[0] * e2[1] - e1[1] * e2[0];
    const nl = Math.hypot(nx, ny, nz) || 1;
    const s = 0.45 + 0.55 * Math.abs((nx * d[0] + ny * d[1] + nz * d[2]) / nl);
    g.fillStyle = `rgb(${Math.round(255 * col.r * s)},${Math.round(255 * col.g * s)},${Math.round(255 * col.b * s)})`;
    g.beginPath(); g.moveTo(S[3 * a], S[3 * a + 1]); g.lineTo(S[3 * b], S[3 * b + 1]); g.lineTo(S[3 * cc], S[3 * cc + 1]); g.closePath(); g.fill();
  }
  // the tools on top, at their newest transforms
  for (const [frame, e] of tools) {
    const x = tf.get(frame); if (!x) continue;
    const world = (p) => { const v = rotate(x.q, p); return [v[0] + x.t.x, v[1] + x.t.y, v[2] + x.t.z]; };
    const local = (s, p) => { const v = rotate(s.pose.orientation, p); return [v[0] + s.pose.position.x, v[1] + s.pose.position.y, v[2] + s.pose.position.z]; };
    const rgba = (s) => `rgba(${Math.round(255 * s.color.r)},${Math.round(255 * s.color.g)},${Math.round(255 * s.color.b)},${s.color.a})`;
    for (const s of e.cylinders) {
      const a = project(world(local(s, [0, 0, -s.size.z / 2]))), b = project(world(local(s, [0, 0, s.size.z / 2])));
      g.strokeStyle = rgba(s); g.lineCap = "round"; g.lineWidth = Math.max(2, (fpx * s.size.x) / Math.max(1e-4, (a[2] + b[2]) / 2));
      g.beginPath(); g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]); g.stroke();
    }
    for (const s of e.spheres) {
      const p = project(world(local(s, [0, 0, 0])));
      g.fillStyle = rgba(s); g.beginPath(); g.arc(p[0], p[1], Math.max(2, (fpx * s.size.x) / 2 / Math.max(1e-4, p[2])), 0, 2 * Math.PI); g.fill();
    }
    for (const s of e.cubes) {
      const h = [s.size.x / 2, s.size.y / 2, s.size.z / 2];
      const corners = [];
      for (let k = 0; k < 8; k++) corners.push(project(world(local(s, [k & 1 ? h[0] : -h[0], k & 2 ? h[1] : -h[1], k & 4 ? h[2] : -h[2]]))));
      g.fillStyle = rgba(s);
      for (const face of [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]) {
        g.beginPath(); face.forEach((k, j) => (j ? g.lineTo : g.moveTo).call(g, corners[k][0], corners[k][1])); g.closePath(); g.fill();
      }
    }
  }
}

function drawPlot() {
  const c = document.getElementById("plot"), g = c.getContext("2d"), W = c.width, H = c.height;
  g.fillStyle = "#14171c"; g.fillRect(0, 0, W, H);
  // session time: the samples' own stamps, up to the newest one
  const span = 10;
  let now = -Infinity;
  for (const s of force.values()) if (s.length) now = Math.max(now, s[s.length - 1].t);
  let top = 0.5;
  for (const s of force.values()) for (const p of s) top = Math.max(top, p.norm);
  top = Math.ceil(top * 1.2 * 2) / 2;
  const L = 40, B = H - 22;
  g.strokeStyle = "#3a424d"; g.lineWidth = 1; g.fillStyle = "#8a96a3"; g.font = "11px sans-serif";
  for (let k = 0; k <= 4; k++) { const y = B - ((B - 10) * k) / 4; g.beginPath(); g.moveTo(L, y); g.lineTo(W - 6, y); g.stroke(); g.fillText(((top * k) / 4).toFixed(1), 4, y + 4); }
  g.fillText("|F| (N) over the last 10 s", L + 4, H - 6);
  const colours = ["#f2b84b", "#6bc4ff", "#d98cff", "#8fd694"];
  let i = 0;
  for (const s of force.values()) {
    g.strokeStyle = colours[i++ % colours.length]; g.lineWidth = 2; g.beginPath();
    s.forEach((p, k) => { const x = L + ((W - 6 - L) * (p.t - (now - span))) / span, y = B - ((B - 10) * p.norm) / top; k ? g.lineTo(x, y) : g.moveTo(x, y); });
    g.stroke();
  }
}

// ---- the connection
const channels = new Map(); // channel id -> topic
const subs = new Map(); // subscription id -> topic
const WANT = ["/incise/surface", "/incise/tools", "/tf", "/incise/force", "/incise/fem", "/incise/log"];
let nextSub = 1;

function setStatus(up, why) {
  view.connected = up;
  const s = document.getElementById("status");
  s.textContent = up ? "connected" : why; s.className = up ? "up" : "down";
  dirty = true;
}

function onData(topic, dv) {
  if (topic === "/incise/surface") setSurface(sceneUpdate(dv));
  else if (topic === "/incise/tools") { for (const e of sceneUpdate(dv)) tools.set(e.frame, e); dirty = true; }
  else if (topic === "/tf") { for (const t of frameTransforms(dv)) tf.set(t.child, t); dirty = true; }
  else if (topic === "/incise/log") {
    const line = logLine(dv); view.log.push(line);
    const li = document.createElement("li"); li.textContent = line;
    const ol = document.getElementById("log"); ol.appendChild(li); while (ol.children.length > 40) ol.removeChild(ol.firstChild);
    ol.scrollTop = ol.scrollHeight;
  } else {
    const m = JSON.parse(new TextDecoder().decode(dv));
    if (topic === "/incise/force") {
      // a sample the page cannot plot (a non-finite value reaches JSON as null) is skipped
      if (!Number.isFinite(m.norm) || !Number.isFinite(m.stamp_ns)) return;
      view.forces++;
      // times are the loop's own stamps (ROS time, s): a page that falls behind plots and
      // counts what happened, not when it arrived
      const now = m.stamp_ns / 1e9;
      const s = force.get(m.tool_id) || []; s.push({ t: now, norm: m.norm }); force.set(m.tool_id, s);
      while (s.length && s[0].t < now - 10) s.shift();
      document.getElementById("force_now").textContent = m.norm.toFixed(2);
      if (hapticRate.seq !== null && m.seq >= hapticRate.seq && now - hapticRate.t >= 1) {
        hapticRate.hz = (m.seq - hapticRate.seq) / (now - hapticRate.t); hapticRate = { seq: m.seq, t: now, hz: hapticRate.hz };
        document.getElementById("haptic_rate").textContent = hapticRate.hz.toFixed(0);
      } else if (hapticRate.seq === null || m.seq < hapticRate.seq) hapticRate = { seq: m.seq, t: now, hz: null };
    } else if (topic === "/incise/fem") {
      document.getElementById("fem_rate").textContent = m.steps_per_s.toFixed(1);
      document.getElementById("fem_ms").textContent = m.step_ms.toFixed(2);
      document.getElementById("elements").textContent = m.elements;
      document.getElementById("severed").textContent = m.severed_faces;
    }
  }
}

async function connect() {
  let port = 8765;
  try { port = (await (await fetch("config.json", { cache: "no-store" })).json()).ws_port; } catch (e) { setStatus(false, "page server down"); setTimeout(connect, 1000); return; }
  const url = `ws://${location.hostname}:${port}`;
  document.getElementById("wsurl").textContent = url;
  const ws = new WebSocket(url, ["foxglove.sdk.v1"]);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => setStatus(true);
  ws.onclose = () => { setStatus(false, "disconnected: retrying"); channels.clear(); subs.clear(); setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") {
      const m = JSON.parse(ev.data);
      if (m.op === "advertise") {
        const subscriptions = [];
        for (const ch of m.channels) {
          channels.set(ch.id, ch.topic);
          if (WANT.includes(ch.topic)) { const id = nextSub++; subs.set(id, ch.topic); subscriptions.push({ id, channelId: ch.id }); }
        }
        if (subscriptions.length) ws.send(JSON.stringify({ op: "subscribe", subscriptions }));
      }
      return;
    }
    const dv = new DataView(ev.data);
    if (dv.getUint8(0) !== 1) return; // 1: message data (u8 op, u32 subscription, u64 time, payload)
    const topic = subs.get(dv.getUint32(1, true));
    if (topic) onData(topic, new DataView(ev.data, 13));
  };
}

// the 3D view is redrawn at most every three times its own drawing time (a software canvas
// takes tens of ms for 40k triangles): the rest of the time is the messages', so the page
// never falls behind the session
let lastDraw = 0, drawMs = 20;
function frame(t) {
  if (dirty && t - lastDraw > Math.max(60, 3 * drawMs)) {
    dirty = false; lastDraw = t;
    const t0 = performance.now();
    try { draw(); } catch (e) { console.error(e); }
    drawMs = performance.now() - t0; view.drawMs = drawMs;
  }
  drawPlot();
  requestAnimationFrame(frame);
}
requestAnimationFrame(frame);
connect();
