// Side by side (#17): a second recording of the same patient (another visit of the same hand,
// or the other hand) beside the one playing, each hand framed in its own half and wearing its
// own texture. The player drives both: the second's time follows the first's, by their own
// time (each from its start) or aligned on a moment the doctor picks in each (an offset); their
// stored measures as a difference table. Opened by "compare" on a recording of the visit list;
// "back to one hand" closes it. The second hand's files come from the clinic's stored
// recordings (GET /api/recordings/ID), its bones bound by the first hand's joint list.
import * as THREE from 'three';
import * as wire from './wire.js';
import { call, playedRecording } from './api.js';
import { decodeImage } from './images.js';
import { disposeHand, parseModel, placeModel, wearTexture } from './model.js';
import { bisect, ends, frames, pairAt, seek } from './playback.js';
import { applyPose, createHand, fitView, placeHands, setMirror, setViewDistance } from './scene.js';
import { fail } from './stats.js';
import { clock } from './ui.js';

const $ = (id) => document.getElementById(id);

/** Binds the comparison's panel (once, at the page's start). */
export function startCompare(state) {
  const cmp = state.compare;
  $('compare-close').addEventListener('click', () => { cmp.loads++; closeCompare(state); });
  $('compare-sync').addEventListener('change', () => {
    cmp.sync = $('compare-sync').value;
    if (cmp.sync === 'time') cmp.offsetUs = 0;
    $('compare-align').hidden = cmp.sync !== 'moment';
  });
  $('compare-b-scrub').addEventListener('input', () => {
    const [first, last] = ends(cmp.frames);
    alignB(state, first + (last - first) * Number($('compare-b-scrub').value) / 1000);
  });
  $('compare-b-back').addEventListener('click', () => stepB(state, -1));
  $('compare-b-fwd').addEventListener('click', () => stepB(state, 1));
  $('compare-flip').addEventListener('change', () => {
    if (cmp.hand) cmp.hand.flipped = $('compare-flip').checked;
    setMirror(state, state.view.mirror);
  });
}

/** clinic.js's hook: a recording r of visit v listed (item, its <li>) gets a "compare" button
 * while a visit is open: it shows r beside the recording playing. */
export function offerCompare(state, item, r, v) {
  if (r.kind !== 'recording' || !state.clinic.visit) return;
  const b = document.createElement('button');
  b.type = 'button';
  b.className = 'compare';
  b.textContent = 'compare';
  b.title = 'show this recording beside the one playing, side by side';
  b.addEventListener('click', () => openCompare(state, { ...r, visit_id: v.id, visit_at: v.created_at }));
  item.append(' ', b);
}

/** Shows the stored recording rec ({id, visit_id, visit_at, created_at, ...}) beside the first
 * hand, in place of any second one. A failure leaves the first hand playing alone, and says so. */
export async function openCompare(state, rec) {
  const cmp = state.compare;
  const load = ++cmp.loads;
  closeCompare(state);
  $('compare').hidden = false;
  $('compare-body').hidden = true;
  $('compare').scrollIntoView({ block: 'nearest' });
  say(`loading ${describe(rec)}…`);
  let got;
  try {
    got = await fetchSecond(state, rec);
  } catch (e) {
    if (load === cmp.loads) {
      cmp.error = `comparison: ${describe(rec)} could not be shown (${e.message}); the first recording plays on alone`;
      say(cmp.error);
      fail(state, cmp.error); // in the status line too, which stays in view
    }
    return;
  }
  if (load !== cmp.loads) { got.bitmap?.close(); return; } // another was asked for meanwhile
  showSecond(state, rec, got);
}

// Its visit's latest hand model and texture, and the recording: fetched, decoded and checked.
async function fetchSecond(state, rec) {
  const { stream } = state.link;
  if (!stream || !state.hand.mesh) throw new Error('the first hand is not drawn yet; try again once it is');
  const [status, body] = await call(state, 'GET', `/api/visits/${encodeURIComponent(rec.visit_id)}`);
  if (status !== 200) throw new Error(body.error || `its visit: refused (${status})`);
  const latest = (kind) => body.recordings.filter((r) => r.kind === kind).at(-1);
  const [model, texture] = [latest('model'), latest('texture')];
  if (!model) throw new Error('its visit holds no hand model');
  const [bytes, glb, image] = await Promise.all([stored(rec.id, 'recording'), stored(model.id, 'hand model'),
    texture ? stored(texture.id, 'texture') : null]);
  const list = wire.decodeRecording(bytes);
  const tracked = list.find((f) => f.tracked);
  if (!tracked) throw new Error('the recording has no tracked frame');
  if (tracked.quats.length !== 4 * stream.moving.length) {
    throw new Error(`its frames turn ${tracked.quats.length / 4} joints, the first hand's ${stream.moving.length}`);
  }
  const parsed = await parseModel(glb, 'hand model');
  const bitmap = image ? await decodeImage(image, 'none', 'texture') : null;
  return { list, parsed, image, bitmap, textureSha: texture?.sha256 ?? null };
}

