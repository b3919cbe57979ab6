// Annotations on the hand: a click on the hand's skin (in pin mode) pins a marker with a note
// and a colour, anchored to the skinned mesh's triangle under the pointer and the barycentric
// coordinates of the point in it, so that the marker moves with the skin; optionally to a
// moment of the recording. They are stored with the visit (clinic/annotations.py); a save
// made on a copy someone else changed meanwhile is refused, and the note typed is kept.
import * as THREE from 'three';
import { call } from './api.js';
import { frames, seek } from './playback.js';
import { clock } from './ui.js';

const $ = (id) => document.getElementById(id);
const MARKER_M = 0.004; // the marker's radius, metres (the hand is life-size)
const MOMENT_US = 1_000_000; // a note about a moment, without a loop, spans this long
const CLICK_PX = 4; // a press that moves more orbits the view, it pins nothing

/** Loads the visit's annotations and binds the panel (once a visit is open). */
export async function startNotes(state) {
  $('notes').hidden = false;
  bindPin(state);
  bindForm(state);
  const [status, body] = await call(state, 'GET', `/api/visits/${state.clinic.visit}/annotations`);
  if (status !== 200) { say(body.error || `annotations: refused (${status})`); return; }
  for (const a of body.annotations) addMarker(state, a);
  showList(state);
}

const say = (text) => { $('note-error').textContent = text || ''; };

function bindPin(state) {
  const canvas = state.scene.renderer.domElement;
  const press = { x: 0, y: 0 };
  $('pin').addEventListener('click', () => {
    state.notes.pinning = !state.notes.pinning;
    $('pin').textContent = state.notes.pinning ? 'click on the hand… (cancel)' : 'pin a note on the hand';
  });
  canvas.addEventListener('pointerdown', (e) => { press.x = e.clientX; press.y = e.clientY; });
  canvas.addEventListener('pointerup', (e) => {
    if (!state.notes.pinning || Math.hypot(e.clientX - press.x, e.clientY - press.y) > CLICK_PX) return;
    const anchor = anchorAt(state, e.clientX, e.clientY);
    if (!anchor) { say('that is not on the hand: click on its skin'); return; }
    state.notes.pinning = false;
    $('pin').textContent = 'pin a note on the hand';
    openForm(state, { anchor, colour: $('note-colour').value, body: '' }, null);
  });
}

/** The anchor under the page point (clientX, clientY): {triangle, bary, vertices}, or null. */
export function anchorAt(state, x, y) {
  const { mesh } = state.hand;
  if (!mesh || !mesh.visible) return null;
  const { camera, renderer } = state.scene;
  const r = renderer.domElement.getBoundingClientRect();
  const ndc = new THREE.Vector2(((x - r.left) / r.width) * 2 - 1, -((y - r.top) / r.height) * 2 + 1);
  state.notes.raycaster.setFromCamera(ndc, camera);
  mesh.computeBoundingSphere(); // the skinned bounds of this pose, not the last one's
  const hit = state.notes.raycaster.intersectObject(mesh, false)[0];
  if (!hit) return null;
  return { triangle: hit.faceIndex, bary: hit.barycoord.toArray(), vertices: mesh.geometry.attributes.position.count };
}

const _v = new THREE.Vector3();

/** The anchor's point on the skin as posed now, world space (into out) -> out, or null when
 * the anchor was made on another model (another vertex count) or has no such triangle. */
export function anchorPoint(mesh, anchor, out) {
  const { index, attributes } = mesh.geometry;
  const count = attributes.position.count;
  const triangles = index ? index.count / 3 : count / 3;
  if ((anchor.vertices && anchor.vertices !== count) || anchor.triangle >= triangles) return null;
  out.set(0, 0, 0);
  for (let k = 0; k < 3; k++) {
    const i = 3 * anchor.triangle + k;
    mesh.getVertexPosition(index ? index.getX(i) : i, _v); // skinned, in the mesh's frame
    out.addScaledVector(_v, anchor.bary[k]);
  }
  return out.applyMatrix4(mesh.matrixWorld);
}

function addMarker(state, a) {
  const marker = new THREE.Mesh(new THREE.SphereGeometry(MARKER_M, 16, 12),
    new THREE.MeshBasicMaterial({ color: a.colour, transparent: true }));
  marker.visible = false;
  state.scene.scene.add(marker);
  state.notes.list.push({ ...a, marker });
}

function removeMarker(state, note) {
  state.scene.scene.remove(note.marker);
  note.marker.geometry.dispose();
  note.marker.material.dispose();
  state.notes.list = state.notes.list.filter((n) => n !== note);
}

// In its time span, or without one: drawn whole; outside it, faint. (Times are whole µs, the
// playback time is not: a millisecond's grace.)
const inSpan = (note, us) => note.t_us === null
  || (us >= note.t_us - 1000 && us <= (note.t_end_us ?? note.t_us + MOMENT_US) + 1000);

