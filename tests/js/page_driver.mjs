// Usage: node tests/js/page_driver.mjs URL
//
// Opens the doctor page (URL, with its #doctor= token) in headless Debian Chromium, as
// doctor_browser.mjs does, and takes one JSON request a line on stdin, so that a test can act
// on the server between the page's steps:
//   {"until": "EXPR", "timeout_ms": N}  waits until EXPR (JavaScript over s = window.vrmi.stats())
//                                       is true, polling every 100 ms
//   {"shot": "FILE.png"}                a screenshot
//   {"fill": {"#id": "text", ...}}      types into the page's fields, as a user would
//   {"click": "SELECTOR"}               clicks an element (it must be visible)
//   {"text": "SELECTOR"}                answers the element's text as "text"; with "expect":
//                                       "WORDS", waits until the text holds them
//   {"select": {"#id": "value", ...}}   picks an option of a <select>, as a user would
//   {"viewport": [W, H]}                resizes the page's window
//   {"press": "KEY"}                    presses a key (Playwright's names: "Space", "ArrowLeft", "]")
//   {"clickAt": [X, Y]}                 clicks the page at CSS pixel (X, Y), as a mouse would
//   {"download": "SELECTOR", "to": F}   clicks an element that downloads a file, saved as F
//   {"reload": true}                    reloads the page
// and answers each with one JSON line: {stats, pageErrors} or {error, stats, pageErrors}.
// The browser closes at the end of stdin. Exit status 0, or 2 when the page could not be opened.
import { createInterface } from 'node:readline';

import { openDoctorPage } from './doctor_browser.mjs';

const url = process.argv[2];
if (!url) { console.error('usage: page_driver.mjs URL'); process.exit(2); }
const { browser, page, pageErrors } = await openDoctorPage(url);
// null while the page navigates (a reload destroys the context being evaluated in).
const stats = () => page.evaluate(() => (window.vrmi ? window.vrmi.stats() : null)).catch(() => null);

async function until(expr, timeoutMs) {
  const test = new Function('s', `return (${expr});`); // in node, not the page (its CSP has no eval)
  const end = Date.now() + timeoutMs;
  for (;;) {
    const s = await stats();
    if (s && test(s)) return s;
    if (Date.now() > end) throw new Error(`timed out after ${timeoutMs} ms waiting for ${expr}`);
    await new Promise((r) => setTimeout(r, 100));
  }
}

async function act(request) {
  if (request.viewport) await page.setViewportSize({ width: request.viewport[0], height: request.viewport[1] });
  if (request.reload) await page.reload();
  for (const [selector, value] of Object.entries(request.fill ?? {})) await page.fill(selector, value);
  for (const [selector, value] of Object.entries(request.select ?? {})) await page.selectOption(selector, value);
  if (request.click) await page.click(request.click, { timeout: 10_000 });
  if (request.press) await page.keyboard.press(request.press);
  if (request.clickAt) await page.mouse.click(request.clickAt[0], request.clickAt[1]);
  if (request.download) {
    const [download] = await Promise.all([page.waitForEvent('download', { timeout: 10_000 }), page.click(request.download)]);
    await download.saveAs(request.to);
  }
  if (!request.text) return undefined;
  const end = Date.now() + (request.timeout_ms ?? 20_000);
  for (;;) {
    const text = await page.locator(request.text).innerText({ timeout: 10_000 });
    if (!request.expect || text.includes(request.expect)) return text;
    if (Date.now() > end) throw new Error(`${request.text} says ${JSON.stringify(text)}, not ${request.expect}`);
    await new Promise((r) => setTimeout(r, 100));
  }
}

async function answer(request) {
  try {
    const text = await act(request);
    if (request.shot) await page.screenshot({ path: request.shot });
    const s = request.until ? await until(request.until, request.timeout_ms ?? 60_000) : await stats();
    return { stats: s, pageErrors, text };
  } catch (e) {
    return { error: String(e && e.message ? e.message : e), stats: await stats().catch(() => null), pageErrors };
  }
}

try {
  for await (const line of createInterface({ input: process.stdin })) {
    if (line.trim()) process.stdout.write(JSON.stringify(await answer(JSON.parse(line))) + '\n');
  }
} finally {
  await browser.close();
}
