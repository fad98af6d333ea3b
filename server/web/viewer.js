// MOVIN browser viewer: raw points, person, skeleton, floor, sensor field of view; calibration and
// recording controls over the REST API. Feeds: WS /ws/points/{sensor} (binary MOVC, see
// docs/viewer.md) and WS /ws/pose/{sensor}?format=json&rate=60 (docs/protocol.md): the skeleton is
// drawn at 60 fps from the display-rate stream's joints while it streams, else from the points feed.
// Test hook: window.movinViewer.stats = {frames, points, fps, connected, ...}.

import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const MOVC_HEADER = 96;
const FLAG_CALIBRATED = 1, FLAG_MASK = 2, FLAG_JOINTS = 8;
const SILENT_AFTER_S = 3;
const COLORS = {
  raw: new THREE.Color(0x8a9099), person: new THREE.Color(0xff8c2a), bone: new THREE.Color(0x5fe0d0),
  joint: new THREE.Color(0xe9fffb), contact: new THREE.Color(0x7cff6b), fov: 0x4fa3ff,
};

const stats = {
  frames: 0, points: 0, fps: 0, connected: false, poses: 0, posesPerSecond: 0, person: 0,
  latencyMs: null, dropped: null, skipped: 0, sensor: null, state: null, calibrated: null,
  poseConnected: false, lastError: null, renders: 0,
  displayRate: false, streamRate: null, poseToApplyMs: null, drawsPerSecond: 0,
};
window.movinViewer = { stats };

