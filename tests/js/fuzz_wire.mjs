// Usage: node tests/js/fuzz_wire.mjs [--seconds N] [--seed S] [--json]
//
// Fuzzes the doctor page's decoders with fast-check: wire.js's pose frames, recordings,
// control messages (and the state messages read from them), timed blobs (meshes), key frames,
// images.js's image headers, model.js's joint-to-bone map, connection.js's handling of a
// whole message from the relay, and scene.js's posing of the hand from two decoded frames. Every decoder must return a valid value or throw its own error
// type (WireError, ImageError; the page's handlers nothing at all), never anything else, and
// never take more than SLOW_MS on one input. Inputs are built valid and then broken (bytes
// overwritten, cut short, extended) as well as drawn at random.
// Runs the targets in turn, BATCH inputs each from seed S (default 18), for N seconds (default
// 5), and at least one batch of each. Prints a line per target, or with --json one JSON object
// {"inputs": n, "per_target_min": m, "failures": k}; each failure (shrunk) goes to stderr.
// Exit status 0 without failures, 1 with, 2 on bad arguments.
import path from 'node:path';
import { fileURLToPath, pathToFileURL } from 'node:url';
import * as fc from 'fast-check';
import * as THREE from 'three';

const web = (name) => import(pathToFileURL(path.join(path.dirname(fileURLToPath(import.meta.url)),
  '..', '..', 'src', 'vrmi', 'web', name)));
const wire = await web('wire.js');
const { ImageError, MAX_IMAGE_SIDE, imageHeader } = await web('images.js');
const { streamBones } = await web('model.js');
const { receive } = await web('connection.js');
const { createState } = await web('state.js');
const { applyPose } = await web('scene.js');

const BATCH = 100;
const SLOW_MS = 1000; // a hang, not a machine busy with other work

function options(argv) {
  const get = (name, dflt) => {
    const i = argv.indexOf(name);
    if (i < 0) return dflt;
    const v = Number(argv[i + 1]);
    if (!Number.isFinite(v) || v < 0) { console.error(`fuzz_wire: ${name} needs a number`); process.exit(2); }
    return v;
  };
  return { seconds: get('--seconds', 5), seed: get('--seed', 18), json: argv.includes('--json') };
}

// --- inputs ---------------------------------------------------------------------------------

const byte = fc.integer({ min: 0, max: 255 });
const u32 = fc.integer({ min: 0, max: 2 ** 32 - 1 });
const i64 = fc.bigInt({ min: -(2n ** 63n), max: 2n ** 63n - 1n });
const mostly = (usual, other) => fc.oneof({ arbitrary: fc.constant(usual), weight: 4 }, { arbitrary: other, weight: 1 });
const concat = (parts) => {
  const out = new Uint8Array(parts.reduce((n, p) => n + p.length, 0));
  parts.reduce((o, p) => { out.set(p, o); return o + p.length; }, 0);
  return out;
};
// n bytes written through a DataView (big-endian unless a setter is told little-endian).
const bytesOf = (n, write) => { const b = new Uint8Array(n); write(new DataView(b.buffer)); return b; };

// Built valid, then broken: a few bytes overwritten, cut short, or a tail added.
const broken = (valid) => fc.tuple(valid, fc.array(fc.tuple(fc.nat(), byte), { maxLength: 3 }),
  fc.option(fc.nat()), fc.uint8Array({ maxLength: 8 })).map(([b, writes, cut, tail]) => {
  const out = b.slice();
  for (const [i, v] of writes) if (out.length) out[i % out.length] = v;
  if (cut === null) return out;
  return cut % 2 ? out.subarray(0, cut % (out.length + 1)) : concat([out, tail]);
});
const input = (valid) => fc.oneof({ arbitrary: valid, weight: 2 }, { arbitrary: broken(valid), weight: 2 },
  { arbitrary: fc.uint8Array({ maxLength: 256 }), weight: 1 });

