// Drive the correction page in headless Chromium: select a landmark, click the surface, read back.
// usage: node correct_page.cjs URL SCREENSHOT.png   (NODE_PATH must reach playwright-core)
const { chromium } = require("playwright-core");
(async () => {
  const [url, shot] = process.argv.slice(2);
  const browser = await chromium.launch({
    executablePath: process.env.FACEREG_CHROMIUM || "/usr/bin/chromium",
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"],
  });
  const page = await browser.newPage({ viewport: { width: 1000, height: 700 } });
  await page.goto(url);
  await page.waitForFunction(() => window.faceregReady || window.faceregError, null, { timeout: 60000 });
  const error = await page.evaluate(() => window.faceregError || null);
  let result = { error };
  if (!error) {
    await page.evaluate(() => select(30));
    const box = await page.locator("#canvas").boundingBox();
    // Click 40 px left of the view centre: on the face, away from the selected nose tip.
    await page.mouse.click(box.x + box.width / 2 - 40, box.y + box.height / 2);
    await page.waitForFunction(() => state.lm.pinned[30] === true, null, { timeout: 20000 });
    result = await page.evaluate(async () => (await fetch("/api/landmarks")).json());
    result.url = page.url;
  }
  if (shot) await page.screenshot({ path: shot });
  console.log(JSON.stringify(result));
  await browser.close();
})().catch((err) => { console.log(JSON.stringify({ error: String(err) })); process.exit(1); });