let dirty = true, lastRender = 0; // render only when something changed
let cameraFramed = false, lastSeq = null, lastFrameAt = 0, lastPoseAt = 0;
const frameTimes = [], poseTimes = [], latencies = [], drawTimes = [], applied = [];
const DISPLAY_STALE_MS = 500; // the 60 Hz stream counts as live while its joints keep coming
const REPORT_EVERY_MS = 500; // how often this page tells the server its pose-to-apply
const FAST_RENDER_MS = 6; // a frame this cheap to draw may be drawn 60 times a second
let lastDisplayAt = -1e9, pendingPose = null, lastReport = 0, renderMs = 0;

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
if (params.get('token')) sessionStorage.setItem('movin.token', params.get('token'));
const token = sessionStorage.getItem('movin.token');
const wsBase = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}`;

// --- messages ------------------------------------------------------------------------------------

function log(text, kind = '') {
  const li = document.createElement('li');
  if (kind) li.className = kind;
  const t = document.createElement('time');
  t.textContent = new Date().toLocaleTimeString([], { hour12: false });
  li.append(t, document.createTextNode(text));
  const list = $('log');
  list.prepend(li);
  while (list.children.length > 60) list.lastChild.remove();
  if (kind === 'error') stats.lastError = text;
}

const banners = new Map(); // key -> {text, level}
function setBanner(key, text, level = 'error') {
  if (text) banners.set(key, { text, level }); else banners.delete(key);
  const el = $('banner');
  const first = ['server', 'points', 'silent', 'sensors', 'pose'].map((k) => banners.get(k)).find(Boolean);
  if (!first) { el.classList.add('hidden'); return; }
  el.textContent = first.text;
  el.classList.toggle('warn', first.level === 'warn');
  el.classList.remove('hidden');
}

// --- REST ----------------------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}

async function api(method, path, body) {
  const headers = {};
  if (token) headers.Authorization = `Bearer ${token}`;
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  let r;
  try {
    r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  } catch (e) {
    throw new ApiError(0, 'the server cannot be reached');
  }
  if (r.status === 204) return null;
  const text = await r.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = text; }
  if (!r.ok) {
    let detail = data && data.detail !== undefined ? data.detail : text || r.statusText;
    if (Array.isArray(detail)) detail = detail.map((d) => d.msg || JSON.stringify(d)).join('; ');
    if (r.status === 401) detail = 'this server needs a token: open the viewer as /?token=YOUR_TOKEN';
    throw new ApiError(r.status, String(detail));
  }
  return data;
}

// --- the 3D scene --------------------------------------------------------------------------------

const canvas = $('canvas');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x101318);
scene.fog = new THREE.Fog(0x101318, 14, 30);
const camera = new THREE.PerspectiveCamera(50, 1, 0.05, 100);
camera.position.set(2.6, 2.1, -1.4);
const controls = new OrbitControls(camera, canvas);
controls.target.set(0, 0.9, 3);
controls.enableDamping = true;
controls.dampingFactor = 0.12;
let userMovedCamera = false;
controls.addEventListener('start', () => { userMovedCamera = true; });
controls.addEventListener('change', () => { dirty = true; });

scene.add(new THREE.HemisphereLight(0xdfe8ff, 0x20242c, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(3, 6, -2);
scene.add(sun);

const grid = new THREE.GridHelper(12, 24, 0x3d4656, 0x252b35);
grid.position.set(0, 0, 4);
scene.add(grid);
const floor = new THREE.Mesh(new THREE.CircleGeometry(6.5, 64), new THREE.MeshBasicMaterial({ color: 0x151a21 }));
floor.rotation.x = -Math.PI / 2;
floor.position.set(0, -0.002, 4);
scene.add(floor);

// Everything in the sensor's frame hangs under one group whose matrix is T_world_sensor.
const sensorGroup = new THREE.Group();
sensorGroup.matrixAutoUpdate = false;
scene.add(sensorGroup);

// Two clouds: the raw returns small and dim, the person larger and bright.
function makeCloud(color, size) {
  const geometry = new THREE.BufferGeometry();
  const material = new THREE.PointsMaterial({ color, size, sizeAttenuation: true });
  const points = new THREE.Points(geometry, material);
  points.frustumCulled = false;
  points.userData.capacity = 0;
  sensorGroup.add(points);
  return points;
}
const rawCloud = makeCloud(COLORS.raw, 0.022);
const personCloud = makeCloud(COLORS.person, 0.038);
function fillCloud(points, xyz, n) {
  if (!points.geometry.attributes.position || n > points.userData.capacity) {
    points.userData.capacity = Math.max(n, 2 * points.userData.capacity, 1024);
    const attr = new THREE.BufferAttribute(new Float32Array(points.userData.capacity * 3), 3);
    attr.setUsage(THREE.DynamicDrawUsage);
    points.geometry.setAttribute('position', attr);
  }
  const attr = points.geometry.attributes.position;
  attr.array.set(n === xyz.length / 3 ? xyz : xyz.subarray(0, 3 * n));
  attr.needsUpdate = true;
  points.geometry.setDrawRange(0, n);
}
let rawBuf = new Float32Array(0), personBuf = new Float32Array(0);

const sensorBody = new THREE.Mesh(new THREE.BoxGeometry(0.08, 0.12, 0.06),
  new THREE.MeshStandardMaterial({ color: 0x4fa3ff, emissive: 0x0b2a4a, roughness: 0.4 }));
sensorGroup.add(sensorBody);
let fovLines = null;
function buildFov(spec) {
  if (fovLines) { sensorGroup.remove(fovLines); fovLines.geometry.dispose(); }
  const h = THREE.MathUtils.degToRad(spec.h_fov_deg ?? 120) / 2;
  const v = THREE.MathUtils.degToRad(spec.v_fov_deg ?? 35) / 2;
  const range = Math.min(spec.max_range ?? 6, 6);
  const dir = (az, el) => new THREE.Vector3(Math.cos(el) * Math.cos(az), Math.cos(el) * Math.sin(az), Math.sin(el));
  const corners = [[-h, -v], [h, -v], [h, v], [-h, v]];
  const verts = [];
  for (const [az, el] of corners) verts.push(new THREE.Vector3(), dir(az, el).multiplyScalar(range));
  for (const r of [2, 4, range]) {  // range arcs along the top and bottom edges, straight sides
    for (const el of [-v, v]) {
      const n = 24;
      for (let i = 0; i < n; i++) {
        const a0 = -h + (2 * h * i) / n, a1 = -h + (2 * h * (i + 1)) / n;
        verts.push(dir(a0, el).multiplyScalar(r), dir(a1, el).multiplyScalar(r));
      }
    }
    for (const az of [-h, h]) verts.push(dir(az, -v).multiplyScalar(r), dir(az, v).multiplyScalar(r));
  }
  const geo = new THREE.BufferGeometry().setFromPoints(verts);
  fovLines = new THREE.LineSegments(geo, new THREE.LineBasicMaterial({ color: COLORS.fov, transparent: true, opacity: 0.45 }));
  sensorGroup.add(fovLines);
  dirty = true;
}
buildFov({});

// The skeleton: instanced spheres (joints) and cylinders (bones), plus contact rings on the floor.
const skeletonGroup = new THREE.Group();
scene.add(skeletonGroup);
let skel = null; // {names, parents, bones: [[parent, child]], feet: {left: [idx], right: [idx]}}
let jointMesh = null, boneMesh = null;
const rings = [0, 1].map(() => {
  const m = new THREE.Mesh(new THREE.RingGeometry(0.07, 0.11, 32),
    new THREE.MeshBasicMaterial({ color: COLORS.contact, transparent: true, opacity: 0.85, side: THREE.DoubleSide }));
  m.rotation.x = -Math.PI / 2;
  m.visible = false;
  scene.add(m);
  return m;
});

function setSkeleton(msg) {
  const names = msg.joint_names, parents = msg.parents;
  const bones = [];
  for (let j = 0; j < parents.length; j++) {
    // joint 0 (joint_Root) sits on the floor under the pelvis: no bone from it
    if (parents[j] > 0) bones.push([parents[j], j]);
  }
  const find = (list) => list.map((n) => names.indexOf(n)).filter((i) => i >= 0);
  skel = {
    names, parents, bones, restOffsets: msg.offsets,
    feet: { left: find(['Foot_L', 'Toes_L']), right: find(['Foot_R', 'Toes_R']) },
  };
  if (jointMesh) { skeletonGroup.remove(jointMesh, boneMesh); }
  jointMesh = new THREE.InstancedMesh(new THREE.SphereGeometry(0.032, 16, 12),
    new THREE.MeshStandardMaterial({ roughness: 0.35, metalness: 0.1 }), names.length);
  boneMesh = new THREE.InstancedMesh(new THREE.CylinderGeometry(0.017, 0.017, 1, 10).translate(0, 0.5, 0),
    new THREE.MeshStandardMaterial({ color: COLORS.bone, roughness: 0.4, emissive: 0x0a3a35 }), bones.length);
  for (let j = 0; j < names.length; j++) jointMesh.setColorAt(j, COLORS.joint);
  jointMesh.frustumCulled = boneMesh.frustumCulled = false;
  skeletonGroup.add(jointMesh, boneMesh);
  skeletonGroup.visible = false;
}

// The skeleton is drawn from the joints the server sends with each frame (the points feed, bit 3):
// the pose's world positions as the server computed them. The pose stream gives the contacts.
let lastContacts = [0, 0];

function showPose(msg) {
  if (!skel || msg.rotations.length !== skel.parents.length) return;
  lastContacts = [msg.contacts[0] > 0.5, msg.contacts[1] > 0.5];
  if (msg.joints && msg.joints.length === skel.parents.length) {
    // a stamped stream: draw its joints at the next frame, and time it from the server's pose
    lastDisplayAt = performance.now();
    stats.displayRate = msg.rate >= 50;
    stats.streamRate = msg.rate;
    pendingPose = msg;
    // a slow renderer draws the newest step with the next point frame instead (about 20 a second)
    if (renderMs < FAST_RENDER_MS) dirty = true;
  }
}

function applyPendingPose() {
  const msg = pendingPose;
  pendingPose = null;
  for (let j = 0; j < msg.joints.length; j++) {
    const p = msg.joints[j];
    (_v[j] = _v[j] || new THREE.Vector3()).set(p[0], p[1], p[2]);
  }
  drawSkeleton(_v.slice(0, msg.joints.length), lastContacts);
  return msg;
}

// pose-to-apply: the server's wall clock (server_time.pose) to this frame's draw, same machine or
// synchronised clocks; reported to the server twice a second (docs/protocol.md, Latency)
function reportApplied(msg, now) {
  if (!msg.server_time) return;
  const ms = Date.now() - msg.server_time.pose * 1000;
  if (!(ms >= 0 && ms < 10000)) return;
  applied.push(ms);
  if (applied.length > 60) applied.shift();
  if (now - lastReport >= REPORT_EVERY_MS && poseFeed?.ws?.readyState === WebSocket.OPEN) {
    poseFeed.ws.send(JSON.stringify({ type: 'applied', seq: msg.seq, pose_to_apply_ms: Math.round(ms * 1000) / 1000 }));
    lastReport = now;
  }
}

const _v = [];
function drawServerJoints(flat) {
  if (performance.now() - lastDisplayAt < DISPLAY_STALE_MS) return; // the 60 Hz stream draws
  for (let j = 0; j < flat.length / 3; j++) (_v[j] = _v[j] || new THREE.Vector3()).set(flat[3 * j], flat[3 * j + 1], flat[3 * j + 2]);
  drawSkeleton(_v.slice(0, flat.length / 3), lastContacts);
}

const _m = new THREE.Matrix4(), _up = new THREE.Vector3(0, 1, 0), _d = new THREE.Vector3(), _rq = new THREE.Quaternion();
const _s = new THREE.Vector3();
function drawSkeleton(pos, contact) {
  if (!skel || pos.length !== skel.parents.length) return;
  for (let j = 0; j < pos.length; j++) {
    _m.makeTranslation(pos[j].x, pos[j].y, pos[j].z);
    jointMesh.setMatrixAt(j, _m);
    const foot = skel.feet.left.includes(j) ? 0 : skel.feet.right.includes(j) ? 1 : -1;
    jointMesh.setColorAt(j, foot >= 0 && contact[foot] ? COLORS.contact : COLORS.joint);
  }
  skel.bones.forEach(([p, c], i) => {
    _d.subVectors(pos[c], pos[p]);
    const len = _d.length();
    _rq.setFromUnitVectors(_up, len > 1e-6 ? _d.clone().divideScalar(len) : _up);
    _m.compose(pos[p], _rq, _s.set(1, Math.max(len, 1e-4), 1));
    boneMesh.setMatrixAt(i, _m);
  });
  jointMesh.instanceMatrix.needsUpdate = true;
  jointMesh.instanceColor.needsUpdate = true;
  boneMesh.instanceMatrix.needsUpdate = true;
  [skel.feet.left, skel.feet.right].forEach((idx, side) => {
    const ring = rings[side];
    ring.visible = contact[side] && idx.length > 0;
    if (ring.visible) {
      const foot = idx.reduce((a, i) => a.add(pos[i]), new THREE.Vector3()).divideScalar(idx.length);
      ring.position.set(foot.x, 0.004, foot.z);
    }
  });
  skeletonGroup.visible = true;
  lastPoseAt = performance.now();
  dirty = true;
}

const sensorMatrix = new THREE.Matrix4();
function frameCamera(T) {
  // look from beside the sensor at the space 3 m in front of it
  const origin = new THREE.Vector3().setFromMatrixPosition(T);
  const fwd = new THREE.Vector3(1, 0, 0).transformDirection(T);
  fwd.y = 0;
  if (fwd.lengthSq() < 1e-6) fwd.set(0, 0, 1);
  fwd.normalize();
  const side = new THREE.Vector3().crossVectors(_up, fwd).normalize();
  const target = origin.clone().addScaledVector(fwd, 3.0);
  target.y = 0.8;
  controls.target.copy(target);
  camera.position.copy(origin).addScaledVector(fwd, -2.6).addScaledVector(side, -1.2);
  camera.position.y = Math.max(2.6, origin.y + 1.6);
  controls.update();
}

function showPoints(buf) {
  const view = new DataView(buf);
  const magic = String.fromCharCode(view.getUint8(0), view.getUint8(1), view.getUint8(2), view.getUint8(3));
  if (magic !== 'MOVC' || view.getUint16(4, true) !== 1) {
    log(`points feed sent an unknown message (${magic})`, 'error');
    return;
  }
  const flags = view.getUint16(6, true);
  const seq = view.getUint32(8, true);
  const n = view.getUint32(12, true);
  const latency = view.getFloat32(24, true);
  const total = view.getUint32(28, true);
  const T = new Float32Array(buf, 32, 16);
  const xyz = new Float32Array(buf, MOVC_HEADER, n * 3);
  const mask = flags & FLAG_MASK ? new Uint8Array(buf, MOVC_HEADER + 12 * n, n) : null;
  if (flags & FLAG_JOINTS) {
    let at = MOVC_HEADER + 12 * n + (mask ? n : 0);
    at += (4 - (at % 4)) % 4;
    const J = view.getUint32(at, true);
    drawServerJoints(new Float32Array(buf.slice(at + 4, at + 4 + 12 * J)));
  }

  if (rawBuf.length < 3 * n) { rawBuf = new Float32Array(3 * n); personBuf = new Float32Array(3 * n); }
  let person = 0, raw = 0;
  for (let i = 0; i < n; i++) {
    if (mask !== null && mask[i] === 1) {
      personBuf[3 * person] = xyz[3 * i]; personBuf[3 * person + 1] = xyz[3 * i + 1]; personBuf[3 * person + 2] = xyz[3 * i + 2];
      person++;
    } else {
      rawBuf[3 * raw] = xyz[3 * i]; rawBuf[3 * raw + 1] = xyz[3 * i + 1]; rawBuf[3 * raw + 2] = xyz[3 * i + 2];
      raw++;
    }
  }
  fillCloud(rawCloud, rawBuf, raw);
  fillCloud(personCloud, personBuf, person);

  sensorMatrix.fromArray(T);
  sensorGroup.matrix.copy(sensorMatrix);
  sensorGroup.matrixWorldNeedsUpdate = true;
  if (!userMovedCamera && !cameraFramed && flags & FLAG_CALIBRATED) { frameCamera(sensorMatrix); cameraFramed = true; }

  if (lastSeq !== null && seq > lastSeq + 1) stats.skipped += seq - lastSeq - 1;
  lastSeq = seq;
  stats.frames += 1;
  stats.points = total;
  stats.person = person;
  if (!Number.isNaN(latency)) latencies.push(latency);
  if (latencies.length > 40) latencies.shift();
  frameTimes.push(performance.now());
  lastFrameAt = performance.now();
  dirty = true;
}

// --- render loop: only when something changed; at most ~30 fps, every display frame (60) while the
// 60 Hz stream streams ------------------------------------------------------------------------------

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
    dirty = true;
  }
}
function loop(now) {
  requestAnimationFrame(loop);
  controls.update();
  // every display frame while the 60 Hz stream streams, if a frame is cheap to draw here (a GPU);
  // a software renderer that takes longer stays at ~30 fps, so the point feed keeps up
  const live60 = now - lastDisplayAt < DISPLAY_STALE_MS && renderMs < FAST_RENDER_MS;
  if (!dirty || now - lastRender < (live60 ? 8 : 30)) return;
  const shown = pendingPose ? applyPendingPose() : null;
  resize();
  if (skeletonGroup.visible && now - lastPoseAt > 1500) { skeletonGroup.visible = false; rings.forEach((r) => { r.visible = false; }); }
  const t0 = performance.now();
  renderer.render(scene, camera);
  renderMs = 0.9 * renderMs + 0.1 * (performance.now() - t0);
  stats.renderMs = renderMs;
  stats.renders += 1;
  drawTimes.push(now);
  if (shown) reportApplied(shown, now);
  dirty = false;
  lastRender = now;
}
new ResizeObserver(() => { dirty = true; }).observe(canvas);
requestAnimationFrame(loop);

// --- feeds ---------------------------------------------------------------------------------------

class Feed {
  // A WebSocket that reconnects by itself with a growing delay (0.5 s ... 5 s).
  constructor(name, url, handlers) {
    this.name = name; this.url = url; this.handlers = handlers;
    this.ws = null; this.delay = 500; this.closed = false; this.timer = null; this.open = false;
    this.connect();
  }
  connect() {
    if (this.closed) return;
    const ws = new WebSocket(this.url);
    ws.binaryType = 'arraybuffer';
    this.ws = ws;
    ws.onopen = () => { this.open = true; this.delay = 500; this.handlers.open?.(); };
    ws.onmessage = (ev) => this.handlers.message(ev.data);
    ws.onclose = (ev) => {
      const wasOpen = this.open;
      this.open = false;
      if (this.closed) return;
      this.handlers.close?.(ev, wasOpen, this.delay);
      this.timer = setTimeout(() => this.connect(), this.delay);
      this.delay = Math.min(this.delay * 2, 5000);
    };
  }
  stop() {
    this.closed = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close();
  }
}

let pointsFeed = null, poseFeed = null;
function connectFeeds(sensor) {
  pointsFeed?.stop();
  poseFeed?.stop();
  stats.connected = false;
  stats.poseConnected = false;
  lastSeq = null;
  skeletonGroup.visible = false;
  if (!sensor) return;
  const q = token ? `token=${encodeURIComponent(token)}` : '';
  pointsFeed = new Feed('points', `${wsBase}/ws/points/${encodeURIComponent(sensor)}${q ? '?' + q : ''}`, {
    open: () => {
      stats.connected = true;
      setBanner('points', null);
      lastFrameAt = performance.now();
      updateConnection();
      log(`connected to sensor ${sensor}`, 'ok');
    },
    message: (data) => {
      if (typeof data === 'string') {
        const msg = JSON.parse(data);
        if (msg.type === 'error') log(`points feed: ${msg.message}`, 'error');
        return;
      }
      showPoints(data);
    },
    close: (ev, wasOpen, delay) => {
      stats.connected = false;
      updateConnection();
      const why = ev.code === 1008 ? ' (refused: wrong token?)' : '';
      setBanner('points', `Lost the connection to the server${why}; reconnecting in ${(delay / 1000).toFixed(1)} s…`);
      if (wasOpen) log('the point feed closed; reconnecting', 'error');
    },
  });
  poseFeed = new Feed('pose', `${wsBase}/ws/pose/${encodeURIComponent(sensor)}?format=json&rate=60`, {
    open: () => { stats.poseConnected = true; setBanner('pose', null); },
    message: (data) => {
      const msg = JSON.parse(data);
      if (msg.type === 'skeleton') setSkeleton(msg);
      else if (msg.type === 'pose') {
        stats.poses += 1;
        poseTimes.push(performance.now());
        if (msg.latency_ms && msg.latency_ms.total !== undefined) stats.latencyMs = msg.latency_ms.total;
        showPose(msg);
      } else if (msg.type === 'error') log(`pose stream: ${msg.message}`, 'error');
    },
    close: () => { stats.poseConnected = false; },
  });
}

function updateConnection() {
  const dot = $('connDot');
  dot.classList.toggle('on', stats.connected && serverUp);
  dot.classList.toggle('wait', !stats.connected && serverUp);
  $('connText').textContent = !serverUp ? 'server unreachable' : stats.connected ? 'live' : 'connecting…';
}

// --- panel: sensors, calibration, recording, figures -------------------------------------------

let serverUp = true;
let current = params.get('sensor') || null;
let calibrationKey = null;

async function refreshSensors() {
  let list;
  try {
    list = await api('GET', '/api/sensors');
  } catch (e) {
    if (serverUp) log(`server unreachable (${e.message}); retrying`, 'error');
    serverUp = false;
    setBanner('server', 'The server cannot be reached. Is movin still running? Retrying every 2 s…');
    updateConnection();
    return;
  }
  if (!serverUp) log('the server is back', 'ok');
  serverUp = true;
  setBanner('server', null);
  const sel = $('sensor');
  const names = list.map((s) => s.sensor);
  if (!current && names.length) current = names.includes('demo') ? 'demo' : names[0];
  const options = [...new Set([...names, ...(current ? [current] : [])])];
  if (sel.dataset.names !== options.join('\n')) {
    sel.replaceChildren(...(options.length ? options : ['']).map((n) => {
      const o = document.createElement('option');
      o.value = n;
      o.textContent = n ? (names.includes(n) ? n : `${n} (not connected)`) : '(waiting for sensors)';
      return o;
    }));
    sel.dataset.names = options.join('\n');
  }
  sel.value = current || '';
  setBanner('sensors', names.length ? null : 'No sensor is connected yet: start `movin demo`, or point a driver at /ws/lidar/NAME.', 'warn');
  if (current && stats.sensor !== current) {
    stats.sensor = current;
    connectFeeds(current);
    calibrationKey = null;
    refreshRecordings();
  }
  const info = list.find((s) => s.sensor === current);
  showSensorInfo(info);
  updateConnection();
}

function showSensorInfo(info) {
  const badge = $('state');
  const state = info ? (info.stale ? 'stale' : info.state) : 'offline';
  stats.state = state;
  badge.textContent = { lost: 'no person in view', uncalibrated: 'not calibrated',
    stale: info && `no frames for ${Math.round(info.last_frame_age_s)} s` }[state] || state;
  badge.className = `badge ${state === 'stale' ? 'offline' : state}`;
  const source = info && info.source ? info.source.split('/').pop() : '';
  $('source').textContent = source ? `via ${source}` : '';
  $('source').title = info && info.source ? info.source : '';
  stats.dropped = info ? info.frames_dropped : null;
  const calibrated = info ? info.calibrated : null;
  const key = info ? `${info.calibrated}` : 'none';
  if (key !== calibrationKey) { calibrationKey = key; refreshCalibration(); }
  stats.calibrated = calibrated;
  const silentFor = (performance.now() - lastFrameAt) / 1000;
  if (info && stats.connected && silentFor > SILENT_AFTER_S) {
    setBanner('silent', `Sensor ${current} is silent: no frames for ${silentFor.toFixed(0)} s. Is its driver running?`, 'warn');
  } else setBanner('silent', null);
}

const deg = (r) => `${(r * 180 / Math.PI).toFixed(1)}°`;
async function refreshCalibration() {
  if (!current) return;
  try {
    const doc = await api('GET', `/api/sensors/${encodeURIComponent(current)}/calibration?background=false`);
    const g = doc.ground;
    $('calGround').textContent = g ? `sensor ${g.height.toFixed(2)} m up, pitch ${deg(g.pitch)}, roll ${deg(g.roll)}` : 'not estimated';
    $('calBackground').textContent = doc.background ? `${doc.background.kind} model` : 'not captured';
    $('calCreated').textContent = doc.created ? new Date(doc.created).toLocaleString() : '—';
    if (doc.sensor) buildFov(doc.sensor);
    stats.calibrationCreated = doc.created;
  } catch (e) {
    if (e.status === 404) {
      $('calGround').textContent = 'not estimated';
      $('calBackground').textContent = 'not captured';
      $('calCreated').textContent = '—';
      stats.calibrationCreated = null;
    } else if (e.status) log(`calibration: ${e.message}`, 'error');
  }
}

function busy(button, on, label) {
  button.disabled = on;
  button.classList.toggle('busy', on);
  if (label !== undefined) button.textContent = label;
}

$('sensor').addEventListener('change', (ev) => {
  current = ev.target.value || null;
  refreshSensors();
});

$('btnGround').addEventListener('click', async () => {
  if (!current) return;
  const b = $('btnGround');
  busy(b, true, 'Estimating…');
  try {
    const r = await api('POST', `/api/sensors/${encodeURIComponent(current)}/calibration/ground`, {});
    const g = r.ground;
    log(g ? `ground estimated: sensor ${g.height.toFixed(2)} m above the floor, pitch ${deg(g.pitch)}, roll ${deg(g.roll)}`
      : 'ground estimated', 'ok');
    cameraFramed = userMovedCamera;
  } catch (e) {
    log(`calibration failed: ${e.message}`, 'error');
  } finally {
    busy(b, false, 'Estimate ground');
    calibrationKey = null;
    refreshSensors();
  }
});

function countdown(seconds) {
  const el = $('countdown');
  return new Promise((resolve) => {
    if (seconds <= 0) { resolve(); return; }
    let left = seconds;
    const show = () => { el.innerHTML = `<b>${left}</b><span>step out of the sensor's view</span>`; };
    el.classList.remove('hidden');
    show();
    const t = setInterval(() => {
      left -= 1;
      if (left <= 0) { clearInterval(t); el.classList.add('hidden'); resolve(); } else show();
    }, 1000);
  });
}

