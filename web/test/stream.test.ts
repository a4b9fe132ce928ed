// The stream's honesty about its connection: offline as soon as the socket closes,
// a bounded back-off between attempts, live again on reconnect (with a reload), and a
// silent socket counted as lost.
import { afterEach, beforeEach, describe, expect, it, vi } from "vitest";
import type { Connection } from "../src/logic";
import { Stream } from "../src/stream";

class FakeSocket {
  static all: FakeSocket[] = [];
  static OPEN = 1;
  readyState = 0;
  onopen: (() => void) | null = null;
  onclose: ((e: { code: number }) => void) | null = null;
  onmessage: ((e: { data: string }) => void) | null = null;
  constructor(readonly url: string) {
    FakeSocket.all.push(this);
  }
  open() {
    this.readyState = 1;
    this.onopen?.();
  }
  send(msg: object) {
    this.onmessage?.({ data: JSON.stringify(msg) });
  }
  close(code = 1006) {
    this.readyState = 3;
    this.onclose?.({ code });
  }
}

describe("stream", () => {
  let seen: [Connection, string, string?][];
  let opens: number;
  let messages: string[];
  let s: Stream;
  beforeEach(() => {
    vi.useFakeTimers({ toFake: ["setTimeout", "clearTimeout", "setInterval", "clearInterval", "performance"] });
    FakeSocket.all = [];
    vi.stubGlobal("WebSocket", FakeSocket);
    seen = [];
    opens = 0;
    messages = [];
    s = new Stream("exc_t", {
      onConnection: (c, d, t) => seen.push(t === undefined ? [c, d] : [c, d, t]),
      onOpen: () => opens++,
      onMessage: (m) => messages.push(m.type),
    });
    s.start();
  });
  afterEach(() => {
    s.stop();
    vi.useRealTimers();
    vi.unstubAllGlobals();
  });

  it("sends the token in the query and is live once open", () => {
    expect(FakeSocket.all[0].url).toMatch(/\/api\/v1\/stream\?token=exc_t$/);
    expect(seen.at(-1)![0]).toBe("connecting");
    FakeSocket.all[0].open();
    expect(seen.at(-1)![0]).toBe("live");
    FakeSocket.all[0].send({ type: "telemetry" });
    expect(messages).toEqual(["telemetry"]);
    expect(opens).toBe(1);
  });

  it("says offline when the socket closes and reconnects by itself with a growing, bounded wait", () => {
    FakeSocket.all[0].open();
    FakeSocket.all[0].close();
    expect(seen.at(-1)).toEqual(["offline", "retrying in 0.5 s: connection lost", "WebSocket close code 1006"]);
    vi.advanceTimersByTime(500);
    expect(FakeSocket.all).toHaveLength(2);
    FakeSocket.all[1].close();
    expect(seen.at(-1)![1]).toMatch(/retrying in 1\.0 s/);
    for (let i = 2; i < 8; i++) {
      vi.advanceTimersByTime(5000);
      FakeSocket.all[i].close();
    }
    expect(seen.at(-1)![1]).toMatch(/retrying in 5\.0 s/);
    vi.advanceTimersByTime(5000);
    FakeSocket.all.at(-1)!.open();
    expect(seen.at(-1)![0]).toBe("live");
    expect(opens).toBe(2);
    expect(s.reconnects).toBe(1);
  });

  it("counts a silent socket as lost", () => {
    FakeSocket.all[0].open();
    FakeSocket.all[0].send({ type: "telemetry" });
    vi.advanceTimersByTime(2500);
    expect(seen.at(-1)![0]).toBe("live");
    vi.advanceTimersByTime(1000); // 3.5 s without a message (the watchdog looks every 0.5 s)
    expect(seen.at(-1)![0]).toBe("offline");
    expect(seen.at(-1)![1]).toMatch(/no data from the machine/);
  });
});
