// End-to-end test of the dashboard at GET /: the real rovlab-server on a free port with a fresh
// database, driven in Debian's headless Chromium by playwright-core (no browser download).
//
// Environment: ROVLAB_SERVER_BIN (default debug/rovlab-server in cargo's target directory),
// CHROMIUM (default /usr/bin/chromium), ROVLAB_SCREENSHOT (default dashboard.png there).

import { test, before, after } from "node:test";
import assert from "node:assert/strict";
import { execFileSync, spawn } from "node:child_process";
import { mkdtempSync, rmSync, mkdirSync, openSync, readFileSync } from "node:fs";
import { createServer } from "node:net";
import { tmpdir } from "node:os";
import { dirname, join, resolve } from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

const root = resolve(dirname(fileURLToPath(import.meta.url)), "../..");
// Cargo's target directory as `cargo metadata` resolves it (CARGO_TARGET_DIR, config, ./target).
const targetDir = () =>
  JSON.parse(execFileSync("cargo", ["metadata", "--format-version", "1", "--no-deps"], { cwd: root }))
    .target_directory;
const serverBin = process.env.ROVLAB_SERVER_BIN || join(targetDir(), "debug/rovlab-server");
const chromiumPath = process.env.CHROMIUM || "/usr/bin/chromium";
const screenshotPath = process.env.ROVLAB_SCREENSHOT || join(targetDir(), "dashboard.png");

/** The paper suite's runs take about a second each here; allow for a busy 2-core machine. */
const SUITE_TIMEOUT_MS = 180_000;

let work;
let server;
let serverLog;
let base;
let context;
let page;
const pageErrors = [];

function freePort() {
  return new Promise((resolvePort, reject) => {
    const probe = createServer();
    probe.unref();
    probe.on("error", reject);
    probe.listen(0, "127.0.0.1", () => {
      const { port } = probe.address();
      probe.close(() => resolvePort(port));
    });
  });
}

async function waitUntilReady(url, deadlineMs) {
  const deadline = Date.now() + deadlineMs;
  let lastError;
  while (Date.now() < deadline) {
    if (server.exitCode !== null) break;
    try {
      const response = await fetch(url);
      if (response.ok) return;
      lastError = new Error(`status ${response.status}`);
    } catch (error) {
      lastError = error;
    }
    await new Promise((r) => setTimeout(r, 100));
  }
  throw new Error(`the server did not become ready at ${url}: ${lastError}\n${readFileSync(serverLog, "utf8")}`);
}

before(async () => {
  work = mkdtempSync(join(tmpdir(), "rovlab-browser-"));
  const port = await freePort();
  base = `http://127.0.0.1:${port}`;
  serverLog = join(work, "server.log");
  const log = openSync(serverLog, "w");
  server = spawn(serverBin, ["--listen", `127.0.0.1:${port}`, "--database", join(work, "rovlab.db")], {
    stdio: ["ignore", log, log],
  });
  await waitUntilReady(`${base}/readyz`, 30_000);

  context = await chromium.launchPersistentContext(join(work, "profile"), {
    executablePath: chromiumPath,
    headless: true,
    args: [
      "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
      "--disable-background-networking", "--disable-component-update", "--disable-sync",
    ],
    viewport: { width: 1440, height: 1000 },
  });
  page = context.pages()[0] || (await context.newPage());
  page.on("pageerror", (error) => pageErrors.push(error));
});

after(async () => {
  await context?.close();
  if (server && server.exitCode === null) {
    const exited = new Promise((r) => server.once("exit", r));
    server.kill("SIGTERM");
    let timer;
    await Promise.race([exited, new Promise((r) => { timer = setTimeout(r, 15_000); })]);
    clearTimeout(timer);
    if (server.exitCode === null) server.kill("SIGKILL");
  }
  if (work) rmSync(work, { recursive: true, force: true });
});

test("the dashboard loads, submits the paper suite, fills Table 1 and draws the figures", { timeout: SUITE_TIMEOUT_MS + 60_000 }, async (t) => {
  try {
    await dashboardScenario(t);
  } catch (error) {
    // Leave evidence for CI: what the page showed and what the server said.
    const failurePath = screenshotPath.replace(/\.png$/, "-failure.png");
    await page.screenshot({ path: failurePath, fullPage: true }).catch(() => {});
    const log = readFileSync(serverLog, "utf8").split("\n").slice(-40).join("\n");
    error.message += `\n(screenshot: ${failurePath})\nlast lines of the server log:\n${log}`;
    throw error;
  }
});