const translation = fc.array(fc.integer({ min: -32768, max: 32767 }), { minLength: 3, maxLength: 3 });
// A second hand's part (flag bit 1): flags, confidence, translation, n, then n rotations.
const secondHand = fc.record({ flags: byte, confidence: byte, translation, codes: fc.array(u32, { maxLength: 24 }) });
const poseFrame = fc.record({
  version: mostly(wire.VERSION, byte), type: mostly(wire.POSE, byte), flags: byte, confidence: byte, seq: u32,
  captureUs: i64, translation, codes: fc.array(u32, { maxLength: 24 }), second: fc.option(secondHand),
}).map((f) => {
  const end = 23 + 4 * f.codes.length;
  return bytesOf(end + (f.second ? 9 + 4 * f.second.codes.length : 0), (dv) => {
    [f.version, f.type, f.second ? f.flags | 2 : f.flags, f.confidence].forEach((v, i) => dv.setUint8(i, v));
    dv.setUint32(4, f.seq, true);
    dv.setBigInt64(8, f.captureUs, true);
    f.translation.forEach((v, i) => dv.setInt16(16 + 2 * i, v, true));
    dv.setUint8(22, f.codes.length);
    f.codes.forEach((c, k) => dv.setUint32(23 + 4 * k, c, true));
    if (!f.second) return;
    dv.setUint8(end, f.second.flags);
    dv.setUint8(end + 1, f.second.confidence);
    f.second.translation.forEach((v, i) => dv.setInt16(end + 2 + 2 * i, v, true));
    dv.setUint8(end + 8, f.second.codes.length);
    f.second.codes.forEach((c, k) => dv.setUint32(end + 9 + 4 * k, c, true));
  });
});

const timedItems = fc.array(fc.tuple(i64, fc.uint8Array({ maxLength: 40 })), { maxLength: 6 })
  .map((items) => concat(items.flatMap(([us, data]) => [bytesOf(12, (dv) => {
    dv.setBigInt64(0, us, true);
    dv.setUint32(8, data.length, true);
  }), data])));

const hex64 = fc.uint8Array({ minLength: 32, maxLength: 32 }).map((b) => wire.toHex(b));
// Names a hostile hello may give: the GLB's own, an object's built-in keys, anything.
const BONES = ['wrist', 'index1', 'index2', 'thumb1'];
const jointName = fc.oneof(fc.constantFrom(...BONES, '__proto__', 'constructor', 'toString', 'hasOwnProperty', ''),
  fc.string({ maxLength: 12 }));
const stream = fc.array(jointName, { maxLength: 8 }).chain((names) => fc.record({
  joint_names: fc.constant(names),
  moving: fc.array(names.length ? fc.nat({ max: names.length - 1 }) : fc.constant(0), { maxLength: 8 }),
}));
const anything = fc.jsonValue({ maxDepth: 2 });
const blobs = fc.dictionary(fc.constantFrom(...wire.BLOBS, '__proto__', 'constructor', 'other'),
  fc.oneof(fc.record({ sha256: fc.oneof(hex64, anything), size: fc.nat() }), anything), { maxKeys: 6 });
// Objects shaped like the relay's messages, each field sometimes of the wrong type.
const message = fc.record({
  kind: fc.oneof(fc.constantFrom('state', 'blob', 'pong', 'closed', 'ping'), anything),
  patient: fc.oneof(fc.constantFrom('live', 'offline', 'waiting'), anything),
  stream: fc.oneof(stream, anything), blobs: fc.oneof(blobs, anything),
  blob: fc.oneof(fc.constantFrom(...wire.BLOBS), anything), sha256: fc.oneof(hex64, anything),
  t: fc.oneof(fc.double(), anything), server_us: fc.oneof(fc.double(), anything),
}, { requiredKeys: [] });
const utf8 = (text) => new TextEncoder().encode(text);
const controlBody = fc.oneof(
  message.map((m) => utf8(JSON.stringify(m))),
  // JSON.parse makes "__proto__" an own key, which object literals (and fc's records) cannot.
  fc.tuple(fc.constantFrom('blobs', 'stream', 'joint_names'), anything).map(([key, v]) => utf8(
    `{"kind":"state","patient":"live","${key}":{"__proto__":${JSON.stringify(v)}},"stream":{"joint_names":["__proto__"],"moving":[0]}}`)),
  fc.nat({ max: 20000 }).map((depth) => utf8(`{"kind":"state","patient":"live","blobs":${'['.repeat(depth)}${']'.repeat(depth)}}`)),
  fc.uint8Array({ maxLength: 64 }),
);
const control = controlBody.chain((body) => fc.tuple(mostly(wire.VERSION, byte), mostly(wire.CONTROL, byte))
  .map(([v, t]) => concat([new Uint8Array([v, t]), body])));

