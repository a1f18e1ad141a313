// palpate touch page: renders the dual model as a skinned mesh (one bone per particle,
// bones siblings) and sends touches, pins and cuts to the bridge over a WebSocket.
// Wire format: touch_bridge/protocol.py (and docs/touch_page.md).  Each capability beyond
// pull / pin / cut has its own module: structures.js (the structure panel), clip.js (clip
// planes and their caps), measure.js (distances), slices.js (the image), xr.js (VR),
// anchors.js (where the sim holds the heart); surface.js skins the surface on the CPU for the
// page's own picks.
import * as THREE from 'three';
import { AnchorDots } from './anchors.js';
import { Clipping, parseCaps } from './clip.js';
import { Measurements } from './measure.js';
import { Slices } from './slices.js';
import { Structures, parseStructures } from './structures.js';
import { Surface } from './surface.js';
import { XR } from './xr.js';

const MODEL_MAGIC = 0x4d504c50; // "PLPM" read as little-endian u32
const POSE_MAGIC = 0x50504c50;  // "PLPP"
const STRUCTURES_MAGIC = 0x53504c50; // "PLPS"
const CAP_MAGIC = 0x43504c50;   // "PLPC"
const TAP_PX = 24;              // a pin within this many pixels of a tap is hit
const CUT_STEP_PX = 3;          // stroke sampling on screen

const query = new URLSearchParams(location.search);
const token = query.get('token');
const session = Math.random().toString(36).slice(2, 8);

const canvas = document.getElementById('view');
const overlay = document.getElementById('overlay');
const ink = overlay.getContext('2d');
const statusBox = document.getElementById('status');

// -- scene -------------------------------------------------------------------------------------
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x101418);
const camera = new THREE.PerspectiveCamera(45, 1, 0.001, 100);
camera.up.set(0, 0, 1); // model frame: +Z is up (superior); xr.js hangs the camera under its rig
scene.add(new THREE.HemisphereLight(0xffffff, 0x303040, 1.6));
const keyLight = new THREE.DirectionalLight(0xffffff, 1.8);
keyLight.position.set(0.4, 0.6, 1.0);
camera.add(keyLight);
camera.add(keyLight.target);
keyLight.target.position.set(0, 0, -1);

const view = { target: new THREE.Vector3(), radius: 0.3, azimuth: -Math.PI / 2, elevation: 0.2, size: 0.05 };

function placeCamera() {
  const c = Math.cos(view.elevation);
  camera.position.set(
    view.target.x + view.radius * c * Math.cos(view.azimuth),
    view.target.y + view.radius * c * Math.sin(view.azimuth),
    view.target.z + view.radius * Math.sin(view.elevation));
  camera.lookAt(view.target);
  camera.near = Math.max(view.size * 0.01, view.radius - 20 * view.size) * 0.5;
  camera.far = view.radius + 20 * view.size;
  camera.updateProjectionMatrix();
  camera.updateMatrixWorld();
}

function fitView() {
  if (!model) return;
  const geometry = model.geometry;
  if (!geometry.boundingBox) geometry.computeBoundingBox();
  const sphere = geometry.boundingBox.getBoundingSphere(new THREE.Sphere());
  view.target.copy(sphere.center);
  view.size = Math.max(sphere.radius, 1e-4);
  const half = Math.min(camera.fov, 2 * THREE.MathUtils.radToDeg(Math.atan(Math.tan(THREE.MathUtils.degToRad(camera.fov / 2)) * camera.aspect))) / 2;
  view.radius = 1.1 * view.size / Math.sin(THREE.MathUtils.degToRad(half));
  view.azimuth = -Math.PI / 2;
  view.elevation = 0.2;
  placeCamera();
}

// -- materials ---------------------------------------------------------------------------------
const ui = {
  mode: 'pull',
  shader: document.getElementById('shader'),
  transparent: document.getElementById('transparent'),
  particles: document.getElementById('show-particles'),
};

const panel = {
  structures: document.getElementById('structure-list'),
  planes: document.getElementById('plane-list'),
  measurements: document.getElementById('measure-list'),
};
const structures = new Structures(panel.structures, () => { applyLook(); clip.recolour(); sendView(); });
const clip = new Clipping({ scene, list: panel.planes, structures, sendView: () => sendView(), model: () => model });
const measure = new Measurements({ scene, list: panel.measurements, labels: document.getElementById('labels'),
                                   project: (p) => project(p), storage: storageOrNull() });

const slices = new Slices({
  scene, controls: document.getElementById('image-controls'), section: document.getElementById('image-section'),
  surface: () => (model ? model.surface : null), faceShown: (f) => structures.faceShown(f),
  colourOfFace: (f) => (structures.table[structures.faces[f]] || structures.table[0]).color,
  heartBox: () => (model ? model.geometry.boundingBox : null),
});

const simAnchors = new AnchorDots({ scene }); // the sim's anchors ("anchor" in this file is a material point)

function storageOrNull() {
  try { return window.localStorage; } catch { return null; } // a sandboxed page has none
}

