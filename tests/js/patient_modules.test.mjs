// node --test tests/js/patient_modules.test.mjs: the patient page's pure modules (landmarks,
// image, guidance, protocol, strings, visit) on real hands: fixtures/hand_landmarks.json is
// MediaPipe Hands run on frames of the shared test videos and photos (make_hand_landmarks.py).
import assert from 'node:assert/strict';
import fs from 'node:fs';
import { test } from 'node:test';

import { advise, LIMITS, observe } from '../../src/vrmi/web/patient/guidance.js';
import { grey, laplacianVariance, meanLuma } from '../../src/vrmi/web/patient/image.js';
import { facing, followedHand, handSide, landmarksMessage, toPixels } from '../../src/vrmi/web/patient/landmarks.js';
import { handsOf } from '../../src/vrmi/web/patient/detector.js';
import { encodeLandmarks } from '../../src/vrmi/web/wire.js';
import { DEFAULT_PROTOCOL, next, startRun } from '../../src/vrmi/web/patient/protocol.js';
import { pickRecorderType, recordedNothing, RECORDER_TYPES } from '../../src/vrmi/web/patient/recording.js';
import { percentOf, retryable } from '../../src/vrmi/web/patient/send.js';
import { pickLanguage, TABLES, translate } from '../../src/vrmi/web/patient/strings.js';
import { errorKey, parseFragment } from '../../src/vrmi/web/patient/visit.js';
import { cardProblemKey } from '../../src/vrmi/web/patient/card.js';
import { jobOf, jobStatus } from '../../src/vrmi/web/patient/jobs.js';

const FIXTURE = JSON.parse(fs.readFileSync(new URL('./fixtures/hand_landmarks.json', import.meta.url)));
const LIT = { luma: 150, sharpness: 100 };

/** The observation of fixture frame name (its first hand), lit and sharp unless image says. */
function seen(name, timeMs = 0, previous = null, image = {}) {
  const f = FIXTURE[name];
  return observe(f.hands[0] || null, { width: f.width, height: f.height, ...LIT, ...image }, timeMs, previous);
}

/** The fixture's hand seen from the other side: x mirrored, the label kept (a right hand
 * whose palm faced the camera now shows its back). */
function turned(name) {
  const f = FIXTURE[name];
  const h = f.hands[0];
  const flip = (pts) => pts.map(([x, y, z]) => [1 - x, y, z]);
  return { ...f, hands: [{ ...h, landmarks: flip(h.landmarks), world: h.world.map(([x, y, z]) => [-x, y, z]) }] };
}

test('a fist is a fist, an open hand open, on real frames', () => {
  for (const name of ['fist', 'thumb_up']) {
    const o = seen(name);
    assert.ok(o.fist && !o.open, `${name}: ${JSON.stringify(o.curls)}`);
  }
  for (const name of ['open_palm', 'back_of_hand', 'four', 'far']) {
    const o = seen(name);
    assert.ok(o.open && !o.fist, `${name}: ${JSON.stringify(o.curls)}`);
  }
});

test('the side facing the camera and which hand it is', () => {
  // The model names hands as in a mirror; the page's frames are raw: a right hand reads 'Left'.
  assert.equal(handSide('Left'), 'right');
  assert.equal(handSide('Left', true), 'left');
  assert.equal(seen('open_palm').side, 'right');
  assert.equal(seen('open_palm').facing, 'palm');
  assert.equal(seen('far').facing, 'palm');
  assert.equal(seen('back_of_hand').facing, 'back');
  const f = turned('open_palm');
  assert.equal(facing(toPixels(f.hands[0].landmarks, f.width, f.height), 'right'), 'back');
});

test('fingers spread, and the thumb on a fingertip', () => {
  assert.ok(seen('four').spread >= LIMITS.spreadDeg && seen('open_palm').spread < LIMITS.spreadDeg);
  assert.deepEqual(seen('open_palm').touching, []);
  // The open palm with its thumb tip moved onto the ring finger's tip.
  const f = structuredClone(FIXTURE.open_palm);
  for (const key of ['landmarks', 'world']) f.hands[0][key][4] = [...f.hands[0][key][16]];
  const o = observe(f.hands[0], { width: f.width, height: f.height, ...LIT }, 0);
  assert.deepEqual(o.touching, ['ring']);
});

