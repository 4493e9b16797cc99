//! The host side: inputs from the simulator, the reference run, the Cortex-M builds, QEMU, the
//! comparison and the instruction-count benchmark.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::string::{String, ToString};
use std::time::{Duration, Instant};
use std::vec::Vec;
use std::{eprintln, format, print, println, vec};

use totflow_core::Method;
use totflow_core::retina::N_LMS;
use totflow_core::wire::frame::{FLAG_RESTART, Frame};
use totflow_hil::{Scenario, SimOptions};

use crate::app::{self, Header, MemBoard, Summary, is_platform_line, method_name};

/// The Rust target both builds use.
pub const TARGET: &str = "thumbv7em-none-eabihf";
/// Name of the input file in QEMU's working directory (semihosting opens it).
pub const INPUT_FILE: &str = "totflow-fw-input.bin";

/// A Cortex-M the firmware is built for, and the QEMU machine that emulates it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cpu {
    /// Cortex-M4F (single-precision FPU: `f64` in software), QEMU `mps2-an386`.
    M4,
    /// Cortex-M7 (double-precision FPU), QEMU `mps2-an500`.
    M7,
}

impl Cpu {
    /// Both.
    pub const ALL: [Cpu; 2] = [Cpu::M4, Cpu::M7];
    /// Short name.
    pub fn name(self) -> &'static str {
        match self {
            Cpu::M4 => "cortex-m4f",
            Cpu::M7 => "cortex-m7",
        }
    }
    /// LLVM's CPU name (`-C target-cpu`): for the M7 it enables the FPv5 double-precision FPU.
    pub fn target_cpu(self) -> &'static str {
        match self {
            Cpu::M4 => "cortex-m4",
            Cpu::M7 => "cortex-m7",
        }
    }
    /// QEMU machine.
    pub fn machine(self) -> &'static str {
        match self {
            Cpu::M4 => "mps2-an386",
            Cpu::M7 => "mps2-an500",
        }
    }
    /// QEMU CPU model.
    pub fn qemu_cpu(self) -> &'static str {
        match self {
            Cpu::M4 => "cortex-m4",
            Cpu::M7 => "cortex-m7",
        }
    }
    /// The clock of the part the targets are stated for, Hz (issue 14: a 168 MHz STM32F4 and a
    /// 480 MHz STM32H7).
    pub fn clock_hz(self) -> f64 {
        match self {
            Cpu::M4 => 168e6,
            Cpu::M7 => 480e6,
        }
    }
}

/// Parses a method name.
pub fn parse_method(s: &str) -> Result<Method, String> {
    match s {
        "threshold" => Ok(Method::Threshold),
        "xcorr" => Ok(Method::Xcorr),
        "hybrid" => Ok(Method::Hybrid),
        _ => Err(format!("method '{s}': expected threshold, xcorr or hybrid")),
    }
}

/// What to simulate for an input.
#[derive(Clone, Debug, PartialEq)]
pub struct GenSpec {
    /// Single-retina scenario (`totflow-hil list`).
    pub scenario: String,
    /// Sampling rate, Hz.
    pub fe_hz: u32,
    /// Duration, s.
    pub secs: f64,
    /// Simulator seed.
    pub seed: u64,
    /// What the firmware runs.
    pub header: Header,
}

impl GenSpec {
    /// `paper-flight`, seed 1, a fused estimate every 10 ms, the rate also given to the estimator.
    pub fn new(
        method: Method,
        slow: bool,
        single_precision: bool,
        fe_hz: u32,
        secs: f64,
    ) -> GenSpec {
        GenSpec {
            scenario: "paper-flight".to_string(),
            fe_hz,
            secs,
            seed: 1,
            header: Header {
                method,
                slow,
                single_precision,
                integer_sums: false,
                fe_hz,
                estimate_period_us: 10_000,
            },
        }
    }
}

/// An input: the header, then the simulated board's frames (seq from 0, `RESTART` on the first).
pub fn generate(spec: &GenSpec) -> Result<Vec<u8>, String> {
    if !(100..=2000).contains(&spec.fe_hz) {
        return Err(format!("rate {} Hz: expected 100..=2000", spec.fe_hz));
    }
    if !(spec.secs > 0.0 && spec.secs <= 600.0) {
        return Err(format!("duration {} s: expected (0, 600]", spec.secs));
    }
    let sc = Scenario::by_name(&spec.scenario).map_err(|e| e.to_string())?;
    let sim = sc
        .simulator(&SimOptions {
            fe_hz: Some(f64::from(spec.fe_hz)),
            seed: spec.seed,
            duration_s: Some(spec.secs),
            ..Default::default()
        })
        .map_err(|e| e.to_string())?;
    let mut out = spec.header.encode().to_vec();
    for (i, s) in sim.enumerate() {
        let f = Frame {
            flags: if i == 0 { FLAG_RESTART } else { 0 },
            seq: i as u32,
            t_us: u64::try_from(s.sample.t.0).unwrap_or(0),
            codes: s.codes,
        };
        out.extend_from_slice(&f.encode());
    }
    Ok(out)
}

