// The guided capture's video (MediaRecorder over the camera's stream) and what the page took
// (the video, the two photos), kept on this device in IndexedDB until the clinic has them, so
// a reload or a lost connection sends the rest rather than losing it. Nothing is kept once
// the clinic has it or the patient stops and deletes.

// The first the browser can record: WebM VP9 or VP8 (Chrome, Firefox, Edge), else MP4
// (Safari). The clinic's server reads WebM VP8/VP9 with OpenCV (its FFmpeg); MP4 H.264 too.
export const RECORDER_TYPES = ['video/webm;codecs=vp9', 'video/webm;codecs=vp8', 'video/webm', 'video/mp4'];
const PART_MS = 1000; // the recorder hands over a part each second, so no one buffer grows
const FIRST_PART_MS = 15_000;
// The skin's detail is what the texture is made of: 4 Mbit/s keeps 720p sharp (a browser's
// default is lower), and a two-minute capture stays near 60 MB.
const BITS_PER_S = 4_000_000;
const DB = 'vrmi-patient';
const STORE = 'uploads';

/** The first of RECORDER_TYPES that isSupported (MediaRecorder.isTypeSupported) says yes to,
 * or null (no MediaRecorder: the capture goes on, nothing is recorded). */
export function pickRecorderType(isSupported) {
  return RECORDER_TYPES.find((t) => isSupported(t)) ?? null;
}

/** Start recording stream -> {recorder, parts, type, error (the recorder's, once it failed)},
 * or null when the browser cannot. */
export function startRecording(stream) {
  const type = window.MediaRecorder ? pickRecorderType((t) => MediaRecorder.isTypeSupported(t)) : null;
  if (!type) return null;
  const recorder = new MediaRecorder(stream, { mimeType: type, videoBitsPerSecond: BITS_PER_S });
  const parts = [];
  const rec = { recorder, parts, type, error: null };
  recorder.addEventListener('dataavailable', (e) => { if (e.data && e.data.size) parts.push(e.data); });
  recorder.addEventListener('error', (e) => { rec.error = (e.error && e.error.name) || 'error'; });
  recorder.start(PART_MS);
  return rec;
}

/** Whether a recorder ran (rec: startRecording's, null when the browser has none) and gave
 * no video (video: stopRecording's): the capture must be recorded again, not sent as done. */
export function recordedNothing(rec, video) {
  return Boolean(rec) && !(video && video.size);
}

/** Until the recorder has handed over its first part, or waitMs passed. */
function firstPart(rec, waitMs) {
  const end = performance.now() + waitMs;
  return new Promise((resolve) => {
    const look = () => {
      if (rec.parts.length || rec.recorder.state === 'inactive' || performance.now() > end) resolve();
      else setTimeout(look, 200);
    };
    look();
  });
}

/** Stop the recording (null: none) -> its video as one Blob (null when none). Chromium's
 * recorder has handed over nothing in the first seconds (seen here: 0 bytes when stopped 6 s
 * in): a capture done that quickly records on until its first part, up to FIRST_PART_MS. */
export async function stopRecording(rec) {
  if (!rec) return null;
  await firstPart(rec, FIRST_PART_MS);
  if (rec.recorder.state === 'inactive') return new Blob(rec.parts, { type: rec.type });
  return new Promise((resolve) => {
    rec.recorder.addEventListener('stop', () => resolve(new Blob(rec.parts, { type: rec.type })), { once: true });
    rec.recorder.stop();
  });
}

/** The SHA-256 (hex) of a blob. */
export async function blobSha256(blob) {
  const digest = await crypto.subtle.digest('SHA-256', await blob.arrayBuffer());
  return [...new Uint8Array(digest)].map((b) => b.toString(16).padStart(2, '0')).join('');
}

function openDb() {
  return new Promise((resolve, reject) => {
    const r = indexedDB.open(DB, 1);
    r.onupgradeneeded = () => r.result.createObjectStore(STORE, { keyPath: 'id' });
    r.onsuccess = () => resolve(r.result);
    r.onerror = () => reject(r.error);
  });
}

async function inStore(mode, act) {
  const db = await openDb();
  return new Promise((resolve, reject) => {
    const tx = db.transaction(STORE, mode);
    const request = act(tx.objectStore(STORE));
    tx.oncomplete = () => { db.close(); resolve(request.result); };
    tx.onerror = () => { db.close(); reject(tx.error); };
  });
}

/** What to send, kept: {id, visit, kind ('video', 'palm_photo', 'back_photo'), type, blob, size, order}. */
export const keepItem = (item) => inStore('readwrite', (s) => s.put(item));
export const dropItem = (id) => inStore('readwrite', (s) => s.delete(id));
/** The visit's items still to send, in the order they were kept. */
export async function keptItems(visitId) {
  const all = await inStore('readonly', (s) => s.getAll());
  return all.filter((i) => i.visit === visitId).sort((a, b) => a.order - b.order);
}
