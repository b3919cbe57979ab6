// Live: the page's hand landmarks (not the video; both hands when both are in view) to the clinic's server, which fits the hand
// model and relays the pose frames to the doctor (streaming/landmarks.py). The device's
// credential buys the room's patient token; capture times are put on the server's clock from
// pings, as vrmi patient does, so that the doctor's latency figure means something.
import { CONTROL, decodeControl, encodeControl, encodeLandmarks, messageType } from '/web/wire.js';
import { landmarksMessage } from './landmarks.js';

const PING_MS = 2000;

/** live: {ws, offsetUs, seq, rttUs} (state.link) -> connected; false when the server refuses. */
export async function startLive(live, device) {
  const r = await fetch('/api/device/connect', { method: 'POST', cache: 'no-store', credentials: 'omit',
    headers: { Authorization: `Bearer ${device}`, 'Content-Type': 'application/json' }, body: '{}' });
  if (!r.ok) return false;
  const { token } = await r.json();
  const ws = new WebSocket(`wss://${location.host}/ws/patient`, ['vrmi.1', `bearer.${token}`]);
  ws.binaryType = 'arraybuffer';
  Object.assign(live, { ws, offsetUs: 0, seq: 0, rttUs: null, viewers: 0 });
  ws.addEventListener('message', (e) => onMessage(live, e.data));
  ws.addEventListener('open', () => { ping(live); live.timer = setInterval(() => ping(live), PING_MS); });
  ws.addEventListener('close', () => clearInterval(live.timer));
  return true;
}

function ping(live) {
  if (live.ws.readyState === WebSocket.OPEN) live.ws.send(encodeControl({ kind: 'ping', t: performance.now() }));
}

function onMessage(live, data) {
  if (messageType(data) !== CONTROL) return;
  const msg = decodeControl(data);
  if (msg.kind !== 'pong' || typeof msg.t !== 'number') return;
  live.viewers = Number.isInteger(msg.viewers) ? msg.viewers : 0;
  const now = performance.now();
  const rttUs = (now - msg.t) * 1000;
  if (live.rttUs === null || rttUs <= live.rttUs * 1.5) { // the quickest answers tell the offset best
    live.rttUs = rttUs;
    live.offsetUs = msg.server_us - (performance.timeOrigin + (msg.t + now) / 2) * 1000;
  }
}

/** One frame's hands (detector.js's list), sent if the link is open and a doctor watches. */
export function sendHands(live, hands, width, height) {
  // Only while a doctor watches (the server's pongs say): the server fits what it is sent.
  if (!live.ws || live.ws.readyState !== WebSocket.OPEN || !live.viewers) return;
  const captureUs = (performance.timeOrigin + performance.now()) * 1000 + live.offsetUs;
  live.ws.send(encodeLandmarks(landmarksMessage(hands, width, height, live.seq++, captureUs)));
}

export function stopLive(live) {
  clearInterval(live.timer);
  if (live.ws) live.ws.close();
  live.ws = null;
}
