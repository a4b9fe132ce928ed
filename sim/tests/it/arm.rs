//! The rigid-body arm (arm.rs) on its own: the mass matrix is symmetric and positive
//! definite over the working range (every angle the cylinders reach) and gives the
//! links' kinetic energy, gravity is the gradient of the links' potential energy, and
//! without damping or actuation the arm conserves its energy, integrated with RK4 and
//! with the semi-implicit Euler step that `Excavator` takes.
#![allow(clippy::unwrap_used)]

use control_core::kinematics::{ArmGeometry, JointAngles};
use excavator_sim::MachineSpec;
use excavator_sim::arm::{ArmInertia, DynamicsTerms, solve3};
use excavator_sim::soil::GRAVITY_M_PER_S2;

/// Soil in the bucket: none, and more than a heaped bucket holds (0.03 m³).
const PAYLOADS_KG: [f64; 2] = [0.0, 60.0];

/// The default machine's arm with `payload_kg` of soil in the bucket.
#[derive(Clone, Copy)]
struct Arm {
    inertia: ArmInertia,
    geometry: ArmGeometry,
    payload_kg: f64,
}

/// One body: mass, centre of mass, moment of inertia, and the link it moves with.
type Body = (f64, [f64; 2], f64, usize);

impl Arm {
    fn new(payload_kg: f64) -> Self {
        let spec = MachineSpec::default();
        Self {
            inertia: spec.inertia,
            geometry: spec.geometry,
            payload_kg,
        }
    }

    fn terms(&self, q: &JointAngles, qd: &[f64; 3]) -> DynamicsTerms {
        self.inertia.terms(&self.geometry, q, qd, self.payload_kg)
    }

    /// The bodies written out from arm.rs's description, independently of its code:
    /// link i turns by φ_i = q_0 + … + q_i; its centre of mass is at `com_m[i]` in its
    /// frame, whose origin is the previous link's end; the payload is a point on the
    /// bucket.
    fn bodies(&self, q: &JointAngles) -> [Body; 4] {
        let phi = [q[0], q[0] + q[1], q[0] + q[1] + q[2]];
        let rot = |a: f64, v: [f64; 2]| {
            [
                a.cos() * v[0] - a.sin() * v[1],
                a.sin() * v[0] + a.cos() * v[1],
            ]
        };
        let add = |a: [f64; 2], b: [f64; 2]| [a[0] + b[0], a[1] + b[1]];
        let elbow = rot(phi[0], [self.geometry.boom_m, 0.0]);
        let wrist = add(elbow, rot(phi[1], [self.geometry.stick_m, 0.0]));
        let origins = [[0.0, 0.0], elbow, wrist];
        let i = &self.inertia;
        let link = |k: usize| {
            (
                i.mass_kg[k],
                add(origins[k], rot(phi[k], i.com_m[k])),
                i.inertia_kg_m2[k],
                k,
            )
        };
        let payload = add(wrist, rot(phi[2], i.payload_com_m));
        [
            link(0),
            link(1),
            link(2),
            (self.payload_kg, payload, 0.0, 2),
        ]
    }

    fn potential_j(&self, q: &JointAngles) -> f64 {
        self.bodies(q)
            .iter()
            .map(|(m, p, _, _)| m * GRAVITY_M_PER_S2 * p[1])
            .sum()
    }

    /// ½ q̇ᵀ M(q) q̇ with arm.rs's mass matrix.
    fn kinetic_j(&self, q: &JointAngles, qd: &[f64; 3]) -> f64 {
        let m = self.terms(q, qd).mass;
        let mut t = 0.0;
        for a in 0..3 {
            for b in 0..3 {
                t += 0.5 * qd[a] * m[a][b] * qd[b];
            }
        }
        t
    }

    fn energy_j(&self, q: &JointAngles, qd: &[f64; 3]) -> f64 {
        self.kinetic_j(q, qd) + self.potential_j(q)
    }

    /// Joint accelerations with no actuation and no damping: M q̈ = −(c + g).
    fn acceleration(&self, q: &JointAngles, qd: &[f64; 3]) -> [f64; 3] {
        let terms = self.terms(q, qd);
        solve3(&terms.mass, &terms.bias_nm.map(|b| -b))
    }
}

