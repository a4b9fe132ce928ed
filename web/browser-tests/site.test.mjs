// The site view: three simulated machines (`excavator serve --machine-id … --site-db …`)
// dig a short auto trench each while one `excavator site` serves the dashboard of their
// shared PostgreSQL (started here as the Rust tests start it: initdb + pg_ctl on a
// temporary directory and a free port, as the `postgres` user when root). The page,
// opened while they dig, shows every machine's trench as it arrives (no reload), the
// machine filter leaves one machine's rows (and keeps the choice in the address), the
// events and machines views name each machine, the trench detail opens from the
// history; at 1280×800, 1024×768 and 412×915: no sideways scroll, axe clean,
// screenshots in target/screenshots/site-*.png. The site's hand-written types
// (src/site-api.ts) are held to the real answers. Without PostgreSQL the test is
// skipped, and fails under CI=true.

import assert from "node:assert/strict";
import { execFileSync, spawn, spawnSync } from "node:child_process";
import { chownSync, existsSync, mkdtempSync, readdirSync, readFileSync, rmSync, writeFileSync } from "node:fs";
import { createServer } from "node:net";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { createInterface } from "node:readline";
import { after, before, describe, test } from "node:test";
import { axeClean, BIN, browser, cspViolations, noSidewaysScroll, ROOT, Service, shot } from "./harness.mjs";

const T = 240_000;
const SIZES = [
  { width: 1280, height: 800 },
  { width: 1024, height: 768 },
  { width: 412, height: 915 },
];
const tag = (s) => `${s.width}x${s.height}`;
const MACHINES = ["digger-north", "digger-east", "digger-south"];
const inCi = () => !["", "0", "false"].includes((process.env.CI ?? "").toLowerCase());

/** Debian's PostgreSQL server binaries (newest version first), or PATH's. */
function pgBin() {
  const base = "/usr/lib/postgresql";
  const versions = existsSync(base)
    ? readdirSync(base)
        .map((v) => join(base, v, "bin"))
        .filter((b) => existsSync(join(b, "initdb")) && existsSync(join(b, "pg_ctl")))
        .sort()
    : [];
  if (versions.length) return versions.at(-1);
  for (const d of (process.env.PATH ?? "").split(":")) {
    if (d && existsSync(join(d, "initdb")) && existsSync(join(d, "pg_ctl"))) return d;
  }
  return null;
}

async function freePort() {
  return new Promise((ok, fail) => {
    const s = createServer();
    s.on("error", fail);
    s.listen(0, "127.0.0.1", () => {
      const port = s.address().port;
      s.close(() => ok(port));
    });
  });
}

/** A PostgreSQL server of this test: initdb + pg_ctl on a temporary directory. */
class Postgres {
  static async start(bin) {
    const pg = new Postgres();
    pg.bin = bin;
    pg.root = mkdtempSync(join(tmpdir(), "excavator-site-pg-"));
    pg.data = join(pg.root, "data");
    pg.port = await freePort();
    pg.as = {};
    if (process.getuid?.() === 0) {
      const line = readFileSync("/etc/passwd", "utf8")
        .split("\n")
        .find((l) => l.startsWith("postgres:"));
      assert.ok(line, "running as root, and no `postgres` user to run PostgreSQL as (Debian's postgresql package creates it)");
      const [, , uid, gid] = line.split(":");
      pg.as = { uid: Number(uid), gid: Number(gid) };
      chownSync(pg.root, pg.as.uid, pg.as.gid);
    }
    pg.run("initdb", ["-D", pg.data, "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync"]);
    const options = `-p ${pg.port} -c listen_addresses=127.0.0.1 -c unix_socket_directories='' -c fsync=off`;
    pg.run("pg_ctl", ["-D", pg.data, "-l", join(pg.root, "server.log"), "-w", "-t", "60", "-o", options, "start"]);
    return pg;
  }

  run(program, args) {
    const r = spawnSync(join(this.bin, program), args, { cwd: this.root, env: { ...process.env, LC_ALL: "C.UTF-8" }, encoding: "utf8", ...this.as });
    assert.equal(r.status, 0, `${program} failed: ${r.stdout}${r.stderr}${r.error ?? ""}`);
  }

