//! Frequency-domain view of the joint loop (sections 4.2.2 and 4.3): the linear
//! disturbance observer's transfer from the true to the estimated disturbance,
//!
//! `G_DOBu(s) = K_v L3 / (τ s³ + (L1 τ + 1) s² + (L2 τ + L1) s + K_v L3)`   (section 4.2.2)
//!
//! (K_v in rad/s/mA, so that the loop gain is consistent with L3 in mA/(rad·s)), whose
//! magnitude is Fig 4.14, and the sensitivity of the proportional joint controller,
//! `S = 1 / (1 + K P)` with `P(s) = K_v / (s (τ s + 1))` (eq 3.1 integrated to position)
//! and `K = K_p` of Table 4.1.
//!
//! [`dob_report`] condenses G_DOBu into the three numbers `excavator analyze dob` prints:
//! the −3 dB cut-off (the thesis: roll-off above about 8 rad/s, 15 rad/s for the boom,
//! Fig 4.14), the 2 % settling time of the step response (the thesis: about 0.5 s,
//! Fig 4.9) and stability, both of the continuous observer (Routh–Hurwitz on the
//! characteristic polynomial) and of its implementation at the 100 Hz control rate.

use nalgebra::Matrix3;
use serde::Serialize;

use super::lti::{FrequencyResponse, TransferFunction, log_grid};
use crate::CONTROL_PERIOD_S;
use crate::dob::{DOB_SUBSTEPS, Dob, DobLaw, LinearDobGains};
use crate::error::ParamError;
use crate::joint::{Joint, JointModel};

/// Proportional gains K_p of Table 4.1, mA/rad.
pub fn thesis_kp_ma_per_rad(joint: Joint) -> f64 {
    match joint {
        Joint::Boom => 157.0,
        Joint::Stick => 631.0,
        Joint::Bucket => 986.0,
    }
}

/// G_DOBu of section 4.2.2 (true disturbance → estimate, both mA).
pub fn dob_transfer(model: &JointModel, gains: &LinearDobGains) -> TransferFunction {
    TransferFunction {
        num: vec![model.kv_rad_per_s_per_ma * gains.l3_ma_per_rad_s],
        den: gains.characteristic(model).to_vec(),
    }
}

/// `S = 1/(1 + K_p P)` with `P = K_v/(s(τ s + 1))`:
/// `S(s) = (τ s² + s) / (τ s² + s + K_p K_v)`.
pub fn sensitivity_p_transfer(model: &JointModel, kp_ma_per_rad: f64) -> TransferFunction {
    TransferFunction {
        num: vec![model.tau_s, 1.0, 0.0],
        den: vec![model.tau_s, 1.0, kp_ma_per_rad * model.kv_rad_per_s_per_ma],
    }
}

/// |G_DOBu(jω)| and phase over `omega_rad_per_s` (Fig 4.14).
pub fn dob_frequency_response(
    model: &JointModel,
    gains: &LinearDobGains,
    omega_rad_per_s: &[f64],
) -> FrequencyResponse {
    dob_transfer(model, gains).frequency_response(omega_rad_per_s)
}

/// |S(jω)| and phase of the P-controlled joint over `omega_rad_per_s`.
pub fn sensitivity_p_response(
    model: &JointModel,
    kp_ma_per_rad: f64,
    omega_rad_per_s: &[f64],
) -> FrequencyResponse {
    sensitivity_p_transfer(model, kp_ma_per_rad).frequency_response(omega_rad_per_s)
}

/// Unit-step response of G_DOBu (exact ZOH discretisation, which is exact for a step),
/// sampled every `period_s` for `duration_s`, starting at t = 0.
pub fn dob_step_response(
    model: &JointModel,
    gains: &LinearDobGains,
    period_s: f64,
    duration_s: f64,
) -> Result<Vec<f64>, ParamError> {
    crate::error::positive("duration_s", duration_s)?;
    let sys = dob_transfer(model, gains).state_space().zoh(period_s)?;
    let steps = (duration_s / period_s).round() as usize + 1;
    Ok(sys.simulate(&vec![1.0; steps]))
}

