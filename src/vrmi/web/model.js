// What the room holds to draw: the patient's skinned hand (GLB), its texture as the patient's
// camera fuses it, and a reconstruction's Draco meshes.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import * as wire from './wire.js';
import { fetchBlob } from './connection.js';
import { bitmapTexture, confidenceMap, decodeImage, imageHeader } from './images.js';
import { withMoment } from './moment.js';
import { applyViews } from './scene.js';
import { fail } from './stats.js';

/** The room's GLB in place of the hand drawn, its bones those the stream moves. */
export async function loadModel(state) {
  const { hand } = state;
  const { scene, recenter } = state.scene;
  const gltf = await new GLTFLoader().parseAsync(await fetchBlob(state, 'model'), '');
  let mesh = null;
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh) mesh = o; });
  const root = mesh?.skeleton.bones.find((b) => !b.parent || !b.parent.isBone);
  if (!root) throw new Error('model: the GLB has no skinned mesh with a root bone'); // the hand drawn stays
  if (hand.scene) recenter.remove(hand.scene);
  if (hand.helper) scene.remove(hand.helper);
  hand.mesh = mesh;
  mesh.frustumCulled = false; // its bounds are the bind pose's
  withMoment(state, mesh.material);
  hand.base = mesh.material.map;
  hand.scene = gltf.scene;
  const { driven, ignored } = streamBones(mesh.skeleton.bones, state.link.stream);
  Object.assign(hand, { driven, rotations: state.link.stream.moving.length, root });
  hand.rootRest.copy(root.position);
  if (ignored.length) fail(state, `model: ${ignored.length} joint names are not bones of the GLB, ignored: ${shortList(ignored)}`);
  hand.helper = new THREE.SkeletonHelper(gltf.scene);
  hand.helper.material.depthTest = false;
  recenter.add(gltf.scene);
  scene.add(hand.helper);
  hand.centred = false;
  state.stats.modelLoads++;
  applyViews(state);
}

/** The bones the stream's rotations drive -> {driven: [{rotation: k, bone}], ignored: the
 * names of moving joints the GLB has no bone for}. The names come from the patient's hello:
 * looked up in a Map, not an object's keys, so that "__proto__" or "constructor" name no bone. */
export function streamBones(skeletonBones, stream) {
  const byName = new Map(skeletonBones.map((b) => [b.name, b]));
  const driven = [];
  const ignored = [];
  stream.moving.forEach((j, k) => {
    const name = stream.joint_names[j];
    if (byName.has(name)) driven.push({ rotation: k, bone: byName.get(name) });
    else ignored.push(name);
  });
  return { driven, ignored };
}

// Names from outside in the status line: a few of them, each cut short.
const shortList = (names) => names.slice(0, 5).map((n) => JSON.stringify(n.slice(0, 40))).join(', ')
  + (names.length > 5 ? ', …' : '');

// A live patient sends a texture update every few seconds: each replaces (and frees) the last.
export async function loadTexture(state, sha) {
  const { hand } = state;
  const load = ++hand.textureLoads;
  const buffer = await fetchBlob(state, 'texture');
  // A refused or broken image throws here: the hand keeps the texture it wears.
  const bitmap = await decodeImage(buffer, 'none', 'texture');
  // A later load fetched the same texture or a newer one: an earlier one finishing last must not win.
  if (load !== hand.textureLoads) { bitmap.close(); return; }
  const tex = bitmapTexture(bitmap);
  // The GPU copies and the decoded bitmap (a 1024² texture is 4 MB of each per update).
  if (hand.texture) { hand.texture.dispose(); hand.texture.image?.close?.(); }
  if (hand.confidence) hand.confidence.dispose();
  hand.texture = tex;
  hand.confidence = confidenceMap(bitmap);
  hand.textureSha = sha;
  hand.textureInfo = { bytes: buffer.byteLength, type: imageHeader(buffer).type, width: bitmap.width, height: bitmap.height };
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
