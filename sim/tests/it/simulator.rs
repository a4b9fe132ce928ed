//! The simulated excavator (docs/simulation.md): determinism, hydraulic sanity (no motion
//! without flow, stall at supply pressure), soil removed only where the bucket passed,
//! tramming leaves the terrain in place, and the thesis's qualitative behaviour on a
//! fixed seed set.
#![allow(clippy::unwrap_used)]

use control_core::controller::ControllerKind;
use control_core::{CONTROL_PERIOD_S, Joint, JointModel};
use excavator_sim::hydraulics::{ValveSpec, valve_flows};
use excavator_sim::lockstep::{Lockstep, Setup};
use excavator_sim::soil::{Ground, SoilSpec};
use excavator_sim::{Excavator, MachineSpec};

const T: f64 = CONTROL_PERIOD_S;

fn machine(seed: u64) -> Excavator {
    let q = [0.1, -1.4, 4.9];
    Excavator::new(
        MachineSpec::default(),
        SoilSpec::preset("marulan").unwrap(),
        q,
        0.0,
        -0.55,
        seed,
    )
    .unwrap()
}

/// Same seed and same commands → bit-identical outputs; another seed → another soil.
#[test]
fn simulator_is_deterministic() {
    let run = |seed: u64| {
        let mut m = machine(seed);
        let mut out = Vec::new();
        for k in 0..300 {
            let u = [
                (k as f64 * 0.05).sin() * 4.0,
                -3.0,
                (k as f64 * 0.11).cos() * 5.0,
            ];
            m.step(u, T);
            out.push((m.truth(), m.read_sensors()));
        }
        out
    };
    assert_eq!(run(3), run(3));
    let a = Lockstep::new(Setup::thesis(ControllerKind::PDobIlc, 5)).unwrap();
    let b = Lockstep::new(Setup::thesis(ControllerKind::PDobIlc, 5)).unwrap();
    let (mut a, mut b) = (a, b);
    for _ in 0..2 {
        assert_eq!(a.run_pass().unwrap(), b.run_pass().unwrap());
    }
    let mut c = Lockstep::new(Setup::thesis(ControllerKind::PDobIlc, 6)).unwrap();
    c.run_pass().unwrap();
    assert_ne!(
        a.machine().ground().profile().collect::<Vec<_>>(),
        c.machine().ground().profile().collect::<Vec<_>>()
    );
}

/// Valves closed: no flow, no motion (the arm holds its posture against gravity).
#[test]
fn no_motion_without_flow() {
    let mut m = machine(1);
    let start = m.truth().joint_rad;
    for _ in 0..500 {
        m.step([0.0; 3], T);
    }
    let end = m.truth().joint_rad;
    for j in 0..3 {
        assert!(
            (end[j] - start[j]).abs() < 2e-3,
            "joint {j} drifted {} rad in 5 s with closed valves",
            end[j] - start[j]
        );
    }
    // The orifice law itself: no pressure drop, no flow; the flow reverses with the drop.
    let v = ValveSpec::sized_for(
        &JointModel::thesis(Joint::Stick),
        &MachineSpec::default().cylinders[1],
        14e6,
    );
    let (qa, _, qs) = valve_flows(&v, 1.0, 10e6, 0.2e6, 10e6, 1e6);
    assert_eq!((qa, qs), (0.0, 0.0), "supply = chamber pressure: stall");
    let (qa_low, ..) = valve_flows(&v, 0.5, 14e6, 0.2e6, 4e6, 1e6);
    let (qa_high, ..) = valve_flows(&v, 0.5, 14e6, 0.2e6, 12e6, 1e6);
    assert!(
        qa_low > qa_high && qa_high > 0.0,
        "flow falls as the load pressure nears supply"
    );
    let (qa_full, ..) = valve_flows(&v, 1.0, 14e6, 0.2e6, 4e6, 1e6);
    assert!(
        (qa_full / qa_low - 2.0).abs() < 1e-9,
        "flow ∝ command at a constant drop"
    );
}

