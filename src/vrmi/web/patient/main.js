// The patient's page, served at /join: the invitation in the link's fragment is redeemed for
// this device (visit.js), consent is asked before the camera starts, then the guided capture
// (capture.js) runs the visit's protocol and takes the two photos while the video records,
// then the hand's length (typed, measured with a bank card: card.js, or the average) while
// the photos are sent to the clinic (send.js), the video once the length is known (it goes
// with it); then the clinic's processing of it (jobs.js), polled. A reload with something
// still to send goes straight to the sending; one after, to the processing.
// window.vrmiPatient.stats() is what the browser tests read.
import { startLive, stopLive } from './live.js';
import { cameraProblem, countCameras, openCamera, stopCamera } from './camera.js';
import { captureFrame, drawHand, frameCanvas, jpegOf } from './capture.js';
import { cardProblemKey, measureCard } from './card.js';
import { detect, loadDetector } from './detector.js';
import { jobOf, jobStatus, POLL_MS } from './jobs.js';
import { stepPicture } from './pictures.js';
import { currentStep, startRun } from './protocol.js';
import { blobSha256, keepItem, keptItems, recordedNothing, startRecording, stopRecording } from './recording.js';
import { deleteAll, percentOf, retryable, sendAll, statusOf } from './send.js';
import { createState } from './state.js';
import { pickLanguage } from './strings.js';
import { applyStrings, say, show, text } from './ui.js';
import { errorKey, fetchVisit, forgetVisit, openVisit, parseFragment } from './visit.js';

const HAND_LENGTH_MM = { min: 80, max: 300 }; // vrmi.hand.HAND_LENGTH_RANGE_MM
const CARD_LOOK_MS = 500;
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
    recorderType: c.record ? c.record.type : null, recorderError: c.record ? c.record.error : null,
    videoBytes: c.videoBytes ?? null, liveSent: s.link.seq, doneKey: s.doneKey,
    job: s.job.last, jobKey: s.job.key, card: s.card.answer, cardHand: Boolean(s.card.hand),
    send: { phase: s.send.phase, percent: percentOf(s.send), total: s.send.total, doneBytes: s.send.doneBytes,
      current: s.send.current, items: s.send.items, resent: s.send.resent ?? 0 },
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
  state.job.before = state.visit.jobs ? state.visit.jobs.length : 0;
  const kept = await keptItems(state.visit.id).catch(() => []);
  const video = kept.find((i) => i.kind === 'video');
  if (video) state.capture.taken = video.taken || [];
  if (video && video.length) { state.length = video.length; showDone(); sendKept(); return; }
  if (kept.length) { show(state, 'length'); sendKept(); return; }
  if (state.job.before) { // everything sent before the reload: how its processing goes
    state.job.before -= 1;
    state.doneKey = 'doneEarlier';
    showDone();
    pollJobs();
    return;
  }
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
  state.capture.videoBytes = video ? video.size : null;
  state.capture.recordFailed = recordedNothing(state.capture.record, video);
  stopLive(state.link);
  stopCamera(state.camera.stream);
  state.camera.stream = null;
  state.capture.taken = Object.keys(state.capture.photos);
  if (state.length.source) showDone(); // recorded again: the length chosen the first time
  else show(state, 'length');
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
  const { taken } = state.capture;
  const all = [...photos, ...(video && video.size
    ? [{ kind: 'video', blob: video, type: video.type, name: `capture.${ext}`, taken }] : [])];
  for (const [order, item] of all.entries()) {
    const sha256 = await blobSha256(item.blob);
    await keepItem({ ...item, id: `${state.visit.id}.${item.kind}.${sha256.slice(0, 16)}`, visit: state.visit.id,
      size: item.blob.size, sha256, order, ...(state.length.source ? { length: state.length } : {}) });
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
    await sendAll(send, items, state.device, withLength, clinicHas);
    if (state.capture.recordFailed) { // the photos are sent; the video must be recorded again
      Object.assign(send, { phase: 'failed', error: 'sendNothingRecorded' });
      renderSend();
      return;
    }
    $('stop').hidden = true;
    pollJobs();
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
  $('send').hidden = !key || !$('job').hidden; // once the clinic has it, its processing is shown
  say(state, $('send-text'), key || null, { percent: percentOf(send) });
  $('send-bar').value = send.phase === 'done' ? 100 : percentOf(send);
  $('send-bar').hidden = send.phase === 'failed';
  $('send-retry').hidden = send.phase !== 'failed' || send.error !== 'sendOffline';
  $('send-again').hidden = send.phase !== 'failed' || send.error !== 'sendNothingRecorded';
  $('send').dataset.phase = send.phase;
}