/// The host's run of the same [`app`] on `input`: its output text.
pub fn run_host(input: &[u8]) -> Result<(String, Summary), String> {
    let mut b = MemBoard::new(input, 1024);
    let s = app::run(&mut b).map_err(|e| e.to_string())?;
    Ok((b.out, s))
}

/// The workspace's root (this crate is `hil/firmware`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap_or_else(|_| Path::new(env!("CARGO_MANIFEST_DIR")).join("../.."))
}

/// Builds the firmware for `cpu` (release) into `target/firmware-<cpu>` and returns the ELF.
/// A target directory of its own per CPU: the two differ in `-C target-cpu`, and the host's
/// build (perhaps the `cargo test` that calls this) keeps its own lock.
pub fn build(cpu: Cpu) -> Result<PathBuf, String> {
    let root = workspace_root();
    let target_dir = root.join("target").join(format!("firmware-{}", cpu.name()));
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
    let out = Command::new(&cargo)
        .current_dir(&root)
        .args([
            "build",
            "--release",
            "--locked",
            "-p",
            "totflow-firmware",
            "--bin",
            "totflow-firmware",
        ])
        .args(["--target", TARGET])
        .arg("--target-dir")
        .arg(&target_dir)
        .env(
            "CARGO_ENCODED_RUSTFLAGS",
            format!("-Ctarget-cpu={}", cpu.target_cpu()),
        )
        .env_remove("RUSTFLAGS")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .map_err(|e| format!("cannot run {cargo}: {e}"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let hint = if err.contains("may not be installed")
            || err.contains("can't find crate for `core`")
        {
            format!("\n(the target is missing: `rustup target add {TARGET}`)")
        } else {
            String::new()
        };
        return Err(format!(
            "building the firmware for {} failed:\n{err}{hint}",
            cpu.name()
        ));
    }
    Ok(target_dir
        .join(TARGET)
        .join("release")
        .join("totflow-firmware"))
}

/// Runs `elf` under QEMU with `input` as its input file; its output text. `-icount shift=0`:
/// one guest instruction = 1 ns of virtual time, which SysTick counts (see the `cal` line).
pub fn run_qemu(cpu: Cpu, elf: &Path, input: &[u8], timeout: Duration) -> Result<String, String> {
    static RUNS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let dir = std::env::temp_dir().join(format!(
        "totflow-fw-{}-{}-{}",
        std::process::id(),
        cpu.name(),
        RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    std::fs::write(dir.join(INPUT_FILE), input).map_err(|e| format!("{}: {e}", dir.display()))?;
    let out_path = dir.join("out.txt");
    let out_file =
        std::fs::File::create(&out_path).map_err(|e| format!("{}: {e}", out_path.display()))?;
    let mut child = Command::new("qemu-system-arm")
        .current_dir(&dir)
        .args(["-M", cpu.machine(), "-cpu", cpu.qemu_cpu()])
        .args(["-display", "none", "-monitor", "none", "-serial", "none", "-nodefaults"])
        .args(["-semihosting-config", "enable=on,target=native"])
        .args(["-icount", "shift=0,align=off,sleep=off"])
        .arg("-kernel")
        .arg(elf)
        .stdin(Stdio::null())
        .stdout(out_file)
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            format!("cannot run qemu-system-arm ({e}): install it (Debian: `apt-get install qemu-system-arm`)")
        })?;
    let start = Instant::now();
    let status = loop {
        match child.try_wait() {
            Ok(Some(s)) => break s,
            Ok(None) if start.elapsed() > timeout => {
                let _ = child.kill();
                let _ = child.wait();
                let _ = std::fs::remove_dir_all(&dir);
                return Err(format!(
                    "QEMU ({}) did not finish within {timeout:?}",
                    cpu.machine()
                ));
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => return Err(format!("waiting for QEMU: {e}")),
        }
    };
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut err);
    }
    let text = std::fs::read_to_string(&out_path).unwrap_or_default();
    let _ = std::fs::remove_dir_all(&dir);
    if !status.success() {
        let tail: Vec<&str> = text.lines().rev().take(5).collect();
        return Err(format!(
            "QEMU ({}) exited with {status}; stderr: {err}; last output lines: {:?}",
            cpu.machine(),
            tail
        ));
    }
    Ok(text)
}

