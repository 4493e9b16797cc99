//! The `totflow-hil` binary: scenarios, sim, board over a pty, and the issue-5 placeholders.

use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use totflow_core::wire::frame::FrameDecoder;
use totflow_hil::SCENARIOS;
use totflow_hil::replay::{ReplayError, ReplayReader};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("totflow-hil-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn scenarios_lists_every_scenario_with_its_rate() {
    let out = bin().arg("scenarios").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for s in SCENARIOS {
        let line = text
            .lines()
            .find(|l| l.split_whitespace().next() == Some(s.name))
            .unwrap_or_else(|| panic!("{} missing from\n{text}", s.name));
        assert!(line.contains(&s.default_fe_hz.to_string()) && line.contains(s.description));
    }
}

#[test]
fn sim_writes_a_valid_deterministic_replay_and_truth() {
    let (a, b, truth) = (tmp("a.csv"), tmp("b.csv"), tmp("truth.csv"));
    let run = |out: &PathBuf, extra: &[&str]| {
        let st = bin()
            .args([
                "sim",
                "--scenario",
                "paper-flight",
                "--fe",
                "250",
                "--seed",
                "5",
            ])
            .args(["--duration", "3", "--out"])
            .arg(out)
            .args(extra)
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
    };
    run(&a, &["--truth", truth.to_str().unwrap()]);
    run(&b, &[]);
    let (ba, bb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_eq!(ba, bb, "same seed, different bytes");
    let mut r = ReplayReader::open(&a).unwrap().strict(true);
    let mut n = 0;
    for row in r.by_ref() {
        row.unwrap();
        n += 1;
    }
    assert_eq!(n, 750);
    let t = std::fs::read_to_string(&truth).unwrap();
    let rows: Vec<&str> = t.lines().filter(|l| !l.starts_with('#')).collect();
    assert!(rows[0].starts_with("t_s,of_dps,displacement_deg"));
    assert_eq!(rows.len(), 751);
    assert!(rows[1].contains(",arc,"));
}

#[test]
fn sim_glitches_make_rows_a_reader_rejects_with_line_numbers() {
    let out = tmp("glitch.csv");
    let st = bin()
        .args([
            "sim",
            "--scenario",
            "reverse",
            "--duration",
            "2",
            "--glitch-rate",
            "0.05",
        ])
        .args(["--jitter-us", "20", "--truth-columns", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(st.status.success());
    let r = ReplayReader::open(&out).unwrap();
    assert_eq!(r.extra_columns().len(), 3);
    let (mut ok, mut bad) = (0, 0);
    for row in r {
        match row {
            Ok(_) => ok += 1,
            Err(ReplayError::Row(e)) => {
                assert!(e.line > 5);
                assert!(
                    e.to_string()
                        .starts_with(&format!("{}:{}:", out.display(), e.line))
                );
                bad += 1;
            }
            Err(e) => panic!("{e}"),
        }
    }
    assert_eq!(ok + bad, 1000);
    assert!((20..90).contains(&bad), "{bad} bad rows");
}

#[test]
fn bad_arguments_fail_cleanly() {
    let out = bin()
        .args(["sim", "--scenario", "nope", "--out"])
        .arg(tmp("x.csv"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown scenario \"nope\""));
    let out = bin()
        .args(["sim", "--scenario", "still", "--fe", "0", "--out"])
        .arg(tmp("y.csv"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let out = bin()
        .args([
            "sim",
            "--scenario",
            "still",
            "--out",
            "/nonexistent/dir/z.csv",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/dir/z.csv"));
    // `report` needs --out; an unwritable one is an error naming it.
    let out = bin().args(["report"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let out = bin()
        .args(["report", "--out", "/proc/no/such/dir"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/proc/no/such/dir"));
}

#[test]
fn board_binary_prints_the_pty_path_and_streams_frames() {
    let mut child = bin()
        .args([
            "board",
            "--scenario",
            "accel",
            "--port",
            "pty",
            "--duration",
            "1",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut first = String::new();
    stdout.read_line(&mut first).unwrap();
    let path = first
        .trim()
        .strip_prefix("PTY ")
        .unwrap_or_else(|| panic!("first line {first:?}"))
        .to_string();
    let mut port = serialport::new(&path, 921_600)
        .timeout(Duration::from_millis(50))
        .open_native()
        .unwrap();
    let mut dec = FrameDecoder::new();
    let mut buf = [0u8; 2048];
    let mut seqs = Vec::new();
    let start = Instant::now();
    // accel defaults to 250 Hz: 250 frames in the second, seq 0..=249.
    while start.elapsed() < Duration::from_secs(3) && seqs.last() != Some(&249) {
        match port.read(&mut buf) {
            Ok(n) => {
                for f in dec.frames(&buf[..n]) {
                    seqs.push(f.seq);
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(_) => break,
        }
    }
    let status = child.wait().unwrap();
    assert!(status.success());
    // Opening a serial port flushes its input, so the frames sent before we opened it are gone (the
    // board starts streaming as soon as it has printed the path); from then on nothing is lost.
    assert_eq!(seqs.last(), Some(&249), "{:?}", dec.stats());
    assert!(seqs.len() >= 200, "{} frames", seqs.len());
    assert_eq!(dec.stats().seq_gaps, 0);
    assert_eq!(dec.stats().corrupt, 0);
}

/// `sim --poses`: a flight recorded by `fly --report` (here: a 2 s straight line at 1 m/s,
/// 3 m up, written in the same pose CSV) rendered again offline over a rig scenario's ground.
#[test]
fn sim_renders_a_recorded_pose_track_for_every_retina() {
    use totflow_hil::pose::{POSE_CSV_HEADER, Pose};
    let mut text = format!("# a test flight\n{POSE_CSV_HEADER}\n");
    for k in 0..=200 {
        let t = 5.0 + 0.01 * f64::from(k);
        let p = Pose {
            t_s: t,
            north_m: t - 5.0,
            vel_n: 1.0,
            ..Pose::hover(t, 3.0)
        };
        text.push_str(&p.csv_row());
        text.push('\n');
    }
    let poses = tmp("poses.csv");
    std::fs::write(&poses, text).unwrap();
    let (r0, r1, truth) = (tmp("p0.csv"), tmp("p1.csv"), tmp("pt.csv"));
    let out = bin()
        .args(["sim", "--scenario", "hover", "--poses"])
        .arg(&poses)
        .arg("--out")
        .arg(&r0)
        .arg("--out")
        .arg(&r1)
        .arg("--truth")
        .arg(&truth)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for r in [&r0, &r1] {
        let mut rows = 0;
        for row in ReplayReader::open(r).unwrap().strict(true) {
            row.unwrap();
            rows += 1;
        }
        // 2 s at 1 kHz from the first pose to the last.
        assert!(
            (1999..=2001).contains(&rows),
            "{rows} rows in {}",
            r.display()
        );
    }
    // The truth follows the poses, on their clock (from 5 s): 1 m/s at 3 m is 1/3 rad/s of body
    // flow (its sign is the spec's, tested with the renderer; here only the magnitude).
    let t = std::fs::read_to_string(&truth).unwrap();
    let rows: Vec<Vec<String>> = t
        .lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with("t_s"))
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    let first: f64 = rows[0][0].parse().unwrap();
    assert!((first - 5.0).abs() < 1e-3, "{first}");
    let mid = &rows[rows.len() / 2];
    let (fx, fy): (f64, f64) = (mid[1].parse().unwrap(), mid[2].parse().unwrap());
    assert!(
        (fx.hypot(fy) - 1.0 / 3.0).abs() < 0.01,
        "flow {fx} {fy} rad/s for 1 m/s at 3 m"
    );
    // A bad file names what was wrong.
    std::fs::write(&poses, format!("{POSE_CSV_HEADER}\n1,2\n")).unwrap();
    let out = bin()
        .args(["sim", "--scenario", "hover", "--poses"])
        .arg(&poses)
        .arg("--out")
        .arg(&r0)
        .arg("--out")
        .arg(&r1)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("line 2: 2 fields, expected 13"), "{e}");
}
