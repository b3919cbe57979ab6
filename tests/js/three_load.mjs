// Usage: node tests/js/three_load.mjs FILE.glb [--time SECONDS] [--vertices] [--png OUT.png]
//
// Loads a GLB with three.js's GLTFLoader inside headless Debian Chromium
// (/usr/bin/chromium, driven by playwright-core; no browser is downloaded),
// serving three.js from node_modules and the file over http on 127.0.0.1 at a
// random free port. Prints one JSON object on stdout:
//   skinnedMeshes, bones, boneNames, clips [{name, duration, tracks}],
//   texture {decoded, width, height, kind, meanRGB},
//   sample {time, boneWorld [[x,y,z]...] in skeleton bone order,
//           vertices [[x,y,z]...] (with --vertices): skinned, glTF world space},
//   render {webgl, renderer, width, height, nonBackgroundPixels, meanRGB} or
//          {webgl: false, reason} when the browser offers no WebGL,
//   pageErrors [...]. --png writes the rendered frame to a file.
// Exit status 0 when the page ran (whatever it found), 2 on failure.
import http from 'node:http';
import { readFile, writeFile } from 'node:fs/promises';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { createRequire } from 'node:module';

const require = createRequire(import.meta.url);
const here = path.dirname(fileURLToPath(import.meta.url));
const repo = path.resolve(here, '..', '..');
const threeRoot = path.join(repo, 'node_modules', 'three');
const CHROMIUM = process.env.VRMI_CHROMIUM || '/usr/bin/chromium';
const TIMEOUT_MS = 90_000;

function usage(msg) {
  console.error(`three_load: ${msg}\nusage: node three_load.mjs FILE.glb [--time SECONDS] [--vertices] [--png OUT.png]`);
  process.exit(2);
}

const args = process.argv.slice(2);
let file = null;
let sampleTime = null;
let wantVertices = false;
let pngOut = null;
for (let i = 0; i < args.length; i++) {
  if (args[i] === '--time') {
    sampleTime = Number(args[++i]);
    if (!Number.isFinite(sampleTime)) usage('--time needs a number');
  } else if (args[i] === '--png') {
    pngOut = args[++i];
    if (!pngOut) usage('--png needs a file name');
  } else if (args[i] === '--vertices') {
    wantVertices = true;
  } else if (file === null) {
    file = args[i];
  } else {
    usage(`unexpected argument ${args[i]}`);
  }
}
if (!file) usage('no file given');

const PAGE = `<!doctype html>
<html><head><meta charset="utf-8"><title>vrmi three_load</title>
<script type="importmap">
{"imports": {"three": "/three/build/three.module.js", "three/addons/": "/three/examples/jsm/"}}
</script></head>
<body style="margin:0;background:#000">
<script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

function meanRGB(data, skip) {
  let n = 0, r = 0, g = 0, b = 0;
  for (let i = 0; i < data.length; i += 4) {
    if (skip && skip(data, i)) continue;
    r += data[i]; g += data[i + 1]; b += data[i + 2]; n++;
  }
  return { n, rgb: n ? [r / n, g / n, b / n] : null };
}

window.runCheck = async ({ url, sampleTime, wantVertices, wantPng }) => {
  const gltf = await new GLTFLoader().loadAsync(url);
  const out = {};
  const skinned = [];
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh) skinned.push(o); });
  out.skinnedMeshes = skinned.length;
  const mesh = skinned[0] || null;
  out.bones = mesh ? mesh.skeleton.bones.length : 0;
  out.boneNames = mesh ? mesh.skeleton.bones.map((b) => b.name) : [];
  out.vertexCount = mesh ? mesh.geometry.attributes.position.count : 0;
  out.clips = gltf.animations.map((c) => ({ name: c.name, duration: c.duration, tracks: c.tracks.length }));

  // Texture: did the image decode, and what does it look like on average?
  const map = mesh && mesh.material && mesh.material.map;
  const img = map && map.image;
  out.texture = { decoded: false, width: 0, height: 0, kind: img ? img.constructor.name : null, meanRGB: null };
  if (img && img.width > 0 && img.height > 0) {
    out.texture.decoded = true;
    out.texture.width = img.width;
    out.texture.height = img.height;
    const c = document.createElement('canvas');
    c.width = img.width; c.height = img.height;
    const ctx = c.getContext('2d');
    ctx.drawImage(img, 0, 0);
    out.texture.meanRGB = meanRGB(ctx.getImageData(0, 0, c.width, c.height).data).rgb;
  }
  out.textureColorSpace = map ? map.colorSpace : null;

  // Pose the scene at one time of the clip.
  const mixer = new THREE.AnimationMixer(gltf.scene);
  const clip = gltf.animations[0];
  const t = sampleTime === null ? (clip ? clip.duration / 2 : 0) : sampleTime;
  if (clip) mixer.clipAction(clip).play();
  mixer.setTime(t);
  gltf.scene.updateMatrixWorld(true);
  out.sample = { time: t, boneWorld: [] };
  if (mesh) {
    const v = new THREE.Vector3();
    out.sample.boneWorld = mesh.skeleton.bones.map((b) => b.getWorldPosition(v).toArray());
    if (wantVertices) {
      const n = mesh.geometry.attributes.position.count;
      const verts = new Array(n);
      for (let i = 0; i < n; i++) {
        mesh.getVertexPosition(i, v);
        verts[i] = v.applyMatrix4(mesh.matrixWorld).toArray();
      }
      out.sample.vertices = verts;
    }
  }

  // Render one frame from the recording camera (glTF origin, looking down -Z).
  const canvas = document.createElement('canvas');
  const W = 320, H = 240;
  canvas.width = W; canvas.height = H;
  let gl = null;
  try { gl = canvas.getContext('webgl2', { preserveDrawingBuffer: true, antialias: false }); } catch (e) { gl = null; }
  if (!gl) {
    out.render = { webgl: false, reason: 'no WebGL2 context (no GPU and no software WebGL in this browser)' };
    return out;
  }
  try {
    const renderer = new THREE.WebGLRenderer({ canvas, context: gl, antialias: false, preserveDrawingBuffer: true });
    renderer.setSize(W, H, false);
    renderer.setClearColor(0x000000, 1);
    const scene = gltf.scene;
    scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 1.5));
    const sun = new THREE.DirectionalLight(0xffffff, 2.0);
    sun.position.set(0.3, 1, 0.5);
    scene.add(sun);
    const camera = new THREE.PerspectiveCamera(60, W / H, 0.01, 10);
    if (mesh) mesh.frustumCulled = false; // its bounds are the bind pose at the origin
    renderer.render(scene, camera);
    const px = new Uint8Array(W * H * 4);
    gl.readPixels(0, 0, W, H, gl.RGBA, gl.UNSIGNED_BYTE, px);
    const lit = meanRGB(px, (d, i) => d[i] === 0 && d[i + 1] === 0 && d[i + 2] === 0);
    const dbg = gl.getExtension('WEBGL_debug_renderer_info');
    out.render = {
      webgl: true,
      renderer: dbg ? gl.getParameter(dbg.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER),
      width: W, height: H,
      nonBackgroundPixels: lit.n,
      meanRGB: lit.rgb,
    };
    if (wantPng) out.render.png = canvas.toDataURL('image/png');
    renderer.dispose();
  } catch (e) {
    out.render = { webgl: false, reason: 'render failed: ' + (e && e.message ? e.message : String(e)) };
  }
  return out;
};
window.__ready = true;
</script></body></html>`;

