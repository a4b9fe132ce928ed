//! `excavator sim`, `compare` and `identify`: the simulated excavator in lockstep with
//! the controllers, as fast as the CPU allows (chapters 3, 5 and 6 of the thesis).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use control_core::controller::{ControllerKind, UnknownController};
use control_core::filter::Butterworth;
use control_core::joint::{Joint, derivative, identify, rad_to_deg};
use control_core::metrics::{PassRecord, relative_improvement};
use control_core::sim::lockstep::{
    Lockstep, MAX_PASSES_PER_CUT, PassOutcome, Setup, TrenchSpec, trench,
};
use control_core::sim::soil::{SOIL_PRESETS, SoilSpec};
use control_core::{CONTROL_PERIOD_S, JointModel};
use serde::Serialize;

fn parse_controller(s: &str) -> Result<ControllerKind, UnknownController> {
    s.parse()
}

/// Soil and cut options shared by the simulation commands.
#[derive(Debug, Clone, Args)]
pub struct SoilArgs {
    /// Soil preset (marulan, clay, rocky, homogeneous) or a TOML file with every field
    /// of a soil (see docs/simulation.md).
    #[arg(long, default_value = "marulan")]
    soil: String,
    /// Depth of the cut, m (thesis: 0.8).
    #[arg(long)]
    cut_depth_m: Option<f64>,
    /// Length of the cut from first contact to the start of the lift, m (thesis: 1.2).
    #[arg(long)]
    cut_length_m: Option<f64>,
    /// Cut-off of the ILC's zero-phase Q-filter, Hz (section 5.4.2).
    #[arg(long)]
    q_filter_hz: Option<f64>,
}

impl SoilArgs {
    /// The soil as given on the command line (preset name or file).
    pub fn soil_name(&self) -> &str {
        &self.soil
    }

    /// Builds the setup of `controller` on `seed`; every bad value is a clear error.
    pub fn setup(&self, controller: ControllerKind, seed: u64) -> anyhow::Result<Setup> {
        let mut setup = Setup::thesis(controller, seed);
        setup.soil = load_soil(&self.soil)?;
        if let Some(d) = self.cut_depth_m {
            if !(d.is_finite() && d > 0.0) {
                bail!("--cut-depth-m must be a positive number of metres, got {d}");
            }
            setup.cut.depth_m = d;
        }
        if let Some(l) = self.cut_length_m {
            if !(l.is_finite() && l > 0.0) {
                bail!("--cut-length-m must be a positive number of metres, got {l}");
            }
            setup.cut.length_m = l;
        }
        if let Some(fc) = self.q_filter_hz {
            if !(fc.is_finite() && fc > 0.0 && fc < 0.5 / CONTROL_PERIOD_S) {
                bail!("--q-filter-hz must be between 0 and the 50 Hz Nyquist frequency, got {fc}");
            }
            setup.q_filter = control_core::ilc::QFilter::Butterworth {
                order: 2,
                cutoff_hz: fc,
            };
        }
        // Refuse infeasible cuts before starting (unreachable, too fast, too short).
        Lockstep::new(setup.clone()).context("the cut cannot be dug with this machine")?;
        Ok(setup)
    }
}

/// A preset name or a TOML file.
pub fn load_soil(name: &str) -> anyhow::Result<SoilSpec> {
    if let Some(spec) = SoilSpec::preset(name) {
        return Ok(spec);
    }
    let path = Path::new(name);
    if !path.exists() {
        bail!(
            "unknown soil {name:?}: expected one of {} or the path of a TOML file",
            SOIL_PRESETS.join(", ")
        );
    }
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading soil file {}", path.display()))?;
    let spec: SoilSpec =
        toml::from_str(&text).with_context(|| format!("parsing soil file {}", path.display()))?;
    spec.validate()
        .with_context(|| format!("soil file {} has an invalid value", path.display()))?;
    Ok(spec)
}

