// Joint angles in the clinical convention from a pose frame, a port of vrmi/measure/angles.py
// (docs/measures.md): the page has the stream's pose frames, not a session, so it computes
// each frame's angles itself, for recordings and the live stream alike, with the articulation
// table Python generates (angle_table.js). Plain arrays, no three.js: node runs it in the tests
// (tests/test_web_measures.py holds it to Python's on the same frames).
import { ANNY } from './angle_table.js';

/** The table for a stream (its hello: hand_model, side, joint_names), or null: only the Anny
 * hand's articulation is known here (a MANO hand's comes from the user's own model file). */
export function tableFor(stream) {
  const t = stream && stream.hand_model === 'anny' ? ANNY[stream.side] : null;
  if (!t || stream.joint_names.length !== t.joint_names.length) return null;
  return stream.joint_names.every((n, i) => n === t.joint_names[i]) ? t : null;
}

function quatToMat(q, o) {
  const [x, y, z, w] = [q[o], q[o + 1], q[o + 2], q[o + 3]];
  const n = Math.hypot(x, y, z, w) || 1;
  const [a, b, c, d] = [x / n, y / n, z / n, w / n];
  return [
    [1 - 2 * (b * b + c * c), 2 * (a * b - c * d), 2 * (a * c + b * d)],
    [2 * (a * b + c * d), 1 - 2 * (a * a + c * c), 2 * (b * c - a * d)],
    [2 * (a * c - b * d), 2 * (b * c + a * d), 1 - 2 * (a * a + b * b)],
  ];
}

const MIN_FRAMES = 3; // motion.py's: the fewest frames a range is read from
const EYE = [[1, 0, 0], [0, 1, 0], [0, 0, 1]];
const mul = (A, B) => A.map((row) => [0, 1, 2].map((j) => row[0] * B[0][j] + row[1] * B[1][j] + row[2] * B[2][j]));
const apply = (A, v) => A.map((row) => row[0] * v[0] + row[1] * v[1] + row[2] * v[2]);
const transpose = (A) => [0, 1, 2].map((i) => [0, 1, 2].map((j) => A[j][i]));

// Extrinsic x, y, z Euler angles of R = Rz(c) Ry(b) Rx(a) (scipy's as_euler("xyz")); the
// articulation's limits keep b far from the 90 degree lock.
function eulerXYZ(R) {
  return [Math.atan2(R[2][1], R[2][2]), Math.asin(Math.max(-1, Math.min(1, -R[2][0]))), Math.atan2(R[1][0], R[0][0])];
}

/** Forward kinematics: the joints' rotations and camera-space positions. */
function pose(table, rest, local, translation) {
  const rots = [], pos = [];
  table.parents.forEach((p, j) => {
    if (p < 0) {
      rots.push(local[j]);
      pos.push(rest[j].map((v, k) => v + translation[k]));
      return;
    }
    const offset = rest[j].map((v, k) => v - rest[p][k]);
    rots.push(mul(rots[p], local[j]));
    pos.push(apply(rots[p], offset).map((v, k) => v + pos[p][k]));
  });
  return { rots, pos };
}

/** One pose frame ({tracked, confidence, translation, quats}: the stream's moving joints'
 * rotations, x y z w) -> {degrees: [22] (null when lost), confidence: [22]} in table.angles'
 * order: steps 1-5 of angles.py. moving: the stream's moving joint indices; rest: (J) rest
 * joint positions of the hand's shape (the model GLB's skeleton; the table's are the mean
 * shape's, whose rays to the joints differ by millimetres). */
export function frameAngles(table, moving, frame, rest = table.rest) {
  const n = table.angles.length;
  if (!frame.tracked) return { degrees: null, confidence: new Array(n).fill(0) };
  const local = table.parents.map(() => EYE);
  moving.forEach((j, k) => { local[j] = quatToMat(frame.quats, 4 * k); });
  const { rots, pos } = pose(table, rest, local, frame.translation);
  const euler = {};
  const degrees = [], confidence = [];
  for (const a of table.angles) {
    if (!(a.joint in euler)) {
      const B = table.bases[a.joint];
      euler[a.joint] = eulerXYZ(mul(mul(transpose(B), local[a.joint]), B));
    }
    const deg = a.sign * euler[a.joint][a.component] * 180 / Math.PI;
    const axis = apply(rots[a.parent], a.axis);
    const ray = pos[a.joint];
    const view = Math.abs(axis[0] * ray[0] + axis[1] * ray[1] + axis[2] * ray[2]) / (Math.hypot(...ray) || 1);
    const pinned = a.limits.some((l) => Math.abs(l) >= table.straight_deg && Math.abs(deg - l) < table.at_limit_deg);
    degrees.push(deg);
    confidence.push(Math.min(1, Math.max(0, frame.confidence * view * (pinned ? table.at_limit_factor : 1))));
  }
  return { degrees, confidence };
}

/** The range of one angle over frames [{captureUs, angles}] as angles.py's active_rom takes it:
 * the extremes over the confident values, or, with fewer than 3 of them, over every tracked one
 * and flagged low -> {min: {value, frame}, max: {value, frame}, low}, or null with fewer than 3
 * tracked ("not enough data"). */
export function extremes(list, k, lowBelow) {
  const tracked = list.filter((f) => f.angles && f.angles.degrees);
  const sure = tracked.filter((f) => f.angles.confidence[k] >= lowBelow);
  const low = sure.length < MIN_FRAMES;
  const use = low ? tracked : sure;
  if (use.length < MIN_FRAMES) return null;
  let min = use[0], max = use[0];
  for (const f of use) {
    if (f.angles.degrees[k] < min.angles.degrees[k]) min = f;
    if (f.angles.degrees[k] > max.angles.degrees[k]) max = f;
  }
  return { min: { value: min.angles.degrees[k], frame: min }, max: { value: max.angles.degrees[k], frame: max }, low };
}
