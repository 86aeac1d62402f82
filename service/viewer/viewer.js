// OrbitGrasp viewer: a cloud, its grasps and a per-point quality heat map in 3-D.
//
// The cloud comes from an uploaded .npy / .ply file, a simulator scene (api/scene) or a
// synthetic example; it is sent to this service's POST /v1/grasps as raw float32 with
// return_point_quality=true, and the answer is drawn: the preprocessed cloud coloured by
// point quality (grey: no prediction) or by height, and each grasp as a gripper outline in
// the hand frame of orbitgrasp.model.grasp (z = approach, y = closing, origin = TCP),
// coloured by quality. All URLs are relative: nothing is fetched from anywhere else.
//
// URL parameters: demo=synthetic (with format=npy|ply: through the upload parsers) or
// demo=scene (with scene=pile|packed, seed=N); top_k, min_quality, num_centers; camera
// (x,y,z), table_height and workspace (x0,y0,z0,x1,y1,z1) fill the cloud's inputs, which
// every detection reads (a scene or the synthetic example fills them with its own).
// When a cloud has been drawn, <body> gets data-state="rendered", data-points,
// data-grasps, data-nonblank (canvas pixels that differ from the background), data-query
// (the options sent) and data-funnel (the answer's stage counts, JSON).

import * as THREE from "three";
import { OrbitControls } from "./vendor/OrbitControls.js";

const BACKGROUND = 0x1d2026;
const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const body = document.body;

// Gripper dimensions (metres); replaced by the server's (api/config) at start-up.
let gripper = { max_opening: 0.08, finger_depth: 0.05, tip_ahead_of_tcp: 0.0097, tcp_to_hand_origin: 0.1025 };

const state = {
  input: null, // { points: Float32Array (N*3), camera: [x,y,z] | null, extra: {...}, name }
  result: null, // the /v1/grasps answer, decoded
  selected: -1,
};

// ------------------------------------------------------------------ three.js
const canvas = $("view");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
const scene = new THREE.Scene();
scene.background = new THREE.Color(BACKGROUND);
const camera = new THREE.PerspectiveCamera(45, 1, 0.002, 50);
camera.up.set(0, 0, 1);
const controls = new OrbitControls(camera, canvas);
controls.addEventListener("change", render);
const content = new THREE.Group();
scene.add(content);
scene.add(new THREE.AxesHelper(0.05));

function render() {
  renderer.render(scene, camera);
}

function resize() {
  const { clientWidth: w, clientHeight: h } = canvas.parentElement;
  if (!w || !h) return;
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  render();
}
new ResizeObserver(resize).observe(canvas.parentElement);

function nonBlankPixels() {
  const gl = renderer.getContext();
  const w = gl.drawingBufferWidth;
  const h = gl.drawingBufferHeight;
  const pixels = new Uint8Array(w * h * 4);
  gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, pixels);
  const ref = [(BACKGROUND >> 16) & 255, (BACKGROUND >> 8) & 255, BACKGROUND & 255]; // sRGB, as displayed
  let count = 0;
  for (let i = 0; i < pixels.length; i += 4) {
    if (Math.abs(pixels[i] - ref[0]) + Math.abs(pixels[i + 1] - ref[1]) + Math.abs(pixels[i + 2] - ref[2]) > 12) count++;
  }
  return count;
}

// ------------------------------------------------------------------ colours
// Grasp quality: red - yellow - green over [0, 1]; point quality: a dark-to-bright heat map.
const GRASP_STOPS = [[0.84, 0.19, 0.15], [1.0, 1.0, 0.75], [0.10, 0.60, 0.31]];
const HEAT_STOPS = [[0.25, 0.3, 0.75], [0.65, 0.3, 0.65], [0.95, 0.45, 0.2], [0.99, 0.95, 0.6]];
const HEIGHT_STOPS = [[0.35, 0.38, 0.45], [0.65, 0.8, 0.95]];
const NO_VALUE = [0.45, 0.45, 0.45];
const SELECTED = new THREE.Color(0x4da3ff);

