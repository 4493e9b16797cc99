//! TCP links: `tcpin:HOST:PORT` (listen; stream to every client) and `tcpout:HOST:PORT`
//! (connect in a background thread; reconnect with backoff 100 ms → 2 s).
//!
//! Sockets are non-blocking. A frame that does not fit the socket buffer completely is finished
//! before the next one (so the byte stream stays well framed); while such a rest is pending,
//! new frames for that peer are dropped (backpressure). A client with an error or EOF is dropped.

use std::io::{self, Read};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::mpsc::{self, Receiver, TryRecvError};
use std::time::Duration;

use super::writer::{PartialWriter, WriteOutcome};
use super::{Backoff, Framer, Inbound, Link, LinkError, LinkStats, WarnGate};

/// Clients served at once by tcpin; more are refused.
const MAX_CLIENTS: usize = 16;
/// Timeout of one background connect attempt (per resolved address).
const CONNECT_TIMEOUT: Duration = Duration::from_secs(2);
const READS_PER_POLL: usize = 4;

/// One connected TCP peer: the stream, its inbound framer and any partial outbound frame.
struct Conn {
    stream: TcpStream,
    peer: SocketAddr,
    framer: Framer,
    writer: PartialWriter,
}

impl Conn {
    fn new(stream: TcpStream, peer: SocketAddr) -> io::Result<Self> {
        stream.set_nonblocking(true)?;
        let _ = stream.set_nodelay(true);
        Ok(Conn {
            stream,
            peer,
            framer: Framer::new(),
            writer: PartialWriter::new(),
        })
    }

    fn write_frame(&mut self, frame: &[u8]) -> WriteOutcome {
        self.writer.write_frame(&mut self.stream, frame)
    }

