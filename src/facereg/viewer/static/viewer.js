// facereg landmark correction: a small WebGL viewer (no external libraries, works offline).
"use strict";

const $ = (id) => document.getElementById(id);
const state = { mesh: null, lm: null, selected: -1, yaw: 0, pitch: 0, distance: 1, center: [0, 0, 0],
                home: [0, 0, 0], radius: 1, drag: null, gl: null, visible: null, stopped: false,
                showTexture: true, wireframe: false, labels: false, preview: null, side: null };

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
function eye(cam = state) {
  const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw), cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
  return [cam.center[0] + cam.distance * sy * cp, cam.center[1] + cam.distance * sp,
          cam.center[2] + cam.distance * cy * cp];
}
function lookAt(e, c, up) {
  let z = [e[0]-c[0], e[1]-c[1], e[2]-c[2]]; let l = Math.hypot(...z); z = z.map(v => v / l);
  let x = [up[1]*z[2]-up[2]*z[1], up[2]*z[0]-up[0]*z[2], up[0]*z[1]-up[1]*z[0]]; l = Math.hypot(...x); x = x.map(v => v / l);
  const y = [z[1]*x[2]-z[2]*x[1], z[2]*x[0]-z[0]*x[2], z[0]*x[1]-z[1]*x[0]];
  return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
          -(x[0]*e[0]+x[1]*e[1]+x[2]*e[2]), -(y[0]*e[0]+y[1]*e[1]+y[2]*e[2]), -(z[0]*e[0]+z[1]*e[1]+z[2]*e[2]), 1];
}
// 30 degrees across the canvas's narrower side (two views side by side are tall and narrow).
const HALF_FOV = 15 * Math.PI / 180;
function viewProjection(cam = state, canvas = $("canvas")) {
  const aspect = canvas.width / canvas.height, fovy = 2 * Math.atan(Math.tan(HALF_FOV) / Math.min(1, aspect));
  const proj = perspective(fovy, aspect, state.radius * 0.05, state.radius * 20);
  return multiply(proj, lookAt(eye(cam), cam.center, [0, 1, 0]));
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
const POINT_VS = `attribute vec3 position; attribute vec4 color; uniform mat4 mvp; uniform float size; uniform float bias; varying vec4 vColor;
void main() { vColor = color; gl_Position = mvp * vec4(position, 1.0); gl_Position.z -= bias * gl_Position.w; gl_PointSize = size; }`;
// ring = 0: a filled dot; ring = 1: a ring (the selection marker), dark outline for contrast on any skin.
const POINT_FS = `precision mediump float; varying vec4 vColor; uniform int ring;
void main() { float r = length(gl_PointCoord - 0.5); if (r > 0.5) discard;
  if (ring == 1) { if (r < 0.30) discard; gl_FragColor = r > 0.44 || r < 0.34 ? vec4(0.0, 0.0, 0.0, 1.0) : vColor; }
  else { gl_FragColor = r > 0.40 ? vec4(0.0, 0.0, 0.0, vColor.a) : vColor; } }`;

function buffer(gl, data, target = gl.ARRAY_BUFFER, usage = gl.STATIC_DRAW) {
  const b = gl.createBuffer(); gl.bindBuffer(target, b); gl.bufferData(target, data, usage); return b;
}

// One renderer per canvas (its own WebGL context): the main view and the side view.
function makeRenderer(canvas) {
  const gl = canvas.getContext("webgl", { antialias: true });
  if (!gl) throw new Error("this browser has no WebGL");
  if (!gl.getExtension("OES_element_index_uint")) throw new Error("WebGL lacks 32-bit indices");
  return { canvas, gl, meshProgram: program(gl, MESH_VS, MESH_FS), pointProgram: program(gl, POINT_VS, POINT_FS),
           buffers: { points: gl.createBuffer(), pointColors: gl.createBuffer() }, texture: null, mesh: null };
}
function uploadMesh(r, mesh, image) {
  const gl = r.gl, n = mesh.vertex_count, b = r.buffers;
  for (const key of ["position", "normal", "uv", "color", "index", "edges"]) if (b[key]) { gl.deleteBuffer(b[key]); delete b[key]; }
  b.position = buffer(gl, mesh.positions, gl.ARRAY_BUFFER, gl.DYNAMIC_DRAW); b.normal = buffer(gl, mesh.normals, gl.ARRAY_BUFFER, gl.DYNAMIC_DRAW);
  b.uv = buffer(gl, mesh.uv || new Float32Array(2 * n));
  b.color = buffer(gl, mesh.colors || new Float32Array(3 * n).fill(0.7));
  b.index = buffer(gl, mesh.faces, gl.ELEMENT_ARRAY_BUFFER);
  r.mesh = mesh; r.edgeCount = 0;
  r.mode = image ? 0 : (mesh.colors ? 1 : 2);
  if (image) setTexture(r, image);
}
function setupGL(mesh, image) {
  const r = makeRenderer($("canvas")); state.main = r; state.gl = r.gl; state.buffers = r.buffers;
  uploadMesh(r, mesh, image); state.mode = r.mode;
}
function setTexture(r, image) {
  const gl = r.gl;
  if (!r.texture) r.texture = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, r.texture);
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

function pointPass(r, positions, colors, size, ring, bias = 0) {
  if (!positions.length) return;
  const gl = r.gl, p = r.pointProgram;
  gl.bindBuffer(gl.ARRAY_BUFFER, r.buffers.points); gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(positions.flat()), gl.DYNAMIC_DRAW);
  attribute(gl, p, "position", r.buffers.points, 3);
  gl.bindBuffer(gl.ARRAY_BUFFER, r.buffers.pointColors); gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(colors.flat()), gl.DYNAMIC_DRAW);
  attribute(gl, p, "color", r.buffers.pointColors, 4);
  gl.uniform1f(gl.getUniformLocation(p, "size"), size);
  gl.uniform1f(gl.getUniformLocation(p, "bias"), bias);
  gl.uniform1i(gl.getUniformLocation(p, "ring"), ring ? 1 : 0);
  gl.drawArrays(gl.POINTS, 0, positions.length);
}
function drawPoints(r, indices, size, alpha, ring) {
  pointPass(r, indices.map(i => state.lm.positions[i]), indices.map(i => [...(ring ? SELECTED_COLOR : landmarkColor(i)), alpha]), size, ring);
}

