//! Benchmarks of the control-core hot paths: one control tick of the arm (three joints,
//! P-DOB-ILC with the robust observer — the most expensive controller) and one ILC
//! update (eq 5.1) for a 14 s pass. Run with `cargo bench -p control-core`.

use control_core::controller::{
    ArmController, ControllerConfig, ControllerKind, DobKind, PassPlan,
};
use control_core::ilc::{Ilc, QFilter};
use control_core::kinematics::ArmGeometry;
use control_core::trajectory::{CutReference, CutSpec};
use control_core::{CONTROL_PERIOD_S, Joint, JointModel};
use divan::{Bencher, black_box};

fn main() {
    divan::main();
}

fn cut() -> CutReference {
    let models = Joint::ALL.map(JointModel::thesis);
    CutReference::generate(
        &CutSpec::default(),
        &ArmGeometry::default(),
        &models,
        CONTROL_PERIOD_S,
    )
    .expect("default cut")
}

#[divan::bench(args = [DobKind::Robust, DobKind::Linear])]
fn control_tick_p_dob_ilc(bencher: Bencher, dob: DobKind) {
    let cut = cut();
    let n = cut.len();
    let ilc: [Vec<f64>; 3] = std::array::from_fn(|j| {
        (0..n)
            .map(|k| -(k as f64 * 0.01 + j as f64).sin())
            .collect()
    });
    let mut ctrl =
        ArmController::new(ControllerConfig::thesis(ControllerKind::PDobIlc, dob)).expect("config");
    let plan = PassPlan::with_prediction(cut.joints.clone(), ilc).expect("plan");
    ctrl.load(plan, cut.joints.angles(0));
    let mut k = 0usize;
    bencher.bench_local(|| {
        // Measurements near the reference, as in a real pass; restart at the end.
        if !ctrl.is_running() {
            let plan = ctrl.unload().expect("loaded");
            ctrl.load(plan, cut.joints.angles(0));
            k = 0;
        }
        let q = cut.joints.angles(k.min(n - 1)).map(|q| q + 1e-3);
        k += 1;
        black_box(ctrl.step(black_box(q), CONTROL_PERIOD_S))
    });
}

#[divan::bench]
fn ilc_update_14_s_pass(bencher: Bencher) {
    let cut = cut();
    let n = cut.len();
    let measured: [Vec<f64>; 3] = std::array::from_fn(|j| {
        cut.joints.q_rad[j]
            .iter()
            .enumerate()
            .map(|(k, q)| q + 0.01 * (k as f64 * 0.03).sin())
            .collect()
    });
    let applied: [Vec<f64>; 3] = std::array::from_fn(|j| cut.joints.feedforward_ma[j].clone());
    let mut ilc = Ilc::new(
        Joint::ALL.map(JointModel::thesis),
        QFilter::default(),
        CONTROL_PERIOD_S,
    )
    .expect("ilc");
    assert_eq!(measured[0].len(), n);
    bencher.bench_local(|| {
        ilc.update(black_box(&measured), black_box(&applied))
            .expect("update")
    });
}