/// The first difference between two outputs, ignoring the platform's own lines; `None` when
/// every other line is identical.
pub fn first_difference(host: &str, mcu: &str) -> Option<String> {
    let a: Vec<&str> = host.lines().filter(|l| !is_platform_line(l)).collect();
    let b: Vec<&str> = mcu.lines().filter(|l| !is_platform_line(l)).collect();
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        if x != y {
            return Some(format!("line {}: host {x:?}, firmware {y:?}", i + 1));
        }
    }
    if a.len() != b.len() {
        return Some(format!(
            "host printed {} lines, firmware {}",
            a.len(),
            b.len()
        ));
    }
    None
}

/// `key=value` of a line starting with `prefix`.
pub fn field(text: &str, prefix: &str, key: &str) -> Option<String> {
    let line = text.lines().find(|l| l.starts_with(prefix))?;
    line.split_whitespace()
        .find_map(|kv| kv.strip_prefix(key)?.strip_prefix('=').map(str::to_string))
}

fn field_u64(text: &str, prefix: &str, key: &str) -> Result<u64, String> {
    let v = field(text, prefix, key).ok_or_else(|| format!("no {key}= on a '{prefix}' line"))?;
    v.parse().map_err(|_| format!("{key}={v} is not a number"))
}

/// The costs the firmware measured, in instructions.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Costs {
    /// Instructions per SysTick tick, from the calibration loops.
    pub insns_per_tick: f64,
    /// Samples counted.
    pub samples: u64,
    /// Estimator instructions per LMS-sample (per sample ÷ 10).
    pub estimator_per_lms_sample: f64,
    /// Fusion instructions per sample.
    pub fusion_per_sample: f64,
    /// Instructions to build the estimator and the fusion (start-up).
    pub construction: f64,
    /// Heap peak, bytes.
    pub heap_peak: u64,
    /// Allocations while counted (must be 0).
    pub allocations_counted: u64,
    /// Stack peak, bytes.
    pub stack_peak: u64,
}

/// Reads the `cal`, `cost`, `heap` and `stack` lines.
pub fn costs(text: &str) -> Result<Costs, String> {
    let per2m = field_u64(text, "cal ", "ticks_per_2M_insns")?;
    if per2m == 0 {
        return Err("calibration: the timer did not advance".to_string());
    }
    let ipt = 2e6 / per2m as f64;
    let samples = field_u64(text, "cost ", "counted_samples")?;
    if samples == 0 {
        return Err("no sample was counted (input shorter than the 1 s warm-up?)".to_string());
    }
    let est = field_u64(text, "cost ", "estimator_ticks")? as f64 * ipt;
    let fus = field_u64(text, "cost ", "fusion_ticks")? as f64 * ipt;
    Ok(Costs {
        insns_per_tick: ipt,
        samples,
        estimator_per_lms_sample: est / samples as f64 / N_LMS as f64,
        fusion_per_sample: fus / samples as f64,
        construction: field_u64(text, "cost ", "construction_ticks")? as f64 * ipt,
        heap_peak: field_u64(text, "heap ", "peak_bytes")?,
        allocations_counted: field_u64(text, "heap ", "allocations_counted")?,
        stack_peak: field_u64(text, "stack ", "peak_bytes")?,
    })
}

/// One row of the benchmark.
#[derive(Clone, Debug)]
pub struct BenchRow {
    /// CPU.
    pub cpu: Cpu,
    /// Method.
    pub method: Method,
    /// Slow method on.
    pub slow: bool,
    /// f32 front end.
    pub single_precision: bool,
    /// i64 running sums.
    pub integer_sums: bool,
    /// Rate.
    pub fe_hz: u32,
    /// Measured.
    pub costs: Costs,
    /// Whether the firmware's output was identical to the host's.
    pub identical: bool,
}

impl BenchRow {
    /// Share of the part's clock the estimator takes at this rate, assuming one instruction per
    /// cycle (CPI = 1; QEMU counts instructions, not cycles).
    pub fn load(&self) -> f64 {
        self.costs.estimator_per_lms_sample * N_LMS as f64 * f64::from(self.fe_hz)
            / self.cpu.clock_hz()
    }
    /// The same with the fusion (its estimate every 10 ms included).
    pub fn chain_load(&self) -> f64 {
        self.load() + self.costs.fusion_per_sample * f64::from(self.fe_hz) / self.cpu.clock_hz()
    }
}

