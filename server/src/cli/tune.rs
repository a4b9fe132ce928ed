//! `excavator tune`: the thesis's tuning procedure on the simulated machine
//! (`excavator_sim::tune`), printed, and the machine profile it makes written to
//! `--out`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use control_core::controller::ControllerKind;
use excavator::profile::save_machine;
use excavator_sim::tune::{
    DOB_MODE_FACTOR, GAIN_MARGIN, ILC_CONVERGENCE_MAX, JointTuning, PHASE_MARGIN_DEG, tune,
};
use serde::Serialize;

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
    /// Print JSON (a contract for scripts).
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
struct TuneJson<'a> {
    profile: Option<&'a PathBuf>,
    #[serde(flatten)]
    tuning: &'a excavator_sim::tune::Tuning,
}

pub fn run(args: TuneArgs) -> anyhow::Result<()> {
    if let Some(out) = &args.out {
        super::check_output_path(out)?;
    }
    let mut setup = excavator_sim::lockstep::Setup::thesis(ControllerKind::P, args.seed);
    setup.soil = load_soil(&args.soil)?;
    let date = time::OffsetDateTime::now_utc()
        .format(&time::format_description::well_known::Rfc3339)
        .context("formatting today's date")?;
    let tuning = tune(&setup, "simulated Komatsu PC05-7 (excavator-sim)", &date)
        .context("tuning the simulated machine")?;
    if let Some(out) = &args.out {
        save_machine(&tuning.profile, out)?;
    }
    if args.json {
        return super::print_json(&TuneJson {
            profile: args.out.as_ref(),
            tuning: &tuning,
        });
    }
    println!(
        "tuned on the simulated PC05-7 ({} soil, seed {}): gain margin {GAIN_MARGIN}, phase margin {PHASE_MARGIN_DEG}°, observer poles at mode/{DOB_MODE_FACTOR}, eq (2.35) max {ILC_CONVERGENCE_MAX}",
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
