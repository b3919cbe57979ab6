// The patient's own video, beside the model or behind it, when the recording played was made
// from one: in the clinic, the visit's recording whose SHA-256 is the played one's names its
// video as parent (a processed upload). It follows the player's time: a recording's frame
// times are seconds from the video's first frame (frame i at i / fps), so the video's time is
// the playback time. Hidden without a video (a live stream, an old upload, the relay alone).
import { playedRecording } from './api.js';
import { fitToWindow } from './scene.js';

const $ = (id) => document.getElementById(id);

// Playing, a drift under HARD_S is taken up by the video's rate (at most RATE_TRIM of it)
// instead of a seek, which would stall it; paused, the video seeks to the frame shown.
const HARD_S = 0.25;
const RATE_TRIM = 0.1;
const BESIDE = 0.4; // of the window's width (or of its height, upright), given to the video

const MESSAGES = {
  2: 'the patient\'s video could not be fetched (the connection or the session ended); reload the page to try again',
  3: 'this browser could not decode the patient\'s video (damaged, or a codec it lacks); the model plays on without it',
  4: 'this browser cannot play the patient\'s video (damaged, or a format it lacks: Chrome, Edge and Firefox play the WebM, VP9 or VP8, the page records, Safari its MP4); the model plays on without it',
};

/** Binds the video's toggle; state.video: {id, mode, shown, error, seeks}. */
export function bindVideo(state) {
  state.video = { id: null, mode: 'off', shown: false, error: null, seeks: 0, playing: false, seekFrom: 0, seekLeadS: 0 };
  $('video-mode').addEventListener('change', () => { state.video.mode = $('video-mode').value; });
  $('video').addEventListener('error', () => {
    const { error } = $('video');
    if (!error || error.code === 1 || state.video.id === null) return; // 1: aborted, as by a new source
    state.video.error = MESSAGES[error.code] || `the patient's video cannot be shown (${error.message || error.code})`;
    $('video-error').textContent = state.video.error;
    $('video-error').hidden = false;
  });
  // How long a seek takes here: one while playing aims that far ahead, or it would land behind
  // the player and seek again, for ever, where decoding is slow.
  $('video').addEventListener('seeking', () => { state.video.seekFrom = performance.now(); });
  $('video').addEventListener('seeked', () => {
    state.video.seekLeadS = Math.min(1, (performance.now() - state.video.seekFrom) / 1000);
  });
}

/** The video the recording played was made from, in the visit's recordings: its id, or null. */
export function videoOf(recordings, recordingSha) {
  const played = playedRecording(recordings, recordingSha);
  const video = played?.parent_id && recordings.find((r) => r.id === played.parent_id);
  return video && video.kind === 'video' ? video.id : null;
}

/** Offers the toggle when the played recording has a video (opened beside the model on a wide
 * screen), hides it when not; a newer recording brings its own video or none. */
export function offerVideo(state) {
  const id = videoOf(state.clinic.recordings || [], state.frames.recordingSha);
  const v = state.video;
  if (id === v.id) return;
  Object.assign(v, { id, error: null });
  $('video-error').hidden = true;
  $('video-toggle').hidden = id === null;
  const el = $('video');
  if (id === null) {
    v.mode = 'off';
    el.removeAttribute('src');
    el.load();
    return;
  }
  el.src = `/api/recordings/${encodeURIComponent(id)}?view=1`;
  v.mode = window.innerWidth >= 900 ? 'beside' : 'off';
  $('video-mode').value = v.mode;
}

/** Each frame: the video shown as chosen, and kept on the player's time, rate, pause. */
export function updateVideo(state) {
  const v = state.video;
  const shown = v.id !== null && v.mode !== 'off' && !v.error && state.view.source === 'recording';
  // Also when the window was resized: the view was fitted to all of it (scene.js) meanwhile.
  if (shown !== v.shown || (shown && v.mode !== document.body.dataset.video) || (shown && !besideFits(state))) {
    v.shown = shown;
    layout(state);
  }
  if (shown) follow(state, $('video'));
  else if (!$('video').paused) $('video').pause();
}

