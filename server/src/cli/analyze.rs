//! `excavator analyze …`: the observer's frequency/step figures (Fig 4.9, 4.14) and the
//! noisy-channel example of section 2.2.3 (Table 2.1).

use std::collections::BTreeMap;

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use control_core::Joint;
use control_core::analysis::{self, NoisyChannelParams};

use super::sim::MachineArg;
use control_core::profile::THESIS_PROFILE;

#[derive(Debug, Args)]
pub struct AnalyzeArgs {
    #[command(subcommand)]
    what: Analysis,
}

#[derive(Debug, Subcommand)]
enum Analysis {
    /// The linear observer of Table 4.2 per joint: -3 dB cut-off of d̂/d, 2 % settling
    /// time of a unit step, stability at 100 Hz.
    Dob {
        /// Print JSON: {"boom": {"cutoff_rad_per_s", "settling_s", "stable"}, ...}.
        #[arg(long)]
        json: bool,
        /// Use K_v in deg/s/mA as printed in Table 3.1 (shows why the conversion matters).
        #[arg(long)]
        kv_in_degrees: bool,
        #[command(flatten)]
        machine: MachineArg,
    },
    /// The noisy-channel example of eq (2.24): attenuation of the sensitivity-like
    /// function against the channel-capacity bound, in Table 2.1's units and sign.
    NoisyChannel {
        /// Variance of the preview channel noise σ_n² (Table 2.1: 0.001, 0.01, 0.1).
        #[arg(long)]
        channel_noise_var: f64,
        /// Variance of the actuator noise (Table 2.1 s4: 0.25).
        #[arg(long, default_value_t = 0.0)]
        actuator_noise_var: f64,
        /// Variance of the disturbance σ_d² (not stated in the thesis; inferred).
        #[arg(long)]
        disturbance_var: Option<f64>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print JSON: {"attenuation": f, "bound": f}.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(args: AnalyzeArgs) -> anyhow::Result<()> {
    match args.what {
        Analysis::Dob {
            json,
            kv_in_degrees,
            machine,
        } => {
            // The profile's linear observer (eq 4.9) on its model; `thesis`: Table 4.2.
            let profile = machine.load(THESIS_PROFILE)?;
            let mut reports = BTreeMap::new();
            for joint in Joint::ALL {
                let p = profile.joints.get(joint);
                let mut model = p.model;
                if kv_in_degrees {
                    model.kv_rad_per_s_per_ma =
                        control_core::joint::rad_to_deg(model.kv_rad_per_s_per_ma);
                }
                let report = analysis::dob_report(&model, &p.linear_dob);
                reports.insert(joint.name(), report);
            }
            if json {
                return super::print_json(&reports);
            }
            println!(
                "{:<8} {:>18} {:>11} {:>7}",
                "joint", "cut-off (rad/s)", "settling (s)", "stable"
            );
            for joint in Joint::ALL {
                let r = &reports[joint.name()];
                println!(
                    "{:<8} {:>18.2} {:>11.3} {:>7}",
                    joint.name(),
                    r.cutoff_rad_per_s,
                    r.settling_s,
                    r.stable
                );
            }
            Ok(())
        }
        Analysis::NoisyChannel {
            channel_noise_var,
            actuator_noise_var,
            disturbance_var,
            seed,
            json,
        } => {
            if !(channel_noise_var.is_finite() && channel_noise_var > 0.0) {
                bail!("--channel-noise-var must be a positive number, got {channel_noise_var}");
            }
            let mut params = NoisyChannelParams {
                channel_noise_var,
                actuator_noise_var,
                seed,
                ..NoisyChannelParams::default()
            };
            if let Some(v) = disturbance_var {
                params.disturbance_var = v;
            }
            let result = analysis::noisy_channel(&params).context("noisy-channel example")?;
            if json {
                return super::print_json(&result);
            }
            println!(
                "attenuation {:.2} bits/message, bound (2π C_p) {:.2} bits/message",
                result.attenuation, result.bound
            );
            Ok(())
        }
    }
}
