//! The virtual sensor board: a scenario streamed as [`totflow_core::wire::frame`] frames, in real time, over a serial
//! port (a pty pair or a real device), with fault injection.
//!
//! Split in two:
//! - [`Board`] is sans-I/O: it turns the simulator's samples into [`BoardEvent`]s (bytes to send at a
//!   sample time, or a link change), applying the injected faults with its own seeded random stream;
//! - [`stream`] is the thin I/O shell: it waits for each event's wall-clock time (the only place in the
//!   crate that reads a clock), writes the bytes and opens or closes the link.

use std::io::{self, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use serialport::{SerialPort, TTYPort};

use crate::rng::Rng;
use crate::sim::Simulator;
use totflow_core::wire::frame::{FLAG_RESTART, FRAME_LEN, Frame};

/// Faults the board injects.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BoardFaults {
    /// Probability that a frame is corrupted (a flipped bit, garbage before it, or a cut frame). \[D\] 0.
    pub corrupt_rate: f64,
    /// Probability that a frame is not sent (its sequence number is skipped). \[D\] 0.
    pub drop_rate: f64,
    /// Disconnect after this many seconds of connected streaming. \[D\] never.
    pub disconnect_after_s: Option<f64>,
    /// Reconnect this many seconds after a disconnection (then the cycle repeats). \[D\] never: the
    /// board ends at the first disconnection.
    pub reconnect_after_s: Option<f64>,
}

impl BoardFaults {
    /// Checks the values.
    pub fn validate(&self) -> Result<(), String> {
        for (n, p) in [
            ("corrupt rate", self.corrupt_rate),
            ("drop rate", self.drop_rate),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("{n} must be in [0, 1], got {p}"));
            }
        }
        for (n, v) in [
            ("disconnect-after", self.disconnect_after_s),
            ("reconnect-after", self.reconnect_after_s),
        ] {
            if let Some(v) = v
                && !(v.is_finite() && v > 0.0)
            {
                return Err(format!("{n} must be > 0 s, got {v}"));
            }
        }
        Ok(())
    }
}

/// What the board does at a sample time.
#[derive(Debug, Clone, PartialEq)]
pub enum BoardAction {
    /// Send these bytes (a frame, possibly corrupted).
    Send(Vec<u8>),
    /// The link goes down.
    Disconnect,
    /// The link comes back (the next frame carries `FLAG_RESTART`).
    Reconnect,
    /// The board stops (disconnected for good).
    Stop,
}

/// An action at a sample time.
#[derive(Debug, Clone, PartialEq)]
pub struct BoardEvent {
    /// Sample time, s (when the action is due).
    pub t_s: f64,
    /// What to do.
    pub action: BoardAction,
}

/// What the board did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BoardStats {
    /// Frames handed to the link (corrupted ones included).
    pub frames_sent: u64,
    /// Frames corrupted on purpose.
    pub frames_corrupted: u64,
    /// Frames dropped on purpose.
    pub frames_dropped: u64,
    /// Frames not sent because the link was down.
    pub frames_while_disconnected: u64,
    /// Disconnections.
    pub disconnections: u64,
}

/// Sans-I/O board: samples in, events out.
pub struct Board {
    sim: Simulator,
    faults: BoardFaults,
    rng: Rng,
    seq: u32,
    flags: u8,
    connected: bool,
    phase_start_s: f64,
    stopped: bool,
    pending: Option<BoardEvent>,
    stats: BoardStats,
}

impl Board {
    /// A board streaming `sim`, faults drawn from `seed`.
    pub fn new(sim: Simulator, faults: BoardFaults, seed: u64) -> Result<Self, String> {
        faults.validate()?;
        Ok(Self {
            sim,
            faults,
            rng: Rng::stream(seed, 0xB0A2D),
            seq: 0,
            flags: FLAG_RESTART,
            connected: true,
            phase_start_s: 0.0,
            stopped: false,
            pending: None,
            stats: BoardStats::default(),
        })
    }

    /// Counters so far.
    pub fn stats(&self) -> BoardStats {
        self.stats
    }

