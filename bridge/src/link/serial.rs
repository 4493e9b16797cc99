//! Serial devices (`serial:PATH:BAUD`) and pseudo-terminals (`pty`).
//!
//! Both are a [`TTYPort`] written frame by frame and polled for input with a zero timeout.
//! - A serial device that disappears (BrokenPipe/EIO: USB unplugged) is closed, logged once and
//!   re-opened with backoff (100 ms → 2 s); sends meanwhile are dropped and counted.
//! - A pty keeps the master *and its own slave handle*: with the slave held open, a peer that
//!   opens and closes the slave path never hangs the master up, and the slave's termios (raw)
//!   survives between peers. While nobody reads the slave, its input queue would fill with stale
//!   frames that a later peer would receive first; once more than [`PTY_STALE_BYTES`] wait
//!   unread, the queue is flushed.
//! - Backpressure (TimedOut/WouldBlock, or more queued than a ~20 ms budget on a device) drops
//!   the frame; a partially written frame is completed before any new frame is written.

use std::fs::File;
use std::io::{self, Read, Write};
use std::time::{Duration, Instant};

use mavlink::MavHeader;
use mavlink::dialects::common::MavMessage;
use serialport::{ClearBuffer, SerialPort, TTYPort};

use super::{Backoff, Framer, Link, LinkError, LinkStats, WarnGate, encode_v2, is_transient};

/// Poll timeout of a write: bounds how long `send` waits for room in the driver queue.
const WRITE_TIMEOUT: Duration = Duration::from_millis(2);
/// After a write timed out, frames are dropped without trying for this long, so a port nobody
/// drains costs at most one `WRITE_TIMEOUT` wait per `HOLDOFF`.
const HOLDOFF: Duration = Duration::from_millis(20);
/// Unread bytes in the pty slave's input queue above which nobody is considered to read it.
pub const PTY_STALE_BYTES: u32 = 2048;
/// Reads per `try_recv` call at most (each up to `READ_CHUNK` bytes).
const READS_PER_POLL: usize = 4;
const READ_CHUNK: usize = 1024;

enum Kind {
    Device { path: String, baud: u32 },
    Pty { slave_path: String, slave: TTYPort },
}

/// A serial device or a pty master. Build with [`SerialLink::open_device`] or
/// [`SerialLink::open_pty`].
pub struct SerialLink {
    kind: Kind,
    conn: String,
    port: Option<TTYPort>,
    /// Devices only: a second, non-blocking handle on the same device for writes, so a frame
    /// that does not fit the driver queue can never block (see `open_nonblocking_writer`).
    writer: Option<File>,
    framer: Framer,
    stats: LinkStats,
    backoff: Backoff,
    /// Rest of a partially written frame.
    pending: Vec<u8>,
    /// No write attempts before this instant (the last one timed out).
    holdoff_until: Option<Instant>,
    tx: Vec<u8>,
    rx: Box<[u8]>,
    warn_fault: WarnGate,
    warn_reopen: WarnGate,
    warn_stale: WarnGate,
}

fn open_tty(path: &str, baud: u32) -> serialport::Result<TTYPort> {
    serialport::new(path, baud)
        .timeout(Duration::ZERO)
        .exclusive(false)
        .open_native()
}

/// Opens `path` again with O_NONBLOCK for writing. The termios settings are the device's, set
/// by the serialport handle that stays open. std has no O_NONBLOCK constant and libc is not a
/// dependency, hence the per-architecture values; elsewhere writes go through the port.
#[cfg(all(
    target_os = "linux",
    any(
        target_arch = "x86_64",
        target_arch = "x86",
        target_arch = "aarch64",
        target_arch = "arm",
        target_arch = "riscv64"
    )
))]
fn open_nonblocking_writer(path: &str) -> Option<File> {
    use std::os::unix::fs::OpenOptionsExt;
    const O_NOCTTY: i32 = 0o400;
    const O_NONBLOCK: i32 = 0o4000;
    std::fs::OpenOptions::new()
        .write(true)
        .custom_flags(O_NOCTTY | O_NONBLOCK)
        .open(path)
        .ok()
}