#[derive(Debug, Args)]
pub struct SimArgs {
    /// Controller: p, pi, p-dob, p-ilc, p-dob-ilc.
    #[arg(long, value_parser = parse_controller)]
    controller: ControllerKind,
    /// Passes on the cut (ignored with --trench).
    #[arg(long, default_value_t = 7)]
    passes: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[command(flatten)]
    soil: SoilArgs,
    /// Dig a whole trench (section 6.2.4) instead of one cut.
    #[arg(long)]
    trench: bool,
    /// Trench length, m.
    #[arg(long, default_value_t = 3.6)]
    length_m: f64,
    /// Tramming distance between cuts, m.
    #[arg(long, default_value_t = 0.9)]
    tram_m: f64,
    /// A cut is done when its d_xy RMS is under this, m.
    #[arg(long, default_value_t = 0.05)]
    rms_target_m: f64,
    #[arg(long, default_value_t = 12)]
    max_passes_per_cut: usize,
    /// Print JSON (a contract for scripts).
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
struct Saturation {
    boom: f64,
    stick: f64,
    bucket: f64,
}

/// One pass in the JSON contract.
#[derive(Debug, Serialize)]
pub struct PassJson {
    pass: usize,
    dxy_rms_m: f64,
    theta_rms_rad: f64,
    overshoot_m: f64,
    saturation: Saturation,
    duration_s: f64,
    soil_removed_m3: f64,
    /// Extension: the controller faulted and the pass was aborted (its metrics cover
    /// only the samples before the fault).
    faulted: bool,
}

impl PassJson {
    pub fn new(pass: usize, o: &PassOutcome) -> Self {
        let m = &o.metrics;
        Self {
            pass,
            dxy_rms_m: m.dxy_rms_m,
            theta_rms_rad: m.theta_rms_rad,
            overshoot_m: m.overshoot_m,
            saturation: Saturation {
                boom: m.saturation[0],
                stick: m.saturation[1],
                bucket: m.saturation[2],
            },
            duration_s: m.duration_s,
            soil_removed_m3: o.soil_removed_m3,
            faulted: o.faulted,
        }
    }
}

#[derive(Debug, Serialize)]
struct SimJson {
    controller: String,
    seed: u64,
    passes: Vec<PassJson>,
    sim_time_s: f64,
    wall_time_s: f64,
}

#[derive(Debug, Serialize)]
struct CutJson {
    passes: usize,
    final_dxy_rms_m: f64,
    reached_target: bool,
}

#[derive(Debug, Serialize)]
struct TrenchJson {
    controller: String,
    seed: u64,
    cuts: Vec<CutJson>,
    total_passes: usize,
    sim_time_s: f64,
    wall_time_s: f64,
}

pub fn run_sim(args: SimArgs) -> anyhow::Result<()> {
    let setup = args.soil.setup(args.controller, args.seed)?;
    let started = Instant::now();
    if args.trench {
        let spec = TrenchSpec {
            length_m: args.length_m,
            tram_m: args.tram_m,
            rms_target_m: args.rms_target_m,
            max_passes_per_cut: args.max_passes_per_cut,
        };
        spec.validate().context("invalid trench")?;
        let cuts = trench(setup, &spec)?;
        let total_passes = cuts.iter().map(|c| c.passes.len()).sum();
        let sim_time_s = cuts
            .iter()
            .flat_map(|c| &c.passes)
            .map(|p| p.metrics.duration_s)
            .sum::<f64>();
        let out = TrenchJson {
            controller: args.controller.to_string(),
            seed: args.seed,
            cuts: cuts
                .iter()
                .map(|c| CutJson {
                    passes: c.passes.len(),
                    final_dxy_rms_m: c.final_dxy_rms_m,
                    reached_target: c.reached_target,
                })
                .collect(),
            total_passes,
            sim_time_s,
            wall_time_s: started.elapsed().as_secs_f64(),
        };
        if args.json {
            return super::print_json(&out);
        }
        println!(
            "trench {} m with {}, seed {}",
            args.length_m, out.controller, out.seed
        );
        for (i, c) in out.cuts.iter().enumerate() {
            println!(
                "  cut {}: {:>2} passes, final d_xy {:.3} m, {}",
                i + 1,
                c.passes,
                c.final_dxy_rms_m,
                if c.reached_target {
                    "target reached"
                } else {
                    "pass limit"
                }
            );
        }
        println!("  total {} passes", out.total_passes);
        return Ok(());
    }
    if args.passes == 0 || args.passes > MAX_PASSES_PER_CUT {
        bail!(
            "--passes must be between 1 and {MAX_PASSES_PER_CUT}, got {}",
            args.passes
        );
    }
    let mut sim = Lockstep::new(setup)?;
    let mut passes = Vec::with_capacity(args.passes);
    for i in 0..args.passes {
        passes.push(PassJson::new(i + 1, &sim.run_pass()?));
    }
    let out = SimJson {
        controller: args.controller.to_string(),
        seed: args.seed,
        passes,
        sim_time_s: sim.machine().time_s(),
        wall_time_s: started.elapsed().as_secs_f64(),
    };
    if args.json {
        return super::print_json(&out);
    }
    println!(
        "{} on seed {} ({} soil)",
        out.controller, out.seed, args.soil.soil
    );
    println!(
        "{:>4} {:>9} {:>10} {:>10} {:>23} {:>9}",
        "pass", "d_xy (m)", "θ (rad)", "over (m)", "saturation b/s/k", "soil (m³)"
    );
    for p in &out.passes {
        println!(
            "{:>4} {:>9.3} {:>10.3} {:>10.3} {:>7.2} {:>7.2} {:>7.2} {:>9.4}",
            p.pass,
            p.dxy_rms_m,
            p.theta_rms_rad,
            p.overshoot_m,
            p.saturation.boom,
            p.saturation.stick,
            p.saturation.bucket,
            p.soil_removed_m3
        );
    }
    println!(
        "simulated {:.1} s in {:.3} s ({:.0}× real time)",
        out.sim_time_s,
        out.wall_time_s,
        out.sim_time_s / out.wall_time_s.max(1e-9)
    );
    Ok(())
}

#[derive(Debug, Args)]
pub struct CompareArgs {
    /// Seed range, e.g. 1-7.
    #[arg(long, default_value = "1-7")]
    seeds: String,
    #[arg(long, default_value_t = 7)]
    passes: usize,
    #[command(flatten)]
    soil: SoilArgs,
    /// Write the simulated Figure 6.4 as SVG.
    #[arg(long)]
    plot: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

fn parse_seeds(s: &str) -> anyhow::Result<Vec<u64>> {
    let (a, b) = match s.split_once('-') {
        Some((a, b)) => (a.trim(), b.trim()),
        None => (s.trim(), s.trim()),
    };
    let (a, b): (u64, u64) = (
        a.parse()
            .with_context(|| format!("--seeds {s:?}: expected A-B, e.g. 1-7"))?,
        b.parse()
            .with_context(|| format!("--seeds {s:?}: expected A-B, e.g. 1-7"))?,
    );
    if b < a {
        bail!("--seeds {s:?}: the range is empty (end before start)");
    }
    if b - a >= 1000 {
        bail!("--seeds {s:?}: at most 1000 seeds");
    }
    Ok((a..=b).collect())
}

#[derive(Debug, Serialize)]
pub struct ControllerCurves {
    pub mean_dxy_rms_m_by_pass: Vec<f64>,
    pub mean_theta_rms_rad_by_pass: Vec<f64>,
    /// Extension: mean overshoot below the profile and boom saturation by pass.
    pub mean_overshoot_m_by_pass: Vec<f64>,
    pub mean_boom_saturation_by_pass: Vec<f64>,
}

#[derive(Debug, Serialize)]
pub struct RiJson {
    #[serde(rename = "p-ilc_vs_p")]
    pub p_ilc_vs_p: f64,
    #[serde(rename = "p-dob-ilc_vs_p-dob")]
    pub p_dob_ilc_vs_p_dob: f64,
    #[serde(rename = "p-dob-ilc_vs_p-ilc")]
    pub p_dob_ilc_vs_p_ilc: f64,
}

#[derive(Debug, Serialize)]
pub struct CompareJson {
    pub controllers: std::collections::BTreeMap<String, ControllerCurves>,
    pub ri: RiJson,
    pub seeds: Vec<u64>,
    pub wall_time_s: f64,
}

/// Runs `f` over `items` on all cores (bounded: one worker per core), in order.
pub fn parallel_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let workers = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(items.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut slots: Vec<Option<R>> = (0..items.len()).map(|_| None).collect();
    let results = std::sync::Mutex::new(&mut slots);
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if i >= items.len() {
                        break;
                    }
                    let r = f(&items[i]);
                    if let Ok(mut slots) = results.lock() {
                        slots[i] = Some(r);
                    }
                }
            });
        }
    });
    slots.into_iter().flatten().collect()
}

