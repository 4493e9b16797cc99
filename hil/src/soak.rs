//! `totflow-hil soak`: the bridge for a long time in real time, with a board that keeps leaving and
//! corrupting bytes, judged on what it put on the wire and what the kernel says it uses.
//!
//! `cargo run --release --bin totflow-hil -- soak` is the run (30 min, away 2 s every
//! 60 s, 0.1 % of the bytes corrupted, 100 Hz); `cargo test --release --test soak` a 60 s one.
//!
//! The chain: the virtual board ([`crate::board`], in this process, its own thread) streams a
//! scenario at its rate (1 kHz for the default `constant`) into `totflow --source pty --out pty
//! --rate R --messages flow,flow_rad,heartbeat` (a separate process, in its own process group so a
//! Ctrl-C reaches only this harness), whose output pty is read and decoded in another thread. Every
//! `disconnect_every_s` the board closes the bridge's source pty for `away_s` (the bridge keeps
//! its own slave handle, so it sees silence, not a hang-up: what a board that stops sending looks
//! like) and then reopens it, its next frame flagged `RESTART`; each byte it sends is corrupted
//! with probability `corrupt_bytes` ([`BoardFaults::byte_corrupt_rate`]). Every `rss_every_s` the
//! bridge's `VmRSS` is read from `/proc/PID/status`. At the end the board stops, the bridge gets
//! SIGINT and its summary is parsed.
//!
//! **Clocks.** Rates, gaps and interval contiguity come from the messages' own `time_usec` and
//! `integration_time_us` (the bridge's schedule, on its host clock since it started), never from
//! when the reader got them: this is a busy 2-core machine. The board's moments (streaming began,
//! the link went down, came back) are wall-clock instants of this process. The two clocks are
//! related through the stream itself: a message is never sent before its `time_usec` is due, so
//! `arrival − time_usec` is the offset between the clocks plus that message's lateness and
//! transport, and its smallest value over the run (the least-late message) is the offset, too
//! large by only that message's lateness + transport (sub-millisecond on an idle machine). Message
//! times are placed on the board's wall clock with that offset. The error can only make a
//! message look *earlier* than it was sent, so the times measured after a board event (ageing,
//! the return to valid) come out *longer* by at most that much: the figures are conservative.
//!
//! **What is measured.**
//! - RSS: at the first sample after `rss_warmup_s` (the estimator's and the allocator's working
//!   set settled), at the last sample before SIGINT, the growth between them and the largest;
//!   the kernel's `VmHWM` (peak) at the end.
//! - OPTICAL_FLOW rate: messages per second of `time_usec` over the whole span, counting the
//!   slots lost on the pty (see below) as sent; the slots the bridge itself skipped (its schedule
//!   skips slots it missed, e.g. while descheduled) count against it. Error = rate / asked − 1.
//! - OPTICAL_FLOW_RAD contiguity: each interval must start where the previous one ended
//!   (`time_usec − integration_time_us` = previous `time_usec`). A later start is either frames
//!   lost on the pty — the MAVLink sequence numbers between the two messages jump (the bridge
//!   flushes a pty nobody reads for more than 2048 bytes, ≈ 0.2 s: a reader descheduled that long)
//!   — counted as *lost*, or, with the sequence intact, a real *gap* in the bridge's intervals,
//!   classified as inside a board absence (from the moment the board left to the first valid
//!   message after it came back) or not. An earlier start is an *overlap*. (A loss of a multiple
//!   of 256 frames keeps the 8-bit sequence and would be counted as a gap: against the bridge.)
//! - Reconnection, per absence: `return → valid` = the first OPTICAL_FLOW with `quality > 0` whose
//!   time is at or after the board reopened the port, minus that moment. That holds the bridge
//!   getting samples again *and* the estimator refilling (band-pass settling, the
//!   cross-correlation window and its history: ≈ 0.6 s at 100 °/s), which is not a reconnection
//!   cost. The refill is measured in the same run, the same way: `cold start` = the first valid
//!   message after the board's very first frame, minus that frame's moment (a reconnected board's
//!   first frame carries `RESTART`, so the bridge starts the estimator over exactly as then).
//!   `reconnect` = `return → valid` − `cold start`: the time the device's return cost beyond a
//!   fresh start. Also `aged out` = the first quality-0 message after the board left, minus that
//!   moment (the estimate must age out within 0.25 s, README "What goes on the wire").
//! - Samples: what the board took (one per sample period), sent (frames written), did not send
//!   (away), sent with a corrupted byte (rejected by the frame CRC) and the port refused; the
//!   bridge's `samples in` must be exactly the intact frames sent: the difference is unexplained.
//!   With `--replug` an unplug hangs the pty up, which throws away what the bridge has not read
//!   yet; the board first waits up to [`board::UNPLUG_DRAIN`] for it to be read, and the bytes
//!   still unread then (a bridge descheduled for that long) are counted: they bound how many
//!   frames the difference may be.
//! - Valid share while connected: OPTICAL_FLOW messages with `quality > 0`, from the first valid
//!   message after each connection to the moment the board left.

