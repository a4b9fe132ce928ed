//! The 1D tillage benchmark of thesis section 5.3 (Fig 5.7, Table 5.1, Fig 5.8,
//! Table 5.2): a tool dragged 3 m through a "stiction field", one pass per depth row,
//! under the five controllers PD, PID, PD-DOB, PD-ILC and PD-DOB-ILC.
//!
//! # Scenario (Fig 5.7 a)
//! One pass (iteration) moves the tool from 0 to 3 m in x; the next pass is one row
//! deeper (the tool is locked at depth `y = pass index`). The horizontal disturbance is
//! the stiction field of eq (5.18), `d = −sgn(ẋ)·d_stiction(x, y)`; at rest the tool
//! sticks while the applied force is below `d_stiction` (Karnopp's stiction model, so
//! `sgn(0)` is well defined: the field holds the tool instead of chattering).
//!
//! # Fields
//! White noise N(0, 1) on a grid of 1 cm cells × one row per pass, drawn once per seed
//! from a [`ChaCha8Rng`] (the thesis convolves "a two-dimensional matrix" of normal
//! values: every field of a sweep filters the same matrix, so neighbouring cells of the
//! Fig 5.8 grid differ by their kernel only), convolved with a separable 2D Gaussian of
//! widths σ_x (m, along the pass) and σ_y (passes, across passes), truncated at 3σ.
//! Small widths: noise; large σ_x: smooth within a pass (high *reactability*); large σ_y:
//! smooth between passes (high *predictability*). The filtered field `f` is normalised
//! to `z = (f − mean f) / sd₀`: the mean is taken over the cells the passes visit, so
//! every field has exactly the same mean stiction, and `sd₀ = (Σ kx² · Σ ky²)^½` is the
//! standard deviation filtered unit white noise has *in expectation* (dividing by the
//! sample deviation instead would blow up the little variation a very smooth field shows
//! inside the 10-pass × 3 m window, and make predictability depend on σ_x). Then
//! `d_stiction = scale · max(0, 1 + variation · z)`.
//!
//! **Calibration.** `stiction_scale_n` is the one free calibration: the thesis gives no
//! force magnitude, only the PD result of 7.2–8.3 cm RMS (Fig 5.8 f). The PD error is
//! dominated by the mean stiction over the static stiffness K_p, so
//! `scale ≈ 0.078 m · 2567 N/m`: 200 N puts the PD error at 7.5–8.0 cm over the full
//! sweep. `variation` = 1/3 (±3σ of the field spans 0 … 2·scale, the grey-scale range
//! of Fig 5.7) is a normalisation choice, not tuned to any controller result.
//!
//! # Timing and the other choices
//! The thesis leaves these open; they are fixed here, once, for every controller:
//! - Pass: 0 → 3 m in 10 s, raised-cosine acceleration over the first and last second,
//!   1/3 m/s between; 100 Hz control (1001 samples of motion per pass, the same every
//!   iteration), then 0.5 s held at 3 m so that the record ends with the tool still
//!   (`settle_s`, 50 samples, see ILC below; not in the metric); plant integrated
//!   exactly (matrix exponential) over 2 sub-steps per period with the stiction
//!   re-evaluated at each (1.7 mm of travel, under a tenth of the narrowest kernel; the
//!   ranges agree with 10 sub-steps to 0.01 cm).
//! - PID: K_i = 16 000 N/(m·s). Section 5.3 raises K_i for a fast response to a step
//!   disturbance, bounded by the compliance. Here the Routh bound is 62 500 (see
//!   [`pid_integral_gain_bound`]); the integral of the absolute error after a 200 N step
//!   falls steeply up to about 16 000 and reaches its minimum (2.5 % lower) near
//!   24 000, where the undershoot has grown to 60 % of the peak. Anti-windup threshold
//!   u_tres of eq (4.5): 400 N, the largest stiction a field reaches at +3σ ("the
//!   maximum actuator output" the task needs; there is no actuator saturation, the
//!   thesis implies none for this simulation).
//! - Model P̂ of the controllers: [`TillageConfig::model`], the first-order lag of eq
//!   (3.1) with the plant's static gain and mean delay (K_v = ω_f/k = 0.8 mm/s per N,
//!   τ = m ω_f/k = 0.04 s); it leaves out the compliance mode.
//! - DOB: the linear observer of eq (4.9) on P̂, its three error poles at −15 rad/s
//!   ([`TillageConfig::dob_gains`]), which settles a step estimate within 2 % in 0.55 s
//!   on this plant: the thesis's observers settle in about 0.5 s (Fig 4.9, section 4.3).
//! - ILC: the 2nd-order zero-phase 3 Hz Butterworth Q-filter of section 5.4.2 (the
//!   product's default, `QFilter::default()`). Q = 1 (Assumption 5.1) is for an ideal
//!   inverse; with P̂ the estimate is wrong near the compliance mode (25 rad/s, 4 Hz),
//!   and without the filter that error grows from pass to pass (Remark 1): on each of
//!   the 31 high-predictability fields (σ_y ≥ 8 passes) of 100 spread over the grid,
//!   PD-DOB-ILC's pass 10 is over 1.5 times its best pass (with the filter: none).
//!   `q_filter_cutoff_hz: None` gives Q = 1.
//! - Force loop ω_f = 25 rad/s (see Plant).
//!
//! # Plant (Fig 5.7 a)
//! A tool of mass m = 50 kg pulled by a hydraulic actuator through a series spring (the
//! actuator compliance) of stiffness `k = m·(25 rad/s)²` = 31 250 N/m: with the rod held,
//! spring and tool ring at 25 rad/s. The rod is flow-controlled (a velocity source, as
//! the excavator's servo-valves are): `ẋ_rod = ẋ_ref + ω_f (F_demand − F_spring)/k`, a
//! force loop on the measured spring force with gain ω_f. With `F = k (x_rod − x)`:
//!
//! ```text
//!   m ẍ = F + d,    Ḟ = k ẋ_ref − k ẋ + ω_f (F_demand − F)
//! ```
//!
//! The controllers' outputs are forces (N), so the thesis's gains K_p = 2567 N/m and
//! K_d = 70 N·s/m apply as printed, and the static stiffness against a constant force
//! is exactly K_p. The compliance is what bounds the gains (section 5.3): the PD closed
//! loop `m s³ + m ω_f s² + (k + ω_f K_d) s + ω_f K_p` needs `K_p < k + ω_f K_d`, and the
//! integral gain of the PID is bounded the same way (Routh on the quartic). ω_f is a
//! design value of the actuator (25 rad/s: the force loop as fast as the compliance
//! mode, which it damps to ζ = 0.5). Because the rod is fed the *reference* velocity, a
//! deviation of the tool from it compresses the spring: below ω_f the actuator adds a
//! damping of k/ω_f = 1250 N·s/m, the velocity-source behaviour of a flow-controlled
//! cylinder that the thesis's derivative action "emulates".
//!
//! Under Assumption 4.1 (ideal feedforward reference compensation) the reference is
//! followed exactly in the absence of disturbance, so the simulation integrates only the
//! *deviations* from the reference (δx, δv, δF), which only the disturbance drives: no
//! controller ever sees a reference error. The stiction is evaluated at the true
//! position and velocity `x_ref + δx`, `ẋ_ref + δv`.
//!
//! # Controllers (Table 5.1)
//! The benchmark runs the product's code: each controller is control-core's per-joint law
//! ([`JointController`], the one [`control_core::controller::ArmController`] runs three
//! of) and its ILC update ([`control_core::ilc::disturbance_estimate`]), in N on m where
//! the arm has mA on rad. What differs from the arm is parameters: the derivative gain
//! K_d that makes P the PD (section 5.3: it emulates the flow-control valves), no output
//! limit, and the model P̂ and gains above. All output a force demand deviation (N), at
//! 100 Hz, held between ticks ([`TillageController::kind`] names the arm's controller):
//! - **PD** (P): `K_p e + K_d ė` (e = −δx, ė = −δv).
//! - **PID** (PI): PD plus the conditionally frozen integrator of eq (4.5).
//! - **PD-DOB** (P-DOB): PD minus the estimate d̂ of the observer of eq (4.9) on P̂,
//!   measuring position, fed the demand it sent.
//! - **PD-ILC** (P-ILC): PD minus the prediction u_j learned from the previous pass.
//! - **PD-DOB-ILC** (P-DOB-ILC): Fig 5.2 wiring: the DOB is fed the demand *plus* the
//!   ILC prediction (what the feedback side alone asked for), so it estimates only the
//!   prediction error `d − u_j` and never fights the prediction.
//!
//! The ILC update is eq (5.1) as the product runs it: from the pass's measured δx and the
//! demand v it sent, `u_{j+1} = Q (P̂⁻¹ y_j − v_j)`, the disturbance referred to the
//! demand (Assumption 5.1 does not hold: P̂ is not the plant, Remark 2). The inverse
//! takes the tool at rest beyond the record; a record that stopped at the end of the
//! motion would leave the last demands' effect (the spring and force loop lag them by
//! tens of ms) out of it, and PD-DOB-ILC's prediction grows at the end of the pass from
//! pass to pass, hence the settle. It is reset to zero for every new field.
//!
//! # Metric
//! The RMS tracking error of a controller on a field is the RMS of the x error over the
//! motion of passes 2 … N (the settle left out), i.e. every pass that runs with a
//! prediction learned from the previous one (with N = 1, pass 1). Pass 1 of PD-ILC *is*
//! PD and pass 1 of PD-DOB-ILC is PD-DOB; including it would cap PD-ILC's best case at
//! √(1/N) of the PD error, while the thesis reports PD-ILC's best case better than
//! PD-DOB's (Fig 5.8 f).
//!
//! Pure and IO-free; no threads (the CLI parallelises over fields).