function ramp(stops, t) {
  const x = Math.min(Math.max(Number.isFinite(t) ? t : 0, 0), 1) * (stops.length - 1);
  const i = Math.min(Math.floor(x), stops.length - 2);
  const f = x - i;
  return stops[i].map((a, k) => a + (stops[i + 1][k] - a) * f);
}

// Vertex colours are in three.js's linear working space; the ramps are written in sRGB.
const scratch = new THREE.Color();
function linear(rgb) {
  scratch.setRGB(rgb[0], rgb[1], rgb[2], THREE.SRGBColorSpace);
  return [scratch.r, scratch.g, scratch.b];
}

function css(rgb) {
  return `rgb(${rgb.map((c) => Math.round(c * 255)).join(",")})`;
}

const TICKS = [0, 0.25, 0.5, 0.75, 1];

// The colour bar and its tick labels: label(t) for t in TICKS (t: position along the bar).
function legend(stops, title, label) {
  const steps = TICKS.map((t) => `${css(ramp(stops, t))} ${t * 100}%`).join(", ");
  $("legend").style.background = `linear-gradient(to right, ${steps})`;
  $("legend").title = title;
  $("legend-ticks").replaceChildren(...TICKS.map((t) => {
    const tick = document.createElement("span");
    tick.style.left = `${t * 100}%`;
    tick.textContent = label(t);
    return tick;
  }));
}

// ------------------------------------------------------------------ file readers
const NPY_MAGIC = [0x93, 0x4e, 0x55, 0x4d, 0x50, 0x59]; // \x93NUMPY

// A .npy of float32 / float64 (N, >=3), C or Fortran order -> Float32Array of N*3.
export function parseNpy(buffer) {
  const bytes = new Uint8Array(buffer);
  if (!NPY_MAGIC.every((b, i) => bytes[i] === b)) throw new Error("not a .npy file");
  const view = new DataView(buffer);
  const major = bytes[6];
  const headerLength = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder("latin1").decode(bytes.subarray(start, start + headerLength));
  const descr = /'descr':\s*'([<>|=]?)([fi])(\d)'/.exec(header);
  const shape = /'shape':\s*\((\d+),\s*(\d+)\s*,?\s*\)/.exec(header);
  if (!descr || descr[2] !== "f" || !["4", "8"].includes(descr[3])) throw new Error(".npy: expected float32 or float64");
  if (!shape) throw new Error(".npy: expected a 2-D array (N, 3)");
  const fortran = /'fortran_order':\s*True/.test(header);
  const little = descr[1] !== ">";
  const size = Number(descr[3]);
  const n = Number(shape[1]);
  const cols = Number(shape[2]);
  if (cols < 3) throw new Error(`.npy: expected at least 3 columns, got ${cols}`);
  const offset = start + headerLength;
  if (offset + n * cols * size > buffer.byteLength) throw new Error(".npy: the file is shorter than its header says");
  const out = new Float32Array(n * 3);
  for (let i = 0; i < n; i++) {
    for (let k = 0; k < 3; k++) {
      const at = offset + size * (fortran ? k * n + i : i * cols + k);
      out[3 * i + k] = size === 4 ? view.getFloat32(at, little) : view.getFloat64(at, little);
    }
  }
  return out;
}

const PLY_TYPES = {
  char: ["Int8", 1], int8: ["Int8", 1], uchar: ["Uint8", 1], uint8: ["Uint8", 1],
  short: ["Int16", 2], int16: ["Int16", 2], ushort: ["Uint16", 2], uint16: ["Uint16", 2],
  int: ["Int32", 4], int32: ["Int32", 4], uint: ["Uint32", 4], uint32: ["Uint32", 4],
  float: ["Float32", 4], float32: ["Float32", 4], double: ["Float64", 8], float64: ["Float64", 8],
};

