// What the room holds to draw: the patient's skinned hand (GLB), its texture as the patient's
// camera fuses it, and a reconstruction's Draco meshes.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import * as wire from './wire.js';
import { fetchBlob } from './connection.js';
import { bitmapTexture, confidenceMap, decodeImage, imageType } from './images.js';
import { withMoment } from './moment.js';
import { applyViews } from './scene.js';

/** The room's GLB in place of the hand drawn, its bones those the stream moves. */
export async function loadModel(state) {
  const { hand } = state;
  const { scene, recenter } = state.scene;
  const gltf = await new GLTFLoader().parseAsync(await fetchBlob(state, 'model'), '');
  if (hand.scene) recenter.remove(hand.scene);
  if (hand.helper) scene.remove(hand.helper);
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh) hand.mesh = o; });
  hand.mesh.frustumCulled = false; // its bounds are the bind pose's
  withMoment(state, hand.mesh.material);
  hand.base = hand.mesh.material.map;
  hand.scene = gltf.scene;
  bindBones(hand, state.link.stream);
  hand.helper = new THREE.SkeletonHelper(gltf.scene);
  hand.helper.material.depthTest = false;
  recenter.add(gltf.scene);
  scene.add(hand.helper);
  hand.centred = false;
  state.stats.modelLoads++;
  applyViews(state);
}

function bindBones(hand, stream) {
  const byName = Object.fromEntries(hand.mesh.skeleton.bones.map((b) => [b.name, b]));
  hand.bones = stream.moving.map((j) => byName[stream.joint_names[j]]);
  hand.root = hand.mesh.skeleton.bones.find((b) => !b.parent || !b.parent.isBone);
  hand.rootRest.copy(hand.root.position);
}

// A live patient sends a texture update every few seconds: each replaces (and frees) the last.
export async function loadTexture(state, sha) {
  const { hand } = state;
  const load = ++hand.textureLoads;
  const buffer = await fetchBlob(state, 'texture');
  const bitmap = await decodeImage(buffer, 'none');
  // A later load fetched the same texture or a newer one: an earlier one finishing last must not win.
  if (load !== hand.textureLoads) { bitmap.close(); return; }
  const tex = bitmapTexture(bitmap);
  // The GPU copies and the decoded bitmap (a 1024² texture is 4 MB of each per update).
  if (hand.texture) { hand.texture.dispose(); hand.texture.image?.close?.(); }
  if (hand.confidence) hand.confidence.dispose();
  hand.texture = tex;
  hand.confidence = confidenceMap(bitmap);
  hand.textureSha = sha;
  hand.textureInfo = { bytes: buffer.byteLength, type: imageType(buffer), width: bitmap.width, height: bitmap.height };
  applyViews(state);
}

/** The room's reconstruction meshes, decoded with three's DRACOLoader, in place of the last. */
export async function loadMeshes(state) {
  const { scan } = state;
  const meshes = wire.decodeTimed(await fetchBlob(state, 'meshes'), 'meshes');
  const loaded = [];
  for (const m of meshes) {
    const geometry = await new Promise((resolve, reject) => scan.draco.parse(m.data, resolve, reject));
    if (!geometry.attributes.normal) geometry.computeVertexNormals();
    loaded.push({ captureUs: m.captureUs, geometry });
  }
  for (const s of scan.list) s.geometry.dispose();
  scan.list = loaded;
  if (loaded.length) {
    loaded[0].geometry.computeBoundingBox();
    loaded[0].geometry.boundingBox.getCenter(state.scene.scanMesh.position).negate();
  }
}
