// For tests and the benchmark: window.vrmi, a read-only view of what the page has.
import * as THREE from 'three';
import { momentShownUs, ofRecording } from './moment.js';
import { fps, lossPercent, median } from './stats.js';
import { statusShown } from './ui.js';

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
    ...xrSnapshot(state),
  };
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
