//! The remote-preview example of section 2.2.3 ("Attenuation with a Noisy Channel",
//! eq 2.24–2.26, Fig 2.14, Table 2.1).
//!
//! Loop of Fig 2.12 with `P(s) = 25 / ((s² + 7 s + 25)(0.01 s + 1))` and `K(s) = −4`
//! (eq 2.24). The disturbance `d` is white Gaussian with variance σ_d²; the remote
//! preview system transmits it through an additive white Gaussian channel,
//! `r = d + n`, Var(n) = σ_n²; the controller uses the preview ideally,
//! `u_preview = −r`; optional actuator noise `a` (variance σ_a²) is added at the plant
//! input. The plant input is therefore
//!
//! `e = d + u_preview + a + K y = −n + a − 4 y`,   `y = P e`,
//!
//! i.e. `e = S (a − n)` with `S = 1/(1 + 4P)`. P is discretised exactly (zero-order
//! hold) at [`DEFAULT_SAMPLE_PERIOD_S`] = 0.01 s. Because the discrete loop gain is
//! strictly proper and stable, the Bode integral of S is zero (eq 2.4) for any sample
//! time, so the attenuation depends on the sample time only through estimation noise.
//!
//! # Units and sign of Table 2.1 (what reproduces the printed numbers)
//! - **bound** `= 2π log2(1 + σ_d²/σ_n²)` — 2π times log2(1 + SNR), *without* the ½ of
//!   eq (2.26); that is `2 · 2π C_p`.
//! - **attenuation** `= −∫_{−π}^{π} log2(F_e(ω)/F_d(ω)) dω` — base-2 log of the PSD
//!   ratio (not of its square root, S_de of eq 2.22), sign flipped so that it is
//!   positive; that is `−2 ∫ log2|S_de| dω`.
//!
//! Both columns are thus twice the two sides of eq (2.25), so the inequality and the
//! attenuation/bound ratios are unchanged. In the ideal case (σ_a² = 0) the
//! attenuation is `2π log2(σ_d²/σ_n²)`, just under the bound `2π log2(1 + σ_d²/σ_n²)`.
//!
//! # The disturbance variance (not stated in the thesis)
//! Inverting the bound column, `σ_d² = σ_n² (2^{bound/2π} − 1)`, with the ±0.005
//! rounding of the printed values: s1 gives σ_d² ∈ [2.2335, 2.2360], s2
//! [2.2349, 2.2374], s3 2.110 and s4 2.172. s1 and s2 agree within rounding on
//! [2.2349, 2.2360]; s3 and s4 disagree with them (and with each other, though they
//! share σ_n²) by more than rounding, which suggests the thesis used the sample variance
//! of each run's realisation. We take the midpoint of the s1 ∩ s2 interval,
//! [`DEFAULT_DISTURBANCE_VAR`] = 2.2355, for every row; s3 and s4's printed bounds are then
//! reproduced within 1.8 % and 0.9 %.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

use super::lti::TransferFunction;
use super::sensitivity::attenuation_vs_bound;
use crate::error::{ParamError, non_negative, positive};

/// σ_d² inferred from Table 2.1 rows s1 and s2 (see module doc).
pub const DEFAULT_DISTURBANCE_VAR: f64 = 2.2355;
/// Sample time of the ZOH discretisation of eq (2.24), s: the control period.
pub const DEFAULT_SAMPLE_PERIOD_S: f64 = crate::CONTROL_PERIOD_S;
/// Default simulation length, samples (655 s at 100 Hz).
pub const DEFAULT_SAMPLES: usize = 1 << 16;
/// Default Welch segment length.
pub const DEFAULT_NPERSEG: usize = 256;
/// Feedback gain K of eq (2.24).
pub const CONTROLLER_GAIN: f64 = -4.0;

/// Parameters of one run of the noisy-channel example.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NoisyChannelParams {
    /// σ_n², variance of the channel noise n in r = d + n (> 0).
    pub channel_noise_var: f64,
    /// σ_a², variance of the noise added at the plant input (≥ 0).
    pub actuator_noise_var: f64,
    /// σ_d², variance of the white disturbance (> 0).
    pub disturbance_var: f64,
    /// Seed of the ChaCha8 generator (d, n, a are drawn in that order each sample).
    pub seed: u64,
    /// Simulated samples (≥ nperseg).
    pub samples: usize,
    /// Sample time of the discretised loop, s.
    pub sample_period_s: f64,
    /// Welch segment length for F_e and F_d.
    pub nperseg: usize,
}

impl Default for NoisyChannelParams {
    /// Row s3 of Table 2.1 with the default σ_d², seed 1.
    fn default() -> Self {
        Self {
            channel_noise_var: 0.1,
            actuator_noise_var: 0.0,
            disturbance_var: DEFAULT_DISTURBANCE_VAR,
            seed: 1,
            samples: DEFAULT_SAMPLES,
            sample_period_s: DEFAULT_SAMPLE_PERIOD_S,
            nperseg: DEFAULT_NPERSEG,
        }
    }
}

impl NoisyChannelParams {
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("channel_noise_var", self.channel_noise_var)?;
        non_negative("actuator_noise_var", self.actuator_noise_var)?;
        positive("disturbance_var", self.disturbance_var)?;
        positive("sample_period_s", self.sample_period_s)?;
        crate::error::min_len("samples", self.samples, self.nperseg.max(2))?;
        Ok(())
    }
}

