// facereg landmark correction: a small WebGL viewer (no external libraries, works offline).
"use strict";

const $ = (id) => document.getElementById(id);
const state = { mesh: null, lm: null, selected: -1, yaw: 0, pitch: 0, distance: 1, center: [0, 0, 0],
                home: [0, 0, 0], radius: 1, drag: null, gl: null, visible: null, stopped: false,
                showTexture: true, wireframe: false, labels: false, preview: null };

// ---- small matrix helpers (column-major, as WebGL expects) ----
function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
  return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
}
function multiply(a, b) {
  const o = new Array(16).fill(0);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++)
    for (let k = 0; k < 4; k++) o[c * 4 + r] += a[k * 4 + r] * b[c * 4 + k];
  return o;
}
function invert(m) {
  const inv = new Array(16); const [a00,a01,a02,a03,a10,a11,a12,a13,a20,a21,a22,a23,a30,a31,a32,a33] = m;
  const b00=a00*a11-a01*a10, b01=a00*a12-a02*a10, b02=a00*a13-a03*a10, b03=a01*a12-a02*a11,
        b04=a01*a13-a03*a11, b05=a02*a13-a03*a12, b06=a20*a31-a21*a30, b07=a20*a32-a22*a30,
        b08=a20*a33-a23*a30, b09=a21*a32-a22*a31, b10=a21*a33-a23*a31, b11=a22*a33-a23*a32;
  const det = 1 / (b00*b11 - b01*b10 + b02*b09 + b03*b08 - b04*b07 + b05*b06);
  inv[0]=(a11*b11-a12*b10+a13*b09)*det; inv[1]=(a02*b10-a01*b11-a03*b09)*det; inv[2]=(a31*b05-a32*b04+a33*b03)*det;
  inv[3]=(a22*b04-a21*b05-a23*b03)*det; inv[4]=(a12*b08-a10*b11-a13*b07)*det; inv[5]=(a00*b11-a02*b08+a03*b07)*det;
  inv[6]=(a32*b02-a30*b05-a33*b01)*det; inv[7]=(a20*b05-a22*b02+a23*b01)*det; inv[8]=(a10*b10-a11*b08+a13*b06)*det;
  inv[9]=(a01*b08-a00*b10-a03*b06)*det; inv[10]=(a30*b04-a31*b02+a33*b00)*det; inv[11]=(a21*b02-a20*b04-a23*b00)*det;
  inv[12]=(a11*b07-a10*b09-a12*b06)*det; inv[13]=(a00*b09-a01*b07+a02*b06)*det; inv[14]=(a31*b01-a30*b03-a32*b00)*det;
  inv[15]=(a20*b03-a21*b01+a22*b00)*det; return inv;
}
function transform(m, p) {
  const x = p[0], y = p[1], z = p[2];
  const w = m[3]*x + m[7]*y + m[11]*z + m[15];
  return [(m[0]*x + m[4]*y + m[8]*z + m[12]) / w, (m[1]*x + m[5]*y + m[9]*z + m[13]) / w,
          (m[2]*x + m[6]*y + m[10]*z + m[14]) / w];
}
function eye() {
  const cy = Math.cos(state.yaw), sy = Math.sin(state.yaw), cp = Math.cos(state.pitch), sp = Math.sin(state.pitch);
  return [state.center[0] + state.distance * sy * cp, state.center[1] + state.distance * sp,
          state.center[2] + state.distance * cy * cp];
}
function lookAt(e, c, up) {
  let z = [e[0]-c[0], e[1]-c[1], e[2]-c[2]]; let l = Math.hypot(...z); z = z.map(v => v / l);
  let x = [up[1]*z[2]-up[2]*z[1], up[2]*z[0]-up[0]*z[2], up[0]*z[1]-up[1]*z[0]]; l = Math.hypot(...x); x = x.map(v => v / l);
  const y = [z[1]*x[2]-z[2]*x[1], z[2]*x[0]-z[0]*x[2], z[0]*x[1]-z[1]*x[0]];
  return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
          -(x[0]*e[0]+x[1]*e[1]+x[2]*e[2]), -(y[0]*e[0]+y[1]*e[1]+y[2]*e[2]), -(z[0]*e[0]+z[1]*e[1]+z[2]*e[2]), 1];
}
function viewProjection() {
  const canvas = $("canvas");
  const proj = perspective(30 * Math.PI / 180, canvas.width / canvas.height, state.radius * 0.05, state.radius * 20);
  return multiply(proj, lookAt(eye(), state.center, [0, 1, 0]));
}

