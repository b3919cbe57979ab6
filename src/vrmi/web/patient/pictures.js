// A small drawn hand per step, moved by CSS (style.css: .pic-<step>): the palm, four fingers
// and the thumb as SVG shapes, so every step shows what to do without words.
const SVG = 'http://www.w3.org/2000/svg';
// x of each finger's base along the palm's top edge, and its length.
const FINGER_X = [[30, 34], [44, 40], [58, 37], [72, 30]];

function shape(tag, attrs) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, String(v));
  return el;
}

/** The picture for step id: an <svg> whose classes style.css animates. */
export function stepPicture(id) {
  const svg = shape('svg', { viewBox: '0 0 100 130', class: `pic pic-${id}`, 'aria-hidden': 'true' });
  const hand = shape('g', { class: 'pic-hand' });
  hand.append(shape('rect', { class: 'pic-palm', x: 22, y: 58, width: 58, height: 56, rx: 16 }));
  for (const [i, [x, len]] of FINGER_X.entries()) {
    hand.append(shape('rect', { class: `pic-finger pic-finger-${i}`, x: x - 6, y: 60 - len, width: 12, height: len + 8, rx: 6 }));
  }
  hand.append(shape('rect', { class: 'pic-th', x: 6, y: 70, width: 12, height: 34, rx: 6 }));
  hand.append(shape('path', { class: 'pic-lines', d: 'M34 80 Q50 90 70 78 M32 94 Q50 102 66 96' }));
  svg.append(hand);
  return svg;
}
