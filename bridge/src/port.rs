//! A serial port that survives its peer: either a device reopened after a loss, or a pty pair
//! we created. The board source reads through it; the `serial:`/`pty` link reads and writes.
//!
//! - A device (`PATH` at `BAUD`, 8N1, no flow control, opened non-exclusively) that fails with
//!   anything but a timeout (BrokenPipe/EIO: USB unplugged) is closed, logged once per loss and
//!   reopened with `Backoff` (100 ms → 0.5 s, [`PORT_BACKOFF_MAX`]); each successful reopen counts in
//!   [`Port::reconnects`].
//! - A pty keeps the master *and its own slave handle*: with the slave held open, a peer that
//!   opens and closes the slave path never hangs the master up, and the slave's termios (raw)
//!   survives between peers. A pty cannot be recreated (its path would change), so after a
//!   fault its I/O only pauses for the backoff.
//!
//! Reads and writes never block for long: a read waits at most the `wait` it is given, a write
//! at most [`WRITE_TIMEOUT`]. This type owns no policy about what goes through it (framing,
//! queue budgets, stale data): that belongs to its owner.

use std::fs::File;
use std::io::{self, Read, Write};
use std::time::Duration;

use serialport::{ClearBuffer, SerialPort, TTYPort};

use crate::link::{Backoff, is_transient};

/// Poll timeout of a write through the port: bounds how long a write waits for room in the
/// driver queue (the wait is bounded, not the write: keep writes to one frame).
pub const WRITE_TIMEOUT: Duration = Duration::from_millis(2);
/// Longest nap of a read while the port is unusable (lost, or pausing after a fault), so a
/// caller polling with a long wait neither spins nor stalls.
const IDLE_NAP: Duration = Duration::from_millis(20);
/// The longest wait between two attempts to reopen a lost device (or open an awaited one).
pub const PORT_BACKOFF_MAX: Duration = Duration::from_millis(500);

/// How writes reach a device.
enum Writer {
    /// Not opened yet (opened on the first write, so a read-only owner never opens it).
    Untried,
    /// A second, non-blocking handle on the device: a frame that does not fit the driver queue
    /// can never block (see [`open_nonblocking_writer`]).
    Nonblocking(File),
    /// No such handle on this platform: write through the port, bounded by [`WRITE_TIMEOUT`].
    ThroughPort,
}

enum Kind {
    Device {
        path: String,
        baud: u32,
        /// `None` while lost.
        port: Option<TTYPort>,
        writer: Writer,
    },
    Pty {
        master: TTYPort,
        /// Never read: held so the master sees no hang-up when a peer closes the slave.
        slave: TTYPort,
        path: String,
    },
}

/// A device reopened after a loss, or a pty pair of ours. See the module docs.
pub struct Port {
    kind: Kind,
    backoff: Backoff,
    /// The current loss is logged (reset on recovery, so each loss is logged once).
    lost_logged: bool,
    reconnects: u64,
    /// A device that was not there at start and has not been opened yet.
    awaited: bool,
}

/// Whether an open failed because the device is not there (yet): no such file or device.
fn is_missing(e: &serialport::Error) -> bool {
    match e.kind() {
        serialport::ErrorKind::NoDevice => true,
        serialport::ErrorKind::Io(k) => k == io::ErrorKind::NotFound,
        _ => false,
    }
}

fn open_tty(path: &str, baud: u32) -> serialport::Result<TTYPort> {
    serialport::new(path, baud)
        .timeout(Duration::ZERO)
        .exclusive(false)
        .open_native()
}

/// `O_NOCTTY | O_NONBLOCK` where their values are known: std has no O_NONBLOCK constant and libc
/// is not a dependency, hence the per-architecture values; `None` elsewhere.
const NOCTTY_NONBLOCK: Option<i32> = if cfg!(all(
    target_os = "linux",
    any(
        target_arch = "x86_64",
        target_arch = "x86",
        target_arch = "aarch64",
        target_arch = "arm",
        target_arch = "riscv64"
    )
)) {
    Some(0o400 | 0o4000)
} else {
    None
};

/// Opens `path` again with O_NONBLOCK for writing. The termios settings are the device's, set
/// by the serialport handle that stays open. `None` where the flags are not known
/// ([`NOCTTY_NONBLOCK`]): writes then go through the port.
fn open_nonblocking_writer(path: &str) -> Option<File> {
    use std::os::unix::fs::OpenOptionsExt;
    std::fs::OpenOptions::new()
        .write(true)
        .custom_flags(NOCTTY_NONBLOCK?)
        .open(path)
        .ok()
}

