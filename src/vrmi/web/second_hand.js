// The patient's second hand (#19 item 5): when both hands were in view, the room holds the
// other one's model (second_model) and its frames: live, each pose frame carries the second
// hand of the same camera frame (protocol.md); a recording's come as second_recording (of one
// recording: its SHA-256 names it). It is drawn where it was beside the first: both hands'
// wrist translations are in the one camera's space, so the two hang from the same place and
// framing (scene.js, a hand's `together`), posed at the first hand's time (the two hands'
// frames share capture times). It uses the comparison's second hand with no panel; opening a
// comparison replaces it until the comparison is closed.
import * as wire from './wire.js';
import { besidePanel, closeCompare } from './compare.js';
import { fetchBlob } from './connection.js';
import { parseModel, placeModel } from './model.js';
import { pairAt } from './playback.js';
import { applyPose, createHand, placeHands, setMirror } from './scene.js';
import { fail } from './stats.js';

export async function loadSecondModel(state) {
  state.second.glb = await fetchBlob(state, 'second_model');
  await showSecondHand(state);
}

export async function loadSecondRecording(state) {
  const { recording, frames } = wire.decodeSecondRecording(await fetchBlob(state, 'second_recording'));
  Object.assign(state.second, { recording, frames });
  await showSecondHand(state);
}

/** The second hand's frames of the source played: live, the live frames' second hands; a
 * recording, second_recording's when it goes with that recording; else none. */
export function secondFrames(state) {
  const { second, view, frames } = state;
  if (view.source === 'live') return second.live;
  return view.source === 'recording' && second.recording === frames.recordingSha ? second.frames : [];
}

const shown = (state) => state.second.hand !== null && state.compare.hand === state.second.hand;

// Whether the second hand can be drawn now: its model, frames of the source played, the first hand.
const fits = (state) => Boolean(state.second.glb && secondFrames(state).length && state.link.stream
  && state.hand.mesh);

/** After any of the loads it needs (the first hand's model and recording, the second's two
 * blobs): the second hand shown when it fits, taken away when it no longer does or its model
 * was replaced (a live shape fit). A comparison the doctor opened keeps its place. */
export async function showSecondHand(state) {
  const second = state.second;
  const cmp = state.compare;
  if (shown(state) && (!fits(state) || second.hand.glb !== second.glb)) closeCompare(state);
  if (!fits(state) || cmp.hand) return;
  const load = ++second.loads;
  const glb = second.glb;
  const parsed = await parseModel(glb, 'second hand model');
  if (load !== second.loads || !fits(state) || cmp.hand) return; // overtaken meanwhile
  const hand = createHand();
  Object.assign(hand, { glb, together: true });
  // One of the hands drawn first, so that placing its model gives it the panel's views.
  Object.assign(cmp, { hand, frames: secondFrames(state), recording: null, offsetUs: 0, sync: 'same', error: null });
  second.hand = hand;
  placeModel(state, hand, parsed, state.link.stream, 'second hand model');
  state.scene.handRoot.add(hand.slot);
  setMirror(state, state.view.mirror);
}

/** Each frame, after the first hand is posed: the second shown once it fits (the first live
 * frame with a second hand, a switch of source), posed at the first hand's time, hidden while
 * it is lost, placed with the first, the pair beside the panel as a comparison's. */
export function updateSecondHand(state) {
  const { second, compare: cmp } = state;
  if (shown(state) ? !fits(state) || second.hand.glb !== second.glb : fits(state) && !cmp.hand) {
    if (!second.showing) {
      second.showing = showSecondHand(state).catch((e) => fail(state, e)).finally(() => { second.showing = null; });
    }
  }
  if (!shown(state) || !second.hand.mesh) return;
  const hand = second.hand;
  cmp.frames = secondFrames(state);
  cmp.playUs = state.view.playUs;
  hand.scene.visible = applyPose(hand, ...pairAt(cmp.frames, cmp.playUs)); // false: lost there
  placeHands(state);
  besidePanel(state);
}
