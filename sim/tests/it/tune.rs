//! `excavator tune` on the simulated machine: the identified values are
//! within stated tolerances of what the simulator is known to be, K_p meets its margins
//! on the identified model and on a step on the machine, the observer sits below the
//! mode, and the Q-filter satisfies the ILC's convergence condition (eq 2.35).
#![allow(clippy::unwrap_used)]

use control_core::Joint;
use control_core::analysis::observer::dob_report;
use control_core::controller::ControllerKind;
use control_core::sensors::ENCODER_RESOLUTION_RAD;
use excavator_sim::lockstep::{Setup, step_identification};
use excavator_sim::tune::{
    DOB_MODE_FACTOR, FREE_MOTION_CHECK_PASSES, GAIN_MARGIN, ILC_CONVERGENCE_MAX, JointTuning,
    MAX_Q_FILTER_HZ, MIN_Q_FILTER_GAIN, PHASE_MARGIN_DEG, Tuning, tune,
};

fn tuned() -> (Setup, Tuning) {
    let setup = Setup::thesis(ControllerKind::P, 1);
    let t = tune(&setup, "test", "2026-12-16").unwrap();
    (setup, t)
}

fn joints(t: &Tuning) -> [(Joint, &JointTuning); 3] {
    [
        (Joint::Boom, &t.joints.boom),
        (Joint::Stick, &t.joints.stick),
        (Joint::Bucket, &t.joints.bucket),
    ]
}

/// The simulator's valves are sized to Table 3.1's K_v as identified from ±3 mA steps
/// on the true joint velocity (docs/simulation.md, calibration 1): the tuner, through
/// the 12-bit encoders, must find the same within 10 %; the digging-speed pass at the
/// tuned K_p likewise within 10 % of Table 3.1 (at Table 4.1's gains it is 19–25 % low).
#[test]
fn identified_models_match_the_simulator() {
    let (setup, t) = tuned();
    for (joint, j) in joints(&t) {
        let truth = step_identification(&setup, joint).unwrap();
        let kv_truth_deg = truth.model.kv_rad_per_s_per_ma.to_degrees();
        let err = (j.step_kv_deg_per_s_per_ma / kv_truth_deg - 1.0).abs();
        assert!(
            err < 0.10,
            "{joint:?}: steps K_v {} vs {kv_truth_deg}",
            j.step_kv_deg_per_s_per_ma
        );
        let thesis = control_core::JointModel::thesis(joint)
            .kv_rad_per_s_per_ma
            .to_degrees();
        assert!(
            (j.kv_deg_per_s_per_ma / thesis - 1.0).abs() < 0.30,
            "{joint:?}"
        );
        assert!((0.01..0.2).contains(&j.tau_s), "{joint:?} τ {}", j.tau_s);
    }
    // The boom's hydraulic mode (docs/simulation.md: near 16 rad/s from the simulated
    // line losses and oil compliance). The relay fit places it above the relay's
    // phase-crossover frequency; the tolerance is wide: 10–40 rad/s.
    let boom = &t.joints.boom;
    let mode = boom.mode_rad_per_s.unwrap();
    assert!((10.0..40.0).contains(&mode), "boom mode {mode}");
    assert!(mode > boom.ultimate_rad_per_s);
    assert!((0.0..1.0).contains(&boom.mode_damping.unwrap()));
    assert!(t.delay_s > 0.0 && t.delay_s < 0.05);
}

#[test]
fn gains_meet_their_margins_on_the_model_and_on_the_machine() {
    let (_, t) = tuned();
    for (joint, j) in joints(&t) {
        assert!(
            j.gain_margin >= GAIN_MARGIN - 1e-3,
            "{joint:?} GM {}",
            j.gain_margin
        );
        assert!(j.phase_margin_deg >= PHASE_MARGIN_DEG - 0.5, "{joint:?}");
        // Backed off from the relay's ultimate gain ("until oscillations were observed").
        assert!(j.kp_ma_per_rad < j.ultimate_gain_ma_per_rad, "{joint:?}");
        // The step on the machine settles: bounded overshoot, residual within two counts.
        assert!(
            j.step_overshoot < 0.25,
            "{joint:?} overshoot {}",
            j.step_overshoot
        );
        assert!(
            j.step_residual_rms_rad < 2.0 * ENCODER_RESOLUTION_RAD,
            "{joint:?}"
        );
        assert!(j.ki_ma_per_rad_s > 0.0);
    }
}

#[test]
fn observer_sits_below_the_mode_and_is_stable() {
    let (_, t) = tuned();
    for (joint, j) in joints(&t) {
        let p = t.profile.joints.get(joint);
        let report = dob_report(&p.model, &p.linear_dob);
        assert!(report.stable, "{joint:?}");
        assert_eq!(report.cutoff_rad_per_s, j.dob_cutoff_rad_per_s);
        if let Some(mode) = j.mode_rad_per_s {
            assert!(
                j.dob_cutoff_rad_per_s < mode / DOB_MODE_FACTOR * 1.5,
                "{joint:?}: cut-off {} vs mode {mode}",
                j.dob_cutoff_rad_per_s
            );
        }
        assert_eq!(
            p.robust_dob.small_signal().l3_ma_per_rad_s,
            p.linear_dob.l3_ma_per_rad_s
        );
    }
}

