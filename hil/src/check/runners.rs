//! The two ways of running the chain for one scenario, each giving the truth and the decoded
//! outputs ([`Run`]):
//! - [`run_fast`]: replay file → `totflow --speed max --out file:` → the file decoded;
//! - [`run_rig_fast`]: the same for a rig scenario, one replay file and one `--source` per retina,
//!   `--mount-yaw` the rig's yaws (rig scenarios have no real-time run);
//! - [`run_realtime`]: the virtual board → the bridge's source pty → `totflow` → its output pty (and
//!   UDP), read in threads with each chunk stamped on arrival.
//!
//! What the runners must not do: judge. They decode and stamp; the wire times, the placement on the
//! truth's axis and the statistics are [`super::decode`]'s and [`super::stats`]'s.

use std::fs::File;
use std::io::{self, BufWriter, Read};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use super::decode::{Decoded, V2Frames, collect, read_v2_frames};
use super::process::{Reaper, line_reader, run_to_end, wait_prefix};
use super::scenarios::RigCheck;
use super::tolerances::{BridgeStalls, RATE_HZ, Spec};
use super::truth::{RigTruthSeries, TruthSeries, simulate_rig_truth, simulate_truth};
use super::{CheckError, CheckOptions, io_err};
use crate::board::{self, Board, BoardFaults, BoardPort};
use crate::replay::ReplayWriter;
use crate::scenario::{Scenario, SimOptions};

/// What one run of the chain gave.
pub(super) struct Run {
    pub truth: TruthSeries,
    /// (name, messages) per output; the first is the primary one.
    pub outputs: Vec<(String, Decoded)>,
    pub notes: Vec<String>,
    /// The bridge's stalls (real time; zero in fast runs).
    pub stalls: BridgeStalls,
}

/// Creates the replay file `path` with `comments` and no extra columns.
fn create_replay(
    path: &Path,
    comments: &[String],
) -> Result<ReplayWriter<BufWriter<File>>, CheckError> {
    ReplayWriter::create(path, comments, &[]).map_err(|e| CheckError::Io {
        what: format!("creating {}", path.display()),
        source: io::Error::other(e.to_string()),
    })
}

/// Undecodable stretches of bytes that hold whole frames from their first byte to their last
/// (a file the bridge wrote, a datagram): a partial frame at either end counts too.
fn bad_in_whole_frames(f: &V2Frames) -> usize {
    f.undecodable + usize::from(f.leading > 0) + usize::from(f.trailing > 0)
}

/// Runs the bridge (`cmd`, whose output is `--out file:OUT`) to its end and decodes `out`; its
/// stdout lines and the messages (message times are sample time).
fn run_to_file(
    cmd: &mut Command,
    bin: &str,
    out: &Path,
) -> Result<(Vec<String>, Decoded), CheckError> {
    // Generous: the whole paper-sine takes about a second.
    let stdout = run_to_end(cmd, bin, Duration::from_secs(300))?;
    let bytes = std::fs::read(out).map_err(io_err(format!("reading {}", out.display())))?;
    let f = read_v2_frames(&bytes);
    // A file the bridge wrote holds whole frames from its first byte to its last.
    let bad = bad_in_whole_frames(&f);
    Ok((
        stdout,
        collect(f.frames.into_iter().map(|x| (None, x.msg)), bad),
    ))
}

