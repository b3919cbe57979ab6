// Usage: node tests/js/xr_panel.mjs BASE_URL VISIT_ID USER PASSWORD SHOT_DIR [--bench FRAMES]
//
// The doctor page on the clinic's server (BASE_URL) in headless Debian Chromium: signs in,
// opens the visit with IWER's emulated Quest 3 (&xr=emulate) and enters VR. With the right
// controller, then with the right tracked hand, it points at the in-headset panel's buttons
// (its ray: the input's -Z) and presses them (trigger; pinch): pause, scrub, speed, views;
// then pins a note on the hand's skin by pinch. Leaves VR, opens the visit again on the
// desktop page and waits for the note. Screenshots: SHOT_DIR/xr-panel.png (in VR),
// SHOT_DIR/xr-desktop.png (after the reload).
// Prints one JSON line: steps (the page's stats and panel after each press), view (where the
// panel and the hand are drawn in the VR screenshot), desktop (the note after the reload),
// pageErrors. Exit status 0 when the page ran, 2 on failure (timeout included).
// --bench FRAMES: in VR, with a second copy of the hand (window.vrmi.secondHand) and the
// panel, the recording playing at 1x, the page's own script time per frame over FRAMES frames
// (at most the page's window of 300): prints {scriptMsP95, scriptMsP50,
// scriptMsParts (each part's median and p95, ms), frames, panel, hands, pageErrors}.
import { openDoctorPage } from './doctor_browser.mjs';

const [base, visit, user, password, shots, benchFlag, benchFrames] = process.argv.slice(2);
if (!shots) { console.error('usage: xr_panel.mjs BASE_URL VISIT_ID USER PASSWORD SHOT_DIR'); process.exit(2); }
const timer = setTimeout(() => { console.error('xr_panel: timed out'); process.exit(2); }, 300_000);
const { browser, page, pageErrors } = await openDoctorPage(`${base}/`);
const until = (fn, arg, timeout = 60_000) => page.waitForFunction(fn, arg, { timeout, polling: 100 });

async function openVisit(fragment) {
  await page.goto(`${base}/#${fragment}`);
  await page.reload();
  await until(() => window.vrmi && window.vrmi.stats().modelLoads === 1 && window.vrmi.stats().recordingFrames > 0
    && window.vrmi.stats().firstPoseMs !== null);
}

// In the page: point an input at a world point and press (trigger or pinch), as a user would.
async function inVR(steps) {
  return page.evaluate(async (plan) => {
    const dev = window.vrmi.xrEmulator;
    const frames = (n) => new Promise((resolve) => {
      const end = window.vrmi.stats().xrFrames + n;
      const tick = () => (window.vrmi.stats().xrFrames >= end ? resolve() : setTimeout(tick, 10));
      tick();
    });
    const input = () => (dev.primaryInputMode === 'hand' ? dev.hands.right : dev.controllers.right);
    // The input turned so that its -Z (the target ray) points at p.
    const aimAt = async (p) => {
      const from = input().position;
      const d = [p[0] - from.x, p[1] - from.y, p[2] - from.z];
      const n = Math.hypot(...d);
      const [x, y, z] = d.map((c) => c / n);
      // the turn from (0, 0, -1) to (x, y, z): axis (0,0,-1) x d, cos = -z
      const q = [y, -x, 0, 1 - z];
      const m = Math.hypot(...q);
      input().quaternion.set(...q.map((c) => c / m));
      await frames(4);
    };
    const press = async () => {
      const i = input();
      if (i.updatePinchValue) i.updatePinchValue(1); else i.updateButtonValue('trigger', 1);
      await frames(4);
      if (i.updatePinchValue) i.updatePinchValue(0); else i.updateButtonValue('trigger', 0);
      await frames(4);
    };
    const log = [];
    for (const step of plan) {
      if (step.mode) { dev.primaryInputMode = step.mode; await frames(10); continue; }
      const panel = window.vrmi.xrPanel();
      let target = panel.buttons[step.button];
      if (step.scrub !== undefined) target = panel.track[0].map((a, k) => a + (panel.track[1][k] - a) * step.scrub);
      if (step.skin) target = window.vrmi.xrView().skin;
      await aimAt(target);
      await press();
      await frames(6);
      const s = window.vrmi.stats();
      log.push({ ...step, paused: s.paused, speed: s.speed, elapsedUs: s.elapsedUs, totalUs: s.totalUs,
        notes: s.notes.length, handGrabbed: s.handRoot.grabbed, panel: window.vrmi.xrPanel() });
    }
    return log;
  }, steps);
}

