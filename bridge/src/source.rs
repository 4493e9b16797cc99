//! Sample sources: one trait, one backend per kind of address
//! (`sim[:SCENARIO]`, `replay:PATH.csv`, `serial:PATH:BAUD`, `pty`).
//!
//! A source hands out [`SourceEvent`]s: samples, bad input it skipped (with
//! the reason, for the log and the counters), "nothing yet" and the end.
//! Live sources (a sensor board on a serial port or a pty) survive the port
//! going away: they log it, retry with backoff and resume when it is back.

use std::fmt;
use std::str::FromStr;
use std::time::Duration;

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};

use crate::port::Port;
use totflow_core::wire::frame::{Frame, FrameDecoder};
use totflow_core::{Sample, TimeUs};
use totflow_hil::replay::{ReplayError, ReplayReader};

/// Default scenario of the `sim` source.
pub const DEFAULT_SCENARIO: &str = "paper-flight";

/// A parsed `--source` address.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SourceSpec {
    /// The built-in simulated retina running a named scenario.
    Sim {
        /// Scenario name (`totflow-hil scenarios`).
        scenario: String,
    },
    /// A replay file, v1.
    Replay {
        /// Path of the CSV file.
        path: String,
    },
    /// A sensor board streaming sample frames on a serial port.
    Serial {
        /// Device path.
        path: String,
        /// Baud rate.
        baud: u32,
    },
    /// A virtual serial port created for a board to connect to.
    Pty,
}

/// A source address that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// Not one of the address forms.
    #[error(
        "bad --source '{0}': expected sim[:SCENARIO], replay:PATH.csv, serial:PATH:BAUD or pty"
    )]
    Syntax(String),
    /// Unknown scenario or bad simulator settings.
    #[error("sim source: {0}")]
    Sim(#[from] totflow_hil::sim::SimError),
    /// The replay file cannot be read.
    #[error("replay source: {0}")]
    Replay(#[from] ReplayError),
    /// The serial port or pty cannot be opened.
    #[error("serial source {path}: {source}")]
    Port {
        /// The device.
        path: String,
        /// Why.
        source: serialport::Error,
    },
}

impl FromStr for SourceSpec {
    type Err = SourceError;
    fn from_str(s: &str) -> Result<Self, SourceError> {
        let bad = || SourceError::Syntax(s.to_string());
        if s == "sim" {
            return Ok(SourceSpec::Sim {
                scenario: DEFAULT_SCENARIO.into(),
            });
        }
        if s == "pty" {
            return Ok(SourceSpec::Pty);
        }
        if let Some(name) = s.strip_prefix("sim:") {
            return if name.is_empty() {
                Err(bad())
            } else {
                Ok(SourceSpec::Sim {
                    scenario: name.into(),
                })
            };
        }
        if let Some(path) = s.strip_prefix("replay:") {
            return if path.is_empty() {
                Err(bad())
            } else {
                Ok(SourceSpec::Replay { path: path.into() })
            };
        }
        if let Some(rest) = s.strip_prefix("serial:") {
            let (path, baud) = rest.rsplit_once(':').ok_or_else(bad)?;
            let baud: u32 = baud.parse().map_err(|_| bad())?;
            if path.is_empty() || baud == 0 {
                return Err(bad());
            }
            return Ok(SourceSpec::Serial {
                path: path.into(),
                baud,
            });
        }
        Err(bad())
    }
}

impl fmt::Display for SourceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SourceSpec::Sim { scenario } => write!(f, "sim:{scenario}"),
            SourceSpec::Replay { path } => write!(f, "replay:{path}"),
            SourceSpec::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
            SourceSpec::Pty => write!(f, "pty"),
        }
    }
}

