// vrmi doctor client: joins a room over WSS, draws the patient's skinned hand (GLB)
// and drives its bones from the streamed rotations, interpolating between frames.
// three.js comes from the server's /three/ (node_modules, no CDN).
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { DRACOLoader } from 'three/addons/loaders/DRACOLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { VRButton } from 'three/addons/webxr/VRButton.js';
import * as wire from './wire.js';

const $ = (id) => document.getElementById(id);
const fragment = new URLSearchParams(location.hash.slice(1));
let token = fragment.get('doctor');
$('panel').open = window.innerWidth > 700; // leave small screens to the hand
const HISTORY = 60 * 60 * 30; // an hour at 30 Hz
const STATS_WINDOW = 300;

// --- scene -------------------------------------------------------------------------------
const renderer = new THREE.WebGLRenderer({ antialias: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
renderer.setSize(window.innerWidth, window.innerHeight);
renderer.xr.enabled = true;
$('view').appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x20242a);
const camera = new THREE.PerspectiveCamera(50, window.innerWidth / window.innerHeight, 0.01, 20);
camera.position.set(0, 0, 0.45);
const controls = new OrbitControls(camera, renderer.domElement); // orbit, zoom, pan
controls.enableDamping = true;

const hemi = new THREE.HemisphereLight(0xffffff, 0x303040, 1.0);
const key = new THREE.DirectionalLight(0xffffff, 2.0);
const fill = new THREE.DirectionalLight(0xffffff, 0.6);
scene.add(hemi, key, fill);
const LIGHTING = {
  studio: () => { hemi.intensity = 1.0; key.intensity = 2.0; key.position.set(0.5, 1, 1); fill.intensity = 0.6; fill.position.set(-1, 0.2, 0.5); },
  soft: () => { hemi.intensity = 2.6; key.intensity = 0.3; key.position.set(0, 1, 1); fill.intensity = 0; },
  // Light grazing the skin shows relief (swelling, nodules) that flat light hides.
  raking: () => { hemi.intensity = 0.25; key.intensity = 3.5; key.position.set(1, 0.08, 0.1); fill.intensity = 0; },
};
LIGHTING.studio();

// handRoot is what the doctor grabs in VR; recenter puts the hand's middle at its origin.
const handRoot = new THREE.Group();
const recenter = new THREE.Group();
handRoot.add(recenter);
scene.add(handRoot);

const hand = { scene: null, mesh: null, bones: [], root: null, rootRest: new THREE.Vector3(),
  helper: null, base: null, texture: null, confidence: null, textureSha: null, textureInfo: null, centred: false };
let stream = null;

// Per-frame meshes of a reconstruction session (vrmi reconstruct), in camera space
// (x right, y down, z forward): turned 180° about X into three's y-up, as the GLB's
// camera_space node does, and centred on the first mesh.
const scanRoot = new THREE.Group();
scanRoot.rotation.x = Math.PI;
const scanMesh = new THREE.Mesh(new THREE.BufferGeometry(),
  new THREE.MeshStandardMaterial({ vertexColors: true, side: THREE.DoubleSide }));
scanMesh.frustumCulled = false;
scanRoot.add(scanMesh);
handRoot.add(scanRoot);
let scans = []; // [{captureUs, geometry}]
let scanShown = null;

// The skin as each key frame of a recording saw it (vrmi upload's "keyframes" blob): the
// "skin at this moment" surface shows the last key frame at or before the playback time over
// the fused texture, blended in by its confidence (its alpha), so where that frame did not see
// the skin the fused texture shows (docs/texture.md). One key frame is decoded at a time; the
// one before stays shown meanwhile. They are shown only over the recording they are of (its
// SHA-256 heads the blob): an upload stopped halfway may leave the room another's.
let keyframes = []; // [{captureUs, data: ArrayBuffer}]
const moment = { sha: null, loads: 0, recording: null, index: -1, failed: -1, loading: false,
  texture: null, map: { value: null }, mix: { value: 0 } };

// --- received frames, playback state ----------------------------------------------------
const live = []; // frames as received (newest last), each with arrivalMs
let recording = [];
let recordingSha = null; // hex SHA-256 of the recording blob loaded
let recordingLoads = 0;
const view = { source: 'live', paused: false, speed: 1, playUs: 0, following: true };
const stats = { received: 0, rejected: 0, rendered: 0, latencies: [], arrivals: [], frameTimes: [], seqs: [],
  patient: 'connecting', server: 'connecting', offsetUs: 0, rttUs: null, samples: [],
  modelLoads: 0, lastDisplayed: null, lastBytes: 0, error: null, xrFrames: 0 };
let pendingLatency = [];

const nowUs = () => (performance.timeOrigin + performance.now()) * 1000;
const serverNowUs = () => nowUs() + stats.offsetUs;

function frames() { return { live, recording, reconstruction: scans }[view.source]; }

function push(list, value, limit) { list.push(value); if (list.length > limit) list.splice(0, list.length - limit); }

function median(values) {
  if (!values.length) return null;
  const s = [...values].sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}

// --- model and texture ---------------------------------------------------------------------
async function fetchBlob(name) {
  const r = await fetch(`/api/room/blob/${name}`, { headers: { Authorization: `Bearer ${token}` } });
  if (!r.ok) throw new Error(`${name}: HTTP ${r.status}`);
  return r.arrayBuffer();
}

async function loadModel() {
  const buffer = await fetchBlob('model');
  const gltf = await new GLTFLoader().parseAsync(buffer, '');
  if (hand.scene) recenter.remove(hand.scene);
  if (hand.helper) scene.remove(hand.helper);
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh) hand.mesh = o; });
  hand.mesh.frustumCulled = false; // its bounds are the bind pose's
  withMoment(hand.mesh.material);
  hand.base = hand.mesh.material.map;
  hand.scene = gltf.scene;
  const byName = Object.fromEntries(hand.mesh.skeleton.bones.map((b) => [b.name, b]));
  hand.bones = stream.moving.map((j) => byName[stream.joint_names[j]]);
  hand.root = hand.mesh.skeleton.bones.find((b) => !b.parent || !b.parent.isBone);
  hand.rootRest.copy(hand.root.position);
  hand.helper = new THREE.SkeletonHelper(gltf.scene);
  hand.helper.material.depthTest = false;
  recenter.add(gltf.scene);
  scene.add(hand.helper);
  hand.centred = false;
  stats.modelLoads++;
  applyViews();
}

