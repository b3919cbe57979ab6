// vrmi doctor client: joins a room over WSS, draws the patient's skinned hand (GLB) and drives
// its bones from the streamed rotations, interpolating between frames. This module makes the
// page's one state object (state.js) and wires the others to it and to each other.
// three.js comes from the server's /three/ (node_modules, no CDN).
import { updateNotes } from './annotations.js';
import { loadRecordings, startClinic } from './clinic.js';
import { startCompare, updateCompare } from './compare.js';
import { connect, createRoom } from './connection.js';
import { bindMeasures, updateMeasures } from './measures.js';
import { loadMeshes, loadModel, loadTexture } from './model.js';
import { loadKeyframes, updateMoment } from './moment.js';
import { choose, display, loadRecording, onPose, settleLatencies } from './playback.js';
import { exposeForTests } from './probe.js';
import { createScene, fitToWindow, frameHand } from './scene.js';
import { loadSecondModel, loadSecondRecording, showSecondHand, updateSecondHand } from './second_hand.js';
import { createState } from './state.js';
import { PART, STATS_WINDOW, beginLaps, fail, lap, push } from './stats.js';
import * as ui from './ui.js';
import { setupXR, startEmulator, updateXR } from './xr.js';
import { bindVideo, offerVideo, updateVideo } from './video.js';
import { exposeXR } from './xr_probe.js';

// What the page does with each blob the room holds (connection.js names them as they come).
const LOADS = {
  model: async (state) => { if (state.link.stream) { await loadModel(state); await showSecondHand(state); } },
  texture: (state, sha) => loadTexture(state, sha),
  recording: async (state) => {
    if (!await loadRecording(state)) return;
    ui.showRecording(state);
    await showSecondHand(state); // the second hand goes with one recording
    if (state.clinic.visit) await loadRecordings(state); // its id, for the annotations made on it
    offerVideo(state); // the patient's video it was made from, if the visit holds one
  },
  meshes: async (state) => { await loadMeshes(state); ui.showMeshes(state); },
  keyframes: async (state, sha) => { if (await loadKeyframes(state, sha)) ui.showMomentOption(state); },
  second_model: (state) => loadSecondModel(state),
  second_recording: (state) => loadSecondRecording(state),
};

// A blob is loaded once per version: the state message of every reconnect names all the room
// holds, and the relay closes a doctor too slow to read its messages, which then reconnects; it
// gets whatever changed meanwhile (a notice it missed), not all again (up to 64 MiB each).
// A failed load is forgotten, so that the next reconnect tries it again.
function loadBlob(state, name, sha) {
  const { wanted } = state.link;
  if (wanted.get(name) === sha) return;
  wanted.set(name, sha);
  LOADS[name](state, sha).catch((e) => {
    if (wanted.get(name) === sha) wanted.delete(name);
    fail(state, e);
  });
}

function frame(state) {
  const { renderer, scene, camera, controls } = state.scene;
  const { laps } = state.loop;
  const nowMs = performance.now();
  beginLaps(laps, nowMs);
  settleLatencies(state);
  const dt = nowMs - state.loop.lastMs;
  state.loop.lastMs = nowMs;
  if (renderer.xr.isPresenting) updateXR(state); // its laps: xr, panel, panelLayout
  else { controls.update(); lap(laps, PART.controls); }
  display(state, choose(state, nowMs, dt));
  lap(laps, PART.pose);
  updateCompare(state);
  updateSecondHand(state);
  lap(laps, PART.compare);
  frameHand(state, dt);
  lap(laps, PART.framing);
  updateNotes(state);
  lap(laps, PART.notes);
  updateMoment(state);
  lap(laps, PART.moment);
  updateMeasures(state);
  lap(laps, PART.measures);
  ui.updateScrub(state);
  lap(laps, PART.scrub);
  updateVideo(state);
  lap(laps, PART.video);
  renderer.render(scene, camera);
  lap(laps, PART.render);
  // The page's own time: the wait for the GPU comes after, at the next frame's callback.
  push(state.loop.scriptMs, performance.now() - nowMs, STATS_WINDOW);
  state.stats.rendered++;
  if (renderer.xr.isPresenting) state.stats.xrFrames++;
  if (state.stats.rendered % 10 === 0) ui.updateStatus(state);
}

async function join(state, fragment) {
  const on = { pose: (buffer) => onPose(state, buffer), blob: (name, sha) => loadBlob(state, name, sha) };
  const key = fragment.get('key');
  const watch = (token) => { state.link.token = token; connect(state, on); };
  if (state.link.token) connect(state, on);
  else if (!key && await startClinic(state, fragment.get('visit'), watch)) {
    if (!state.link.token) state.stats.server = 'sign in, then open a visit';
  }
  else if (key) {
    ui.offerNewRoom(async () => {
      const room = await createRoom(state, key);
      if (room) { ui.showInvite(room); connect(state, on); }
    });
  } else if (fragment.get('token')) {
    state.stats.server = `patient invitation: on the patient's computer run  vrmi patient --source 0 --join '${location.href}'`;
  } else state.stats.server = 'no room: open the doctor link that vrmi relay printed';
}

async function start(fragment) {
  const state = createState(fragment.get('doctor'), createScene(document.getElementById('view')));
  ui.bindControls(state);
  startCompare(state);
  bindMeasures(state);
  bindVideo(state);
  if (fragment.get('xr') === 'emulate') await startEmulator(state);
  setupXR(state);
  state.loop.lastMs = performance.now();
  state.scene.renderer.setAnimationLoop(() => frame(state));
  window.addEventListener('resize', () => fitToWindow(state.scene));
  exposeForTests(state);
  exposeXR(state);
  await join(state, fragment);
}

await start(new URLSearchParams(location.hash.slice(1)));
