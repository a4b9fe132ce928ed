//! The disturbance observer (DOB) of section 4.2.1: a Luenberger observer of the joint
//! model of eq (3.1) augmented with a constant-disturbance state (eq 4.6, 4.8), in its
//! linear form (eq 4.9, used for analysis) and its robust "variable structure" form
//! (eq 4.10, `M tanh(e/γ)` corrections, used for running).
//!
//! Sign convention (the whole crate): the disturbance `d` enters *at the plant input*,
//! in mA, so the plant sees `v + d` where `v` is the valve command. The observer
//! estimates `d` from the command it is told about and the measured position; the
//! controller subtracts the estimate.
//!
//! The observer is integrated over each control period with fixed-step RK4 sub-steps
//! (inputs held, as a ZOH would), so it is stable and accurate at 100 Hz and works
//! with the measured, not the nominal, period.

use serde::{Deserialize, Serialize};

use crate::error::{ParamError, positive};
use crate::joint::{Joint, JointModel};

/// Linear observer gains of eq (4.9).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearDobGains {
    /// Position correction gain L1, 1/s.
    pub l1_per_s: f64,
    /// Velocity correction gain L2, 1/s².
    pub l2_per_s2: f64,
    /// Disturbance correction gain L3, mA/(rad·s).
    pub l3_ma_per_rad_s: f64,
}

impl LinearDobGains {
    /// Table 4.2 (with K_v in rad/s/mA these gains give a stable observer).
    pub fn thesis(joint: Joint) -> Self {
        let (l1, l2, l3) = match joint {
            Joint::Boom => (6.0, 300.0, 2000.0),
            Joint::Stick => (6.0, 325.0, 1200.0),
            Joint::Bucket => (10.0, 300.0, 800.0),
        };
        Self {
            l1_per_s: l1,
            l2_per_s2: l2,
            l3_ma_per_rad_s: l3,
        }
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        positive("l1_per_s", self.l1_per_s)?;
        positive("l2_per_s2", self.l2_per_s2)?;
        positive("l3_ma_per_rad_s", self.l3_ma_per_rad_s)?;
        Ok(())
    }

    /// Coefficients of the characteristic polynomial of the observer error dynamics,
    /// `τ s³ + (L1 τ + 1) s² + (L2 τ + L1) s + K_v L3` (denominator of G_DOBu, section 4.2.2),
    /// highest power first.
    pub fn characteristic(&self, model: &JointModel) -> [f64; 4] {
        let tau = model.tau_s;
        [
            tau,
            self.l1_per_s * tau + 1.0,
            self.l2_per_s2 * tau + self.l1_per_s,
            model.kv_rad_per_s_per_ma * self.l3_ma_per_rad_s,
        ]
    }

    /// Routh–Hurwitz for the cubic: all coefficients positive and a2·a1 > a3·a0.
    pub fn is_stable(&self, model: &JointModel) -> bool {
        let [a3, a2, a1, a0] = self.characteristic(model);
        a3 > 0.0 && a2 > 0.0 && a1 > 0.0 && a0 > 0.0 && a2 * a1 > a3 * a0
    }
}

/// Robust observer gains of eq (4.10): correction `i` is `M_i tanh(e / γ_i)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobustDobGains {
    /// Correction amplitudes M1 (rad/s), M2 (rad/s²), M3 (mA/s).
    pub m: [f64; 3],
    /// Boundary-layer widths γ1..γ3 of the position error, rad.
    pub gamma_rad: [f64; 3],
}

impl RobustDobGains {
    /// Table 4.2's boundary layer γ per joint (taken in rad).
    pub fn thesis_gamma_rad(joint: Joint) -> f64 {
        match joint {
            Joint::Boom => 0.45,
            Joint::Stick => 0.25,
            Joint::Bucket => 0.45,
        }
    }

    /// The split we choose for eq (4.10), which the thesis leaves open.
    ///
    /// The thesis fitted the linear gains L to the robust observer's response (section
    /// 4.2.1), so the two must agree for small errors: every equation gets the joint's
    /// boundary layer γ (Table 4.2) and the amplitude `M_i = L_i γ`, which makes the
    /// small-signal slope `M_i/γ` exactly `L_i`. Beyond a few γ the corrections saturate,
    /// which bounds the observer's response to gross position errors (an encoder glitch,
    /// a stalled joint) — the robustness the tanh form is for. Table 4.2's M values
    /// (6000/8000/4000) are in the original implementation's unstated internal units; used
    /// as SI amplitudes with this γ they would make the observer two orders of magnitude
    /// faster than its own Fig 4.9 response, so we do not use them.
    pub fn thesis(joint: Joint) -> Self {
        let lin = LinearDobGains::thesis(joint);
        let g = Self::thesis_gamma_rad(joint);
        Self {
            m: [lin.l1_per_s * g, lin.l2_per_s2 * g, lin.l3_ma_per_rad_s * g],
            gamma_rad: [g; 3],
        }
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        for (i, (&m, &g)) in self.m.iter().zip(&self.gamma_rad).enumerate() {
            let names_m = ["m1", "m2", "m3"];
            let names_g = ["gamma1_rad", "gamma2_rad", "gamma3_rad"];
            positive(names_m[i], m)?;
            positive(names_g[i], g)?;
        }
        Ok(())
    }

