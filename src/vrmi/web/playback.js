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
  // The second hand of the same camera frame (second_hand.js poses it at the first's time).
  if (f.second) push(state.second.live, { ...f.second, seq: f.seq, captureUs: f.captureUs }, HISTORY);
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

export const ends = (list) => [list[0].captureUs, list[list.length - 1].captureUs];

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
  if (view.loop && !view.paused) loopOver(view, view.loop);
  if (view.playUs > last && view.source !== 'live') view.playUs = first; // loop a recording or a reconstruction
  view.playUs = Math.min(last, Math.max(first, view.playUs));
  return pairAt(list, view.playUs);
}

/** The frames of list (ordered by captureUs) about capture time us and the blend between them:
 * [a, b, alpha]; held at the first or last frame beyond the list's ends. */
export function pairAt(list, us) {
  const lo = bisect(list, us, 0, list.length - 1);
  const a = list[lo], b = list[Math.min(lo + 1, list.length - 1)];
  const span = b.captureUs - a.captureUs;
  return [a, b, span > 0 ? Math.min(1, Math.max(0, (us - a.captureUs) / span)) : 1];
}

// Past the loop's end: on from its start by as much (a slow frame may overshoot a short loop).
function loopOver(view, [from, to]) {
  if (view.playUs < from) view.playUs = from;
  else if (view.playUs > to) view.playUs = from + ((view.playUs - from) % Math.max(1, to - from));
}

/** Shows choose()'s pick: the hand posed, or a reconstruction's mesh. */
export function display(state, pick) {
  const { view } = state;
  const scanning = view.source === 'reconstruction';
  showScanning(state, scanning);
  if (scanning) {
    if (pick) showScan(state, pick[2] < 0.5 ? pick[0] : pick[1]); // whole frames: meshes do not blend
  } else if (pick && applyPose(state.hand, ...pick)) {
    state.stats.lastDisplayed = pick[1].seq;
    state.stats.firstPoseMs ??= performance.now(); // since the page's navigation began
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

export const SPEEDS = [0.1, 0.25, 0.5, 1, 2];

/** The speed one step slower (by -1) or faster (+1) than now. */
export function nextSpeed(view, by) {
  const i = SPEEDS.findIndex((s) => s >= view.speed);
  return SPEEDS[Math.min(SPEEDS.length - 1, Math.max(0, (i < 0 ? SPEEDS.length - 1 : i) + by))];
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
  const [first, last] = ends(list);
  seek(state, first + (last - first) * fraction);
  return true;
}

/** Pauses on the next frame (by +1) or the previous one (-1) -> false when there is none. */
export function stepFrame(state, by) {
  const list = frames(state);
  if (!list.length) return false;
  const now = state.view.playUs;
  const i = bisect(list, now, 0, list.length);
  // i: the frame at or before the playback time; between two frames, -1 goes to i itself.
  const at = list[i].captureUs >= now ? i : by < 0 ? i + 1 : i;
  seek(state, list[Math.min(list.length - 1, Math.max(0, at + by))].captureUs);
  return true;
}

/** Jumps to a capture time (µs) of the source played, paused there. */
export function seek(state, us) {
  Object.assign(state.view, { playUs: us, paused: true, following: false });
}

/** A mark for the loop: the first one is remembered, the second makes the loop (either order);
 * a third clears it. -> the loop [fromUs, toUs], or null. */
export function markLoop(view) {
  if (view.loop) { view.loop = null; view.mark = null; }
  else if (view.mark === null) view.mark = view.playUs;
  else {
    view.loop = [Math.min(view.mark, view.playUs), Math.max(view.mark, view.playUs)];
    view.mark = null;
    if (view.loop[1] - view.loop[0] < 1000) view.loop = null; // one moment is no span
  }
  return view.loop;
}

/** The played time and the source's length, µs from its first frame: [elapsed, total], or null. */
export function playedTimes(state) {
  const list = frames(state);
  if (!list.length) return null;
  const [first, last] = ends(list);
  return [Math.min(last, Math.max(first, state.view.playUs)) - first, last - first];
}

/** Where the playback time is in the source's frames (0..1); null with fewer than two. */
export function playedFraction(state) {
  const list = frames(state);
  if (list.length < 2) return null;
  const [first, last] = ends(list);
  return (state.view.playUs - first) / Math.max(1, last - first);
}