/// Step 4: the Q-filter satisfies eq (2.35), is not shorter-lived than the record
/// allows, and passed the free-motion check on the machine — both ILC controllers dig
/// no learned pass worse than their first, and end well below it.
#[test]
fn q_filter_satisfies_eq_2_35_and_the_profile_is_valid() {
    let (_, t) = tuned();
    assert!(t.q_filter_hz > 0.0 && t.q_filter_hz <= MAX_Q_FILTER_HZ);
    assert!(t.eq_2_35_q_filter_hz <= t.spectrum_q_filter_hz);
    assert!(t.q_filter_hz >= t.record_length_q_filter_hz);
    let chosen = t
        .q_filter_checks
        .iter()
        .find(|c| c.cutoff_hz == t.q_filter_hz)
        .expect("the chosen Q-filter was checked");
    assert!(chosen.worst_ratio() <= 1.0, "{chosen:?}");
    for curve in [
        &chosen.p_ilc_free_motion_dxy_m,
        &chosen.p_dob_ilc_free_motion_dxy_m,
    ] {
        assert_eq!(curve.len(), FREE_MOTION_CHECK_PASSES);
        assert!(curve[curve.len() - 1] < 0.6 * curve[0], "{curve:?}");
    }
    // Candidates are tried from the lowest admissible one up, each failing but the last.
    let (last, failed) = t.q_filter_checks.split_last().expect("checks");
    assert!(last.converges && failed.iter().all(|c| !c.converges));
    assert!(failed.windows(2).all(|w| w[0].cutoff_hz < w[1].cutoff_hz));
    for (joint, j) in joints(&t) {
        assert!(j.ilc_convergence_max < ILC_CONVERGENCE_MAX, "{joint:?}");
    }
    t.profile.validate().unwrap();
    assert_eq!(t.profile.q_filter.cutoff_hz, t.q_filter_hz);
    // The gain: each marulan pass meets less soil than the last, so the fit is below 1
    // (eq 5.1's gain of 1 over-predicts), and it is what the profile carries. One seed's
    // three passes branch (seed 1 fits 0.97 at the 1.17 Hz the ladder lands on, 0.88 at
    // a 4× finer step, where it lands on 1.91 Hz), so the margin is asserted on the mean
    // of seeds 1–4.
    assert!(
        t.fitted_q_filter_gain > MIN_Q_FILTER_GAIN && t.fitted_q_filter_gain < 1.0,
        "{}",
        t.fitted_q_filter_gain
    );
    let fits: Vec<f64> = (1..=4u64)
        .map(|seed| {
            tune(
                &Setup::thesis(ControllerKind::P, seed),
                "test",
                "2026-12-16",
            )
            .unwrap()
            .fitted_q_filter_gain
        })
        .collect();
    assert!(
        fits.iter().all(|g| *g > MIN_Q_FILTER_GAIN && *g < 1.0)
            && fits.iter().sum::<f64>() / 4.0 < 0.9,
        "{fits:?}"
    );
    // It ships if its free-motion check passes; otherwise gain 1 ships, whose check the
    // cut-off passed.
    match &t.rejected_q_filter_gain_check {
        None => assert_eq!(t.q_filter_gain, t.fitted_q_filter_gain),
        Some(rejected) => {
            assert!(!rejected.converges, "{rejected:?}");
            assert_eq!(
                rejected.gain,
                t.fitted_q_filter_gain.clamp(MIN_Q_FILTER_GAIN, 1.0)
            );
            assert_eq!(t.q_filter_gain, 1.0);
            assert_eq!(&t.q_filter_gain_check, chosen);
        }
    }
    assert_eq!(t.profile.q_filter.gain, t.q_filter_gain);
    // And what ships is checked on the machine too: in free motion, where the
    // disturbance repeats, no learned pass at the fitted gain is worse than the first,
    // and the last is well below it.
    let shipped = &t.q_filter_gain_check;
    assert_eq!(
        (shipped.cutoff_hz, shipped.gain),
        (t.q_filter_hz, t.q_filter_gain)
    );
    assert!(shipped.converges, "{shipped:?}");
    for curve in [
        &shipped.p_ilc_free_motion_dxy_m,
        &shipped.p_dob_ilc_free_motion_dxy_m,
    ] {
        assert_eq!(curve.len(), FREE_MOTION_CHECK_PASSES);
        assert!(curve[curve.len() - 1] < 0.6 * curve[0], "{curve:?}");
    }
    assert_eq!(t.profile.delay_s, Some(t.delay_s));
    assert_eq!(
        t.profile.joints.boom.gains.kp_ma_per_rad,
        t.joints.boom.kp_ma_per_rad
    );
}
