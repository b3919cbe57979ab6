// The page's measurements: the clock offset to the relay, latency, loss and frame rate,
// and the last error, as the status line and window.vrmi show them.

export const STATS_WINDOW = 300;

export const nowUs = () => (performance.timeOrigin + performance.now()) * 1000;
export const serverNowUs = (stats) => nowUs() + stats.offsetUs;

// The frame's parts (main.js's frame, xr.js's), each one's milliseconds in each of the last
// STATS_WINDOW frames, in one preallocated ring: where the page's own time per frame goes
// (window.vrmi.stats().scriptMsParts, bench/doctor.py). A part not run in a frame counts 0.
export const PARTS = ['xr', 'controls', 'pose', 'compare', 'framing', 'notes', 'moment', 'measures', 'scrub',
  'video', 'panel', 'panelLayout', 'render'];
export const PART = Object.fromEntries(PARTS.map((name, k) => [name, k]));

export const createLaps = () => ({ ms: new Float32Array(PARTS.length * STATS_WINDOW), frames: 0, row: 0, t: 0 });

/** A frame begins at nowMs: its row of the ring, zeroed. */
export function beginLaps(laps, nowMs) {
  laps.row = (laps.frames++ % STATS_WINDOW) * PARTS.length;
  laps.ms.fill(0, laps.row, laps.row + PARTS.length);
  laps.t = nowMs;
}

/** The time since the last lap (or the frame's start) goes to part k (PART's). */
export function lap(laps, k) {
  const now = performance.now();
  laps.ms[laps.row + k] += now - laps.t;
  laps.t = now;
}

/** Each part's [median, p95] in ms over the frames held: {name: [p50, p95]}. */
export function lapFigures(laps) {
  const n = Math.min(laps.frames, STATS_WINDOW);
  return Object.fromEntries(PARTS.map((name, k) => {
    const v = Array.from({ length: n }, (_, i) => laps.ms[i * PARTS.length + k]).sort((a, b) => a - b);
    const at = (q) => (n ? Math.round(1000 * v[Math.floor(q * (n - 1))]) / 1000 : null);
    return [name, [at(0.5), at(0.95)]];
  }));
}

export function push(list, value, limit) {
  list.push(value);
  if (list.length > limit) list.splice(0, list.length - limit);
}

export function median(values) {
  if (!values.length) return null;
  const s = [...values].sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}

// A pong answers a ping sent at msg.t: of the last 8, the quickest round trip gives the
// clock offset least skewed by queueing.
export function clockSample(stats, msg) {
  const t1 = nowUs();
  push(stats.samples, [t1 - msg.t, msg.server_us - (msg.t + t1) / 2], 8);
  const best = stats.samples.reduce((x, y) => (y[0] < x[0] ? y : x));
  stats.rttUs = best[0];
  stats.offsetUs = best[1];
}

export function lossPercent(stats) {
  const s = stats.seqs;
  if (s.length < 2) return 0;
  const expected = ((s[s.length - 1] - s[0]) >>> 0) + 1;
  return Math.max(0, 100 * (1 - s.length / expected));
}

export function fps(stats) {
  const t = stats.frameTimes;
  const now = performance.now();
  let n = 0;
  for (let i = t.length - 1; i >= 0 && t[i] > now - 1000; i--) n++;
  return n;
}

export function fail(state, e) {
  state.stats.error = String(e && e.message ? e.message : e);
  console.error('vrmi:', state.stats.error);
}
