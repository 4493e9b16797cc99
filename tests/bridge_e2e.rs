//! End-to-end tests of the `totflow` binary: separate processes, real ptys
//! and sockets, streams decoded by the project's decoder (the `mavlink`
//! crate) and by pymavlink (an independent implementation, which the tests
//! install into `.venv` themselves when it is missing: `tests/common`).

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
// The bridge's own account of its stalls, and the real-time budget it allows (as `check`'s).
use totflow_hil::check::BridgeStalls as Stalls;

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

mod common;

/// The Python with pymavlink (found or set up by `common::python`).
fn python() -> PathBuf {
    common::python()
}

fn peer_script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/py/udp_peer.py")
}

/// MAVLink 2 frames of a byte stream, read by the `mavlink` crate's reader (the
/// harness's decoder, `check::read_v2_frames`): (end offset, header, message) and
/// the undecodable count (stretches skipped between frames; a read that starts or
/// stops mid-frame is not counted).
fn decode_v2(bytes: &[u8]) -> (Vec<(usize, MavHeader, MavMessage)>, usize) {
    let f = totflow_hil::check::read_v2_frames(bytes);
    let frames = f.frames.into_iter().map(|x| (x.end, x.header, x.msg));
    (frames.collect(), f.undecodable)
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
        target_component: 192,
        ..Default::default()
    });
    mavlink::write_v2_msg(&mut v, h, &m).unwrap();
    v
}

// Real-time tests judge what is on the wire. Rates come from the messages' own `time_usec`
// (schedule time: sample time, which a paced or live run maps onto the host clock) and from counts,
// never from when a reader got the frames: a reader descheduled for a moment reads a burst, which
// is no rate error. Where the wall clock is the point, it is compared with schedule time over a
// long span, or with a statistic that one late read cannot move, and the tolerance says why.

/// A step of schedule time of at least this many periods is slots missing.
const MISSING_STEP: f64 = 1.5;

/// OPTICAL_FLOW_RAD intervals as received, in order: (time_usec, integration_time_us). They tile
/// time, so an interval that starts later than the previous received message's `time_usec` says
/// the messages in between were sent and never arrived: lost on the way (over UDP, a peer that
/// fell behind its socket buffer; on a pty, the bridge discards its queue once more than 2048
/// bytes wait unread, ≈ 0.2 s of these streams — a reader away that long, or the bridge's own
/// catch-up after it was descheduled). Returns those stretches `(from, to]` of schedule time (µs)
/// and the violations: intervals that start earlier than the previous message (overlaps).
fn rad_intervals(r: &[(u64, u32)]) -> (Vec<(u64, u64)>, Vec<String>) {
    let (mut lost, mut bad) = (Vec::new(), Vec::new());
    for w in r.windows(2) {
        let start = w[1].0 as i64 - i64::from(w[1].1);
        let prev = w[0].0 as i64;
        if start > prev {
            lost.push((prev as u64, start as u64));
        } else if start < prev {
            bad.push(format!(
                "time_usec {} − integration_time_us {} = {start} < previous time_usec {prev}",
                w[1].0, w[1].1
            ));
        }
    }
    (lost, bad)
}

/// The OPTICAL_FLOW_RAD messages among frames read from a pty, in order: (time_usec,
/// integration_time_us), as [`rad_intervals`] takes them.
fn rad_times(frames: &[(f64, MavHeader, MavMessage)]) -> Vec<(u64, u32)> {
    frames
        .iter()
        .filter_map(|(_, _, m)| match m {
            MavMessage::OPTICAL_FLOW_RAD(r) => Some((r.time_usec, r.integration_time_us)),
            _ => None,
        })
        .collect()
}

/// What one message type's `time_usec` (schedule time, µs, in order as received) says about its
/// schedule at the expected period; `lost`: the stretches [`rad_intervals`] found lost on the way.
/// A step of about 2 periods or more is slots missing: lost on the way where it overlaps such a
/// stretch, else not sent by the bridge (its schedule skips missed slots rather than bursting).
/// Arrival times play no part.
#[derive(Debug)]
struct Cadence {
    /// Messages.
    #[allow(dead_code)] // shown in assertion messages
    n: usize,
    /// Schedule time from the first to the last message, s.
    span_s: f64,
    /// Messages per second of schedule time, over the steps not lost on the way.
    rate_hz: f64,
    /// Slots the bridge did not send.
    skipped: usize,
    /// Slots lost on the way (the bridge sent them), in `lost_gaps` stretches.
    lost: usize,
    lost_gaps: usize,
    /// The longest step of schedule time the bridge took (stretches lost on the way left out), ms.
    longest_step_ms: f64,
    /// Steps that do not advance (a repeated or earlier `time_usec`).
    backwards: usize,
}

