//! Machine profiles at the binary's edge: TOML round trip, `--machine thesis`
//! identical to the defaults, a profile file identical to the profile it was written
//! from, and bad or incomplete profiles refused with an error naming the field.
#![allow(clippy::unwrap_used)]

use crate::cli_common;
use cli_common::{excavator, json, stderr};

use control_core::profile::{JointMode, MachineProfile};
use excavator::profile::{ParseError, parse_profile, profile_toml};
use serde_json::Value;

fn without_wall_time(mut v: Value) -> Value {
    v.as_object_mut().unwrap().remove("wall_time_s");
    v
}

fn temp_file(name: &str, text: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("excavator-profile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn profiles_round_trip_through_toml_exactly() {
    let mut p = MachineProfile::thesis();
    assert_eq!(parse_profile(&profile_toml(&p).unwrap()).unwrap(), p);
    // With the optional identification fields and awkward floats.
    p.delay_s = Some(0.0123456789);
    p.joints.boom.mode = Some(JointMode {
        mode_rad_per_s: 16.123456789012345,
        mode_damping: 0.1 + 0.2,
    });
    p.joints.stick.gains.kp_ma_per_rad = 1.0 / 3.0;
    let text = profile_toml(&p).unwrap();
    assert_eq!(parse_profile(&text).unwrap(), p, "{text}");
}

#[test]
fn incomplete_or_unknown_fields_are_refused_naming_them() {
    let text = profile_toml(&MachineProfile::thesis()).unwrap();
    let missing = text.replacen("kp_ma_per_rad = 631.0\n", "", 1);
    assert_ne!(missing, text);
    let err = parse_profile(&missing).unwrap_err();
    assert!(matches!(err, ParseError::Toml(_)));
    assert!(err.to_string().contains("kp_ma_per_rad"), "{err}");

    let typo = text.replacen("tau_s", "tau_ms", 1);
    let err = parse_profile(&typo).unwrap_err().to_string();
    assert!(err.contains("tau_ms"), "{err}");

    let negative = text.replacen("kp_ma_per_rad = 631.0", "kp_ma_per_rad = -631.0", 1);
    let err = parse_profile(&negative).unwrap_err().to_string();
    assert!(err.contains("joints.stick.gains.kp_ma_per_rad"), "{err}");

    let amplifying = text.replacen("gain = 1.0", "gain = 1.5", 1);
    assert_ne!(amplifying, text);
    let err = parse_profile(&amplifying).unwrap_err().to_string();
    assert!(err.contains("q_filter.gain"), "{err}");

    // A profile written before the Q-filter had a gain is eq (5.1) as printed.
    let older = text.replacen("gain = 1.0\n", "", 1);
    assert_ne!(older, text);
    assert_eq!(parse_profile(&older).unwrap(), MachineProfile::thesis());
}

const SHIPPED: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../deploy/machines/pc05-sim.toml"
);

/// On the simulated machine the default is the shipped tuned profile, built in: the
/// same bits as `--machine pc05-sim` and as the file in deploy/machines/. The thesis's
/// tables are one `--machine thesis` away, and written to a file they dig the same bits.
#[test]
fn the_shipped_profile_is_the_default_bit_for_bit() {
    let base = [
        "sim",
        "--controller",
        "p-dob-ilc",
        "--passes",
        "2",
        "--seed",
        "3",
    ];
    let sim = |more: &[&str]| without_wall_time(json(&[&base[..], more, &["--json"]].concat()));
    let default = sim(&[]);
    assert_eq!(default, sim(&["--machine", "pc05-sim"]));
    assert_eq!(default, sim(&["--machine", SHIPPED]));
    let thesis = sim(&["--machine", "thesis"]);
    assert_ne!(default, thesis, "the tuned gains dig differently");
    let path = temp_file(
        "thesis.toml",
        &profile_toml(&MachineProfile::thesis()).unwrap(),
    );
    assert_eq!(sim(&["--machine", path.to_str().unwrap()]), thesis);

    let run = |more: &[&str]| {
        let mut args = vec![
            "run-pass",
            "--controller",
            "p-ilc",
            "--seed",
            "2",
            "--sim-speed",
            "0",
            "--json",
        ];
        args.extend_from_slice(more);
        let mut v = json(&args);
        v.as_object_mut().unwrap().remove("machine");
        without_wall_time(v)
    };
    assert_eq!(run(&[]), run(&["--machine", "pc05-sim"]));
}

