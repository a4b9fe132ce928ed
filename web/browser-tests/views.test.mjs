// Every view at the three sizes an operator and a site manager use (a laptop 1280×800,
// a tablet 1024×768, a phone 412×915), against a real `excavator serve` with a history
// made for it: no sideways scroll, an axe-core scan with no serious or critical
// violation, a screenshot of each in target/screenshots/ (look at them); the form held
// to the service's limits with the refusal in view and in the form's unit; the plan
// before the start; honest outcomes (target missed, an aborted pass marked); the RMS
// bars kept over a reload; and the manager's tools: filters, the history's CSV, trench
// comparison, continuing an interrupted trench, tokens and the audit log.

import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { after, before, describe, test } from "node:test";
import { axeClean, browser, cspViolations, noSidewaysScroll, passDrawnS, Service, settled, shot, until, waitBanner } from "./harness.mjs";

const T = 180_000;
const SIZES = [
  { width: 1280, height: 800 },
  { width: 1024, height: 768 },
  { width: 412, height: 915 },
];
const tag = (s) => `${s.width}x${s.height}`;

let service;
let chrome;
let manager;
/** Trenches made for the views: one that missed its target, one interrupted by an e-stop. */
let missed;
let interrupted;

const idle = (states = ["idle"]) =>
  until(
    `the service ${states.join("/")}`,
    async () => {
      const s = await service.api("GET", "/status");
      assert.ok(states.includes(s.body?.state), `not ${states.join("/")}: ${JSON.stringify(s.body)}`);
      return s.body;
    },
    { timeout: 120_000 },
  );
const passUnderWay = () =>
  until(
    "a pass under way",
    async () => {
      const s = await service.api("GET", "/status");
      assert.ok(s.body?.state === "digging" && s.body.active?.pass_id != null, `no pass under way: ${JSON.stringify(s.body)}`);
      return s.body;
    },
    { every: 20 },
  );

before(async () => {
  service = await Service.start(["--sim-speed", "5", "--no-presence"]);
  chrome = await browser();
  manager = service.token("manager");
  assert.equal((await service.api("POST", "/estop/reset")).status, 200);
  await idle();
  // One cut, one pass, a target out of reach: it ends on its pass limit.
  const a = await service.api("POST", "/commands/auto-trench", { length_m: 1.2, max_passes_per_cut: 1, rms_target_m: 0.001 });
  assert.equal(a.status, 202, JSON.stringify(a.body));
  missed = a.body.trench_id;
  await idle();
  // Two cuts; e-stopped in the second cut's pass.
  const b = await service.api("POST", "/commands/auto-trench", { length_m: 2.1, tram_m: 0.9, max_passes_per_cut: 1, rms_target_m: 0.001 });
  assert.equal(b.status, 202, JSON.stringify(b.body));
  interrupted = b.body.trench_id;
  await until(
    "the second cut's pass",
    async () => {
      const s = await passUnderWay();
      assert.equal(s.active.cut_index, 2, `the second cut never started: ${JSON.stringify(s)}`);
    },
    { timeout: 120_000 },
  );
  assert.ok([200, 202].includes((await service.api("POST", "/estop", { reason: "views test: interrupt the trench" })).status));
  await idle(["estopped"]);
});
after(async () => {
  await chrome?.close();
  await service?.stop();
});

async function page(size, token = manager, path = "/") {
  const context = await chrome.newContext({ viewport: size, acceptDownloads: true });
  const p = await context.newPage();
  p.on("pageerror", (e) => console.error("page error:", e.message));
  await p.goto(`${service.base}${path}${path.includes("?") ? "&" : "?"}token=${token}`);
  await p.getByRole("status", { name: "Connection" }).getByText("Live").waitFor({ timeout: 20_000 });
  return p;
}

const button = (p, name) => p.getByRole("button", { name, exact: true });