$('btnBackground').addEventListener('click', async () => {
  if (!current) return;
  const b = $('btnBackground');
  busy(b, true, 'Get ready…');
  try {
    await countdown(Number($('delay').value));
    busy(b, true, 'Capturing…');
    log('capturing the empty room…');
    const r = await api('POST', `/api/sensors/${encodeURIComponent(current)}/calibration/background`,
      { frames: 20, wait: true, timeout_s: 30 });
    if (r.status === 'done') log(`background captured from ${r.captured ?? r.frames} frames`, 'ok');
    else log(`background capture is still running (${r.status})`);
  } catch (e) {
    log(`calibration failed: ${e.message}`, 'error');
  } finally {
    busy(b, false, 'Capture background');
    calibrationKey = null;
    refreshSensors();
  }
});

let resetArmed = null;
$('btnReset').addEventListener('click', async () => {
  const b = $('btnReset');
  if (!current) return;
  if (!resetArmed) {  // two clicks instead of a dialog: nothing modal in the way of the live view
    b.textContent = 'Click again to forget the calibration';
    b.classList.add('armed');
    resetArmed = setTimeout(() => { resetArmed = null; b.textContent = 'Reset calibration'; b.classList.remove('armed'); }, 3000);
    return;
  }
  clearTimeout(resetArmed);
  resetArmed = null;
  b.classList.remove('armed');
  busy(b, true, 'Resetting…');
  try {
    await api('DELETE', `/api/sensors/${encodeURIComponent(current)}/calibration`);
    log('calibration reset: estimate the ground and capture the background again', 'ok');
  } catch (e) {
    log(`reset failed: ${e.message}`, 'error');
  } finally {
    busy(b, false, 'Reset calibration');
    calibrationKey = null;
    refreshSensors();
  }
});

