// Performance: with the machine digging on the real clock (telemetry at 25 Hz, more
// than the 20 Hz asked for) for PERF_SECONDS (60), the page keeps up: the machine
// time it has drawn does not fall behind the wall clock (no growing backlog), no
// message is lost to a dropped connection, animation frames keep coming, and the JS
// heap after garbage collection stays flat. Prints the figures.

import assert from "node:assert/strict";
import { after, before, test } from "node:test";
import { browser, cspViolations, Service, shot, waitBanner } from "./harness.mjs";

const SECONDS = Number(process.env.PERF_SECONDS ?? 60);
let service;
let chrome;

before(async () => {
  service = await Service.start(["--sim-speed", "1"]);
  chrome = await browser();
});
after(async () => {
  await chrome?.close();
  await service?.stop();
});

test(`keeps up with ${SECONDS} s of 25 Hz telemetry`, { timeout: (SECONDS + 120) * 1000 }, async () => {
  const context = await chrome.newContext({ viewport: { width: 1280, height: 800 } });
  const p = await context.newPage();
  const cdp = await context.newCDPSession(p);
  await cdp.send("Performance.enable");
  await p.goto(service.url);
  await p.getByRole("button", { name: "Reset e-stop", exact: true }).click();
  await waitBanner(service, p, "idle", 30_000);
  await p.getByRole("button", { name: "Auto trench", exact: true }).click();
  await p.getByRole("button", { name: "Start auto trench" }).click();
  await waitBanner(service, p, "digging", 30_000);
  await p.evaluate(() => {
    const w = window;
    w.__frames = 0;
    w.__lateMaxMs = 0;
    const tick = () => {
      w.__frames++;
      requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
    let last = performance.now();
    // The measured timer: how late a 100 ms timer fires is one of the figures.
    setInterval(() => {
      const now = performance.now();
      w.__lateMaxMs = Math.max(w.__lateMaxMs, now - last - 100);
      last = now;
    }, 100);
  });
  const sample = async () => {
    await cdp.send("HeapProfiler.collectGarbage");
    const { metrics } = await cdp.send("Performance.getMetrics");
    const heap = metrics.find((m) => m.name === "JSHeapUsedSize").value;
    const nodes = metrics.find((m) => m.name === "Nodes").value;
    const f = await p.evaluate(() => ({
      ...window.excavator.figures,
      now_ms: performance.now(),
      frames: window.__frames,
      late_max_ms: window.__lateMaxMs,
    }));
    return { ...f, heap, nodes };
  };
  // A measurement window, not a wait for anything: the figures are per stretch of wall-clock
  // time. The first 15 s of digging are left out (charts filling, code compiled, first
  // allocations), then one sample every 10 s for PERF_SECONDS.
  await p.waitForTimeout(15_000);
  const first = await sample();
  const rows = [first];
  const heaps = [];
  for (let s = 0; s < SECONDS; s += 10) {
    await p.waitForTimeout(Math.min(10, SECONDS - s) * 1000);
    const r = await sample();
    rows.push(r);
    heaps.push(r.heap);
  }
  const last = rows[rows.length - 1];
  const wall_s = (last.now_ms - first.now_ms) / 1000;
  const machine_s = last.machine_time_s - first.machine_time_s;
  const telemetry = last.telemetry - first.telemetry;
  const fps = (last.frames - first.frames) / wall_s;
  const heapGrowthMb = (last.heap - first.heap) / 1e6;
  const lag = rows.map((r) => (r.now_ms - first.now_ms) / 1000 - (r.machine_time_s - first.machine_time_s));
  console.log(
    `# keep-up over ${wall_s.toFixed(1)} s: ${telemetry} telemetry messages (${(telemetry / wall_s).toFixed(1)} Hz), ` +
      `machine time drawn ${machine_s.toFixed(1)} s, backlog (wall − machine) per 10 s: ${lag.map((l) => l.toFixed(2)).join(" ")} s, ` +
      `${fps.toFixed(0)} frames/s, worst timer lateness ${last.late_max_ms.toFixed(0)} ms, reconnects ${last.reconnects - first.reconnects}, ` +
      `JS heap after GC ${(first.heap / 1e6).toFixed(1)} → ${(last.heap / 1e6).toFixed(1)} MB (${heaps.map((h) => (h / 1e6).toFixed(1)).join(" ")}), DOM nodes ${first.nodes} → ${last.nodes}`,
  );
  await shot(p, "operator-after-60s-1280x800");
  assert.ok(telemetry / wall_s > 20, `telemetry rate ${telemetry / wall_s} Hz`);
  assert.ok(Math.abs(lag[lag.length - 1]) < 1.0, `backlog ${lag[lag.length - 1]} s`);
  assert.equal(last.reconnects - first.reconnects, 0, "the connection was never dropped");
  assert.ok(fps > 20, `frames/s ${fps}`);
  assert.ok(heapGrowthMb < 5, `heap grew ${heapGrowthMb} MB`);
  assert.ok(last.nodes - first.nodes < 200, `DOM nodes ${first.nodes} → ${last.nodes}`);
  await context.close();
});

test("no page reported a Content-Security-Policy violation", () => {
  assert.deepEqual(cspViolations, [], "the service's CSP refused something the dashboard does");
});
