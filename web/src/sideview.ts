//! The side view on a canvas, in the machine frame (x forward of the boom foot, y up):
//! terrain (world frame, shifted by where the machine stands), the desired cut, the
//! earlier passes' bucket-tip traces, the current pass's trace and the arm. Drawn at
//! most once per animation frame, whatever the telemetry rate.

import { bounds, fit } from "./logic";

type P = [number, number];

export interface Scene {
  cut_desired_m: P[];
  surface_y_m: number;
  links_m: [number, number, number];
}

export interface Terrain {
  base_x_m: number;
  points_m: P[];
}

/** Most earlier traces kept (older ones fade out of the picture). */
const EARLIER_TRACES = 8;
/** Most points of a trace (a pass is ~20 s at 25 Hz: 500). */
const TRACE_POINTS = 4000;

export class SideView {
  scene: Scene | null = null;
  terrain: Terrain | null = null;
  arm: P[] | null = null;
  tipDesired: P | null = null;
  baseX = 0;
  current: P[] = [];
  earlier: P[][] = [];
  stale = false;
  private dirty = true;
  private raf = 0;

  constructor(private canvas: HTMLCanvasElement) {
    new ResizeObserver(() => this.invalidate()).observe(canvas);
  }

  invalidate(): void {
    this.dirty = true;
    if (!this.raf) this.raf = requestAnimationFrame(() => this.draw());
  }

  addTip(p: P): void {
    if (this.current.length < TRACE_POINTS) this.current.push(p);
  }

  finishPass(): void {
    if (this.current.length > 1) {
      this.earlier.push(this.current);
      if (this.earlier.length > EARLIER_TRACES) this.earlier.shift();
    }
    this.current = [];
    this.invalidate();
  }

  /** A new cut (tram, new trench): earlier traces were over another profile. */
  clearTraces(): void {
    this.earlier = [];
    this.current = [];
    this.invalidate();
  }

  private draw(): void {
    this.raf = 0;
    if (!this.dirty) return;
    this.dirty = false;
    const c = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    const w = c.clientWidth;
    const h = c.clientHeight;
    if (w === 0 || h === 0) return;
    if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
      c.width = Math.round(w * dpr);
      c.height = Math.round(h * dpr);
    }
    const g = c.getContext("2d");
    if (!g) return;
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);

    const terrain: P[] = this.terrain
      ? this.terrain.points_m.map(([x, y]) => [x - this.baseX, y] as P)
      : [];
    const reach = this.scene ? this.scene.links_m.reduce((a, b) => a + b, 0) : 3;
    // Frame: the machine's reach around the boom foot, not the whole trench.
    const frame = bounds(
      [
        [
          [-0.6, -1.2],
          [reach + 0.2, 1.6],
        ],
        this.scene?.cut_desired_m ?? [],
      ],
      0.15,
    );
    const t = fit(frame, w, h);
    const line = (pts: P[], color: string, width: number, dash: number[] = []) => {
      if (pts.length < 2) return;
      g.beginPath();
      g.strokeStyle = color;
      g.lineWidth = width;
      g.setLineDash(dash);
      g.moveTo(t.sx(pts[0][0]), t.sy(pts[0][1]));
      for (let i = 1; i < pts.length; i++) g.lineTo(t.sx(pts[i][0]), t.sy(pts[i][1]));
      g.stroke();
      g.setLineDash([]);
    };

    // Ground: fill below the terrain profile.
    const visible = terrain.filter(([x]) => x >= frame.x0 - 1 && x <= frame.x1 + 1);
    if (visible.length > 1) {
      g.beginPath();
      g.moveTo(t.sx(visible[0][0]), h);
      for (const [x, y] of visible) g.lineTo(t.sx(x), t.sy(y));
      g.lineTo(t.sx(visible[visible.length - 1][0]), h);
      g.closePath();
      g.fillStyle = "#d9c7a3";
      g.fill();
      line(visible, "#8a6d3b", 2);
    } else if (this.scene) {
      g.fillStyle = "#d9c7a3";
      g.fillRect(0, t.sy(this.scene.surface_y_m), w, h - t.sy(this.scene.surface_y_m));
    }
    if (this.scene) line(this.scene.cut_desired_m, "#1f5fbf", 2, [6, 4]);
    this.earlier.forEach((tr, i) => {
      const alpha = 0.25 + (0.5 * (i + 1)) / this.earlier.length;
      line(tr, `rgba(120,120,120,${alpha.toFixed(2)})`, 1.5);
    });
    line(this.current, "#d2401e", 2.5);
    if (this.arm) {
      // Machine body behind the boom foot, tracks on the ground.
      const ground = this.scene?.surface_y_m ?? -0.55;
      const track = 0.15;
      g.fillStyle = "#f2b300";
      g.fillRect(t.sx(-0.55), t.sy(0.05), 0.6 * t.scale, (0.05 - ground - track) * t.scale);
      g.fillStyle = "#333";
      g.fillRect(t.sx(-0.65), t.sy(ground + track), 0.8 * t.scale, track * t.scale);
      line(this.arm, "#222", 7);
      g.fillStyle = "#222";
      for (const [x, y] of this.arm) {
        g.beginPath();
        g.arc(t.sx(x), t.sy(y), 4, 0, Math.PI * 2);
        g.fill();
      }
    }
    if (this.tipDesired) {
      g.strokeStyle = "#1f5fbf";
      g.lineWidth = 2;
      g.beginPath();
      g.arc(t.sx(this.tipDesired[0]), t.sy(this.tipDesired[1]), 6, 0, Math.PI * 2);
      g.stroke();
    }
    // Scale bar: 1 m.
    g.strokeStyle = "#444";
    g.lineWidth = 2;
    g.beginPath();
    g.moveTo(12, h - 14);
    g.lineTo(12 + t.scale, h - 14);
    g.stroke();
    g.fillStyle = "#444";
    g.font = "12px system-ui, sans-serif";
    g.fillText("1 m", 16 + t.scale, h - 10);
    if (this.stale) {
      g.fillStyle = "rgba(255,255,255,0.6)";
      g.fillRect(0, 0, w, h);
      g.fillStyle = "#7a1d1d";
      g.font = "bold 18px system-ui, sans-serif";
      g.fillText("Not live: last picture before the connection was lost", 16, 28);
    }
  }
}
