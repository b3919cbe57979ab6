// Usage: node tests/js/doctor_page.mjs URL OUTDIR [--wait-frames N] [--gap-ms MS] [--texture] [--meshes] [--xr]
//
// Opens the doctor page (URL, with its #doctor= token) in headless Debian Chromium
// (/usr/bin/chromium via playwright-core; the server's self-signed certificate is
// accepted), waits until the hand model is loaded and N live frames have arrived,
// then writes OUTDIR/a.png and OUTDIR/b.png, GAP ms apart, and prints one JSON
// line: {before, after} = window.vrmi.stats() at each shot, and pageErrors.
// --meshes: wait for a reconstruction's meshes (vrmi upload of a vrmi reconstruct session)
// instead of a live hand.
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
try {
  if (args.includes('--meshes')) {
    await page.waitForFunction(() => window.vrmi && window.vrmi.stats().scanShownUs !== null,
      null, { timeout: timeoutMs, polling: 100 });
  } else {
    await page.waitForFunction((n) => window.vrmi && window.vrmi.stats().modelLoads > 0
      && window.vrmi.stats().received >= n, waitFrames, { timeout: timeoutMs, polling: 100 });
  }
  if (args.includes('--texture')) {
    await page.waitForFunction(() => window.vrmi.stats().textureSha !== null, null, { timeout: timeoutMs, polling: 100 });
  }
  if (args.includes('--xr')) {
    await page.click('#VRButton');
    await page.waitForFunction(() => window.vrmi.stats().xrPresenting && window.vrmi.stats().xrFrames >= 30,
      null, { timeout: timeoutMs, polling: 100 });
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
  process.stdout.write(JSON.stringify({ before, after, grab, pageErrors, browser: browser.version() }) + '\n');
} catch (e) {
  console.error(`doctor_page: ${e && e.stack ? e.stack : e}`);
  process.exitCode = 2;
} finally {
  clearTimeout(timer);
  await browser.close();
}