/// The simulated rows of Table 2.1 (s0 is "no preview": attenuation and bound 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Table21Row {
    S1,
    S2,
    S3,
    S4,
}

impl Table21Row {
    pub const ALL: [Table21Row; 4] = [
        Table21Row::S1,
        Table21Row::S2,
        Table21Row::S3,
        Table21Row::S4,
    ];

    /// (σ_n², σ_a²) of the row.
    pub fn noise_vars(self) -> (f64, f64) {
        match self {
            Table21Row::S1 => (0.001, 0.0),
            Table21Row::S2 => (0.01, 0.0),
            Table21Row::S3 => (0.1, 0.0),
            Table21Row::S4 => (0.1, 0.25),
        }
    }

    /// Default parameters for the row.
    pub fn params(self) -> NoisyChannelParams {
        let (channel_noise_var, actuator_noise_var) = self.noise_vars();
        NoisyChannelParams {
            channel_noise_var,
            actuator_noise_var,
            ..NoisyChannelParams::default()
        }
    }

    /// The thesis's (attenuation, bound), Table 2.1.
    pub fn thesis(self) -> (f64, f64) {
        match self {
            Table21Row::S1 => (69.35, 69.91),
            Table21Row::S2 => (48.09, 49.08),
            Table21Row::S3 => (27.57, 28.06),
            Table21Row::S4 => (13.08, 28.31),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Table21Row::S1 => "s1",
            Table21Row::S2 => "s2",
            Table21Row::S3 => "s3",
            Table21Row::S4 => "s4",
        }
    }
}

/// One row of Table 2.1, in the table's units and sign (module doc).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NoisyChannelResult {
    /// `−∫_{−π}^{π} log2(F_e/F_d) dω` from the simulated e and d.
    pub attenuation: f64,
    /// `2π log2(1 + σ_d²/σ_n²)` from the nominal variances (eq 2.26 without its ½).
    pub bound: f64,
    /// The same bound estimated from the simulated signals with the ILC-channel
    /// capacity of eq (6.2) (r as the prediction of d), in Table 2.1 units: a check
    /// that eq (6.2) reduces to eq (2.26) for a white channel.
    pub bound_from_psd: f64,
}

/// Runs the example of section 2.2.3 (see module doc). Deterministic for a seed.
///
/// Errors: non-finite or negative variances, zero channel noise or disturbance
/// variance, non-positive sample time, fewer samples than a Welch segment.
pub fn noisy_channel(p: &NoisyChannelParams) -> Result<NoisyChannelResult, ParamError> {
    p.validate()?;
    // Eq (2.24): P(s) = 25 / ((s² + 7s + 25)(0.01 s + 1)).
    let plant = TransferFunction::new(vec![25.0], vec![0.01, 1.0 + 0.07, 7.0 + 0.25, 25.0])?;
    let sys = plant.state_space().zoh(p.sample_period_s)?;
    let n_states = sys.phi.nrows();
    // Plain arrays for the inner loop (3 states).
    let phi: Vec<f64> = (0..n_states * n_states)
        .map(|k| sys.phi[(k / n_states, k % n_states)])
        .collect();
    let gamma: Vec<f64> = sys.gamma.iter().copied().collect();
    let c: Vec<f64> = sys.c.iter().copied().collect();

    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    let (sd, sn, sa) = (
        p.disturbance_var.sqrt(),
        p.channel_noise_var.sqrt(),
        p.actuator_noise_var.sqrt(),
    );
    let mut d = Vec::with_capacity(p.samples);
    let mut r = Vec::with_capacity(p.samples);
    let mut e = Vec::with_capacity(p.samples);
    let mut x = vec![0.0; n_states];
    let mut next = vec![0.0; n_states];
    for _ in 0..p.samples {
        let dk = sd * Distribution::<f64>::sample(&StandardNormal, &mut rng);
        let nk = sn * Distribution::<f64>::sample(&StandardNormal, &mut rng);
        let ak = sa * Distribution::<f64>::sample(&StandardNormal, &mut rng);
        let rk = dk + nk;
        // y = C x (ZOH of a strictly proper plant has no feedthrough).
        let y: f64 = c.iter().zip(&x).map(|(ci, xi)| ci * xi).sum();
        let ek = dk - rk + ak + CONTROLLER_GAIN * y;
        for i in 0..n_states {
            next[i] = gamma[i] * ek
                + (0..n_states)
                    .map(|j| phi[i * n_states + j] * x[j])
                    .sum::<f64>();
        }
        std::mem::swap(&mut x, &mut next);
        d.push(dk);
        r.push(rk);
        e.push(ek);
    }
    let fs_hz = 1.0 / p.sample_period_s;
    let report = attenuation_vs_bound(&d, &r, &e, fs_hz, p.nperseg)?;
    Ok(NoisyChannelResult {
        attenuation: -2.0 * report.attenuation_bits_per_message,
        bound: 2.0 * PI * (1.0 + p.disturbance_var / p.channel_noise_var).log2(),
        bound_from_psd: -2.0 * report.lower_bound_bits_per_message,
    })
}
