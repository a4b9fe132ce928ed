//! `excavator`: the autonomous excavation product's binary — the service (`serve`),
//! its tokens, and the command-line tools over control-core and the simulated machine.

use std::process::ExitCode;

use clap::Parser;
use tracing_subscriber::EnvFilter;

mod cli;

/// Logs go to stderr (stdout carries the JSON and the service's URL). `EXCAVATOR_LOG`
/// is a filter (`info`, `excavator=debug,sqlx=warn`, …); the default is `info` for the
/// service, `warn` for the tools. `--log-format json` writes one JSON object a line.
fn init_logging(format: cli::LogFormat, default: &str) {
    let filter = EnvFilter::try_from_env("EXCAVATOR_LOG")
        .unwrap_or_else(|_| EnvFilter::new(format!("{default},sqlx=warn,tower_http=warn")));
    let builder = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(filter);
    match format {
        cli::LogFormat::Text => builder.init(),
        cli::LogFormat::Json => builder
            .json()
            .with_current_span(true)
            .with_span_list(false)
            .init(),
    }
}

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    let default = if matches!(args.command, cli::Command::Serve(_)) {
        "info"
    } else {
        "warn"
    };
    init_logging(args.log_format, default);
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
