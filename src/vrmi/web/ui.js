// The page's controls and status line: the panel's view choices and playback buttons, the
// new-room setup, the source and surface menus as blobs arrive, the scrub bar, the status text.
import { goLive, playedFraction, scrubTo, setSource, setSpeed, togglePause } from './playback.js';
import { applyViews } from './scene.js';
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
}

function readDisplay(display) {
  Object.assign(display, { surface: $('surface').value, wireframe: $('wireframe').checked,
    skeleton: $('skeleton').checked, lighting: $('lighting').value });
}

function bindPlayback(state) {
  const { view } = state;
  const showPaused = () => { $('pause').textContent = view.paused ? 'play' : 'pause'; };
  $('pause').addEventListener('click', () => { togglePause(view); showPaused(); });
  $('live').addEventListener('click', () => {
    goLive(view);
    $('speed').value = '1'; $('source').value = 'live';
    showPaused();
  });
  $('speed').addEventListener('change', () => setSpeed(view, Number($('speed').value)));
  $('source').addEventListener('change', () => setSource(state, $('source').value));
  $('scrub').addEventListener('input', () => {
    if (scrubTo(state, Number($('scrub').value) / 1000)) showPaused();
  });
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

// The scrub bar follows the playback time, but not while the doctor drags it.
export function updateScrub(state) {
  const fraction = playedFraction(state);
  if (!state.view.following && fraction !== null && document.activeElement !== $('scrub')) {
    $('scrub').value = String(Math.round(1000 * fraction));
  } else if (state.view.following) $('scrub').value = '1000';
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
  parts.push(stats.lastBytes ? `${stats.lastBytes} B/frame` : 'no frames yet');
  const mode = view.source !== 'live' ? view.source : view.following ? 'live' : 'review';
  parts.push(`${mode}${view.paused ? ' (paused)' : ''}${view.speed !== 1 ? ` ${view.speed}x` : ''}`);
  if (stats.error) parts.push(`error: ${stats.error}`);
  return [parts.join(' · '), stats.patient === 'live' ? '' : 'offline'];
}

function serverText(server) {
  if (server === 'connecting') return 'connecting to the server…';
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
