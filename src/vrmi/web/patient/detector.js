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

/** Load and start the detector into state.detector (once; later calls wait for the first). */
export function loadDetector(detector) {
  detector.loading ??= (async () => {
    if (!window.Hands) await loadScript(`${BASE}hands.js`);
    const hands = new window.Hands({ locateFile: (file) => `${BASE}${file}` });
    hands.setOptions({ maxNumHands: 1, modelComplexity: 1, minDetectionConfidence: 0.5, minTrackingConfidence: 0.5 });
    hands.onResults((results) => { detector.latest = results; });
    await hands.initialize();
    detector.hands = hands;
  })();
  return detector.loading;
}

/** The first hand in the frame of source (a video element): {landmarks, world, label, score} as
 * plain [x, y, z] arrays, or null. */
export async function detect(detector, source) {
  detector.latest = null;
  await detector.hands.send({ image: source });
  const r = detector.latest;
  if (!r || !r.multiHandLandmarks || !r.multiHandLandmarks.length) return null;
  const plain = (list) => (list || []).map((p) => [p.x, p.y, p.z]);
  return {
    landmarks: plain(r.multiHandLandmarks[0]),
    world: plain(r.multiHandWorldLandmarks && r.multiHandWorldLandmarks[0]),
    label: r.multiHandedness && r.multiHandedness[0] ? r.multiHandedness[0].label : 'Right',
    score: r.multiHandedness && r.multiHandedness[0] ? r.multiHandedness[0].score : 0,
  };
}
