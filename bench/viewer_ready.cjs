// Helper of bench/viewer_ready.py: launch headless Chromium, print "browser-up", read the page URL on
// stdin, open it and print {ready_s} once the page has set its ready marker (NODE_PATH: playwright-core).
const { chromium } = require("playwright-core");
const readline = require("readline");
(async () => {
  const browser = await chromium.launch({
    executablePath: process.env.FACEREG_CHROMIUM || "/usr/bin/chromium",
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"],
  });
  const page = await browser.newPage({ viewport: { width: 1000, height: 700 } });
  await page.goto("about:blank");
  console.log("browser-up");
  const url = await new Promise(resolve => readline.createInterface({ input: process.stdin }).once("line", resolve));
  const started = performance.now();
  await page.goto(url);
  await page.waitForFunction(() => document.body.dataset.ready === "1" || window.faceregError, null,
                             { timeout: 60000, polling: 10 });
  const ready_s = (performance.now() - started) / 1000;
  const error = await page.evaluate(() => window.faceregError || null);
  const steps_ms = await page.evaluate(() => window.faceregTimings || null);
  console.log(JSON.stringify({ ready_s, error, steps_ms }));
  await browser.close();
  process.exit(0);
})().catch(err => { console.log(JSON.stringify({ error: String(err) })); process.exit(1); });