/// Fast mode: the scenario into a replay file, `totflow --speed max` over it into a raw MAVLink
/// file, the file decoded. Message times are sample time.
pub(super) fn run_fast(
    scenario: &Scenario,
    opts: &SimOptions,
    o: &CheckOptions,
    work: &Path,
) -> Result<Run, CheckError> {
    let replay = work.join(format!("{}.csv", scenario.name));
    let out = work.join(format!("{}.mavlink", scenario.name));
    let comments = vec![format!(
        "totflow-hil check: scenario={} seed={}",
        scenario.name, opts.seed
    )];
    let mut w = if o.gyro {
        ReplayWriter::create(&replay, &comments, &["gyro_y_dps"]).map_err(|e| CheckError::Io {
            what: format!("creating {}", replay.display()),
            source: io::Error::other(e.to_string()),
        })?
    } else {
        create_replay(&replay, &comments)?
    };
    let truth = simulate_truth(scenario, opts, Some(&mut w), o.gyro)?;
    w.finish()
        .map_err(io_err(format!("writing {}", replay.display())))?;
    let bin = o.totflow_bin.display().to_string();
    let mut cmd = Command::new(&o.totflow_bin);
    cmd.arg("--source")
        .arg(format!("replay:{}", replay.display()))
        .args(["--speed", "max", "--method", &o.method])
        .args(["--rate", &format!("{RATE_HZ}")])
        .arg("--out")
        .arg(format!("file:{}", out.display()))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let (stdout, decoded) = run_to_file(&mut cmd, &bin, &out)?;
    let notes = stdout
        .iter()
        .filter(|l| l.contains("achieved flow rate"))
        .map(|l| format!("bridge: {}", l.trim()))
        .collect();
    Ok(Run {
        truth,
        outputs: vec![("file".into(), decoded)],
        notes,
        stalls: BridgeStalls::default(),
    })
}

/// What one fast run of a rig scenario gave.
pub(super) struct RigRun {
    pub truth: RigTruthSeries,
    /// The `file:` output.
    pub decoded: Decoded,
    /// The bridge's summary lines worth keeping, and how the run was set up.
    pub notes: Vec<String>,
}

/// True when `totflow --help` lists `--lms` (`spec/two-axis.md`: `--lms hex` adds the diagonal
/// LMSs; a bridge without the option runs its rows only).
fn bridge_has_lms_option(bin: &Path) -> bool {
    Command::new(bin)
        .arg("--help")
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).contains("--lms"))
}

/// Fast mode for a rig scenario: one replay file per retina of the scenario's default rig (the
/// same files `totflow-hil sim --scenario NAME --out a.csv --out b.csv` writes), `totflow` with one
/// `--source replay:FILE` per retina and `--mount-yaw` the rig's yaws, `--speed max` into a raw
/// MAVLink file, the file decoded. `hex-*` scenarios get `--lms hex` when the bridge has it.
pub(super) fn run_rig_fast(
    rc: &RigCheck,
    opts: &SimOptions,
    o: &CheckOptions,
    work: &Path,
) -> Result<RigRun, CheckError> {
    let yaws = rc.mount_yaws_deg();
    let sim = rc.simulator(opts)?;
    let mut files = Vec::with_capacity(yaws.len());
    let mut writers = Vec::with_capacity(yaws.len());
    for (i, yaw) in yaws.iter().enumerate() {
        let path = work.join(format!("{}-{i}.csv", rc.name));
        let comments = vec![format!(
            "totflow-hil check: scenario={} seed={} retina {i} of {}: mount_yaw_deg={yaw}",
            rc.name,
            opts.seed,
            yaws.len()
        )];
        let extra: &[&str] = if o.gyro {
            &["gyro_x_dps", "gyro_y_dps"]
        } else {
            &[]
        };
        let w = ReplayWriter::create(&path, &comments, extra).map_err(|e| CheckError::Io {
            what: format!("creating {}", path.display()),
            source: io::Error::other(e.to_string()),
        })?;
        files.push(path);
        writers.push(w);
    }
    let truth = simulate_rig_truth(sim, &mut writers, o.gyro)?;
    for (w, path) in writers.into_iter().zip(&files) {
        w.finish()
            .map_err(io_err(format!("writing {}", path.display())))?;
    }
    let out = work.join(format!("{}.mavlink", rc.name));
    let yaw_list = yaws
        .iter()
        .map(|y| format!("{y}"))
        .collect::<Vec<_>>()
        .join(",");
    let bin = o.totflow_bin.display().to_string();
    let mut cmd = Command::new(&o.totflow_bin);
    for f in &files {
        cmd.arg("--source").arg(format!("replay:{}", f.display()));
    }
    cmd.args(["--mount-yaw", &yaw_list])
        .args(["--speed", "max", "--method", &o.method])
        .args(["--rate", &format!("{RATE_HZ}")]);
    let mut notes = vec![format!(
        "run: {} retina(s) at mount yaw {yaw_list}, {:.1} s at {} Hz, base light {:e}…{:e} W/cm²",
        yaws.len(),
        truth.duration_s(),
        1.0 / truth.dt,
        truth.irradiance_w_cm2.0,
        truth.irradiance_w_cm2.1
    )];
    if rc.is_hex() {
        if bridge_has_lms_option(&o.totflow_bin) {
            cmd.args(["--lms", "hex"]);
            notes.push("bridge: --lms hex".into());
        } else {
            notes.push(
                "bridge: no --lms option, run with its default LMS set (the rows only)".into(),
            );
        }
    }
    cmd.arg("--out")
        .arg(format!("file:{}", out.display()))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let (stdout, decoded) = run_to_file(&mut cmd, &bin, &out)?;
    notes.extend(
        stdout
            .iter()
            .filter(|l| l.contains("achieved flow rate") || l.contains("slow method"))
            .map(|l| format!("bridge: {}", l.trim())),
    );
    Ok(RigRun {
        truth,
        decoded,
        notes,
    })
}

