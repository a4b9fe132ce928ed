// The dashboard's decisions: banner, enablement, reconnect back-off, token handling,
// sorting, the telemetry window, the CSV reader and the alarm strip's words.
import { describe, expect, it } from "vitest";
import {
  alarmAge,
  alarmHeadline,
  alarmSince,
  applyAlarmEvent,
  backoffMs,
  bannerFor,
  bounds,
  csvField,
  enablement,
  fit,
  machineText,
  newerStatus,
  parseCsv,
  presenceText,
  progressText,
  refusalText,
  sameAlarms,
  sortTrenches,
  takeToken,
  Window,
  type Alarm,
  type Control,
  type Status,
  type TrenchRow,
} from "../src/logic";

const status = (state: string, extra: Partial<Status> = {}): Status => ({
  state,
  estop: { latched: state === "estopped", reason: state === "estopped" ? "API e-stop by op" : null },
  active: null,
  reset_pending: false,
  ...extra,
});
const COMMANDS: Control[] = ["dig-pass", "auto-cut", "auto-trench", "stop", "abort", "resume", "reset"];

describe("banner", () => {
  it("names each state as the operator expects, with the reason", () => {
    expect(bannerFor(status("estopped"), "live")).toMatchObject({ label: "E-STOPPED", reason: "API e-stop by op", tone: "stop" });
    expect(bannerFor(status("idle"), "live").label).toBe("idle");
    expect(bannerFor(status("fault"), "live").label).toBe("fault");
    const dig = bannerFor(
      status("digging", { active: { kind: "trench", id: 3, cut_index: 2, cuts_total: 4, pass_index: 5 } }),
      "live",
    );
    expect(dig.label).toBe("digging");
    expect(dig.reason).toBe("auto trench 3, cut 2 of 4, pass 5");
    expect(bannerFor(status("tramming", { active: { kind: "tram", id: 1 } }), "live").label).toBe("tramming");
  });
  it("never shows a state as live when the connection is not", () => {
    for (const c of ["offline", "connecting", "unauthorized"] as const) {
      const b = bannerFor(status("idle"), c);
      expect(b.label).toBe("state unknown");
      expect(b.tone).toBe("unknown");
    }
  });
});

describe("enablement", () => {
  it("keeps Emergency stop enabled for every role, state and connection", () => {
    for (const role of [null, "viewer", "operator", "manager"] as const)
      for (const c of ["live", "offline"] as const)
        expect(enablement("estop", role, c === "live" ? status("digging") : null, c).enabled).toBe(true);
  });
  it("disables every command for a viewer, saying why", () => {
    for (const c of COMMANDS) {
      const e = enablement(c, "viewer", status("idle"), "live");
      expect(e.enabled).toBe(false);
      expect(e.why).toMatch(/viewer/);
    }
  });
  it("when latched only the reset is enabled", () => {
    const s = status("estopped");
    expect(COMMANDS.filter((c) => enablement(c, "operator", s, "live").enabled)).toEqual(["reset"]);
    expect(enablement("dig-pass", "operator", s, "live").why).toMatch(/reset/i);
  });
  it("while digging: stop and abort, nothing new", () => {
    const s = status("digging", { active: { kind: "cut", id: 1 } });
    expect(COMMANDS.filter((c) => enablement(c, "operator", s, "live").enabled)).toEqual(["stop", "abort"]);
    const tram = status("tramming", { active: { kind: "tram", id: 1 } });
    expect(COMMANDS.filter((c) => enablement(c, "manager", tram, "live").enabled)).toEqual(["abort"]);
  });
  it("idle: the three commands", () => {
    expect(COMMANDS.filter((c) => enablement(c, "operator", status("idle"), "live").enabled)).toEqual([
      "dig-pass",
      "auto-cut",
      "auto-trench",
    ]);
  });
  it("paused for want of an operator: resume, stop or abort, nothing new", () => {
    const s = status("paused", { active: { kind: "trench", id: 2, cut_index: 1, cuts_total: 3 } });
    expect(COMMANDS.filter((c) => enablement(c, "operator", s, "live").enabled)).toEqual(["stop", "abort", "resume"]);
    expect(enablement("auto-trench", "operator", s, "live").why).toMatch(/paused/);
    expect(enablement("resume", "viewer", s, "live").enabled).toBe(false);
  });
  it("offline: no command but the e-stop", () => {
    for (const c of COMMANDS) expect(enablement(c, "operator", null, "offline")).toMatchObject({ enabled: false, why: "No connection to the machine" });
  });
});