use nalgebra::{Matrix3, Matrix5, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use control_core::JointModel;
use control_core::controller::{ControllerKind, JointController, JointGains, JointInput};
use control_core::dob::{DobLaw, LinearDobGains};
use control_core::error::{ParamError, finite, non_negative, positive};
use control_core::ilc::{QFilter, disturbance_estimate};

/// Tool mass of section 5.3, kg.
pub const TOOL_MASS_KG: f64 = 50.0;
/// Natural frequency of the actuator compliance with the tool mass (section 5.3), rad/s.
pub const COMPLIANCE_RAD_PER_S: f64 = 25.0;
/// Proportional gain of the basic PD controller (section 5.3), N/m.
pub const THESIS_KP_N_PER_M: f64 = 2567.0;
/// Derivative gain of the basic PD controller (section 5.3), N·s/m.
pub const THESIS_KD_N_S_PER_M: f64 = 70.0;
/// Number of disturbance fields of the thesis's sweep (section 5.3).
pub const THESIS_FIELD_COUNT: usize = 4112;
/// Iterations (passes) per field in the thesis (section 5.3).
pub const THESIS_ITERATIONS: usize = 10;

/// Below this speed the tool counts as at rest for the stiction model, m/s.
const REST_SPEED_M_PER_S: f64 = 1e-6;

/// The controllers of Table 5.1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TillageController {
    Pd,
    Pid,
    PdDob,
    PdIlc,
    PdDobIlc,
}

impl TillageController {
    /// All five, in the order of Table 5.1 and Fig 5.8 (a)–(e).
    pub const ALL: [TillageController; 5] = [
        TillageController::Pd,
        TillageController::Pid,
        TillageController::PdDob,
        TillageController::PdIlc,
        TillageController::PdDobIlc,
    ];

    /// The name used in the CLI's JSON (`"pd"`, `"pid"`, `"pd-dob"`, `"pd-ilc"`,
    /// `"pd-dob-ilc"`).
    pub fn name(self) -> &'static str {
        match self {
            TillageController::Pd => "pd",
            TillageController::Pid => "pid",
            TillageController::PdDob => "pd-dob",
            TillageController::PdIlc => "pd-ilc",
            TillageController::PdDobIlc => "pd-dob-ilc",
        }
    }

    /// The label of Table 5.1 ("PD-DOB-ILC", …).
    pub fn label(self) -> &'static str {
        match self {
            TillageController::Pd => "PD",
            TillageController::Pid => "PID",
            TillageController::PdDob => "PD-DOB",
            TillageController::PdIlc => "PD-ILC",
            TillageController::PdDobIlc => "PD-DOB-ILC",
        }
    }

    /// Index into [`TillageController::ALL`] (and into [`FieldResult::rms_m`]).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The arm's controller this one is with derivative action added (section 5.3): PD
    /// is P, PID is PI, and so on. The benchmark runs that controller's law.
    pub fn kind(self) -> ControllerKind {
        match self {
            TillageController::Pd => ControllerKind::P,
            TillageController::Pid => ControllerKind::Pi,
            TillageController::PdDob => ControllerKind::PDob,
            TillageController::PdIlc => ControllerKind::PIlc,
            TillageController::PdDobIlc => ControllerKind::PDobIlc,
        }
    }

    pub fn uses_dob(self) -> bool {
        self.kind().uses_dob()
    }

    pub fn uses_ilc(self) -> bool {
        self.kind().uses_ilc()
    }
}

