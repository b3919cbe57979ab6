// The patient's page, served at /join: the invitation in the link's fragment is redeemed for
// this device (visit.js), consent is asked before the camera starts, then the guided capture
// (capture.js) runs the visit's protocol and takes the two photos, then the hand's length.
// window.vrmiPatient.stats() is what the browser tests read.
import { cameraProblem, countCameras, openCamera, stopCamera } from './camera.js';
import { captureFrame } from './capture.js';
import { loadDetector } from './detector.js';
import { stepPicture } from './pictures.js';
import { currentStep, startRun } from './protocol.js';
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
  $('stop').hidden = false;
  const video = $('video');
  video.srcObject = state.camera.stream;
  $('stage').classList.toggle('mirrored', state.camera.facing === 'user');
  await video.play().catch(() => {});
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

function finishCapture() {
  state.capture.running = false;
  state.capture.finished = true;
  stopCamera(state.camera.stream);
  state.camera.stream = null;
  show(state, 'length');
}

function stopAndDelete() {
  state.capture.running = false;
  stopCamera(state.camera.stream);
  state.camera.stream = null;
  state.capture.photos = {};
  for (const url of state.capture.photoUrls) URL.revokeObjectURL(url);
  if (state.visit) forgetVisit(localStorage, state.visit.id);
  $('stop').hidden = true;
  show(state, 'deleted');
}

function setLength(mm, source) {
  state.length = { mm, source };
  $('stop').hidden = true;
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
}

wire();
// A link opened in the same tab changes only the fragment: the page starts again from it.
window.addEventListener('hashchange', () => { if (!state.camera.stream) boot(); });
boot();
