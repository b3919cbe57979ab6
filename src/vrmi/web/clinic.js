// The clinic's side of the doctor's page (vrmi serve): sign in, the clinician's patients and
// their visits, a new visit's invitation, and opening a visit to watch it. The session lives in
// an HttpOnly cookie the page never sees; state-changing calls carry the CSRF value the sign-in
// answered. No token ever goes into the address bar.

const $ = (id) => document.getElementById(id);

/** fetch() as JSON with the page's CSRF header -> [status, body]; a network error is status 0. */
async function call(state, method, path, body) {
  const headers = { 'X-Vrmi-CSRF': state.clinic.csrf || '' };
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  try {
    const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    const json = r.headers.get('Content-Type')?.startsWith('application/json') ? await r.json() : {};
    return [r.status, json];
  } catch {
    return [0, { error: 'the clinic cannot be reached; check the connection' }];
  }
}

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

async function openPatient(state, patientId) {
  const [status, body] = await call(state, 'GET', `/api/patients/${patientId}/visits`);
  if (status !== 200) { expired(state, status, body, 'patients-error'); return; }
  state.clinic.patient = patientId;
  $('visits-of').textContent = patientId;
  $('visits').replaceChildren(...body.visits.map((v) => visitRow(state, v)));
  $('patient').hidden = false;
  $('new-visit').onclick = () => newVisit(state, patientId);
}

function visitRow(state, v) {
  const b = document.createElement('button');
  b.className = 'row';
  b.textContent = `${new Date(v.created_at).toLocaleString()} · ${v.state} · ${v.recordings} recording(s)`;
  b.addEventListener('click', () => openVisit(state, v.id));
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
}

/** One visit per page: opening another starts the page afresh on it. */
function openVisit(state, visitId) {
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
  watch(body.token);
}
