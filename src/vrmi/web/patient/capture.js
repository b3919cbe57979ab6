// The guided capture: each frame of the camera goes to the detector, is measured (light in the
// frame, sharpness in the hand's box), observed and advised on (guidance.js), moves the
// protocol on (protocol.js), and the hand is drawn over the preview.
import { sendHands } from './live.js';
import { advise, observe } from './guidance.js';
import { grey, cropRect, laplacianVariance, LUMA_WIDTH, meanLuma, SHARPNESS_SIDE } from './image.js';
import { CONNECTIONS, followedHand } from './landmarks.js';
import { detectHands } from './detector.js';
import { currentStep, next } from './protocol.js';

const work = { canvas: null };

function pixelsOf(video, rect, width, height) {
  work.canvas ??= document.createElement('canvas');
  const c = work.canvas;
  c.width = width;
  c.height = height;
  const ctx = c.getContext('2d', { willReadFrequently: true });
  ctx.drawImage(video, rect.sx, rect.sy, rect.sw, rect.sh, 0, 0, width, height);
  return grey(ctx.getImageData(0, 0, width, height).data);
}

/** {width, height, luma, sharpness} of the video's current frame: in the hand's box when
 * there is a hand, else the whole frame. */
export function measure(video, hand) {
  const width = video.videoWidth;
  const height = video.videoHeight;
  if (hand) {
    const box = hand.landmarks.reduce((b, [x, y]) => ({ x0: Math.min(b.x0, x), y0: Math.min(b.y0, y),
      x1: Math.max(b.x1, x), y1: Math.max(b.y1, y) }), { x0: 1, y0: 1, x1: 0, y1: 0 });
    const levels = pixelsOf(video, cropRect(box, width, height), SHARPNESS_SIDE, SHARPNESS_SIDE);
    return { width, height, luma: meanLuma(levels), sharpness: laplacianVariance(levels, SHARPNESS_SIDE, SHARPNESS_SIDE) };
  }
  const h = Math.max(2, Math.round((LUMA_WIDTH * height) / width));
  const levels = pixelsOf(video, { sx: 0, sy: 0, sw: width, sh: height }, LUMA_WIDTH, h);
  return { width, height, luma: meanLuma(levels), sharpness: laplacianVariance(levels, LUMA_WIDTH, h) };
}

/** Draw hands (a hand, a list of them, or null) over the preview: canvas is the overlay, the
 * video's size. */
export function drawHand(canvas, video, hands, good) {
  canvas.width = video.videoWidth;
  canvas.height = video.videoHeight;
  const ctx = canvas.getContext('2d');
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  for (const hand of Array.isArray(hands) ? hands : hands ? [hands] : []) drawOne(ctx, canvas, hand, good);
}

function drawOne(ctx, canvas, hand, good) {
  const pts = hand.landmarks.map(([x, y]) => [x * canvas.width, y * canvas.height]);
  const unit = Math.max(2, canvas.width / 160);
  ctx.strokeStyle = good ? '#3ddc84' : '#ffb020';
  ctx.lineWidth = unit;
  ctx.beginPath();
  for (const [a, b] of CONNECTIONS) { ctx.moveTo(...pts[a]); ctx.lineTo(...pts[b]); }
  ctx.stroke();
  ctx.fillStyle = '#ffffff';
  for (const [x, y] of pts) { ctx.beginPath(); ctx.arc(x, y, unit * 1.4, 0, 2 * Math.PI); ctx.fill(); }
}

/** The video's current frame at its full size, in a canvas of its own. */
export function frameCanvas(video) {
  const c = document.createElement('canvas');
  c.width = video.videoWidth;
  c.height = video.videoHeight;
  c.getContext('2d').drawImage(video, 0, 0);
  return c;
}

/** A canvas as a JPEG Blob. */
export const jpegOf = (canvas) => new Promise((resolve) => { canvas.toBlob(resolve, 'image/jpeg', 0.92); });

const photo = (video) => jpegOf(frameCanvas(video));

/** One frame through the detector, the guidance and the protocol; -> the protocol's events. */
export async function captureFrame(state, video, overlay) {
  const c = state.capture;
  const t0 = performance.now();
  const hands = await detectHands(state.detector, video);
  sendHands(state.link, hands, video.videoWidth, video.videoHeight);
  const hand = followedHand(hands, c.last, video.videoWidth, video.videoHeight);
  c.detectMs.push(performance.now() - t0);
  c.detections += 1;
  const obs = observe(hand, measure(video, hand), t0, c.last);
  const step = currentStep(c.run);
  c.advice = advise(obs, step ? step.want : undefined);
  c.last = obs;
  const { run, events } = next(c.run, obs);
  c.run = run;
  for (const e of events) if (e.photo) c.photos[e.photo] = await photo(video);
  drawHand(overlay, video, hands, c.advice === 'guideGood');
  return events;
}