/// Runs one configuration on one CPU.
pub fn bench_one(cpu: Cpu, elf: &Path, spec: &GenSpec) -> Result<BenchRow, String> {
    let input = generate(spec)?;
    let (host, _) = run_host(&input)?;
    let text = run_qemu(cpu, elf, &input, Duration::from_secs(1800))?;
    Ok(BenchRow {
        cpu,
        method: spec.header.method,
        slow: spec.header.slow,
        single_precision: spec.header.single_precision,
        integer_sums: spec.header.integer_sums,
        fe_hz: spec.fe_hz,
        costs: costs(&text)?,
        identical: first_difference(&host, &text).is_none(),
    })
}

/// The benchmark's table (Markdown).
pub fn table(rows: &[BenchRow]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "| CPU (QEMU) | method | front end | sums | slow | Fe | estimator insns / LMS-sample | fusion insns / sample | estimator load at CPI 1 | with the fusion | start-up insns | heap | stack | = host |"
    );
    let _ = writeln!(
        s,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for r in rows {
        let _ = writeln!(
            s,
            "| {} @ {:.0} MHz ({}) | {} | {} | {} | {} | {} Hz | {:.0} | {:.0} | {:.2} % | {:.2} % | {:.2e} | {} KiB | {} B | {} |",
            r.cpu.name(),
            r.cpu.clock_hz() / 1e6,
            r.cpu.machine(),
            method_name(r.method),
            if r.single_precision { "f32" } else { "f64" },
            if r.integer_sums { "i64" } else { "f64" },
            if r.slow { "on" } else { "off" },
            r.fe_hz,
            r.costs.estimator_per_lms_sample,
            r.costs.fusion_per_sample,
            100.0 * r.load(),
            100.0 * r.chain_load(),
            r.costs.construction,
            r.costs.heap_peak.div_ceil(1024),
            r.costs.stack_peak,
            if r.identical { "yes" } else { "**no**" }
        );
    }
    s
}

const USAGE: &str = "\
totflow-firmware — the estimator as Cortex-M firmware, and its host tools

USAGE:
  totflow-firmware gen   --method M --fe HZ --secs S [--no-slow] [--f32] [--int] [--scenario NAME] [--seed N] --out FILE
  totflow-firmware run   FILE                      the host's run of the firmware's job (reference output)
  totflow-firmware qemu  --cpu m4|m7 FILE          build the firmware, run it under QEMU on FILE, print its output
  totflow-firmware bench [--secs S]                instruction counts: threshold, xcorr, hybrid at 500 Hz and 1 kHz
                                                   on cortex-m4f and cortex-m7 (QEMU -icount), Markdown table

M = threshold | xcorr | hybrid. Inputs: a 16-byte header and the sensor board's frames
(hil/firmware/README.md). Needs qemu-system-arm and `rustup target add thumbv7em-none-eabihf`.
";

/// The host binary's command line.
pub fn cli(args: Vec<String>) -> ExitCode {
    match cli_inner(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("totflow-firmware: {e}");
            ExitCode::FAILURE
        }
    }
}

fn value<'a>(args: &'a [String], i: &mut usize, name: &str) -> Result<&'a str, String> {
    *i += 1;
    args.get(*i)
        .map(String::as_str)
        .ok_or_else(|| format!("{name} needs a value"))
}

