// Sending what was recorded to the clinic: one tus upload an item (tus-js-client, served by
// the clinic's server at /tus-js/; the endpoint is clinic/tus.py), one after the other.
// tus-js-client keeps each upload's address in localStorage under the item's id, so after a
// dropped connection it asks the server how much it has and sends the rest, and after a
// reload the page finds the items in IndexedDB (recording.js) and resumes them the same way.
import { loadScript } from './detector.js';
import { dropItem } from './recording.js';

const ENDPOINT = '/api/device/uploads/';
// After a dropped connection: again at once, then sooner or later, then every 10 s for ~10 min.
const RETRY_MS = [0, 1000, 3000, 5000, ...Array(60).fill(10_000)];
// Stopped while the server is making the upload: wait this long for its address, to delete it.
const CREATE_WAIT_MS = 10_000;

async function tusLibrary() {
  if (!window.tus) await loadScript('/tus-js/tus.min.js');
  return window.tus;
}

/** The HTTP status of a tus-js-client error (0: no answer, the network). */
export function statusOf(err) {
  return err && err.originalResponse ? err.originalResponse.getStatus() : 0;
}

/** Whether to try again: a network or a busy server, yes; what the clinic refused, no. */
export function retryable(status) {
  return status === 0 || status >= 500 || status === 409 || status === 423;
}

/** How far the sending is, 0 to 100. */
export function percentOf(send) {
  return send.total ? Math.floor((100 * (send.doneBytes + send.current)) / send.total) : 0;
}

function uploadOf(tus, item, device, send, handlers = {}) {
  return new tus.Upload(item.blob, {
    endpoint: ENDPOINT,
    headers: { Authorization: `Bearer ${device}` },
    // The video's hand length goes with it to its processing job (tus.py); none: the average.
    metadata: { kind: item.kind, filetype: item.type, filename: item.name,
      ...(item.length && item.length.mm ? { hand_length_mm: String(item.length.mm) } : {}) },
    fingerprint: async () => `vrmi-${item.id}`,
    removeFingerprintOnSuccess: true,
    retryDelays: RETRY_MS,
    onShouldRetry: (err) => {
      const again = retryable(statusOf(err));
      if (again) { send.phase = 'waiting'; send.onChange(); }
      return again;
    },
    onProgress: (bytes) => { send.phase = 'sending'; send.current = bytes; send.onChange(); },
    ...handlers,
  });
}

// An item whose upload tus called done but the clinic does not list as received is sent
// once more (a new upload); still not listed, the sending fails and the item stays kept.
const SEND_TRIES = 2;

/** tus-js-client's error-like refusal of an item the clinic did not list after its upload. */
class NotReceived extends Error {}

function uploadOne(tus, item, device, send) {
  return new Promise((resolve, reject) => {
    let known;
    send.urlKnown = new Promise((r) => { known = r; });
    const upload = uploadOf(tus, item, device, send,
      { onSuccess: resolve, onError: reject, onUploadUrlAvailable: () => known() });
    send.live = upload;
    upload.findPreviousUploads().then((previous) => {
      if (previous.length) upload.resumeFromPreviousUpload(previous[0]);
      upload.start();
    }, reject);
  });
}

/** Send items (recording.js's, in order) with the device's credential. send: state.send,
 * whose onChange() is called as it goes; prepare(item): the item as it is to go, awaited
 * before it begins (the video waits for the hand's length); received(item): whether the clinic
 * lists the item's SHA-256 as held whole, asked after each upload, so that "received" is the
 * clinic's word, not the upload library's. Resolves once the clinic has them all; rejects
 * with tus-js-client's error when the clinic refused one or the retries ran out, or with
 * NotReceived. */
export async function sendAll(send, items, device, prepare, received) {
  const tus = await tusLibrary();
  send.total = items.reduce((n, i) => n + i.size, 0);
  send.doneBytes = 0;
  send.current = 0;
  send.resent = 0;
  for (const kept of items) {
    if (send.phase === 'deleted') return; // stopped between two items: begin no other
    const item = await prepare(kept);
    if (send.phase === 'deleted') return;
    for (let tried = 1; ; tried += 1) {
      await uploadOne(tus, item, device, send);
      if (send.phase === 'deleted' || await received(item)) break;
      if (tried >= SEND_TRIES) throw new NotReceived(`the clinic does not list the ${item.kind}`);
      send.resent += 1;
    }
    if (send.phase === 'deleted') return;
    send.live = null;
    send.doneBytes += item.size;
    send.current = 0;
    await dropItem(item.id);
  }
  send.phase = 'done';
  send.onChange();
}

/** Stop sending, and delete on the server every upload of items begun (tus termination):
 * the one under way and those a reload left. What cannot be deleted now (offline) is dropped
 * here all the same; its unfinished upload stays on the server until the clinic clears it. */
export async function deleteAll(send, items, device) {
  const tus = await tusLibrary().catch(() => null);
  // An upload still being made has no address yet: aborting now would leave it on the server.
  if (send.live && !send.live.url) {
    await Promise.race([send.urlKnown, new Promise((r) => { setTimeout(r, CREATE_WAIT_MS); })]);
  }
  if (send.live) await send.live.abort(true).catch(() => {});
  send.live = null;
  for (const item of items) {
    if (tus) {
      const upload = uploadOf(tus, item, device, send);
      for (const previous of await upload.findPreviousUploads().catch(() => [])) {
        upload.resumeFromPreviousUpload(previous);
        await upload.abort(true).catch(() => {});
      }
    }
    await dropItem(item.id);
  }
  send.phase = 'deleted';
}