// recording
let recording = null; // {id, startedAt}
function showRecording() {
  const b = $('btnRecord');
  b.classList.toggle('on', !!recording);
  $('recLabel').textContent = recording ? 'Stop recording' : 'Start recording';
  if (!recording) $('recTime').textContent = '';
}
function showDownload(info) {
  const a = $('bvhLink');
  if (!info) { a.classList.add('hidden'); $('recInfo').textContent = ''; return; }
  a.href = info.bvh + (token ? `?token=${encodeURIComponent(token)}` : '');
  a.setAttribute('download', `${info.id}.bvh`);
  a.textContent = `Download BVH · ${info.id}`;
  a.classList.remove('hidden');
  $('recInfo').textContent = `${info.poses} poses, ${info.duration_s.toFixed(1)} s · ` +
    `raw frames: ${info.mcap.split('/').pop()}`;
}
// A recording whose writes fail (disk full) stops on the server with state "failed" and an error:
// the panel polls while recording, and shows the failure and the server's low-space warning.
let shownFailure = null;
function showFailure(info) {
  const el = $('recError');
  if (!info) { el.classList.add('hidden'); el.textContent = ''; return; }
  el.textContent = info.id === '(not started)' ? `Recording not started: ${info.error}`
    : `Recording ${info.id} failed: ${info.error}`;
  el.classList.remove('hidden');
  if (shownFailure !== info.id) {
    shownFailure = info.id;
    log(`recording ${info.id} failed: ${info.error}`, 'error');
  }
}
async function refreshDisk() {
  try {
    const health = await api('GET', '/api/health');
    const el = $('diskWarning');
    const warning = (health.warnings || []).join(' · ');
    el.textContent = warning;
    el.classList.toggle('hidden', !warning);
  } catch (e) { /* the sensor poll reports an unreachable server */ }
}
async function refreshRecordings() {
  try {
    const list = await api('GET', '/api/recordings');
    const mine = list.filter((r) => r.sensor === current);
    const active = mine.find((r) => r.active);
    recording = active ? { id: active.id, startedAt: Date.now() - 1000 * active.duration_s } : null;
    showRecording();
    showDownload(mine.find((r) => !r.active && r.poses > 0 && r.state !== 'failed') || null);
    const latest = mine[0];
    showFailure(latest && latest.state === 'failed' ? latest : null);
  } catch (e) {
    if (e.status && e.status !== 404) log(`recordings: ${e.message}`, 'error');
  }
  refreshDisk();
}
setInterval(() => { if (recording || shownFailure) refreshRecordings(); }, 2000);
$('btnRecord').addEventListener('click', async () => {
  if (!current) return;
  const b = $('btnRecord');
  b.disabled = true;
  try {
    if (!recording) {
      const r = await api('POST', `/api/sensors/${encodeURIComponent(current)}/recordings`);
      recording = { id: r.id, startedAt: Date.now() };
      showFailure(null);
      log(`recording ${r.id} started`, 'ok');
    } else {
      const r = await api('POST', `/api/sensors/${encodeURIComponent(current)}/recordings/stop`);
      recording = null;
      log(`recording ${r.id} saved: ${r.poses} poses, ${r.duration_s.toFixed(1)} s`, 'ok');
      showDownload(r);
    }
  } catch (e) {
    log(`recording: ${e.message}`, 'error');
    await refreshRecordings();
    if (e.status === 507) showFailure({ id: '(not started)', error: e.message });
  } finally {
    b.disabled = false;
    showRecording();
  }
});