fn cli_inner(args: &[String]) -> Result<(), String> {
    let Some(cmd) = args.first() else {
        print!("{USAGE}");
        return Ok(());
    };
    match cmd.as_str() {
        "-h" | "--help" | "help" => {
            print!("{USAGE}");
            Ok(())
        }
        "gen" => {
            let mut spec = GenSpec::new(Method::Xcorr, true, false, 1000, 3.0);
            let mut out = None;
            let mut i = 1;
            while i < args.len() {
                match args[i].as_str() {
                    "--method" => {
                        spec.header.method = parse_method(value(args, &mut i, "--method")?)?
                    }
                    "--fe" => {
                        let v = value(args, &mut i, "--fe")?;
                        spec.fe_hz = v.parse().map_err(|_| format!("--fe {v}: expected Hz"))?;
                        spec.header.fe_hz = spec.fe_hz;
                    }
                    "--secs" => {
                        let v = value(args, &mut i, "--secs")?;
                        spec.secs = v
                            .parse()
                            .map_err(|_| format!("--secs {v}: expected seconds"))?;
                    }
                    "--seed" => {
                        let v = value(args, &mut i, "--seed")?;
                        spec.seed = v
                            .parse()
                            .map_err(|_| format!("--seed {v}: expected an integer"))?;
                    }
                    "--scenario" => spec.scenario = value(args, &mut i, "--scenario")?.to_string(),
                    "--no-slow" => spec.header.slow = false,
                    "--f32" => spec.header.single_precision = true,
                    "--int" => spec.header.integer_sums = true,
                    "--out" => out = Some(value(args, &mut i, "--out")?.to_string()),
                    o => return Err(format!("gen: unknown option '{o}'\n{USAGE}")),
                }
                i += 1;
            }
            let out = out.ok_or("gen: --out FILE is required")?;
            let bytes = generate(&spec)?;
            std::fs::write(&out, &bytes).map_err(|e| format!("{out}: {e}"))?;
            eprintln!("wrote {out}: {} bytes", bytes.len());
            Ok(())
        }
        "run" => {
            let f = args.get(1).ok_or("run: FILE is required")?;
            let input = std::fs::read(f).map_err(|e| format!("{f}: {e}"))?;
            let (text, _) = run_host(&input)?;
            std::io::stdout()
                .write_all(text.as_bytes())
                .map_err(|e| e.to_string())
        }
        "qemu" => {
            let mut cpu = Cpu::M7;
            let mut file = None;
            let mut i = 1;
            while i < args.len() {
                match args[i].as_str() {
                    "--cpu" => {
                        cpu = match value(args, &mut i, "--cpu")? {
                            "m4" => Cpu::M4,
                            "m7" => Cpu::M7,
                            o => return Err(format!("--cpu {o}: expected m4 or m7")),
                        }
                    }
                    f => file = Some(f.to_string()),
                }
                i += 1;
            }
            let f = file.ok_or("qemu: FILE is required")?;
            let input = std::fs::read(&f).map_err(|e| format!("{f}: {e}"))?;
            let elf = build(cpu)?;
            let text = run_qemu(cpu, &elf, &input, Duration::from_secs(3600))?;
            print!("{text}");
            Ok(())
        }
        "bench" => {
            let mut secs = 3.0;
            let mut i = 1;
            while i < args.len() {
                match args[i].as_str() {
                    "--secs" => {
                        let v = value(args, &mut i, "--secs")?;
                        secs = v
                            .parse()
                            .map_err(|_| format!("--secs {v}: expected seconds"))?;
                        if secs <= 1.5 {
                            return Err(
                                "--secs: more than the 1 s warm-up is needed (≥ 2)".to_string()
                            );
                        }
                    }
                    o => return Err(format!("bench: unknown option '{o}'")),
                }
                i += 1;
            }
            let mut rows = Vec::new();
            for cpu in Cpu::ALL {
                eprintln!("building the firmware for {} …", cpu.name());
                let elf = build(cpu)?;
                let mut specs = vec![];
                for single in [false, true] {
                    for method in [Method::Threshold, Method::Xcorr, Method::Hybrid] {
                        for fe in [500, 1000] {
                            specs.push(GenSpec::new(method, false, single, fe, secs));
                        }
                    }
                }
                // The microcontroller configuration: f32 front end, i64 sums.
                for method in [Method::Xcorr, Method::Hybrid] {
                    for fe in [500, 1000] {
                        let mut spec = GenSpec::new(method, false, true, fe, secs);
                        spec.header.integer_sums = true;
                        specs.push(spec);
                    }
                }
                // The default configuration (slow method on) at 1 kHz.
                specs.push(GenSpec::new(Method::Hybrid, true, false, 1000, secs));
                specs.push(GenSpec::new(Method::Hybrid, true, true, 1000, secs));
                for spec in &specs {
                    let t = Instant::now();
                    let row = bench_one(cpu, &elf, spec)?;
                    eprintln!(
                        "  {} {} slow={} f32={} int={} {} Hz: {:.0} insns/LMS-sample ({:.1} s)",
                        cpu.name(),
                        method_name(spec.header.method),
                        spec.header.slow,
                        spec.header.single_precision,
                        spec.header.integer_sums,
                        spec.fe_hz,
                        row.costs.estimator_per_lms_sample,
                        t.elapsed().as_secs_f64()
                    );
                    rows.push(row);
                }
            }
            println!(
                "paper-flight, seed 1, {secs} s per run (the first second not counted); instructions by QEMU -icount shift=0 + SysTick, calibrated per run ({} instructions per tick)",
                rows.first().map_or(0.0, |r| r.costs.insns_per_tick)
            );
            print!("{}", table(&rows));
            Ok(())
        }
        o => Err(format!("unknown command '{o}'\n{USAGE}")),
    }
}