// One material per structure row: its opacity, the see-through look, the rest-frame clip planes.
function makeMaterial(row) {
  const kind = ui.shader.value;
  let material;
  if (kind === 'normals') material = new THREE.MeshNormalMaterial();
  else if (kind === 'wire') material = new THREE.MeshBasicMaterial({ color: 0xe8a09a, wireframe: true });
  else if (model && model.labelled) {
    // structures coloured by their labels (the model file's structure table)
    material = new THREE.MeshStandardMaterial({ color: 0xffffff, vertexColors: true, roughness: 0.55, metalness: 0.0, flatShading: kind === 'flat' });
  } else material = new THREE.MeshStandardMaterial({ color: 0xc4524a, roughness: 0.55, metalness: 0.0, flatShading: kind === 'flat' });
  material.side = THREE.DoubleSide;
  const opacity = Math.min(structures.opacityOfRow(row), ui.transparent.checked ? 0.35 : 1);
  if (opacity < 1) {
    material.transparent = true;
    material.opacity = opacity;
    material.depthWrite = false;
  }
  return clip.clipMaterial(material);
}

function applyLook() {
  if (!model) return;
  for (const mesh of model.meshes) {
    mesh.material.dispose();
    mesh.material = makeMaterial(mesh.userData.row);
    mesh.visible = structures.visibleRow(mesh.userData.row);
  }
  const show = ui.particles.checked || ui.transparent.checked;
  model.points.visible = show;
  model.lines.visible = show;
}

// One SkinnedMesh per structure, all sharing the geometry's attributes and the skeleton.
function buildMeshes() {
  for (const mesh of model.meshes) { scene.remove(mesh); mesh.geometry.dispose(); mesh.material.dispose(); }
  model.meshes = [];
  const rows = structures.faces;
  const counts = new Uint32Array(structures.table.length);
  for (let f = 0; f < model.F; f++) if (rows[f] < counts.length) counts[rows[f]]++;
  for (let row = 0; row < counts.length; row++) {
    if (counts[row] === 0) continue;
    const index = new Uint32Array(counts[row] * 3);
    let n = 0;
    for (let f = 0; f < model.F; f++) {
      if (rows[f] !== row) continue;
      index[n++] = model.faces[3 * f]; index[n++] = model.faces[3 * f + 1]; index[n++] = model.faces[3 * f + 2];
    }
    const geometry = new THREE.BufferGeometry();
    for (const [name, attribute] of Object.entries(model.geometry.attributes)) geometry.setAttribute(name, attribute);
    geometry.setIndex(new THREE.BufferAttribute(index, 1));
    geometry.boundingBox = model.geometry.boundingBox;
    const mesh = new THREE.SkinnedMesh(geometry, makeMaterial(row));
    mesh.bind(model.skeleton, new THREE.Matrix4());
    mesh.frustumCulled = false;
    mesh.userData.row = row;
    mesh.visible = structures.visibleRow(row);
    model.meshes.push(mesh);
    scene.add(mesh);
  }
}

function onStructures(buffer) {
  const parsed = parseStructures(buffer);
  if (!parsed || !model || parsed.version !== model.version || parsed.faces.length !== model.F) return;
  structures.apply(parsed);
  buildMeshes();
  clip.recolour();
  counters.structureFrames++;
}
ui.shader.addEventListener('change', applyLook);
ui.transparent.addEventListener('change', applyLook);
ui.particles.addEventListener('change', applyLook);

// -- model and poses ---------------------------------------------------------------------------
let model = null;
const counters = { models: 0, poses: 0, posesDropped: 0, sent: 0, errors: 0, frames: 0, structureFrames: 0 };
let lastPose = { serial: -1, stamp: 0, version: 0, received: 0 };
const poseListeners = [];

// wall-clock (Date.now) of the last model frame's arrival, its meshes built, its first frame drawn
const modelTimes = { received: 0, built: 0, rendered: 0 };

