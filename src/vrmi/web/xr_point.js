// Pointing in VR: each controller's (or tracked hand's) ray, drawn as a line to what it points
// at. A select (trigger, or pinch) on the in-headset panel presses its button (held on the scrub
// bar, it drags); in pin mode, on the hand's skin, it pins a note there, anchored as a click on
// the desktop page anchors one (a triangle and barycentric coordinates) and saved through the
// page's own annotation form. Anywhere else it grabs the hand (xr.js).
import * as THREE from 'three';
import { panelHit, pressPanel, scrubAt } from './xr_panel.js';

const $ = (id) => document.getElementById(id);
const RAY_M = 0.5; // the line's length when it points at nothing

export function addPointer(input) {
  const geometry = new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(), new THREE.Vector3(0, 0, -1)]);
  input.line = new THREE.Line(geometry, new THREE.LineBasicMaterial({ color: 0x9ad0ff }));
  input.line.scale.z = RAY_M;
  input.ray.add(input.line);
  input.raycaster = new THREE.Raycaster();
  input.dragging = false;
}

function aim(input) {
  input.ray.updateMatrixWorld();
  const { ray } = input.raycaster;
  ray.origin.setFromMatrixPosition(input.ray.matrixWorld);
  ray.direction.set(0, 0, -1).transformDirection(input.ray.matrixWorld);
}

/** Each XR frame: each ray against the panel -> the set of button names pointed at. A ray
 * dragging on the scrub bar scrubs to where it points along it. */
export function updatePointers(state) {
  const hovered = new Set();
  for (const input of state.xr.inputs) {
    aim(input);
    const hit = panelHit(state.xr.panel, input.raycaster);
    if (hit?.name) hovered.add(hit.name);
    input.line.scale.z = hit ? input.raycaster.ray.origin.distanceTo(hit.point) : RAY_M;
    if (input.dragging && hit) scrubAt(state.xr.panel, hit.point);
  }
  return hovered;
}

/** A select began -> true when it was the panel's or a pin's (then it grabs nothing). */
export function selectPointer(state, input) {
  aim(input);
  const hit = panelHit(state.xr.panel, input.raycaster);
  if (hit) {
    pressPanel(state, hit);
    input.dragging = hit.name === 'scrub';
    return true;
  }
  if (!state.xr.panel.pinning) return false;
  pinAt(state, input.raycaster);
  return true;
}

export function releasePointer(input) {
  input.dragging = false;
}

/** The hand's skin under the ray -> its anchor {triangle, bary, vertices}, or null. */
export function anchorOnRay(state, raycaster) {
  const { mesh } = state.hand;
  if (!mesh || !state.hand.scene.visible) return null;
  mesh.computeBoundingSphere(); // the skinned bounds of this pose
  const hit = raycaster.intersectObject(mesh, false)[0];
  return hit ? { triangle: hit.faceIndex, bary: hit.barycoord.toArray(), vertices: mesh.geometry.attributes.position.count } : null;
}

// The note (annotations.js) is saved as its form would save a click's: at the playback time
// when a recording plays, in the form's colour; a ray that misses the skin leaves pin mode on.
function pinAt(state, raycaster) {
  const anchor = anchorOnRay(state, raycaster);
  if (!anchor || $('notes').hidden) return;
  state.xr.panel.pinning = false;
  state.notes.editing = null;
  state.notes.draft = { anchor, colour: $('note-colour').value, body: '' };
  $('note-body').value = 'pinned in VR';
  $('note-moment').checked = state.view.source !== 'live';
  $('note-form').requestSubmit();
}