/// A joint driven against its end stop stalls: the driving chamber rises to the supply
/// pressure, never beyond the reliefs, and the joint stays put.
#[test]
fn stall_at_supply_pressure() {
    let mut m = machine(1);
    // Crowd the stick (negative command) until the cylinder is fully extended.
    for _ in 0..600 {
        m.step([0.0, -10.0, 0.0], T);
    }
    let q_stop = m.truth().joint_rad[1];
    for _ in 0..100 {
        m.step([0.0, -10.0, 0.0], T);
    }
    let t = m.truth();
    assert!(
        (t.joint_rad[1] - q_stop).abs() < 1e-6,
        "the stalled joint must not move"
    );
    let p = m.read_sensors();
    let supply = t.supply_pressure_pa;
    let head = p.port_pressure_pa[1][0].max(p.port_pressure_pa[1][1]);
    assert!(
        head > 0.9 * supply - 0.5e6,
        "driving chamber {head} Pa should reach supply {supply} Pa"
    );
    assert!(head <= MachineSpec::default().supply.port_relief_pa + 0.5e6);
    assert!(
        supply <= MachineSpec::default().supply.relief_pa + 1.1e6,
        "relief bounds the supply"
    );
}

/// The terrain changes only where the bucket tip went (and where what it pushed
/// fell back, just beside its path): outside the swept strip nothing moves.
#[test]
fn soil_is_removed_only_where_the_bucket_passed() {
    let mut sim = Lockstep::new(Setup::thesis(ControllerKind::P, 3)).unwrap();
    let before: Vec<(f64, f64)> = sim.machine().ground().profile().collect();
    sim.run_pass().unwrap();
    let after: Vec<(f64, f64)> = sim.machine().ground().profile().collect();
    let path = sim.last_truth();
    let (x_min, x_max) = path
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), t| {
            (a.min(t.tip_world_m[0]), b.max(t.tip_world_m[0]))
        });
    let mut changed = 0;
    for ((x, h0), (_, h1)) in before.iter().zip(&after) {
        if (h1 - h0).abs() > 1e-12 {
            changed += 1;
            assert!(
                *x >= x_min - 0.1 && *x <= x_max + 0.1,
                "column at x = {x} changed outside the swept strip [{x_min}, {x_max}]"
            );
            if h1 < h0 {
                // Lowered columns were cut down to where the tip went, no deeper.
                let lowest_tip = path
                    .iter()
                    .filter(|t| (t.tip_world_m[0] - x).abs() < 0.03)
                    .map(|t| t.tip_world_m[1])
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    *h1 >= lowest_tip - 0.02,
                    "column at {x} cut to {h1}, below the tip's lowest {lowest_tip}"
                );
            }
        }
    }
    // A first pass in the calibrated marulan stays short of the full depth and cuts
    // more than half a metre of the ground (65 columns of 1 cm on this seed; seeds 1 and 2
    // stall early in their first pass and cut 35–37).
    assert!(
        changed > 40,
        "the pass must have dug ({changed} columns changed)"
    );
}

/// Tramming moves the machine, not the ground (docs/simulation.md).
#[test]
fn tramming_keeps_the_terrain_in_place() {
    let mut sim = Lockstep::new(Setup::thesis(ControllerKind::P, 3)).unwrap();
    sim.run_pass().unwrap();
    let before: Vec<(f64, f64)> = sim.machine().ground().profile().collect();
    let tip_before = sim.machine().truth().tip_world_m;
    let base_before = sim.machine().base_x_m();
    sim.tram(-0.9).unwrap();
    let after: Vec<(f64, f64)> = sim.machine().ground().profile().collect();
    assert_eq!(before, after, "the terrain must not move with the machine");
    assert!((sim.machine().base_x_m() - (base_before - 0.9)).abs() < 1e-12);
    assert!(
        sim.machine().truth().tip_world_m[0] < tip_before[0] - 0.5,
        "the arm travels with the machine"
    );
}

/// A machine stood on a mound (`set_stand_height_m`, the tuner's free-motion passes)
/// swings its bucket through the air where the same machine on the ground digs: no
/// soil force, the terrain untouched; the arm's own dynamics are the same.
#[test]
fn a_machine_stood_on_a_mound_moves_in_the_air() {
    let mut touched = false;
    for command_ma in [[-6.0, 6.0, 0.0], [6.0, -6.0, 0.0], [-6.0, -6.0, 4.0]] {
        let mut ground = machine(4);
        let mut mound = machine(4);
        mound.set_stand_height_m(1.5);
        let terrain: Vec<(f64, f64)> = mound.ground().profile().collect();
        let mut in_air_alike = true;
        for _ in 0..300 {
            ground.step(command_ma, T);
            mound.step(command_ma, T);
            let (g, m) = (ground.truth(), mound.truth());
            let force = |t: &excavator_sim::TruthState| t.soil_force_n[0].hypot(t.soil_force_n[1]);
            assert_eq!(force(&m), 0.0, "the mound's bucket met soil");
            if force(&g) > 0.0 {
                touched = true;
                in_air_alike = false;
            }
            if in_air_alike {
                assert_eq!(g.joint_rad, m.joint_rad, "same arm, same air");
            }
        }
        let after: Vec<(f64, f64)> = mound.ground().profile().collect();
        assert_eq!(terrain, after, "the mound's bucket dug");
    }
    assert!(touched, "no command reached the soil from the ground");
}

