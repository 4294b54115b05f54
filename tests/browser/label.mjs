// Drives the labelling page in headless Chromium (Debian's /usr/bin/chromium through playwright-core):
// answers one pair per letter of --plan (L = left, R = right, S = can't tell), alternating between the
// buttons and the keyboard, and waits after each answer until the server has acknowledged it. Prints the
// answers as JSON lines ({"id": ..., "choice": ...}) on stdout. Used by tests/human.rs.
//
//   node label.mjs --url http://127.0.0.1:PORT/ --plan LSRRL [--screenshot FILE] [--timeout-ms 120000]

import { chromium } from "playwright-core";
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";

function args(argv) {
  const out = { timeoutMs: 120000 };
  for (let i = 2; i < argv.length; i += 2) {
    const [k, v] = [argv[i], argv[i + 1]];
    if (k === "--url") out.url = v;
    else if (k === "--plan") out.plan = v;
    else if (k === "--screenshot") out.screenshot = v;
    else if (k === "--timeout-ms") out.timeoutMs = Number(v);
    else throw new Error(`unknown argument ${k}`);
  }
  if (!out.url || !out.plan || !/^[LRS]+$/.test(out.plan)) throw new Error("usage: --url URL --plan [LRS]+");
  return out;
}

const opts = args(process.argv);
const profile = mkdtempSync(join(tmpdir(), "qpa-chromium-"));
// a fresh profile directory each run (playwright passes it as --user-data-dir)
const browser = await chromium.launchPersistentContext(profile, {
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  headless: true,
  viewport: { width: 1000, height: 800 },
  args: [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
  ],
});
try {
  const page = browser.pages()[0] || (await browser.newPage());
  page.setDefaultTimeout(opts.timeoutMs);
  await page.goto(opts.url);
  const choices = { L: "left", R: "right", S: "cant_tell" };
  const buttons = { L: "#btn-left", R: "#btn-right", S: "#btn-cant" };
  const keys = { L: "ArrowLeft", R: "ArrowRight", S: "ArrowDown" };
  let previous = null;
  for (const [i, letter] of [...opts.plan].entries()) {
    // a pair other than the one just answered is shown and the buttons are live
    await page.waitForFunction((prev) => {
      const id = document.body.dataset.pair;
      return id && id !== prev;
    }, previous);
    const id = await page.evaluate(() => document.body.dataset.pair);
    if (i === 0 && opts.screenshot) {
      await page.waitForTimeout(900); // let both clips play a few steps
      await page.screenshot({ path: opts.screenshot });
    }
    const before = Number(await page.evaluate(() => document.body.dataset.answered));
    if (i === 0) {
      // the same answer from this origin without the page's token, and with a wrong one: refused, nothing kept
      const refused = await page.evaluate(async (pair) => {
        const post = (headers) => fetch("/api/label", {
          method: "POST",
          headers: { "Content-Type": "application/json", ...headers },
          body: JSON.stringify({ id: pair, choice: "left" }),
        }).then((r) => r.status);
        const state = await fetch("/api/state").then((r) => r.status);
        return [await post({}), await post({ "X-Qpa-Token": "0".repeat(32) }), state];
      }, id);
      const after = Number(await page.evaluate(() => document.body.dataset.answered));
      process.stdout.write(JSON.stringify({ refused, answered_before: before, answered_after: after }) + "\n");
    }
    if (i % 2 === 0) await page.click(buttons[letter]);
    else await page.keyboard.press(keys[letter]);
    await page.waitForFunction((n) => Number(document.body.dataset.answered) > n, before);
    process.stdout.write(JSON.stringify({ id, choice: choices[letter] }) + "\n");
    previous = id;
  }
} finally {
  await browser.close();
  rmSync(profile, { recursive: true, force: true });
}
