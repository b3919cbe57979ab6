// Usage: node tests/js/doctor_page.mjs URL OUTDIR [--wait-frames N] [--gap-ms MS] [--texture] [--meshes] [--xr]
//        node tests/js/doctor_page.mjs URL OUTDIR --moment '[[SECONDS, US], ...]'
//
// Opens the doctor page (URL, with its #doctor= token) in headless Debian Chromium
// (/usr/bin/chromium via playwright-core; the server's self-signed certificate is
// accepted), waits until the hand model is loaded and N live frames have arrived,
// then writes OUTDIR/a.png and OUTDIR/b.png, GAP ms apart, and prints one JSON
// line: {before, after} = window.vrmi.stats() at each shot, and pageErrors.
// --meshes: wait for a reconstruction's meshes (vrmi upload of a vrmi reconstruct session)
// instead of a live hand.
// --moment '[[SECONDS, US], ...]': a recording uploaded with the texture's key frames: the page
// plays it with the "skin at this moment" surface, scrubbed to each time in turn, and is shot
// (OUTDIR/moment-K.png) once it shows the key frame captured at US (null: none, the fused
// texture); prints {moments: [stats at each shot], pageErrors}.
// --xr: URL asks for the IWER emulator (&xr=emulate); the page's Enter VR button is
// clicked and the shots are taken inside the immersive-vr session, after 30 XR frames;
// then the emulated right controller grabs the hand and moves it (grab: handRoot before, after).
// Exit status 0 when the page ran, 2 on failure (timeout included).
import path from 'node:path';

import { openDoctorPage } from './doctor_browser.mjs';

const args = process.argv.slice(2);
const [url, outDir] = args;
const opt = (name, dflt) => { const i = args.indexOf(name); return i >= 0 ? Number(args[i + 1]) : dflt; };
const waitFrames = opt('--wait-frames', 20);
const gapMs = opt('--gap-ms', 600);
const timeoutMs = opt('--timeout-ms', 60_000);
if (!url || !outDir) { console.error('usage: doctor_page.mjs URL OUTDIR'); process.exit(2); }

const timer = setTimeout(() => { console.error('doctor_page: timed out'); process.exit(2); }, timeoutMs + 10_000);
const { browser, page, pageErrors } = await openDoctorPage(url);
const waitFor = (fn, arg) => page.waitForFunction(fn, arg, { timeout: timeoutMs, polling: 100 });

async function watch() {
  if (args.includes('--meshes')) {
    await waitFor(() => window.vrmi && window.vrmi.stats().scanShownUs !== null);
  } else {
    await waitFor((n) => window.vrmi && window.vrmi.stats().modelLoads > 0
      && window.vrmi.stats().received >= n, waitFrames);
  }
  if (args.includes('--texture')) {
    await waitFor(() => window.vrmi.stats().textureSha !== null);
  }
  if (args.includes('--xr')) {
    await page.click('#VRButton');
    await waitFor(() => window.vrmi.stats().xrPresenting && window.vrmi.stats().xrFrames >= 30);
  }
  await page.waitForTimeout(300); // a few renders with the texture and a pose in place
  const before = await page.evaluate(() => window.vrmi.stats());
  await page.screenshot({ path: path.join(outDir, 'a.png') });
  await page.waitForTimeout(gapMs);
  await page.screenshot({ path: path.join(outDir, 'b.png') });
  const after = await page.evaluate(() => window.vrmi.stats());
  // In VR: the emulated right controller squeezes, moves 0.2 m right, lets go.
  const grab = args.includes('--xr') ? await page.evaluate(async () => {
    const c = window.vrmi.xrEmulator.controllers.right;
    const settle = () => new Promise((r) => setTimeout(r, 300));
    const start = window.vrmi.stats().handRoot.position;
    c.updateButtonValue('squeeze', 1);
    await settle();
    c.position.x += 0.2;
    await settle();
    c.updateButtonValue('squeeze', 0);
    await settle();
    return { start, end: window.vrmi.stats().handRoot.position };
  }) : null;
  return { before, after, grab };
}

async function moments(times) {
  await waitFor(() => window.vrmi && window.vrmi.stats().modelLoads > 0 && window.vrmi.stats().recordingFrames > 0
    && window.vrmi.stats().keyframes > 0 && window.vrmi.stats().textureSha !== null);
  await page.evaluate(() => {
    for (const [id, value] of [['source', 'recording'], ['surface', 'moment']]) {
      const el = document.getElementById(id);
      el.value = value;
      el.dispatchEvent(new Event('change'));
    }
  });
  const shots = [];
  for (const [k, [seconds, us]] of times.entries()) {
    await page.evaluate((t) => { // the scrub bar runs over the recording, 0-1000
      const el = document.getElementById('scrub');
      el.value = String(Math.round(1000 * t * 1e6 / window.vrmi.stats().recordingEndUs));
      el.dispatchEvent(new Event('input'));
    }, seconds);
    await waitFor((want) => window.vrmi.stats().momentShownUs === want, us);
    // Renders with it in place; with none due, long enough for one to be decoded if it were.
    await page.waitForTimeout(us === null ? 1500 : 300);
    await page.screenshot({ path: path.join(outDir, `moment-${k}.png`) });
    shots.push(await page.evaluate(() => window.vrmi.stats()));
  }
  return { moments: shots };
}

try {
  const got = args.includes('--moment') ? await moments(JSON.parse(args[args.indexOf('--moment') + 1])) : await watch();
  process.stdout.write(JSON.stringify({ ...got, pageErrors, browser: browser.version() }) + '\n');
} catch (e) {
  console.error(`doctor_page: ${e && e.stack ? e.stack : e}`);
  process.exitCode = 2;
} finally {
  clearTimeout(timer);
  await browser.close();
}