/// `compare` runs the thesis's experiment (Tables 4.1/4.2, eq 5.1) unless told
/// otherwise; the shipped profile is a `--machine` away.
#[test]
fn compare_runs_the_thesis_profile_by_default() {
    let base = ["compare", "--seeds", "1-1", "--passes", "2", "--json"];
    let default = json(&base);
    let thesis = json(&[&base[..], &["--machine", "thesis"]].concat());
    let shipped = json(&[&base[..], &["--machine", "pc05-sim"]].concat());
    assert_eq!(
        without_wall_time(default.clone()),
        without_wall_time(thesis)
    );
    assert_ne!(without_wall_time(default), without_wall_time(shipped));
}

#[test]
fn bad_machine_arguments_are_clear_errors() {
    for gain in ["0", "1.5", "nan"] {
        let out = excavator(&["compare", "--seeds", "1-1", "--q-filter-gain", gain]);
        assert!(!out.status.success(), "{gain}");
        let err = stderr(&out);
        assert!(err.contains("--q-filter-gain must be in (0, 1]"), "{err}");
    }
    let out = excavator(&["sim", "--controller", "p", "--machine", "no-such-machine"]);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(err.contains("unknown machine profile"), "{err}");

    let mut p = MachineProfile::thesis();
    p.joints.bucket.linear_dob.l1_per_s = 0.0;
    let path = temp_file("bad.toml", &profile_toml(&p).unwrap());
    for cmd in [
        &["sim", "--controller", "p"][..],
        &["run-pass", "--controller", "p", "--sim-speed", "0"][..],
        &["compare", "--seeds", "1-1"][..],
        &["validate"][..],
    ] {
        let out = excavator(&[cmd, &["--machine", path.to_str().unwrap()]].concat());
        assert!(!out.status.success(), "{cmd:?}");
        let err = stderr(&out);
        assert!(
            err.contains("joints.bucket.linear_dob.l1_per_s"),
            "{cmd:?}: {err}"
        );
    }
}

