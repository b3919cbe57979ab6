// Light and sharpness from small grey images. Pure functions of plain arrays: the page draws
// the frame (or the hand's box in it) into a small canvas and passes its RGBA pixels.

// Side of the square the hand's box is resampled to before sharpness is measured, so the
// measure does not depend on how big the hand is in the frame.
export const SHARPNESS_SIDE = 96;
// The whole frame's size for its mean light.
export const LUMA_WIDTH = 64;

/** Grey levels (0-255, Rec. 601 luma) of RGBA pixels (e.g. ImageData.data). */
export function grey(rgba) {
  const out = new Float32Array(rgba.length / 4);
  for (let i = 0; i < out.length; i++) {
    out[i] = 0.299 * rgba[4 * i] + 0.587 * rgba[4 * i + 1] + 0.114 * rgba[4 * i + 2];
  }
  return out;
}

/** The mean of grey levels. */
export function meanLuma(levels) {
  let total = 0;
  for (const v of levels) total += v;
  return levels.length ? total / levels.length : 0;
}

/** The variance of the 4-neighbour Laplacian over a width x height grey image: low when
 * blurred (edges smeared), high when sharp. */
export function laplacianVariance(levels, width, height) {
  let sum = 0;
  let sumSq = 0;
  let n = 0;
  for (let y = 1; y < height - 1; y++) {
    for (let x = 1; x < width - 1; x++) {
      const i = y * width + x;
      const v = levels[i - 1] + levels[i + 1] + levels[i - width] + levels[i + width] - 4 * levels[i];
      sum += v;
      sumSq += v * v;
      n += 1;
    }
  }
  return n ? sumSq / n - (sum / n) ** 2 : 0;
}

/** The source rectangle (pixels) of the hand's box (normalised) grown by margin on each side,
 * clipped to the frame: {sx, sy, sw, sh} for drawImage. */
export function cropRect(box, width, height, margin = 0.1) {
  const mx = (box.x1 - box.x0) * margin;
  const my = (box.y1 - box.y0) * margin;
  const x0 = Math.max(0, (box.x0 - mx) * width);
  const y0 = Math.max(0, (box.y0 - my) * height);
  const x1 = Math.min(width, (box.x1 + mx) * width);
  const y1 = Math.min(height, (box.y1 + my) * height);
  return { sx: x0, sy: y0, sw: Math.max(1, x1 - x0), sh: Math.max(1, y1 - y0) };
}