impl Cadence {
    /// What a rare stall may cost on the way: at most 2 stretches lost, 100 slots in all (1 s at
    /// 100 Hz).
    fn little_lost(&self) -> bool {
        self.lost_gaps <= 2 && self.lost <= 100
    }

    /// Whether the bridge kept a `hz` schedule in real time on a machine that may be busy: no
    /// step back, no step of schedule time longer than one allowed stall, slots not sent at most
    /// 1 % plus the slots the stalls skip (the schedule skips missed slots rather than bursting
    /// them), the rate within 1 % plus the same stalls' share, and little lost on the way. The
    /// allowed stall is 100 ms once, or — when the bridge reports that for most of its stalls its
    /// thread was waiting for a CPU or woke that late from a timed wait — what it reports
    /// (`BridgeStalls::budget`): then the gaps are the machine's, measured by the bridge itself,
    /// not a fault of its schedule.
    fn kept_schedule(&self, hz: f64, stalls: &Stalls) -> bool {
        let slots = self.span_s * hz;
        let (stall_ms, stall_slots) = stalls.budget(hz);
        self.backwards == 0
            && self.longest_step_ms <= stall_ms + 1.0
            && self.skipped as f64 <= (0.01 * slots).ceil() + stall_slots
            && (self.rate_hz / hz - 1.0).abs() <= 0.01 + stall_slots / slots.max(1.0)
            && self.little_lost()
    }
}

fn cadence(t: &[u64], period_us: f64, lost: &[(u64, u64)]) -> Cadence {
    let mut c = Cadence {
        n: t.len(),
        span_s: 0.0,
        rate_hz: f64::NAN,
        skipped: 0,
        lost: 0,
        lost_gaps: 0,
        longest_step_ms: 0.0,
        backwards: 0,
    };
    if let (Some(a), Some(b)) = (t.first(), t.last()) {
        c.span_s = (*b as f64 - *a as f64) * 1e-6;
    }
    let (mut steps, mut step_us) = (0usize, 0f64);
    for w in t.windows(2) {
        let step = w[1] as f64 - w[0] as f64;
        if step <= 0.0 {
            c.backwards += 1;
            continue;
        }
        let missing = ((step / period_us).round() as usize).saturating_sub(1);
        if step >= MISSING_STEP * period_us {
            if lost.iter().any(|&(lo, hi)| w[0] < hi && w[1] > lo) {
                c.lost += missing;
                c.lost_gaps += 1;
                continue;
            }
            c.skipped += missing;
        }
        c.longest_step_ms = c.longest_step_ms.max(step * 1e-3);
        steps += 1;
        step_us += step;
    }
    c.rate_hz = steps as f64 / (step_us * 1e-6);
    c
}

/// The `time_usec` of messages as received (arrival s, time_usec µs).
fn usec(m: &[(f64, u64)]) -> Vec<u64> {
    m.iter().map(|x| x.1).collect()
}

/// How late each message reached the reader, s: arrival − schedule time, less the smallest such
/// difference of the run (the least-late message is taken as on time).
fn lateness(m: &[(f64, u64)]) -> Vec<f64> {
    let d: Vec<f64> = m.iter().map(|(a, t)| a - *t as f64 * 1e-6).collect();
    let least = d.iter().copied().fold(f64::INFINITY, f64::min);
    d.iter().map(|x| x - least).collect()
}