  get url() {
    return `postgres://postgres@127.0.0.1:${this.port}/postgres`;
  }

  stop() {
    spawnSync(join(this.bin, "pg_ctl"), ["-D", this.data, "-w", "-m", "immediate", "stop"], { cwd: this.root, ...this.as });
    rmSync(this.root, { recursive: true, force: true });
  }
}

/** `excavator site` on a free port, serving the dashboard. */
class SiteServer {
  static async start(url) {
    const s = new SiteServer();
    s.log = "";
    s.proc = spawn(BIN, ["site", "--db", url, "--listen", "127.0.0.1:0", "--web", join(ROOT, "web/dist")], { stdio: ["ignore", "pipe", "pipe"] });
    s.proc.stderr.on("data", (d) => (s.log = (s.log + d).slice(-20000)));
    const lines = createInterface({ input: s.proc.stdout });
    s.base = await new Promise((ok, fail) => {
      // A deadline, not a wait: the start fails if no URL is printed in 60 s.
      const timer = setTimeout(() => fail(new Error("excavator site did not print its URL in 60 s:\n" + s.log)), 60_000);
      s.proc.on("exit", (code) => fail(new Error(`excavator site exited (${code}):\n${s.log}`)));
      lines.on("line", (line) => {
        const m = line.match(/^listening on (http:\/\/\S+)/);
        if (m) {
          clearTimeout(timer);
          ok(m[1]);
        }
      });
    });
    s.token = (role) =>
      execFileSync(BIN, ["site", "token", "create", "--db", url, "--role", role, "--name", role === "manager" ? "Site manager Ana" : "Site viewer Ben"], { encoding: "utf8", stdio: ["ignore", "pipe", "pipe"] })
        .trim()
        .split("\n")
        .pop()
        .trim();
    return s;
  }

  async get(path, token) {
    const r = await fetch(this.base + "/api/v1" + path, { headers: token ? { Authorization: "Bearer " + token } : {} });
    return { status: r.status, body: await r.json().catch(() => null) };
  }

  async stop() {
    if (this.proc.exitCode !== null) return;
    const done = new Promise((ok) => this.proc.on("exit", ok));
    this.proc.kill("SIGINT");
    // A deadline, not a wait: the exit is awaited; a server still up 15 s after is killed.
    await Promise.race([done, new Promise((ok) => setTimeout(ok, 15_000))]);
    if (this.proc.exitCode === null) this.proc.kill("SIGKILL");
  }
}

/** One simulated machine shipping to the site, its dashboard URL configured. */
async function machine(id, siteDb) {
  const dir = mkdtempSync(join(tmpdir(), `excavator-site-${id}-`));
  const port = await freePort();
  // Not serve.toml: the harness writes that one for its own services.
  const config = join(dir, "machine.toml");
  writeFileSync(
    config,
    `site_dashboard_url = "http://127.0.0.1:${port}"\n[retention]\ndisk_warn_free_ratio = 0.0002\ndisk_floor_free_ratio = 0.0001\n`,
  );
  const s = new Service(dir, ["--config", config, "--machine-id", id, "--site-db", siteDb, "--sim-speed", "20", "--no-presence"]);
  await s.spawn(`127.0.0.1:${port}`);
  return s;
}

/** The interface's field names in src/site-api.ts. */
function declaredFields(name) {
  const text = readFileSync(join(ROOT, "web/src/site-api.ts"), "utf8");
  const m = text.match(new RegExp(`export interface ${name} \\{([\\s\\S]*?)\\n\\}`));
  assert.ok(m, `src/site-api.ts declares no interface ${name}`);
  return [...m[1].matchAll(/^\s*(\w+)\??:/gm)].map((f) => f[1]).sort();
}

async function until(what, check, explain, timeout = 120_000) {
  const deadline = Date.now() + timeout;
  for (;;) {
    const r = await check();
    if (r) return r;
    if (Date.now() > deadline) throw new Error(`${what} not within ${timeout / 1000} s\n${await explain()}`);
    // A poll interval inside the deadline above, not a wait for anything.
    await new Promise((ok) => setTimeout(ok, 100));
  }
}