// A .ply whose first element is "vertex" with scalar x, y, z (ascii or binary) -> Float32Array.
export function parsePly(buffer) {
  const bytes = new Uint8Array(buffer);
  const head = new TextDecoder("latin1").decode(bytes.subarray(0, Math.min(bytes.length, 65536)));
  const end = head.indexOf("end_header");
  if (!head.startsWith("ply") || end < 0) throw new Error("not a PLY file");
  const lines = head.slice(0, end).split(/\r?\n/).map((l) => l.trim().split(/\s+/));
  const format = (lines.find((l) => l[0] === "format") || [])[1];
  const items = lines.filter((l) => l[0] === "element" || l[0] === "property");
  if (!items.length || items[0][1] !== "vertex") throw new Error("PLY: the first element must be 'vertex'");
  const n = Number(items[0][2]);
  const props = [];
  for (const item of items.slice(1)) {
    if (item[0] === "element") break;
    if (item[1] === "list" || !PLY_TYPES[item[1]]) throw new Error(`PLY: unsupported vertex property ${item.join(" ")}`);
    props.push({ name: item[2], type: PLY_TYPES[item[1]] });
  }
  const index = ["x", "y", "z"].map((c) => props.findIndex((p) => p.name === c));
  if (index.includes(-1)) throw new Error("PLY: the vertices need x, y and z");
  let dataStart = head.indexOf("\n", end) + 1;
  const out = new Float32Array(n * 3);
  if (format === "ascii") {
    const rows = new TextDecoder("latin1").decode(bytes.subarray(dataStart)).split("\n");
    for (let i = 0; i < n; i++) {
      const v = rows[i].trim().split(/\s+/);
      for (let k = 0; k < 3; k++) out[3 * i + k] = Number(v[index[k]]);
    }
  } else if (format === "binary_little_endian" || format === "binary_big_endian") {
    const little = format === "binary_little_endian";
    const view = new DataView(buffer);
    const offsets = [];
    let stride = 0;
    for (const p of props) { offsets.push(stride); stride += p.type[1]; }
    if (dataStart + n * stride > buffer.byteLength) throw new Error("PLY: the file is shorter than its header says");
    for (let i = 0; i < n; i++) {
      for (let k = 0; k < 3; k++) {
        const p = props[index[k]];
        out[3 * i + k] = view[`get${p.type[0]}`](dataStart + i * stride + offsets[index[k]], little);
      }
    }
  } else {
    throw new Error(`PLY: unsupported format ${format}`);
  }
  return out;
}

function decodeArray(payload) {
  // Float32Array body of the service: {dtype: "<f4", shape, data: base64}.
  const raw = atob(payload.data);
  const bytes = new Uint8Array(raw.length);
  for (let i = 0; i < raw.length; i++) bytes[i] = raw.charCodeAt(i);
  return { values: new Float32Array(bytes.buffer), shape: payload.shape };
}

// ------------------------------------------------------------------ synthetic example
// A table with a box and a cylinder, the surfaces a camera at SYNTHETIC_CAMERA sees.
const SYNTHETIC_CAMERA = [0.5, -0.2, 0.5];

function syntheticCloud() {
  const pts = [];
  const table = 0.05;
  const step = 0.004;
  const box = { x: [0.12, 0.18], y: [0.1, 0.14], top: table + 0.07 };
  const cyl = { x: 0.2, y: 0.22, r: 0.025, top: table + 0.1 };
  for (let x = 0; x <= 0.3; x += step) {
    for (let y = 0; y <= 0.3; y += step) {
      const inBox = x >= box.x[0] && x <= box.x[1] && y >= box.y[0] && y <= box.y[1];
      if (!inBox && Math.hypot(x - cyl.x, y - cyl.y) > cyl.r) pts.push([x, y, table]);
    }
  }
  const s = 0.003;
  for (let x = box.x[0]; x <= box.x[1]; x += s) for (let y = box.y[0]; y <= box.y[1]; y += s) pts.push([x, y, box.top]);
  for (let z = table + s; z < box.top; z += s) {
    for (let y = box.y[0]; y <= box.y[1]; y += s) pts.push([box.x[1], y, z]); // faces +x (towards the camera)
    for (let x = box.x[0]; x <= box.x[1]; x += s) pts.push([x, box.y[0], z]); // faces -y
  }
  for (let a = -Math.PI; a < Math.PI; a += s / cyl.r) {
    const c = [Math.cos(a), Math.sin(a)];
    if (c[0] * 1 + c[1] * -1 < 0) continue; // the half that faces the camera
    for (let z = table + s; z < cyl.top; z += s) pts.push([cyl.x + cyl.r * c[0], cyl.y + cyl.r * c[1], z]);
  }
  for (let x = -cyl.r; x <= cyl.r; x += s) {
    for (let y = -cyl.r; y <= cyl.r; y += s) if (Math.hypot(x, y) <= cyl.r) pts.push([cyl.x + x, cyl.y + y, cyl.top]);
  }
  return new Float32Array(pts.flat());
}