/** Out of an e-stop (if latched) through the page's Reset e-stop, and idle. */
async function ensureIdle(p) {
  const s = await service.api("GET", "/status");
  if (s.body.state === "estopped" || s.body.state === "fault") {
    await button(p, "Reset e-stop").click();
  }
  await waitBanner(service, p, "idle", 60_000);
}

/** A box fully on screen and below the sticky bar (or in it). */
async function inView(p, locator, what, inBar = false) {
  const box = await locator.boundingBox();
  const vp = p.viewportSize();
  const bar = await p.locator(".bar").boundingBox();
  assert.ok(box, `${what}: not rendered`);
  assert.ok(
    box.x >= 0 && box.x + box.width <= vp.width && box.y >= (inBar ? 0 : bar.y + bar.height - 1) && box.y + box.height <= vp.height,
    `${what}: ${JSON.stringify(box)} is not inside the ${vp.width}×${vp.height} screen below the bar (${bar.y + bar.height})`,
  );
}

/** A text shown whole: on screen, nothing clipped or cut to an ellipsis. */
async function whole(p, locator, what) {
  const vp = p.viewportSize();
  const r = await locator.evaluate((e) => {
    const b = e.getBoundingClientRect();
    return { x: b.x, y: b.y, w: b.width, h: b.height, sw: e.scrollWidth, cw: e.clientWidth, sh: e.scrollHeight, ch: e.clientHeight, text: e.textContent };
  });
  assert.ok(r.w > 0 && r.x >= 0 && r.x + r.w <= vp.width && r.y >= 0 && r.y + r.h <= vp.height, `${what}: ${JSON.stringify(r)} is not inside the ${vp.width}×${vp.height} screen`);
  assert.ok(r.sw <= r.cw + 1 && r.sh <= r.ch + 1, `${what}: "${r.text}" is cut (${r.sw}×${r.sh} of text in a ${r.cw}×${r.ch} box)`);
}

const VIEWS = () => [
  ["operator", "/", async (p) => p.getByRole("button", { name: "Dig pass" }).waitFor()],
  ["history", "/history", async (p) => p.locator(`main a[href="/trenches/${missed}"]`).waitFor()],
  ["events", "/events", async (p) => p.getByText(/events? (is|are) shown/).waitFor()],
  ["trench-missed", `/trenches/${missed}`, async (p) => p.getByText(/Bucket-tip traces of cut 1/).waitFor({ timeout: 30_000 })],
  ["trench-interrupted", `/trenches/${interrupted}`, async (p) => p.getByRole("region", { name: "Interrupted trench" }).waitFor()],
  ["tokens", "/tokens", async (p) => p.getByRole("button", { name: "Create token" }).waitFor()],
  ["audit", "/audit", async (p) => p.getByText(/requests? (is|are) shown/).waitFor()],
];