    /// The linear gains this observer reduces to for small errors (`L_i = M_i / γ_i`).
    pub fn small_signal(&self) -> LinearDobGains {
        LinearDobGains {
            l1_per_s: self.m[0] / self.gamma_rad[0],
            l2_per_s2: self.m[1] / self.gamma_rad[1],
            l3_ma_per_rad_s: self.m[2] / self.gamma_rad[2],
        }
    }
}

/// Which observer law runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum DobLaw {
    /// Eq (4.9).
    Linear(LinearDobGains),
    /// Eq (4.10).
    Robust(RobustDobGains),
}

impl DobLaw {
    pub fn validate(&self) -> Result<(), ParamError> {
        match self {
            DobLaw::Linear(g) => g.validate(),
            DobLaw::Robust(g) => g.validate(),
        }
    }

    /// Correction terms for position error `e` (rad).
    #[inline]
    fn corrections(&self, e_rad: f64) -> [f64; 3] {
        match self {
            DobLaw::Linear(g) => [
                g.l1_per_s * e_rad,
                g.l2_per_s2 * e_rad,
                g.l3_ma_per_rad_s * e_rad,
            ],
            DobLaw::Robust(g) => {
                // When the boundary layers are equal (the default) one tanh serves all three.
                if g.gamma_rad[0] == g.gamma_rad[1] && g.gamma_rad[1] == g.gamma_rad[2] {
                    let t = (e_rad / g.gamma_rad[0]).tanh();
                    [g.m[0] * t, g.m[1] * t, g.m[2] * t]
                } else {
                    [
                        g.m[0] * (e_rad / g.gamma_rad[0]).tanh(),
                        g.m[1] * (e_rad / g.gamma_rad[1]).tanh(),
                        g.m[2] * (e_rad / g.gamma_rad[2]).tanh(),
                    ]
                }
            }
        }
    }
}

/// Default number of RK4 sub-steps per control period (2.5 ms at 100 Hz: the fastest
/// Table 4.2 observer pole is about 20 rad/s, so this is far inside RK4's stability region).
pub const DOB_SUBSTEPS: usize = 4;

/// Observer state: position estimate (rad), velocity estimate (rad/s), disturbance (mA).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dob {
    model: JointModel,
    law: DobLaw,
    substeps: usize,
    position_rad: f64,
    velocity_rad_per_s: f64,
    disturbance_ma: f64,
}

impl Dob {
    pub fn new(model: JointModel, law: DobLaw) -> Result<Self, ParamError> {
        JointModel::new(model.kv_rad_per_s_per_ma, model.tau_s)?;
        law.validate()?;
        Ok(Self {
            model,
            law,
            substeps: DOB_SUBSTEPS,
            position_rad: 0.0,
            velocity_rad_per_s: 0.0,
            disturbance_ma: 0.0,
        })
    }

    /// Restart the observer at a measured position, at rest, with no disturbance estimate.
    pub fn reset(&mut self, position_rad: f64) {
        self.position_rad = position_rad;
        self.velocity_rad_per_s = 0.0;
        self.disturbance_ma = 0.0;
    }

    /// Current disturbance estimate d̂, mA (plant-input convention).
    pub fn estimate_ma(&self) -> f64 {
        self.disturbance_ma
    }

    pub fn law(&self) -> &DobLaw {
        &self.law
    }

    #[inline]
    fn derivative(&self, s: [f64; 3], command_ma: f64, measured_rad: f64, k: f64) -> [f64; 3] {
        let c = self.law.corrections(measured_rad - s[0]);
        [
            s[1] + c[0],
            k * (command_ma + s[2]) - s[1] / self.model.tau_s + c[1],
            c[2],
        ]
    }

    /// Advance the observer by `period_s` with the command it models and the measured
    /// position, both held over the period. Returns the new estimate, mA.
    /// Allocation-free; a non-finite input leaves the state unchanged.
    #[inline]
    pub fn step(&mut self, command_ma: f64, measured_rad: f64, period_s: f64) -> f64 {
        if !(command_ma.is_finite() && measured_rad.is_finite() && period_s > 0.0) {
            return self.disturbance_ma;
        }
        let h = period_s / self.substeps as f64;
        let mut s = [
            self.position_rad,
            self.velocity_rad_per_s,
            self.disturbance_ma,
        ];
        // K_v/τ of eq (3.1), the same division every sub-step: computed once.
        let k = self.model.kv_rad_per_s_per_ma / self.model.tau_s;
        for _ in 0..self.substeps {
            let k1 = self.derivative(s, command_ma, measured_rad, k);
            let k2 = self.derivative(add(s, k1, h / 2.0), command_ma, measured_rad, k);
            let k3 = self.derivative(add(s, k2, h / 2.0), command_ma, measured_rad, k);
            let k4 = self.derivative(add(s, k3, h), command_ma, measured_rad, k);
            for i in 0..3 {
                s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
        }
        self.position_rad = s[0];
        self.velocity_rad_per_s = s[1];
        self.disturbance_ma = s[2];
        self.disturbance_ma
    }
}

#[inline]
fn add(s: [f64; 3], k: [f64; 3], h: f64) -> [f64; 3] {
    [s[0] + h * k[0], s[1] + h * k[1], s[2] + h * k[2]]
}