#[cfg(not(all(
    target_os = "linux",
    any(
        target_arch = "x86_64",
        target_arch = "x86",
        target_arch = "aarch64",
        target_arch = "arm",
        target_arch = "riscv64"
    )
)))]
fn open_nonblocking_writer(_path: &str) -> Option<File> {
    None
}

/// Max bytes queued in the driver before frames are dropped: about 20 ms of line time,
/// 256..=2048 bytes (below 256 the tty reports writable anyway).
fn queue_budget(baud: u32) -> u32 {
    (baud / 10 / 50).clamp(256, 2048)
}

impl SerialLink {
    fn with(kind: Kind, conn: String, port: TTYPort) -> Self {
        SerialLink {
            kind,
            conn,
            port: Some(port),
            writer: None,
            framer: Framer::new(),
            stats: LinkStats::default(),
            backoff: Backoff::new(),
            pending: Vec::new(),
            holdoff_until: None,
            tx: Vec::with_capacity(300),
            rx: vec![0u8; READ_CHUNK].into_boxed_slice(),
            warn_fault: WarnGate::default(),
            warn_reopen: WarnGate::default(),
            warn_stale: WarnGate::default(),
        }
    }

    /// Opens `path` at `baud`, 8N1, no flow control, non-exclusive. Fails if it cannot be opened
    /// now; later losses are recovered automatically.
    pub fn open_device(path: &str, baud: u32) -> Result<Self, LinkError> {
        let conn = format!("serial:{path}:{baud}");
        let port = open_tty(path, baud).map_err(|e| LinkError::Open {
            conn: conn.clone(),
            source: e.into(),
        })?;
        let kind = Kind::Device {
            path: path.to_string(),
            baud,
        };
        let mut link = Self::with(kind, conn, port);
        link.writer = open_nonblocking_writer(path);
        Ok(link)
    }

    /// Creates a pty pair; peers (autopilot, MAVProxy, the harness) open [`Self::pty_path`].
    pub fn open_pty() -> Result<Self, LinkError> {
        let conn = "pty".to_string();
        let open_err = |e: serialport::Error| LinkError::Open {
            conn: "pty".to_string(),
            source: e.into(),
        };
        let (mut master, mut slave) = TTYPort::pair().map_err(open_err)?;
        master.set_timeout(Duration::ZERO).map_err(open_err)?;
        slave.set_timeout(Duration::ZERO).map_err(open_err)?;
        let Some(slave_path) = slave.name() else {
            return Err(LinkError::Open {
                conn,
                source: io::Error::other("the pty slave has no path"),
            });
        };
        Ok(Self::with(Kind::Pty { slave_path, slave }, conn, master))
    }

    /// The slave path of a pty link (what a peer opens), `None` for a serial device.
    pub fn pty_path(&self) -> Option<&str> {
        match &self.kind {
            Kind::Pty { slave_path, .. } => Some(slave_path),
            Kind::Device { .. } => None,
        }
    }

    /// A transport fault: a device is closed and re-opened later; a pty master cannot be
    /// re-created (its path would change), so I/O on it just pauses for the backoff.
    fn fault(&mut self, what: &str, e: &io::Error) {
        if let Some(n) = self.warn_fault.ready() {
            tracing::warn!(link = %self.describe(), suppressed = n, "{what} failed: {e}; retrying");
        }
        if let Kind::Device { .. } = self.kind {
            self.port = None;
            self.writer = None;
            self.pending.clear();
        }
        self.backoff.fail();
    }

    /// Makes sure the port is usable: re-opens a lost device when the backoff allows.
    fn ready(&mut self) -> bool {
        if !self.backoff.ready() {
            return false;
        }
        if self.port.is_some() {
            return true;
        }
        let Kind::Device { path, baud } = &self.kind else {
            return false;
        };
        match open_tty(path, *baud) {
            Ok(p) => {
                tracing::info!(link = %self.conn, "serial port re-opened");
                self.port = Some(p);
                self.writer = open_nonblocking_writer(path);
                self.framer.reset();
                self.stats.reconnects += 1;
                self.backoff.reset();
                self.warn_fault.reset();
                self.warn_reopen.reset();
                true
            }
            Err(e) => {
                if let Some(n) = self.warn_reopen.ready() {
                    tracing::warn!(link = %self.conn, suppressed = n, "cannot re-open: {e}");
                }
                self.backoff.fail();
                false
            }
        }
    }

