// The dashboard as a person uses it, in headless Chromium against a real
// `excavator serve` on the simulated machine: controls found by role and name,
// a screenshot of each view in target/screenshots/ (look at them).

import assert from "node:assert/strict";
import { spawn } from "node:child_process";
import { createInterface } from "node:readline";
import { after, before, describe, test } from "node:test";
import { browser, cspViolations, drawn, passDrawnS, Service, shot, until, waitBanner } from "./harness.mjs";

const T = 120_000;
let service;
let chrome;
/** Requests the pages made to anything but the service (must stay empty: no CDN). */
const foreign = [];

before(async () => {
  service = await Service.start(["--sim-speed", "20"]);
  chrome = await browser();
});
after(async () => {
  await chrome?.close();
  await service?.stop();
});

async function page(size = { width: 1280, height: 800 }, options = {}, of = service) {
  const context = await chrome.newContext({ viewport: size, ...options });
  const p = await context.newPage();
  p.on("pageerror", (e) => console.error("page error:", e.message));
  p.on("request", (r) => {
    const u = new URL(r.url());
    if (!["blob:", "data:"].includes(u.protocol) && u.host !== new URL(of.base).host) foreign.push(r.url());
  });
  return p;
}

const banner = (p) => p.getByRole("status", { name: "Machine state" });
const button = (p, name) => p.getByRole("button", { name, exact: true });

const waitState = (p, label, timeout) => waitBanner(service, p, label, timeout);

