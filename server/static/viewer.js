// ColDE live viewer: polls the service (so it reconnects by itself after a restart), shows
// the live frame and depth, the growing mesh with the camera path and the holes, and a hole
// list a clinician can act on. The token, when the server has one, comes from ?token=.
import * as THREE from 'three';
import { OrbitControls } from '/static/vendor/OrbitControls.js';
import { PLYLoader } from '/static/vendor/PLYLoader.js';

const params = new URLSearchParams(location.search);
const token = params.get('token') || '';
const headers = token ? { Authorization: `Bearer ${token}` } : {};
const $ = (id) => document.getElementById(id);
const POLL_MS = 500, HOLES_MS = 1000, LOST_HOLD_MS = 4000;

async function api(path, kind = 'json') {
  const r = await fetch(path, { headers, cache: 'no-store' });
  if (!r.ok) {
    const e = new Error(`${path}: HTTP ${r.status}`);
    e.status = r.status;
    throw e;
  }
  if (kind === 'json') return r.json();
  if (kind === 'text') return r.text();
  if (kind === 'blob') return r.blob();
  return r.arrayBuffer();
}

// -- the 3D scene -----------------------------------------------------------------------------
const canvas = $('canvas');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x06080a);
const camera = new THREE.PerspectiveCamera(50, 1, 0.01, 1e6);
camera.position.set(0, 0, 100);
const controls = new OrbitControls(camera, canvas);
controls.enableDamping = true;
scene.add(new THREE.HemisphereLight(0xffffff, 0x334455, 1.4));
const headlight = new THREE.DirectionalLight(0xffffff, 1.2);
camera.add(headlight);
scene.add(camera);
const holeGroup = new THREE.Group();
scene.add(holeGroup);
let meshObject = null, pathObject = null, camMarker = null;
const loader = new PLYLoader();

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(1, h);
    camera.updateProjectionMatrix();
  }
}

const state = { lostCount: 0, lostUntil: 0, sid: null, meshVersion: -1, lastFrame: null, holes: [], firstSeen: new Map(), poses: [], fitted: false, lastHolesFetch: 0, loadingMesh: false, scale: 1, units: {} };

function fitView() {
  if (!meshObject) return;
  const box = new THREE.Box3().setFromObject(meshObject);
  const sphere = box.getBoundingSphere(new THREE.Sphere());
  const r = Math.max(sphere.radius, 1e-3);
  controls.target.copy(sphere.center);
  camera.position.copy(sphere.center).add(new THREE.Vector3(0, r * 0.6, r * 2.4));
  camera.near = r / 500;
  camera.far = r * 50;
  camera.updateProjectionMatrix();
  state.fitted = true;
}
$('reset').addEventListener('click', () => { $('follow').checked = false; fitView(); });

function followCamera() {
  const last = state.poses[state.poses.length - 1];
  if (!last) return;
  const d = state.scale * 1.2;
  const fwd = new THREE.Vector3(0, 0, 1).applyQuaternion(last.q);
  const up = new THREE.Vector3(0, -1, 0).applyQuaternion(last.q);
  camera.position.copy(last.p).addScaledVector(fwd, -d).addScaledVector(up, 0.35 * d);
  controls.target.copy(last.p).addScaledVector(fwd, d);
  camera.up.copy(up);
}

function animate() {
  resize();
  if ($('follow').checked) followCamera(); else camera.up.set(0, 1, 0);
  controls.update();
  renderer.render(scene, camera);
  placeLabels();
  requestAnimationFrame(animate);
}
requestAnimationFrame(animate);