    /// Next inbound message: from the buffer, else after a few non-blocking reads.
    /// Err = the connection is finished (EOF or error).
    fn poll_recv(&mut self, buf: &mut [u8]) -> io::Result<Option<Inbound>> {
        if let Some(m) = self.framer.next_frame() {
            return Ok(Some(m));
        }
        for _ in 0..READS_PER_POLL {
            match self.stream.read(buf) {
                Ok(0) => {
                    return Err(io::Error::new(
                        io::ErrorKind::UnexpectedEof,
                        "closed by the peer",
                    ));
                }
                Ok(n) => {
                    self.framer.push(&buf[..n]);
                    if let Some(m) = self.framer.next_frame() {
                        return Ok(Some(m));
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(None),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        Ok(None)
    }
}

/// `tcpin:HOST:PORT`: a non-blocking listener; every connected client gets every frame.
pub struct TcpInLink {
    conn: String,
    listener: TcpListener,
    clients: Vec<Conn>,
    next_rx: usize,
    stats: LinkStats,
    /// bad_frames of clients already dropped.
    bad_gone: u64,
    rx: Box<[u8]>,
    warn_accept: WarnGate,
}

impl TcpInLink {
    pub fn open(addr: &str) -> Result<Self, LinkError> {
        let conn = format!("tcpin:{addr}");
        let open_err = |source| LinkError::Open {
            conn: conn.clone(),
            source,
        };
        let listener = TcpListener::bind(addr).map_err(open_err)?;
        listener.set_nonblocking(true).map_err(open_err)?;
        Ok(TcpInLink {
            conn: conn.clone(),
            listener,
            clients: Vec::new(),
            next_rx: 0,
            stats: LinkStats::default(),
            bad_gone: 0,
            rx: vec![0u8; 4096].into_boxed_slice(),
            warn_accept: WarnGate::default(),
        })
    }

    /// The bound address (useful with port 0).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.listener.local_addr().ok()
    }

    /// Number of connected clients.
    pub fn clients(&self) -> usize {
        self.clients.len()
    }

    fn accept_all(&mut self) {
        loop {
            match self.listener.accept() {
                Ok((stream, peer)) => {
                    if self.clients.len() >= MAX_CLIENTS {
                        tracing::warn!(link = %self.conn, "refusing {peer}: {MAX_CLIENTS} clients already");
                        continue;
                    }
                    match Conn::new(stream, peer) {
                        Ok(c) => {
                            tracing::info!(link = %self.conn, "client {peer} connected");
                            self.clients.push(c);
                        }
                        Err(e) => tracing::warn!(link = %self.conn, "client {peer}: {e}"),
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                // ECONNABORTED and friends: that client is gone, others may wait.
                Err(e) if e.kind() == io::ErrorKind::ConnectionAborted => {}
                Err(e) => {
                    if let Some(n) = self.warn_accept.ready() {
                        tracing::warn!(link = %self.conn, suppressed = n, "accept failed: {e}");
                    }
                    return;
                }
            }
        }
    }

    fn drop_client(&mut self, i: usize, why: &io::Error) {
        let c = self.clients.swap_remove(i);
        self.bad_gone += c.framer.bad_frames();
        tracing::info!(link = %self.conn, "client {} dropped: {why}", c.peer);
    }
}

impl Link for TcpInLink {
    fn send(&mut self, _t_us: u64, frame: &[u8]) -> Result<bool, LinkError> {
        self.accept_all();
        let mut sent_to = 0u64;
        let mut i = 0;
        while i < self.clients.len() {
            match self.clients[i].write_frame(frame) {
                WriteOutcome::Sent => {
                    sent_to += 1;
                    i += 1;
                }
                WriteOutcome::Backpressure => i += 1,
                WriteOutcome::Failed(e) => {
                    self.stats.send_errors += 1;
                    self.drop_client(i, &e);
                }
            }
        }
        if sent_to > 0 {
            self.stats.frames_sent += 1;
            self.stats.bytes_sent += sent_to * frame.len() as u64;
            Ok(true)
        } else {
            self.stats.frames_dropped += 1;
            Ok(false)
        }
    }

    fn try_recv_frame(&mut self) -> Option<Inbound> {
        self.accept_all();
        // Round robin so one chatty client cannot starve the others.
        let n = self.clients.len();
        for k in 0..n {
            let i = (self.next_rx + k) % n;
            if i >= self.clients.len() {
                break;
            }
            match self.clients[i].poll_recv(&mut self.rx) {
                Ok(Some(m)) => {
                    self.next_rx = i + 1;
                    self.stats.frames_received += 1;
                    return Some(m);
                }
                Ok(None) => {}
                Err(e) => {
                    self.drop_client(i, &e);
                    return None;
                }
            }
        }
        None
    }

    fn describe(&self) -> String {
        self.conn.clone()
    }

    fn stats(&self) -> LinkStats {
        let live: u64 = self.clients.iter().map(|c| c.framer.bad_frames()).sum();
        LinkStats {
            bad_frames: self.bad_gone + live,
            ..self.stats
        }
    }
}

enum OutState {
    Idle,
    Connecting(Receiver<io::Result<(TcpStream, SocketAddr)>>),
    Connected(Conn),
}

/// `tcpout:HOST:PORT`: connects in a background thread, reconnects with backoff.
pub struct TcpOutLink {
    conn: String,
    addr: String,
    state: OutState,
    backoff: Backoff,
    ever_connected: bool,
    stats: LinkStats,
    bad_gone: u64,
    rx: Box<[u8]>,
    warn_connect: WarnGate,
}

fn connect_blocking(addr: &str) -> io::Result<(TcpStream, SocketAddr)> {
    let mut last = io::Error::new(
        io::ErrorKind::NotFound,
        format!("`{addr}` resolves to nothing"),
    );
    for sa in addr.to_socket_addrs()? {
        match TcpStream::connect_timeout(&sa, CONNECT_TIMEOUT) {
            Ok(s) => return Ok((s, sa)),
            Err(e) => last = e,
        }
    }
    Err(last)
}

impl TcpOutLink {
    /// Starts connecting in the background; never blocks.
    pub fn open(addr: &str) -> Result<Self, LinkError> {
        let mut link = TcpOutLink {
            conn: format!("tcpout:{addr}"),
            addr: addr.to_string(),
            state: OutState::Idle,
            backoff: Backoff::new(),
            ever_connected: false,
            stats: LinkStats::default(),
            bad_gone: 0,
            rx: vec![0u8; 4096].into_boxed_slice(),
            warn_connect: WarnGate::default(),
        };
        link.poll_state();
        Ok(link)
    }

    /// True while a connection is up.
    pub fn is_connected(&self) -> bool {
        matches!(self.state, OutState::Connected(_))
    }

    fn lost(&mut self, what: &str, e: &io::Error) {
        if let OutState::Connected(c) = &self.state {
            self.bad_gone += c.framer.bad_frames();
            tracing::warn!(link = %self.conn, "connection to {} lost ({what}: {e}); reconnecting", c.peer);
        }
        self.state = OutState::Idle;
        self.backoff.reset();
        self.backoff.fail();
    }

    fn poll_state(&mut self) {
        match &self.state {
            OutState::Connected(_) => {}
            OutState::Idle => {
                if !self.backoff.ready() {
                    return;
                }
                let (tx, rx) = mpsc::channel();
                let addr = self.addr.clone();
                let spawned = std::thread::Builder::new()
                    .name("tcpout-connect".into())
                    .spawn(move || {
                        let _ = tx.send(connect_blocking(&addr));
                    });
                match spawned {
                    Ok(_) => self.state = OutState::Connecting(rx),
                    Err(e) => {
                        if let Some(n) = self.warn_connect.ready() {
                            tracing::warn!(link = %self.conn, suppressed = n, "cannot start connecting: {e}");
                        }
                        self.backoff.fail();
                    }
                }
            }
            OutState::Connecting(rx) => match rx.try_recv() {
                Err(TryRecvError::Empty) => {}
                Ok(Ok((stream, peer))) => match Conn::new(stream, peer) {
                    Ok(c) => {
                        tracing::info!(link = %self.conn, "connected to {peer}");
                        if self.ever_connected {
                            self.stats.reconnects += 1;
                        }
                        self.ever_connected = true;
                        self.backoff.reset();
                        self.warn_connect.reset();
                        self.state = OutState::Connected(c);
                    }
                    Err(e) => {
                        self.state = OutState::Idle;
                        self.backoff.fail();
                        if let Some(n) = self.warn_connect.ready() {
                            tracing::warn!(link = %self.conn, suppressed = n, "connect: {e}");
                        }
                    }
                },
                Ok(Err(e)) => {
                    self.state = OutState::Idle;
                    self.backoff.fail();
                    if let Some(n) = self.warn_connect.ready() {
                        tracing::warn!(link = %self.conn, suppressed = n, "cannot connect: {e}; retrying");
                    }
                }
                Err(TryRecvError::Disconnected) => {
                    self.state = OutState::Idle;
                    self.backoff.fail();
                }
            },
        }
    }
}

impl Link for TcpOutLink {
    fn send(&mut self, _t_us: u64, frame: &[u8]) -> Result<bool, LinkError> {
        self.poll_state();
        let OutState::Connected(c) = &mut self.state else {
            self.stats.frames_dropped += 1;
            return Ok(false);
        };
        match c.write_frame(frame) {
            WriteOutcome::Sent => {
                self.stats.frames_sent += 1;
                self.stats.bytes_sent += frame.len() as u64;
                Ok(true)
            }
            WriteOutcome::Backpressure => {
                self.stats.frames_dropped += 1;
                Ok(false)
            }
            WriteOutcome::Failed(e) => {
                self.stats.send_errors += 1;
                self.lost("write", &e);
                Ok(false)
            }
        }
    }

    fn try_recv_frame(&mut self) -> Option<Inbound> {
        self.poll_state();
        let OutState::Connected(c) = &mut self.state else {
            return None;
        };
        match c.poll_recv(&mut self.rx) {
            Ok(Some(m)) => {
                self.stats.frames_received += 1;
                Some(m)
            }
            Ok(None) => None,
            Err(e) => {
                self.lost("read", &e);
                None
            }
        }
    }

    fn describe(&self) -> String {
        self.conn.clone()
    }

    fn stats(&self) -> LinkStats {
        let live = match &self.state {
            OutState::Connected(c) => c.framer.bad_frames(),
            _ => 0,
        };
        LinkStats {
            bad_frames: self.bad_gone + live,
            ..self.stats
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::test_util::*;
    use mavlink::MavHeader;
    use mavlink::dialects::common::MavMessage;
    use std::io::Write;
    use std::time::Instant;

    fn client(addr: SocketAddr) -> TcpStream {
        match TcpStream::connect_timeout(&addr, Duration::from_secs(1)) {
            Ok(s) => {
                let _ = s.set_read_timeout(Some(Duration::from_millis(20)));
                s
            }
            Err(e) => panic!("{e}"),
        }
    }

    /// Sends heartbeats through `link` until `peer` has read one (or 2 s pass).
    fn flows(link: &mut dyn Link, peer: &mut TcpStream) -> bool {
        let mut f = Framer::new();
        let mut buf = [0u8; 1024];
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            let _ = link.send(0, &frame(ours(0), &heartbeat()));
            let _ = link.try_recv();
            if let Ok(n) = peer.read(&mut buf) {
                f.push(&buf[..n]);
                while let Some((h, m)) = f.next_message() {
                    if is_heartbeat_from_us(&h, &m) {
                        return true;
                    }
                }
            }
        }
        false
    }

    fn recv_within(link: &mut dyn Link, want: MavHeader) -> bool {
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            if let Some((h, _)) = link.try_recv()
                && h == want
            {
                return true;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        false
    }

    #[test]
    fn tcpin_serves_two_clients_and_drops_a_closed_one() {
        let mut link = match TcpInLink::open("127.0.0.1:0") {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        let Some(addr) = link.local_addr() else {
            panic!("no addr")
        };
        // No client: dropped, no error.
        assert_eq!(
            link.send(0, &frame(ours(0), &heartbeat())).ok(),
            Some(false)
        );
        let mut a = client(addr);
        let mut b = client(addr);
        assert!(flows(&mut link, &mut a));
        assert!(flows(&mut link, &mut b));
        assert_eq!(link.clients(), 2);
        let _ = a.write_all(&frame(gcs(1), &command_long()));
        let _ = b.write_all(&[0xFD, 0x09, 0x00]); // junk, then a frame
        let _ = b.write_all(&frame(gcs(2), &command_long()));
        // Both clients' commands arrive, in whatever order.
        let mut seen = [false; 2];
        let deadline = Instant::now() + Duration::from_secs(2);
        while seen != [true; 2] && Instant::now() < deadline {
            if let Some((h, MavMessage::COMMAND_LONG(_))) = link.try_recv() {
                for (i, s) in seen.iter_mut().enumerate() {
                    *s |= h == gcs(i as u8 + 1);
                }
            }
        }
        assert_eq!(seen, [true; 2]);
        drop(a);
        let deadline = Instant::now() + Duration::from_secs(2);
        while link.clients() > 1 && Instant::now() < deadline {
            let _ = link.send(0, &frame(ours(0), &heartbeat()));
            let _ = link.try_recv();
        }
        assert_eq!(link.clients(), 1);
        assert!(flows(&mut link, &mut b));
        assert!(link.stats().bad_frames >= 1);
    }

    #[test]
    fn tcpout_reconnects_after_the_server_restarts() {
        let server = match TcpListener::bind("127.0.0.1:0") {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        let Ok(addr) = server.local_addr() else {
            panic!("no addr")
        };
        let t0 = Instant::now();
        let mut link = match TcpOutLink::open(&addr.to_string()) {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        assert!(t0.elapsed() < Duration::from_millis(200), "open blocked");
        let (mut s1, _) = match server.accept() {
            Ok(x) => x,
            Err(e) => panic!("{e}"),
        };
        let _ = s1.set_read_timeout(Some(Duration::from_millis(20)));
        assert!(flows(&mut link, &mut s1));
        let _ = s1.write_all(&frame(gcs(3), &command_long()));
        assert!(recv_within(&mut link, gcs(3)));
        // The server goes away completely...
        drop(s1);
        drop(server);
        let deadline = Instant::now() + Duration::from_millis(500);
        while link.is_connected() && Instant::now() < deadline {
            assert!(link.send(0, &frame(ours(1), &heartbeat())).is_ok());
            let _ = link.try_recv();
            std::thread::sleep(Duration::from_millis(1));
        }
        assert!(!link.is_connected());
        // ...and comes back on the same port.
        let server = match TcpListener::bind(addr) {
            Ok(l) => l,
            Err(e) => panic!("rebind {addr}: {e}"),
        };
        let _ = server.set_nonblocking(true);
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut s2 = None;
        while s2.is_none() && Instant::now() < deadline {
            let _ = link.send(0, &frame(ours(2), &heartbeat()));
            if let Ok((s, _)) = server.accept() {
                let _ = s.set_nonblocking(false);
                let _ = s.set_read_timeout(Some(Duration::from_millis(20)));
                s2 = Some(s);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let Some(mut s2) = s2 else {
            panic!("no reconnect")
        };
        assert!(flows(&mut link, &mut s2));
        assert_eq!(link.stats().reconnects, 1);
    }

    #[test]
    fn tcpout_to_nobody_does_not_block() {
        let port = match TcpListener::bind("127.0.0.1:0") {
            Ok(l) => l.local_addr().map(|a| a.port()).unwrap_or(9),
            Err(e) => panic!("{e}"),
        };
        let mut link = match TcpOutLink::open(&format!("127.0.0.1:{port}")) {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        let t0 = Instant::now();
        for _ in 0..1000 {
            assert_eq!(
                link.send(0, &frame(ours(0), &heartbeat())).ok(),
                Some(false)
            );
            assert!(link.try_recv().is_none());
        }
        assert!(t0.elapsed() < Duration::from_secs(1));
        assert_eq!(link.stats().frames_dropped, 1000);
    }
}