// Beside: the 3D view keeps the left of the window (the top, upright) and the video the rest;
// behind: the video fills the window under a see-through model. Not while in the headset.
function layout(state) {
  const { renderer, camera } = state.scene;
  const mode = state.video.shown ? state.video.mode : 'off';
  document.body.dataset.video = mode;
  $('video-box').hidden = mode === 'off';
  if (renderer.xr.isPresenting) return;
  if (mode !== 'beside') {
    Object.assign($('video-box').style, { left: '', top: '', width: '', height: '' });
    fitToWindow(state.scene);
    return;
  }
  const [w, h, box] = besideSizes();
  Object.assign($('video-box').style, box);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  renderer.setSize(w, h);
}

// Beside: the 3D view's size, and the video box's place.
function besideSizes() {
  const W = window.innerWidth, H = window.innerHeight;
  if (W < H) {
    const h = Math.round(H * (1 - BESIDE));
    return [W, h, { left: '0px', top: `${h}px`, width: `${W}px`, height: `${H - h}px` }];
  }
  const w = Math.round(W * (1 - BESIDE));
  return [w, H, { left: `${w}px`, top: '0px', width: `${W - w}px`, height: `${H}px` }];
}

function besideFits(state) {
  if (state.video.mode !== 'beside' || state.scene.renderer.xr.isPresenting) return true;
  const [w, h] = besideSizes();
  const { style } = state.scene.renderer.domElement;
  return style.width === `${w}px` && style.height === `${h}px`;
}

function frameS(state) {
  const list = state.frames.recording;
  return list.length > 1 ? (list[list.length - 1].captureUs - list[0].captureUs) / 1e6 / (list.length - 1) : 1 / 30;
}

function follow(state, el) {
  const { view } = state;
  if (el.readyState < 1) return; // its length and first frame not known yet
  const frame = frameS(state);
  // Paused, a quarter frame on: the frame at this time whatever the container rounds its times to.
  const end = Number.isFinite(el.duration) ? el.duration : Infinity;
  const t = Math.min(end, Math.max(0, view.playUs / 1e6 + (view.paused ? frame / 4 : 0)));
  const drift = el.currentTime - t;
  if (view.paused) {
    if (!el.paused) el.pause();
    setRate(el, view.speed);
    if (!el.seeking && Math.abs(drift) > frame / 2) seek(state, el, t);
    return;
  }
  if (!el.seeking && Math.abs(drift) > HARD_S * Math.max(1, view.speed)) {
    seek(state, el, Math.min(end, t + state.video.seekLeadS * view.speed));
    return;
  }
  setRate(el, view.speed * (1 - Math.min(RATE_TRIM, Math.max(-RATE_TRIM, drift))));
  if (el.paused && !state.video.playing && t < end) {
    state.video.playing = true;
    el.play().catch(() => {}).finally(() => { state.video.playing = false; }); // an error comes as 'error'
  }
}

function seek(state, el, t) {
  el.currentTime = t;
  state.video.seeks++;
}

function setRate(el, rate) {
  const r = Math.min(16, Math.max(0.0625, rate)); // what browsers take
  if (Math.abs(el.playbackRate - r) > 0.01 * r) el.playbackRate = r;
}

/** For window.vrmi.stats(). */
export function videoSnapshot(state) {
  const v = state.video;
  const el = $('video');
  return { videoId: v?.id ?? null, videoMode: v?.mode ?? null, videoShown: v?.shown ?? false, videoError: v?.error ?? null,
    videoTime: el.currentTime, videoPaused: el.paused, videoRate: el.playbackRate, videoReady: el.readyState,
    videoSeeks: v?.seeks ?? 0, videoToggle: !$('video-toggle').hidden, videoBox: $('video-box').hidden ? null : boxRect() };
}

function boxRect() {
  const r = $('video').getBoundingClientRect();
  return [r.left, r.top, r.width, r.height];
}
