// The panel inside the headset (three-mesh-ui, served from node_modules as three is): play,
// pause, frame steps, speed, the scrub bar with its time, the views, the visit's annotations
// and its measurements. Its buttons work the page's own controls (the HTML panel, hidden in
// VR), so that both say the same and leaving VR finds the page as the doctor left it.
// It follows the doctor lazily: re-placed low and to the left when it leaves the view.
import * as THREE from 'three';
import * as UI from 'three-mesh-ui';
import { playingMeasures } from './compare.js';
import { readouts as angleReadouts } from './measures.js';
import { nextSpeed, playedFraction } from './playback.js';
import { PART, lap } from './stats.js';
import { canvasLabel, keepTextProgram } from './xr_label.js';

const $ = (id) => document.getElementById(id);
const FONT = { fontFamily: '/three-mesh-ui/examples/assets/Roboto-msdf.json',
  fontTexture: '/three-mesh-ui/examples/assets/Roboto-msdf.png' };
const WIDTH = 0.3; // metres
const TRACK = WIDTH - 0.02;
const ROWS = { notes: 3, readouts: 3 };
// three-mesh-ui's shaders write colours as given, without three's conversion to the screen's
// sRGB: so they are given as sRGB values, not converted to three's linear working colours.
const srgb = (hex) => new THREE.Color().setHex(hex, THREE.LinearSRGBColorSpace);
const BACK = srgb(0x14181d);
const IDLE = srgb(0x2b3440);
const HOVER = srgb(0x4a78b0);
const ON = srgb(0x2f6b45);
// Where the panel sits from the head: ahead, turned to the left, well below the eyes, so that
// it is not in front of the hand model (placed straight ahead at hand height, xr.js) nor in the
// way of hands held out to grab it; and how far the view may turn from it before it moves.
const PLACE = { distance: 0.6, leftRad: 0.4, below: 0.32, leaveRad: 0.95, easeS: 0.25 };

// The page's controls the panel works: a select's value, a checkbox, a button.
const choose = (id, value) => { $(id).value = value; $(id).dispatchEvent(new Event('change')); };
const toggle = (id) => { $(id).checked = !$(id).checked; $(id).dispatchEvent(new Event('change')); };
const optionOf = (id, value) => $(id).querySelector(`option[value="${value}"]`);

function nextLighting() {
  const options = [...$('lighting').options];
  const i = options.findIndex((o) => o.value === $('lighting').value);
  choose('lighting', options[(i + 1) % options.length].value);
}

// name -> [label, action(state)]; each a button of the panel, in rows.
const BUTTONS = {
  back: ['-1 frame', () => $('step-back').click()],
  pause: ['pause', () => $('pause').click()],
  fwd: ['+1 frame', () => $('step-fwd').click()],
  slower: ['slower', (state) => choose('speed', String(nextSpeed(state.view, -1)))],
  faster: ['faster', (state) => choose('speed', String(nextSpeed(state.view, 1)))],
  texture: ['texture', () => choose('surface', 'texture')],
  confidence: ['confidence', () => choose('surface', 'confidence')],
  moment: ['skin now', () => { if (!optionOf('surface', 'moment').disabled) choose('surface', 'moment'); }],
  plain: ['plain', () => choose('surface', 'plain')],
  skeleton: ['skeleton', () => toggle('skeleton')],
  wireframe: ['wireframe', () => toggle('wireframe')],
  lighting: ['light', nextLighting],
  pin: ['pin a note', (state) => { state.xr.panel.pinning = !state.xr.panel.pinning; }],
};
const LAYOUT = [['back', 'pause', 'fwd', 'slower', 'faster'], ['texture', 'confidence', 'moment', 'plain'],
  ['skeleton', 'wireframe', 'lighting', 'pin']];

const text = (content, fontSize = 0.012) => new UI.Text({ content, fontSize });

function block(width, height, extra = {}) {
  const b = new UI.Block({ width, height, margin: 0.003, justifyContent: 'center', contentDirection: 'row',
    backgroundColor: IDLE, backgroundOpacity: 1, borderRadius: 0.006, ...extra });
  b.frame.visible = extra.backgroundOpacity !== 0; // a see-through background is not drawn (two draws fewer)
  return b;
}

