// The three.js scene: renderer, camera, lights and the groups the hand and a reconstruction's
// meshes hang from; what the hand wears (surface, wireframe, skeleton, light), its pose, a scan.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const SKIN = 0xd9a38a; // a plain skin tone, for a surface without a texture

const LIGHTING = {
  studio: ({ hemi, key, fill }) => { hemi.intensity = 1.0; key.intensity = 2.0; key.position.set(0.5, 1, 1); fill.intensity = 0.6; fill.position.set(-1, 0.2, 0.5); },
  soft: ({ hemi, key, fill }) => { hemi.intensity = 2.6; key.intensity = 0.3; key.position.set(0, 1, 1); fill.intensity = 0; },
  // Light grazing the skin shows relief (swelling, nodules) that flat light hides.
  raking: ({ hemi, key, fill }) => { hemi.intensity = 0.25; key.intensity = 3.5; key.position.set(1, 0.08, 0.1); fill.intensity = 0; },
};

/** The scene drawn into container: {renderer, scene, camera, controls, lights, handRoot, mirror,
 * recenter, scanMesh}. */
export function createScene(container) {
  const renderer = new THREE.WebGLRenderer({ antialias: true });
  renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
  renderer.setSize(window.innerWidth, window.innerHeight);
  renderer.xr.enabled = true;
  container.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x20242a);
  const camera = new THREE.PerspectiveCamera(50, window.innerWidth / window.innerHeight, 0.01, 20);
  camera.position.set(0, 0, 0.45);
  const controls = new OrbitControls(camera, renderer.domElement); // orbit, zoom, pan
  controls.enableDamping = true;
  return { renderer, scene, camera, controls, lights: addLights(scene), ...addGroups(scene) };
}

function addLights(scene) {
  const lights = { hemi: new THREE.HemisphereLight(0xffffff, 0x303040, 1.0),
    key: new THREE.DirectionalLight(0xffffff, 2.0), fill: new THREE.DirectionalLight(0xffffff, 0.6) };
  scene.add(lights.hemi, lights.key, lights.fill);
  LIGHTING.studio(lights);
  return lights;
}

function addGroups(scene) {
  // handRoot is what the doctor grabs in VR; mirror flips it left-right about the hand's
  // middle (three turns the faces of a mirrored mesh); recenter puts that middle at the origin.
  const handRoot = new THREE.Group();
  const mirror = new THREE.Group();
  const recenter = new THREE.Group();
  mirror.add(recenter);
  handRoot.add(mirror);
  scene.add(handRoot);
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
  return { handRoot, mirror, recenter, scanMesh };
}

export function fitToWindow({ renderer, camera }) {
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
}

/** The panel's choices (state.display) on the hand: its surface, wireframe, skeleton, the light. */
export function applyViews(state) {
  const { hand, display } = state;
  if (hand.mesh) {
    const m = hand.mesh.material;
    const surface = display.surface;
    m.map = surface === 'plain' ? null : surface === 'confidence' ? (hand.confidence || null) : (hand.texture || hand.base);
    m.color.set(surface === 'plain' ? SKIN : 0xffffff);
    m.wireframe = display.wireframe;
    m.needsUpdate = true;
  }
  if (hand.helper) hand.helper.visible = display.skeleton;
  LIGHTING[display.lighting](state.scene.lights);
}

/** The hand between pose frames a and b (alpha 0..1); false when there is nothing to pose. */
export function applyPose(state, a, b, alpha) {
  const { hand } = state;
  // A frame of another stream than the model's (its rotation count) would read past its rotations.
  const fits = (f) => f.tracked && f.quats.length === 4 * hand.rotations;
  if (!hand.mesh || !fits(b)) return false;
  if (!fits(a)) a = b;
  const qa = new THREE.Quaternion();
  const qb = new THREE.Quaternion();
  for (const { rotation, bone } of hand.driven) {
    qa.fromArray(a.quats, 4 * rotation);
    qb.fromArray(b.quats, 4 * rotation);
    if (qa.dot(qb) < 0) qb.set(-qb.x, -qb.y, -qb.z, -qb.w); // the short way round
    bone.quaternion.slerpQuaternions(qa, qb, alpha);
  }
  for (let i = 0; i < 3; i++) {
    hand.root.position.setComponent(i, hand.rootRest.getComponent(i) + a.translation[i] + (b.translation[i] - a.translation[i]) * alpha);
  }
  if (!hand.centred) centre(state);
  return true;
}

const _bone = new THREE.Vector3();

// The mean of the bones' positions, in recenter's frame (which moves by position only).
function boneMean(state, out) {
  const { recenter } = state.scene;
  const { bones } = state.hand.mesh.skeleton;
  out.set(0, 0, 0);
  for (const b of bones) out.add(recenter.worldToLocal(b.getWorldPosition(_bone)));
  return out.divideScalar(bones.length);
}

// Centred once on the posed mesh's box; framing then keeps that point of the hand where it is.
function centre(state) {
  const { recenter } = state.scene;
  state.scene.handRoot.updateMatrixWorld(true);
  const box = new THREE.Box3().setFromObject(state.hand.mesh, true);
  const mid = recenter.worldToLocal(box.getCenter(new THREE.Vector3()));
  recenter.position.copy(mid).negate();
  state.hand.firstCentre = recenter.position.clone();
  state.hand.midFromBones = mid.sub(boneMean(state, new THREE.Vector3()));
  state.hand.centred = true;
}

const FOLLOW_S = 0.3; // how fast the view catches up with the hand (time constant)
const _target = new THREE.Vector3();

/** Keeps the hand framed: eases recenter so the hand's middle comes back to the origin as it
 * moves through the patient's room ('follow'); 'space' leaves it where the first frame put it. */
export function frameHand(state, dtMs) {
  const { hand, view } = state;
  if (!hand.mesh || !hand.centred || view.framing !== 'follow') return;
  state.scene.handRoot.updateMatrixWorld(true);
  _target.copy(boneMean(state, _target)).add(hand.midFromBones).negate();
  const k = 1 - Math.exp(-Math.max(0, dtMs) / 1000 / FOLLOW_S);
  state.scene.recenter.position.lerp(_target, Math.min(1, k));
}

/** 'follow' the hand, or show its motion through the room ('space') from where it began. */
export function setFraming(state, framing) {
  state.view.framing = framing;
  if (framing === 'space' && state.hand.firstCentre) state.scene.recenter.position.copy(state.hand.firstCentre);
}

/** Left-right mirror view on or off. */
export function setMirror(state, on) {
  state.scene.mirror.scale.x = on ? -1 : 1;
}

/** Shows one of a reconstruction's meshes (s: {captureUs, geometry}). */
export function showScan(state, s) {
  const { scanMesh } = state.scene;
  const colored = 'color' in s.geometry.attributes; // else a plain skin tone, not black
  if (scanMesh.material.vertexColors !== colored) {
    scanMesh.material.vertexColors = colored;
    scanMesh.material.color.set(colored ? 0xffffff : SKIN);
    scanMesh.material.needsUpdate = true;
  }
  scanMesh.geometry = s.geometry;
  state.scan.shown = s;
}

/** Shows the hand, or a reconstruction's meshes when the doctor plays those. */
export function showScanning(state, scanning) {
  state.scene.scanMesh.visible = scanning;
  if (state.hand.scene) state.hand.scene.visible = !scanning;
}