    /// One write: through the non-blocking device handle when there is one, else through the
    /// port (poll bounded by `WRITE_TIMEOUT`, then a blocking write of at most one frame).
    fn raw_write(&mut self, data: &[u8]) -> io::Result<usize> {
        if let Some(w) = self.writer.as_mut() {
            return w.write(data);
        }
        let port = self
            .port
            .as_mut()
            .ok_or_else(|| io::Error::from(io::ErrorKind::NotConnected))?;
        port.set_timeout(WRITE_TIMEOUT)?;
        port.write(data)
    }

    /// Writes what remains of a partial frame. Ok(true) when nothing is pending any more.
    fn write_pending(&mut self) -> Result<bool, io::Error> {
        while !self.pending.is_empty() {
            let pending = std::mem::take(&mut self.pending);
            let res = self.raw_write(&pending);
            self.pending = pending;
            match res {
                Ok(0) => return Ok(false),
                Ok(n) => {
                    self.pending.drain(..n);
                }
                Err(e) if is_transient(&e) => {
                    self.holdoff_until = Some(Instant::now() + HOLDOFF);
                    return Ok(false);
                }
                Err(e) => return Err(e),
            }
        }
        Ok(true)
    }

    /// True when the frame must be dropped for backpressure (checked before writing it).
    fn congested(&mut self, frame_len: usize) -> bool {
        match &self.kind {
            Kind::Pty { slave, .. } => {
                // Nobody reading the slave: flush the stale queue rather than let a later peer
                // receive old frames (and rather than block once the queue is full).
                if let Ok(unread) = slave.bytes_to_read()
                    && unread > PTY_STALE_BYTES
                {
                    let _ = slave.clear(ClearBuffer::Input);
                    if let Some(n) = self.warn_stale.ready() {
                        tracing::warn!(
                            link = %self.describe(), suppressed = n,
                            "nobody reads the pty; discarding {unread} stale bytes"
                        );
                    }
                }
                false
            }
            Kind::Device { baud, .. } => {
                let budget = queue_budget(*baud);
                match self.port.as_ref().map(|p| p.bytes_to_write()) {
                    Some(Ok(queued)) => u64::from(queued) + frame_len as u64 > u64::from(budget),
                    _ => false,
                }
            }
        }
    }

    fn try_read(&mut self) -> Option<(MavHeader, MavMessage)> {
        for _ in 0..READS_PER_POLL {
            let port = self.port.as_mut()?;
            if let Err(e) = port.set_timeout(Duration::ZERO) {
                self.fault("configuring the read", &io::Error::from(e));
                return None;
            }
            match port.read(&mut self.rx) {
                Ok(0) => return None,
                Ok(n) => {
                    self.framer.push(&self.rx[..n]);
                    if let Some(m) = self.framer.next_message() {
                        return Some(m);
                    }
                }
                Err(e) if is_transient(&e) => return None,
                Err(e) => {
                    self.fault("read", &e);
                    return None;
                }
            }
        }
        None
    }
}

impl Link for SerialLink {
    fn send(&mut self, _t_us: u64, header: MavHeader, msg: &MavMessage) -> Result<bool, LinkError> {
        encode_v2(&mut self.tx, header, msg, &self.conn)?;
        if !self.ready() {
            self.stats.frames_dropped += 1;
            return Ok(false);
        }
        if let Some(t) = self.holdoff_until {
            if Instant::now() < t {
                self.stats.frames_dropped += 1;
                return Ok(false);
            }
            self.holdoff_until = None;
        }
        match self.write_pending() {
            Ok(true) => {}
            Ok(false) => {
                self.stats.frames_dropped += 1;
                return Ok(false);
            }
            Err(e) => {
                self.stats.send_errors += 1;
                self.fault("write", &e);
                return Ok(false);
            }
        }
        if self.congested(self.tx.len()) {
            self.stats.frames_dropped += 1;
            return Ok(false);
        }
        if self.port.is_none() {
            self.stats.frames_dropped += 1;
            return Ok(false);
        }
        let tx = std::mem::take(&mut self.tx);
        let res = self.raw_write(&tx);
        self.tx = tx;
        match res {
            Ok(n) => {
                if n < self.tx.len() {
                    self.pending.extend_from_slice(&self.tx[n..]);
                }
                self.stats.frames_sent += 1;
                self.stats.bytes_sent += self.tx.len() as u64;
                self.backoff.reset();
                Ok(true)
            }
            Err(e) if is_transient(&e) => {
                self.holdoff_until = Some(Instant::now() + HOLDOFF);
                self.stats.frames_dropped += 1;
                Ok(false)
            }
            Err(e) => {
                self.stats.send_errors += 1;
                self.fault("write", &e);
                Ok(false)
            }
        }
    }