pub fn run_compare(args: CompareArgs) -> anyhow::Result<()> {
    if args.passes < 2 || args.passes > MAX_PASSES_PER_CUT {
        bail!(
            "--passes must be between 2 and {MAX_PASSES_PER_CUT} (the relative improvement of eq 6.1 starts at pass 2), got {}",
            args.passes
        );
    }
    if let Some(plot) = &args.plot {
        super::check_output_path(plot)?;
    }
    let seeds = parse_seeds(&args.seeds)?;
    let out = compare(&args.soil, &seeds, args.passes)?;
    if let Some(plot) = &args.plot {
        super::plot::figure_6_4(plot, &out.controllers, seeds.len())?;
    }
    if args.json {
        return super::print_json(&out);
    }
    print_compare(&out, &args.seeds);
    if let Some(plot) = &args.plot {
        println!("plot written to {}", plot.display());
    }
    Ok(())
}

/// The five controllers on every seed, `passes` passes each, in parallel.
pub fn compare(soil: &SoilArgs, seeds: &[u64], passes: usize) -> anyhow::Result<CompareJson> {
    if passes == 0 || seeds.is_empty() {
        bail!("compare needs at least one seed and one pass");
    }
    // Validate once before fanning out.
    soil.setup(ControllerKind::P, seeds[0])?;
    let started = Instant::now();
    let jobs: Vec<(ControllerKind, u64)> = ControllerKind::ALL
        .iter()
        .flat_map(|&k| seeds.iter().map(move |&s| (k, s)))
        .collect();
    let results = parallel_map(&jobs, |&(kind, seed)| -> anyhow::Result<Vec<PassOutcome>> {
        let mut sim = Lockstep::new(soil.setup(kind, seed)?)?;
        (0..passes).map(|_| Ok(sim.run_pass()?)).collect()
    });
    let mut controllers = std::collections::BTreeMap::new();
    for kind in ControllerKind::ALL {
        let runs: Vec<&Vec<PassOutcome>> = jobs
            .iter()
            .zip(&results)
            .filter(|((k, _), _)| *k == kind)
            .map(|(_, r)| r.as_ref().map_err(|e| anyhow::anyhow!("{e:#}")))
            .collect::<anyhow::Result<_>>()?;
        let mean = |f: &dyn Fn(&PassOutcome) -> f64| -> Vec<f64> {
            (0..passes)
                .map(|p| runs.iter().map(|r| f(&r[p])).sum::<f64>() / runs.len() as f64)
                .collect()
        };
        controllers.insert(
            kind.to_string(),
            ControllerCurves {
                mean_dxy_rms_m_by_pass: mean(&|o| o.metrics.dxy_rms_m),
                mean_theta_rms_rad_by_pass: mean(&|o| o.metrics.theta_rms_rad),
                mean_overshoot_m_by_pass: mean(&|o| o.metrics.overshoot_m),
                mean_boom_saturation_by_pass: mean(&|o| o.metrics.saturation[0]),
            },
        );
    }
    let curve = |k: &str| &controllers[k].mean_dxy_rms_m_by_pass;
    let ri = |a: &str, b: &str| -> anyhow::Result<f64> {
        if passes < 2 {
            return Ok(f64::NAN);
        }
        Ok(relative_improvement(curve(a), curve(b))?)
    };
    Ok(CompareJson {
        ri: RiJson {
            p_ilc_vs_p: ri("p-ilc", "p")?,
            p_dob_ilc_vs_p_dob: ri("p-dob-ilc", "p-dob")?,
            p_dob_ilc_vs_p_ilc: ri("p-dob-ilc", "p-ilc")?,
        },
        controllers,
        seeds: seeds.to_vec(),
        wall_time_s: started.elapsed().as_secs_f64(),
    })
}