/// Every parameter of the benchmark. [`TillageConfig::thesis`] is section 5.3 plus the
/// documented choices of this module.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TillageConfig {
    /// Tool mass, kg.
    pub tool_mass_kg: f64,
    /// Natural frequency of the series spring with the tool mass, rad/s (k = m ω²).
    pub compliance_rad_per_s: f64,
    /// Gain of the actuator's force loop ω_f, rad/s.
    pub force_loop_rad_per_s: f64,
    /// K_p, N/m.
    pub kp_n_per_m: f64,
    /// K_d, N·s/m.
    pub kd_n_s_per_m: f64,
    /// K_i of the PID, N/(m·s).
    pub ki_n_per_m_s: f64,
    /// u_tres of the conditionally frozen integrator, eq (4.5), N.
    pub anti_windup_threshold_n: f64,
    /// The three error poles of the linear observer (eq 4.9) on the model P̂ sit at
    /// −this, rad/s.
    pub dob_pole_rad_per_s: f64,
    /// Cut-off of the 2nd-order zero-phase Butterworth Q-filter of the ILC (eq 5.1), Hz;
    /// `None` for Q = 1.
    pub q_filter_cutoff_hz: Option<f64>,
    /// Stiction scale (mean d_stiction), N: the one free calibration.
    pub stiction_scale_n: f64,
    /// Relative standard deviation of d_stiction (1/3: ±3σ spans 0 … 2·scale).
    pub stiction_variation: f64,
    /// Length of a pass, m.
    pub pass_length_m: f64,
    /// Duration of a pass, s.
    pub pass_duration_s: f64,
    /// Duration of the raised-cosine acceleration (and deceleration) of the reference, s.
    pub ramp_s: f64,
    /// After the motion the reference holds at the end of the pass this long, s: the
    /// tool settles and the pass's record ends still, as the ILC update of eq (5.1)
    /// assumes of a pass (its inverse takes the plant at rest beyond the record). Not
    /// part of the metric, which is the motion's.
    pub settle_s: f64,
    /// Control period, s.
    pub period_s: f64,
    /// Plant integration sub-steps per control period.
    pub substeps: usize,
    /// Field cell size along x, m.
    pub cell_m: f64,
    /// Passes (iterations) per field.
    pub iterations: usize,
}

impl TillageConfig {
    /// Section 5.3: 50 kg, 25 rad/s compliance, K_p = 2567, K_d = 70, 10 iterations of a
    /// 3 m pass, with the choices documented on the module (10 s pass with 1 s ramps,
    /// 100 Hz, stiction scale 200 N, K_i, DOB poles, ω_f).
    pub fn thesis() -> Self {
        Self {
            tool_mass_kg: TOOL_MASS_KG,
            compliance_rad_per_s: COMPLIANCE_RAD_PER_S,
            force_loop_rad_per_s: 25.0,
            kp_n_per_m: THESIS_KP_N_PER_M,
            kd_n_s_per_m: THESIS_KD_N_S_PER_M,
            ki_n_per_m_s: 16_000.0,
            anti_windup_threshold_n: 400.0,
            dob_pole_rad_per_s: 15.0,
            q_filter_cutoff_hz: Some(3.0),
            stiction_scale_n: 200.0,
            stiction_variation: 1.0 / 3.0,
            pass_length_m: 3.0,
            pass_duration_s: 10.0,
            ramp_s: 1.0,
            settle_s: 0.5,
            period_s: control_core::CONTROL_PERIOD_S,
            substeps: 2,
            cell_m: 0.01,
            iterations: THESIS_ITERATIONS,
        }
    }

    /// The controllers' model P̂ of the tool in free motion (eq 3.1 read in N and m):
    /// force demand to tool velocity as a first-order lag `K_v / (τ s + 1)`. The plant's
    /// is `ω_f / (m s² + m ω_f s + k)` = `(ω_f/k) / ((m/k) s² + (m ω_f/k) s + 1)`: the lag
    /// keeps its static gain, `K_v = ω_f / k` (m/s per N), and its mean delay,
    /// `τ = m ω_f / k` (0.04 s), and drops the compliance mode — the same kind of model
    /// error the arm's first-order joint models make. The field names of [`JointModel`]
    /// say rad/s per mA: here read m/s per N.
    pub fn model(&self) -> JointModel {
        let k = self.spring_n_per_m();
        JointModel {
            kv_rad_per_s_per_ma: self.force_loop_rad_per_s / k,
            tau_s: self.tool_mass_kg * self.force_loop_rad_per_s / k,
        }
    }

    /// Gains of the linear observer of eq (4.9) on [`TillageConfig::model`] with its
    /// three error poles at `−dob_pole_rad_per_s`: the error polynomial
    /// `τ s³ + (L1 τ + 1) s² + (L2 τ + L1) s + K_v L3` set to `τ (s + p)³`.
    /// L1 is positive only for `p > 1/(3τ)`; validation refuses slower poles.
    pub fn dob_gains(&self) -> LinearDobGains {
        let JointModel {
            kv_rad_per_s_per_ma: kv,
            tau_s: tau,
        } = self.model();
        let p = self.dob_pole_rad_per_s;
        let l1 = 3.0 * p - 1.0 / tau;
        LinearDobGains {
            l1_per_s: l1,
            l2_per_s2: 3.0 * p * p - l1 / tau,
            l3_ma_per_rad_s: p * p * p * tau / kv,
        }
    }

    /// The Q-filter of the ILC update (eq 5.1).
    pub fn q_filter(&self) -> QFilter {
        match self.q_filter_cutoff_hz {
            Some(cutoff_hz) => QFilter::Butterworth {
                order: 2,
                cutoff_hz,
                gain: 1.0,
            },
            None => QFilter::Identity,
        }
    }

    /// The law of `controller` as control-core runs it: K_p, K_d, the K_i and u_tres of
    /// eq (4.5), the observer of [`TillageConfig::dob_gains`] on [`TillageConfig::model`],
    /// no output limit (the benchmark's actuator does not saturate).
    pub fn joint_controller(
        &self,
        controller: TillageController,
    ) -> Result<JointController, ParamError> {
        let gains = JointGains {
            kp_ma_per_rad: self.kp_n_per_m,
            ki_ma_per_rad_s: self.ki_n_per_m_s,
            integral_threshold_ma: self.anti_windup_threshold_n,
        };
        JointController::new(
            controller.kind(),
            self.model(),
            gains,
            DobLaw::Linear(self.dob_gains()),
            f64::INFINITY,
        )?
        .with_derivative_gain(self.kd_n_s_per_m)
    }

    /// Spring stiffness k = m ω², N/m.
    pub fn spring_n_per_m(&self) -> f64 {
        self.tool_mass_kg * self.compliance_rad_per_s * self.compliance_rad_per_s
    }

    /// Samples of one pass's motion (both ends included): what the metric covers.
    pub fn samples_per_pass(&self) -> usize {
        (self.pass_duration_s / self.period_s).round() as usize + 1
    }

    /// Samples a pass records: the motion, then the settle at the end.
    pub fn recorded_samples_per_pass(&self) -> usize {
        self.samples_per_pass() + (self.settle_s / self.period_s).round() as usize
    }

