//! The simulated excavator (docs/simulation.md): a Komatsu PC05-7 arm with gravity and
//! rigid-body dynamics, cylinders, D633 flow-control valves on one shared
//! pump/accumulator supply with relief, soil resistance from the fundamental equation
//! of earthmoving on the cutting depth, a terrain profile carved by the bucket, bucket
//! fill, pushing when full and dumping, a seeded heterogeneous soil, tramming, 12-bit
//! encoders and port pressure transducers.
//!
//! Pure and deterministic: no IO, no clock, no global state; the same seed and the same
//! commands give bit-identical outputs. [`Excavator::step`] advances one control period
//! (10 ms) in fixed sub-steps (1 ms; the stiffest hydraulic mode is about 75 rad/s),
//! the hydraulics and the arm together at second order (trapezoidal pressures, mid-step
//! forces, the position with the step's mean velocity), and allocates nothing.

pub mod arm;
pub mod contact;
pub mod experiments;
pub mod floor;
pub mod hydraulics;
pub mod lockstep;
pub mod predictability;
pub mod soil;
pub mod tillage;
pub mod tune;
pub mod validation;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use arm::{ArmInertia, solve3};
use control_core::error::{ParamError, non_negative, positive};
use control_core::joint::{Joint, JointModel};
use control_core::kinematics::{ArmGeometry, JointAngles};
use hydraulics::{CylinderSpec, SupplySpec, ValveSpec, valve_conductances, valve_flows};
use soil::{CuttingTool, GRAVITY_M_PER_S2, Ground, SoilSpec};

use control_core::sensors::EncoderCalibration;
pub use control_core::sensors::{ENCODER_COUNTS, ENCODER_RESOLUTION_RAD};

/// The bucket.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BucketSpec {
    /// Cutting width, m (PC05-7 standard bucket, about 0.4 m).
    pub width_m: f64,
    /// Heaped capacity, m³ of loose soil: [`BucketSpec::heaped_capacity_m3`] of the
    /// bucket's width and face height (ISO 7451's rating; the thesis and the PC05-7's
    /// manual it cites give no figure).
    pub capacity_m3: f64,
    /// Angle from the floor segment AB to the joint→tooth line, rad (same geometry as
    /// the reference's orientation rule, section 3.2.2).
    pub floor_angle_rad: f64,
    /// Rake angle of the cutting face when the floor runs along the motion, rad.
    pub nominal_rake_rad: f64,
    /// Fraction of the resistance left when pulling straight up out of sheared soil
    /// (Jarzebowski et al. 1995, section 3.2.2: the soil above the bucket is already
    /// sheared, so lifting meets much less resistance than cutting).
    pub lift_resistance_factor: f64,
    /// Thickness of the bucket lip, m: the least layer a bucket plunging into soil cuts.
    pub lip_thickness_m: f64,
    /// Height of the bucket face, m: the most soil depth it engages at once.
    pub face_height_m: f64,
    /// Steepest effective rake angle, rad: a badly oriented bucket pushes soil with its
    /// face or slides on its back, and the wedge model stops applying beyond this.
    pub max_rake_rad: f64,
    /// Fraction of the heap pushed ahead of a full bucket that the lift carries out of
    /// the cut (the rest falls back where the bucket leaves the soil). None: the heaped
    /// capacity already counts the heap a bucket holds above its strike plane at the
    /// soil's repose (ISO 7451, SAE J296: 1:1), so what a full bucket pushes beyond it
    /// lies ahead of the bucket, not in it, and nothing holds it up when the bucket
    /// leaves the cut.
    pub heap_carried_fraction: f64,
    /// Bucket angle θ beyond which an open bucket out of the soil empties, rad.
    pub dump_theta_rad: f64,
    /// Time to empty a full bucket, s.
    pub dump_time_s: f64,
}

impl BucketSpec {
    /// The heaped capacity of a hoe bucket `width_m` wide whose face is `face_height_m`
    /// high, m³, by ISO 7451's rating (SAE J296 alike): the struck volume under the
    /// strike plane plus the heap above it at a 1:1 slope. The struck volume is the side
    /// plate's area times the width; the side plate is taken as a quadrant of the face
    /// height (the strike plane from the lip to the back sheet as long as the face is
    /// high, the shell a circular arc between them: `π h² / 4`). The heap at 1:1 over
    /// the strike plane, `h` long and `w` wide (h ≤ w), is a hip roof of height h/2:
    /// `w h² / 4 − h³ / 12`. For 0.40 m × 0.30 m: 0.0283 + 0.0068 = 0.035 m³.
    pub fn heaped_capacity_m3(width_m: f64, face_height_m: f64) -> f64 {
        let (w, h) = (width_m.max(0.0), face_height_m.max(0.0));
        let struck = w * std::f64::consts::FRAC_PI_4 * h * h;
        // The hip roof: a gable of length w − l and a square pyramid of base l × l,
        // l = min(w, h), height l/2.
        let l = w.min(h);
        let heap = l * l / 4.0 * (w.max(h) - l) + l * l * l / 6.0;
        struck + heap
    }
}