// Clear, size the canvas to its box, draw the mesh (and wireframe) of renderer r from camera cam.
function meshPass(r, cam) {
  const gl = r.gl, canvas = r.canvas, dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  gl.viewport(0, 0, w, h); gl.clearColor(0.12, 0.13, 0.15, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  const mvp = viewProjection(cam, canvas); r.mvp = mvp;
  gl.enable(gl.DEPTH_TEST);
  const p = r.meshProgram; gl.useProgram(p);
  attribute(gl, p, "position", r.buffers.position, 3); attribute(gl, p, "normal", r.buffers.normal, 3);
  attribute(gl, p, "uv", r.buffers.uv, 2); attribute(gl, p, "color", r.buffers.color, 3);
  gl.uniformMatrix4fv(gl.getUniformLocation(p, "mvp"), false, new Float32Array(mvp));
  gl.uniform3fv(gl.getUniformLocation(p, "eye"), new Float32Array(eye(cam)));
  gl.uniform1i(gl.getUniformLocation(p, "mode"), state.showTexture ? r.mode : 2);
  if (r.texture) { gl.activeTexture(gl.TEXTURE0); gl.bindTexture(gl.TEXTURE_2D, r.texture); }
  gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, r.buffers.index);
  if (state.wireframe) { gl.enable(gl.POLYGON_OFFSET_FILL); gl.polygonOffset(1, 1); }   // lines win the depth test
  gl.drawElements(gl.TRIANGLES, r.mesh.index_count, gl.UNSIGNED_INT, 0);
  gl.disable(gl.POLYGON_OFFSET_FILL);
  if (state.wireframe) {
    if (!r.buffers.edges) {      // built on first use: three lines per triangle
      const f = r.mesh.faces, e = new Uint32Array(2 * f.length);
      for (let t = 0; t < f.length; t += 3) {
        const o = 2 * t; e[o] = f[t]; e[o + 1] = f[t + 1]; e[o + 2] = f[t + 1]; e[o + 3] = f[t + 2]; e[o + 4] = f[t + 2]; e[o + 5] = f[t];
      }
      r.buffers.edges = buffer(gl, e, gl.ELEMENT_ARRAY_BUFFER); r.edgeCount = e.length;
    }
    gl.uniform1i(gl.getUniformLocation(p, "mode"), 3);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, r.buffers.edges);
    gl.drawElements(gl.LINES, r.edgeCount, gl.UNSIGNED_INT, 0);
  }
  gl.useProgram(r.pointProgram);
  gl.uniformMatrix4fv(gl.getUniformLocation(r.pointProgram, "mvp"), false, new Float32Array(mvp));
  return mvp;
}

