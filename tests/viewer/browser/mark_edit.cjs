// Edit the point list while marking in headless Chromium: add, reorder, delete, rename, then place
// every point and Save; print the names seen after each step as one JSON line.
// usage: node mark_edit.cjs URL   (NODE_PATH must reach playwright-core)
const { openPage } = require("./launch.cjs");
(async () => {
  const [url] = process.argv.slice(2);
  const { browser, page } = await openPage();
  const get = (fn, arg) => page.evaluate(fn, arg);
  const names = () => get(() => state.lm.names.join(","));
  const until = text => page.waitForFunction(t => state.lm.names.join(",") === t, text, { timeout: 20000 });
  const out = { steps: [] };
  await page.goto(url);
  await page.waitForFunction(() => document.body.dataset.ready === "1" || window.faceregError, null, { timeout: 60000 });
  out.edit_controls_shown = await get(() => !document.getElementById("edit-points").hidden);
  await get(() => select(0, { centre: false }));
  await page.fill("#point-name", "top"); await page.click("#add-point"); await until("a,top,b,c");
  out.steps.push([await names(), await get(() => state.selected)]);
  await page.click("#point-down"); await until("a,b,top,c");
  out.steps.push([await names(), await get(() => state.selected)]);
  await get(() => select(3, { centre: false })); await page.click("#delete-point"); await until("a,b,top");
  out.steps.push([await names(), await get(() => state.selected)]);
  await get(() => select(1, { centre: false }));
  await page.fill("#point-name", "bee"); await page.click("#rename-point"); await until("a,bee,top");
  out.steps.push([await names(), await get(() => state.selected)]);
  const box = await page.locator("#canvas").boundingBox();
  await get(() => select(0, { centre: false }));
  for (const [k, dx] of [[1, -80], [2, 0], [3, 80]]) {
    await page.mouse.click(box.x + box.width / 2 + dx, box.y + box.height / 2);
    await page.waitForFunction(n => state.lm.placed.filter(Boolean).length === n, k, { timeout: 20000 });
  }
  await page.click("#save");
  await page.waitForFunction(() => /^Saved /.test(document.getElementById("status").textContent), null, { timeout: 20000 });
  console.log(JSON.stringify(out));
  await browser.close();
})().catch(err => { console.log(JSON.stringify({ error: String(err && err.stack || err) })); process.exit(1); });
