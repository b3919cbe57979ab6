// The page's controls and status line: the panel's view choices and playback buttons, the
// new-room setup, the source and surface menus as blobs arrive, the scrub bar, the status text.
import { goLive, markLoop, nextSpeed, playedFraction, playedTimes, scrubTo, setSource, setSpeed, stepFrame,
  togglePause } from './playback.js';
import { applyViews, setFraming, setMirror } from './scene.js';
import { fps, lossPercent, median } from './stats.js';
import { ofRecording } from './moment.js';

const $ = (id) => document.getElementById(id);

export function bindControls(state) {
  $('panel').open = window.innerWidth > 700; // leave small screens to the hand
  readDisplay(state.display);
  for (const id of ['wireframe', 'skeleton', 'surface', 'lighting']) {
    $(id).addEventListener('change', () => { readDisplay(state.display); applyViews(state); });
  }
  bindPlayback(state);
  bindFrames(state);
  bindKeys(state);
}

function readDisplay(display) {
  Object.assign(display, { surface: $('surface').value, wireframe: $('wireframe').checked,
    skeleton: $('skeleton').checked, lighting: $('lighting').value });
}

const showPaused = (view) => { $('pause').textContent = view.paused ? 'play' : 'pause'; };

function bindPlayback(state) {
  const { view } = state;
  $('pause').addEventListener('click', () => { togglePause(view); showPaused(view); });
  $('live').addEventListener('click', () => {
    goLive(view);
    $('speed').value = '1'; $('source').value = 'live';
    showPaused(view);
  });
  $('speed').addEventListener('change', () => setSpeed(view, Number($('speed').value)));
  $('source').addEventListener('change', () => setSource(state, $('source').value));
  $('scrub').addEventListener('input', () => {
    if (scrubTo(state, Number($('scrub').value) / 1000)) showPaused(view);
  });
  $('step-back').addEventListener('click', () => step(state, -1));
  $('step-fwd').addEventListener('click', () => step(state, 1));
  $('mark').addEventListener('click', () => {
    const loop = markLoop(view);
    $('loop').textContent = loop ? `loop ${clock(loop[0] - startUs(state))}–${clock(loop[1] - startUs(state))}`
      : view.mark !== null ? `from ${clock(view.mark - startUs(state))}…` : '';
    $('mark').textContent = loop ? 'clear loop' : view.mark !== null ? 'mark loop end' : 'mark loop';
  });
}

function step(state, by) {
  if (stepFrame(state, by)) showPaused(state.view);
}

const startUs = (state) => state.view.playUs - (playedTimes(state)?.[0] ?? 0);

// Mirror, framing and screenshots.
function bindFrames(state) {
  $('mirror').addEventListener('change', () => setMirror(state, $('mirror').checked));
  $('framing').addEventListener('change', () => setFraming(state, $('framing').value));
  $('screenshot').addEventListener('click', () => screenshot(state));
}

/** The view as drawn now, as a PNG download (the canvas keeps no drawing buffer: drawn again). */
export function screenshot(state) {
  const { renderer, scene, camera } = state.scene;
  renderer.render(scene, camera);
  const a = document.createElement('a');
  a.href = renderer.domElement.toDataURL('image/png');
  const at = playedTimes(state);
  a.download = `vrmi-${state.clinic.visit || 'hand'}-${at ? clock(at[0]).replace(':', 'm') : 'live'}.png`;
  a.click();
}

const KEYS = {
  ' ': (state) => { togglePause(state.view); showPaused(state.view); },
  ArrowLeft: (state) => step(state, -1),
  ArrowRight: (state) => step(state, 1),
  Home: (state) => ends(state, 0),
  End: (state) => ends(state, 1),
  '[': (state) => speedBy(state, -1),
  ']': (state) => speedBy(state, 1),
};

function ends(state, fraction) {
  if (scrubTo(state, fraction)) showPaused(state.view);
}

function speedBy(state, by) {
  const speed = nextSpeed(state.view, by);
  setSpeed(state.view, speed);
  $('speed').value = String(speed);
}

// Keys work anywhere but in a field being typed in; space is kept from also pressing the
// button that has the focus.
function bindKeys(state) {
  const typing = (e) => e.target.closest?.('input:not([type=checkbox]):not([type=range]), textarea, select');
  document.addEventListener('keydown', (e) => {
    if (!KEYS[e.key] || typing(e) || e.ctrlKey || e.metaKey || e.altKey) return;
    e.preventDefault();
    KEYS[e.key](state);
  });
  document.addEventListener('keyup', (e) => { if (e.key === ' ' && !typing(e)) e.preventDefault(); });
}

