//! UDP links: `udpout:HOST:PORT` (send to it, read replies on the same socket) and
//! `udpin:HOST:PORT` (bind it, answer the last peer heard from).
//!
//! Non-blocking sockets; each datagram is framed on its own (whole frames per datagram).
//! An absent peer (ECONNREFUSED after an ICMP port-unreachable, or nothing at all) is
//! counted and logged rate-limited, never an `Err`.

use std::collections::VecDeque;
use std::io;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, ToSocketAddrs, UdpSocket};

use super::{Framer, Inbound, Link, LinkError, LinkStats, WarnGate};

/// Inbound messages kept when nobody calls `try_recv` (older ones are dropped).
const MAX_QUEUED: usize = 256;
/// Datagrams read per poll at most.
const DATAGRAMS_PER_POLL: usize = 16;

enum Mode {
    Out { target: SocketAddr },
    In { peer: Option<SocketAddr> },
}

/// A UDP link; see the module docs.
pub struct UdpLink {
    mode: Mode,
    conn: String,
    sock: UdpSocket,
    framer: Framer,
    queue: VecDeque<Inbound>,
    stats: LinkStats,
    rx: Box<[u8]>,
    warn_send: WarnGate,
    warn_recv: WarnGate,
}

fn resolve(conn: &str, addr: &str) -> Result<SocketAddr, LinkError> {
    let open_err = |source| LinkError::Open {
        conn: conn.to_string(),
        source,
    };
    let mut addrs = addr.to_socket_addrs().map_err(open_err)?;
    addrs.next().ok_or_else(|| {
        open_err(io::Error::new(
            io::ErrorKind::NotFound,
            format!("`{addr}` resolves to no address"),
        ))
    })
}

impl UdpLink {
    fn with(mode: Mode, conn: String, sock: UdpSocket) -> Result<Self, LinkError> {
        sock.set_nonblocking(true)
            .map_err(|source| LinkError::Open {
                conn: conn.clone(),
                source,
            })?;
        Ok(UdpLink {
            mode,
            conn,
            sock,
            framer: Framer::new(),
            queue: VecDeque::new(),
            stats: LinkStats::default(),
            rx: vec![0u8; 65536].into_boxed_slice(),
            warn_send: WarnGate::default(),
            warn_recv: WarnGate::default(),
        })
    }

    /// `udpout:HOST:PORT`: binds an ephemeral port (on loopback when the target is loopback).
    pub fn open_out(addr: &str) -> Result<Self, LinkError> {
        let conn = format!("udpout:{addr}");
        let target = resolve(&conn, addr)?;
        let local: SocketAddr = match target.ip() {
            IpAddr::V4(ip) if ip.is_loopback() => (Ipv4Addr::LOCALHOST, 0).into(),
            IpAddr::V4(_) => (Ipv4Addr::UNSPECIFIED, 0).into(),
            IpAddr::V6(ip) if ip.is_loopback() => (Ipv6Addr::LOCALHOST, 0).into(),
            IpAddr::V6(_) => (Ipv6Addr::UNSPECIFIED, 0).into(),
        };
        let sock = UdpSocket::bind(local).map_err(|source| LinkError::Open {
            conn: conn.clone(),
            source,
        })?;
        // Allows a broadcast target (e.g. 192.168.1.255); harmless otherwise.
        let _ = sock.set_broadcast(true);
        Self::with(Mode::Out { target }, conn, sock)
    }

    /// `udpin:HOST:PORT`: binds it; sends go to the last peer heard from.
    pub fn open_in(addr: &str) -> Result<Self, LinkError> {
        let conn = format!("udpin:{addr}");
        let local = resolve(&conn, addr)?;
        let sock = UdpSocket::bind(local).map_err(|source| LinkError::Open {
            conn: conn.clone(),
            source,
        })?;
        Self::with(Mode::In { peer: None }, conn, sock)
    }

    /// The local address the socket is bound to.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.sock.local_addr().ok()
    }

    /// The peer we send to (udpout: the target; udpin: the last sender, if any).
    pub fn peer(&self) -> Option<SocketAddr> {
        match self.mode {
            Mode::Out { target } => Some(target),
            Mode::In { peer } => peer,
        }
    }

    /// Reads pending datagrams into the queue (learning the peer for udpin).
    fn poll_socket(&mut self) {
        for _ in 0..DATAGRAMS_PER_POLL {
            match self.sock.recv_from(&mut self.rx) {
                Ok((n, src)) => {
                    if let Mode::In { peer } = &mut self.mode
                        && *peer != Some(src)
                    {
                        tracing::info!(link = %self.conn, "peer is now {src}");
                        *peer = Some(src);
                    }
                    self.framer.push(&self.rx[..n]);
                    while let Some(m) = self.framer.next_frame() {
                        if self.queue.len() >= MAX_QUEUED {
                            self.queue.pop_front();
                        }
                        self.queue.push_back(m);
                    }
                    self.framer.end_datagram();
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                // An ICMP error of an earlier send; nothing to read.
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {}
                Err(e) => {
                    if let Some(n) = self.warn_recv.ready() {
                        tracing::warn!(link = %self.conn, suppressed = n, "receive failed: {e}");
                    }
                    return;
                }
            }
        }
    }
}