async function stored(id, what) {
  const r = await fetch(`/api/recordings/${encodeURIComponent(id)}`).catch(() => null);
  if (!r) throw new Error(`${what}: the clinic cannot be reached`);
  if (!r.ok) throw new Error(`${what}: HTTP ${r.status}`);
  return r.arrayBuffer();
}

function showSecond(state, rec, { list, parsed, image, bitmap, textureSha }) {
  const cmp = state.compare;
  const hand = createHand();
  Object.assign(cmp, { hand, frames: list, recording: rec, offsetUs: 0, sync: 'time', error: null });
  placeModel(state, hand, parsed, state.link.stream, 'comparison model');
  if (bitmap) wearTexture(state, hand, image, bitmap, textureSha);
  // A left hand beside a right one is shown as a right one: the same side, to compare at a glance.
  hand.flipped = Boolean(hand.side && state.hand.side && hand.side !== state.hand.side);
  state.scene.handRoot.add(hand.slot);
  setMirror(state, state.view.mirror);
  $('compare-flip').checked = hand.flipped;
  $('compare-sync').value = 'time';
  $('compare-align').hidden = true;
  $('compare-body').hidden = false;
  $('compare-labels').hidden = false;
  say('');
  if (state.stats.error?.startsWith('comparison:')) state.stats.error = null; // an earlier one's, now stale
  $('compare-what').textContent = `A (left): ${describeA(state)}\nB (right): ${describe(rec)}${bitmap ? '' : ' (no texture stored: plain skin)'}`;
  $('compare').scrollIntoView({ block: 'nearest' });
  loadMeasures(state, rec);
}

/** Back to one hand: the second taken away and freed, the first in the middle, the view as it was. */
export function closeCompare(state) {
  const cmp = state.compare;
  if (cmp.hand) disposeHand(state, cmp.hand);
  if (cmp.viewDistance !== null) setViewDistance(state, cmp.viewDistance);
  if (cmp.shifted !== null) state.scene.camera.clearViewOffset();
  Object.assign(cmp, { hand: null, frames: [], recording: null, offsetUs: 0, playUs: null, viewDistance: null,
    shifted: null, rows: [], error: null });
  placeHands(state);
  setMirror(state, state.view.mirror);
  $('compare').hidden = true;
  $('compare-labels').hidden = true;
}

// The second hand's time: the first's, from each recording's start, moved by the offset.
const elapsedA = (state) => state.view.playUs - (frames(state)[0]?.captureUs ?? 0);

/** Each frame, after the first hand is posed: the second posed at its time, both placed. */
export function updateCompare(state) {
  const cmp = state.compare;
  if (!cmp.hand || cmp.sync === 'same' || !frames(state).length) return; // 'same': second_hand.js's
  const [first, last] = ends(cmp.frames);
  cmp.playUs = Math.min(last, Math.max(first, first + elapsedA(state) + cmp.offsetUs));
  applyPose(cmp.hand, ...pairAt(cmp.frames, cmp.playUs));
  placeHands(state);
  besidePanel(state);
  const [a, b] = [state.hand, cmp.hand];
  if (cmp.viewDistance === null && a.centred && b.centred) {
    cmp.viewDistance = fitView(state, Math.max(-a.slot.position.x + a.radius, b.slot.position.x + b.radius),
      Math.max(a.radius, b.radius));
  }
  showTimes(state, first, last);
}

/** With the panel open, the pair is centred in the canvas beside it (the view offset), not under
 * it; at most a quarter of the canvas over, so a small screen keeps the pair in view. */
export function besidePanel(state) {
  const { camera, renderer } = state.scene;
  const { clientWidth: w, clientHeight: h } = renderer.domElement;
  const panel = $('panel');
  // The panel's width is fixed (style.css): its place is read (a layout) only when this changes.
  const key = `${panel.open} ${w} ${h}`;
  if (key === state.compare.shifted) return;
  state.compare.shifted = key;
  const shift = panel.open ? Math.min(w / 4, Math.round(panel.getBoundingClientRect().right / 2)) : 0;
  if (shift) camera.setViewOffset(w, h, -shift, 0, w, h);
  else camera.clearViewOffset();
}

