//! Open-loop acceptance by a real PX4 (SITL with its SIH physics, `../shared/tools/px4`): `totflow`
//! streams a constant 100 °/s replay as `OPTICAL_FLOW_RAD` to PX4's onboard MAVLink port, and
//! PX4's own state says what it made of it — read with its `listener` client:
//! `sensor_optical_flow` (what its MAVLink receiver took: the flow integral, the interval, the
//! quality), `estimator_status_flags` (`cs_opt_flow`: EKF2 fuses optical flow; `fs_bad_optflow_*`,
//! `reject_optflow_*`; the `innovation_fault_status_changes` counter, which moves whenever a
//! rejection starts or ends) and `estimator_aid_src_optical_flow` (`fused`, `innovation_rejected`).
//! GPS is off (`SENS_EN_GPSSIM 0`, `EKF2_GPS_CTRL 0`, given as `PX4_PARAM_*` environment, which
//! its startup script applies): with GPS, a vehicle at rest and a flow saying it moves contradict
//! each other and EKF2 rightly rejects the flow.
//!
//! Needs the PX4 tree (`$PX4_SITL`, else `../shared/tools/px4` beside the checkout, as CI has it)
//! and root for the private network namespace PX4 runs in (it binds UDP ports on every interface);
//! without them the test says so and skips. One PX4 instance 0 per machine (its `/tmp/px4_lock-0`):
//! the test takes a lock file of its own for the whole run.

mod common;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// PX4's module commands (`px4-listener`, `px4-param`, …) are links to the one `px4` binary,
/// which dispatches on its name; a tree copied without links has 3-byte files saying "px4"
/// instead. Build a `bin/` of real links in `work`.
fn module_links(px4: &Path, work: &Path) -> PathBuf {
    let bin = work.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let main = px4.join("bin/px4").canonicalize().unwrap();
    for e in std::fs::read_dir(px4.join("bin")).unwrap() {
        let e = e.unwrap();
        let name = e.file_name();
        let target = if name == "px4" {
            main.clone()
        } else {
            let p = e.path();
            let text = std::fs::read(&p).unwrap_or_default();
            if text.len() < 16 && String::from_utf8_lossy(&text).trim() == "px4" {
                main.clone()
            } else {
                p.canonicalize().unwrap_or(p)
            }
        };
        std::os::unix::fs::symlink(&target, bin.join(&name)).unwrap();
    }
    bin
}

/// Everything the run started, undone on drop (also when an assertion fails).
struct Run {
    netns: String,
    bin: PathBuf,
    px4: Option<Child>,
    totflow: Option<Child>,
    board: Option<Child>,
    _lock: std::fs::File,
}

