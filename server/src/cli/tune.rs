//! `excavator tune`: the thesis's tuning procedure (`excavator_sim::tune`) on the
//! simulated machine in process, on the simulated machine behind its virtual PLC
//! through the realtime loop (`--sim-speed`), or on a real machine over SocketCAN
//! (`--can IFACE`); printed, and the machine profile it makes written to `--out`.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use control_core::controller::{ControllerConfig, ControllerKind};
use control_core::experiment::{ExperimentRecord, ExperimentSpec};
use control_core::ilc::QFilter;
use control_core::sequence::PassSetup;
use excavator::can::SocketCanBus;
use excavator::clock::{Clock, RealClock, SimClock};
use excavator::plc::{VirtualRig, virtual_setup};
use excavator::profile::save_machine;
use excavator::rt::plan::APPROACH_ABOVE_MIN_S;
use excavator::rt::{PassRunner, Rig, RunError, Waypoint};
use excavator_sim::experiments::ExperimentError;
use excavator_sim::lockstep::Setup;
use excavator_sim::tune::{
    DOB_MODE_FACTOR, GAIN_MARGIN, Ground, ILC_CONVERGENCE_MAX, JointTuning, PHASE_MARGIN_DEG,
    TunePass, Tuning, TuningRig, tune, tune_on,
};
use serde::Serialize;

use super::machine::parse_speed;
use super::sim::load_soil;

#[derive(Debug, Args)]
pub struct TuneArgs {
    /// Write the machine profile (TOML) here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Soil of the digging passes the Q-filter is chosen from.
    #[arg(long, default_value = "marulan")]
    soil: String,
    /// Soil seed of those passes.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Tune a real machine on this SocketCAN interface (e.g. can0) through the
    /// realtime loop. It must stand where the cut can be dug: the procedure moves each
    /// joint above p1 and digs three passes in the soil, then asks for the machine to
    /// be moved where the cut is in the air (a mound, the edge of a pit) for the
    /// free-motion passes.
    #[arg(long)]
    can: Option<String>,
    /// Tune the simulated machine behind its virtual PLC through the realtime loop
    /// (the path of --can) at X times real time on simulated time (0: as fast as
    /// possible). Without it and --can the machine is stepped in process.
    #[arg(long, value_parser = parse_speed, allow_negative_numbers = true)]
    sim_speed: Option<f64>,

    /// Print JSON (a contract for scripts).
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
struct TuneJson<'a> {
    profile: Option<&'a PathBuf>,
    /// Extension: "in process", "virtual PLC" or the SocketCAN interface.
    transport: &'a str,
    #[serde(flatten)]
    tuning: &'a Tuning,
}

/// How high the simulated machine is stood for the free-motion passes, m: the cut's
/// path (0.8 m deep) is then in the air.
const FREE_MOTION_STAND_M: f64 = 1.5;

/// Moves the machine between the soil and a place where the cut is in the air.
type MoveTo<'a> = Box<dyn FnMut(Ground) -> anyhow::Result<()> + 'a>;

/// The tuner's machine behind the realtime loop (a real one over SocketCAN, or the
/// simulated one behind its virtual PLC). Each experiment starts at rest above p1, in
/// the air; before a cut on other ground than the last, the bucket is raised above p1
/// and `move_to` takes the machine there.
struct LoopRig<'a, C: Clock> {
    runner: &'a mut PassRunner<C>,
    site: PassSetup,
    ground: Ground,
    move_to: MoveTo<'a>,
}

fn on_machine(err: RunError) -> ExperimentError {
    ExperimentError::Machine(Box::new(err))
}