    /// The next event, None at the end of the scenario.
    pub fn next_event(&mut self) -> Option<BoardEvent> {
        if let Some(e) = self.pending.take() {
            return Some(e);
        }
        if self.stopped {
            return None;
        }
        loop {
            let s = self.sim.next_sample()?;
            let t_s = s.sample.t.as_secs_f64();
            let t_us = s.sample.t.0.max(0) as u64;
            // Link state changes are decided on sample time.
            if self.connected {
                if let Some(after) = self.faults.disconnect_after_s
                    && t_s - self.phase_start_s >= after
                {
                    self.connected = false;
                    self.phase_start_s = t_s;
                    self.stats.disconnections += 1;
                    self.stats.frames_while_disconnected += 1;
                    self.seq = self.seq.wrapping_add(1);
                    if self.faults.reconnect_after_s.is_none() {
                        self.stopped = true;
                        self.pending = Some(BoardEvent {
                            t_s,
                            action: BoardAction::Stop,
                        });
                    }
                    return Some(BoardEvent {
                        t_s,
                        action: BoardAction::Disconnect,
                    });
                }
            } else {
                let back = self.faults.reconnect_after_s.unwrap_or(f64::INFINITY);
                if t_s - self.phase_start_s >= back {
                    self.connected = true;
                    self.phase_start_s = t_s;
                    self.flags = FLAG_RESTART;
                    let frame = self.frame_bytes(&s.codes, t_us);
                    self.pending = frame.map(|bytes| BoardEvent {
                        t_s,
                        action: BoardAction::Send(bytes),
                    });
                    return Some(BoardEvent {
                        t_s,
                        action: BoardAction::Reconnect,
                    });
                }
                self.stats.frames_while_disconnected += 1;
                self.seq = self.seq.wrapping_add(1);
                continue;
            }
            if let Some(bytes) = self.frame_bytes(&s.codes, t_us) {
                return Some(BoardEvent {
                    t_s,
                    action: BoardAction::Send(bytes),
                });
            }
        }
    }

    /// Encode one sample (advancing the sequence), apply drop/corruption; None when dropped.
    fn frame_bytes(&mut self, codes: &[u16; 12], t_us: u64) -> Option<Vec<u8>> {
        let frame = Frame {
            flags: self.flags,
            seq: self.seq,
            t_us,
            codes: *codes,
        };
        self.seq = self.seq.wrapping_add(1);
        if self.rng.chance(self.faults.drop_rate) {
            self.stats.frames_dropped += 1;
            return None;
        }
        self.flags = 0;
        let mut bytes = frame.encode().to_vec();
        if self.rng.chance(self.faults.corrupt_rate) {
            self.stats.frames_corrupted += 1;
            match self.rng.below(3) {
                0 => {
                    // Flip one bit after the sync word: the CRC must catch it.
                    let i = 2 + self.rng.below((FRAME_LEN - 2) as u64) as usize;
                    bytes[i] ^= 1 << self.rng.below(8);
                }
                1 => {
                    // Line noise before the frame (the frame itself stays good).
                    let n = 1 + self.rng.below(24) as usize;
                    let garbage: Vec<u8> = (0..n).map(|_| self.rng.below(256) as u8).collect();
                    bytes.splice(0..0, garbage);
                }
                _ => {
                    // A cut frame (as when a byte run is lost).
                    let keep = 1 + self.rng.below((FRAME_LEN - 1) as u64) as usize;
                    bytes.truncate(keep);
                }
            }
        }
        self.stats.frames_sent += 1;
        Some(bytes)
    }
}

/// Errors of the board's I/O shell.
#[derive(Debug, thiserror::Error)]
pub enum BoardError {
    /// Serial port problem.
    #[error("serial port {port}: {source}")]
    Serial {
        /// Port.
        port: String,
        /// Error.
        source: serialport::Error,
    },
    /// Write failed.
    #[error("serial port {port}: write: {source}")]
    Io {
        /// Port.
        port: String,
        /// Error.
        source: io::Error,
    },
}

/// Where the board's bytes go.
pub enum BoardPort {
    /// The master side of a pty pair we created (the slave handle is kept open so writes never fail
    /// for lack of a reader). A disconnection here is silence: closing a pty destroys it.
    Pty {
        /// Master side: we write here.
        master: TTYPort,
        /// Slave side, kept open.
        slave: TTYPort,
    },
    /// An existing serial device, closed on disconnection and reopened on reconnection.
    Device {
        /// Path.
        path: PathBuf,
        /// Baud rate.
        baud: u32,
        /// Open handle while connected.
        port: Option<Box<dyn SerialPort>>,
    },
}