/// The port timeout for a wait: zero stays zero (a non-blocking read of what is there),
/// anything else is at least the port's 1 ms grain.
fn port_timeout(wait: Duration) -> Duration {
    if wait.is_zero() {
        wait
    } else {
        wait.max(Duration::from_millis(1))
    }
}

impl Port {
    fn with(kind: Kind) -> Port {
        Port {
            kind,
            // Opening a local device costs nothing: try at least twice a second, so a device
            // that comes back is read again within 0.5 s (TCP peers keep the 2 s ceiling).
            backoff: Backoff::with_max(PORT_BACKOFF_MAX),
            lost_logged: false,
            reconnects: 0,
            awaited: false,
        }
    }

    /// As [`Self::open_device`], but a device that is not there yet (no such file or device: a
    /// companion computer that boots before the sensor enumerates) gives a port that waits for
    /// it: logged once, opened when it appears (tried with the reopen backoff, 100 ms → 0.5 s), not
    /// counted as a reconnect. Other failures (permissions, a bad baud rate) still fail.
    pub fn open_device_or_wait(path: &str, baud: u32) -> serialport::Result<Port> {
        match open_tty(path, baud) {
            Ok(port) => Ok(Self::with(Kind::Device {
                path: path.to_string(),
                baud,
                port: Some(port),
                writer: Writer::Untried,
            })),
            Err(e) if is_missing(&e) => {
                tracing::warn!(
                    "serial:{path}:{baud}: {e}: waiting for the device (tried again every 0.5 s at most; --fail-fast exits instead)"
                );
                let mut p = Self::with(Kind::Device {
                    path: path.to_string(),
                    baud,
                    port: None,
                    writer: Writer::Untried,
                });
                p.awaited = true;
                p.lost_logged = true;
                Ok(p)
            }
            Err(e) => Err(e),
        }
    }

    /// [`Self::open_device_or_wait`] when `wait`, else [`Self::open_device`].
    pub fn open_device_maybe_waiting(
        path: &str,
        baud: u32,
        wait: bool,
    ) -> serialport::Result<Port> {
        if wait {
            Self::open_device_or_wait(path, baud)
        } else {
            Self::open_device(path, baud)
        }
    }

    /// True while a device that was missing at start has not appeared yet.
    pub fn awaited(&self) -> bool {
        self.awaited
    }

    /// Opens the device `path` at `baud`. Fails if it cannot be opened now; later losses are
    /// recovered by reopening.
    pub fn open_device(path: &str, baud: u32) -> serialport::Result<Port> {
        let port = open_tty(path, baud)?;
        Ok(Self::with(Kind::Device {
            path: path.to_string(),
            baud,
            port: Some(port),
            writer: Writer::Untried,
        }))
    }

    /// Creates a pty pair; the peer opens [`Self::pty_path`].
    pub fn open_pty() -> serialport::Result<Port> {
        let (mut master, mut slave) = TTYPort::pair()?;
        master.set_timeout(Duration::ZERO)?;
        slave.set_timeout(Duration::ZERO)?;
        let Some(path) = slave.name() else {
            return Err(serialport::Error::new(
                serialport::ErrorKind::Unknown,
                "the pty slave has no path",
            ));
        };
        Ok(Self::with(Kind::Pty {
            master,
            slave,
            path,
        }))
    }

    /// For a pty: the slave path the peer opens. `None` for a device.
    pub fn pty_path(&self) -> Option<&str> {
        match &self.kind {
            Kind::Pty { path, .. } => Some(path),
            Kind::Device { .. } => None,
        }
    }

    /// `serial:PATH:BAUD` for a device, `pty /dev/pts/N` for a pty.
    pub fn describe(&self) -> String {
        match &self.kind {
            Kind::Device { path, baud, .. } => format!("serial:{path}:{baud}"),
            Kind::Pty { path, .. } => format!("pty {path}"),
        }
    }

    /// Successful reopens after a loss (the first open is not counted).
    pub fn reconnects(&self) -> u64 {
        self.reconnects
    }

    /// False while a device is lost (closed, waiting to be reopened). A pty is always open.
    pub fn is_open(&self) -> bool {
        match &self.kind {
            Kind::Device { port, .. } => port.is_some(),
            Kind::Pty { .. } => true,
        }
    }

