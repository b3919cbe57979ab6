// Pose frames received and played back: the live stream as it arrives, a recording, a
// reconstruction's meshes; which pair of frames (and blend between them) to show at the
// playback time, and the doctor's pause, speed, source and scrub.
import * as wire from './wire.js';
import { fetchBlob } from './connection.js';
import { applyPose, showScan, showScanning } from './scene.js';
import { STATS_WINDOW, median, push, serverNowUs } from './stats.js';

const HISTORY = 60 * 60 * 30; // an hour at 30 Hz

/** The frames of the source played: [{captureUs, ...}], oldest first. */
export function frames(state) {
  return { live: state.frames.live, recording: state.frames.recording, reconstruction: state.scan.list }[state.view.source];
}

export function onPose(state, buffer) {
  const { stats } = state;
  const live = state.frames.live;
  const f = wire.decodePose(buffer);
  if (live.length && ((f.seq - live[live.length - 1].seq) >>> 0) >= 2 ** 31) return; // older
  f.arrivalMs = performance.now();
  f.shown = false;
  // Capture to arrival: the patient's pipeline and the network; the rest of the latency is display.
  push(stats.arrivals, (serverNowUs(stats) - f.captureUs) / 1000, STATS_WINDOW);
  push(live, f, HISTORY);
  stats.received++;
  stats.lastBytes = buffer.byteLength;
  push(stats.seqs, f.seq, STATS_WINDOW);
  push(stats.frameTimes, f.arrivalMs, STATS_WINDOW);
}

/** The room's recording in place of the last -> false when a newer load overtook this one. */
export async function loadRecording(state) {
  const received = state.frames;
  const load = ++received.recordingLoads;
  const buffer = await fetchBlob(state, 'recording');
  const list = wire.decodeRecording(buffer);
  const sha = wire.toHex(new Uint8Array(await crypto.subtle.digest('SHA-256', buffer)));
  if (load !== received.recordingLoads) return false; // a newer recording's load began meanwhile
  received.recording = list;
  received.recordingSha = sha;
  return true;
}

const ends = (list) => [list[0].captureUs, list[list.length - 1].captureUs];

/** The last index in (lo, hi) of list (ordered by captureUs) captured at or before us; else lo. */
export function bisect(list, us, lo, hi) {
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (list[mid].captureUs <= us) lo = mid; else hi = mid;
  }
  return lo;
}

function frameIntervalMs(list) {
  const n = list.length;
  if (n < 2) return 33;
  const d = [];
  for (let i = Math.max(1, n - 30); i < n; i++) d.push((list[i].captureUs - list[i - 1].captureUs) / 1000);
  return Math.min(200, Math.max(5, median(d)));
}

/** The frame pair and blend factor to show now ([a, b, alpha]), or null with no frames. */
export function choose(state, nowMs, dtMs) {
  const list = frames(state);
  if (!list.length) return null;
  return state.view.source === 'live' && state.view.following
    ? easeToNewest(state.view, list, nowMs) : playOn(state.view, list, dtMs);
}

// Live: ease from the previous frame to the newest over one frame interval after
// its arrival, so 30 Hz poses move smoothly at the display's 60-90 Hz.
function easeToNewest(view, list, nowMs) {
  const b = list[list.length - 1];
  const a = list.length > 1 ? list[list.length - 2] : b;
  const alpha = Math.min(1, Math.max(0, (nowMs - b.arrivalMs) / frameIntervalMs(list)));
  view.playUs = a.captureUs + (b.captureUs - a.captureUs) * alpha;
  return [a, b, alpha];
}

function playOn(view, list, dtMs) {
  const [first, last] = ends(list);
  if (!view.paused) view.playUs += dtMs * 1000 * view.speed;
  if (view.playUs > last && view.source !== 'live') view.playUs = first; // loop a recording or a reconstruction
  view.playUs = Math.min(last, Math.max(first, view.playUs));
  const lo = bisect(list, view.playUs, 0, list.length - 1);
  const a = list[lo], b = list[Math.min(lo + 1, list.length - 1)];
  const span = b.captureUs - a.captureUs;
  return [a, b, span > 0 ? Math.min(1, Math.max(0, (view.playUs - a.captureUs) / span)) : 1];
}

/** Shows choose()'s pick: the hand posed, or a reconstruction's mesh. */
export function display(state, pick) {
  const { view } = state;
  const scanning = view.source === 'reconstruction';
  showScanning(state, scanning);
  if (scanning) {
    if (pick) showScan(state, pick[2] < 0.5 ? pick[0] : pick[1]); // whole frames: meshes do not blend
  } else if (pick && applyPose(state, ...pick)) {
    state.stats.lastDisplayed = pick[1].seq;
    if (view.source === 'live' && view.following && !pick[1].shown) {
      pick[1].shown = true;
      state.loop.pendingLatency.push(pick[1]);
    }
  }
}

// The frames drawn in the previous callback have been handed to the display by now.
export function settleLatencies(state) {
  const { stats, loop } = state;
  for (const f of loop.pendingLatency) push(stats.latencies, (serverNowUs(stats) - f.captureUs) / 1000, STATS_WINDOW);
  loop.pendingLatency = [];
}

export function togglePause(view) {
  view.paused = !view.paused;
  if (view.paused) view.following = false;
}

export function goLive(view) {
  Object.assign(view, { source: 'live', paused: false, speed: 1, following: true });
}

export function setSpeed(view, speed) {
  view.speed = speed;
  if (speed !== 1) view.following = false; // slow motion reviews what was received
}

export function setSource(state, source) {
  const { view } = state;
  view.source = source;
  view.following = source === 'live' && !view.paused && view.speed === 1;
  if (source !== 'live' && frames(state).length) view.playUs = frames(state)[0].captureUs;
}

/** Pauses at fraction (0..1) of the source's frames -> false when it has none. */
export function scrubTo(state, fraction) {
  const list = frames(state);
  if (!list.length) return false;
  const { view } = state;
  view.following = false;
  view.paused = true;
  const [first, last] = ends(list);
  view.playUs = first + (last - first) * fraction;
  return true;
}

/** Where the playback time is in the source's frames (0..1); null with fewer than two. */
export function playedFraction(state) {
  const list = frames(state);
  if (list.length < 2) return null;
  const [first, last] = ends(list);
  return (state.view.playUs - first) / Math.max(1, last - first);
}
