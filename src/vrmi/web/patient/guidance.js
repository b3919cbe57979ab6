// What the page tells the patient while they move: from one frame's detection and light and
// sharpness measures, an observation (plain data), then the one piece of advice that matters
// most. Pure functions, tested in node on real landmarks (tests/js/patient_modules.test.mjs).
import { facing, fingerCurls, FINGER_NAMES, handBox, handSide, motion, spreadAngle, thumbDistances, toPixels }
  from './landmarks.js';

export const LIMITS = {
  darkLuma: 40, // mean grey level (0-255) of the hand's box, or the frame without a hand
  blurVariance: 10, // Laplacian variance of the hand's box at image.js's SHARPNESS_SIDE
  farBox: 0.2, // the hand box's longer side over the frame's shorter side
  closeBox: 0.9,
  stillPerS: 0.3, // palm sizes a second: slower is still
  slowPerS: 2.5, // palm sizes a second: slower is a slow turn
  openCurl: 110, // degrees of bending, summed over a finger's joints: below, straight
  fistCurl: 160, // above, curled
  spreadDeg: 35, // between the index and the little finger
  touch: 0.3, // thumb tip to fingertip, over the palm's size
};

/** One frame, observed.
 * hand: {landmarks, world, label} (MediaPipe's, as plain [x, y, z] arrays) or null;
 * image: {width, height, luma, sharpness} (the frame's size; luma and sharpness from image.js
 * over the hand's box, or the frame when there is no hand); timeMs: the frame's time;
 * previous: the observation before, or null. */
export function observe(hand, image, timeMs, previous = null) {
  const base = { timeMs, luma: image.luma, sharpness: image.sharpness, hand: false };
  if (!hand) return base;
  const pixels = toPixels(hand.landmarks, image.width, image.height);
  const shape = hand.world && hand.world.length === 21 ? hand.world : pixels;
  const side = handSide(hand.label);
  const box = handBox(hand.landmarks);
  const size = Math.max((box.x1 - box.x0) * image.width, (box.y1 - box.y0) * image.height)
    / Math.min(image.width, image.height);
  const curls = fingerCurls(shape);
  const curlValues = FINGER_NAMES.map((f) => curls[f]);
  const touches = thumbDistances(shape);
  // The fingertip nearest the thumb's, if near enough: with the fingers together a thumb on one
  // tip is near its neighbours too.
  const nearest = FINGER_NAMES.reduce((a, b) => (touches[b] < touches[a] ? b : a));
  const dt = previous && previous.hand ? (timeMs - previous.timeMs) / 1000 : 0;
  return {
    ...base, hand: true, pixels, side, box, size, curls,
    facing: facing(pixels, side),
    open: curlValues.every((c) => c < LIMITS.openCurl),
    fist: curlValues.every((c) => c > LIMITS.fistCurl),
    spread: spreadAngle(shape),
    touching: touches[nearest] < LIMITS.touch ? [nearest] : [],
    speed: dt > 0 ? motion(previous.pixels, pixels) / dt : null,
  };
}

/** The advice for an observation, as a string key (strings/en.js: guide*):
 * want: what the current step needs, {facing: 'palm' | 'back' | null, still: boolean}. */
export function advise(obs, want = { facing: null, still: false }) {
  if (obs.luma < LIMITS.darkLuma) return 'guideDark';
  if (!obs.hand) return 'guideNoHand';
  if (obs.size < LIMITS.farBox) return 'guideFar';
  if (obs.size > LIMITS.closeBox) return 'guideClose';
  if (obs.sharpness < LIMITS.blurVariance) return 'guideBlurry';
  if (want.facing && obs.facing !== want.facing) return want.facing === 'back' ? 'guideShowBack' : 'guideShowPalm';
  if (want.still && !isStill(obs)) return 'guideStill';
  return 'guideGood';
}

/** Whether the hand has stayed put since the frame before (unknown on a first frame: no). */
export function isStill(obs) {
  return obs.hand && obs.speed !== null && obs.speed < LIMITS.stillPerS;
}
