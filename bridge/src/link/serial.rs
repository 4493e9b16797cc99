//! Serial devices (`serial:PATH:BAUD`) and pseudo-terminals (`pty`): MAVLink over a
//! [`Port`], written frame by frame and polled for input with a zero wait.
//! - The port does the surviving: a device that disappears (BrokenPipe/EIO: USB unplugged) is
//!   closed, logged once and reopened with backoff (100 ms → 0.5 s); sends meanwhile are dropped
//!   and counted. A pty keeps its own slave handle, so a peer closing it never hangs us up.
//! - While nobody reads a pty slave, its input queue would fill with stale frames that a later
//!   peer would receive first; once more than [`PTY_STALE_BYTES`] wait unread, the queue is
//!   flushed.
//! - Backpressure (TimedOut/WouldBlock, or more queued than a ~20 ms budget on a device) drops
//!   the frame; a partially written frame is completed before any new frame is written.

use std::time::{Duration, Instant};

use super::writer::{PartialWriter, WriteOutcome};
use super::{Framer, Inbound, Link, LinkError, LinkStats, WarnGate};
use crate::port::Port;

/// After a write timed out, frames are dropped without trying for this long, so a port nobody
/// drains costs at most one write timeout per `HOLDOFF`.
const HOLDOFF: Duration = Duration::from_millis(20);
/// Unread bytes in the pty slave's input queue above which nobody is considered to read it.
pub const PTY_STALE_BYTES: u32 = 2048;
/// Reads per `try_recv` call at most (each up to `READ_CHUNK` bytes).
const READS_PER_POLL: usize = 4;
const READ_CHUNK: usize = 1024;

/// A serial device or a pty master. Build with [`SerialLink::open_device`] or
/// [`SerialLink::open_pty`].
pub struct SerialLink {
    port: Port,
    /// Devices only: max bytes queued in the driver before frames are dropped.
    budget: Option<u32>,
    framer: Framer,
    stats: LinkStats,
    writer: PartialWriter,
    /// No write attempts before this instant (the last one timed out).
    holdoff_until: Option<Instant>,
    rx: Box<[u8]>,
    warn_stale: WarnGate,
}

/// Max bytes queued in the driver before frames are dropped: about 20 ms of line time,
/// 256..=2048 bytes (below 256 the tty reports writable anyway).
fn queue_budget(baud: u32) -> u32 {
    (baud / 10 / 50).clamp(256, 2048)
}

impl SerialLink {
    fn with(port: Port, budget: Option<u32>) -> Self {
        SerialLink {
            port,
            budget,
            framer: Framer::new(),
            stats: LinkStats::default(),
            writer: PartialWriter::new(),
            holdoff_until: None,
            rx: vec![0u8; READ_CHUNK].into_boxed_slice(),
            warn_stale: WarnGate::default(),
        }
    }

    /// Opens `path` at `baud`, 8N1, no flow control, non-exclusive. Fails if it cannot be opened
    /// now; later losses are recovered automatically.
    pub fn open_device(path: &str, baud: u32) -> Result<Self, LinkError> {
        Self::open_device_waiting(path, baud, false)
    }

    /// As [`Self::open_device`]; with `wait`, a device that is not there yet is waited for
    /// ([`Port::open_device_or_wait`]): frames sent meanwhile are dropped (counted).
    pub fn open_device_waiting(path: &str, baud: u32, wait: bool) -> Result<Self, LinkError> {
        let port =
            Port::open_device_maybe_waiting(path, baud, wait).map_err(|e| LinkError::Open {
                conn: format!("serial:{path}:{baud}"),
                source: e.into(),
            })?;
        Ok(Self::with(port, Some(queue_budget(baud))))
    }

    /// Creates a pty pair; peers (autopilot, MAVProxy, the harness) open [`Self::pty_path`].
    pub fn open_pty() -> Result<Self, LinkError> {
        let port = Port::open_pty().map_err(|e| LinkError::Open {
            conn: "pty".to_string(),
            source: e.into(),
        })?;
        Ok(Self::with(port, None))
    }

    /// The slave path of a pty link (what a peer opens), `None` for a serial device.
    pub fn pty_path(&self) -> Option<&str> {
        self.port.pty_path()
    }

    /// After a transport error: a closed device takes its stream state with it (a partial frame
    /// either way can never be completed on the reopened port).
    fn after_fault(&mut self) {
        if !self.port.is_open() {
            self.writer.clear();
            self.framer.reset();
        }
    }

    /// True when the frame must be dropped for backpressure (checked before writing it).
    fn congested(&mut self, frame_len: usize) -> bool {
        // Nobody reading the pty slave: flush the stale queue rather than let a later peer
        // receive old frames (and rather than block once the queue is full).
        if let Some(unread) = self.port.discard_stale_input(PTY_STALE_BYTES)
            && let Some(n) = self.warn_stale.ready()
        {
            tracing::warn!(
                link = %self.describe(), suppressed = n,
                "nobody reads the pty; discarding {unread} stale bytes"
            );
        }
        match (self.budget, self.port.queued_out()) {
            (Some(budget), Some(queued)) => {
                u64::from(queued) + frame_len as u64 > u64::from(budget)
            }
            _ => false,
        }
    }