/** Each frame, once the hand is posed: every marker onto its skin point. */
export function updateNotes(state) {
  const { mesh } = state.hand;
  if (!state.notes.list.length) return;
  const showing = mesh && state.hand.scene.visible;
  if (showing) state.scene.scene.updateMatrixWorld(); // the bones as posed this frame
  for (const note of state.notes.list) {
    const at = showing && anchorPoint(mesh, note.anchor, note.marker.position);
    note.marker.visible = Boolean(at);
    note.marker.material.opacity = inSpan(note, state.view.playUs) ? 1 : 0.3;
  }
}

// --- the list beside the player, and the form ---------------------------------------------

function showList(state) {
  const first = frames(state)[0]?.captureUs ?? 0;
  $('note-list').replaceChildren(...state.notes.list.map((note) => {
    const row = document.createElement('div');
    row.className = 'note';
    const swatch = document.createElement('span');
    swatch.className = 'swatch';
    swatch.style.background = note.colour;
    const text = document.createElement('span');
    text.className = 'text';
    const when = note.t_us === null ? '' : `${clock(note.t_us - first)} `;
    text.textContent = `${when}${note.body || '(no text)'}`;
    text.title = note.body;
    row.append(swatch, text, button('go', () => goTo(state, note)), button('edit', () => openForm(state, note, note)),
      button('delete', () => remove(state, note)));
    return row;
  }));
}

function button(label, onClick) {
  const b = document.createElement('button');
  b.type = 'button';
  b.textContent = label;
  b.addEventListener('click', onClick);
  return b;
}

function goTo(state, note) {
  if (note.t_us === null) return;
  if (note.recording_id && state.view.source !== 'recording' && state.frames.recording.length) {
    $('source').value = 'recording';
    $('source').dispatchEvent(new Event('change'));
  }
  seek(state, note.t_us);
  $('pause').textContent = 'play';
}

// draft: the values in the form; note: the stored annotation edited (null for a new one).
function openForm(state, draft, note) {
  state.notes.editing = note;
  state.notes.draft = draft;
  $('note-form').hidden = false;
  $('note-body').value = draft.body;
  $('note-colour').value = draft.colour;
  $('note-moment').checked = note ? note.t_us !== null : state.view.source !== 'live';
  say('');
  $('note-body').focus();
}

function bindForm(state) {
  $('note-form').addEventListener('submit', async (e) => {
    e.preventDefault();
    await save(state);
  });
  $('note-cancel').addEventListener('click', () => { $('note-form').hidden = true; state.notes.editing = null; });
}

// The time span the form asks for: from now to the loop's end, or a moment's length.
function span(state) {
  if (!$('note-moment').checked || !frames(state).length) return { t_us: null, t_end_us: null };
  const t = Math.round(state.view.playUs);
  const loop = state.view.loop;
  return { t_us: t, t_end_us: loop && loop[1] > t ? Math.round(loop[1]) : t + MOMENT_US };
}

function recordingId(state) {
  if (state.view.source !== 'recording') return null;
  return state.clinic.recordings.find((r) => r.sha256 === state.frames.recordingSha)?.id ?? null;
}

async function save(state) {
  const { editing, draft } = state.notes;
  const values = { body: $('note-body').value, colour: $('note-colour').value };
  const keepTime = editing && $('note-moment').checked === (editing.t_us !== null);
  const times = keepTime ? {} : span(state);
  const [status, body] = editing
    ? await call(state, 'PATCH', `/api/annotations/${editing.id}`, { ...values, ...times, updated_at: editing.updated_at })
    : await call(state, 'POST', `/api/visits/${state.clinic.visit}/annotations`,
      { ...values, ...times, anchor: draft.anchor, recording_id: recordingId(state) });
  if (status === 409) {
    // Theirs is shown in the list; what this clinician typed stays in the form to save again.
    Object.assign(editing, body.annotation);
    paint(editing);
    showList(state);
    say(`${body.error} Theirs: “${body.annotation.body}”.`);
    return;
  }
  if (status !== 200 && status !== 201) { say(body.error || `not saved (${status})`); return; }
  if (editing) { Object.assign(editing, body.annotation); paint(editing); } else addMarker(state, body.annotation);
  $('note-form').hidden = true;
  state.notes.editing = null;
  showList(state);
}

const paint = (note) => note.marker.material.color.set(note.colour);

async function remove(state, note) {
  const [status, body] = await call(state, 'DELETE', `/api/annotations/${note.id}`, { updated_at: note.updated_at });
  if (status === 409) { Object.assign(note, body.annotation); paint(note); showList(state); }
  if (status !== 200) { say(body.error || `not deleted (${status})`); return; }
  removeMarker(state, note);
  showList(state);
}