describe("every view at three sizes", { concurrency: false }, () => {
  for (const size of SIZES) {
    test(`${tag(size)}: no sideways scroll, axe clean, screenshots`, { timeout: T }, async () => {
      const p = await page(size);
      for (const [name, path, ready] of VIEWS()) {
        if (path === "/") await p.getByRole("link", { name: "Operator" }).click();
        else await p.evaluate((to) => window.excavator.navigate(to), path);
        await ready(p);
        await settled(p, `${name} at ${tag(size)}`);
        await p.evaluate(() => window.scrollTo(0, 0));
        await shot(p, `view-${name}-${tag(size)}`);
        await noSidewaysScroll(p, `${name} at ${tag(size)}`);
        await axeClean(p, `${name} at ${tag(size)}`);
      }
      // The banner is readable on the phone too: the state's word whole, not one letter.
      const label = p.locator(".banner-label");
      // The whole word shows (nothing clipped) in a banner wider than a few letters.
      const fits = await label.evaluate((e) => e.scrollWidth <= e.clientWidth + 1 && e.closest(".banner").getBoundingClientRect().width >= 200);
      assert.ok(fits, `the banner's label "${await label.textContent()}" is cut at ${tag(size)}`);
      await p.context().close();
    });

    test(`${tag(size)}: Reset e-stop in view; the form refuses what the service would, in view, in its unit; the plan before the start`, { timeout: T }, async () => {
      const p = await page(size);
      await p.getByRole("button", { name: "Dig pass" }).waitFor();
      // Latched by this page's own Emergency stop, so the banner's reason is the one an
      // operator's press writes (it names the operator).
      await ensureIdle(p);
      await button(p, "Emergency stop").click();
      await waitBanner(service, p, "E-STOPPED");
      await p.locator(".banner-reason").getByText(/Emergency stop button in the dashboard \(manager-\d+\)/).waitFor();
      await inView(p, button(p, "Reset e-stop"), `Reset e-stop at ${tag(size)}`);
      await inView(p, button(p, "Emergency stop"), `Emergency stop at ${tag(size)}`, true);
      await whole(p, p.locator(".banner-reason"), `the e-stop's reason at ${tag(size)}`);
      await whole(p, p.locator(".who"), `the operator's name at ${tag(size)}`);
      assert.match(await p.locator(".who").textContent(), /^manager manager-\d+$/i);
      await shot(p, `operator-latched-${tag(size)}`);
      await ensureIdle(p);
      // The primary commands are on screen without scrolling.
      await p.evaluate(() => window.scrollTo(0, 0));
      for (const name of ["Dig pass", "Auto cut", "Auto trench"]) await inView(p, button(p, name), `${name} at ${tag(size)}`);
      await shot(p, `operator-idle-${tag(size)}`);
      const message = p.locator(".commands .message");
      const cases = [
        ["RMS target (cm)", "150", /RMS target must be at most 100 cm, got 150 cm/],
        ["Tram (m)", "0.05", /Tram must be more than 0\.05 m, got 0\.05 m/],
        ["Pass limit", "", /Pass limit is empty/],
        ["Length (m)", "999", /Length must be at most \d+(\.\d+)? m, got 999 m/],
      ];
      const sent = [];
      p.on("request", (r) => r.url().includes("/commands/") && sent.push(r.url()));
      for (const [field, value, expected] of cases) {
        const good = await p.getByLabel(field).inputValue();
        await p.getByLabel(field).fill(value);
        // Pressed from the bottom of the page, so the answer has to come into view.
        await p.evaluate(() => window.scrollTo(0, document.body.scrollHeight));
        await button(p, field === "Length (m)" || field === "Tram (m)" ? "Auto trench" : "Auto cut").click({ force: true });
        await message.getByText(expected).waitFor({ timeout: 5000 });
        await until(`the refusal of ${field} = "${value}" in view at ${tag(size)}`, () => inView(p, message, `the refusal of ${field} = "${value}" at ${tag(size)}`), {
          timeout: 5000,
        });
        if (field === "RMS target (cm)") await shot(p, `operator-refusal-${tag(size)}`);
        await p.getByLabel(field).fill(good);
      }
      assert.deepEqual(sent, [], "nothing the service would refuse was sent");
      // The plan, before anything starts: 2.4 m at 0.9 m trams is 3 cuts.
      await p.getByLabel("Length (m)").fill("2.4");
      await p.getByLabel("Tram (m)").fill("0.9");
      await p.getByLabel("Pass limit").fill("4");
      const plan = p.locator(".commands .plan");
      await plan.getByText(/2\.4 m trench: 3 cuts, 0\.9 m apart, each up to 4 passes/).waitFor();
      assert.match(await plan.textContent(), /machine time|no estimate/);
      await p.context().close();
    });
  }
});

