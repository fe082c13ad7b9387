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
  const started = performance.now(), startedEpoch = Date.now();
  await page.goto(url);
  await page.waitForFunction(() => document.body.dataset.ready === "1" || window.faceregError, null,
                             { timeout: 60000, polling: 10 });
  const seen_s = (performance.now() - started) / 1000;
  const error = await page.evaluate(() => window.faceregError || null);
  const steps_ms = await page.evaluate(() => window.faceregTimings || null);
  // When the document's clock started (after the browser set up the page for the new site).
  const origin_ms = (await page.evaluate(() => performance.timeOrigin)) - startedEpoch;
  const nav = await page.evaluate(() => { const n = performance.getEntriesByType("navigation")[0];
    return { redirect_end: Math.round(n.redirectEnd), response_end: Math.round(n.responseEnd),
             dom_content_loaded: Math.round(n.domContentLoadedEventEnd) }; });
  // Ready = the page's own clock when it set the marker (polling from here lags behind a busy page).
  await page.waitForFunction(() => window.faceregTimings && window.faceregTimings.first_frame !== undefined, null,
                             { timeout: 60000 });
  // The side view (the model beside the scan, when given) loads after the full texture.
  await page.waitForFunction(() => window.faceregTimings && window.faceregTimings.side !== undefined || window.faceregError,
                             null, { timeout: 120000 });
  const t = await page.evaluate(() => ({ origin: performance.timeOrigin, ...window.faceregTimings }));
  const ready_s = (t.origin + t.start + t.ready - startedEpoch) / 1000;
  const first_frame_s = (t.origin + t.start + t.first_frame - startedEpoch) / 1000;
  const side_s = (t.origin + t.start + t.side - startedEpoch) / 1000;
  const side_error = await page.evaluate(() => window.faceregError || null);
  console.log(JSON.stringify({ ready_s, first_frame_s, side_s, side_error, seen_s, error, steps_ms, document_clock_started_ms: Math.round(origin_ms), navigation_ms: nav }));
  await browser.close();
  process.exit(0);
})().catch(err => { console.log(JSON.stringify({ error: String(err) })); process.exit(1); });