// The labels over the hands (which is which, and their times), the second's scrub and offset.
function showTimes(state, first, last) {
  const cmp = state.compare;
  const [lA, lB] = [$('compare-label-a'), $('compare-label-b')];
  setText(lA, `A · ${clock(elapsedA(state))}`);
  setText(lB, `B · ${clock(cmp.playUs - first)}${cmp.offsetUs ? ` (${signed(cmp.offsetUs)})` : ''}`);
  placeLabel(state, lA, state.hand);
  placeLabel(state, lB, cmp.hand);
  if (cmp.sync !== 'moment') return;
  if (document.activeElement !== $('compare-b-scrub')) {
    $('compare-b-scrub').value = String(Math.round(1000 * (cmp.playUs - first) / Math.max(1, last - first)));
  }
  setText($('compare-offset'), `B's ${clock(cmp.playUs - first)} with A's ${clock(elapsedA(state))} (B ${signed(cmp.offsetUs)})`);
}

const signed = (us) => `${us < 0 ? '−' : '+'}${(Math.abs(us) / 1e6).toFixed(2)} s`;

function setText(el, text) {
  if (el.textContent !== text) el.textContent = text;
}

// Over the hand's slot, as high as its radius (CSS pixels of the canvas).
function placeLabel(state, el, hand) {
  const { camera } = state.scene;
  const p = hand.slot.localToWorld(_over.set(0, hand.radius, 0)).project(camera);
  const c = state.scene.renderer.domElement;
  const [left, top] = [`${Math.round((p.x + 1) / 2 * c.clientWidth)}px`, `${Math.round((1 - p.y) / 2 * c.clientHeight)}px`];
  if (el.style.left !== left || el.style.top !== top) Object.assign(el.style, { left, top });
}

const _over = new THREE.Vector3();

/** Aligned on a moment: the first paused where it is, the second shown at its capture time us. */
function alignB(state, us) {
  const cmp = state.compare;
  if (!cmp.hand) return;
  seek(state, state.view.playUs);
  cmp.offsetUs = us - cmp.frames[0].captureUs - elapsedA(state);
}

// The second's next (+1) or previous (-1) frame against the first, paused.
function stepB(state, by) {
  const cmp = state.compare;
  if (!cmp.hand || cmp.playUs === null) return;
  const list = cmp.frames;
  const i = bisect(list, cmp.playUs, 0, list.length);
  const at = list[i].captureUs >= cmp.playUs ? i : by < 0 ? i + 1 : i;
  alignB(state, list[Math.min(list.length - 1, Math.max(0, at + by))].captureUs);
}

/** Both at a moment of each (capture times, µs): the first paused at tA, the second at tB. */
function alignOn(state, tA, tB) {
  const cmp = state.compare;
  $('compare-sync').value = cmp.sync = 'moment';
  $('compare-align').hidden = false;
  seek(state, tA);
  cmp.offsetUs = tB - cmp.frames[0].captureUs - elapsedA(state);
}

const say = (text) => { $('compare-error').textContent = text || ''; };

function describe(rec) {
  const day = rec.visit_at ? new Date(rec.visit_at).toLocaleDateString() : '';
  const secs = rec.duration_s === null || rec.duration_s === undefined ? '' : ` · ${rec.duration_s.toFixed(1)} s`;
  return `visit of ${day} · recorded ${new Date(rec.created_at).toLocaleTimeString()}${secs}`;
}

function describeA(state) {
  const a = recordingA(state);
  return a ? `this visit · recorded ${new Date(a.created_at).toLocaleTimeString()}` : 'the hand playing';
}

// The stored recording the first hand plays, or undefined.
const recordingA = (state) => playedRecording(state.clinic.recordings, state.frames.recordingSha);

/** The stored measures of the recording playing ([{kind, value, t_us}]; [] until they come or
 * when it is no stored recording), fetched once per recording for the headset's panel. */
export function playingMeasures(state) {
  const a = recordingA(state);
  const c = state.clinic;
  if (a && c.measuresOf !== a.id) {
    c.measuresOf = a.id;
    c.measurements = [];
    measuresOf(state, a.id).then((m) => { if (c.measuresOf === a.id) c.measurements = m.list ?? []; });
  }
  return a ? c.measurements : [];
}