/** Builds the panel (hidden until a session starts) -> state.xr.panel's value. */
export function createPanel(state) {
  const root = new UI.Block({ width: WIDTH, height: 0.33, padding: 0.01, ...FONT, justifyContent: 'start',
    contentDirection: 'column', backgroundColor: BACK, backgroundOpacity: 0.92, borderRadius: 0.012 });
  const panel = { root, buttons: new Map(), labels: {}, noteRows: [], readoutRows: [], pinning: false,
    track: null, thumb: null, shown: {}, target: null };
  // The time and the readouts change as the hand plays: canvas labels (xr_label.js).
  panel.labels.time = canvasLabel(TRACK, 0.024, { fontSize: 0.012 });
  panel.labels.time.set({ content: '–' });
  root.add(block(TRACK, 0.024, { backgroundOpacity: 0 }).add(panel.labels.time.mesh));
  panel.track = block(TRACK, 0.022, { backgroundColor: srgb(0x3a4450) });
  panel.thumb = new THREE.Mesh(new THREE.PlaneGeometry(0.006, 0.024), new THREE.MeshBasicMaterial({ color: 0xffffff }));
  panel.thumb.position.z = 0.004;
  panel.track.add(panel.thumb);
  panel.buttons.set(panel.track, 'scrub');
  root.add(panel.track);
  for (const row of LAYOUT) {
    const line = block(TRACK, 0.032, { backgroundOpacity: 0, margin: 0 });
    const w = TRACK / row.length - 0.006;
    for (const name of row) {
      const b = block(w, 0.026);
      panel.labels[name] = text(BUTTONS[name][0]);
      b.add(panel.labels[name]);
      panel.buttons.set(b, name);
      line.add(b);
    }
    root.add(line);
  }
  for (const [list, n] of [[panel.noteRows, ROWS.notes], [panel.readoutRows, ROWS.readouts]]) {
    for (let i = 0; i < n; i++) {
      const b = block(TRACK, 0.022, { justifyContent: 'center', alignItems: 'start', padding: 0.006 });
      const label = list === panel.readoutRows ? canvasLabel(TRACK, 0.022, { fontSize: 0.011, align: 'left', padding: 0.006 })
        : text('', 0.011);
      b.add(label.mesh ?? label);
      list.push({ block: b, label, shown: null });
      root.add(b);
    }
  }
  keepTextProgram(root, panel.labels.pause);
  root.visible = false;
  state.scene.scene.add(root);
  return panel;
}

/** The button under the ray -> {name, point} or null (name: a BUTTONS key, 'scrub', 'note:i'). */
export function panelHit(panel, raycaster) {
  if (!panel.root.visible) return null;
  const frames = [...panel.buttons.keys()].map((b) => b.frame);
  const hit = raycaster.intersectObjects([panel.root.frame, ...frames], false)[0];
  if (!hit || hit.object === panel.root.frame) return hit ? { name: null, point: hit.point } : null;
  return { name: panel.buttons.get(hit.object.parent), point: hit.point };
}

/** Presses what hit (panelHit's) names. */
export function pressPanel(state, hit) {
  const { panel } = state.xr;
  if (!hit || !hit.name) return;
  if (hit.name === 'scrub') scrubAt(panel, hit.point);
  else if (hit.name.startsWith('note:')) goToNote(state, Number(hit.name.slice(5)));
  else BUTTONS[hit.name][1](state);
}

/** A scrub to where point (world) lies along the track, as dragging the page's bar does. */
export function scrubAt(panel, point) {
  const local = panel.track.worldToLocal(point.clone());
  const fraction = Math.min(1, Math.max(0, local.x / TRACK + 0.5));
  $('scrub').value = String(Math.round(1000 * fraction));
  $('scrub').dispatchEvent(new Event('input'));
}

// The page's list has the notes in state.notes.list's order, each row's first button 'go'.
function goToNote(state, i) {
  const rows = $('note-list').children;
  const note = state.notes.list[state.notes.list.length - 1 - i]; // the panel lists the newest first
  const row = rows[state.notes.list.indexOf(note)];
  if (row) row.querySelector('button').click();
}

/** The measurement readouts to show: [{label, value, low}]: the joint angles the clinician
 * picked on the page (measures.js), then the playing recording's stored measures (compare.js),
 * ROM and TAM first; low: of low confidence. */
export function panelReadouts(state) {
  const angles = angleReadouts(state).map(({ label, value, unit, low }) => ({
    label, value: value === null ? 'hand lost' : `${value.toFixed(0)}${unit}`, low }));
  const order = (m) => (m.kind.startsWith('rom:') ? 0 : m.kind.startsWith('tam:') ? 1 : 2);
  return angles.concat([...playingMeasures(state)].sort((a, b) => order(a) - order(b)).map(({ kind, value }) => ({
    label: kind.replace(':', ' ').replaceAll('_', ' '),
    value: value.status && value.status !== 'ok' ? value.status
      : kind.startsWith('rom:') ? `${value.min_deg.toFixed(0)}–${value.max_deg.toFixed(0)}°`
        : kind.startsWith('tam:') ? `${value.tam_deg.toFixed(0)}° ${value.grade ?? ''}`.trim()
          : firstNumber(value),
    low: Boolean(value.low_confidence),
  })));
}

function firstNumber(value) {
  const [k, v] = Object.entries(value).find(([, x]) => typeof x === 'number') ?? [];
  return k ? `${v.toFixed(1)} ${k.replace(/_/g, ' ')}` : '';
}

// The font's characters (three-mesh-ui's Roboto MSDF); any other is shown as '?'.
const NOT_IN_FONT = /[^ -;=?-\]_a-~£°ÄÅÆÑÖØÜäåæñöøüΑ-ωЁА-яё–€]/g;

// A text changed only when it differs: each change is laid out anew (three-mesh-ui).
function setText(label, content) {
  const shown = content.replace(NOT_IN_FONT, '?');
  if (label.content !== shown) label.set({ content: shown });
}

