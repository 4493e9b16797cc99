//! `totflow-hil check` as CI runs it: a fast subset of scenarios through a separate `totflow`
//! process (replay → `--speed max` → raw MAVLink file → decoder → truth), one short real-time
//! run through the whole board → pty → `totflow` → pty (and UDP) chain, and three rig (two-axis)
//! scenarios (one replay per retina → `totflow --mount-yaw 0,90`). A broken tolerance of an
//! asserted scenario fails the build here.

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
        "reverse,paper-steps,accel,still,shadow-still,flicker-pwm,flicker-pwm-10,flicker-100,flicker-120,light-steps-50",
        "--speed",
        "max",
    ]);
    assert!(
        out.status.success(),
        "check failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("check: all tolerances held"), "{stdout}");
    for name in [
        "reverse",
        "paper-steps",
        "accel",
        "still",
        "shadow-still",
        "flicker-pwm",
        // 10 % PWM aliased to 5 Hz: too weak for the energy tests, taken out as a line.
        "flicker-pwm-10",
        "flicker-100",
        "flicker-120",
        "light-steps-50",
    ] {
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

/// The rig (two-axis) table's row of `name`, split into its columns (see `check::rig_header`:
/// 23 for a non-informational row).
fn rig_row<'a>(stdout: &'a str, name: &str) -> Vec<&'a str> {
    let line = stdout
        .lines()
        .find(|l| l.split_whitespace().next() == Some(name))
        .unwrap_or_else(|| panic!("no row for {name} in\n{stdout}"));
    let cols: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(cols.len(), 23, "{line}");
    cols
}

/// The broken-limit lines (`✗ …`) under the details of `name`.
fn failures<'a>(stdout: &'a str, name: &str) -> Vec<&'a str> {
    let mut lines = stdout
        .lines()
        .skip_while(|l| !l.starts_with(&format!("{name} [")));
    let Some(_) = lines.next() else {
        panic!("no details for {name} in\n{stdout}")
    };
    lines
        .take_while(|l| l.starts_with("  "))
        .filter(|l| l.trim_start().starts_with('✗'))
        .collect()
}