test('advice: no hand, far, close, dark, blurry, the wrong side, hold still', () => {
  assert.equal(advise(seen('no_hand')), 'guideNoHand');
  assert.equal(advise(seen('no_hand', 0, null, { luma: 12 })), 'guideDark');
  assert.equal(advise(seen('far')), 'guideFar');
  assert.equal(advise(seen('open_palm')), 'guideGood');
  assert.equal(advise({ ...seen('open_palm'), size: 0.95 }), 'guideClose');
  assert.equal(advise(seen('open_palm', 0, null, { sharpness: 3 })), 'guideBlurry');
  assert.equal(advise(seen('open_palm'), { facing: 'back', still: false }), 'guideShowBack');
  assert.equal(advise(seen('back_of_hand'), { facing: 'palm', still: false }), 'guideShowPalm');
  // Still: the same hand 0.2 s later (real frames) moved little; an 80 ms jump to the far
  // hand's place did not.
  const first = seen('open_palm', 0);
  const want = { facing: 'palm', still: true };
  assert.equal(advise(first, want), 'guideStill'); // one frame: not known yet
  assert.equal(advise(seen('open_palm_later', 200, first), want), 'guideGood');
  const jump = observe(FIXTURE.four.hands[0], { width: 640, height: 360, ...LIT }, 80, first);
  assert.ok(jump.speed > LIMITS.stillPerS);
});

/** A width x height RGBA image: a checkerboard of cells px wide between levels lo and hi,
 * box-blurred radius times. */
function checker(width, height, cell, lo, hi, radius = 0) {
  let g = new Float32Array(width * height);
  for (let y = 0; y < height; y++) for (let x = 0; x < width; x++) g[y * width + x] = ((x / cell | 0) + (y / cell | 0)) % 2 ? hi : lo;
  for (let r = 0; r < radius; r++) {
    const out = new Float32Array(g.length);
    for (let y = 0; y < height; y++) {
      for (let x = 0; x < width; x++) {
        let s = 0; let n = 0;
        for (let dy = -1; dy <= 1; dy++) for (let dx = -1; dx <= 1; dx++) {
          const xx = x + dx; const yy = y + dy;
          if (xx >= 0 && yy >= 0 && xx < width && yy < height) { s += g[yy * width + xx]; n++; }
        }
        out[y * width + x] = s / n;
      }
    }
    g = out;
  }
  const rgba = new Uint8ClampedArray(width * height * 4);
  g.forEach((v, i) => { rgba.set([v, v, v, 255], 4 * i); });
  return rgba;
}

test('light and sharpness on made images', () => {
  const sharp = grey(checker(96, 96, 8, 60, 200));
  const blurred = grey(checker(96, 96, 8, 60, 200, 20));
  const dark = grey(checker(64, 36, 8, 5, 30));
  assert.ok(Math.abs(meanLuma(sharp) - 130) < 1);
  assert.ok(meanLuma(dark) < LIMITS.darkLuma && meanLuma(sharp) > LIMITS.darkLuma);
  assert.ok(laplacianVariance(sharp, 96, 96) > LIMITS.blurVariance * 10, `${laplacianVariance(sharp, 96, 96)}`);
  assert.ok(laplacianVariance(blurred, 96, 96) < LIMITS.blurVariance, `${laplacianVariance(blurred, 96, 96)}`);
  assert.equal(laplacianVariance(grey(checker(96, 96, 8, 90, 90)), 96, 96), 0);
});

test('the protocol: each step done by the hand doing it, photos taken on fit frames', () => {
  let run = startRun([]);
  assert.deepEqual(run.steps, DEFAULT_PROTOCOL);
  const feed = (obs) => { const r = next(run, obs); run = r.run; return r.events; };
  // palm: a moving first frame is not enough, the still one after takes the photo.
  const first = seen('open_palm', 0);
  assert.deepEqual(feed(first), []);
  assert.deepEqual(feed(seen('open_palm_later', 200, first)), [{ done: 'palm', photo: 'palm' }]);
  // back: the palm does not do, the back (still) does.
  const b0 = seen('back_of_hand', 400);
  assert.deepEqual(feed(seen('open_palm', 300)), []);
  assert.deepEqual(feed(b0), []);
  assert.deepEqual(feed(seen('back_of_hand', 600, b0)), [{ done: 'back', photo: 'back' }]);
  // fist: three times closed then open.
  for (let i = 0; i < 3; i++) {
    assert.deepEqual(feed(seen('open_palm', 0)), []);
    const events = [feed(seen('fist', 0)), feed(seen('open_palm', 0))].flat();
    assert.deepEqual(events, i < 2 ? [] : [{ done: 'fist' }]);
    assert.equal(run.progress.count ?? 3, i + 1);
  }
  // spread: the spread hand twice; the fingers together reset it.
  assert.deepEqual([feed(seen('four')), feed(seen('open_palm')), feed(seen('four'))].flat(), []);
  assert.deepEqual(feed(seen('four')), [{ done: 'spread' }]);
  assert.equal(run.steps[run.index], 'thumb');
  for (const [i, finger] of ['index', 'middle', 'ring', 'little'].entries()) {
    const events = feed({ ...seen('open_palm'), touching: [finger] });
    assert.deepEqual(events, i < 3 ? [] : [{ done: 'thumb' }]);
  }
  // turn: the palm, then the back too soon, then the back a second later.
  assert.deepEqual(feed(seen('open_palm', 10_000)), []);
  assert.deepEqual(feed(seen('back_of_hand', 10_400)), []);
  assert.deepEqual(feed(seen('back_of_hand', 11_200)), [{ done: 'turn' }, { finished: true }]);
  assert.deepEqual(run.photos, ['palm', 'back']);
  assert.deepEqual(next(run, seen('open_palm')).events, []);
});