describe("operator presence", () => {
  const presence = (required: boolean, present: boolean) => ({ presence: { required, present, timeout_s: 3 } });
  it("the banner says PAUSED and why, and says so when the presence check is off", () => {
    const b = bannerFor(status("paused", { active: { kind: "trench", id: 4, cut_index: 2, cuts_total: 3 } }), "live");
    expect(b.label).toBe("PAUSED");
    expect(b.reason).toMatch(/auto trench 4.*no operator was present.*Resume/);
    expect(bannerFor(status("idle", presence(false, false)), "live").reason).toMatch(/presence check OFF/);
    expect(bannerFor(status("idle", presence(true, true)), "live").reason).not.toMatch(/OFF/);
  });
  it("auto cuts, trenches and resume wait for presence to reach the machine; a dig pass does not", () => {
    const absent = status("idle", presence(true, false));
    expect(COMMANDS.filter((c) => enablement(c, "operator", absent, "live").enabled)).toEqual(["dig-pass"]);
    expect(enablement("auto-trench", "operator", absent, "live").why).toMatch(/presence/);
    const pausedAbsent = status("paused", { ...presence(true, false), active: { kind: "cut", id: 1 } });
    expect(enablement("resume", "operator", pausedAbsent, "live").enabled).toBe(false);
    const off = status("idle", presence(false, false));
    expect(enablement("auto-trench", "operator", off, "live").enabled).toBe(true);
  });
  it("the commands panel says whether an operator is present and that viewers do not count", () => {
    expect(presenceText(status("idle", presence(true, true)), "operator")).toMatch(/^Operator present.*pauses after 3 s/);
    expect(presenceText(status("idle", presence(true, false)), "viewer")).toMatch(/No operator present.*viewers do not count/);
    expect(presenceText(status("idle", presence(false, false)), "operator")).toMatch(/OFF/);
    expect(presenceText(status("idle"), "operator")).toBe("");
  });
});

describe("machine line", () => {
  it("says what is behind the bus and which machine profile runs the controllers", () => {
    const profile = { name: "deploy/machines/pc05-sim.toml", machine: "simulated PC05-7", date: "2026-12-01", source: "excavator tune" };
    expect(machineText(status("idle", { machine: { transport: "virtual PLC", sim_speed: 20, profile } }))).toBe(
      "Machine: virtual PLC, simulated time at 20× · machine profile deploy/machines/pc05-sim.toml (simulated PC05-7, 2026-12-01)",
    );
    expect(machineText(status("idle", { machine: { transport: "CAN can0", sim_speed: null } }))).toBe("Machine: CAN can0");
    expect(machineText(null)).toBe("");
  });
  it("CSV fields with a comma or a quote are quoted, others are not", () => {
    expect(csvField("a,b")).toBe('"a,b"');
    expect(csvField('say "x"')).toBe('"say ""x"""');
    expect(csvField(0.25)).toBe("0.25");
    expect(csvField(null)).toBe("");
  });
});

describe("status order", () => {
  it("a REST answer overtaken by the stream does not bring back the older state", () => {
    const newer = status("paused", { version: 7 });
    expect(newerStatus(newer, status("digging", { version: 6 }))).toBe(newer);
    const next = status("idle", { version: 8 });
    expect(newerStatus(newer, next)).toBe(next);
    expect(newerStatus(null, next)).toBe(next);
    // A service without versions: the latest one wins.
    expect(newerStatus(status("idle"), status("digging")).state).toBe("digging");
  });
});