describe("operator view", { concurrency: false }, () => {
  let p;
  // Its live page would go on drawing the 20× telemetry under the later tests.
  after(async () => {
    await p?.context().close();
  });

  test("signs in from the printed URL; the token leaves the address bar; first paint", { timeout: T }, async () => {
    p = await page();
    const t0 = Date.now();
    await p.goto(service.url);
    await waitState(p, "E-STOPPED");
    const paint = await p.evaluate(() => {
      const e = performance.getEntriesByName("first-contentful-paint")[0];
      return e ? e.startTime : null;
    });
    console.log(`# first contentful paint of the operator view: ${paint?.toFixed(0)} ms (goto→latched banner ${Date.now() - t0} ms)`);
    // Its speed is a figure (docs/benchmarks.md), not a pass mark: it only must paint.
    assert.ok(paint !== null, "the page never painted");
    assert.equal(new URL(p.url()).search, "", "the token left the address bar");
    await p.locator(".who").getByText("operator", { exact: true }).waitFor();
    await p.getByRole("status", { name: "Connection" }).getByText("Live").waitFor();
    assert.match(await banner(p).textContent(), /start-up/);
    assert.equal(await button(p, "Dig pass").isDisabled(), true);
    assert.match(await button(p, "Dig pass").getAttribute("title"), /reset/i);
    assert.equal(await button(p, "Emergency stop").isEnabled(), true);
    await shot(p, "operator-latched-1280x800");
  });

  test("reset, dig a pass, see its RMS bar", { timeout: T }, async () => {
    await button(p, "Reset e-stop").click();
    await waitState(p, "idle");
    assert.equal(await p.getByRole("combobox", { name: "Controller" }).inputValue(), "p-dob-ilc");
    // No layout jump when telemetry arrives: the frame and panels stay where they were.
    const boxes = () =>
      p.evaluate(() =>
        [".estop", ".banner", ".conn", ".side", ".commands", ".progress-panel", ".rms", ".joints", "button[data-c=abort]"].map((q) => {
          const r = document.querySelector(q).getBoundingClientRect();
          return `${q} ${r.x.toFixed(0)},${r.y.toFixed(0)} ${r.width.toFixed(0)}x${r.height.toFixed(0)}`;
        }),
      );
    const idleBoxes = await boxes();
    await button(p, "Dig pass").click();
    await waitState(p, "digging");
    // Compared once the pass's telemetry has arrived and been drawn (the moment a jump
    // would have happened is past): ticks counted since digging began, the joint charts
    // showing the pass, a frame drawn after them.
    const ticks = await p.evaluate(() => window.excavator.figures.telemetry);
    await until("the pass's telemetry drawn", async () => {
      const now = await p.evaluate(() => window.excavator.figures.telemetry);
      assert.ok(now >= ticks + 10, `${now - ticks} telemetry messages since digging began`);
      const s = await passDrawnS(p);
      assert.ok(s > 0.5, `the joint charts show ${s} s of the pass`);
    });
    await drawn(p);
    assert.deepEqual(await boxes(), idleBoxes, "the layout did not move when digging started");
    await shot(p, "operator-digging-1280x800");
    await p.getByLabel("d_xy RMS per pass").getByText(/Pass 1: \d+\.\d cm/).waitFor({ timeout: 60_000 });
    await waitState(p, "idle");
    await p.evaluate(() => window.scrollTo(0, 0));
    await shot(p, "operator-after-pass-1280x800-full", true);
  });

  test("Emergency stop mid-pass: E-STOPPED, commands disabled, then reset", { timeout: T }, async () => {
    await button(p, "Dig pass").click();
    await waitState(p, "digging");
    await button(p, "Emergency stop").click();
    await waitState(p, "E-STOPPED", 5000);
    for (const name of ["Dig pass", "Auto cut", "Auto trench", "Stop after pass", "Abort"])
      assert.equal(await button(p, name).isDisabled(), true, name);
    assert.equal(await button(p, "Reset e-stop").isEnabled(), true);
    await shot(p, "operator-estopped-1280x800");
    await button(p, "Reset e-stop").click();
    await waitState(p, "idle");
  });

  test("the Escape key e-stops, even typing in a field", { timeout: T }, async () => {
    await button(p, "Dig pass").click();
    await waitState(p, "digging");
    await p.getByLabel("RMS target (cm)").focus();
    await p.keyboard.press("Escape");
    await waitState(p, "E-STOPPED", 5000);
    assert.match(await banner(p).textContent(), /Escape key in the dashboard/);
    const status = await service.api("GET", "/status");
    assert.match(status.body.estop.reason, /Escape key/);
    await button(p, "Reset e-stop").click();
    await waitState(p, "idle");
  });

  test("Escape e-stops while a dialog is open, and closes it", { timeout: T }, async () => {
    await button(p, "Auto trench").click();
    const dialog = p.getByRole("dialog", { name: "Start the auto trench?" });
    await dialog.waitFor();
    await shot(p, "operator-confirm-trench-1280x800");
    // The e-stop button stays pressable (not covered, not inert) while it is open, and
    // the dialog has one of its own; Cancel is the keyboard default.
    await button(p, "Emergency stop").click({ trial: true, timeout: 2000 });
    await dialog.getByRole("button", { name: "Emergency stop (also Escape)" }).click({ trial: true, timeout: 2000 });
    assert.equal(await p.evaluate(() => document.activeElement?.textContent), "Cancel");
    assert.match(await dialog.textContent(), /Escape is the emergency stop here too/);
    // The plan is in the confirmation too.
    assert.match(await dialog.textContent(), /m trench: (\d+ cuts|one cut)/);
    await p.keyboard.press("Escape");
    await waitState(p, "E-STOPPED", 5000);
    await dialog.waitFor({ state: "hidden" });
    assert.match(await banner(p).textContent(), /Escape key/);
    const status = await service.api("GET", "/status");
    assert.equal(status.body.active, null, "the trench was never started");
    await button(p, "Reset e-stop").click();
    await waitState(p, "idle");
  });

  test("a refusal is shown in the form's words and unit, before anything is sent", { timeout: T }, async () => {
    // The service refuses a 999 m trench; the form, holding the service's limits, says so
    // before the confirmation, naming the field, its unit and the limit.
    await p.getByLabel("Length (m)").fill("999");
    await button(p, "Auto trench").click();
    await p.getByText(/Not sent: Length must be at most \d+(\.\d+)? m, got 999 m/).waitFor();
    assert.equal(await p.getByRole("dialog", { name: "Start the auto trench?" }).isVisible(), false, "no confirmation for a plan the service would refuse");
    await p.getByLabel("Length (m)").fill("1.8");
  });

  test("an auto trench runs with progress and shows up in history with its charts", { timeout: 300_000 }, async () => {
    // Six passes a cut, the target out of reach: each cut lasts seconds at 20x, long
    // enough for the screenshots below to see it.
    await p.getByLabel("RMS target (cm)").fill("0.1");
    await p.getByLabel("Pass limit").fill("6");
    await p.getByLabel("Tram (m)").fill("0.9");
    await button(p, "Auto trench").click();
    await p.getByRole("button", { name: "Start auto trench" }).click();
    await p.getByText(/^Cut 1 of 2/).waitFor({ timeout: 30_000 });
    // Shown with something to see: a later pass of the cut under way, so its first pass's
    // bar is drawn (not an earlier test's pass 1).
    await p.getByText(/^Cut \d of 2 · pass [2-6]\b/).waitFor({ timeout: 30_000 });
    await p.getByLabel("d_xy RMS per pass").getByText(/Pass 1: \d+\.\d cm/).waitFor({ timeout: 30_000 });
    await drawn(p);
    await shot(p, "operator-trench-1280x800");
    await p.setViewportSize({ width: 1024, height: 768 });
    await drawn(p, "the operator's view at 1024×768");
    await shot(p, "operator-trench-1024x768");
    await p.setViewportSize({ width: 1280, height: 800 });
    await p.getByText(/^Cut 2 of 2/).waitFor({ timeout: 240_000 });
    await waitState(p, "idle", 240_000);
    await p.getByRole("link", { name: "Trench history" }).click();
    const row = p.getByRole("row").filter({ hasText: "p-dob-ilc" }).first();
    await row.waitFor();
    assert.match(await row.textContent(), /1\.8 m/);
    await shot(p, "history-1280x800");
    await p.getByRole("button", { name: /Final RMS/ }).click();
    assert.equal(await p.getByRole("columnheader", { name: /Final RMS/ }).getAttribute("aria-sort"), "descending");
    await p.getByRole("button", { name: /Final RMS/ }).click();
    assert.equal(await p.getByRole("columnheader", { name: /Final RMS/ }).getAttribute("aria-sort"), "ascending");
    await row.getByRole("link").click();
    await p.getByText(/d_xy RMS per pass, by cut/).waitFor();
    await p.getByText(/Orientation RMS per pass, by cut/).waitFor();
    await p.getByText(/Bucket-tip traces of cut 1/).waitFor({ timeout: 30_000 });
    assert.ok((await p.locator(".metrics canvas").count()) > 0);
    assert.ok((await p.locator(".traces canvas").count()) > 0);
    await p.getByRole("button", { name: "Download passes (CSV)" }).waitFor();
    await shot(p, "trench-1280x800");
    const [dl] = await Promise.all([p.waitForEvent("download"), p.getByRole("button", { name: "Samples of cut 1 pass 1 (CSV)" }).click()]);
    assert.match(dl.suggestedFilename(), /^pass-\d+-samples\.csv$/);
    await p.evaluate(() => window.scrollTo(0, 0));
    await shot(p, "trench-1280x800-full", true);
  });

  test("the operator's page goes away mid auto cut: it pauses; a new page says PAUSED, Resume digs on, and Abort ends it", { timeout: T }, async () => {
    await p.getByRole("link", { name: "Operator" }).click();
    await waitState(p, "idle");
    await p.getByText(/^Operator present/).waitFor({ timeout: 10_000 });
    await p.getByLabel("RMS target (cm)").fill("0.1");
    await p.getByLabel("Pass limit").fill("12");
    await button(p, "Auto cut").click();
    await waitState(p, "digging", 10_000);
    await p.context().close();
    // Nobody is watching: the cut stops in neutral and waits (asked of the API, so that
    // the next page does not arrive before presence is lost).
    const origin = new URL(service.url).origin;
    await until(
      "the auto cut paused without an operator",
      async () => {
        const r = await fetch(`${origin}/api/v1/status`, { headers: { authorization: `Bearer ${service.operatorToken}` } });
        const s = await r.json();
        assert.equal(s.state, "paused", `the auto cut did not pause without an operator: ${JSON.stringify(s)}`);
      },
      { timeout: 30_000, every: 100 },
    );
    p = await page();
    await p.goto(service.url);
    await waitState(p, "PAUSED", 30_000);
    assert.match(await banner(p).textContent(), /no operator was present/);
    assert.equal(await button(p, "Auto trench").isDisabled(), true);
    // This page's heartbeat makes an operator present again, which alone resumes nothing;
    // Resume does, and the same cut digs on.
    await p.getByText(/^Operator present/).waitFor({ timeout: 20_000 });
    // Asked of the API: at 20× simulated speed the page's stream can be dropped as too
    // slow for a moment (it reconnects by itself), which blanks the banner meanwhile.
    const now = await fetch(`${origin}/api/v1/status`, { headers: { authorization: `Bearer ${service.operatorToken}` } });
    assert.equal((await now.json()).state, "paused", "presence alone must not resume");
    await waitState(p, "PAUSED", 10_000);
    await shot(p, "operator-paused-1280x800");
    await button(p, "Resume").click();
    await waitState(p, "digging", 10_000);
    await button(p, "Abort").click();
    await waitState(p, "idle", 60_000);
  });

  test("a server restart: the page says offline, reconnects by itself, says live", { timeout: T }, async () => {
    await p.getByRole("link", { name: "Operator" }).click();
    const conn = p.getByRole("status", { name: "Connection" });
    await conn.getByText("Live").waitFor();
    await service.stop();
    await conn.getByText(/^Offline/).waitFor({ timeout: 10_000 });
    await waitState(p, "state unknown", 1000);
    assert.equal(await button(p, "Dig pass").isDisabled(), true);
    assert.equal(await button(p, "Emergency stop").isEnabled(), true);
    await shot(p, "operator-offline-1280x800");
    await service.restart();
    await conn.getByText(/^Live/).waitFor({ timeout: 20_000 });
    await waitState(p, "E-STOPPED", 10_000);
    const reconnects = await p.evaluate(() => window.excavator.figures.reconnects);
    assert.ok(reconnects >= 1);
  });
});

