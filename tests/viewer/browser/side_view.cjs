// The side view in headless Chromium: the model beside the scan with linked cameras, the model's
// point highlighted, the morph preview's weight slider; then the controls the review script does not
// press (Home, R, the wheel, Ctrl+Y, Unpin, Save). One JSON line; tests/viewer/test_side_view_browser.py
// asserts it, the screenshots and the saved file.
// usage: node side_view.cjs URL SHOT_DIR   (NODE_PATH must reach playwright-core)
const { openPage } = require("./launch.cjs");
(async () => {
  const [url, shots] = process.argv.slice(2);
  const { browser, page } = await openPage();
  const out = {};
  const get = (fn, arg) => page.evaluate(fn, arg);
  const camera = () => get(() => { const c = sideCamera(); return { main: [state.yaw, state.pitch, state.distance, ...state.center],
                                                                    side: [c.yaw, c.pitch, c.distance, ...c.center] }; });
  const frame = () => page.waitForTimeout(250);
  const drag = async (box, dx, dy) => {
    await page.mouse.move(box.x + box.width / 2, box.y + box.height / 2); await page.mouse.down();
    await page.mouse.move(box.x + box.width / 2 + dx, box.y + box.height / 2 + dy, { steps: 6 }); await page.mouse.up();
  };

  await page.goto(url);
  await page.waitForFunction(() => document.body.dataset.side === "1" || window.faceregError, null, { timeout: 60000 });
  out.error = await get(() => window.faceregError || null);
  if (out.error) throw new Error(out.error);
  const main = await page.locator("#canvas").boundingBox(), side = await page.locator("#side-canvas").boundingBox();
  out.boxes = { main, side };
  out.side_kinds = await get(() => [...document.getElementById("side-kind").options].map(o => o.value));
  out.shown = await get(() => state.side.kind);

  // Linked: dragging the side view turns the main one (and the other way round).
  out.linked_start = await camera();
  await page.screenshot({ path: `${shots}/linked_before.png` });
  await drag(side, 80, 30); await frame();
  out.after_side_drag = await camera();
  await page.screenshot({ path: `${shots}/linked_after_side_drag.png` });
  await drag(main, -60, 0); await frame();
  out.after_main_drag = await camera();
  await page.mouse.move(side.x + side.width / 2, side.y + side.height / 2);
  await page.mouse.wheel(0, 300); await frame();
  out.after_side_wheel = await camera();

  // Unlinked (K): the side view turns alone; linked again, it takes the main camera.
  await page.keyboard.press("k");
  out.unlinked_checkbox = await get(() => document.getElementById("link-cameras").checked);
  await drag(side, 100, 0); await frame();
  out.after_unlinked_side_drag = await camera();
  await get(i => select(i), 8);
  out.unlinked_select = await get(() => [sideCamera().center, state.side.meshes.model.landmark_positions[state.side.highlighted],
                                         state.side.meshes.model.landmark_names[state.side.highlighted], state.lm.names[8]]);
  await get(() => select(-1, { centre: false }));
  await page.click("#link-cameras");
  out.relinked = await camera();
  out.relinked_checkbox = await get(() => document.getElementById("link-cameras").checked);

  // The model's point of the selected landmark is ringed in the model view.
  await get(() => resetView());
  await get(i => select(i), 30); await frame();
  out.selected_name = await get(() => state.lm.names[state.selected]);
  out.highlighted = await get(() => state.side.highlighted);
  out.highlighted_name = await get(() => state.side.meshes.model.landmark_names[state.side.highlighted]);
  out.highlighted_screen = await get(() => screenOf(state.side.meshes.model.landmark_positions[state.side.highlighted], state.side.renderer));
  await page.screenshot({ path: `${shots}/model_highlight.png` });
  await get(() => select(-1, { centre: false })); await frame();
  await get(() => { state.center = state.lm.positions[30].slice(); draw(); }); await frame();
  await page.screenshot({ path: `${shots}/model_no_highlight.png` });
  out.highlighted_none = await get(() => state.side.highlighted);
  await page.keyboard.press("g");
  out.side_labels = await get(() => document.querySelectorAll("#side-labels .label").length);
  await page.keyboard.press("g");

  // Morph preview: the slider's weight changes the mesh drawn in the side view.
  await page.selectOption("#side-kind", "preview"); await frame();
  out.preview_shown = await get(() => [state.side.kind, !document.getElementById("morph").hidden,
                                       [...document.getElementById("morph-target").options].map(o => o.textContent)]);
  await get(() => { state.center = state.lm.positions[51].slice(); state.distance = state.radius * 2.5; draw(); }); await frame();
  await page.screenshot({ path: `${shots}/morph_0.png` });
  const slider = await page.locator("#morph-weight").boundingBox();
  await page.mouse.click(slider.x + slider.width - 2, slider.y + slider.height / 2); await frame();
  out.weight = await get(() => [state.side.meshes.preview.weights[0], document.getElementById("morph-value").textContent]);
  out.morphed_sample = await get(() => { const m = state.side.meshes.preview; const v = [];
    for (let i = 0; i < m.vertex_count; i += 97) v.push([i, m.positions[3 * i], m.positions[3 * i + 1], m.positions[3 * i + 2]]); return v; });
  await page.screenshot({ path: `${shots}/morph_1.png` });
  await page.click("#morph-reset"); await frame();
  out.weight_after_reset = await get(() => state.side.meshes.preview.weights[0]);
  out.morph_box = await page.locator("#side-canvas").boundingBox();
  out.mouth_screen = await get(() => screenOf(state.lm.positions[51], state.main));

  // The remaining view controls: R, Home, the wheel on the main view.
  await page.mouse.move(main.x + main.width / 2, main.y + main.height / 2);
  await page.keyboard.press("r"); out.yaw_r = await get(() => state.yaw);
  await page.keyboard.press("l"); out.yaw_l = await get(() => state.yaw);
  await page.keyboard.press("f"); out.yaw_f = await get(() => state.yaw);
  const before = await get(() => state.distance);
  await page.mouse.wheel(0, -200); await frame();
  out.zoom = [before, await get(() => state.distance)];
  await drag(main, 50, 40);
  await page.keyboard.press("Home");
  out.after_home = await get(() => [state.yaw, state.pitch, state.distance / state.radius, ...state.center.map((c, k) => c - state.home[k])]);

  // Editing controls: A, Unpin (button), Ctrl+Z then Ctrl+Y, Save (button).
  await get(() => select(5)); await page.keyboard.press("a");
  await page.waitForFunction(() => state.lm.pinned[5] === true, null, { timeout: 20000 });
  await get(() => select(6)); await page.keyboard.press("a");
  await page.waitForFunction(() => state.lm.pinned[6] === true, null, { timeout: 20000 });
  await page.click("#unpin");
  await page.waitForFunction(() => state.lm.pinned[6] === false, null, { timeout: 20000 });
  await page.keyboard.press("Control+z");
  await page.waitForFunction(() => state.lm.pinned[6] === true, null, { timeout: 20000 });
  await page.keyboard.press("Control+y");
  await page.waitForFunction(() => state.lm.pinned[6] === false, null, { timeout: 20000 });
  out.dirty_before_save = await get(() => state.lm.dirty);
  await page.click("#save");
  await page.waitForFunction(() => state.lm.dirty === false, null, { timeout: 20000 });
  out.status_after_save = await get(() => document.getElementById("status").textContent);
  out.pinned = await get(() => state.lm.pinned.map((p, i) => p ? i : -1).filter(i => i >= 0));

  // The buttons and boxes the keys above stand for: Right side, wireframe, names, Accept, Undo, Redo.
  await page.click("#right"); out.yaw_right_button = await get(() => state.yaw);
  await page.click("#show-wireframe"); out.wireframe_box = await get(() => [state.wireframe, state.edgeCount > 0, state.side.renderer.edgeCount > 0]);
  await page.click("#show-wireframe");
  await page.click("#show-labels"); out.labels_box = await get(() => [state.labels, document.querySelectorAll("#labels .label").length,
                                                                     state.lm.names.filter((_, i) => isVisible(i)).length]);
  await page.click("#show-labels");
  await page.selectOption("#morph-target", "0"); out.morph_target = await get(() => document.getElementById("morph-target").value);
  await get(() => select(7)); await page.click("#accept");
  await page.waitForFunction(() => state.lm.pinned[7] === true, null, { timeout: 20000 });
  await page.click("#undo"); await page.waitForFunction(() => state.lm.pinned[7] === false, null, { timeout: 20000 });
  await page.click("#redo"); await page.waitForFunction(() => state.lm.pinned[7] === true, null, { timeout: 20000 });
  // Quit with unsaved changes: Cancel keeps the server; then Quit without saving stops it, the file as saved.
  await page.click("#quit"); out.quit_dialog = await get(() => !document.getElementById("quit-dialog").hidden);
  await page.click("#quit-cancel"); out.after_cancel = await get(() => document.getElementById("quit-dialog").hidden);
  out.still_serving = await get(async () => (await api("/api/landmarks")).dirty);
  await page.click("#quit"); await page.click("#quit-discard");
  await page.waitForFunction(() => window.faceregStopped, null, { timeout: 20000 });
  out.stopped = await get(() => window.faceregStopped);
  console.log(JSON.stringify(out));
  await browser.close();
})().catch(err => { console.log(JSON.stringify({ error: String(err && err.stack || err) })); process.exit(1); });
