// The headless Chromium every viewer script drives: software WebGL (no GPU here), a 1000x700 page.
// (NODE_PATH must reach playwright-core)
const { chromium } = require("playwright-core");

async function openPage() {
  const browser = await chromium.launch({
    executablePath: process.env.FACEREG_CHROMIUM || "/usr/bin/chromium",
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"],
  });
  const page = await browser.newPage({ viewport: { width: 1000, height: 700 } });
  return { browser, page };
}

module.exports = { openPage };
