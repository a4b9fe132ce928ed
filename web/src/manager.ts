//! The site manager's views: the trench history (/history, sortable) and one trench
//! (/trenches/{id}): per-pass d_xy and orientation RMS per cut (cf. Figure 6.4), the
//! bucket-tip traces of a cut over its desired profile (cf. Figure 6.6), CSV export.

import uPlot from "uplot";
import { api, ApiFailure, download } from "./api";
import { perPassChart } from "./charts";
import { csvField, durationS, parseCsv, sortTrenches, thin, type SortKey, type TrenchRow } from "./logic";
import type { App } from "./main";

const esc = (s: string) => s.replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
/** " · machine profile X" for the profiles a trench's passes ran with (none: older service). */
const profiles = (passes: { machine_profile?: string }[]) => {
  const names = [...new Set(passes.map((p) => p.machine_profile).filter((n): n is string => !!n))];
  return names.length ? ` · machine profile ${esc(names.join(", "))}` : "";
};
const cm = (m: number | null | undefined) => (m == null ? "—" : (m * 100).toFixed(1) + " cm");
const when = (iso: string) => {
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? iso : d.toLocaleString();
};
const dur = (s: number | null) =>
  s == null ? "—" : s >= 3600 ? `${(s / 3600).toFixed(1)} h` : s >= 60 ? `${Math.round(s / 60)} min` : `${Math.round(s)} s`;

const COLUMNS: [SortKey, string][] = [
  ["started_at", "Date"],
  ["length_m", "Length"],
  ["cuts", "Cuts"],
  ["passes", "Passes"],
  ["final_dxy_rms_m", "Final RMS"],
  ["controller", "Controller"],
  ["duration", "Duration"],
  ["estops", "E-stops"],
  ["status", "Outcome"],
];

export class HistoryView {
  readonly el = document.createElement("section");
  private rows: TrenchRow[] = [];
  private key: SortKey = "started_at";
  private ascending = false;

  constructor(private app: App) {
    this.el.className = "panel history";
    this.el.setAttribute("aria-label", "Trench history");
    this.el.innerHTML = `<h2>Trench history</h2><p class="message">Loading…</p>`;
  }

  async reload(): Promise<void> {
    if (!this.app.token) return;
    try {
      this.rows = await api<TrenchRow[]>(this.app.token, "GET", "/trenches?limit=500");
      this.draw();
    } catch (e) {
      this.el.querySelector(".message")!.textContent = e instanceof ApiFailure ? e.message : String(e);
    }
  }

  onMessage(m: { type: string }): void {
    if (m.type === "trench_finished") void this.reload();
  }

  private draw(): void {
    const rows = sortTrenches(this.rows, this.key, this.ascending);
    const head = COLUMNS.map(([k, label]) => {
      const sort = k === this.key ? (this.ascending ? "ascending" : "descending") : "none";
      const arrow = k === this.key ? (this.ascending ? " ▲" : " ▼") : "";
      const num = k !== "started_at" && k !== "controller" && k !== "status";
      return `<th aria-sort="${sort}"${num ? ' class="num"' : ""}><button type="button" class="sort" data-k="${k}">${label}${arrow}</button></th>`;
    }).join("");
    const body = rows
      .map(
        (r) => `<tr>
        <td><a href="/trenches/${r.id}" data-nav>${esc(when(r.started_at))}</a></td>
        <td class="num">${r.length_m.toFixed(1)} m</td>
        <td class="num">${r.cuts} / ${r.cuts_planned}</td>
        <td class="num">${r.passes}</td>
        <td class="num">${cm(r.final_dxy_rms_m)}</td>
        <td>${esc(r.controller)}</td>
        <td class="num">${dur(durationS(r))}</td>
        <td class="num">${r.estops}</td>
        <td><span class="outcome o-${esc(r.status)}">${esc(r.status)}</span>${r.abort_reason ? ` (${esc(r.abort_reason)})` : ""}</td>
      </tr>`,
      )
      .join("");
    this.el.innerHTML = `<h2>Trench history</h2>
      ${rows.length ? "" : `<p class="message">No trench dug yet. Start one with <a href="/" data-nav>Auto trench</a>.</p>`}
      <div class="table-wrap"><table><caption class="sr">Trenches, sortable by each column</caption>
      <thead><tr>${head}</tr></thead><tbody>${body}</tbody></table></div>`;
    this.el.querySelectorAll<HTMLButtonElement>("button.sort").forEach((b) =>
      b.addEventListener("click", () => {
        const k = b.dataset.k as SortKey;
        if (k === this.key) this.ascending = !this.ascending;
        else {
          this.key = k;
          this.ascending = k === "controller" || k === "status";
        }
        this.draw();
        (this.el.querySelector(`button.sort[data-k="${k}"]`) as HTMLButtonElement | null)?.focus();
      }),
    );
  }
}

