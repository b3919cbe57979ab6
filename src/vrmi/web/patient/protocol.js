// The guided protocol: the steps the clinician picks for the visit (the visit's "protocol",
// a list of step ids), each checked done from the observations guidance.js makes. Pure: a
// run is plain data, and next() returns a new one with what happened.
import { advise, LIMITS } from './guidance.js';
import { FINGER_NAMES } from './landmarks.js';

export const DEFAULT_PROTOCOL = ['palm', 'back', 'fist', 'spread', 'thumb', 'turn'];
const FIST_TIMES = 3;
const TURN_MIN_MS = 1000; // palm to back in less is not slow

// A photo step is done on a frame fit for the texture: the whole open hand, the right side
// to the camera, still and sharp (the advice is 'guideGood' with that want).
const photoStep = (side) => ({
  want: { facing: side, still: true },
  photo: side,
  update: (p, obs) => ({ progress: p, done: obs.hand && obs.open && advise(obs, { facing: side, still: true }) === 'guideGood' }),
});

/** The steps by id: text (strings/en.js key), want (for advise), photo (taken when done),
 * counter (a key taking {count}), start (the progress at the start), update (one observation). */
export const STEPS = {
  palm: { text: 'stepPalm', ...photoStep('palm') },
  back: { text: 'stepBack', ...photoStep('back') },
  fist: {
    text: 'stepFist', counter: 'countFist', want: { facing: null, still: false },
    start: { count: 0, closed: false },
    // One time: a fist seen, then the open hand.
    update: (p, obs) => {
      if (obs.fist && !p.closed) return { progress: { ...p, closed: true }, done: false };
      if (obs.open && p.closed) return { progress: { count: p.count + 1, closed: false }, done: p.count + 1 >= FIST_TIMES };
      return { progress: p, done: false };
    },
  },
  spread: {
    text: 'stepSpread', want: { facing: null, still: false }, start: { seen: 0 },
    // Two frames running, so one misread frame is not enough.
    update: (p, obs) => {
      const seen = obs.open && obs.spread >= LIMITS.spreadDeg ? p.seen + 1 : 0;
      return { progress: { seen }, done: seen >= 2 };
    },
  },
  thumb: {
    text: 'stepThumb', counter: 'countThumb', want: { facing: null, still: false }, start: { touched: [] },
    update: (p, obs) => {
      const touched = FINGER_NAMES.filter((f) => p.touched.includes(f) || (obs.touching || []).includes(f));
      return { progress: { touched, count: touched.length }, done: touched.length === FINGER_NAMES.length };
    },
  },
  turn: {
    text: 'stepTurn', want: { facing: null, still: false }, start: { palmMs: null },
    // The palm, then the back at least TURN_MIN_MS later, never moving fast between.
    update: (p, obs) => {
      if (obs.speed !== null && obs.speed > LIMITS.slowPerS) return { progress: { palmMs: null }, done: false };
      if (obs.facing === 'palm') return { progress: { palmMs: p.palmMs ?? obs.timeMs }, done: false };
      const done = obs.facing === 'back' && p.palmMs !== null && obs.timeMs - p.palmMs >= TURN_MIN_MS;
      return { progress: p, done };
    },
  },
};

/** A new run of the steps ids (the visit's protocol; empty or missing: the default).
 * Unknown ids are left out and listed in run.unknown, so the page can still go on. */
export function startRun(ids) {
  const wanted = Array.isArray(ids) && ids.length ? ids : DEFAULT_PROTOCOL;
  const steps = wanted.filter((id) => Object.hasOwn(STEPS, id));
  const first = steps.length ? STEPS[steps[0]].start ?? {} : {};
  return { steps, index: 0, progress: first, photos: [], unknown: wanted.filter((id) => !Object.hasOwn(STEPS, id)) };
}

/** The current step's definition, or null once every step is done. */
export function currentStep(run) {
  return run.index < run.steps.length ? STEPS[run.steps[run.index]] : null;
}

/** The run after one observation, and the events: {done: id} when a step is done, with
 * {photo: 'palm' | 'back'} for the photo it takes from this frame; {finished: true} after the last. */
export function next(run, obs) {
  const step = currentStep(run);
  if (!step || !obs.hand) return { run, events: [] };
  const { progress, done } = step.update(run.progress, obs);
  if (!done) return { run: { ...run, progress }, events: [] };
  const id = run.steps[run.index];
  const index = run.index + 1;
  const events = [{ done: id, ...(step.photo ? { photo: step.photo } : {}) }];
  if (index === run.steps.length) events.push({ finished: true });
  const following = index < run.steps.length ? STEPS[run.steps[index]].start ?? {} : {};
  const photos = step.photo ? [...run.photos, step.photo] : run.photos;
  return { run: { ...run, index, progress: following, photos }, events };
}