describe("honest outcomes", { concurrency: false }, () => {
  test("a trench that missed its target says so, with its target, in the history and on its page", { timeout: T }, async () => {
    const p = await page(SIZES[0], manager, "/history");
    const row = p.getByRole("row").filter({ has: p.locator(`a[href="/trenches/${missed}"]`) });
    await row.waitFor();
    const text = (await row.textContent()).replace(/\s+/g, " ");
    assert.match(text, /target missed/);
    assert.doesNotMatch(text, /completed/);
    assert.match(text, /0\.1 cm/, "the target column");
    assert.equal(await p.getByRole("columnheader", { name: /Target/ }).count(), 1);
    assert.match(await row.locator(".outcome").getAttribute("title"), /code: completed, pass_limit/, "the code in the tooltip");
    await row.getByRole("link").click();
    const summary = p.getByRole("region", { name: "Trench summary" });
    await summary.getByText(/target missed/).first().waitFor();
    assert.match(await summary.textContent(), /pass limit reached, target missed/);
    assert.match(await summary.textContent(), /volume removed \d+\.\d{3} m³/);
    await p.context().close();
  });

  test("an aborted pass is marked in the bars and the message, never as the best result; the result is in view", { timeout: T }, async () => {
    const p = await page(SIZES[1]);
    await ensureIdle(p);
    await button(p, "Dig pass").click();
    await passUnderWay();
    // Pressed once the page has drawn 3 s of the pass (dug into the soil: an aborted pass
    // with an RMS of what it dug), so the page knows the pass it cuts short.
    await until("3 s of the pass drawn on the page", async () => {
      const s = await passDrawnS(p);
      assert.ok(s > 3, `the joint charts show ${s} s of the pass`);
    });
    await button(p, "Emergency stop").click();
    await waitBanner(service, p, "E-STOPPED");
    const bars = p.getByLabel("d_xy RMS per pass");
    await bars.getByText(/Pass 1: aborted/).waitFor({ timeout: 20_000 });
    assert.match(await bars.textContent(), /not comparable/);
    assert.match(await bars.textContent(), /no completed pass yet/);
    const message = p.locator(".commands .message");
    await message.getByText(/Single pass aborted( after \d+\.\d s)? \(emergency stop\)/).waitFor();
    await inView(p, message, "the pass's result at 1024×768");
    await shot(p, "operator-aborted-pass-1024x768");
    await p.context().close();
  });

  test("the RMS bars of the cut under way are kept over a reload; a pass's result is named cut · pass", { timeout: T }, async () => {
    const p = await page(SIZES[0]);
    await ensureIdle(p);
    await p.getByLabel("RMS target (cm)").fill("0.1");
    await p.getByLabel("Pass limit").fill("8");
    await button(p, "Auto cut").click();
    const bars = p.getByLabel("d_xy RMS per pass");
    await bars.getByText(/Pass 2: \d+\.\d cm/).waitFor({ timeout: 120_000 });
    await p.locator(".commands .message").getByText(/Pass \d finished: d_xy RMS \d+\.\d cm, over the 0\.1 cm target/).waitFor();
    await p.reload();
    await waitBanner(service, p, "digging", 20_000);
    await bars.getByText(/Pass 1: \d+\.\d cm · Pass 2: \d+\.\d cm/).waitFor({ timeout: 20_000 });
    await shot(p, "operator-auto-cut-reloaded-1280x800");
    await button(p, "Abort").click();
    await waitBanner(service, p, "idle", 60_000);
    await p.context().close();
  });

  test("disabled buttons stay readable: text contrast at least 4.5:1", { timeout: T }, async () => {
    const p = await page(SIZES[0]);
    const b = button(p, "Resume");
    assert.equal(await b.isDisabled(), true);
    const [fg, bg] = await b.evaluate((e) => [getComputedStyle(e).color, getComputedStyle(e).backgroundColor]);
    const rgb = (s) => s.match(/\d+(\.\d+)?/g).slice(0, 3).map(Number);
    const lum = ([r, g, bl]) => {
      const f = (c) => ((c /= 255) <= 0.03928 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4);
      return 0.2126 * f(r) + 0.7152 * f(g) + 0.0722 * f(bl);
    };
    const [hi, lo] = [lum(rgb(fg)), lum(rgb(bg))].sort((x, y) => y - x);
    const ratio = (hi + 0.05) / (lo + 0.05);
    console.log(`# disabled button contrast: ${ratio.toFixed(2)}:1 (${fg} on ${bg})`);
    assert.ok(ratio >= 4.5, `disabled text contrast ${ratio.toFixed(2)}:1`);
    await p.context().close();
  });
});