/// The JSON contract of `excavator tune`, and its profile loads back.
#[test]
fn tune_json_contract_and_its_profile_runs() {
    let dir = std::env::temp_dir().join(format!("excavator-tune-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("tuned.toml");
    let v = json(&[
        "tune",
        "--out",
        out.to_str().unwrap(),
        "--seed",
        "2",
        "--json",
    ]);
    assert_eq!(v["profile"], out.to_str().unwrap());
    for key in ["q_filter_hz", "delay_s"] {
        assert!(v[key].as_f64().unwrap() > 0.0, "{key}");
    }
    // Extension: the Q-filter's passband gain, in (0, 1].
    let gain = v["q_filter_gain"].as_f64().unwrap();
    assert!(gain > 0.0 && gain <= 1.0, "{gain}");
    for joint in ["boom", "stick", "bucket"] {
        let j = &v["joints"][joint];
        for key in [
            "kv_deg_per_s_per_ma",
            "tau_s",
            "kp_ma_per_rad",
            "dob_cutoff_rad_per_s",
        ] {
            assert!(j[key].as_f64().unwrap() > 0.0, "{joint}.{key}");
        }
        for key in ["mode_rad_per_s", "mode_damping"] {
            assert!(j.get(key).is_some(), "{joint}.{key} (a number or null)");
        }
    }
    let text = std::fs::read_to_string(&out).unwrap();
    let profile = parse_profile(&text).unwrap();
    // serde_json's float parsing may differ in the last bit; the TOML is exact.
    let kp = v["joints"]["boom"]["kp_ma_per_rad"].as_f64().unwrap();
    assert!((profile.joints.boom.gains.kp_ma_per_rad / kp - 1.0).abs() < 1e-12);
    let sim = json(&[
        "sim",
        "--controller",
        "p-dob-ilc",
        "--passes",
        "1",
        "--machine",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(sim["passes"][0]["dxy_rms_m"].as_f64().unwrap().is_finite());
    let out = excavator(&["tune", "--soil", "no-such-soil"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("unknown soil"));
}

/// `tune --sim-speed 0` runs the same procedure through the realtime loop, the virtual
/// PLC and the bus — the path of `tune --can` on a real machine — and finds the machine
/// the in-process run finds (the experiments start above p1 instead of at p1, and the
/// commands cross the bus, so not to the bit).
#[test]
fn tune_through_the_loop_finds_the_machine_the_in_process_run_finds() {
    let dir = std::env::temp_dir().join(format!("excavator-tune-loop-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("tuned-over-the-loop.toml");
    let over = json(&[
        "tune",
        "--sim-speed",
        "0",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    let direct = json(&["tune", "--json"]);
    assert_eq!(over["transport"], "virtual PLC");
    assert_eq!(direct["transport"], "in process");
    for joint in ["boom", "stick", "bucket"] {
        for (key, tolerance) in [
            ("kv_deg_per_s_per_ma", 0.15),
            ("step_kv_deg_per_s_per_ma", 0.25),
            ("kp_ma_per_rad", 0.2),
        ] {
            let (a, b) = (
                over["joints"][joint][key].as_f64().unwrap(),
                direct["joints"][joint][key].as_f64().unwrap(),
            );
            assert!(
                (a / b - 1.0).abs() < tolerance,
                "{joint}.{key}: {a} through the loop, {b} in process"
            );
        }
    }
    let checks = over["q_filter_checks"].as_array().unwrap();
    assert!(!checks.is_empty());
    // The soil passes are the same passes, so the fitted Q-filter gain is too, nearly.
    // (Which gain ships also rests on its free-motion check, which a marginal pass can
    // tip either way between the two transports.)
    let gain = |v: &Value| v["fitted_q_filter_gain"].as_f64().unwrap();
    assert!(
        (gain(&over) / gain(&direct) - 1.0).abs() < 0.1,
        "Q-filter gain {} through the loop, {} in process",
        gain(&over),
        gain(&direct)
    );
    let profile = excavator::profile::load_machine(out.to_str().unwrap()).unwrap();
    assert!(
        profile.machine.contains("virtual PLC"),
        "{}",
        profile.machine
    );
    // Refused before anything moves: an interface that is not there, both machines at
    // once.
    let e = stderr(&excavator(&["tune", "--can", "no-such-can9"]));
    assert!(e.contains("--can no-such-can9"), "{e}");
    // (An interface no machine has: a test never opens a real bus.)
    let e = stderr(&excavator(&[
        "tune",
        "--can",
        "no-such-can9",
        "--sim-speed",
        "0",
    ]));
    assert!(e.contains("--sim-speed") && e.contains("--can"), "{e}");
}

/// Ctrl-C while the tuner drives the machine e-stops it through the loop and ends the
/// tuning with that reason (the valves neutral), instead of killing the process
/// mid-move.
#[test]
fn ctrl_c_during_tuning_estops_the_machine() {
    use nix::sys::signal::{Signal, kill};
    use nix::unistd::Pid;
    use std::io::BufRead as _;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_excavator"))
        .args(["tune", "--sim-speed", "2"])
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Its standard error, line by line as it comes.
    let (tx, lines) = std::sync::mpsc::channel();
    let reader = std::io::BufReader::new(child.stderr.take().unwrap());
    std::thread::spawn(move || {
        for line in reader.lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let mut said = Vec::new();
    // Once the first pass in soil has begun (7 s long at 2× real time): the tuner drives.
    let what = "the tuner's first pass in soil";
    let first = "tune: pass 1 of";
    test_support::wait::until_blocking(std::time::Duration::from_secs(60), what, || {
        said.extend(lines.try_iter());
        if said.iter().any(|l: &String| l.starts_with(first)) {
            Ok(())
        } else {
            Err(said.join("\n"))
        }
    });
    let pid = Pid::from_raw(i32::try_from(child.id()).unwrap());
    kill(pid, Signal::SIGINT).unwrap();
    let started = std::time::Instant::now();
    let status = child.wait().unwrap();
    said.extend(lines.iter());
    let e = said.join("\n");
    assert!(!status.success(), "{e}");
    // It ended on its own, with the e-stop as the reason (a killed process has no
    // exit code and says nothing).
    assert_eq!(status.code(), Some(1), "{e}");
    assert!(e.contains("Ctrl-C: e-stopped"), "{e}");
    assert!(e.contains("latched") && e.contains("e-stop"), "{e}");
    assert!(started.elapsed() < std::time::Duration::from_secs(10));
}

/// The shipped profile of the simulated PC05-7 is valid.
#[test]
fn shipped_profile_loads() {
    let from_file = excavator::profile::load_machine(SHIPPED).unwrap();
    assert_eq!(
        excavator::profile::load_machine("pc05-sim").unwrap(),
        from_file,
        "the built-in profile is the shipped file"
    );
    // Eq (5.1) at most: a passband gain in (0, 1] (1 since the tuner's fitted gain failed
    // its free-motion check on the exact contact's plant; docs/simulation.md).
    let gain = from_file.q_filter.gain;
    assert!(gain > 0.0 && gain <= 1.0, "{:?}", from_file.q_filter);
}

/// The parts of chapter 6's ordering that hold with the shipped profile (`serve`'s default),
/// on seeds 1–3 (docs/simulation.md, "Machine profiles"). In clay the tuned observer
/// helps (P-DOB beats P; with Table 4.2 it barely does) and every controller ends no worse
/// than with the thesis's gains. In marulan P-DOB-ILC ends best of the five (on seeds
/// 1–50 and 100–149 in every bootstrap resample), and P-ILC below PI and P-DOB. P does
/// not end worst (PI does), so that is not claimed; nor is a fitted Q-filter gain's
/// effect, since the shipped gain is 1 (the tuner rejected its fit on this plant).
#[test]
fn shipped_profile_orderings_that_hold() {
    let run = |soil: &str, more: &[&str]| {
        json(
            &[
                &[
                    "compare", "--seeds", "1-3", "--passes", "7", "--soil", soil, "--json",
                ][..],
                if more.contains(&"--machine") {
                    &[][..]
                } else {
                    &["--machine", "pc05-sim"][..]
                },
                more,
            ]
            .concat(),
        )
    };
    let last = |v: &Value, k: &str, series: &str| {
        let xs = v["controllers"][k][series].as_array().unwrap();
        xs[xs.len() - 1].as_f64().unwrap()
    };
    let dxy = |v: &Value, k: &str| last(v, k, "mean_dxy_rms_m_by_pass");

    let (clay, clay_thesis) = (run("clay", &[]), run("clay", &["--machine", "thesis"]));
    // P-DOB against P: 40 % lower with the tuned observer, a tie with Table 4.2's
    // (1.000 against 1.003 cm).
    let gain = |v: &Value| 1.0 - dxy(v, "p-dob") / dxy(v, "p");
    assert!(gain(&clay) > 0.2, "{}", gain(&clay));
    assert!(gain(&clay_thesis) < 0.05, "{}", gain(&clay_thesis));
    for k in ["p", "pi", "p-dob", "p-ilc", "p-dob-ilc"] {
        assert!(dxy(&clay, k) <= dxy(&clay_thesis, k), "{k}");
    }

    let marulan = run("marulan", &[]);
    for other in ["p", "pi", "p-dob", "p-ilc"] {
        assert!(
            dxy(&marulan, "p-dob-ilc") < dxy(&marulan, other),
            "p-dob-ilc {other}"
        );
    }
    for other in ["pi", "p-dob"] {
        assert!(
            dxy(&marulan, "p-ilc") < dxy(&marulan, other),
            "p-ilc {other}"
        );
    }
}
