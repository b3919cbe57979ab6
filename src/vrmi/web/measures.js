// The hand measured while it plays (#16): at the frame shown, the angles of the joints the
// clinician picks, in the clinical convention (angles.js, the same function as vrmi measure's),
// low-confidence values marked as such; a plot of one joint's angle over the recording (or the
// live stream's last LIVE_WINDOW_US), the time shown marked and low-confidence spans greyed; the
// range's extremes as marks on the plot (and buttons under it) that take the player to their frame.
// Angles are computed here from the pose frames the page plays, so a recording, a live stream
// from any patient and a replayed live take are measured alike.
import { extremes, frameAngles, tableFor } from './angles.js';
import { bisect, frames, seek } from './playback.js';
import { clock } from './ui.js';

const LIVE_WINDOW_US = 20e6; // the live plot's span
const REDRAW_MS = 100; // the plot at most this often while the hand plays
const MARK_PX = 12; // an extreme's mark on the plot: a round button this wide
const PLOT = { w: 270, h: 130, left: 34, right: 6, top: 8, bottom: 16 };
const $ = (id) => document.getElementById(id);

/** "index_pip_flexion" -> "index PIP flexion". */
export const label = (name) => name.split('_').map((w, i) => (i === 1 ? w.toUpperCase() : w)).join(' ');

/** The measures' state in state.measures, the panel's joint menu, and its clicks. */
export function bindMeasures(state) {
  state.measures = { table: null, stream: null, rest: null, restOf: null, version: 0, chosen: 0, picked: [],
    shownFrame: null, plotStale: true, plottedLength: 0, drawnMs: 0, range: null, rangeOf: null,
    layer: null, layerOf: null, scale: null };
  $('measure-joint').addEventListener('change', () => choose(state, Number($('measure-joint').value)));
  $('measure-add').addEventListener('click', () => pick(state, state.measures.chosen));
  $('measure-min').addEventListener('click', () => jump(state, 'min'));
  $('measure-max').addEventListener('click', () => jump(state, 'max'));
  $('measure-mark-min').addEventListener('click', () => jump(state, 'min'));
  $('measure-mark-max').addEventListener('click', () => jump(state, 'max'));
}

function choose(state, k) {
  state.measures.chosen = k;
  state.measures.rangeOf = null;
  pick(state, k);
}

function pick(state, k) {
  const m = state.measures;
  if (!m.picked.includes(k)) m.picked.push(k);
  m.shownFrame = null; // written again at the next frame
  renderPicked(state);
}

function renderPicked(state) {
  const m = state.measures;
  const list = $('measure-readouts');
  list.replaceChildren(...m.picked.map((k) => {
    const row = document.createElement('div');
    row.className = 'readout';
    row.dataset.angle = m.table.angles[k].name;
    const name = document.createElement('span');
    name.className = 'name';
    name.textContent = label(m.table.angles[k].name);
    const value = document.createElement('span');
    value.className = 'value';
    const drop = document.createElement('button');
    drop.type = 'button';
    drop.textContent = '×';
    drop.title = 'remove this readout';
    drop.addEventListener('click', () => {
      m.picked = m.picked.filter((p) => p !== k);
      m.shownFrame = null;
      renderPicked(state);
    });
    row.append(name, value, drop);
    return row;
  }));
}

// The table of the stream's hand and, from the model GLB's skeleton, its shape's rest joints
// (the bones' rest offsets from their parents; the root at its rest position).
function ready(state) {
  const m = state.measures;
  const { stream } = state.link;
  if (stream !== m.stream) {
    Object.assign(m, { stream, table: tableFor(stream), rest: null, restOf: null, shownFrame: null });
    $('measures').hidden = !stream;
    $('measure-none').hidden = !!m.table || !stream;
    $('measure-body').hidden = !m.table;
    if (m.table) fillMenu(state);
  }
  if (m.table && state.hand.mesh && m.restOf !== state.hand.mesh) {
    const byName = new Map(state.hand.mesh.skeleton.bones.map((b) => [b.name, b]));
    const rest = [];
    const ok = m.table.joint_names.every((name, j) => {
      const bone = byName.get(name);
      if (!bone) return false;
      const p = m.table.parents[j];
      const at = p < 0 ? state.hand.rootRest : bone.position;
      rest.push(p < 0 ? [at.x, at.y, at.z] : [at.x + rest[p][0], at.y + rest[p][1], at.z + rest[p][2]]);
      return true;
    });
    Object.assign(m, { rest: ok ? rest : null, restOf: state.hand.mesh, version: m.version + 1, rangeOf: null,
      shownFrame: null });
  }
  return m.table !== null;
}

