// vrmi wire format, version 1: the browser's mirror of vrmi/streaming/wire.py.
// See docs/protocol.md. Every message: byte 0 version, byte 1 type.

export const VERSION = 1;
export const POSE = 1;
export const CHUNK = 2;
export const CONTROL = 3;
export const LANDMARKS = 4;
const HEAD = 23;
const SECOND = 9; // a second hand's part before its rotations: flags, confidence, translation, n
const LEVELS = 1023;
const RANGE = Math.SQRT1_2;

export class WireError extends Error {}

/** The type of a message (ArrayBuffer), after checking its version. */
export function messageType(buffer) {
  const b = new Uint8Array(buffer);
  if (b.length < 2) throw new WireError(`message: truncated (${b.length} bytes)`);
  if (b[0] !== VERSION) throw new WireError(`message: unsupported version ${b[0]} (this side speaks ${VERSION})`);
  return b[1];
}

/** One smallest-three code -> [x, y, z, w], written into out at offset o. */
export function unpackQuat(code, out, o) {
  const largest = code >>> 30;
  const a = ((code >>> 20) & LEVELS) / LEVELS * 2 * RANGE - RANGE;
  const b = ((code >>> 10) & LEVELS) / LEVELS * 2 * RANGE - RANGE;
  const c = (code & LEVELS) / LEVELS * 2 * RANGE - RANGE;
  const s = a * a + b * b + c * c;
  // No encoder makes three past the unit sphere (the largest is at least 1/2): such a code
  // is scaled back onto it, since a rotation that is not unit would shear the bone it drives.
  const scale = s > 1 ? 1 / Math.sqrt(s) : 1;
  const big = Math.sqrt(Math.max(0, 1 - s));
  const rest = [a * scale, b * scale, c * scale];
  for (let i = 0, k = 0; i < 4; i++) out[o + i] = i === largest ? big : rest[k++];
}

// A hand's confidence, translation and n rotations at o (the second hand's part of a frame
// has them at its own offsets) -> {tracked, confidence, translation, quats}.
function readHand(dv, flags, at) {
  const n = dv.getUint8(at.n);
  const quats = new Float32Array(4 * n);
  for (let k = 0; k < n; k++) unpackQuat(dv.getUint32(at.n + 1 + 4 * k, true), quats, 4 * k);
  const t = (i) => dv.getInt16(at.translation + 2 * i, true) / 1e4;
  return { tracked: (flags & 1) === 1, confidence: dv.getUint8(at.confidence) / 255, translation: [t(0), t(1), t(2)], quats };
}

/**
 * A pose frame at byteOffset of buffer -> {seq, captureUs, tracked, confidence,
 * translation [3] metres, quats Float32Array(4n), second, size}: second, the frame's second
 * hand ({tracked, confidence, translation, quats}) when flag bit 1 says one follows, else
 * null. Throws WireError. exact: the frame must fill the buffer (a live message); false
 * inside a recording.
 */
export function decodePose(buffer, byteOffset = 0, exact = true) {
  const dv = new DataView(buffer, byteOffset);
  if (dv.byteLength < HEAD) throw new WireError(`pose frame: truncated (${dv.byteLength} bytes, header needs ${HEAD})`);
  if (dv.getUint8(0) !== VERSION) throw new WireError(`pose frame: unsupported version ${dv.getUint8(0)}`);
  if (dv.getUint8(1) !== POSE) throw new WireError(`pose frame: message type ${dv.getUint8(1)} is not a pose`);
  const n = dv.getUint8(22);
  const flags = dv.getUint8(2);
  const end = HEAD + 4 * n;
  const two = (flags & 2) === 2;
  if (two && dv.byteLength < end + SECOND) {
    throw new WireError(`pose frame: ${dv.byteLength} bytes, too few for a second hand after ${n} joints`);
  }
  const size = two ? end + SECOND + 4 * dv.getUint8(end + SECOND - 1) : end;
  if (exact ? dv.byteLength !== size : dv.byteLength < size) {
    throw new WireError(`pose frame: ${dv.byteLength} bytes, ${size} expected for ${n} joints${two ? ' and a second hand' : ''}`);
  }
  return {
    seq: dv.getUint32(4, true),
    captureUs: Number(dv.getBigInt64(8, true)),
    ...readHand(dv, flags, { confidence: 3, translation: 16, n: 22 }),
    second: two ? readHand(dv, dv.getUint8(end), { confidence: end + 1, translation: end + 2, n: end + 8 }) : null,
    size,
  };
}

/** A recording blob: pose frames back to back -> [frame, ...]. */
export function decodeRecording(buffer) {
  const frames = [];
  for (let o = 0; o < buffer.byteLength;) {
    let f;
    try {
      f = decodePose(buffer, o, false);
    } catch (e) {
      throw new WireError(`recording: frame ${frames.length} at byte ${o}: ${e.message}`);
    }
    frames.push(f);
    o += f.size;
  }
  return frames;
}

export function decodeControl(buffer) {
  if (messageType(buffer) !== CONTROL) throw new WireError('control: wrong message type');
  let msg;
  try {
    msg = JSON.parse(new TextDecoder('utf-8', { fatal: true }).decode(new Uint8Array(buffer, 2)));
  } catch (e) {
    throw new WireError(`control: not UTF-8 JSON (${e.name})`);
  }
  if (typeof msg !== 'object' || msg === null || typeof msg.kind !== 'string') {
    throw new WireError("control: not an object with a string 'kind'");
  }
  return msg;
}

export function encodeControl(msg) {
  const body = new TextEncoder().encode(JSON.stringify(msg));
  const out = new Uint8Array(2 + body.length);
  out[0] = VERSION;
  out[1] = CONTROL;
  out.set(body, 2);
  return out.buffer;
}