/// Chapter 6's qualitative behaviour that the simulator reproduces (docs/validation.md
/// lists what it does not): without a prediction the ILC controllers are their base
/// controllers (pass 1, Fig 6.4), the P controller's first pass saturates the boom and
/// stays shallow while later passes slice deeper (section 3.2.1), every controller
/// converges (by pass 7, the thesis's cut, under half of pass 1: in the calibrated soil
/// the observer's controllers are still at about half of their first pass by pass 5 on
/// seed 3; docs/simulation.md), and P-DOB-ILC overshoots the profile less than P-ILC
/// (Fig 6.6).
#[test]
fn thesis_qualitative_behaviour_on_fixed_seeds() {
    let seeds = [1u64, 2, 3];
    let mut overshoot = std::collections::HashMap::new();
    for seed in seeds {
        let mut first = std::collections::HashMap::new();
        for kind in ControllerKind::ALL {
            let mut sim = Lockstep::new(Setup::thesis(kind, seed)).unwrap();
            let passes: Vec<_> = (0..7).map(|_| sim.run_pass().unwrap()).collect();
            first.insert(kind, passes[0].clone());
            let d: Vec<f64> = passes.iter().map(|p| p.metrics.dxy_rms_m).collect();
            assert!(
                d[6] < 0.5 * d[0],
                "{kind} seed {seed}: the cut must converge, d_xy {d:?}"
            );
            *overshoot.entry(kind).or_insert(0.0) +=
                passes.iter().map(|p| p.metrics.overshoot_m).sum::<f64>();
            if kind == ControllerKind::P {
                assert!(
                    passes[0].metrics.saturation[0] > 0.2,
                    "seed {seed}: the first pass saturates the boom"
                );
                assert!(
                    d[0] > 0.15,
                    "seed {seed}: the first pass stays shallow (d_xy {})",
                    d[0]
                );
            }
        }
        assert_eq!(
            first[&ControllerKind::PIlc],
            first[&ControllerKind::P],
            "P-ILC pass 1 is P"
        );
        assert_eq!(
            first[&ControllerKind::PDobIlc],
            first[&ControllerKind::PDob],
            "P-DOB-ILC pass 1 is P-DOB"
        );
    }
    assert!(
        overshoot[&ControllerKind::PDobIlc] < overshoot[&ControllerKind::PIlc],
        "P-DOB-ILC must overshoot less than P-ILC: {overshoot:?}"
    );
}

/// Bad soil parameters are typed errors.
#[test]
fn invalid_soil_is_refused() {
    let mut soil = SoilSpec::preset("marulan").unwrap();
    soil.density_kg_per_m3 = -1.0;
    assert!(
        Excavator::new(
            MachineSpec::default(),
            soil,
            [0.1, -1.4, 4.9],
            0.0,
            -0.55,
            1
        )
        .is_err()
    );
    let mut soil = SoilSpec::preset("clay").unwrap();
    soil.friction_angle_rad = f64::NAN;
    assert!(soil.validate().is_err());
    assert!(SoilSpec::preset("moon dust").is_none());
}

/// Drags a tooth horizontally at `y_m` from x = 2.8 m to 0.2 m in 1 cm steps, as a
/// pass's drag does; returns the bank area removed (m² per unit width).
fn drag(ground: &mut Ground, y_m: f64) -> f64 {
    (0..260)
        .map(|i| {
            let x = 2.8 - 0.01 * f64::from(i);
            ground.carve([x, y_m], [x - 0.01, y_m])
        })
        .sum()
}