    /// Field cells along x (both ends of the pass included).
    pub fn cells_per_pass(&self) -> usize {
        (self.pass_length_m / self.cell_m).round() as usize + 1
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        positive("tool_mass_kg", self.tool_mass_kg)?;
        positive("compliance_rad_per_s", self.compliance_rad_per_s)?;
        positive("force_loop_rad_per_s", self.force_loop_rad_per_s)?;
        positive("kp_n_per_m", self.kp_n_per_m)?;
        non_negative("kd_n_s_per_m", self.kd_n_s_per_m)?;
        non_negative("ki_n_per_m_s", self.ki_n_per_m_s)?;
        positive("anti_windup_threshold_n", self.anti_windup_threshold_n)?;
        positive("dob_pole_rad_per_s", self.dob_pole_rad_per_s)?;
        let slowest_pole = 1.0 / (3.0 * self.model().tau_s);
        if self.dob_pole_rad_per_s <= slowest_pole {
            return Err(ParamError::OutOfRange {
                name: "dob_pole_rad_per_s (L1 of eq 4.9 must be positive)",
                value: self.dob_pole_rad_per_s,
                min: slowest_pole,
                max: f64::INFINITY,
            });
        }
        non_negative("stiction_scale_n", self.stiction_scale_n)?;
        non_negative("stiction_variation", self.stiction_variation)?;
        positive("pass_length_m", self.pass_length_m)?;
        positive("pass_duration_s", self.pass_duration_s)?;
        positive("ramp_s", self.ramp_s)?;
        non_negative("settle_s", self.settle_s)?;
        if self.ramp_s * 2.0 > self.pass_duration_s {
            return Err(ParamError::OutOfRange {
                name: "ramp_s",
                value: self.ramp_s,
                min: 0.0,
                max: self.pass_duration_s / 2.0,
            });
        }
        positive("period_s", self.period_s)?;
        positive("cell_m", self.cell_m)?;
        if self.substeps == 0 {
            return Err(ParamError::NotPositive {
                name: "substeps",
                value: 0.0,
            });
        }
        if self.iterations == 0 {
            return Err(ParamError::NotPositive {
                name: "iterations",
                value: 0.0,
            });
        }
        if self.cells_per_pass() < 2 {
            return Err(ParamError::TooShort {
                name: "cells_per_pass",
                len: self.cells_per_pass(),
                min: 2,
            });
        }
        if let Some(cutoff_hz) = self.q_filter_cutoff_hz {
            control_core::filter::Butterworth::lowpass(2, cutoff_hz, 1.0 / self.period_s)?;
        }
        Ok(())
    }
}

impl Default for TillageConfig {
    fn default() -> Self {
        Self::thesis()
    }
}

/// Widths of the 2D Gaussian kernel that makes a field.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KernelWidths {
    /// Along the pass (reactability), m.
    pub sigma_x_m: f64,
    /// Across passes (predictability), passes.
    pub sigma_y_passes: f64,
}

impl KernelWidths {
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("sigma_x_m", self.sigma_x_m)?;
        positive("sigma_y_passes", self.sigma_y_passes)?;
        Ok(())
    }
}

/// The sweep of kernel widths (the axes of Fig 5.8), fields indexed predictability-major:
/// `index = iy · nx + ix`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldGrid {
    sigma_x_m: Vec<f64>,
    sigma_y_passes: Vec<f64>,
}

impl FieldGrid {
    /// Reactability widths of the thesis sweep: 257, log-spaced over 3 cm … 1.5 m.
    pub const THESIS_NX: usize = 257;
    /// Predictability widths of the thesis sweep: 16, log-spaced over 0.25 … 32 passes.
    pub const THESIS_NY: usize = 16;

    /// The sweep matching the thesis's count: 257 σ_x × 16 σ_y = 4,112 fields.
    ///
    /// 4112 = 2⁴ · 257 with 257 prime, so a full rectangular grid needs one axis of 257
    /// (or of 514, 1028, …): the finer axis is the one along the pass. σ_x runs from
    /// 3 cm (90 ms at the 1/3 m/s cruise speed, about the observer's time constant:
    /// noise the feedback cannot follow; narrower kernels only make noise the tool's
    /// inertia averages out) to 1.5 m (half the pass: a few slow undulations). σ_y runs
    /// from 0.25 passes (adjacent passes independent) to 32 passes (the 10 passes nearly
    /// identical). Both axes are geometrically spaced.
    pub fn thesis() -> Self {
        Self {
            sigma_x_m: geometric(0.03, 1.5, Self::THESIS_NX),
            sigma_y_passes: geometric(0.25, 32.0, Self::THESIS_NY),
        }
    }

    /// A custom grid; both axes non-empty, every width finite and > 0.
    pub fn new(sigma_x_m: Vec<f64>, sigma_y_passes: Vec<f64>) -> Result<Self, ParamError> {
        control_core::error::min_len("sigma_x_m", sigma_x_m.len(), 1)?;
        control_core::error::min_len("sigma_y_passes", sigma_y_passes.len(), 1)?;
        for &s in &sigma_x_m {
            positive("sigma_x_m", s)?;
        }
        for &s in &sigma_y_passes {
            positive("sigma_y_passes", s)?;
        }
        Ok(Self {
            sigma_x_m,
            sigma_y_passes,
        })
    }

    pub fn sigma_x_m(&self) -> &[f64] {
        &self.sigma_x_m
    }

    pub fn sigma_y_passes(&self) -> &[f64] {
        &self.sigma_y_passes
    }

    pub fn len(&self) -> usize {
        self.sigma_x_m.len() * self.sigma_y_passes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// (ix, iy) of a field index.
    pub fn cell(&self, index: usize) -> (usize, usize) {
        let nx = self.sigma_x_m.len();
        (index % nx, index / nx)
    }

    /// Kernel widths of field `index`, or `OutOfRange`.
    pub fn widths(&self, index: usize) -> Result<KernelWidths, ParamError> {
        if index >= self.len() {
            return Err(ParamError::OutOfRange {
                name: "field index",
                value: index as f64,
                min: 0.0,
                max: self.len() as f64 - 1.0,
            });
        }
        let (ix, iy) = self.cell(index);
        Ok(KernelWidths {
            sigma_x_m: self.sigma_x_m[ix],
            sigma_y_passes: self.sigma_y_passes[iy],
        })
    }

    /// The largest widths of both axes (they size the noise sheet).
    pub fn max_widths(&self) -> KernelWidths {
        KernelWidths {
            sigma_x_m: self.sigma_x_m.iter().copied().fold(0.0, f64::max),
            sigma_y_passes: self.sigma_y_passes.iter().copied().fold(0.0, f64::max),
        }
    }

    /// `n` field indices evenly spread over the grid (first and last included), sorted
    /// and distinct. Errors: `n` = 0 or more than the grid holds.
    pub fn evenly_spread(&self, n: usize) -> Result<Vec<usize>, ParamError> {
        let len = self.len();
        if n == 0 || n > len {
            return Err(ParamError::OutOfRange {
                name: "fields",
                value: n as f64,
                min: 1.0,
                max: len as f64,
            });
        }
        if n == 1 {
            return Ok(vec![0]);
        }
        // i·(len−1)/(n−1) rounded: strictly increasing because the step is ≥ 1.
        Ok((0..n)
            .map(|i| ((i as f64) * (len - 1) as f64 / (n - 1) as f64).round() as usize)
            .collect())
    }
}

/// `n` geometrically spaced values from `lo` to `hi` (both included).
fn geometric(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if n == 1 {
        return vec![lo];
    }
    let ratio = (hi / lo).ln() / (n - 1) as f64;
    (0..n).map(|i| lo * (ratio * i as f64).exp()).collect()
}

/// The white-noise matrix every field of a sweep filters: N(0, 1), one row per pass and
/// one column per field cell, padded on all sides by 3σ of the widest kernels.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseSheet {
    rows: usize,
    cols: usize,
    pad_rows: usize,
    pad_cols: usize,
    values: Vec<f64>,
}

