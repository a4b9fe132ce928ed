//! The layers are the crates: the realtime side (`excavator-rt`: the loop, the CAN
//! protocol, the clock) knows a bus and never what is behind it, and runs no database,
//! web framework or viewer. Cargo enforces it at build time only if no crate of theirs is
//! a dependency; this test reads the dependency tree cargo resolves and holds it there.

use std::collections::BTreeSet;
use std::process::Command;

/// The packages `package`'s library is built from (normal and build dependencies, not
/// dev-dependencies), as cargo resolves them for this workspace.
fn dependencies(package: &str) -> BTreeSet<String> {
    let out = Command::new(env!("CARGO"))
        .args(["tree", "--locked", "--offline", "-p", package])
        .args(["-e", "normal,build", "--prefix", "none", "--format", "{p}"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("running cargo tree");
    assert!(
        out.status.success(),
        "cargo tree -p {package} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|line| line.split_whitespace().next())
        .map(str::to_owned)
        .collect()
}

/// Crates that must never be below the realtime side: the simulated plant, Rerun, the
/// database, the web framework and the async runtime it needs, the plotting library.
const FORBIDDEN_IN_RT: [&str; 8] = [
    "excavator-sim",
    "excavator-plc",
    "rerun",
    "sqlx",
    "axum",
    "tokio",
    "utoipa",
    "plotters",
];

#[test]
fn the_realtime_crate_depends_on_no_simulator_database_web_or_viewer() {
    let deps = dependencies("excavator-rt");
    // The tree was read: the crate and what it is built on are in it.
    for expected in ["excavator-rt", "control-core", "socketcan", "rtrb"] {
        assert!(
            deps.contains(expected),
            "{expected} missing from the tree: {deps:?}"
        );
    }
    let found: Vec<_> = FORBIDDEN_IN_RT
        .iter()
        .filter(|name| deps.contains(**name))
        .collect();
    assert!(found.is_empty(), "excavator-rt depends on {found:?}");
}

#[test]
fn control_core_depends_on_no_simulator_and_no_service() {
    let deps = dependencies("control-core");
    assert!(deps.contains("control-core"), "{deps:?}");
    let found: Vec<_> = FORBIDDEN_IN_RT
        .iter()
        .chain(&["excavator-rt", "socketcan", "nix"])
        .filter(|name| deps.contains(**name))
        .collect();
    assert!(found.is_empty(), "control-core depends on {found:?}");
}

#[test]
fn the_simulator_is_only_behind_the_virtual_plc() {
    // Of the service's crates, only the virtual PLC (and what wires it) names the plant;
    // the store and the protocol vocabulary do not.
    for package in ["excavator-protocol", "excavator-store"] {
        let deps = dependencies(package);
        assert!(deps.contains(package), "{deps:?}");
        assert!(
            !deps.contains("excavator-sim"),
            "{package} depends on the simulator"
        );
        assert!(!deps.contains("rerun"), "{package} depends on rerun");
    }
    assert!(dependencies("excavator-plc").contains("excavator-sim"));
}

#[test]
fn the_supervisor_is_handed_a_machine_and_never_picks_the_bus() {
    // The binary builds SocketCAN or the virtual PLC and its simulator and hands the
    // supervisor a `Machine`; the supervisor's crate names neither the PLC nor the plant.
    let deps = dependencies("excavator-supervisor");
    for expected in ["excavator-supervisor", "excavator-rt", "excavator-store"] {
        assert!(
            deps.contains(expected),
            "{expected} missing from the tree: {deps:?}"
        );
    }
    let found: Vec<_> = [
        "excavator-plc",
        "excavator-sim",
        "rerun",
        "axum",
        "plotters",
    ]
    .iter()
    .filter(|name| deps.contains(**name))
    .collect();
    assert!(
        found.is_empty(),
        "excavator-supervisor depends on {found:?}"
    );
}

#[test]
fn the_api_is_handed_the_simulated_machines_controls_and_names_no_plc() {
    // `/sim/faults` speaks to a `SimControl` (excavator-protocol); the binary hands it
    // the virtual PLC's. The API's crate names neither the PLC nor the plant.
    let deps = dependencies("excavator-api");
    for expected in [
        "excavator-api",
        "excavator-protocol",
        "excavator-supervisor",
        "axum",
    ] {
        assert!(
            deps.contains(expected),
            "{expected} missing from the tree: {deps:?}"
        );
    }
    let found: Vec<_> = ["excavator-plc", "excavator-sim", "rerun", "plotters"]
        .iter()
        .filter(|name| deps.contains(**name))
        .collect();
    assert!(found.is_empty(), "excavator-api depends on {found:?}");
}
