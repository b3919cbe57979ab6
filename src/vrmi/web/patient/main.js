// The patient's page, served at /join: the invitation in the link's fragment is redeemed for
// this device (visit.js), consent is asked before the camera starts, then the guided capture
// (capture.js) runs the visit's protocol and takes the two photos while the video records,
// then the hand's length while the video and photos are sent to the clinic (send.js); a
// reload with something still to send goes straight to the sending.
// window.vrmiPatient.stats() is what the browser tests read.
import { startLive, stopLive } from './live.js';
import { cameraProblem, countCameras, openCamera, stopCamera } from './camera.js';
import { captureFrame } from './capture.js';
import { loadDetector } from './detector.js';
import { stepPicture } from './pictures.js';
import { currentStep, startRun } from './protocol.js';
import { blobSha256, keepItem, keptItems, startRecording, stopRecording } from './recording.js';
import { deleteAll, percentOf, retryable, sendAll, statusOf } from './send.js';
import { createState } from './state.js';
import { pickLanguage } from './strings.js';
import { applyStrings, say, show, text } from './ui.js';
import { errorKey, forgetVisit, openVisit, parseFragment } from './visit.js';

const HAND_LENGTH_MM = { min: 80, max: 300 }; // vrmi.hand.HAND_LENGTH_RANGE_MM
const $ = (id) => document.getElementById(id);

const state = createState(pickLanguage(navigator.languages || [navigator.language]));
window.vrmiPatient = { stats: () => stats(state) };

function stats(s) {
  const c = s.capture;
  return {
    screen: s.screen, language: s.language, visit: s.visit ? s.visit.id : null, errorKey: s.errorKey,
    cameraProblem: s.camera.problem, facing: s.camera.facing, detections: c.detections, advice: c.advice,
    hand: Boolean(c.last && c.last.hand), step: c.run ? c.run.steps[c.run.index] ?? null : null,
    photos: Object.keys(c.photos), detectMs: c.detectMs.slice(-20), finished: c.finished, length: s.length,
    recorderType: c.record ? c.record.type : null, liveSent: s.link.seq,
    send: { phase: s.send.phase, percent: percentOf(s.send), total: s.send.total, doneBytes: s.send.doneBytes,
      current: s.send.current, items: s.send.items },
  };
}

async function boot() {
  applyStrings(state);
  const fragment = parseFragment(location.hash);
  if (!fragment.invite && !fragment.code && !fragment.visit) { show(state, 'code'); return; }
  await join(fragment);
}

async function join(fragment) {
  show(state, 'loading');
  try {
    const { device, visit } = await openVisit(fragment, localStorage, fetch.bind(window));
    state.device = device;
    state.visit = visit;
  } catch (e) {
    state.errorKey = errorKey(e.status ?? 0);
    say(state, $('error-text'), state.errorKey);
    $('retry').hidden = !['errorOffline', 'errorServer'].includes(state.errorKey);
    show(state, 'error');
    return;
  }
  // The secret leaves the address bar and the history: a reload finds the visit by its id.
  history.replaceState(null, '', `/join#visit=${encodeURIComponent(state.visit.id)}`);
  // The browser's languages first; the visit's when the browser asks for none we have.
  state.language = pickLanguage([...(navigator.languages || []), state.visit.language || 'en']);
  applyStrings(state);
  $('clinic').textContent = state.visit.clinic ?? '';
  state.capture.run = startRun(state.visit.protocol);
  const kept = await keptItems(state.visit.id).catch(() => []);
  if (kept.length) { showDone(); sendKept(); return; }
  show(state, 'consent');
}

async function startCamera() {
  show(state, 'loading');
  say(state, document.querySelector('[data-screen="loading"] p'), 'loadingModel');
  try {
    state.camera.stream = await openCamera(state.camera.facing);
  } catch (e) {
    state.camera.problem = cameraProblem(e);
    say(state, $('camera-title'), `camera${state.camera.problem}Title`);
    say(state, $('camera-text'), `camera${state.camera.problem}`);
    show(state, 'camera');
    return;
  }
  state.camera.problem = null;
  // The doctor watches live while the patient follows the steps; the recording is sent after.
  startLive(state.link, state.device).catch(() => {});
  $('stop').hidden = false;
  const video = $('video');
  video.srcObject = state.camera.stream;
  $('stage').classList.toggle('mirrored', state.camera.facing === 'user');
  await video.play().catch(() => {});
  // Recording starts with the camera (the detector still loading); a new stream (the other
  // camera) starts a new recording: one video, one camera.
  const rec = state.capture.record;
  if (!rec || rec.recorder.state === 'inactive') state.capture.record = startRecording(state.camera.stream);
  state.camera.count = await countCameras();
  $('switch').hidden = state.camera.count < 2;
  await loadDetector(state.detector);
  show(state, 'capture');
  renderStep();
  if (!state.capture.running) runCapture();
}

async function runCapture() {
  const c = state.capture;
  c.running = true;
  const video = $('video');
  while (c.running) {
    if (video.readyState < 2 || !video.videoWidth) { await frame(); continue; }
    const events = await captureFrame(state, video, $('overlay'));
    if (!c.running) break;
    c.notice = events.some((e) => e.photo) ? 'photoTaken' : c.notice && events.length === 0 ? c.notice : null;
    if (events.some((e) => e.done)) renderStep();
    say(state, $('advice'), c.notice || c.advice);
    $('advice').dataset.good = String(c.advice === 'guideGood' || c.notice === 'photoTaken');
    $('stage').style.aspectRatio = `${video.videoWidth} / ${video.videoHeight}`;
    if (events.some((e) => e.finished)) finishCapture();
    await frame();
  }
}

const frame = () => new Promise((resolve) => requestAnimationFrame(() => resolve()));