impl NoiseSheet {
    /// Draws the sheet for `config.iterations` passes of `config.cells_per_pass()` cells,
    /// padded for kernels up to `max_widths`, from `ChaCha8Rng::seed_from_u64(seed)`.
    pub fn generate(
        seed: u64,
        config: &TillageConfig,
        max_widths: KernelWidths,
    ) -> Result<Self, ParamError> {
        config.validate()?;
        max_widths.validate()?;
        let pad_rows = half_width(max_widths.sigma_y_passes);
        let pad_cols = half_width(max_widths.sigma_x_m / config.cell_m);
        let rows = config.iterations + 2 * pad_rows;
        let cols = config.cells_per_pass() + 2 * pad_cols;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let normal = Normal::new(0.0, 1.0).map_err(|_| ParamError::Degenerate("unit normal"))?;
        let values = (0..rows * cols).map(|_| normal.sample(&mut rng)).collect();
        Ok(Self {
            rows,
            cols,
            pad_rows,
            pad_cols,
            values,
        })
    }
}

/// Half width (cells) of a Gaussian kernel of width `sigma_cells`, truncated at 3σ.
fn half_width(sigma_cells: f64) -> usize {
    (3.0 * sigma_cells).ceil() as usize
}

/// Normalised sampled Gaussian of width `sigma_cells`, `2·half + 1` taps.
fn gaussian_kernel(sigma_cells: f64) -> Vec<f64> {
    let half = half_width(sigma_cells) as isize;
    let taps: Vec<f64> = (-half..=half)
        .map(|i| (-0.5 * (i as f64 / sigma_cells).powi(2)).exp())
        .collect();
    let sum: f64 = taps.iter().sum();
    taps.into_iter().map(|w| w / sum).collect()
}

/// A stiction field: `d_stiction` (N, ≥ 0) per pass row and 1 cm cell along x.
#[derive(Debug, Clone, PartialEq)]
pub struct StictionField {
    rows: usize,
    cols: usize,
    cell_m: f64,
    values_n: Vec<f64>,
}

impl StictionField {
    /// Filters the noise sheet with the Gaussian of `widths` (separable, truncated at 3σ)
    /// and normalises it as documented on the module.
    ///
    /// Errors: widths not finite/positive, wider than the sheet was padded for, or a
    /// config that does not match the sheet.
    pub fn generate(
        noise: &NoiseSheet,
        widths: KernelWidths,
        config: &TillageConfig,
    ) -> Result<Self, ParamError> {
        widths.validate()?;
        let rows = config.iterations;
        let cols = config.cells_per_pass();
        if noise.rows != rows + 2 * noise.pad_rows || noise.cols != cols + 2 * noise.pad_cols {
            return Err(ParamError::LengthMismatch {
                name: "noise sheet (config differs from the one it was drawn for)",
                expected: (rows + 2 * noise.pad_rows) * (cols + 2 * noise.pad_cols),
                got: noise.values.len(),
            });
        }
        let sigma_x_cells = widths.sigma_x_m / config.cell_m;
        let (hx, hy) = (half_width(sigma_x_cells), half_width(widths.sigma_y_passes));
        if hy > noise.pad_rows {
            return Err(ParamError::OutOfRange {
                name: "sigma_y_passes",
                value: widths.sigma_y_passes,
                min: 0.0,
                max: noise.pad_rows as f64 / 3.0,
            });
        }
        if hx > noise.pad_cols {
            return Err(ParamError::OutOfRange {
                name: "sigma_x_m",
                value: widths.sigma_x_m,
                min: 0.0,
                max: noise.pad_cols as f64 / 3.0 * config.cell_m,
            });
        }
        let ky = gaussian_kernel(widths.sigma_y_passes);
        let kx = gaussian_kernel(sigma_x_cells);
        // Across passes first, only on the columns the x kernel will read.
        let wide = cols + 2 * hx;
        let col0 = noise.pad_cols - hx;
        let mut across = vec![0.0; rows * wide];
        for r in 0..rows {
            let out = &mut across[r * wide..(r + 1) * wide];
            for (t, &w) in ky.iter().enumerate() {
                let src_row = r + noise.pad_rows + t - hy;
                let src = &noise.values[src_row * noise.cols + col0..][..wide];
                for (o, &s) in out.iter_mut().zip(src) {
                    *o += w * s;
                }
            }
        }
        let mut z = vec![0.0; rows * cols];
        for r in 0..rows {
            let src = &across[r * wide..(r + 1) * wide];
            for (c, o) in z[r * cols..(r + 1) * cols].iter_mut().enumerate() {
                *o = kx
                    .iter()
                    .zip(&src[c..c + kx.len()])
                    .map(|(w, s)| w * s)
                    .sum();
            }
        }
        // Zero mean over the visited cells (so every field has the same mean stiction);
        // unit variance in expectation: the filtered unit white noise has variance
        // Σ kx² · Σ ky². Dividing by the sample deviation instead would inflate whatever
        // little variation a very smooth field shows inside the 10 × 3 m window.
        let n = z.len() as f64;
        let mean = z.iter().sum::<f64>() / n;
        let energy = |k: &[f64]| k.iter().map(|w| w * w).sum::<f64>();
        let inv_std = 1.0 / (energy(&kx) * energy(&ky)).sqrt();
        let values_n = z
            .into_iter()
            .map(|v| {
                let zn = (v - mean) * inv_std;
                config.stiction_scale_n * (1.0 + config.stiction_variation * zn).max(0.0)
            })
            .collect();
        Ok(Self {
            rows,
            cols,
            cell_m: config.cell_m,
            values_n,
        })
    }

    /// A field of constant stiction `magnitude_n` (for tests and calibration).
    pub fn uniform(magnitude_n: f64, config: &TillageConfig) -> Result<Self, ParamError> {
        non_negative("magnitude_n", magnitude_n)?;
        config.validate()?;
        let (rows, cols) = (config.iterations, config.cells_per_pass());
        Ok(Self {
            rows,
            cols,
            cell_m: config.cell_m,
            values_n: vec![magnitude_n; rows * cols],
        })
    }

    /// Passes (rows).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Cells per pass (columns).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// The cells of pass `row`, N.
    pub fn row_n(&self, row: usize) -> &[f64] {
        let row = row.min(self.rows - 1);
        &self.values_n[row * self.cols..(row + 1) * self.cols]
    }

    /// d_stiction at pass `row` and position `x_m` (linear between cells, clamped to the
    /// pass), N.
    pub fn magnitude_n(&self, row: usize, x_m: f64) -> f64 {
        interpolate(self.row_n(row), x_m / self.cell_m)
    }

    /// Mean Pearson correlation between the cells of adjacent passes: rises with σ_y
    /// (predictability). 1 for a field with fewer than two passes or without variation.
    pub fn adjacent_pass_correlation(&self) -> f64 {
        if self.rows < 2 {
            return 1.0;
        }
        let mut sum = 0.0;
        for r in 0..self.rows - 1 {
            sum += correlation(self.row_n(r), self.row_n(r + 1));
        }
        sum / (self.rows - 1) as f64
    }

    /// Mean Pearson correlation between cells `lag_cells` apart along a pass: rises with
    /// σ_x (reactability).
    pub fn along_pass_correlation(&self, lag_cells: usize) -> f64 {
        if lag_cells >= self.cols {
            return 0.0;
        }
        let mut sum = 0.0;
        for r in 0..self.rows {
            let row = self.row_n(r);
            sum += correlation(&row[..self.cols - lag_cells], &row[lag_cells..]);
        }
        sum / self.rows as f64
    }
}