impl Drop for Run {
    fn drop(&mut self) {
        for c in [self.totflow.take(), self.board.take()]
            .into_iter()
            .flatten()
        {
            let mut c = c;
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = Command::new(self.bin.join("px4-shutdown"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        if let Some(mut c) = self.px4.take() {
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(5) {
                if c.try_wait().ok().flatten().is_some() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = Command::new("ip")
            .args(["netns", "del", &self.netns])
            .status();
    }
}

/// One `listener TOPIC -n 1` print, as `field → value` text.
fn listen(bin: &Path, topic: &str) -> Vec<(String, String)> {
    let out = Command::new(bin.join("px4-listener"))
        .args([topic, "-n", "1"])
        .output()
        .expect("px4-listener runs");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let (k, v) = l.trim().split_once(": ")?;
            Some((k.trim().to_string(), v.trim().to_string()))
        })
        .collect()
}

fn field<'a>(f: &'a [(String, String)], name: &str) -> Option<&'a str> {
    f.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
}

fn flag(f: &[(String, String)], name: &str) -> Option<bool> {
    field(f, name).map(|v| v == "True")
}

/// `[a, b]` → (a, b).
fn pair(v: &str) -> Option<(f64, f64)> {
    let (a, b) = v.trim_matches(|c| c == '[' || c == ']').split_once(',')?;
    Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
}

/// One poll of PX4's state.
struct Poll {
    t: Duration,
    flags: Vec<(String, String)>,
    sensor: Vec<(String, String)>,
    aid: Vec<(String, String)>,
}

/// Streams `replay` from `totflow` (in the namespace) to PX4's onboard port for `secs`, polling
/// PX4 every 250 ms; `t` counts from the start of `totflow`.
fn stream(
    run: &mut Run,
    work: &Path,
    replay: &Path,
    secs: u64,
    name: &str,
    at: Option<(Duration, &mut dyn FnMut())>,
) -> Vec<Poll> {
    let source = format!("replay:{}", replay.display());
    stream_from(run, work, &source, secs, name, at, None)
}

/// [`stream`] from any `--source`; with `board`, `source` is `pty` and this board (its
/// `totflow-hil board` arguments after `--port PATH`) streams into it, started once the pty is
/// there.
fn stream_from(
    run: &mut Run,
    work: &Path,
    source: &str,
    secs: u64,
    name: &str,
    mut at: Option<(Duration, &mut dyn FnMut())>,
    board: Option<&[&str]>,
) -> Vec<Poll> {
    let log = std::fs::File::create(work.join(format!("totflow-{name}.log"))).unwrap();
    let mut child = Command::new("ip")
        .args(["netns", "exec", &run.netns])
        .arg(env!("CARGO_BIN_EXE_totflow"))
        .args(["--source", source])
        .args([
            "--out",
            "udpout:127.0.0.1:14580",
            "--out",
            "udpin:127.0.0.1:14600",
            "--messages",
            "flow_rad,heartbeat",
        ])
        .stdin(Stdio::null())
        .stdout(if board.is_some() {
            Stdio::piped()
        } else {
            log.try_clone().unwrap().into()
        })
        .stderr(log.try_clone().unwrap())
        .spawn()
        .expect("totflow starts");
    if let Some(args) = board {
        // `SOURCE PTY /dev/pts/N` first; the rest of stdout (the summary) goes to the log.
        let mut rd = std::io::BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        let pty = loop {
            line.clear();
            assert!(
                std::io::BufRead::read_line(&mut rd, &mut line).unwrap() > 0,
                "no SOURCE PTY line"
            );
            if let Some(p) = line.trim().strip_prefix("SOURCE PTY") {
                break p.trim().to_string();
            }
        };
        let mut logw = log.try_clone().unwrap();
        std::thread::spawn(move || std::io::copy(&mut rd, &mut logw));
        let blog = std::fs::File::create(work.join(format!("board-{name}.log"))).unwrap();
        run.board = Some(
            Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
                .args(["board", "--port", &pty])
                .args(args)
                .stdin(Stdio::null())
                .stdout(blog.try_clone().unwrap())
                .stderr(blog)
                .spawn()
                .expect("the board starts"),
        );
    }
    run.totflow = Some(child);
    let start = Instant::now();
    let mut polls = Vec::new();
    while start.elapsed() < Duration::from_secs(secs) {
        std::thread::sleep(Duration::from_millis(250));
        if let Some((when, f)) = at.as_mut()
            && start.elapsed() >= *when
        {
            f();
            at = None;
        }
        polls.push(Poll {
            t: start.elapsed(),
            flags: listen(&run.bin, "estimator_status_flags"),
            sensor: listen(&run.bin, "sensor_optical_flow"),
            aid: listen(&run.bin, "estimator_aid_src_optical_flow"),
        });
    }
    for c in [run.totflow.take(), run.board.take()].into_iter().flatten() {
        let mut c = c;
        let _ = c.kill();
        let _ = c.wait();
    }
    polls
}

/// The longest integration interval PX4 may take from us at 100 Hz, µs: 10 ms, or one message
/// stretched over a stall of the busy 2-core machine (the schedule keeps its grid, so the next one
/// is shorter; the median is checked at 10 ms, and at most a tenth may pass 15 ms). A full loaded suite once measured 30.4 ms, over
/// the 30 ms this was; a stream that stopped while the board was away would show its 2 s.
const MAX_INTERVAL_US: f64 = 60_000.0;

/// A ground station's SET_MESSAGE_INTERVAL(OPTICAL_FLOW_RAD, 20 000 µs) to totflow (sysid 1,
/// compid 192) on its udpin output; prints the COMMAND_ACK's command and result.
const SET_INTERVAL_PY: &str = r#"
from pymavlink import mavutil
m = mavutil.mavlink_connection("udpout:127.0.0.1:14600", source_system=255, source_component=190)
m.mav.heartbeat_send(6, 8, 0, 0, 0)
m.mav.command_long_send(1, 192, 511, 0, 106, 20000, 0, 0, 0, 0, 0)
a = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
print("ACK", a.command, a.result) if a else print("no ACK")
"#;

/// Simulates `scenario` into `work/NAME.csv`.
fn replay(work: &Path, scenario: &str, secs: &str) -> PathBuf {
    let path = work.join(format!("{scenario}.csv"));
    let sim = Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
        .args(["sim", "--scenario", scenario, "--duration", secs, "--out"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(sim.status.success(), "{sim:?}");
    path
}

#[test]
fn px4_ekf2_fuses_totflow_optical_flow_rad() {
    let Some(px4) = common::px4_tree_or_skip() else {
        return;
    };
    let lock = std::fs::File::create(std::env::temp_dir().join("totflow-px4-instance0.lock"))
        .expect("lock file");
    lock.lock().expect("lock");
    let work = std::env::temp_dir().join(format!("totflow-px4-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&work);
    std::fs::create_dir_all(&work).unwrap();
    let bin = module_links(&px4, &work);
    let netns = format!("tfpx4{}", std::process::id());
    let mut run = Run {
        netns: netns.clone(),
        bin: bin.clone(),
        px4: None,
        totflow: None,
        board: None,
        _lock: lock,
    };
    assert!(
        Command::new("ip")
            .args(["netns", "add", &netns])
            .status()
            .unwrap()
            .success()
    );
    assert!(
        Command::new("ip")
            .args(["netns", "exec", &netns, "ip", "link", "set", "lo", "up"])
            .status()
            .unwrap()
            .success()
    );

    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let log = std::fs::File::create(work.join("px4.log")).unwrap();
    run.px4 = Some(
        Command::new("ip")
            .args(["netns", "exec", &netns, "env"])
            .arg("HEADLESS=1")
            .arg("PX4_SIM_MODEL=sihsim_quadx")
            .arg("PX4_SIMULATOR=sihsim")
            .arg("PX4_PARAM_SENS_EN_GPSSIM=0")
            .arg("PX4_PARAM_EKF2_GPS_CTRL=0")
            .arg(format!("PATH={path}"))
            .arg(bin.join("px4"))
            .arg("-d")
            .arg(px4.join("etc"))
            .arg("-w")
            .arg(&work)
            .current_dir(&work)
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .expect("px4 starts"),
    );
    let px4_log = || {
        let mut s = String::new();
        if let Ok(mut f) = std::fs::File::open(work.join("px4.log")) {
            let _ = f.read_to_string(&mut s);
        }
        s
    };
    // Up: its startup script has run and EKF2 has aligned its tilt.
    let t0 = Instant::now();
    loop {
        let started = px4_log().contains("Startup script returned successfully");
        if started && flag(&listen(&bin, "estimator_status_flags"), "cs_tilt_align") == Some(true) {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(90),
            "PX4 did not come up in 90 s:\n{}",
            px4_log()
        );
        std::thread::sleep(Duration::from_millis(500));
    }

    let still = replay(&work, "still", "40");
    let constant = replay(&work, "constant", "20");

    // 1. The vehicle at rest over a textured floor sees no motion: our flow is ≈ 0 with a
    //    quality > 0 (the slow method). EKF2 must take it up and keep fusing it, unrejected.
    let polls = stream(&mut run, &work, &still, 35, "still", None);
    let fusing = |p: &Poll| flag(&p.flags, "cs_opt_flow") == Some(true);
    let fa = polls
        .iter()
        .find(|p| fusing(p))
        .map(|p| p.t)
        .unwrap_or_else(|| {
            panic!(
                "EKF2 never fused our flow (cs_opt_flow stayed False)\npx4:\n{}",
                px4_log()
            )
        });
    assert!(fa <= Duration::from_secs(5), "fusing only after {fa:?}");
    let settled: Vec<&Poll> = polls
        .iter()
        .filter(|p| p.t >= fa + Duration::from_secs(2))
        .collect();
    assert!(settled.len() >= 80, "{} polls", settled.len());
    let stopped: Vec<Duration> = settled.iter().filter(|p| !fusing(p)).map(|p| p.t).collect();
    assert!(stopped.is_empty(), "stopped fusing at {stopped:?}");
    let mut seen = Vec::new();
    for p in &settled {
        for name in [
            "fs_bad_optflow_x",
            "fs_bad_optflow_y",
            "reject_optflow_x",
            "reject_optflow_y",
        ] {
            if flag(&p.flags, name) == Some(true) {
                seen.push(format!("{name} at {:?}", p.t));
            }
        }
        if flag(&p.aid, "innovation_rejected") == Some(true) {
            seen.push(format!("innovation_rejected at {:?}", p.t));
        }
    }
    assert!(seen.is_empty(), "{seen:?}");
    // A rejection shorter than a poll still moves EKF2's counter of innovation fault changes.
    let changes = |p: &Poll| {
        field(&p.flags, "innovation_fault_status_changes").and_then(|v| v.parse::<u64>().ok())
    };
    let (c0, c1) = (
        settled.first().and_then(|p| changes(p)),
        settled.last().and_then(|p| changes(p)),
    );
    assert_eq!(
        c0, c1,
        "EKF2's innovation fault status changed while it fused our flow"
    );
    // It keeps fusing: its last fusion of our flow is recent at every poll.
    let mut worst_us = 0u64;
    for p in &settled {
        if let (Some(ts), Some(lf)) = (
            field(&p.aid, "timestamp").and_then(|v| v.split(' ').next()?.parse::<u64>().ok()),
            field(&p.aid, "time_last_fuse").and_then(|v| v.parse::<u64>().ok()),
        ) {
            worst_us = worst_us.max(ts.saturating_sub(lf));
        }
    }
    assert!(
        worst_us <= 500_000,
        "EKF2 went {worst_us} µs without fusing our flow"
    );

    // 2. A constant 100 °/s: what PX4's MAVLink receiver takes of it — the rate, the interval,
    //    the quality, the device. (EKF2's view of it is not asserted: a vehicle at rest whose
    //    flow says it moves contradicts EKF2's own at-rest detection, and it rejects and stops
    //    fusing for seconds at a time — measured; only a vehicle in the air can check that,
    //    the closed loop.)
    // At 8 s a ground station on our second output (udpin, in the namespace: pymavlink) sets
    // OPTICAL_FLOW_RAD to 50 Hz with SET_MESSAGE_INTERVAL: PX4 must then take 20 ms intervals.
    let netns = run.netns.clone();
    let mut acked = String::new();
    let mut set_50hz = || {
        let py = common::python();
        let out = Command::new("ip")
            .args(["netns", "exec", &netns])
            .arg(&py)
            .arg("-c")
            .arg(SET_INTERVAL_PY)
            .output()
            .expect("python runs");
        acked = String::from_utf8_lossy(&out.stdout).trim().to_string();
    };
    let polls = stream(
        &mut run,
        &work,
        &constant,
        16,
        "constant",
        Some((Duration::from_secs(8), &mut set_50hz)),
    );
    assert!(
        acked.contains("ACK 511 0"),
        "SET_MESSAGE_INTERVAL not accepted: {acked:?}"
    );
    let at_50hz: Vec<f64> = polls
        .iter()
        .filter(|p| p.t >= Duration::from_secs(10))
        .filter_map(|p| {
            field(&p.sensor, "integration_timespan_us").and_then(|v| v.parse::<f64>().ok())
        })
        .collect();
    assert!(at_50hz.len() >= 15, "{at_50hz:?}");
    let mut sorted = at_50hz.clone();
    sorted.sort_by(f64::total_cmp);
    assert!(
        (sorted[sorted.len() / 2] - 20_000.0).abs() <= 1.0,
        "after SET_MESSAGE_INTERVAL 50 Hz PX4 took {at_50hz:?}"
    );
    let steady: Vec<&Poll> = polls
        .iter()
        .filter(|p| p.t >= Duration::from_secs(2) && p.t < Duration::from_secs(8))
        .collect();
    let mut rates = Vec::new();
    let mut intervals = Vec::new();
    for p in &steady {
        let (Some((_, y)), Some(dt)) = (
            field(&p.sensor, "pixel_flow").and_then(pair),
            field(&p.sensor, "integration_timespan_us").and_then(|v| v.parse::<f64>().ok()),
        ) else {
            panic!("no sensor_optical_flow at {:?}: {:?}", p.t, p.sensor);
        };
        // Our 100 Hz: the intervals PX4 took are ours (10 ms; one stretched over a stall of a
        // busy machine and the next one shorter, as the schedule keeps its grid): the median is
        // 10 ms and at most a tenth are longer than 15 ms (PX4 merging ours would fail both).
        assert!(
            (1_000.0..=MAX_INTERVAL_US).contains(&dt),
            "interval {dt} µs at {:?}",
            p.t
        );
        intervals.push(dt);
        rates.push(y / (dt * 1e-6));
        let q: u32 = field(&p.sensor, "quality")
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
        assert!(q > 0, "quality 0 at {:?}", p.t);
        assert!(
            field(&p.sensor, "device_id").is_some_and(|d| d.contains("MAVLINK")),
            "{:?}",
            p.sensor
        );
    }
    assert!(rates.len() >= 20, "{} polls", rates.len());
    intervals.sort_by(f64::total_cmp);
    let med_dt = intervals[intervals.len() / 2];
    assert!((med_dt - 10_000.0).abs() <= 1.0, "{intervals:?}");
    let long = intervals.iter().filter(|&&dt| dt > 15_000.0).count();
    assert!(long * 10 <= intervals.len(), "{intervals:?}");
    // Our 100 °/s along the sensor's x is body flow_y = −1.745 rad/s; PX4's pixel_flow carries
    // our integrated_x/y as sent: within 1 % (median of the polls).
    rates.sort_by(f64::total_cmp);
    let med = rates[rates.len() / 2];
    let truth = -100f64.to_radians();
    assert!(
        (med - truth).abs() <= 0.01 * truth.abs(),
        "PX4's flow rate {med} rad/s against {truth}: {rates:?}"
    );

    // 3. A sensor board on a pty (the `still` floor at 1 kHz), unplugged at 8 s for 2 s, then
    //    back. While it is away we keep sending at the rate with quality 0: PX4's receiver
    //    takes every interval (10 ms, contiguous), no `fs_bad_optflow_*`; EKF2 fuses our flow
    //    again within 5 s of the board's return.
    let board_args = [
        "--scenario",
        "still",
        "--duration",
        "30",
        "--disconnect-after",
        "8",
        "--reconnect-after",
        "2",
    ];
    let polls = stream_from(&mut run, &work, "pty", 22, "board", None, Some(&board_args));
    let q = |p: &Poll| -> u32 {
        field(&p.sensor, "quality")
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    let first_valid = polls.iter().position(|p| q(p) > 0).expect("never valid");
    // The absence: from 6 s on (the board leaves 8 s after it starts), the first run of quality 0
    // lasting ≥ 0.75 s (three polls) — not a start-up dip.
    let away = (first_valid..polls.len().saturating_sub(3))
        .find(|&i| {
            polls[i].t >= Duration::from_secs(6) && polls[i..i + 4].iter().all(|p| q(p) == 0)
        })
        .expect("quality never fell while the board was away");
    let back = polls[away..]
        .iter()
        .position(|p| q(p) > 0)
        .map(|i| away + i)
        .expect("quality never came back with the board");
    let (t_away, t_back) = (polls[away].t, polls[back].t);
    // Away ≈ 2 s (the board's), seen through 250 ms polls and the estimate's 0.25 s ageing. The
    // quality fell between polls `away − 1` and `away` and came back between `back − 1` and
    // `back`: on a busy machine one `listener` call can take a second, so the gap is bounded from
    // both sides by the polls around it (the latest fall to the earliest return is at most
    // 3.5 s; the earliest fall to the latest return at least 1 s), not by one late poll's time.
    let shortest = polls[back - 1].t.saturating_sub(t_away);
    let longest = t_back.saturating_sub(polls[away.saturating_sub(1)].t);
    assert!(
        longest >= Duration::from_millis(1000) && shortest <= Duration::from_millis(3500),
        "away {t_away:?} → back {t_back:?} (polls {:?} and {:?} before them)",
        polls[away.saturating_sub(1)].t,
        polls[back - 1].t
    );
    let mut dts = Vec::new();
    for p in &polls[first_valid..] {
        if let Some(dt) =
            field(&p.sensor, "integration_timespan_us").and_then(|v| v.parse::<f64>().ok())
        {
            assert!(
                (1_000.0..=MAX_INTERVAL_US).contains(&dt),
                "interval {dt} µs at {:?}",
                p.t
            );
            dts.push(dt);
        }
        for name in ["fs_bad_optflow_x", "fs_bad_optflow_y"] {
            assert_ne!(flag(&p.flags, name), Some(true), "{name} at {:?}", p.t);
        }
    }
    dts.sort_by(f64::total_cmp);
    assert!((dts[dts.len() / 2] - 10_000.0).abs() <= 1.0, "{dts:?}");
    let long = dts.iter().filter(|&&dt| dt > 15_000.0).count();
    assert!(long * 10 <= dts.len(), "{dts:?}");
    let refuse = polls[back..]
        .iter()
        .find(|p| fusing(p))
        .map(|p| p.t - t_back)
        .unwrap_or_else(|| panic!("EKF2 did not fuse our flow again after the board came back"));
    assert!(
        refuse <= Duration::from_secs(5),
        "fusing again {refuse:?} after the return"
    );
    let not_fusing_away = polls[away..back].iter().filter(|p| !fusing(p)).count();
    eprintln!(
        "PX4, board unplugged 2 s: quality 0 from {t_away:?} to {t_back:?} (polls), every interval {} µs (median), cs_opt_flow false in {not_fusing_away} of {} polls while away, fusing {refuse:?} after quality came back",
        dts[dts.len() / 2],
        back - away
    );
    eprintln!(
        "PX4: EKF2 fusing our flow {fa:?} after our first message, {} polls over {:?} fusing with no rejection (longest without fusing it {worst_us} µs); flow rate {med:.4} rad/s (truth {truth:.4}), median interval {med_dt} µs, then {} µs after SET_MESSAGE_INTERVAL 50 Hz",
        settled.len(),
        settled
            .last()
            .map(|p| p.t - settled[0].t)
            .unwrap_or_default(),
        sorted[sorted.len() / 2]
    );
    drop(run);
}