function renderStep() {
  const run = state.capture.run;
  const step = currentStep(run);
  say(state, $('step-of'), 'stepOf', { n: Math.min(run.index + 1, run.steps.length), total: run.steps.length });
  say(state, $('step-text'), step ? step.text : null);
  say(state, $('counter'), step && step.counter ? step.counter : null, { count: run.progress.count ?? 0 });
  $('picture').replaceChildren(...(step ? [stepPicture(run.steps[run.index])] : []));
  $('dots').replaceChildren(...run.steps.map((id, i) => {
    const li = document.createElement('li');
    li.className = i < run.index ? 'done' : i === run.index ? 'now' : '';
    return li;
  }));
}

async function finishCapture() {
  state.capture.running = false;
  state.capture.finished = true;
  const video = await stopRecording(state.capture.record);
  stopLive(state.link);
  stopCamera(state.camera.stream);
  state.camera.stream = null;
  show(state, 'length');
  try {
    await keepCapture(video);
  } catch {
    Object.assign(state.send, { phase: 'failed', error: 'sendNoRoom' });
    renderSend();
    return;
  }
  sendKept();
}

/** The video and photos into IndexedDB, each with what the tests compare (size, SHA-256). */
async function keepCapture(video) {
  const photos = Object.entries(state.capture.photos).map(([side, blob]) => ({ kind: `${side}_photo`, blob,
    type: 'image/jpeg', name: `${side}.jpg` }));
  const ext = video && video.type.startsWith('video/mp4') ? 'mp4' : 'webm';
  const all = [...photos, ...(video && video.size ? [{ kind: 'video', blob: video, type: video.type, name: `capture.${ext}` }] : [])];
  for (const [order, item] of all.entries()) {
    const sha256 = await blobSha256(item.blob);
    await keepItem({ ...item, id: `${state.visit.id}.${item.kind}.${sha256.slice(0, 16)}`, visit: state.visit.id,
      size: item.blob.size, sha256, order });
  }
}

async function sendKept() {
  const send = state.send;
  send.onChange = renderSend;
  send.phase = 'sending';
  renderSend();
  try {
    const items = await keptItems(state.visit.id);
    send.items = items.map(({ kind, size, sha256 }) => ({ kind, size, sha256 }));
    await sendAll(send, items, state.device);
    $('stop').hidden = true;
  } catch (e) {
    if (send.phase === 'deleted') return;
    const status = statusOf(e);
    send.phase = 'failed';
    send.error = retryable(status) ? 'sendOffline' : 'sendRefused';
  }
  renderSend();
}

function renderSend() {
  const send = state.send;
  const key = { sending: 'sendProgress', waiting: 'sendWaiting', done: 'sendDone', failed: send.error }[send.phase];
  $('send').hidden = !key;
  say(state, $('send-text'), key || null, { percent: percentOf(send) });
  $('send-bar').value = send.phase === 'done' ? 100 : percentOf(send);
  $('send-bar').hidden = send.phase === 'failed';
  $('send-retry').hidden = send.phase !== 'failed' || send.error !== 'sendOffline';
  $('send').dataset.phase = send.phase;
}

async function stopAndDelete() {
  state.capture.running = false;
  if (state.capture.record && state.capture.record.recorder.state !== 'inactive') state.capture.record.recorder.stop();
  state.capture.record = null;
  stopLive(state.link);
  stopCamera(state.camera.stream);
  state.camera.stream = null;
  state.capture.photos = {};
  for (const url of state.capture.photoUrls) URL.revokeObjectURL(url);
  $('stop').hidden = true;
  $('send').hidden = true;
  if (state.visit) {
    state.send.phase = 'deleted';
    await deleteAll(state.send, await keptItems(state.visit.id).catch(() => []), state.device);
    forgetVisit(localStorage, state.visit.id);
  }
  show(state, 'deleted');
}

function setLength(mm, source) {
  state.length = { mm, source };
  showDone();
}

function showDone() {
  // Stop and delete stays while the clinic has not everything yet.
  $('stop').hidden = state.send.phase === 'done';
  const urls = Object.values(state.capture.photos).map((blob) => URL.createObjectURL(blob));
  state.capture.photoUrls = urls;
  $('photos').replaceChildren(...urls.map((url) => Object.assign(document.createElement('img'), { src: url, alt: '' })));
  show(state, 'done');
}

function wire() {
  $('consent-yes').addEventListener('click', () => startCamera());
  $('consent-no').addEventListener('click', () => show(state, 'declined'));
  $('camera-retry').addEventListener('click', () => startCamera());
  $('retry').addEventListener('click', () => join(parseFragment(location.hash)));
  $('stop').addEventListener('click', stopAndDelete);
  $('switch').addEventListener('click', async () => {
    stopCamera(state.camera.stream);
    state.camera.facing = state.camera.facing === 'user' ? 'environment' : 'user';
    await startCamera();
  });
  $('code-form').addEventListener('submit', (e) => {
    e.preventDefault();
    join({ invite: null, code: $('code').value.trim().toUpperCase(), visit: null });
  });
  $('length-form').addEventListener('submit', (e) => {
    e.preventDefault();
    const mm = Number($('length').value);
    if (!(mm >= HAND_LENGTH_MM.min && mm <= HAND_LENGTH_MM.max)) {
      $('length-bad').textContent = text(state, 'lengthBad', HAND_LENGTH_MM);
      return;
    }
    setLength(mm, 'user-hand-length');
  });
  $('length-average').addEventListener('click', () => setLength(null, 'model-average'));
  $('send-retry').addEventListener('click', () => sendKept());
}

wire();
// A link opened in the same tab changes only the fragment: the page starts again from it.
window.addEventListener('hashchange', () => { if (!state.camera.stream) boot(); });
boot();
