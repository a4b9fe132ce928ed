//! `excavator`: the autonomous excavation product's binary. Today it carries the
//! command-line tools over control-core (analysis of the thesis's controllers); the
//! service (`serve`) grows here on the same shape.

use std::process::ExitCode;

use clap::Parser;

mod cli;

/// Logs go to stderr (stdout carries the JSON); `EXCAVATOR_LOG` sets the level
/// (error, warn, info, debug, trace; default warn).
fn init_logging() {
    let level = std::env::var("EXCAVATOR_LOG")
        .ok()
        .and_then(|l| l.parse::<tracing::Level>().ok())
        .unwrap_or(tracing::Level::WARN);
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_max_level(level)
        .init();
}

fn main() -> ExitCode {
    init_logging();
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