impl Default for BucketSpec {
    fn default() -> Self {
        const WIDTH_M: f64 = 0.40;
        const FACE_HEIGHT_M: f64 = 0.30;
        Self {
            width_m: WIDTH_M,
            capacity_m3: Self::heaped_capacity_m3(WIDTH_M, FACE_HEIGHT_M),
            floor_angle_rad: 40f64.to_radians(),
            nominal_rake_rad: 40f64.to_radians(),
            lift_resistance_factor: 0.2,
            max_rake_rad: 70f64.to_radians(),
            face_height_m: FACE_HEIGHT_M,
            lip_thickness_m: 0.04,
            heap_carried_fraction: 0.0,
            dump_theta_rad: 4.4,
            dump_time_s: 0.6,
        }
    }
}

/// Everything that parameterises the machine (not the soil).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MachineSpec {
    pub geometry: ArmGeometry,
    pub inertia: ArmInertia,
    pub cylinders: [CylinderSpec; 3],
    pub valves: [ValveSpec; 3],
    pub supply: SupplySpec,
    pub bucket: BucketSpec,
    /// Encoder zero per joint: angle = offset + counts · resolution, rad.
    pub encoder_offset_rad: [f64; 3],
    /// Standard deviation of the port pressure transducer noise, Pa.
    pub pressure_noise_pa: f64,
    /// Travel speed when tramming, m/s (Table A.2: 1.8 km/h).
    pub travel_speed_m_per_s: f64,
    /// Integration sub-steps per control period.
    pub substeps: usize,
    /// The soil's creeping contact, for the step-size study only: it stops only the
    /// tip's motion along its heading, so a stalled bucket creeps sideways by an amount
    /// of the order of the step (docs/simulation.md, "Step dependence"). Off, the
    /// default, the contact is exact ([`contact`]): one implicit impulse within the
    /// soil's strength per direction, independent of the step.
    #[serde(default)]
    pub creeping_soil_contact: bool,
}

impl MachineSpec {
    /// How the controller reads this machine's encoders.
    pub fn encoders(&self) -> EncoderCalibration {
        EncoderCalibration {
            offset_rad: self.encoder_offset_rad,
        }
    }
}

impl Default for MachineSpec {
    fn default() -> Self {
        let cylinders = Joint::ALL.map(CylinderSpec::pc05);
        let supply = SupplySpec::default();
        // Valves sized at a mid-range supply pressure (the accumulator works between the
        // 7 MPa pre-charge and the 18.6 MPa relief), then trimmed so that identifying
        // eq (3.1) from up-and-down steps gives Table 3.1's K_v: the unloaded sizing
        // ignores gravity, which makes the boom run faster down than up (`excavator
        // identify` reproduces the check; docs/simulation.md).
        const FLOW_TRIM: [f64; 3] = [0.79, 0.99, 1.0];
        let valves = std::array::from_fn(|j| {
            let mut v =
                ValveSpec::sized_for(&JointModel::thesis(Joint::ALL[j]), &cylinders[j], 14e6);
            v.flow_coefficient *= FLOW_TRIM[j];
            v
        });
        Self {
            geometry: ArmGeometry::default(),
            inertia: ArmInertia::default(),
            cylinders,
            valves,
            supply,
            bucket: BucketSpec::default(),
            encoder_offset_rad: EncoderCalibration::default().offset_rad,
            pressure_noise_pa: 0.05e6,
            travel_speed_m_per_s: control_core::sequence::TRAVEL_SPEED_M_PER_S,
            substeps: 10,
            creeping_soil_contact: false,
        }
    }
}

/// What the PLCs measure (Appendix A).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorReadings {
    /// 12-bit absolute encoder counts, boom/stick/bucket.
    pub encoder_counts: [u16; 3],
    /// Valve port pressures (A, B) per joint, Pa.
    pub port_pressure_pa: [[f64; 2]; 3],
    pub supply_pressure_pa: f64,
}

/// Ground truth the controller never sees (for metrics, plots, tests).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthState {
    pub time_s: f64,
    pub joint_rad: [f64; 3],
    pub joint_rate_rad_per_s: [f64; 3],
    /// Machine (boom foot) position along the trench, world x, m.
    pub base_x_m: f64,
    /// Bucket tip, world frame, m.
    pub tip_world_m: [f64; 2],
    /// Soil resistance at the tip, N (world frame).
    pub soil_force_n: [f64; 2],
    /// Loose soil in the bucket, m³.
    pub bucket_fill_m3: f64,
    /// Bank volume dumped since the start, m³.
    pub dumped_m3: f64,
    /// Bank volume pushed over the rim of the cut by a full bucket since the start, m³.
    pub spilled_m3: f64,
    pub supply_pressure_pa: f64,
    pub spool: [f64; 3],
    /// Extension: chamber pressures (head A, rod B) per joint, Pa.
    pub chamber_pressure_pa: [[f64; 2]; 3],
}