impl Link for UdpLink {
    fn send(&mut self, _t_us: u64, frame: &[u8]) -> Result<bool, LinkError> {
        if matches!(self.mode, Mode::In { peer: None }) {
            self.poll_socket();
        }
        let Some(to) = self.peer() else {
            self.stats.frames_dropped += 1;
            return Ok(false);
        };
        match self.sock.send_to(frame, to) {
            Ok(_) => {
                self.stats.frames_sent += 1;
                self.stats.bytes_sent += frame.len() as u64;
                self.warn_send.reset();
                Ok(true)
            }
            Err(e) => {
                match e.kind() {
                    io::ErrorKind::WouldBlock
                    | io::ErrorKind::ConnectionRefused
                    | io::ErrorKind::Interrupted => self.stats.frames_dropped += 1,
                    _ => self.stats.send_errors += 1,
                }
                if e.kind() != io::ErrorKind::WouldBlock
                    && let Some(n) = self.warn_send.ready()
                {
                    tracing::warn!(link = %self.conn, suppressed = n, "send to {to} failed: {e}");
                }
                Ok(false)
            }
        }
    }

    fn try_recv_frame(&mut self) -> Option<Inbound> {
        if self.queue.is_empty() {
            self.poll_socket();
        }
        let m = self.queue.pop_front()?;
        self.stats.frames_received += 1;
        Some(m)
    }

    fn describe(&self) -> String {
        self.conn.clone()
    }

    fn stats(&self) -> LinkStats {
        LinkStats {
            bad_frames: self.framer.bad_frames(),
            ..self.stats
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::test_util::*;
    use crate::link::{ConnSpec, open};
    use mavlink::MavHeader;
    use mavlink::dialects::common::MavMessage;
    use std::time::{Duration, Instant};

    fn local_udp() -> UdpSocket {
        match UdpSocket::bind("127.0.0.1:0") {
            Ok(s) => {
                let _ = s.set_read_timeout(Some(Duration::from_millis(500)));
                s
            }
            Err(e) => panic!("{e}"),
        }
    }

    fn wait_recv(link: &mut dyn Link) -> Option<(MavHeader, MavMessage)> {
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            if let Some(m) = link.try_recv() {
                return Some(m);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        None
    }

    #[test]
    fn udpout_sends_a_decodable_frame_and_hears_the_reply() {
        let gcs_sock = local_udp();
        let port = gcs_sock.local_addr().map(|a| a.port()).unwrap_or(0);
        let spec: ConnSpec = format!("udpout:127.0.0.1:{port}")
            .parse()
            .unwrap_or(ConnSpec::Pty);
        let mut link = match open(&spec, false) {
            Ok(o) => o.link,
            Err(e) => panic!("{e}"),
        };
        assert_eq!(link.describe(), format!("udpout:127.0.0.1:{port}"));
        assert_eq!(link.send(0, &frame(ours(5), &heartbeat())).ok(), Some(true));
        let mut buf = [0u8; 600];
        let (n, from) = match gcs_sock.recv_from(&mut buf) {
            Ok(x) => x,
            Err(e) => panic!("{e}"),
        };
        let got = decode_all(&buf[..n]);
        assert_eq!(got.len(), 1);
        assert!(is_heartbeat_from_us(&got[0].0, &got[0].1));
        assert_eq!(got[0].0.sequence, 5);
        // The GCS answers to the address our socket sends from.
        let _ = gcs_sock.send_to(&frame(gcs(9), &command_long()), from);
        let m = wait_recv(link.as_mut());
        assert!(matches!(m, Some((h, MavMessage::COMMAND_LONG(_))) if h == gcs(9)));
        // The message is the GCS's frame, byte for byte: re-encoded it gives the same bytes.
        let want = frame(gcs(9), &command_long());
        assert_eq!(m.map(|(h, msg)| frame(h, &msg)), Some(want));
        let s = link.stats();
        assert_eq!((s.frames_sent, s.frames_received, s.bad_frames), (1, 1, 0));
    }

    #[test]
    fn udpin_learns_the_peer() {
        let mut link = match UdpLink::open_in("127.0.0.1:0") {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        let Some(addr) = link.local_addr() else {
            panic!("no local addr")
        };
        // Nobody heard yet: dropped, not an error.
        assert_eq!(
            link.send(0, &frame(ours(0), &heartbeat())).ok(),
            Some(false)
        );
        assert_eq!(link.stats().frames_dropped, 1);
        let peer = local_udp();
        // Garbage datagram, then a command.
        let _ = peer.send_to(&[0xFD, 1, 2, 3], addr);
        let _ = peer.send_to(&frame(gcs(1), &command_long()), addr);
        let m = wait_recv(&mut link);
        assert!(matches!(m, Some((h, MavMessage::COMMAND_LONG(_))) if h == gcs(1)));
        assert_eq!(link.peer(), peer.local_addr().ok());
        assert_eq!(link.send(0, &frame(ours(1), &heartbeat())).ok(), Some(true));
        let mut buf = [0u8; 600];
        let n = peer.recv(&mut buf).unwrap_or(0);
        let got = decode_all(&buf[..n]);
        assert!(got.len() == 1 && is_heartbeat_from_us(&got[0].0, &got[0].1));
        assert_eq!(link.stats().bad_frames, 1);
    }

    #[test]
    fn absent_udp_peer_no_err_no_panic() {
        // Find a free port, then close it so nothing listens there.
        let port = local_udp().local_addr().map(|a| a.port()).unwrap_or(9);
        let mut link = match UdpLink::open_out(&format!("127.0.0.1:{port}")) {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        let t0 = Instant::now();
        for i in 0..1000u32 {
            assert!(link.send(0, &frame(ours(i as u8), &heartbeat())).is_ok());
            assert!(link.try_recv().is_none());
        }
        assert!(t0.elapsed() < Duration::from_secs(2));
        let s = link.stats();
        assert_eq!(
            s.frames_sent + s.frames_dropped + s.send_errors,
            1000,
            "{s:?}"
        );
    }
}