/// The angles each joint's cylinder reaches, from fully retracted to fully extended.
fn working_range() -> [(f64, f64); 3] {
    MachineSpec::default().cylinders.map(|c| {
        let (a, b) = (c.angle_at(0.0), c.angle_at(c.stroke_m));
        (a.min(b), a.max(b))
    })
}

/// `n` angles per joint spanning the working range, every combination.
fn grid(n: usize) -> Vec<JointAngles> {
    let range = working_range();
    let at =
        |j: usize, i: usize| range[j].0 + (range[j].1 - range[j].0) * i as f64 / (n - 1) as f64;
    let mut out = Vec::new();
    for a in 0..n {
        for b in 0..n {
            for c in 0..n {
                out.push([at(0, a), at(1, b), at(2, c)]);
            }
        }
    }
    out
}

#[test]
fn the_mass_matrix_is_symmetric_and_positive_definite_over_the_working_range() {
    for arm in PAYLOADS_KG.map(Arm::new) {
        for q in grid(9) {
            let m = arm.terms(&q, &[0.3, -0.2, 0.5]).mass;
            let at = format!("q = {q:?}, payload {} kg: {m:?}", arm.payload_kg);
            for a in 0..3 {
                for b in 0..a {
                    assert!(
                        (m[a][b] - m[b][a]).abs() <= 1e-12 * m[0][0].abs(),
                        "M not symmetric at {at}"
                    );
                }
            }
            // Sylvester: every leading principal minor positive.
            let minor2 = m[0][0] * m[1][1] - m[0][1] * m[1][0];
            let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
            assert!(
                m[0][0] > 0.0 && minor2 > 0.0 && det > 0.0,
                "M not positive definite at {at}"
            );
            // The velocity does not enter M.
            assert_eq!(m, arm.terms(&q, &[0.0; 3]).mass, "{at}");
        }
    }
}

#[test]
fn the_mass_matrix_gives_the_links_kinetic_energy() {
    // Σ ½ m |v|² + ½ I ω² of the bodies, with v by central differences along q̇.
    let qd = [0.4, -0.7, 1.1];
    let eps = 1e-6;
    for arm in PAYLOADS_KG.map(Arm::new) {
        for q in grid(4) {
            let ahead = arm.bodies(&std::array::from_fn(|j| q[j] + eps * qd[j]));
            let behind = arm.bodies(&std::array::from_fn(|j| q[j] - eps * qd[j]));
            let mut expected = 0.0;
            for ((m, p1, inertia, link), (_, p0, _, _)) in ahead.iter().zip(&behind) {
                let v = [(p1[0] - p0[0]) / (2.0 * eps), (p1[1] - p0[1]) / (2.0 * eps)];
                let omega: f64 = qd[..=*link].iter().sum();
                expected += 0.5 * m * (v[0] * v[0] + v[1] * v[1]) + 0.5 * inertia * omega * omega;
            }
            let t = arm.kinetic_j(&q, &qd);
            assert!(
                (t - expected).abs() < 1e-6 * expected,
                "q = {q:?}, payload {} kg: ½q̇ᵀMq̇ = {t}, bodies {expected}",
                arm.payload_kg
            );
        }
    }
}

#[test]
fn gravity_is_the_gradient_of_the_potential_energy() {
    let eps = 1e-6;
    for arm in PAYLOADS_KG.map(Arm::new) {
        for q in grid(5) {
            // At rest the bias torque is gravity alone.
            let g = arm.terms(&q, &[0.0; 3]).bias_nm;
            for j in 0..3 {
                let (mut up, mut down) = (q, q);
                up[j] += eps;
                down[j] -= eps;
                let dv = (arm.potential_j(&up) - arm.potential_j(&down)) / (2.0 * eps);
                assert!(
                    (g[j] - dv).abs() < 1e-5 * (1.0 + dv.abs()),
                    "q = {q:?}, payload {} kg, joint {j}: g = {}, ∂V/∂q = {dv}",
                    arm.payload_kg,
                    g[j]
                );
            }
        }
    }
}