// A live patient sends a texture update every few seconds: each replaces (and frees) the last.
let textureLoads = 0;
async function loadTexture(sha) {
  const load = ++textureLoads;
  const buffer = await fetchBlob('texture');
  const bitmap = await createImageBitmap(new Blob([buffer], { type: imageType(buffer) }),
    { premultiplyAlpha: 'none', colorSpaceConversion: 'none' });
  // A later load fetched the same texture or a newer one: an earlier one finishing last must not win.
  if (load !== textureLoads) { bitmap.close(); return; }
  const tex = new THREE.Texture(bitmap);
  tex.flipY = false; // glTF's UV convention, as the GLB's own texture
  tex.colorSpace = THREE.SRGBColorSpace;
  tex.needsUpdate = true;
  // The GPU copies and the decoded bitmap (a 1024² texture is 4 MB of each per update).
  if (hand.texture) { hand.texture.dispose(); hand.texture.image?.close?.(); }
  if (hand.confidence) hand.confidence.dispose();
  hand.texture = tex;
  hand.confidence = confidenceMap(bitmap);
  hand.textureSha = sha;
  hand.textureInfo = { bytes: buffer.byteLength, type: imageType(buffer), width: bitmap.width, height: bitmap.height };
  applyViews();
}

// The texture travels as WebP (protocol.md); PNG and JPEG are taken too, by their magic bytes.
function imageType(buffer) {
  const b = new Uint8Array(buffer, 0, Math.min(12, buffer.byteLength));
  const ascii = (from, to) => String.fromCharCode(...b.subarray(from, to));
  if (ascii(0, 4) === 'RIFF' && ascii(8, 12) === 'WEBP') return 'image/webp';
  if (b[0] === 0xff && b[1] === 0xd8) return 'image/jpeg';
  if (b[0] === 0x89 && ascii(1, 4) === 'PNG') return 'image/png';
  throw new Error('texture: not a WebP, JPEG or PNG image');
}