interface PassV {
  id: number;
  index: number;
  controller: string;
  dxy_rms_m: number | null;
  theta_rms_rad: number | null;
  outcome: string | null;
  duration_s: number | null;
  soil_removed_m3: number | null;
  saturation: { boom: number | null; stick: number | null; bucket: number | null };
  /** The machine profile the controller ran with (absent from older services). */
  machine_profile?: string;
}
interface CutV {
  id: number;
  index: number;
  status: string;
  final_dxy_rms_m: number | null;
  passes: PassV[];
}
interface TrenchV {
  id: number;
  status: string;
  controller: string;
  length_m: number;
  tram_m: number;
  rms_target_m: number;
  cuts_planned: number;
  abort_reason: string | null;
  started_at: string;
  finished_at: string | null;
  cuts: CutV[];
  /** The Rerun recording's download path (`serve --rerun-save`), when there is one. */
  recording?: string | null;
}

export class TrenchDetailView {
  readonly el = document.createElement("div");
  private trench: TrenchV | null = null;
  private traces: uPlot | null = null;

  constructor(private app: App, private id: number) {
    this.el.className = "trench-detail";
    this.el.innerHTML = `<section class="panel"><h2>Trench ${id}</h2><p class="message">Loading…</p></section>`;
  }

  async reload(): Promise<void> {
    if (!this.app.token) return;
    try {
      this.trench = await api<TrenchV>(this.app.token, "GET", `/trenches/${this.id}`);
      this.draw();
    } catch (e) {
      this.el.querySelector(".message")!.textContent = e instanceof ApiFailure ? e.message : String(e);
    }
  }

  private draw(): void {
    const t = this.trench!;
    const passes = t.cuts.flatMap((c) => c.passes);
    this.el.innerHTML = `
      <section class="panel summary" aria-label="Trench summary">
        <h2>Trench ${t.id} <span class="outcome o-${esc(t.status)}">${esc(t.status)}</span></h2>
        <p>${esc(when(t.started_at))} · ${t.length_m.toFixed(1)} m, tram ${t.tram_m.toFixed(2)} m · ${t.cuts.length} of ${t.cuts_planned} cuts ·
          ${passes.length} passes · ${esc(t.controller)} · target ${cm(t.rms_target_m)}${profiles(passes)}${t.abort_reason ? ` · stopped: ${esc(t.abort_reason)}` : ""}</p>
        <p class="links">
          <button type="button" data-dl="passes">Download passes (CSV)</button>
          ${t.recording ? `<button type="button" data-dl="recording">Download Rerun recording (.rrd)</button>` : `<span class="muted">No Rerun recording for this trench (serve --rerun-save DIR)</span>`}
          <a href="/history" data-nav>← All trenches</a>
        </p>
        <p class="message" role="status"></p>
      </section>
      <section class="panel"><div class="metrics"></div></section>
      <section class="panel traces-panel">
        <label>Cut <select name="cut">${t.cuts.map((c) => `<option value="${c.id}">Cut ${c.index} (${c.passes.length} passes)</option>`).join("")}</select></label>
        <div class="traces"></div>
      </section>
      <section class="panel"><h3>Passes</h3><div class="table-wrap"><table>
        <thead><tr><th>Cut</th><th>Pass</th><th>d_xy RMS</th><th>Orientation RMS</th><th>Saturation (boom/stick/bucket)</th><th>Duration</th><th>Outcome</th><th>Samples</th></tr></thead>
        <tbody>${t.cuts
          .flatMap((c) =>
            c.passes.map(
              (p) => `<tr><td class="num">${c.index}</td><td class="num">${p.index}</td><td class="num">${cm(p.dxy_rms_m)}</td>
              <td class="num">${p.theta_rms_rad == null ? "—" : ((p.theta_rms_rad * 180) / Math.PI).toFixed(2) + "°"}</td>
              <td class="num">${[p.saturation.boom, p.saturation.stick, p.saturation.bucket].map((s) => (s == null ? "—" : (s * 100).toFixed(0) + " %")).join(" / ")}</td>
              <td class="num">${p.duration_s == null ? "—" : p.duration_s.toFixed(1) + " s"}</td><td>${esc(p.outcome ?? "running")}</td>
              <td><button type="button" class="link" data-samples="${p.id}" aria-label="Samples of cut ${c.index} pass ${p.index} (CSV)">CSV</button></td></tr>`,
            ),
          )
          .join("")}</tbody></table></div></section>`;
    const metrics = this.el.querySelector<HTMLElement>(".metrics")!;
    if (passes.length) {
      const [dxy, theta] = [document.createElement("div"), document.createElement("div")];
      metrics.append(dxy, theta);
      const cuts = t.cuts.map((c) => ({ label: `cut ${c.index}`, passes: c.passes }));
      perPassChart(
        dxy,
        "d_xy RMS per pass, by cut (cf. thesis Figure 6.4)",
        "cm",
        cuts.map((c) => ({ label: c.label, values: c.passes.map((p) => (p.dxy_rms_m == null ? null : p.dxy_rms_m * 100)) })),
        t.rms_target_m * 100,
      );
      perPassChart(
        theta,
        "Orientation RMS per pass, by cut",
        "deg",
        cuts.map((c) => ({ label: c.label, values: c.passes.map((p) => (p.theta_rms_rad == null ? null : (p.theta_rms_rad * 180) / Math.PI)) })),
        null,
      );
    } else metrics.textContent = "No pass finished in this trench.";
    const sel = this.el.querySelector<HTMLSelectElement>("select[name=cut]")!;
    sel.addEventListener("change", () => void this.drawTraces(Number(sel.value)));
    if (t.cuts.length) void this.drawTraces(t.cuts[0].id);
    const msg = this.el.querySelector<HTMLElement>(".message")!;
    this.el.querySelector("button[data-dl=passes]")!.addEventListener("click", () => {
      const header = "trench_id,cut,pass_id,pass,controller,dxy_rms_m,theta_rms_rad,saturation_boom,saturation_stick,saturation_bucket,duration_s,soil_removed_m3,outcome,machine_profile";
      const lines = t.cuts.flatMap((c) =>
        c.passes.map((p) =>
          [t.id, c.index, p.id, p.index, p.controller, p.dxy_rms_m, p.theta_rms_rad, p.saturation.boom, p.saturation.stick, p.saturation.bucket, p.duration_s, p.soil_removed_m3, p.outcome, p.machine_profile]
            .map(csvField)
            .join(","),
        ),
      );
      const a = document.createElement("a");
      a.href = URL.createObjectURL(new Blob([[header, ...lines].join("\n") + "\n"], { type: "text/csv" }));
      a.download = `trench-${t.id}-passes.csv`;
      document.body.appendChild(a);
      a.click();
      a.remove();
    });
    this.el.querySelector<HTMLButtonElement>('button[data-dl="recording"]')?.addEventListener("click", () => {
      download(this.app.token!, `/trenches/${t.id}/recording.rrd`, `trench-${t.id}.rrd`).catch((e) => {
        msg.textContent = e instanceof ApiFailure ? e.message : String(e);
      });
    });
    this.el.querySelectorAll<HTMLButtonElement>("button[data-samples]").forEach((b) =>
      b.addEventListener("click", () => {
        const id = b.dataset.samples!;
        download(this.app.token!, `/passes/${id}/samples.csv`, `pass-${id}-samples.csv`).catch((e) => {
          msg.textContent = e instanceof ApiFailure ? e.message : String(e);
        });
      }),
    );
  }