/// Lets the arm fall from mid-range at rest for 3 s, stepping by `h` with `step`;
/// returns the largest change of total energy relative to the largest kinetic energy.
fn energy_drift(arm: Arm, h: f64, step: impl Fn(&mut JointAngles, &mut [f64; 3], f64)) -> f64 {
    let mut q: JointAngles = working_range().map(|(lo, hi)| 0.5 * (lo + hi));
    let mut qd = [0.0; 3];
    let e0 = arm.energy_j(&q, &qd);
    let (mut worst, mut kinetic_max) = (0.0_f64, 0.0_f64);
    for _ in 0..(3.0 / h).round() as usize {
        step(&mut q, &mut qd, h);
        worst = worst.max((arm.energy_j(&q, &qd) - e0).abs());
        kinetic_max = kinetic_max.max(arm.kinetic_j(&q, &qd));
    }
    assert!(kinetic_max > 100.0, "the arm barely moved: {kinetic_max} J");
    worst / kinetic_max
}

#[test]
fn without_damping_or_actuation_the_arm_conserves_its_energy() {
    for arm in PAYLOADS_KG.map(Arm::new) {
        let payload = arm.payload_kg;
        // Classic RK4 at 1 ms: the dynamics terms themselves conserve energy.
        let rk4 = energy_drift(arm, 1e-3, |q, qd, h| {
            let f = |q: &JointAngles, qd: &[f64; 3]| (*qd, arm.acceleration(q, qd));
            let shift = |x: &[f64; 3], d: &[f64; 3], s: f64| -> [f64; 3] {
                std::array::from_fn(|j| x[j] + s * d[j])
            };
            let (k1q, k1v) = f(q, qd);
            let (k2q, k2v) = f(&shift(q, &k1q, h / 2.0), &shift(qd, &k1v, h / 2.0));
            let (k3q, k3v) = f(&shift(q, &k2q, h / 2.0), &shift(qd, &k2v, h / 2.0));
            let (k4q, k4v) = f(&shift(q, &k3q, h), &shift(qd, &k3v, h));
            for j in 0..3 {
                q[j] += h / 6.0 * (k1q[j] + 2.0 * k2q[j] + 2.0 * k3q[j] + k4q[j]);
                qd[j] += h / 6.0 * (k1v[j] + 2.0 * k2v[j] + 2.0 * k3v[j] + k4v[j]);
            }
        });
        // The simulator's own step at its substep: the velocity from the acceleration at
        // the start, the position with the step's mean velocity (the displacement the
        // cylinders' chambers see). Its error is first order (half the step, half the
        // drift; from h/2 on: at h the unloaded arm's worst drift is 8.6e-3 against 6.3e-3
        // at h/2 and 2.8e-3 at h/4), not energy the terms create.
        let h = control_core::CONTROL_PERIOD_S / MachineSpec::default().substeps as f64;
        let euler = |h: f64| {
            energy_drift(arm, h, |q, qd, h| {
                let qdd = arm.acceleration(q, qd);
                for j in 0..3 {
                    let before = qd[j];
                    qd[j] += h * qdd[j];
                    q[j] += 0.5 * h * (before + qd[j]);
                }
            })
        };
        let (full, half, quarter) = (euler(h), euler(h / 2.0), euler(h / 4.0));
        println!(
            "payload {payload} kg: energy drift RK4 {rk4:.2e}; the simulator's step {full:.2e} at \
             {h} s, {half:.2e} at half that, {quarter:.2e} at a quarter"
        );
        assert!(
            rk4 < 1e-6,
            "RK4, payload {payload} kg: drift {rk4:.2e} of the kinetic energy"
        );
        assert!(
            full < 0.03,
            "the simulator's step, payload {payload} kg: drift {full:.2e} of the kinetic energy"
        );
        assert!(
            (1.7..2.3).contains(&(half / quarter)),
            "the simulator's step, payload {payload} kg: drift {half:.2e} at h/2, {quarter:.2e} at h/4"
        );
    }
}
