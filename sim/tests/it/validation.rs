//! docs/validation.md is what `excavator validate` prints with its defaults (soil
//! marulan, the thesis setup, seeds 1–7), and the thesis's expectations that the
//! simulator meets today keep being met. The validation runs once for both tests.
#![allow(clippy::unwrap_used)]

use std::sync::OnceLock;

use control_core::controller::ControllerKind;
use excavator_sim::lockstep::Setup;
use excavator_sim::validation::{Validation, validate};

/// The expectations that hold today: each must go on holding.
const HOLDS: [&str; 10] = [
    "free-motion K_v within 30 % of Table 3.1",
    "free-motion velocity RMS error a few deg/s",
    "P's first pass saturates the boom",
    "P's first pass stays short of the full depth",
    "P's later passes slice deeper",
    "P-DOB-ILC overshoots less than P-ILC",
    "calibration: the pass's timing within 15 % of section 3.2.2",
    "calibration: eq (5.8) holds below 1 rad/s",
    "calibration: S attenuates the prediction error by 14–42 %",
    "calibration: P's pass 7 within 8–14 cm",
];

/// The expectations that do not hold today (docs/validation.md, docs/simulation.md say
/// why). One that starts holding moves to `HOLDS`, so that it is kept from then on.
const DOES_NOT_HOLD: [&str; 6] = [
    // The bucket's error grows 1.7× on seed 1 (1.5× with the earlier integration at a
    // 4× finer step): its 3.4× was the coarse step's damping of the bucket's limit cycle.
    "the free-motion model's error grows several-fold in soil",
    "P never reaches the 10 cm rough cut in 7 passes",
    "no controller reaches 10 cm before the ILC controllers",
    "P-DOB-ILC ends best",
    "P-DOB-ILC needs fewer trench passes than P-ILC",
    "calibration: the disturbance's power extends to 10–30 rad/s",
];

const REGENERATE: &str = "cargo run --release -p excavator -- validate > docs/validation.md";

/// `excavator validate` with its defaults.
fn validation() -> &'static Validation {
    static VALIDATION: OnceLock<Validation> = OnceLock::new();
    VALIDATION.get_or_init(|| validate(&Setup::thesis(ControllerKind::P, 1), "marulan", 7).unwrap())
}

#[test]
fn the_verdicts_that_hold_today_still_hold() {
    let checks = &validation().checks;
    for name in HOLDS {
        let check = checks
            .iter()
            .find(|c| c.name == name)
            .unwrap_or_else(|| panic!("no check named {name:?} in {checks:?}"));
        assert!(check.holds, "{name:?} no longer holds");
    }
    for check in checks {
        if DOES_NOT_HOLD.contains(&check.name) {
            assert!(
                !check.holds,
                "{:?} holds now: move it to HOLDS so that it keeps holding",
                check.name
            );
        } else {
            assert!(
                HOLDS.contains(&check.name),
                "{:?} is in neither HOLDS nor DOES_NOT_HOLD",
                check.name
            );
        }
    }
    assert_eq!(
        checks.len(),
        HOLDS.len() + DOES_NOT_HOLD.len(),
        "{checks:?}"
    );
}

#[test]
fn docs_validation_md_is_what_validate_prints() {
    // Included at compile time (the simulator's crate does no IO); cargo rebuilds the
    // test when the document changes.
    let committed = include_str!("../../../docs/validation.md");
    let printed = &validation().markdown;
    if committed == printed {
        return;
    }
    let (mut committed_lines, mut printed_lines) = (committed.lines(), printed.lines());
    let mut line = 1;
    let difference = loop {
        match (committed_lines.next(), printed_lines.next()) {
            (None, None) => break "only in line endings or the final newline".to_owned(),
            (old, new) if old != new => {
                break format!("first at line {line}:\n  committed: {old:?}\n  printed:   {new:?}");
            }
            _ => line += 1,
        }
    };
    panic!(
        "docs/validation.md is not what `excavator validate` prints; they differ {difference}\n\
         regenerate it with `{REGENERATE}`"
    );
}

/// The P controller's record on all 50 calibration seeds (Fig 6.4, the target the soil's
/// friction angle was calibrated on; docs/simulation.md "Calibration targets"): the mean
/// d_xy at pass 7 within 8–14 cm (the thesis's 11), and the mean curve never under the
/// 10 cm rough cut in 7 passes. `validate`'s seven seeds are too few for it (their P ends
/// at 8.5 cm); the 50 seeds' mean is 11.8 cm, and was 7.1 at the range's middle, 30°.
#[test]
fn the_p_controllers_record_on_the_calibration_seeds() {
    use excavator_sim::experiments::parallel_map;
    use excavator_sim::lockstep::Lockstep;
    const PASSES: usize = 7;
    let seeds: Vec<u64> = (1..=50).collect();
    let curves = parallel_map(&seeds, |&seed| {
        let mut sim = Lockstep::new(Setup::thesis(ControllerKind::P, seed)).unwrap();
        (0..PASSES)
            .map(|_| sim.run_pass().unwrap().metrics.dxy_rms_m)
            .collect::<Vec<f64>>()
    });
    let mean: Vec<f64> = (0..PASSES)
        .map(|p| curves.iter().map(|c| c[p]).sum::<f64>() / curves.len() as f64)
        .collect();
    assert!(
        (0.08..=0.14).contains(&mean[PASSES - 1]),
        "P's pass 7 {:.3} m is outside 8–14 cm (mean curve {mean:?})",
        mean[PASSES - 1]
    );
    assert!(
        mean.iter().all(|d| *d >= 0.10),
        "P's mean curve reaches the 10 cm rough cut within 7 passes: {mean:?}"
    );
}