describe("the site manager's tools", { concurrency: false }, () => {
  test("filters narrow the history, stay in the address, and the CSV holds what they let through", { timeout: T }, async () => {
    const p = await page(SIZES[0], manager, "/history");
    await p.locator(`main a[href="/trenches/${missed}"]`).waitFor();
    await p.getByRole("combobox", { name: "Outcome" }).selectOption({ label: "Target missed" });
    await p.waitForURL(/outcome=target_missed/);
    await p.getByText(/The only trench is shown|All \d+ trenches are shown/).waitFor();
    const ids = await p.locator("main tbody a[href^='/trenches/']").evaluateAll((as) => as.map((a) => a.getAttribute("href")));
    assert.deepEqual(ids, [`/trenches/${missed}`]);
    const [dl] = await Promise.all([p.waitForEvent("download"), p.getByRole("button", { name: "Download history (CSV)" }).click()]);
    const csv = readFileSync(await dl.path(), "utf8").trim().split("\n");
    assert.match(csv[0], /^trench_id,started_at,finished_at,status,target_missed,/);
    assert.equal(csv.length, 2, csv.join("\n"));
    assert.match(csv[1], new RegExp(`^${missed},.*,completed,true,`));
    await shot(p, "history-filtered-1280x800");
    // Another filter, from the address: a reload keeps it.
    await p.goto(`${service.base}/history?controller=p&token=${manager}`);
    await p.getByText("No trench matches these filters.").waitFor();
    assert.equal(await p.getByRole("combobox", { name: "Controller" }).inputValue(), "p");
    await p.context().close();
  });

  test("trenches compared: RMS against pass, one line each", { timeout: T }, async () => {
    const p = await page(SIZES[0], manager, "/history");
    await p.getByRole("checkbox", { name: `Compare trench ${missed}` }).check();
    await p.getByRole("checkbox", { name: `Compare trench ${interrupted}` }).check();
    const region = p.getByRole("region", { name: "Trenches compared" });
    await region.getByText(/trenches compared/).waitFor({ timeout: 20_000 });
    assert.equal(await region.locator("canvas").count() > 0, true);
    assert.match(await region.textContent(), new RegExp(`trench ${missed}`));
    await region.scrollIntoViewIfNeeded();
    await shot(p, "history-compare-1280x800");
    await p.context().close();
  });

  test("an interrupted trench says where, and continues as a new trench from the machine's position", { timeout: T }, async () => {
    const p = await page(SIZES[2], manager, `/trenches/${interrupted}`);
    const region = p.getByRole("region", { name: "Interrupted trench" });
    await region.getByText(/interrupted in cut 2 of 2, 0\.90 m along the line/).waitFor();
    assert.match(await region.textContent(), /1\.20 m remain/);
    await region.getByText(/The machine stands at -?\d+\.\d\d m on the trench line now/).waitFor();
    await p.getByRole("link", { name: "Operator" }).click();
    await ensureIdle(p);
    await p.goBack();
    await region.getByRole("button", { name: "Continue as a new trench…" }).click();
    await region.getByText(/Start a new 1\.20 m trench from where the machine stands/).waitFor();
    await shot(p, "trench-continue-412x915");
    await region.getByRole("button", { name: "Start the rest of the trench" }).click();
    await p.waitForURL(`${service.base}/`);
    const s = await idle(["digging", "tramming"]);
    assert.equal(s.active.kind, "trench");
    assert.equal(s.active.length_m, 1.2);
    assert.equal(s.active.cuts_total, 1);
    await button(p, "Abort").click();
    await waitBanner(service, p, "idle", 60_000);
    await p.context().close();
  });

  test("tokens: a manager creates one (its secret shown once) and revokes it; the audit log shows both", { timeout: T }, async () => {
    const p = await page(SIZES[0], manager, "/tokens");
    await p.getByLabel("Name").fill("night shift <b>viewer</b>");
    await p.getByLabel("Role").selectOption("viewer");
    await button(p, "Create token").click();
    const created = p.locator(".created");
    await created.getByText(/copy it now/).waitFor();
    const secret = await created.locator("code").textContent();
    assert.match(secret, /^exc_[0-9a-f]{64}$/);
    assert.equal(await p.locator("main b").count(), 0, "the name is text, never markup");
    const r = await fetch(`${service.base}/api/v1/whoami`, { headers: { Authorization: `Bearer ${secret}` } });
    assert.equal((await r.json()).role, "viewer");
    // The name is in screen-reader text beside the visible "Revoke…" / "Revoke now".
    await p.getByRole("button", { name: /^Revoke\s+night shift <b>viewer<\/b>\s*…$/ }).click();
    await p.getByRole("button", { name: /^Revoke\s+night shift <b>viewer<\/b>\s+now$/ }).click();
    await p.locator("tr.revoked").filter({ hasText: "night shift" }).waitFor();
    await until(
      "the revoked token refused",
      async () => {
        const again = await fetch(`${service.base}/api/v1/whoami`, { headers: { Authorization: `Bearer ${secret}` } });
        assert.equal(again.status, 401, "the revoked token still works");
      },
      { timeout: 10_000, every: 100 },
    );
    await shot(p, "tokens-1280x800");
    await p.getByRole("link", { name: "Audit log" }).click();
    await p.locator("main tbody tr").filter({ hasText: "DELETE /api/v1/tokens/" }).first().waitFor();
    await p.locator("main tbody tr").filter({ hasText: "POST /api/v1/tokens" }).first().waitFor();
    await shot(p, "audit-1280x800");
    await p.context().close();
  });

  test("an operator sees neither the tokens nor the audit tab, and the API's refusal if they go there", { timeout: T }, async () => {
    const p = await page(SIZES[0], service.operatorToken, "/tokens");
    assert.equal(await p.getByRole("link", { name: "Tokens" }).count(), 0);
    await p.getByRole("alert").filter({ hasText: /manager/i }).first().waitFor();
    await p.context().close();
  });
});