/// Summary of the linear DOB of one joint (`excavator analyze dob --json`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DobReport {
    /// Highest frequency at which |G_DOBu(jω)| crosses 1/√2 (−3 dB) downwards, rad/s.
    /// Computed from the transfer function even when the observer is unstable (then it
    /// has no physical meaning).
    pub cutoff_rad_per_s: f64,
    /// Last time the unit-step response of G_DOBu is outside [0.98, 1.02], s.
    /// Infinite (JSON `null`) when the observer is unstable.
    pub settling_s: f64,
    /// Continuous observer stable (Routh–Hurwitz) and its 100 Hz implementation stable.
    pub stable: bool,
    /// Routh–Hurwitz verdict for the characteristic polynomial alone.
    pub continuous_stable: bool,
    /// Spectral radius of the observer error's transition matrix over one control
    /// period, as `Dob::step` integrates it (RK4, `DOB_SUBSTEPS` sub-steps at 10 ms).
    pub discrete_spectral_radius: f64,
}

/// Grid and tolerances of the cut-off search.
const CUTOFF_GRID_START_RAD_PER_S: f64 = 1e-3;
const CUTOFF_GRID_STOP_RAD_PER_S: f64 = 1e5;
const CUTOFF_GRID_POINTS: usize = 16_001;
/// Step of the settling simulation, s.
const SETTLING_STEP_S: f64 = 1e-3;
/// Settling band half-width (2 %).
const SETTLING_BAND: f64 = 0.02;

/// Cut-off, settling and stability of the linear DOB of `model` with `gains`.
pub fn dob_report(model: &JointModel, gains: &LinearDobGains) -> DobReport {
    let tf = dob_transfer(model, gains);
    let cutoff_rad_per_s = cutoff_rad_per_s(&tf);
    let continuous_stable = gains.is_stable(model);
    let discrete_spectral_radius = spectral_radius(&rk4_transition(
        model,
        gains,
        CONTROL_PERIOD_S,
        DOB_SUBSTEPS,
    ));
    let implementation_converges = discrete_spectral_radius < 1.0
        && dob_implementation_converges(model, gains, discrete_spectral_radius);
    let stable = continuous_stable && implementation_converges;
    let settling_s = if continuous_stable {
        settling_time_s(&tf).unwrap_or(f64::INFINITY)
    } else {
        f64::INFINITY
    };
    DobReport {
        cutoff_rad_per_s,
        settling_s,
        stable,
        continuous_stable,
        discrete_spectral_radius,
    }
}

