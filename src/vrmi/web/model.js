// What the room holds to draw: the patient's skinned hand (GLB), its texture as the patient's
// camera fuses it, and a reconstruction's Draco meshes; a GLB and texture put on either hand
// the page draws (a comparison's second one comes from the clinic's stored recordings).
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import * as wire from './wire.js';
import { fetchBlob } from './connection.js';
import { bitmapTexture, confidenceMap, decodeImage, imageHeader } from './images.js';
import { withMoment } from './moment.js';
import { applyViews } from './scene.js';
import { fail } from './stats.js';

/** The room's GLB on the page's hand, its bones those the stream moves. */
export async function loadModel(state) {
  const model = await parseModel(await fetchBlob(state, 'model'), 'model'); // the hand drawn stays
  withMoment(state, model.mesh.material);
  placeModel(state, state.hand, model, state.link.stream, 'model');
  state.stats.modelLoads++;
}

/** A GLB (ArrayBuffer) -> {gltf, mesh, root}; throws, naming it (what), without a skinned hand. */
export async function parseModel(buffer, what) {
  const gltf = await new GLTFLoader().parseAsync(buffer, '');
  let mesh = null;
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh) mesh = o; });
  const root = mesh?.skeleton.bones.find((b) => !b.parent || !b.parent.isBone);
  if (!root) throw new Error(`${what}: the GLB has no skinned mesh with a root bone`);
  return { gltf, mesh, root };
}

/** parseModel's model drawn as hand (scene.js's createHand), in place of the one it drew, its
 * bones bound to the stream's joints (stream: the hello's joint names and moving ones). */
export function placeModel(state, hand, { gltf, mesh, root }, stream, what) {
  const { scene } = state.scene;
  if (hand.scene) hand.recenter.remove(hand.scene);
  if (hand.helper) scene.remove(hand.helper);
  hand.mesh = mesh;
  mesh.frustumCulled = false; // its bounds are the bind pose's
  hand.base = mesh.material.map;
  hand.scene = gltf.scene;
  hand.side = gltf.asset?.extras?.vrmi?.side ?? null;
  const { driven, ignored } = streamBones(mesh.skeleton.bones, stream);
  Object.assign(hand, { driven, rotations: stream.moving.length, root });
  hand.rootRest.copy(root.position);
  if (ignored.length) fail(state, `${what}: ${ignored.length} joint names are not bones of the GLB, ignored: ${shortList(ignored)}`);
  hand.helper = new THREE.SkeletonHelper(gltf.scene);
  hand.helper.material.depthTest = false;
  hand.recenter.add(gltf.scene);
  scene.add(hand.helper);
  hand.centred = false;
  applyViews(state);
}

/** Takes hand out of the scene and frees what it holds on the GPU. */
export function disposeHand(state, hand) {
  hand.slot.removeFromParent();
  if (hand.helper) { state.scene.scene.remove(hand.helper); hand.helper.dispose(); }
  if (hand.mesh) { hand.mesh.geometry.dispose(); hand.mesh.material.dispose(); hand.base?.dispose(); }
  freeTextures(hand);
}

function freeTextures(hand) {
  // The GPU copies and the decoded bitmap (a 1024² texture is 4 MB of each per update).
  if (hand.texture) { hand.texture.dispose(); hand.texture.image?.close?.(); }
  if (hand.confidence) hand.confidence.dispose();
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
  wearTexture(state, hand, buffer, bitmap, sha);
}

/** The texture (its encoded bytes buffer, decoded as bitmap, its SHA-256) on hand, in place of
 * the one it wore. */
export function wearTexture(state, hand, buffer, bitmap, sha) {
  freeTextures(hand);
  hand.texture = bitmapTexture(bitmap);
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