// ---- WebGL setup ----
function shader(gl, type, source) {
  const s = gl.createShader(type); gl.shaderSource(s, source); gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
  return s;
}
function program(gl, vs, fs) {
  const p = gl.createProgram();
  gl.attachShader(p, shader(gl, gl.VERTEX_SHADER, vs)); gl.attachShader(p, shader(gl, gl.FRAGMENT_SHADER, fs));
  gl.linkProgram(p); if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
  return p;
}
const MESH_VS = `attribute vec3 position; attribute vec3 normal; attribute vec2 uv; attribute vec3 color;
uniform mat4 mvp; uniform vec3 eye; varying vec3 vNormal; varying vec2 vUv; varying vec3 vColor; varying vec3 vView;
void main() { vNormal = normal; vUv = uv; vColor = color; vView = normalize(eye - position); gl_Position = mvp * vec4(position, 1.0); }`;
const MESH_FS = `precision mediump float; varying vec3 vNormal; varying vec2 vUv; varying vec3 vColor; varying vec3 vView;
uniform sampler2D tex; uniform int mode;
void main() { if (mode == 3) { gl_FragColor = vec4(0.06, 0.07, 0.09, 1.0); return; }
  vec3 base = mode == 0 ? texture2D(tex, vec2(vUv.x, 1.0 - vUv.y)).rgb : (mode == 1 ? vColor : vec3(0.78, 0.74, 0.7));
  float light = 0.35 + 0.65 * abs(dot(normalize(vNormal), vView)); gl_FragColor = vec4(base * light, 1.0); }`;
const POINT_VS = `attribute vec3 position; attribute vec4 color; uniform mat4 mvp; uniform float size; varying vec4 vColor;
void main() { vColor = color; gl_Position = mvp * vec4(position, 1.0); gl_PointSize = size; }`;
// ring = 0: a filled dot; ring = 1: a ring (the selection marker), dark outline for contrast on any skin.
const POINT_FS = `precision mediump float; varying vec4 vColor; uniform int ring;
void main() { float r = length(gl_PointCoord - 0.5); if (r > 0.5) discard;
  if (ring == 1) { if (r < 0.30) discard; gl_FragColor = r > 0.44 || r < 0.34 ? vec4(0.0, 0.0, 0.0, 1.0) : vColor; }
  else { gl_FragColor = r > 0.40 ? vec4(0.0, 0.0, 0.0, vColor.a) : vColor; } }`;

function buffer(gl, data, target = gl.ARRAY_BUFFER) {
  const b = gl.createBuffer(); gl.bindBuffer(target, b); gl.bufferData(target, data, gl.STATIC_DRAW); return b;
}

function setupGL(mesh, image) {
  const canvas = $("canvas");
  const gl = canvas.getContext("webgl", { antialias: true });
  if (!gl) throw new Error("this browser has no WebGL");
  if (!gl.getExtension("OES_element_index_uint")) throw new Error("WebGL lacks 32-bit indices");
  state.gl = gl;
  state.meshProgram = program(gl, MESH_VS, MESH_FS);
  state.pointProgram = program(gl, POINT_VS, POINT_FS);
  const n = mesh.vertex_count;
  state.buffers = {
    position: buffer(gl, mesh.positions), normal: buffer(gl, mesh.normals),
    uv: buffer(gl, mesh.uv || new Float32Array(2 * n)),
    color: buffer(gl, mesh.colors || new Float32Array(3 * n).fill(0.7)),
    index: buffer(gl, mesh.faces, gl.ELEMENT_ARRAY_BUFFER),
    points: gl.createBuffer(), pointColors: gl.createBuffer(),
  };
  state.mode = image ? 0 : (mesh.colors ? 1 : 2);
  if (image) setTexture(image);
}
function setTexture(image) {
  const gl = state.gl;
  if (!state.texture) state.texture = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, state.texture);
  gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGB, gl.RGB, gl.UNSIGNED_BYTE, image);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
}

function attribute(gl, prog, name, buf, size) {
  const loc = gl.getAttribLocation(prog, name); if (loc < 0) return;
  gl.bindBuffer(gl.ARRAY_BUFFER, buf); gl.enableVertexAttribArray(loc); gl.vertexAttribPointer(loc, size, gl.FLOAT, false, 0, 0);
}

