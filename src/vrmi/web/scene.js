// The three.js scene: renderer, camera, lights and the groups the hands and a reconstruction's
// meshes hang from; one hand drawn (createHand), or two side by side; what they wear (surface,
// wireframe, skeleton, light), their poses and framing, a scan.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const SKIN = 0xd9a38a; // a plain skin tone, for a surface without a texture

const LIGHTING = {
  studio: ({ hemi, key, fill }) => { hemi.intensity = 1.0; key.intensity = 2.0; key.position.set(0.5, 1, 1); fill.intensity = 0.6; fill.position.set(-1, 0.2, 0.5); },
  soft: ({ hemi, key, fill }) => { hemi.intensity = 2.6; key.intensity = 0.3; key.position.set(0, 1, 1); fill.intensity = 0; },
  // Light grazing the skin shows relief (swelling, nodules) that flat light hides.
  raking: ({ hemi, key, fill }) => { hemi.intensity = 0.25; key.intensity = 3.5; key.position.set(1, 0.08, 0.1); fill.intensity = 0; },
};

/** The scene drawn into container: {renderer, scene, camera, controls, lights, handRoot, scanMesh}. */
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
  // handRoot is what the doctor grabs in VR: the hand, or both hands of a comparison.
  const handRoot = new THREE.Group();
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
  return { handRoot, scanMesh };
}

/** One hand the page draws, not yet in the scene (add its slot to handRoot): slot is where it
 * stands (the middle, or one side of a comparison); mirror flips it left-right about its middle
 * (three turns the faces of a mirrored mesh); recenter puts that middle at the slot's origin.
 * Then its GLB (model.js), the textures it can wear, and how it is framed. flipped: mirrored on
 * its own (a left hand beside a right one), whatever the view's mirror. */
export function createHand() {
  const slot = new THREE.Group();
  const mirror = new THREE.Group();
  const recenter = new THREE.Group();
  mirror.add(recenter);
  slot.add(mirror);
  return { slot, mirror, recenter, flipped: false, side: null,
    // The GLB drawn (driven: the bones the stream's rotations pose, rotations: how many a frame
    // carries), the textures it can wear (the streamed one and its confidence map).
    scene: null, mesh: null, driven: [], rotations: 0, root: null, rootRest: new THREE.Vector3(), helper: null,
    base: null, texture: null, confidence: null, textureSha: null, textureInfo: null, textureLoads: 0,
    // radius: half the diagonal of its box when first centred, the room it takes whatever its pose.
    centred: false, firstCentre: null, radius: 0,
    // together: drawn in the first hand's room (the patient's other hand; placeHands), its GLB.
    together: false, glb: null };
}

/** The hands drawn: the page's, and a comparison's second one. */
export const hands = (state) => (state.compare.hand ? [state.hand, state.compare.hand] : [state.hand]);

export function fitToWindow({ renderer, camera }) {
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
}

/** The panel's choices (state.display) on the hands: their surface, wireframe, skeleton, the light. */
export function applyViews(state) {
  const { display } = state;
  for (const hand of hands(state)) {
    if (hand.mesh) {
      const m = hand.mesh.material;
      const surface = display.surface;
      m.map = surface === 'plain' ? null : surface === 'confidence' ? (hand.confidence || null) : (hand.texture || hand.base);
      m.color.set(surface === 'plain' ? SKIN : 0xffffff);
      m.wireframe = display.wireframe;
      m.needsUpdate = true;
    }
    if (hand.helper) hand.helper.visible = display.skeleton;
  }
  LIGHTING[display.lighting](state.scene.lights);
}

const _qa = new THREE.Quaternion();
const _qb = new THREE.Quaternion();

/** The hand between pose frames a and b (alpha 0..1); false when there is nothing to pose. */
export function applyPose(hand, a, b, alpha) {
  // A frame of another stream than the model's (its rotation count) would read past its rotations.
  const fits = (f) => f.tracked && f.quats.length === 4 * hand.rotations;
  if (!hand.mesh || !fits(b)) return false;
  if (!fits(a)) a = b;
  for (const { rotation, bone } of hand.driven) {
    _qa.fromArray(a.quats, 4 * rotation);
    _qb.fromArray(b.quats, 4 * rotation);
    if (_qa.dot(_qb) < 0) _qb.set(-_qb.x, -_qb.y, -_qb.z, -_qb.w); // the short way round
    bone.quaternion.slerpQuaternions(_qa, _qb, alpha);
  }
  for (let i = 0; i < 3; i++) {
    hand.root.position.setComponent(i, hand.rootRest.getComponent(i) + a.translation[i] + (b.translation[i] - a.translation[i]) * alpha);
  }
  if (!hand.centred) centre(hand);
  return true;
}

