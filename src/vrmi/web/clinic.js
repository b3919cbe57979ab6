// The clinic's side of the doctor's page (vrmi serve): sign in, the clinician's patients and
// their visits (live state, recordings, re-invite, close), a new visit's invitation (link, code,
// QR code), and opening a visit to watch it. The session lives in
// an HttpOnly cookie the page never sees; state-changing calls carry the CSRF value the sign-in
// answered. No token ever goes into the address bar.

import { startNotes } from './annotations.js';
import { call } from './api.js';
import { offerCompare } from './compare.js';

const $ = (id) => document.getElementById(id);

function say(id, text) { $(id).textContent = text || ''; }

/** Whether this server is a clinic (it answers /api/me); shows the sign-in or the patients,
 * and watches the visit the address names (#visit=ID: an id, not a secret) through watch(token). */
export async function startClinic(state, visitId, watch) {
  const [status, me] = await call(state, 'GET', '/api/me');
  if (status === 404) return false;
  $('clinic').hidden = false;
  $('panel').open = true;
  bindForms(state);
  if (status !== 200) { showSignIn(); return true; }
  await signedIn(state, me);
  if (visitId) await watchVisit(state, visitId, watch);
  return true;
}

function showSignIn() {
  $('signin').hidden = false;
  $('workspace').hidden = true;
  $('signin-user').focus();
}

async function signedIn(state, me) {
  state.clinic.csrf = me.csrf;
  state.clinic.me = me.clinician;
  $('signin').hidden = true;
  $('workspace').hidden = false;
  say('whoami', `${me.clinician.name} (${me.clinician.role})`);
  await listPatients(state);
}

function bindForms(state) {
  $('signin').addEventListener('submit', async (e) => {
    e.preventDefault();
    const [status, body] = await call(state, 'POST', '/api/signin', {
      username: $('signin-user').value, password: $('signin-password').value,
      totp: $('signin-totp').value || null });
    $('signin-password').value = '';
    if (status === 200) await signedIn(state, body);
    else say('signin-error', body.error || `sign-in refused (${status})`);
  });
  $('signout').addEventListener('click', async () => {
    clearTimeout(state.clinic.poll);
    await call(state, 'POST', '/api/signout');
    location.reload();
  });
  $('patient-search').addEventListener('input', () => listPatients(state));
  $('new-patient').addEventListener('submit', async (e) => {
    e.preventDefault();
    const [status, body] = await call(state, 'POST', '/api/patients', {
      reference: $('new-patient-ref').value || null, name: $('new-patient-name').value || null });
    if (status === 201) { $('new-patient').reset(); await listPatients(state); await openPatient(state, body.patient.id); }
    else expired(state, status, body, 'patients-error');
  });
}

/** A 401 means the session ended (idle logoff, or signed out elsewhere): back to the sign-in. */
function expired(state, status, body, where) {
  if (status === 401) { say('signin-error', 'signed out after a while without use; sign in again'); showSignIn(); }
  else say(where, body.error || `refused (${status})`);
}

async function listPatients(state) {
  const q = encodeURIComponent($('patient-search').value.trim());
  const [status, body] = await call(state, 'GET', `/api/patients?q=${q}`);
  if (status !== 200) { expired(state, status, body, 'patients-error'); return; }
  const list = $('patients');
  list.replaceChildren(...body.patients.map((p) => {
    const b = document.createElement('button');
    b.className = 'row';
    b.textContent = [p.name, p.reference, p.id].filter(Boolean).join(' · ');
    b.addEventListener('click', () => openPatient(state, p.id));
    return b;
  }));
  say('patients-error', body.patients.length ? '' : 'no patients yet');
}

const POLL_MS = 5000; // the visits' live state, while a patient is open
const BUSY_POLL_MS = 1000; // ... while one of them is live or a job of theirs runs
// What each visit state means to the clinician.
const STATES = { waiting: 'waiting for the patient', connected: 'patient connected', recording: 'recording',
  processing: 'processing', ready: 'ready', closed: 'closed' };

async function openPatient(state, patientId) {
  const [status, body] = await call(state, 'GET', `/api/patients/${patientId}/visits`);
  if (status !== 200) { expired(state, status, body, 'patients-error'); return; }
  state.clinic.patient = patientId;
  $('visits-of').textContent = patientId;
  $('visits').replaceChildren(...body.visits.map((v) => visitRow(state, v)));
  $('patient').hidden = false;
  $('new-visit').onclick = () => newVisit(state, patientId);
  clearTimeout(state.clinic.poll);
  state.clinic.poll = setTimeout(() => { if (state.clinic.patient === patientId) openPatient(state, patientId); },
    pollDelay(body.visits));
}

/** Sooner while something moves: a patient connected or recording, a job queued or running. */
function pollDelay(visits) {
  const busy = visits.some((v) => v.live || (v.jobs || []).some((j) => j.state === 'queued' || j.state === 'processing'));
  return busy ? BUSY_POLL_MS : POLL_MS;
}

// A job as the clinician reads it: what it is doing, how far, and why it failed.
function jobText(j) {
  if (j.state === 'processing') return `processing ${Math.floor(100 * j.progress)} %`;
  if (j.state === 'failed') return `failed: ${j.error || j.reason}`;
  if (j.state === 'ready') return 'processed: ready to play';
  return 'queued for processing';
}

