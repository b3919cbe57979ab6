// Usage: node tests/js/xr_hands.mjs URL
//
// The doctor page (URL: a doctor link with &xr=emulate) in headless Debian Chromium, with
// IWER's emulated Quest 3 switched to tracked hands (no controllers) before Enter VR.
// Inside the immersive-vr session the emulated right hand pinches (select) and lets go,
// pinches and carries, pinches and turns; then both hands pinch and are drawn apart.
// Prints one JSON line: steps = for each grab, the hands' pinch points (the middle of the
// thumb and index finger tips, from IWER's joint spaces; its global space is three's
// local-floor space) when the pinch took hold and before letting go, and the page's
// handRoot (position, scale) after letting go; and pageErrors.
// Exit status 0 when the page ran, 2 on failure (timeout included).
import { openDoctorPage } from './doctor_browser.mjs';

const [url] = process.argv.slice(2);
const timeoutMs = 60_000;
if (!url) { console.error('usage: xr_hands.mjs URL'); process.exit(2); }

const timer = setTimeout(() => { console.error('xr_hands: timed out'); process.exit(2); }, timeoutMs + 10_000);
const { browser, page, pageErrors } = await openDoctorPage(url);
try {
  await page.waitForFunction(() => window.vrmi && window.vrmi.xrEmulator, null, { timeout: timeoutMs, polling: 100 });
  await page.evaluate(() => { window.vrmi.xrEmulator.primaryInputMode = 'hand'; });
  await page.click('#VRButton');
  await page.waitForFunction(() => window.vrmi.stats().xrPresenting && window.vrmi.stats().xrFrames >= 30,
    null, { timeout: timeoutMs, polling: 100 });

  const steps = await page.evaluate(async () => {
    const { P_SPACE } = await import('/iwer/build/iwer.module.js');
    const dev = window.vrmi.xrEmulator;
    const { left, right } = dev.hands;
    // IWER applies a pinch value or a move at the start of the next XR frame: wait a few.
    const frames = (n) => new Promise((resolve) => {
      const until = window.vrmi.stats().xrFrames + n;
      const tick = () => (window.vrmi.stats().xrFrames >= until ? resolve() : setTimeout(tick, 10));
      tick();
    });
    const mul = (a, b) => { // 4x4, column-major (gl-matrix)
      const out = new Array(16).fill(0);
      for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) for (let k = 0; k < 4; k++) out[c * 4 + r] += a[k * 4 + r] * b[c * 4 + k];
      return out;
    };
    const worldPos = (space) => {
      let m = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1];
      for (let s = space; s; s = s[P_SPACE].parentSpace) m = mul(Array.from(s[P_SPACE].offsetMatrix), m);
      return [m[12], m[13], m[14]];
    };
    const pinchPoint = (h) => {
      const [a, b] = ['thumb-tip', 'index-finger-tip'].map((j) => worldPos(h.inputSource.hand.get(j)));
      return a.map((v, i) => (v + b[i]) / 2);
    };
    // handRoot's position in stats() is in its parent's frame: the scene's (the world) only
    // while no hand holds it, so the model is looked at after each let-go.
    const model = () => window.vrmi.stats().handRoot;
    const settle = () => frames(4);
    const log = { start: model() };
    // pinch with hands, act (moving them) while holding, let go: the pinch points while
    // holding (before and after act), and the model after letting go.
    const grab = async (name, hands, act) => {
      hands.forEach((h) => h.updatePinchValue(1));
      await settle();
      const held = { right: pinchPoint(right), left: pinchPoint(left) };
      act();
      await settle();
      const moved = { right: pinchPoint(right), left: pinchPoint(left) };
      hands.forEach((h) => h.updatePinchValue(0));
      await settle();
      log[name] = { held, moved, ...model() };
    };

    await grab('tap', [right], () => {}); // one hand
    await grab('carry', [right], () => { right.position.x += 0.2; right.position.y += 0.05; });
    await grab('turn', [right], () => right.quaternion.set(0, Math.SQRT1_2, 0, Math.SQRT1_2)); // 90° about +Y
    right.quaternion.set(0, 0, 0, 1);
    right.position.x -= 0.2;
    await settle();
    log.away = model(); // the hand moved and turned back without pinching
    await grab('apart', [left, right], () => { left.position.x -= 0.15; right.position.x += 0.15; }); // both
    // Holding with a pinch when the hands give way to controllers: the model is let go.
    right.updatePinchValue(1);
    await settle();
    const grabbedBefore = model().grabbed;
    dev.primaryInputMode = 'controller';
    await settle();
    log.switched = { grabbedBefore, ...model() };
    return log;
  });
  process.stdout.write(JSON.stringify({ steps, pageErrors, browser: browser.version() }) + '\n');
} catch (e) {
  console.error(`xr_hands: ${e && e.stack ? e.stack : e}`);
  process.exitCode = 2;
} finally {
  clearTimeout(timer);
  await browser.close();
}