// The synthetic cloud as the bytes of a file, to go through the same readers as an upload.
function asNpy(points) {
  const header = `{'descr': '<f8', 'fortran_order': False, 'shape': (${points.length / 3}, 3), }`;
  const padded = header + " ".repeat(63 - ((10 + header.length) % 64)) + "\n";
  const buffer = new ArrayBuffer(10 + padded.length + points.length * 8);
  const bytes = new Uint8Array(buffer);
  bytes.set([...NPY_MAGIC, 1, 0]);
  new DataView(buffer).setUint16(8, padded.length, true);
  bytes.set(new TextEncoder().encode(padded), 10);
  new Float64Array(buffer, 10 + padded.length).set(points);
  return buffer;
}

function asPly(points) {
  const n = points.length / 3;
  const header = `ply\nformat binary_little_endian 1.0\nelement vertex ${n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n`;
  const head = new TextEncoder().encode(header);
  const buffer = new ArrayBuffer(head.length + points.length * 4);
  new Uint8Array(buffer).set(head);
  new Uint8Array(buffer, head.length).set(new Uint8Array(points.buffer, points.byteOffset, points.byteLength));
  return buffer;
}

// ------------------------------------------------------------------ service calls
function authHeaders() {
  const token = $("token").value.trim();
  return token ? { Authorization: `Bearer ${token}` } : {};
}

async function failure(response) {
  let detail = response.statusText;
  try { detail = (await response.json()).detail || detail; } catch { /* not JSON */ }
  return new Error(`${response.status}: ${detail}`);
}

// The numbers of a comma-separated input (count of them), or null when it is empty.
function vectorInput(id, count, what) {
  const text = $(id).value.trim();
  if (!text) return null;
  const values = text.split(/[\s,]+/).map(Number);
  if (values.length !== count || values.some((v) => !Number.isFinite(v))) {
    throw new Error(`${what}: expected ${count} comma-separated numbers, got "${text}"`);
  }
  return values;
}

// Camera, table and workspace of the next detection, from the inputs.
function cloudOptions() {
  const camera = vectorInput("camera", 3, "camera");
  const workspace = vectorInput("workspace", 6, "workspace");
  if (workspace && workspace.slice(0, 3).some((v, k) => v > workspace[k + 3])) {
    throw new Error("workspace: the lower corner (x0,y0,z0) exceeds the upper corner (x1,y1,z1)");
  }
  const table = $("table-height").value.trim();
  if (table && !Number.isFinite(Number(table))) throw new Error(`table height: not a number: "${table}"`);
  return { camera, workspace, table_height: table ? Number(table) : null };
}

// Show a cloud's own camera, table and workspace in the inputs.
function fillCloudOptions({ camera, table_height: table, workspace }) {
  const fmt = (v) => String(Number(v.toFixed(4)));
  $("camera").value = camera ? camera.map(fmt).join(",") : "";
  $("table-height").value = table != null ? fmt(table) : "";
  $("workspace").value = workspace ? [...workspace.lower, ...workspace.upper].map(fmt).join(",") : "";
}

async function detect(input) {
  const q = new URLSearchParams({ return_point_quality: "true", array_format: "base64" });
  const options = { top_k: $("top-k").value, min_quality: $("min-quality").value, num_centers: $("num-centers").value };
  for (const [k, v] of Object.entries(options)) if (v !== "") q.set(k, v);
  const { camera: cam, workspace, table_height: table } = cloudOptions();
  if (cam) q.set("camera_position", cam.join(","));
  if (table != null) q.set("table_height", String(table));
  if (workspace) q.set("workspace", workspace.join(","));
  body.dataset.query = q.toString();
  const response = await fetch(`../v1/grasps?${q}`, {
    method: "POST",
    headers: { "Content-Type": "application/octet-stream", ...authHeaders() },
    body: input.points,
  });
  if (!response.ok) throw await failure(response);
  const answer = await response.json();
  const cloud = answer.cloud_points ? decodeArray(answer.cloud_points).values : input.points;
  const quality = answer.point_quality ? decodeArray(answer.point_quality).values : null;
  return {
    grasps: answer.grasps, cloud, quality, model: answer.model, timing: answer.timing, table: answer.table,
    funnel: answer.funnel || null, camera: cam,
  };
}

