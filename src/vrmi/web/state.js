// The doctor page's state: one object, made here, that main.js passes to every module's
// functions. The modules themselves hold constants only.
import * as THREE from 'three';
import { DRACOLoader } from 'three/addons/loaders/DRACOLoader.js';
import { createHand } from './scene.js';
import { createLaps } from './stats.js';

/** token: the doctor's room token (null until a room is made); scene: scene.js's createScene(). */
export function createState(token, scene) {
  const hand = createHand();
  scene?.handRoot.add(hand.slot); // no scene: the wire fuzzer's state, drawn nowhere
  return {
    scene,
    // stream: the patient's joints (names, the moving ones), from the room's state message;
    // wanted: the version (SHA-256) of each blob last asked for (main.js's loadBlob).
    link: { token, retryMs: 250, stream: null, wanted: new Map() },
    // The hand drawn (scene.js's createHand); a comparison (compare.js) holds a second one.
    hand,
    // A reconstruction's meshes: [{captureUs, geometry}], and the one shown.
    scan: { list: [], shown: null, draco: new DRACOLoader().setDecoderPath('/three/examples/jsm/libs/draco/') },
    // Pose frames: live as received (newest last, each with arrivalMs), and a recording's.
    frames: { live: [], recording: [], recordingSha: null, recordingLoads: 0 },
    // Skin at this moment (moment.js): keyframes [{captureUs, data}], the one shown (index)
    // and the shader's uniforms (map, mix).
    moment: { keyframes: [], sha: null, loads: 0, recording: null, index: -1, failed: -1, loading: false,
      texture: null, map: { value: null }, mix: { value: 0 } },
    // The clinic's side (clinic.js): the CSRF value of the signed-in session, who, which visit
    // and its recordings (as GET /api/visits/ID lists them).
    clinic: { csrf: null, me: null, patient: null, visit: null, recordings: [] },
    // Side by side (compare.js): the second hand (null: one hand shown), its stored recording
    // ({id, visit_id, ...}) and frames, how its time follows the first's (sync 'time' or
    // 'moment', offsetUs: its time from its start less the first's), playUs: its time shown;
    // rows: the measures' difference table; viewDistance: the camera's before it opened;
    // shifted: the view offset that keeps the pair beside the panel (null: none).
    compare: { hand: null, recording: null, frames: [], sync: 'time', offsetUs: 0, playUs: null, rows: [],
      viewDistance: null, shifted: null, error: null, loads: 0 },
    // The patient's second hand (second_hand.js): the room's second_model (GLB bytes), the
    // recording blob's SHA-256 its frames go with, the frames, the live frames' second hands
    // (playback.js onPose), and the hand drawn (as the comparison's hand, while no comparison
    // is open); showing: its showing under way.
    second: { glb: null, recording: null, frames: [], live: [], hand: null, loads: 0, showing: null },
    // Annotations (annotations.js): the visit's, as the API gives them, each with its marker;
    // pinning: the next click on the hand pins one; editing: the one whose form is open.
    notes: { list: [], pinning: false, editing: null, draft: null, raycaster: new THREE.Raycaster() },
    // loop: [fromUs, toUs] played over and over, or null; marks: the first mark of one.
    // framing: 'follow' the hand or show its motion through the room ('space').
    view: { source: 'live', paused: false, speed: 1, playUs: 0, following: true, loop: null, mark: null,
      framing: 'follow', mirror: false },
    // The panel's view choices, read from the page by ui.js.
    display: { surface: null, wireframe: false, skeleton: false, lighting: null },
    stats: { received: 0, rejected: 0, rendered: 0, latencies: [], arrivals: [], frameTimes: [], seqs: [],
      patient: 'connecting', server: 'connecting', offsetUs: 0, rttUs: null, samples: [],
      modelLoads: 0, lastDisplayed: null, lastBytes: 0, error: null, xrFrames: 0, firstPoseMs: null },
    // pendingLatency: live frames drawn in this callback, whose latency the next one takes.
    // scriptMs: the page's own time per frame (scene update, skinning, draw submission);
    // laps: that time by part of the frame (stats.js).
    loop: { lastMs: 0, pendingLatency: [], scriptMs: [], laps: createLaps() },
    xr: { emulator: null, inputs: [],
      grab: { placePending: false, saved: null, pending: [], holders: [], startDist: 0, startScale: 1 } },
  };
}