impl TruthState {
    /// Joints whose cylinder is pressure-limited: the chamber the valve feeds is within
    /// `margin_pa` of the supply (no pressure drop left across the valve to drive flow)
    /// or at its port relief, so more command cannot give more force (the "time
    /// at relief pressure").
    pub fn pressure_limited(&self, spec: &MachineSpec, margin_pa: f64) -> [bool; 3] {
        std::array::from_fn(|j| {
            let opening = self.spool[j] * spec.cylinders[j].direction;
            if opening.abs() < 1e-3 {
                return false;
            }
            let fed = self.chamber_pressure_pa[j][usize::from(opening < 0.0)];
            fed >= self.supply_pressure_pa - margin_pa
                || fed >= spec.supply.port_relief_pa - margin_pa
        })
    }
}

/// Counterfactual switches of the simulated physics, for diagnostics only (the
/// decomposition of the last-pass floor): each removes one cause so that its share of
/// the error can be measured. The product never sets them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counterfactual {
    /// The soil offers no resistance (it is still carved and still fills the bucket).
    pub no_soil_force: bool,
    /// A full bucket's heap rides out of the cut with it instead of falling back.
    pub no_heap_fallback: bool,
}

/// One cylinder's chamber-pressure step, linear in the piston's velocity change over
/// the sub-step: Δp_A = `ka` (`fa` − ½ A Δẋ), Δp_B = `kb` (`fb` + ½ B Δẋ).
#[derive(Debug, Clone, Copy, Default)]
struct ChamberStep {
    ka: f64,
    kb: f64,
    fa: f64,
    fb: f64,
}

/// Deterministic random source for sensor noise.
#[derive(Debug, Clone)]
struct Noise {
    rng: ChaCha8Rng,
    normal: Normal<f64>,
}

/// The excavator and its ground.
#[derive(Debug, Clone)]
pub struct Excavator {
    spec: MachineSpec,
    ground: Ground,
    time_s: f64,
    base_x_m: f64,
    q: JointAngles,
    qd: [f64; 3],
    spool: [f64; 3],
    pressure_pa: [[f64; 2]; 3],
    supply_pa: f64,
    /// Loose volume in the bucket, m³.
    fill_m3: f64,
    /// Thickness of the layer being cut, m, and the path-weighted sums it comes from
    /// (see `substep`).
    cut_thickness_m: f64,
    cut_area_m2: f64,
    cut_path_m: f64,
    /// Loose soil pushed ahead of a full bucket, m³, and where it was last pushed.
    heap_m3: f64,
    heap_x_m: f64,
    /// Loose soil heaped on the bucket after leaving the cut, m³ (dumped with it).
    carried_m3: f64,
    dumped_bank_m3: f64,
    /// Bank volume spilled over the rim of the cut, m³.
    spilled_bank_m3: f64,
    soil_force_n: [f64; 2],
    noise: Noise,
    counterfactual: Counterfactual,
    /// Height of the boom foot above where the machine started, m (it stood on a
    /// mound or at the edge of a pit: [`Excavator::set_stand_height_m`]).
    base_y_m: f64,
}