function buildModel(buffer) {
  modelTimes.received = Date.now();
  modelTimes.rendered = 0;
  const dv = new DataView(buffer);
  const version = dv.getUint32(8, true);
  const V = dv.getUint32(12, true), F = dv.getUint32(16, true), P = dv.getUint32(20, true);
  const K = dv.getUint32(24, true), E = dv.getUint32(28, true);
  if (K < 1 || K > 4) throw new Error(`model frame: ${K} weights per vertex (1..4 supported)`);
  let offset = 32;
  const vertices = new Float32Array(buffer, offset, V * 3); offset += V * 12;
  const faces = new Uint32Array(buffer, offset, F * 3); offset += F * 12;
  const rawIndex = new Uint16Array(buffer, offset, V * K); offset += V * K * 2; offset += (4 - offset % 4) % 4;
  const rawWeight = new Float32Array(buffer, offset, V * K); offset += V * K * 4;
  const rest = new Float32Array(buffer, offset, P * 3); offset += P * 12;
  const edges = new Uint32Array(buffer, offset, E * 2); offset += E * 8;
  // Format 2: each vertex's structure colour (alpha 0 everywhere: the model has no labels).
  const format = dv.getUint32(4, true);
  const colours = format >= 2 ? new Uint8Array(buffer, offset, V * 4) : null;
  const labelled = colours !== null && colours.some((value, i) => i % 4 === 3 && value > 0);
  const skinIndex = new Uint16Array(V * 4), skinWeight = new Float32Array(V * 4);
  for (let v = 0; v < V; v++) for (let k = 0; k < K; k++) {
    skinIndex[v * 4 + k] = rawIndex[v * K + k];
    skinWeight[v * 4 + k] = rawWeight[v * K + k];
  }
  const geometry = new THREE.BufferGeometry();
  const restVertices = new Float32Array(vertices), faceList = new Uint32Array(faces);
  geometry.setAttribute('position', new THREE.BufferAttribute(restVertices, 3));
  geometry.setIndex(new THREE.BufferAttribute(faceList, 1));
  geometry.setAttribute('skinIndex', new THREE.Uint16BufferAttribute(skinIndex, 4));
  geometry.setAttribute('skinWeight', new THREE.Float32BufferAttribute(skinWeight, 4));
  geometry.computeVertexNormals();
  geometry.computeBoundingBox();
  if (labelled) {
    const rgb = new Float32Array(V * 3);
    for (let v = 0; v < V; v++) for (let c = 0; c < 3; c++) rgb[v * 3 + c] = colours[v * 4 + c] / 255;
    geometry.setAttribute('color', new THREE.BufferAttribute(rgb, 3));
  }

  // bones are siblings (a chain of thousands overflows three's recursive update)
  const bones = [], inverses = [];
  const root = new THREE.Group();
  for (let i = 0; i < P; i++) {
    const bone = new THREE.Bone();
    bone.position.set(rest[3 * i], rest[3 * i + 1], rest[3 * i + 2]);
    root.add(bone);
    bones.push(bone);
    inverses.push(new THREE.Matrix4().makeTranslation(-rest[3 * i], -rest[3 * i + 1], -rest[3 * i + 2]));
  }
  const skeleton = new THREE.Skeleton(bones, inverses);

  const particlePositions = new THREE.BufferAttribute(new Float32Array(rest), 3);
  const pointGeometry = new THREE.BufferGeometry();
  pointGeometry.setAttribute('position', particlePositions);
  const lineGeometry = new THREE.BufferGeometry();
  lineGeometry.setAttribute('position', particlePositions);
  lineGeometry.setIndex(new THREE.BufferAttribute(new Uint32Array(edges), 1));
  const points = new THREE.Points(pointGeometry, new THREE.PointsMaterial({ color: 0xffe27a, size: 3, sizeAttenuation: false, depthTest: false }));
  const lines = new THREE.LineSegments(lineGeometry, new THREE.LineBasicMaterial({ color: 0x7ab8ff, transparent: true, opacity: 0.5, depthTest: false }));
  points.frustumCulled = lines.frustumCulled = false;
  points.renderOrder = lines.renderOrder = 2;

  if (model) {
    for (const mesh of model.meshes) { scene.remove(mesh); mesh.geometry.dispose(); mesh.material.dispose(); }
    scene.remove(model.root, model.points, model.lines);
    model.geometry.dispose(); model.skeleton.dispose();
    model.points.geometry.dispose(); model.lines.geometry.dispose();
    clip.dropCaps();
  }
  const first = model === null;
  const surface = new Surface({ restVertices, faces: faceList, skinIndex, skinWeight, restParticles: rest });
  model = { version, V, F, P, geometry, skeleton, root, meshes: [], bones, points, lines, particlePositions,
            restParticles: rest, faces: faceList, labelled, surface };
  scene.add(root, points, lines);
  structures.reset(F);
  buildMeshes();
  applyLook();
  if (first) fitView();
  measure.setModel(version, V, view.size * 0.03);
  slices.fit(); // the slices span this heart's box (an image that came first spans the scan)
  simAnchors.setModel(version);
  if (clip.planes.length || structures.anyHidden()) sendView(); // the bridge makes this model's caps
  counters.models++;
  modelTimes.built = Date.now();
}

function applyPoses(buffer) {
  const dv = new DataView(buffer);
  const version = dv.getUint32(4, true), P = dv.getUint32(8, true);
  const serial = dv.getUint32(12, true), stamp = dv.getFloat64(16, true);
  if (!model || version !== model.version || P !== model.P) { counters.posesDropped++; return; }
  const positions = new Float32Array(buffer, 24, P * 3);
  const orientations = new Float32Array(buffer, 24 + P * 12, P * 4);
  const bones = model.bones;
  for (let i = 0; i < P; i++) {
    bones[i].position.set(positions[3 * i], positions[3 * i + 1], positions[3 * i + 2]);
    bones[i].quaternion.set(orientations[4 * i], orientations[4 * i + 1], orientations[4 * i + 2], orientations[4 * i + 3]);
  }
  model.particlePositions.array.set(positions);
  model.particlePositions.needsUpdate = true;
  model.surface.setPose(positions, orientations);
  counters.poses++;
  lastPose = { serial, stamp, version, received: performance.now() };
  for (const listener of poseListeners) listener(lastPose);
}

// -- markers for touches and pins ----------------------------------------------------------------
const markers = new Map(); // touch id -> {mesh, pinned}
const markerGeometry = new THREE.SphereGeometry(1, 16, 12);
const markerMaterials = {
  pull: new THREE.MeshBasicMaterial({ color: 0xffd24a, depthTest: false }),
  pin: new THREE.MeshBasicMaterial({ color: 0x4ad2ff, depthTest: false }),
};