// The texture's alpha is its per-texel confidence (protocol.md): red = unseen, green = well seen.
function confidenceMap(bitmap) {
  const c = document.createElement('canvas');
  c.width = bitmap.width; c.height = bitmap.height;
  const ctx = c.getContext('2d');
  ctx.drawImage(bitmap, 0, 0);
  const img = ctx.getImageData(0, 0, c.width, c.height);
  const d = img.data;
  for (let i = 0; i < d.length; i += 4) {
    const a = d[i + 3] / 255;
    d[i] = 255 * (1 - a); d[i + 1] = 255 * a; d[i + 2] = 40; d[i + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
  const tex = new THREE.CanvasTexture(c);
  tex.flipY = false;
  tex.colorSpace = THREE.SRGBColorSpace;
  return tex;
}

// The GLB's material samples the key frame's partial beside its texture (a uniform pair, so
// showing another key frame swaps a texture and recompiles nothing).
// The partial is premultiplied by its alpha (decoded so): filtering and mipmaps then blend a
// seen texel with an unseen neighbour without the unseen one's black.
const MAP_CHUNK = '#include <map_fragment>';
function withMoment(material) {
  material.onBeforeCompile = (shader) => {
    if (!shader.fragmentShader.includes(MAP_CHUNK)) { fail('skin at this moment: three.js has no map_fragment chunk'); return; }
    shader.uniforms.momentMap = moment.map;
    shader.uniforms.momentMix = moment.mix;
    shader.fragmentShader = 'uniform sampler2D momentMap;\nuniform float momentMix;\n'
      + shader.fragmentShader.replace(MAP_CHUNK, `#ifdef USE_MAP
  vec4 sampledDiffuseColor = texture2D( map, vMapUv );
  vec4 momentColor = momentMix * texture2D( momentMap, vMapUv );
  diffuseColor *= vec4( sampledDiffuseColor.rgb * ( 1.0 - momentColor.a ) + momentColor.rgb, sampledDiffuseColor.a );
#endif`);
  };
}

async function loadKeyframes(sha) {
  if (sha === moment.sha) return; // a reconnect's state names the blob the page has
  const load = ++moment.loads;
  const got = wire.decodeKeyframes(await fetchBlob('keyframes'));
  if (load !== moment.loads) return; // a newer blob's load began meanwhile
  keyframes = got.items;
  Object.assign(moment, { sha, recording: got.recording, index: -1, failed: -1 });
  momentOption();
}

function momentOption() {
  const opt = $('surface').querySelector('option[value=moment]');
  const ours = recordingSha !== null && moment.recording === recordingSha;
  opt.disabled = !ours || keyframes.length === 0;
  opt.textContent = !keyframes.length || recordingSha === null ? 'skin at this moment'
    : ours ? `skin at this moment (${keyframes.length} key frames)`
    : 'skin at this moment (key frames of another recording)';
}

// Each frame: the key frame for the playback time (none before the first: the fused texture).
function updateMoment() {
  let k = -1;
  if ($('surface').value === 'moment' && view.source === 'recording' && moment.recording === recordingSha) {
    for (let hi = keyframes.length; hi - k > 1;) {
      const mid = (k + hi) >> 1;
      if (keyframes[mid].captureUs <= view.playUs) k = mid; else hi = mid;
    }
  }
  if (k >= 0 && k !== moment.index && k !== moment.failed && !moment.loading) showMoment(k);
  moment.mix.value = k >= 0 && moment.index >= 0 ? 1 : 0;
}

async function showMoment(k) {
  moment.loading = true;
  const list = keyframes;
  try {
    const data = list[k].data;
    const bitmap = await createImageBitmap(new Blob([data], { type: imageType(data) }),
      { premultiplyAlpha: 'premultiply', colorSpaceConversion: 'none' });
    if (list !== keyframes) { bitmap.close(); return; } // the key frames were replaced meanwhile
    const tex = new THREE.Texture(bitmap);
    tex.flipY = false;
    tex.colorSpace = THREE.SRGBColorSpace;
    tex.needsUpdate = true;
    if (moment.texture) { moment.texture.dispose(); moment.texture.image.close(); }
    moment.texture = tex;
    moment.map.value = tex;
    moment.index = k;
  } catch (e) {
    if (list === keyframes) moment.failed = k; // not retried every frame
    fail(`key frame at ${(list[k].captureUs / 1e6).toFixed(2)} s: ${e.message}`);
  } finally {
    moment.loading = false;
  }
}

function applyViews() {
  if (hand.mesh) {
    const m = hand.mesh.material;
    const surface = $('surface').value;
    m.map = surface === 'plain' ? null : surface === 'confidence' ? (hand.confidence || null) : (hand.texture || hand.base);
    m.color.set(surface === 'plain' ? 0xd9a38a : 0xffffff);
    m.wireframe = $('wireframe').checked;
    m.needsUpdate = true;
  }
  if (hand.helper) hand.helper.visible = $('skeleton').checked;
  LIGHTING[$('lighting').value]();
}

// --- posing ----------------------------------------------------------------------------
const qa = new THREE.Quaternion();
const qb = new THREE.Quaternion();

function applyPose(a, b, alpha) {
  if (!hand.mesh || !b.tracked) return false;
  if (!a.tracked) a = b;
  for (let k = 0; k < hand.bones.length; k++) {
    qa.fromArray(a.quats, 4 * k);
    qb.fromArray(b.quats, 4 * k);
    if (qa.dot(qb) < 0) qb.set(-qb.x, -qb.y, -qb.z, -qb.w); // the short way round
    hand.bones[k].quaternion.slerpQuaternions(qa, qb, alpha);
  }
  for (let i = 0; i < 3; i++) {
    hand.root.position.setComponent(i, hand.rootRest.getComponent(i) + a.translation[i] + (b.translation[i] - a.translation[i]) * alpha);
  }
  if (!hand.centred) centre();
  return true;
}

function centre() {
  handRoot.updateMatrixWorld(true);
  const box = new THREE.Box3().setFromObject(hand.mesh, true);
  const mid = box.getCenter(new THREE.Vector3());
  recenter.position.sub(handRoot.worldToLocal(mid));
  hand.centred = true;
}

function frameIntervalMs(list) {
  const n = list.length;
  if (n < 2) return 33;
  const d = [];
  for (let i = Math.max(1, n - 30); i < n; i++) d.push((list[i].captureUs - list[i - 1].captureUs) / 1000);
  return Math.min(200, Math.max(5, median(d)));
}

// The frame pair and blend factor to show now.
function choose(nowMs, dtMs) {
  const list = frames();
  if (!list.length) return null;
  if (view.source === 'live' && view.following) {
    // Live: ease from the previous frame to the newest over one frame interval after
    // its arrival, so 30 Hz poses move smoothly at the display's 60-90 Hz.
    const b = list[list.length - 1];
    const a = list.length > 1 ? list[list.length - 2] : b;
    const alpha = Math.min(1, Math.max(0, (nowMs - b.arrivalMs) / frameIntervalMs(list)));
    view.playUs = a.captureUs + (b.captureUs - a.captureUs) * alpha;
    return [a, b, alpha];
  }
  const first = list[0].captureUs;
  const last = list[list.length - 1].captureUs;
  if (!view.paused) view.playUs += dtMs * 1000 * view.speed;
  if (view.playUs > last && view.source !== 'live') view.playUs = first; // loop a recording or a reconstruction
  view.playUs = Math.min(last, Math.max(first, view.playUs));
  let lo = 0, hi = list.length - 1;
  while (hi - lo > 1) { const mid = (lo + hi) >> 1; if (list[mid].captureUs <= view.playUs) lo = mid; else hi = mid; }
  const a = list[lo], b = list[hi];
  const span = b.captureUs - a.captureUs;
  return [a, b, span > 0 ? Math.min(1, Math.max(0, (view.playUs - a.captureUs) / span)) : 1];
}

// --- the link to the server -----------------------------------------------------------------
let ws = null;
let retryMs = 250;

function onControl(msg) {
  if (msg.kind === 'pong' && typeof msg.t === 'number') {
    const t1 = nowUs();
    push(stats.samples, [t1 - msg.t, msg.server_us - (msg.t + t1) / 2], 8);
    const best = stats.samples.reduce((x, y) => (y[0] < x[0] ? y : x));
    stats.rttUs = best[0]; stats.offsetUs = best[1];
  } else if (msg.kind === 'state') {
    stats.patient = msg.patient;
    if (msg.stream) stream = msg.stream;
    const blobs = msg.blobs || {};
    if (blobs.model && stream) loadModel().catch(fail);
    if (blobs.texture) loadTexture(blobs.texture.sha256).catch(fail);
    if (blobs.recording) loadRecording().catch(fail);
    if (blobs.meshes) loadMeshes().catch(fail);
    if (blobs.keyframes) loadKeyframes(blobs.keyframes.sha256).catch(fail);
  } else if (msg.kind === 'blob') {
    if (msg.blob === 'model' && stream) loadModel().catch(fail);
    if (msg.blob === 'texture') loadTexture(msg.sha256).catch(fail);
    if (msg.blob === 'recording') loadRecording().catch(fail);
    if (msg.blob === 'meshes') loadMeshes().catch(fail);
    if (msg.blob === 'keyframes') loadKeyframes(msg.sha256).catch(fail);
  } else if (msg.kind === 'closed') {
    stats.patient = 'room closed';
  }
}

async function loadRecording() {
  const load = ++recordingLoads;
  const buffer = await fetchBlob('recording');
  const frames = wire.decodeRecording(buffer);
  const sha = wire.toHex(new Uint8Array(await crypto.subtle.digest('SHA-256', buffer)));
  if (load !== recordingLoads) return; // a newer recording's load began meanwhile
  recording = frames;
  recordingSha = sha;
  momentOption();
  const opt = $('source').querySelector('option[value=recording]');
  opt.disabled = false;
  opt.textContent = `recording (${recording.length} frames)`;
}

const draco = new DRACOLoader().setDecoderPath('/three/examples/jsm/libs/draco/');

async function loadMeshes() {
  const meshes = wire.decodeTimed(await fetchBlob('meshes'), 'meshes');
  const loaded = [];
  for (const m of meshes) {
    const geometry = await new Promise((resolve, reject) => draco.parse(m.data, resolve, reject));
    if (!geometry.attributes.normal) geometry.computeVertexNormals();
    loaded.push({ captureUs: m.captureUs, geometry });
  }
  for (const s of scans) s.geometry.dispose();
  scans = loaded;
  if (scans.length) {
    scans[0].geometry.computeBoundingBox();
    scans[0].geometry.boundingBox.getCenter(scanMesh.position).negate();
  }
  const opt = $('source').querySelector('option[value=reconstruction]');
  opt.disabled = false;
  opt.textContent = `reconstruction (${scans.length} meshes)`;
  if (!stream) { // a reconstruction session alone: nothing else to show
    $('source').value = 'reconstruction';
    $('source').dispatchEvent(new Event('change'));
  }
}

function showScan(s) {
  const colored = 'color' in s.geometry.attributes; // else a plain skin tone, not black
  if (scanMesh.material.vertexColors !== colored) {
    scanMesh.material.vertexColors = colored;
    scanMesh.material.color.set(colored ? 0xffffff : 0xd9a38a);
    scanMesh.material.needsUpdate = true;
  }
  scanMesh.geometry = s.geometry;
  scanShown = s;
}

function onPose(buffer) {
  const f = wire.decodePose(buffer);
  if (live.length && ((f.seq - live[live.length - 1].seq) >>> 0) >= 2 ** 31) return; // older
  f.arrivalMs = performance.now();
  f.shown = false;
  // Capture to arrival: the patient's pipeline and the network; the rest of the latency is display.
  push(stats.arrivals, (serverNowUs() - f.captureUs) / 1000, STATS_WINDOW);
  push(live, f, HISTORY);
  stats.received++;
  stats.lastBytes = buffer.byteLength;
  push(stats.seqs, f.seq, STATS_WINDOW);
  push(stats.frameTimes, f.arrivalMs, STATS_WINDOW);
}

function connect() {
  stats.server = 'connecting';
  ws = new WebSocket(`wss://${location.host}/ws/doctor`, ['vrmi.1', `bearer.${token}`]);
  ws.binaryType = 'arraybuffer';
  let pinger = null;
  ws.onopen = () => {
    stats.server = 'connected';
    retryMs = 250;
    let n = 0;
    const ping = () => {
      if (ws.readyState !== WebSocket.OPEN) return;
      ws.send(wire.encodeControl({ kind: 'ping', t: Math.round(nowUs()) }));
      pinger = setTimeout(ping, ++n < 8 ? 100 : 2000);
    };
    ping();
  };
  ws.onmessage = (ev) => {
    try {
      const type = wire.messageType(ev.data);
      if (type === wire.POSE) onPose(ev.data);
      else if (type === wire.CONTROL) onControl(wire.decodeControl(ev.data));
      else throw new wire.WireError(`unexpected message type ${type}`);
    } catch (e) {
      stats.rejected++;
      console.warn('vrmi: rejected a message:', e.message);
    }
  };
  ws.onclose = async () => {
    clearTimeout(pinger);
    const wasOpen = stats.server === 'connected';
    stats.server = 'disconnected';
    if (!wasOpen) {
      // A refused handshake looks like any other failure: ask the API why.
      const r = await fetch('/api/room', { headers: { Authorization: `Bearer ${token}` } }).catch(() => null);
      if (r && (r.status === 401 || r.status === 403)) {
        stats.server = `access denied (${r.status}): the link is invalid, expired or revoked`;
        return;
      }
    }
    setTimeout(connect, retryMs);
    retryMs = Math.min(5000, retryMs * 2);
  };
}

function fail(e) {
  stats.error = String(e && e.message ? e.message : e);
  console.error('vrmi:', stats.error);
}

// --- status line -----------------------------------------------------------------------
function lossPercent() {
  const s = stats.seqs;
  if (s.length < 2) return 0;
  const expected = ((s[s.length - 1] - s[0]) >>> 0) + 1;
  return Math.max(0, 100 * (1 - s.length / expected));
}

function fps() {
  const t = stats.frameTimes;
  const now = performance.now();
  let n = 0;
  for (let i = t.length - 1; i >= 0 && t[i] > now - 1000; i--) n++;
  return n;
}

function statusText() {
  if (stats.server !== 'connected') return [stats.server === 'connecting' ? 'connecting to the server…' : `server: ${stats.server}${stats.server === 'disconnected' ? ' — reconnecting' : ''}`, 'error'];
  const newest = live[live.length - 1];
  const parts = [];
  if (stats.patient === 'live') parts.push('patient live');
  // Frozen only if the doctor watches the live stream: a recording or a scan plays on without the patient.
  else if (stats.patient === 'offline') parts.push(view.source === 'live' ? 'PATIENT DISCONNECTED — hand frozen at the last pose received' : 'patient offline');
  else parts.push(`patient: ${stats.patient}`);
  if (newest && !newest.tracked && stats.patient === 'live') parts.push('hand not in view');
  const lat = median(stats.latencies);
  parts.push(`${fps()} fps`, `latency ${lat === null ? '–' : lat.toFixed(0)} ms`, `loss ${lossPercent().toFixed(1)} %`);
  if (stats.rttUs !== null) parts.push(`rtt ${(stats.rttUs / 1000).toFixed(1)} ms`);
  parts.push(stats.lastBytes ? `${stats.lastBytes} B/frame` : 'no frames yet');
  const mode = view.source !== 'live' ? view.source : view.following ? 'live' : 'review';
  parts.push(`${mode}${view.paused ? ' (paused)' : ''}${view.speed !== 1 ? ` ${view.speed}x` : ''}`);
  if (stats.error) parts.push(`error: ${stats.error}`);
  return [parts.join(' · '), stats.patient === 'live' ? '' : 'offline'];
}

// --- UI ----------------------------------------------------------------------------------
for (const id of ['wireframe', 'skeleton', 'surface', 'lighting']) $(id).addEventListener('change', applyViews);
$('pause').addEventListener('click', () => {
  view.paused = !view.paused;
  if (view.paused) view.following = false;
  $('pause').textContent = view.paused ? 'play' : 'pause';
});
$('live').addEventListener('click', () => {
  Object.assign(view, { source: 'live', paused: false, speed: 1, following: true });
  $('speed').value = '1'; $('source').value = 'live'; $('pause').textContent = 'pause';
});
$('speed').addEventListener('change', () => {
  view.speed = Number($('speed').value);
  if (view.speed !== 1) view.following = false; // slow motion reviews what was received
});
$('source').addEventListener('change', () => {
  view.source = $('source').value;
  view.following = view.source === 'live' && !view.paused && view.speed === 1;
  if (view.source !== 'live' && frames().length) view.playUs = frames()[0].captureUs;
});
$('scrub').addEventListener('input', () => {
  const list = frames();
  if (!list.length) return;
  view.following = false;
  view.paused = true;
  $('pause').textContent = 'play';
  const first = list[0].captureUs, last = list[list.length - 1].captureUs;
  view.playUs = first + (last - first) * Number($('scrub').value) / 1000;
});

async function setupRoom(key) {
  $('setup').hidden = false;
  $('panel').open = true;
  $('new-room').addEventListener('click', async () => {
    const r = await fetch('/api/rooms', { method: 'POST', headers: { Authorization: `Bearer ${key}` } });
    if (!r.ok) { stats.server = `cannot create a room (${r.status})`; return; }
    const room = await r.json();
    token = room.doctor_token;
    history.replaceState(null, '', `#doctor=${token}`);
    $('invite').hidden = false;
    $('invite-link').value = room.invite;
    $('invite-code').textContent = room.code;
    $('code-ttl').textContent = Math.round(room.code_expires_in_s / 60);
    $('new-room').disabled = true;
    connect();
  });
}

// --- VR: the hand in front of the doctor, grabbed, turned and scaled with both hands ------
// #...&xr=emulate: a browser without a headset gets IWER's emulated Meta Quest 3 (served
// from node_modules, as three is) to try the VR view; the tests drive the VR path this way.
let xrEmulator = null;
if (fragment.get('xr') === 'emulate') {
  try {
    const { XRDevice, metaQuest3 } = await import('/iwer/build/iwer.module.js');
    xrEmulator = new XRDevice(metaQuest3);
    xrEmulator.installRuntime({ forceInstall: true }); // over the browser's own navigator.xr
  } catch (e) {
    fail(`VR emulator unavailable (${e.message})`);
  }
}
document.body.appendChild(VRButton.createButton(renderer, { optionalFeatures: ['hand-tracking', 'local-floor'] }));
const grab = { placePending: false, saved: null, pending: [], holders: [], startDist: 0, startScale: 1 };
const inputs = [0, 1].map((i) => {
  const ray = renderer.xr.getController(i);
  const grip = renderer.xr.getControllerGrip(i);
  const xrHand = renderer.xr.getHand(i);
  const anchor = new THREE.Object3D();
  scene.add(ray, grip, xrHand, anchor);
  const input = { ray, grip, xrHand, anchor, isHand: false };
  ray.addEventListener('connected', (e) => { input.isHand = !!e.data.hand; });
  // select: trigger, or a pinch with tracked hands; squeeze: the grip button.
  for (const ev of ['selectstart', 'squeezestart']) ray.addEventListener(ev, () => startGrab(input));
  // An input that goes away while holding (controllers put down for hands) lets go.
  for (const ev of ['selectend', 'squeezeend', 'disconnected']) ray.addEventListener(ev, () => endGrab(input));
  return input;
});

const tmpA = new THREE.Vector3();
const tmpB = new THREE.Vector3();
function updateAnchor(input) {
  const j = input.xrHand.joints;
  if (input.isHand && j && j['thumb-tip'] && j['index-finger-tip'] && j.wrist) {
    j['thumb-tip'].getWorldPosition(tmpA);
    j['index-finger-tip'].getWorldPosition(tmpB);
    input.anchor.position.addVectors(tmpA, tmpB).multiplyScalar(0.5); // the pinch point
    j.wrist.getWorldQuaternion(input.anchor.quaternion);
  } else {
    input.grip.getWorldPosition(input.anchor.position);
    input.grip.getWorldQuaternion(input.anchor.quaternion);
  }
  input.anchor.updateMatrixWorld(true);
}

// A select (trigger, or a tracked hand's pinch) comes at the start of an XR frame, before three
// has read that frame's poses: a hand's joints are still those of the frame before, fingers not
// yet closed. So the grab takes hold in the frame loop, at the anchor as updated for this frame
// (else the hand model jumps by the fingers' travel, and the two-hand start distance is off).
function startGrab(input) {
  if (!grab.holders.includes(input) && !grab.pending.includes(input)) grab.pending.push(input);
}

function takeHold(input) {
  grab.holders.push(input);
  if (grab.holders.length === 1) input.anchor.attach(handRoot); // move and turn with it
  else {
    grab.startDist = grab.holders[0].anchor.position.distanceTo(grab.holders[1].anchor.position);
    grab.startScale = handRoot.scale.x;
  }
}

function endGrab(input) {
  grab.pending = grab.pending.filter((h) => h !== input);
  grab.holders = grab.holders.filter((h) => h !== input);
  if (handRoot.parent === input.anchor) {
    if (grab.holders.length) grab.holders[0].anchor.attach(handRoot);
    else scene.attach(handRoot);
  }
}

renderer.xr.addEventListener('sessionstart', () => {
  grab.saved = { position: handRoot.position.clone(), quaternion: handRoot.quaternion.clone(), scale: handRoot.scale.clone() };
  grab.placePending = true;
});
renderer.xr.addEventListener('sessionend', () => {
  scene.attach(handRoot);
  grab.pending = [];
  grab.holders = [];
  if (grab.saved) { handRoot.position.copy(grab.saved.position); handRoot.quaternion.copy(grab.saved.quaternion); handRoot.scale.copy(grab.saved.scale); }
});

function placeInFront() {
  const head = renderer.xr.getCamera();
  const pos = head.getWorldPosition(new THREE.Vector3());
  const dir = head.getWorldDirection(new THREE.Vector3());
  dir.y = 0;
  if (dir.lengthSq() < 1e-6) dir.set(0, 0, -1);
  dir.normalize();
  handRoot.position.copy(pos).addScaledVector(dir, 0.4).add(new THREE.Vector3(0, -0.1, 0));
  handRoot.rotation.set(0, Math.atan2(-dir.x, -dir.z), 0); // seen as the patient's camera saw it
  grab.placePending = false;
}

// --- the frame loop ------------------------------------------------------------------------
let lastMs = performance.now();
renderer.setAnimationLoop(() => {
  const nowMs = performance.now();
  // The frames drawn in the previous callback have been handed to the display by now.
  for (const f of pendingLatency) push(stats.latencies, (serverNowUs() - f.captureUs) / 1000, STATS_WINDOW);
  pendingLatency = [];
  const dt = nowMs - lastMs;
  lastMs = nowMs;
  if (renderer.xr.isPresenting) {
    if (grab.placePending) placeInFront();
    inputs.forEach(updateAnchor);
    grab.pending.splice(0).forEach(takeHold);
    if (grab.holders.length === 2) {
      const d = grab.holders[0].anchor.position.distanceTo(grab.holders[1].anchor.position);
      handRoot.scale.setScalar(Math.min(10, Math.max(0.1, grab.startScale * d / Math.max(grab.startDist, 1e-3))));
    }
  } else {
    controls.update();
  }
  const pick = choose(nowMs, dt);
  const scanning = view.source === 'reconstruction';
  scanMesh.visible = scanning;
  if (hand.scene) hand.scene.visible = !scanning;
  if (scanning) {
    if (pick) showScan(pick[2] < 0.5 ? pick[0] : pick[1]); // whole frames: meshes do not blend
  } else if (pick && applyPose(...pick)) {
    stats.lastDisplayed = pick[1].seq;
    if (view.source === 'live' && view.following && !pick[1].shown) {
      pick[1].shown = true;
      pendingLatency.push(pick[1]);
    }
  }
  updateMoment();
  if (!view.following && frames().length > 1 && document.activeElement !== $('scrub')) {
    const list = frames();
    const first = list[0].captureUs, last = list[list.length - 1].captureUs;
    $('scrub').value = String(Math.round(1000 * (view.playUs - first) / Math.max(1, last - first)));
  } else if (view.following) $('scrub').value = '1000';
  renderer.render(scene, camera);
  stats.rendered++;
  if (renderer.xr.isPresenting) stats.xrFrames++;
  if (stats.rendered % 10 === 0) {
    const [text, cls] = statusText();
    $('status').textContent = text;
    $('status').className = cls;
  }
});

window.addEventListener('resize', () => {
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
});

// For tests and the benchmark: a read-only view of what the page has.
window.vrmi = {
  stats: () => ({
    server: stats.server, patient: stats.patient, received: stats.received, rejected: stats.rejected,
    rendered: stats.rendered, modelLoads: stats.modelLoads, textureSha: hand.textureSha, textureInfo: hand.textureInfo,
    latencies: [...stats.latencies], latencyMedianMs: median(stats.latencies), lossPercent: lossPercent(),
    arrivalMedianMs: median(stats.arrivals),
    fps: fps(), lastSeq: live.length ? live[live.length - 1].seq : null, lastDisplayed: stats.lastDisplayed,
    recordingFrames: recording.length, recordingEndUs: recording.length ? recording[recording.length - 1].captureUs : null,
    scans: scans.length,
    scanShownUs: scanShown ? scanShown.captureUs : null,
    keyframes: keyframes.length,
    keyframesOfRecording: moment.recording !== null && moment.recording === recordingSha,
    momentShownUs: moment.mix.value > 0 && moment.index >= 0 ? keyframes[moment.index].captureUs : null,
    scanVertices: scanShown ? scanShown.geometry.attributes.position.count : 0, xrPresenting: renderer.xr.isPresenting, error: stats.error,
    status: $('status').textContent, bones: hand.bones.length,
    handRoot: { position: handRoot.position.toArray(), scale: handRoot.scale.x, grabbed: handRoot.parent !== scene },
    xrFrames: stats.xrFrames, boneQuats: hand.bones.map((b) => b.quaternion.toArray()),
    head: renderer.xr.isPresenting ? renderer.xr.getCamera().getWorldPosition(new THREE.Vector3()).toArray() : null,
  }),
  xrEmulator,
};

if (token) connect();
else if (fragment.get('key')) setupRoom(fragment.get('key'));
else if (fragment.get('token')) stats.server = `patient invitation: on the patient's computer run  vrmi patient --source 0 --join '${location.href}'`;
else stats.server = 'no room: open the doctor link that vrmi serve printed';
