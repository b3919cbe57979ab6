// The link to the relay: the room's blobs over HTTPS, the doctor's WebSocket (pose frames and
// control messages in, clock pings out), reconnecting with backoff, and a new room.
import * as wire from './wire.js';
import { clockSample, fail, nowUs } from './stats.js';

const authorization = (token) => ({ Authorization: `Bearer ${token}` });
// How the relay says a room is closed for good (the close frame's reason, or /api/room's
// error): the page stops reconnecting and keeps what it shows.
const CLOSED_REASONS = ['visit closed', 'room closed'];

export async function fetchBlob(state, name) {
  const r = await fetch(`/api/room/blob/${name}`, { headers: authorization(state.link.token) });
  if (!r.ok) throw new Error(`${name}: HTTP ${r.status}`);
  return r.arrayBuffer();
}

/** Joins the room with state.link.token, and stays joined: on.pose(buffer) gets each pose
 * frame, on.blob(name, sha256) each blob the room holds on joining or receives later. */
export function connect(state, on) {
  state.stats.server = 'connecting';
  const ws = new WebSocket(`wss://${location.host}/ws/doctor`, ['vrmi.1', `bearer.${state.link.token}`]);
  ws.binaryType = 'arraybuffer';
  const pinger = { timer: null };
  ws.onopen = () => {
    state.stats.server = 'connected';
    state.link.retryMs = 250;
    ping(ws, pinger, 0);
  };
  ws.onmessage = (ev) => receive(state, ev.data, on);
  ws.onclose = (ev) => {
    clearTimeout(pinger.timer);
    if (state.link.closed || (ev.code === 4403 && CLOSED_REASONS.includes(ev.reason))) visitClosed(state);
    else reconnect(state, on);
  };
}

// Eight pings 100 ms apart for a first clock offset, then one every 2 s.
function ping(ws, pinger, n) {
  if (ws.readyState !== WebSocket.OPEN) return;
  ws.send(wire.encodeControl({ kind: 'ping', t: Math.round(nowUs()) }));
  pinger.timer = setTimeout(() => ping(ws, pinger, n + 1), n + 1 < 8 ? 100 : 2000);
}

/** One message from the relay (ArrayBuffer) handed to on; one the page cannot read is counted
 * and named in the status line, and the page goes on. Exported for tests/js/fuzz_wire.mjs. */
export function receive(state, data, on) {
  try {
    const type = wire.messageType(data);
    if (type === wire.POSE) on.pose(data);
    else if (type === wire.CONTROL) onControl(state, wire.decodeControl(data), on);
    else throw new wire.WireError(`unexpected message type ${type}`);
  } catch (e) {
    state.stats.rejected++;
    fail(state, `rejected a message from the relay: ${e.message}`);
  }
}

function onControl(state, msg, on) {
  if (msg.kind === 'pong' && Number.isFinite(msg.t) && Number.isFinite(msg.server_us)) {
    clockSample(state.stats, msg);
  } else if (msg.kind === 'state') {
    const { patient, stream, blobs } = wire.readState(msg); // throws before anything changes
    state.stats.patient = patient;
    // The model's bones are bound to the stream's joints: a new stream binds them again.
    if (stream && JSON.stringify(stream) !== JSON.stringify(state.link.stream)) {
      state.link.stream = stream;
      state.link.wanted.delete('model');
    }
    for (const [name, sha] of blobs) on.blob(name, sha);
  } else if (msg.kind === 'blob') {
    if (wire.BLOBS.includes(msg.blob)) on.blob(msg.blob, wire.digest(msg.sha256, `blob ${msg.blob}`));
  } else if (msg.kind === 'closed') {
    state.stats.patient = 'room closed';
    state.link.closed = true; // the socket's close that follows is the end, not a drop
  }
}

/** The room is closed for good: no more reconnecting; what the page shows stays. */
function visitClosed(state) {
  state.link.closed = true;
  state.stats.server = 'closed';
  state.stats.patient = 'room closed';
}

async function reconnect(state, on) {
  const { link, stats } = state;
  const wasOpen = stats.server === 'connected';
  stats.server = 'disconnected';
  if (!wasOpen) {
    // A refused handshake looks like any other failure: ask the API why.
    const r = await fetch('/api/room', { headers: authorization(link.token) }).catch(() => null);
    if (r && (r.status === 401 || r.status === 403)) {
      const body = await r.json().catch(() => ({}));
      if (CLOSED_REASONS.includes(body.error)) visitClosed(state);
      else stats.server = `access denied (${r.status}): the link is invalid, expired or revoked`;
      return;
    }
  }
  setTimeout(() => connect(state, on), link.retryMs);
  link.retryMs = Math.min(5000, link.retryMs * 2);
}

/** A new room made with the doctor key, this page its doctor -> the API's answer; null if refused. */
export async function createRoom(state, key) {
  const r = await fetch('/api/rooms', { method: 'POST', headers: authorization(key) });
  if (!r.ok) {
    state.stats.server = `cannot create a room (${r.status})`;
    return null;
  }
  const room = await r.json();
  state.link.token = room.doctor_token;
  history.replaceState(null, '', `#doctor=${room.doctor_token}`);
  return room;
}