/// What a source has for the bridge.
#[derive(Clone, Debug, PartialEq)]
pub enum SourceEvent {
    /// One sample.
    Sample(Sample),
    /// The source restarted its clock (a board's `RESTART` flag): the samples that follow are on
    /// a new time base.
    Restart,
    /// Input that was skipped: how many items (rows, frames) and the reason (already counted in
    /// the source's [`SourceStats::bad`]).
    Bad(u64, String),
    /// The vehicle's body rates `(p, q)` (rad/s, MAVLink body axes) at `t` on this source's
    /// clock: a replay's `gyro_x_dps`/`gyro_y_dps` columns (the recording's gyro). Comes just
    /// before the sample of the same row.
    Rates {
        /// Time of the row.
        t: TimeUs,
        /// Roll rate, rad/s.
        p: f64,
        /// Pitch rate, rad/s.
        q: f64,
    },
    /// Nothing available within the wait.
    Idle,
    /// No more samples, ever (end of file or scenario).
    End,
    /// A fatal error (strict replay mode).
    Fatal(String),
}

/// Counters of a source.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SourceStats {
    /// Samples delivered.
    pub samples: u64,
    /// Bad rows or corrupt frames skipped.
    pub bad: u64,
    /// Frames missing according to the board's sequence numbers.
    pub missing: u64,
    /// Times the port was (re)opened after a loss.
    pub reconnects: u64,
    /// A device missing at start that has not appeared yet ([`Port::open_device_or_wait`]).
    pub waiting: bool,
}

/// A sample source. Only [`Source::poll`] is required.
pub trait Source {
    /// The next event, waiting at most `wait` (live sources only; files and
    /// the simulator never wait).
    fn poll(&mut self, wait: Duration) -> SourceEvent;
    /// Whether samples arrive in real time by nature (a board), rather than
    /// as fast as they are read (a file, the simulator).
    fn is_live(&self) -> bool {
        false
    }
    /// For the operator, e.g. `pty /dev/pts/4`.
    fn describe(&self) -> String {
        String::from("source")
    }
    /// Counters.
    fn stats(&self) -> SourceStats {
        SourceStats::default()
    }
}

/// An opened source, with what the operator must be told about it.
pub struct OpenedSource {
    /// The source.
    pub source: Box<dyn Source>,
    /// For `pty`: the slave path the board must open; `None` otherwise.
    pub pty_path: Option<String>,
}

/// Opens one source per retina: `specs[i]` mounted at `yaws_deg[i]`. Several `sim:` sources are
/// retinas of one simulated vehicle: a rig scenario (`totflow-hil scenarios`) renders each at its
/// own mount yaw from the same pose; a one-axis scenario has one retina only.
/// `wait`: a serial device not there yet is waited for (see [`open`]).
pub fn open_all(
    specs: &[SourceSpec],
    yaws_deg: &[f64],
    strict: bool,
    wait: bool,
) -> Result<Vec<OpenedSource>, SourceError> {
    let sims: Vec<(usize, &str)> = specs
        .iter()
        .enumerate()
        .filter_map(|(i, s)| match s {
            SourceSpec::Sim { scenario } => Some((i, scenario.as_str())),
            _ => None,
        })
        .collect();
    let rig = match sims.first() {
        Some(&(_, name)) if totflow_hil::scenario::RigScenario::find(name).is_some() => {
            let yaws: Vec<f64> = sims
                .iter()
                .map(|&(i, _)| yaws_deg.get(i).copied().unwrap_or(0.0))
                .collect();
            Some(SharedRig::open(name, &yaws)?)
        }
        Some(&(_, name)) if sims.len() > 1 => {
            return Err(SourceError::Syntax(format!(
                "sim:{name} given {} times: a one-axis scenario has one retina; several sim retinas need a rig scenario (e.g. sim:square)",
                sims.len()
            )));
        }
        _ => None,
    };
    let mut out = Vec::with_capacity(specs.len());
    let mut k = 0;
    for s in specs {
        match (s, &rig) {
            (SourceSpec::Sim { .. }, Some(r)) => {
                out.push(OpenedSource {
                    source: Box::new(RigSimSource::new(r.clone(), k)),
                    pty_path: None,
                });
                k += 1;
            }
            _ => out.push(open(s, strict, wait)?),
        }
    }
    Ok(out)
}