function setMarker(id, point, pinned) {
  let marker = markers.get(id);
  if (!marker) {
    marker = { mesh: new THREE.Mesh(markerGeometry, markerMaterials.pull), pinned: false, own: true };
    marker.mesh.renderOrder = 3;
    scene.add(marker.mesh);
    markers.set(id, marker);
  }
  marker.pinned = pinned;
  marker.mesh.material = pinned ? markerMaterials.pin : markerMaterials.pull;
  marker.mesh.scale.setScalar(view.size * 0.05);
  marker.mesh.position.copy(point);
}

function dropMarker(id) {
  const marker = markers.get(id);
  if (marker) { scene.remove(marker.mesh); markers.delete(id); }
}

let serverTouches = false; // once the bridge reports touches, its word wins over local estimates

const ownIds = new Set(); // touch ids this page sent (the bridge reports them with a client prefix)

function showServerTouches(touches, anchorsMilliNewton, pericardiumMilliNewton) {
  serverTouches = true;
  const seen = new Set();
  for (const touch of touches) {
    if (!Array.isArray(touch.target) || touch.target.length !== 3) continue;
    const full = String(touch.id);
    const tail = full.slice(full.lastIndexOf('/') + 1);
    const own = ownIds.has(tail);
    const key = own ? tail : `other:${full}`;
    seen.add(key);
    setMarker(key, new THREE.Vector3(...touch.target), !!touch.pinned);
    markers.get(key).own = own;
  }
  for (const id of [...markers.keys()]) if (!seen.has(id)) dropMarker(id);
  showForces(touches, anchorsMilliNewton, pericardiumMilliNewton);
}

// The sim's reaction force of each touch and pin, the anchors' together and the pericardium's
// (its springs over the surface, with `anchor: auto`), as the bridge reports them (mN).
const finite = (value) => typeof value === 'number' && Number.isFinite(value);
const forcesBox = document.getElementById('forces');

function showForces(touches, anchorsMilliNewton, pericardiumMilliNewton) {
  const lines = [];
  for (const touch of touches) {
    if (!finite(touch.force_mN)) continue;
    const full = String(touch.id);
    const name = ownIds.has(full.slice(full.lastIndexOf('/') + 1)) ? 'your touch' : full;
    lines.push(`${touch.pinned ? 'pin' : 'touch'} ${name}: ${touch.force_mN.toFixed(1)} mN`);
  }
  if (finite(anchorsMilliNewton)) lines.push(`anchors: ${anchorsMilliNewton.toFixed(1)} mN`);
  if (finite(pericardiumMilliNewton)) lines.push(`held by the pericardium: ${pericardiumMilliNewton.toFixed(1)} mN`);
  forcesBox.textContent = lines.join('\n');
  forcesBox.style.whiteSpace = 'pre';
  // below the toolbar, which wraps (the status onto a second row) on a narrow screen
  forcesBox.style.top = `${document.getElementById('toolbar').getBoundingClientRect().bottom + 6}px`;
  forcesBox.hidden = lines.length === 0;
}

// -- connection -------------------------------------------------------------------------------
let socket = null;
let backoff = 250;
let connected = false;
let clientId = null;
let limits = { max_cut_points: 4096 };
let statusText = '';
let lastError = '';

function wsUrl() {
  const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
  return `${scheme}://${location.host}/ws${token ? `?token=${encodeURIComponent(token)}` : ''}`;
}

function connect() {
  socket = new WebSocket(wsUrl());
  socket.binaryType = 'arraybuffer';
  socket.onopen = () => {
    connected = true;
    backoff = 250;
    // acks: the bridge keeps only a frame or two of poses on the way (protocol.py says why)
    send({ type: 'hello', viewport: [canvas.clientWidth, canvas.clientHeight], acks: true });
    if (clip.planes.length || structures.anyHidden()) sendView();
    showStatus();
  };
  socket.onmessage = (event) => {
    if (typeof event.data === 'string') onText(event.data);
    else onBinary(event.data);
  };
  socket.onclose = () => {
    connected = false;
    clientId = null;
    // the bridge ends this client's touches when the socket goes; forget them here too
    for (const [id, pointer] of pointers) if (pointer.role === 'pull') pointers.delete(id);
    for (const id of [...markers.keys()]) if (!markers.get(id).pinned) dropMarker(id);
    showStatus();
    setTimeout(connect, backoff);
    backoff = Math.min(backoff * 2, 5000);
  };
  socket.onerror = () => {}; // onclose follows and reconnects
}

function onText(text) {
  let message;
  try { message = JSON.parse(text); } catch { return; }
  if (message.type === 'welcome') { clientId = message.client; if (message.limits) limits = message.limits; }
  else if (message.type === 'status') {
    if (typeof message.text === 'string') statusText = message.text;
    if (Array.isArray(message.touches)) showServerTouches(message.touches, message.anchors_mN, message.pericardium_mN);
  } else if (message.type === 'image') {
    slices.onMessage(message);
  } else if (message.type === 'anchors') {
    simAnchors.onMessage(message);
  } else if (message.type === 'error') {
    counters.errors++;
    lastError = String(message.reason);
    console.warn('bridge:', message.reason);
  }
  showStatus();
}