/** µs as mm:ss.s. */
export function clock(us) {
  const tenths = Math.round(Math.max(0, us) / 1e5);
  const m = Math.floor(tenths / 600);
  return `${String(m).padStart(2, '0')}:${((tenths - 600 * m) / 10).toFixed(1).padStart(4, '0')}`;
}

/** The doctor key's page: a button that makes a room (create() -> the API's answer or null). */
export function offerNewRoom(create) {
  $('setup').hidden = false;
  $('panel').open = true;
  $('new-room').addEventListener('click', create);
}

export function showInvite(room) {
  $('invite').hidden = false;
  $('invite-link').value = room.invite;
  $('invite-code').textContent = room.code;
  $('code-ttl').textContent = Math.round(room.code_expires_in_s / 60);
  $('new-room').disabled = true;
}

export function showRecording(state) {
  showMomentOption(state);
  const opt = $('source').querySelector('option[value=recording]');
  opt.disabled = false;
  opt.textContent = `recording (${state.frames.recording.length} frames)`;
  // The patient is gone (an upload): the page opens on what they sent, not on a frozen stream.
  if (state.stats.patient !== 'live' && state.view.source === 'live') {
    $('source').value = 'recording';
    $('source').dispatchEvent(new Event('change'));
  }
}

export function showMeshes(state) {
  const opt = $('source').querySelector('option[value=reconstruction]');
  opt.disabled = false;
  opt.textContent = `reconstruction (${state.scan.list.length} meshes)`;
  if (!state.link.stream) { // a reconstruction session alone: nothing else to show
    $('source').value = 'reconstruction';
    $('source').dispatchEvent(new Event('change'));
  }
}

export function showMomentOption(state) {
  const n = state.moment.keyframes.length;
  const opt = $('surface').querySelector('option[value=moment]');
  const ours = ofRecording(state);
  opt.disabled = !ours || n === 0;
  opt.textContent = !n || state.frames.recordingSha === null ? 'skin at this moment'
    : ours ? `skin at this moment (${n} key frames)`
    : 'skin at this moment (key frames of another recording)';
}

// The scrub bar follows the playback time, but not while the doctor drags it; the time
// beside it says where (elapsed / total).
export function updateScrub(state) {
  const times = playedTimes(state);
  const text = times ? `${clock(times[0])} / ${clock(times[1])}` : '–';
  if ($('time').textContent !== text) $('time').textContent = text;
  const fraction = playedFraction(state);
  const scrub = $('scrub');
  const value = state.view.following ? '1000'
    : fraction !== null && document.activeElement !== scrub ? String(Math.round(1000 * fraction)) : scrub.value;
  if (scrub.value !== value) scrub.value = value; // the DOM written only when it changes
}

export function updateStatus(state) {
  const [text, cls] = statusText(state);
  $('status').textContent = text;
  $('status').className = cls;
}

export const statusShown = () => $('status').textContent;

function statusText(state) {
  const { stats, view } = state;
  if (stats.server !== 'connected') return [serverText(stats.server), 'error'];
  const lat = median(stats.latencies);
  const parts = [...patientText(state), `${fps(stats)} fps`, `latency ${lat === null ? '–' : lat.toFixed(0)} ms`,
    `loss ${lossPercent(stats).toFixed(1)} %`];
  if (stats.rttUs !== null) parts.push(`rtt ${(stats.rttUs / 1000).toFixed(1)} ms`);
  // A recording or a reconstruction shown while no live frame came is not waiting for one.
  if (stats.lastBytes) parts.push(`${stats.lastBytes} B/frame`);
  else if (view.source === 'live') parts.push('no frames yet');
  const mode = view.source !== 'live' ? view.source : view.following ? 'live' : 'review';
  parts.push(`${mode}${view.paused ? ' (paused)' : ''}${view.speed !== 1 ? ` ${view.speed}x` : ''}`);
  if (stats.error) parts.push(`error: ${stats.error}`);
  return [parts.join(' · '), stats.patient === 'live' ? '' : 'offline'];
}

function serverText(server) {
  if (server === 'connecting') return 'connecting to the server…';
  if (server === 'closed') return 'This visit is closed';
  return `server: ${server}${server === 'disconnected' ? ' — reconnecting' : ''}`;
}

function patientText(state) {
  const { patient } = state.stats;
  const live = state.frames.live;
  const newest = live[live.length - 1];
  // Frozen only if the doctor watches the live stream: a recording or a scan plays on without the patient.
  const parts = [patient === 'live' ? 'patient live'
    : patient === 'offline' ? (state.view.source === 'live' ? 'PATIENT DISCONNECTED — hand frozen at the last pose received' : 'patient offline')
    : `patient: ${patient}`];
  if (newest && !newest.tracked && patient === 'live') parts.push('hand not in view');
  return parts;
}
