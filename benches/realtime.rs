//! Real-time figures of the whole bridge: `cargo bench --bench realtime`.
//!
//! A virtual sensor board (`totflow-hil board`, paper-flight at 1 kHz) streams
//! sample frames into a pty; `totflow` reads it through `serial:PATH:921600`
//! with the default configuration (cross-correlation at 1 kHz) and streams
//! MAVLink to a pty output that this program reads. For each message rate
//! (50, 100, 200, 400 Hz) it prints the achieved OPTICAL_FLOW rate and its
//! error, the jitter of the arrival intervals, the bridge's own timing
//! (sample processing, message lateness, sample-to-wire age of the newest
//! sample when a message is written) and the CPU time `totflow` used
//! (utime + stime from /proc) per wall second.
use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const SECS: f64 = 12.0;

fn line_after(child: &mut Child, prefix: &str) -> (String, BufReader<std::process::ChildStdout>) {
    let mut rd = BufReader::new(child.stdout.take().expect("stdout"));
    let mut l = String::new();
    loop {
        l.clear();
        if rd.read_line(&mut l).unwrap_or(0) == 0 {
            panic!("no '{prefix}' line");
        }
        if let Some(r) = l.trim().strip_prefix(prefix) {
            return (r.trim().to_string(), rd);
        }
    }
}

/// utime + stime of a process, s.
fn cpu_s(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ is 100 on Linux
}

fn main() {
    let dir = std::path::PathBuf::from(env!("CARGO_BIN_EXE_totflow"));
    let hil = dir.with_file_name("totflow-hil");
    println!(
        "bridge real-time benchmark: board (paper-flight, 1 kHz) → pty → totflow (xcorr) → pty, {SECS} s per rate"
    );
    println!(
        "{:>7} {:>10} {:>9} {:>10} {:>10} {:>22} {:>22} {:>22} {:>8}",
        "rate",
        "achieved",
        "error",
        "jitter sd",
        "jitter p99",
        "processing p50/p99",
        "lateness p50/p99",
        "sample→wire p50/p99",
        "CPU"
    );
    for rate in [50u32, 100, 200, 400] {
        let mut board = Command::new(&hil)
            .args(["board", "--scenario", "paper-flight", "--port", "pty"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("start totflow-hil board");
        let (board_pty, _b) = line_after(&mut board, "PTY");
        let mut tf = Command::new(env!("CARGO_BIN_EXE_totflow"))
            .args([
                "--source",
                &format!("serial:{board_pty}:921600"),
                "--out",
                "pty",
                "--messages",
                "flow,flow_rad",
            ])
            .args(["--rate", &rate.to_string(), "--duration", &SECS.to_string()])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("start totflow");
        let pid = tf.id();
        let (out_pty, mut rd) = line_after(&mut tf, "OUT PTY");
        let mut port = serialport::new(&out_pty, 921_600)
            .timeout(Duration::from_millis(2))
            .exclusive(false)
            .open()
            .expect("open output pty");
        let t0 = Instant::now();
        let mut arrivals = Vec::new();
        let mut buf = [0u8; 4096];
        let mut pending: Vec<u8> = Vec::new();
        let mut cpu_at = None;
        while t0.elapsed().as_secs_f64() < SECS - 0.3 {
            if let Ok(n) = port.read(&mut buf) {
                let t = t0.elapsed().as_secs_f64();
                pending.extend_from_slice(&buf[..n]);
                // Count OPTICAL_FLOW frames with the harness's decoder (the mavlink crate's
                // reader); a partial frame at the end waits for the next read.
                let got = totflow_hil::check::read_v2_frames(&pending);
                arrivals.extend(
                    got.frames
                        .iter()
                        .filter(|f| {
                            matches!(
                                f.msg,
                                mavlink::dialects::common::MavMessage::OPTICAL_FLOW(_)
                            )
                        })
                        .map(|_| t),
                );
                let end = got.frames.last().map_or(0, |f| f.end);
                pending.drain(..end);
            }
            if cpu_at.is_none() && t0.elapsed().as_secs_f64() > 1.0 {
                cpu_at = cpu_s(pid).map(|c| (c, Instant::now()));
            }
        }
        let cpu = match (cpu_at, cpu_s(pid)) {
            (Some((c0, w0)), Some(c1)) => 100.0 * (c1 - c0) / w0.elapsed().as_secs_f64(),
            _ => f64::NAN,
        };
        let _ = tf.wait();
        let mut summary = String::new();
        let _ = rd.read_to_string(&mut summary);
        let _ = board.kill();
        let _ = board.wait();
        let w: Vec<f64> = arrivals
            .iter()
            .copied()
            .filter(|&t| (1.0..SECS - 1.0).contains(&t))
            .collect();
        let achieved = (w.len().saturating_sub(1)) as f64 / (w[w.len() - 1] - w[0]);
        let period = 1.0 / rate as f64;
        let iv: Vec<f64> = w.windows(2).map(|p| p[1] - p[0] - period).collect();
        let sd = (iv.iter().map(|x| x * x).sum::<f64>() / iv.len() as f64).sqrt();
        let mut abs: Vec<f64> = iv.iter().map(|x| x.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let p99 = abs[(abs.len() * 99 / 100).min(abs.len() - 1)];
        let pick = |key: &str| -> String {
            summary
                .lines()
                .find(|l| l.contains(key))
                .and_then(|l| {
                    let a = l.split("p50 ").nth(1)?.split(" µs").next()?.to_string();
                    let b = l.split("p99 ").nth(1)?.split(" µs").next()?.to_string();
                    Some(format!("{a}/{b} µs"))
                })
                .unwrap_or_else(|| "-".into())
        };
        println!(
            "{:>5}Hz {:>8.3}Hz {:>8.3}% {:>8.0}µs {:>8.0}µs {:>22} {:>22} {:>22} {:>7.2}%",
            rate,
            achieved,
            100.0 * (achieved / rate as f64 - 1.0),
            sd * 1e6,
            p99 * 1e6,
            pick("sample processing"),
            pick("message lateness"),
            pick("sample to wire"),
            cpu
        );
    }
}