const bin = pgBin();
if (!bin && inCi()) throw new Error(`PostgreSQL's server (initdb, pg_ctl) is not installed (CI=${process.env.CI}): apt-get install -y postgresql`);

describe("the site view of several machines", { skip: bin ? false : "PostgreSQL is not installed (apt-get install -y postgresql)" }, () => {
  let pg;
  let site;
  let chrome;
  let viewer;
  const machines = [];
  /** Each machine's trench id. */
  const trenches = new Map();

  const rowsOf = (p) => p.locator("table tbody tr").evaluateAll((rs) => rs.map((r) => r.dataset.machine));
  const explain = async (p) =>
    [
      `page rows: ${JSON.stringify(p ? await rowsOf(p).catch((e) => e.message) : null)}`,
      `site /machines: ${JSON.stringify((await site.get("/machines", viewer).catch((e) => ({ body: e.message }))).body)}`,
      `site log: ${site.log.slice(-3000)}`,
      ...machines.map((m) => `${m.extra[3]} log: ${m.log.replace(/\x1b\[[0-9;]*m/g, "").slice(-1500)}`),
    ].join("\n");

  before(async () => {
    pg = await Postgres.start(bin);
    // The first machine migrates the site database; the others and the site find it done.
    machines.push(await machine(MACHINES[0], pg.url));
    machines.push(...(await Promise.all(MACHINES.slice(1).map((id) => machine(id, pg.url)))));
    site = await SiteServer.start(pg.url);
    viewer = site.token("viewer");
    chrome = await browser();
  });
  after(async () => {
    await chrome?.close();
    await site?.stop();
    await Promise.all(machines.map((m) => m.stop()));
    for (const m of machines) rmSync(m.dir, { recursive: true, force: true });
    pg?.stop();
  });

  test("three machines dig while the site view shows each one's trench as it arrives; the machine filter leaves one", { timeout: T }, async () => {
    const context = await chrome.newContext({ viewport: SIZES[0] });
    const p = await context.newPage();
    p.on("pageerror", (e) => console.error("page error:", e.message));
    // Signed in through the form, with a site token, before any trench is dug.
    await p.goto(`${site.base}/history`);
    await p.getByRole("heading", { name: "Sign in to the site" }).waitFor({ timeout: 20_000 });
    // A machine's token is not a site token: refused, with the reason.
    await p.getByLabel("Site token").fill(machines[0].operatorToken);
    await p.getByRole("button", { name: "Sign in" }).click();
    await p.getByText(/Sign-in refused: .*site token/).waitFor();
    await axeClean(p, "sign-in");
    await shot(p, "site-signin-1280x800");
    await p.getByLabel("Site token").fill(viewer);
    await p.getByRole("button", { name: "Sign in" }).click();
    await p.getByRole("status", { name: "Connection" }).getByText("Live").waitFor({ timeout: 20_000 });
    await p.getByText("Read-only").first().waitFor();
    // No operator control on the site: no e-stop, no dig button.
    assert.equal(await p.getByRole("button", { name: /emergency stop|dig pass|auto trench/i }).count(), 0);

    for (const m of machines) {
      assert.equal((await m.api("POST", "/estop/reset")).status, 200);
      await until(`${m.extra[3]} idle`, async () => (await m.api("GET", "/status")).body?.state === "idle", () => explain(null));
    }
    for (const [i, m] of machines.entries()) {
      const r = await m.api("POST", "/commands/auto-trench", { length_m: 1.2, max_passes_per_cut: 2, rms_target_m: 0.001 });
      assert.equal(r.status, 202, JSON.stringify(r.body));
      trenches.set(MACHINES[i], r.body.trench_id);
    }
    // The page (not reloaded) shows every machine's trench once it has shipped.
    await until(
      "every machine's trench in the site's history page",
      async () => {
        const seen = new Set(await rowsOf(p));
        return MACHINES.every((id) => seen.has(id));
      },
      () => explain(p),
    );
    await shot(p, "site-history-live-1280x800");

    // Each finished, and the page says so for each (live, within the replication lag).
    for (const m of machines) {
      await until(`${m.extra[3]}'s trench finished`, async () => ["idle", "estopped"].includes((await m.api("GET", "/status")).body?.state), () => explain(p));
    }
    const idleAt = Date.now();
    await until(
      "every machine's trench finished on the site's page",
      async () => {
        const outcomes = await p.locator("table tbody tr .outcome").allTextContents();
        return outcomes.length >= 3 && outcomes.every((o) => !/digging/i.test(o));
      },
      () => explain(p),
    );
    // What a site manager waits for: the replication lag plus the page's 3 s poll.
    console.log(`site view: the three trenches' ends shown ${((Date.now() - idleAt) / 1000).toFixed(1)} s after the last machine was idle`);

    // The machine's own rows equal the site's (same trench, same figures).
    for (const [i, m] of machines.entries()) {
      const own = (await m.api("GET", "/trenches")).body;
      const there = (await site.get(`/trenches?machine=${MACHINES[i]}`, viewer)).body;
      assert.deepEqual(
        there.map((t) => [t.id, t.status, t.passes, t.final_dxy_rms_m]),
        own.map((t) => [t.id, t.status, t.passes, t.final_dxy_rms_m]),
        `${MACHINES[i]}: the site's rows are the machine's`,
      );
    }

    // The machine filter: only that machine's rows remain, and the address keeps it.
    await p.locator("select[name=machine]").selectOption(MACHINES[1]);
    await until(
      "only digger-east's rows after the filter",
      async () => {
        const rows = await rowsOf(p);
        return rows.length > 0 && rows.every((r) => r === MACHINES[1]);
      },
      () => explain(p),
    );
    assert.match(p.url(), /[?&]machine=digger-east\b/);
    // Kept over a reload.
    await p.reload();
    await p.getByRole("status", { name: "Connection" }).getByText("Live").waitFor({ timeout: 20_000 });
    await until("the filter kept over a reload", async () => {
      const rows = await rowsOf(p);
      return rows.length > 0 && rows.every((r) => r === MACHINES[1]);
    }, () => explain(p));
    assert.equal(await p.locator("select[name=machine]").inputValue(), MACHINES[1]);

    // The machine's name links to its own dashboard.
    const own = await p.locator("tbody tr a.machine-name").first().getAttribute("href");
    assert.equal(own, new URL("/", machines[1].base).toString());

    // A trench opens its detail: its cuts and passes as the site holds them.
    await p.locator("tbody tr td:nth-child(2) a").first().click();
    await p.waitForURL(new RegExp(`/trenches/${trenches.get(MACHINES[1])}\\?machine=digger-east$`));
    await p.getByRole("heading", { name: new RegExp(`Trench ${trenches.get(MACHINES[1])} of digger-east`) }).waitFor();
    await p.getByRole("table").locator("tbody tr").first().waitFor();
    await context.close();
  });

  for (const size of SIZES) {
    test(`${tag(size)}: history (all, one machine), events, machines, a trench: no sideways scroll, axe clean, screenshots`, { timeout: T }, async () => {
      const context = await chrome.newContext({ viewport: size });
      const p = await context.newPage();
      p.on("pageerror", (e) => console.error("page error:", e.message));
      await p.goto(`${site.base}/history?token=${viewer}`);
      await p.getByRole("status", { name: "Connection" }).getByText("Live").waitFor({ timeout: 20_000 });
      await until("three machines' rows", async () => new Set(await rowsOf(p)).size === 3, () => explain(p));
      await noSidewaysScroll(p, `history at ${tag(size)}`);
      await axeClean(p, `history at ${tag(size)}`);
      await shot(p, `site-history-${tag(size)}`);

      await p.locator("select[name=machine]").selectOption(MACHINES[0]);
      await until(`only ${MACHINES[0]}'s rows`, async () => {
        const rows = await rowsOf(p);
        return rows.length > 0 && rows.every((r) => r === MACHINES[0]);
      }, () => explain(p));
      await noSidewaysScroll(p, `filtered history at ${tag(size)}`);
      await axeClean(p, `filtered history at ${tag(size)}`);
      await shot(p, `site-history-filtered-${tag(size)}`);

      await p.getByRole("link", { name: "Events", exact: true }).click();
      await until("events of three machines", async () => new Set(await rowsOf(p)).size === 3, () => explain(p));
      await p.locator("select[name=machine]").selectOption(MACHINES[2]);
      await until(`only ${MACHINES[2]}'s events`, async () => {
        const rows = await rowsOf(p);
        return rows.length > 0 && rows.every((r) => r === MACHINES[2]);
      }, () => explain(p));
      assert.match(p.url(), /\/events\?machine=digger-south$/);
      await noSidewaysScroll(p, `events at ${tag(size)}`);
      await axeClean(p, `events at ${tag(size)}`);
      await shot(p, `site-events-${tag(size)}`);

      await p.getByRole("link", { name: "Machines", exact: true }).click();
      await until("the three machines listed", async () => (await rowsOf(p)).length === 3, () => explain(p));
      const links = await p.locator("tbody tr a.own").evaluateAll((as) => as.map((a) => a.href));
      assert.deepEqual(
        links.sort(),
        machines.map((m) => new URL("/", m.base).toString()).sort(),
        `each machine links to its dashboard_url: ${JSON.stringify((await site.get("/machines", viewer)).body)}`,
      );
      await noSidewaysScroll(p, `machines at ${tag(size)}`);
      await axeClean(p, `machines at ${tag(size)}`);
      await shot(p, `site-machines-${tag(size)}`);

      await p.goto(`${site.base}/trenches/${trenches.get(MACHINES[0])}?machine=${MACHINES[0]}`);
      await p.getByRole("heading", { name: new RegExp(`Trench ${trenches.get(MACHINES[0])} of ${MACHINES[0]}`) }).waitFor({ timeout: 20_000 });
      await p.locator(".site-chart canvas").first().waitFor();
      await noSidewaysScroll(p, `trench at ${tag(size)}`);
      await axeClean(p, `trench at ${tag(size)}`);
      await shot(p, `site-trench-${tag(size)}`, true);
      await context.close();
    });
  }

  test("the site's own answers have the fields src/site-api.ts declares", async () => {
    const info = await site.get("/site");
    assert.equal(info.status, 200, "GET /api/v1/site needs no token");
    assert.deepEqual(Object.keys(info.body).sort(), declaredFields("SiteInfo"));
    assert.equal(info.body.site, true);
    const me = await site.get("/whoami", viewer);
    assert.deepEqual(Object.keys(me.body).sort(), declaredFields("SiteWhoami"));
    assert.equal(me.body.role, "viewer");
    const list = await site.get("/machines", viewer);
    assert.equal(list.body.length, 3);
    for (const m of list.body) assert.deepEqual(Object.keys(m).sort(), declaredFields("SiteMachine"), m.machine_id);
    // A machine's own dashboard is not a site: it has no /api/v1/site.
    assert.equal((await machines[0].api("GET", "/site")).status, 404);
    assert.equal((await site.get("/whoami")).status, 401);
  });

  test("the site serves the dashboard with the machine's security headers", async () => {
    const headers = ["content-security-policy", "x-frame-options", "x-content-type-options", "referrer-policy"];
    for (const path of ["/", "/history?machine=digger-east", "/trenches/1?machine=digger-east"]) {
      const [there, own] = await Promise.all([fetch(site.base + path), fetch(machines[0].base + path)]);
      assert.equal(there.status, 200, path);
      assert.match(await there.text(), /<div id="app">/, `${path}: the dashboard's page`);
      for (const h of headers) {
        assert.ok(there.headers.get(h), `${path}: no ${h}`);
        assert.equal(there.headers.get(h), own.headers.get(h), `${path}: ${h} differs from a machine's`);
      }
    }
  });

  test("no CSP violation", () => {
    assert.deepEqual(cspViolations, [], "the site's CSP refused something the dashboard does");
  });
});
