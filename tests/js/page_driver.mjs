// Usage: node tests/js/page_driver.mjs URL
//
// Opens the doctor page (URL, with its #doctor= token) in headless Debian Chromium, as
// doctor_browser.mjs does, and takes one JSON request a line on stdin, so that a test can act
// on the server between the page's steps:
//   {"until": "EXPR", "timeout_ms": N}  waits until EXPR (JavaScript over s = window.vrmi.stats())
//                                       is true, polling every 100 ms
//   {"shot": "FILE.png"}                a screenshot
// and answers each with one JSON line: {stats, pageErrors} or {error, stats, pageErrors}.
// The browser closes at the end of stdin. Exit status 0, or 2 when the page could not be opened.
import { createInterface } from 'node:readline';

import { openDoctorPage } from './doctor_browser.mjs';

const url = process.argv[2];
if (!url) { console.error('usage: page_driver.mjs URL'); process.exit(2); }
const { browser, page, pageErrors } = await openDoctorPage(url);
const stats = () => page.evaluate(() => (window.vrmi ? window.vrmi.stats() : null));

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

async function answer(request) {
  try {
    if (request.shot) await page.screenshot({ path: request.shot });
    const s = request.until ? await until(request.until, request.timeout_ms ?? 60_000) : await stats();
    return { stats: s, pageErrors };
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