function fillMenu(state) {
  const m = state.measures;
  $('measure-joint').replaceChildren(...m.table.angles.map((a, k) => new Option(label(a.name), String(k))));
  const pip = m.table.angles.findIndex((a) => a.name === 'index_pip_flexion');
  m.picked = [];
  choose(state, pip < 0 ? 0 : pip);
  $('measure-joint').value = String(m.chosen);
}

/** A frame's angles, computed once per frame and hand shape. */
function anglesOf(state, f) {
  const m = state.measures;
  if (f.anglesVersion !== m.version) {
    const { moving } = state.link.stream;
    // A frame of another stream than this one (its rotation count) reads as no hand.
    const fits = !f.tracked || f.quats.length === 4 * moving.length;
    f.angles = frameAngles(m.table, moving, fits ? f : { tracked: false }, m.rest ?? m.table.rest);
    f.anglesVersion = m.version;
  }
  return f.angles;
}

/** The frame shown now (the one at or before the playback time), or null. */
function shownFrame(state, list) {
  if (!list.length) return null;
  return list[bisect(list, state.view.playUs, 0, list.length)];
}

/** For the headset's panel (xr): the picked joints' readouts at the frame shown ->
 * [{label, value (degrees, null when the hand is lost), unit, low (confidence below the
 * threshold: show it as such)}]. */
export function readouts(state) {
  const m = state.measures;
  if (!m || !m.table || state.view.source === 'reconstruction') return [];
  const f = shownFrame(state, frames(state));
  const a = f ? anglesOf(state, f) : null;
  return m.picked.map((k) => ({
    label: label(m.table.angles[k].name),
    value: a && a.degrees ? a.degrees[k] : null,
    unit: '°',
    low: !a || !a.degrees || a.confidence[k] < m.table.low_confidence,
  }));
}

/** Each rendered frame: the readouts when the frame shown changed; the plot then too, at most
 * every REDRAW_MS while the hand plays (at once when paused: a step, a scrub, a jump). */
export function updateMeasures(state) {
  if (!state.measures || !ready(state) || state.view.source === 'reconstruction') return;
  const m = state.measures;
  const list = frames(state);
  const f = shownFrame(state, list);
  const now = performance.now();
  const stepped = f !== m.shownFrame && state.view.paused;
  if (f !== m.shownFrame) {
    m.shownFrame = f;
    m.plotStale = true;
    writeReadouts(state);
  }
  if (list.length !== m.plottedLength) m.plotStale = true; // the live stream's newer frames
  if (!m.plotStale || (now - m.drawnMs < REDRAW_MS && !stepped)) return;
  Object.assign(m, { plotStale: false, drawnMs: now, plottedLength: list.length });
  const span = plotted(state, list);
  updateRange(state, span);
  drawPlot(state, span, f);
}

// The DOM written only where the text or the class differs.
function setText(el, text) {
  if (el.textContent !== text) el.textContent = text;
}

function writeReadouts(state) {
  const rows = $('measure-readouts').children;
  readouts(state).forEach((r, i) => {
    const value = rows[i]?.querySelector('.value');
    if (!value) return;
    setText(value, r.value === null ? 'hand lost' : `${r.value.toFixed(1)}${r.unit}${r.low ? ' low confidence' : ''}`);
    if (rows[i].classList.contains('low') !== r.low) rows[i].classList.toggle('low', r.low);
  });
}

// The frames plotted: a recording's all, the live stream's last LIVE_WINDOW_US.
function plotted(state, list) {
  if (state.view.source !== 'live' || !list.length) return list;
  const end = list[list.length - 1].captureUs;
  return list.slice(bisect(list, end - LIVE_WINDOW_US, 0, list.length));
}

function updateRange(state, span) {
  const m = state.measures;
  const key = `${m.chosen}:${m.version}:${span.length}:${span[0]?.captureUs}`;
  if (m.rangeOf === key) return;
  m.rangeOf = key;
  for (const f of span) anglesOf(state, f);
  m.range = extremes(span, m.chosen, m.table.low_confidence);
  const r = m.range;
  for (const kind of ['min', 'max']) {
    const button = $(`measure-${kind}`);
    button.disabled = !r;
    button.textContent = r ? `${kind} ${r[kind].value.toFixed(1)}° at ${clock(r[kind].frame.captureUs - span[0].captureUs)}` : `${kind}: not enough data`;
  }
  $('measure-range').textContent = r ? `arc ${(r.max.value - r.min.value).toFixed(1)}°${r.low ? ' (low confidence: fewer than 3 confident frames)' : ''}` : '';
}

function jump(state, kind) {
  const r = state.measures.range;
  if (!r) return;
  seek(state, r[kind].frame.captureUs);
  $('pause').textContent = 'play';
}

