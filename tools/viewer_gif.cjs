// Helper of tools/viewer_gif.py: a short scripted review in headless Chromium, one screenshot per
// GIF frame; prints {frames: [[file, ms], ...]}.
// usage: node viewer_gif.cjs URL FRAME_DIR TRUTH.json   (NODE_PATH must reach playwright-core)
const fs = require("fs");
const { openPage } = require("../tests/viewer/browser/launch.cjs");
(async () => {
  const [url, dir, truthFile] = process.argv.slice(2);
  const truth = JSON.parse(fs.readFileSync(truthFile, "utf8"));
  const { browser, page } = await openPage();
  const get = (fn, arg) => page.evaluate(fn, arg);
  const frames = [];
  const shot = async (ms) => { await page.waitForTimeout(120); const name = `f${String(frames.length).padStart(3, "0")}.png`;
    await page.screenshot({ path: `${dir}/${name}` }); frames.push([name, ms]); };
  // Headless screenshots have no mouse pointer: draw one where the script moves it.
  let at = [500, 350];
  const cursor = (x, y) => get(([x, y]) => { let c = document.getElementById("gif-cursor");
    if (!c) { c = document.createElement("div"); c.id = "gif-cursor";
      c.style.cssText = "position:fixed;width:0;height:0;border-left:7px solid transparent;border-right:7px solid transparent;" +
        "border-bottom:18px solid #fff;filter:drop-shadow(0 0 1px #000);transform:rotate(-30deg);transform-origin:0 0;" +
        "pointer-events:none;z-index:99"; document.body.appendChild(c); }
    c.style.left = `${x - 2}px`; c.style.top = `${y}px`; }, [x, y]);
  const move = async (x, y, { steps = 6, every = 0, ms = 90, down = false } = {}) => {
    const [x0, y0] = at;
    for (let k = 1; k <= steps; k++) {
      const px = x0 + (x - x0) * k / steps, py = y0 + (y - y0) * k / steps;
      await page.mouse.move(px, py); await cursor(px, py);
      if (every && k % every === 0) await shot(ms);
    }
    at = [x, y];
  };
  const caption = (text) => get(t => { let c = document.getElementById("gif-caption");
    if (!c) { c = document.createElement("div"); c.id = "gif-caption";
      c.style.cssText = "position:fixed;left:50%;transform:translateX(-50%);bottom:44px;background:#000c;color:#fff;" +
        "font:600 16px system-ui;padding:6px 12px;border-radius:6px;z-index:98;pointer-events:none"; document.body.appendChild(c); }
    c.textContent = t; c.hidden = !t; }, text);

  await page.goto(url);
  await page.waitForFunction(() => document.body.dataset.side === "1" || window.faceregError, null, { timeout: 120000 });
  const error = await get(() => window.faceregError || null);
  if (error) throw new Error(error);
  const main = await page.locator("#canvas").boundingBox(), side = await page.locator("#side-canvas").boundingBox();
  const mid = [main.x + main.width / 2, main.y + main.height / 2];
  await cursor(...at);
  await caption("facereg correct: the model (left) beside the scan, landmarks by confidence");
  await shot(1800);

  // N: the least confident landmark, centred and ringed; its model point ringed too.
  await caption("N: the least confident landmark, ringed here and on the model");
  await page.keyboard.press("n"); await shot(1600);

  // A linked rotation: drag the scan view, both turn.
  await caption("linked cameras: both views turn together");
  await move(mid[0], mid[1] + 120, { steps: 3 });
  await page.mouse.down();
  await move(mid[0] + 90, mid[1] + 120, { steps: 6, every: 1, ms: 110 });
  await move(mid[0] - 60, mid[1] + 120, { steps: 10, every: 1, ms: 110 });
  await page.mouse.up();
  await get(() => { state.yaw = 0; state.pitch = 0; draw(); }); await shot(600);

  // Click where the point belongs: it moves there and is pinned (blue).
  const i = await get(() => state.selected);
  const target = await get(p => screenOf(p), truth[i]);
  await caption("click the surface: the landmark moves there and is pinned");
  await move(target[0], target[1], { steps: 8, every: 2, ms: 100 });
  await page.mouse.click(target[0], target[1]);
  await page.waitForFunction(k => state.lm.pinned[k], i, { timeout: 20000 }); await shot(1500);

  // N again, then A: accept it where it is.
  await page.keyboard.press("n"); await caption("N, then A: accept a landmark where it is"); await shot(1000);
  await page.keyboard.press("a");
  await page.waitForFunction(() => state.lm.pinned[state.selected], null, { timeout: 20000 }); await shot(1200);

  // Names in 3-D.
  await page.keyboard.press("Escape");
  await caption("G: the names in 3-D, in both views"); await page.keyboard.press("g"); await shot(1600);
  await page.keyboard.press("g");

  // The morph preview: a registered mesh with a smile target, its weight slider.
  await caption("--preview REG.glb: the registered mesh's morph targets, a weight slider");
  await page.selectOption("#side-kind", "preview");
  await get(() => { state.center = state.lm.positions[51].slice(); state.distance = state.radius * 3; draw(); });
  await shot(900);
  const slider = await page.locator("#morph-weight").boundingBox();
  const y = slider.y + slider.height / 2;
  await move(slider.x + 4, y, { steps: 6 });
  await page.mouse.down();
  await move(slider.x + slider.width - 2, y, { steps: 8, every: 1, ms: 110 });
  await page.mouse.up(); await shot(900);
  await move(slider.x + 4, y, { steps: 8, every: 2, ms: 110 });
  await move(slider.x + slider.width - 2, y, { steps: 8, every: 2, ms: 110 });
  await page.mouse.down(); await page.mouse.up();
  await caption(""); await shot(1500);
  console.log(JSON.stringify({ frames }));
  await browser.close();
})().catch(err => { console.log(JSON.stringify({ error: String(err && err.stack || err) })); process.exit(1); });
