//! Sample sources: one trait, one backend per kind of address
//! (`sim[:SCENARIO]`, `replay:PATH.csv`, `serial:PATH:BAUD`, `pty`).
//!
//! A source hands out [`SourceEvent`]s: samples, bad input it skipped (with
//! the reason, for the log and the counters), "nothing yet" and the end.
//! Live sources (a sensor board on a serial port or a pty) survive the port
//! going away: they log it, retry with backoff and resume when it is back.

use std::fmt;
use std::str::FromStr;
use std::time::{Duration, Instant};

use std::collections::VecDeque;

use serialport::SerialPort;
use totflow_core::Sample;
use totflow_core::wire::frame::{Frame, FrameDecoder};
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
    /// Input that was skipped, with the reason (already counted).
    Bad(String),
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

/// Opens the source for `spec`. `strict` makes a replay stop at its first bad row.
pub fn open(spec: &SourceSpec, strict: bool) -> Result<Box<dyn Source>, SourceError> {
    Ok(match spec {
        SourceSpec::Sim { scenario } => Box::new(SimSource::new(scenario)?),
        SourceSpec::Replay { path } => Box::new(ReplaySource::new(path, strict)?),
        SourceSpec::Serial { path, baud } => Box::new(BoardSource::serial(path, *baud)?),
        SourceSpec::Pty => Box::new(BoardSource::pty()?),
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

/// A replay file.
pub struct ReplaySource {
    rd: ReplayReader<std::io::BufReader<std::fs::File>>,
    strict: bool,
    path: String,
    stats: SourceStats,
}

impl ReplaySource {
    /// Opens `path`.
    pub fn new(path: &str, strict: bool) -> Result<ReplaySource, SourceError> {
        let rd = ReplayReader::open(path)?.strict(strict);
        Ok(ReplaySource {
            rd,
            strict,
            path: path.to_string(),
            stats: SourceStats::default(),
        })
    }
}

impl Source for ReplaySource {
    fn poll(&mut self, _wait: Duration) -> SourceEvent {
        match self.rd.next_sample() {
            Some(Ok(s)) => {
                self.stats.samples += 1;
                SourceEvent::Sample(s)
            }
            Some(Err(e)) => {
                self.stats.bad += 1;
                if self.strict {
                    SourceEvent::Fatal(e.to_string())
                } else {
                    SourceEvent::Bad(e.to_string())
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

/// Backoff between attempts to reopen a lost port.
const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);

enum Port {
    /// A device path, reopened when lost.
    Device {
        path: String,
        baud: u32,
        port: Option<Box<dyn SerialPort>>,
        retry_at: Instant,
        backoff: Duration,
    },
    /// Our own pty: the master we read, and the slave kept open so the
    /// master never sees a hang-up when the board closes its end.
    Pty {
        master: serialport::TTYPort,
        _slave: serialport::TTYPort,
        path: String,
    },
}

/// A sensor board streaming sample frames (format in the README), on a
/// serial device or on a pty we create.
pub struct BoardSource {
    port: Port,
    dec: FrameDecoder,
    /// Frames decoded and not handed out yet (a read may complete several).
    frames: VecDeque<Frame>,
    /// The last frame handed out was a restart and its sample is still to come.
    restart_sent: bool,
    buf: Vec<u8>,
    stats: SourceStats,
    seen_corrupt: u64,
    lost_logged: bool,
}

/// Reads what a port has within `wait`; "nothing yet" is `Ok(0)`, anything
/// else (a hang-up, the device gone) is an error.
fn read_port(p: &mut dyn SerialPort, buf: &mut [u8], wait: Duration) -> std::io::Result<usize> {
    let _ = p.set_timeout(port_timeout(wait));
    match p.read(buf) {
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock
            ) =>
        {
            Ok(0)
        }
        r => r,
    }
}

/// The port timeout for a wait: zero stays zero (a non-blocking read of what
/// is there), anything else is at least the port's 1 ms grain.
fn port_timeout(wait: Duration) -> Duration {
    if wait.is_zero() {
        wait
    } else {
        wait.max(Duration::from_millis(1))
    }
}

fn open_device(path: &str, baud: u32) -> Result<Box<dyn SerialPort>, serialport::Error> {
    serialport::new(path, baud)
        .timeout(Duration::from_millis(5))
        .exclusive(false)
        .open()
}

impl BoardSource {
    /// A board on the serial device `path`.
    pub fn serial(path: &str, baud: u32) -> Result<BoardSource, SourceError> {
        let port = open_device(path, baud).map_err(|source| SourceError::Port {
            path: path.into(),
            source,
        })?;
        Ok(Self::with(Port::Device {
            path: path.into(),
            baud,
            port: Some(port),
            retry_at: Instant::now(),
            backoff: BACKOFF_MIN,
        }))
    }

    /// A pty for a board to connect to; its path is in [`Source::describe`].
    pub fn pty() -> Result<BoardSource, SourceError> {
        let err = |source| SourceError::Port {
            path: "pty".into(),
            source,
        };
        let (mut master, slave) = serialport::TTYPort::pair().map_err(err)?;
        master.set_timeout(Duration::from_millis(5)).map_err(err)?;
        let path = slave.name().unwrap_or_else(|| "?".into());
        Ok(Self::with(Port::Pty {
            master,
            _slave: slave,
            path,
        }))
    }

    fn with(port: Port) -> BoardSource {
        BoardSource {
            port,
            dec: FrameDecoder::new(),
            frames: VecDeque::new(),
            restart_sent: false,
            buf: vec![0u8; 4096],
            stats: SourceStats::default(),
            seen_corrupt: 0,
            lost_logged: false,
        }
    }

    /// Reads what is there into the decoder; handles loss and reopening.
    fn fill(&mut self, wait: Duration) {
        let n = match &mut self.port {
            Port::Pty { master, .. } => match read_port(master, &mut self.buf, wait) {
                Ok(n) => n,
                Err(e) => {
                    if !self.lost_logged {
                        tracing::warn!("pty source: {e}; waiting for a board");
                        self.lost_logged = true;
                    }
                    std::thread::sleep(wait.min(Duration::from_millis(20)));
                    0
                }
            },
            Port::Device {
                path,
                baud,
                port,
                retry_at,
                backoff,
            } => {
                if port.is_none() && Instant::now() >= *retry_at {
                    match open_device(path, *baud) {
                        Ok(p) => {
                            tracing::info!("serial source {path}: reopened");
                            *port = Some(p);
                            *backoff = BACKOFF_MIN;
                            self.stats.reconnects += 1;
                            self.lost_logged = false;
                        }
                        Err(e) => {
                            tracing::debug!("serial source {path}: reopen failed: {e}");
                            *retry_at = Instant::now() + *backoff;
                            *backoff = (*backoff * 2).min(BACKOFF_MAX);
                        }
                    }
                }
                match port {
                    None => {
                        std::thread::sleep(wait.min(Duration::from_millis(20)));
                        0
                    }
                    Some(p) => match read_port(p.as_mut(), &mut self.buf, wait) {
                        Ok(n) => n,
                        Err(e) => {
                            if !self.lost_logged {
                                tracing::warn!("serial source {path}: lost ({e}); retrying");
                                self.lost_logged = true;
                            }
                            *port = None;
                            *retry_at = Instant::now() + *backoff;
                            0
                        }
                    },
                }
            }
        };
        if n > 0 {
            self.frames.extend(self.dec.frames(&self.buf[..n]));
        }
    }
}

impl Source for BoardSource {
    fn poll(&mut self, wait: Duration) -> SourceEvent {
        if self.frames.is_empty() {
            self.fill(wait);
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
        match &self.port {
            Port::Pty { path, .. } => format!("pty {path}"),
            Port::Device { path, baud, .. } => format!("serial:{path}:{baud}"),
        }
    }
    fn stats(&self) -> SourceStats {
        let d = self.dec.stats();
        SourceStats {
            bad: d.corrupt,
            missing: d.missing_frames,
            ..self.stats
        }
    }
}

impl BoardSource {
    fn corrupt_or_idle(&mut self) -> SourceEvent {
        let c = self.dec.stats().corrupt;
        if c > self.seen_corrupt {
            let n = c - self.seen_corrupt;
            self.seen_corrupt = c;
            return SourceEvent::Bad(format!("{n} corrupt sample frame(s) skipped"));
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
                false
            )
            .is_err()
        );
        assert!(
            open(
                &SourceSpec::Replay {
                    path: "/nonexistent.csv".into()
                },
                false
            )
            .is_err()
        );
    }

    #[test]
    fn sim_source_streams_samples_in_order() {
        use totflow_core::TimeUs;
        let mut s = open(&"sim:reverse".parse().unwrap(), false).unwrap();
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
        use totflow_core::wire::frame::Frame;
        let mut src = BoardSource::pty().unwrap();
        let path = src.describe().trim_start_matches("pty ").to_string();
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
