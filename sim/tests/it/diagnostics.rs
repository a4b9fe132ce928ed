//! The diagnostics: the plant oracle and the floor decomposition.

use control_core::controller::ControllerKind;
use excavator_sim::lockstep::{Lockstep, Setup};

/// In free motion nothing limits the machine: the controller that knows the plant must
/// track the cut better than P does.
#[test]
fn the_plant_oracle_tracks_better_than_p_in_free_motion() {
    let setup = Setup::thesis(ControllerKind::P, 1);
    let mut p = Lockstep::free_motion(setup.clone()).expect("setup");
    let mut oracle = Lockstep::free_motion(setup).expect("setup");
    let p_dxy = p.run_pass().expect("pass").metrics.dxy_rms_m;
    let oracle_dxy = oracle
        .run_plant_oracle_pass()
        .expect("pass")
        .metrics
        .dxy_rms_m;
    eprintln!("free motion d_xy: P {p_dxy:.4} m, plant oracle {oracle_dxy:.4} m");
    assert!(oracle_dxy < 0.5 * p_dxy);
}

/// The decomposition of a last pass: each counterfactual is a real re-run (removing
/// the soil's forces must lower the error, the encoders cost millimetres), and the
/// shares of the error add up.
#[test]
fn the_floor_decomposition_attributes_the_last_pass() {
    let setup = Setup::thesis(ControllerKind::P, 1);
    let floor = excavator_sim::floor::floor(&setup, &[1], 3).expect("floor");
    assert_eq!(floor.pass, 3);
    assert_eq!(floor.controllers.len(), 5);
    let p = &floor.controllers["p"];
    eprintln!("{p:#?}");
    assert!(
        p.dxy_rms_m > 0.02,
        "a third pass in marulan is not on the profile yet"
    );
    assert!(p.no_soil_force_dxy_rms_m < 0.5 * p.dxy_rms_m);
    assert!(p.free_motion_dxy_rms_m < 0.02);
    assert!((p.ideal_encoders_dxy_rms_m - p.dxy_rms_m).abs() < 0.02);
    // The error of a third pass in marulan is in the drag and the lift, where the bucket
    // meets the soil, and mostly while a valve saturates.
    let [penetration, drag, lift] = p.error_share_by_phase;
    assert!(
        drag + lift > 0.8 && penetration < 0.2,
        "{:?}",
        p.error_share_by_phase
    );
    assert!(p.error_share_saturated > 0.5);
    assert!(p.capacity.stalled > 0.0 && p.capacity.stalled < 1.0);
    assert!(p.soil_removed_m3 > 0.0);
    // The worst joint explains most of the tip error.
    let worst = p.dxy_rms_m_by_joint.iter().cloned().fold(0.0, f64::max);
    assert!(worst > 0.3 * p.dxy_rms_m);
}

/// A controller that tracks exactly fills the bucket early in virgin soil: the plant
/// oracle's first pass in marulan stalls more than P's and is pressure-limited for
/// longer, and both spend most of it pressure-limited. (Seed 1: P's own first pass
/// buries the bucket below its face and stalls through more than half of it, so the
/// oracle's margin is not the factor of two it was with the creeping contact.)
#[test]
fn the_plant_oracle_is_capacity_limited_in_a_first_pass() {
    let setup = Setup::thesis(ControllerKind::P, 1);
    let mut p = Lockstep::new(setup.clone()).expect("setup");
    let mut oracle = Lockstep::new(setup).expect("setup");
    p.run_pass().expect("pass");
    oracle.run_plant_oracle_pass().expect("pass");
    let (pc, oc) = (p.last_capacity(), oracle.last_capacity());
    eprintln!("P {pc:?}\noracle {oc:?}");
    assert!(oc.stalled > pc.stalled);
    assert!(oc.pressure_limited > pc.pressure_limited);
    assert!(pc.pressure_limited > 0.5 && oc.pressure_limited > 0.5);
}

/// The step-size study: with the exact 2D stick of the soil contact (the default) a
/// first pass does not depend on the integration step (the mean over seeds 1–8 within
/// 5 % of a 4× finer step's); the creeping contact, which stops only the motion along the
/// heading, does (by more than 10 %). A mean over seeds: a single cut can branch at a
/// threshold (break the soil or stall) whatever the step, and then one seed's pass says
/// nothing about the step (docs/simulation.md, "Step dependence").
#[test]
fn the_exact_contact_makes_a_first_pass_step_independent() {
    let first_passes = |substeps: usize, exact: bool| {
        (1..=8u64)
            .map(|seed| {
                let mut setup = Setup::thesis(ControllerKind::P, seed);
                setup.machine.substeps = substeps;
                setup.machine.creeping_soil_contact = !exact;
                let mut sim = Lockstep::new(setup).expect("setup");
                sim.run_pass().expect("pass").metrics.dxy_rms_m
            })
            .sum::<f64>()
            / 8.0
    };
    let (coarse, fine) = (first_passes(10, true), first_passes(40, true));
    eprintln!("exact stick: {coarse:.3} m at 1 ms, {fine:.3} m at 0.25 ms");
    assert!((coarse / fine - 1.0).abs() < 0.05);
    let (coarse, fine) = (first_passes(10, false), first_passes(40, false));
    eprintln!("creeping: {coarse:.3} m at 1 ms, {fine:.3} m at 0.25 ms");
    assert!((coarse / fine - 1.0).abs() > 0.1);
}

/// With the exact contact a bucket that a face holds is not pinned in every direction:
/// lifted, it slides up the face through the sheared soil above it. Seed 1's first pass
/// buries the bucket below its own face height in a face the arm cannot cut; with the
/// isotropic exact stick every later pass stalled there too (70.8 cm at pass 4), and with
/// the soil's strength per direction the cut progresses like the others.
#[test]
fn with_the_exact_contact_a_buried_bucket_rides_up_and_the_cut_progresses() {
    let setup = Setup::thesis(ControllerKind::P, 1);
    let mut sim = Lockstep::new(setup).expect("setup");
    let d: Vec<f64> = (0..4)
        .map(|_| sim.run_pass().expect("pass").metrics.dxy_rms_m)
        .collect();
    eprintln!("seed 1, P, exact contact: d_xy {d:?}");
    assert!(d[0] > 0.5, "the first pass stalls buried: {d:?}");
    assert!(d[3] < 0.5 * d[0], "the cut must progress: {d:?}");
}

/// The exact contact is deterministic: the same seed digs bit-identical passes.
#[test]
fn the_exact_contact_is_deterministic() {
    let run = || {
        let setup = Setup::thesis(ControllerKind::PDobIlc, 1);
        let mut sim = Lockstep::new(setup).expect("setup");
        (0..2)
            .map(|_| sim.run_pass().expect("pass"))
            .collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}
