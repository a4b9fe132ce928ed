//! Rigid-body dynamics of the three-link arm (Table A.1): mass matrix, Coriolis and
//! centripetal terms, and gravity, for `M(q) q̈ + c(q, q̇) + g(q) = τ`. Planar links
//! rotating about z; link i's centre of mass is given in its own frame (x along the
//! link from its proximal joint, y perpendicular, counter-clockwise).

use serde::{Deserialize, Serialize};

use crate::soil::GRAVITY_M_PER_S2;
use control_core::kinematics::{ArmGeometry, JointAngles};

/// Inertial parameters of the links.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArmInertia {
    /// Link + cylinder assembly masses, kg (Table A.1: 71, 42, 35; arm ≈ 150 kg, Table A.2).
    pub mass_kg: [f64; 3],
    /// Centre of mass in the link frame, m (Table A.1).
    pub com_m: [[f64; 2]; 3],
    /// Moment of inertia about the centre of mass, kg·m² (Table A.1).
    pub inertia_kg_m2: [f64; 3],
    /// Centre of the bucket's payload in the bucket frame, m.
    pub payload_com_m: [f64; 2],
}

impl Default for ArmInertia {
    fn default() -> Self {
        Self {
            mass_kg: [71.0, 42.0, 35.0],
            com_m: [[0.795, 0.226], [0.368, 0.067], [0.207, 0.132]],
            inertia_kg_m2: [47.94, 5.58, 2.21],
            // Soil sits inside the bucket, between the joint and the teeth, on the
            // concave side.
            payload_com_m: [0.30, 0.12],
        }
    }
}

/// Dynamics terms at one state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DynamicsTerms {
    pub mass: [[f64; 3]; 3],
    /// c(q, q̇) + g(q): everything on the left but M q̈, N·m.
    pub bias_nm: [f64; 3],
}

#[inline]
fn rot((s, c): (f64, f64), v: [f64; 2]) -> [f64; 2] {
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

#[inline]
fn perp(v: [f64; 2]) -> [f64; 2] {
    [-v[1], v[0]]
}

impl ArmInertia {
    /// Mass matrix and bias torques with `payload_kg` of soil in the bucket.
    pub fn terms(
        &self,
        geometry: &ArmGeometry,
        q: &JointAngles,
        qd: &[f64; 3],
        payload_kg: f64,
    ) -> DynamicsTerms {
        let phi = [q[0], q[0] + q[1], q[0] + q[1] + q[2]];
        let sc = phi.map(f64::sin_cos);
        let omega = [qd[0], qd[0] + qd[1], qd[0] + qd[1] + qd[2]];
        let lengths = [geometry.boom_m, geometry.stick_m];
        // Joint origins o1 = 0, o2 (elbow), o3 (wrist), and their velocities.
        let mut origin = [[0.0; 2]; 3];
        let mut origin_vel = [[0.0; 2]; 3];
        for i in 1..3 {
            let link = rot(sc[i - 1], [lengths[i - 1], 0.0]);
            origin[i] = [origin[i - 1][0] + link[0], origin[i - 1][1] + link[1]];
            let v = perp(link);
            origin_vel[i] = [
                origin_vel[i - 1][0] + omega[i - 1] * v[0],
                origin_vel[i - 1][1] + omega[i - 1] * v[1],
            ];
        }
        // Bodies: the three links and the payload (a point mass on link 3).
        let bodies: [(usize, f64, [f64; 2], f64); 4] = [
            (0, self.mass_kg[0], self.com_m[0], self.inertia_kg_m2[0]),
            (1, self.mass_kg[1], self.com_m[1], self.inertia_kg_m2[1]),
            (2, self.mass_kg[2], self.com_m[2], self.inertia_kg_m2[2]),
            (2, payload_kg.max(0.0), self.payload_com_m, 0.0),
        ];
        let mut mass = [[0.0; 3]; 3];
        let mut bias = [0.0; 3];
        for (link, m, com, inertia) in bodies {
            if m == 0.0 {
                continue;
            }
            let r = rot(sc[link], com);
            let p = [origin[link][0] + r[0], origin[link][1] + r[1]];
            let v_rel = perp(r);
            let v = [
                origin_vel[link][0] + omega[link] * v_rel[0],
                origin_vel[link][1] + omega[link] * v_rel[1],
            ];
            // Linear Jacobian columns: ∂p/∂q_k = ẑ × (p − o_k) for joints k ≤ link.
            let mut jv = [[0.0; 2]; 3];
            // Velocity-product acceleration J̇ q̇ = Σ_k q̇_k ẑ × (v − v_ok).
            let mut jdot_qd = [0.0; 2];
            for k in 0..=link {
                jv[k] = perp([p[0] - origin[k][0], p[1] - origin[k][1]]);
                let dv = perp([v[0] - origin_vel[k][0], v[1] - origin_vel[k][1]]);
                jdot_qd[0] += qd[k] * dv[0];
                jdot_qd[1] += qd[k] * dv[1];
            }
            for a in 0..3 {
                for b in 0..3 {
                    mass[a][b] += m * (jv[a][0] * jv[b][0] + jv[a][1] * jv[b][1]);
                    if a <= link && b <= link {
                        mass[a][b] += inertia;
                    }
                }
                // Coriolis/centripetal (m Jᵀ J̇ q̇) and gravity (m g ∂y/∂q).
                bias[a] += m * (jv[a][0] * jdot_qd[0] + jv[a][1] * jdot_qd[1])
                    + m * GRAVITY_M_PER_S2 * jv[a][1];
            }
        }
        DynamicsTerms {
            mass,
            bias_nm: bias,
        }
    }
}

/// Solves the 3×3 system `m x = b` (m symmetric positive definite) by Cramer's rule.
#[inline]
pub fn solve3(m: &[[f64; 3]; 3], b: &[f64; 3]) -> [f64; 3] {
    let det = |a: &[[f64; 3]; 3]| {
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    };
    let d = det(m);
    let mut x = [0.0; 3];
    for (c, xc) in x.iter_mut().enumerate() {
        let mut a = *m;
        for r in 0..3 {
            a[r][c] = b[r];
        }
        *xc = det(&a) / d;
    }
    x
}