/// One simulated vehicle carrying several retinas, shared by their sources: each instant is
/// simulated once and its retinas' samples queued for their sources.
#[derive(Clone)]
pub struct SharedRig {
    inner: std::rc::Rc<std::cell::RefCell<RigFeed>>,
    name: String,
}

struct RigFeed {
    sim: totflow_hil::rig::RigSimulator,
    queues: Vec<VecDeque<Sample>>,
    ended: bool,
}

impl SharedRig {
    /// Rig scenario `name` with retinas at `yaws_deg`.
    pub fn open(name: &str, yaws_deg: &[f64]) -> Result<SharedRig, SourceError> {
        let sc = totflow_hil::scenario::RigScenario::by_name(name)
            .map_err(|e| SourceError::Syntax(format!("sim:{name}: {e}")))?;
        let sim = sc
            .simulator(
                &totflow_hil::SimOptions {
                    seed: 1,
                    ..Default::default()
                },
                yaws_deg,
            )
            .map_err(|e| SourceError::Syntax(format!("sim:{name}: {e}")))?;
        Ok(SharedRig {
            inner: std::rc::Rc::new(std::cell::RefCell::new(RigFeed {
                sim,
                queues: vec![VecDeque::new(); yaws_deg.len()],
                ended: false,
            })),
            name: name.to_string(),
        })
    }

    fn next(&self, k: usize) -> Option<Sample> {
        let mut f = self.inner.borrow_mut();
        if f.queues.get(k).is_some_and(VecDeque::is_empty) && !f.ended {
            match f.sim.next_instant() {
                Some(s) => {
                    for (q, r) in f.queues.iter_mut().zip(s.retinas) {
                        q.push_back(r.sample);
                    }
                }
                None => f.ended = true,
            }
        }
        f.queues.get_mut(k).and_then(VecDeque::pop_front)
    }
}

/// One retina of a [`SharedRig`].
pub struct RigSimSource {
    rig: SharedRig,
    index: usize,
    stats: SourceStats,
}

impl RigSimSource {
    /// Retina `index` of `rig`.
    pub fn new(rig: SharedRig, index: usize) -> RigSimSource {
        RigSimSource {
            rig,
            index,
            stats: SourceStats::default(),
        }
    }
}

impl Source for RigSimSource {
    fn poll(&mut self, _wait: Duration) -> SourceEvent {
        match self.rig.next(self.index) {
            Some(s) => {
                self.stats.samples += 1;
                SourceEvent::Sample(s)
            }
            None => SourceEvent::End,
        }
    }
    fn describe(&self) -> String {
        format!("sim:{} retina {}", self.rig.name, self.index)
    }
    fn stats(&self) -> SourceStats {
        self.stats
    }
}

/// Opens the source for `spec`. `strict` makes a replay stop at its first bad row; `wait` makes a
/// serial device that is not there yet a source that waits for it (else that is an error).
pub fn open(spec: &SourceSpec, strict: bool, wait: bool) -> Result<OpenedSource, SourceError> {
    let source: Box<dyn Source> = match spec {
        SourceSpec::Sim { scenario } => Box::new(SimSource::new(scenario)?),
        SourceSpec::Replay { path } => Box::new(ReplaySource::new(path, strict)?),
        SourceSpec::Serial { path, baud } => Box::new(BoardSource::serial(path, *baud, wait)?),
        SourceSpec::Pty => {
            let board = BoardSource::pty()?;
            let pty_path = board.pty_path().map(str::to_string);
            return Ok(OpenedSource {
                source: Box::new(board),
                pty_path,
            });
        }
    };
    Ok(OpenedSource {
        source,
        pty_path: None,
    })
}

/// The built-in simulated retina.
pub struct SimSource {
    sim: totflow_hil::Simulator,
    name: String,
    stats: SourceStats,
}

impl SimSource {
    /// Runs scenario `name` with its defaults.
    pub fn new(name: &str) -> Result<SimSource, SourceError> {
        let sc = totflow_hil::Scenario::by_name(name)?;
        let sim = sc.simulator(&totflow_hil::SimOptions {
            seed: 1,
            ..Default::default()
        })?;
        Ok(SimSource {
            sim,
            name: name.to_string(),
            stats: SourceStats::default(),
        })
    }
}

