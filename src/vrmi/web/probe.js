// For tests and the benchmark: window.vrmi, a read-only view of what the page has.
import * as THREE from 'three';
import { momentShownUs, ofRecording } from './moment.js';
import { playedTimes } from './playback.js';
import { fps, lapFigures, lossPercent, median } from './stats.js';
import { statusShown } from './ui.js';
import { videoSnapshot } from './video.js';

export function exposeForTests(state) {
  window.vrmi = { stats: () => snapshot(state), xrEmulator: state.xr.emulator };
}

function snapshot(state) {
  const { stats, hand } = state;
  const live = state.frames.live;
  return {
    server: stats.server, patient: stats.patient, received: stats.received, rejected: stats.rejected,
    rendered: stats.rendered, modelLoads: stats.modelLoads, textureSha: hand.textureSha, textureInfo: hand.textureInfo,
    latencies: [...stats.latencies], latencyMedianMs: median(stats.latencies), lossPercent: lossPercent(stats),
    arrivalMedianMs: median(stats.arrivals),
    fps: fps(stats), lastSeq: live.length ? live[live.length - 1].seq : null, lastDisplayed: stats.lastDisplayed,
    ...playbackSnapshot(state), error: stats.error, status: statusShown(), bones: hand.driven.length,
    ...xrSnapshot(state), ...workspaceSnapshot(state),
    ...videoSnapshot(state),
  };
}

function workspaceSnapshot(state) {
  const { view, loop } = state;
  const times = playedTimes(state);
  const sorted = [...loop.scriptMs].sort((a, b) => a - b);
  return {
    source: view.source, paused: view.paused, speed: view.speed, playUs: view.playUs,
    elapsedUs: times ? times[0] : null, totalUs: times ? times[1] : null, loop: view.loop, framing: view.framing,
    mirrored: state.view.mirror, timeText: document.getElementById('time').textContent,
    firstPoseMs: state.stats.firstPoseMs, scriptMsP95: sorted.length ? sorted[Math.floor(0.95 * (sorted.length - 1))] : null,
    scriptMsP50: sorted.length ? sorted[Math.floor(0.5 * (sorted.length - 1))] : null, scriptMsParts: lapFigures(loop.laps),
    handScreen: state.hand.mesh ? toScreen(state, handMiddle(state.hand)) : null,
    notes: state.notes.list.map((n) => noteSnapshot(state, n)),
    compare: compareSnapshot(state), compareError: state.compare.error,
    secondHandLoaded: { model: state.second.glb !== null, frames: state.second.frames.length, live: state.second.live.length },
  };
}

// The second hand of a comparison: its time, where it is drawn, its pose and texture, the table.
function compareSnapshot(state) {
  const cmp = state.compare;
  if (!cmp.hand?.mesh) return null;
  return { playUs: cmp.playUs, firstUs: cmp.frames[0].captureUs, offsetUs: cmp.offsetUs, sync: cmp.sync,
    frames: cmp.frames.length, recordingId: cmp.recording?.id ?? null, secondHand: cmp.hand === state.second.hand, flipped: cmp.hand.flipped, side: cmp.hand.side, visible: cmp.hand.scene.visible,
    handScreen: toScreen(state, handMiddle(cmp.hand)), textureInfo: cmp.hand.textureInfo,
    boneQuats: cmp.hand.driven.map(({ bone }) => bone.quaternion.toArray()), rows: cmp.rows };
}

// A hand's middle: the mean of its bones, world space.
function handMiddle(hand) {
  const { bones } = hand.mesh.skeleton;
  const sum = new THREE.Vector3();
  for (const b of bones) sum.add(b.getWorldPosition(new THREE.Vector3()));
  return sum.divideScalar(bones.length);
}

/** A world point as CSS pixels of the canvas: [x, y, depth (NDC z)]. */
function toScreen(state, p) {
  const { camera, renderer } = state.scene;
  const v = p.clone().project(camera);
  const c = renderer.domElement;
  return [(v.x + 1) / 2 * c.clientWidth, (1 - v.y) / 2 * c.clientHeight, v.z];
}

// A marker where it is drawn, and, for comparison, its anchor skinned a second way: as the GPU
// does, from the bone matrices the last draw used (anchorPoint goes through the bones' own).
function noteSnapshot(state, n) {
  const { mesh } = state.hand;
  const out = { id: n.id, colour: n.colour, body: n.body, t_us: n.t_us, visible: n.marker.visible,
    opacity: n.marker.material.opacity, anchor: { triangle: n.anchor.triangle, bary: n.anchor.bary } };
  if (!n.marker.visible || !mesh) return out;
  const skinned = new THREE.Vector3();
  const bary = n.anchor.bary;
  const { index } = mesh.geometry;
  for (let k = 0; k < 3; k++) {
    const i = 3 * n.anchor.triangle + k;
    skinned.addScaledVector(skinnedByBoneMatrices(mesh, index ? index.getX(i) : i), bary[k]);
  }
  return { ...out, screen: toScreen(state, n.marker.getWorldPosition(new THREE.Vector3())),
    skinnedScreen: toScreen(state, skinned.applyMatrix4(mesh.matrixWorld)), world: n.marker.position.toArray() };
}

function skinnedByBoneMatrices(mesh, vi) {
  const { position, skinIndex, skinWeight } = mesh.geometry.attributes;
  const bound = new THREE.Vector3().fromBufferAttribute(position, vi).applyMatrix4(mesh.bindMatrix);
  const out = new THREE.Vector3();
  const m = new THREE.Matrix4();
  for (let k = 0; k < 4; k++) {
    const w = skinWeight.getComponent(vi, k);
    if (w) out.addScaledVector(bound.clone().applyMatrix4(m.fromArray(mesh.skeleton.boneMatrices, 16 * skinIndex.getComponent(vi, k))), w);
  }
  return out.applyMatrix4(mesh.bindMatrixInverse);
}

function playbackSnapshot(state) {
  const { recording } = state.frames;
  const { shown } = state.scan;
  return {
    recordingFrames: recording.length, recordingEndUs: recording.length ? recording[recording.length - 1].captureUs : null,
    scans: state.scan.list.length, scanShownUs: shown ? shown.captureUs : null,
    scanVertices: shown ? shown.geometry.attributes.position.count : 0,
    keyframes: state.moment.keyframes.length, keyframesOfRecording: ofRecording(state), momentShownUs: momentShownUs(state),
  };
}

function xrSnapshot(state) {
  const { renderer, handRoot, scene } = state.scene;
  const presenting = renderer.xr.isPresenting;
  return {
    xrPresenting: presenting, xrFrames: state.stats.xrFrames,
    handRoot: { position: handRoot.position.toArray(), scale: handRoot.scale.x, grabbed: handRoot.parent !== scene },
    boneQuats: state.hand.driven.map(({ bone }) => bone.quaternion.toArray()),
    head: presenting ? renderer.xr.getCamera().getWorldPosition(new THREE.Vector3()).toArray() : null,
  };
}