    fn try_recv(&mut self) -> Option<(MavHeader, MavMessage)> {
        let m = match self.framer.next_message() {
            Some(m) => Some(m),
            None if self.ready() => self.try_read(),
            None => None,
        };
        if m.is_some() {
            self.stats.frames_received += 1;
        }
        m
    }

    fn describe(&self) -> String {
        match &self.kind {
            Kind::Pty { slave_path, .. } => format!("pty {slave_path}"),
            Kind::Device { .. } => self.conn.clone(),
        }
    }

    fn stats(&self) -> LinkStats {
        LinkStats {
            bad_frames: self.framer.bad_frames(),
            ..self.stats
        }
    }

    fn last_frame(&self) -> Option<&[u8]> {
        Some(self.framer.last_frame()).filter(|f| !f.is_empty())
    }

    fn pty_path(&self) -> Option<&str> {
        SerialLink::pty_path(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::test_util::*;
    use crate::link::{ConnSpec, open};
    use std::time::Instant;

    fn open_peer(path: &str) -> TTYPort {
        match serialport::new(path, 115200)
            .timeout(Duration::from_millis(20))
            .exclusive(false)
            .open_native()
        {
            Ok(p) => p,
            Err(e) => panic!("peer cannot open {path}: {e}"),
        }
    }

    /// Reads from the peer until a heartbeat from us arrives (or 2 s pass).
    fn peer_gets_heartbeat(link: &mut dyn Link, peer: &mut TTYPort) -> bool {
        let mut framer = Framer::new();
        let mut buf = [0u8; 512];
        let deadline = Instant::now() + Duration::from_secs(2);
        let mut seq = 0u8;
        while Instant::now() < deadline {
            let _ = link.send(0, ours(seq), &heartbeat());
            seq = seq.wrapping_add(1);
            if let Ok(n) = peer.read(&mut buf) {
                framer.push(&buf[..n]);
                while let Some((h, m)) = framer.next_message() {
                    if is_heartbeat_from_us(&h, &m) {
                        return true;
                    }
                }
            }
        }
        false
    }

    fn link_gets_command(link: &mut dyn Link, peer: &mut TTYPort, seq: u8) -> bool {
        let f = frame(gcs(seq), &command_long());
        if peer.write_all(&f).is_err() {
            return false;
        }
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            if let Some((h, m)) = link.try_recv()
                && h == gcs(seq)
                && matches!(m, MavMessage::COMMAND_LONG(_))
            {
                return true;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        false
    }

    #[test]
    fn pty_peer_round_trip_close_and_reopen() {
        let mut link = match open(&ConnSpec::Pty) {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        let desc = link.describe();
        let path = desc.strip_prefix("pty ").unwrap_or("").to_string();
        assert!(path.starts_with("/dev/"), "{desc}");
        assert_eq!(link.pty_path(), Some(path.as_str()));

        // Frames sent before anybody opened the slave must not error.
        for i in 0..50u8 {
            assert!(link.send(0, ours(i), &heartbeat()).is_ok());
        }

        let mut peer = open_peer(&path);
        assert!(peer_gets_heartbeat(link.as_mut(), &mut peer));
        assert!(link_gets_command(link.as_mut(), &mut peer, 1));

        // The peer goes away; sending goes on without errors; the peer comes back.
        drop(peer);
        for i in 0..200u8 {
            assert!(link.send(0, ours(i), &heartbeat()).is_ok());
            assert!(link.try_recv().is_none());
        }
        let mut peer = open_peer(&path);
        assert!(peer_gets_heartbeat(link.as_mut(), &mut peer));
        assert!(link_gets_command(link.as_mut(), &mut peer, 2));
        // And once more with an exclusive opener (serialport's default).
        drop(peer);
        let mut peer = match serialport::new(&path, 57600)
            .timeout(Duration::from_millis(20))
            .open_native()
        {
            Ok(p) => p,
            Err(e) => panic!("exclusive peer: {e}"),
        };
        assert!(peer_gets_heartbeat(link.as_mut(), &mut peer));
        drop(peer);
        let s = link.stats();
        assert_eq!(s.send_errors, 0, "{s:?}");
        assert!(s.frames_sent > 0 && s.frames_received == 2, "{s:?}");
    }

    #[test]
    fn pty_without_reader_never_blocks_and_flushes_stale_data() {
        let mut link = match SerialLink::open_pty() {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        let t0 = Instant::now();
        for i in 0..3000u32 {
            assert!(link.send(0, ours(i as u8), &heartbeat()).is_ok());
        }
        assert!(t0.elapsed() < Duration::from_secs(3), "{:?}", t0.elapsed());
        let path = link.pty_path().unwrap_or("").to_string();
        // A late peer sees at most the stale budget before fresh frames.
        let mut peer = open_peer(&path);
        let n = peer.bytes_to_read().unwrap_or(u32::MAX);
        assert!(n <= PTY_STALE_BYTES + 300, "{n} stale bytes");
        assert!(peer_gets_heartbeat(&mut link, &mut peer));
    }

    #[test]
    fn serial_device_path_with_garbage_and_reopen() {
        // A pty stands in for a serial device: we open its slave path as `serial:`, and the
        // test holds the master as the "autopilot".
        let (mut master, slave) = match TTYPort::pair() {
            Ok(p) => p,
            Err(e) => panic!("{e}"),
        };
        let path = slave.name().unwrap_or_default();
        let mut link = match SerialLink::open_device(&path, 921600) {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        assert_eq!(link.describe(), format!("serial:{path}:921600"));
        assert!(link.writer.is_some(), "non-blocking write handle");
        // Garbage, a corrupted frame, then a good one.
        let mut bytes = vec![0x11, 0xFD, 0x05, 0x22, 0x33];
        let mut bad = frame(gcs(3), &command_long());
        bad[12] ^= 0xFF;
        bytes.extend(bad);
        bytes.extend(frame(gcs(4), &command_long()));
        assert!(master.write_all(&bytes).is_ok());
        let deadline = Instant::now() + Duration::from_secs(2);
        let mut got = None;
        while got.is_none() && Instant::now() < deadline {
            got = link.try_recv();
        }
        assert!(matches!(got, Some((h, MavMessage::COMMAND_LONG(_))) if h == gcs(4)));
        let want = frame(gcs(4), &command_long());
        assert_eq!(Link::last_frame(&link), Some(want.as_slice()));
        assert_eq!(Link::pty_path(&link), None);
        assert!(link.stats().bad_frames >= 2, "{:?}", link.stats());

        // Frames reach the master.
        let mut rd = Framer::new();
        let mut buf = [0u8; 512];
        master.set_timeout(Duration::from_millis(20)).ok();
        let mut seen = false;
        let deadline = Instant::now() + Duration::from_secs(2);
        while !seen && Instant::now() < deadline {
            let _ = link.send(0, ours(0), &heartbeat());
            if let Ok(n) = master.read(&mut buf) {
                rd.push(&buf[..n]);
                seen = rd.next_message().is_some();
            }
        }
        assert!(seen);
    }

    #[test]
    fn serial_device_nobody_drains_never_blocks_and_stays_framed() {
        let (mut master, slave) = match TTYPort::pair() {
            Ok(p) => p,
            Err(e) => panic!("{e}"),
        };
        let path = slave.name().unwrap_or_default();
        let mut link = match SerialLink::open_device(&path, 921600) {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        let flow = MavMessage::OPTICAL_FLOW_RAD(mavlink::dialects::common::OPTICAL_FLOW_RAD_DATA {
            time_usec: 1,
            integration_time_us: 10_000,
            integrated_x: 0.25,
            distance: -1.0,
            quality: 200,
            ..Default::default()
        });
        // ~280 KB, far more than the pty buffers hold: must neither block nor error.
        let t0 = Instant::now();
        for i in 0..5000u32 {
            assert!(link.send(0, ours(i as u8), &flow).is_ok());
        }
        let dt = t0.elapsed();
        let s = link.stats();
        assert!(dt < Duration::from_millis(1500), "{dt:?} {s:?}");
        assert!(s.frames_dropped > 0 && s.frames_sent > 0, "{s:?}");
        assert_eq!(s.send_errors, 0, "{s:?}");
        // Drain: everything that went in is whole frames (partial writes were completed).
        let _ = master.set_timeout(Duration::from_millis(20));
        let mut rd = Framer::new();
        let mut buf = [0u8; 4096];
        let mut n_frames = 0u64;
        let deadline = Instant::now() + Duration::from_secs(3);
        while Instant::now() < deadline {
            let _ = link.send(0, ours(0), &heartbeat());
            match master.read(&mut buf) {
                Ok(n) => {
                    rd.push(&buf[..n]);
                    while rd.next_message().is_some() {
                        n_frames += 1;
                    }
                }
                Err(_) => break,
            }
        }
        assert!(n_frames > 100, "{n_frames}");
        assert_eq!(rd.bad_frames(), 0);
        assert!(master_sees_frames(&mut link, &mut master));
    }

    /// Reads from `master` while sending through `link` until a heartbeat from us arrives.
    fn master_sees_frames(link: &mut SerialLink, master: &mut TTYPort) -> bool {
        let _ = master.set_timeout(Duration::from_millis(5));
        let mut rd = Framer::new();
        let mut buf = [0u8; 512];
        let deadline = Instant::now() + Duration::from_secs(3);
        while Instant::now() < deadline {
            let _ = link.send(0, ours(0), &heartbeat());
            let _ = link.try_recv();
            if let Ok(n) = master.read(&mut buf) {
                rd.push(&buf[..n]);
                if let Some((h, m)) = rd.next_message() {
                    return is_heartbeat_from_us(&h, &m);
                }
            }
        }
        false
    }

    #[test]
    fn serial_device_unplugged_and_replugged() {
        // A symlink stands in for a stable device name (like /dev/serial/by-id/...): the
        // "device" is a pty whose master the test holds. Unplug = close the pair; replug = a
        // new pair behind the same name.
        let dir = std::env::temp_dir().join(format!("totflow-serial-{}", std::process::id()));
        let _ = std::fs::create_dir_all(&dir);
        let link_path = dir.join("ttyFAKE");
        let plug = |link_path: &std::path::Path| -> (TTYPort, TTYPort) {
            let pair = match TTYPort::pair() {
                Ok(p) => p,
                Err(e) => panic!("{e}"),
            };
            let _ = std::fs::remove_file(link_path);
            let target = pair.1.name().unwrap_or_default();
            if let Err(e) = std::os::unix::fs::symlink(&target, link_path) {
                panic!("{e}");
            }
            pair
        };
        let (mut master, slave) = plug(&link_path);
        let path = link_path.to_string_lossy().into_owned();
        let mut link = match SerialLink::open_device(&path, 115200) {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        drop(slave);
        assert!(master_sees_frames(&mut link, &mut master));

        // Unplug: sends keep returning Ok, they are counted, nothing blocks.
        drop(master);
        let _ = std::fs::remove_file(&link_path);
        let t0 = Instant::now();
        for _ in 0..300 {
            assert!(link.send(0, ours(1), &heartbeat()).is_ok());
            assert!(link.try_recv().is_none());
        }
        assert!(t0.elapsed() < Duration::from_secs(1), "{:?}", t0.elapsed());
        let s = link.stats();
        assert!(s.send_errors + s.frames_dropped > 0, "{s:?}");

        // Replug: the stream resumes by itself.
        let (mut master, slave) = plug(&link_path);
        drop(slave);
        assert!(master_sees_frames(&mut link, &mut master));
        assert_eq!(link.stats().reconnects, 1, "{:?}", link.stats());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