    /// True when I/O may be attempted now: not pausing after a fault, and open (a lost device
    /// is reopened here once its backoff has passed). Check it before writing.
    pub fn ready(&mut self) -> bool {
        if !self.backoff.ready() {
            return false;
        }
        let desc = self.describe();
        let Kind::Device {
            path,
            baud,
            port,
            writer,
        } = &mut self.kind
        else {
            return true;
        };
        if port.is_some() {
            return true;
        }
        match open_tty(path, *baud) {
            Ok(p) => {
                *port = Some(p);
                *writer = Writer::Untried;
                if core::mem::take(&mut self.awaited) {
                    tracing::info!(port = %desc, "serial port appeared and opened");
                } else {
                    tracing::info!(port = %desc, "serial port reopened");
                    self.reconnects += 1;
                }
                self.backoff.reset();
                self.lost_logged = false;
                true
            }
            Err(e) => {
                tracing::debug!(port = %desc, "cannot reopen: {e}");
                self.backoff.fail();
                false
            }
        }
    }

    /// Reads what arrives within `wait` (zero: only what is there). `Ok(0)` means nothing yet,
    /// including while the port is unusable (then it naps up to `wait`, at most 20 ms). `Err`
    /// reports the loss just found (already logged, reopening scheduled): data of a partial
    /// frame before it will never be completed.
    pub fn read(&mut self, buf: &mut [u8], wait: Duration) -> io::Result<usize> {
        if !self.ready() {
            std::thread::sleep(wait.min(IDLE_NAP));
            return Ok(0);
        }
        let res = match &mut self.kind {
            Kind::Device { port: None, .. } => return Ok(0),
            Kind::Device { port: Some(p), .. } | Kind::Pty { master: p, .. } => {
                let _ = p.set_timeout(port_timeout(wait));
                p.read(buf)
            }
        };
        match res {
            Ok(n) => {
                if n > 0 {
                    self.recovered();
                }
                Ok(n)
            }
            Err(e) if is_transient(&e) => Ok(0),
            Err(e) => {
                self.lose("read", &e);
                Err(e)
            }
        }
    }

    /// Bytes waiting in a device's output queue (`None` for a pty or when unknown).
    pub fn queued_out(&self) -> Option<u32> {
        match &self.kind {
            Kind::Device { port: Some(p), .. } => p.bytes_to_write().ok(),
            _ => None,
        }
    }

    /// For a pty: when more than `limit` bytes wait unread in the slave's input queue (nobody
    /// reads it), discards them and returns how many there were. Always `None` for a device.
    pub fn discard_stale_input(&mut self, limit: u32) -> Option<u32> {
        let Kind::Pty { slave, .. } = &mut self.kind else {
            return None;
        };
        match slave.bytes_to_read() {
            Ok(unread) if unread > limit => {
                let _ = slave.clear(ClearBuffer::Input);
                Some(unread)
            }
            _ => None,
        }
    }

    /// Whether writes to this device use the non-blocking handle (tests).
    #[cfg(test)]
    pub(crate) fn has_nonblocking_writer(&self) -> bool {
        matches!(
            self.kind,
            Kind::Device {
                writer: Writer::Nonblocking(_),
                ..
            }
        )
    }

    /// Data went through: the port is healthy again.
    fn recovered(&mut self) {
        self.backoff.reset();
        self.lost_logged = false;
    }

    /// A fault: a device is closed (reopened later by `ready`), a pty pauses for the backoff.
    fn lose(&mut self, what: &str, e: &io::Error) {
        if !self.lost_logged {
            tracing::warn!(port = %self.describe(), "{what} failed: {e}; retrying");
            self.lost_logged = true;
        }
        if let Kind::Device { port, writer, .. } = &mut self.kind {
            *port = None;
            *writer = Writer::Untried;
        }
        self.backoff.fail();
    }
}

/// Writes through the non-blocking device handle when there is one, else through the port (poll
/// bounded by [`WRITE_TIMEOUT`]). Timeouts and WouldBlock come back as errors (backpressure, see
/// `is_transient`); any other error is a loss, handled as for reads. Callers check
/// [`Port::ready`] first; a lost device gives `NotConnected`.
impl Write for Port {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        let res = match &mut self.kind {
            Kind::Device { port: None, .. } => {
                return Err(io::Error::from(io::ErrorKind::NotConnected));
            }
            Kind::Device {
                path,
                port: Some(p),
                writer,
                ..
            } => {
                if let Writer::Untried = writer {
                    *writer = match open_nonblocking_writer(path) {
                        Some(f) => Writer::Nonblocking(f),
                        None => Writer::ThroughPort,
                    };
                }
                match writer {
                    Writer::Nonblocking(f) => f.write(data),
                    _ => write_bounded(p, data),
                }
            }
            Kind::Pty { master, .. } => write_bounded(master, data),
        };
        match res {
            Ok(n) => {
                if n > 0 {
                    self.recovered();
                }
                Ok(n)
            }
            Err(e) if is_transient(&e) => Err(e),
            Err(e) => {
                self.lose("write", &e);
                Err(e)
            }
        }
    }

    /// Nothing is buffered here (and a tty flush, tcdrain, would block until sent).
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