// The curve, its greyed spans, axes and marks are drawn into a layer of their own once per
// range (updateRange's key); each redraw puts that layer back and the time shown over it.
function drawPlot(state, span, shown) {
  const m = state.measures;
  // In memory, not on the GPU, which a software GL (SwiftShader) keeps busy drawing the hand.
  const g = $('measure-plot').getContext('2d', { willReadFrequently: true });
  g.clearRect(0, 0, PLOT.w, PLOT.h);
  if (span.length < 2) { placeMarks(null); m.layerOf = null; return; }
  if (m.layerOf !== m.rangeOf) {
    m.layer ??= Object.assign(document.createElement('canvas'), { width: PLOT.w, height: PLOT.h });
    m.scale = drawCurve(state, m.layer.getContext('2d', { willReadFrequently: true }), span);
    m.layerOf = m.rangeOf;
    placeMarks(m.range, m.range && m.scale.x, m.scale.y);
  }
  g.drawImage(m.layer, 0, 0);
  if (!shown) return;
  const { x, t0, t1 } = m.scale;
  g.strokeStyle = '#fff';
  g.beginPath();
  g.moveTo(x(Math.min(t1, Math.max(t0, state.view.playUs))), PLOT.top);
  g.lineTo(x(Math.min(t1, Math.max(t0, state.view.playUs))), PLOT.h - PLOT.bottom);
  g.stroke();
}

// The chosen joint's angle over span (two frames or more) into g -> {x, y, t0, t1}: the plot's
// x of a capture time (µs) and y of an angle (degrees).
function drawCurve(state, g, span) {
  const m = state.measures;
  g.clearRect(0, 0, PLOT.w, PLOT.h);
  const k = m.chosen, low = m.table.low_confidence;
  const t0 = span[0].captureUs, t1 = span[span.length - 1].captureUs;
  const values = span.filter((f) => f.angles.degrees).map((f) => f.angles.degrees[k]);
  const lo = Math.min(0, ...values) - 5, hi = Math.max(0, ...values) + 5;
  const x = (us) => PLOT.left + (PLOT.w - PLOT.left - PLOT.right) * (us - t0) / Math.max(1, t1 - t0);
  const y = (deg) => PLOT.top + (PLOT.h - PLOT.top - PLOT.bottom) * (hi - deg) / (hi - lo);
  // Low confidence (or lost) spans greyed, from each such frame to the next.
  g.fillStyle = 'rgba(140, 140, 150, 0.28)';
  span.forEach((f, i) => {
    const a = f.angles;
    if (a.degrees && a.confidence[k] >= low) return;
    const next = span[Math.min(i + 1, span.length - 1)];
    g.fillRect(x(f.captureUs), PLOT.top, Math.max(1, x(next.captureUs) - x(f.captureUs)), PLOT.h - PLOT.top - PLOT.bottom);
  });
  axes(g, lo, hi, y);
  // The angle: confident stretches solid, low-confidence ones grey and dashed, none across a loss.
  for (let i = 1; i < span.length; i++) {
    const a = span[i - 1].angles, b = span[i].angles;
    if (!a.degrees || !b.degrees) continue;
    const sure = a.confidence[k] >= low && b.confidence[k] >= low;
    g.strokeStyle = sure ? '#7cf' : '#889';
    g.setLineDash(sure ? [] : [3, 3]);
    g.beginPath();
    g.moveTo(x(span[i - 1].captureUs), y(a.degrees[k]));
    g.lineTo(x(span[i].captureUs), y(b.degrees[k]));
    g.stroke();
  }
  g.setLineDash([]);
  return { x, y, t0, t1 };
}

function axes(g, lo, hi, y) {
  g.fillStyle = '#aab';
  g.font = '10px system-ui, sans-serif';
  g.textAlign = 'right';
  for (const deg of [lo + 5, 0, hi - 5]) g.fillText(`${Math.round(deg)}°`, PLOT.left - 3, y(deg) + 3);
  g.strokeStyle = '#445';
  g.beginPath();
  g.moveTo(PLOT.left, y(0));
  g.lineTo(PLOT.w - PLOT.right, y(0));
  g.stroke();
}

// The extremes' marks: round buttons over the plot, where the angle reached them (none: hidden).
function placeMarks(range, x, y) {
  for (const kind of ['min', 'max']) {
    const mark = $(`measure-mark-${kind}`);
    const hidden = !range || !x;
    if (mark.hidden !== hidden) mark.hidden = hidden;
    if (hidden) continue;
    const [left, top] = [`${x(range[kind].frame.captureUs) - MARK_PX / 2}px`, `${y(range[kind].value) - MARK_PX / 2}px`];
    if (mark.style.left !== left || mark.style.top !== top) Object.assign(mark.style, { left, top });
    const title = `${kind} ${range[kind].value.toFixed(1)}°: go to its frame`;
    if (mark.title !== title) mark.title = title;
  }
}