/// Bytes read from a port with the arrival instant of each chunk (end offset, instant).
type Stamped = (Vec<u8>, Vec<(usize, Instant)>);

fn read_pty(path: String, stop: Arc<AtomicBool>) -> Result<Stamped, CheckError> {
    let mut port = serialport::new(path.clone(), 921_600)
        .timeout(Duration::from_millis(20))
        .open_native()
        .map_err(|source| CheckError::Serial {
            path: path.clone(),
            source,
        })?;
    let _ = port.set_exclusive(false);
    let mut buf = Vec::new();
    let mut stamps = Vec::new();
    let mut chunk = [0u8; 4096];
    while !stop.load(Ordering::Relaxed) {
        match port.read(&mut chunk) {
            Ok(n) if n > 0 => {
                buf.extend_from_slice(&chunk[..n]);
                stamps.push((buf.len(), Instant::now()));
            }
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut
                        | io::ErrorKind::WouldBlock
                        | io::ErrorKind::Interrupted
                ) => {}
            Err(_) => {
                // The bridge went away (hang-up): stop reading.
                break;
            }
        }
    }
    Ok((buf, stamps))
}

fn read_udp(sock: UdpSocket, stop: Arc<AtomicBool>) -> Vec<(Instant, Vec<u8>)> {
    let mut out = Vec::new();
    let mut buf = [0u8; 2048];
    while !stop.load(Ordering::Relaxed) {
        // Errors are the read timeout (and nothing else on a bound loopback socket).
        if let Ok(n) = sock.recv(&mut buf) {
            out.push((Instant::now(), buf[..n].to_vec()));
        }
    }
    out
}