fn write_bounded(p: &mut TTYPort, data: &[u8]) -> io::Result<usize> {
    p.set_timeout(WRITE_TIMEOUT)?;
    p.write(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    #[test]
    fn pty_reads_honour_the_wait_and_survive_the_peer_closing() {
        let mut port = match Port::open_pty() {
            Ok(p) => p,
            Err(e) => panic!("{e}"),
        };
        let path = port.pty_path().unwrap_or_default().to_string();
        assert_eq!(port.describe(), format!("pty {path}"));
        let mut buf = [0u8; 64];
        // Nothing there: a zero wait returns at once, a wait is waited (about).
        assert_eq!(port.read(&mut buf, Duration::ZERO).ok(), Some(0));
        let t0 = Instant::now();
        assert_eq!(port.read(&mut buf, Duration::from_millis(30)).ok(), Some(0));
        assert!(
            t0.elapsed() >= Duration::from_millis(25),
            "{:?}",
            t0.elapsed()
        );
        for round in 0..2 {
            let mut peer = match serialport::new(&path, 115_200).exclusive(false).open() {
                Ok(p) => p,
                Err(e) => panic!("{e}"),
            };
            assert!(peer.write_all(b"hello").is_ok());
            drop(peer);
            // The peer is gone: its bytes are still read, and no hang-up is seen.
            let mut got = Vec::new();
            let deadline = Instant::now() + Duration::from_secs(2);
            while got.len() < 5 && Instant::now() < deadline {
                match port.read(&mut buf, Duration::from_millis(5)) {
                    Ok(n) => got.extend_from_slice(&buf[..n]),
                    Err(e) => panic!("round {round}: {e}"),
                }
            }
            assert_eq!(got, b"hello");
        }
        assert_eq!(port.reconnects(), 0);
    }

    /// A USB adapter pulled out and plugged in again, as udev shows it: the device's name (a
    /// symlink) goes away with a hang-up, and comes back pointing at a new tty. The port sees the
    /// loss, reopens the name, and reads the new device.
    #[test]
    fn a_device_that_hangs_up_and_comes_back_under_its_name_is_reopened() {
        let dir = std::env::temp_dir().join(format!("totflow-replug-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let link = dir.join("ttyUSB");
        let plug = || {
            let (master, slave) = TTYPort::pair().unwrap();
            let _ = std::fs::remove_file(&link);
            std::os::unix::fs::symlink(slave.name().unwrap(), &link).unwrap();
            (master, slave)
        };
        let (mut master, slave) = plug();
        let mut port = Port::open_device(link.to_str().unwrap(), 921_600).unwrap();
        let mut buf = [0u8; 64];
        let mut read_for = |port: &mut Port, secs: f64| {
            let mut got = Vec::new();
            let mut errors = 0;
            let end = Instant::now() + Duration::from_secs_f64(secs);
            while Instant::now() < end && got.len() < 5 {
                match port.read(&mut buf, Duration::from_millis(5)) {
                    Ok(n) => got.extend_from_slice(&buf[..n]),
                    Err(_) => errors += 1,
                }
            }
            (got, errors)
        };
        master.write_all(b"first").unwrap();
        assert_eq!(read_for(&mut port, 2.0).0, b"first");
        // Unplugged: the name goes, the tty hangs up.
        std::fs::remove_file(&link).unwrap();
        drop((master, slave));
        let (_, errors) = read_for(&mut port, 0.3);
        assert!(errors >= 1, "the hang-up was not seen");
        assert!(!port.is_open());
        // Plugged in again: a new tty under the same name, found within the backoff.
        let (mut master, _slave) = plug();
        let t0 = Instant::now();
        master.write_all(b"again").unwrap();
        let (got, _) = read_for(&mut port, 3.0);
        assert_eq!(got, b"again");
        assert!(t0.elapsed() < Duration::from_secs(1), "{:?}", t0.elapsed());
        assert_eq!(port.reconnects(), 1);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