// Confidence runs red (low) -> yellow -> green (high), pinned points are blue; the selection is a
// magenta ring, a hue none of those uses.
const SELECTED_COLOR = [1, 0.1, 0.85];
function landmarkColor(i) {
  const lm = state.lm;
  if (!lm.placed[i]) return [0.45, 0.45, 0.45];
  if (lm.pinned[i]) return [0.3, 0.6, 1];
  const c = lm.confidence ? lm.confidence[i] : 1;
  return [Math.min(1, 2 * (1 - c)), Math.min(1, 2 * c), 0.15];
}
function isVisible(i) { return state.lm.placed[i] && (!state.visible || state.visible[i] !== false); }
const marking = () => state.lm.mode === "mark";

function drawPoints(gl, p, indices, size, alpha, ring) {
  if (!indices.length) return;
  const positions = [], colors = [];
  indices.forEach(i => { positions.push(...state.lm.positions[i]);
    colors.push(...(ring ? SELECTED_COLOR : landmarkColor(i)), alpha); });
  gl.bindBuffer(gl.ARRAY_BUFFER, state.buffers.points); gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(positions), gl.DYNAMIC_DRAW);
  attribute(gl, p, "position", state.buffers.points, 3);
  gl.bindBuffer(gl.ARRAY_BUFFER, state.buffers.pointColors); gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(colors), gl.DYNAMIC_DRAW);
  attribute(gl, p, "color", state.buffers.pointColors, 4);
  gl.uniform1f(gl.getUniformLocation(p, "size"), size);
  gl.uniform1i(gl.getUniformLocation(p, "ring"), ring ? 1 : 0);
  gl.drawArrays(gl.POINTS, 0, indices.length);
}

function draw() {
  const gl = state.gl, canvas = $("canvas");
  const dpr = window.devicePixelRatio || 1;
  const w = Math.round(canvas.clientWidth * dpr), h = Math.round(canvas.clientHeight * dpr);
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  gl.viewport(0, 0, w, h); gl.clearColor(0.12, 0.13, 0.15, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  const mvp = viewProjection(); state.mvp = mvp;
  gl.enable(gl.DEPTH_TEST);
  let p = state.meshProgram; gl.useProgram(p);
  attribute(gl, p, "position", state.buffers.position, 3); attribute(gl, p, "normal", state.buffers.normal, 3);
  attribute(gl, p, "uv", state.buffers.uv, 2); attribute(gl, p, "color", state.buffers.color, 3);
  gl.uniformMatrix4fv(gl.getUniformLocation(p, "mvp"), false, new Float32Array(mvp));
  gl.uniform3fv(gl.getUniformLocation(p, "eye"), new Float32Array(eye()));
  gl.uniform1i(gl.getUniformLocation(p, "mode"), state.showTexture ? state.mode : 2);
  gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, state.buffers.index);
  if (state.wireframe) { gl.enable(gl.POLYGON_OFFSET_FILL); gl.polygonOffset(1, 1); }   // lines win the depth test
  gl.drawElements(gl.TRIANGLES, state.mesh.index_count, gl.UNSIGNED_INT, 0);
  gl.disable(gl.POLYGON_OFFSET_FILL);
  if (state.wireframe) {
    if (!state.buffers.edges) {      // built on first use: three lines per triangle
      const f = state.mesh.faces, e = new Uint32Array(2 * f.length);
      for (let t = 0; t < f.length; t += 3) {
        const o = 2 * t; e[o] = f[t]; e[o + 1] = f[t + 1]; e[o + 2] = f[t + 1]; e[o + 3] = f[t + 2]; e[o + 4] = f[t + 2]; e[o + 5] = f[t];
      }
      state.buffers.edges = buffer(gl, e, gl.ELEMENT_ARRAY_BUFFER); state.edgeCount = e.length;
    }
    gl.uniform1i(gl.getUniformLocation(p, "mode"), 3);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, state.buffers.edges);
    gl.drawElements(gl.LINES, state.edgeCount, gl.UNSIGNED_INT, 0);
  }
  // Points on top of the mesh; those the surface hides (server-side ray test) are drawn faint.
  gl.disable(gl.DEPTH_TEST); gl.enable(gl.BLEND); gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA);
  p = state.pointProgram; gl.useProgram(p);
  gl.uniformMatrix4fv(gl.getUniformLocation(p, "mvp"), false, new Float32Array(mvp));
  const all = state.lm.positions.map((_, i) => i).filter(i => state.lm.placed[i]);
  drawPoints(gl, p, all.filter(i => !isVisible(i)), 7 * dpr, 0.25, false);
  drawPoints(gl, p, all.filter(i => isVisible(i)), 9 * dpr, 1.0, false);
  if (state.selected >= 0 && state.lm.placed[state.selected]) drawPoints(gl, p, [state.selected], 24 * dpr, 1.0, true);
  if (state.preview) {               // where a dragged landmark would go
    gl.bindBuffer(gl.ARRAY_BUFFER, state.buffers.points); gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(state.preview), gl.DYNAMIC_DRAW);
    attribute(gl, p, "position", state.buffers.points, 3);
    gl.bindBuffer(gl.ARRAY_BUFFER, state.buffers.pointColors); gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([...SELECTED_COLOR, 1]), gl.DYNAMIC_DRAW);
    attribute(gl, p, "color", state.buffers.pointColors, 4);
    gl.uniform1f(gl.getUniformLocation(p, "size"), 24 * dpr); gl.uniform1i(gl.getUniformLocation(p, "ring"), 1);
    gl.drawArrays(gl.POINTS, 0, 1);
  }
  gl.disable(gl.BLEND);
  drawLabels();
  scheduleVisibility();
}

