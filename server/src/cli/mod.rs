//! Command-line interface. The JSON printed with `--json` is a contract: scripts read
//! these field names, so they are only ever extended, never renamed.

use clap::{Parser, Subcommand};

mod analyze;

/// Autonomous trench digging with a hydraulic excavator (P-DOB-ILC).
#[derive(Debug, Parser)]
#[command(name = "excavator", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Frequency-domain and information-theoretic analyses of the thesis.
    Analyze(analyze::AnalyzeArgs),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Analyze(args) => analyze::run(args),
    }
}

/// Print a value as pretty JSON on stdout.
pub(crate) fn print_json(value: &impl serde::Serialize) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    Ok(())
}