const side = fc.oneof(fc.integer({ min: 0, max: MAX_IMAGE_SIDE + 2 }), u32);
const png = fc.tuple(side, side).map(([w, h]) => concat([new Uint8Array([0x89, 0x50, 0x4e, 0x47, 13, 10, 26, 10]),
  bytesOf(16, (dv) => { dv.setUint32(0, 13); dv.setUint32(4, 0x49484452); dv.setUint32(8, w); dv.setUint32(12, h); })]));
const jpeg = fc.tuple(fc.array(fc.uint8Array({ maxLength: 20 }), { maxLength: 3 }), fc.constantFrom(0xc0, 0xc2, 0xc4, 0xcf),
  fc.integer({ min: 0, max: 65535 }), fc.integer({ min: 0, max: 65535 })).map(([apps, sof, w, h]) => concat([
  new Uint8Array([0xff, 0xd8]),
  ...apps.map((a) => concat([bytesOf(4, (dv) => { dv.setUint16(0, 0xffe0); dv.setUint16(2, a.length + 2); }), a])),
  bytesOf(11, (dv) => { dv.setUint16(0, 0xff00 | sof); dv.setUint16(2, 11); dv.setUint8(4, 8); dv.setUint16(5, h); dv.setUint16(7, w); }),
]));
const riff = (chunk, body) => concat([utf8('RIFF'), bytesOf(4, (dv) => dv.setUint32(0, body.length + 12, true)), utf8('WEBP'),
  utf8(chunk), bytesOf(4, (dv) => dv.setUint32(0, body.length, true)), body]);
const webp = fc.tuple(fc.constantFrom('VP8 ', 'VP8L', 'VP8X'), u32, u32).map(([chunk, x, y]) => riff(chunk, bytesOf(10, (dv) => {
  if (chunk === 'VP8 ') { dv.setUint32(0, 0x9d012a00 | (x & 0xff)); dv.setUint16(6, x & 0xffff, true); dv.setUint16(8, y & 0xffff, true); }
  if (chunk === 'VP8L') { dv.setUint8(0, 0x2f); dv.setUint32(1, x, true); }
  if (chunk === 'VP8X') { dv.setUint32(4, x, true); dv.setUint16(8, y & 0xffff, true); }
})));

// --- what each decoder must give -------------------------------------------------------------

function check(ok, what) {
  if (!ok) throw new Error(`invalid value: ${what}`);
}

function validHand(h) {
  check(typeof h.tracked === 'boolean', 'tracked');
  check(h.confidence >= 0 && h.confidence <= 1 && h.translation.every(Number.isFinite), 'confidence, translation');
  for (let k = 0; k < h.quats.length; k += 4) {
    const q = h.quats.subarray(k, k + 4);
    check(Math.abs(Math.hypot(...q) - 1) < 1e-5, `rotation ${k / 4} is not unit: ${Array.from(q)}`);
  }
}

function validPose(f) {
  check(Number.isInteger(f.seq) && f.seq >= 0 && f.seq < 2 ** 32, 'seq');
  check(Number.isFinite(f.captureUs), 'captureUs');
  validHand(f);
  if (f.second !== null) validHand(f.second);
  check(f.size === 23 + f.quats.length + (f.second === null ? 0 : 9 + f.second.quats.length), 'size');
}

