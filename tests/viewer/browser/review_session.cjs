// A scripted review in headless Chromium, as a user would do it, reporting what the page did at each
// step as one JSON line; tests/viewer/test_viewer_browser.py asserts it and the saved file.
// usage: node review_session.cjs URL SHOT_DIR   (NODE_PATH must reach playwright-core)
const { openPage } = require("./launch.cjs");
(async () => {
  const [url, shots] = process.argv.slice(2);
  const { browser, page } = await openPage();
  const out = {};
  const get = (fn, arg) => page.evaluate(fn, arg);
  const settle = () => page.waitForFunction(() => state.visible !== null, null, { timeout: 20000 });

  await page.goto(url);
  await page.waitForFunction(() => document.body.dataset.ready === "1" || window.faceregError, null, { timeout: 60000 });
  out.error = await get(() => window.faceregError || null);
  if (out.error) throw new Error(out.error);
  out.address = page.url();
  const box = await page.locator("#canvas").boundingBox();
  out.canvas = box;

  // N through every landmark, then P once.
  await page.locator("#canvas").hover();
  out.n_order = [];
  for (let k = 0; k < (await get(() => state.lm.names.length)); k++) {
    await page.keyboard.press("n"); out.n_order.push(await get(() => state.selected));
  }
  await page.keyboard.press("p"); out.after_p = await get(() => state.selected);

  // Selection: ringed, centred, list scrolled to it. Screenshot without and with the ring.
  await page.keyboard.press("Escape");
  const last = await get(() => state.lm.names.length - 1);
  await get(i => { state.center = state.lm.positions[i].slice(); draw(); }, last);
  await page.waitForTimeout(300);
  await page.screenshot({ path: `${shots}/before_select.png` });
  await get(i => select(i), last);
  await page.waitForTimeout(300);
  await page.screenshot({ path: `${shots}/selected.png` });
  out.selected_last = last;
  out.row_in_list = await get(() => {
    const row = document.querySelector(".row.selected").getBoundingClientRect();
    const list = document.getElementById("list").getBoundingClientRect();
    window.faceregRowRect = [row.top, row.bottom, list.top, list.bottom];
    return row.top >= list.top - 1 && row.bottom <= list.bottom + 1;   // sub-pixel layout
  });

  out.row_rect = await get(() => window.faceregRowRect);
  out.reference = await get(() => { const svg = document.getElementById("reference"), sel = svg.querySelector("circle.selected");
    return { shown: !svg.hidden, circles: svg.querySelectorAll("circle").length,
             selected_at: sel && [Number(sel.getAttribute("cx")), -Number(sel.getAttribute("cy"))],
             expected: state.lm.schematic[state.selected] }; });
  // Occluded landmark 0 (under the plate): reported hidden and a click on it does not select it.
  await page.keyboard.press("Escape");
  await get(() => { state.center = state.lm.positions[0].slice(); state.visible = null; draw(); });
  await settle();
  out.visible0 = await get(() => state.visible[0]);
  const at0 = await get(() => screenOf(state.lm.positions[0]));
  await page.mouse.click(at0[0], at0[1]);
  await page.waitForTimeout(200);
  out.selected_after_click_on_hidden = await get(() => state.selected);

  // Move by clicking: select 30 (centred), click 40 px left of the centre.
  await get(() => select(30));
  await settle();
  out.position30_before = await get(() => state.lm.positions[30]);
  await page.mouse.click(box.x + box.width / 2 - 40, box.y + box.height / 2);
  await page.waitForFunction(() => state.lm.pinned[30] === true, null, { timeout: 20000 });
  out.position30_moved = await get(() => state.lm.positions[30]);

  // Drag 20 along the surface: press on it (selected, so centred), move, release.
  await get(() => select(20));
  await settle();
  const yaw = await get(() => state.yaw);
  const at20 = await get(() => screenOf(state.lm.positions[20]));
  await page.mouse.move(at20[0], at20[1]); await page.mouse.down();
  await page.mouse.move(at20[0] + 50, at20[1] + 30, { steps: 8 });
  await page.waitForTimeout(300);
  out.drag_preview_shown = await get(() => state.preview !== null);
  await page.mouse.up();
  await page.waitForFunction(() => state.lm.pinned[20] === true, null, { timeout: 20000 });
  out.position20_dragged = await get(() => state.lm.positions[20]);
  out.drag_target = await get(async ([x, y]) => (await api("/api/pick", screenToRay(x, y))).point, [at20[0] + 50, at20[1] + 30]);
  out.drag_rotated = (await get(() => state.yaw)) !== yaw;

  // View toggles: names, wireframe, texture.
  await page.keyboard.press("g");
  out.labels = await get(() => [...document.querySelectorAll("#labels .label")].map(l => l.textContent));
  out.visible_names = await get(() => state.lm.names.filter((_, i) => isVisible(i)));
  await page.keyboard.press("g");
  out.labels_off = await get(() => document.querySelectorAll("#labels .label").length);
  await page.keyboard.press("w");
  out.wireframe = await get(() => [state.wireframe, state.edgeCount, state.mesh.index_count, document.getElementById("show-wireframe").checked]);
  await page.keyboard.press("w");
  await page.click("#show-texture");
  out.texture_off = await get(() => state.showTexture);
  await page.keyboard.press("t");
  out.texture_back = await get(() => state.showTexture);

  // Accept 10 with the A key.
  await get(() => select(10));
  out.position10 = await get(() => state.lm.positions[10]);
  await page.keyboard.press("a");
  await page.waitForFunction(() => state.lm.pinned[10] === true, null, { timeout: 20000 });

  // Re-run, then undo it, undo the accept, redo it.
  await page.click("#rematch");
  await page.waitForFunction(() => state.lm.can_undo && /Matching done/.test(document.getElementById("status").textContent),
                             null, { timeout: 20000 });
  out.after_rerun = await get(() => state.lm.positions);
  await page.keyboard.press("Control+z");
  await page.waitForFunction(() => state.lm.can_redo === true, null, { timeout: 20000 });
  out.after_undo_rerun = await get(() => state.lm.positions);
  await page.keyboard.press("Control+z");
  await page.waitForFunction(() => state.lm.pinned[10] === false, null, { timeout: 20000 });
  await page.keyboard.press("Control+Shift+z");
  await page.waitForFunction(() => state.lm.pinned[10] === true, null, { timeout: 20000 });
  out.pinned_after_undo_redo = await get(() => state.lm.pinned);

  // Pan (shift-drag), reset, side preset.
  const home = await get(() => state.home);
  await get(() => select(-1, { centre: false }));
  await get(() => resetView());
  await page.keyboard.down("Shift");
  await page.mouse.move(box.x + 300, box.y + 300); await page.mouse.down();
  await page.mouse.move(box.x + 400, box.y + 300, { steps: 5 }); await page.mouse.up();
  await page.keyboard.up("Shift");
  out.pan = { home, after: await get(() => state.center), yaw: await get(() => state.yaw) };
  await page.click("#reset");
  out.after_reset = await get(() => state.center);
  await page.click("#left");
  out.yaw_left = await get(() => state.yaw);
  await page.click("#front");

  // Closing the tab with unsaved changes asks first: the page cancels the beforeunload event
  // (the browser then shows its "Leave site?" dialog).
  out.dirty_before_close = await get(() => state.lm.dirty);
  out.close_cancelled = await get(() => { const e = new Event("beforeunload", { cancelable: true });
    window.dispatchEvent(e); return e.defaultPrevented; });

  // Quit: asks (unsaved changes), Save and quit.
  await page.click("#quit");
  out.quit_dialog_shown = await get(() => !document.getElementById("quit-dialog").hidden);
  await page.click("#quit-save");
  await page.waitForFunction(() => window.faceregStopped, null, { timeout: 20000 });
  out.stopped = await get(() => window.faceregStopped);
  out.final = await get(() => ({ positions: state.lm.positions, pinned: state.lm.pinned }));
  out.close_cancelled_after_quit = await get(() => { const e = new Event("beforeunload", { cancelable: true });
    window.dispatchEvent(e); return e.defaultPrevented; });
  console.log(JSON.stringify(out));
  await browser.close();
})().catch(err => { console.log(JSON.stringify({ error: String(err && err.stack || err) })); process.exit(1); });