describe("as dug against design along the trench line", { concurrency: false }, () => {
  for (const size of SIZES) {
    test(`${tag(size)}: the trench page draws as dug against design with the machine on the line; the operator's progress shows the machine on it`, { timeout: T }, async () => {
      const profile = (await service.api("GET", `/trenches/${missed}/profile`)).body;
      assert.ok(profile.x_m.length > 20, `the missed trench has a profile: ${JSON.stringify(profile).slice(0, 300)}`);
      assert.deepEqual(profile.cuts.map((c) => [c.index, c.base_m, c.passes]), [[1, 0, 1]], "one cut of one pass, dug from 0 m");
      const p = await page(size, manager, `/trenches/${missed}`);
      const region = p.getByRole("region", { name: "As dug against design" });
      const fig = region.locator("figure.trench-line");
      await fig.waitFor();
      const d = await fig.evaluate((e) => ({ ...e.dataset }));
      assert.equal(Number(d.stations), profile.x_m.length, "every station drawn");
      const deepest = (v) => Math.max(...v.filter((x) => x != null));
      assert.equal(Number(d.deepestDugM), deepest(profile.as_dug_depth_m));
      assert.equal(Number(d.deepestDesignM), deepest(profile.design_depth_m));
      assert.ok(Number(d.deepestDesignM) > 0.05, `the design digs: ${d.deepestDesignM} m`);
      // One pass against a target out of reach still took the tip well below the surface.
      assert.ok(Number(d.deepestDugM) > 0.05, `as dug ${d.deepestDugM} m`);
      // The depth scale holds both; the line spans every station.
      assert.ok(Number(d.depthScaleM) >= Math.max(Number(d.deepestDugM), Number(d.deepestDesignM)));
      assert.ok(Number(d.x0M) <= profile.x_m[0] && Number(d.x1M) >= profile.x_m.at(-1));
      // Not dug now: the machine where it stood for the trench's last pass, on the drawing.
      assert.equal(Number(d.machineM), 0);
      assert.ok(Number(d.machinePx) > 0 && Number(d.machinePx) < Number(d.width), JSON.stringify(d));
      assert.match(await region.textContent(), /Dug to \d+ cm at the deepest against a design of \d+ cm\./);
      assert.match(await region.textContent(), /The machine stood at 0\.00 m on the line for its last pass/);
      await region.scrollIntoViewIfNeeded();
      const svgBox = await region.locator("svg").boundingBox();
      assert.ok(svgBox.x >= 0 && svgBox.x + svgBox.width <= size.width, `the drawing fits the screen: ${JSON.stringify(svgBox)}`);
      await noSidewaysScroll(p, `trench page at ${tag(size)}`);
      await shot(p, `trench-line-${tag(size)}`);
      // The interrupted trench: its first cut dug from 0 m; a cut k from 0.9 m × (k - 1)
      // back (the second cut's pass was e-stopped before it dug: no tip trace, no profile).
      const two = (await service.api("GET", `/trenches/${interrupted}/profile`)).body;
      assert.deepEqual(two.cuts[0] && [two.cuts[0].index, two.cuts[0].base_m], [1, 0], JSON.stringify(two.cuts));
      for (const c of two.cuts) assert.ok(Math.abs(c.base_m + 0.9 * (c.index - 1)) < 1e-6, JSON.stringify(two.cuts));

      // The operator's progress panel: the machine's position drawn on the trench line.
      await p.getByRole("link", { name: "Operator" }).click();
      const line = p.getByRole("region", { name: "Trench progress" }).locator("figure.trench-line");
      await line.waitFor();
      const status = (await service.api("GET", "/status")).body;
      await p.waitForFunction(
        (want) => document.querySelector(".progress-panel figure.trench-line")?.getAttribute("data-machine-m") === String(want),
        status.position_m,
        { timeout: 10_000 },
      );
      const o = await line.evaluate((e) => ({ ...e.dataset }));
      assert.ok(Number(o.machinePx) > 0 && Number(o.machinePx) < Number(o.width), JSON.stringify(o));
      assert.match(await line.textContent(), new RegExp(`The machine is at ${status.position_m.toFixed(2)} m on the line`));
      await line.scrollIntoViewIfNeeded();
      const lb = await line.locator("svg").boundingBox();
      assert.ok(lb.x >= 0 && lb.x + lb.width <= size.width, `the operator's drawing fits: ${JSON.stringify(lb)}`);
      await noSidewaysScroll(p, `operator at ${tag(size)}`);
      await shot(p, `operator-line-${tag(size)}`);
      await p.context().close();
    });
  }
});