test('a protocol with unknown steps keeps the known ones', () => {
  const run = startRun(['spread', 'juggle', 'fist']);
  assert.deepEqual(run.steps, ['spread', 'fist']);
  assert.deepEqual(run.unknown, ['juggle']);
});

test('strings: the browser language, English for what a table lacks', () => {
  assert.equal(pickLanguage(['fr-CA', 'en-US']), 'fr');
  assert.equal(pickLanguage(['ja', 'de']), 'en');
  assert.equal(translate('fr', 'consentFor', { clinic: 'Clinique A', clinician: 'Dr B' }),
    'Clinique A vous demande de filmer votre main pour Dr B.');
  assert.equal(translate('fr', 'codeTitle'), TABLES.en.codeTitle);
  for (const key of Object.keys(TABLES.fr)) assert.ok(Object.hasOwn(TABLES.en, key), key);
  assert.throws(() => translate('en', 'noSuchKey'), /noSuchKey/);
});

test('the invitation link and the server\'s refusals', () => {
  assert.deepEqual(parseFragment('#invite=S3cr-t_&fp=ab:cd'), { invite: 'S3cr-t_', code: null, visit: null });
  assert.deepEqual(parseFragment('#visit=v1'), { invite: null, code: null, visit: 'v1' });
  assert.deepEqual(parseFragment(''), { invite: null, code: null, visit: null });
  assert.equal(errorKey(409), 'errorUsed');
  assert.equal(errorKey(401), 'errorExpired');
  assert.equal(errorKey(403), 'errorRevoked');
  assert.equal(errorKey(404), 'errorUnknown');
  assert.equal(errorKey(0), 'errorOffline');
  assert.equal(errorKey(500), 'errorServer');
});

test('the recorder takes the first codec the browser offers; Safari gets MP4', () => {
  assert.equal(pickRecorderType(() => true), 'video/webm;codecs=vp9');
  assert.equal(pickRecorderType((t) => t !== 'video/webm;codecs=vp9'), 'video/webm;codecs=vp8');
  assert.equal(pickRecorderType((t) => t === 'video/mp4'), 'video/mp4');
  assert.equal(pickRecorderType(() => false), null);
  assert.equal(RECORDER_TYPES.length, 4);
});

test('a recorder that gave no video is recorded again; a browser with none is not asked to', () => {
  const rec = { recorder: {}, parts: [], type: 'video/webm', error: null };
  assert.equal(recordedNothing(rec, new Blob([])), true); // ran, gave 0 bytes
  assert.equal(recordedNothing(rec, null), true);
  assert.equal(recordedNothing(rec, new Blob([new Uint8Array(10)])), false);
  assert.equal(recordedNothing(null, null), false); // no MediaRecorder: the photos alone go
});

test('sending: the percentage over every item, and what is tried again', () => {
  assert.equal(percentOf({ total: 0, doneBytes: 0, current: 0 }), 0);
  assert.equal(percentOf({ total: 1000, doneBytes: 200, current: 253 }), 45);
  assert.equal(percentOf({ total: 1000, doneBytes: 1000, current: 0 }), 100);
  for (const status of [0, 409, 423, 500, 503]) assert.equal(retryable(status), true, status);
  for (const status of [401, 403, 404, 413, 415]) assert.equal(retryable(status), false, status);
  assert.match(translate('en', 'sendProgress', { percent: 45 }), /Sending to the clinic… 45 %/);
});