function setColour(b, colour) {
  if (!b.backgroundColor || !b.backgroundColor.equals(colour)) b.set({ backgroundColor: colour });
}

/** Each XR frame: where the panel is, what it says, which button the rays point at (hovered:
 * the set of names pointed at). */
export function updatePanel(state, hovered) {
  const { panel } = state.xr;
  panel.root.visible = true;
  follow(state, panel);
  setText(panel.labels.time, `${$('time').textContent}   ${state.view.speed}x${state.view.paused ? '   paused' : ''}`);
  setText(panel.labels.pause, $('pause').textContent);
  setText(panel.labels.lighting, `light: ${$('lighting').value}`);
  setText(panel.labels.pin, panel.pinning ? 'point at hand' : 'pin a note');
  const fraction = playedFraction(state);
  panel.thumb.position.x = fraction === null ? TRACK / 2 : (Math.min(1, Math.max(0, fraction)) - 0.5) * TRACK;
  const on = { [state.display.surface]: true, skeleton: state.display.skeleton, wireframe: state.display.wireframe,
    pin: panel.pinning };
  for (const [b, name] of panel.buttons) {
    if (name !== 'scrub') setColour(b, hovered.has(name) ? HOVER : on[name] ? ON : IDLE);
  }
  showRows(panel, panel.noteRows, [...state.notes.list].reverse().map((n) => `${n.t_us === null ? '' : '@ '}${n.body || '(no text)'}`));
  const readouts = panelReadouts(state).map((r) => `${r.label}: ${r.value}${r.low ? ' (low confidence)' : ''}`);
  showRows(panel, panel.readoutRows, readouts.length ? readouts : ['no measurements stored']);
  lap(state.loop.laps, PART.panel);
  UI.update();
  lap(state.loop.laps, PART.panelLayout);
}

// An empty row stays in the layout, not drawn; a note's row is not pressed then.
function showRows(panel, rows, texts) {
  rows.forEach((row, i) => {
    const t = texts[i] ?? null;
    const note = panel.noteRows.includes(row); // a button: coloured as the others when shown
    row.block.visible = t !== null;
    if (t !== null && !note) setColour(row.block, IDLE);
    if (row.shown === t) return;
    row.shown = t;
    setText(row.label, (t ?? '').slice(0, 48));
    if (note) panel.buttons[t === null ? 'delete' : 'set'](row.block, `note:${i}`);
  });
}

/** Out of VR the panel is not drawn; the next session places it anew. */
export function hidePanel(panel) {
  panel.root.visible = false;
  panel.target = null;
  panel.lastMs = null;
  panel.pinning = false;
}

const _head = new THREE.Vector3();
const _dir = new THREE.Vector3();
const _to = new THREE.Vector3();

// Placed when the session starts and whenever the doctor has turned (or walked) so far that
// it left the view; eased there, turned to face the head.
function follow(state, panel) {
  const head = state.scene.renderer.xr.getCamera();
  head.getWorldPosition(_head);
  head.getWorldDirection(_dir);
  _to.copy(panel.root.position).sub(_head);
  const away = _to.length() > 1.2 || _to.angleTo(_dir) > PLACE.leaveRad;
  if (!panel.target || (away && !panel.moving)) {
    _dir.y = 0;
    if (_dir.lengthSq() < 1e-6) _dir.set(0, 0, -1);
    _dir.normalize().applyAxisAngle(THREE.Object3D.DEFAULT_UP, PLACE.leftRad);
    const first = !panel.target;
    panel.target = _head.clone().addScaledVector(_dir, PLACE.distance).add(new THREE.Vector3(0, -PLACE.below, 0));
    panel.moving = true;
    if (first) panel.root.position.copy(panel.target);
  }
  const now = performance.now();
  const dtS = Math.min(0.1, (now - (panel.lastMs ?? now)) / 1000);
  panel.lastMs = now;
  if (panel.moving) {
    panel.root.position.lerp(panel.target, 1 - Math.exp(-dtS / PLACE.easeS));
    if (panel.root.position.distanceTo(panel.target) < 0.002) panel.moving = false;
  }
  panel.root.lookAt(_head);
}

/** For tests: each button's middle in the world, the scrub bar's ends, what it shows. */
export function panelSnapshot(state) {
  const { panel } = state.xr;
  const world = (o) => o.getWorldPosition(new THREE.Vector3()).toArray();
  const buttons = {};
  for (const [b, name] of panel.buttons) buttons[name] = world(b);
  const end = (x) => panel.track.localToWorld(new THREE.Vector3(x * TRACK, 0, 0)).toArray();
  return { visible: panel.root.visible, pinning: panel.pinning, centre: world(panel.root), buttons,
    track: [end(-0.5), end(0.5)], views: { ...state.display },
    texts: Object.fromEntries(Object.entries(panel.labels).map(([k, t]) => [k, t.content])),
    notes: panel.noteRows.filter((r) => r.shown !== null).map((r) => r.shown) };
}