/** The visit's processing jobs, newest first, each with a bar while it runs. */
function jobsList(v) {
  const list = element('ul', 'jobs');
  for (const j of [...(v.jobs || [])].reverse()) {
    const item = element('li', `job job-${j.state}`, jobText(j));
    if (j.state === 'processing') {
      const bar = element('progress');
      bar.max = 1;
      bar.value = j.progress;
      item.append(' ', bar);
    }
    list.append(item);
  }
  return list;
}

function element(tag, className, text) {
  const e = document.createElement(tag);
  if (className) e.className = className;
  if (text !== undefined) e.textContent = text;
  return e;
}

function visitRow(state, v) {
  const row = element('div', 'visit');
  const open = element('button', 'row', `${new Date(v.created_at).toLocaleString()} · ${v.protocol}`);
  open.type = 'button';
  open.addEventListener('click', () => openVisit(state, v.id));
  const shown = element('span', `state state-${v.state}`, STATES[v.state] || v.state);
  row.append(open, ' ', shown);
  if (v.state !== 'closed') row.append(' ', reinviteButton(state, v), ' ', closeButton(state, v));
  const list = element('ul', 'recordings');
  for (const r of v.recording_list || []) {
    const secs = r.duration_s === null ? '' : ` · ${r.duration_s.toFixed(1)} s`;
    const item = element('li', '', `${r.kind} (${r.source}) · ${new Date(r.created_at).toLocaleTimeString()}${secs} · ${Math.ceil(r.size / 1024)} KiB`);
    offerCompare(state, item, r, v);
    list.append(item);
  }
  if (!list.childElementCount) list.append(element('li', '', 'no recordings yet'));
  row.append(jobsList(v), list);
  return row;
}

function reinviteButton(state, v) {
  const b = element('button', 'reinvite', 're-invite');
  b.type = 'button';
  b.title = 'a new link and code for the patient; the old ones stop working';
  b.addEventListener('click', async () => {
    const [status, body] = await call(state, 'POST', `/api/visits/${v.id}/invite`);
    if (status !== 200) { expired(state, status, body, 'patients-error'); return; }
    showInvitation(body);
  });
  return b;
}

// Closing ends the visit for good (its invitation and device revoked): a second click confirms.
function closeButton(state, v) {
  const b = element('button', 'close', 'close');
  b.type = 'button';
  b.addEventListener('click', async () => {
    if (state.clinic.closing !== v.id) { state.clinic.closing = v.id; b.textContent = 'close for good?'; return; }
    state.clinic.closing = null;
    const [status, body] = await call(state, 'POST', `/api/visits/${v.id}/close`);
    if (status !== 200) { expired(state, status, body, 'patients-error'); return; }
    await openPatient(state, v.patient_id);
  });
  if (state.clinic.closing === v.id) b.textContent = 'close for good?';
  return b;
}

async function newVisit(state, patientId) {
  const [status, body] = await call(state, 'POST', `/api/patients/${patientId}/visits`, {});
  if (status !== 201) { expired(state, status, body, 'patients-error'); return; }
  showInvitation(body);
  await openPatient(state, patientId);
}

function showInvitation(body) {
  $('invitation').hidden = false;
  $('invitation-link').value = body.invite;
  say('invitation-code', body.code);
  say('invitation-expires', new Date(body.expires_at).toLocaleString());
  drawQr($('invitation-qr'), body.qr);
  $('invitation-copy').onclick = async () => {
    try {
      await navigator.clipboard.writeText(body.invite);
      $('invitation-copy').textContent = 'copied';
    } catch { // no clipboard (not a secure context, or refused): selected, for Ctrl+C
      $('invitation-link').select();
      $('invitation-copy').textContent = 'press Ctrl+C';
    }
  };
}

/** rows: the QR code's modules, '1' dark, as the server made them; drawn with a 4-module margin. */
function drawQr(canvas, rows) {
  const n = rows.length + 8;
  const scale = Math.max(1, Math.floor(Math.min(canvas.width, canvas.height) / n));
  const g = canvas.getContext('2d');
  canvas.width = canvas.height = n * scale;
  g.fillStyle = '#fff';
  g.fillRect(0, 0, canvas.width, canvas.height);
  g.fillStyle = '#000';
  rows.forEach((row, y) => {
    for (let x = 0; x < row.length; x++) if (row[x] === '1') g.fillRect((x + 4) * scale, (y + 4) * scale, scale, scale);
  });
}

/** One visit per page: opening another starts the page afresh on it. */
function openVisit(state, visitId) {
  clearTimeout(state.clinic.poll); // no list fetch cut short by the reload
  location.hash = `visit=${visitId}`;
  location.reload();
}

async function watchVisit(state, visitId, watch) {
  const [status, body] = await call(state, 'POST', `/api/visits/${encodeURIComponent(visitId)}/watch`);
  if (status !== 200) { expired(state, status, body, 'patients-error'); return; }
  state.clinic.visit = visitId;
  say('watching', `watching visit ${visitId} (patient ${body.visit.patient_id})`);
  say('notice', (body.notices || []).map((n) => n.message).join(' '));
  await openPatient(state, body.visit.patient_id);
  await loadRecordings(state);
  watch(body.token);
  await startNotes(state);
}

/** The open visit's recordings (their ids, for the annotations made on them). */
export async function loadRecordings(state) {
  const [status, body] = await call(state, 'GET', `/api/visits/${encodeURIComponent(state.clinic.visit)}`);
  if (status === 200) state.clinic.recordings = body.recordings;
}
