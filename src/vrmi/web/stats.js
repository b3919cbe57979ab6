// The page's measurements: the clock offset to the relay, latency, loss and frame rate,
// and the last error, as the status line and window.vrmi show them.

export const STATS_WINDOW = 300;

export const nowUs = () => (performance.timeOrigin + performance.now()) * 1000;
export const serverNowUs = (stats) => nowUs() + stats.offsetUs;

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
