//! The `totflow` command line: `main → run → Result`, anyhow only here. The binary is a thin
//! `main` in the root package that returns [`main`]'s exit code.
//!
//! Exit codes: 0 after a normal stop (end of input, `--duration`, Ctrl-C), 1 when the run
//! failed (bad configuration, an output or source that cannot be opened, a strict replay's bad
//! row), 2 for a command line clap cannot parse.
use std::io::IsTerminal;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::{Parser, Subcommand};

use crate::config::{Args, RunConfig};

/// `totflow [run] [OPTIONS]`: `run` is the default command.
#[derive(Parser, Debug)]
#[command(
    name = "totflow",
    version,
    about = "M²APix time-of-travel optical flow → MAVLink OPTICAL_FLOW (ArduPilot) and OPTICAL_FLOW_RAD (PX4)",
    long_about = "Reads retina samples from SRC, estimates optical flow with the time-of-travel methods of \
Vanhoutte et al. 2017, fuses the 10 local motion sensors and streams MAVLink 2 flow messages at a fixed rate to \
every --out. With no options it runs the built-in simulated retina (paper-flight) in real time and sends to \
udpout:127.0.0.1:14550. `totflow run [OPTIONS]` is the same command. RUST_LOG=debug for more logging.",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    args: Args,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the bridge (the same as `totflow [OPTIONS]`).
    Run(Args),
}

/// Runs the `totflow` command line; the process exit code.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let args = match cli.command {
        Some(Command::Run(a)) => a,
        None => cli.args,
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("totflow: error: {}", chain(&e));
            ExitCode::FAILURE
        }
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    let cfg = RunConfig::from_args(args)?;
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed))?;
    let summary = crate::run::run(&cfg, stop)?;
    print!("{summary}");
    Ok(())
}

/// The error and its causes, leaving out a cause whose text the message
/// before it already contains (many errors embed their source).
fn chain(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str(": ");
            out.push_str(&c);
        }
    }
    out
}