// live figures, once a second
function rate(times, now) {
  while (times.length && now - times[0] > 2000) times.shift();
  if (times.length < 2) return 0;
  return (times.length - 1) / ((times[times.length - 1] - times[0]) / 1000);
}
function median(a) {
  if (!a.length) return null;
  const s = [...a].sort((x, y) => x - y);
  return s[Math.floor(s.length / 2)];
}
setInterval(() => {
  const now = performance.now();
  if (now - lastFrameAt > 2000) frameTimes.length = 0;
  if (now - lastPoseAt > 2000) poseTimes.length = 0;
  stats.fps = rate(frameTimes, now);
  stats.posesPerSecond = rate(poseTimes, now);
  stats.drawsPerSecond = rate(drawTimes, now);
  if (now - lastDisplayAt > 2000) { applied.length = 0; stats.displayRate = false; }
  stats.poseToApplyMs = median(applied);
  const lat = median(latencies);
  $('figFps').textContent = stats.connected ? stats.fps.toFixed(1) : '—';
  $('figPoints').textContent = stats.frames ? stats.points.toLocaleString() : '—';
  $('figPerson').textContent = stats.frames ? stats.person.toLocaleString() : '—';
  $('figLatency').textContent = lat === null ? '—' : lat.toFixed(1);
  $('figDropped').textContent = stats.dropped === null ? '—' : String(stats.dropped + stats.skipped);
  $('figDropped').title = `dropped by the server: ${stats.dropped ?? '—'}, skipped by this page: ${stats.skipped}`;
  $('figPoses').textContent = stats.poseConnected ? stats.posesPerSecond.toFixed(1) : '—';
  $('figApply').textContent = stats.poseToApplyMs === null ? '—' : stats.poseToApplyMs.toFixed(1);
  $('figDraws').textContent = stats.renders ? stats.drawsPerSecond.toFixed(0) : '—';
  if (recording) {
    const s = Math.floor((Date.now() - recording.startedAt) / 1000);
    $('recTime').textContent = `● ${String(Math.floor(s / 60)).padStart(2, '0')}:${String(s % 60).padStart(2, '0')}`;
  }
}, 1000);

setInterval(refreshSensors, 2000);
refreshSensors();
log('viewer started');