test('the clinic\'s processing as the patient is told it, and the card\'s answers', () => {
  const jobs = [{ state: 'failed', progress: 0.2, reason: 'too_dark', error: 'x' },
    { state: 'processing', progress: 0.407, reason: null, error: null }];
  assert.equal(jobOf(jobs, 2), null); // this recording's job not made yet: received
  assert.equal(jobOf(jobs, 1), jobs[1]);
  assert.equal(jobStatus(null).key, 'jobReceived');
  assert.deepEqual(jobStatus(jobs[1]), { key: 'jobProcessing', vars: { percent: 40 }, reasonKey: null, again: false, final: false });
  assert.equal(translate('en', 'jobProcessing', jobStatus(jobs[1]).vars), 'Processing: 40 %');
  const dark = jobStatus(jobs[0]);
  assert.deepEqual([dark.key, dark.reasonKey, dark.again, dark.final], ['jobFailedAgain', 'reason_too_dark', true, true]);
  assert.match(translate('fr', dark.key, { reason: translate('fr', dark.reasonKey) }), /^Échec : l'enregistrement est trop sombre.*enregistrer à nouveau\.$/);
  const crashed = jobStatus({ state: 'failed', progress: 0, reason: 'crashed', error: 'x' });
  assert.deepEqual([crashed.key, crashed.again], ['jobFailed', false]); // kept: the clinic looks at it
  assert.equal(jobStatus({ state: 'ready', progress: 1 }).key, 'jobReady');
  assert.equal(cardProblemKey({ found: false, reason: 'no_card' }), 'cardNone');
  assert.equal(cardProblemKey({ found: false, reason: 'not_a_hand_length' }), 'cardNotHand');
  assert.equal(cardProblemKey({ found: false, status: 0 }), 'cardOffline');
  assert.equal(cardProblemKey({ found: false, status: 415 }), 'cardRefused');
  for (const key of Object.keys(TABLES.en)) assert.ok(Object.hasOwn(TABLES.fr, key) || !/^(card|job|reason_|done|length)/.test(key), key);
});

// MediaPipe's results as its JavaScript solution gives them: {x, y, z} points, one list a hand.
function results(hands) {
  const points = (list) => list.map(([x, y, z]) => ({ x, y, z }));
  return { multiHandLandmarks: hands.map((h) => points(h.landmarks)), multiHandWorldLandmarks: hands.map((h) => points(h.world)),
    multiHandedness: hands.map((h) => ({ label: h.label, score: h.score })) };
}

test('both hands of a frame go to the server, each with its side, the one-hand message as before', () => {
  const f = FIXTURE.open_palm;
  const palm = f.hands[0];
  // Its mirror twin beside it: the other side (MediaPipe labels a mirrored hand the other way).
  const twin = { ...turned('open_palm').hands[0], label: palm.label === 'Left' ? 'Right' : 'Left', score: 0.8 };
  const hands = handsOf(results([palm, twin]));
  assert.equal(hands.length, 2);
  assert.deepEqual(hands.map((h) => h.label), [palm.label, twin.label]);
  assert.deepEqual(hands[1].world, twin.world);
  assert.deepEqual(handsOf(null), []);
  assert.deepEqual(handsOf(results([])), []);
  const two = landmarksMessage(hands, f.width, f.height, 7, 1e15);
  // An unmirrored frame: MediaPipe's "Left" is a right hand.
  assert.equal(two.side, handSide(palm.label));
  assert.equal(two.second.side, handSide(twin.label));
  assert.notEqual(two.side, two.second.side);
  assert.deepEqual(two.second.image, twin.landmarks.map(([x, y]) => [x, y]));
  assert.equal(encodeLandmarks(two).byteLength, 868);
  // One hand: 444 bytes as before; none: 24; a hand without world landmarks is not sent, a third is left out.
  const one = landmarksMessage(hands.slice(0, 1), f.width, f.height, 8, 1e15);
  assert.equal(one.second, null);
  assert.equal(encodeLandmarks(one).byteLength, 444);
  assert.equal(encodeLandmarks(landmarksMessage([], f.width, f.height, 9, 1e15)).byteLength, 24);
  const noWorld = { ...hands[0], world: [] };
  assert.equal(landmarksMessage([noWorld, hands[1]], f.width, f.height, 10, 1e15).second, null);
  assert.equal(landmarksMessage([...hands, hands[0]], f.width, f.height, 11, 1e15).second.side, two.second.side);
  const bytes = new Uint8Array(encodeLandmarks(two));
  assert.deepEqual([bytes[2], bytes[445]], [3, two.second.side === 'left' ? 1 : 0]);
});

test('with both hands in view the guidance follows the one it watched, whichever MediaPipe lists first', () => {
  const f = FIXTURE.open_palm;
  const palm = f.hands[0];
  const twin = turned('open_palm').hands[0];
  assert.equal(followedHand([], null, f.width, f.height), null);
  assert.equal(followedHand([twin, palm], null, f.width, f.height), twin); // nothing seen before: the first
  const watched = seen('open_palm');
  assert.equal(followedHand([twin, palm], watched, f.width, f.height), palm);
  assert.equal(followedHand([palm, twin], watched, f.width, f.height), palm);
  const watchedTwin = observe(twin, { width: f.width, height: f.height, ...LIT }, 0, null);
  assert.equal(followedHand([palm, twin], watchedTwin, f.width, f.height), twin);
});