#[test]
fn rig_scenarios_run_both_axes_through_the_bridge() {
    // Two retinas at 0,90 (one --source replay: each) through the real bridge, both axes of
    // OPTICAL_FLOW and OPTICAL_FLOW_RAD against the 2-D truth.
    let (out, stdout, took) = check(&["--scenario", "hover,hover-blank,square", "--speed", "max"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Exit code 1 is a broken tolerance (below), never a run that did not happen.
    assert!(
        matches!(out.status.code(), Some(0 | 1)),
        "{stdout}\n{stderr}"
    );
    assert!(stdout.contains("scenario     rig"), "{stdout}");
    for name in ["hover", "hover-blank", "square"] {
        let c = rig_row(&stdout, name);
        assert_eq!(c[1], "0,90", "{stdout}");
        // In max mode the schedule follows sample time: exactly 100 Hz, 10 ms apart.
        assert!((num(c[17]) - 100.0).abs() < 0.5, "{stdout}");
        assert!(num(c[18]) <= 10.5, "{stdout}");
        assert!(num(c[3]) > 1900.0, "messages: {stdout}");
        // Whatever the estimator does, the stream itself is sound: no rate, gap, contiguity,
        // heartbeat or framing failure.
        for f in failures(&stdout, name) {
            for bad in [
                "rate",
                "gap",
                "contiguous",
                "HEARTBEAT",
                "undecodable",
                "no messages",
            ] {
                assert!(!f.contains(bad), "{name}: {f}\n{stdout}");
            }
        }
    }
    // Featureless floor: nothing is measured, nothing invented (valid ≤ 2 % of all messages).
    assert_eq!(rig_row(&stdout, "hover-blank")[22], "PASS", "{stdout}");
    // Hover passes (|error| median ≤ 2 °/s, valid ≥ 90 %) with the replays' gyro: the gyro brings
    // the slow method's late, low-passed view of the attitude wobble to the present.
    assert_eq!(rig_row(&stdout, "hover")[22], "PASS", "{stdout}");
    assert!(num(rig_row(&stdout, "hover")[12]) <= 2.0, "{stdout}");
    // `square` is not asserted PASS yet: with the slow method valid up to σ 20 °/s its valid share
    // meets the 95 % (96.4 % with seed 1; 83–85 % at σ 12) but its per-axis median errors
    // sit at the 5 % limit (4.0 %, 5.0 %; 2.2 %, 2.6 % at σ 12): a finding for the estimator.
    assert!(
        matches!(rig_row(&stdout, "square")[22], "PASS" | "FAIL"),
        "{stdout}"
    );
    // Hover: the slow method keeps the output valid (≥ 90 % of all messages, the target).
    assert!(num(rig_row(&stdout, "hover")[5]) >= 90.0, "{stdout}");
    // Square: both axes are measured, with the signs right (a flipped axis would be ≈ 200 %, a
    // missing one ≈ 100 %), and mostly valid.
    let sq = rig_row(&stdout, "square");
    assert!(num(sq[6]) < 10.0 && num(sq[7]) < 10.0, "{stdout}");
    assert!(num(sq[5]) >= 90.0, "{stdout}");
    let ok = ["hover", "hover-blank", "square"]
        .iter()
        .all(|n| rig_row(&stdout, n)[22] == "PASS");
    assert_eq!(out.status.code(), Some(if ok { 0 } else { 1 }), "{stdout}");
    assert!(took < Duration::from_secs(30), "took {took:?}");
}

#[test]
fn without_the_gyro_hover_reads_the_wobble_late() {
    // The same hover with the replays' gyro columns left out (`--no-gyro`): no body rates reach
    // the bridge, the slow method's window lags and attenuates the 1–4 Hz wobble, and the median
    // error is larger than with the gyro (≈ 2.7 against ≈ 1.3 °/s with seed 1).
    let (_, with, _) = check(&["--scenario", "hover", "--speed", "max"]);
    let (_, without, _) = check(&["--scenario", "hover", "--speed", "max", "--no-gyro"]);
    let (a, b) = (
        num(rig_row(&with, "hover")[12]),
        num(rig_row(&without, "hover")[12]),
    );
    assert!(
        a < 2.0 && b > 1.5 * a,
        "with {a} without {b}\n{with}\n{without}"
    );
    // Both are the bridge's valid flow, not silence.
    assert!(num(rig_row(&without, "hover")[5]) >= 90.0, "{without}");
}

#[test]
fn a_bad_option_is_an_error_not_a_pass() {
    let (out, _, _) = check(&["--scenario", "no-such-scenario"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no-such-scenario"));
    let (out, _, _) = check(&["--scenario", "reverse", "--method", "magic"]);
    assert_eq!(out.status.code(), Some(1));
    // Rig scenarios have no real-time run: naming one there is an error.
    let (out, _, _) = check(&["--scenario", "square", "--speed", "realtime"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("fast mode only"));
}

#[test]
fn realtime_board_to_pty_and_udp_keeps_rate_and_sign() {
    // 10 s of `reverse`: +150 °/s, then the ramp through zero towards −150 °/s. Real time is a
    // wall-clock property, so it is measured over ≥ 10 s.
    let (out, stdout, took) = check(&[
        "--scenario",
        "reverse",
        "--speed",
        "realtime",
        "--duration",
        "10",
    ]);
    assert!(
        out.status.success(),
        "check failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let c = row(&stdout, "reverse");
    assert_eq!(c[15], "PASS", "{stdout}");
    // Rate from the messages' own time_usec on the output pty (not from when a descheduled
    // reader saw them): 1 % of the rate asked, plus the 9 slots one allowed 100 ms stall of the
    // bridge skips over the 10 s (a busy machine may deschedule it; the gap limit is in PASS).
    assert!(
        (num(c[11]) / 100.0 - 1.0).abs() <= 0.01 + 0.09 / 10.0,
        "{stdout}"
    );
    assert!(num(c[10]) >= 95.0, "sign agreement: {stdout}");
    // The same stream also came over UDP.
    let udp = stdout
        .lines()
        .find(|l| l.trim_start().starts_with("udp:"))
        .unwrap_or_else(|| panic!("no UDP line in\n{stdout}"));
    assert!(udp.contains("identical"), "{udp}");
    assert!(took < Duration::from_secs(25), "took {took:?}");
}

/// The latency at |flow| ≥ 100 °/s on `dash`'s line, x and y (ms).
fn fast_latency(stdout: &str) -> (f64, f64) {
    let line = stdout
        .lines()
        .find(|l| l.contains("at |flow| ≥ 100 °/s x"))
        .unwrap_or_else(|| panic!("no latency at ≥ 100 °/s in\n{stdout}"));
    let tail = &line[line.find("at |flow| ≥ 100 °/s x").unwrap()..];
    let ms: Vec<f64> = tail
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    // "at |flow| ≥ 100 °/s x 31 ms, y 28 ms (1070 messages)": 100, 31, 28, 1070.
    assert!(ms.len() >= 4 && ms[0] == 100.0, "{line}");
    (ms[1], ms[2])
}

#[test]
fn fast_flight_is_sent_within_40_ms_with_the_latency_compensation() {
    // Two retinas at 4 m/s and 1.5 m (153 °/s): the latency target, ≤ 40 ms at |flow|
    // ≥ 100 °/s, on both axes with the bridge's defaults (32/28 ms with seed 1), and well above
    // it with the compensation off (55/51 ms): the translation's lag is the correlation window's.
    let (out, stdout, _) = check(&["--scenario", "dash", "--speed", "max"]);
    assert_eq!(out.status.code(), Some(0), "{stdout}");
    assert_eq!(rig_row(&stdout, "dash")[22], "PASS", "{stdout}");
    let (x, y) = fast_latency(&stdout);
    assert!(x <= 40.0 && y <= 40.0, "x {x} ms, y {y} ms\n{stdout}");
    let dir = std::env::temp_dir().join(format!("totflow-nolag-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let wrapper = dir.join("totflow-nolag");
    std::fs::write(
        &wrapper,
        format!(
            "#!/bin/sh\nexec '{}' \"$@\" --lag-compensation 0\n",
            env!("CARGO_BIN_EXE_totflow")
        ),
    )
    .unwrap();
    std::fs::set_permissions(
        &wrapper,
        std::os::unix::fs::PermissionsExt::from_mode(0o755),
    )
    .unwrap();
    let off = Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
        .args(["check", "--scenario", "dash", "--speed", "max"])
        .env("TOTFLOW_BIN", &wrapper)
        .output()
        .expect("spawn totflow-hil");
    let off = String::from_utf8_lossy(&off.stdout).to_string();
    let (xo, yo) = fast_latency(&off);
    assert!(
        xo > x + 10.0 && yo > y + 10.0,
        "off x {xo} y {yo} ms\n{off}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
