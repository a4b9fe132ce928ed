//! The live stream (/api/v1/stream?token=): reconnects by itself with a bounded
//! back-off, and says honestly whether it is live. A connection that goes quiet for
//! longer than `quietMs` (telemetry runs at 25 Hz) counts as lost: a half-open
//! socket must not leave the last picture looking live.

import { backoffMs, type Connection } from "./logic";

export interface StreamHandlers {
  onMessage(msg: { type: string; [k: string]: unknown }): void;
  /** `detail` is what the badge shows (what happens next first, so a narrow badge cuts the
   *  least useful words); `technical` (a close code) goes only into its tooltip. */
  onConnection(c: Connection, detail: string, technical?: string): void;
  /** Called on every (re)connect, before any message: reload what the stream does not resend. */
  onOpen(): void;
}

export class Stream {
  private ws: WebSocket | null = null;
  private attempt = 0;
  private timer: number | undefined;
  private watchdog: number | undefined;
  private lastMessageAt = 0;
  private closed = false;
  private heartbeatTimer: number | undefined;
  reconnects = 0;
  messages = 0;
  /** Send the operator's heartbeat (operators and managers; viewers' would not count). */
  sendHeartbeat = false;

  constructor(private token: string, private h: StreamHandlers, private quietMs = 3000) {}

  start(): void {
    this.closed = false;
    this.connect();
    this.watchdog = window.setInterval(() => this.checkQuiet(), 500);
    // Operator presence: auto cuts and trenches pause without it (3 s by default).
    this.heartbeatTimer = window.setInterval(() => this.heartbeat(), 1000);
  }

  private heartbeat(): void {
    if (this.sendHeartbeat && this.ws && this.ws.readyState === WebSocket.OPEN) {
      this.ws.send('{"type":"heartbeat"}');
    }
  }

  stop(): void {
    this.closed = true;
    window.clearTimeout(this.timer);
    window.clearInterval(this.watchdog);
    window.clearInterval(this.heartbeatTimer);
    this.ws?.close();
    this.ws = null;
  }

  private connect(): void {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const url = `${proto}//${location.host}/api/v1/stream?token=${encodeURIComponent(this.token)}`;
    this.h.onConnection("connecting", this.attempt ? `reconnecting (attempt ${this.attempt + 1})` : "connecting");
    let ws: WebSocket;
    try {
      ws = new WebSocket(url);
    } catch {
      this.retry("could not open the stream");
      return;
    }
    this.ws = ws;
    let opened = false;
    ws.onopen = () => {
      opened = true;
      if (this.attempt > 0) this.reconnects++;
      this.attempt = 0;
      this.lastMessageAt = performance.now();
      this.heartbeat();
      this.h.onOpen();
      this.h.onConnection("live", "live");
    };
    ws.onmessage = (ev) => {
      this.lastMessageAt = performance.now();
      this.messages++;
      let msg: { type: string };
      try {
        msg = JSON.parse(typeof ev.data === "string" ? ev.data : "");
      } catch {
        return;
      }
      this.h.onMessage(msg);
    };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      if (this.closed) return;
      // A refused upgrade (bad token) closes before opening; the REST call will say why.
      if (opened) this.retry("connection lost", `WebSocket close code ${ev.code}`);
      else this.retry("the service does not answer");
    };
  }

  private retry(why: string, technical?: string): void {
    const wait = backoffMs(this.attempt);
    this.attempt++;
    this.h.onConnection("offline", `retrying in ${(wait / 1000).toFixed(1)} s: ${why}`, technical);
    window.clearTimeout(this.timer);
    this.timer = window.setTimeout(() => this.connect(), wait);
  }

  private checkQuiet(): void {
    if (!this.ws || this.ws.readyState !== WebSocket.OPEN) return;
    if (performance.now() - this.lastMessageAt > this.quietMs) {
      const ws = this.ws;
      this.ws = null;
      ws.close();
      this.retry("no data from the machine for " + (this.quietMs / 1000).toFixed(0) + " s");
    }
  }
}