function validState({ patient, stream: s, blobs: named }) {
  check(typeof patient === 'string', 'patient');
  if (s !== null) check(wire.checkStream(s) === s, 'stream');
  for (const [name, sha] of named) check(wire.BLOBS.includes(name) && /^[0-9a-f]{64}$/.test(sha), `blob ${name}`);
}

const validTimed = (items, from, size) => {
  let end = from;
  for (const m of items) {
    check(Number.isFinite(m.captureUs) && m.data instanceof ArrayBuffer, 'item');
    end += 12 + m.data.byteLength;
  }
  check(end === size, 'items do not fill the blob');
};

// The page's handling of one message: whatever comes, the state stays one the page can use.
function receiveOnce(buffer) {
  const state = createState('token', null);
  const named = [];
  receive(state, buffer, { pose: () => {}, blob: (name, sha) => named.push([name, sha]) });
  const { stream: s } = state.link;
  validState({ patient: state.stats.patient, stream: s, blobs: named });
  return state;
}

// A hand of 3 driven bones posed between two decoded frames (the live stream's or a
// recording's, of any rotation count): every bone keeps a unit rotation.
// alpha as playback.js makes it: clamped to [0, 1], never NaN (fc.double draws NaN unless told not to).
const posedTwice = fc.tuple(poseFrame, poseFrame, fc.double({ min: 0, max: 1, noNaN: true }));
function poseHand([a, b, alpha]) {
  const hand = createState('token', null).hand;
  const bones = [0, 1, 2].map(() => new THREE.Object3D());
  Object.assign(hand, { mesh: {}, centred: true, rotations: 3, root: bones[0],
    driven: bones.map((bone, k) => ({ rotation: k, bone })) });
  let frames;
  try {
    frames = [wire.decodePose(asBuffer(a)), wire.decodePose(asBuffer(b))];
  } catch (e) {
    if (e instanceof wire.WireError) return bones; // not frames: nothing to pose
    throw e;
  }
  applyPose(hand, ...frames, alpha);
  return bones;
}

// name -> [input, decode(input) -> value, the error type it may throw (null: none), valid(value, input)].
const asBuffer = (u8) => u8.slice().buffer;
const TARGETS = {
  messageType: [input(control), (b) => wire.messageType(asBuffer(b)), wire.WireError,
    (t) => check(Number.isInteger(t) && t >= 0 && t < 256, 'type')],
  pose: [input(poseFrame), (b) => wire.decodePose(asBuffer(b)), wire.WireError, validPose],
  recording: [input(fc.array(poseFrame, { maxLength: 4 }).map(concat)), (b) => wire.decodeRecording(asBuffer(b)),
    wire.WireError, (frames, b) => {
      frames.forEach(validPose);
      check(frames.reduce((n, f) => n + f.size, 0) === b.length, 'frames do not fill the blob');
    }],
  control: [input(control), (b) => wire.decodeControl(asBuffer(b)), wire.WireError,
    (m) => check(typeof m === 'object' && m !== null && typeof m.kind === 'string', 'kind')],
  controlRoundTrip: [message.map((m) => ({ ...m, kind: 'any' })), (m) => [m, wire.decodeControl(wire.encodeControl(m))], null,
    ([m, back]) => check(JSON.stringify(back) === JSON.stringify(m), 'round trip')],
  state: [input(control), (b) => {
    const m = wire.decodeControl(asBuffer(b));
    return m.kind === 'state' ? wire.readState(m) : { patient: '', stream: null, blobs: [] };
  }, wire.WireError, validState],
  meshes: [input(timedItems), (b) => wire.decodeTimed(asBuffer(b), 'meshes'), wire.WireError,
    (items, b) => validTimed(items, 0, b.length)],
  keyframes: [input(fc.tuple(fc.uint8Array({ minLength: 32, maxLength: 32 }), timedItems).map(concat)),
    (b) => wire.decodeKeyframes(asBuffer(b)), wire.WireError, (k, b) => {
      check(/^[0-9a-f]{64}$/.test(k.recording), 'recording');
      validTimed(k.items, 32, b.length);
    }],
  imageHeader: [input(fc.oneof(png, jpeg, webp)), (b) => imageHeader(asBuffer(b)), ImageError,
    ({ type, width, height }) => check(['image/webp', 'image/png', 'image/jpeg'].includes(type)
      && [width, height].every((n) => Number.isInteger(n) && n >= 1 && n <= MAX_IMAGE_SIDE), 'size')],
  streamBones: [stream, (s) => [s, streamBones(BONES.map((name) => ({ name })), s)], null,
    ([s, { driven, ignored }]) => {
      check(driven.length + ignored.length === s.moving.length, 'every moving joint driven or ignored');
      for (const { rotation, bone } of driven) {
        check(rotation < s.moving.length && BONES.includes(bone.name) && bone.name === s.joint_names[s.moving[rotation]], 'bone');
      }
    }],
  receive: [fc.oneof(input(control), input(poseFrame)), (b) => receiveOnce(asBuffer(b)), null, () => {}],
  applyPose: [posedTwice, poseHand, null, (bones) => bones.forEach((bone, k) => {
    const q = bone.quaternion;
    check(Math.abs(q.length() - 1) < 1e-5 && [bone.position.x, bone.position.y, bone.position.z].every(Number.isFinite), `bone ${k}`);
  })],
};

