// A recording's second hand (#19 item 5): when both hands were in view, the room holds the
// other one's model (second_model) and frames (second_recording, of one recording: its SHA-256
// names it). It is drawn beside the first as a comparison's second hand is, with no panel: the
// comparison's per-frame code (compare.js updateCompare) poses it on the first's clock, each
// recording from its start (the two hands' frames share capture times) and places the pair
// side by side, each in its own room (not where the two stood in the patient's room).
import * as wire from './wire.js';
import { closeCompare } from './compare.js';
import { fetchBlob } from './connection.js';
import { parseModel, placeModel } from './model.js';
import { createHand, setMirror } from './scene.js';

export async function loadSecondModel(state) {
  state.second.glb = await fetchBlob(state, 'second_model');
  await showSecondHand(state);
}

export async function loadSecondRecording(state) {
  const { recording, frames } = wire.decodeSecondRecording(await fetchBlob(state, 'second_recording'));
  Object.assign(state.second, { recording, frames });
  await showSecondHand(state);
}

/** After any of the loads it needs (the first hand's model and recording, the second's two
 * blobs): the second hand shown when the recording loaded is the one it goes with, taken away
 * when that is no longer so. A comparison the doctor opened keeps its place (and opening one
 * replaces the second hand until the next load). */
export async function showSecondHand(state) {
  const second = state.second;
  const cmp = state.compare;
  const fits = () => second.glb && second.frames.length && second.recording === state.frames.recordingSha
    && state.link.stream && state.hand.mesh;
  if (second.hand && cmp.hand === second.hand && !fits()) closeCompare(state);
  if (!fits() || cmp.hand) return;
  const load = ++second.loads;
  const parsed = await parseModel(second.glb, 'second hand model');
  if (load !== second.loads || !fits() || cmp.hand) return; // overtaken meanwhile
  const hand = createHand();
  // One of the hands drawn first, so that placing its model gives it the panel's views.
  Object.assign(cmp, { hand, frames: second.frames, recording: null, offsetUs: 0, sync: 'time', error: null });
  second.hand = hand;
  placeModel(state, hand, parsed, state.link.stream, 'second hand model');
  state.scene.handRoot.add(hand.slot);
  setMirror(state, state.view.mirror);
}