// --- the measures' difference table -------------------------------------------------------

// Each kind's figure in the table: [the value's field, its unit, what it is].
const FIGURES = { rom: ['arc_deg', '°', 'range'], tam: ['tam_deg', '°', 'TAM'],
  tremor: ['amplitude_mm', 'mm', 'tremor amplitude'], tapping: ['rate_hz', 'Hz', 'tapping rate'],
  span: ['span_mm', 'mm', 'span'], opposition: ['score', '/10', 'opposition'],
  dimensions: ['hand_length_mm', 'mm', 'hand length'] };

async function loadMeasures(state, rec) {
  const cmp = state.compare;
  const a = recordingA(state);
  const [mA, mB] = await Promise.all([a ? measuresOf(state, a.id) : { error: 'not a stored recording' },
    measuresOf(state, rec.id)]);
  if (cmp.recording !== rec) return; // closed or replaced meanwhile
  cmp.rows = diffRows(mA.list ?? [], mB.list ?? []);
  showTable(state, [mA.error, mB.error]);
}

async function measuresOf(state, id) {
  const [status, body] = await call(state, 'GET', `/api/recordings/${encodeURIComponent(id)}/measures`);
  return status === 200 ? { list: body.measures } : { error: body.error || `refused (${status})` };
}

/** The stored measures of A and B ([{kind, value, t_us}]) -> a row per kind in either:
 * {kind, label, unit, a, b, change, flagged, tA, tB}; a figure neither measured is null. */
export function diffRows(listA, listB) {
  const byKind = (list) => new Map(list.map((m) => [m.kind, m]));
  const [inA, inB] = [byKind(listA), byKind(listB)];
  const kinds = [...new Set([...inA.keys(), ...inB.keys()])].filter((k) => FIGURES[k.split(':')[0]]);
  return kinds.map((kind) => {
    const [group, key] = kind.split(':');
    const [field, unit, what] = FIGURES[group];
    const [mA, mB] = [inA.get(kind), inB.get(kind)];
    const figure = (m) => (typeof m?.value?.[field] === 'number' ? m.value[field] : null);
    const [a, b] = [figure(mA), figure(mB)];
    return { kind, label: key ? `${key.replaceAll('_', ' ')} ${what}` : what, unit, a, b,
      change: a !== null && b !== null ? b - a : null,
      flagged: Boolean(mA?.value?.low_confidence || mB?.value?.low_confidence),
      tA: mA?.t_us ?? null, tB: mB?.t_us ?? null, why: [mA, mB].map((m) => m?.value?.reason ?? m?.value?.status ?? '') };
  });
}

const shown = (x, digits = 1) => (x === null ? '—' : x.toFixed(digits));

function showTable(state, errors) {
  const cmp = state.compare;
  const head = document.createElement('tr');
  for (const h of ['measure', 'A', 'B', 'change']) head.append(cell('th', h));
  const rows = cmp.rows.map((r) => {
    const tr = document.createElement('tr');
    tr.className = r.flagged ? 'low' : '';
    tr.title = r.flagged ? 'low confidence in A or B (confidence below 0.3): read with care' : '';
    const name = cell('td', `${r.flagged ? '⚠ ' : ''}${r.label} (${r.unit})`);
    if (r.tA !== null && r.tB !== null) name.append(' ', alignButton(state, r));
    tr.append(name, cell('td', shown(r.a), r.why[0]), cell('td', shown(r.b), r.why[1]),
      cell('td', r.change === null ? '—' : `${r.change > 0 ? '+' : ''}${r.change.toFixed(1)}`));
    return tr;
  });
  $('compare-table').replaceChildren(head, ...rows);
  const missing = errors.map((e, i) => (e ? `${'AB'[i]}'s measures: ${e}` : '')).filter(Boolean);
  $('compare-measures').textContent = missing.join('; ') || (rows.length ? '' : 'no measures stored for these recordings');
}

function cell(tag, text, title) {
  const c = document.createElement(tag);
  c.textContent = text;
  if (title) c.title = title;
  return c;
}

// Both hands at this measure's moment (a range's maximum), paused there.
function alignButton(state, r) {
  const b = document.createElement('button');
  b.type = 'button';
  b.className = 'align';
  b.textContent = 'align';
  b.title = 'both hands at this measure’s moment (its maximum), aligned there';
  b.addEventListener('click', () => alignOn(state, r.tA, r.tB));
  return b;
}
