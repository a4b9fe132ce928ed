//! Planar kinematics of the three-link arm (section 3.3, Appendix A Table A.1):
//! forward kinematics of the bucket tip, closed-form inverse kinematics from tip
//! position and bucket angle, and the Jacobian. Frame: x forward from the boom foot,
//! y up, angles counter-clockwise, DH convention (each joint angle relative to the
//! previous link).

use serde::{Deserialize, Serialize};

use crate::error::{ParamError, positive};

/// Joint angles q1 (boom), q2 (stick), q3 (bucket), rad.
pub type JointAngles = [f64; 3];

/// Bucket tip pose in the arm base frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TipPose {
    pub x_m: f64,
    pub y_m: f64,
    /// Bucket orientation θ = q1 + q2 + q3, rad.
    pub theta_rad: f64,
}

/// Link lengths of the arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArmGeometry {
    /// Boom a1, m.
    pub boom_m: f64,
    /// Stick a2, m.
    pub stick_m: f64,
    /// Bucket (joint to tooth tip) a3, m.
    pub bucket_m: f64,
}

impl Default for ArmGeometry {
    /// Komatsu PC05-7, Table A.1.
    fn default() -> Self {
        Self {
            boom_m: 1.730,
            stick_m: 0.930,
            bucket_m: 0.545,
        }
    }
}

impl ArmGeometry {
    pub fn new(boom_m: f64, stick_m: f64, bucket_m: f64) -> Result<Self, ParamError> {
        positive("boom_m", boom_m)?;
        positive("stick_m", stick_m)?;
        positive("bucket_m", bucket_m)?;
        Ok(Self {
            boom_m,
            stick_m,
            bucket_m,
        })
    }

    /// Positions of the stick joint, bucket joint and tooth tip, m.
    pub fn joint_positions(&self, q: &JointAngles) -> [[f64; 2]; 3] {
        let t1 = q[0];
        let t12 = q[0] + q[1];
        let t123 = t12 + q[2];
        let elbow = [self.boom_m * t1.cos(), self.boom_m * t1.sin()];
        let wrist = [
            elbow[0] + self.stick_m * t12.cos(),
            elbow[1] + self.stick_m * t12.sin(),
        ];
        let tip = [
            wrist[0] + self.bucket_m * t123.cos(),
            wrist[1] + self.bucket_m * t123.sin(),
        ];
        [elbow, wrist, tip]
    }

    /// Forward kinematics of the tooth tip (section 3.3).
    #[inline]
    pub fn forward(&self, q: &JointAngles) -> TipPose {
        let t1 = q[0];
        let t12 = q[0] + q[1];
        let t123 = t12 + q[2];
        TipPose {
            x_m: self.boom_m * t1.cos() + self.stick_m * t12.cos() + self.bucket_m * t123.cos(),
            y_m: self.boom_m * t1.sin() + self.stick_m * t12.sin() + self.bucket_m * t123.sin(),
            theta_rad: t123,
        }
    }

    /// Closed-form inverse kinematics. The backhoe configuration is the one with the
    /// stick folded below the boom (q2 < 0). Errors when the wrist is out of reach.
    pub fn inverse(&self, pose: &TipPose) -> Result<JointAngles, ParamError> {
        let unreachable = || ParamError::Unreachable {
            x_m: pose.x_m,
            y_m: pose.y_m,
            theta_rad: pose.theta_rad,
        };
        if !(pose.x_m.is_finite() && pose.y_m.is_finite() && pose.theta_rad.is_finite()) {
            return Err(unreachable());
        }
        let wx = pose.x_m - self.bucket_m * pose.theta_rad.cos();
        let wy = pose.y_m - self.bucket_m * pose.theta_rad.sin();
        let r2 = wx * wx + wy * wy;
        let c2 =
            (r2 - self.boom_m.powi(2) - self.stick_m.powi(2)) / (2.0 * self.boom_m * self.stick_m);
        if !(-1.0..=1.0).contains(&c2) {
            return Err(unreachable());
        }
        let q2 = -(1.0 - c2 * c2).sqrt().atan2(c2);
        let q1 =
            wy.atan2(wx) - (self.stick_m * q2.sin()).atan2(self.boom_m + self.stick_m * q2.cos());
        let q3 = pose.theta_rad - q1 - q2;
        Ok([q1, q2, q3])
    }

    /// Forward kinematics and the Jacobian together, sharing the trigonometry (the
    /// simulator needs both at every sub-step).
    #[inline]
    pub fn forward_and_jacobian(&self, q: &JointAngles) -> (TipPose, [[f64; 3]; 3]) {
        let t123 = q[0] + q[1] + q[2];
        let (s1, c1) = q[0].sin_cos();
        let (s12, c12) = (q[0] + q[1]).sin_cos();
        let (s123, c123) = t123.sin_cos();
        let (a1, a2, a3) = (self.boom_m, self.stick_m, self.bucket_m);
        let pose = TipPose {
            x_m: a1 * c1 + a2 * c12 + a3 * c123,
            y_m: a1 * s1 + a2 * s12 + a3 * s123,
            theta_rad: t123,
        };
        let jac = [
            [
                -a1 * s1 - a2 * s12 - a3 * s123,
                -a2 * s12 - a3 * s123,
                -a3 * s123,
            ],
            [pose.x_m, a2 * c12 + a3 * c123, a3 * c123],
            [1.0, 1.0, 1.0],
        ];
        (pose, jac)
    }

    /// Jacobian ∂(x, y, θ)/∂(q1, q2, q3), rows x, y, θ.
    pub fn jacobian(&self, q: &JointAngles) -> [[f64; 3]; 3] {
        let t1 = q[0];
        let t12 = q[0] + q[1];
        let t123 = t12 + q[2];
        let (s1, c1) = t1.sin_cos();
        let (s12, c12) = t12.sin_cos();
        let (s123, c123) = t123.sin_cos();
        let (a1, a2, a3) = (self.boom_m, self.stick_m, self.bucket_m);
        [
            [
                -a1 * s1 - a2 * s12 - a3 * s123,
                -a2 * s12 - a3 * s123,
                -a3 * s123,
            ],
            [
                a1 * c1 + a2 * c12 + a3 * c123,
                a2 * c12 + a3 * c123,
                a3 * c123,
            ],
            [1.0, 1.0, 1.0],
        ]
    }

    /// Joint torques (N·m) that balance a force (N) applied at the tooth tip: τ = Jᵀ F
    /// (x, y rows of the Jacobian only; a pure force has no moment term).
    pub fn tip_force_to_torques(&self, q: &JointAngles, force_n: [f64; 2]) -> [f64; 3] {
        let j = self.jacobian(q);
        [
            j[0][0] * force_n[0] + j[1][0] * force_n[1],
            j[0][1] * force_n[0] + j[1][1] * force_n[1],
            j[0][2] * force_n[0] + j[1][2] * force_n[1],
        ]
    }
}
