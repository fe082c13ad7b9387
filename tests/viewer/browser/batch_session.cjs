// Batch review in headless Chromium: on each scan accept landmark k, then Save and next, to the end.
// usage: node batch_session.cjs URL   (NODE_PATH must reach playwright-core)
const { openPage } = require("./launch.cjs");
(async () => {
  const [url] = process.argv.slice(2);
  const { browser, page } = await openPage();
  const get = (fn, arg) => page.evaluate(fn, arg);
  const out = { titles: [] };
  await page.goto(url);
  for (let k = 0; ; k++) {
    await page.waitForFunction(() => document.body.dataset.ready === "1" || window.faceregError, null, { timeout: 60000 });
    const error = await get(() => window.faceregError || null);
    if (error) throw new Error(error);
    out.titles.push(await get(() => document.getElementById("title").textContent));
    await get(i => select(i), k);
    await page.keyboard.press("a");
    await page.waitForFunction(i => state.lm.pinned[i] === true, k, { timeout: 20000 });
    const last = await get(() => state.lm.batch.index === state.lm.batch.count - 1);
    if (last) {
      await page.click("#next");
      await page.waitForFunction(() => window.faceregStopped, null, { timeout: 20000 });
      out.last = await get(() => document.getElementById("status").textContent);
      break;
    }
    await Promise.all([page.waitForNavigation({ timeout: 60000 }), page.click("#next")]);
  }
  console.log(JSON.stringify(out));
  await browser.close();
})().catch(err => { console.log(JSON.stringify({ error: String(err && err.stack || err) })); process.exit(1); });
