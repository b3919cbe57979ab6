// The patient page's state: one object, made here, that main.js passes to every module's
// functions. The modules themselves hold constants only.

/** language: strings.js's code for the browser's languages (the visit may change it). */
export function createState(language) {
  return {
    language,
    screen: 'loading',
    // From the server (visit.js): the visit and this device's credential for it.
    visit: null, device: null, errorKey: null,
    // facing: 'user' (front) or 'environment' (back); count: the cameras the browser lists.
    camera: { stream: null, facing: 'user', count: 0, problem: null },
    // MediaPipe Hands (detector.js): the solution object and its latest results.
    detector: { hands: null, latest: null, loading: null },
    // The guided capture: the protocol's run, the last observation and advice, the photos
    // taken (blobs by side) and per-detection timings (ms) for the tests and the bench.
    // record: the video being recorded (recording.js), null when the browser cannot;
    // recordFailed: it recorded nothing (to be recorded again); videoBytes: what it gave.
    capture: { running: false, run: null, last: null, advice: null, notice: null, detections: 0,
      detectMs: [], photos: {}, photoUrls: [], finished: false, record: null, taken: [],
      recordFailed: false, videoBytes: null },
    // Sending to the clinic (send.js): phase 'idle', 'sending', 'waiting' (the connection was
    // lost, it retries), 'done', 'failed' or 'deleted'; bytes of the items before this one
    // and of this one; what was sent (kind, size, SHA-256) for the tests.
    // live: the tus upload under way; urlKnown: resolves once the server has made it.
    send: { phase: 'idle', total: 0, doneBytes: 0, current: 0, live: null, urlKnown: null, items: [],
      error: null, onChange: () => {} },
    // Live to the doctor (live.js): the socket the landmarks go over, the server clock's
    // offset from ours (us) by pings, the next frame's number, the doctors watching.
    link: { ws: null, offsetUs: 0, seq: 0, rttUs: null, timer: null, viewers: 0 },
    // The hand's length: mm, and where it comes from: 'user-hand-length' (typed), 'card',
    // 'model-average' or 'no-card' (the card not found: the average); lengthWaiters: what
    // waits for it (the video's sending).
    length: { mm: null, source: null }, lengthWaiters: [],
    // The card calibration (card.js): the camera loop running, the hand in its last frame, a
    // photo asked for, the server's answer.
    card: { running: false, hand: null, want: false, answer: null },
    // The clinic's processing (jobs.js): the visit's jobs before this recording's, their count
    // at the last poll, this recording's job and its strings key, the poll's timer.
    job: { before: 0, count: 0, last: null, key: null, timer: null },
    // The done screen's words for what was taken (doneBoth, donePalm, ...).
    doneKey: null,
  };
}
