//! Cut references (section 3.2.2, Figures 3.5 and 3.6): the trapezoidal bucket-tip path
//! (penetration p1→p2, flat drag p2→p3, lift p3→p4, then dump), the bucket-orientation
//! rule, uniform time indexing at the control rate, and the feedforward command
//! `u_ff = P̂⁻¹ q_r` computed once per reference.
//!
//! Every segment is timed with a minimum-jerk profile, so joint velocities start and end
//! each phase at zero and the feedforward has no steps; this is our form of the thesis's
//! "smoothed joint velocity profiles". A reference whose free-motion feedforward would
//! leave ±10 mA is refused: the cut is too fast for the machine.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

use crate::VALVE_LIMIT_MA;
use crate::error::{ParamError, finite, positive};
use crate::joint::{JointModel, inverse_history};
use crate::kinematics::{ArmGeometry, JointAngles, TipPose};

/// The geometry and timing of one cut, in the arm base frame (x forward from the boom
/// foot, y up). Defaults: the thesis's 0.8 m deep × 1.2 m long cut, about 10 s from
/// penetration to the end of the lift and 14 s with the dump.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CutSpec {
    /// Depth of the flat bottom below the surface at p1, m.
    pub depth_m: f64,
    /// Horizontal distance from first contact p1 to the start of the lift p3, m.
    pub length_m: f64,
    /// x of p1 (where the teeth first touch the soil), m.
    pub start_x_m: f64,
    /// y of the soil surface at p1 relative to the boom foot, m (negative: below it).
    pub surface_y_m: f64,
    /// Slope of the penetration segment p1→p2 below horizontal, rad.
    pub penetration_angle_rad: f64,
    /// Slope of the lift segment p3→p4 above horizontal, rad.
    pub lift_angle_rad: f64,
    /// Height of p4 above the surface, m (the lift must end out of the soil).
    pub lift_clearance_m: f64,
    /// Offset θ_AB between the bucket floor segment AB and the path, rad (≈ 5°).
    pub attack_offset_rad: f64,
    /// Angle from the floor segment AB to the bucket link (joint → tooth tip), rad:
    /// bucket geometry.
    pub bucket_floor_angle_rad: f64,
    /// Bucket angle θ with the bucket top horizontal, holding soil (reached at p3), rad.
    pub carry_theta_rad: f64,
    /// Bucket angle θ at the end of the dump (bucket open, facing down), rad.
    pub dump_theta_rad: f64,
    /// Where the tip ends the dump, m (the spoil is dropped clear of the cut; on the
    /// machine the cab would swing, which the planar arm does not model).
    pub dump_x_m: f64,
    pub dump_y_m: f64,
    pub penetration_s: f64,
    pub drag_s: f64,
    pub lift_s: f64,
    pub dump_s: f64,
}

impl Default for CutSpec {
    fn default() -> Self {
        Self {
            depth_m: 0.8,
            length_m: 1.2,
            start_x_m: 2.35,
            surface_y_m: -0.55,
            penetration_angle_rad: 60.0_f64.to_radians(),
            lift_angle_rad: 80.0_f64.to_radians(),
            lift_clearance_m: 0.25,
            attack_offset_rad: 5.0_f64.to_radians(),
            bucket_floor_angle_rad: 40.0_f64.to_radians(),
            carry_theta_rad: PI - 8.0_f64.to_radians(),
            dump_theta_rad: 1.5 * PI + 15.0_f64.to_radians(),
            dump_x_m: 2.1,
            dump_y_m: -0.2,
            penetration_s: 2.5,
            drag_s: 4.0,
            lift_s: 3.5,
            dump_s: 4.0,
        }
    }
}

