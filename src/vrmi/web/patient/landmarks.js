// The hand's geometry from MediaPipe's 21 landmarks (0 the wrist; 1-4 thumb, 5-8 index,
// 9-12 middle, 13-16 ring, 17-20 little finger, base to tip). Pure functions of plain arrays
// [[x, y, z], ...]: image landmarks are normalised to the frame, world ones in metres.

export const WRIST = 0;
export const THUMB_TIP = 4;
// The four fingers' joints, base (MCP) to tip.
export const FINGERS = {
  index: [5, 6, 7, 8],
  middle: [9, 10, 11, 12],
  ring: [13, 14, 15, 16],
  little: [17, 18, 19, 20],
};
export const FINGER_NAMES = Object.keys(FINGERS);
// The skeleton drawn over the preview: each finger from the wrist, and the palm's edge.
export const CONNECTIONS = [
  [0, 1], [1, 2], [2, 3], [3, 4],
  ...FINGER_NAMES.flatMap((f) => { const [a, b, c, d] = FINGERS[f]; return [[a, b], [b, c], [c, d]]; }),
  [0, 5], [5, 9], [9, 13], [13, 17], [0, 17],
];

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const norm = (a) => Math.sqrt(dot(a, a));
const dist = (a, b) => norm(sub(a, b));

/** The angle in degrees between vectors a and b (0 when either is null-length). */
function angle(a, b) {
  const n = norm(a) * norm(b);
  return n > 0 ? (Math.acos(Math.max(-1, Math.min(1, dot(a, b) / n))) * 180) / Math.PI : 0;
}

/** Normalised image landmarks in pixels (z scaled as x is, as MediaPipe defines it). */
export function toPixels(landmarks, width, height) {
  return landmarks.map(([x, y, z]) => [x * width, y * height, z * width]);
}

/** Which hand the person holds up, from MediaPipe's label. The model names the hand as if
 * the image were mirrored (a selfie); the page gives it raw frames, so the label is swapped. */
export function handSide(label, mirrored = false) {
  const right = label === 'Right';
  return right === mirrored ? 'right' : 'left';
}

/** Bending at each joint of each finger, summed, in degrees: about 0 straight, 200+ a fist.
 * points: world landmarks (metres), or pixels from toPixels. */
export function fingerCurls(points) {
  const curls = {};
  for (const name of FINGER_NAMES) {
    const chain = [points[WRIST], ...FINGERS[name].map((i) => points[i])];
    let total = 0;
    for (let j = 1; j < chain.length - 1; j++) total += angle(sub(chain[j], chain[j - 1]), sub(chain[j + 1], chain[j]));
    curls[name] = total;
  }
  return curls;
}

/** The palm's size: wrist to the middle finger's base, the unit for distances on the hand. */
export function palmSize(points) {
  return dist(points[WRIST], points[FINGERS.middle[0]]);
}

/** The thumb tip's distance to each fingertip, over the palm's size. */
export function thumbDistances(points) {
  const unit = palmSize(points) || 1;
  return Object.fromEntries(FINGER_NAMES.map((f) => [f, dist(points[THUMB_TIP], points[FINGERS[f][3]]) / unit]));
}

/** The angle in degrees between the index and the little finger (base to tip): the spread. */
export function spreadAngle(points) {
  const dir = (f) => sub(points[FINGERS[f][3]], points[FINGERS[f][0]]);
  return angle(dir('index'), dir('little'));
}

/** Which side of the hand faces the camera: 'palm', 'back', or 'edge' when it is side on.
 * From the palm's triangle (wrist, index base, little finger base) in the image: its winding
 * is the sign of the palm normal's depth, flipped for the left hand. pixels: toPixels's. */
export function facing(pixels, side) {
  const a = sub(pixels[FINGERS.index[0]], pixels[WRIST]);
  const b = sub(pixels[FINGERS.little[0]], pixels[WRIST]);
  const n = Math.hypot(a[0], a[1]) * Math.hypot(b[0], b[1]);
  const sine = n > 0 ? (a[0] * b[1] - a[1] * b[0]) / n : 0;
  if (Math.abs(sine) < 0.15) return 'edge';
  // A right hand's palm towards the camera winds clockwise on screen (y down): sine < 0.
  return (sine < 0) === (side === 'right') ? 'palm' : 'back';
}

/** The landmarks' bounding box, normalised: {x0, y0, x1, y1}. */
export function handBox(landmarks) {
  const xs = landmarks.map((p) => p[0]);
  const ys = landmarks.map((p) => p[1]);
  return { x0: Math.min(...xs), y0: Math.min(...ys), x1: Math.max(...xs), y1: Math.max(...ys) };
}

/** How far the hand moved between two frames: the landmarks' mean shift over the palm's size
 * (pixels from toPixels, both frames the same size). */
export function motion(before, after) {
  const unit = palmSize(after) || 1;
  let total = 0;
  for (let i = 0; i < after.length; i++) total += Math.hypot(after[i][0] - before[i][0], after[i][1] - before[i][1]);
  return total / after.length / unit;
}

/** The landmarks message (wire.js encodeLandmarks's) of one frame's hands (detector.js's
 * list; the first two with world landmarks go, the first of them first) of a width x height
 * frame. MediaPipe labels an unmirrored frame as if mirrored (handSide). */
export function landmarksMessage(hands, width, height, seq, captureUs) {
  const [first, second] = hands.filter((h) => h && h.world && h.world.length === 21).slice(0, 2)
    .map((h) => ({ score: h.score, side: handSide(h.label), image: h.landmarks.map(([x, y]) => [x, y]), world: h.world }));
  return { seq, captureUs, width, height, score: first ? first.score : 0, side: first ? first.side : 'right',
    image: first ? first.image : null, world: first ? first.world : null, second: second ?? null };
}

/** The hand the guidance follows among a frame's hands (detector.js's list) of a width x height
 * frame: the one nearest the last observation's hand (previous: guidance.js's, its pixels), so
 * that with both hands in view the steps watch one hand, not whichever MediaPipe lists first;
 * the first when none was seen before; null when there is none. */
export function followedHand(hands, previous, width, height) {
  if (hands.length < 2 || !previous || !previous.hand) return hands[0] ?? null;
  const away = (h) => motion(previous.pixels, toPixels(h.landmarks, width, height));
  return hands.reduce((a, b) => (away(b) < away(a) ? b : a));
}