fn interpolate(row: &[f64], pos_cells: f64) -> f64 {
    let last = row.len() - 1;
    if pos_cells.is_nan() || pos_cells <= 0.0 {
        return row[0];
    }
    if pos_cells >= last as f64 {
        return row[last];
    }
    let i = pos_cells as usize;
    let f = pos_cells - i as f64;
    row[i] + f * (row[i + 1] - row[i])
}

fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len()) as f64;
    let ma = a.iter().sum::<f64>() / n;
    let mb = b.iter().sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    if saa <= 0.0 || sbb <= 0.0 {
        return 1.0;
    }
    sab / (saa * sbb).sqrt()
}

/// The reference pass: 0 → `pass_length_m` in `pass_duration_s`, raised-cosine
/// acceleration over `ramp_s` at both ends, constant speed between, then held at the end
/// for `settle_s`.
#[derive(Debug, Clone, PartialEq)]
pub struct TillageReference {
    pub position_m: Vec<f64>,
    pub velocity_m_per_s: Vec<f64>,
    pub acceleration_m_per_s2: Vec<f64>,
}

impl TillageReference {
    pub fn generate(config: &TillageConfig) -> Result<Self, ParamError> {
        config.validate()?;
        let n = config.recorded_samples_per_pass();
        let mut r = Self {
            position_m: Vec::with_capacity(n),
            velocity_m_per_s: Vec::with_capacity(n),
            acceleration_m_per_s2: Vec::with_capacity(n),
        };
        for k in 0..n {
            let (x, v, a) = reference_at(config, k as f64 * config.period_s);
            r.position_m.push(x);
            r.velocity_m_per_s.push(v);
            r.acceleration_m_per_s2.push(a);
        }
        Ok(r)
    }

    /// Cruise speed, m/s.
    pub fn cruise_m_per_s(config: &TillageConfig) -> f64 {
        config.pass_length_m / (config.pass_duration_s - config.ramp_s)
    }
}

/// Position, velocity and acceleration of the reference at time `t_s`.
fn reference_at(config: &TillageConfig, t_s: f64) -> (f64, f64, f64) {
    use std::f64::consts::PI;
    let (big_t, ramp, len) = (config.pass_duration_s, config.ramp_s, config.pass_length_m);
    let vc = TillageReference::cruise_m_per_s(config);
    let a_peak = PI * vc / (2.0 * ramp);
    let ramp_up = |tau: f64| {
        let w = PI * tau / ramp;
        (
            0.5 * vc * (tau - ramp / PI * w.sin()),
            0.5 * vc * (1.0 - w.cos()),
            a_peak * w.sin(),
        )
    };
    let t = t_s.clamp(0.0, big_t);
    if t < ramp {
        ramp_up(t)
    } else if t > big_t - ramp {
        let (x, v, a) = ramp_up(big_t - t);
        (len - x, v, -a)
    } else {
        (0.5 * vc * ramp + vc * (t - ramp), vc, 0.0)
    }
}

/// What one pass of one controller recorded, one entry per control tick: the motion's
/// ticks, then the settle's.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PassTrace {
    /// Ticks of the motion (the first ones), the span of the metric.
    pub motion_samples: usize,
    /// Tracking error x_ref − x, m.
    pub error_m: Vec<f64>,
    /// Its rate ẋ_ref − ẋ (what the derivative gain acts on), m/s.
    pub error_rate_m_per_s: Vec<f64>,
    /// Mean disturbance force over each control period (what the field did), N.
    pub disturbance_n: Vec<f64>,
    /// Observer estimate used at each tick (0 without DOB), N.
    pub estimate_n: Vec<f64>,
    /// ILC prediction applied at each tick (0 without ILC), N.
    pub prediction_n: Vec<f64>,
    /// Force demand deviation the controller sent at each tick (held over the period), N.
    pub demand_n: Vec<f64>,
}

impl PassTrace {
    /// RMS error over the motion, m.
    pub fn rms_m(&self) -> f64 {
        rms(self.motion_error_m())
    }

    /// The error over the motion (the settle left out), m.
    pub fn motion_error_m(&self) -> &[f64] {
        &self.error_m[..self.motion_samples.min(self.error_m.len())]
    }
}

fn rms(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        return 0.0;
    }
    (xs.iter().map(|x| x * x).sum::<f64>() / xs.len() as f64).sqrt()
}

/// One controller over all passes of one field.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerRun {
    pub controller: TillageController,
    /// RMS error of each pass, m.
    pub pass_rms_m: Vec<f64>,
    /// The benchmark's metric: RMS over passes 2 … N (pass 1 if N = 1), m.
    pub rms_m: f64,
}

/// All five controllers on one field.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FieldResult {
    pub widths: KernelWidths,
    /// RMS error per controller, in the order of [`TillageController::ALL`], m.
    pub rms_m: [f64; 5],
}

impl FieldResult {
    pub fn rms_of(&self, controller: TillageController) -> f64 {
        self.rms_m[controller.index()]
    }
}

/// Minimum, maximum and mean of a controller's RMS error over a set of fields
/// (Fig 5.8 f).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RmsRange {
    pub min_rms_m: f64,
    pub max_rms_m: f64,
    pub mean_rms_m: f64,
}

/// The range of each controller over `results` (Fig 5.8 f), in the order of
/// [`TillageController::ALL`]. Errors: no results.
pub fn summarize(results: &[FieldResult]) -> Result<[RmsRange; 5], ParamError> {
    control_core::error::min_len("results", results.len(), 1)?;
    Ok(std::array::from_fn(|c| {
        let it = results.iter().map(|r| r.rms_m[c]);
        RmsRange {
            min_rms_m: it.clone().fold(f64::INFINITY, f64::min),
            max_rms_m: it.clone().fold(f64::NEG_INFINITY, f64::max),
            mean_rms_m: it.sum::<f64>() / results.len() as f64,
        }
    }))
}

/// How many of `results` `controller` has the lowest RMS error on (ties count for it):
/// Fig 5.8 (e)'s "lowest almost everywhere" for PD-DOB-ILC.
pub fn lowest_count(results: &[FieldResult], controller: TillageController) -> usize {
    results
        .iter()
        .filter(|r| {
            let own = r.rms_of(controller);
            TillageController::ALL.iter().all(|&c| r.rms_of(c) >= own)
        })
        .count()
}

/// The simulator: plant discretised once, reference precomputed, the five controllers'
/// laws (control-core's [`JointController`]) built once.
#[derive(Debug, Clone)]
pub struct Tillage {
    config: TillageConfig,
    reference: TillageReference,
    /// Deviation plant [δx, δv, δF] over one sub-step: z ← Φ z + Γ_u F_demand + Γ_d d.
    sub_phi: Matrix3<f64>,
    sub_gamma_u: Vector3<f64>,
    sub_gamma_d: Vector3<f64>,
    /// The law of each controller, in the order of [`TillageController::ALL`].
    controllers: [JointController; 5],
    /// P̂ of the ILC update, eq (5.1).
    model: JointModel,
    q_filter: QFilter,
}