impl BoardPort {
    /// Create a pty pair; the path to give the bridge is [`BoardPort::name`].
    pub fn pty() -> Result<Self, BoardError> {
        let (master, slave) = TTYPort::pair().map_err(|source| BoardError::Serial {
            port: "pty".into(),
            source,
        })?;
        Ok(BoardPort::Pty { master, slave })
    }

    /// Open an existing serial device (8N1, not exclusive).
    pub fn device(path: PathBuf, baud: u32) -> Result<Self, BoardError> {
        let mut link = BoardPort::Device {
            path,
            baud,
            port: None,
        };
        link.connect()?;
        Ok(link)
    }

    /// The device path a peer should open.
    pub fn name(&self) -> String {
        match self {
            BoardPort::Pty { slave, .. } => slave.name().unwrap_or_else(|| "?".into()),
            BoardPort::Device { path, .. } => path.display().to_string(),
        }
    }

    fn connect(&mut self) -> Result<(), BoardError> {
        if let BoardPort::Device { path, baud, port } = self {
            let name = path.display().to_string();
            let p = serialport::new(name.clone(), *baud)
                .timeout(Duration::from_millis(100))
                .open_native()
                .map_err(|source| BoardError::Serial { port: name, source })?;
            let mut p = p;
            // Not exclusive: a test tool may watch the same device.
            let _ = p.set_exclusive(false);
            *port = Some(Box::new(p));
        }
        Ok(())
    }

    fn disconnect(&mut self) {
        if let BoardPort::Device { port, .. } = self {
            *port = None;
        }
    }

    /// Wait (up to `timeout`) until the peer has read everything sent: closing a pty's master throws
    /// away what the slave has not read yet.
    fn drain(&mut self, timeout: Duration) {
        let start = Instant::now();
        match self {
            BoardPort::Pty { slave, .. } => {
                // Bytes written to the master reach the slave's queue asynchronously, so an empty
                // queue only counts once it has stayed empty for a few polls.
                let mut empty_polls = 0;
                while start.elapsed() < timeout && empty_polls < 5 {
                    std::thread::sleep(Duration::from_millis(10));
                    let waiting = slave.bytes_to_read().map(|n| n > 0).unwrap_or(false);
                    empty_polls = if waiting { 0 } else { empty_polls + 1 };
                }
            }
            BoardPort::Device { port, .. } => {
                if let Some(p) = port {
                    let _ = p.flush();
                }
            }
        }
    }

    /// Write one frame; a timeout (nobody reading, buffer full) drops it and returns Ok(false).
    pub fn write_frame(&mut self, bytes: &[u8]) -> Result<bool, BoardError> {
        let name = self.name();
        let w: &mut dyn Write = match self {
            BoardPort::Pty { master, .. } => master,
            BoardPort::Device { port, .. } => match port {
                Some(p) => p,
                None => return Ok(false),
            },
        };
        match w.write_all(bytes) {
            Ok(()) => Ok(true),
            Err(e)
                if e.kind() == io::ErrorKind::TimedOut || e.kind() == io::ErrorKind::WouldBlock =>
            {
                Ok(false)
            }
            Err(source) => Err(BoardError::Io { port: name, source }),
        }
    }
}

/// Totals of a streaming run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StreamReport {
    /// The board's counters.
    pub board: BoardStats,
    /// Frames the link refused (write timeout: nobody reading).
    pub tx_timeouts: u64,
}

/// Stream `board` over `link` in real time (sample time = wall time since the start) until the scenario
/// ends or `keep_going` returns false; then wait up to 1 s for the peer to read the last frames.
pub fn stream(
    board: &mut Board,
    link: &mut BoardPort,
    mut keep_going: impl FnMut() -> bool,
) -> Result<StreamReport, BoardError> {
    let start = Instant::now();
    let mut report = StreamReport::default();
    while let Some(ev) = board.next_event() {
        if !keep_going() {
            break;
        }
        let due = start + Duration::from_secs_f64(ev.t_s.max(0.0));
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        match ev.action {
            BoardAction::Send(bytes) => {
                if !link.write_frame(&bytes)? {
                    report.tx_timeouts += 1;
                }
            }
            BoardAction::Disconnect => link.disconnect(),
            BoardAction::Reconnect => link.connect()?,
            BoardAction::Stop => break,
        }
    }
    link.drain(Duration::from_secs(1));
    report.board = board.stats();
    Ok(report)
}