/// Real time: `totflow --source pty --out pty` (+ UDP when the scenario asks), the virtual board
/// streaming into its source pty from this process, the outputs read in threads. Arrivals are
/// counted from the instant the board started (it sends sample `t` at that instant + `t`).
pub(super) fn run_realtime(
    scenario: &Scenario,
    opts: &SimOptions,
    o: &CheckOptions,
    spec: &Spec,
) -> Result<Run, CheckError> {
    let truth = simulate_truth(scenario, opts, None, false)?;
    let duration = truth.duration_s();
    let bin = o.totflow_bin.display().to_string();
    let udp = if spec.udp {
        let s = UdpSocket::bind("127.0.0.1:0").map_err(io_err("binding a UDP socket"))?;
        s.set_read_timeout(Some(Duration::from_millis(20)))
            .map_err(io_err("configuring the UDP socket"))?;
        Some(s)
    } else {
        None
    };
    let mut cmd = Command::new(&o.totflow_bin);
    // The bridge's --duration counts from its own start: the scenario plus time to start up.
    cmd.args(["--source", "pty", "--out", "pty", "--method", &o.method])
        .args(["--rate", &format!("{RATE_HZ}")])
        .arg("--duration")
        .arg(format!("{:.3}", duration + 3.0));
    if let Some(s) = &udp {
        let port = s.local_addr().map_err(io_err("UDP socket address"))?.port();
        cmd.arg("--out").arg(format!("udpout:127.0.0.1:{port}"));
    }
    let child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .map_err(io_err(format!("starting {bin}")))?;
    let mut reaper = Reaper::new(child);
    let Some(stdout) = reaper.child.as_mut().and_then(|c| c.stdout.take()) else {
        return Err(CheckError::Bridge {
            bin,
            why: "no stdout".into(),
        });
    };
    let (rx, h_lines) = line_reader(stdout);
    let deadline = Instant::now() + Duration::from_secs(10);
    let src = wait_prefix(&rx, "SOURCE PTY", deadline, &bin)?;
    let out = wait_prefix(&rx, "OUT PTY", deadline, &bin)?;
    let stop = Arc::new(AtomicBool::new(false));
    let pty_thread = {
        let stop = stop.clone();
        thread::spawn(move || read_pty(out, stop))
    };
    let udp_thread = udp.map(|s| {
        let stop = stop.clone();
        thread::spawn(move || read_udp(s, stop))
    });
    // Let the reader open the port before the first frame.
    thread::sleep(Duration::from_millis(200));
    let board_result = (|| -> Result<(Instant, Instant), CheckError> {
        let sim = scenario.simulator(opts)?;
        let mut board =
            Board::new(sim, BoardFaults::default(), opts.seed).map_err(CheckError::Usage)?;
        let mut link = BoardPort::device(PathBuf::from(&src), 921_600)?;
        let start = Instant::now();
        board::stream(&mut board, &mut link, || true)?;
        Ok((start, Instant::now()))
    })();
    // Let the last messages through, then stop the readers and the bridge.
    thread::sleep(Duration::from_millis(500));
    stop.store(true, Ordering::Relaxed);
    let pty = pty_thread.join();
    let udp = udp_thread.map(|h| h.join());
    let _ = reaper.finish(Duration::from_secs(5));
    let summary: Vec<String> = rx.try_iter().collect();
    let _ = h_lines.join();
    let (start, _end) = board_result?;
    let since = |i: Instant| -> f64 {
        if i >= start {
            (i - start).as_secs_f64()
        } else {
            -(start - i).as_secs_f64()
        }
    };
    let mut outputs = Vec::new();
    let (bytes, stamps) = match pty {
        Ok(r) => r?,
        Err(_) => {
            return Err(CheckError::Bridge {
                bin,
                why: "the output reader thread panicked".into(),
            });
        }
    };
    // The reader may join the stream and stop it mid-frame: only what lies between frames counts.
    let f = read_v2_frames(&bytes);
    let arrivals = f.frames.into_iter().map(|x| {
        let i = stamps.partition_point(|(e, _)| *e < x.end);
        let t = stamps.get(i).map_or(f64::NAN, |(_, at)| since(*at));
        (Some(t), x.msg)
    });
    outputs.push(("pty".to_string(), collect(arrivals, f.undecodable)));
    if let Some(Ok(datagrams)) = udp {
        let mut all = Vec::new();
        let mut bad = 0;
        for (at, d) in datagrams {
            // A datagram holds whole frames.
            let f = read_v2_frames(&d);
            bad += bad_in_whole_frames(&f);
            all.extend(f.frames.into_iter().map(|x| (Some(since(at)), x.msg)));
        }
        outputs.push(("udp".to_string(), collect(all, bad)));
    }
    let notes = summary
        .iter()
        .filter(|l| {
            l.contains("sample to wire")
                || l.contains("achieved flow rate")
                || l.contains("timing: stalls")
        })
        .map(|l| format!("bridge: {}", l.trim()))
        .collect();
    Ok(Run {
        truth,
        outputs,
        notes,
        stalls: BridgeStalls::from_summary(&summary.join("\n")),
    })
}