impl Source for SimSource {
    fn poll(&mut self, _wait: Duration) -> SourceEvent {
        match self.sim.next_sample() {
            Some(s) => {
                self.stats.samples += 1;
                SourceEvent::Sample(s.sample)
            }
            None => SourceEvent::End,
        }
    }
    fn describe(&self) -> String {
        format!("sim:{}", self.name)
    }
    fn stats(&self) -> SourceStats {
        self.stats
    }
}

/// A replay file. Its optional `gyro_x_dps` and `gyro_y_dps` columns (the extra columns
/// `totflow-hil sim --truth-columns` writes: the body rates about x and y, °/s) are the
/// recording's gyro: each row's rates come as a [`SourceEvent::Rates`] before its sample. A file
/// with `gyro_y_dps` alone (the one-axis simulator's pitch rate) gives `p = 0`: no roll is
/// corrected, and an unmeasured x axis is filled as without rates. A row
/// whose gyro cell is not a finite number within a gyro's range keeps its sample and gives no
/// rates (counted in [`ReplaySource::bad_gyro`], logged once).
pub struct ReplaySource {
    rd: ReplayReader<std::io::BufReader<std::fs::File>>,
    strict: bool,
    path: String,
    stats: SourceStats,
    /// Indices of gyro_x_dps (if any) and gyro_y_dps among the extra columns.
    gyro_cols: Option<(Option<usize>, usize)>,
    pending: Option<Sample>,
    bad_gyro: u64,
}

/// Largest gyro reading a replay may carry, °/s (a 2000 °/s gyro's range).
const MAX_GYRO_DPS: f64 = 2000.0;

impl ReplaySource {
    /// Opens `path`.
    pub fn new(path: &str, strict: bool) -> Result<ReplaySource, SourceError> {
        let rd = ReplayReader::open(path)?.strict(strict);
        let col = |name: &str| rd.extra_columns().iter().position(|c| c == name);
        let gyro_cols = col("gyro_y_dps").map(|y| (col("gyro_x_dps"), y));
        Ok(ReplaySource {
            rd,
            strict,
            path: path.to_string(),
            stats: SourceStats::default(),
            gyro_cols,
            pending: None,
            bad_gyro: 0,
        })
    }

    /// Whether the file has gyro columns.
    pub fn has_gyro(&self) -> bool {
        self.gyro_cols.is_some()
    }

    /// Rows whose gyro cells were unusable.
    pub fn bad_gyro(&self) -> u64 {
        self.bad_gyro
    }

    fn gyro(&mut self) -> Option<(f64, f64)> {
        let (ix, iy) = self.gyro_cols?;
        let ex = self.rd.last_extras();
        let cell = |k: usize| {
            ex.get(k)
                .and_then(|c| c.parse::<f64>().ok())
                .filter(|v| v.is_finite() && v.abs() <= MAX_GYRO_DPS)
        };
        let x = match ix {
            Some(ix) => cell(ix),
            None => Some(0.0),
        };
        match (x, cell(iy)) {
            (Some(x), Some(y)) => Some((x.to_radians(), y.to_radians())),
            _ => {
                self.bad_gyro += 1;
                if self.bad_gyro == 1 {
                    tracing::warn!(
                        "replay:{}: a row's gyro_x_dps/gyro_y_dps is not a number within ±{MAX_GYRO_DPS} °/s: its rates are skipped (counted)",
                        self.path
                    );
                }
                None
            }
        }
    }
}

impl Source for ReplaySource {
    fn poll(&mut self, _wait: Duration) -> SourceEvent {
        if let Some(s) = self.pending.take() {
            return SourceEvent::Sample(s);
        }
        match self.rd.next_sample() {
            Some(Ok(s)) => {
                self.stats.samples += 1;
                if let Some((p, q)) = self.gyro() {
                    self.pending = Some(s);
                    return SourceEvent::Rates { t: s.t, p, q };
                }
                SourceEvent::Sample(s)
            }
            Some(Err(e)) => {
                self.stats.bad += 1;
                if self.strict {
                    SourceEvent::Fatal(e.to_string())
                } else {
                    SourceEvent::Bad(1, e.to_string())
                }
            }
            None => SourceEvent::End,
        }
    }
    fn describe(&self) -> String {
        format!("replay:{}", self.path)
    }
    fn stats(&self) -> SourceStats {
        self.stats
    }
}