function onBinary(buffer) {
  if (buffer.byteLength < 8) return;
  const magic = new DataView(buffer).getUint32(0, true);
  if (magic === MODEL_MAGIC) buildModel(buffer);
  else if (magic === POSE_MAGIC) {
    applyPoses(buffer);
    // not counted in `sent` (the page's own messages)
    if (socket && socket.readyState === WebSocket.OPEN) {
      socket.send(JSON.stringify({ type: 'ack', serial: new DataView(buffer).getUint32(12, true) }));
    }
  }
  else if (magic === STRUCTURES_MAGIC) onStructures(buffer);
  else if (magic === CAP_MAGIC) { const caps = parseCaps(buffer); if (caps) clip.applyCaps(caps); }
}

function send(message) {
  if (!socket || socket.readyState !== WebSocket.OPEN) return false;
  socket.send(JSON.stringify(message));
  counters.sent++;
  return true;
}

function showStatus() {
  statusBox.classList.toggle('down', !connected);
  const parts = [connected ? 'connected' : 'reconnecting…'];
  if (model) parts.push(`${model.P} particles`);
  parts.push(`${fps().toFixed(0)} fps`);
  if (statusText) parts.push(statusText);
  statusBox.textContent = parts.join(' · ');
}

// -- camera on the wire ---------------------------------------------------------------------------
function cameraDict() {
  const q = camera.quaternion;
  return {
    p: [camera.position.x, camera.position.y, camera.position.z],
    q: [q.x, q.y, q.z, q.w],
    fov: camera.fov, w: canvas.clientWidth, h: canvas.clientHeight,
  };
}

function toNdc(x, y) {
  return new THREE.Vector2(2 * x / canvas.clientWidth - 1, 1 - 2 * y / canvas.clientHeight);
}

// The page's own pick, as the bridge's (page_views.py): the deformed surface, skipping hidden
// structures and whatever the clip planes remove.  Returns {point, anchor (material point)} or null.
function pickHit(x, y) {
  if (!model) return null;
  const ray = new THREE.Raycaster();
  ray.setFromCamera(toNdc(x, y), camera);
  return pickRay(ray.ray.origin, ray.ray.direction);
}

function pickRay(origin, direction) {
  const surface = model.surface;
  const keepFace = structures.anyHidden() ? (f) => structures.faceShown(f) : null;
  const hit = surface.raycast(origin, direction, keepFace, clip.keepRest(surface.rest));
  if (!hit) return null;
  const anchor = { a: hit.a, b: hit.b, c: hit.c, u: hit.u, v: hit.v, w: hit.w };
  return { point: origin.clone().addScaledVector(direction, hit.t), anchor };
}

function pick(x, y) {
  const hit = pickHit(x, y);
  return hit ? hit.point : null;
}

// What this page shows, for the bridge: its picks skip the same, and it answers with the caps.
function sendView() {
  return send({ type: 'view', clip: clip.viewPlanes(), hidden: structures.hiddenLabels() });
}

function forward() { return new THREE.Vector3(0, 0, -1).applyQuaternion(camera.quaternion); }

function atDepth(x, y, depth) {
  const ray = new THREE.Raycaster();
  ray.setFromCamera(toNdc(x, y), camera);
  const along = depth / ray.ray.direction.dot(forward());
  return ray.ray.origin.clone().addScaledVector(ray.ray.direction, along);
}

function project(point) {
  const p = point.clone().project(camera);
  return { x: (p.x + 1) * canvas.clientWidth / 2, y: (1 - p.y) * canvas.clientHeight / 2 };
}

// -- input -------------------------------------------------------------------------------------
const pointers = new Map(); // pointerId -> {role, x, y, ...}
let touchSerial = 0;
let stroke = null;           // the cut being drawn: {pointerId, points, camera}
let lastStroke = null;

function local(event) {
  const rect = canvas.getBoundingClientRect();
  return { x: event.clientX - rect.left, y: event.clientY - rect.top };
}

function orbitPointers() { return [...pointers.values()].filter((p) => p.role === 'orbit'); }

function nearestPin(x, y) {
  let best = null, bestD = TAP_PX;
  for (const [id, marker] of markers) {
    if (!marker.pinned || !marker.own) continue; // another client's pin is theirs to release
    const s = project(marker.mesh.position);
    const d = Math.hypot(s.x - x, s.y - y);
    if (d < bestD) { best = id; bestD = d; }
  }
  return best;
}

canvas.addEventListener('contextmenu', (event) => event.preventDefault());

