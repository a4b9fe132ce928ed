//! uPlot charts: per joint the valve command against the ±10 mA limits with the DOB
//! estimate and the ILC prediction (a sliding window, redrawn once per animation
//! frame), per-pass d_xy RMS bars with the target line, and the history charts.

import uPlot from "uplot";
import "uplot/dist/uPlot.min.css";
import { Window } from "./logic";

export const VALVE_LIMIT_MA = 10;
/** 12 s of telemetry at 25 Hz. */
const WINDOW_SAMPLES = 300;

function width(el: HTMLElement): number {
  return Math.max(200, Math.floor(el.clientWidth || 300));
}

/** Keeps a chart as wide as its box. */
function follow(el: HTMLElement, plot: uPlot, height: number): void {
  new ResizeObserver(() => plot.setSize({ width: width(el), height })).observe(el);
}

export class JointChart {
  private plot: uPlot;
  private win = new Window(WINDOW_SAMPLES, 6);
  private dirty = false;
  private raf = 0;

  constructor(el: HTMLElement, title: string) {
    const height = 150;
    const opts: uPlot.Options = {
      title,
      width: width(el),
      height,
      legend: { show: true, live: false },
      cursor: { show: false },
      scales: { x: { time: false }, y: { range: [-12, 12] } },
      axes: [
        { label: "machine time, s", size: 30, labelSize: 14 },
        { label: "mA", size: 40, labelSize: 14 },
      ],
      series: [
        {},
        { label: "command", stroke: "#d2401e", width: 2 },
        { label: "DOB", stroke: "#1f5fbf", width: 1.5 },
        { label: "ILC", stroke: "#2e8b57", width: 1.5 },
        { label: "+10 mA", stroke: "#999", dash: [5, 4], width: 1 },
        { label: "−10 mA", stroke: "#999", dash: [5, 4], width: 1, show: true },
      ],
    };
    this.plot = new uPlot(opts, [[], [], [], [], [], []], el);
    follow(el, this.plot, height);
  }

  push(timeS: number, command: number, dob: number, ilc: number): void {
    this.win.push([timeS, command, dob, ilc, VALVE_LIMIT_MA, -VALVE_LIMIT_MA]);
    this.dirty = true;
    if (!this.raf) this.raf = requestAnimationFrame(() => this.flush());
  }

  clear(): void {
    this.win.clear();
    this.plot.setData([[], [], [], [], [], []]);
  }

  private flush(): void {
    this.raf = 0;
    if (!this.dirty) return;
    this.dirty = false;
    this.plot.setData(this.win.ordered() as uPlot.AlignedData);
  }
}

/** Bars of d_xy RMS per pass (cm) with the target line. */
export class RmsBars {
  private plot: uPlot;
  private values: number[] = [];
  private target = 0.05;
  private list: HTMLElement;

  constructor(el: HTMLElement, title = "d_xy RMS per pass") {
    // The numbers in words too: a screen reader (and a test) reads them, a chart it cannot.
    this.list = document.createElement("p");
    this.list.className = "rms-list";
    this.list.setAttribute("aria-label", "d_xy RMS per pass");
    const height = 170;
    const bars = uPlot.paths.bars!({ size: [0.6, 40] });
    this.plot = new uPlot(
      {
        title,
        width: width(el),
        height,
        cursor: { show: false },
        legend: { show: true, live: false },
        scales: { x: { time: false, range: (_u, lo, hi) => [lo - 0.6, hi + 0.6] }, y: { range: (_u, _lo, hi) => [0, Math.max(hi, this.target * 100) * 1.15] } },
        axes: [
          { label: "pass", size: 30, labelSize: 14, incrs: [1, 2, 5, 10], values: (_u, v) => v.map((x) => (Number.isInteger(x) ? String(x) : "")) },
          { label: "cm", size: 40, labelSize: 14 },
        ],
        series: [
          {},
          { label: "d_xy RMS", fill: "#e57c5a", stroke: "#b5461f", paths: bars, points: { show: false } },
          // The target is drawn across the whole chart by the hook below (a series
          // of one pass would be a single invisible point).
          { label: "target", stroke: "#1f5fbf", dash: [6, 4], width: 2, points: { show: false }, paths: () => null },
        ],
        hooks: {
          draw: [
            (u) => {
              const y = Math.round(u.valToPos(this.target * 100, "y", true));
              const g = u.ctx;
              g.save();
              g.strokeStyle = "#1f5fbf";
              g.lineWidth = 2 * devicePixelRatio;
              g.setLineDash([6 * devicePixelRatio, 4 * devicePixelRatio]);
              g.beginPath();
              g.moveTo(u.bbox.left, y);
              g.lineTo(u.bbox.left + u.bbox.width, y);
              g.stroke();
              g.restore();
            },
          ],
        },
      },
      [[], [], []],
      el,
    );
    el.appendChild(this.list);
    follow(el, this.plot, height);
  }

  set(valuesM: number[], targetM: number): void {
    this.values = valuesM;
    this.target = targetM;
    this.list.textContent = valuesM.length
      ? valuesM
          .map((v, i) => `Pass ${i + 1}: ${(v * 100).toFixed(1)} cm`)
          .slice(-5)
          .join(" · ") + ` (target ${(targetM * 100).toFixed(1)} cm)`
      : "No pass finished yet";
    const xs = this.values.map((_, i) => i + 1);
    this.plot.setData([xs, this.values.map((v) => v * 100), xs.map(() => this.target * 100)]);
  }

  add(valueM: number, targetM: number): void {
    this.set([...this.values, valueM], targetM);
  }

  get count(): number {
    return this.values.length;
  }
}

/** Figure 6.4-like: one line per cut of a per-pass metric (d_xy RMS in cm, or
 * orientation RMS in degrees), with the target where there is one. */
export function perPassChart(
  el: HTMLElement,
  title: string,
  unit: string,
  cuts: { label: string; values: (number | null)[] }[],
  targetValue: number | null,
): uPlot {
  const n = Math.max(1, ...cuts.map((c) => c.values.length));
  const xs = Array.from({ length: n }, (_, i) => i + 1);
  const palette = ["#d2401e", "#1f5fbf", "#2e8b57", "#8e44ad", "#c28e00", "#555", "#e91e63", "#00838f"];
  const series: uPlot.Series[] = [{ label: "pass" }];
  const data: (number | null)[][] = [xs];
  cuts.forEach((c, i) => {
    series.push({ label: c.label, stroke: palette[i % palette.length], width: 2, points: { show: true, size: 7 } });
    data.push(xs.map((_, k) => c.values[k] ?? null));
  });
  if (targetValue !== null) {
    series.push({ label: "target", stroke: "#777", dash: [6, 4], width: 1.5, points: { show: false } });
    data.push(xs.map(() => targetValue));
  }
  const height = 260;
  const plot = new uPlot(
    {
      title,
      width: width(el),
      height,
      scales: { x: { time: false, range: [0.5, n + 0.5] }, y: { range: (_u, _l, hi) => [0, (hi || 1) * 1.1] } },
      axes: [
        { label: "pass", incrs: [1, 2, 5], values: (_u, v) => v.map((x) => (Number.isInteger(x) ? String(x) : "")) },
        { label: unit, size: 50 },
      ],
      series,
    },
    data as uPlot.AlignedData,
    el,
  );
  follow(el, plot, height);
  return plot;
}
