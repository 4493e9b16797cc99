//! The firmware built for Cortex-M4F and Cortex-M7, run under QEMU on simulated sensor-board
//! streams, prints exactly what the host's run of the same job prints, bit for bit; its costs
//! are counted, its heap does not grow while it runs, and bad bytes in the stream are counted
//! and skipped on the microcontroller too.
//!
//! Needs `qemu-system-arm` and the `thumbv7em-none-eabihf` target (`.ci/run` installs both); the
//! test fails, naming the command to run, when they are missing.
use std::time::{Duration, Instant};

use totflow_core::Method;
use totflow_firmware::host::{self, Cpu, GenSpec};

const QEMU_TIMEOUT: Duration = Duration::from_secs(900);

fn count(text: &str, prefix: &str) -> usize {
    text.lines().filter(|l| l.starts_with(prefix)).count()
}

/// Runs `input` on `cpu` and on the host; asserts identical output; returns the firmware's text.
fn same_on_both(cpu: Cpu, elf: &std::path::Path, input: &[u8], what: &str) -> String {
    let (host_text, _) = host::run_host(input).expect("the host runs the input");
    let t = Instant::now();
    let mcu = host::run_qemu(cpu, elf, input, QEMU_TIMEOUT)
        .unwrap_or_else(|e| panic!("{what} on {}: {e}", cpu.name()));
    if let Some(d) = host::first_difference(&host_text, &mcu) {
        panic!(
            "{what} on {}: the firmware's output differs from the host's: {d}",
            cpu.name()
        );
    }
    let c = host::costs(&mcu).unwrap_or_else(|e| panic!("{what} on {}: {e}\n{mcu}", cpu.name()));
    eprintln!(
        "{what} on {}: identical ({} lines), {:.0} estimator insns/LMS-sample, {:.0} fusion insns/sample, heap {} B, stack {} B, QEMU {:.1} s",
        cpu.name(),
        host_text.lines().count(),
        c.estimator_per_lms_sample,
        c.fusion_per_sample,
        c.heap_peak,
        c.stack_peak,
        t.elapsed().as_secs_f64()
    );
    // The calibration: two loops of 2 M and 4 M instructions take exactly 1 : 2 ticks, so a tick
    // is a fixed number of instructions (1 ns per instruction, SysTick at 25 MHz: 40).
    let ticks = host::field(&mcu, "cal ", "ticks").expect("a cal line");
    let (a, b) = ticks.split_once(',').expect("two calibration counts");
    let (a, b): (u64, u64) = (a.parse().unwrap(), b.parse().unwrap());
    assert_eq!(
        b,
        2 * a,
        "calibration loops not proportional: {a}, {b} ticks"
    );
    assert!(
        (c.insns_per_tick - 40.0).abs() < 1e-9,
        "{} instructions per tick",
        c.insns_per_tick
    );
    assert_eq!(
        c.allocations_counted, 0,
        "the estimator allocated while running:\n{mcu}"
    );
    assert!(
        c.estimator_per_lms_sample > 50.0,
        "implausibly cheap: {c:?}"
    );
    mcu
}

#[test]
fn firmware_on_cortex_m_prints_what_the_host_prints() {
    let m7 = host::build(Cpu::M7).unwrap_or_else(|e| panic!("{e}"));
    let m4 = host::build(Cpu::M4).unwrap_or_else(|e| panic!("{e}"));

    // The default configuration (hybrid: both methods; slow method on; f64) at 1 kHz, on the
    // paper's flight, on both CPUs: every measurement of both methods, the slow method's and the
    // fusion's outputs.
    let spec = GenSpec::new(Method::Hybrid, true, false, 1000, 2.5);
    let input = host::generate(&spec).expect("input");
    let mut xcorr_cost = Vec::new();
    for (cpu, elf) in [(Cpu::M7, &m7), (Cpu::M4, &m4)] {
        let out = same_on_both(cpu, elf, &input, "hybrid f64 1 kHz");
        let xc = out
            .lines()
            .filter(|l| l.starts_with("m ") && l.contains(" x "))
            .count();
        assert!(xc > 1000, "only {xc} cross-correlation measurements");
        assert!(count(&out, "s ") > 100, "slow-method estimates missing");
        assert!(
            out.lines()
                .any(|l| l.starts_with("e ") && l.ends_with(" 1")),
            "no valid fused estimate"
        );
        assert_eq!(
            host::field(&out, "done ", "fusion_dropped").as_deref(),
            Some("0")
        );
        xcorr_cost.push(host::costs(&out).unwrap().estimator_per_lms_sample);
    }
    // f64 is hardware on the M7 and software on the M4F.
    assert!(xcorr_cost[1] > 5.0 * xcorr_cost[0], "{xcorr_cost:?}");

    // Thresholding with the f32 front end at 500 Hz on the M4F, on a stream with garbage, a
    // corrupt frame and a lost frame in it: counted and skipped on the microcontroller as on the
    // host.
    let mut spec = GenSpec::new(Method::Threshold, false, true, 500, 6.0);
    spec.scenario = "accel".to_string();
    let clean = host::generate(&spec).expect("input");
    let frame = 42;
    let at = 16 + 1500 * frame;
    let mut input = clean[..at].to_vec();
    input.extend_from_slice(&[0x13, 0xA5, 0x00, 0x77, 0xA5, 0x5A, 0x09]); // garbage, false syncs
    let mut bad = clean[at..at + frame].to_vec();
    bad[20] ^= 0x40; // CRC no longer matches
    input.extend_from_slice(&bad);
    input.extend_from_slice(&clean[at + 2 * frame..]); // the next frame is lost
    let out = same_on_both(Cpu::M4, &m4, &input, "threshold f32 500 Hz, damaged stream");
    // Two corrupt candidates: the false sync `A5 5A` with version 9, and the frame whose CRC fails.
    assert_eq!(
        host::field(&out, "done ", "corrupt").as_deref(),
        Some("2"),
        "{out}"
    );
    assert_eq!(
        host::field(&out, "done ", "missing_frames").as_deref(),
        Some("2"),
        "{out}"
    );
    let thr = out
        .lines()
        .filter(|l| l.starts_with("m ") && l.contains(" t "))
        .count();
    assert!(thr > 100, "only {thr} thresholding measurements:\n{out}");

    // The microcontroller configuration of cross-correlation: f32 front end, i64 sums.
    let mut spec = GenSpec::new(Method::Xcorr, false, true, 500, 2.5);
    spec.header.integer_sums = true;
    let input = host::generate(&spec).expect("input");
    let out = same_on_both(Cpu::M4, &m4, &input, "xcorr f32 + i64 sums 500 Hz");
    let xc = out
        .lines()
        .filter(|l| l.starts_with("m ") && l.contains(" x "))
        .count();
    assert!(xc > 1000, "only {xc} cross-correlation measurements");
}

#[test]
fn a_bad_input_file_is_an_error_naming_what_is_wrong() {
    let m7 = host::build(Cpu::M7).unwrap_or_else(|e| panic!("{e}"));
    let mut input = GenSpec::new(Method::Xcorr, false, false, 1000, 0.1)
        .header
        .encode()
        .to_vec();
    input[4] = 9;
    let err = host::run_qemu(Cpu::M7, &m7, &input, QEMU_TIMEOUT).expect_err("must fail");
    assert!(err.contains("method byte 9"), "{err}");
}
