//! End-to-end tests of the `totflow` binary: separate processes, real ptys
//! and sockets, streams decoded by the project's decoder (the `mavlink`
//! crate) and by pymavlink (an independent implementation, installed by
//! `.ci/run` into `.venv`).

use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

use mavlink::MavHeader;
use mavlink::dialects::common::{
    COMMAND_LONG_DATA, MavCmd, MavMessage, MavResult, OPTICAL_FLOW_DATA,
};

fn totflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_totflow"))
}

fn hil() -> Command {
    Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("totflow-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// The Python with pymavlink: `$TOTFLOW_PYTHON`, else `.venv/bin/python` (made by `.ci/run`).
fn python() -> PathBuf {
    if let Ok(p) = std::env::var("TOTFLOW_PYTHON") {
        return p.into();
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(
        p.exists(),
        "{} missing: run .ci/run (it creates .venv with pymavlink)",
        p.display()
    );
    p
}

fn peer_script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/py/udp_peer.py")
}

/// MAVLink 2 frames of a byte stream, decoded by the `mavlink` crate (the
/// harness's splitter): (end offset, header, message) and the undecodable count.
fn decode_v2(bytes: &[u8]) -> (Vec<(usize, MavHeader, MavMessage)>, usize) {
    totflow_hil::check::split_v2_frames(bytes)
}

/// The OPTICAL_FLOW messages among decoded frames, in order.
fn optical_flows(frames: &[(usize, MavHeader, MavMessage)]) -> Vec<OPTICAL_FLOW_DATA> {
    frames
        .iter()
        .filter_map(|(_, _, m)| {
            if let MavMessage::OPTICAL_FLOW(f) = m {
                Some(f.clone())
            } else {
                None
            }
        })
        .collect()
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("spawn");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{:?} failed:\n{}\n{}",
        cmd,
        stdout,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Reads the first stdout line starting with `prefix` from a child, returns its rest.
fn wait_line(child: &mut Child, prefix: &str) -> (String, BufReader<std::process::ChildStdout>) {
    let mut rd = BufReader::new(child.stdout.take().expect("piped stdout"));
    let mut line = String::new();
    loop {
        line.clear();
        let n = rd.read_line(&mut line).unwrap();
        assert!(n > 0, "child ended before printing '{prefix}'");
        if let Some(rest) = line.trim().strip_prefix(prefix) {
            return (rest.trim().to_string(), rd);
        }
    }
}

/// Collects (arrival time, header, message) from a pty path for `secs`,
/// optionally writing `send` frames at given offsets.
fn read_pty(path: &str, secs: f64, send: Vec<(f64, Vec<u8>)>) -> Vec<(f64, MavHeader, MavMessage)> {
    let mut port = serialport::new(path, 921_600)
        .timeout(Duration::from_millis(20))
        .exclusive(false)
        .open()
        .expect("open output pty");
    let t0 = Instant::now();
    let mut buf = Vec::new();
    let mut stamps: Vec<(usize, f64)> = Vec::new();
    let mut chunk = [0u8; 4096];
    let mut send = send.into_iter().peekable();
    while t0.elapsed().as_secs_f64() < secs {
        if let Some((at, _)) = send.peek()
            && t0.elapsed().as_secs_f64() >= *at
            && let Some((_, bytes)) = send.next()
        {
            port.write_all(&bytes).unwrap();
        }
        match port.read(&mut chunk) {
            Ok(n) if n > 0 => {
                buf.extend_from_slice(&chunk[..n]);
                stamps.push((buf.len(), t0.elapsed().as_secs_f64()));
            }
            _ => {}
        }
    }
    let (frames, bad) = decode_v2(&buf);
    assert_eq!(bad, 0, "undecodable frames on the pty");
    frames
        .into_iter()
        .map(|(end, h, m)| {
            let t = stamps.iter().find(|(e, _)| *e >= end).map_or(secs, |s| s.1);
            (t, h, m)
        })
        .collect()
}

fn command(cmd: MavCmd, p1: f32, p2: f32) -> Vec<u8> {
    let mut v = Vec::new();
    let h = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    let m = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p1,
        param2: p2,
        command: cmd,
        target_system: 1,
        target_component: 158,
        ..Default::default()
    });
    mavlink::write_v2_msg(&mut v, h, &m).unwrap();
    v
}

#[test]
fn file_and_tlog_streams_decode_with_both_decoders_and_follow_the_sign_rules() {
    let raw = tmp("flight.bin");
    let tlog = tmp("flight.tlog");
    let stdout = run_ok(totflow().args([
        "--source",
        "sim:paper-flight",
        "--speed",
        "max",
        "--duration",
        "12",
        "--out",
        &format!("file:{}", raw.display()),
        "--out",
        &format!("tlog:{}", tlog.display()),
        "--sysid",
        "7",
        "--compid",
        "201",
    ]));
    assert!(stdout.contains("OPTICAL_FLOW_RAD"), "{stdout}");
    let bytes = std::fs::read(&raw).unwrap();
    let (frames, bad) = decode_v2(&bytes);
    assert_eq!(bad, 0);
    assert!(
        frames
            .iter()
            .all(|(_, h, _)| h.system_id == 7 && h.component_id == 201)
    );
    // Rates from the message timestamps (sample time in max mode) over 12 s.
    let times = |id: u32| -> Vec<u64> {
        frames
            .iter()
            .filter_map(|(_, _, m)| match (id, m) {
                (100, MavMessage::OPTICAL_FLOW(f)) => Some(f.time_usec),
                (106, MavMessage::OPTICAL_FLOW_RAD(r)) => Some(r.time_usec),
                _ => None,
            })
            .collect()
    };
    for id in [100, 106] {
        let t = times(id);
        let span = (t[t.len() - 1] - t[0]) as f64 * 1e-6;
        assert!(span >= 11.9, "{span}");
        let rate = (t.len() - 1) as f64 / span;
        assert!((rate / 100.0 - 1.0).abs() < 0.01, "message {id}: {rate} Hz");
    }
    let hb = frames
        .iter()
        .filter(|(_, _, m)| matches!(m, MavMessage::HEARTBEAT(_)))
        .count();
    assert!((12..=13).contains(&hb), "{hb}");
    // OPTICAL_FLOW_RAD: contiguous integration intervals.
    let rad: Vec<_> = frames
        .iter()
        .filter_map(|(_, _, m)| {
            if let MavMessage::OPTICAL_FLOW_RAD(r) = m {
                Some(r.clone())
            } else {
                None
            }
        })
        .collect();
    for w in rad.windows(2) {
        assert_eq!(
            w[1].time_usec - w[1].integration_time_us as u64,
            w[0].time_usec
        );
        assert!(w[1].integrated_xgyro.is_nan() && w[1].distance < 0.0);
    }
    // Forward flight with the default mounting: +Y body flow, nothing invented on X.
    let flows: Vec<_> = optical_flows(&frames)
        .into_iter()
        .filter(|f| f.quality > 0)
        .collect();
    assert!(flows.len() > 900, "{}", flows.len());
    assert!(median(flows.iter().map(|f| f.flow_rate_y as f64).collect()) > 0.5);
    assert!(
        flows
            .iter()
            .all(|f| f.flow_rate_x == 0.0 && f.ground_distance < 0.0)
    );
    // Older ArduPilot's rule: flow_y × period = rad/s at 100 Hz.
    assert!(
        flows
            .iter()
            .all(|f| (f.flow_y as f64 - f.flow_rate_y as f64 * 100.0).abs() <= 0.5)
    );

    // pymavlink reads the same stream: same counts, ids, no errors, MAVLink 2.
    let py = Command::new(python())
        .arg(peer_script())
        .args(["decode", raw.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        py.status.success(),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    let js = String::from_utf8_lossy(&py.stdout);
    assert!(js.contains("\"errors\": 0"), "{js}");
    assert!(js.contains("\"ids\": [[7, 201]]"), "{js}");
    let n_flow = flows.len();
    let _ = n_flow;
    for (name, n) in [
        ("OPTICAL_FLOW", times(100).len()),
        ("OPTICAL_FLOW_RAD", times(106).len()),
    ] {
        assert!(
            js.contains(&format!("\"{name}\": {{\"n\": {n}, \"mavlink2\": {n}")),
            "{name} {n}: {js}"
        );
    }
    let py = Command::new(python())
        .arg(peer_script())
        .args(["decode", tlog.to_str().unwrap(), "tlog"])
        .output()
        .unwrap();
    let js = String::from_utf8_lossy(&py.stdout);
    assert!(
        js.contains("\"errors\": 0") && js.contains("\"tlog_stamps_nondecreasing\": true"),
        "{js}"
    );
    assert!(
        js.contains(&format!("\"n_stamps\": {}", frames.len())),
        "{js}"
    );

    // Sensor x along the body's right: the same (negative) retina flow is rightward
    // motion → −X body flow, and nothing on Y.
    let raw90 = tmp("flight90.bin");
    run_ok(totflow().args([
        "--source",
        "sim:paper-flight",
        "--speed",
        "max",
        "--duration",
        "6",
        "--mount-yaw",
        "90",
        "--messages",
        "flow",
        "--out",
        &format!("file:{}", raw90.display()),
    ]));
    let (frames, _) = decode_v2(&std::fs::read(&raw90).unwrap());
    let flows: Vec<_> = optical_flows(&frames)
        .into_iter()
        .filter(|f| f.quality > 0)
        .collect();
    assert!(flows.len() > 300);
    assert!(median(flows.iter().map(|f| f.flow_rate_x as f64).collect()) < -0.5);
    assert!(flows.iter().all(|f| f.flow_rate_y.abs() < 1e-6));
    assert!(
        frames
            .iter()
            .all(|(_, _, m)| matches!(m, MavMessage::OPTICAL_FLOW(_)))
    );
}

#[test]
fn realtime_over_pty_and_udp_at_the_asked_rate_with_commands_from_pymavlink() {
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = sock.local_addr().unwrap().port();
    drop(sock);
    // pymavlink listens on UDP, and after 7 s sends SET_MESSAGE_INTERVAL(106 → 50 Hz),
    // an unsupported command and REQUEST_MESSAGE(HEARTBEAT).
    let py = Command::new(python())
        .arg(peer_script())
        .args(["listen", &port.to_string(), "13", "7"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    thread::sleep(Duration::from_millis(500));
    let mut child = totflow()
        .args([
            "--source",
            "sim:paper-flight",
            "--duration",
            "13",
            "--out",
            "pty",
            "--out",
        ])
        .arg(format!("udpout:127.0.0.1:{port}"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (path, _rd) = wait_line(&mut child, "OUT PTY");
    let frames = read_pty(&path, 12.0, vec![]);
    let status = child.wait().unwrap();
    assert!(status.success());
    // Arrival rate on the pty over 10 s of wall time: within 1 % of 100 Hz.
    let t: Vec<f64> = frames
        .iter()
        .filter(|(_, _, m)| matches!(m, MavMessage::OPTICAL_FLOW(_)))
        .map(|x| x.0)
        .filter(|&t| (1.0..11.0).contains(&t))
        .collect();
    let rate = (t.len() - 1) as f64 / (t[t.len() - 1] - t[0]);
    assert!(
        (rate / 100.0 - 1.0).abs() < 0.01,
        "pty rate {rate} Hz ({} msgs)",
        t.len()
    );
    let out = py.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let js = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(js.contains("\"errors\": 0"), "{js}");
    assert!(js.contains("\"ids\": [[1, 158]]"), "{js}");
    // ACKs: ACCEPTED for the interval, UNSUPPORTED for arming, ACCEPTED for the request.
    let acc = MavResult::MAV_RESULT_ACCEPTED as u32;
    let uns = MavResult::MAV_RESULT_UNSUPPORTED as u32;
    for (cmd, res) in [(511, acc), (400, uns), (512, acc)] {
        assert!(
            js.contains(&format!("{{\"command\": {cmd}, \"result\": {res},")),
            "{cmd}: {js}"
        );
    }
    // The UDP stream's OPTICAL_FLOW_RAD rate: 100 Hz before the command, 50 Hz after.
    let arr = |name: &str| -> Vec<f64> {
        let key = format!("\"{name}\": [");
        let i = js.find("\"arrivals\"").unwrap();
        let s = &js[i..];
        let j = s.find(&key).unwrap() + key.len();
        let end = s[j..].find(']').unwrap();
        s[j..j + end]
            .split(',')
            .filter_map(|x| x.trim().parse().ok())
            .collect()
    };
    let rad = arr("OPTICAL_FLOW_RAD");
    let count = |a: f64, b: f64| rad.iter().filter(|&&t| t >= a && t < b).count() as f64 / (b - a);
    let (before, after) = (count(1.0, 6.5), count(8.0, 12.0));
    assert!((before / 100.0 - 1.0).abs() < 0.02, "before {before}");
    assert!((after / 50.0 - 1.0).abs() < 0.03, "after {after}");
    let flow = arr("OPTICAL_FLOW");
    let f_after = flow.iter().filter(|&&t| (8.0..12.0).contains(&t)).count() as f64 / 4.0;
    assert!(
        (f_after / 100.0 - 1.0).abs() < 0.02,
        "OPTICAL_FLOW unchanged: {f_after}"
    );
}

#[test]
fn set_message_interval_over_the_pty_and_unknown_commands() {
    let mut child = totflow()
        .args([
            "--source",
            "sim:paper-steps",
            "--duration",
            "6",
            "--out",
            "pty",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (path, _rd) = wait_line(&mut child, "OUT PTY");
    let frames = read_pty(
        &path,
        5.5,
        vec![
            (
                2.0,
                command(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 100.0, 50_000.0),
            ),
            (
                2.1,
                command(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 106.0, -1.0),
            ),
            (2.2, command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 0.0)),
        ],
    );
    assert!(child.wait().unwrap().success());
    let acks: Vec<_> = frames
        .iter()
        .filter_map(|(_, h, m)| {
            if let MavMessage::COMMAND_ACK(a) = m {
                Some((h.component_id, a.clone()))
            } else {
                None
            }
        })
        .collect();
    assert_eq!(acks.len(), 3, "{acks:?}");
    assert_eq!(acks[0].1.result, MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(acks[1].1.result, MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(acks[2].1.result, MavResult::MAV_RESULT_UNSUPPORTED);
    assert!(
        acks.iter()
            .all(|(c, a)| *c == 158 && a.target_system == 255 && a.target_component == 190)
    );
    let n = |name: fn(&MavMessage) -> bool, a: f64, b: f64| {
        frames
            .iter()
            .filter(|(t, _, m)| *t >= a && *t < b && name(m))
            .count() as f64
            / (b - a)
    };
    let is_flow = |m: &MavMessage| matches!(m, MavMessage::OPTICAL_FLOW(_));
    let is_rad = |m: &MavMessage| matches!(m, MavMessage::OPTICAL_FLOW_RAD(_));
    assert!((n(is_flow, 0.5, 1.9) / 100.0 - 1.0).abs() < 0.05);
    assert!(
        (n(is_flow, 2.5, 5.0) / 20.0 - 1.0).abs() < 0.1,
        "{}",
        n(is_flow, 2.5, 5.0)
    );
    assert!(n(is_rad, 0.5, 1.9) > 90.0);
    assert_eq!(n(is_rad, 2.5, 5.0), 0.0);
}

/// A virtual sensor board connects to the bridge's `pty` source, corrupts
/// some bytes, closes the port for a second and opens it again: the stream
/// goes on, quality drops to 0 while the board is away and comes back.
#[test]
fn board_on_the_bridge_pty_survives_corruption_and_a_reconnect() {
    let mut bridge = totflow()
        .args(["--source", "pty", "--duration", "9", "--out", "pty"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (src_path, mut rd) = wait_line(&mut bridge, "SOURCE PTY");
    let mut line = String::new();
    rd.read_line(&mut line).unwrap();
    let out_path = line
        .trim()
        .strip_prefix("OUT PTY")
        .expect("OUT PTY line")
        .trim()
        .to_string();
    let (tx, rx) = mpsc::channel();
    let reader = thread::spawn(move || {
        let f = read_pty(&out_path, 8.5, vec![]);
        tx.send(()).ok();
        f
    });
    thread::sleep(Duration::from_millis(300));
    let mut board = hil()
        .args(["board", "--scenario", "paper-steps", "--port", &src_path])
        .args([
            "--corrupt-rate",
            "0.0005",
            "--disconnect-after",
            "3",
            "--reconnect-after",
            "1",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let frames = reader.join().unwrap();
    rx.recv().ok();
    let _ = board.kill();
    let _ = board.wait();
    let out = bridge.wait_with_output().unwrap();
    let mut summary = String::new();
    rd.read_to_string(&mut summary).ok();
    summary.push_str(&String::from_utf8_lossy(&out.stdout));
    let q = |a: f64, b: f64| -> Vec<u8> {
        frames
            .iter()
            .filter(|(t, _, _)| *t >= a && *t < b)
            .filter_map(|(_, _, m)| {
                if let MavMessage::OPTICAL_FLOW(f) = m {
                    Some(f.quality)
                } else {
                    None
                }
            })
            .collect()
    };
    // Messages keep their rate the whole time, with or without the board.
    for (a, b) in [(0.5, 2.5), (3.5, 4.5), (6.5, 8.0)] {
        let n = q(a, b).len() as f64 / (b - a);
        assert!((n / 100.0 - 1.0).abs() < 0.05, "{a}–{b} s: {n} Hz");
    }
    // The board streams for 3 s, goes away for 1 s, comes back: find when the
    // quality fell to 0 (after the estimate aged out) and when it came back.
    let series: Vec<(f64, u8)> = frames
        .iter()
        .filter_map(|(t, _, m)| {
            if let MavMessage::OPTICAL_FLOW(f) = m {
                Some((*t, f.quality))
            } else {
                None
            }
        })
        .collect();
    // The board's absence: the first run of quality 0 lasting ≥ 0.4 s after 2 s
    // (short drops of quality at the scenario's own hard moments do not count).
    let zero_run = |from: f64| {
        series.iter().find(|(t, q)| {
            *t > from
                && *q == 0
                && series
                    .iter()
                    .filter(|(u, _)| *u >= *t && *u < *t + 0.4)
                    .all(|(_, q)| *q == 0)
        })
    };
    let t_off = zero_run(2.0).expect("quality never fell").0;
    let t_on = series
        .iter()
        .find(|(t, q)| *t > t_off && *q > 0)
        .expect("quality never came back")
        .0;
    assert!((3.0..4.8).contains(&t_off), "fell at {t_off}");
    // Away 1 s, then the band-pass and the cross-correlation history refill (≈0.6 s).
    assert!((0.6..2.5).contains(&(t_on - t_off)), "{t_off} → {t_on}");
    let good = |v: Vec<u8>| v.iter().filter(|&&x| x > 0).count() as f64 / v.len().max(1) as f64;
    assert!(
        good(q(1.5, t_off - 0.3)) > 0.9,
        "before: {:?}",
        q(1.5, t_off - 0.3)
    );
    // (the board repeats the cycle: 3 s connected, 1 s away)
    assert!(
        good(q(t_on + 0.2, t_on + 2.0)) > 0.9,
        "after: {:?}",
        q(t_on + 0.2, t_on + 2.0)
    );
    let bad: u64 = summary
        .lines()
        .find_map(|l| l.trim().strip_prefix("bad input skipped"))
        .and_then(|v| v.trim().parse().ok())
        .expect("summary line");
    assert!(bad > 0, "{summary}");
}

/// A board on its own pty, read through `serial:PATH:BAUD`.
#[test]
fn serial_source_reads_a_virtual_board() {
    let mut board = hil()
        .args([
            "board",
            "--scenario",
            "reverse",
            "--port",
            "pty",
            "--corrupt-rate",
            "0.001",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (path, _rd) = wait_line(&mut board, "PTY");
    let raw = tmp("serial.bin");
    let out = totflow()
        .args([
            "--source",
            &format!("serial:{path}:921600"),
            "--duration",
            "4",
            "--out",
        ])
        .arg(format!("file:{}", raw.display()))
        .output()
        .unwrap();
    let _ = board.kill();
    let _ = board.wait();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (frames, bad) = decode_v2(&std::fs::read(&raw).unwrap());
    assert_eq!(bad, 0);
    let flows = optical_flows(&frames);
    assert!((380..=410).contains(&flows.len()), "{}", flows.len());
    // `reverse` starts at +150 °/s: −2.6 rad/s about body Y once measuring.
    let good: Vec<f64> = flows
        .iter()
        .filter(|f| f.quality > 0)
        .map(|f| f.flow_rate_y as f64)
        .collect();
    assert!(good.len() > 200, "{}", good.len());
    assert!((median(good) + 150f64.to_radians()).abs() < 0.1);
}

/// Malformed replay rows: counted and skipped by default (the stream goes on),
/// the first one stops a `--strict` run with file, line and reason.
#[test]
fn replay_with_bad_rows_skips_them_or_stops_when_strict() {
    let replay = tmp("glitchy.csv");
    run_ok(
        hil()
            .args([
                "sim",
                "--scenario",
                "reverse",
                "--duration",
                "4",
                "--glitch-rate",
                "0.002",
                "--out",
            ])
            .arg(&replay),
    );
    let raw = tmp("glitchy.bin");
    let stdout = run_ok(
        totflow()
            .args([
                "--source",
                &format!("replay:{}", replay.display()),
                "--speed",
                "max",
                "--out",
            ])
            .arg(format!("file:{}", raw.display())),
    );
    let bad: u64 = stdout
        .lines()
        .find_map(|l| l.trim().strip_prefix("bad input skipped"))
        .and_then(|v| v.trim().parse().ok())
        .expect("summary line");
    assert!(bad > 0, "{stdout}");
    let (frames, undecodable) = decode_v2(&std::fs::read(&raw).unwrap());
    assert_eq!(undecodable, 0);
    let n_flow = frames
        .iter()
        .filter(|(_, _, m)| matches!(m, MavMessage::OPTICAL_FLOW(_)))
        .count();
    assert!((395..=402).contains(&n_flow), "{n_flow}");
    let out = totflow()
        .args([
            "--source",
            &format!("replay:{}", replay.display()),
            "--speed",
            "max",
            "--strict",
            "--out",
        ])
        .arg(format!("file:{}", tmp("strict.bin").display()))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("glitchy.csv:") && err.contains("error"),
        "{err}"
    );
}
