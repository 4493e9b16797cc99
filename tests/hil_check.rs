//! `totflow-hil check` as CI runs it: a fast subset of scenarios through a separate `totflow`
//! process (replay → `--speed max` → raw MAVLink file → decoder → truth), and one short real-time
//! run through the whole board → pty → `totflow` → pty (and UDP) chain. A broken tolerance fails
//! the build here.

use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn check(args: &[&str]) -> (Output, String, Duration) {
    let t0 = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
        .arg("check")
        .args(args)
        .env("TOTFLOW_BIN", env!("CARGO_BIN_EXE_totflow"))
        .output()
        .expect("spawn totflow-hil");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    (out, stdout, t0.elapsed())
}

/// The row of `name`, split into its columns (see `check::header`).
fn row<'a>(stdout: &'a str, name: &str) -> Vec<&'a str> {
    let line = stdout
        .lines()
        .find(|l| l.split_whitespace().next() == Some(name))
        .unwrap_or_else(|| panic!("no row for {name} in\n{stdout}"));
    let cols: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(cols.len(), 16, "{line}");
    cols
}

fn num(s: &str) -> f64 {
    s.parse().unwrap_or_else(|_| panic!("not a number: {s:?}"))
}

#[test]
fn fast_subset_holds_its_tolerances() {
    let (out, stdout, took) = check(&[
        "--scenario",
        "reverse,paper-steps,accel,still",
        "--speed",
        "max",
    ]);
    assert!(
        out.status.success(),
        "check failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("check: all tolerances held"), "{stdout}");
    for name in ["reverse", "paper-steps", "accel", "still"] {
        let c = row(&stdout, name);
        assert_eq!(c[1], "xcorr");
        assert_eq!(c[15], "PASS", "{stdout}");
        // In max mode the schedule follows sample time: exactly 100 Hz, 10 ms apart.
        assert!((num(c[11]) - 100.0).abs() < 0.5, "{stdout}");
        assert!(num(c[12]) <= 10.5, "{stdout}");
        if name != "still" {
            assert!(num(c[10]) >= 95.0, "sign agreement: {stdout}");
        }
    }
    // No motion: the slow method reads ≈ 0 with a quality > 0 (hover), and no motion at all is
    // invented (the PASS above: ≤ 2.5 % valid messages reading more than 2 °/s).
    assert!(num(row(&stdout, "still")[4]) >= 90.0, "{stdout}");
    // reverse goes through zero and flips: a latency must have been measured.
    assert_ne!(row(&stdout, "reverse")[14], "-", "{stdout}");
    assert!(took < Duration::from_secs(40), "took {took:?}");
}

#[test]
fn a_bad_option_is_an_error_not_a_pass() {
    let (out, _, _) = check(&["--scenario", "no-such-scenario"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no-such-scenario"));
    let (out, _, _) = check(&["--scenario", "reverse", "--method", "magic"]);
    assert_eq!(out.status.code(), Some(1));
}

#[test]
fn realtime_board_to_pty_and_udp_keeps_rate_and_sign() {
    // 6 s of `reverse`: +150 °/s, then the ramp through zero towards −150 °/s.
    let (out, stdout, took) = check(&[
        "--scenario",
        "reverse",
        "--speed",
        "realtime",
        "--duration",
        "6",
    ]);
    assert!(
        out.status.success(),
        "check failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let c = row(&stdout, "reverse");
    assert_eq!(c[15], "PASS", "{stdout}");
    // Rate from the messages' own time_usec on the output pty (not from when a descheduled
    // reader saw them).
    assert!((num(c[11]) / 100.0 - 1.0).abs() < 0.01, "{stdout}");
    assert!(num(c[10]) >= 95.0, "sign agreement: {stdout}");
    // The same stream also came over UDP.
    let udp = stdout
        .lines()
        .find(|l| l.trim_start().starts_with("udp:"))
        .unwrap_or_else(|| panic!("no UDP line in\n{stdout}"));
    assert!(udp.contains("identical"), "{udp}");
    assert!(took < Duration::from_secs(20), "took {took:?}");
}
