//! The simulation commands as scripts use them: JSON field names (contracts)
//! and clear errors with a non-zero exit on bad input.
#![allow(clippy::unwrap_used)]

use crate::cli_common;
use cli_common::{excavator, json, sim, stderr};

#[test]
fn sim_json_contract() {
    let v = sim("p-dob-ilc", "2", "4");
    assert_eq!(v["controller"], "p-dob-ilc");
    assert_eq!(v["seed"], 4);
    let passes = v["passes"].as_array().unwrap();
    assert_eq!(passes.len(), 2);
    for (i, p) in passes.iter().enumerate() {
        assert_eq!(p["pass"], i as u64 + 1);
        for key in [
            "dxy_rms_m",
            "theta_rms_rad",
            "overshoot_m",
            "duration_s",
            "soil_removed_m3",
        ] {
            assert!(p[key].as_f64().is_some(), "{key} missing in {p}");
        }
        for joint in ["boom", "stick", "bucket"] {
            let s = p["saturation"][joint].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&s));
        }
    }
    assert!(v["sim_time_s"].as_f64().unwrap() > 28.0);
    assert!(v["wall_time_s"].as_f64().is_some());
    // Same seed, same output (determinism through the CLI).
    let w = sim("p-dob-ilc", "2", "4");
    assert_eq!(v["passes"], w["passes"]);
}

#[test]
fn trench_json_contract() {
    let v = json(&[
        "sim",
        "--trench",
        "--length-m",
        "2.1",
        "--tram-m",
        "0.9",
        "--rms-target-m",
        "0.05",
        "--max-passes-per-cut",
        "3",
        "--controller",
        "p-ilc",
        "--seed",
        "2",
        "--json",
    ]);
    let cuts = v["cuts"].as_array().unwrap();
    assert_eq!(cuts.len(), 2, "1.2 m cut + one 0.9 m tram covers 2.1 m");
    let mut total = 0;
    for c in cuts {
        let n = c["passes"].as_u64().unwrap();
        assert!((1..=3).contains(&n));
        total += n;
        let reached = c["reached_target"].as_bool().unwrap();
        let last = c["final_dxy_rms_m"].as_f64().unwrap();
        assert_eq!(
            reached,
            last < 0.05,
            "reached_target must agree with the final RMS"
        );
    }
    assert_eq!(v["total_passes"].as_u64().unwrap(), total);
}