// Names beside the visible landmarks (a toggle), as HTML over the canvas.
function drawLabels() {
  const layer = $("labels"); layer.replaceChildren();
  if (!state.labels) return;
  const rect = $("canvas").getBoundingClientRect();
  state.lm.names.forEach((name, i) => {
    if (!isVisible(i)) return;
    const [x, y] = screenOf(state.lm.positions[i]);
    const label = document.createElement("span"); label.className = "label"; label.textContent = name;
    label.style.left = `${x - rect.left + 7}px`; label.style.top = `${y - rect.top - 7}px`; layer.appendChild(label);
  });
}

// Visibility is asked of the server (a ray per landmark) once the camera has stopped moving.
let visibilityTimer = null, visibilityEye = null;
function scheduleVisibility() {
  const e = eye().map(v => Math.round(v * 100) / 100);
  if (visibilityEye && e.every((v, k) => v === visibilityEye[k])) return;
  clearTimeout(visibilityTimer);
  visibilityTimer = setTimeout(() => updateVisibility().catch(() => {}), 120);
}
async function updateVisibility() {
  const e = eye(); const r = await api("/api/visible", { eye: e });
  visibilityEye = e.map(v => Math.round(v * 100) / 100); state.visible = r.visible; draw();
}

// ---- panel ----
function renderList() {
  const lm = state.lm, list = $("list"); list.innerHTML = "";
  lm.names.forEach((name, i) => {
    const row = document.createElement("div"); row.className = "row" + (i === state.selected ? " selected" : "");
    row.dataset.index = i;
    const c = landmarkColor(i).map(v => Math.round(v * 255));
    const swatch = document.createElement("span"); swatch.className = "swatch"; swatch.style.background = `rgb(${c})`;
    const label = document.createElement("span"); label.className = "name"; label.textContent = `${i}: ${name}`;
    const conf = document.createElement("span"); conf.className = "conf";
    conf.textContent = !lm.placed[i] ? "not placed" : (lm.confidence ? lm.confidence[i].toFixed(2) : "");
    const pin = document.createElement("span"); pin.className = "pin"; pin.textContent = lm.pinned[i] ? "📌" : "";
    row.append(swatch, label, conf, pin);
    row.onclick = () => select(i); list.appendChild(row);
  });
  const pinned = lm.pinned.filter(Boolean).length;
  const placed = lm.placed.filter(Boolean).length;
  $("summary").textContent = marking()
    ? `${placed} of ${lm.names.length} points placed${lm.dirty ? " · unsaved changes" : ""} · saves to ${lm.out_path}`
    : `${lm.names.length} landmarks, ${pinned} pinned${lm.dirty ? " · unsaved changes" : ""} · saves to ${lm.out_path}` +
      (lm.can_rematch ? "" : ` · ${lm.rematch_hint}`);
  for (const id of ["accept", "unpin", "rematch"]) $(id).hidden = marking();
  $("next").hidden = !lm.batch;
  $("edit-points").hidden = !marking();
  drawReference();
  if (lm.batch) $("title").textContent = `${lm.batch.name} (scan ${lm.batch.index + 1} of ${lm.batch.count}, worst first)`;
  $("rematch").disabled = !lm.can_rematch; $("rematch").title = lm.rematch_hint || "Match the unpinned landmarks again around the pinned ones";
  const sel = state.selected;
  $("unpin").disabled = sel < 0 || !lm.pinned[sel];
  $("accept").disabled = sel < 0 || lm.pinned[sel];
  $("undo").disabled = !lm.can_undo; $("redo").disabled = !lm.can_redo;
  const row = list.querySelector(".row.selected"); if (row) row.scrollIntoView({ block: "nearest" });
}
// A small schematic face with the selected point ringed: where it goes (iBUG-68 names only).
function drawReference() {
  const svg = $("reference"), pts = state.lm.schematic; svg.hidden = !pts;
  if (!pts) return;
  const ns = "http://www.w3.org/2000/svg"; svg.replaceChildren();
  pts.forEach((p, i) => {
    if (!p) return;
    const c = document.createElementNS(ns, "circle");
    const selected = i === state.selected;
    c.setAttribute("cx", p[0]); c.setAttribute("cy", -p[1]); c.setAttribute("r", selected ? 5 : 2.2);
    c.setAttribute("fill", selected ? `rgb(${SELECTED_COLOR.map(v => Math.round(v * 255))})` : (state.lm.placed[i] ? "#9aa3ad" : "#5a6069"));
    if (selected) c.setAttribute("class", "selected");
    svg.appendChild(c);
  });
}
function select(i, { centre = true } = {}) {
  state.selected = i;
  if (i >= 0 && centre && state.lm.placed[i]) state.center = state.lm.positions[i].slice();   // orbit around it
  // Status first: its height changes the list's, and the list then scrolls to the row.
  status(i < 0 ? "" : !state.lm.placed[i] ? placePrompt(i)
    : `Selected ${i}: ${state.lm.names[i]} — click the surface to move it` + (marking() ? "" : ", A to accept it where it is"));
  renderList(); draw();
}
function placePrompt(i) { return `Place ${i + 1} of ${state.lm.names.length}: ${state.lm.names[i]} — click where it goes on the surface`; }
// Marking: the next point not placed yet after i (wrapping), -1 when all are.
function nextUnplaced(i) {
  const k = state.lm.names.length;
  for (let d = 1; d <= k; d++) { const j = (i + d + k) % k; if (!state.lm.placed[j]) return j; }
  return -1;
}
function status(text) { $("status").textContent = text; }
async function api(path, body) {
  const options = body === undefined ? { method: "GET" } :
    { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const response = await fetch(path, options);
  const data = await response.json(); if (!response.ok) throw new Error(data.error || response.statusText); return data;
}
function update(lm) { state.lm = lm; state.visible = null; visibilityEye = null; renderList(); draw(); }
async function edit(path, body, message) {
  if (state.stopped) return;
  try { update(await api(path, body)); if (message) status(message()); }
  catch (err) { status("Error: " + err.message); }
}

// ---- interaction ----
function screenToRay(x, y) {
  const canvas = $("canvas"), rect = canvas.getBoundingClientRect();
  const nx = (x - rect.left) / rect.width * 2 - 1, ny = 1 - (y - rect.top) / rect.height * 2;
  const inv = invert(state.mvp), near = transform(inv, [nx, ny, -1]), far = transform(inv, [nx, ny, 1]);
  return { origin: near, direction: [far[0] - near[0], far[1] - near[1], far[2] - near[2]] };
}
function screenOf(p) {
  const rect = $("canvas").getBoundingClientRect(), s = transform(state.mvp, p);
  return [(s[0] + 1) / 2 * rect.width + rect.left, (1 - s[1]) / 2 * rect.height + rect.top];
}
function nearestLandmark(x, y) {
  let best = -1, bestD = 10;
  state.lm.positions.forEach((p, i) => {
    if (!isVisible(i)) return;           // not placed yet, or           // hidden behind the surface: not pickable
    const [sx, sy] = screenOf(p); const d = Math.hypot(sx - x, sy - y); if (d < bestD) { bestD = d; best = i; }
  });
  return best;
}
async function click(x, y) {
  if (state.stopped) return;
  if (!state.visible) await updateVisibility();
  const near = nearestLandmark(x, y);
  if (near >= 0 && near !== state.selected) { select(near); return; }
  if (state.selected < 0) { status("Select a landmark first (click it or pick it in the list)"); return; }
  const hit = await api("/api/pick", screenToRay(x, y));
  if (!hit.hit) { status("No surface under the cursor"); return; }
  const i = state.selected, wasPlaced = state.lm.placed[i];
  await edit("/api/move", { index: i, point: hit.point }, () => marking() ? `Placed ${i}: ${state.lm.names[i]}`
                                                                          : `Moved and pinned ${i}: ${state.lm.names[i]}`);
  if (marking() && !wasPlaced && state.lm.placed[i]) {      // go on with the next point to place
    const next = nextUnplaced(i);
    if (next >= 0) select(next, { centre: false });
    else { select(-1, { centre: false }); status(`All ${state.lm.names.length} points placed: Save writes ${state.lm.out_path}`); }
  }
}
// N / P: through the unpinned landmarks by ascending confidence (ties by index), wrapping around,
// so every one is visited once before any repeats.
function step(direction) {
  const lm = state.lm, key = i => [lm.confidence ? lm.confidence[i] : 0, i];
  const order = lm.names.map((_, i) => i).filter(i => !lm.pinned[i] || i === state.selected)
    .sort((a, b) => key(a)[0] - key(b)[0] || a - b);
  if (!order.length) { status("Every landmark is pinned"); return; }
  let at = order.indexOf(state.selected);
  const next = at < 0 ? (direction > 0 ? order[0] : order[order.length - 1])
                      : order[(at + direction + order.length) % order.length];
  select(next);
}
// Dragging a landmark: one pick in flight at a time shows where it would land; release moves it there.
let previewBusy = false;
async function dragPreview(x, y) {
  if (previewBusy) return; previewBusy = true;
  try { const hit = await api("/api/pick", screenToRay(x, y)); if (state.drag && hit.hit) { state.preview = hit.point; draw(); } }
  catch (err) { /* the release reports errors */ } finally { previewBusy = false; }
}
async function dragEnd(i, x, y) {
  state.preview = null;
  const hit = await api("/api/pick", screenToRay(x, y));
  if (!hit.hit) { draw(); status("No surface under the cursor: the landmark stays"); return; }
  await edit("/api/move", { index: i, point: hit.point }, () => `Moved and pinned ${i}: ${state.lm.names[i]}`);
}
function setView(yaw, pitch) { state.yaw = yaw; state.pitch = pitch; draw(); }
function resetView() { state.yaw = 0; state.pitch = 0; state.center = state.home.slice(); state.distance = state.radius * 4.2; draw(); }
function pan(dx, dy) {
  const m = lookAt(eye(), state.center, [0, 1, 0]); const rect = $("canvas").getBoundingClientRect();
  const scale = 2 * state.distance * Math.tan(15 * Math.PI / 180) / rect.height;   // mm per pixel at the centre
  const right = [m[0], m[4], m[8]], up = [m[1], m[5], m[9]];
  state.center = state.center.map((c, k) => c - (dx * right[k] - dy * up[k]) * scale); draw();
}

function toggle(what) {
  const key = { texture: "showTexture", wireframe: "wireframe", labels: "labels" }[what];
  state[key] = !state[key]; $(`show-${what}`).checked = state[key]; draw();
}
function askQuit() {
  if (state.stopped) return;
  if (!state.lm.dirty) { quit(false); return; }
  $("quit-dialog").hidden = false; $("quit-save").focus();
}
async function quit(save) {
  $("quit-dialog").hidden = true;
  try {
    const r = await api("/api/quit", { save });
    state.stopped = true; state.lm.dirty = false;
    document.querySelectorAll("button").forEach(b => { b.disabled = true; });
    status((r.saved ? `Saved ${r.saved}. ` : "") + "The server has stopped; you can close this tab.");
    window.faceregStopped = r;
  } catch (err) { status("Error: " + err.message); }
}

async function loadMesh() {
  const [header, response] = await Promise.all([api("/api/mesh"), fetch("/api/mesh.bin")]);
  if (!response.ok) throw new Error("cannot load the mesh: " + response.statusText);
  const buf = await response.arrayBuffer(), n = header.vertex_count; let offset = 0;
  const take = (Type, count) => { const a = new Type(buf, offset, count); offset += count * 4; return a; };
  return { ...header, positions: take(Float32Array, 3 * n), normals: take(Float32Array, 3 * n),
           uv: header.has_uv ? take(Float32Array, 2 * n) : null, colors: header.has_colors ? take(Float32Array, 3 * n) : null,
           faces: take(Uint32Array, header.index_count) };
}
async function loadTexture(path) {
  const image = new Image(); image.src = path; await image.decode(); return image;
}

async function main() {
  const t = { start: performance.now() }, mark = name => { t[name] = Math.round(performance.now() - t.start); };
  window.faceregTimings = t;
  const meshPromise = loadMesh(), lmPromise = api("/api/landmarks");
  const [mesh, lm] = await Promise.all([meshPromise, lmPromise]); mark("mesh");
  // A small texture first (a 4k one takes a second to decode and upload); the full one follows.
  const image = mesh.has_texture ? await loadTexture("/api/texture-preview.jpg") : null; mark("texture");
  state.mesh = mesh; state.lm = lm; $("title").textContent = mesh.name;
  const p = mesh.positions; let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < p.length; i += 3) for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], p[i + k]); hi[k] = Math.max(hi[k], p[i + k]); }
  // Centre the view on the landmarks: scans often carry neck and shoulders around the face.
  // (Marking from scratch: the middle of the mesh.)
  const placedPositions = lm.positions.filter((q, i) => lm.placed[i]);
  const c = [0, 0, 0]; placedPositions.forEach(q => { c[0] += q[0]; c[1] += q[1]; c[2] += q[2]; });
  state.home = placedPositions.length ? c.map(v => v / placedPositions.length) : lo.map((v, k) => (v + hi[k]) / 2);
  state.center = state.home.slice();
  state.radius = Math.max(60, Math.hypot(hi[0] - lo[0], hi[1] - lo[1]) / 4);
  setupGL(mesh, image); mark("gl"); resetView(); mark("draw"); renderList();
  status("Ready. Red = low confidence, blue = pinned. N / P: next / previous least confident.");
  if (lm.mode === "mark") { document.title = "facereg — mark landmarks"; const first = nextUnplaced(-1); if (first >= 0) select(first, { centre: false }); }
  const canvas = $("canvas");
  canvas.addEventListener("contextmenu", e => e.preventDefault());
  canvas.addEventListener("mousedown", e => {
    const sel = state.selected;
    // Pressing on the selected landmark drags it along the surface instead of rotating.
    const onSelected = e.button === 0 && !e.shiftKey && sel >= 0 && isVisible(sel) &&
      Math.hypot(...screenOf(state.lm.positions[sel]).map((v, k) => v - [e.clientX, e.clientY][k])) < 10;
    state.drag = { x: e.clientX, y: e.clientY, moved: false, pan: e.button === 2 || e.shiftKey, landmark: onSelected ? sel : -1 }; });
  window.addEventListener("mousemove", e => {
    if (!state.drag) return; const dx = e.clientX - state.drag.x, dy = e.clientY - state.drag.y;
    if (Math.abs(dx) + Math.abs(dy) > 3) state.drag.moved = true;
    if (!state.drag.moved) return;
    if (state.drag.landmark >= 0) { dragPreview(e.clientX, e.clientY); return; }
    if (state.drag.pan) pan(dx, dy);
    else { state.yaw -= dx * 0.01; state.pitch = Math.max(-1.4, Math.min(1.4, state.pitch + dy * 0.01)); draw(); }
    state.drag.x = e.clientX; state.drag.y = e.clientY;
  });
  window.addEventListener("mouseup", e => { const d = state.drag; state.drag = null;
    if (d && d.landmark >= 0 && d.moved) { dragEnd(d.landmark, e.clientX, e.clientY).catch(err => status("Error: " + err.message)); return; }
    if (d && !d.moved && !d.pan && e.button === 0) click(e.clientX, e.clientY).catch(err => status("Error: " + err.message)); });
  canvas.addEventListener("wheel", e => { e.preventDefault(); state.distance *= Math.exp(e.deltaY * 0.001); draw(); }, { passive: false });
  window.addEventListener("keydown", e => {
    if (e.target.tagName === "INPUT" || !$("quit-dialog").hidden) { if (e.key === "Escape") $("quit-dialog").hidden = true; return; }
    const k = e.key.toLowerCase();
    if ((e.ctrlKey || e.metaKey) && k === "z") { e.preventDefault(); edit(e.shiftKey ? "/api/redo" : "/api/undo", {}); return; }
    if ((e.ctrlKey || e.metaKey) && k === "y") { e.preventDefault(); edit("/api/redo", {}); return; }
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    if (k === "n") step(+1); else if (k === "p") step(-1);
    else if (k === "a") $("accept").click();
    else if (k === "f") setView(0, 0); else if (k === "l") setView(-Math.PI / 2, 0); else if (k === "r") setView(Math.PI / 2, 0);
    else if (k === "home") resetView();
    else if (k === "t") toggle("texture"); else if (k === "w") toggle("wireframe"); else if (k === "g") toggle("labels");
    else if (k === "escape") select(-1, { centre: false });
  });
  window.addEventListener("resize", draw);
  window.addEventListener("beforeunload", e => { if (state.lm.dirty && !state.stopped) { e.preventDefault(); e.returnValue = ""; } });
  $("reset").onclick = resetView;
  for (const what of ["texture", "wireframe", "labels"]) {
    $(`show-${what}`).onchange = e => { toggle(what); e.target.blur(); };   // blur: keys go back to the view
  }
  $("front").onclick = () => setView(0, 0);
  $("left").onclick = () => setView(-Math.PI / 2, 0);
  $("right").onclick = () => setView(Math.PI / 2, 0);
  $("save").onclick = () => edit("/api/save", {}, () => "Saved " + state.lm.out_path);
  $("unpin").onclick = () => { const i = state.selected; edit("/api/unpin", { index: i }, () => `Unpinned ${i}`); };
  $("accept").onclick = () => { const i = state.selected; if (marking() || i < 0 || state.lm.pinned[i]) return;
    edit("/api/accept", { index: i }, () => `Accepted ${i}: ${state.lm.names[i]} (pinned where it is)`); };
  $("undo").onclick = () => edit("/api/undo", {});
  $("redo").onclick = () => edit("/api/redo", {});
  $("rematch").onclick = async () => { status("Re-running the matching around the pinned landmarks…");
    await edit("/api/rematch", {}, () => { const r = state.lm.rematch;
      return `Matching done: ${r.moved} moved` + (r.by_cost ? `, ${r.kept} kept (not better by the matcher's cost)` : "") +
             "; pinned landmarks kept."; }); };
  $("quit").onclick = askQuit;
  // Marking: the point list itself (the selection follows the point edited).
  const pointName = () => $("point-name").value.trim();
  $("add-point").onclick = async () => {
    const after = state.selected >= 0 ? state.selected : state.lm.names.length - 1, name = pointName();
    await edit("/api/add", { name, after }, () => `Added ${name}`);
    if (state.lm.names[after + 1] === name) { $("point-name").value = ""; select(after + 1, { centre: false }); }
  };
  $("rename-point").onclick = async () => { const i = state.selected; if (i < 0) { status("Select the point to rename"); return; }
    await edit("/api/rename", { index: i, name: pointName() }, () => `Renamed ${i} to ${state.lm.names[i]}`); };
  $("delete-point").onclick = async () => { const i = state.selected; if (i < 0) { status("Select the point to delete"); return; }
    const name = state.lm.names[i]; state.selected = -1; await edit("/api/delete", { index: i }, () => `Deleted ${name}`); };
  const reorder = async d => { const i = state.selected, to = i + d; if (i < 0 || to < 0 || to >= state.lm.names.length) return;
    await edit("/api/reorder", { index: i, to }); select(to, { centre: false }); };
  $("point-up").onclick = () => reorder(-1);
  $("point-down").onclick = () => reorder(+1);
  $("next").onclick = async () => {     // batch review: save this scan, load the next one
    try {
      status("Saving and loading the next scan…");
      const r = await api("/api/next", { save: true });
      state.stopped = true;
      if (r.done) { document.querySelectorAll("button").forEach(b => { b.disabled = true; });
        status(`Saved ${r.saved}. That was the last scan; the server has stopped.`); window.faceregStopped = r; return; }
      location.reload();
    } catch (err) { status("Error: " + err.message); }
  };
  $("quit-save").onclick = () => quit(true);
  $("quit-discard").onclick = () => quit(false);
  $("quit-cancel").onclick = () => { $("quit-dialog").hidden = true; };
  window.faceregReady = true; document.body.dataset.ready = "1"; mark("ready");
  // The full texture once the first frame is on screen (its upload blocks the page for a moment).
  await new Promise(resolve => requestAnimationFrame(() => requestAnimationFrame(resolve))); mark("first_frame");
  if (mesh.has_texture) {
    const full = await loadTexture("/api/texture.jpg");
    setTexture(full); draw(); mark("full_texture"); document.body.dataset.fullTexture = "1";
  }
}
main().catch(err => { status("Error: " + err.message); window.faceregError = err.message; });
