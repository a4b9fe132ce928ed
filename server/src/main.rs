//! `excavator`: the autonomous excavation product's binary. Today it carries the
//! command-line tools over control-core (analysis of the thesis's controllers); the
//! service (`serve`) grows here on the same shape.

use std::process::ExitCode;

use clap::Parser;

pub mod can;
mod cli;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