impl Tillage {
    /// Validates the config, discretises the plant per sub-step exactly (matrix
    /// exponential), builds the controllers' laws and checks the PD and PID closed loops
    /// are stable.
    pub fn new(config: TillageConfig) -> Result<Self, ParamError> {
        config.validate()?;
        let reference = TillageReference::generate(&config)?;
        let (m, k, wf) = (
            config.tool_mass_kg,
            config.spring_n_per_m(),
            config.force_loop_rad_per_s,
        );
        // ż = A z + B_u F_demand + B_d d, z = [δx, δv, δF] (see module doc).
        let a = Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0 / m, 0.0, -k, -wf);
        let b_u = Vector3::new(0.0, 0.0, wf);
        let b_d = Vector3::new(0.0, 1.0 / m, 0.0);
        let zoh = |h: f64| {
            let mut aug = Matrix5::<f64>::zeros();
            aug.fixed_view_mut::<3, 3>(0, 0).copy_from(&(a * h));
            aug.fixed_view_mut::<3, 1>(0, 3).copy_from(&(b_u * h));
            aug.fixed_view_mut::<3, 1>(0, 4).copy_from(&(b_d * h));
            let e = aug.exp();
            (
                e.fixed_view::<3, 3>(0, 0).into_owned(),
                e.fixed_view::<3, 1>(0, 3).into_owned(),
                e.fixed_view::<3, 1>(0, 4).into_owned(),
            )
        };
        let (sub_phi, sub_gamma_u, sub_gamma_d) = zoh(config.period_s / config.substeps as f64);
        check_closed_loops(&config)?;
        let law = |c: TillageController| config.joint_controller(c);
        let controllers = [
            law(TillageController::Pd)?,
            law(TillageController::Pid)?,
            law(TillageController::PdDob)?,
            law(TillageController::PdIlc)?,
            law(TillageController::PdDobIlc)?,
        ];
        Ok(Self {
            config,
            reference,
            sub_phi,
            sub_gamma_u,
            sub_gamma_d,
            controllers,
            model: config.model(),
            q_filter: config.q_filter(),
        })
    }

    pub fn config(&self) -> &TillageConfig {
        &self.config
    }

    pub fn reference(&self) -> &TillageReference {
        &self.reference
    }

    /// Runs `controller` over all passes of `field` (ILC reset at the start), pass j on
    /// row j. Errors: a field with fewer rows than `config.iterations`.
    pub fn run(
        &self,
        field: &StictionField,
        controller: TillageController,
    ) -> Result<ControllerRun, ParamError> {
        let mut pass_rms_m = Vec::with_capacity(self.config.iterations);
        let mut sum_sq = 0.0;
        let mut count = 0usize;
        let single = self.config.iterations == 1;
        self.iterate(field, controller, |pass, trace| {
            pass_rms_m.push(trace.rms_m());
            if pass >= 1 || single {
                let motion = trace.motion_error_m();
                sum_sq += motion.iter().map(|e| e * e).sum::<f64>();
                count += motion.len();
            }
        })?;
        Ok(ControllerRun {
            controller,
            pass_rms_m,
            rms_m: (sum_sq / count.max(1) as f64).sqrt(),
        })
    }

    /// What [`Tillage::run`] simulates, pass by pass: every signal of every pass.
    pub fn passes(
        &self,
        field: &StictionField,
        controller: TillageController,
    ) -> Result<Vec<PassTrace>, ParamError> {
        let mut traces = Vec::with_capacity(self.config.iterations);
        self.iterate(field, controller, |_, trace| traces.push(trace.clone()))?;
        Ok(traces)
    }

    /// The passes of `controller` on `field`, each handed to `each(pass, trace)`, with the
    /// ILC update (eq 5.1) between them.
    fn iterate(
        &self,
        field: &StictionField,
        controller: TillageController,
        mut each: impl FnMut(usize, &PassTrace),
    ) -> Result<(), ParamError> {
        self.check_field(field)?;
        let n = self.config.recorded_samples_per_pass();
        let mut prediction = vec![0.0; n];
        for pass in 0..self.config.iterations {
            let row = field.row_n(pass);
            let trace = self.simulate_pass(controller, &prediction, |x_m, v_m_per_s, applied_n| {
                let magnitude_n = interpolate(row, x_m / field.cell_m);
                stiction(magnitude_n, v_m_per_s, applied_n)
            });
            each(pass, &trace);
            if controller.uses_ilc() {
                prediction = self.ilc_update(&trace)?;
            }
        }
        Ok(())
    }

    /// All five controllers on `field`.
    pub fn run_field(
        &self,
        field: &StictionField,
        widths: KernelWidths,
    ) -> Result<FieldResult, ParamError> {
        let mut rms_m = [0.0; 5];
        for c in TillageController::ALL {
            rms_m[c.index()] = self.run(field, c)?.rms_m;
        }
        Ok(FieldResult { widths, rms_m })
    }

    /// One pass of `controller` (no ILC prediction) under an external force
    /// `force_n(t_s)` on the tool instead of the stiction field, e.g. a step; the tool
    /// follows the reference pass. Used to show the observer recovers a step force.
    pub fn run_external_force(
        &self,
        controller: TillageController,
        force_n: impl Fn(f64) -> f64,
    ) -> PassTrace {
        let zeros = vec![0.0; self.config.recorded_samples_per_pass()];
        let h = self.config.period_s / self.config.substeps as f64;
        let mut sub = 0usize;
        self.simulate_pass(controller, &zeros, |_, _, _| {
            let f = force_n(sub as f64 * h);
            sub += 1;
            (f, false)
        })
    }

    fn check_field(&self, field: &StictionField) -> Result<(), ParamError> {
        if field.rows < self.config.iterations {
            return Err(ParamError::TooShort {
                name: "field rows (passes)",
                len: field.rows,
                min: self.config.iterations,
            });
        }
        Ok(())
    }

    /// Eq (5.1), control-core's update: the next prediction is what P̂⁻¹ says the tool's
    /// measured motion took, less the demand that was sent, `Q (P̂⁻¹ y_j − v_j)`.
    fn ilc_update(&self, trace: &PassTrace) -> Result<Vec<f64>, ParamError> {
        // The measured deviation δx is the negated error (x_ref − x).
        let measured_m: Vec<f64> = trace.error_m.iter().map(|e| -e).collect();
        disturbance_estimate(
            &self.model,
            &measured_m,
            &trace.demand_n,
            self.config.period_s,
            &self.q_filter,
        )
    }

    /// The core loop. `disturbance(x_m, v_m_per_s, applied_n)` returns the force on the
    /// tool for its true position/velocity and the other forces acting on it, and
    /// whether that force holds the tool at rest; called once per plant sub-step.
    fn simulate_pass(
        &self,
        controller: TillageController,
        prediction_n: &[f64],
        mut disturbance: impl FnMut(f64, f64, f64) -> (f64, bool),
    ) -> PassTrace {
        let c = &self.config;
        let n = c.recorded_samples_per_pass();
        let m = c.tool_mass_kg;
        let substeps = c.substeps;
        let mut trace = PassTrace {
            motion_samples: c.samples_per_pass(),
            error_m: Vec::with_capacity(n),
            error_rate_m_per_s: Vec::with_capacity(n),
            disturbance_n: Vec::with_capacity(n),
            estimate_n: Vec::with_capacity(n),
            prediction_n: Vec::with_capacity(n),
            demand_n: Vec::with_capacity(n),
        };
        let mut z = Vector3::<f64>::zeros(); // [δx, δv, δF]
        // The tool starts each pass at rest on the reference: integrator empty, observer
        // at rest with no estimate.
        let mut law = self.controllers[controller.index()];
        law.reset(0.0);
        let ref_x = &self.reference.position_m;
        let ref_v = &self.reference.velocity_m_per_s;
        let ref_a = &self.reference.acceleration_m_per_s2;
        for k in 0..n {
            // Measure and command, in deviations from the reference (Assumption 4.1: the
            // reference itself needs no feedback, its feedforward is exact and not shown).
            // The law is control-core's: PD feedback, eq (4.5), the observer fed the demand
            // plus the prediction (Fig 5.2), the prediction subtracted.
            let sample = law.step(
                JointInput {
                    reference_rad: 0.0,
                    measured_rad: z[0],
                    error_rate_rad_per_s: -z[1],
                    feedforward_ma: 0.0,
                    ilc_ma: prediction_n.get(k).copied().unwrap_or(0.0),
                },
                c.period_s,
            );
            let demand_n = sample.valve_ma;
            trace.error_m.push(-z[0]);
            trace.error_rate_m_per_s.push(-z[1]);
            trace.estimate_n.push(sample.dob_ma);
            trace.prediction_n.push(sample.ilc_ma);
            trace.demand_n.push(demand_n);

            // Plant over one control period, demand held.
            let mut d_sum_n = 0.0;
            let (x0, v0, a0) = (ref_x[k], ref_v[k], ref_a[k]);
            let (dx, dv, da) = if k + 1 < n {
                (ref_x[k + 1] - x0, ref_v[k + 1] - v0, ref_a[k + 1] - a0)
            } else {
                (0.0, 0.0, 0.0)
            };
            for s in 0..substeps {
                let f = s as f64 / substeps as f64;
                let xr = x0 + f * dx;
                let vr = v0 + f * dv;
                let ar = a0 + f * da;
                let x = xr + z[0];
                let v = vr + z[1];
                // Everything on the tool except the field: the spring force.
                let applied_n = m * ar + z[2];
                let (d_n, stuck) = disturbance(x, v, applied_n);
                let before = z;
                z = self.sub_phi * z + self.sub_gamma_u * demand_n + self.sub_gamma_d * d_n;
                let f_next = (s + 1) as f64 / substeps as f64;
                let xr_next = x0 + f_next * dx;
                let vr_next = v0 + f_next * dv;
                let v_next = vr_next + z[1];
                if stuck || (v.abs() > REST_SPEED_M_PER_S && v_next * v < 0.0) {
                    // Held by stiction (or came to rest within the sub-step).
                    let x_rest = if stuck { x } else { before[0] + xr };
                    z[0] = x_rest - xr_next;
                    z[1] = -vr_next;
                }
                d_sum_n += d_n;
            }
            trace.disturbance_n.push(d_sum_n / substeps as f64);
        }
        trace
    }
}

