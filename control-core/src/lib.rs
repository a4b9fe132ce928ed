//! control-core: the pure heart of the excavator — arm kinematics, the joint model of
//! eq (3.1), cut references with feedforward, the five controllers of the thesis
//! (P, PI, P-DOB, P-ILC, P-DOB-ILC), the ILC update of eq (5.1), pass metrics and the
//! frequency-domain analysis of chapters 2, 4 and 6.
//!
//! Architecture invariant: nothing in this crate does IO or reads a clock. Time comes in
//! as an argument (the measured control period); outputs go into values the caller owns.
//! The per-tick paths (`ArmController::step`, `Dob::step`) allocate nothing.

pub mod analysis;
pub mod controller;
pub mod dob;
pub mod error;
pub mod experiment;
pub mod filter;
pub mod ilc;
pub mod joint;
pub mod kinematics;
pub mod metrics;
pub mod profile;
pub mod sensors;
pub mod sequence;
pub mod trajectory;

pub use error::ParamError;
pub use joint::{Joint, JointModel};

/// Nominal control period, ns: the one definition the realtime loop, the PLC and the
/// CAN cycle times derive from.
pub const CONTROL_PERIOD_NS: u64 = 10_000_000;
/// Nominal control period, s.
pub const CONTROL_PERIOD_S: f64 = CONTROL_PERIOD_NS as f64 * 1e-9;
/// Control rate of the thesis's real-time controller and PLCs (Table A.2), Hz.
pub const CONTROL_RATE_HZ: f64 = 1e9 / CONTROL_PERIOD_NS as f64;
/// Servo-valve command full scale, mA (the PLC maps ±10 mA onto 4–20 mA).
pub const VALVE_LIMIT_MA: f64 = 10.0;