impl CutSpec {
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("depth_m", self.depth_m)?;
        positive("length_m", self.length_m)?;
        finite("start_x_m", self.start_x_m)?;
        finite("surface_y_m", self.surface_y_m)?;
        for (name, v) in [
            ("penetration_angle_rad", self.penetration_angle_rad),
            ("lift_angle_rad", self.lift_angle_rad),
        ] {
            positive(name, v)?;
            if v >= PI / 2.0 + 1e-9 {
                return Err(ParamError::OutOfRange {
                    name,
                    value: v,
                    min: 0.0,
                    max: PI / 2.0,
                });
            }
        }
        positive("lift_clearance_m", self.lift_clearance_m)?;
        finite("attack_offset_rad", self.attack_offset_rad)?;
        finite("bucket_floor_angle_rad", self.bucket_floor_angle_rad)?;
        finite("carry_theta_rad", self.carry_theta_rad)?;
        finite("dump_theta_rad", self.dump_theta_rad)?;
        finite("dump_x_m", self.dump_x_m)?;
        finite("dump_y_m", self.dump_y_m)?;
        positive("penetration_s", self.penetration_s)?;
        positive("drag_s", self.drag_s)?;
        positive("lift_s", self.lift_s)?;
        positive("dump_s", self.dump_s)?;
        let run = self.depth_m / self.penetration_angle_rad.tan();
        if run >= self.length_m {
            return Err(ParamError::OutOfRange {
                name: "length_m",
                value: self.length_m,
                min: run,
                max: f64::INFINITY,
            });
        }
        Ok(())
    }

    /// Corner points p1..p4 of the trapezoid (Fig 3.5), m. The drag runs towards the
    /// machine (decreasing x).
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let p1 = [self.start_x_m, self.surface_y_m];
        let run = self.depth_m / self.penetration_angle_rad.tan();
        let bottom_y = self.surface_y_m - self.depth_m;
        let p2 = [p1[0] - run, bottom_y];
        let p3 = [p1[0] - self.length_m, bottom_y];
        let rise = self.depth_m + self.lift_clearance_m;
        let p4 = [
            p3[0] - rise / self.lift_angle_rad.tan(),
            self.surface_y_m + self.lift_clearance_m,
        ];
        [p1, p2, p3, p4]
    }

    /// Bucket angle θ that puts the floor segment AB along a path direction plus θ_AB.
    fn theta_along(&self, path_angle_rad: f64) -> f64 {
        path_angle_rad + self.attack_offset_rad + self.bucket_floor_angle_rad
    }

    pub fn total_s(&self) -> f64 {
        self.penetration_s + self.drag_s + self.lift_s + self.dump_s
    }
}

/// Sample indices where the phases start (Fig 3.6's p1..p4) and the pass ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PhaseIndices {
    pub penetration: usize,
    pub drag: usize,
    pub lift: usize,
    pub dump: usize,
    /// One past the last sample.
    pub end: usize,
}

/// A uniformly time-indexed joint reference with its feedforward command.
#[derive(Debug, Clone, PartialEq)]
pub struct JointReference {
    pub period_s: f64,
    /// q_r per joint, rad.
    pub q_rad: [Vec<f64>; 3],
    /// u_ff = P̂⁻¹ q_r per joint, mA.
    pub feedforward_ma: [Vec<f64>; 3],
}

impl JointReference {
    /// Builds the feedforward for a joint-space reference (and checks it is feasible).
    pub fn from_positions(
        q_rad: [Vec<f64>; 3],
        models: &[JointModel; 3],
        period_s: f64,
    ) -> Result<Self, ParamError> {
        positive("period_s", period_s)?;
        let n = q_rad[0].len();
        crate::error::min_len("reference", n, 2)?;
        for q in &q_rad {
            if q.len() != n {
                return Err(ParamError::LengthMismatch {
                    name: "reference",
                    expected: n,
                    got: q.len(),
                });
            }
            if let Some(&bad) = q.iter().find(|v| !v.is_finite()) {
                return Err(ParamError::NotFinite {
                    name: "reference q_rad",
                    value: bad,
                });
            }
        }
        let mut feedforward_ma = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        for j in 0..3 {
            inverse_history(&models[j], &q_rad[j], period_s, &mut feedforward_ma[j]);
            let peak = feedforward_ma[j]
                .iter()
                .fold(0.0_f64, |m, v| m.max(v.abs()));
            if peak > VALVE_LIMIT_MA {
                return Err(ParamError::OutOfRange {
                    name: "feedforward_ma (the motion is too fast for the valves)",
                    value: peak,
                    min: -VALVE_LIMIT_MA,
                    max: VALVE_LIMIT_MA,
                });
            }
        }
        Ok(Self {
            period_s,
            q_rad,
            feedforward_ma,
        })
    }

    pub fn len(&self) -> usize {
        self.q_rad[0].len()
    }

    pub fn is_empty(&self) -> bool {
        self.q_rad[0].is_empty()
    }

    pub fn angles(&self, k: usize) -> JointAngles {
        [self.q_rad[0][k], self.q_rad[1][k], self.q_rad[2][k]]
    }

    pub fn duration_s(&self) -> f64 {
        (self.len().saturating_sub(1)) as f64 * self.period_s
    }

    /// Largest |u_ff| per joint, mA.
    pub fn peak_feedforward_ma(&self) -> [f64; 3] {
        self.feedforward_ma
            .each_ref()
            .map(|u| u.iter().fold(0.0_f64, |m, v| m.max(v.abs())))
    }