/** A browser's hand detection for the server to fit (streaming/landmarks.py, 444 bytes with a
 * hand, 24 without, 868 with two): {seq, captureUs, score, width, height, side ('right'|'left'),
 * image: 21 [x, y] fractions of the frame, world: 21 [x, y, z] metres, second}, image null when
 * no hand; second (optional, with a first): the frame's other hand, {score, side, image, world}. */
export function encodeLandmarks(m) {
  const found = m.image !== null;
  const second = found && m.second ? m.second : null;
  const out = new ArrayBuffer(second ? 868 : found ? 444 : 24);
  const dv = new DataView(out);
  const score = (s) => Math.round(Math.min(1, Math.max(0, s)) * 255);
  const points = (hand, at) => {
    hand.image.forEach(([x, y], i) => { dv.setFloat32(at + 8 * i, x, true); dv.setFloat32(at + 4 + 8 * i, y, true); });
    hand.world.forEach((p, i) => p.forEach((v, k) => dv.setFloat32(at + 168 + 12 * i + 4 * k, v, true)));
  };
  dv.setUint8(0, VERSION);
  dv.setUint8(1, LANDMARKS);
  dv.setUint8(2, (found ? 1 : 0) | (second ? 2 : 0));
  dv.setUint8(3, score(m.score));
  dv.setUint32(4, m.seq >>> 0, true);
  dv.setBigInt64(8, BigInt(Math.round(m.captureUs)), true);
  dv.setUint16(16, m.width, true);
  dv.setUint16(18, m.height, true);
  dv.setUint8(20, m.side === 'left' ? 1 : 0);
  if (found) points(m, 24);
  if (second) {
    dv.setUint8(444, score(second.score));
    dv.setUint8(445, second.side === 'left' ? 1 : 0);
    points(second, 448);
  }
  return out;
}

/** A blob of timed items from byte start ("meshes": Draco meshes; see decodeKeyframes)
 * -> [{captureUs, data: ArrayBuffer}, ...] (protocol.md). Throws WireError naming the blob. */
export function decodeTimed(buffer, blob, start = 0) {
  const dv = new DataView(buffer);
  const items = [];
  for (let o = start; o < buffer.byteLength;) {
    if (o + 12 > buffer.byteLength) throw new WireError(`${blob}: truncated header at byte ${o}`);
    const n = dv.getUint32(o + 8, true);
    if (o + 12 + n > buffer.byteLength) throw new WireError(`${blob}: a ${n}-byte item at byte ${o} runs past the end`);
    items.push({ captureUs: Number(dv.getBigInt64(o, true)), data: buffer.slice(o + 12, o + 12 + n) });
    o += 12 + n;
  }
  return items;
}

/** The "keyframes" blob -> {recording: the hex SHA-256 of the recording blob they are of,
 * items: decodeTimed's list of the texture's key-frame partials}. Throws WireError. */
export function decodeKeyframes(buffer) {
  if (buffer.byteLength < 32) throw new WireError(`keyframes: ${buffer.byteLength} bytes, no recording's SHA-256`);
  return { recording: toHex(new Uint8Array(buffer, 0, 32)), items: decodeTimed(buffer, 'keyframes', 32) };
}

/** The "second_recording" blob -> {recording: the hex SHA-256 of the recording blob it goes
 * with, frames: decodeRecording's list of the second hand's frames}. Throws WireError. */
export function decodeSecondRecording(buffer) {
  if (buffer.byteLength < 32) throw new WireError(`second_recording: ${buffer.byteLength} bytes, no recording's SHA-256`);
  return { recording: toHex(new Uint8Array(buffer, 0, 32)), frames: decodeRecording(buffer.slice(32)) };
}

/** Bytes (Uint8Array) -> lower-case hex, as the relay names digests. */
export function toHex(bytes) {
  return Array.from(bytes, (b) => b.toString(16).padStart(2, '0')).join('');
}

// The blobs a room may hold (ids 1-7 of a chunk's blob byte), in the order a joining page loads them.
export const BLOBS = ['model', 'texture', 'recording', 'meshes', 'keyframes', 'second_model', 'second_recording'];

/** A blob's SHA-256 as the relay names it (64 lower-case hex digits) -> itself. Throws WireError. */
export function digest(value, what) {
  if (typeof value !== 'string' || !/^[0-9a-f]{64}$/.test(value)) throw new WireError(`${what}: no hex SHA-256`);
  return value;
}

/** A state message's stream (the patient's hello) -> itself, checked as far as the page reads it:
 * joint_names strings, moving at most 255 indices into them (a pose frame's count byte). */
export function checkStream(stream) {
  const names = stream?.joint_names;
  const moving = stream?.moving;
  if (!Array.isArray(names) || !names.every((n) => typeof n === 'string') || !Array.isArray(moving)
      || moving.length > 255 || !moving.every((j) => Number.isInteger(j) && j >= 0 && j < names.length)) {
    throw new WireError("state: the stream's joint_names / moving are not consistent");
  }
  return stream;
}

/** A state control message -> {patient, stream: checked or null, blobs: [[name, sha256], ...] in
 * BLOBS order; names it does not know are skipped}. Throws WireError. */
export function readState(msg) {
  if (typeof msg.patient !== 'string') throw new WireError('state: patient is not a string');
  const stream = msg.stream === undefined || msg.stream === null ? null : checkStream(msg.stream);
  const blobs = msg.blobs ?? {};
  if (typeof blobs !== 'object' || Array.isArray(blobs)) throw new WireError('state: blobs is not an object');
  const held = BLOBS.filter((name) => Object.hasOwn(blobs, name));
  return { patient: msg.patient, stream, blobs: held.map((name) => [name, digest(blobs[name]?.sha256, `state: blob ${name}`)]) };
}
