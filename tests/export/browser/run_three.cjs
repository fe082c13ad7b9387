// Open morph_page.html in headless Debian Chromium through playwright-core and print window.__result
// as JSON. Usage: node run_three.cjs PAGE_URL [CHROMIUM_PATH [SCREENSHOT.png]]. Exit 0 when the page reported.
"use strict";
const { chromium } = require("playwright-core");

(async () => {
  const url = process.argv[2];
  const executablePath = process.argv[3] || "/usr/bin/chromium";
  const browser = await chromium.launch({
    executablePath,
    headless: true,
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run"],
  });
  try {
    const page = await browser.newPage();
    const console_lines = [];
    page.on("console", (msg) => console_lines.push(`${msg.type()}: ${msg.text()}`));
    page.on("pageerror", (err) => console_lines.push(`pageerror: ${err}`));
    await page.goto(url);
    await page.waitForFunction(() => window.__result !== undefined, null, { timeout: 30000 });
    const result = await page.evaluate(() => window.__result);
    result.console = console_lines;
    if (process.argv[4]) await page.locator("#view").screenshot({ path: process.argv[4] });
    console.log(JSON.stringify(result));
  } finally {
    await browser.close();
  }
})().catch((err) => { console.error(String(err)); process.exit(1); });
