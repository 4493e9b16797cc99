//! The `totflow` command line: `main → run → Result`, anyhow only here. The binary is a thin
//! `main` in the root package that calls [`main`].
use std::io::IsTerminal;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::config::{Args, RunConfig};
use clap::Parser;

/// Runs the `totflow` command line and exits.
pub fn main() {
    // `totflow run [OPTIONS]` and `totflow [OPTIONS]` are the same command.
    let mut argv: Vec<String> = std::env::args().collect();
    if argv.get(1).map(String::as_str) == Some("run") {
        argv.remove(1);
    }
    let args = Args::parse_from(argv);
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    if let Err(e) = run(&args) {
        eprintln!("totflow: error: {}", chain(&e));
        std::process::exit(1);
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