describe("reconnect back-off", () => {
  it("doubles from 0.5 s and is bounded at 5 s", () => {
    expect([0, 1, 2, 3, 4, 5, 50].map(backoffMs)).toEqual([500, 1000, 2000, 4000, 5000, 5000, 5000]);
  });
});

describe("token in the address", () => {
  it("is taken and removed, other parameters kept", () => {
    expect(takeToken("http://127.0.0.1:8080/?token=exc_abc")).toEqual({ token: "exc_abc", clean: "/" });
    expect(takeToken("http://h/history?x=1&token=t#a")).toEqual({ token: "t", clean: "/history?x=1#a" });
    expect(takeToken("http://h/").token).toBeNull();
  });
});

describe("refusals", () => {
  it("show the service's message", () => {
    expect(refusalText(409, { error: { code: "conflict", message: "the e-stop is latched" } })).toBe("the e-stop is latched");
    expect(refusalText(0, null)).toMatch(/offline/);
    expect(refusalText(500, "x")).toBe("The service answered 500");
  });
});

describe("history sorting", () => {
  const row = (id: number, rms: number | null, started: string, finished: string | null): TrenchRow => ({
    id,
    status: "finished",
    controller: "p-dob-ilc",
    length_m: id,
    cuts: 1,
    cuts_planned: 1,
    passes: 10 - id,
    final_dxy_rms_m: rms,
    passes_duration_s: null,
    estops: 0,
    abort_reason: null,
    started_at: started,
    finished_at: finished,
  });
  const rows = [
    row(1, 0.04, "2026-01-01T10:00:00Z", "2026-01-01T10:10:00Z"),
    row(2, null, "2026-01-02T10:00:00Z", null),
    row(3, 0.02, "2026-01-03T10:00:00Z", "2026-01-03T10:01:00Z"),
  ];
  it("sorts by any column either way, missing values last", () => {
    expect(sortTrenches(rows, "final_dxy_rms_m", true).map((r) => r.id)).toEqual([3, 1, 2]);
    expect(sortTrenches(rows, "final_dxy_rms_m", false).map((r) => r.id)).toEqual([1, 3, 2]);
    expect(sortTrenches(rows, "started_at", false).map((r) => r.id)).toEqual([3, 2, 1]);
    expect(sortTrenches(rows, "duration", true).map((r) => r.id)).toEqual([3, 1, 2]);
    expect(sortTrenches(rows, "passes", true).map((r) => r.id)).toEqual([3, 2, 1]);
  });
});

describe("telemetry window", () => {
  it("keeps the latest `capacity` rows in order", () => {
    const w = new Window(3, 2);
    for (let i = 0; i < 5; i++) w.push([i, i * 10]);
    expect(w.length).toBe(3);
    expect(w.ordered()).toEqual([
      [2, 3, 4],
      [20, 30, 40],
    ]);
    w.clear();
    expect(w.ordered()).toEqual([[], []]);
  });
  it("does not grow with the number of samples", () => {
    const w = new Window(300, 6);
    for (let i = 0; i < 100_000; i++) w.push([i, 0, 0, 0, 10, -10]);
    expect(w.length).toBe(300);
    expect(w.ordered()[0][299]).toBe(99_999);
  });
});

describe("side view geometry", () => {
  it("fits with a uniform scale, y up", () => {
    const t = fit({ x0: 0, x1: 4, y0: -1, y1: 1 }, 400, 400);
    expect(t.scale).toBe(100);
    expect(t.sy(1)).toBeLessThan(t.sy(-1));
    expect(t.sx(4) - t.sx(0)).toBe(400);
    expect(bounds([[[0, 0], [1, 2]]], 0.5)).toEqual({ x0: -0.5, x1: 1.5, y0: -0.5, y1: 2.5 });
  });
});

describe("trench progress", () => {
  it("says cut k of n, metres dug and passes so far", () => {
    expect(progressText({ kind: "trench", id: 1, cut_index: 3, cuts_total: 4, passes_done: 9 }, 0.9)).toBe(
      "Cut 3 of 4 · about 1.8 m dug · 9 passes so far",
    );
    expect(progressText(null, null)).toBe("No trench running");
  });
});