canvas.addEventListener('pointerdown', (event) => {
  event.preventDefault();
  canvas.setPointerCapture(event.pointerId);
  const { x, y } = local(event);
  const base = { x, y, startX: x, startY: y };
  if (event.button === 1 || event.button === 2) {
    pointers.set(event.pointerId, { ...base, role: 'orbit' });
    return;
  }
  const inset = slices.insetRect(canvas.clientWidth, canvas.clientHeight);
  if (inset && x >= inset.x && x < inset.x + inset.w && y >= inset.y && y < inset.y + inset.h) {
    pointers.set(event.pointerId, { ...base, role: 'slice', height: inset.h }); // drag: through the slices
    return;
  }
  if (ui.mode === 'cut') {
    if (!stroke) {
      stroke = { pointerId: event.pointerId, points: [[x, y]], camera: cameraDict() };
      pointers.set(event.pointerId, { ...base, role: 'cut' });
      drawInk();
    }
    return;
  }
  if (ui.mode === 'pin') {
    const pin = nearestPin(x, y);
    if (pin) { pointers.set(event.pointerId, { ...base, role: 'unpin', id: pin }); return; }
  }
  if (ui.mode === 'clip' && orbitPointers().length === 0) {
    pointers.set(event.pointerId, { ...base, ...clipPointer(x, y) });
    return;
  }
  if (ui.mode === 'measure' && orbitPointers().length === 0) {
    const hit = pickHit(x, y);
    pointers.set(event.pointerId, hit ? { ...base, role: 'measure', anchor: hit.anchor } : { ...base, role: 'orbit' });
    return;
  }
  // a second finger joins an orbit gesture instead of pulling
  const hit = orbitPointers().length === 0 ? pick(x, y) : null;
  if (!hit) {
    pointers.set(event.pointerId, { ...base, role: 'orbit' });
    return;
  }
  const id = `${session}-${event.pointerId}-${touchSerial++}`;
  ownIds.add(id);
  const depth = hit.clone().sub(camera.position).dot(forward());
  pointers.set(event.pointerId, { ...base, role: 'pull', id, depth, pin: ui.mode === 'pin' });
  send({ type: 'touch', phase: 'down', id, x, y, camera: cameraDict() });
  if (!serverTouches) setMarker(id, hit, false);
});

canvas.addEventListener('pointermove', (event) => {
  const pointer = pointers.get(event.pointerId);
  if (!pointer) return;
  const { x, y } = local(event);
  const dx = x - pointer.x, dy = y - pointer.y;
  if (dx === 0 && dy === 0) return;
  pointer.x = x; pointer.y = y;
  if (pointer.role === 'pull') {
    send({ type: 'touch', phase: 'move', id: pointer.id, x, y, camera: cameraDict() });
    if (!serverTouches) setMarker(pointer.id, atDepth(x, y, pointer.depth), false);
  } else if (pointer.role === 'slice') {
    slices.dragInset(dy, pointer.height);
  } else if (pointer.role === 'clip') {
    clip.move(pointer.plane, -dy * metresPerPixel(clip.planes[pointer.plane]?.handle.position ?? view.target));
  } else if (pointer.role === 'measure') {
    if (Math.hypot(x - pointer.startX, y - pointer.startY) > TAP_PX) pointer.role = 'orbit'; // a drag: look around
  } else if (pointer.role === 'cut' && stroke) {
    const last = stroke.points[stroke.points.length - 1];
    if (Math.hypot(x - last[0], y - last[1]) >= CUT_STEP_PX && stroke.points.length < limits.max_cut_points) {
      stroke.points.push([x, y]);
      drawInk();
    }
  } else if (pointer.role === 'orbit') {
    const orbiting = orbitPointers();
    if (orbiting.length >= 2) {
      // two fingers: pinch zooms, the pair's motion orbits (each finger adds half)
      const [a, b] = orbiting;
      const distance = Math.hypot(a.x - b.x, a.y - b.y);
      if (pointer.pinch) view.radius *= THREE.MathUtils.clamp(pointer.pinch / Math.max(distance, 1), 0.8, 1.25);
      for (const p of orbiting) p.pinch = distance;
      orbit(dx / 2, dy / 2);
    } else {
      orbit(dx, dy);
    }
  }
});

// In clip mode: drag a plane's handle, or place a new plane on the heart facing the camera
// (the half towards the camera is cut away); dragging moves the plane along its normal.
function clipPointer(x, y) {
  const grabbed = clip.handleAt(x, y, project, TAP_PX);
  if (grabbed >= 0) return { role: 'clip', plane: grabbed };
  const hit = pickHit(x, y);
  if (!hit) return { role: 'orbit' };
  const rest = model.surface.restPoint(hit.anchor, new THREE.Vector3());
  if (!clip.add(rest, forward(), hit.anchor, view.size * 0.04)) return { role: 'orbit' };
  return { role: 'clip', plane: clip.planes.length - 1 };
}

function metresPerPixel(point) {
  const depth = point.clone().sub(camera.position).dot(forward());
  return 2 * depth * Math.tan(THREE.MathUtils.degToRad(camera.fov / 2)) / Math.max(canvas.clientHeight, 1);
}

function orbit(dx, dy) {
  view.azimuth -= dx * 0.008;
  view.elevation = THREE.MathUtils.clamp(view.elevation + dy * 0.008, -1.5, 1.5);
  view.radius = THREE.MathUtils.clamp(view.radius, view.size * 1.05, view.size * 40);
  placeCamera();
}