use std::io::{self, Read, Write};
use std::path::PathBuf;
use std::process::{Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::thread;
use std::time::{Duration, Instant};

use mavlink::dialects::common::MavMessage;

use crate::board::{self, Board, BoardError, BoardFaults, BoardPort, LinkEvent, StreamReport};
use crate::check::process::{Reaper, line_reader, wait_prefix};
use crate::check::{BridgeStalls, CheckError, read_v2_frames};
use crate::scenario::{Scenario, SimOptions};
use crate::sim::SimError;

/// Set to stop a running soak early (the CLI's Ctrl-C handler): the board stops, the bridge gets
/// SIGINT and what was measured is reported.
pub static STOP: AtomicBool = AtomicBool::new(false);

/// Streaming goes on this long after the last absence's return, so every return is judged.
pub const TAIL_S: f64 = 3.0;
/// The bridge gets this long after the board's last frame before SIGINT.
const SETTLE: Duration = Duration::from_millis(500);
/// The bridge must exit this long after SIGINT.
const EXIT_WAIT: Duration = Duration::from_secs(10);

/// Errors of a soak run (a missed target is not an error: see [`SoakReport::failures`]).
#[derive(Debug, thiserror::Error)]
pub enum SoakError {
    /// A bad option.
    #[error("{0}")]
    Usage(String),
    /// Scenario problem.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The harness itself failed (a thread, the output port).
    #[error("soak harness: {0}")]
    Harness(String),
    /// Starting the bridge or waiting for its ports.
    #[error(transparent)]
    Check(#[from] CheckError),
    /// The virtual board failed.
    #[error("virtual board: {0}")]
    Board(#[from] BoardError),
}

fn io_err(what: impl Into<String>) -> impl FnOnce(io::Error) -> SoakError {
    let what = what.into();
    move |source| SoakError::Check(CheckError::Io { what, source })
}

/// The targets a soak is judged on (issue 12: 30 min at 1 kHz).
#[derive(Debug, Clone, PartialEq)]
pub struct SoakTargets {
    /// Largest RSS growth from the warm-up sample to the end, KiB. \[D\] 1024 (1 MiB).
    pub rss_growth_kib: u64,
    /// Largest |OPTICAL_FLOW rate / asked − 1|. \[D\] 0.001 (0.1 %).
    pub rate_error: f64,
    /// Largest `reconnect` (return → valid, less the run's cold start), s. \[D\] 1.
    pub reconnect_s: f64,
}

impl Default for SoakTargets {
    fn default() -> Self {
        SoakTargets {
            rss_growth_kib: 1024,
            rate_error: 0.001,
            reconnect_s: 1.0,
        }
    }
}

/// What to run.
#[derive(Debug, Clone, PartialEq)]
pub struct SoakOptions {
    /// Streaming time asked for, s (extended to [`TAIL_S`] after the last absence's return).
    pub duration_s: f64,
    /// Period of the board's absences, s (it leaves `away_s` before each multiple of it); 0 =
    /// never.
    pub disconnect_every_s: f64,
    /// Length of each absence, s.
    pub away_s: f64,
    /// Probability that a byte the board sends is corrupted.
    pub corrupt_bytes: f64,
    /// `totflow --rate`, Hz.
    pub rate_hz: f64,
    /// Single-retina scenario the board streams (run for the whole soak, its last state held past
    /// its own end: `constant` holds 100 °/s for ever).
    pub scenario: String,
    /// Board sampling rate, Hz (`None`: the scenario's).
    pub fe_hz: Option<f64>,
    /// Seed of the simulation and the board's faults.
    pub seed: u64,
    /// Period of the RSS samples, s.
    pub rss_every_s: f64,
    /// The RSS growth counts from the first sample at or after this time, s.
    pub rss_warmup_s: f64,
    /// Write a progress line every this many seconds (`None`: none).
    pub progress_every_s: Option<f64>,
    /// The targets.
    pub targets: SoakTargets,
    /// The `totflow` binary.
    pub totflow_bin: PathBuf,
    /// The board is a pty behind a symlink that goes away when it leaves and points at a new pty
    /// when it comes back (a USB adapter unplugged: the bridge sees a hang-up and must reopen
    /// `serial:LINK`, [`BoardPort::Replug`]); otherwise it writes to the bridge's own source pty
    /// and leaving is silence.
    pub replug: bool,
}

impl SoakOptions {
    /// The soak: 30 min, away 2 s every 60 s, 0.1 % of the bytes corrupted, 100 Hz, the
    /// `constant` scenario at its 1 kHz.
    pub fn new(totflow_bin: PathBuf) -> SoakOptions {
        SoakOptions {
            duration_s: 1800.0,
            disconnect_every_s: 60.0,
            away_s: 2.0,
            corrupt_bytes: 0.001,
            rate_hz: 100.0,
            scenario: "constant".into(),
            fe_hz: None,
            seed: 1,
            rss_every_s: 2.0,
            rss_warmup_s: 60.0,
            progress_every_s: None,
            targets: SoakTargets::default(),
            totflow_bin,
            replug: false,
        }
    }

    /// Checks the values (the scenario is checked when it is built).
    pub fn validate(&self) -> Result<(), SoakError> {
        let bad = |m: String| Err(SoakError::Usage(m));
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if !pos(self.duration_s) {
            return bad(format!("duration must be > 0 s, got {}", self.duration_s));
        }
        if !pos(self.away_s) {
            return bad(format!("--away must be > 0 s, got {}", self.away_s));
        }
        if !(self.disconnect_every_s == 0.0
            || (self.disconnect_every_s.is_finite() && self.disconnect_every_s > self.away_s))
        {
            return bad(format!(
                "--disconnect-every must be 0 (never) or longer than --away ({} s), got {}",
                self.away_s, self.disconnect_every_s
            ));
        }
        if !(0.0..=1.0).contains(&self.corrupt_bytes) {
            return bad(format!(
                "--corrupt-bytes must be a probability in [0, 1], got {}",
                self.corrupt_bytes
            ));
        }
        if !pos(self.rate_hz) {
            return bad(format!("--rate must be > 0 Hz, got {}", self.rate_hz));
        }
        if !pos(self.rss_every_s) {
            return bad(format!(
                "the RSS period must be > 0 s, got {}",
                self.rss_every_s
            ));
        }
        if !(self.rss_warmup_s.is_finite() && self.rss_warmup_s >= 0.0) {
            return bad(format!(
                "the RSS warm-up must be ≥ 0 s, got {}",
                self.rss_warmup_s
            ));
        }
        if self.rss_warmup_s >= self.duration_s {
            return bad(format!(
                "the RSS warm-up ({} s) must end before the run ({} s)",
                self.rss_warmup_s, self.duration_s
            ));
        }
        let t = &self.targets;
        let ok = |x: f64| x.is_finite() && x >= 0.0;
        if !(ok(t.rate_error) && ok(t.reconnect_s)) {
            return bad("targets must be finite and ≥ 0".into());
        }
        Ok(())
    }

    /// The absences' (leave, return) sample times, s, and how long the board streams: the
    /// duration asked for, extended to [`TAIL_S`] after the return of an absence that starts
    /// before it.
    pub fn schedule(&self) -> (Vec<(f64, f64)>, f64) {
        let mut absences = Vec::new();
        let mut end = self.duration_s;
        if self.disconnect_every_s > 0.0 {
            let mut k = 1.0;
            while k * self.disconnect_every_s - self.away_s < self.duration_s {
                let up = k * self.disconnect_every_s;
                absences.push((up - self.away_s, up));
                end = end.max(up + TAIL_S);
                k += 1.0;
            }
        }
        (absences, end)
    }
}

/// The bridge's summary, as far as the soak uses it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BridgeSummary {
    /// `totflow summary (X s)`.
    pub duration_s: f64,
    /// `samples in`.
    pub samples_in: u64,
    /// `bad input skipped`.
    pub bad_input: u64,
    /// `messages sent`: OPTICAL_FLOW, OPTICAL_FLOW_RAD, HEARTBEAT.
    pub sent: [u64; 3],
    /// `achieved flow rate`, Hz.
    pub achieved_hz: f64,
    /// `timing: stalls`.
    pub stalls: BridgeStalls,
    /// `timing: stalls`, as printed.
    pub stalls_line: String,
    /// The `out pty …` line: frames sent, dropped, send errors.
    pub out: Option<[u64; 3]>,
    /// The board source's frames missing by sequence (its `source …` line), when printed.
    pub missing: Option<u64>,
    /// The whole summary.
    pub text: String,
}

impl BridgeSummary {
    /// Parses the summary `totflow` prints at its stop; an error names the first line missing.
    pub fn parse(text: &str) -> Result<BridgeSummary, String> {
        let find = |key: &str| {
            text.lines()
                .find_map(|l| l.trim().strip_prefix(key).map(str::trim))
                .ok_or_else(|| format!("no '{key}' line in totflow's summary"))
        };
        let nums = |s: &str| -> Vec<f64> {
            s.split(|c: char| !(c.is_ascii_digit() || c == '.'))
                .filter_map(|x| x.parse().ok())
                .collect()
        };
        let int = |key: &str| -> Result<u64, String> {
            let v = find(key)?;
            v.parse()
                .map_err(|_| format!("totflow's summary: '{key} {v}' is not a count"))
        };
        let head = find("totflow summary")?;
        let duration_s = nums(head)
            .first()
            .copied()
            .ok_or_else(|| format!("totflow's summary: bad first line '{head}'"))?;
        let sent_line = find("messages sent")?;
        let sent = match nums(sent_line)[..] {
            [a, b, c, ..] => [a as u64, b as u64, c as u64],
            _ => {
                return Err(format!(
                    "totflow's summary: bad 'messages sent {sent_line}'"
                ));
            }
        };
        let rate = find("achieved flow rate")?;
        let achieved_hz = nums(rate)
            .first()
            .copied()
            .ok_or_else(|| format!("totflow's summary: bad 'achieved flow rate {rate}'"))?;
        let stalls_line = find("timing: stalls")?.to_string();
        let out = text
            .lines()
            .find(|l| l.trim().starts_with("out pty"))
            .and_then(|l| l.split_once(": "))
            .and_then(|(_, rest)| match nums(rest)[..] {
                [a, b, c, ..] => Some([a as u64, b as u64, c as u64]),
                _ => None,
            });
        let missing = text.lines().find_map(|l| {
            let l = l.trim();
            let rest = l.strip_prefix("source ")?;
            let (_, counts) = rest.rsplit_once(": ")?;
            let (before, _) = counts.split_once(" frames missing by sequence")?;
            before.rsplit(' ').next()?.parse().ok()
        });
        Ok(BridgeSummary {
            missing,
            duration_s,
            samples_in: int("samples in")?,
            bad_input: int("bad input skipped")?,
            sent,
            achieved_hz,
            stalls: BridgeStalls::from_summary(text),
            stalls_line,
            out,
            text: text.to_string(),
        })
    }
}

/// One message of the output stream.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Msg {
    Flow { usec: u64, quality: u8 },
    Rad { usec: u64, integ: u32 },
    Heartbeat,
    Other,
}

/// A decoded frame of the output pty and when its last byte was read.
#[derive(Debug, Clone, Copy)]
struct RxFrame {
    at: Instant,
    seq: u8,
    msg: Msg,
}

/// What the output reader got.
#[derive(Debug, Default)]
struct OutputRead {
    frames: Vec<RxFrame>,
    bytes: u64,
    /// Undecodable stretches between frames (see [`read_v2_frames`]).
    undecodable: u64,
    /// Why the reader stopped, when not asked to.
    ended: Option<String>,
}

/// Reads and decodes the bridge's output pty until `stop` (or a hang-up), decoding as it goes so
/// 30 minutes of stream are not held as bytes; each frame is stamped with the read that completed
/// it. Tells `opened` whether the port could be opened.
fn read_output(
    path: String,
    stop: Arc<AtomicBool>,
    opened: mpsc::Sender<Result<(), String>>,
) -> OutputRead {
    let mut out = OutputRead::default();
    let mut port = match serialport::new(path.clone(), 921_600)
        .timeout(Duration::from_millis(20))
        .open_native()
    {
        Ok(p) => {
            let _ = opened.send(Ok(()));
            p
        }
        Err(e) => {
            let _ = opened.send(Err(format!("opening the output pty {path}: {e}")));
            return out;
        }
    };
    let _ = port.set_exclusive(false);
    let mut pending: Vec<u8> = Vec::with_capacity(8192);
    let mut stamps: Vec<(usize, Instant)> = Vec::new();
    let mut chunk = [0u8; 4096];
    let mut first = true;
    while !stop.load(Ordering::Relaxed) {
        let n = match port.read(&mut chunk) {
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut
                        | io::ErrorKind::WouldBlock
                        | io::ErrorKind::Interrupted
                ) =>
            {
                continue;
            }
            Err(e) => {
                // The bridge closed its pty (it exited).
                out.ended = Some(e.to_string());
                break;
            }
        };
        if n == 0 {
            continue;
        }
        let now = Instant::now();
        out.bytes += n as u64;
        pending.extend_from_slice(&chunk[..n]);
        stamps.push((pending.len(), now));
        let f = read_v2_frames(&pending);
        let consumed = if f.frames.is_empty() {
            // A partial frame (or garbage): keep at most one largest frame's worth (280 bytes).
            if pending.len() > 4096 {
                out.undecodable += 1;
                pending.len() - 280
            } else {
                0
            }
        } else {
            if !first && f.leading > 0 {
                out.undecodable += 1;
            }
            first = false;
            out.undecodable += f.undecodable as u64;
            for x in &f.frames {
                let i = stamps.partition_point(|(e, _)| *e < x.end);
                let at = stamps.get(i).map_or(now, |s| s.1);
                let msg = match &x.msg {
                    MavMessage::OPTICAL_FLOW(m) => Msg::Flow {
                        usec: m.time_usec,
                        quality: m.quality,
                    },
                    MavMessage::OPTICAL_FLOW_RAD(m) => Msg::Rad {
                        usec: m.time_usec,
                        integ: m.integration_time_us,
                    },
                    MavMessage::HEARTBEAT(_) => Msg::Heartbeat,
                    _ => Msg::Other,
                };
                out.frames.push(RxFrame {
                    at,
                    seq: x.header.sequence,
                    msg,
                });
            }
            pending.len() - f.trailing
        };
        if consumed > 0 {
            pending.drain(..consumed);
            stamps.retain(|(e, _)| *e > consumed);
            for s in &mut stamps {
                s.0 -= consumed;
            }
        }
    }
    out
}