impl<C: Clock> TuningRig for LoopRig<'_, C> {
    fn experiment(&mut self, spec: &ExperimentSpec) -> Result<ExperimentRecord, ExperimentError> {
        self.runner
            .transit(Waypoint::AboveP1, APPROACH_ABOVE_MIN_S)
            .map_err(on_machine)?;
        self.runner.run_experiment(spec, None).map_err(on_machine)
    }

    fn cut(
        &mut self,
        controller: ControllerConfig,
        q_filter: QFilter,
        passes: usize,
        ground: Ground,
    ) -> Result<Vec<TunePass>, ExperimentError> {
        if ground != self.ground {
            self.runner
                .transit(Waypoint::AboveP1, APPROACH_ABOVE_MIN_S)
                .map_err(on_machine)?;
            (self.move_to)(ground).map_err(|e| ExperimentError::Machine(e.into()))?;
            self.ground = ground;
        }
        let setup = PassSetup {
            controller,
            q_filter,
            ..self.site
        };
        self.runner.set_setup(setup).map_err(on_machine)?;
        let mut out = Vec::with_capacity(passes);
        for _ in 0..passes {
            let report = self.runner.run_pass().map_err(on_machine)?;
            if let Some(fault) = report.fault {
                return Err(ExperimentError::Machine(
                    format!("pass {} of a tuning cut latched: {fault:?}", report.pass).into(),
                ));
            }
            let record = self
                .runner
                .last_record()
                .cloned()
                .ok_or(ExperimentError::NothingRecorded)?;
            out.push(TunePass {
                record,
                metrics: report.outcome.metrics,
            });
        }
        Ok(out)
    }
}

/// Resets the machine behind `runner` (standing in the soil of the site) and runs the
/// procedure on it.
fn tune_over_loop<C: Clock>(
    runner: &mut PassRunner<C>,
    setup: &Setup,
    site: PassSetup,
    move_to: MoveTo<'_>,
    machine_name: &str,
    date: &str,
) -> anyhow::Result<Tuning> {
    runner.reset().context("resetting the machine")?;
    let mut rig = LoopRig {
        runner,
        site,
        ground: Ground::Soil,
        move_to,
    };
    let tuning = tune_on(&mut rig, setup, machine_name, date);
    // Whatever the outcome, the machine ends with the bucket raised, clear of the cut.
    let parked = rig.runner.transit(Waypoint::AboveP1, APPROACH_ABOVE_MIN_S);
    let tuning = tuning.with_context(|| format!("tuning {machine_name}"))?;
    parked.context("raising the bucket after tuning")?;
    Ok(tuning)
}

/// Asks the operator at the terminal to move a real machine, and waits for Enter.
fn ask_operator(ground: Ground) -> anyhow::Result<()> {
    let what = match ground {
        Ground::Clear => {
            "the free-motion passes: move the machine where the cut's path is in the air (onto a mound or to the edge of a pit, a metre of air below the bucket's path)"
        }
        Ground::Soil => "the passes in soil: move the machine back to the site of the cut",
    };
    eprintln!("tune: {what}, then press Enter (Ctrl-C stops; the bucket is raised above p1)");
    let mut line = String::new();
    let read = std::io::stdin()
        .read_line(&mut line)
        .context("reading the operator's answer")?;
    if read == 0 {
        bail!(
            "the operator must move the machine for {what}; stdin is closed, so run `excavator tune --can` at a terminal"
        );
    }
    Ok(())
}

