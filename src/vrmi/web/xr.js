// VR: the hand in front of the doctor, grabbed, turned and scaled with both hands.
import * as THREE from 'three';
import { VRButton } from 'three/addons/webxr/VRButton.js';
import { PART, fail, lap } from './stats.js';
import { createPanel, hidePanel, updatePanel } from './xr_panel.js';
import { addPointer, releasePointer, selectPointer, updatePointers } from './xr_point.js';

// #...&xr=emulate: a browser without a headset gets IWER's emulated Meta Quest 3 (served
// from node_modules, as three is) to try the VR view; the tests drive the VR path this way.
export async function startEmulator(state) {
  try {
    const { XRDevice, metaQuest3 } = await import('/iwer/build/iwer.module.js');
    state.xr.emulator = new XRDevice(metaQuest3);
    state.xr.emulator.installRuntime({ forceInstall: true }); // over the browser's own navigator.xr
  } catch (e) {
    fail(state, `VR emulator unavailable (${e.message})`);
  }
}

/** The Enter VR button, the two controllers or tracked hands, the panel, the session's start and end. */
export function setupXR(state) {
  const { renderer } = state.scene;
  const button = VRButton.createButton(renderer, { optionalFeatures: ['hand-tracking', 'local-floor'] });
  // three places it 20 px above the window's bottom, over the status line; the footer stacks them.
  Object.assign(button.style, { position: 'static', margin: '0 0 12px' });
  document.getElementById('footer').prepend(button);
  state.xr.panel = createPanel(state);
  state.xr.inputs = [0, 1].map((i) => createInput(state, i));
  renderer.xr.addEventListener('sessionstart', () => sessionStarted(state));
  renderer.xr.addEventListener('sessionend', () => sessionEnded(state));
}

function createInput(state, i) {
  const { renderer, scene } = state.scene;
  const input = { ray: renderer.xr.getController(i), grip: renderer.xr.getControllerGrip(i),
    xrHand: renderer.xr.getHand(i), anchor: new THREE.Object3D(), isHand: false };
  const { ray } = input;
  scene.add(ray, input.grip, input.xrHand, input.anchor);
  addPointer(input);
  ray.addEventListener('connected', (e) => { input.isHand = !!e.data.hand; });
  // select: trigger, or a pinch with tracked hands (on the panel, or pinning, it grabs nothing);
  // squeeze: the grip button.
  ray.addEventListener('selectstart', () => { if (!selectPointer(state, input)) startGrab(state.xr.grab, input); });
  ray.addEventListener('squeezestart', () => startGrab(state.xr.grab, input));
  ray.addEventListener('selectend', () => releasePointer(input));
  // An input that goes away while holding (controllers put down for hands) lets go.
  for (const ev of ['selectend', 'squeezeend', 'disconnected']) ray.addEventListener(ev, () => endGrab(state, input));
  return input;
}

// The point that holds the hand: a tracked hand's pinch point, turned with its wrist, else the grip.
function updateAnchor(input) {
  const j = input.xrHand.joints;
  if (input.isHand && j && j['thumb-tip'] && j['index-finger-tip'] && j.wrist) {
    const index = j['index-finger-tip'].getWorldPosition(new THREE.Vector3());
    j['thumb-tip'].getWorldPosition(input.anchor.position).add(index).multiplyScalar(0.5); // the pinch point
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
function startGrab(grab, input) {
  if (!grab.holders.includes(input) && !grab.pending.includes(input)) grab.pending.push(input);
}

function takeHold(state, input) {
  const { grab } = state.xr;
  const { handRoot } = state.scene;
  grab.holders.push(input);
  if (grab.holders.length === 1) input.anchor.attach(handRoot); // move and turn with it
  else {
    grab.startDist = grab.holders[0].anchor.position.distanceTo(grab.holders[1].anchor.position);
    grab.startScale = handRoot.scale.x;
  }
}

function endGrab(state, input) {
  const { grab } = state.xr;
  const { handRoot, scene } = state.scene;
  grab.pending = grab.pending.filter((h) => h !== input);
  grab.holders = grab.holders.filter((h) => h !== input);
  if (handRoot.parent === input.anchor) {
    if (grab.holders.length) grab.holders[0].anchor.attach(handRoot);
    else scene.attach(handRoot);
  }
}

function sessionStarted(state) {
  const { handRoot } = state.scene;
  const { grab } = state.xr;
  grab.saved = { position: handRoot.position.clone(), quaternion: handRoot.quaternion.clone(), scale: handRoot.scale.clone() };
  grab.placePending = true;
}

// Leaving VR puts the hand back where the doctor's orbit view had it.
function sessionEnded(state) {
  const { handRoot, scene } = state.scene;
  const { grab } = state.xr;
  scene.attach(handRoot);
  hidePanel(state.xr.panel);
  grab.pending = [];
  grab.holders = [];
  if (grab.saved) { handRoot.position.copy(grab.saved.position); handRoot.quaternion.copy(grab.saved.quaternion); handRoot.scale.copy(grab.saved.scale); }
}

function placeInFront(state) {
  const { renderer, handRoot } = state.scene;
  const head = renderer.xr.getCamera();
  const pos = head.getWorldPosition(new THREE.Vector3());
  const dir = head.getWorldDirection(new THREE.Vector3());
  dir.y = 0;
  if (dir.lengthSq() < 1e-6) dir.set(0, 0, -1);
  dir.normalize();
  handRoot.position.copy(pos).addScaledVector(dir, 0.4).add(new THREE.Vector3(0, -0.1, 0));
  handRoot.rotation.set(0, Math.atan2(-dir.x, -dir.z), 0); // seen as the patient's camera saw it
  state.xr.grab.placePending = false;
}

/** Each XR frame: the hand placed on entering, the grabs taking hold, two hands scaling it,
 * the rays and the panel. */
export function updateXR(state) {
  const { grab, inputs } = state.xr;
  if (grab.placePending) placeInFront(state);
  inputs.forEach(updateAnchor);
  grab.pending.splice(0).forEach((input) => takeHold(state, input));
  if (grab.holders.length === 2) {
    const d = grab.holders[0].anchor.position.distanceTo(grab.holders[1].anchor.position);
    state.scene.handRoot.scale.setScalar(Math.min(10, Math.max(0.1, grab.startScale * d / Math.max(grab.startDist, 1e-3))));
  }
  const hovered = updatePointers(state);
  lap(state.loop.laps, PART.xr);
  updatePanel(state, hovered);
}