function finish(event, phase) {
  const pointer = pointers.get(event.pointerId);
  if (!pointer) return;
  pointers.delete(event.pointerId);
  for (const p of orbitPointers()) delete p.pinch;
  if (pointer.role === 'pull') {
    if (pointer.pin && phase === 'up') {
      send({ type: 'pin', id: pointer.id });
      const marker = markers.get(pointer.id);
      if (marker) {
        marker.pinned = true;
        marker.mesh.material = markerMaterials.pin;
      }
    } else if (!serverTouches) dropMarker(pointer.id);
    send({ type: 'touch', phase, id: pointer.id });
  } else if (pointer.role === 'measure') {
    if (phase === 'up') measure.tap(pointer.anchor);
  } else if (pointer.role === 'unpin') {
    if (Math.hypot(pointer.x - pointer.startX, pointer.y - pointer.startY) < TAP_PX) {
      send({ type: 'unpin', id: pointer.id });
      if (!serverTouches) dropMarker(pointer.id);
    }
  } else if (pointer.role === 'cut' && stroke && stroke.pointerId === event.pointerId) {
    if (phase === 'up' && stroke.points.length >= 2) {
      send({ type: 'cut', points: stroke.points, camera: stroke.camera });
    }
    lastStroke = stroke;
    stroke = null;
    drawInk();
    setTimeout(() => { lastStroke = null; drawInk(); }, 700);
  }
}
canvas.addEventListener('pointerup', (event) => finish(event, 'up'));
canvas.addEventListener('pointercancel', (event) => finish(event, 'cancel'));

canvas.addEventListener('wheel', (event) => {
  event.preventDefault();
  view.radius = THREE.MathUtils.clamp(view.radius * Math.exp(event.deltaY * 0.001), view.size * 1.05, view.size * 40);
  placeCamera();
}, { passive: false });

function drawInk() {
  ink.clearRect(0, 0, overlay.width, overlay.height);
  const ratio = overlay.width / Math.max(overlay.clientWidth, 1);
  for (const line of [stroke, lastStroke]) {
    if (!line || line.points.length < 2) continue;
    ink.strokeStyle = line === stroke ? '#ffe27a' : 'rgba(255, 226, 122, 0.4)';
    ink.lineWidth = 3 * ratio;
    ink.lineJoin = ink.lineCap = 'round';
    ink.beginPath();
    line.points.forEach(([x, y], i) => (i ? ink.lineTo(x * ratio, y * ratio) : ink.moveTo(x * ratio, y * ratio)));
    ink.stroke();
  }
}

for (const button of document.querySelectorAll('#modes button')) {
  button.addEventListener('click', () => {
    ui.mode = button.dataset.mode;
    for (const other of document.querySelectorAll('#modes button')) other.classList.toggle('on', other === button);
  });
}
document.getElementById('clear-pins').addEventListener('click', () => {
  send({ type: 'clear_pins' });
  if (!serverTouches) for (const [id, marker] of [...markers]) if (marker.pinned) dropMarker(id);
});
document.getElementById('reset-view').addEventListener('click', fitView);
document.getElementById('panel-toggle').addEventListener('click', () => document.getElementById('panel').classList.toggle('closed'));
document.getElementById('show-all').addEventListener('click', () => structures.showAll());
document.getElementById('clear-clips').addEventListener('click', () => clip.clear());
document.getElementById('clear-measurements').addEventListener('click', () => measure.clear());

// -- VR ---------------------------------------------------------------------------------------
const xr = new XR({
  renderer, scene, camera, button: document.getElementById('enter-vr'), target: () => view.target, size: () => view.size,
  pickRay: (origin, direction) => (model ? pickRay(origin, direction) : null),
  send, newTouchId: (kind) => { const id = `${session}-${kind}-${touchSerial++}`; ownIds.add(id); return id; },
  nearestOwnPin: (point) => {
    let best = null, bestD = view.size * 0.1;
    for (const [id, marker] of markers) {
      const d = marker.pinned && marker.own ? marker.mesh.position.distanceTo(point) : Infinity;
      if (d < bestD) { best = id; bestD = d; }
    }
    return best;
  },
  markTouch: (id, point, pinned) => { if (!serverTouches) setMarker(id, point, pinned); },
  onExit: () => { placeCamera(); },
});

// -- frame loop --------------------------------------------------------------------------------
const frameTimes = [];
const frameIntervals = []; // the last frames' periods [ms]: what a frame costs (bench/page.py)
const frameParts = [];     // per frame: [updates, render call, inset] on the main thread [ms]
const frameListeners = []; // called each frame, before rendering (modules that follow the heart)

function fps() {
  if (frameTimes.length < 2) return 0;
  const span = frameTimes[frameTimes.length - 1] - frameTimes[0];
  return span > 0 ? 1000 * (frameTimes.length - 1) / span : 0;
}

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  const ratio = renderer.getPixelRatio();
  if (canvas.width !== Math.floor(w * ratio) || canvas.height !== Math.floor(h * ratio)) {
    renderer.setSize(w, h, false);
    overlay.width = Math.floor(w * ratio);
    overlay.height = Math.floor(h * ratio);
    camera.aspect = w / Math.max(h, 1);
    placeCamera();
    drawInk();
    // the panel opens below the toolbar, however many rows it wraps into
    document.getElementById('panel').style.top = `${document.getElementById('toolbar').getBoundingClientRect().bottom + 8}px`;
  }
}