// Both views: the main one (the scan and its landmarks) and, when there is one, the side view.
function draw() { drawMain(); drawSide(); }
function drawMain() {
  const r = state.main, gl = r.gl, dpr = window.devicePixelRatio || 1;
  state.mvp = meshPass(r, state); state.edgeCount = r.edgeCount;
  // Points on top of the mesh; those the surface hides (server-side ray test) are drawn faint.
  gl.disable(gl.DEPTH_TEST); gl.enable(gl.BLEND); gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA);
  const all = state.lm.positions.map((_, i) => i).filter(i => state.lm.placed[i]);
  drawPoints(r, all.filter(i => !isVisible(i)), 7 * dpr, 0.25, false);
  drawPoints(r, all.filter(i => isVisible(i)), 9 * dpr, 1.0, false);
  if (state.selected >= 0 && state.lm.placed[state.selected]) drawPoints(r, [state.selected], 24 * dpr, 1.0, true);
  if (state.preview) pointPass(r, [state.preview], [[...SELECTED_COLOR, 1]], 24 * dpr, true);   // where a dragged landmark would go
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

// ---- the side view: the model (review) or a registered mesh with morph targets (preview) ----
// Linked (the default), it shares the main camera's rotation, zoom and panning: the model is moved
// onto the scan by the server (a similarity fit of the shared landmark names), so the same camera
// shows the same part of both faces. Unlinked, it keeps a camera of its own.
function sideCamera() {
  const s = state.side;
  if (!s.linked) return s.cam;
  return { yaw: state.yaw, pitch: state.pitch, distance: state.distance, center: state.center.map((c, k) => c + s.offset[k]) };
}
// The model's point with the selected landmark's name (-1: none, or no model shown).
function modelCorrespondence() {
  const s = state.side;
  if (!s || s.kind !== "model" || state.selected < 0) return -1;
  const m = s.meshes.model, j = m.landmark_names.indexOf(state.lm.names[state.selected]);
  return j >= 0 && m.landmark_positions[j] ? j : -1;
}
function sideFacing(cam, positions, normals) {       // model points facing the camera (the others are behind the head)
  const e = eye(cam);
  return positions.map((p, j) => !!p && (!normals || (normals[j][0] * (e[0] - p[0]) + normals[j][1] * (e[1] - p[1]) + normals[j][2] * (e[2] - p[2])) > 0));
}
function drawSide() {
  const s = state.side; if (!s || !s.kind) return;
  const r = s.renderer, gl = r.gl, dpr = window.devicePixelRatio || 1, cam = sideCamera();
  s.mvp = meshPass(r, cam); s.highlighted = -1;
  const layer = $("side-labels"); layer.replaceChildren();
  if (s.kind !== "model") return;
  const m = s.meshes.model, points = m.landmark_positions, facing = sideFacing(cam, points, m.landmark_normals);
  const shown = points.map((_, j) => j).filter(j => facing[j]);
  // The model's landmarks, hidden by the surface where it is in front of them (a depth test).
  gl.enable(gl.BLEND); gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA);
  pointPass(r, shown.map(j => points[j]), shown.map(() => [0.85, 0.88, 0.92, 1]), 7 * dpr, false, 0.006);
  gl.disable(gl.DEPTH_TEST);
  const j = modelCorrespondence();
  if (j >= 0) { pointPass(r, [points[j]], [[...SELECTED_COLOR, 1]], 24 * dpr, true); s.highlighted = j; }
  gl.disable(gl.BLEND);
  if (!state.labels) return;
  const rect = r.canvas.getBoundingClientRect();
  shown.forEach(k => {
    const [x, y] = screenOf(points[k], r);
    const label = document.createElement("span"); label.className = "label" + (k === j ? " highlighted" : ""); label.textContent = m.landmark_names[k];
    label.style.left = `${x - rect.left + 7}px`; label.style.top = `${y - rect.top - 7}px`; layer.appendChild(label);
  });
}
async function loadSideMesh(kind) {
  const [header, response] = await Promise.all([api(`/api/${kind}`), fetch(`/api/${kind}.bin`)]);
  if (!response.ok) throw new Error(`cannot load the ${kind}: ` + response.statusText);
  const mesh = parseMesh(header, await response.arrayBuffer());
  mesh.image = mesh.has_texture ? await loadTexture(`/api/${kind}-texture.jpg`) : null;
  if (kind === "preview") { mesh.base = mesh.positions.slice(); mesh.baseNormals = mesh.normals.slice(); mesh.weights = mesh.target_names.map(() => 0); }
  return mesh;
}
function showSide(kind) {
  const s = state.side; s.kind = kind; const mesh = s.meshes[kind];
  uploadMesh(s.renderer, mesh, mesh.image);
  // Linked: the same centre as the main view, shifted when this mesh lies elsewhere (a preview in another frame).
  const p = mesh.positions; const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < p.length; i += 3) for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], p[i + k]); hi[k] = Math.max(hi[k], p[i + k]); }
  const inside = state.home.every((c, k) => c > lo[k] - 20 && c < hi[k] + 20);
  s.offset = inside ? [0, 0, 0] : lo.map((v, k) => (v + hi[k]) / 2 - state.home[k]);
  s.cam = { ...sideCamera(), center: sideCamera().center.slice() };
  $("side-kind").value = kind; $("morph").hidden = kind !== "preview";
  $("side-name").textContent = kind === "model" ? `model: ${mesh.name}` + (mesh.fit.rms_mm !== null ? ` (fitted on ${mesh.fit.shared_names} points, ${mesh.fit.rms_mm.toFixed(1)} mm rms)` : " (not fitted: fewer than 3 shared names)")
                                                : `preview: ${mesh.name}`;
  if (kind === "preview") { renderMorph(); applyMorph(); }
  draw();
}
function setLinked(linked) {
  const s = state.side; if (!s) return;
  if (!linked) s.cam = { ...sideCamera(), center: sideCamera().center.slice() };   // unlinked: starts where it is
  s.linked = linked; $("link-cameras").checked = linked; draw();
}
// Morph preview: positions = base + sum of weight x displacement, normals recomputed.
function renderMorph() {
  const m = state.side.meshes.preview, select = $("morph-target");
  if (select.options.length !== m.target_names.length) {
    select.replaceChildren(...m.target_names.map((name, t) => new Option(name, String(t))));
  }
  const t = Number(select.value || 0); $("morph-weight").value = String(m.weights[t] ?? 0);
  $("morph-value").textContent = (m.weights[t] ?? 0).toFixed(2);
}
function applyMorph() {
  const m = state.side.meshes.preview, n = m.vertex_count, out = m.positions;
  out.set(m.base);
  m.weights.forEach((w, t) => { if (!w) return; const d = m.displacements.subarray(3 * n * t, 3 * n * (t + 1));
    for (let i = 0; i < 3 * n; i++) out[i] += w * d[i]; });
  const normals = m.weights.some(w => w) ? vertexNormals(out, m.faces, n) : m.baseNormals;
  m.normals.set(normals);
  if (state.side.kind !== "preview") return;
  const gl = state.side.renderer.gl, b = state.side.renderer.buffers;
  gl.bindBuffer(gl.ARRAY_BUFFER, b.position); gl.bufferData(gl.ARRAY_BUFFER, out, gl.DYNAMIC_DRAW);
  gl.bindBuffer(gl.ARRAY_BUFFER, b.normal); gl.bufferData(gl.ARRAY_BUFFER, m.normals, gl.DYNAMIC_DRAW);
}
function setMorphWeight(t, w) {
  const m = state.side.meshes.preview; m.weights[t] = Math.max(0, Math.min(1, w));
  $("morph-target").value = String(t); renderMorph(); applyMorph(); draw();
}
function vertexNormals(p, f, n) {      // area-weighted
  const out = new Float32Array(3 * n);
  for (let t = 0; t < f.length; t += 3) {
    const a = 3 * f[t], b = 3 * f[t + 1], c = 3 * f[t + 2];
    const ux = p[b] - p[a], uy = p[b + 1] - p[a + 1], uz = p[b + 2] - p[a + 2];
    const vx = p[c] - p[a], vy = p[c + 1] - p[a + 1], vz = p[c + 2] - p[a + 2];
    const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    for (const o of [a, b, c]) { out[o] += nx; out[o + 1] += ny; out[o + 2] += nz; }
  }
  for (let i = 0; i < 3 * n; i += 3) { const l = Math.hypot(out[i], out[i + 1], out[i + 2]) || 1; out[i] /= l; out[i + 1] /= l; out[i + 2] /= l; }
  return out;
}
// Fetched and decoded while the main view's full texture loads; on the GPU once that is there.
function fetchSide(mesh) {
  const kinds = ["model", "preview"].filter(kind => mesh[`has_${kind}`]);
  return Promise.all(kinds.map(kind => loadSideMesh(kind).then(m => [kind, m])));
}
async function setupSide(loading) {
  const loaded = await loading, kinds = loaded.map(([kind]) => kind);
  if (!kinds.length) return;
  $("side").hidden = false; drawMain();          // the main view narrows to half
  state.side = { kind: null, linked: true, offset: [0, 0, 0], cam: null, meshes: {}, highlighted: -1,
                 renderer: makeRenderer($("side-canvas")) };
  $("side-kind").hidden = kinds.length < 2;
  $("side-kind").replaceChildren(...kinds.map(kind => new Option(kind === "model" ? "model" : "morph preview", kind)));
  for (const [kind, m] of loaded) state.side.meshes[kind] = m;
  showSide(kinds[0]);
  const canvas = $("side-canvas");
  canvas.addEventListener("contextmenu", e => e.preventDefault());
  canvas.addEventListener("mousedown", e => { state.sideDrag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey }; e.preventDefault(); });
  window.addEventListener("mousemove", e => {
    const d = state.sideDrag; if (!d) return;
    const dx = e.clientX - d.x, dy = e.clientY - d.y; d.x = e.clientX; d.y = e.clientY;
    const s = state.side, cam = s.linked ? state : s.cam;
    if (d.pan) pan(dx, dy, cam, canvas);
    else { cam.yaw -= dx * 0.01; cam.pitch = Math.max(-1.4, Math.min(1.4, cam.pitch + dy * 0.01)); draw(); }
  });
  window.addEventListener("mouseup", () => { state.sideDrag = null; });
  canvas.addEventListener("wheel", e => { e.preventDefault(); const cam = state.side.linked ? state : state.side.cam;
    cam.distance *= Math.exp(e.deltaY * 0.001); draw(); }, { passive: false });
  $("link-cameras").onchange = e => { setLinked(e.target.checked); e.target.blur(); };
  $("side-kind").onchange = e => { showSide(e.target.value); e.target.blur(); };
  $("morph-target").onchange = e => { renderMorph(); e.target.blur(); };
  $("morph-weight").oninput = e => setMorphWeight(Number($("morph-target").value || 0), Number(e.target.value));
  $("morph-reset").onclick = () => { state.side.meshes.preview.weights.fill(0); renderMorph(); applyMorph(); draw(); };
  document.body.dataset.side = "1";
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
    const pin = document.createElement("span"); pin.className = "pin"; pin.textContent = lm.pinned[i] ? "pin" : "";   // (text: no emoji font needed)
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
  const j = modelCorrespondence();      // unlinked, the model view centres on its own point
  if (j >= 0 && centre && !state.side.linked) state.side.cam.center = state.side.meshes.model.landmark_positions[j].slice();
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
function screenOf(p, r = state.main) {
  const rect = r.canvas.getBoundingClientRect(), s = transform(r === state.main ? state.mvp : state.side.mvp, p);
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
function pan(dx, dy, cam = state, canvas = $("canvas")) {
  const m = lookAt(eye(cam), cam.center, [0, 1, 0]); const rect = canvas.getBoundingClientRect();
  const scale = 2 * cam.distance * Math.tan(HALF_FOV) / Math.min(rect.width, rect.height);   // mm per pixel at the centre
  const right = [m[0], m[4], m[8]], up = [m[1], m[5], m[9]];
  cam.center = cam.center.map((c, k) => c - (dx * right[k] - dy * up[k]) * scale); draw();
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
  return parseMesh(header, await response.arrayBuffer());
}
// The server's arrays: positions, normals, [uv], [colours], faces, [morph displacements] (see server.py).
function parseMesh(header, buf) {
  const n = header.vertex_count; let offset = 0;
  const take = (Type, count) => { const a = new Type(buf, offset, count); offset += count * 4; return a; };
  const mesh = { ...header, positions: take(Float32Array, 3 * n), normals: take(Float32Array, 3 * n),
                 uv: header.has_uv ? take(Float32Array, 2 * n) : null, colors: header.has_colors ? take(Float32Array, 3 * n) : null,
                 faces: take(Uint32Array, header.index_count) };
  if (header.target_names) mesh.displacements = take(Float32Array, 3 * n * header.target_names.length);
  return mesh;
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
    else if (k === "k" && state.side) setLinked(!state.side.linked);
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
  const side = fetchSide(mesh); side.catch(() => {});     // (its error is reported below)
  if (mesh.has_texture) {
    const full = await loadTexture("/api/texture.jpg");
    setTexture(state.main, full); draw(); mark("full_texture"); document.body.dataset.fullTexture = "1";
  }
  // The model or preview beside the scan, once the scan is fully there.
  try { await setupSide(side); mark("side"); }
  catch (err) { status("Error loading the side view: " + err.message); window.faceregError = err.message; }
}
main().catch(err => { status("Error: " + err.message); window.faceregError = err.message; });