describe("viewer", () => {
  test("finds every command disabled, saying why, and Emergency stop enabled", { timeout: T }, async () => {
    const token = service.token("viewer");
    // A tablet in the cab: touch, 1024×768.
    const p = await page({ width: 1024, height: 768 }, { hasTouch: true, isMobile: false });
    await p.goto(service.base + "/");
    await p.getByLabel("Access token").fill(token);
    await p.getByRole("button", { name: "Sign in" }).click();
    await p.locator(".who").getByText("viewer", { exact: true }).waitFor();
    await p.getByText(/Your role \(viewer\) may only watch/).first().waitFor();
    await p.getByRole("status", { name: "Connection" }).getByText("Live").waitFor();
    for (const name of ["Dig pass", "Auto cut", "Auto trench", "Stop after pass", "Abort", "Reset e-stop"]) {
      assert.equal(await button(p, name).isDisabled(), true, name);
      assert.match(await button(p, name).getAttribute("title"), /viewer/, name);
    }
    assert.equal(await button(p, "Emergency stop").isEnabled(), true);
    await shot(p, "operator-viewer-1024x768");
    await button(p, "Emergency stop").tap();
    await waitState(p, "E-STOPPED");
    await p.context().close();
  });

  test("a wrong token is refused with the reason", { timeout: T }, async () => {
    const p = await page();
    await p.goto(service.base + "/?token=exc_wrong");
    await p.getByText(/not valid/).waitFor();
    await p.getByLabel("Access token").waitFor();
    await shot(p, "signin-refused-1280x800");
    await p.context().close();
  });
});