async function dashboardScenario(t) {
  await page.goto(base, { waitUntil: "load" });
  assert.equal(await page.title(), "rovlab · ROV trajectory-control experiments");
  await page.locator('#conn[data-state="up"]').waitFor({ timeout: 10_000 });

  await t.test("a scenario that breaks a rule is refused with the field named", async () => {
    await page.getByLabel(/Scenario JSON/).fill('{"preset": "paper", "controller": "no_such_controller"}');
    await page.getByRole("button", { name: "Submit run" }).click();
    const message = page.locator('#scenario-message[data-kind="error"]');
    await message.waitFor({ timeout: 10_000 });
    assert.match(await message.textContent(), /controller/);
  });

  await t.test("a scenario from the box is queued and selected", async () => {
    await page.getByLabel(/Scenario JSON/).fill('{"preset": "paper", "controller": "pid", "name": "browser PID"}');
    await page.getByRole("button", { name: "Submit run" }).click();
    const message = page.locator('#scenario-message[data-kind="ok"]');
    await message.waitFor({ timeout: 10_000 });
    assert.match(await message.textContent(), /Queued run run_/);
    await page.locator("#runs .item", { hasText: "browser PID" }).waitFor({ timeout: 10_000 });
  });

  await t.test("the paper suite fills all five columns of the table", async () => {
    await page.getByRole("button", { name: "Run the paper suite" }).click();
    await page.locator('#paper-message[data-kind="ok"]').waitFor({ timeout: 10_000 });
    const table = page.locator('#comparison-table[data-filled="true"][data-columns="5"]');
    await table.waitFor({ timeout: SUITE_TIMEOUT_MS });
    const headers = await table.locator("thead th").allTextContents();
    for (const controller of ["PID", "MF-HOSMC", "MF-HOSMC-AW", "MPC", "AMPC"]) {
      assert.ok(headers.some((text) => text.startsWith(controller)), `a column for ${controller} in ${headers}`);
    }
    const rmse = await table.locator('tr[data-metric="rmse_x"] td').allTextContents();
    assert.equal(rmse.length, 5);
    for (const cell of rmse) assert.match(cell, /^-?\d/, `a number in every RMSE x cell: ${rmse}`);
  });

  await t.test("the units switch redraws the table in the paper's units", async () => {
    await page.getByText("Paper (Table 1)").click();
    await page.locator("#comparison-table caption", { hasText: "the paper's units" }).waitFor({ timeout: 10_000 });
    const label = await page.locator('#comparison-table tr[data-metric="rms_thrust_1"] th').textContent();
    assert.match(label, /kN/);
  });

  await t.test("a figure is drawn for the experiment", async () => {
    await page.locator("#figure-image").waitFor({ timeout: 30_000 });
    const image = await page.locator("#figure-image").evaluate((img) => ({
      src: img.getAttribute("src"), complete: img.complete, width: img.naturalWidth, height: img.naturalHeight,
    }));
    assert.match(image.src, /\/v1\/experiments\/exp_[^/]+\/figures\/displacement\.svg/);
    assert.ok(image.complete && image.width > 0 && image.height > 0, `a rendered image: ${JSON.stringify(image)}`);

    await page.getByRole("tab", { name: /Thrust/ }).click();
    await page.locator('#figure-image[src*="/figures/thrust.svg"]').waitFor({ timeout: 30_000 });
    const thrustWidth = await page.locator("#figure-image").evaluate((img) => img.naturalWidth);
    assert.ok(thrustWidth > 0);
    await page.getByRole("tab", { name: /Displacement/ }).click();
    await page.locator('#figure-image[src*="/figures/displacement.svg"]').waitFor({ timeout: 30_000 });
  });

  mkdirSync(dirname(screenshotPath), { recursive: true });
  await page.screenshot({ path: screenshotPath, fullPage: true });
  assert.deepEqual(pageErrors.map(String), [], "no script errors on the page");
}