impl Excavator {
    /// A machine at rest at joint angles `q`, boom foot at world x = `base_x_m`, on
    /// flat ground at `surface_y_m` (relative to the boom foot), with the soil's field
    /// drawn from `seed`. The supply starts charged to the relief pressure and every
    /// cylinder's pressures hold the arm still against gravity.
    pub fn new(
        spec: MachineSpec,
        soil: SoilSpec,
        q: JointAngles,
        base_x_m: f64,
        surface_y_m: f64,
        seed: u64,
    ) -> Result<Self, ParamError> {
        positive("bucket width_m", spec.bucket.width_m)?;
        positive("bucket capacity_m3", spec.bucket.capacity_m3)?;
        let carried = spec.bucket.heap_carried_fraction;
        if !(0.0..=1.0).contains(&carried) {
            return Err(ParamError::OutOfRange {
                name: "bucket heap_carried_fraction",
                value: carried,
                min: 0.0,
                max: 1.0,
            });
        }
        non_negative("pressure_noise_pa", spec.pressure_noise_pa)?;
        positive("travel_speed_m_per_s", spec.travel_speed_m_per_s)?;
        for c in &spec.cylinders {
            positive("cylinder moment_arm_m", c.moment_arm_m)?;
            positive("cylinder stroke_m", c.stroke_m)?;
        }
        let ground = Ground::new(soil, surface_y_m, base_x_m - 12.0, base_x_m + 4.0, seed)?;
        let normal = Normal::new(0.0, spec.pressure_noise_pa.max(0.0)).map_err(|_| {
            ParamError::NotFinite {
                name: "pressure_noise_pa",
                value: spec.pressure_noise_pa,
            }
        })?;
        let mut machine = Self {
            spec,
            ground,
            time_s: 0.0,
            base_x_m,
            q,
            qd: [0.0; 3],
            spool: [0.0; 3],
            pressure_pa: [[0.0; 2]; 3],
            supply_pa: spec.supply.relief_pa,
            fill_m3: 0.0,
            heap_m3: 0.0,
            heap_x_m: 0.0,
            cut_thickness_m: 0.0,
            cut_area_m2: 0.0,
            cut_path_m: 0.0,
            carried_m3: 0.0,
            dumped_bank_m3: 0.0,
            spilled_bank_m3: 0.0,
            soil_force_n: [0.0; 2],
            noise: Noise {
                rng: ChaCha8Rng::seed_from_u64(seed ^ 0x005e_ed0f_5e45),
                normal,
            },
            counterfactual: Counterfactual::default(),
            base_y_m: 0.0,
        };
        machine.balance_pressures();
        Ok(machine)
    }

    /// Chamber pressures that hold the current posture against gravity, with the rod
    /// side at a moderate preload.
    fn balance_pressures(&mut self) {
        let terms =
            self.spec
                .inertia
                .terms(&self.spec.geometry, &self.q, &[0.0; 3], self.payload_kg());
        for j in 0..3 {
            let c = &self.spec.cylinders[j];
            // τ = dir · r · (p_A A − p_B B) must equal the gravity torque.
            let force = terms.bias_nm[j] / (c.direction * c.moment_arm_m);
            let preload = 2.0e6;
            let pa = (force + preload * c.rod_area_m2()) / c.head_area_m2();
            let (pa, pb) = if pa >= self.spec.supply.tank_pa {
                (pa, preload)
            } else {
                (2.0e6, (2.0e6 * c.head_area_m2() - force) / c.rod_area_m2())
            };
            self.pressure_pa[j] = [pa.clamp(1e4, 20e6), pb.clamp(1e4, 20e6)];
        }
    }

    pub fn spec(&self) -> &MachineSpec {
        &self.spec
    }

    /// Remove causes from the physics from now on (diagnostics only).
    pub fn set_counterfactual(&mut self, counterfactual: Counterfactual) {
        self.counterfactual = counterfactual;
    }

    pub fn ground(&self) -> &Ground {
        &self.ground
    }

    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    pub fn joint_rad(&self) -> JointAngles {
        self.q
    }

    pub fn base_x_m(&self) -> f64 {
        self.base_x_m
    }

    fn payload_kg(&self) -> f64 {
        (self.fill_m3 + self.carried_m3) / self.ground.spec().swell_factor
            * self.ground.spec().density_kg_per_m3
    }

    /// Ground truth for metrics and plots.
    pub fn truth(&self) -> TruthState {
        let tip = self.spec.geometry.forward(&self.q);
        TruthState {
            time_s: self.time_s,
            joint_rad: self.q,
            joint_rate_rad_per_s: self.qd,
            base_x_m: self.base_x_m,
            tip_world_m: [self.base_x_m + tip.x_m, self.base_y_m + tip.y_m],
            soil_force_n: self.soil_force_n,
            bucket_fill_m3: self.fill_m3,
            dumped_m3: self.dumped_bank_m3,
            spilled_m3: self.spilled_bank_m3,
            supply_pressure_pa: self.supply_pa,
            spool: self.spool,
            chamber_pressure_pa: self.pressure_pa,
        }
    }

    /// Encoder counts of a joint angle.
    pub fn encoder_counts(&self, joint: usize, angle_rad: f64) -> u16 {
        self.spec.encoders().counts(joint, angle_rad)
    }

    /// Sample the sensors (encoders quantised to 12 bits, pressures with transducer noise).
    pub fn read_sensors(&mut self) -> SensorReadings {
        let mut port = self.pressure_pa;
        if self.spec.pressure_noise_pa > 0.0 {
            for p in port.iter_mut().flatten() {
                *p += self.noise.normal.sample(&mut self.noise.rng);
            }
        }
        SensorReadings {
            encoder_counts: std::array::from_fn(|j| self.encoder_counts(j, self.q[j])),
            port_pressure_pa: port,
            supply_pressure_pa: self.supply_pa,
        }
    }

    /// Joint angles as the controller sees them (through the encoders).
    pub fn measured_rad(&self) -> [f64; 3] {
        let encoders = self.spec.encoders();
        std::array::from_fn(|j| encoders.angle_rad(j, encoders.counts(j, self.q[j])))
    }

