// Mark five named points from scratch in headless Chromium: follow the prompts, click the surface,
// undo the last one and place it again, Save; print what the page showed as one JSON line.
// usage: node mark_session.cjs URL   (NODE_PATH must reach playwright-core)
const { openPage } = require("./launch.cjs");
(async () => {
  const [url] = process.argv.slice(2);
  const { browser, page } = await openPage();
  const get = (fn, arg) => page.evaluate(fn, arg);
  const statusText = () => get(() => document.getElementById("status").textContent);
  const out = { prompts: [], selected: [] };
  await page.goto(url);
  await page.waitForFunction(() => document.body.dataset.ready === "1" || window.faceregError, null, { timeout: 60000 });
  out.error = await get(() => window.faceregError || null);
  if (out.error) throw new Error(out.error);
  const box = await page.locator("#canvas").boundingBox();
  const cx = box.x + box.width / 2, cy = box.y + box.height / 2;
  const clicks = [[-100, -60], [100, -60], [0, 0], [-80, 80], [80, 80]];
  for (let k = 0; k < clicks.length; k++) {
    out.prompts.push(await statusText()); out.selected.push(await get(() => state.selected));
    await page.mouse.click(cx + clicks[k][0], cy + clicks[k][1]);
    await page.waitForFunction(n => state.lm.placed.filter(Boolean).length === n, k + 1, { timeout: 20000 });
  }
  out.after_all = await statusText();
  out.save_buttons_hidden = await get(() => ["accept", "unpin", "rematch"].map(id => document.getElementById(id).hidden));
  await page.keyboard.press("Control+z");
  await page.waitForFunction(() => state.lm.placed[4] === false, null, { timeout: 20000 });
  // The undone point is to be placed again: select it, click elsewhere.
  await get(() => select(4, { centre: false }));
  out.prompt_again = await statusText();
  await page.mouse.click(cx + 60, cy + 100);
  await page.waitForFunction(() => state.lm.placed[4] === true, null, { timeout: 20000 });
  await page.click("#save");
  await page.waitForFunction(() => /^Saved /.test(document.getElementById("status").textContent), null, { timeout: 20000 });
  out.saved_status = await statusText();
  out.dirty = await get(() => state.lm.dirty);
  console.log(JSON.stringify(out));
  await browser.close();
})().catch(err => { console.log(JSON.stringify({ error: String(err && err.stack || err) })); process.exit(1); });
