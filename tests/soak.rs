//! The soak (`totflow-hil soak --replug`, issue 12) in 60 s: the virtual board at 1 kHz → a pty
//! behind a symlink → `totflow` → pty, unplugged for 2 s every 20 s (3 absences: the name goes
//! away with a hang-up and comes back as a new pty), 0.1 % of its bytes corrupted, judged on the wire
//! (the messages' own `time_usec`), on the bridge's memory and on its summary. The 30-minute run
//! is `cargo run --release --bin totflow-hil -- soak`.
//!
//! A busy 2-core machine deschedules the bridge now and then: its schedule then skips the slots
//! it missed, and its estimate ages while it is not running. As in `bridge_e2e.rs`, the bridge's
//! own account of its stalls (`timing: stalls`, with how much of them it was waiting for a CPU
//! or woke late from a timed wait — a virtual CPU the hypervisor stopped for 100 ms, measured on
//! this VM: `BridgeStalls`) widens the budgets by exactly what it says the machine took, and only
//! then.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use totflow_hil::soak::{self, SoakOptions, SoakTargets};

fn hil() -> Command {
    Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
}

#[test]
fn sixty_seconds_of_soak_meet_the_targets() {
    let rate = 100.0;
    let opts = SoakOptions {
        duration_s: 60.0,
        disconnect_every_s: 20.0,
        away_s: 2.0,
        corrupt_bytes: 0.001,
        rate_hz: rate,
        rss_warmup_s: 20.0,
        // Unplugged for real: the device's name goes away with a hang-up and comes back as a new
        // pty the bridge must reopen (the pty-silence absence is `bridge_e2e`'s board test).
        replug: true,
        targets: SoakTargets {
            rss_growth_kib: 2048,
            rate_error: 0.002,
            reconnect_s: 1.0,
        },
        ..SoakOptions::new(PathBuf::from(env!("CARGO_BIN_EXE_totflow")))
    };
    let t0 = Instant::now();
    let mut table = Vec::new();
    let r = soak::run(&opts, &mut table).expect("the soak ran and totflow stopped cleanly");
    let table = String::from_utf8_lossy(&table).to_string();
    println!("{table}\nwall time {:.1} s", t0.elapsed().as_secs_f64());
    let stalls = r.bridge.stalls;
    let (stall_ms, stall_slots) = stalls.budget(rate);
    let ctx = format!("{table}\n{}", r.bridge.text);

    // The bridge ran to the end and said so.
    assert!(r.exit_ok, "{ctx}");
    assert!(!r.interrupted);
    assert!(r.duration_s >= 63.0, "{ctx}");
    assert!(r.bridge.duration_s > 60.0, "{ctx}");

    // Memory: ≤ 2 MiB between 20 s and the end (≈ 63.5 s), sampled every 2 s.
    let g = r.rss_growth_kib().expect("RSS samples");
    assert!(r.rss.len() >= 25, "{ctx}");
    assert!(g <= 2048, "RSS grew {g} KiB\n{ctx}");

    // Rate over the whole span: 0.2 %, plus the slots the bridge's stalls skipped when it reports
    // having been descheduled for them (`BridgeStalls::budget`).
    let slots = r.flow_span_s * rate;
    assert!(r.flow_span_s >= 62.0, "{ctx}");
    assert!(
        r.rate_error().abs() <= 0.002 + stall_slots / slots,
        "rate error {:+.4} % ({stall_slots} stall slots)\n{ctx}",
        r.rate_error() * 100.0
    );
    assert_eq!(r.flow_backwards, 0, "{ctx}");
    assert!(r.flow_longest_step_ms <= stall_ms + 1.0, "{ctx}");

    // OPTICAL_FLOW_RAD intervals tile time, across the board's absences too (frames lost on the
    // pty, which the sequence numbers show, are lost, not gaps).
    assert!(r.rad_overlaps.is_empty(), "{ctx}");
    assert_eq!(r.rad_gaps_outside(), 0, "{ctx}");
    assert!(r.rad_contiguous as f64 >= 0.95 * slots, "{ctx}");
    // What a rare stall of our reader may cost on the pty: a few stretches.
    assert!(r.rad_lost.len() <= 3, "{ctx}");

    // Three absences, each returned; the estimate aged out within 0.25 s + one period after the
    // board left (and the mapping's sub-ms slack) — a bridge descheduled then ages it early,
    // never late, except by the stall it reports.
    assert_eq!(r.absences.len(), 3, "{ctx}");
    let cold = r.cold_start_s.expect("the flow became valid");
    // The refill measured at the start is the estimator's, ≈ 0.6 s at 100 °/s: a second at most
    // even on a loaded machine.
    assert!((0.3..1.0 + stall_ms * 1e-3).contains(&cold), "{ctx}");
    for a in &r.absences {
        assert!(a.up_s.is_some(), "{a:?}\n{ctx}");
        let aged = a.aged_out_s.expect("aged out");
        assert!(aged <= 0.25 + 0.011 + stall_ms * 1e-3, "{a:?}\n{ctx}");
        // Back valid within 1 s plus the refill (the cold start) of the device's return, plus
        // one stall when the bridge reports it was descheduled.
        let back = a.return_to_valid_s.expect("valid again");
        assert!(
            back <= 1.0 + cold + stall_ms * 1e-3,
            "return → valid {back:.3} s, cold start {cold:.3} s\n{ctx}"
        );
    }

    // Every sample accounted for: the intact frames the board sent are what the bridge took in
    // (less what an unplug threw away unread, when the bridge was descheduled for more than the
    // board's 150 ms wait right then; the table shows it); the byte corruption took
    // ≈ 1 − 0.999⁴² ≈ 4.1 % of the frames.
    assert!(r.samples_accounted(), "{ctx}");
    let b = r.board.board;
    assert_eq!(b.frames_while_disconnected, 6000, "{ctx}");
    assert_eq!(b.frames_sent + b.frames_while_disconnected, 63_000, "{ctx}");
    let share = b.frames_byte_corrupted as f64 / b.frames_sent as f64;
    assert!((0.03..0.055).contains(&share), "{share}\n{ctx}");
    assert!(r.bridge.bad_input > 0, "{ctx}");

    // While connected the flow is valid, but where a stall let it age.
    assert!(r.valid_share() >= 0.9, "{ctx}");
    assert!(
        r.failures(&opts.targets).is_empty() || stalls.descheduled(),
        "{:?}\n{ctx}",
        r.failures(&opts.targets)
    );
}

#[test]
fn the_soak_command_documents_its_options_and_refuses_bad_ones() {
    let out = hil().args(["soak", "--help"]).output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for opt in [
        "--minutes",
        "--seconds",
        "--disconnect-every",
        "--away",
        "--corrupt-bytes",
        "--rate",
        "--scenario",
        "[default: 30]",
        "[default: 60]",
        "[default: 2]",
        "[default: 0.001]",
        "[default: 100]",
        "[default: constant]",
    ] {
        assert!(help.contains(opt), "{opt} not in\n{help}");
    }
    for (args, why) in [
        (vec!["--seconds", "10", "--away", "0"], "--away"),
        (
            vec!["--seconds", "10", "--disconnect-every", "1"],
            "--disconnect-every",
        ),
        (
            vec!["--seconds", "10", "--corrupt-bytes", "1.5"],
            "--corrupt-bytes",
        ),
        (
            vec!["--seconds", "10", "--scenario", "hover"],
            "rig scenario",
        ),
        (vec!["--seconds", "0"], "duration"),
    ] {
        let out = hil().arg("soak").args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?}");
        assert!(err.contains(why), "{args:?}: {err}");
    }
}