async function stopAndDelete() {
  state.capture.running = false;
  state.card.running = false;
  clearTimeout(state.job.timer);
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
  for (const resolve of state.lengthWaiters.splice(0)) resolve();
  keepLength().catch(() => {});
  showDone();
}

/** The choice kept with the video at once, so that a reload before its turn sends it too. */
async function keepLength() {
  for (const item of await keptItems(state.visit.id)) {
    if (item.kind === 'video' && !item.length) await keepItem({ ...item, length: state.length });
  }
}

/** sendAll's received: the clinic lists the item's SHA-256 among what it holds whole. */
async function clinicHas(item) {
  const visit = await fetchVisit(state.device, fetch.bind(window));
  return Array.isArray(visit.received) && visit.received.includes(item.sha256);
}

/** sendAll's prepare: the video waits for the hand's length, which then goes with it (kept
 * with it too, for a reload). */
async function withLength(item) {
  if (item.kind !== 'video' || item.length) return item;
  if (!state.length.source) await new Promise((resolve) => { state.lengthWaiters.push(resolve); });
  const ready = { ...item, length: state.length };
  await keepItem(ready).catch(() => {});
  return ready;
}

// What the done screen says was taken (the photos the visit's protocol took) and of the length.
const TAKEN_KEYS = { 'palm,back': 'doneBoth', palm: 'donePalm', back: 'doneBack', '': 'doneVideo' };
const LENGTH_KEYS = { 'user-hand-length': 'doneLengthTyped', card: 'doneLengthCard',
  'model-average': 'doneLengthAverage', 'no-card': 'doneLengthNoCard' };

function showDone() {
  // Stop and delete stays while the clinic has not everything yet.
  $('stop').hidden = state.send.phase === 'done';
  if (state.doneKey !== 'doneEarlier') {
    state.doneKey = TAKEN_KEYS[['palm', 'back'].filter((k) => state.capture.taken.includes(k)).join(',')];
  }
  say(state, $('done-text'), state.doneKey);
  say(state, $('done-length'), LENGTH_KEYS[state.length.source] ?? null, { mm: state.length.mm });
  const urls = Object.values(state.capture.photos).map((blob) => URL.createObjectURL(blob));
  state.capture.photoUrls = urls;
  $('photos').replaceChildren(...urls.map((url) => Object.assign(document.createElement('img'), { src: url, alt: '' })));
  show(state, 'done');
}

/** The clinic's processing of this recording, asked every POLL_MS until it ends. */
function pollJobs() {
  clearTimeout(state.job.timer);
  const tick = async () => {
    try {
      const visit = await fetchVisit(state.device, fetch.bind(window));
      state.job.count = visit.jobs.length;
      state.job.last = jobOf(visit.jobs, state.job.before);
    } catch { /* offline a moment: asked again at the next tick */ }
    const status = renderJob();
    if (!status.final && state.screen === 'done') state.job.timer = setTimeout(tick, POLL_MS);
  };
  tick();
}

function renderJob() {
  const job = state.job.last;
  const status = jobStatus(job);
  state.job.key = status.key;
  let reason = '';
  if (status.reasonKey) {
    try { reason = text(state, status.reasonKey); } catch { reason = job.error || job.reason; }
  }
  $('send').hidden = true; // the job's words take over from the sending's
  $('job').hidden = false;
  $('job').dataset.state = job ? job.state : 'queued';
  say(state, $('job-text'), status.key, { ...status.vars, reason });
  $('job-bar').hidden = !job || job.state !== 'processing';
  $('job-bar').value = status.vars.percent ?? 0;
  $('job-again').hidden = !status.again;
  // Not "you are done" above a request to record again.
  say(state, $('done-title'), status.again ? 'doneTitleAgain' : 'doneTitle');
  return status;
}