fn print_compare(out: &CompareJson, seeds: &str) {
    println!("mean d_xy RMS (m) over seeds {seeds} by pass");
    for (name, c) in &out.controllers {
        let row: Vec<String> = c
            .mean_dxy_rms_m_by_pass
            .iter()
            .map(|v| format!("{v:.3}"))
            .collect();
        println!("  {name:<10} {}", row.join(" "));
    }
    println!(
        "RI: p-ilc vs p {:.0} %, p-dob-ilc vs p-dob {:.0} %, p-dob-ilc vs p-ilc {:.0} % (thesis 45, 29, 25)",
        100.0 * out.ri.p_ilc_vs_p,
        100.0 * out.ri.p_dob_ilc_vs_p_dob,
        100.0 * out.ri.p_dob_ilc_vs_p_ilc
    );
}

#[derive(Debug, Args)]
pub struct IdentifyArgs {
    /// Identify from a pass in soil (the default is free motion, Fig 3.4 a).
    #[arg(long)]
    in_soil: bool,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[command(flatten)]
    soil: SoilArgs,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
pub struct JointId {
    pub kv_deg_per_s_per_ma: f64,
    pub tau_s: f64,
    pub rms_error_deg_per_s: f64,
    pub mean_speed_deg_per_s: f64,
    /// Extension: the RMS error on this pass of the model identified in free motion
    /// (the thesis's 4.1 → 18.9 deg/s comparison).
    pub free_motion_model_rms_error_deg_per_s: f64,
    /// Extension: Table 3.1's values for this joint.
    pub thesis_kv_deg_per_s_per_ma: f64,
    pub thesis_tau_s: f64,
}

/// One recorded pass of the P controller (free motion or in soil).
fn recorded_pass(setup: Setup, free_motion: bool) -> anyhow::Result<PassRecord> {
    let mut sim = if free_motion {
        Lockstep::free_motion(setup)?
    } else {
        Lockstep::new(setup)?
    };
    sim.run_pass()?;
    sim.last_record()
        .cloned()
        .context("the pass recorded nothing")
}

pub fn run_identify(args: IdentifyArgs) -> anyhow::Result<()> {
    let setup = args.soil.setup(ControllerKind::P, args.seed)?;
    let out = identify_joints(setup, args.in_soil)?;
    if args.json {
        return super::print_json(&out);
    }
    println!(
        "identification of eq (3.1) from a pass {} (Table 3.1 beside)",
        if args.in_soil {
            "in soil"
        } else {
            "in free motion"
        }
    );
    for joint in Joint::ALL {
        let r = &out[joint.name()];
        println!(
            "  {:<7} K_v {:5.2} deg/s/mA (thesis {:4.2})  τ {:.3} s (thesis {:.2})  RMS error {:5.2} deg/s at {:5.2} deg/s mean speed; free-motion model: {:5.2} deg/s",
            joint.name(),
            r.kv_deg_per_s_per_ma,
            r.thesis_kv_deg_per_s_per_ma,
            r.tau_s,
            r.thesis_tau_s,
            r.rms_error_deg_per_s,
            r.mean_speed_deg_per_s,
            r.free_motion_model_rms_error_deg_per_s
        );
    }
    Ok(())
}

/// Section 3.1.4: eq (3.1) identified per joint from a P-controlled pass of the cut in
/// free motion, or in soil (with the free-motion model's error on that pass).
pub fn identify_joints(
    setup: Setup,
    in_soil: bool,
) -> anyhow::Result<std::collections::BTreeMap<&'static str, JointId>> {
    let free = recorded_pass(setup.clone(), true)?;
    let record = if in_soil {
        recorded_pass(setup, false)?
    } else {
        free.clone()
    };
    let mut out = std::collections::BTreeMap::new();
    // Velocity from the 12-bit encoders by central differences; command and velocity
    // both low-passed by the same zero-phase filter (5 Hz, well above the joints'
    // bandwidth), which leaves the relation of eq (3.1) intact and removes the
    // quantisation noise the feedback would otherwise correlate with the command.
    let lowpass = Butterworth::lowpass(2, 5.0, 1.0 / CONTROL_PERIOD_S)?;
    let smooth = |x: &[f64]| lowpass.filtfilt(x);
    for joint in Joint::ALL {
        let j = joint.index();
        let velocity = |r: &PassRecord| smooth(&derivative(&r.measured_rad[j], CONTROL_PERIOD_S));
        let (free_u, free_w) = (smooth(&free.valve_ma[j])?, velocity(&free)?);
        let (u, measured) = (smooth(&record.valve_ma[j])?, velocity(&record)?);
        let free_id = identify(&free_u, &free_w, CONTROL_PERIOD_S)?;
        let id = identify(&u, &measured, CONTROL_PERIOD_S)?;
        // The free-motion model predicting this pass.
        let predicted = free_id
            .model
            .simulate_velocity(&u, CONTROL_PERIOD_S, measured[0]);
        let free_rms = (predicted
            .iter()
            .zip(&measured)
            .map(|(p, m)| (p - m).powi(2))
            .sum::<f64>()
            / measured.len().max(1) as f64)
            .sqrt();
        let thesis = JointModel::thesis(joint);
        out.insert(
            joint.name(),
            JointId {
                kv_deg_per_s_per_ma: rad_to_deg(id.model.kv_rad_per_s_per_ma),
                tau_s: id.model.tau_s,
                rms_error_deg_per_s: rad_to_deg(id.rms_error_rad_per_s),
                mean_speed_deg_per_s: rad_to_deg(id.mean_speed_rad_per_s),
                free_motion_model_rms_error_deg_per_s: rad_to_deg(free_rms),
                thesis_kv_deg_per_s_per_ma: rad_to_deg(thesis.kv_rad_per_s_per_ma),
                thesis_tau_s: thesis.tau_s,
            },
        );
    }
    Ok(out)
}
