// The images the room sends (the texture, the key frames' partials) decoded into three.js textures.
import * as THREE from 'three';

// A decoded image costs width x height x 4 bytes (twice: the bitmap and the GPU's copy), so a
// few-KB WebP declaring 16384² would take a gigabyte and can crash the tab: the page reads the
// size from the header and refuses before decoding. 4096² is 4x the sample's 1024² texture.
export const MAX_IMAGE_SIDE = 4096;
// The encoded bytes are held beside the decode; the transmitted texture is at most 300 000 bytes.
export const MAX_IMAGE_BYTES = 16 * 2 ** 20;

/** An image the page will not decode: unknown format, broken header, too large. */
export class ImageError extends Error {}

/** The header of an encoded image (ArrayBuffer) -> {type, width, height}, without decoding it.
 * The texture travels as WebP (protocol.md); PNG and JPEG are taken too, by their magic bytes.
 * Throws ImageError (what: the image's name in the message). */
export function imageHeader(buffer, what = 'image') {
  const dv = new DataView(buffer);
  const ascii = (from, n) => (dv.byteLength >= from + n
    ? String.fromCharCode(...new Uint8Array(buffer, from, n)) : '');
  const head = ascii(0, 4) === 'RIFF' && ascii(8, 4) === 'WEBP' ? webpSize(dv, ascii)
    : dv.byteLength >= 2 && dv.getUint16(0) === 0xffd8 ? jpegSize(dv)
      : dv.byteLength >= 8 && dv.getUint32(0) === 0x89504e47 && dv.getUint32(4) === 0x0d0a1a0a ? pngSize(dv, ascii)
        : null;
  if (head === null) throw new ImageError(`${what}: not a WebP, JPEG or PNG image`);
  if (head.width === null) throw new ImageError(`${what}: ${head.type} with no size in its header`);
  const { width, height } = head;
  if (width < 1 || height < 1 || width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE) {
    throw new ImageError(`${what}: ${width}x${height} pixels, refused (at most ${MAX_IMAGE_SIDE}x${MAX_IMAGE_SIDE})`);
  }
  if (buffer.byteLength > MAX_IMAGE_BYTES) {
    throw new ImageError(`${what}: ${buffer.byteLength} bytes, refused (at most ${MAX_IMAGE_BYTES})`);
  }
  return head;
}

// RIFF, size, WEBP, then one of three first chunks (the WebP container specification).
function webpSize(dv, ascii) {
  const type = 'image/webp';
  const chunk = ascii(12, 4);
  const u24 = (o) => dv.getUint8(o) | (dv.getUint8(o + 1) << 8) | (dv.getUint8(o + 2) << 16);
  if (chunk === 'VP8X' && dv.byteLength >= 30) return { type, width: u24(24) + 1, height: u24(27) + 1 };
  if (chunk === 'VP8L' && dv.byteLength >= 25 && dv.getUint8(20) === 0x2f) {
    const bits = dv.getUint32(21, true);
    return { type, width: (bits & 0x3fff) + 1, height: ((bits >>> 14) & 0x3fff) + 1 };
  }
  if (chunk === 'VP8 ' && dv.byteLength >= 30 && dv.getUint32(23) >>> 8 === 0x9d012a) {
    return { type, width: dv.getUint16(26, true) & 0x3fff, height: dv.getUint16(28, true) & 0x3fff };
  }
  return { type, width: null, height: null };
}

// Markers from byte 2 to the first start-of-frame (SOF0-15 but DHT, JPG, DAC), which holds the
// size; libjpeg refuses a second one, so the first is the one decoded.
function jpegSize(dv) {
  const type = 'image/jpeg';
  for (let o = 2; o + 4 <= dv.byteLength;) {
    if (dv.getUint8(o) !== 0xff) break;
    const marker = dv.getUint8(o + 1);
    if (marker === 0xff) { o += 1; continue; } // fill byte
    if (marker === 0x01 || (marker >= 0xd0 && marker <= 0xd7)) { o += 2; continue; } // no length
    if (marker === 0xd9 || marker === 0xda) break; // end of image, start of scan: no frame before
    const sof = marker >= 0xc0 && marker <= 0xcf && ![0xc4, 0xc8, 0xcc].includes(marker);
    if (sof && o + 9 <= dv.byteLength) return { type, width: dv.getUint16(o + 7), height: dv.getUint16(o + 5) };
    o += 2 + dv.getUint16(o + 2);
  }
  return { type, width: null, height: null };
}

// The signature, then IHDR, which must come first: width, height (big-endian).
function pngSize(dv, ascii) {
  const type = 'image/png';
  if (dv.byteLength < 24 || ascii(12, 4) !== 'IHDR') return { type, width: null, height: null };
  return { type, width: dv.getUint32(16), height: dv.getUint32(20) };
}

/** An encoded image -> ImageBitmap, its alpha premultiplied ('premultiply') or kept ('none'),
 * after imageHeader's checks. Throws ImageError, naming the image (what). */
export async function decodeImage(buffer, premultiplyAlpha, what) {
  const { type } = imageHeader(buffer, what);
  try {
    return await createImageBitmap(new Blob([buffer], { type }), { premultiplyAlpha, colorSpaceConversion: 'none' });
  } catch (e) {
    throw new ImageError(`${what}: the ${type} could not be decoded (${e.message})`);
  }
}

export function bitmapTexture(bitmap) {
  const tex = new THREE.Texture(bitmap);
  tex.flipY = false; // glTF's UV convention, as the GLB's own texture
  tex.colorSpace = THREE.SRGBColorSpace;
  tex.needsUpdate = true;
  return tex;
}

// The texture's alpha is its per-texel confidence (protocol.md): red = unseen, green = well seen.
export function confidenceMap(bitmap) {
  const c = document.createElement('canvas');
  c.width = bitmap.width; c.height = bitmap.height;
  const ctx = c.getContext('2d');
  ctx.drawImage(bitmap, 0, 0);
  const img = ctx.getImageData(0, 0, c.width, c.height);
  const d = img.data;
  for (let i = 0; i < d.length; i += 4) {
    const a = d[i + 3] / 255;
    d[i] = 255 * (1 - a); d[i + 1] = 255 * a; d[i + 2] = 40; d[i + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
  const tex = new THREE.CanvasTexture(c);
  tex.flipY = false;
  tex.colorSpace = THREE.SRGBColorSpace;
  return tex;
}