async function loadMesh(version) {
  state.loadingMesh = true;
  try {
    const buf = await api(`/v1/sessions/${state.sid}/mesh?format=ply`, 'buffer');
    const geometry = buf.byteLength > 200 ? loader.parse(buf) : null;
    if (geometry && geometry.index && geometry.index.count > 0) {
      geometry.computeVertexNormals();
      const material = new THREE.MeshStandardMaterial({ vertexColors: geometry.hasAttribute('color'), side: THREE.DoubleSide, roughness: 0.8, metalness: 0 });
      const mesh = new THREE.Mesh(geometry, material);
      if (meshObject) { scene.remove(meshObject); meshObject.geometry.dispose(); meshObject.material.dispose(); }
      meshObject = mesh;
      scene.add(mesh);
      if (!state.fitted) fitView();
    }
    state.meshVersion = version;
    await loadTrajectory();
  } finally {
    state.loadingMesh = false;
  }
}

async function loadTrajectory() {
  const text = await api(`/v1/sessions/${state.sid}/trajectory`, 'text');
  state.poses = text.trim().split('\n').filter(Boolean).map((line) => {
    const v = line.trim().split(/\s+/).map(Number);
    return { p: new THREE.Vector3(v[1], v[2], v[3]), q: new THREE.Quaternion(v[4], v[5], v[6], v[7]) };
  });
  if (pathObject) { scene.remove(pathObject); pathObject.geometry.dispose(); }
  if (state.poses.length > 1) {
    const g = new THREE.BufferGeometry().setFromPoints(state.poses.map((x) => x.p));
    pathObject = new THREE.Line(g, new THREE.LineBasicMaterial({ color: 0xffd23f }));
    scene.add(pathObject);
    if (!camMarker) {
      camMarker = new THREE.Mesh(new THREE.SphereGeometry(1, 16, 12), new THREE.MeshBasicMaterial({ color: 0xffd23f }));
      scene.add(camMarker);
    }
    camMarker.position.copy(state.poses[state.poses.length - 1].p);
    camMarker.scale.setScalar(state.scale * 0.08);
  }
}

// -- holes ------------------------------------------------------------------------------------
function showHoles(report) {
  const now = Date.now();
  for (const h of report.holes) if (!state.firstSeen.has(h.id)) state.firstSeen.set(h.id, now);
  state.holes = report.holes;
  state.units = report.units || {};
  holeGroup.clear();
  const red = new THREE.Color(0xff3b3b);
  for (const h of report.holes) {
    const r = Math.max(Math.sqrt(h.area / Math.PI), state.scale * 0.05);
    const ring = new THREE.Mesh(new THREE.SphereGeometry(r, 20, 14), new THREE.MeshBasicMaterial({ color: red, transparent: true, opacity: 0.35, depthWrite: false }));
    ring.position.set(...h.center);
    ring.userData.hole = h;
    holeGroup.add(ring);
    if (h.points && h.points.length) {
      const g = new THREE.BufferGeometry().setFromPoints(h.points.map((p) => new THREE.Vector3(...p)));
      holeGroup.add(new THREE.Points(g, new THREE.PointsMaterial({ color: red, size: state.scale * 0.04 })));
    }
  }
  renderHoleList();
}

function placeLabels() {
  const box = $('labels');
  const w = canvas.clientWidth, h = canvas.clientHeight;
  const wanted = holeGroup.children.filter((o) => o.userData.hole);
  while (box.children.length < wanted.length) box.appendChild(document.createElement('div')).className = 'label';
  while (box.children.length > wanted.length) box.lastChild.remove();
  wanted.forEach((o, i) => {
    const p = o.position.clone().project(camera);
    const el = box.children[i];
    const visible = p.z < 1 && Math.abs(p.x) <= 1 && Math.abs(p.y) <= 1;
    el.style.display = visible ? 'block' : 'none';
    el.style.left = `${((p.x + 1) / 2) * w}px`;
    el.style.top = `${((1 - p.y) / 2) * h}px`;
    el.textContent = `#${o.userData.hole.id}`;
  });
}

const num = (x) => Number(x.toPrecision(3)).toString();

function ago(ms) {
  const s = Math.round(ms / 1000);
  return s < 60 ? `${s} s ago` : `${Math.floor(s / 60)} min ${s % 60} s ago`;
}