describe("the plots: the pass's own time, a window that holds a pass, tip traces at 1:1", { concurrency: false }, () => {
  /** A chart's figures as its root exposes them after each draw (charts.ts `expose`). */
  const figures = (locator) => locator.evaluate((e) => Object.fromEntries(Object.entries(e.dataset).map(([k, v]) => [k, k === "series" ? v : Number(v)])));

  for (const size of SIZES) {
    test(`${tag(size)}: the joint charts start at 0 with each pass and keep the whole pass; the tip traces are 1:1 with the desired profile on top`, { timeout: T }, async () => {
      const p = await page(size);
      await ensureIdle(p);
      const boom = p.getByRole("region", { name: "Joint signals" }).locator(".joint").first().locator(".uplot");
      // Drawn from the pass's start for more than `min` s (and, after an earlier pass,
      // in a window of its own: less shown than the earlier pass's window held).
      const hasPass = (min, below = Infinity) =>
        p.waitForFunction(
          ([m, b]) => {
            const d = document.querySelector(".joints .joint .uplot")?.dataset;
            return !!d && Number(d.firstX) < 0.5 && Number(d.lastX) > m && Number(d.lastX) < b;
          },
          [min, below],
          { timeout: 60_000 },
        );
      let before = null;
      for (const n of [1, 2]) {
        await button(p, "Dig pass").click();
        const s = await passUnderWay();
        await hasPass(3, before ? before.lastX : Infinity).catch(async (e) => {
          throw new Error(`pass ${n}: no window of its own from its start: ${JSON.stringify(await figures(boom))} (${e.message})`);
        });
        const during = await figures(boom);
        // The pass's own time: 0 at its start, whatever the machine's clock says.
        assert.equal(during.xMin, 0, JSON.stringify(during));
        assert.ok(during.firstX >= 0 && during.firstX < 0.5, `pass ${n}: the window begins at the pass's start: ${JSON.stringify(during)}`);
        const machine = await p.evaluate(() => window.excavator.figures.machine_time_s);
        assert.ok(machine > during.lastX + 10, `pass ${n}: the axis is not the machine's time (${machine} s): ${JSON.stringify(during)}`);
        if (before) assert.ok(during.lastX < before.lastX, `pass ${n} starts a new window: ${JSON.stringify({ before, during })}`);
        // Watched to its end: the most of the pass the window showed from its start
        // (sampled every 100 ms, the chart's own redraw rate: an observation, not a wait).
        let kept = 0;
        let last = during;
        const watch = setInterval(() => {
          figures(boom)
            .then((f) => {
              last = f;
              if (f.firstX < 0.5) kept = Math.max(kept, f.lastX);
            })
            .catch(() => {});
        }, 100);
        try {
          await idle();
          const pass = (await service.api("GET", `/passes/${s.active.pass_id}`)).body;
          await until(
            `pass ${n} kept whole`,
            () => assert.ok(kept >= pass.duration_s - 0.5, `pass ${n} of ${pass.duration_s} s kept whole from its start: at most ${kept} s of it shown: ${JSON.stringify(last)}`),
            { timeout: 20_000, every: 100 },
          );
        } finally {
          clearInterval(watch);
        }
        const after = await figures(boom);
        assert.equal(after.windowSamples, 1200);
        assert.ok(after.points <= 1200 && after.xMax >= after.lastX, JSON.stringify(after));
        before = after;
      }
      await boom.scrollIntoViewIfNeeded();
      await shot(p, `operator-joints-${tag(size)}`);

      await p.evaluate((to) => window.excavator.navigate(to), `/trenches/${missed}`);
      const traces = p.locator(".traces .uplot");
      await p.waitForFunction(() => document.querySelector(".traces .uplot")?.dataset.xMin !== undefined, null, { timeout: 30_000 });
      // A metre across is a metre down (within 1 %), once the plot has settled in its box.
      const ratio = (f) => (f.xMax - f.xMin) / f.plotWidthPx / ((f.yMax - f.yMin) / f.plotHeightPx);
      const t = await until(
        "the tip traces at 1:1",
        async () => {
          const f = await figures(traces);
          assert.ok(Math.abs(ratio(f) - 1) < 0.01, `1:1: ${ratio(f)} m/px across per m/px up: ${JSON.stringify(f)}`);
          return f;
        },
        { timeout: 5000, every: 100 },
      );
      const series = t.series.split("|");
      assert.equal(series.at(-1), "desired profile", `the desired profile is drawn last, on top: ${t.series}`);
      assert.ok(series.includes("pass 1"), t.series);
      await traces.scrollIntoViewIfNeeded();
      await noSidewaysScroll(p, `the tip traces at ${tag(size)}`);
      await shot(p, `trench-traces-${tag(size)}`);
      await p.context().close();
    });
  }
});

test("no page reported a Content-Security-Policy violation", () => {
  assert.deepEqual(cspViolations, [], "the service's CSP refused something the dashboard does");
});