/// Karnopp stiction, eq (5.18): sliding, `−sgn(v)·magnitude`; at rest, whatever holds
/// the tool up to `magnitude` (then `true`: the tool is held), beyond it
/// `−sgn(applied)·magnitude`.
fn stiction(magnitude_n: f64, v_m_per_s: f64, applied_n: f64) -> (f64, bool) {
    if v_m_per_s.abs() > REST_SPEED_M_PER_S {
        (-v_m_per_s.signum() * magnitude_n, false)
    } else if applied_n.abs() <= magnitude_n {
        (-applied_n, true)
    } else {
        (-applied_n.signum() * magnitude_n, false)
    }
}

/// Routh–Hurwitz on the PD and PID closed loops of the deviation plant (module doc):
/// the compliance bounds the gains. Errors name the gain that breaks stability.
fn check_closed_loops(c: &TillageConfig) -> Result<(), ParamError> {
    let (m, k, wf) = (c.tool_mass_kg, c.spring_n_per_m(), c.force_loop_rad_per_s);
    // PD: m s³ + m ω_f s² + (k + ω_f K_d) s + ω_f K_p.
    let (a3, a2, a1, a0) = (m, m * wf, k + wf * c.kd_n_s_per_m, wf * c.kp_n_per_m);
    if a2 * a1 <= a3 * a0 {
        return Err(ParamError::OutOfRange {
            name: "kp_n_per_m (PD unstable with this compliance)",
            value: c.kp_n_per_m,
            min: 0.0,
            max: a2 * a1 / (a3 * wf),
        });
    }
    // PID: m s⁴ + m ω_f s³ + (k + ω_f K_d) s² + ω_f K_p s + ω_f K_i.
    let ki_max = (a2 * a1 - a3 * a0) * a0 / (a2 * a2 * wf);
    if c.ki_n_per_m_s >= ki_max {
        return Err(ParamError::OutOfRange {
            name: "ki_n_per_m_s (PID unstable with this compliance)",
            value: c.ki_n_per_m_s,
            min: 0.0,
            max: ki_max,
        });
    }
    finite("ki_max", ki_max)?;
    Ok(())
}

/// Largest stable integral gain of the PID for `config` (Routh bound set by the
/// compliance), N/(m·s).
pub fn pid_integral_gain_bound(config: &TillageConfig) -> f64 {
    let (m, k, wf) = (
        config.tool_mass_kg,
        config.spring_n_per_m(),
        config.force_loop_rad_per_s,
    );
    let (a3, a2, a1, a0) = (
        m,
        m * wf,
        k + wf * config.kd_n_s_per_m,
        wf * config.kp_n_per_m,
    );
    (a2 * a1 - a3 * a0) * a0 / (a2 * a2 * wf)
}

/// A sweep: config, grid, the shared noise sheet and the simulator.
#[derive(Debug, Clone)]
pub struct Sweep {
    grid: FieldGrid,
    noise: NoiseSheet,
    tillage: Tillage,
}

impl Sweep {
    pub fn new(config: TillageConfig, grid: FieldGrid, seed: u64) -> Result<Self, ParamError> {
        let tillage = Tillage::new(config)?;
        let noise = NoiseSheet::generate(seed, &config, grid.max_widths())?;
        Ok(Self {
            grid,
            noise,
            tillage,
        })
    }

    pub fn grid(&self) -> &FieldGrid {
        &self.grid
    }

    pub fn tillage(&self) -> &Tillage {
        &self.tillage
    }

    /// The field of grid index `index`.
    pub fn field(&self, index: usize) -> Result<StictionField, ParamError> {
        let widths = self.grid.widths(index)?;
        StictionField::generate(&self.noise, widths, self.tillage.config())
    }

    /// All five controllers on the field of grid index `index`.
    pub fn run_field(&self, index: usize) -> Result<FieldResult, ParamError> {
        let widths = self.grid.widths(index)?;
        let field = StictionField::generate(&self.noise, widths, self.tillage.config())?;
        self.tillage.run_field(&field, widths)
    }
}