    /// A smooth joint-space move between two postures (minimum-jerk on every joint), e.g.
    /// the return from the dump to p1 between passes, or the approach from a parked pose.
    pub fn transit(
        from: JointAngles,
        to: JointAngles,
        duration_s: f64,
        models: &[JointModel; 3],
        period_s: f64,
    ) -> Result<Self, ParamError> {
        positive("duration_s", duration_s)?;
        positive("period_s", period_s)?;
        let n = (duration_s / period_s).round() as usize + 1;
        let q = std::array::from_fn(|j| {
            (0..n)
                .map(|k| from[j] + (to[j] - from[j]) * min_jerk(k as f64 / (n - 1) as f64))
                .collect()
        });
        Self::from_positions(q, models, period_s)
    }
}

/// A cut's reference: the joint reference plus the tip path it realises.
#[derive(Debug, Clone, PartialEq)]
pub struct CutReference {
    pub spec: CutSpec,
    pub geometry: ArmGeometry,
    pub joints: JointReference,
    /// Desired tip pose per sample (x_r, y_r, θ_r of eq 3.2–3.4).
    pub tip: Vec<TipPose>,
    pub phases: PhaseIndices,
}

/// The angle equal to `angle_rad` modulo 2π that is nearest to `near_rad`, so that
/// orientation keyframes interpolate the short way round.
fn nearest_turn(angle_rad: f64, near_rad: f64) -> f64 {
    angle_rad + (2.0 * PI) * ((near_rad - angle_rad) / (2.0 * PI)).round()
}

/// Minimum-jerk time scaling 10s³ − 15s⁴ + 6s⁵ on s ∈ [0, 1].
pub fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

impl CutReference {
    /// Generates the reference for `spec` at `period_s` (0.01 s: 100 Hz).
    pub fn generate(
        spec: &CutSpec,
        geometry: &ArmGeometry,
        models: &[JointModel; 3],
        period_s: f64,
    ) -> Result<Self, ParamError> {
        spec.validate()?;
        positive("period_s", period_s)?;
        let [p1, p2, p3, p4] = spec.corners();
        let angle = |a: [f64; 2], b: [f64; 2]| (b[1] - a[1]).atan2(b[0] - a[0]);
        // Orientation keyframes (section 3.2.2): AB along the path + θ_AB during
        // penetration and at the start of the drag; top horizontal (carry) from p3 on.
        let theta_p2 = spec.theta_along(angle(p2, p3));
        let theta_p1 = nearest_turn(spec.theta_along(angle(p1, p2)), theta_p2);
        let theta_p3 = spec.carry_theta_rad;
        let theta_dump = spec.dump_theta_rad;
        let dump = [spec.dump_x_m, spec.dump_y_m];
        let steps = |d: f64| ((d / period_s).round() as usize).max(1);
        let (n_pen, n_drag, n_lift, n_dump) = (
            steps(spec.penetration_s),
            steps(spec.drag_s),
            steps(spec.lift_s),
            steps(spec.dump_s),
        );
        // (from, to, θ from, θ to, samples) per phase.
        type Segment = ([f64; 2], [f64; 2], f64, f64, usize);
        let segments: [Segment; 4] = [
            (p1, p2, theta_p1, theta_p2, n_pen),
            (p2, p3, theta_p2, theta_p3, n_drag),
            (p3, p4, theta_p3, theta_p3, n_lift),
            (p4, dump, theta_p3, theta_dump, n_dump),
        ];
        let mut tip = Vec::with_capacity(n_pen + n_drag + n_lift + n_dump + 1);
        for (a, b, ta, tb, n) in segments {
            for k in 0..n {
                let s = min_jerk(k as f64 / n as f64);
                tip.push(TipPose {
                    x_m: a[0] + (b[0] - a[0]) * s,
                    y_m: a[1] + (b[1] - a[1]) * s,
                    theta_rad: ta + (tb - ta) * s,
                });
            }
        }
        tip.push(TipPose {
            x_m: dump[0],
            y_m: dump[1],
            theta_rad: theta_dump,
        });
        let n = tip.len();
        let mut q: [Vec<f64>; 3] = std::array::from_fn(|_| Vec::with_capacity(n));
        for pose in &tip {
            let angles = geometry.inverse(pose)?;
            for j in 0..3 {
                q[j].push(angles[j]);
            }
        }
        let joints = JointReference::from_positions(q, models, period_s)?;
        Ok(Self {
            spec: *spec,
            geometry: *geometry,
            joints,
            tip,
            phases: PhaseIndices {
                penetration: 0,
                drag: n_pen,
                lift: n_pen + n_drag,
                dump: n_pen + n_drag + n_lift,
                end: n,
            },
        })
    }

    pub fn len(&self) -> usize {
        self.tip.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tip.is_empty()
    }

    /// The samples that make the cut (p1 to the end of the lift): the window of the
    /// pass metrics. The dump is free motion out of the soil and is not part of the cut.
    pub fn cut_window(&self) -> std::ops::Range<usize> {
        self.phases.penetration..self.phases.dump
    }
}
