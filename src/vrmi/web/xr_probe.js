// For tests and the benchmark: window.vrmi.xrPanel() (the in-headset panel), xrView() (where
// the panel's corners and the hand's bounds in the first eye's view, a point on the skin it sees)
// and secondHand(), a second copy of the hand beside the first, posed as it is, so that a
// frame's cost can be timed with two hands until side-by-side comparison lands.
import * as THREE from 'three';
import { clone } from 'three/addons/utils/SkeletonUtils.js';
import { panelSnapshot } from './xr_panel.js';

export function exposeXR(state) {
  Object.assign(window.vrmi, { xrPanel: () => panelSnapshot(state), xrView: () => xrView(state),
    secondHand: () => secondHand(state) });
}

// World points through the eye camera -> [x, y] in CSS pixels of the canvas (each eye is
// drawn in its own viewport of it).
function onScreen(points, eye, canvas) {
  const vp = eye.viewport;
  const scale = canvas.clientWidth / canvas.width;
  return points.map((p) => {
    p.project(eye);
    return [(vp.x + (p.x + 1) / 2 * vp.z) * scale, (canvas.height - vp.y - (p.y + 1) / 2 * vp.w) * scale];
  });
}

// The bounds [left, top, right, bottom] of points on the screen.
function bounds(xy) {
  const xs = xy.map((p) => p[0]), ys = xy.map((p) => p[1]);
  return [Math.min(...xs), Math.min(...ys), Math.max(...xs), Math.max(...ys)];
}

const corners = (box) => [0, 1, 2, 3, 4, 5, 6, 7].map((i) => new THREE.Vector3(
  i & 1 ? box.max.x : box.min.x, i & 2 ? box.max.y : box.min.y, i & 4 ? box.max.z : box.min.z));

function xrView(state) {
  const { renderer } = state.scene;
  const { mesh } = state.hand;
  if (!renderer.xr.isPresenting || !mesh) return null;
  const eye = renderer.xr.getCamera().cameras[0];
  const canvas = renderer.domElement;
  const handBox = new THREE.Box3().setFromObject(mesh, true);
  // The skin seen from the eye at the hand's middle (as the desktop's camera sees that side).
  const from = eye.getWorldPosition(new THREE.Vector3());
  const to = handBox.getCenter(new THREE.Vector3()).sub(from).normalize();
  mesh.computeBoundingSphere();
  const hit = new THREE.Raycaster(from, to).intersectObject(mesh, false)[0];
  const { root } = state.xr.panel;
  const panelCorners = [[-1, -1], [-1, 1], [1, 1], [1, -1]].map(([x, y]) => root.localToWorld(
    new THREE.Vector3(x * root.width / 2, y * root.height / 2, 0)));
  return { panel: onScreen(panelCorners, eye, canvas), hand: bounds(onScreen(corners(handBox), eye, canvas)),
    skin: hit ? hit.point.toArray() : null };
}

// The copy's bones take the first hand's pose just before it is drawn (a frame late: the
// cost of posing and skinning a second hand is the same).
function secondHand(state) {
  const { hand } = state;
  if (!hand.mesh || state.xr.benchHand) return Boolean(state.xr.benchHand);
  const copy = clone(hand.scene);
  state.xr.benchHand = copy;
  copy.position.x += 0.2;
  hand.recenter.add(copy); // beside the first, framed with it
  let mesh = null;
  copy.traverse((o) => { if (o.isSkinnedMesh) mesh = o; });
  const pairs = hand.mesh.skeleton.bones.map((b, i) => [b, mesh.skeleton.bones[i]]);
  mesh.onBeforeRender = () => { for (const [from, to] of pairs) { to.quaternion.copy(from.quaternion); to.position.copy(from.position); } };
  return true;
}
