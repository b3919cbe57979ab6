// Usage: node tests/js/patient_page.mjs PLAN_JSON
//
// Drives the patient's page in headless Debian Chromium (/usr/bin/chromium via playwright-core,
// or VRMI_CHROMIUM) with a video file as its camera. PLAN: {video: FILE.y4m | null, phone: bool,
// allowCamera: bool, steps: [...]}, each step one of
//   {goto: URL}                  open URL
//   {reload: true}               reload the page
//   {until: EXPR, timeout_ms}    wait until EXPR (JavaScript over s = window.vrmiPatient.stats()) holds
//   {tap: SELECTOR}              tap (phone) or click it
//   {fill: SELECTOR, text}       type text into it
//   {shot: FILE.png}             a screenshot
//   {throttle: BYTES_PER_S}      the browser's uploads slowed to this (DevTools' network emulation);
//                                a string: an expression over s, as until's
//   {signal: NAME}               print {"signal": NAME, "s": stats} and wait for a line on stdin
//                                (the test acts meanwhile)
// phone: a 390x844 touch viewport (is_mobile, has_touch); else a 1280x800 desktop one.
// allowCamera: the camera permission granted (Chromium's fake UI accepts); else refused.
// noCamera: no fake camera at all (this machine has none): the browser finds no camera.
// Prints one JSON line: {stats: [stats after each step], pageErrors, uploads: the page's tus
// requests and their answers, in order, for a failing test to show}; exit 2 when a step failed.
import { createRequire } from 'node:module';
import { createInterface } from 'node:readline';

const require = createRequire(import.meta.url);
const plan = JSON.parse(process.argv[2] || 'null');
if (!plan) { console.error('usage: patient_page.mjs PLAN_JSON'); process.exit(2); }

const { chromium } = require('playwright-core');
const args = ['--headless', '--no-sandbox', '--no-first-run', '--disable-background-networking',
  '--disable-component-update', '--disable-sync', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
  '--autoplay-policy=no-user-gesture-required'];
if (!plan.noCamera) args.push('--use-fake-device-for-media-stream');
if (plan.video) args.push(`--use-file-for-fake-video-capture=${plan.video}`);
if (plan.allowCamera) args.push('--use-fake-ui-for-media-stream');
const browser = await chromium.launch({ executablePath: process.env.VRMI_CHROMIUM || '/usr/bin/chromium', args });
const view = plan.phone
  ? { viewport: { width: 390, height: 844 }, deviceScaleFactor: 2, isMobile: true, hasTouch: true }
  : { viewport: { width: 1280, height: 800 } };
const context = await browser.newContext({ ignoreHTTPSErrors: true, locale: plan.locale || 'en-US', ...view });
if (!plan.allowCamera) await context.clearPermissions();
const page = await context.newPage();
const pageErrors = [];
const uploads = [];
const isUpload = (r) => new URL(r.url()).pathname.startsWith('/api/device/uploads/');
page.on('request', (r) => { if (isUpload(r)) uploads.push(`${r.method()} ${new URL(r.url()).pathname} offset ${r.headers()['upload-offset'] ?? '-'}`); });
page.on('response', (r) => { if (isUpload(r)) uploads.push(`  ${r.status()} offset ${r.headers()['upload-offset'] ?? '-'}`); });
page.on('pageerror', (e) => pageErrors.push(String(e && e.message ? e.message : e)));
// A failed load is named by its response (the console's line does not say which); the API's
// refusals are answers the page shows, not errors.
page.on('console', (m) => { if (m.type() === 'error' && !m.text().startsWith('Failed to load resource')) pageErrors.push(m.text()); });
page.on('response', (r) => { if (r.status() >= 400 && !new URL(r.url()).pathname.startsWith('/api/')) pageErrors.push(`${r.status()} ${r.url().split('#')[0]}`); });
// A request to the API cut by the network (the upload test's outage) is the page's to survive.
page.on('requestfailed', (r) => { if (!new URL(r.url()).pathname.startsWith('/api/')) pageErrors.push(`request failed: ${r.url().split('#')[0]}`); });
const stats = () => page.evaluate(() => (window.vrmiPatient ? window.vrmiPatient.stats() : null));

async function until(expr, timeoutMs) {
  const test = new Function('s', `return (${expr});`); // in node, not the page (its CSP has no eval)
  const end = Date.now() + timeoutMs;
  for (;;) {
    const s = await stats().catch(() => null);
    if (s && test(s)) return;
    if (Date.now() > end) throw new Error(`timed out after ${timeoutMs} ms waiting for ${expr}: ${JSON.stringify(s)}`);
    await new Promise((r) => setTimeout(r, 100));
  }
}

let stdin = null;
async function signal(name) {
  stdin ??= createInterface({ input: process.stdin })[Symbol.asyncIterator]();
  process.stdout.write(JSON.stringify({ signal: name, s: await stats() }) + '\n');
  await stdin.next();
}

async function throttle(rate) {
  const bytesPerS = typeof rate === 'string' ? new Function('s', `return (${rate});`)(await stats()) : rate;
  const cdp = await context.newCDPSession(page);
  await cdp.send('Network.enable');
  await cdp.send('Network.emulateNetworkConditions', { offline: false, latency: 0, downloadThroughput: -1,
    uploadThroughput: bytesPerS });
}

async function run(step) {
  if (step.throttle) await throttle(step.throttle);
  if (step.signal) await signal(step.signal);
  if (step.goto) await page.goto(step.goto);
  if (step.reload) await page.reload();
  if (step.until) await until(step.until, step.timeout_ms ?? 60_000);
  if (step.tap) await (plan.phone ? page.tap(step.tap) : page.click(step.tap));
  if (step.fill) await page.fill(step.fill, step.text);
  // A frame of a page busy detecting (MediaPipe on SwiftShader: seconds a frame) comes late.
  if (step.shot) await page.screenshot({ path: step.shot, timeout: 90_000 });
}

const out = { stats: [], pageErrors, uploads };
let status = 0;
try {
  for (const step of plan.steps) {
    await run(step);
    out.stats.push(await stats());
  }
} catch (e) {
  out.error = String(e && e.message ? e.message : e);
  status = 2;
} finally {
  await browser.close();
}
process.stdout.write(JSON.stringify(out) + '\n');
process.exit(status);