    /// Move the machine along the trench by `dx_m` (negative: backwards). The arm is
    /// held; the terrain stays where it is in the world. Takes travel time.
    pub fn tram(&mut self, dx_m: f64) -> f64 {
        let duration_s = dx_m.abs() / self.spec.travel_speed_m_per_s;
        self.base_x_m += dx_m;
        self.time_s += duration_s;
        self.qd = [0.0; 3];
        duration_s
    }

    /// Stands the machine `height_m` above where it started (driven onto a mound, or to
    /// the edge of a pit), the arm held and the terrain where it is in the world: from
    /// there the cut's path can be in the air, as a tuner's free-motion passes need
    /// (section 3.1.4). A non-finite height is ignored.
    pub fn set_stand_height_m(&mut self, height_m: f64) {
        if height_m.is_finite() {
            self.base_y_m = height_m;
        }
    }

    /// Height of the boom foot above where the machine started, m.
    pub fn stand_height_m(&self) -> f64 {
        self.base_y_m
    }

    /// Travel by `dx_m` during the current period (the tracks driven by the PLC); the
    /// step that follows advances time. The terrain stays where it is in the world.
    pub fn travel(&mut self, dx_m: f64) {
        if dx_m.is_finite() {
            self.base_x_m += dx_m;
        }
    }

    /// Advance one control period `period_s` with valve commands (mA, clamped to the
    /// valves' ±10 mA). Non-finite commands are treated as neutral.
    pub fn step(&mut self, command_ma: [f64; 3], period_s: f64) {
        let substeps = self.spec.substeps.max(1);
        let h = period_s / substeps as f64;
        let command = command_ma.map(|u| if u.is_finite() { u } else { 0.0 });
        // The spool's exact first-order step over a sub-step, and the fraction of it its
        // mean over the sub-step has covered: the flows take the mean, not the end value,
        // which at a 1 ms step would open the valve half a step early (a lead that
        // shrinks with the step and changes the loop's phase).
        let spool_gain = self
            .spec
            .valves
            .map(|v| 1.0 - (-h / v.spool_time_constant_s).exp());
        let spool_mean_gain = std::array::from_fn(|j| {
            1.0 - spool_gain[j] * self.spec.valves[j].spool_time_constant_s / h
        });
        // The supply's compliance (gas power law) changes slowly with pressure: evaluate
        // it once per control period.
        let compliance = self.spec.supply.compliance_m3_per_pa(self.supply_pa);
        for _ in 0..substeps {
            self.substep(&command, h, &spool_gain, &spool_mean_gain, compliance);
        }
        self.time_s += period_s;
    }