/** After a failed processing: the capture again (consent was given), the same hand length. */
function recordAgain() {
  clearTimeout(state.job.timer);
  state.job.before = state.job.count; // the next job is the new recording's
  state.job.last = null;
  state.job.key = null;
  $('job').hidden = true;
  Object.assign(state.capture, { run: startRun(state.visit.protocol), last: null, advice: null, notice: null,
    photos: {}, taken: [], finished: false, record: null, recordFailed: false, videoBytes: null });
  Object.assign(state.send, { phase: 'idle', total: 0, doneBytes: 0, current: 0, items: [], error: null });
  state.doneKey = null;
  startCamera();
}

/** The card calibration's screen: the camera, the hand drawn once found, the photo taken at
 * the patient's tap (by the loop, so that one detection runs at a time). */
async function startCard() {
  const card = state.card;
  Object.assign(card, { answer: null, hand: null, want: false });
  say(state, $('card-problem'), null);
  say(state, $('card-advice'), null);
  $('card-after').hidden = true;
  $('card-take').hidden = false;
  $('card-take').disabled = true;
  show(state, 'card');
  try {
    state.camera.stream = await openCamera(state.camera.facing);
  } catch (e) {
    say(state, $('card-problem'), `camera${cameraProblem(e)}`);
    $('card-take').hidden = true;
    $('card-after').hidden = false;
    return;
  }
  const video = $('card-video');
  video.srcObject = state.camera.stream;
  $('card-stage').classList.toggle('mirrored', state.camera.facing === 'user');
  await video.play().catch(() => {});
  await loadDetector(state.detector);
  card.running = true;
  while (card.running) {
    if (video.readyState >= 2 && video.videoWidth) {
      if (card.want) {
        card.want = false;
        await takeCard(video);
        continue;
      }
      card.hand = await detect(state.detector, video);
      if (!card.running) break;
      drawHand($('card-overlay'), video, card.hand, Boolean(card.hand));
      $('card-stage').style.aspectRatio = `${video.videoWidth} / ${video.videoHeight}`;
      say(state, $('card-advice'), card.hand ? 'cardReady' : 'guideNoHand');
      $('card-take').disabled = false;
    }
    // The hand lies still here: a look twice a second is enough, and leaves the page responsive.
    await new Promise((resolve) => { setTimeout(resolve, CARD_LOOK_MS); });
  }
}

function stopCard() {
  state.card.running = false;
  stopCamera(state.camera.stream);
  state.camera.stream = null;
}

/** The photo and its landmarks from one frame, measured by the server. */
async function takeCard(video) {
  const canvas = frameCanvas(video);
  const hand = await detect(state.detector, canvas);
  if (!hand) { say(state, $('card-problem'), 'cardNoHand'); return; }
  stopCard();
  $('card-take').disabled = true;
  $('card-overlay').getContext('2d').drawImage(canvas, 0, 0); // the photo stays in view, the camera off
  say(state, $('card-problem'), null);
  say(state, $('card-advice'), 'cardMeasuring');
  let answer;
  try {
    answer = await measureCard(await jpegOf(canvas), hand.landmarks, state.device, fetch.bind(window));
  } catch (e) {
    answer = { found: false, status: e.status ?? 0 };
  }
  state.card.answer = answer;
  if (answer.found) { setLength(answer.hand_length_mm, 'card'); return; }
  say(state, $('card-advice'), null);
  say(state, $('card-problem'), cardProblemKey(answer));
  $('card-take').hidden = true; // "take the photo again" below, beside the average
  $('card-after').hidden = false;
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
  $('length-card').addEventListener('click', () => startCard());
  $('card-take').addEventListener('click', () => { state.card.want = true; });
  $('card-again').addEventListener('click', () => startCard());
  $('card-average').addEventListener('click', () => { stopCard(); setLength(null, 'no-card'); });
  $('card-type').addEventListener('click', () => { stopCard(); show(state, 'length'); });
  $('job-again').addEventListener('click', recordAgain);
  $('send-retry').addEventListener('click', () => sendKept());
  $('send-again').addEventListener('click', recordAgain);
}

wire();
// A link opened in the same tab changes only the fragment: the page starts again from it.
window.addEventListener('hashchange', () => { if (!state.camera.stream) boot(); });
boot();