/** Another process holding the service's database write lock (WAL: its reads go on,
 * every write waits 2 s and fails) until `release()`; at most 120 s whatever happens. */
async function holdWriteLock(db) {
  const script = [
    "import signal, sqlite3, sys",
    "signal.alarm(120)",
    "c = sqlite3.connect(sys.argv[1], isolation_level=None, timeout=10)",
    'c.execute("BEGIN EXCLUSIVE")',
    'print("locked", flush=True)',
    "sys.stdin.read()",
    'c.execute("ROLLBACK")',
  ].join("\n");
  const proc = spawn("python3", ["-c", script, db], { stdio: ["pipe", "pipe", "inherit"] });
  const exited = new Promise((ok) => proc.on("exit", ok));
  await new Promise((ok, fail) => {
    createInterface({ input: proc.stdout }).on("line", (l) => l === "locked" && ok());
    exited.then((code) => fail(new Error(`python3 exited (${code}) before it held the lock`)));
  });
  return {
    async release() {
      proc.stdin.end();
      // A deadline, not a wait: python3 is killed if it has not ended 10 s after.
      const t = setTimeout(() => proc.kill("SIGKILL"), 10_000);
      await exited;
      clearTimeout(t);
    },
  };
}

describe("alarm strip", () => {
  test("the database cannot be written: the operator sees the alarm at once, on every view, until writes resume", { timeout: T }, async () => {
    const p = await page();
    await p.goto(service.url);
    await waitState(p, "E-STOPPED");
    await p.getByRole("status", { name: "Connection" }).getByText("Live").waitFor();
    const strip = p.getByRole("alert", { name: "Alarms" });
    const rows = p.locator(".alarms .alarm");
    assert.equal(await rows.count(), 0, "no alarm is active yet");
    assert.equal(await strip.isVisible(), false, "no strip without an alarm");
    const estopBox = async () => {
      const b = await button(p, "Emergency stop").boundingBox();
      return `${b.x.toFixed(0)},${b.y.toFixed(0)} ${b.width.toFixed(0)}x${b.height.toFixed(0)}`;
    };
    const before = await estopBox();
    const lock = await holdWriteLock(service.db);
    try {
      // The reset's event is a write: it fails, is retried, and the alarm is raised.
      await button(p, "Reset e-stop").click();
      await waitState(p, "idle", 10_000);
      const failed = rows.filter({ hasText: "Nothing is being recorded" });
      try {
        await failed.waitFor({ timeout: 20_000 });
      } catch (e) {
        throw new Error(`no db_write_failed alarm in the strip: ${e.message}\n${await service.explain(p)}`, { cause: e });
      }
      const text = (await failed.textContent()).replace(/\s+/g, " ");
      assert.match(text, /^ ?Alarm /, "says it is an alarm in words, not colour alone");
      assert.match(text, /database is locked/);
      assert.match(text, /\(db_write_failed\)/);
      assert.match(text, /since \d\d:\d\d:\d\d/);
      assert.equal(await rows.count(), 1);
      assert.ok(await strip.isVisible());
      const status = await service.api("GET", "/status");
      assert.deepEqual(status.body.alarms.map((a) => a.code), ["db_write_failed"]);
      // The machine still digs (control never waits for the disk), under the alarm.
      await button(p, "Dig pass").click();
      await waitState(p, "digging", 10_000);
      await shot(p, "operator-alarm-digging-1280x800");
      // Nothing in the bar moved: Emergency stop stays where it was, in view and pressable.
      assert.equal(await estopBox(), before);
      await button(p, "Emergency stop").click({ trial: true, timeout: 2000 });
      // The side view gives up the strip's height: the bucket stays in view.
      const inView = async (h) => {
        const side = await p.locator(".side-canvas").boundingBox();
        assert.ok(side.y + side.height <= h, `the side view ends at ${side.y + side.height} px, under the ${h} px screen`);
      };
      await inView(800);
      const reset = await button(p, "Reset e-stop").boundingBox();
      assert.ok(reset.y + reset.height <= 800, `Reset e-stop ends at ${reset.y + reset.height} px, under the 800 px screen`);
      await shot(p, "operator-alarm-1280x800");
      await p.setViewportSize({ width: 1024, height: 768 });
      await drawn(p, "the operator's view at 1024×768");
      const small = await button(p, "Emergency stop").boundingBox();
      assert.ok(small.y >= 0 && small.y + small.height <= 768 && small.x + small.width <= 1024, "Emergency stop in view at 1024×768");
      await inView(768);
      await shot(p, "operator-alarm-1024x768");
      await p.setViewportSize({ width: 1280, height: 800 });
      // The frame's strip is on the site manager's views too.
      await p.getByRole("link", { name: "Trench history" }).click();
      await failed.waitFor();
      await shot(p, "history-alarm-1280x800");
      await p.getByRole("link", { name: "Operator" }).click();
    } finally {
      await lock.release();
    }
    // The next write that succeeds clears the alarm (the stream says so): the strip goes.
    try {
      await strip.waitFor({ state: "hidden", timeout: 30_000 });
    } catch (e) {
      throw new Error(`the alarm strip did not clear: ${e.message}\n${await service.explain(p)}`, { cause: e });
    }
    assert.equal(await rows.count(), 0);
    assert.deepEqual((await service.api("GET", "/status")).body.alarms, []);
    await waitState(p, "idle", 60_000);
    assert.equal(await estopBox(), before);
    // The alarm stays in the event log, raised (while nothing could be written) and
    // cleared, under "Alarms".
    await p.getByRole("link", { name: "Events" }).click();
    await p.getByRole("combobox", { name: "Event kind" }).selectOption({ label: "Alarms" });
    const logged = p.locator("main table tbody tr");
    try {
      await logged.filter({ hasText: "Alarm cleared: Nothing is being recorded" }).first().waitFor({ timeout: 10_000 });
      await logged.filter({ hasText: "Alarm: Nothing is being recorded" }).filter({ hasText: "database is locked" }).first().waitFor({ timeout: 10_000 });
    } catch (e) {
      throw new Error(`the alarm is not in the event log: ${e.message}\n${await service.explain(p)}`, { cause: e });
    }
    await shot(p, "events-alarms-1280x800");
    await p.context().close();
  });
});

