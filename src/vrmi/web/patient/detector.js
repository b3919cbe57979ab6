// Hand landmarks in the page: MediaPipe Hands (npm @mediapipe/hands, a classic script that
// defines window.Hands) and its model files, all served by the clinic's server at /mediapipe/,
// nothing fetched from elsewhere. Loaded only after consent (about 20 MB).
const BASE = '/mediapipe/';

/** Load a classic script (one that defines a global) from the server. */
export function loadScript(src) {
  return new Promise((resolve, reject) => {
    const script = document.createElement('script');
    script.src = src;
    script.onload = resolve;
    script.onerror = () => reject(new Error(`could not load ${src}`));
    document.head.append(script);
  });
}

/** Load and start the detector into state.detector (once; later calls wait for the first).
 * Room for two hands: the doctor sees both when both are in view (#19 item 5). */
export function loadDetector(detector) {
  detector.loading ??= (async () => {
    if (!window.Hands) await loadScript(`${BASE}hands.js`);
    const hands = new window.Hands({ locateFile: (file) => `${BASE}${file}` });
    hands.setOptions({ maxNumHands: 2, modelComplexity: 1, minDetectionConfidence: 0.5, minTrackingConfidence: 0.5 });
    hands.onResults((results) => { detector.latest = results; });
    await hands.initialize();
    detector.hands = hands;
  })();
  return detector.loading;
}

const plain = (list) => (list || []).map((p) => [p.x, p.y, p.z]);

/** MediaPipe's results -> its hands, the most confident first: [{landmarks, world, label,
 * score}] as plain [x, y, z] arrays ([] when none). */
export function handsOf(results) {
  if (!results || !results.multiHandLandmarks) return [];
  return results.multiHandLandmarks.map((landmarks, i) => {
    const handedness = results.multiHandedness && results.multiHandedness[i];
    return {
      landmarks: plain(landmarks),
      world: plain(results.multiHandWorldLandmarks && results.multiHandWorldLandmarks[i]),
      label: handedness ? handedness.label : 'Right',
      score: handedness ? handedness.score : 0,
    };
  });
}

/** The hands in the frame of source (a video element or a canvas): handsOf's list. */
export async function detectHands(detector, source) {
  detector.latest = null;
  await detector.hands.send({ image: source });
  return handsOf(detector.latest);
}

/** The first hand in the frame of source: handsOf's first, or null. */
export async function detect(detector, source) {
  return (await detectHands(detector, source))[0] ?? null;
}