// --- running ---------------------------------------------------------------------------------

function property(name, [arb, decode, ownError, valid], counts) {
  return fc.property(arb, (x) => {
    counts[name]++;
    const started = performance.now();
    let value;
    try {
      value = decode(x);
    } catch (e) {
      if (ownError && e instanceof ownError) return;
      throw new Error(`threw ${e && e.constructor ? e.constructor.name : typeof e}: ${e && e.message}`);
    } finally {
      const ms = performance.now() - started;
      if (ms > SLOW_MS) throw new Error(`took ${ms.toFixed(0)} ms`); // eslint-disable-line no-unsafe-finally
    }
    valid(value, x);
  });
}

const hex = (b) => `${Buffer.from(b.subarray(0, 96)).toString('hex')}${b.length > 96 ? '…' : ''} (${b.length} bytes)`;
const show = (x) => JSON.stringify(x, (k, v) => (typeof v === 'bigint' ? String(v) : v instanceof Uint8Array ? hex(v) : v)).slice(0, 600);

function fuzz({ seconds, seed }) {
  const counts = Object.fromEntries(Object.keys(TARGETS).map((n) => [n, 0]));
  const failures = [];
  const end = performance.now() + seconds * 1000;
  for (let round = 0; round === 0 || performance.now() < end; round++) {
    for (const [name, target] of Object.entries(TARGETS)) {
      if (failures.some((f) => f.name === name)) continue; // one failure (shrunk) per target is enough
      const run = fc.check(property(name, target, counts), { seed: seed + round, numRuns: BATCH });
      if (run.failed) failures.push({ name, seed: seed + round, error: String(run.errorInstance?.message ?? run.errorInstance), input: show(run.counterexample[0]) });
    }
  }
  return { counts, failures };
}

const opts = options(process.argv.slice(2));
console.error = () => {}; // the page names each message it rejects; here they are the point
const { counts, failures } = fuzz(opts);
for (const f of failures) process.stderr.write(`fuzz_wire: ${f.name} (seed ${f.seed}): ${f.error}\n  input: ${f.input}\n`);
const inputs = Object.values(counts).reduce((a, b) => a + b, 0);
if (opts.json) {
  process.stdout.write(JSON.stringify({ inputs, per_target_min: Math.min(...Object.values(counts)), failures: failures.length }) + '\n');
} else {
  for (const [name, n] of Object.entries(counts)) process.stdout.write(`${name}: ${n} inputs\n`);
  process.stdout.write(`${inputs} inputs, ${failures.length} failures\n`);
}
process.exitCode = failures.length ? 1 : 0;
