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
    /// Probability that each byte put on the line is corrupted (XORed with a random non-zero
    /// value), independently of the others: line noise, as opposed to [`Self::corrupt_rate`]'s
    /// one fault per frame. Applied to every byte sent (after the frame-level fault, so garbage
    /// from `corrupt_rate` can be hit too); a frame with a corrupted byte is lost to its CRC (a
    /// CRC-16 misses a random multi-byte error with probability 2⁻¹⁶). No random draw is made
    /// when 0, so the other faults of a seed stay as they were. \[D\] 0.
    pub byte_corrupt_rate: f64,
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
            ("byte corrupt rate", self.byte_corrupt_rate),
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
    /// Frames corrupted on purpose by [`BoardFaults::corrupt_rate`] (one fault per frame).
    pub frames_corrupted: u64,
    /// Frames with at least one byte corrupted by [`BoardFaults::byte_corrupt_rate`] (counting
    /// garbage [`BoardFaults::corrupt_rate`] put before a frame as the frame's): without
    /// `corrupt_rate`, exactly the frames a decoder must reject.
    pub frames_byte_corrupted: u64,
    /// Bytes corrupted by [`BoardFaults::byte_corrupt_rate`].
    pub bytes_corrupted: u64,
    /// Bytes handed to the link (corrupted frames and garbage included).
    pub bytes_sent: u64,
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
        if self.faults.byte_corrupt_rate > 0.0 {
            let mut hit = 0;
            for b in bytes.iter_mut() {
                if self.rng.chance(self.faults.byte_corrupt_rate) {
                    // A non-zero mask: the byte really changes.
                    *b ^= 1 + self.rng.below(255) as u8;
                    hit += 1;
                }
            }
            if hit > 0 {
                self.stats.frames_byte_corrupted += 1;
                self.stats.bytes_corrupted += hit;
            }
        }
        self.stats.frames_sent += 1;
        self.stats.bytes_sent += bytes.len() as u64;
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
    /// A pty behind a symlink, the way udev names a USB serial adapter (`/dev/serial/by-id/…`):
    /// a disconnection closes the pty — its reader sees a hang-up — and removes the link; a
    /// reconnection makes a new pty and points the link at it, so the reader must reopen the link's
    /// path, as after a cable pulled out and plugged in again.
    Replug {
        /// The symlink the reader opens.
        link: PathBuf,
        /// (master, slave) while plugged in; the slave is kept open so writes never fail for lack
        /// of a reader.
        pair: Option<(TTYPort, TTYPort)>,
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

    /// A replugging pty behind the symlink `link` (see [`BoardPort::Replug`]), plugged in.
    pub fn replug(link: PathBuf) -> Result<Self, BoardError> {
        let mut p = BoardPort::Replug { link, pair: None };
        p.connect()?;
        Ok(p)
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
            BoardPort::Device { path, .. } | BoardPort::Replug { link: path, .. } => {
                path.display().to_string()
            }
        }
    }

    fn connect(&mut self) -> Result<(), BoardError> {
        if let BoardPort::Replug { link, pair } = self {
            let name = link.display().to_string();
            let err = |source| BoardError::Serial {
                port: name.clone(),
                source,
            };
            let (master, slave) = TTYPort::pair().map_err(err)?;
            let target = slave.name().unwrap_or_default();
            // Point the link at the new pty atomically (a reader never sees it half made).
            let mut tmp = link.clone().into_os_string();
            tmp.push(".new");
            let _ = std::fs::remove_file(&tmp);
            let io = |source: io::Error| BoardError::Io {
                port: name.clone(),
                source,
            };
            std::os::unix::fs::symlink(&target, &tmp).map_err(io)?;
            std::fs::rename(&tmp, &*link).map_err(io)?;
            *pair = Some((master, slave));
            return Ok(());
        }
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
        match self {
            BoardPort::Device { port, .. } => *port = None,
            BoardPort::Replug { link, pair } => {
                // Unplugged: the name goes first (as udev removes it), then the pty hangs up.
                let _ = std::fs::remove_file(&*link);
                *pair = None;
            }
            BoardPort::Pty { .. } => {}
        }
    }

    /// Before a [`BoardPort::Replug`] hangs up: wait (up to `timeout`) for the reader to take what
    /// was written, and return how many bytes it still had not (0 for the other ports, which do
    /// not lose queued bytes when they go away).
    fn unread_before_unplug(&mut self, timeout: Duration) -> u64 {
        let BoardPort::Replug {
            pair: Some((_, slave)),
            ..
        } = self
        else {
            return 0;
        };
        let start = Instant::now();
        let mut empty_since: Option<Instant> = None;
        loop {
            let queued = slave.bytes_to_read().unwrap_or(0);
            // Written bytes reach the slave's queue asynchronously (the kernel's flip-buffer
            // work, a task that may itself wait ~10 ms for a CPU on a busy machine): empty
            // counts once it has stayed empty for 50 ms, as in `drain`.
            if queued > 0 {
                empty_since = None;
            } else if empty_since.get_or_insert_with(Instant::now).elapsed()
                >= Duration::from_millis(50)
            {
                return 0;
            }
            if start.elapsed() >= timeout {
                return u64::from(queued);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Wait (up to `timeout`) until the peer has read everything sent: closing a pty's master throws
    /// away what the slave has not read yet.
    fn drain(&mut self, timeout: Duration) {
        let start = Instant::now();
        match self {
            BoardPort::Pty { slave, .. }
            | BoardPort::Replug {
                pair: Some((_, slave)),
                ..
            } => {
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
            BoardPort::Replug { pair: None, .. } => {}
        }
    }

    /// Write one frame; a timeout (nobody reading, buffer full) drops it and returns Ok(false).
    pub fn write_frame(&mut self, bytes: &[u8]) -> Result<bool, BoardError> {
        let name = self.name();
        let w: &mut dyn Write = match self {
            BoardPort::Pty { master, .. } => master,
            BoardPort::Replug { pair, .. } => match pair {
                Some((m, _)) => m,
                None => return Ok(false),
            },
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
    /// Bytes the reader had still not read when a [`BoardPort::Replug`] was unplugged, after
    /// waiting up to [`UNPLUG_DRAIN`] for it (a hang-up throws them away: lost in the cable).
    pub bytes_unread_at_unplug: u64,
    /// Unplugs that left bytes unread.
    pub unplugs_with_unread: u64,
    /// Unplugs whose unread count reached [`TTY_BUF_FULL`]: the count is a floor there.
    pub unplugs_overflowed: u64,
}

/// An unread count at or above this (Linux's tty read buffer is 4096 bytes, 4095 usable) may
/// hide more bytes queued behind it.
pub const TTY_BUF_FULL: u64 = 4000;

/// How long an unplug waits for the reader to take what was already written (a reader
/// descheduled for a few ms on a busy machine would otherwise lose them to the hang-up, which
/// is the cable's loss, not the reader's).
pub const UNPLUG_DRAIN: Duration = Duration::from_millis(150);

/// What [`stream_observed`] did to the link, and the wall-clock instant it did it: for a harness
/// that has to place the board's moments on another clock (a bridge's message times).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkEvent {
    /// Streaming began: the frame of sample time `t` is due at this instant + `t`.
    Started(Instant),
    /// The link was taken down (a device closed) at this instant, at sample time `t_us`.
    Down {
        /// When.
        at: Instant,
        /// Sample time, µs.
        t_us: u64,
    },
    /// The link is back (a device reopened) at this instant, at sample time `t_us`; the next frame,
    /// written right after, carries `FLAG_RESTART`.
    Up {
        /// When.
        at: Instant,
        /// Sample time, µs.
        t_us: u64,
    },
}

/// Stream `board` over `link` in real time (sample time = wall time since the start) until the scenario
/// ends or `keep_going` returns false; then wait up to 1 s for the peer to read the last frames.
pub fn stream(
    board: &mut Board,
    link: &mut BoardPort,
    keep_going: impl FnMut() -> bool,
) -> Result<StreamReport, BoardError> {
    stream_observed(board, link, keep_going, |_| {})
}

/// [`stream`], telling `observe` when it started and when it took the link down and up (each
/// right after doing it).
pub fn stream_observed(
    board: &mut Board,
    link: &mut BoardPort,
    mut keep_going: impl FnMut() -> bool,
    mut observe: impl FnMut(LinkEvent),
) -> Result<StreamReport, BoardError> {
    let start = Instant::now();
    observe(LinkEvent::Started(start));
    let mut report = StreamReport::default();
    // Asked before the next event is made: a frame the board counts as sent is always written.
    while keep_going() {
        let Some(ev) = board.next_event() else {
            break;
        };
        let due = start + Duration::from_secs_f64(ev.t_s.max(0.0));
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        let t_us = (ev.t_s.max(0.0) * 1e6).round() as u64;
        match ev.action {
            BoardAction::Send(bytes) => {
                if !link.write_frame(&bytes)? {
                    report.tx_timeouts += 1;
                }
            }
            BoardAction::Disconnect => {
                // The board stops sending now: that is when it left (the estimate ages from
                // here), whatever the wait for the reader below.
                let at = Instant::now();
                let unread = link.unread_before_unplug(UNPLUG_DRAIN);
                report.bytes_unread_at_unplug += unread;
                report.unplugs_with_unread += u64::from(unread > 0);
                // The tty's read buffer holds 4095 bytes: at or near that, more may have been
                // waiting behind it (the pty's flip buffer), and the count is only a floor.
                report.unplugs_overflowed += u64::from(unread >= TTY_BUF_FULL);
                link.disconnect();
                observe(LinkEvent::Down { at, t_us });
            }
            BoardAction::Reconnect => {
                link.connect()?;
                observe(LinkEvent::Up {
                    at: Instant::now(),
                    t_us,
                });
            }
            BoardAction::Stop => break,
        }
    }
    link.drain(Duration::from_secs(1));
    report.board = board.stats();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::{Scenario, SimOptions};
    use std::io::Read;
    use totflow_core::wire::frame::FrameDecoder;

    fn board(faults: BoardFaults) -> Board {
        let sim = Scenario::by_name("constant")
            .unwrap()
            .simulator(&SimOptions {
                fe_hz: Some(1000.0),
                duration_s: Some(4.0),
                seed: 3,
                ..SimOptions::default()
            })
            .unwrap();
        Board::new(sim, faults, 3).unwrap()
    }

    fn sent(b: &mut Board) -> Vec<Vec<u8>> {
        let mut v = Vec::new();
        while let Some(ev) = b.next_event() {
            if let BoardAction::Send(bytes) = ev.action {
                v.push(bytes);
            }
        }
        v
    }

    fn port_queued(p: &BoardPort) -> u32 {
        match p {
            BoardPort::Replug {
                pair: Some((_, slave)),
                ..
            } => slave.bytes_to_read().unwrap(),
            _ => 0,
        }
    }

    #[test]
    fn an_unplug_counts_the_bytes_its_reader_had_not_read_and_none_once_it_has() {
        let dir = std::env::temp_dir().join(format!("totflow-board-unplug-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let link = dir.join("ttyBOARD");
        let mut port = BoardPort::replug(link.clone()).unwrap();
        let frame = [0x5au8; FRAME_LEN];
        // Nobody reads: everything written is still queued after the wait.
        for _ in 0..3 {
            assert!(port.write_frame(&frame).unwrap());
        }
        // (They reach the slave's queue asynchronously.)
        let t = Instant::now();
        while port_queued(&port) < 3 * FRAME_LEN as u32 && t.elapsed() < Duration::from_secs(2) {
            std::thread::sleep(Duration::from_millis(1));
        }
        let t = Instant::now();
        assert_eq!(
            port.unread_before_unplug(Duration::from_millis(30)),
            3 * FRAME_LEN as u64
        );
        assert!(t.elapsed() >= Duration::from_millis(30));
        // A reader that takes it all: nothing is lost, and the wait ends early.
        let mut reader = serialport::new(link.display().to_string(), 921_600)
            .timeout(Duration::from_secs(2))
            .open_native()
            .unwrap();
        let mut got = vec![0u8; 3 * FRAME_LEN];
        reader.read_exact(&mut got).unwrap();
        assert!(port.write_frame(&frame).unwrap());
        let mut one = [0u8; FRAME_LEN];
        reader.read_exact(&mut one).unwrap();
        let t = Instant::now();
        assert_eq!(port.unread_before_unplug(Duration::from_secs(5)), 0);
        assert!(t.elapsed() < Duration::from_secs(1));
        port.disconnect();
        assert!(!link.exists(), "the name goes with the unplug");
        drop(reader);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn byte_corruption_hits_bytes_at_its_rate_and_the_decoder_loses_exactly_those_frames() {
        let p = 0.004;
        let mut clean = board(BoardFaults::default());
        let mut noisy = board(BoardFaults {
            byte_corrupt_rate: p,
            ..BoardFaults::default()
        });
        let (a, b) = (sent(&mut clean), sent(&mut noisy));
        assert_eq!(a.len(), 4000);
        assert_eq!(a.len(), b.len());
        // Every byte compared with the clean stream (same seed: same samples).
        let (mut bytes, mut frames) = (0u64, 0u64);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.len(), FRAME_LEN);
            assert_eq!(x.len(), y.len(), "byte corruption keeps the length");
            let d = x.iter().zip(y).filter(|(u, v)| u != v).count() as u64;
            bytes += d;
            frames += u64::from(d > 0);
        }
        let st = noisy.stats();
        assert_eq!(
            (st.bytes_corrupted, st.frames_byte_corrupted),
            (bytes, frames)
        );
        assert_eq!(st.bytes_sent, 4000 * FRAME_LEN as u64);
        assert_eq!((st.frames_sent, st.frames_corrupted), (4000, 0));
        // Binomial: 168 000 bytes at 0.4 % = 672 ± 26 (1 σ); ±5 σ.
        let expected = p * st.bytes_sent as f64;
        let sd = (expected * (1.0 - p)).sqrt();
        assert!(
            (bytes as f64 - expected).abs() < 5.0 * sd,
            "{bytes} bytes corrupted, expected {expected:.0} ± {sd:.0}"
        );
        // A frame with ≥ 1 corrupted byte has 1 − (1 − p)^42 ≈ 15.5 % chance: more frames than
        // one per corrupted byte would mean the count is wrong.
        assert!(frames <= bytes && frames as f64 > 0.8 * expected);
        // The decoder takes every intact frame, exactly as sent, and nothing else.
        let mut dec = FrameDecoder::new();
        let stream: Vec<u8> = b.concat();
        let got: Vec<_> = stream
            .chunks(97)
            .flat_map(|c| dec.frames(c).collect::<Vec<_>>())
            .collect();
        let intact: Vec<_> = a
            .iter()
            .zip(&b)
            .filter(|(x, y)| x == y)
            .map(|(x, _)| Frame::decode(x).unwrap())
            .collect();
        assert_eq!(got.len() as u64, st.frames_sent - st.frames_byte_corrupted);
        assert_eq!(got, intact);
    }

    #[test]
    fn byte_corruption_is_validated_and_off_by_default() {
        for p in [-0.1, 1.5, f64::NAN] {
            let f = BoardFaults {
                byte_corrupt_rate: p,
                ..BoardFaults::default()
            };
            assert!(f.validate().is_err(), "{p}");
        }
        let mut b = board(BoardFaults::default());
        let _ = sent(&mut b);
        let st = b.stats();
        assert_eq!((st.bytes_corrupted, st.frames_byte_corrupted), (0, 0));
    }
}