// ------------------------------------------------------------------ drawing
function clearContent() {
  for (const child of [...content.children]) {
    content.remove(child);
    child.geometry.dispose();
    child.material.dispose();
  }
}

function colorBy() {
  return document.querySelector("input[name=color-by]:checked").value;
}

function pointColors(points, quality) {
  const n = points.length / 3;
  const colors = new Float32Array(points.length);
  let zmin = Infinity;
  let zmax = -Infinity;
  for (let i = 0; i < n; i++) { zmin = Math.min(zmin, points[3 * i + 2]); zmax = Math.max(zmax, points[3 * i + 2]); }
  const byQuality = colorBy() === "quality" && quality;
  if (byQuality) legend(HEAT_STOPS, "best grasp quality per point (grey: not predicted)", (t) => t.toFixed(2));
  else legend(HEIGHT_STOPS, "height z, cm", (t) => `${(100 * (zmin + t * (zmax - zmin))).toFixed(1)} cm`);
  for (let i = 0; i < n; i++) {
    let rgb;
    if (byQuality) rgb = Number.isNaN(quality[i]) ? NO_VALUE : ramp(HEAT_STOPS, quality[i]);
    else rgb = ramp(HEIGHT_STOPS, (points[3 * i + 2] - zmin) / Math.max(zmax - zmin, 1e-9));
    colors.set(linear(rgb), 3 * i);
  }
  return colors;
}

// Gripper outline of one grasp (row-major 4x4 pose): fingers, palm and stem, 8 vertices.
function outline(pose, width) {
  const tip = gripper.tip_ahead_of_tcp;
  const root = tip - gripper.finger_depth;
  const h = (width || gripper.max_opening) / 2;
  const local = [
    [0, -h, tip], [0, -h, root], [0, h, tip], [0, h, root],
    [0, -h, root], [0, h, root], [0, 0, root], [0, 0, -gripper.tcp_to_hand_origin],
  ];
  return local.map(([x, y, z]) => [0, 1, 2].map((r) => pose[r][0] * x + pose[r][1] * y + pose[r][2] * z + pose[r][3]));
}

function graspLines(grasps, colorOf) {
  const positions = [];
  const colors = [];
  grasps.forEach((g, i) => {
    const c = colorOf(g, i);
    for (const v of outline(g.pose, g.width)) { positions.push(...v); colors.push(...c); }
  });
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.Float32BufferAttribute(positions, 3));
  geometry.setAttribute("color", new THREE.Float32BufferAttribute(colors, 3));
  return new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ vertexColors: true, depthTest: false }));
}

function frame(points, cameraPosition) {
  const box = new THREE.Box3().setFromArray(points);
  const centre = box.getCenter(new THREE.Vector3());
  const radius = Math.max(box.getSize(new THREE.Vector3()).length() / 2, 0.05);
  const from = cameraPosition ? new THREE.Vector3(...cameraPosition).sub(centre) : new THREE.Vector3(1, -1.2, 1.1);
  if (from.lengthSq() < 1e-12) from.set(1, -1.2, 1.1);
  camera.position.copy(centre).add(from.normalize().multiplyScalar(radius * 2.6));
  camera.near = radius / 100;
  camera.far = radius * 50;
  camera.updateProjectionMatrix();
  controls.target.copy(centre);
  controls.update();
}