const TYPES = { '.js': 'text/javascript', '.mjs': 'text/javascript', '.json': 'application/json',
  '.html': 'text/html', '.glb': 'model/gltf-binary' };

async function main() {
  const glb = await readFile(file);
  const server = http.createServer(async (req, res) => {
    try {
      const url = new URL(req.url, 'http://127.0.0.1');
      const p = decodeURIComponent(url.pathname);
      if (p === '/' || p === '/index.html') {
        res.writeHead(200, { 'content-type': 'text/html' });
        return res.end(PAGE);
      }
      if (p === '/favicon.ico') {
        res.writeHead(204);
        return res.end();
      }
      if (p === '/model.glb') {
        res.writeHead(200, { 'content-type': 'model/gltf-binary' });
        return res.end(glb);
      }
      if (p.startsWith('/three/')) {
        const target = path.resolve(threeRoot, '.' + p.slice('/three'.length));
        if (!target.startsWith(threeRoot + path.sep)) throw new Error('outside three');
        const body = await readFile(target);
        res.writeHead(200, { 'content-type': TYPES[path.extname(target)] || 'application/octet-stream' });
        return res.end(body);
      }
      res.writeHead(404); res.end();
    } catch {
      res.writeHead(404); res.end();
    }
  });
  await new Promise((resolve, reject) => {
    server.once('error', reject);
    server.listen(0, '127.0.0.1', resolve);
  });
  const port = server.address().port;
  const { chromium } = require('playwright-core');
  let browser = null;
  const timer = setTimeout(() => {
    console.error(`three_load: timed out after ${TIMEOUT_MS / 1000} s`);
    process.exit(2);
  }, TIMEOUT_MS);
  try {
    browser = await chromium.launch({
      executablePath: CHROMIUM,
      args: ['--headless', '--no-sandbox', '--disable-gpu', '--no-first-run',
        '--disable-background-networking', '--disable-component-update', '--disable-sync'],
    });
    const page = await browser.newPage();
    const pageErrors = [];
    page.on('pageerror', (e) => pageErrors.push(String(e && e.message ? e.message : e)));
    page.on('console', (m) => { if (m.type() === 'error') pageErrors.push(m.text()); });
    await page.goto(`http://127.0.0.1:${port}/`);
    await page.waitForFunction(() => window.__ready === true, null, { timeout: 30_000 });
    const result = await page.evaluate((opts) => window.runCheck(opts),
      { url: '/model.glb', sampleTime, wantVertices, wantPng: pngOut !== null });
    if (result.render && result.render.png) {
      await writeFile(pngOut, Buffer.from(result.render.png.split(',')[1], 'base64'));
      delete result.render.png;
    }
    result.pageErrors = pageErrors;
    result.browser = browser.version();
    process.stdout.write(JSON.stringify(result) + '\n');
  } finally {
    clearTimeout(timer);
    if (browser) await browser.close();
    server.close();
  }
}

main().catch((e) => {
  console.error(`three_load: ${e && e.stack ? e.stack : e}`);
  process.exit(2);
});
