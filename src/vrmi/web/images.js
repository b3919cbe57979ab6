// The images the room sends (the texture, the key frames' partials) decoded into three.js textures.
import * as THREE from 'three';

// The texture travels as WebP (protocol.md); PNG and JPEG are taken too, by their magic bytes.
export function imageType(buffer) {
  const b = new Uint8Array(buffer, 0, Math.min(12, buffer.byteLength));
  const ascii = (from, to) => String.fromCharCode(...b.subarray(from, to));
  if (ascii(0, 4) === 'RIFF' && ascii(8, 12) === 'WEBP') return 'image/webp';
  if (b[0] === 0xff && b[1] === 0xd8) return 'image/jpeg';
  if (b[0] === 0x89 && ascii(1, 4) === 'PNG') return 'image/png';
  throw new Error('texture: not a WebP, JPEG or PNG image');
}

/** An encoded image -> ImageBitmap, its alpha premultiplied ('premultiply') or kept ('none'). */
export function decodeImage(buffer, premultiplyAlpha) {
  return createImageBitmap(new Blob([buffer], { type: imageType(buffer) }),
    { premultiplyAlpha, colorSpaceConversion: 'none' });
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