describe("samples CSV", () => {
  it("reads columns by name", () => {
    const c = parseCsv("t_s,tip_x_m\n0,1.5\n0.01,1.25\n");
    expect(c.get("tip_x_m")).toEqual([1.5, 1.25]);
    expect(c.get("t_s")).toEqual([0, 0.01]);
  });
});

describe("alarms", () => {
  const failed: Alarm = { code: "db_write_failed", message: "database writes are failing (retrying): database is locked", since: "2026-01-02T13:00:00.000Z" };
  const raised = { type: "event", kind: "alarm", code: "db_write_failed", message: failed.message, at: failed.since };

  it("raises an alarm from the stream, once, keeping its first since when reworded", () => {
    const one = applyAlarmEvent([], raised);
    expect(one).toEqual([failed]);
    expect(applyAlarmEvent(one, raised)).toBe(one);
    const reworded = applyAlarmEvent(one, { ...raised, message: "disk full", at: "2026-01-02T13:05:00.000Z" });
    expect(reworded).toEqual([{ ...failed, message: "disk full" }]);
  });

  it("keeps the service's order (by code) and clears only the one named", () => {
    const two = applyAlarmEvent(applyAlarmEvent([], raised), {
      type: "event",
      kind: "alarm",
      code: "audit_dropped",
      message: "dropped",
      at: "2026-01-02T13:01:00.000Z",
    });
    expect(two.map((a) => a.code)).toEqual(["audit_dropped", "db_write_failed"]);
    const cleared = applyAlarmEvent(two, { type: "event", kind: "alarm_cleared", code: "db_write_failed", message: "database writes resumed" });
    expect(cleared.map((a) => a.code)).toEqual(["audit_dropped"]);
    // Clearing what is not raised, or any other message, changes nothing (same array).
    expect(applyAlarmEvent(cleared, { type: "event", kind: "alarm_cleared", code: "db_queue_full" })).toBe(cleared);
    expect(applyAlarmEvent(cleared, { type: "event", kind: "cut_started", message: "cut 1" })).toBe(cleared);
    expect(applyAlarmEvent(cleared, { type: "telemetry" })).toBe(cleared);
  });

  it("compares lists by what the strip shows", () => {
    expect(sameAlarms([failed], [{ ...failed }])).toBe(true);
    expect(sameAlarms([failed], [{ ...failed, message: "other" }])).toBe(false);
    expect(sameAlarms([failed], [])).toBe(false);
    expect(sameAlarms([], [])).toBe(true);
  });

  it("says what each alarm means in words, an unknown code as it is", () => {
    expect(alarmHeadline("db_write_failed")).toBe("Nothing is being recorded");
    for (const code of ["db_queue_full", "audit_dropped", "db_write_refused", "machine_stopped"])
      expect(alarmHeadline(code)).not.toMatch(/_/);
    expect(alarmHeadline("new_alarm_kind")).toBe("new alarm kind");
  });

  it("says since when in local time, with the date on another day, and for how long", () => {
    const since = new Date(2026, 0, 2, 14, 3, 22).toISOString();
    expect(alarmSince(since, new Date(2026, 0, 2, 15, 0, 0))).toBe("since 14:03:22");
    expect(alarmSince(since, new Date(2026, 0, 3, 9, 0, 0))).toBe("since 2026-01-02 14:03:22");
    expect(alarmSince("not a time", new Date())).toBe("since not a time");
    const at = (s: number) => new Date(Date.parse(since) + s * 1000);
    expect(alarmAge(since, at(0))).toBe("just now");
    expect(alarmAge(since, at(-3))).toBe("just now"); // the machine's clock a little ahead
    expect(alarmAge(since, at(35))).toBe("for 35 s");
    expect(alarmAge(since, at(4 * 60 + 59))).toBe("for 4 min");
    expect(alarmAge(since, at(2 * 3600 + 5 * 60))).toBe("for 2 h 5 min");
    expect(alarmAge("", at(10))).toBe("");
  });
});