/// A sensor board streaming sample frames (format in the README), on a
/// serial device or on a pty we create.
///
/// The port is read by a thread of its own, which decodes the frames and hands them over through
/// a bounded channel: the bridge's schedule never waits in the kernel's tty layer. (Measured with
/// the bridge's `timing: stalls` under `stress-ng --cpu 2`: with the reads on the schedule's
/// thread, a pty read now and then slept 0.2–0.5 s while the kernel worker that moves pty data
/// waited for a CPU, and the messages' schedule skipped that long.)
pub struct BoardSource {
    rx: mpsc::Receiver<Frame>,
    shared: Arc<Mutex<ReaderState>>,
    stop: Arc<AtomicBool>,
    reader: Option<std::thread::JoinHandle<()>>,
    describe: String,
    pty_path: Option<String>,
    /// Frames received and not handed out yet.
    frames: VecDeque<Frame>,
    /// The last frame handed out was a restart and its sample is still to come.
    restart_sent: bool,
    stats: SourceStats,
    seen_corrupt: u64,
}

/// What the reader thread knows that the source reports.
#[derive(Clone, Copy, Debug, Default)]
struct ReaderState {
    decoder: totflow_core::wire::frame::DecoderStats,
    reconnects: u64,
    waiting: bool,
}

/// Frames the channel holds (16 s at 1 kHz): beyond, the reader waits and the kernel buffers.
const FRAME_QUEUE: usize = 16_384;
/// Longest wait of one read in the reader thread (bounds how long a stop takes).
const READER_WAIT: Duration = Duration::from_millis(20);

impl BoardSource {
    /// A board on the serial device `path`; with `wait`, one that is not there yet is waited
    /// for ([`Port::open_device_or_wait`]).
    pub fn serial(path: &str, baud: u32, wait: bool) -> Result<BoardSource, SourceError> {
        let port = Port::open_device_maybe_waiting(path, baud, wait).map_err(|source| {
            SourceError::Port {
                path: path.into(),
                source,
            }
        })?;
        Self::with(port)
    }

    /// A pty for a board to connect to, at [`Self::pty_path`].
    pub fn pty() -> Result<BoardSource, SourceError> {
        let port = Port::open_pty().map_err(|source| SourceError::Port {
            path: "pty".into(),
            source,
        })?;
        Self::with(port)
    }

    /// For a pty source: the slave path the board must open.
    pub fn pty_path(&self) -> Option<&str> {
        self.pty_path.as_deref()
    }

