// The live view's page in a real browser: Debian's chromium, headless, driven by playwright-core
// (npm; its own browser download is not used). Loads the page from a running graph, waits, takes
// two screenshots `gap` apart and writes where the 3D view and the plot are, and what the page
// says it received; the pixels are judged by the Rust test. Fails (exit 1) when the page does not
// load: a server that is down must not pass.
//
// usage: node page_check.mjs URL WAIT_S GAP_S OUT_DIR
import { chromium } from "playwright-core";
import { writeFileSync } from "node:fs";

const [url, wait, gap, out] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  // as the machine's own probe starts it: no sandbox as root, no network beyond loopback
  args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"],
});
let code = 0;
try {
  const page = await browser.newPage({ viewport: { width: 1300, height: 640 } });
  const console_ = [];
  page.on("console", (m) => console_.push(`${m.type()}: ${m.text()}`));
  page.on("pageerror", (e) => console_.push(`pageerror: ${e}`));
  await page.goto(url, { timeout: 10000 });
  await page.waitForTimeout(Number(wait) * 1000);
  await page.screenshot({ path: `${out}/page-1.png` });
  const first = await page.evaluate(() => ({ ...window.inciseView, log: window.inciseView.log.length }));
  await page.waitForTimeout(Number(gap) * 1000);
  await page.screenshot({ path: `${out}/page-2.png` });
  const state = await page.evaluate(() => ({ ...window.inciseView, log: window.inciseView.log.length }));
  const box = async (sel) => page.locator(sel).boundingBox();
  const text = async (sel) => page.locator(sel).textContent();
  writeFileSync(`${out}/page.json`, JSON.stringify({
    url, first, state, scene: await box("#scene"), plot: await box("#plot"),
    status: await text("#status"), fem_rate: await text("#fem_rate"), haptic_rate: await text("#haptic_rate"), console: console_,
  }));
} catch (e) {
  console.error(`page check: ${e.message}`);
  code = 1;
} finally {
  await browser.close();
}
process.exit(code);