async function bench(frames) {
  if (!await page.evaluate(() => window.vrmi.secondHand())) throw new Error('no second hand');
  const from = await page.evaluate(() => window.vrmi.stats().xrFrames);
  const t0 = Date.now();
  await until((end) => window.vrmi.stats().xrFrames >= end, from + frames, 200_000);
  const s = await page.evaluate(() => ({ ...window.vrmi.stats(), panel: window.vrmi.xrPanel().visible }));
  return { scriptMsP95: s.scriptMsP95, scriptMsP50: s.scriptMsP50, scriptMsParts: s.scriptMsParts, frames: s.xrFrames - from, seconds: (Date.now() - t0) / 1000, panel: s.panel,
    paused: s.paused, hands: 2, pageErrors };
}

async function pressAndPin() {
  const steps = await inVR([
    { by: 'controller', button: 'pause' }, { by: 'controller', scrub: 0.25 }, { by: 'controller', button: 'slower' },
    { by: 'controller', button: 'confidence' }, { by: 'controller', button: 'skeleton' },
    { by: 'controller', button: 'lighting' },
    { mode: 'hand' },
    { by: 'hand', button: 'pause' }, { by: 'hand', button: 'pause' }, { by: 'hand', scrub: 0.75 },
    { by: 'hand', button: 'faster' }, { by: 'hand', button: 'texture' }, { by: 'hand', button: 'skeleton' },
    { by: 'hand', button: 'pin' }, { by: 'hand', skin: true },
  ]);
  await until(() => window.vrmi.stats().notes.length === 1 && window.vrmi.stats().notes[0].id);
  await page.evaluate(() => new Promise((r) => setTimeout(r, 300)));
  const view = await page.evaluate(() => window.vrmi.xrView());
  await page.screenshot({ path: `${shots}/xr-panel.png` });
  await openVisit(`visit=${visit}`);
  await until(() => window.vrmi.stats().notes.length === 1 && window.vrmi.stats().notes[0].visible);
  // Paused at the end, and the view's follow of the hand settled: the marker stays where it is.
  await page.keyboard.press('End');
  await page.evaluate(() => new Promise((r) => setTimeout(r, 2500)));
  const desktop = (await page.evaluate(() => window.vrmi.stats())).notes[0];
  await page.screenshot({ path: `${shots}/xr-desktop.png` });
  return { steps, view, desktop, pageErrors };
}

try {
  await page.setViewportSize({ width: 960, height: 640 });
  await until(() => window.vrmi && window.vrmi.stats().server === 'sign in, then open a visit');
  await page.fill('#signin-user', user);
  await page.fill('#signin-password', password);
  await page.click('#signin button[type=submit]');
  await until(() => document.getElementById('whoami').textContent.length > 0);
  await openVisit(`visit=${visit}&xr=emulate`);
  await page.click('#VRButton');
  await until(() => window.vrmi.stats().xrPresenting && window.vrmi.stats().xrFrames >= 30);
  const out = benchFlag === '--bench' ? await bench(Number(benchFrames)) : await pressAndPin();
  process.stdout.write(JSON.stringify(out) + '\n');
} catch (e) {
  console.error(`xr_panel: ${e && e.stack ? e.stack : e}; page errors: ${pageErrors.join(' | ')}`);
  process.exitCode = 2;
} finally {
  clearTimeout(timer);
  await browser.close();
}