    fn with(mut port: Port) -> Result<BoardSource, SourceError> {
        let describe = port.describe();
        let pty_path = port.pty_path().map(str::to_owned);
        let (tx, rx) = mpsc::sync_channel(FRAME_QUEUE);
        let shared = Arc::new(Mutex::new(ReaderState {
            waiting: port.awaited(),
            ..ReaderState::default()
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (sh, st) = (Arc::clone(&shared), Arc::clone(&stop));
        let reader = std::thread::Builder::new()
            .name("board-reader".into())
            .spawn(move || {
                let mut dec = FrameDecoder::new();
                let mut buf = vec![0u8; 4096];
                while !st.load(Ordering::Relaxed) {
                    // A loss is logged and retried by the port; the decoder resynchronises on
                    // whatever comes after it.
                    let n = port.read(&mut buf, READER_WAIT).unwrap_or(0);
                    for f in dec.frames(&buf[..n]) {
                        if tx.send(f).is_err() {
                            return;
                        }
                    }
                    if let Ok(mut s) = sh.lock() {
                        s.decoder = dec.stats();
                        s.reconnects = port.reconnects();
                        s.waiting = port.awaited();
                    }
                }
            })
            .map_err(|e| SourceError::Port {
                path: describe.clone(),
                source: serialport::Error::from(e),
            })?;
        Ok(BoardSource {
            rx,
            shared,
            stop,
            reader: Some(reader),
            describe,
            pty_path,
            frames: VecDeque::new(),
            restart_sent: false,
            stats: SourceStats::default(),
            seen_corrupt: 0,
        })
    }

    fn state(&self) -> ReaderState {
        self.shared.lock().map(|s| *s).unwrap_or_default()
    }
}

impl Drop for BoardSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Unblock a reader waiting for room in a full channel.
        while self.rx.try_recv().is_ok() {}
        if let Some(h) = self.reader.take() {
            let _ = h.join();
        }
    }
}

impl Source for BoardSource {
    fn poll(&mut self, wait: Duration) -> SourceEvent {
        if self.frames.is_empty() {
            // Wait the whole `wait` (the pacer's, until the next message at most) and take what
            // came: samples only matter when a message is due, and one wake-up per pass costs
            // less than one per frame.
            if !wait.is_zero() {
                crate::machine::sleep(wait);
            }
            let first = self
                .rx
                .try_recv()
                .map_err(|e| e == mpsc::TryRecvError::Disconnected);
            match first {
                Ok(f) => {
                    self.frames.push_back(f);
                    self.frames.extend(self.rx.try_iter().take(FRAME_QUEUE));
                }
                Err(true) => {
                    return SourceEvent::Fatal(format!("{}: its reader stopped", self.describe));
                }
                Err(false) => {}
            }
        }
        match self.frames.front().copied() {
            Some(f) if f.is_restart() && !self.restart_sent => {
                // The restart first, then (next poll) its sample.
                self.restart_sent = true;
                SourceEvent::Restart
            }
            Some(f) => {
                self.frames.pop_front();
                self.restart_sent = false;
                self.stats.samples += 1;
                SourceEvent::Sample(f.sample())
            }
            None => self.corrupt_or_idle(),
        }
    }
    fn is_live(&self) -> bool {
        true
    }
    fn describe(&self) -> String {
        self.describe.clone()
    }
    fn stats(&self) -> SourceStats {
        let st = self.state();
        SourceStats {
            bad: st.decoder.corrupt,
            missing: st.decoder.missing_frames,
            reconnects: st.reconnects,
            waiting: st.waiting,
            ..self.stats
        }
    }
}

impl BoardSource {
    fn corrupt_or_idle(&mut self) -> SourceEvent {
        let c = self.state().decoder.corrupt;
        if c > self.seen_corrupt {
            let n = c - self.seen_corrupt;
            self.seen_corrupt = c;
            return SourceEvent::Bad(n, format!("{n} corrupt sample frame(s) skipped"));
        }
        SourceEvent::Idle
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_and_print() {
        for s in [
            "sim:paper-steps",
            "replay:a.csv",
            "serial:/dev/ttyUSB0:921600",
            "pty",
        ] {
            assert_eq!(s.parse::<SourceSpec>().unwrap().to_string(), s);
        }
        assert_eq!(
            "sim".parse::<SourceSpec>().unwrap().to_string(),
            "sim:paper-flight"
        );
        for bad in [
            "",
            "sim:",
            "serial:/dev/x",
            "serial:/dev/x:fast",
            "udp:1",
            "replay:",
        ] {
            let e = bad.parse::<SourceSpec>().unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("expected"), "{e}");
        }
        assert!(
            open(
                &SourceSpec::Sim {
                    scenario: "nope".into()
                },
                false,
                false
            )
            .is_err()
        );
        assert!(
            open(
                &SourceSpec::Replay {
                    path: "/nonexistent.csv".into()
                },
                false,
                false
            )
            .is_err()
        );
    }

    #[test]
    fn a_missing_board_device_is_waited_for_and_says_so() {
        let path = "/dev/totflow-no-such-board";
        assert!(BoardSource::serial(path, 921_600, false).is_err());
        let mut src = BoardSource::serial(path, 921_600, true).expect("waits");
        assert!(src.stats().waiting, "{:?}", src.stats());
        assert_eq!(src.poll(Duration::from_millis(30)), SourceEvent::Idle);
        assert_eq!(src.stats().reconnects, 0);
    }