/// The reader's wall-clock seconds per second of schedule time over a run of messages (arrival s,
/// time_usec µs), between the least-late message of the first 0.5 s of schedule time and that of
/// the last 0.5 s (one read delayed at either end cannot move it). Returns (ratio, schedule span
/// between the two, s).
fn wall_per_schedule(m: &[(f64, u64)]) -> (f64, f64) {
    let t = |x: &(f64, u64)| x.1 as f64 * 1e-6;
    let (t0, t1) = (t(&m[0]), t(&m[m.len() - 1]));
    let least_late = |a: f64, b: f64| {
        m.iter()
            .filter(|x| t(x) >= a && t(x) <= b)
            .min_by(|x, y| (x.0 - t(x)).total_cmp(&(y.0 - t(y))))
            .unwrap()
    };
    let (first, last) = (least_late(t0, t0 + 0.5), least_late(t1 - 0.5, t1));
    let span = t(last) - t(first);
    ((last.0 - first.0) / span, span)
}

/// The numbers of the list at `path` (object keys, outermost first) in the JSON the peer prints.
fn json_list(js: &str, path: &[&str]) -> Vec<f64> {
    let mut at = 0;
    for (i, key) in path.iter().enumerate() {
        let k = format!("\"{key}\": {}", if i + 1 == path.len() { '[' } else { '{' });
        at += js[at..]
            .find(&k)
            .unwrap_or_else(|| panic!("{path:?} not in {js}"))
            + k.len();
    }
    let end = js[at..].find(']').unwrap();
    js[at..at + end]
        .split(',')
        .filter_map(|x| x.trim().parse().ok())
        .collect()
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
    // X is measured too (by the slow method, at low speeds); its truth is 0 in this one-axis
    // flight: small, never invented.
    assert!(flows.iter().all(|f| f.ground_distance < 0.0));
    let mut xs: Vec<f64> = flows
        .iter()
        .map(|f| f64::from(f.flow_rate_x).abs().to_degrees())
        .collect();
    xs.sort_by(f64::total_cmp);
    assert!(
        xs[xs.len() / 2] < 1.0 && xs[xs.len() * 95 / 100] < 5.0,
        "|flow_x| median {} p95 {} °/s",
        xs[xs.len() / 2],
        xs[xs.len() * 95 / 100]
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
    let js = common::peer_json(&py);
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
    // motion → −X body flow, and (almost) nothing on Y.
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
    // Y (the slow method's, truth 0 here): small, never invented.
    let mut ys: Vec<f64> = flows
        .iter()
        .map(|f| f64::from(f.flow_rate_y).abs().to_degrees())
        .collect();
    ys.sort_by(f64::total_cmp);
    assert!(
        ys[ys.len() / 2] < 1.0 && ys[ys.len() * 95 / 100] < 5.0,
        "|flow_y| median {} p95 {} °/s",
        ys[ys.len() / 2],
        ys[ys.len() * 95 / 100]
    );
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
    let (path, mut rd) = wait_line(&mut child, "OUT PTY");
    let frames = read_pty(&path, 12.5, vec![]);
    let status = child.wait().unwrap();
    assert!(status.success());
    let mut summary = String::new();
    rd.read_to_string(&mut summary).ok();
    let stalls = Stalls::from_summary(&summary);
    let flow: Vec<(f64, u64)> = frames
        .iter()
        .filter_map(|(a, _, m)| match m {
            MavMessage::OPTICAL_FLOW(f) => Some((*a, f.time_usec)),
            _ => None,
        })
        .collect();
    // OPTICAL_FLOW_RAD intervals tile time across the whole run (50 Hz part included), but where
    // frames were lost on the way.
    let rad = rad_times(&frames);
    let (lost, broken) = rad_intervals(&rad);
    assert!(broken.is_empty(), "pty OPTICAL_FLOW_RAD: {broken:?}");
    // OPTICAL_FLOW on the pty in schedule time over ≥ 10 s: 100 Hz kept as `kept_schedule` says
    // (a bridge descheduled for > 10 ms is real, but must be rare and short).
    let c = cadence(&usec(&flow), 10_000.0, &lost);
    assert!(
        c.span_s >= 10.0 && c.kept_schedule(100.0, &stalls),
        "pty OPTICAL_FLOW: {c:?} {stalls:?}"
    );
    // Real time: schedule time advances with the wall clock, measured over ≥ 10 s as the reader's
    // wall-clock span between two messages against their schedule span. Within 2 %: on a loaded
    // machine each end's arrival can be late by up to ~0.1 s of descheduling (reader or bridge),
    // 2 × 0.1 s / 10 s; each end is the least-late message of its 0.5 s, so one read delayed
    // longer than that at either end does not count.
    let (ratio, span) = wall_per_schedule(&flow);
    let late = lateness(&flow);
    assert!(
        span >= 10.0 && (ratio - 1.0).abs() < 0.02,
        "{ratio} s of wall time per s of schedule time over {span} s (messages reached the \
         reader up to {:.3} s late, median {:.4} s)",
        late.iter().copied().fold(0.0, f64::max),
        median(late.clone())
    );
    let js = common::peer_json(&py.wait_with_output().unwrap());
    assert!(js.contains("\"errors\": 0"), "{js}");
    assert!(js.contains("\"ids\": [[1, 192]]"), "{js}");
    // ACKs: ACCEPTED for the interval, UNSUPPORTED for arming, ACCEPTED for the request.
    let acc = MavResult::MAV_RESULT_ACCEPTED as u32;
    let uns = MavResult::MAV_RESULT_UNSUPPORTED as u32;
    for (cmd, res) in [(511, acc), (400, uns), (512, acc)] {
        assert!(
            js.contains(&format!("{{\"command\": {cmd}, \"result\": {res},")),
            "{cmd}: {js}"
        );
    }
    // The UDP stream's OPTICAL_FLOW_RAD: 100 Hz before the command, 50 Hz after, from the
    // `time_usec` and `integration_time_us` pymavlink decoded. The peer's arrival times (same
    // order and length as those lists) only locate the command: the bridge applied it where it
    // answered it, so the first RAD that arrived after the ACK closes the interval it cut.
    let field = |name: &str, f: &str| -> Vec<u64> {
        let v = json_list(&js, &["types", name, f]);
        v.into_iter().map(|x| x as u64).collect()
    };
    let rad_t = field("OPTICAL_FLOW_RAD", "time_usec");
    let rad_int = field("OPTICAL_FLOW_RAD", "integration_time_us");
    let rad_arr = json_list(&js, &["arrivals", "OPTICAL_FLOW_RAD"]);
    assert!(
        rad_t.len() == rad_int.len() && rad_t.len() == rad_arr.len(),
        "{js}"
    );
    let rad: Vec<(u64, u32)> = rad_t
        .iter()
        .zip(&rad_int)
        .map(|(&t, &i)| (t, i as u32))
        .collect();
    let (lost, broken) = rad_intervals(&rad);
    assert!(broken.is_empty(), "UDP OPTICAL_FLOW_RAD: {broken:?}");
    let ack_key = format!("{{\"command\": 511, \"result\": {acc}, \"t\": ");
    let i = js.find(&ack_key).unwrap() + ack_key.len();
    let t_ack: f64 = js[i..i + js[i..].find('}').unwrap()]
        .trim()
        .parse()
        .unwrap();
    let k = rad_arr.iter().take_while(|&&a| a < t_ack).count();
    assert!(
        k > 0 && k + 1 < rad.len(),
        "ACK at {t_ack} s, {} RADs",
        rad.len()
    );
    // The peer sends the command 7 s (its clock) after the first frame: in schedule time the
    // interval changed between 6.5 and 8 s after the first RAD (the peer's first read, its send
    // and the bridge's handling may each be late by ~0.1 s on a loaded machine).
    let t_change = (rad_t[k] - rad_t[0]) as f64 * 1e-6;
    assert!(
        (6.5..8.0).contains(&t_change),
        "interval changed at {t_change} s"
    );
    let (before, after) = (
        cadence(&rad_t[..k], 10_000.0, &lost),
        cadence(&rad_t[k + 1..], 20_000.0, &lost),
    );
    assert!(
        before.kept_schedule(100.0, &stalls),
        "before: {before:?} {stalls:?}"
    );
    assert!(
        after.kept_schedule(50.0, &stalls) && after.span_s >= 3.0,
        "after: {after:?} {stalls:?}"
    );
    let flow_after: Vec<u64> = field("OPTICAL_FLOW", "time_usec")
        .into_iter()
        .filter(|&t| t > rad_t[k])
        .collect();
    let f_after = cadence(&flow_after, 10_000.0, &lost);
    assert!(
        f_after.kept_schedule(100.0, &stalls) && f_after.span_s >= 3.0,
        "OPTICAL_FLOW unchanged: {f_after:?} {stalls:?}"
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
            .all(|(c, a)| *c == 192 && a.target_system == 255 && a.target_component == 190)
    );
    // Rates in schedule time (`time_usec`), split where the bridge answered each command in the
    // stream (it applies a command where it sends its ACK), not at the reader's clock.
    let ack_at: Vec<usize> = frames
        .iter()
        .enumerate()
        .filter(|(_, (_, _, m))| matches!(m, MavMessage::COMMAND_ACK(_)))
        .map(|(i, _)| i)
        .collect();
    let times = |part: &[(f64, MavHeader, MavMessage)], id: u32| -> Vec<(u64, u32)> {
        part.iter()
            .filter_map(|(_, _, m)| match (id, m) {
                (100, MavMessage::OPTICAL_FLOW(f)) => Some((f.time_usec, 0)),
                (106, MavMessage::OPTICAL_FLOW_RAD(r)) => {
                    Some((r.time_usec, r.integration_time_us))
                }
                _ => None,
            })
            .collect()
    };
    let t = |v: Vec<(u64, u32)>| -> Vec<u64> { v.into_iter().map(|x| x.0).collect() };
    let rad = times(&frames[..ack_at[1]], 106);
    let (lost, broken) = rad_intervals(&rad);
    assert!(broken.is_empty(), "{broken:?}");
    let flow_before = cadence(&t(times(&frames[..ack_at[0]], 100)), 10_000.0, &lost);
    assert!(
        (flow_before.rate_hz / 100.0 - 1.0).abs() < 0.05
            && flow_before.span_s >= 1.0
            && flow_before.backwards == 0
            && flow_before.little_lost(),
        "{flow_before:?}"
    );
    let flow_after = cadence(&t(times(&frames[ack_at[0]..], 100)), 50_000.0, &lost);
    assert!(
        (flow_after.rate_hz / 20.0 - 1.0).abs() < 0.1
            && flow_after.span_s >= 2.5
            && flow_after.backwards == 0
            && flow_after.little_lost(),
        "{flow_after:?}"
    );
    let rad_before = cadence(&t(rad), 10_000.0, &lost);
    assert!(
        rad_before.rate_hz > 90.0
            && rad_before.span_s >= 1.0
            && rad_before.backwards == 0
            && rad_before.little_lost(),
        "{rad_before:?}"
    );
    assert_eq!(times(&frames[ack_at[1]..], 106).len(), 0);
}

/// A virtual sensor board connects to the bridge's `pty` source, corrupts
/// some bytes, closes the port for a second and opens it again: the stream
/// goes on, quality drops to 0 while the board is away and comes back.
#[test]
fn board_on_the_bridge_pty_survives_corruption_and_a_reconnect() {
    let mut bridge = totflow()
        .args(["--source", "pty", "--duration", "10", "--out", "pty"])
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
        // 9.5 s: room for a board that starts late on a loaded machine (the windows below end
        // ≈ 2 s after it came back, ≈ 7.2 s in on an idle machine).
        let f = read_pty(&out_path, 9.5, vec![]);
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
    // Everything below is in schedule time: `time_usec`, which in a live run is the bridge's host
    // clock. The board's moments are located in the stream itself (when the estimate first became
    // valid, when it fell to 0 for good), not on the reader's clock or from when the board process
    // was started, which on a loaded machine can be late by a second.
    let flow: Vec<(f64, u64, u8)> = frames
        .iter()
        .filter_map(|(a, _, m)| match m {
            MavMessage::OPTICAL_FLOW(f) => Some((*a, f.time_usec, f.quality)),
            _ => None,
        })
        .collect();
    let sched: Vec<(f64, u64)> = flow.iter().map(|f| (f.0, f.1)).collect();
    let t = |f: &(f64, u64, u8)| f.1 as f64 * 1e-6;
    // Messages keep their rate the whole time, with or without the board: the OPTICAL_FLOW_RAD
    // intervals tile time across the board's absence (but where frames were lost on the way), and
    // OPTICAL_FLOW keeps 100 Hz over the whole run as `kept_schedule` says (a bridge descheduled
    // for > 10 ms is real but must be rare and short).
    let rad = rad_times(&frames);
    let (lost, broken) = rad_intervals(&rad);
    assert!(broken.is_empty(), "OPTICAL_FLOW_RAD: {broken:?}");
    let c = cadence(&usec(&sched), 10_000.0, &lost);
    let stalls = Stalls::from_summary(&summary);
    assert!(
        c.span_s >= 8.0 && c.kept_schedule(100.0, &stalls),
        "{c:?} {stalls:?}"
    );
    // The board streams for 3 s, goes away for 1 s, comes back: find when the quality first
    // became valid, when it fell to 0 (after the estimate aged out) and when it came back.
    let t_valid = flow
        .iter()
        .find(|f| f.2 > 0)
        .map(t)
        .expect("quality never > 0");
    // The board's absence: the first run of quality 0 lasting ≥ 0.4 s after that, starting with a
    // message that reached the reader on time (≤ 50 ms late). Short drops at the scenario's own
    // hard moments do not count, nor does a bridge descheduled for a while: the slots it missed
    // carry an estimate aged by the stall (quality 0 after 0.25 s, see below), all sent late.
    let late = lateness(&sched);
    let zero_run = |from: f64| {
        (0..flow.len())
            .find(|&i| {
                let s = t(&flow[i]);
                s > from
                    && late[i] <= 0.05
                    && flow[i..]
                        .iter()
                        .take_while(|g| t(g) < s + 0.4)
                        .all(|g| g.2 == 0)
            })
            .map(|i| t(&flow[i]))
    };
    let t_off = zero_run(t_valid).expect("quality never fell");
    let t_on = flow
        .iter()
        .find(|f| t(f) > t_off && f.2 > 0)
        .map(t)
        .expect("quality never came back");
    // The board streams `paper-steps` (25 °/s first) for 3 s. Its first valid message comes from
    // the slow method (raw pixels) ≈ 0.06 s after it starts when that reads the 25 °/s within its
    // 30 °/s range, else from time of travel once its history is full (≈ 0.6 s); the estimate
    // ages out 0.25 s after the board left: it falls 2.65–3.2 s after it first became valid
    // (2.67 and 3.19 s seen on an idle machine). ±0.4 s: either moment can be late by a board or
    // a bridge descheduled for a few 0.1 s on a loaded machine (stalls of 0.3 s and more seen
    // under stress-ng).
    assert!(
        (2.25..3.6).contains(&(t_off - t_valid)),
        "valid at {t_valid} s, fell at {t_off} s"
    );
    // Away 1 s, then the band-pass and the cross-correlation history refill (≈0.6 s).
    assert!((0.6..2.5).contains(&(t_on - t_off)), "{t_off} → {t_on}");
    // While the board is away the bridge goes on sending: at the rate, in schedule time, and on
    // time in wall time — half of these messages reached the reader within 50 ms of their schedule
    // time. A reader or a bridge descheduled now and then delays a few of them; a bridge that
    // stopped while the port was gone and caught up afterwards would delay most of them by a large
    // part of the 1 s absence.
    let away: Vec<u64> = flow
        .iter()
        .filter(|f| (t_off..t_on).contains(&t(f)))
        .map(|f| f.1)
        .collect();
    let ca = cadence(&away, 10_000.0, &lost);
    assert!(
        ca.kept_schedule(100.0, &stalls),
        "while away: {ca:?} {stalls:?}"
    );
    let late_away: Vec<f64> = flow
        .iter()
        .zip(&late)
        .filter(|(f, _)| (t_off..t_on).contains(&t(f)))
        .map(|(_, l)| *l)
        .collect();
    let m = median(late_away.clone());
    assert!(m < 0.05, "while away, median lateness {m} s: {late_away:?}");
    // Validity while the board is connected, in windows clear of the moments above: from 0.3 s
    // after the estimate became valid (as the old 1.5 s did on an idle machine) to 0.6 s before it
    // fell (the board left ≈ 0.25 s before; 0.35 s more because a board descheduled just before it
    // leaves lets the estimate age out early by the length of that stall, a few 0.1 s under
    // load); after the reconnection from 0.2 s to 2 s (it leaves again
    // ≈ 2.4 s after, the board repeating its cycle). A process descheduled for a moment is not the
    // board going away, but the estimate cannot tell: samples the bridge reads late are stamped
    // when read, so the slots it emits late (catching up after being descheduled) carry an estimate
    // aged by the stall (quality 0 after 0.25 s). Messages that reached the reader > 50 ms late,
    // and the 0.1 s after each, are therefore left out (and counted; ≥ 0.5 s of messages must be
    // left to judge); of the rest > 90 % must be valid (corrupt frames are dropped and the gap
    // interpolated: they must not cost validity).
    let stalled: Vec<f64> = flow
        .iter()
        .zip(&late)
        .filter(|(_, l)| **l > 0.05)
        .map(|(f, _)| t(f))
        .collect();
    let q = |a: f64, b: f64| -> (Vec<u8>, usize) {
        let w: Vec<&(f64, u64, u8)> = flow.iter().filter(|f| (a..b).contains(&t(f))).collect();
        let kept: Vec<u8> = w
            .iter()
            .filter(|f| !stalled.iter().any(|s| (*s..*s + 0.1).contains(&t(f))))
            .map(|f| f.2)
            .collect();
        let left_out = w.len() - kept.len();
        (kept, left_out)
    };
    let good = |v: &[u8]| v.iter().filter(|&&x| x > 0).count() as f64 / v.len().max(1) as f64;
    assert!(
        t(&flow[flow.len() - 1]) >= t_on + 2.0,
        "stream ends at {} s, before {t_on} + 2 s",
        t(&flow[flow.len() - 1])
    );
    for (what, a, b) in [
        ("before", t_valid + 0.3, t_off - 0.6),
        ("after", t_on + 0.2, t_on + 2.0),
    ] {
        let (v, left_out) = q(a, b);
        assert!(
            good(&v) > 0.9 && v.len() >= 50,
            "{what} ({a:.2}–{b:.2} s, {left_out} late messages left out): {v:?}"
        );
    }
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

/// A service that waits for its devices: `--source serial:PATH` whose device is not there at
/// start (a sensor that enumerates after the companion computer boots) is waited for — logged
/// once, opened when it appears, its samples measured — while `--fail-fast` exits at once with
/// the path named.
#[test]
fn a_serial_source_missing_at_start_is_waited_for_unless_fail_fast() {
    let dir = tmp("late-device");
    std::fs::create_dir_all(&dir).unwrap();
    let dev = dir.join("board");
    let _ = std::fs::remove_file(&dev);
    let out = dir.join("out.bin");
    let mut tf = totflow()
        .arg("--source")
        .arg(format!("serial:{}:921600", dev.display()))
        .arg("--out")
        .arg(format!("file:{}", out.display()))
        .args(["--duration", "9"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        tf.try_wait().unwrap().is_none(),
        "totflow exited while its device was missing"
    );
    // The device appears: a virtual board's pty, linked at the path totflow was given.
    let mut board = hil()
        .args(["board", "--scenario", "reverse", "--port", "pty"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (pty, _keep) = wait_line(&mut board, "PTY");
    std::os::unix::fs::symlink(&pty, &dev).unwrap();
    let res = tf.wait_with_output().unwrap();
    let _ = board.kill();
    let _ = board.wait();
    let stderr = String::from_utf8_lossy(&res.stderr);
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(res.status.success(), "{stderr}\n{stdout}");
    assert_eq!(
        stderr.matches("waiting for the device").count(),
        1,
        "logged once: {stderr}"
    );
    assert!(stderr.contains("appeared and opened"), "{stderr}");
    let samples: u64 = stdout
        .lines()
        .find_map(|l| l.trim().strip_prefix("samples in"))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(0);
    // The board streams 500 Hz from ≈ 1.5 s; the device is tried with backoff (≤ 2 s apart).
    assert!(samples > 1000, "{samples} samples\n{stdout}");
    let frames = decode_v2(&std::fs::read(&out).unwrap()).0;
    assert!(
        optical_flows(&frames).iter().any(|f| f.quality > 0),
        "no valid flow once the device appeared"
    );

    // --fail-fast: the missing device is an error naming it, at once.
    let t0 = Instant::now();
    let res = totflow()
        .arg("--source")
        .arg(format!("serial:{}:921600", dir.join("never").display()))
        .args(["--out", "file:/dev/null", "--fail-fast"])
        .output()
        .unwrap();
    assert_eq!(res.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&res.stderr).contains("never"),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    assert!(t0.elapsed() < Duration::from_secs(5));
}