let lastStatus = 0;
let lastFrame = 0;
function frame(now) {
  resize();
  xr.update(lastFrame ? Math.min((now - lastFrame) / 1000, 0.1) : 0);
  lastFrame = now;
  const t0 = performance.now();
  if (model) {
    clip.update(model.surface);
    measure.update(model.surface, !renderer.xr.isPresenting);
  }
  slices.update(now);
  for (const listener of frameListeners) listener(now);
  const t1 = performance.now();
  renderer.render(scene, camera);
  if (model && !modelTimes.rendered) modelTimes.rendered = Date.now();
  const t2 = performance.now();
  if (!renderer.xr.isPresenting) slices.renderInset(renderer, canvas.clientWidth, canvas.clientHeight);
  frameParts.push([t1 - t0, t2 - t1, performance.now() - t2]); // the page's own work per frame [ms]
  if (frameParts.length > 600) frameParts.shift();
  counters.frames++;
  if (frameTimes.length) frameIntervals.push(now - frameTimes[frameTimes.length - 1]);
  if (frameIntervals.length > 600) frameIntervals.shift();
  frameTimes.push(now);
  while (frameTimes.length > 2 && now - frameTimes[0] > 1000) frameTimes.shift();
  if (now - lastStatus > 500) { lastStatus = now; showStatus(); }
}

placeCamera();
connect();
renderer.setAnimationLoop(frame); // (not requestAnimationFrame: in VR the headset's frames drive it)

// -- hooks for tests and benchmarks -------------------------------------------------------------
window.__palpate = {
  fps,
  stats: () => ({ ...counters, connected, clientId, modelVersion: model ? model.version : null,
                  particles: model ? model.P : 0, lastPose: { ...lastPose }, markers: markers.size,
                  pointers: pointers.size, mode: ui.mode }),
  camera: cameraDict,
  project: (x, y, z) => project(new THREE.Vector3(x, y, z)),
  pick: (x, y) => { const hit = pick(x, y); return hit ? [hit.x, hit.y, hit.z] : null; },
  setMode: (mode) => document.querySelector(`#modes button[data-mode="${mode}"]`).click(),
  setLook: ({ shader, transparent, particles } = {}) => {
    if (shader !== undefined) ui.shader.value = shader;
    if (transparent !== undefined) ui.transparent.checked = transparent;
    if (particles !== undefined) ui.particles.checked = particles;
    applyLook();
  },
  fitView,
  onPose: (listener) => poseListeners.push(listener),
  frameIntervals: () => [...frameIntervals],
  frameParts: () => [...frameParts],
  modelTimes: () => ({ ...modelTimes }),
  lastError: () => lastError,
  // a raw text frame to the bridge, as a broken or hostile page would send it (bad-input tests)
  sendText: (text) => { if (!socket || socket.readyState !== WebSocket.OPEN) return false; socket.send(text); return true; },
  pickHit: (x, y) => { const hit = pickHit(x, y); return hit ? { point: hit.point.toArray(), anchor: hit.anchor } : null; },
  structures: {
    table: () => structures.table.map((s) => ({ ...s, visible: structures.setting(s.label).visible,
                                               opacity: structures.setting(s.label).opacity })),
    set: (label, settings) => structures.set(label, settings),
    only: (label) => structures.only(label),
    showAll: () => structures.showAll(),
    meshes: () => (model ? model.meshes.map((m) => ({ row: m.userData.row, visible: m.visible,
                                                      faces: m.geometry.index.count / 3 })) : []),
  },
  anchors: { state: () => simAnchors.state(), forcesText: () => forcesBox.textContent },
  xr: {
    state: () => xr.state(),
    refresh: () => xr.refresh(),
    exit: () => xr.exit(),
  },
  slices: {
    state: () => slices.state(),
    set: (axis, position) => slices.set(axis, position),
    show: (axis, shown) => slices.show(axis, shown),
    setWindow: (level, width) => slices.setWindow(level, width),
    valueAt: (x, y, z) => slices.valueAt([x, y, z]),
    insetRect: () => slices.insetRect(canvas.clientWidth, canvas.clientHeight),
  },
  clip: {
    add: (point, normal) => clip.add(new THREE.Vector3(...point), new THREE.Vector3(...normal), null, view.size * 0.04),
    move: (index, distance) => clip.move(index, distance),
    clear: () => clip.clear(),
    planes: () => clip.viewPlanes(),
    caps: () => clip.capCells(),
    capsReceived: () => clip.capsReceived,
  },
  measure: {
    add: (a, b) => measure.add(a, b) !== null,
    lengths: () => measure.lengths(),
    count: () => measure.items.length,
    refused: () => measure.refused,
    clear: () => measure.clear(),
  },
  // (w*h*4) RGBA bytes of the rendered canvas, scaled down: a cheap pixel check
  snapshot: (w = 64, h = 48) => {
    const small = document.createElement('canvas');
    small.width = w; small.height = h;
    const context = small.getContext('2d', { willReadFrequently: true });
    context.drawImage(canvas, 0, 0, w, h);
    return Array.from(context.getImageData(0, 0, w, h).data);
  },
};