/// The frequency where |G(jω)| last falls below 1/√2: scan a fine log grid for the
/// last point at or above the threshold, then bisect the bracketing interval.
/// Returns 0 if |G| never reaches 1/√2 on the grid.
fn cutoff_rad_per_s(tf: &TransferFunction) -> f64 {
    let threshold = std::f64::consts::FRAC_1_SQRT_2;
    let grid = log_grid(
        CUTOFF_GRID_START_RAD_PER_S,
        CUTOFF_GRID_STOP_RAD_PER_S,
        CUTOFF_GRID_POINTS,
    )
    .expect("constant grid bounds are valid");
    let above = |w: f64| tf.at_omega(w).norm() >= threshold;
    let Some(last) = grid.iter().rposition(|&w| above(w)) else {
        return 0.0;
    };
    if last + 1 == grid.len() {
        return grid[last];
    }
    let (mut lo, mut hi) = (grid[last], grid[last + 1]);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if above(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// 2 % settling time of the unit-step response (continuous system simulated exactly at
/// 1 ms). The horizon is twenty time constants of the slowest pole (at least 5 s, at
/// most 600 s); the crossing back into the band is linearly interpolated. `None` if the
/// response has not settled by the end of the horizon.
fn settling_time_s(tf: &TransferFunction) -> Option<f64> {
    let ss = tf.state_space();
    let slowest = ss
        .poles()
        .iter()
        .map(|p| -p.re)
        .fold(f64::INFINITY, f64::min);
    if slowest.is_nan() || slowest <= 0.0 {
        return None;
    }
    let duration_s = (20.0 / slowest).clamp(5.0, 600.0);
    let sys = ss.zoh(SETTLING_STEP_S).ok()?;
    let steps = (duration_s / SETTLING_STEP_S).round() as usize + 1;
    let y = sys.simulate(&vec![1.0; steps]);
    let outside = |v: f64| (v - 1.0).abs() > SETTLING_BAND;
    let last = y.iter().rposition(|&v| outside(v))?;
    if last + 1 >= y.len() || y[y.len() - 200..].iter().any(|&v| outside(v)) {
        return None;
    }
    // Interpolate the crossing of the band edge between samples last and last + 1.
    let (y0, y1) = (y[last], y[last + 1]);
    let edge = if y0 > 1.0 {
        1.0 + SETTLING_BAND
    } else {
        1.0 - SETTLING_BAND
    };
    let frac = if (y1 - y0).abs() > 0.0 {
        ((edge - y0) / (y1 - y0)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    Some((last as f64 + frac) * SETTLING_STEP_S)
}

/// Continuous error dynamics of the linear observer of eq (4.9), state
/// (position, velocity, disturbance) estimate errors: `ė = A_obs e` with
/// `A_obs = [[−L1, 1, 0], [−L2, −1/τ, K_v/τ], [−L3, 0, 0]]`.
fn observer_matrix(model: &JointModel, gains: &LinearDobGains) -> Matrix3<f64> {
    let tau = model.tau_s;
    Matrix3::new(
        -gains.l1_per_s,
        1.0,
        0.0,
        -gains.l2_per_s2,
        -1.0 / tau,
        model.kv_rad_per_s_per_ma / tau,
        -gains.l3_ma_per_rad_s,
        0.0,
        0.0,
    )
}

/// Transition matrix of `substeps` classical RK4 steps over `period_s` of a linear
/// system `ẋ = A x` — what `Dob::step` does for the linear law: per sub-step
/// `I + hA + (hA)²/2 + (hA)³/6 + (hA)⁴/24`.
fn rk4_transition(
    model: &JointModel,
    gains: &LinearDobGains,
    period_s: f64,
    substeps: usize,
) -> Matrix3<f64> {
    let h = period_s / substeps as f64;
    let ha = observer_matrix(model, gains) * h;
    let ha2 = ha * ha;
    let ha3 = ha2 * ha;
    let ha4 = ha3 * ha;
    let step = Matrix3::identity() + ha + ha2 / 2.0 + ha3 / 6.0 + ha4 / 24.0;
    (0..substeps).fold(Matrix3::identity(), |acc, _| step * acc)
}

fn spectral_radius(m: &Matrix3<f64>) -> f64 {
    m.complex_eigenvalues()
        .iter()
        .map(|l| l.norm())
        .fold(0.0, f64::max)
}

/// Cross-check on the real implementation: start `Dob` (linear law, 10 ms periods) with
/// a 1 rad position-estimate error while the joint sits at 0 with no command and no
/// disturbance, and check that the estimate's transient dies out (last 10 samples below
/// 10⁻³ of the peak). This is the homogeneous error response `Φᵏ e₀` of the code that
/// actually runs. The horizon is what the spectral radius `rho` needs to shrink errors by
/// 10⁻⁶ (200 to 10⁵ steps).
fn dob_implementation_converges(model: &JointModel, gains: &LinearDobGains, rho: f64) -> bool {
    let Ok(mut dob) = Dob::new(*model, DobLaw::Linear(*gains)) else {
        return false;
    };
    let steps = ((1e-6f64).ln() / rho.ln()).ceil().clamp(200.0, 1e5) as usize;
    dob.reset(1.0);
    let mut peak: f64 = 0.0;
    let mut tail: f64 = 0.0;
    for k in 0..steps {
        let estimate = dob.step(0.0, 0.0, CONTROL_PERIOD_S);
        if !estimate.is_finite() {
            return false;
        }
        peak = peak.max(estimate.abs());
        if k + 10 >= steps {
            tail = tail.max(estimate.abs());
        }
    }
    peak > 0.0 && tail < 1e-3 * peak
}
