// Usage: node tests/js/wire_check.mjs < messages.json
//
// Decodes messages with the browser's decoder (src/vrmi/web/wire.js), so the
// tests can hold it to the Python encoder, and reads image headers as the page does
// (src/vrmi/web/images.js), held to PIL. stdin: a JSON list of
// {"hex": "...", "as": "pose" | "recording" | "control" | "meshes" | "keyframes" | "encode-control" | "encode-landmarks" | "image"};
// stdout: a JSON list of results, each the decoded value or {"error": message}.
import { readFileSync } from 'node:fs';
import path from 'node:path';
import { fileURLToPath, pathToFileURL } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
const web = (name) => import(pathToFileURL(path.join(here, '..', '..', 'src', 'vrmi', 'web', name)));
const wire = await web('wire.js');
const images = await web('images.js');
const items = JSON.parse(readFileSync(0, 'utf8'));
const out = items.map(({ hex, as }) => {
  const bytes = Buffer.from(hex, 'hex');
  const buffer = bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.length);
  try {
    if (as === 'pose') { const f = wire.decodePose(buffer); return { ...f, quats: Array.from(f.quats) }; }
    if (as === 'recording') return wire.decodeRecording(buffer).map((f) => ({ ...f, quats: Array.from(f.quats) }));
    if (as === 'control') return wire.decodeControl(buffer);
    const timed = (list) => list.map((m) => ({ captureUs: m.captureUs, hex: Buffer.from(m.data).toString('hex') }));
    if (as === 'meshes') return timed(wire.decodeTimed(buffer, as));
    if (as === 'keyframes') { const k = wire.decodeKeyframes(buffer); return { recording: k.recording, items: timed(k.items) }; }
    if (as === 'image') return images.imageHeader(buffer);
    if (as === 'encode-control') return Buffer.from(wire.encodeControl(JSON.parse(bytes.toString()))).toString('hex');
    if (as === 'encode-landmarks') return Buffer.from(wire.encodeLandmarks(JSON.parse(bytes.toString()))).toString('hex');
    return { error: `unknown kind ${as}` };
  } catch (e) {
    return { error: e.message, wireError: e instanceof wire.WireError, imageError: e instanceof images.ImageError };
  }
});
process.stdout.write(JSON.stringify(out) + '\n');
