//! Outside tools that tests check our code against ("oracles"), and what a test does
//! when one is missing: under CI it fails, because a test that skips its oracle
//! proves nothing; locally it is skipped, with a line that shows in a plain
//! `cargo test` (the harness captures `println!`/`eprintln!` of a passing test, so
//! the line goes straight to the process's standard error instead).
//!
//! ```no_run
//! # use std::process::Command;
//! # let file = std::fs::File::open("candump.log").unwrap();
//! if !test_support::oracle::require_program("log2long", "apt-get install -y can-utils") {
//!     return;
//! }
//! let long = test_support::oracle::stdout_of(Command::new("log2long").stdin(file));
//! ```

use std::ffi::OsStr;
use std::io::Write as _;
use std::os::unix::fs::PermissionsExt as _;
use std::path::Path;
use std::process::{Command, Stdio};

/// Whether this run is under CI: `CI` set to anything but empty, `0` or `false` (CI
/// services and `.ci/run` set `CI=true`; deploy/test.sh reads it the same way).
pub fn in_ci() -> bool {
    ci_value(std::env::var_os("CI").as_deref())
}

fn ci_value(value: Option<&OsStr>) -> bool {
    value
        .and_then(OsStr::to_str)
        .is_some_and(|v| !v.is_empty() && v != "0" && !v.eq_ignore_ascii_case("false"))
}

/// Whether `program` is an executable file in a directory of `PATH`.
pub fn on_path(program: &str) -> bool {
    let Some(path) = std::env::var_os("PATH") else {
        return false;
    };
    std::env::split_paths(&path).any(|dir| is_executable(&dir.join(program)))
}

fn is_executable(path: &Path) -> bool {
    path.metadata()
        .is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

/// Whether `python3` runs and imports every one of `modules`.
pub fn python_has(modules: &[&str]) -> bool {
    Command::new("python3")
        .arg("-c")
        .arg(format!("import {}", modules.join(", ")))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Requires the program `program` on `PATH` (`install` says how to get it). Returns
/// whether the test can go on; see [`require`].
#[track_caller]
pub fn require_program(program: &str, install: &str) -> bool {
    require(&format!("`{program}`"), on_path(program), install)
}

/// Requires `python3` with `modules` importable (`install` says how to get them).
/// Returns whether the test can go on; see [`require`].
#[track_caller]
pub fn require_python(modules: &[&str], install: &str) -> bool {
    require(
        &format!("python3 with {}", modules.join(", ")),
        python_has(modules),
        install,
    )
}

/// Requires the oracle `what`, found or not as `available` says. Returns true when it
/// is there. When it is not: under CI, panics (the test fails); otherwise writes a
/// `SKIPPED` line to standard error, past the test harness's capture, and returns
/// false, so that the test returns at once.
#[track_caller]
pub fn require(what: &str, available: bool, install: &str) -> bool {
    gate(in_ci(), what, available, install, |line| {
        // Not `eprintln!`: the harness would capture it and show it only on failure.
        let _ = writeln!(std::io::stderr().lock(), "{line}");
    })
}

#[track_caller]
fn gate(ci: bool, what: &str, available: bool, install: &str, skip: impl FnOnce(&str)) -> bool {
    if available {
        return true;
    }
    let thread = std::thread::current();
    let test = thread.name().filter(|n| *n != "main").unwrap_or("a test");
    if ci {
        panic!(
            "{test}: {what} is missing ({install}); under CI a test whose oracle is \
             missing fails instead of skipping"
        );
    }
    skip(&format!(
        "SKIPPED {test}: {what} is missing ({install}); with CI=true this test fails"
    ));
    false
}

/// Runs an oracle's command to its end and returns its standard output as text; the
/// command must start and exit successfully (a failure shows its standard error).
#[track_caller]
pub fn stdout_of(command: &mut Command) -> String {
    let out = command
        .output()
        .unwrap_or_else(|e| panic!("running {command:?}: {e}"));
    assert!(
        out.status.success(),
        "{command:?} failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap_or_else(|e| panic!("{command:?} printed non-UTF-8: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ci_is_any_value_but_empty_zero_or_false() {
        for (value, ci) in [
            (None, false),
            (Some(""), false),
            (Some("0"), false),
            (Some("false"), false),
            (Some("FALSE"), false),
            (Some("true"), true),
            (Some("1"), true),
            (Some("yes"), true),
        ] {
            assert_eq!(ci_value(value.map(OsStr::new)), ci, "CI={value:?}");
        }
    }

    #[test]
    fn an_available_oracle_passes_everywhere() {
        for ci in [false, true] {
            assert!(gate(ci, "x", true, "y", |_| panic!("no skip expected")));
        }
    }

    #[test]
    fn a_missing_oracle_skips_visibly_outside_ci() {
        let mut line = String::new();
        let go_on = gate(false, "`nothing`", false, "apt-get install nothing", |l| {
            line = l.to_owned();
        });
        assert!(!go_on);
        assert!(line.starts_with("SKIPPED "), "{line}");
        assert!(
            line.contains("`nothing` is missing (apt-get install nothing)"),
            "{line}"
        );
        assert!(
            line.contains("a_missing_oracle_skips_visibly_outside_ci"),
            "{line}"
        );
    }

    #[test]
    #[should_panic(expected = "`nothing` is missing (apt-get install nothing); under CI")]
    fn a_missing_oracle_fails_under_ci() {
        gate(true, "`nothing`", false, "apt-get install nothing", |_| {});
    }

    #[test]
    fn programs_are_found_on_the_path() {
        assert!(on_path("sh"));
        assert!(!on_path("no-such-program-anywhere"));
    }

    #[test]
    fn stdout_of_returns_the_output_and_fails_on_failure() {
        assert_eq!(
            stdout_of(Command::new("sh").args(["-c", "echo hi"])),
            "hi\n"
        );
        let failed = std::panic::catch_unwind(|| {
            stdout_of(Command::new("sh").args(["-c", "echo oops >&2; exit 3"]))
        });
        assert!(failed.is_err());
    }
}