function draw({ reframe = false } = {}) {
  clearContent();
  const input = state.input;
  const result = state.result;
  const points = result ? result.cloud : input.points;
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.Float32BufferAttribute(points, 3));
  geometry.setAttribute("color", new THREE.Float32BufferAttribute(pointColors(points, result && result.quality), 3));
  const size = Math.max(0.0015, 0.004 * Math.sqrt(20000 / Math.max(points.length / 3, 1)));
  content.add(new THREE.Points(geometry, new THREE.PointsMaterial({ size: Math.min(size, 0.006), vertexColors: true })));
  const grasps = result ? result.grasps : [];
  if (grasps.length) {
    content.add(graspLines(grasps, (g) => linear(ramp(GRASP_STOPS, g.quality))));
    if (state.selected >= 0) content.add(graspLines([grasps[state.selected]], () => SELECTED.toArray()));
  }
  if (reframe) frame(points, (result && result.camera) || input.camera);
  resize();
  render();
  body.dataset.points = String(points.length / 3);
  body.dataset.grasps = String(grasps.length);
  body.dataset.nonblank = String(nonBlankPixels());
}

function listGrasps(grasps) {
  const rows = $("grasps").tBodies[0];
  rows.replaceChildren();
  $("grasp-count").textContent = `(${grasps.length})`;
  grasps.forEach((g, i) => {
    const tr = rows.insertRow();
    const down = (Math.acos(Math.min(Math.max(-g.pose[2][2], -1), 1)) * 180) / Math.PI;
    const swatch = `<span class="swatch" style="background:${css(ramp(GRASP_STOPS, g.quality))}"></span>`;
    tr.innerHTML = `<td>${i + 1}</td><td>${swatch}${g.quality.toFixed(3)}</td>` +
      `<td>${g.position.map((v) => (100 * v).toFixed(1)).join(", ")}</td><td>${down.toFixed(0)}&deg;</td>`;
    tr.addEventListener("click", () => select(i));
  });
}

function select(i) {
  state.selected = state.selected === i ? -1 : i;
  [...$("grasps").tBodies[0].rows].forEach((tr, k) => tr.classList.toggle("selected", k === state.selected));
  draw();
}

// Why an answer has no grasps: the first stage of its funnel that left nothing.
const STAGE_HINTS = {
  points: "preprocessing removed every point (check the workspace)",
  candidates: "no point was predicted for (check the table height and that z is up)",
  approach: "every approach direction was filtered out (is z up?)",
  table: "every grasp's fingers reach below the table (check the table height)",
  target: "no candidate lies on the target",
  quality: "nothing reached the minimum quality (lower it, or give the camera)",
  collision: "every grasp's hand meets the cloud or the table",
};

function whyEmpty(result) {
  if (result.grasps.length || !result.funnel) return "";
  const stages = Object.entries(result.funnel);
  const empty = stages.find(([, n]) => n === 0);
  const counts = stages.map(([k, n]) => `${k} ${n}`).join(" → ");
  return `\nno grasps: ${empty ? STAGE_HINTS[empty[0]] || `${empty[0]} left nothing` : "none returned"}\n${counts}`;
}

function status(text, kind) {
  $("status").textContent = text;
  body.dataset.state = kind;
}

// ------------------------------------------------------------------ flow
async function show(input) {
  state.input = input;
  state.result = null;
  state.selected = -1;
  listGrasps([]);
  draw({ reframe: true });
  $("detect").disabled = false;
  await runDetection();
}

async function runDetection() {
  const input = state.input;
  status(`${input.name}: ${input.points.length / 3} points; detecting…`, "detecting");
  try {
    const t0 = performance.now();
    state.result = await detect(input);
    state.selected = -1;
    listGrasps(state.result.grasps);
    draw();
    const seconds = ((performance.now() - t0) / 1000).toFixed(2);
    const { model, funnel, table } = state.result;
    body.dataset.funnel = JSON.stringify(funnel);
    body.dataset.table = table ? `${table.source} ${table.height}` : "";
    status(
      `${input.name}: ${input.points.length / 3} points, ${state.result.cloud.length / 3} after preprocessing, ` +
        `${state.result.grasps.length} grasps in ${seconds} s\nmodel ${model.name}${model.trained ? "" : " (untrained)"}` +
        (table ? `; table z = ${table.height.toFixed(3)} (${table.source})` : "") + whyEmpty(state.result),
      "rendered",
    );
  } catch (err) {
    status(`${input.name}: ${err.message}`, "error");
    body.dataset.error = err.message;
  }
}