function renderHoleList() {
  const list = $('holes');
  const sort = $('sort').value;
  const holes = [...state.holes].sort((a, b) => (sort === 'largest' ? b.area - a.area : b.first_seen_frame - a.first_seen_frame || b.area - a.area));
  list.replaceChildren(...holes.map((h) => {
    const li = document.createElement('li');
    li.dataset.id = h.id;
    const where = document.createElement('div');
    where.className = 'where';
    where.textContent = `#${h.id}  ${h.clock} o'clock`;
    const meta = document.createElement('div');
    meta.className = 'meta';
    const since = state.firstSeen.has(h.id) ? ago(Date.now() - state.firstSeen.get(h.id)) : '';
    const cm = h.area_cm2 != null;
    meta.textContent = cm
      ? `${h.distance_cm.toFixed(1)} cm along the path · ${h.area_cm2.toFixed(1)} cm² (${(100 * h.area_fraction).toFixed(1)}% of wall) · appeared ${since} (frame ${h.first_seen_frame})`
      : `${num(h.distance)} along the path · size ${num(h.area)} (${(100 * h.area_fraction).toFixed(1)}% of wall) · appeared ${since} (frame ${h.first_seen_frame})`;
    li.title = cm ? `centimetres by ${state.units.source || 'the map\'s scale'}` : 'distance and size are in the reconstruction\'s units (the depth network\'s scale)';
    li.append(where, meta);
    return li;
  }));
  $('hole-count').textContent = String(holes.length);
  $('no-holes').classList.toggle('hidden', holes.length > 0);
}
$('sort').addEventListener('change', renderHoleList);

// -- status -----------------------------------------------------------------------------------
function showStatus(s) {
  const pill = $('tracking');
  const t = s.tracking;
  pill.className = `pill ${t}`;
  pill.textContent = t === 'tracked' ? '✓ TRACKING' : t === 'lost' ? '⚠ LOST' : t === 'skipped' ? '⏸ NO GEOMETRY' : 'WAITING';
  pill.title = t === 'skipped' ? `frames kept out of the map: ${s.skip_reason}` : '';
  $('fps').textContent = s.live.fps ? s.live.fps.toFixed(1) : '-';
  $('latency').textContent = s.live.latency_ms ? `${Math.round(s.live.latency_ms.p50)} / ${Math.round(s.live.latency_ms.p95)} ms` : '-';
  const f = s.frames;
  $('dropped').textContent = f.received ? `${f.dropped} (${((100 * f.dropped) / f.received).toFixed(0)}%)` : '0';
  $('frames').textContent = String(f.received);
  $('skipped').textContent = String(f.skipped || 0);
  // what the service sustains; what it sheds when the cores are short (fusion/budget.py)
  const b = s.budget;
  $('budget').textContent = b && b.received_fps ? b.summary.split(';')[0] : '-';
  $('budget-pill').title = b && b.shedding.length ? `shedding: ${b.shedding.join('; ')}` : 'nothing shed';
  $('budget-pill').classList.toggle('lost', Boolean(b && b.level));
  // no figure until the path is longer than its two open ends (coverage.judged false)
  const judged = s.coverage.judged !== false;
  const pct = judged ? Math.round(100 * (s.coverage.fraction || 0)) : 0;
  $('coverage-text').textContent = judged ? `${pct}%` : '\u2014';
  $('coverage-text').title = judged ? 'share of the travelled wall seen' : 'not judged yet: too little of the path lies between its two open ends';
  $('coverage-fill').style.width = `${pct}%`;
  $('coverage-bar').setAttribute('aria-valuenow', String(pct));
  state.scale = s.depth_scale || state.scale;
  // a loss between two polls would flash by unseen: hold the banner for a few seconds
  if (f.lost > state.lostCount) state.lostUntil = Date.now() + LOST_HOLD_MS;
  state.lostCount = f.lost;
  banner(t === 'lost' ? 'lost' : Date.now() < state.lostUntil ? 'was-lost' : null);
}