    fn substep(
        &mut self,
        command_ma: &[f64; 3],
        h: f64,
        spool_gain: &[f64; 3],
        spool_mean_gain: &[f64; 3],
        compliance: f64,
    ) {
        let spec = &self.spec;
        let supply = &spec.supply;
        // Valves: spool lag, orifice flows, supply draw.
        let mut draw = 0.0;
        let mut draw_conductance = 0.0;
        let mut force_n = [0.0; 3];
        let mut damping = [0.0; 3];
        let mut chamber = [ChamberStep::default(); 3];
        for j in 0..3 {
            let valve = &spec.valves[j];
            let target = (command_ma[j] / valve.full_scale_ma).clamp(-1.0, 1.0);
            // Exact first-order step (explicit Euler would make the spool's lag depend on h);
            // the flows over the sub-step see the spool's mean over it.
            let spool_start = self.spool[j];
            let spool = spool_start + spool_mean_gain[j] * (target - spool_start);
            self.spool[j] = spool_start + spool_gain[j] * (target - spool_start);
            let c = &spec.cylinders[j];
            let [pa, pb] = self.pressure_pa[j];
            // Positive joint command must move the joint positively: the spool direction
            // maps through the cylinder's mounting.
            let (qa, qb, qs) = valve_flows(
                valve,
                spool * c.direction,
                self.supply_pa,
                supply.tank_pa,
                pa,
                pb,
            );
            draw += qs;
            let (ga, gb, gs) = valve_conductances(
                valve,
                spool * c.direction,
                self.supply_pa,
                supply.tank_pa,
                pa,
                pb,
            );
            draw_conductance += gs;
            let x = c.extension_m(self.q[j]);
            let xd = c.direction * c.moment_arm_m * self.qd[j];
            let leak = c.leakage_m3_per_s_pa * (pa - pb);
            let va = c.dead_volume_m3 + c.head_area_m2() * x.clamp(0.0, c.stroke_m);
            let vb = c.dead_volume_m3 + c.rod_area_m2() * (c.stroke_m - x).clamp(0.0, c.stroke_m);
            let beta = supply.bulk_modulus_pa;
            // Chamber pressures, trapezoidal (second order) in both the chamber's own
            // pressure and the piston's motion over the sub-step, linearised about the
            // start: Δp_A = k_A (f_A − ½ A Δẋ), Δp_B = k_B (f_B + ½ B Δẋ), with f the
            // pressure rate's volume flow at the start and k_A = hβ/V_A / (1 + ½ hβ/V_A g_A).
            // The velocity step below takes the mid-step pressures, so the oil's
            // stiffness and the piston's inertia are integrated together; the pressures
            // are completed once the sub-step's velocity (soil contact included) is known.
            // A first-order (Euler) split of the two would shift the phase of the arm's
            // hydraulic mode by a part of the step, which decides the amplitude of a loop
            // near its stability limit.
            let kl = c.leakage_m3_per_s_pa;
            let ka = h * beta / va / (1.0 + 0.5 * h * beta / va * (ga + kl));
            let kb = h * beta / vb / (1.0 + 0.5 * h * beta / vb * (gb + kl));
            let (head, rod) = (c.head_area_m2(), c.rod_area_m2());
            let fa = qa - head * xd - leak;
            let fb = qb + rod * xd + leak;
            chamber[j] = ChamberStep { ka, kb, fa, fb };
            const COULOMB_VELOCITY_M_PER_S: f64 = 0.005;
            // Smooth Coulomb friction, u/√(1+u²) (the shape of tanh, without its exp).
            let u = xd / COULOMB_VELOCITY_M_PER_S;
            let root = (1.0 + u * u).sqrt();
            let friction = c.coulomb_friction_n * u / root + c.viscous_friction_n_s_per_m * xd;
            // Joint-space damping −∂τ/∂q̇ over the step: the line losses (linear) at the
            // step's middle, the regularised Coulomb friction (strongly nonlinear) at its
            // end (implicit Euler, which cannot overshoot zero velocity), and the oil's
            // stiffness through the mid-step pressures (¼ (A² k_A + B² k_B)).
            let slope_n_s_per_m = 0.5 * c.viscous_friction_n_s_per_m
                + c.coulomb_friction_n / COULOMB_VELOCITY_M_PER_S / (root * root * root)
                + 0.25 * (head * head * ka + rod * rod * kb);
            damping[j] = slope_n_s_per_m * c.moment_arm_m * c.moment_arm_m;
            let f = (pa + 0.5 * ka * fa) * head - (pb + 0.5 * kb * fb) * rod - friction;
            force_n[j] = c.direction * c.moment_arm_m * f;
        }
        // Supply node.
        let net = supply.pump_flow_m3_per_s - supply.relief_flow(self.supply_pa) - draw;
        let relief_slope = if self.supply_pa > supply.relief_pa {
            supply.pump_flow_m3_per_s / supply.relief_override_pa
        } else {
            0.0
        };
        self.supply_pa = (self.supply_pa
            + h * net / compliance / (1.0 + h * (draw_conductance + relief_slope) / compliance))
            .clamp(
                supply.tank_pa,
                supply.relief_pa + 2.0 * supply.relief_override_pa,
            );

        // Soil at the bucket tip.
        let geometry = &spec.geometry;
        let (tip, jac) = geometry.forward_and_jacobian(&self.q);
        let tip_world = [self.base_x_m + tip.x_m, self.base_y_m + tip.y_m];
        // Arm dynamics without the soil: M q̈ = τ_cyl − (c + g), with the friction, the
        // line-loss damping and the oil's stiffness D taken implicitly, (M + h D) Δq̇ = h τ
        // (τ_cyl at the mid-step pressures): that damping is stiff on the light bucket and
        // an explicit step would change the arm's behaviour with the step size.
        let payload = self.payload_kg();
        let mut terms = spec.inertia.terms(geometry, &self.q, &self.qd, payload);
        let mut tau = [0.0; 3];
        for j in 0..3 {
            tau[j] = force_n[j] - terms.bias_nm[j];
            terms.mass[j][j] += h * damping[j];
        }
        let qdd = solve3(&terms.mass, &tau);
        let mut qd = [0.0; 3];
        for j in 0..3 {
            qd[j] = self.qd[j] + h * qdd[j];
        }
        // The soil resists like Coulomb friction at the tip, opposite the motion the arm
        // would make without it, with the FEE force as its limit. It is applied as an
        // impulse that may stop the tip but never reverse it (implicit Coulomb, as in
        // rigid-body engines): a stiff regularised law would make the result depend on
        // the integration step. A stalled bucket sees exactly the force that holds it.
        let v = [
            jac[0][0] * qd[0] + jac[0][1] * qd[1] + jac[0][2] * qd[2],
            jac[1][0] * qd[0] + jac[1][1] * qd[1] + jac[1][2] * qd[2],
        ];
        let speed = v[0].hypot(v[1]);
        let bucket = &spec.bucket;
        let full = self.fill_m3 >= bucket.capacity_m3;
        let soil_density = self.ground.spec().density_kg_per_m3;
        let mut soil_force = [0.0; 2];
        if speed > 1e-9 {
            let heading = [v[0] / speed, v[1] / speed];
            let motion = v[1].atan2(v[0]);
            // Mis-orientation (floor not along the motion) pushes soil with the face or
            // the back of the bucket: a steeper effective rake, more resistance.
            let floor = tip.theta_rad - bucket.floor_angle_rad;
            let mis = wrap(floor - motion);
            let rake = (bucket.nominal_rake_rad + mis.abs()).min(bucket.max_rake_rad);
            // A full bucket pushes a heap of soil ahead of it (over about 0.3 m of the
            // cut); its weight loads the failure wedge as a surcharge (FEE q term).
            let heap_height_m = (self.heap_m3 / (bucket.width_m * 0.3)).min(bucket.face_height_m);
            let surcharge_pa = if full {
                soil_density * GRAVITY_M_PER_S2 * heap_height_m
            } else {
                0.0
            };
            let layer_m = self.cut_thickness_m;
            let tool = CuttingTool {
                width_m: bucket.width_m,
                rake_rad: rake,
                surcharge_pa,
                max_depth_m: bucket.face_height_m,
            };
            let resistance = self
                .ground
                .resistance_n(tip_world[0], tip_world[1], layer_m, &tool);
            let upward = heading[1].max(0.0);
            let limit_n = if self.counterfactual.no_soil_force {
                0.0
            } else {
                resistance * (1.0 - (1.0 - bucket.lift_resistance_factor) * upward)
            };
            if limit_n > 0.0 && self.spec.creeping_soil_contact {
                // Joint response to a unit force along the heading: w = M⁻¹ Jᵀ ĥ, and the
                // tip's effective mass along ĥ is 1 / (ĥᵀ J w). Only the motion along the
                // heading is stopped (the creeping contact, step-dependent; see
                // `MachineSpec::creeping_soil_contact`).
                let jt_h = [
                    jac[0][0] * heading[0] + jac[1][0] * heading[1],
                    jac[0][1] * heading[0] + jac[1][1] * heading[1],
                    jac[0][2] * heading[0] + jac[1][2] * heading[1],
                ];
                let w = solve3(&terms.mass, &jt_h);
                let compliance = jt_h[0] * w[0] + jt_h[1] * w[1] + jt_h[2] * w[2];
                let stop_impulse = speed / compliance.max(1e-12);
                let impulse = (limit_n * h).min(stop_impulse);
                for j in 0..3 {
                    qd[j] -= impulse * w[j];
                }
                soil_force = [-impulse / h * heading[0], -impulse / h * heading[1]];
            } else if limit_n > 0.0 {
                // Joint response to unit tip forces along x and y: W = M⁻¹ Jᵀ, and the
                // tip's mobility K = J W (2×2, symmetric positive definite).
                let wx = solve3(&terms.mass, &[jac[0][0], jac[0][1], jac[0][2]]);
                let wy = solve3(&terms.mass, &[jac[1][0], jac[1][1], jac[1][2]]);
                let k = [
                    [
                        jac[0][0] * wx[0] + jac[0][1] * wx[1] + jac[0][2] * wx[2],
                        jac[0][0] * wy[0] + jac[0][1] * wy[1] + jac[0][2] * wy[2],
                    ],
                    [
                        jac[1][0] * wx[0] + jac[1][1] * wx[1] + jac[1][2] * wx[2],
                        jac[1][0] * wy[0] + jac[1][1] * wy[1] + jac[1][2] * wy[2],
                    ],
                ];
                // The impulse of maximal dissipation within the soil's limits per
                // direction (`contact`), the default: stopping only the motion along the
                // heading (the creeping contact above) leaves the part of the response the
                // arm's anisotropic mobility turns sideways, a creep of the order of
                // the step that makes the stalls depend on it. Across the cut and
                // against motion down the soil gives the wedge's resistance for the
                // heading (`limit_n`, as before); against motion up only the sheared
                // soil over the bucket, its lift fraction of the wedge's, whatever the
                // heading. So a bucket pulled into a face it cannot cut while it is
                // lifted slides up the face instead of staying pinned in every
                // direction alike.
                let impulse = contact::impulse(
                    k,
                    v,
                    contact::ContactLimits {
                        x_n: limit_n,
                        against_down_n: limit_n,
                        against_up_n: resistance * bucket.lift_resistance_factor,
                    },
                    h,
                );
                for j in 0..3 {
                    qd[j] += impulse[0] * wx[j] + impulse[1] * wy[j];
                }
                soil_force = [impulse[0] / h, impulse[1] / h];
            }
        }
        self.soil_force_n = soil_force;
        for j in 0..3 {
            let c = &spec.cylinders[j];
            let ChamberStep { ka, kb, fa, fb } = chamber[j];
            let dxd = c.direction * c.moment_arm_m * (qd[j] - self.qd[j]);
            let pa_new = self.pressure_pa[j][0] + ka * (fa - 0.5 * c.head_area_m2() * dxd);
            let pb_new = self.pressure_pa[j][1] + kb * (fb + 0.5 * c.rod_area_m2() * dxd);
            // Anti-cavitation checks (tank) and port reliefs bound the chamber pressures.
            self.pressure_pa[j] = [
                pa_new.clamp(1e4, supply.port_relief_pa),
                pb_new.clamp(1e4, supply.port_relief_pa),
            ];
            // The position moves with the step's mean velocity, the displacement the
            // chambers' volumes were updated with.
            let mut q = self.q[j] + 0.5 * h * (self.qd[j] + qd[j]);
            self.qd[j] = qd[j];
            // Cylinder end stops.
            let x = c.extension_m(q);
            if x < 0.0 || x > c.stroke_m {
                q = c.angle_at(x.clamp(0.0, c.stroke_m));
                self.qd[j] = 0.0;
            }
            self.q[j] = q;
        }

        // Carving and filling.
        let new_tip = geometry.forward(&self.q);
        let new_world = [self.base_x_m + new_tip.x_m, self.base_y_m + new_tip.y_m];
        let area = self.ground.carve(tip_world, new_world);
        // The layer the edge is removing: carved area per unit of path (a horizontal drag
        // at depth d removes d per metre; shaving a wall removes a thin slice), at least
        // the lip's thickness when plunging down into soil. Both sums are weighted over
        // the last few centimetres of path (not of time), so the result does not depend
        // on the integration step or the terrain's 1 cm columns; the thickness is held
        // while the bucket stands still and decays once it has left the soil.
        let step_m = (new_world[0] - tip_world[0]).hypot(new_world[1] - tip_world[1]);
        if step_m > 1e-12 {
            const PATH_WINDOW_M: f64 = 0.03;
            // exp(−s/λ) to first order: steps are far shorter than the window.
            let keep = 1.0 / (1.0 + step_m / PATH_WINDOW_M);
            let down = ((tip_world[1] - new_world[1]) / step_m).max(0.0);
            let cut = if area > 0.0 {
                area.max(bucket.lip_thickness_m * down * step_m)
            } else {
                0.0
            };
            self.cut_area_m2 = self.cut_area_m2 * keep + cut;
            self.cut_path_m = self.cut_path_m * keep + step_m;
            self.cut_thickness_m = self.cut_area_m2 / self.cut_path_m;
        }
        if area > 0.0 {
            let loose = area * bucket.width_m * self.ground.spec().swell_factor;
            let before = self.fill_m3;
            self.fill_m3 = (before + loose).min(bucket.capacity_m3);
            // What does not fit is pushed ahead of the bucket as a heap.
            let overflow = before + loose - self.fill_m3;
            if overflow > 0.0 {
                self.heap_m3 += overflow;
                self.heap_x_m = new_world[0];
            }
        }
        let clear = new_world[1] > self.ground.height_at(new_world[0]) + 0.05;
        let out_of_cut = clear && new_world[1] > self.ground.original_surface_y_m() + 0.05;
        if out_of_cut && self.heap_m3 > 0.0 {
            // Leaving the soil: part of the heap rides out on the full bucket, the rest
            // stays in the cut where it was last pushed (no soil created or lost).
            let carried = if self.counterfactual.no_heap_fallback {
                self.heap_m3
            } else {
                bucket.heap_carried_fraction * self.heap_m3
            };
            let spilled = self.heap_m3 - carried;
            let outside_m2 = self.ground.deposit(
                self.heap_x_m,
                spilled / self.ground.spec().swell_factor / bucket.width_m,
            );
            self.spilled_bank_m3 += outside_m2 * bucket.width_m;
            self.carried_m3 += carried;
            self.heap_m3 = 0.0;
        }
        // Dumping: bucket open (θ past the dump angle) and clear of the soil.
        if self.fill_m3 + self.carried_m3 > 0.0
            && clear
            && new_tip.theta_rad > bucket.dump_theta_rad
        {
            let rate = bucket.capacity_m3 / bucket.dump_time_s * h;
            let out = rate.min(self.fill_m3 + self.carried_m3);
            let from_heap = out.min(self.carried_m3);
            self.carried_m3 -= from_heap;
            self.fill_m3 -= out - from_heap;
            self.dumped_bank_m3 += out / self.ground.spec().swell_factor;
        }
    }
}

/// Wrap an angle to (−π, π].
#[inline]
fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    a - t * ((a + std::f64::consts::PI) / t).floor()
}