pub fn run(args: TuneArgs) -> anyhow::Result<()> {
    if let Some(out) = &args.out {
        super::check_output_path(out)?;
    }
    let mut setup = Setup::thesis(ControllerKind::P, args.seed);
    setup.soil = load_soil(&args.soil)?;
    let date = time::OffsetDateTime::now_utc()
        .format(&time::format_description::well_known::Rfc3339)
        .context("formatting today's date")?;
    let (mut config, machine) = virtual_setup(&setup);
    let site = config.pass;
    let (tuning, transport) = match (&args.can, args.sim_speed) {
        (Some(_), Some(_)) => {
            bail!("--sim-speed runs the simulated machine; it cannot be used with --can")
        }
        (Some(iface), None) => {
            // Opened first: on a machine without the interface nothing else starts.
            let bus =
                SocketCanBus::open(iface).map_err(|err| anyhow::anyhow!("--can {iface}: {err}"))?;
            config.iface = iface.clone();
            let name = format!("the excavator on SocketCAN {iface}");
            let mut rig = Rig::start(config, RealClock::new()?, bus, None)?;
            let tuning = tune_over_loop(
                rig.runner(),
                &setup,
                site,
                Box::new(ask_operator),
                &name,
                &date,
            );
            rig.finish()?;
            (tuning?, iface.clone())
        }
        (None, Some(speed)) => {
            let mut rig = VirtualRig::start(config, machine, SimClock::new(speed)?)?;
            rig.set_sim_speed(Some(speed));
            let plc = std::sync::Arc::clone(rig.plc_control());
            let stand = Box::new(move |ground| {
                plc.set_stand_height_m(match ground {
                    Ground::Clear => FREE_MOTION_STAND_M,
                    Ground::Soil => 0.0,
                });
                Ok(())
            });
            let tuning = tune_over_loop(
                rig.runner(),
                &setup,
                site,
                stand,
                "simulated Komatsu PC05-7 behind the virtual PLC (excavator-sim)",
                &date,
            );
            rig.finish()?;
            (tuning?, "virtual PLC".to_owned())
        }
        (None, None) => (
            tune(&setup, "simulated Komatsu PC05-7 (excavator-sim)", &date)
                .context("tuning the simulated machine")?,
            "in process".to_owned(),
        ),
    };
    if let Some(out) = &args.out {
        save_machine(&tuning.profile, out)?;
    }
    if args.json {
        return super::print_json(&TuneJson {
            profile: args.out.as_ref(),
            transport: &transport,
            tuning: &tuning,
        });
    }
    let on = if args.can.is_none() && args.sim_speed.is_none() {
        "the simulated PC05-7".to_owned()
    } else {
        tuning.profile.machine.clone()
    };
    println!(
        "tuned on {on} ({} soil, seed {}): gain margin {GAIN_MARGIN}, phase margin {PHASE_MARGIN_DEG}°, observer poles at mode/{DOB_MODE_FACTOR}, eq (2.35) max {ILC_CONVERGENCE_MAX}",
        args.soil, args.seed
    );
    println!("  loop delay {:.3} s", tuning.delay_s);
    println!(
        "  Q-filter {:.2} Hz (prediction-error spectrum {:.2} Hz, eq 2.35 {:.2} Hz, record length at least {:.2} Hz)",
        tuning.q_filter_hz,
        tuning.spectrum_q_filter_hz,
        tuning.eq_2_35_q_filter_hz,
        tuning.record_length_q_filter_hz
    );
    for check in &tuning.q_filter_checks {
        let cm = |curve: &[f64]| {
            curve
                .iter()
                .map(|v| format!("{:.2}", 100.0 * v))
                .collect::<Vec<_>>()
                .join(" ")
        };
        println!(
            "    free motion at {:.2} Hz: p-ilc {} cm; p-dob-ilc {} cm ({})",
            check.cutoff_hz,
            cm(&check.p_ilc_free_motion_dxy_m),
            cm(&check.p_dob_ilc_free_motion_dxy_m),
            if check.converges {
                "no learned pass worse than the first"
            } else {
                "a learned pass is worse than the first"
            }
        );
    }
    let joints: [(&str, &JointTuning); 3] = [
        ("boom", &tuning.joints.boom),
        ("stick", &tuning.joints.stick),
        ("bucket", &tuning.joints.bucket),
    ];
    for (name, j) in joints {
        let mode = match (j.mode_rad_per_s, j.mode_damping) {
            (Some(w), Some(z)) => format!("mode {w:.1} rad/s ζ {z:.2}"),
            _ => "no mode beyond eq (3.1) and the delay".to_owned(),
        };
        println!(
            "  {name:<6} K_v {:.2} deg/s/mA τ {:.3} s (steps {:.2}, {:.3}); {mode}; K_u {:.0} at {:.1} rad/s; K_p {:.0} mA/rad (GM {:.2}, PM {:.0}°; step overshoot {:.0} %, residual {:.4} rad); K_i {:.0}; DOB cut-off {:.1} rad/s, settling {:.2} s; eq 2.35 max {:.2}",
            j.kv_deg_per_s_per_ma,
            j.tau_s,
            j.step_kv_deg_per_s_per_ma,
            j.step_tau_s,
            j.ultimate_gain_ma_per_rad,
            j.ultimate_rad_per_s,
            j.kp_ma_per_rad,
            j.gain_margin,
            j.phase_margin_deg,
            100.0 * j.step_overshoot,
            j.step_residual_rms_rad,
            j.ki_ma_per_rad_s,
            j.dob_cutoff_rad_per_s,
            j.dob_settling_s,
            j.ilc_convergence_max
        );
    }
    if let Some(out) = &args.out {
        println!("profile written to {}", out.display());
    }
    Ok(())
}