function banner(kind) {
  const b = $('banner');
  if (kind === 'lost') {
    b.className = 'banner';
    b.textContent = '⚠ TRACKING LOST: new wall is not being mapped. Hold still or go back to wall already seen.';
  } else if (kind === 'was-lost') {
    b.className = 'banner';
    b.textContent = '⚠ TRACKING LOST a moment ago, now tracking again: check that the wall just passed was mapped.';
  } else if (kind === 'offline') {
    b.className = 'banner offline';
    b.textContent = '⚠ Service unreachable: reconnecting…';
  } else {
    b.className = 'banner hidden';
    b.textContent = '';
  }
}

async function loadImages(index) {
  const [frame, depth] = await Promise.all([api(`/v1/sessions/${state.sid}/frame.jpg`, 'blob'), api(`/v1/sessions/${state.sid}/depth.png`, 'blob')]);
  for (const [id, blob] of [['frame', frame], ['depth', depth]]) {
    const img = $(id);
    const old = img.src;
    img.src = URL.createObjectURL(blob);
    if (old.startsWith('blob:')) URL.revokeObjectURL(old);
  }
  $('frame-index').textContent = `(frame ${index})`;
}

function updatePicker(sessions) {
  const sel = $('session');
  const chosen = sel.value;
  const ids = sessions.map((s) => s.session_id);
  const have = [...sel.options].slice(1).map((o) => o.value);
  if (ids.join() !== have.join()) {
    sel.replaceChildren(new Option('follow the latest', ''), ...sessions.map((s) => new Option(`${s.session_id} (${s.frames} frames)`, s.session_id)));
    sel.value = ids.includes(chosen) ? chosen : '';
  }
}

function switchTo(sid) {
  state.sid = sid;
  state.meshVersion = -1;
  state.lastFrame = null;
  state.fitted = false;
  state.firstSeen.clear();
  state.lostCount = 0;
  state.lostUntil = 0;
  holeGroup.clear();
  if (meshObject) { scene.remove(meshObject); meshObject = null; }
}

// the withdrawal report so far, opened as a page of its own (fetched with the token, shown from a blob)
$('report').addEventListener('click', async () => {
  if (!state.sid) return;
  const tab = window.open('', '_blank');
  try {
    const page = await api(`/v1/sessions/${state.sid}/report`, 'blob');
    const url = URL.createObjectURL(new Blob([page], { type: 'text/html' }));
    if (tab) tab.location = url; else location.assign(url);
  } catch (e) {
    if (tab) tab.close();
    $('connection').textContent = `the report could not be made: ${e.message}`;
  }
});

async function poll() {
  try {
    const { sessions } = await api('/v1/sessions');
    updatePicker(sessions);
    const sid = $('session').value || (sessions[0] && sessions[0].session_id);
    $('connection').textContent = `connected to ${location.host}${sid ? ` · session ${sid}` : ' · no session yet'}`;
    if (!sid) { banner(null); return; }
    if (sid !== state.sid) switchTo(sid);
    const s = await api(`/v1/sessions/${sid}`);
    showStatus(s);
    if (s.live.last_frame !== null && s.live.last_frame !== state.lastFrame) {
      state.lastFrame = s.live.last_frame;
      loadImages(s.live.last_frame).catch(() => {});
    }
    if (s.mesh.version !== state.meshVersion && !state.loadingMesh) loadMesh(s.mesh.version).catch(() => {});
    if (Date.now() - state.lastHolesFetch > HOLES_MS) {
      state.lastHolesFetch = Date.now();
      showHoles(await api(`/v1/sessions/${sid}/holes`));
    }
  } catch (e) {
    if (e.status === 401) {
      $('connection').textContent = 'the server wants an API token: open this page as /?token=<token>';
    } else if (e.status === 404) {
      state.sid = null;
    } else {
      banner('offline');
      $('connection').textContent = `cannot reach ${location.host}: retrying`;
    }
  } finally {
    setTimeout(poll, POLL_MS);
  }
}
poll();
window.coldeViewer = { state, scene, renderer };