  /** Figure 6.6-like: the tip traces of each pass of a cut over the desired profile. */
  private async drawTraces(cutId: number): Promise<void> {
    const cut = this.trench!.cuts.find((c) => c.id === cutId);
    const el = this.el.querySelector<HTMLElement>(".traces")!;
    if (!cut || !this.app.token) return;
    el.textContent = "Loading traces…";
    const sets: { label: string; pts: [number, number][] }[] = [];
    let desired: [number, number][] = [];
    for (const p of cut.passes) {
      try {
        const r = await fetch(`/api/v1/passes/${p.id}/samples.csv`, { headers: { Authorization: "Bearer " + this.app.token } });
        if (!r.ok) continue;
        const cols = parseCsv(await r.text());
        const x = cols.get("tip_x_m"), y = cols.get("tip_y_m");
        if (x && y) sets.push({ label: `pass ${p.index}`, pts: thin(x, y, 5) });
        const dx = cols.get("tip_desired_x_m"), dy = cols.get("tip_desired_y_m");
        if (!desired.length && dx && dy) desired = thin(dx, dy, 5);
      } catch {
        /* a missing pass is left out */
      }
    }
    el.textContent = "";
    this.traces?.destroy();
    if (!sets.length) {
      el.textContent = "No samples stored for this cut.";
      return;
    }
    // uPlot wants one x column: each trace is its own mode-2 (x,y) series.
    const data = [null, [desired.map((p) => p[0]), desired.map((p) => p[1])], ...sets.map((s) => [s.pts.map((p) => p[0]), s.pts.map((p) => p[1])])];
    const n = sets.length;
    const series: uPlot.Series[] = [
      {},
      { label: "desired", value: () => "", stroke: "#1f5fbf", width: 2, dash: [6, 4], points: { show: false } },
      ...sets.map((s, i) => ({
        label: s.label,
        value: () => "",
        stroke: i === n - 1 ? "#d2401e" : `rgba(90,90,90,${(0.25 + (0.6 * (i + 1)) / n).toFixed(2)})`,
        width: i === n - 1 ? 2.5 : 1.5,
        points: { show: false },
      })),
    ];
    const width = Math.max(300, el.clientWidth);
    this.traces = new uPlot(
      {
        title: `Bucket-tip traces of cut ${cut.index} over the desired profile (cf. thesis Figure 6.6)`,
        mode: 2,
        width,
        height: 320,
        cursor: { show: false },
        scales: { x: { time: false }, y: {} },
        axes: [{ label: "x (forward of the boom foot), m" }, { label: "y (up), m" }],
        series,
      },
      data as unknown as uPlot.AlignedData,
      el,
    );
  }
}