/// `VmRSS`, `VmHWM` and `RssAnon` of a process, KiB.
fn memory_kib(pid: u32) -> Option<(u64, u64, u64)> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |k: &str| -> Option<u64> {
        s.lines()
            .find_map(|l| l.strip_prefix(k))?
            .split_whitespace()
            .next()?
            .parse()
            .ok()
    };
    Some((field("VmRSS:")?, field("VmHWM:")?, field("RssAnon:")?))
}

/// One absence of the board, times in s since the board started streaming (board wall clock).
#[derive(Debug, Clone, PartialEq)]
pub struct Absence {
    /// The board closed the port.
    pub down_s: f64,
    /// It reopened it (`None`: the run ended first).
    pub up_s: Option<f64>,
    /// From `down_s` to the first quality-0 OPTICAL_FLOW after it, s.
    pub aged_out_s: Option<f64>,
    /// From `up_s` to the first valid OPTICAL_FLOW after it, s.
    pub return_to_valid_s: Option<f64>,
    /// `return_to_valid_s` − the run's cold start, s.
    pub reconnect_s: Option<f64>,
}

/// A stretch of OPTICAL_FLOW_RAD intervals that do not tile, s since the board started.
#[derive(Debug, Clone, PartialEq)]
pub struct RadGap {
    /// End of the last interval before it.
    pub from_s: f64,
    /// Start of the next one.
    pub to_s: f64,
    /// Whether it lies within an absence (from the board leaving to the first valid message after
    /// its return).
    pub in_absence: bool,
}

/// What a soak measured. Times in s since the board started streaming.
#[derive(Debug, Clone, Default)]
pub struct SoakReport {
    /// The options' scenario, board rate (Hz), message rate (Hz), disconnect period, absence (s),
    /// byte corruption probability.
    pub scenario: String,
    /// Board sampling rate, Hz.
    pub fe_hz: f64,
    /// Asked message rate, Hz.
    pub rate_hz: f64,
    /// Absence period and length, s.
    pub disconnect_every_s: f64,
    /// Absence length, s.
    pub away_s: f64,
    /// Byte corruption probability.
    pub corrupt_bytes: f64,
    /// Stopped early by [`STOP`].
    pub interrupted: bool,
    /// Board streaming time, s (wall).
    pub duration_s: f64,
    /// RSS samples (s, KiB).
    pub rss: Vec<(f64, u64)>,
    /// The anonymous part of each RSS sample (heap, stacks: what a leak grows; the rest is the
    /// binary's and libraries' pages, which grow as code is first run), KiB.
    pub rss_anon: Vec<u64>,
    /// The warm-up time asked for, s.
    pub rss_warmup_s: f64,
    /// Kernel's peak RSS at the end, KiB.
    pub rss_hwm_kib: u64,
    /// OPTICAL_FLOW received.
    pub flow_received: u64,
    /// Their `time_usec` span, s.
    pub flow_span_s: f64,
    /// Slots lost on the pty (sent by the bridge, sequence numbers jump).
    pub flow_lost_slots: u64,
    /// Slots the bridge did not send (its schedule skipped them).
    pub flow_skipped_slots: u64,
    /// The longest `time_usec` step the bridge took, ms (steps lost on the pty left out).
    pub flow_longest_step_ms: f64,
    /// Steps of `time_usec` that do not advance.
    pub flow_backwards: u64,
    /// OPTICAL_FLOW_RAD received.
    pub rad_received: u64,
    /// Consecutive pairs that tile.
    pub rad_contiguous: u64,
    /// Stretches lost on the pty.
    pub rad_lost: Vec<RadGap>,
    /// Stretches not covered with the sequence intact.
    pub rad_gaps: Vec<RadGap>,
    /// Intervals starting before the previous one ended.
    pub rad_overlaps: Vec<RadGap>,
    /// HEARTBEAT received.
    pub heartbeats: u64,
    /// Frames of the output stream missing by their sequence numbers (mod 256).
    pub seq_lost_frames: u64,
    /// Undecodable stretches on the output pty.
    pub undecodable: u64,
    /// Bytes read from the output pty.
    pub out_bytes: u64,
    /// Cold start: the first frame to the first valid message, s.
    pub cold_start_s: Option<f64>,
    /// The absences.
    pub absences: Vec<Absence>,
    /// OPTICAL_FLOW while connected (after each first valid message), and how many were valid.
    pub connected_flow: (u64, u64),
    /// The clock offset (least arrival − `time_usec`), s, and the median lateness above it, s.
    pub clock: (f64, f64),
    /// The board's counters and the port's refusals.
    pub board: StreamReport,
    /// The bridge's summary.
    pub bridge: BridgeSummary,
    /// Its exit status.
    pub exit: String,
    /// Whether it exited with 0.
    pub exit_ok: bool,
    /// Its stderr lines that are warnings or errors (count, and the first ones).
    pub warnings: (u64, Vec<String>),
}

