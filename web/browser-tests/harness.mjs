// The browser tests' harness: a real `excavator serve` on port 0 with a fresh
// database, and Debian's Chromium driven by playwright-core (no browser download).

import { spawn, execFileSync } from "node:child_process";
import { mkdtempSync, mkdirSync, readFileSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import { join, resolve } from "node:path";
import { createRequire } from "node:module";
import { createInterface } from "node:readline";
import assert from "node:assert/strict";
import { chromium } from "playwright-core";

export const ROOT = resolve(import.meta.dirname, "../..");
export const BIN = process.env.EXCAVATOR_BIN ?? join(ROOT, "target/debug/excavator");
export const CHROMIUM = process.env.CHROMIUM ?? "/usr/bin/chromium";
export const SHOTS = join(ROOT, "target/screenshots");
mkdirSync(SHOTS, { recursive: true });

/** A running service; `restart()` brings it back on the same port and database. */
export class Service {
  constructor(dir, extra) {
    this.dir = dir;
    this.db = join(dir, "excavator.db");
    this.extra = extra;
    this.proc = null;
  }

  static async start(extra = ["--sim-speed", "20"]) {
    const s = new Service(mkdtempSync(join(tmpdir(), "excavator-web-")), extra);
    await s.spawn("127.0.0.1:0");
    return s;
  }

  async spawn(listen) {
    // The disk alarms watch this machine's own disk: a test's page must not show one
    // because the disk the tests run on is nearly full (the e2e tests check the disk
    // alarms on a file system of their own).
    const config = join(this.dir, "serve.toml");
    writeFileSync(config, "[retention]\ndisk_warn_free_ratio = 0.0002\ndisk_floor_free_ratio = 0.0001\n");
    const own = this.extra.includes("--config") ? [] : ["--config", config];
    const args = ["serve", "--listen", listen, "--db", this.db, "--web", join(ROOT, "web/dist"), ...own, ...this.extra];
    const proc = spawn(BIN, args, { stdio: ["ignore", "pipe", "pipe"] });
    this.proc = proc;
    this.log = "";
    proc.stderr.on("data", (d) => {
      this.log = (this.log + d).slice(-20000);
    });
    const lines = createInterface({ input: proc.stdout });
    await new Promise((ok, fail) => {
      // A deadline, not a wait: the start fails if no URL is printed in 60 s.
      const timer = setTimeout(() => fail(new Error("serve did not print its URL in 60 s:\n" + this.log)), 60_000);
      proc.on("exit", (code) => fail(new Error(`serve exited (${code}):\n${this.log}`)));
      lines.on("line", (line) => {
        const l = line.match(/^listening on (http:\/\/\S+)/);
        if (l) {
          this.base = l[1];
          if (this.url) {
            clearTimeout(timer);
            ok();
          }
        }
        // stdout is a pipe, so the first start names the file holding the URL (the
        // token itself never reaches a pipe or the journal).
        assert(!/token=/.test(line), `the first start printed its token to a pipe: ${line}`);
        const u = line.match(/^first start: .* its dashboard URL is in (\S+) \(/);
        if (u) {
          this.url = readFileSync(u[1], "utf8").trim();
          this.operatorToken = new URL(this.url).searchParams.get("token");
          clearTimeout(timer);
          ok();
        }
        // A restart prints no token: the address is enough.
        if (l && this.operatorToken) {
          clearTimeout(timer);
          ok();
        }
      });
    });
  }

  token(role) {
    const out = execFileSync(BIN, ["token", "create", "--db", this.db, "--role", role, "--name", `${role}-${Date.now()}`], {
      encoding: "utf8",
      stdio: ["ignore", "pipe", "pipe"],
    });
    return out.trim().split("\n").pop().trim();
  }

  async api(method, path, body, token = this.operatorToken, signal = undefined) {
    const r = await fetch(this.base + "/api/v1" + path, {
      method,
      signal,
      headers: { Authorization: "Bearer " + token, ...(body ? { "Content-Type": "application/json" } : {}) },
      body: body ? JSON.stringify(body) : undefined,
    });
    return { status: r.status, body: await r.json().catch(() => null) };
  }

  /** What a failed wait prints: the page's banner, the service's status and its log's tail. */
  async explain(page) {
    const banner = await page
      .locator(".banner")
      .first()
      .textContent({ timeout: 1000 })
      .catch((e) => `(no banner: ${e.message})`);
    const status = await this.api("GET", "/status", undefined, this.operatorToken, AbortSignal.timeout(5000)).catch((e) => ({
      status: "unreachable",
      body: e.message,
    }));
    return [
      `banner: ${banner.replace(/\s+/g, " ").trim()}`,
      `GET /status: ${status.status} ${JSON.stringify(status.body)}`,
      `service log (last 6000 characters):`,
      // Without the terminal colours tracing writes.
      this.log.replace(/\x1b\[[0-9;]*m/g, "").slice(-6000),
    ].join("\n");
  }

  async stop() {
    if (!this.proc || this.proc.exitCode !== null) return;
    const p = this.proc;
    const done = new Promise((ok) => p.on("exit", ok));
    p.kill("SIGTERM");
    // A deadline, not a wait: the exit is awaited; a service still up 15 s after is killed.
    await Promise.race([done, new Promise((ok) => setTimeout(ok, 15_000))]);
    if (p.exitCode === null) p.kill("SIGKILL");
  }

  async restart() {
    const port = new URL(this.base).port;
    await this.stop();
    await this.spawn(`127.0.0.1:${port}`);
  }
}

/** Every Content-Security-Policy violation any page of this process reported (Chromium
 * writes each to the page's console): each test file ends by asserting there is none. */
export const cspViolations = [];

export async function browser() {
  const chrome = await chromium.launch({
    executablePath: CHROMIUM,
    headless: true,
    args: [
      "--headless",
      "--no-sandbox",
      "--disable-gpu",
      "--disable-quic",
      "--no-first-run",
      "--disable-background-networking",
      "--disable-component-update",
      "--disable-sync",
      // The profile: Playwright passes a fresh --user-data-dir of its own to every
      // launch (it refuses one in args); each context is isolated on top of that.
    ],
  });
  // Every context the tests open reports its CSP violations here.
  const newContext = chrome.newContext.bind(chrome);
  chrome.newContext = async (options) => {
    const context = await newContext(options);
    context.on("console", (m) => {
      if (/Content Security Policy/i.test(m.text())) cspViolations.push(`${m.location()?.url ?? "?"}: ${m.text()}`);
    });
    return context;
  };
  return chrome;
}

export async function shot(page, name, fullPage = false) {
  await page.screenshot({ path: join(SHOTS, name + ".png"), fullPage });
}

/** Waits until the page's banner says `label`; on a timeout the error says what the banner,
 * the service's status and its log said instead. */
export async function waitBanner(service, page, label, timeout = 60_000) {
  try {
    await page.waitForFunction((l) => document.querySelector(".banner-label")?.textContent === l, label, { timeout });
  } catch (e) {
    throw new Error(`the banner did not say "${label}" in ${timeout} ms: ${e.message}\n${await service.explain(page)}`, {
      cause: e,
    });
  }
}

const AXE = readFileSync(createRequire(import.meta.url).resolve("axe-core/axe.min.js"), "utf8");

/** No sideways scroll: the page is no wider than the screen. */
export async function noSidewaysScroll(p, what) {
  const w = await p.evaluate(() => ({ scroll: document.documentElement.scrollWidth, inner: window.innerWidth }));
  assert.ok(w.scroll <= w.inner, `${what}: the page is ${w.scroll} px wide on a ${w.inner} px screen`);
}

/** axe-core's scan of the page: no serious or critical violation (evaluated, not a
 * <script> tag: a content security policy cannot refuse it). */
export async function axeClean(p, what) {
  await p.evaluate(AXE);
  const found = await p.evaluate(async () => {
    const r = await window.axe.run(document, { resultTypes: ["violations"] });
    return r.violations
      .filter((v) => v.impact === "serious" || v.impact === "critical")
      .map((v) => `${v.impact} ${v.id}: ${v.help} — ${v.nodes.slice(0, 3).map((n) => n.target.join(" ")).join(" | ")}`);
  });
  assert.deepEqual(found, [], `${what}: axe found serious or critical violations`);
}

/** Runs `probe` until it returns without throwing, and returns what it returned: a wait on
 * a state the page or the service can only be asked about. After `timeout` ms it fails
 * naming `what` never happened, with the last refusal (an assertion's message saying what
 * was seen instead). The pause between tries (`every`) is a poll interval inside that
 * deadline, not a wait for anything. */
export async function until(what, probe, { timeout = 60_000, every = 50 } = {}) {
  const deadline = Date.now() + timeout;
  for (;;) {
    try {
      return await probe();
    } catch (e) {
      if (Date.now() >= deadline) throw new Error(`${what} did not happen in ${timeout} ms: ${e.message}`, { cause: e });
    }
    await new Promise((ok) => setTimeout(ok, every));
  }
}

/** Waits until the page has drawn what it has: two animation frames, so that a whole
 * rendering step (layout, the resize observers the charts and the side view follow their
 * boxes with, paint) ran after whatever came before (a resize, a message drawn). */
export async function drawn(p, what = "the page") {
  const ok = await p.evaluate(
    () =>
      new Promise((done) => {
        // A deadline, not a wait: a page that draws no frame in 10 s has stopped drawing.
        const t = setTimeout(() => done(false), 10_000);
        requestAnimationFrame(() =>
          requestAnimationFrame(() => {
            clearTimeout(t);
            done(true);
          }),
        );
      }),
  );
  assert.ok(ok, `${what}: no animation frame was drawn in 10 s`);
}

/** Waits until a view has loaded all it asked for (no "Loading…" left in it) and drawn it:
 * what a screenshot or an accessibility scan of the finished view needs. */
export async function settled(p, what, timeout = 30_000) {
  try {
    await p.waitForFunction(() => !/Loading[^\n]*…/.test(document.querySelector("main")?.innerText ?? ""), null, { timeout });
  } catch (e) {
    const left = await p.locator("main").innerText().catch(() => "");
    throw new Error(`${what}: still loading after ${timeout} ms (${JSON.stringify(left.match(/[^\n]*Loading[^\n]*/g))}): ${e.message}`, { cause: e });
  }
  await drawn(p, what);
}

/** The joint charts' figures (charts.ts `expose`): the pass's own time drawn so far, s
 * (NaN before any sample of a pass). */
export async function passDrawnS(p) {
  return p.evaluate(() => {
    const d = document.querySelector(".joints .joint .uplot")?.dataset;
    return d && Number(d.firstX) < 0.5 ? Number(d.lastX) : NaN;
  });
}