// An uploaded file: detected with the camera, table and workspace typed in the inputs.
async function loadFile(name, buffer) {
  const lower = name.toLowerCase();
  const points = lower.endsWith(".ply") ? parsePly(buffer) : parseNpy(buffer);
  if (!points.length) throw new Error(`${name}: no points`);
  await show({ name, points, camera: cloudOptions().camera, extra: {} });
}

// The scene drop-down and seed show the scene on display.
function reflectScene(kind, seed) {
  const select = $("scene-kind");
  select.value = kind;
  for (const option of select.options) option.toggleAttribute("selected", option.value === kind);
  $("scene-seed").value = String(seed);
  $("scene-seed").setAttribute("value", String(seed));
  body.dataset.scene = `${kind} ${seed}`;
}

async function loadScene(kind, seed) {
  status(`simulating a ${kind} scene (seed ${seed})…`, "loading");
  const response = await fetch(`api/scene?${new URLSearchParams({ scene: kind, seed })}`, { headers: authHeaders() });
  if (!response.ok) throw await failure(response);
  const s = await response.json();
  const points = decodeArray(s.points).values;
  reflectScene(s.scene, s.seed);
  fillCloudOptions({ camera: s.camera_position, table_height: s.table_height, workspace: s.workspace });
  await show({
    name: `${s.scene} scene, seed ${s.seed} (${s.objects} objects)`,
    points,
    camera: s.camera_position,
    extra: { table_height: s.table_height, workspace: s.workspace },
  });
}

async function loadSynthetic(format) {
  const points = syntheticCloud();
  if (format === "npy") return loadFile("synthetic.npy", asNpy(points));
  if (format === "ply") return loadFile("synthetic.ply", asPly(points));
  fillCloudOptions({ camera: SYNTHETIC_CAMERA, table_height: 0.05, workspace: null });
  return show({ name: "synthetic example", points, camera: SYNTHETIC_CAMERA, extra: { table_height: 0.05 } });
}

function guarded(task) {
  return async (...args) => {
    try {
      await task(...args);
    } catch (err) {
      status(err.message, "error");
      body.dataset.error = err.message;
    }
  };
}

async function start() {
  const fromUrl = [
    ["top_k", "top-k"], ["min_quality", "min-quality"], ["num_centers", "num-centers"],
    ["camera", "camera"], ["table_height", "table-height"], ["workspace", "workspace"],
  ];
  for (const [param, id] of fromUrl) if (params.has(param)) $(id).value = params.get(param);
  try {
    const response = await fetch("api/config", { headers: authHeaders() });
    if (response.ok) {
      const config = await response.json();
      gripper = config.gripper;
      if (!config.scenes) {
        $("scene-load").disabled = true;
        $("scene-load").title = "the server has no simulator (pip install 'orbitgrasp[sim]')";
      }
    }
  } catch { /* keep the built-in dimensions */ }

  $("file").addEventListener("change", guarded(async (e) => {
    const file = e.target.files[0];
    if (file) await loadFile(file.name, await file.arrayBuffer());
  }));
  canvas.addEventListener("dragover", (e) => e.preventDefault());
  canvas.addEventListener("drop", guarded(async (e) => {
    e.preventDefault();
    const file = e.dataTransfer.files[0];
    if (file) await loadFile(file.name, await file.arrayBuffer());
  }));
  $("scene-load").addEventListener("click", guarded(() => loadScene($("scene-kind").value, $("scene-seed").value || 0)));
  $("synthetic").addEventListener("click", guarded(() => loadSynthetic(null)));
  $("detect").addEventListener("click", guarded(runDetection));
  for (const radio of document.querySelectorAll("input[name=color-by]")) {
    radio.addEventListener("change", () => state.input && draw());
  }

  const demo = params.get("demo");
  if (demo === "synthetic") await guarded(loadSynthetic)(params.get("format"));
  else if (demo === "scene") await guarded(loadScene)(params.get("scene") || "packed", params.get("seed") || 0);
  else status("Load a cloud: try a demo above, upload a file (with its camera, table and workspace), " +
    "simulate a scene or try the synthetic example.", "ready");
}

resize();
start();