#[test]
fn compare_json_contract_and_plot() {
    let dir = std::env::temp_dir().join(format!("excavator-compare-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let plot = dir.join("fig.svg");
    let v = json(&[
        "compare",
        "--seeds",
        "1-3",
        "--passes",
        "2",
        "--plot",
        plot.to_str().unwrap(),
        "--json",
    ]);
    for k in ["p", "pi", "p-dob", "p-ilc", "p-dob-ilc"] {
        assert_eq!(
            v["controllers"][k]["mean_dxy_rms_m_by_pass"]
                .as_array()
                .unwrap()
                .len(),
            2
        );
        assert_eq!(
            v["controllers"][k]["mean_theta_rms_rad_by_pass"]
                .as_array()
                .unwrap()
                .len(),
            2
        );
    }
    for k in ["p-ilc_vs_p", "p-dob-ilc_vs_p-dob", "p-dob-ilc_vs_p-ilc"] {
        assert!(v["ri"][k].as_f64().is_some(), "{k}");
    }
    // Every seed's curve, and the mean and median are theirs.
    let f = |x: &serde_json::Value| x.as_f64().unwrap();
    for k in ["p", "pi", "p-dob", "p-ilc", "p-dob-ilc"] {
        let c = &v["controllers"][k];
        let by_seed = c["dxy_rms_m_by_seed"].as_array().unwrap();
        assert_eq!(by_seed.len(), 3, "{k}");
        for pass in 0..2 {
            let mut x: Vec<f64> = by_seed.iter().map(|s| f(&s[pass])).collect();
            let mean = x.iter().sum::<f64>() / 3.0;
            assert!(
                (mean - f(&c["mean_dxy_rms_m_by_pass"][pass])).abs() < 1e-12,
                "{k}"
            );
            x.sort_by(f64::total_cmp);
            assert_eq!(x[1], f(&c["median_dxy_rms_m_by_pass"][pass]), "{k}");
        }
    }
    // Fig 6.5's saturation per valve, by pass; the boom's is the older boom-only key.
    for k in ["p", "pi", "p-dob", "p-ilc", "p-dob-ilc"] {
        let c = &v["controllers"][k];
        for valve in ["boom", "stick", "bucket"] {
            let by_pass = c["mean_saturation_by_pass"][valve].as_array().unwrap();
            assert_eq!(by_pass.len(), 2, "{k} {valve}");
            assert!(by_pass.iter().all(|s| (0.0..=1.0).contains(&f(s))), "{k}");
        }
        assert_eq!(
            c["mean_saturation_by_pass"]["boom"],
            c["mean_boom_saturation_by_pass"]
        );
    }
    let svg = std::fs::read_to_string(&plot).unwrap();
    assert!(svg.contains("<svg") && svg.contains("p-dob-ilc"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn identify_json_contract() {
    let v = json(&["identify", "--json"]);
    for joint in ["boom", "stick", "bucket"] {
        for key in [
            "kv_deg_per_s_per_ma",
            "tau_s",
            "rms_error_deg_per_s",
            "mean_speed_deg_per_s",
        ] {
            assert!(v[joint][key].as_f64().unwrap() > 0.0, "{joint}.{key}");
        }
    }
    // Section 3.1.4: in soil the free-motion model's error grows, several-fold for the
    // boom and the stick on the thesis's machine (Table 4.1's gains: 12× and 7×). The
    // bucket's grows 1.7× (6.8 → 11.4 deg/s; the thesis's 4.6×): its free-motion error is
    // mostly its limit cycle at K_p 986, which the step of first order under-resolved
    // (it gave 3.4×, and 1.5× at a 4× finer step; docs/validation.md, section 2).
    let f = json(&["identify", "--machine", "thesis", "--json"]);
    let s = json(&["identify", "--machine", "thesis", "--in-soil", "--json"]);
    for (joint, growth) in [("boom", 3.0), ("stick", 3.0), ("bucket", 1.3)] {
        let free = f[joint]["free_motion_model_rms_error_deg_per_s"]
            .as_f64()
            .unwrap();
        let in_soil = s[joint]["free_motion_model_rms_error_deg_per_s"]
            .as_f64()
            .unwrap();
        assert!(
            in_soil > growth * free,
            "{joint}: free {free} vs soil {in_soil}"
        );
    }
}

#[test]
fn bad_input_is_a_clear_error() {
    let cases: [(&[&str], &str); 7] = [
        (
            &["sim", "--controller", "pd", "--json"],
            "unknown controller",
        ),
        (
            &["sim", "--controller", "p", "--cut-depth-m", "-0.2"],
            "--cut-depth-m",
        ),
        (&["sim", "--controller", "p", "--passes", "0"], "--passes"),
        (
            &["sim", "--controller", "p", "--soil", "moon-dust"],
            "unknown soil",
        ),
        (&["compare", "--seeds", "5-2"], "empty"),
        (
            &["compare", "--seeds", "1-2", "--plot", "/no/such/dir/x.svg"],
            "does not exist",
        ),
        (
            &["sim", "--controller", "p", "--cut-length-m", "0.3"],
            "cannot be dug",
        ),
    ];
    for (args, needle) in cases {
        let out = excavator(args);
        let err = stderr(&out);
        assert!(!out.status.success(), "{args:?} must fail");
        assert!(
            err.contains(needle),
            "{args:?}: error {err:?} should mention {needle:?}"
        );
    }
}

#[test]
fn soil_from_a_toml_file() {
    let dir = std::env::temp_dir().join(format!("excavator-soil-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = dir.join("soil.toml");
    std::fs::write(
        &good,
        r#"name = "test loam"
density_kg_per_m3 = 1700.0
friction_angle_rad = 0.52
tool_friction_angle_rad = 0.3
topsoil_cohesion_pa = 8000.0
subsoil_cohesion_pa = 20000.0
topsoil_depth_m = 0.3
adhesion_ratio = 0.5
smooth_sigma = 0.2
smooth_length_x_m = 0.5
smooth_length_z_m = 0.3
rough_sigma = 0.2
rough_length_x_m = 0.05
rough_length_z_m = 0.05
rocks_per_m2 = 1.0
rock_diameter_max_m = 0.1
loosened_depth_m = 0.05
loosened_factor = 0.7
swell_factor = 1.2
"#,
    )
    .unwrap();
    json(&[
        "sim",
        "--controller",
        "p",
        "--passes",
        "1",
        "--soil",
        good.to_str().unwrap(),
        "--json",
    ]);
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "name = \"x\"\ndensity_kg_per_m3 = 1700.0\ncolour = \"red\"\n",
    )
    .unwrap();
    let out = excavator(&["sim", "--controller", "p", "--soil", bad.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(err.contains("parsing soil file"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `compare --oracle` adds `"oracle": {"mean_dxy_rms_m_by_pass": [...]}` and
/// `--floor` adds `"floor"`; nothing else changes, and without them the fields are absent.
#[test]
fn compare_oracle_and_floor_json_contract() {
    let base = ["compare", "--seeds", "1-1", "--passes", "2", "--json"];
    let plain = json(&base);
    assert!(plain.get("oracle").is_none());
    assert!(plain.get("floor").is_none());
    let mut with = json(&[&base[..], &["--oracle", "--floor"]].concat());
    let oracle = &with["oracle"];
    for key in ["mean_dxy_rms_m_by_pass", "learned_mean_dxy_rms_m_by_pass"] {
        assert_eq!(oracle[key].as_array().unwrap().len(), 2, "{key}");
    }
    // The learned oracle's first attempt is the P-ILC pass, so its pass 1 is no worse.
    let p_ilc = plain["controllers"]["p-ilc"]["mean_dxy_rms_m_by_pass"][0]
        .as_f64()
        .unwrap();
    assert!(
        oracle["learned_mean_dxy_rms_m_by_pass"][0]
            .as_f64()
            .unwrap()
            <= p_ilc
    );
    // The repeatable-pass limit starts from P-ILC's own pass and keeps the best of its
    // attempts, so it is never worse; it digs until two attempts in a row gain under
    // 1 %, so at least three; and it says what it assumes.
    assert!(oracle["mean_dxy_rms_m_by_pass"][0].as_f64().unwrap() <= p_ilc);
    for attempts in oracle["mean_attempts_by_pass"].as_array().unwrap() {
        let a = attempts.as_f64().unwrap();
        assert!((3.0..=12.0).contains(&a), "{attempts}");
    }
    assert!(
        oracle["assumptions"]
            .as_str()
            .unwrap()
            .contains("repeats exactly")
    );
    // Learning a first pass of marulan until it repeats meets the machine's limits:
    // pressure-limited and stalled for much of it.
    let capacity = &oracle["capacity_by_pass"][0];
    assert!(
        capacity["pressure_limited"].as_f64().unwrap() > 0.5,
        "{capacity}"
    );
    assert!(capacity["stalled"].as_f64().unwrap() > 0.2, "{capacity}");
    for key in ["valve_saturated", "pressure_limited", "stalled"] {
        let p = &plain["controllers"]["p"]["capacity_by_pass"][0][key];
        assert!(p.as_f64().is_some(), "p.capacity_by_pass[0].{key}");
    }
    // The floor decomposes the last pass of every controller, as dug and as compare
    // reports it.
    let floor = &with["floor"];
    assert_eq!(floor["pass"], 2);
    for (name, curves) in plain["controllers"].as_object().unwrap() {
        let dug = floor["controllers"][name]["dxy_rms_m"].as_f64().unwrap();
        let reported = curves["mean_dxy_rms_m_by_pass"][1].as_f64().unwrap();
        assert_eq!(dug, reported, "{name}");
    }
    let obj = with.as_object_mut().unwrap();
    obj.remove("oracle");
    obj.remove("floor");
    obj.remove("wall_time_s");
    let mut plain = plain;
    plain.as_object_mut().unwrap().remove("wall_time_s");
    assert_eq!(with, plain);
}

/// `--substeps` sets the simulator's integration step; out of range it is refused.
#[test]
fn substeps_change_the_step_and_are_checked() {
    let run = |n: &str| {
        json(&[
            "sim",
            "--controller",
            "p",
            "--passes",
            "1",
            "--free-motion",
            "--substeps",
            n,
            "--json",
        ])
    };
    let coarse = run("5")["passes"][0]["dxy_rms_m"].as_f64().unwrap();
    let fine = run("40")["passes"][0]["dxy_rms_m"].as_f64().unwrap();
    assert_ne!(coarse, fine);
    assert!((coarse - fine).abs() < 0.3 * fine, "{coarse} {fine}");
    for bad in ["0", "1001", "ten"] {
        let out = excavator(&["sim", "--controller", "p", "--substeps", bad]);
        assert!(!out.status.success(), "--substeps {bad} was accepted");
        assert!(stderr(&out).contains("--substeps"), "{}", stderr(&out));
    }
}

/// `sim --free-motion`: the cut's passes with the ground far below (the tracking floor
/// without soil, the floor decomposition); it cannot be combined with a trench.
#[test]
fn sim_free_motion_digs_nothing_and_tracks_closely() {
    let v = json(&[
        "sim",
        "--controller",
        "p",
        "--passes",
        "1",
        "--free-motion",
        "--json",
    ]);
    let p = &v["passes"][0];
    assert_eq!(p["soil_removed_m3"].as_f64().unwrap(), 0.0);
    assert!(p["dxy_rms_m"].as_f64().unwrap() < 0.02, "{p}");
    let out = excavator(&["sim", "--controller", "p", "--free-motion", "--trench"]);
    assert!(!out.status.success());
}

/// `analyze predictability --json`: Fig 5.6's bars per joint and pass, the mean
/// attenuation by S and eq (5.8)'s low-frequency ratio, under the names scripts use.
#[test]
fn analyze_predictability_json_contract() {
    let v = json(&[
        "analyze",
        "predictability",
        "--controller",
        "p-ilc",
        "--seeds",
        "1-2",
        "--passes",
        "3",
        "--json",
    ]);
    for joint in ["boom", "stick", "bucket"] {
        for key in ["prediction_error_ratio_by_pass", "attenuated_ratio_by_pass"] {
            let bars = v["joints"][joint][key].as_array().unwrap();
            assert_eq!(bars.len(), 3, "{joint} {key}");
            assert!(bars.iter().all(|b| b.as_f64().unwrap() >= 0.0), "{joint}");
        }
        // Pass 1 has no prediction: its error is the whole disturbance.
        let first = v["joints"][joint]["prediction_error_ratio_by_pass"][0]
            .as_f64()
            .unwrap();
        assert!((first - 1.0).abs() < 1e-9, "{joint}: {first}");
    }
    assert!(v["mean_attenuation"].as_f64().unwrap() < 1.0);
    assert!(v["low_freq_ratio"].as_f64().unwrap() > 0.0);
    // Fig 5.9: where the disturbance's power has fallen 20 dB, above 1 rad/s and below
    // the 100 Hz loop's Nyquist frequency, and the Q-filter it was estimated through.
    let extent = v["disturbance_power_extent_rad_per_s"].as_f64().unwrap();
    assert!(
        extent > 1.0 && extent < std::f64::consts::PI * 100.0,
        "{extent}"
    );
    let cutoff = v["q_filter_cutoff_rad_per_s"].as_f64().unwrap();
    assert!(
        (cutoff - 3.0 * std::f64::consts::TAU).abs() < 1e-9,
        "{cutoff}"
    );
    let out = excavator(&[
        "analyze",
        "predictability",
        "--controller",
        "p",
        "--seeds",
        "1-2",
    ]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("ILC controller"), "{}", stderr(&out));
}