    #[test]
    fn a_replays_gyro_columns_come_as_rates_before_each_sample() {
        let dir = std::env::temp_dir().join(format!("totflow-gyro-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("g.csv");
        let px = (0..12).map(|_| "0.5").collect::<Vec<_>>().join(",");
        let cols = (0..12)
            .map(|k| format!("p{k}"))
            .collect::<Vec<_>>()
            .join(",");
        std::fs::write(
            &path,
            format!(
                "t_s,{cols},gyro_x_dps,gyro_y_dps\n0.000,{px},10,-20\n0.001,{px},nan,1\n0.002,{px},3000,0\n0.003,{px},0.5,0.25\n"
            ),
        )
        .unwrap();
        let mut src = ReplaySource::new(path.to_str().unwrap(), false).unwrap();
        assert!(src.has_gyro());
        let mut ev = Vec::new();
        loop {
            match src.poll(Duration::ZERO) {
                SourceEvent::End => break,
                e => ev.push(e),
            }
        }
        let rates: Vec<(i64, f64, f64)> = ev
            .iter()
            .filter_map(|e| match e {
                SourceEvent::Rates { t, p, q } => Some((t.0, *p, *q)),
                _ => None,
            })
            .collect();
        let samples = ev
            .iter()
            .filter(|e| matches!(e, SourceEvent::Sample(_)))
            .count();
        // Every row's sample; rates only for the two rows with sane gyro cells (NaN and a value
        // beyond a gyro's range are skipped and counted), each just before its sample.
        assert_eq!(samples, 4);
        assert_eq!(rates.len(), 2);
        assert_eq!(rates[0].0, 0);
        assert!((rates[0].1 - 10f64.to_radians()).abs() < 1e-12);
        assert!((rates[0].2 + 20f64.to_radians()).abs() < 1e-12);
        assert_eq!(rates[1].0, 3000);
        assert!(
            matches!(ev[0], SourceEvent::Rates { .. }) && matches!(ev[1], SourceEvent::Sample(_))
        );
        assert_eq!(src.bad_gyro(), 2);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn sim_source_streams_samples_in_order() {
        use totflow_core::TimeUs;
        let mut s = open(&"sim:reverse".parse().unwrap(), false, false)
            .unwrap()
            .source;
        let mut last = None;
        for _ in 0..1000 {
            match s.poll(Duration::ZERO) {
                SourceEvent::Sample(x) => {
                    assert!(last.is_none_or(|l: TimeUs| x.t > l));
                    last = Some(x.t);
                }
                e => panic!("{e:?}"),
            }
        }
    }

    #[test]
    fn a_board_on_our_pty_is_read_and_survives_a_reconnect() {
        use std::io::Write;
        use std::time::Instant;
        use totflow_core::wire::frame::Frame;
        let mut src = BoardSource::pty().unwrap();
        let path = src.pty_path().unwrap().to_string();
        assert_eq!(src.describe(), format!("pty {path}"));
        let frame = |seq: u32| {
            Frame {
                seq,
                t_us: 1_000_000 + seq as u64 * 1000,
                codes: [512; 12],
                flags: 0,
            }
            .encode()
        };
        let mut got = 0;
        for round in 0..2u32 {
            let mut board = serialport::new(&path, 921_600)
                .exclusive(false)
                .open()
                .unwrap();
            for i in 0..20 {
                let seq = round * 100 + i;
                let mut bytes = frame(seq).to_vec();
                if i == 10 {
                    bytes[20] ^= 0xFF; // one corrupt frame
                }
                board.write_all(&bytes).unwrap();
            }
            board.write_all(b"garbage").unwrap();
            drop(board);
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_millis(500) {
                if let SourceEvent::Sample(_) = src.poll(Duration::from_millis(5)) {
                    got += 1;
                }
            }
        }
        assert_eq!(got, 38);
        assert!(src.stats().bad >= 2, "{:?}", src.stats());
    }
}