const _bone = new THREE.Vector3();

// The mean of the bones' positions, in recenter's frame (which moves by position only).
function boneMean(hand, out) {
  const { bones } = hand.mesh.skeleton;
  out.set(0, 0, 0);
  for (const b of bones) out.add(hand.recenter.worldToLocal(b.getWorldPosition(_bone)));
  return out.divideScalar(bones.length);
}

// Centred on the bones' mean, the point framing then keeps in place: it depends on the pose
// shown, not on which frame happened to be drawn first, so a visit opens on the same view.
function centre(hand) {
  const { recenter } = hand;
  hand.slot.updateMatrixWorld(true);
  const box = new THREE.Box3().setFromObject(hand.mesh, true);
  recenter.position.copy(boneMean(hand, new THREE.Vector3())).negate();
  hand.firstCentre = recenter.position.clone();
  hand.radius = box.getSize(new THREE.Vector3()).length() / 2;
  hand.centred = true;
}

const FOLLOW_S = 0.3; // how fast the view catches up with the hand (time constant)
const _target = new THREE.Vector3();
const _pair = new THREE.Vector3();

/** Keeps the hands framed: eases each recenter so its hand's middle comes back to its slot as it
 * moves through the patient's room ('follow'); 'space' leaves it where the first frame put it. */
export function frameHand(state, dtMs) {
  if (state.view.framing !== 'follow') return;
  const k = Math.min(1, 1 - Math.exp(-Math.max(0, dtMs) / 1000 / FOLLOW_S));
  const [a, b] = hands(state);
  if (b && b.together) { // the pair's middle kept at the slot, the second where it is beside the first
    if (!a.mesh || !a.centred) return;
    a.slot.updateMatrixWorld(true);
    boneMean(a, _target);
    if (b.mesh && b.centred && b.scene.visible) _target.add(boneMean(b, _pair)).multiplyScalar(0.5);
    a.recenter.position.lerp(_target.negate(), k);
    b.recenter.position.copy(a.recenter.position);
    return;
  }
  for (const hand of hands(state)) {
    if (!hand.mesh || !hand.centred) continue;
    hand.slot.updateMatrixWorld(true);
    _target.copy(boneMean(hand, _target)).negate();
    hand.recenter.position.lerp(_target, k);
  }
}

/** 'follow' the hands, or show their motion through the room ('space') from where they began. */
export function setFraming(state, framing) {
  state.view.framing = framing;
  for (const hand of hands(state)) {
    if (framing === 'space' && hand.firstCentre) hand.recenter.position.copy(hand.firstCentre);
  }
}

/** Left-right mirror view on or off (a hand flipped on its own is then shown unflipped). */
export function setMirror(state, on) {
  state.view.mirror = on;
  for (const hand of hands(state)) hand.mirror.scale.x = on !== hand.flipped ? -1 : 1;
}

const GAP_M = 0.02; // between the two hands of a comparison

/** Each hand in its own room, side by side (the first on the left), the pair about the middle:
 * none overlaps the other whatever its pose, each radius holding it. A second hand `together`
 * (the patient's other hand, second_hand.js) is in the first's room instead: the same slot and
 * recenter, so it stands where the camera saw it beside the first. */
export function placeHands(state) {
  const [a, b] = hands(state);
  if (b && b.together) {
    a.slot.position.x = b.slot.position.x = 0;
    b.recenter.position.copy(a.recenter.position);
    return;
  }
  const half = b ? (a.radius + b.radius + GAP_M) / 2 : 0;
  a.slot.position.x = -half;
  if (b) b.slot.position.x = half;
}

/** Moves the camera back along its line of sight until a box about the orbit's target fits the
 * view (halfWidth across, radius up, down and in depth; metres) -> the distance it had. */
export function fitView(state, halfWidth, radius) {
  const { camera, controls } = state.scene;
  const away = camera.position.clone().sub(controls.target);
  const before = away.length();
  const tan = Math.tan(THREE.MathUtils.degToRad(camera.fov) / 2);
  const need = 1.1 * Math.max(halfWidth / (tan * camera.aspect), radius / tan) + radius;
  if (need > before) camera.position.copy(controls.target).addScaledVector(away.normalize(), need);
  return before;
}

/** The camera at distance from the orbit's target, along its line of sight. */
export function setViewDistance(state, distance) {
  const { camera, controls } = state.scene;
  const away = camera.position.clone().sub(controls.target).setLength(distance);
  camera.position.copy(controls.target).add(away);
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

/** Shows the hands, or a reconstruction's meshes when the doctor plays those. */
export function showScanning(state, scanning) {
  state.scene.scanMesh.visible = scanning;
  for (const hand of hands(state)) if (hand.scene) hand.scene.visible = !scanning;
}
