// Live: the page's hand landmarks (not the video) to the clinic's server, which fits the hand
// model and relays the pose frames to the doctor (streaming/landmarks.py). The device's
// credential buys the room's patient token; capture times are put on the server's clock from
// pings, as vrmi patient does, so that the doctor's latency figure means something.
import { CONTROL, decodeControl, encodeControl, encodeLandmarks, messageType } from '/web/wire.js';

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

/** One frame's detection (detector.js's {landmarks, world, label, score}, or null) of a width x
 * height frame, sent if the link is open and a doctor watches. MediaPipe labels an unmirrored
 * frame as if mirrored. */
export function sendHand(live, hand, width, height) {
  // Only while a doctor watches (the server's pongs say): the server fits what it is sent.
  if (!live.ws || live.ws.readyState !== WebSocket.OPEN || !live.viewers) return;
  const captureUs = (performance.timeOrigin + performance.now()) * 1000 + live.offsetUs;
  const found = hand && hand.world && hand.world.length === 21;
  live.ws.send(encodeLandmarks({ seq: live.seq++, captureUs, score: found ? hand.score : 0, width, height,
    side: found && hand.label === 'Right' ? 'left' : 'right',
    image: found ? hand.landmarks.map(([x, y]) => [x, y]) : null, world: found ? hand.world : null }));
}

export function stopLive(live) {
  clearInterval(live.timer);
  if (live.ws) live.ws.close();
  live.ws = null;
}