fn quantile(v: &[f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    // Nearest rank: the smallest value with at least a share q of the values at or below it.
    let i = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1;
    Some(s[i])
}

impl SoakReport {
    /// RSS at the first sample at or after the warm-up, (s, KiB).
    pub fn rss_warm(&self) -> Option<(f64, u64)> {
        self.rss.iter().copied().find(|r| r.0 >= self.rss_warmup_s)
    }
    /// The last RSS sample, (s, KiB).
    pub fn rss_end(&self) -> Option<(f64, u64)> {
        self.rss.last().copied()
    }
    /// The largest RSS sample, KiB.
    pub fn rss_max_kib(&self) -> u64 {
        self.rss.iter().map(|r| r.1).max().unwrap_or(0)
    }
    /// RSS growth from the warm-up sample to the end, KiB (negative: it shrank).
    pub fn rss_growth_kib(&self) -> Option<i64> {
        Some(self.rss_end()?.1 as i64 - self.rss_warm()?.1 as i64)
    }
    /// The anonymous part of [`Self::rss_growth_kib`], KiB.
    pub fn rss_anon_growth_kib(&self) -> Option<i64> {
        let w = self.rss.iter().position(|r| r.0 >= self.rss_warmup_s)?;
        let (a, b) = (self.rss_anon.get(w)?, self.rss_anon.last()?);
        Some(*b as i64 - *a as i64)
    }
    /// OPTICAL_FLOW rate over the `time_usec` span, Hz, counting the slots lost on the pty.
    pub fn flow_rate_hz(&self) -> f64 {
        let slots = (self.flow_received.saturating_sub(1) + self.flow_lost_slots) as f64;
        if self.flow_span_s > 0.0 {
            slots / self.flow_span_s
        } else {
            0.0
        }
    }
    /// As received (slots lost on the pty missing), Hz.
    pub fn flow_rate_received_hz(&self) -> f64 {
        if self.flow_span_s > 0.0 {
            self.flow_received.saturating_sub(1) as f64 / self.flow_span_s
        } else {
            0.0
        }
    }
    /// `flow_rate_hz / asked − 1`.
    pub fn rate_error(&self) -> f64 {
        self.flow_rate_hz() / self.rate_hz - 1.0
    }
    /// The RAD gaps outside absences.
    pub fn rad_gaps_outside(&self) -> usize {
        self.rad_gaps.iter().filter(|g| !g.in_absence).count()
    }
    /// Frames the bridge should have taken in: sent, less those with a corrupted byte and those
    /// the port refused.
    pub fn samples_expected(&self) -> u64 {
        let b = &self.board.board;
        b.frames_sent
            .saturating_sub(b.frames_byte_corrupted + b.frames_corrupted + self.board.tx_timeouts)
    }
    /// Expected − the bridge's `samples in` (0: every sample accounted for).
    pub fn samples_unexplained(&self) -> i64 {
        self.samples_expected() as i64 - self.bridge.samples_in as i64
    }
    /// The most frames an unplug can have thrown away: the bytes the bridge had not read when the
    /// pty hung up ([`StreamReport::bytes_unread_at_unplug`], after the board waited for it), as
    /// whole frames plus one partial frame per such unplug. 0 unless the bridge was descheduled
    /// for longer than [`board::UNPLUG_DRAIN`] right then.
    pub fn samples_lost_at_unplug_max(&self) -> u64 {
        let r = &self.board;
        r.bytes_unread_at_unplug
            .div_ceil(totflow_core::wire::frame::FRAME_LEN as u64)
            + r.unplugs_with_unread
    }
    /// Every sample accounted for: the bridge took no more than the intact frames sent, and no
    /// fewer than those less what unplugs threw away unread (no lower bound when an unplug's
    /// count reached the tty buffer's size, [`board::TTY_BUF_FULL`]: a bridge descheduled for
    /// ≳ 0.25 s right then; the table says so).
    pub fn samples_accounted(&self) -> bool {
        let u = self.samples_unexplained();
        u >= 0
            && (self.board.unplugs_overflowed > 0 || u as u64 <= self.samples_lost_at_unplug_max())
    }
    /// The reconnect times of the absences that returned, s (`None` entries: never valid again).
    pub fn reconnects(&self) -> Vec<Option<f64>> {
        self.absences
            .iter()
            .filter(|a| a.up_s.is_some())
            .map(|a| a.reconnect_s)
            .collect()
    }
    /// Valid share of OPTICAL_FLOW while connected.
    pub fn valid_share(&self) -> f64 {
        let (n, v) = self.connected_flow;
        if n == 0 { 0.0 } else { v as f64 / n as f64 }
    }

    /// The targets missed, as sentences (empty: all met).
    pub fn failures(&self, t: &SoakTargets) -> Vec<String> {
        let mut f = Vec::new();
        match self.rss_growth_kib() {
            Some(g) if g > t.rss_growth_kib as i64 => f.push(format!(
                "RSS grew {:.2} MiB after the warm-up (target ≤ {:.2} MiB)",
                g as f64 / 1024.0,
                t.rss_growth_kib as f64 / 1024.0
            )),
            Some(_) => {}
            None => f.push("no RSS sample after the warm-up".into()),
        }
        let e = self.rate_error();
        // False for NaN (no messages): a miss too.
        let rate_ok = e.abs() <= t.rate_error;
        if !rate_ok {
            f.push(format!(
                "OPTICAL_FLOW rate {:.4} Hz is {:+.4} % off {} Hz (target ≤ {:.3} %)",
                self.flow_rate_hz(),
                e * 100.0,
                self.rate_hz,
                t.rate_error * 100.0
            ));
        }
        let out = self.rad_gaps_outside();
        if out > 0 {
            f.push(format!(
                "{out} OPTICAL_FLOW_RAD interval gap(s) outside the board's absences"
            ));
        }
        if !self.rad_overlaps.is_empty() {
            f.push(format!(
                "{} OPTICAL_FLOW_RAD interval(s) overlap the previous one",
                self.rad_overlaps.len()
            ));
        }
        if self.cold_start_s.is_none() {
            f.push("the flow never became valid".into());
        }
        for (i, a) in self.absences.iter().enumerate() {
            if a.up_s.is_none() {
                continue;
            }
            match a.reconnect_s {
                Some(r) if r > t.reconnect_s => f.push(format!(
                    "absence {} (left at {:.1} s): reconnect {:.3} s (target ≤ {} s)",
                    i + 1,
                    a.down_s,
                    r,
                    t.reconnect_s
                )),
                Some(_) => {}
                None => f.push(format!(
                    "absence {} (left at {:.1} s): the flow never became valid again",
                    i + 1,
                    a.down_s
                )),
            }
        }
        if !self.exit_ok {
            f.push(format!("totflow exited with {}", self.exit));
        }
        if !self.samples_accounted() {
            f.push(format!(
                "{} sample(s) unexplained: {} intact frames sent, the bridge took {} \
                 ({} bytes unread at the unplugs)",
                self.samples_unexplained(),
                self.samples_expected(),
                self.bridge.samples_in,
                self.board.bytes_unread_at_unplug
            ));
        }
        f
    }

    /// The figures as a table, with each target's verdict.
    pub fn table(&self, t: &SoakTargets) -> String {
        let mut s = String::new();
        let mut row = |what: &str, value: String, target: &str, ok: Option<bool>| {
            let verdict = match ok {
                Some(true) => "ok",
                Some(false) => "MISSED",
                None => "",
            };
            s.push_str(&format!("{what:<34} {value:<64} {target:<12} {verdict}\n"));
        };
        let mib = |k: u64| k as f64 / 1024.0;
        row(
            "duration (board streaming)",
            format!(
                "{:.1} s{}",
                self.duration_s,
                if self.interrupted {
                    " (interrupted)"
                } else {
                    ""
                }
            ),
            "",
            None,
        );
        match (self.rss_warm(), self.rss_end()) {
            (Some(w), Some(e)) => {
                row(
                    "RSS warm / end / max (kernel's)",
                    format!(
                        "{:.2} MiB at {:.0} s / {:.2} at {:.0} s / {:.2} ({:.2})",
                        mib(w.1),
                        w.0,
                        mib(e.1),
                        e.0,
                        mib(self.rss_max_kib()),
                        mib(self.rss_hwm_kib)
                    ),
                    "",
                    None,
                );
                let g = e.1 as i64 - w.1 as i64;
                let anon = self.rss_anon_growth_kib().unwrap_or(0);
                row(
                    "RSS growth warm → end",
                    format!(
                        "{:+.3} MiB over {:.0} s (anon {:+.3}, file {:+.3})",
                        g as f64 / 1024.0,
                        e.0 - w.0,
                        anon as f64 / 1024.0,
                        (g - anon) as f64 / 1024.0
                    ),
                    &format!("≤ {:.2} MiB", mib(t.rss_growth_kib)),
                    Some(g <= t.rss_growth_kib as i64),
                );
            }
            _ => row("RSS", "no sample after the warm-up".into(), "", Some(false)),
        }
        let e = self.rate_error();
        row(
            "OPTICAL_FLOW rate (time_usec)",
            format!(
                "{:.4} Hz over {:.1} s: {:+.4} %",
                self.flow_rate_hz(),
                self.flow_span_s,
                e * 100.0
            ),
            &format!("≤ {:.3} %", t.rate_error * 100.0),
            Some(e.abs() <= t.rate_error),
        );
        row(
            "  received / lost on pty / skipped",
            format!(
                "{} / {} / {} slots (longest step {:.1} ms)",
                self.flow_received,
                self.flow_lost_slots,
                self.flow_skipped_slots,
                self.flow_longest_step_ms
            ),
            "",
            None,
        );
        row(
            "  bridge's own (summary)",
            format!(
                "{:.2} Hz; stalls {}",
                self.bridge.achieved_hz, self.bridge.stalls_line
            ),
            "",
            None,
        );
        let out = self.rad_gaps_outside();
        row(
            "OPTICAL_FLOW_RAD contiguity",
            format!(
                "{}/{} tile; gaps {} in absences, {out} outside; {} overlaps",
                self.rad_contiguous,
                self.rad_received.saturating_sub(1),
                self.rad_gaps.len() - out,
                self.rad_overlaps.len()
            ),
            "0 outside",
            Some(out == 0 && self.rad_overlaps.is_empty()),
        );
        let lost_s = self
            .rad_lost
            .iter()
            .fold(0.0, |acc, g| acc + (g.to_s - g.from_s));
        row(
            "  lost on the pty (sequence jumps)",
            format!(
                "{} stretch(es), {:.2} s; {} frames by sequence",
                self.rad_lost.len(),
                lost_s,
                self.seq_lost_frames
            ),
            "",
            None,
        );
        for g in self.rad_gaps.iter().chain(&self.rad_overlaps).take(10) {
            row(
                "  not tiling",
                format!(
                    "{:.3} → {:.3} s{}",
                    g.from_s,
                    g.to_s,
                    if g.in_absence { " (in an absence)" } else { "" }
                ),
                "",
                None,
            );
        }
        row(
            "cold start (first frame → valid)",
            self.cold_start_s
                .map_or("never valid".into(), |c| format!("{c:.3} s")),
            "",
            Some(self.cold_start_s.is_some()),
        );
        let rtv: Vec<f64> = self
            .absences
            .iter()
            .filter_map(|a| a.return_to_valid_s)
            .collect();
        let rec: Vec<f64> = self.absences.iter().filter_map(|a| a.reconnect_s).collect();
        let aged: Vec<f64> = self.absences.iter().filter_map(|a| a.aged_out_s).collect();
        let returned = self.absences.iter().filter(|a| a.up_s.is_some()).count();
        let fmt = |v: &[f64]| match (quantile(v, 0.5), quantile(v, 1.0)) {
            (Some(a), Some(b)) => format!("p50 {a:.3} s, max {b:.3} s ({} values)", v.len()),
            _ => "none".into(),
        };
        row(
            "absences (returned)",
            format!("{} ({returned})", self.absences.len()),
            "",
            None,
        );
        row(
            "  aged out after leaving",
            format!("{} (README: 0.25 s)", fmt(&aged)),
            "",
            None,
        );
        row("  return → first valid", fmt(&rtv), "", None);
        let rec_ok = rec.len() == returned && rec.iter().all(|r| *r <= t.reconnect_s);
        row(
            "  reconnect (less the cold start)",
            fmt(&rec),
            &format!("≤ {} s", t.reconnect_s),
            Some(rec_ok),
        );
        let list: Vec<String> = self
            .absences
            .iter()
            .map(|a| match a.reconnect_s {
                Some(r) => format!("{r:.3}"),
                None if a.up_s.is_none() => "-".into(),
                None => "never".into(),
            })
            .collect();
        for (i, chunk) in list.chunks(10).enumerate() {
            row(
                if i == 0 {
                    "  reconnect per absence, s"
                } else {
                    ""
                },
                chunk.join(" "),
                "",
                None,
            );
        }
        let (n, v) = self.connected_flow;
        row(
            "valid share while connected",
            format!(
                "{:.2} % of {n} messages ({} invalid)",
                100.0 * self.valid_share(),
                n - v
            ),
            "",
            None,
        );
        let b = &self.board.board;
        row(
            "board samples taken",
            format!(
                "{} ({} sent, {} while away)",
                b.frames_sent + b.frames_dropped + b.frames_while_disconnected,
                b.frames_sent,
                b.frames_while_disconnected
            ),
            "",
            None,
        );
        row(
            "  corrupted",
            format!(
                "{} bytes of {} ({:.4} %), in {} frames",
                b.bytes_corrupted,
                b.bytes_sent,
                100.0 * b.bytes_corrupted as f64 / b.bytes_sent.max(1) as f64,
                b.frames_byte_corrupted + b.frames_corrupted
            ),
            "",
            None,
        );
        row(
            "  refused by the port",
            format!("{}", self.board.tx_timeouts),
            "",
            None,
        );
        row(
            "  unread when unplugged",
            format!(
                "{} bytes at {} unplug(s) (≤ {} frames{})",
                self.board.bytes_unread_at_unplug,
                self.board.unplugs_with_unread,
                self.samples_lost_at_unplug_max(),
                if self.board.unplugs_overflowed > 0 {
                    format!(
                        "; {} with the tty buffer full: a floor",
                        self.board.unplugs_overflowed
                    )
                } else {
                    String::new()
                }
            ),
            "",
            None,
        );
        let u = self.samples_unexplained();
        let allowed = match self.samples_lost_at_unplug_max() {
            0 => "0".to_string(),
            m => format!("0…{m}"),
        };
        row(
            "samples: intact sent / bridge in",
            format!(
                "{} / {} (unexplained {u})",
                self.samples_expected(),
                self.bridge.samples_in
            ),
            &allowed,
            Some(self.samples_accounted()),
        );
        row(
            "  bridge's frames missing (seq.)",
            self.bridge
                .missing
                .map_or_else(|| "-".to_string(), |m| m.to_string()),
            "",
            None,
        );
        row(
            "  bridge's bad input skipped",
            format!("{}", self.bridge.bad_input),
            "",
            None,
        );
        row(
            "output stream",
            format!(
                "{} B; {} undecodable; {} HEARTBEAT",
                self.out_bytes, self.undecodable, self.heartbeats
            ),
            "",
            None,
        );
        row(
            "bridge sent (summary)",
            format!(
                "{} OPTICAL_FLOW, {} OPTICAL_FLOW_RAD, {} HEARTBEAT{}",
                self.bridge.sent[0],
                self.bridge.sent[1],
                self.bridge.sent[2],
                self.bridge
                    .out
                    .map_or(String::new(), |o| format!("; pty {} dropped", o[1]))
            ),
            "",
            None,
        );
        row(
            "clock offset / median lateness",
            format!("{:.6} s / {:.2} ms", self.clock.0, self.clock.1 * 1e3),
            "",
            None,
        );
        row(
            "bridge exit / warnings",
            format!("{} / {}", self.exit, self.warnings.0),
            "",
            None,
        );
        for w in self.warnings.1.iter().take(5) {
            s.push_str(&format!("  {w}\n"));
        }
        s
    }
}

/// What the board thread hands back.
type BoardRun = Result<StreamReport, SoakError>;

/// Raises a stop flag when dropped: a thread is never left running by an early return.
struct StopOnDrop(Arc<AtomicBool>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// Runs the soak and writes its table to `out`; the report says which targets were met
/// ([`SoakReport::failures`] with `opts.targets`).
pub fn run(opts: &SoakOptions, out: &mut dyn Write) -> Result<SoakReport, SoakError> {
    opts.validate()?;
    let scenario = Scenario::by_name(&opts.scenario)?;
    let (planned, stream_s) = opts.schedule();
    let sim_opts = SimOptions {
        fe_hz: opts.fe_hz,
        seed: opts.seed,
        duration_s: Some(stream_s),
        ..SimOptions::default()
    };
    let sim = scenario.simulator(&sim_opts)?;
    let fe_hz = sim.config().fe_hz;
    let faults = BoardFaults {
        byte_corrupt_rate: opts.corrupt_bytes,
        disconnect_after_s: (opts.disconnect_every_s > 0.0)
            .then_some(opts.disconnect_every_s - opts.away_s),
        reconnect_after_s: (opts.disconnect_every_s > 0.0).then_some(opts.away_s),
        ..BoardFaults::default()
    };
    let board = Board::new(sim, faults, opts.seed).map_err(SoakError::Usage)?;
    let w = |out: &mut dyn Write, s: String| -> Result<(), SoakError> {
        writeln!(out, "{s}").map_err(io_err("writing the report"))?;
        out.flush().map_err(io_err("writing the report"))
    };
    w(
        out,
        format!(
            "soak: {} at {fe_hz} Hz for {stream_s:.0} s → totflow --rate {} ({}); away {} s every {} s ({} absences), {} % of bytes corrupted",
            scenario.name,
            opts.rate_hz,
            opts.totflow_bin.display(),
            opts.away_s,
            opts.disconnect_every_s,
            planned.len(),
            opts.corrupt_bytes * 100.0
        ),
    )?;

    let bin = opts.totflow_bin.display().to_string();
    // With `replug`, the board's port exists first: the bridge opens it by its link.
    let replug_dir = std::env::temp_dir().join(format!("totflow-soak-{}", std::process::id()));
    let mut replug_port = None;
    let mut cmd = Command::new(&opts.totflow_bin);
    /// Removes the board's link directory when the soak ends, however it ends.
    struct RmDir(PathBuf);
    impl Drop for RmDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
    let _rm = opts.replug.then(|| RmDir(replug_dir.clone()));
    let replug_link = replug_dir.join("ttyBOARD");
    if opts.replug {
        // The bridge starts before the device exists and waits for it (as on a companion
        // computer that boots before the sensor enumerates); the board's pty is made after the
        // bridge was spawned, so the bridge never inherits its master (which would keep the pty
        // from ever hanging up).
        std::fs::create_dir_all(&replug_dir)
            .map_err(io_err("making the board's link directory"))?;
        cmd.arg("--source")
            .arg(format!("serial:{}:921600", replug_link.display()));
    } else {
        cmd.args(["--source", "pty"]);
    }
    cmd.args(["--out", "pty"])
        .arg("--rate")
        .arg(format!("{}", opts.rate_hz))
        .args(["--messages", "flow,flow_rad,heartbeat"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    // Its own process group: a Ctrl-C at the terminal stops the soak, which then stops the bridge.
    std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    let child = cmd.spawn().map_err(io_err(format!("starting {bin}")))?;
    let mut reaper = Reaper::new(child);
    let child = reaper.child.as_mut();
    let pid = child.as_ref().map_or(0, |c| c.id());
    let pipes = child.map(|c| (c.stdout.take(), c.stderr.take()));
    let Some((Some(stdout), Some(stderr))) = pipes else {
        return Err(SoakError::from(CheckError::Bridge {
            bin,
            why: "no stdout/stderr pipe".into(),
        }));
    };
    let (lines, h_lines) = line_reader(stdout);
    let (err_lines, h_err) = line_reader(stderr);
    let deadline = Instant::now() + Duration::from_secs(10);
    let ports = if opts.replug {
        Ok(replug_link.display().to_string())
    } else {
        wait_prefix(&lines, "SOURCE PTY", deadline, &bin)
    }
    .and_then(|s| Ok((s, wait_prefix(&lines, "OUT PTY", deadline, &bin)?)));
    if opts.replug {
        replug_port = Some(BoardPort::replug(replug_link.clone())?);
    }
    let (src, dst) = match ports {
        Ok(p) => p,
        Err(e) => {
            let _ = reaper.finish(Duration::from_millis(500));
            let tail: Vec<String> = err_lines.try_iter().collect();
            return Err(SoakError::from(CheckError::Bridge {
                bin,
                why: format!("{e}; stderr: {}", tail.join(" | ")),
            }));
        }
    };

    let stop_reader = Arc::new(AtomicBool::new(false));
    let _stop_reader_on_return = StopOnDrop(Arc::clone(&stop_reader));
    let (opened_tx, opened_rx) = mpsc::channel();
    let reader = {
        let stop = Arc::clone(&stop_reader);
        thread::spawn(move || read_output(dst, stop, opened_tx))
    };
    match opened_rx.recv_timeout(Duration::from_secs(5)) {
        Ok(Ok(())) => {}
        Ok(Err(why)) => return Err(SoakError::Harness(why)),
        Err(_) => {
            return Err(SoakError::Harness("the output reader did not start".into()));
        }
    }
    // Let the reader settle before the first frame.
    thread::sleep(Duration::from_millis(200));

    let stop_board = Arc::new(AtomicBool::new(false));
    let _stop_board_on_return = StopOnDrop(Arc::clone(&stop_board));
    let events: Arc<Mutex<Vec<LinkEvent>>> = Arc::new(Mutex::new(Vec::new()));
    let board_thread = {
        let (stop, events) = (Arc::clone(&stop_board), Arc::clone(&events));
        let src = src.clone();
        let mut board = board;
        thread::Builder::new()
            .name("soak-board".into())
            .spawn(move || -> BoardRun {
                let mut link = match replug_port {
                    Some(p) => p,
                    None => BoardPort::device(PathBuf::from(&src), 921_600)?,
                };
                let r = board::stream_observed(
                    &mut board,
                    &mut link,
                    || !stop.load(Ordering::Relaxed),
                    |e| {
                        if let Ok(mut v) = events.lock() {
                            v.push(e);
                        }
                    },
                )?;
                Ok(r)
            })
            .map_err(io_err("starting the board thread"))?
    };

    // Watch: the bridge alive, its memory, progress, Ctrl-C.
    let watch_start = Instant::now();
    let origin = loop {
        let first = events.lock().ok().and_then(|v| v.first().copied());
        if let Some(LinkEvent::Started(at)) = first {
            break at;
        }
        if board_thread.is_finished() || watch_start.elapsed() > Duration::from_secs(10) {
            stop_board.store(true, Ordering::Relaxed);
            let r = board_thread.join();
            let why = match r {
                Ok(Err(e)) => e.to_string(),
                _ => "the board did not start".into(),
            };
            return Err(SoakError::Harness(why));
        }
        thread::sleep(Duration::from_millis(5));
    };
    let since = |i: Instant| -> f64 {
        if i >= origin {
            (i - origin).as_secs_f64()
        } else {
            -(origin - i).as_secs_f64()
        }
    };
    let mut rss: Vec<(f64, u64)> = Vec::new();
    let mut rss_anon: Vec<u64> = Vec::new();
    let mut hwm = 0;
    let mut next_rss = 0.0;
    let mut next_progress = opts.progress_every_s.unwrap_or(f64::INFINITY);
    let mut early_exit: Option<ExitStatus> = None;
    let mut interrupted = false;
    let sample_memory = |rss: &mut Vec<(f64, u64)>, anon: &mut Vec<u64>, hwm: &mut u64| {
        if let Some((r, h, a)) = memory_kib(pid) {
            rss.push((since(Instant::now()), r));
            anon.push(a);
            *hwm = h;
        }
    };
    while !board_thread.is_finished() {
        let now = since(Instant::now());
        if now >= next_rss {
            sample_memory(&mut rss, &mut rss_anon, &mut hwm);
            next_rss += opts.rss_every_s;
        }
        if let Some(c) = reaper.child.as_mut()
            && let Ok(Some(st)) = c.try_wait()
        {
            early_exit = Some(st);
            stop_board.store(true, Ordering::Relaxed);
            break;
        }
        if STOP.load(Ordering::Relaxed) && !interrupted {
            interrupted = true;
            stop_board.store(true, Ordering::Relaxed);
        }
        if now >= next_progress {
            let n = events
                .lock()
                .map(|v| {
                    v.iter()
                        .filter(|e| matches!(e, LinkEvent::Down { .. }))
                        .count()
                })
                .unwrap_or(0);
            let r = rss.last().map_or(0, |r| r.1);
            w(
                out,
                format!(
                    "soak: {:>5.0} / {stream_s:.0} s, RSS {:.2} MiB, {n} absence(s)",
                    now,
                    r as f64 / 1024.0
                ),
            )?;
            next_progress += opts.progress_every_s.unwrap_or(f64::INFINITY);
        }
        thread::sleep(Duration::from_millis(50));
    }
    let board_run = board_thread.join();
    let streamed_s = since(Instant::now());
    if early_exit.is_none() {
        thread::sleep(SETTLE);
        sample_memory(&mut rss, &mut rss_anon, &mut hwm);
        if let Some(c) = reaper.child.as_mut()
            && let Ok(Some(st)) = c.try_wait()
        {
            early_exit = Some(st);
        }
    }
    let mut exit = None;
    if early_exit.is_none() {
        let sent = Command::new("kill")
            .args(["-INT", &pid.to_string()])
            .status()
            .map_err(io_err("running kill -INT"))?;
        if !sent.success() {
            return Err(SoakError::from(CheckError::Bridge {
                bin,
                why: format!("kill -INT {pid} failed ({sent})"),
            }));
        }
        exit = reaper.finish(EXIT_WAIT);
    }
    // The bridge is gone (or killed): its pipes close, the readers end.
    let _ = h_lines.join();
    let _ = h_err.join();
    stop_reader.store(true, Ordering::Relaxed);
    let read = reader
        .join()
        .map_err(|_| SoakError::Harness("the output reader thread panicked".into()))?;
    let stdout_text: Vec<String> = lines.try_iter().collect();
    let stderr_text: Vec<String> = err_lines.try_iter().collect();
    let stderr_tail = || {
        stderr_text
            .iter()
            .rev()
            .take(8)
            .rev()
            .cloned()
            .collect::<Vec<_>>()
            .join(" | ")
    };
    if let Some(st) = early_exit {
        return Err(SoakError::from(CheckError::Bridge {
            bin,
            why: format!(
                "exited with {st} {:.1} s into the soak; stderr: {}",
                streamed_s,
                stderr_tail()
            ),
        }));
    }
    let Some(exit) = exit else {
        return Err(SoakError::from(CheckError::Bridge {
            bin,
            why: format!(
                "did not exit within {} s of SIGINT (killed)",
                EXIT_WAIT.as_secs()
            ),
        }));
    };
    let board_report = match board_run {
        Ok(r) => r?,
        Err(_) => {
            return Err(SoakError::Harness("the board thread panicked".into()));
        }
    };
    let summary_text = stdout_text.join("\n");
    let bridge = BridgeSummary::parse(&summary_text).map_err(|why| {
        SoakError::from(CheckError::Bridge {
            bin: bin.clone(),
            why: format!(
                "{why} (exit {exit}); stdout: {summary_text}; stderr: {}",
                stderr_tail()
            ),
        })
    })?;
    let warn: Vec<String> = stderr_text
        .iter()
        .filter(|l| l.contains("WARN") || l.contains("ERROR"))
        .cloned()
        .collect();
    let events = events.lock().map(|v| v.clone()).unwrap_or_default();
    let mut report = analyse(
        opts,
        fe_hz,
        &read,
        &events,
        origin,
        streamed_s,
        board_report,
        bridge,
    );
    report.interrupted = interrupted;
    report.rss = rss;
    report.rss_anon = rss_anon;
    report.rss_hwm_kib = hwm;
    report.exit = exit.to_string();
    report.exit_ok = exit.success();
    report.warnings = (warn.len() as u64, warn.into_iter().take(20).collect());
    w(out, report.table(&opts.targets))?;
    Ok(report)
}

/// The figures from what was read and what the board did.
#[allow(clippy::too_many_arguments)]
fn analyse(
    opts: &SoakOptions,
    fe_hz: f64,
    read: &OutputRead,
    events: &[LinkEvent],
    origin: Instant,
    streamed_s: f64,
    board: StreamReport,
    bridge: BridgeSummary,
) -> SoakReport {
    let since = |i: Instant| -> f64 {
        if i >= origin {
            (i - origin).as_secs_f64()
        } else {
            -(origin - i).as_secs_f64()
        }
    };
    let mut r = SoakReport {
        scenario: opts.scenario.clone(),
        fe_hz,
        rate_hz: opts.rate_hz,
        disconnect_every_s: opts.disconnect_every_s,
        away_s: opts.away_s,
        corrupt_bytes: opts.corrupt_bytes,
        duration_s: streamed_s,
        rss_warmup_s: opts.rss_warmup_s,
        out_bytes: read.bytes,
        undecodable: read.undecodable,
        board,
        bridge,
        ..SoakReport::default()
    };
    let frames = &read.frames;
    // Frames missing before each frame, by the sequence numbers.
    let mut loss_before = vec![false; frames.len()];
    for i in 1..frames.len() {
        let gap = frames[i]
            .seq
            .wrapping_sub(frames[i - 1].seq.wrapping_add(1));
        if gap > 0 {
            loss_before[i] = true;
            r.seq_lost_frames += u64::from(gap);
        }
    }
    let lost_between = |a: usize, b: usize| loss_before[a + 1..=b].iter().any(|x| *x);
    // The clock offset: the least (arrival − time_usec).
    let mut offsets: Vec<f64> = frames
        .iter()
        .filter_map(|f| match f.msg {
            Msg::Flow { usec, .. } | Msg::Rad { usec, .. } => {
                Some(since(f.at) - usec as f64 * 1e-6)
            }
            _ => None,
        })
        .collect();
    let offset = offsets.iter().copied().fold(f64::INFINITY, f64::min);
    if offset.is_finite() {
        offsets.sort_by(f64::total_cmp);
        r.clock = (offset, offsets[offsets.len() / 2] - offset);
    }
    let t_of = |usec: u64| usec as f64 * 1e-6 + offset;

    // OPTICAL_FLOW: (frame index, time_usec, quality).
    let flow: Vec<(usize, u64, u8)> = frames
        .iter()
        .enumerate()
        .filter_map(|(i, f)| match f.msg {
            Msg::Flow { usec, quality } => Some((i, usec, quality)),
            _ => None,
        })
        .collect();
    r.flow_received = flow.len() as u64;
    let period_us = 1e6 / opts.rate_hz;
    if let (Some(a), Some(b)) = (flow.first(), flow.last()) {
        r.flow_span_s = (b.1 as f64 - a.1 as f64) * 1e-6;
    }
    for w in flow.windows(2) {
        let step = w[1].1 as f64 - w[0].1 as f64;
        if step <= 0.0 {
            r.flow_backwards += 1;
            continue;
        }
        let missing = ((step / period_us).round() as u64).saturating_sub(1);
        if step >= 1.5 * period_us {
            if lost_between(w[0].0, w[1].0) {
                r.flow_lost_slots += missing;
                continue;
            }
            r.flow_skipped_slots += missing;
        }
        r.flow_longest_step_ms = r.flow_longest_step_ms.max(step * 1e-3);
    }
    r.heartbeats = frames.iter().filter(|f| f.msg == Msg::Heartbeat).count() as u64;

    // The board's moments, s since it started.
    let mut absences: Vec<Absence> = Vec::new();
    for e in events {
        match *e {
            LinkEvent::Down { at, .. } => absences.push(Absence {
                down_s: since(at),
                up_s: None,
                aged_out_s: None,
                return_to_valid_s: None,
                reconnect_s: None,
            }),
            LinkEvent::Up { at, .. } => {
                if let Some(a) = absences.last_mut() {
                    a.up_s = Some(since(at));
                }
            }
            LinkEvent::Started(_) => {}
        }
    }
    let first_after = |t: f64, valid: bool| {
        flow.iter()
            .map(|f| (t_of(f.1), f.2))
            .find(|(ft, q)| *ft >= t && ((*q > 0) == valid))
            .map(|(ft, _)| ft)
    };
    r.cold_start_s = first_after(0.0, true);
    for a in &mut absences {
        a.aged_out_s = first_after(a.down_s, false).map(|t| t - a.down_s);
        if let Some(up) = a.up_s {
            a.return_to_valid_s = first_after(up, true).map(|t| t - up);
            a.reconnect_s = match (a.return_to_valid_s, r.cold_start_s) {
                (Some(v), Some(c)) => Some(v - c),
                _ => None,
            };
        }
    }
    // Connected windows: from the first valid message of each connection to the board leaving.
    let mut windows = Vec::new();
    let mut start = r.cold_start_s;
    for a in &absences {
        if let Some(s) = start {
            windows.push((s, a.down_s));
        }
        start = a.up_s.zip(a.return_to_valid_s).map(|(u, v)| u + v);
    }
    if let Some(s) = start {
        windows.push((s, streamed_s));
    }
    for f in &flow {
        let t = t_of(f.1);
        if windows.iter().any(|(a, b)| (*a..*b).contains(&t)) {
            r.connected_flow.0 += 1;
            r.connected_flow.1 += u64::from(f.2 > 0);
        }
    }
    // An absence, as far as the RAD gaps go: from leaving to the first valid message after the
    // return (or the end).
    let away: Vec<(f64, f64)> = absences
        .iter()
        .map(|a| {
            let end = match (a.up_s, a.return_to_valid_s) {
                (Some(u), Some(v)) => u + v,
                (Some(u), None) => u + opts.away_s.max(1.0),
                (None, _) => f64::INFINITY,
            };
            (a.down_s, end)
        })
        .collect();
    r.absences = absences;

    // OPTICAL_FLOW_RAD: (frame index, time_usec, integration_time_us).
    let rad: Vec<(usize, u64, u32)> = frames
        .iter()
        .enumerate()
        .filter_map(|(i, f)| match f.msg {
            Msg::Rad { usec, integ } => Some((i, usec, integ)),
            _ => None,
        })
        .collect();
    r.rad_received = rad.len() as u64;
    for w in rad.windows(2) {
        let prev = w[0].1 as i64;
        let start = w[1].1 as i64 - i64::from(w[1].2);
        let gap = |from: i64, to: i64| {
            let (a, b) = (t_of(from.max(0) as u64), t_of(to.max(0) as u64));
            RadGap {
                from_s: a,
                to_s: b,
                in_absence: away.iter().any(|(d, u)| a.min(b) < *u && a.max(b) > *d),
            }
        };
        if start == prev {
            r.rad_contiguous += 1;
        } else if start < prev {
            r.rad_overlaps.push(gap(start, prev));
        } else if lost_between(w[0].0, w[1].0) {
            r.rad_lost.push(gap(prev, start));
        } else {
            r.rad_gaps.push(gap(prev, start));
        }
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_accounted_within_what_the_unplugs_left_unread() {
        let mut r = SoakReport::default();
        r.board.board.frames_sent = 1000;
        r.board.board.frames_byte_corrupted = 40;
        r.bridge.samples_in = 960;
        assert!(r.samples_accounted());
        // Two frames short with nothing left unread: unexplained.
        r.bridge.samples_in = 958;
        assert!(!r.samples_accounted());
        // 60 bytes unread at one unplug: up to ⌈60/42⌉ + 1 = 3 frames.
        r.board.bytes_unread_at_unplug = 60;
        r.board.unplugs_with_unread = 1;
        assert_eq!(r.samples_lost_at_unplug_max(), 3);
        assert!(r.samples_accounted());
        r.bridge.samples_in = 956;
        assert!(!r.samples_accounted());
        // A full tty buffer: only a floor, no lower bound; taking more than sent never passes.
        r.board.unplugs_overflowed = 1;
        assert!(r.samples_accounted());
        r.bridge.samples_in = 961;
        assert!(!r.samples_accounted());
    }

    #[test]
    fn the_summary_parses_and_a_missing_line_is_named() {
        let text = "totflow summary (63.52 s)\n  samples in          57000\n  bad input skipped   2400\n  measurements        1 xcorr, 0 threshold\n  messages sent       6351 OPTICAL_FLOW, 6350 OPTICAL_FLOW_RAD, 64 HEARTBEAT\n  achieved flow rate  100.00 Hz\n  timing: stalls              2 (longest 30.1 ms, 45.0 ms in all, 40.0 ms of it waiting for a CPU)\n  out pty /dev/pts/3: 12765 frames sent, 4 dropped, 0 send errors, 0 received, 0 bad\n";
        let s = BridgeSummary::parse(text).unwrap();
        assert_eq!(s.duration_s, 63.52);
        assert_eq!((s.samples_in, s.bad_input), (57000, 2400));
        assert_eq!(s.sent, [6351, 6350, 64]);
        assert_eq!(s.achieved_hz, 100.0);
        assert_eq!(s.stalls.count, 2.0);
        assert_eq!(s.stalls.cpu_wait_ms, 40.0);
        assert_eq!(s.out, Some([12765, 4, 0]));
        assert_eq!(s.missing, None);
        let with_source = text.replace(
            "  measurements",
            "  source serial:/tmp/b/ttyBOARD:921600: 57000 samples, 2400 bad skipped, 2420 frames missing by sequence, reopened 3 time(s)\n  measurements",
        );
        assert_eq!(
            BridgeSummary::parse(&with_source).unwrap().missing,
            Some(2420)
        );
        let e = BridgeSummary::parse(&text.replace("samples in", "samples")).unwrap_err();
        assert!(e.contains("'samples in'"), "{e}");
        assert!(BridgeSummary::parse("").is_err());
    }

    #[test]
    fn the_schedule_sees_every_return() {
        let mut o = SoakOptions::new(PathBuf::from("totflow"));
        let (a, end) = o.schedule();
        assert_eq!(a.len(), 30);
        assert_eq!((a[0], a[29]), ((58.0, 60.0), (1798.0, 1800.0)));
        assert_eq!(end, 1800.0 + TAIL_S);
        o.duration_s = 60.0;
        o.disconnect_every_s = 20.0;
        let (a, end) = o.schedule();
        assert_eq!(a, vec![(18.0, 20.0), (38.0, 40.0), (58.0, 60.0)]);
        assert_eq!(end, 63.0);
        o.duration_s = 50.0;
        assert_eq!(o.schedule(), (vec![(18.0, 20.0), (38.0, 40.0)], 50.0));
        o.disconnect_every_s = 0.0;
        assert_eq!(o.schedule(), (vec![], 50.0));
    }

    #[test]
    fn bad_options_are_refused_with_a_reason() {
        let ok = SoakOptions::new(PathBuf::from("totflow"));
        assert!(ok.validate().is_ok());
        for (o, what) in [
            (
                SoakOptions {
                    away_s: 0.0,
                    ..ok.clone()
                },
                "--away",
            ),
            (
                SoakOptions {
                    disconnect_every_s: 1.0,
                    ..ok.clone()
                },
                "--disconnect-every",
            ),
            (
                SoakOptions {
                    corrupt_bytes: 2.0,
                    ..ok.clone()
                },
                "--corrupt-bytes",
            ),
            (
                SoakOptions {
                    duration_s: f64::NAN,
                    ..ok.clone()
                },
                "duration",
            ),
            (
                SoakOptions {
                    rss_warmup_s: 4000.0,
                    ..ok.clone()
                },
                "warm-up",
            ),
        ] {
            let e = o.validate().unwrap_err().to_string();
            assert!(e.contains(what), "{e}");
        }
    }

    fn frame(at: Instant, seq: u8, msg: Msg) -> RxFrame {
        RxFrame { at, seq, msg }
    }

    #[test]
    fn analysis_tells_lost_frames_from_gaps_and_maps_the_board_clock() {
        // 100 Hz from time_usec 1 s for 3 s; the reader sees each message 1 ms after it is due,
        // the board started at time_usec 0.5 s (its wall origin), left at 1.5 s, was back at 2 s.
        let o = SoakOptions {
            duration_s: 3.0,
            rss_warmup_s: 0.0,
            ..SoakOptions::new(PathBuf::from("totflow"))
        };
        let origin = Instant::now();
        let wall = |usec: u64| origin + Duration::from_micros(usec - 500_000 + 1_000);
        let mut frames = Vec::new();
        let mut seq = 0u8;
        let mut prev_rad = 990_000u64;
        for k in 0..300u64 {
            let usec = 1_000_000 + k * 10_000;
            // Invalid before 0.6 s (cold start), from 1.75 s (aged out 0.25 s after leaving) to
            // 2.6 s (0.6 s after the return).
            let t_board = usec - 500_000;
            let q = if (1_750_000..2_600_000).contains(&t_board) || t_board < 600_000 {
                0
            } else {
                200
            };
            // Lost on the pty: both messages of k = 50..52 (the sequence jumps).
            if (50..53).contains(&k) {
                seq = seq.wrapping_add(2);
                prev_rad = usec;
                continue;
            }
            frames.push(frame(wall(usec), seq, Msg::Flow { usec, quality: q }));
            // A real gap (sequence intact) at 3.2 s, outside the absence.
            let start = if k == 270 { prev_rad + 5_000 } else { prev_rad };
            frames.push(frame(
                wall(usec),
                seq.wrapping_add(1),
                Msg::Rad {
                    usec,
                    integ: (usec - start) as u32,
                },
            ));
            seq = seq.wrapping_add(2);
            prev_rad = usec;
        }
        let read = OutputRead {
            frames,
            ..OutputRead::default()
        };
        let events = [
            LinkEvent::Started(origin),
            LinkEvent::Down {
                at: origin + Duration::from_millis(1500),
                t_us: 1_500_000,
            },
            LinkEvent::Up {
                at: origin + Duration::from_millis(2000),
                t_us: 2_000_000,
            },
        ];
        let r = analyse(
            &o,
            1000.0,
            &read,
            &events,
            origin,
            3.5,
            StreamReport::default(),
            BridgeSummary::default(),
        );
        // Offset: arrival − time_usec = −0.5 s + 1 ms; message times come out 1 ms late.
        assert!((r.clock.0 - (-0.499)).abs() < 1e-6, "{:?}", r.clock);
        assert_eq!(r.flow_received, 297);
        assert_eq!(r.seq_lost_frames, 6);
        assert_eq!((r.flow_lost_slots, r.flow_skipped_slots), (3, 0));
        assert!(
            (r.flow_rate_hz() - 100.0).abs() < 1e-9,
            "{}",
            r.flow_rate_hz()
        );
        assert_eq!(r.rad_lost.len(), 1);
        assert_eq!(r.rad_gaps.len(), 1, "{:?}", r.rad_gaps);
        assert!(
            (r.rad_gaps[0].to_s - 3.196).abs() < 1e-6,
            "{:?}",
            r.rad_gaps
        );
        assert_eq!(r.rad_gaps_outside(), 1);
        assert!(r.rad_overlaps.is_empty());
        assert_eq!(r.rad_contiguous, 297 - 1 - 2);
        // Cold start 0.6 s, aged out 0.25 s, valid 0.6 s after the return: + 1 ms of mapping each.
        let c = r.cold_start_s.unwrap();
        assert!((c - 0.601).abs() < 1e-6, "{c}");
        let a = &r.absences[0];
        assert!((a.aged_out_s.unwrap() - 0.251).abs() < 1e-6, "{a:?}");
        assert!((a.return_to_valid_s.unwrap() - 0.601).abs() < 1e-6, "{a:?}");
        assert!(a.reconnect_s.unwrap().abs() < 1e-6, "{a:?}");
        assert_eq!(r.connected_flow.0, r.connected_flow.1);
        assert!(r.connected_flow.0 > 150, "{:?}", r.connected_flow);
        // A real gap outside an absence is a missed target.
        let f = r.failures(&SoakTargets::default());
        assert!(f.iter().any(|x| x.contains("outside the board")), "{f:?}");
    }
}