/// Assumption 3.1: rocks are left behind or captured, never cut through. A rock adds
/// no cutting strength (the same field with and without rocks has the same cohesion
/// everywhere); one the tooth's path enters comes out whole, taking the soil above its
/// lower half with it (more area removed than the path swept, no column lower than a
/// rock's underside); one it does not reach stays in the ground.
#[test]
fn rocks_are_captured_whole_or_left_behind_never_cut_through() {
    let rocky = SoilSpec::preset("rocky").unwrap();
    let plain = SoilSpec {
        rocks_per_m2: 0.0,
        ..rocky.clone()
    };
    let mut with_rocks = Ground::new(rocky.clone(), 0.0, 0.0, 3.0, 7).unwrap();
    let mut without = Ground::new(plain, 0.0, 0.0, 3.0, 7).unwrap();
    for i in 0..30 {
        for k in 0..10 {
            let (x, y) = (0.1 * f64::from(i), -0.08 * f64::from(k));
            assert_eq!(
                with_rocks.cohesion_at(x, y),
                without.cohesion_at(x, y),
                "({x}, {y})"
            );
        }
    }
    let rocks = with_rocks.rocks_left();
    assert!(rocks > 20, "the rocky soil has rocks ({rocks})");
    let (cut, swept) = (drag(&mut with_rocks, -0.3), drag(&mut without, -0.3));
    let captured = with_rocks.rocks_captured();
    assert!(
        captured > 0,
        "a 2.6 m drag through {rocks} rocks captures some"
    );
    assert!(
        captured < rocks,
        "rocks off the tooth's path stay in the ground"
    );
    assert_eq!(with_rocks.rocks_left() + captured, rocks);
    assert!(
        cut > swept,
        "captured rocks leave their cavities: {cut} m² against {swept} m² swept"
    );
    for (x, h) in with_rocks.profile() {
        assert!(
            h >= -0.3 - rocky.rock_diameter_max_m - 1e-9,
            "column at {x} dug to {h}, below any captured rock"
        );
    }
}

/// Soil that spills back into the cut is sheared soil without cohesion; the bank under
/// the old floor keeps its own.
#[test]
fn spilled_soil_keeps_no_cohesion() {
    let mut ground = Ground::new(SoilSpec::preset("marulan").unwrap(), 0.0, 0.0, 3.0, 4).unwrap();
    drag(&mut ground, -0.3);
    let below_floor = ground.cohesion_at(1.5, -0.35);
    assert!(below_floor > 0.0);
    let outside = ground.deposit(1.5, 0.02);
    assert!(
        outside < 1e-12,
        "the spill fits in the cut ({outside} m² outside)"
    );
    let level = ground.height_at(1.5);
    assert!(level > -0.3, "the spill raised the floor to {level}");
    assert_eq!(ground.cohesion_at(1.5, 0.5 * (level - 0.3)), 0.0);
    assert_eq!(ground.cohesion_at(1.5, -0.35), below_floor);
}

/// The bucket is rated as ISO 7451 rates a hoe bucket, from its own width and face
/// height: struck volume plus a 1:1 heap. What a full bucket pushes beyond that rating
/// falls back into the cut, so no pass takes out more than one heaped bucket of loose
/// soil, and a first pass in virgin marulan, which meets far more, takes out about one.
#[test]
fn a_pass_takes_out_at_most_one_heaped_bucket() {
    let bucket = MachineSpec::default().bucket;
    // 0.40 m × π (0.30 m)² / 4 struck, 0.40 · 0.30² / 4 − 0.30³ / 12 heaped above it.
    let rated = excavator_sim::BucketSpec::heaped_capacity_m3(0.40, 0.30);
    assert!((rated - (0.028_274 + 0.006_75)).abs() < 1e-5, "{rated}");
    assert_eq!(bucket.capacity_m3, rated);
    assert_eq!(bucket.heap_carried_fraction, 0.0);
    let swell = SoilSpec::preset("marulan").unwrap().swell_factor;
    for seed in [1u64, 2] {
        let mut sim = Lockstep::new(Setup::thesis(ControllerKind::P, seed)).unwrap();
        let mut before = 0.0;
        for pass in 0..2 {
            sim.run_pass().unwrap();
            let dumped = sim.machine().truth().dumped_m3;
            let loose = (dumped - before) * swell;
            eprintln!(
                "seed {seed} pass {}: {loose:.4} m³ loose taken out",
                pass + 1
            );
            assert!(loose <= rated * (1.0 + 1e-9), "seed {seed}: {loose} m³");
            if pass == 0 {
                assert!(
                    loose > 0.8 * rated,
                    "seed {seed}: a first pass fills the bucket"
                );
            }
            before = dumped;
        }
    }
}
