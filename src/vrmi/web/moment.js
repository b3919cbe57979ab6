// The skin as each key frame of a recording saw it (vrmi upload's "keyframes" blob): the
// "skin at this moment" surface shows the last key frame at or before the playback time over
// the fused texture, blended in by its confidence (its alpha), so where that frame did not see
// the skin the fused texture shows (docs/texture.md). One key frame is decoded at a time; the
// one before stays shown meanwhile. They are shown only over the recording they are of (its
// SHA-256 heads the blob): an upload stopped halfway may leave the room another's.
import * as wire from './wire.js';
import { fetchBlob } from './connection.js';
import { bisect } from './playback.js';
import { bitmapTexture, decodeImage } from './images.js';
import { fail } from './stats.js';

// The GLB's material samples the key frame's partial beside its texture (a uniform pair, so
// showing another key frame swaps a texture and recompiles nothing).
// The partial is premultiplied by its alpha (decoded so): filtering and mipmaps then blend a
// seen texel with an unseen neighbour without the unseen one's black.
const MAP_CHUNK = '#include <map_fragment>';
export function withMoment(state, material) {
  const { moment } = state;
  material.onBeforeCompile = (shader) => {
    if (!shader.fragmentShader.includes(MAP_CHUNK)) { fail(state, 'skin at this moment: three.js has no map_fragment chunk'); return; }
    shader.uniforms.momentMap = moment.map;
    shader.uniforms.momentMix = moment.mix;
    shader.fragmentShader = 'uniform sampler2D momentMap;\nuniform float momentMix;\n'
      + shader.fragmentShader.replace(MAP_CHUNK, `#ifdef USE_MAP
  vec4 sampledDiffuseColor = texture2D( map, vMapUv );
  vec4 momentColor = momentMix * texture2D( momentMap, vMapUv );
  diffuseColor *= vec4( sampledDiffuseColor.rgb * ( 1.0 - momentColor.a ) + momentColor.rgb, sampledDiffuseColor.a );
#endif`);
  };
}

/** The room's key frames (blob sha) in place of the last -> false when a newer load overtook this one. */
export async function loadKeyframes(state, sha) {
  const { moment } = state;
  const load = ++moment.loads;
  const got = wire.decodeKeyframes(await fetchBlob(state, 'keyframes'));
  if (load !== moment.loads) return false; // a newer blob's load began meanwhile
  Object.assign(moment, { keyframes: got.items, sha, recording: got.recording, index: -1, failed: -1 });
  return true;
}

/** Whether the key frames the page has are of the recording it has. */
export function ofRecording(state) {
  const { recording } = state.moment;
  return recording !== null && recording === state.frames.recordingSha;
}

// Each frame: the key frame for the playback time (none before the first: the fused texture).
export function updateMoment(state) {
  const { moment } = state;
  const list = moment.keyframes;
  const wanted = state.display.surface === 'moment' && state.view.source === 'recording' && ofRecording(state);
  const k = wanted ? bisect(list, state.view.playUs, -1, list.length) : -1;
  if (k >= 0 && k !== moment.index && k !== moment.failed && !moment.loading) showMoment(state, k);
  moment.mix.value = k >= 0 && moment.index >= 0 ? 1 : 0;
}

async function showMoment(state, k) {
  const { moment } = state;
  moment.loading = true;
  const list = moment.keyframes;
  try {
    const bitmap = await decodeImage(list[k].data, 'premultiply', `key frame at ${(list[k].captureUs / 1e6).toFixed(2)} s`);
    if (list !== moment.keyframes) { bitmap.close(); return; } // the key frames were replaced meanwhile
    const tex = bitmapTexture(bitmap);
    if (moment.texture) { moment.texture.dispose(); moment.texture.image.close(); }
    moment.texture = tex;
    moment.map.value = tex;
    moment.index = k;
  } catch (e) {
    if (list === moment.keyframes) moment.failed = k; // not retried every frame
    fail(state, e);
  } finally {
    moment.loading = false;
  }
}

/** The capture time of the key frame shown, or null when the fused texture shows. */
export function momentShownUs(state) {
  const { moment } = state;
  return moment.mix.value > 0 && moment.index >= 0 ? moment.keyframes[moment.index].captureUs : null;
}