describe("site manager", { concurrency: false }, () => {
  // A service of its own, with a history longer than a page: 53 trenches, the oldest
  // two dug to the end, the rest aborted as soon as started (so it takes seconds).
  let site;
  let p;
  const PAGE = 50;
  const idle = () =>
    until(
      "the site's machine idle",
      async () => {
        const s = await site.api("GET", "/status");
        assert.equal(s.body?.state, "idle", `not idle: ${JSON.stringify(s.body)}`);
      },
      { every: 20 },
    );
  const trench = async (abort) => {
    const r = await site.api("POST", "/commands/auto-trench", { length_m: 1.2, max_passes_per_cut: 1 });
    assert.equal(r.status, 202, JSON.stringify(r.body));
    if (abort) {
      // Refused only when the trench has already ended by itself: it is in the history either way.
      const a = await site.api("POST", "/commands/abort");
      if (a.status !== 202) console.log(`# abort of trench ${r.body.trench_id}: ${a.status} ${JSON.stringify(a.body)}`);
      assert.ok([202, 409].includes(a.status), JSON.stringify(a.body));
    }
    await idle();
    return r.body.trench_id;
  };
  const rows = () => p.locator("main table tbody tr");
  const text = async (l) => (await l.textContent()).replace(/\s+/g, " ");

  before(async () => {
    site = await Service.start(["--sim-speed", "20", "--no-presence"]);
    assert.equal((await site.api("POST", "/estop/reset")).status, 200);
    await idle();
    for (let i = 0; i < 2; i++) await trench(false);
    for (let i = 2; i < PAGE + 3; i++) await trench(true);
  });
  after(async () => {
    await p?.context().close();
    await site?.stop();
  });

  test("the trench history pages: Older trenches brings the older ones, then goes; a finished trench comes on top", { timeout: T }, async () => {
    p = await page({ width: 1280, height: 800 }, {}, site);
    await p.goto(`${site.base}/history?token=${site.token("manager")}`);
    await p.locator(".who").getByText("manager", { exact: true }).waitFor();
    await p.getByRole("status").getByText(`The newest ${PAGE} trenches are shown.`).waitFor();
    assert.equal(await rows().count(), PAGE);
    assert.equal(await p.locator('main a[href="/trenches/1"]').count(), 0, "the oldest trench is on the next page");
    const older = button(p, "Older trenches");
    await older.click();
    await p.getByRole("status").getByText(`All ${PAGE + 3} trenches are shown.`).waitFor();
    assert.equal(await rows().count(), PAGE + 3);
    assert.equal(await older.count(), 0, "no Older trenches once all are shown");
    await p.locator('main a[href="/trenches/1"]').waitFor();
    // Dug to its end, one pass a cut against the 5 cm target: it ended on its pass limit,
    // and says so (never a green "completed" for a trench that missed its target).
    assert.match(await rows().last().textContent(), /target missed \(1 cut on the pass limit\)/);
    // Live: a trench that finishes now comes on top, the older pages stay.
    const id = await trench(false);
    await p.locator(`main a[href="/trenches/${id}"]`).waitFor({ timeout: 10_000 });
    assert.equal(await rows().count(), PAGE + 4);
    assert.match(await rows().first().textContent(), /target missed \(1 cut on the pass limit\)/);
    await p.evaluate(() => window.scrollTo(0, document.body.scrollHeight));
    await shot(p, "history-paged-1280x800");
  });

  test("events: an e-stop mid-trench shows who pressed it, its source and latency; filters, pages, links to the trench", { timeout: T }, async () => {
    // A trench that lasts: the target out of reach, six passes a cut.
    const started = await site.api("POST", "/commands/auto-trench", { length_m: 1.8, rms_target_m: 0.001, max_passes_per_cut: 6 });
    assert.equal(started.status, 202, JSON.stringify(started.body));
    const id = started.body.trench_id;
    await waitBanner(site, p, "digging", 30_000);
    // Pressed mid-pass (a trench is between passes for an instant), so the e-stop has a
    // pass it cut short.
    await until(
      "a pass under way",
      async () => {
        const s = await site.api("GET", "/status");
        assert.ok(s.body.active?.pass_id != null, `no pass under way: ${JSON.stringify(s.body)}`);
      },
      { timeout: 30_000, every: 20 },
    );
    await button(p, "Emergency stop").click();
    await waitBanner(site, p, "E-STOPPED", 5000);
    await p.getByRole("link", { name: "Operator" }).click();
    await button(p, "Reset e-stop").click();
    await waitBanner(site, p, "idle", 30_000);

    const t0 = Date.now();
    const lap = (what) => console.log(`# events test: ${what} after ${((Date.now() - t0) / 1000).toFixed(1)} s`);
    await p.getByRole("link", { name: "Events" }).click();
    assert.equal(await p.getByRole("link", { name: "Events" }).getAttribute("aria-current"), "page");
    const kind = p.getByRole("combobox", { name: "Event kind" });
    assert.equal(await kind.inputValue(), "all");
    // Everything, newest first, a page at a time.
    await p.getByRole("status").getByText(`The newest ${PAGE} events are shown.`).waitFor();
    assert.equal(await rows().count(), PAGE);
    assert.match(await text(rows().first()), /Reset operator reset/);
    await button(p, "Older events").click();
    await p.getByRole("status").getByText(`The newest ${2 * PAGE} events are shown.`).waitFor();
    assert.equal(await rows().count(), 2 * PAGE);
    await shot(p, "events-all-1280x800");
    lap("two pages of all events");

    await kind.selectOption({ label: "E-stops" });
    assert.match(p.url(), /\/events\?show=estops$/);
    const estop = rows().filter({ hasText: "from the API" });
    await estop.first().waitFor();
    assert.deepEqual([...new Set(await rows().evaluateAll((rs) => rs.map((r) => r.dataset.kind)))].sort(), ["estop", "estop_requested"]);
    const latch = await text(estop.first());
    console.log(`# the e-stop's row: ${latch.trim()}`);
    assert.match(latch, /E-stop /);
    assert.match(latch, /requested by manager-\d+ \(manager\)/, "who pressed it");
    assert.match(latch, /\d+(\.\d)? ms \(\d+ ticks?\)/, "the measured latency");
    const asked = rows().filter({ hasText: "Emergency stop button in the dashboard" }).first();
    assert.match(await text(asked), /E-stop requested/);
    assert.equal(await button(p, "Older events").count(), 0, "one e-stop: no older page");
    await p.getByRole("status").getByText("All 2 events are shown.").waitFor();
    await shot(p, "events-estops-1280x800");
    await p.setViewportSize({ width: 1024, height: 768 });
    await drawn(p, "the events at 1024×768");
    await shot(p, "events-estops-1024x768");
    lap("the e-stops");
    await p.setViewportSize({ width: 1280, height: 800 });

    // The filter is in the address: back on it after a reload.
    await p.reload();
    assert.equal(await p.getByRole("combobox", { name: "Event kind" }).inputValue(), "estops");
    await estop.first().waitFor();
    // Faults and errors: only those kinds (the pass the e-stop cut short is one).
    await kind.selectOption({ label: "Faults and errors" });
    await p.getByText(/events? (is|are) shown\.|No event of this kind/).first().waitFor();
    const faults = await rows().evaluateAll((rs) => rs.map((r) => r.dataset.kind));
    console.log(`# faults and errors after the e-stop: ${JSON.stringify(faults)}`);
    assert.ok(faults.every((k) => ["fault", "pass_error", "tram_failed", "reset_refused"].includes(k)), JSON.stringify(faults));
    await kind.selectOption({ label: "E-stops" });
    await estop.first().getByRole("link", { name: `Trench ${id}`, exact: true }).click();
    await p.waitForURL(new RegExp(`/trenches/${id}$`));
    const summary = p.getByRole("region", { name: "Trench summary" });
    // The outcome in words, its code in the tooltip.
    await summary.getByText(/aborted \(emergency stop\)/).first().waitFor();
    assert.match(await summary.locator("h2 .outcome").getAttribute("title"), /code: aborted, estop/);
    // Back to the e-stops, and on to the pass it cut short: its row is marked on the trench's page.
    await p.goBack();
    await estop.first().waitFor();
    assert.equal(await p.getByRole("combobox", { name: "Event kind" }).inputValue(), "estops");
    // The pass it cut short (on both of its rows; the first will do).
    const passLink = rows().getByRole("link", { name: /^Pass \d+ of trench/ }).first();
    const passId = (await passLink.getAttribute("href")).match(/#pass-(\d+)$/)[1];
    await passLink.click();
    await p.locator(`tr#pass-${passId}.target`).waitFor();
    const box = await p.locator(`tr#pass-${passId}`).boundingBox();
    assert.ok(box && box.y >= 0 && box.y + box.height <= 800, `the pass's row is in view (${JSON.stringify(box)})`);
    await shot(p, "trench-from-event-1280x800");
    lap("the trench and the pass it e-stopped");
  });

  test("a viewer reads the events too", { timeout: T }, async () => {
    const v = await page({ width: 1024, height: 768 }, {}, site);
    await v.goto(`${site.base}/events?show=estops&token=${site.token("viewer")}`);
    await v.locator(".who").getByText("viewer", { exact: true }).waitFor();
    await v.locator("main table tbody tr").filter({ hasText: "from the API" }).first().waitFor();
    assert.equal(await v.getByRole("combobox", { name: "Event kind" }).inputValue(), "estops");
    await v.context().close();
  });
});

test("no page asked any host but the service", () => {
  assert.deepEqual(foreign, []);
});

test("no page reported a Content-Security-Policy violation", () => {
  assert.deepEqual(cspViolations, [], "the service's CSP refused something the dashboard does");
});
