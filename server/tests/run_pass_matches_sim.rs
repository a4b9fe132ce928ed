//! Issue 4: "at a high speed factor `run-pass` matches the lockstep `sim` of the same
//! seed within 5 %". The lockstep path models the bus's command rounding and the
//! realtime path's start-up, so the per-pass metrics are in fact identical — over
//! several passes, so the realtime path's ILC learning is checked too.
#![allow(clippy::unwrap_used)]

use std::process::Command;

fn passes(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_excavator"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["passes"].clone()
}

#[test]
fn run_pass_equals_sim_for_the_same_seed() {
    // Three passes of P-DOB-ILC: the ILC's learning between passes goes through the
    // realtime path's telemetry, records and plans too.
    for (controller, seed, n) in [("p-dob-ilc", "9", "3"), ("pi", "4", "1")] {
        let rt = passes(&[
            "run-pass",
            "--controller",
            controller,
            "--seed",
            seed,
            "--passes",
            n,
            "--sim-speed",
            "0",
            "--json",
        ]);
        let sim = passes(&[
            "sim",
            "--controller",
            controller,
            "--passes",
            n,
            "--seed",
            seed,
            "--json",
        ]);
        assert_eq!(rt, sim, "{controller} seed {seed}");
        assert_eq!(rt.as_array().unwrap().len(), n.parse::<usize>().unwrap());
        let d = rt[0]["dxy_rms_m"].as_f64().unwrap();
        assert!(d > 0.05, "the pass must dig ({d})");
    }
}
