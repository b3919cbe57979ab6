// The doctor page in headless Debian Chromium (/usr/bin/chromium via playwright-core, or
// VRMI_CHROMIUM), as the browser tests open it: SwiftShader WebGL, the server's self-signed
// certificate accepted, a 480x360 viewport, page errors, console errors and failed requests
// (other than the live socket's) collected in pageErrors.
import { createRequire } from 'node:module';

const require = createRequire(import.meta.url);

export async function openDoctorPage(url) {
  const { chromium } = require('playwright-core');
  const browser = await chromium.launch({
    executablePath: process.env.VRMI_CHROMIUM || '/usr/bin/chromium',
    args: ['--headless', '--no-sandbox', '--no-first-run', '--disable-background-networking',
      '--disable-component-update', '--disable-sync', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'],
  });
  try {
    const context = await browser.newContext({ ignoreHTTPSErrors: true, viewport: { width: 480, height: 360 } });
    const page = await context.newPage();
    const pageErrors = [];
    page.on('pageerror', (e) => pageErrors.push(String(e && e.message ? e.message : e)));
    page.on('console', (m) => { if (m.type() === 'error') pageErrors.push(m.text()); });
    page.on('requestfailed', (r) => { if (!r.url().includes('/ws/')) pageErrors.push(`request failed: ${r.url().split('#')[0]}`); });
    await page.goto(url);
    return { browser, page, pageErrors };
  } catch (e) {
    await browser.close();
    throw e;
  }
}
