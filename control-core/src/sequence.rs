//! How a pass is sequenced on any machine (the lockstep simulation and the realtime
//! loop alike): the approach to p1 from above, the speed of joint-space moves, and the
//! settle time after moves and passes. One definition, so that the two paths dig the
//! same way (issue 4: `run-pass` matches `sim`).

use crate::VALVE_LIMIT_MA;
use crate::error::ParamError;
use crate::joint::JointModel;
use crate::kinematics::{ArmGeometry, JointAngles, TipPose};
use crate::trajectory::CutReference;

/// Height of the approach point above p1, m: the bucket comes down onto the soil, as
/// the thesis found p1 by lowering the arm until contact (section 3.2.2).
pub const APPROACH_HEIGHT_M: f64 = 0.25;
/// Shortest move to the point above p1, s.
pub const APPROACH_ABOVE_MIN_S: f64 = 2.5;
/// Shortest move from above p1 down to p1, s.
pub const APPROACH_P1_MIN_S: f64 = 1.5;
/// Shortest move to raise the bucket clear before tramming, s.
pub const RAISE_MIN_S: f64 = 2.0;
/// Neutral ticks at start-up while the latched machine is reset (the realtime loop's
/// reset handshake: the loop sees the reset, the PLC then enables the valves).
pub const STARTUP_NEUTRAL_TICKS: u32 = 2;
/// Neutral ticks after a joint-space move, letting the arm settle.
pub const TRANSIT_SETTLE_TICKS: u32 = 30;
/// Neutral ticks after a pass, letting the dump finish.
pub const PASS_SETTLE_TICKS: u32 = 50;

/// Resolution of a valve command on the bus, mA (deploy/excavator.dbc: 0.001 mA).
pub const BUS_COMMAND_RESOLUTION_MA: f64 = 0.001;

/// A valve command as the PLC receives it: saturated to ±10 mA and rounded to the bus
/// resolution, exactly as the CAN codec encodes it (NaN is neutral). The lockstep
/// simulation applies it too, so that `sim` and the realtime path see the same machine.
#[inline]
pub fn bus_command_ma(command_ma: f64) -> f64 {
    let u = if command_ma.is_nan() { 0.0 } else { command_ma };
    let raw = (u.clamp(-VALVE_LIMIT_MA, VALVE_LIMIT_MA) / BUS_COMMAND_RESOLUTION_MA).round();
    raw as i64 as f64 * BUS_COMMAND_RESOLUTION_MA
}

/// The duration of a joint-space move from `from` to `to` of at least `min_s`: slow
/// enough that the minimum-jerk peak speed (1.875 Δq/T) needs at most half of each
/// valve's range, however far the arm has to go.
pub fn transit_duration_s(
    from: JointAngles,
    to: JointAngles,
    min_s: f64,
    models: &[JointModel; 3],
) -> f64 {
    (0..3).fold(min_s, |t, j| {
        let peak_rad_per_s = 0.5 * VALVE_LIMIT_MA * models[j].kv_rad_per_s_per_ma;
        t.max(1.875 * (to[j] - from[j]).abs() / peak_rad_per_s)
    })
}

/// The joint angles [`APPROACH_HEIGHT_M`] above p1, bucket as at p1.
pub fn above_p1(
    reference: &CutReference,
    geometry: &ArmGeometry,
) -> Result<JointAngles, ParamError> {
    let p1 = reference.tip[0];
    geometry.inverse(&TipPose {
        y_m: p1.y_m + APPROACH_HEIGHT_M,
        ..p1
    })
}