    fn try_read(&mut self) -> Option<Inbound> {
        for _ in 0..READS_PER_POLL {
            match self.port.read(&mut self.rx, Duration::ZERO) {
                Ok(0) => return None,
                Ok(n) => {
                    self.framer.push(&self.rx[..n]);
                    if let Some(m) = self.framer.next_frame() {
                        return Some(m);
                    }
                }
                Err(_) => {
                    // Logged by the port, which reopens it.
                    self.after_fault();
                    return None;
                }
            }
        }
        None
    }

    /// Counts the outcome of a write; true when the frame went out.
    fn count(&mut self, outcome: WriteOutcome, frame_len: usize) -> bool {
        match outcome {
            WriteOutcome::Sent => {
                self.stats.frames_sent += 1;
                self.stats.bytes_sent += frame_len as u64;
                true
            }
            WriteOutcome::Backpressure => {
                self.holdoff_until = Some(Instant::now() + HOLDOFF);
                self.stats.frames_dropped += 1;
                false
            }
            WriteOutcome::Failed(_) => {
                // Logged by the port, which reopens a device.
                self.stats.send_errors += 1;
                self.after_fault();
                false
            }
        }
    }
}

impl Link for SerialLink {
    fn send(&mut self, _t_us: u64, frame: &[u8]) -> Result<bool, LinkError> {
        if !self.port.ready() {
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
        // The rest of an earlier frame first; the congestion check then sees it queued.
        match self.writer.finish(&mut self.port) {
            WriteOutcome::Sent => {}
            other => return Ok(self.count(other, 0)),
        }
        if self.congested(frame.len()) {
            self.stats.frames_dropped += 1;
            return Ok(false);
        }
        let outcome = self.writer.write_frame(&mut self.port, frame);
        Ok(self.count(outcome, frame.len()))
    }

    fn try_recv_frame(&mut self) -> Option<Inbound> {
        let m = match self.framer.next_frame() {
            Some(m) => Some(m),
            None => self.try_read(),
        };
        if m.is_some() {
            self.stats.frames_received += 1;
        }
        m
    }

    fn describe(&self) -> String {
        self.port.describe()
    }

    fn stats(&self) -> LinkStats {
        LinkStats {
            bad_frames: self.framer.bad_frames(),
            reconnects: self.port.reconnects(),
            ..self.stats
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::test_util::*;
    use crate::link::{ConnSpec, Opened, open};
    use mavlink::dialects::common::MavMessage;
    use serialport::{SerialPort, TTYPort};
    use std::io::{Read, Write};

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
            let _ = link.send(0, &frame(ours(seq), &heartbeat()));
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
        let Opened { mut link, pty_path } = match open(&ConnSpec::Pty, false) {
            Ok(o) => o,
            Err(e) => panic!("{e}"),
        };
        let desc = link.describe();
        let path = desc.strip_prefix("pty ").unwrap_or("").to_string();
        assert!(path.starts_with("/dev/"), "{desc}");
        assert_eq!(pty_path.as_deref(), Some(path.as_str()));

        // Frames sent before anybody opened the slave must not error.
        for i in 0..50u8 {
            assert!(link.send(0, &frame(ours(i), &heartbeat())).is_ok());
        }

        let mut peer = open_peer(&path);
        assert!(peer_gets_heartbeat(link.as_mut(), &mut peer));
        assert!(link_gets_command(link.as_mut(), &mut peer, 1));

        // The peer goes away; sending goes on without errors; the peer comes back.
        drop(peer);
        for i in 0..200u8 {
            assert!(link.send(0, &frame(ours(i), &heartbeat())).is_ok());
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
            assert!(link.send(0, &frame(ours(i as u8), &heartbeat())).is_ok());
        }
        assert!(t0.elapsed() < Duration::from_secs(3), "{:?}", t0.elapsed());
        let path = link.pty_path().unwrap_or("").to_string();
        // A late peer sees at most the stale budget before fresh frames. The budget is checked
        // on each send against what the kernel has queued; on a busy machine the pty's flip
        // buffer may still hold the last writes when the check runs (measured with both cores
        // loaded: 2478 bytes queued after the last send), so let the kernel deliver them and
        // send once more, as the stream would, before looking.
        let mut peer = open_peer(&path);
        std::thread::sleep(Duration::from_millis(50));
        assert!(link.send(0, &frame(ours(0), &heartbeat())).is_ok());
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
        // The message is the good frame, byte for byte: re-encoded it gives the same bytes.
        let want = frame(gcs(4), &command_long());
        assert_eq!(got.map(|(h, m)| frame(h, &m)), Some(want));
        assert_eq!(link.pty_path(), None);
        assert!(link.stats().bad_frames >= 2, "{:?}", link.stats());

        // Frames reach the master.
        let mut rd = Framer::new();
        let mut buf = [0u8; 512];
        master.set_timeout(Duration::from_millis(20)).ok();
        let mut seen = false;
        let deadline = Instant::now() + Duration::from_secs(2);
        while !seen && Instant::now() < deadline {
            let _ = link.send(0, &frame(ours(0), &heartbeat()));
            if let Ok(n) = master.read(&mut buf) {
                rd.push(&buf[..n]);
                seen = rd.next_message().is_some();
            }
        }
        assert!(seen);
        // Opened on the first write.
        assert!(
            link.port.has_nonblocking_writer(),
            "non-blocking write handle"
        );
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
            assert!(link.send(0, &frame(ours(i as u8), &flow)).is_ok());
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
            let _ = link.send(0, &frame(ours(0), &heartbeat()));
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
            let _ = link.send(0, &frame(ours(0), &heartbeat()));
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
            assert!(link.send(0, &frame(ours(1), &heartbeat())).is_ok());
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
