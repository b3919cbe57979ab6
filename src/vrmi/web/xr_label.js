// The in-headset panel's texts that change while the hand plays (its time, the readouts), drawn
// on a canvas texture: a three-mesh-ui text whose content changes lays the whole panel out
// anew, every text's meshes rebuilt (bench/doctor.py: 2.7 ms a frame, 7.8 ms p95 under load).
// A canvas label costs a redraw and one texture upload, and only when its string changes.
// And keepTextProgram: the shader program of three-mesh-ui's texts kept linked across those
// layouts (a button's label still changes when pressed).
import * as THREE from 'three';

const PX_PER_M = 2500; // about a Quest 3's pixels per metre at the panel's 0.6 m: no mipmaps needed
const FONT = 'system-ui, "DejaVu Sans", sans-serif';

/** A label width x height (metres) to add to a block: {mesh, content, set({content})}, as a
 * three-mesh-ui Text is set. fontSize in metres; align 'center' or 'left' (inset by padding). */
export function canvasLabel(width, height, { fontSize, align = 'center', padding = 0 }) {
  const canvas = document.createElement('canvas');
  canvas.width = Math.round(width * PX_PER_M);
  canvas.height = Math.round(height * PX_PER_M);
  const texture = new THREE.CanvasTexture(canvas);
  Object.assign(texture, { colorSpace: THREE.SRGBColorSpace, generateMipmaps: false, minFilter: THREE.LinearFilter });
  const mesh = new THREE.Mesh(new THREE.PlaneGeometry(width, height),
    new THREE.MeshBasicMaterial({ map: texture, transparent: true, depthWrite: false }));
  mesh.position.z = 0.002; // over its block's background
  mesh.renderOrder = 1;
  // A canvas in memory: Chromium uploads an accelerated one with a wait on the GPU (1-3 ms a label).
  const g = canvas.getContext('2d', { willReadFrequently: true });
  const label = {
    mesh,
    content: '',
    set({ content }) {
      label.content = content;
      g.clearRect(0, 0, canvas.width, canvas.height);
      g.font = `${Math.round(fontSize * PX_PER_M)}px ${FONT}`;
      g.fillStyle = '#fff';
      g.textBaseline = 'middle';
      g.textAlign = align;
      g.fillText(content, align === 'left' ? padding * PX_PER_M : canvas.width / 2, canvas.height / 2);
      texture.needsUpdate = true;
    },
  };
  return label;
}

/** three-mesh-ui disposes each text's material when it lays the panel out; once the last user
 * is disposed, three deletes their shared program, and links it again at the next draw (where
 * the GPU is slow to answer, the frame waits for it: 150 ms p95 on SwiftShader). A material
 * like text's (its clone) on a mesh too small to see, never disposed, keeps the program. */
export function keepTextProgram(root, text) {
  const keeper = new THREE.Mesh(new THREE.PlaneGeometry(1e-6, 1e-6), text.getFontMaterial().clone());
  keeper.frustumCulled = false;
  root.add(keeper);
  return keeper;
}
