//! MAVLink links: every output (`CONN`) form of `cli.md`, each able to send MAVLink 2 frames and,
//! where the transport allows, to hand back inbound MAVLink messages.
//!
//! A [`Link`] is driven from one thread by polling: [`Link::send`] and [`Link::try_recv`] never
//! block for more than a few milliseconds. Faults that are part of normal life (no peer yet, a
//! port unplugged, a TCP peer gone) are counted in [`LinkStats`], logged rate-limited with
//! `tracing::warn!`, and retried with backoff; they are never returned as `Err` on every call.
//!
//! Links carry bytes and own no policy about *what* is sent: the caller encodes each message
//! once with [`mavlink::write_v2_msg`] (managing the sequence number) and hands the same frame
//! to every link. Nothing here reads the clock for message content: `t_us` is passed in.
//!
//! Forms: `serial:PATH:BAUD`, `udpout:HOST:PORT`, `udpin:HOST:PORT`, `tcpout:HOST:PORT`,
//! `tcpin:HOST:PORT`, `pty`, `file:PATH`, `tlog:PATH` (see [`ConnSpec`]).

use std::fmt;
use std::str::FromStr;
use std::time::{Duration, Instant};

use mavlink::MavHeader;
use mavlink::dialects::common::MavMessage;

mod file;
pub(crate) mod frame;
mod serial;
mod tcp;
mod udp;
mod writer;

pub use file::FileLink;
pub use frame::Framer;
pub use serial::SerialLink;
pub use tcp::{TcpInLink, TcpOutLink};
pub use udp::UdpLink;

/// One inbound message, with the signature block of its frame when it was signed.
#[derive(Clone, Debug)]
pub struct Inbound {
    /// The header.
    pub header: MavHeader,
    /// The message.
    pub msg: MavMessage,
    /// The MAVLink 2 signature, if the frame carried one.
    pub signature: Option<crate::signing::SignatureBlock>,
}

/// A parsed output address (the `CONN` forms of `cli.md`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ConnSpec {
    /// `serial:PATH:BAUD`: a serial device (8N1, no flow control, opened non-exclusively).
    Serial { path: String, baud: u32 },
    /// `udpout:HOST:PORT`: we send to it, and read replies on the same socket.
    UdpOut { addr: String },
    /// `udpin:HOST:PORT`: we bind it; we send to the last peer we heard from (nothing before).
    UdpIn { addr: String },
    /// `tcpout:HOST:PORT`: we connect (in the background, reconnecting with backoff).
    TcpOut { addr: String },
    /// `tcpin:HOST:PORT`: we listen; every connected client gets the stream.
    TcpIn { addr: String },
    /// `pty`: a pseudo-terminal pair; the bridge keeps the master, peers open the slave path.
    Pty,
    /// `file:PATH`: raw MAVLink frames back to back.
    File { path: String },
    /// `tlog:PATH`: each frame preceded by a big-endian u64 timestamp in µs.
    Tlog { path: String },
}

const FORMS: &str = "serial:PATH:BAUD, udpout:HOST:PORT, udpin:HOST:PORT, tcpout:HOST:PORT, \
                     tcpin:HOST:PORT, pty, file:PATH or tlog:PATH";

fn parse_err(conn: &str, reason: impl Into<String>) -> LinkError {
    LinkError::Parse {
        conn: conn.to_string(),
        reason: reason.into(),
    }
}

/// Checks a `HOST:PORT` address (hostnames and `[v6]:port` allowed; resolution happens on open).
fn check_host_port(conn: &str, kind: &str, addr: &str) -> Result<(), LinkError> {
    let Some((host, port)) = addr.rsplit_once(':') else {
        return Err(parse_err(
            conn,
            format!("{kind}: expected {kind}:HOST:PORT, e.g. {kind}:127.0.0.1:14550"),
        ));
    };
    if host.is_empty() || host == "[]" {
        return Err(parse_err(conn, format!("{kind}: the host is empty")));
    }
    match port.parse::<u16>() {
        Ok(_) => Ok(()),
        Err(_) => Err(parse_err(
            conn,
            format!("{kind}: the port `{port}` is not a number in 0..=65535"),
        )),
    }
}

impl FromStr for ConnSpec {
    type Err = LinkError;

    fn from_str(s: &str) -> Result<Self, LinkError> {
        let conn = s.trim();
        if conn == "pty" {
            return Ok(ConnSpec::Pty);
        }
        let Some((kind, rest)) = conn.split_once(':') else {
            return Err(parse_err(
                conn,
                format!("unknown output form (expected {FORMS})"),
            ));
        };
        match kind {
            "serial" => {
                let Some((path, baud)) = rest.rsplit_once(':') else {
                    return Err(parse_err(
                        conn,
                        "serial: expected serial:PATH:BAUD, e.g. serial:/dev/ttyUSB0:921600",
                    ));
                };
                if path.is_empty() {
                    return Err(parse_err(conn, "serial: the device path is empty"));
                }
                match baud.parse::<u32>() {
                    Ok(b) if b > 0 => Ok(ConnSpec::Serial {
                        path: path.to_string(),
                        baud: b,
                    }),
                    _ => Err(parse_err(
                        conn,
                        format!("serial: the baud rate `{baud}` is not a positive integer"),
                    )),
                }
            }
            "udpout" | "udpin" | "tcpout" | "tcpin" => {
                check_host_port(conn, kind, rest)?;
                let addr = rest.to_string();
                Ok(match kind {
                    "udpout" => ConnSpec::UdpOut { addr },
                    "udpin" => ConnSpec::UdpIn { addr },
                    "tcpout" => ConnSpec::TcpOut { addr },
                    _ => ConnSpec::TcpIn { addr },
                })
            }
            "file" | "tlog" => {
                if rest.is_empty() {
                    return Err(parse_err(conn, format!("{kind}: the file path is empty")));
                }
                let path = rest.to_string();
                Ok(if kind == "file" {
                    ConnSpec::File { path }
                } else {
                    ConnSpec::Tlog { path }
                })
            }
            "pty" => Err(parse_err(conn, "pty takes no argument: write just `pty`")),
            other => Err(parse_err(
                conn,
                format!("unknown output form `{other}:` (expected {FORMS})"),
            )),
        }
    }
}

impl fmt::Display for ConnSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConnSpec::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
            ConnSpec::UdpOut { addr } => write!(f, "udpout:{addr}"),
            ConnSpec::UdpIn { addr } => write!(f, "udpin:{addr}"),
            ConnSpec::TcpOut { addr } => write!(f, "tcpout:{addr}"),
            ConnSpec::TcpIn { addr } => write!(f, "tcpin:{addr}"),
            ConnSpec::Pty => write!(f, "pty"),
            ConnSpec::File { path } => write!(f, "file:{path}"),
            ConnSpec::Tlog { path } => write!(f, "tlog:{path}"),
        }
    }
}

/// Errors of the links layer. Every message names the `CONN` concerned.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The `CONN` string is malformed.
    #[error("invalid output `{conn}`: {reason}")]
    Parse { conn: String, reason: String },
    /// The link could not be opened (bind, create, open, resolve).
    #[error("cannot open output `{conn}`: {source}")]
    Open {
        conn: String,
        #[source]
        source: std::io::Error,
    },
    /// An I/O error that the caller must know about (e.g. flushing a file at the end).
    #[error("I/O error on output `{conn}`: {source}")]
    Io {
        conn: String,
        #[source]
        source: std::io::Error,
    },
}

/// Counters of one link. All are cumulative since the link was opened.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Frames handed to the transport (for tcpin: to at least one client).
    pub frames_sent: u64,
    /// Bytes handed to the transport (for tcpin: summed over clients; tlog: timestamps included).
    pub bytes_sent: u64,
    /// Frames not sent because nobody is connected / no peer known / backpressure.
    pub frames_dropped: u64,
    /// Frames lost to a transport error (port unplugged, socket error, disk error).
    pub send_errors: u64,
    /// Inbound messages returned by `try_recv`.
    pub frames_received: u64,
    /// Inbound junk: CRC failures, unknown message ids, unparseable frames, garbage runs.
    pub bad_frames: u64,
    /// Successful re-opens / re-connects after a loss (the first open is not counted).
    pub reconnects: u64,
}

/// A MAVLink transport. Polled from one thread; see the module docs.
pub trait Link: Send {
    /// Sends `frame`, one complete MAVLink 2 frame already encoded by the caller (the same bytes
    /// go to every link, so each message is encoded once). `t_us` is the timestamp for tlog (µs
    /// since the Unix epoch, or sample time); others ignore it.
    /// Never blocks for more than a few ms: a slow/absent peer means the frame is dropped and
    /// counted. Returns Ok(true) if sent, Ok(false) if dropped (not connected / backpressure /
    /// transport fault, all counted and logged rate-limited).
    fn send(&mut self, t_us: u64, frame: &[u8]) -> Result<bool, LinkError>;
    /// Non-blocking: the next complete inbound MAVLink message, if any (v1 or v2).
    /// Garbage/CRC-failing bytes are skipped, counted in `bad_frames`, and parsing resynchronises.
    fn try_recv_frame(&mut self) -> Option<Inbound>;
    /// [`Link::try_recv_frame`] without the signature.
    fn try_recv(&mut self) -> Option<(MavHeader, MavMessage)> {
        self.try_recv_frame().map(|i| (i.header, i.msg))
    }
    /// Human description, e.g. "udpout:127.0.0.1:14550" or "pty /dev/pts/7".
    fn describe(&self) -> String;
    /// The link's counters.
    fn stats(&self) -> LinkStats;
    /// Flush buffered output (files); called at the end.
    fn flush(&mut self) -> Result<(), LinkError> {
        Ok(())
    }
}

/// An opened link, with what the operator must be told about it.
pub struct Opened {
    /// The link.
    pub link: Box<dyn Link>,
    /// For `pty`: the slave path a peer (MAVProxy, an autopilot) must open; `None` otherwise.
    pub pty_path: Option<String>,
}

/// Opens a link. Never blocks on a peer: tcpin listens non-blocking, tcpout connects in a
/// background thread and retries, udpin waits for a peer, pty waits for someone to open the slave.
///
/// Errors: a malformed/unresolvable address, a port that cannot be bound, a serial device that
/// cannot be opened at start, a file that cannot be created.
///
/// `wait`: a serial device that is not there yet is waited for instead (see
/// [`SerialLink::open_device_waiting`]).
pub fn open(spec: &ConnSpec, wait: bool) -> Result<Opened, LinkError> {
    let link: Box<dyn Link> = match spec {
        ConnSpec::Serial { path, baud } => {
            Box::new(SerialLink::open_device_waiting(path, *baud, wait)?)
        }
        ConnSpec::Pty => {
            let link = SerialLink::open_pty()?;
            let pty_path = link.pty_path().map(str::to_string);
            return Ok(Opened {
                link: Box::new(link),
                pty_path,
            });
        }
        ConnSpec::UdpOut { addr } => Box::new(UdpLink::open_out(addr)?),
        ConnSpec::UdpIn { addr } => Box::new(UdpLink::open_in(addr)?),
        ConnSpec::TcpOut { addr } => Box::new(TcpOutLink::open(addr)?),
        ConnSpec::TcpIn { addr } => Box::new(TcpInLink::open(addr)?),
        ConnSpec::File { path } => Box::new(FileLink::create(path, false)?),
        ConnSpec::Tlog { path } => Box::new(FileLink::create(path, true)?),
    };
    Ok(Opened {
        link,
        pty_path: None,
    })
}

/// Rate limiter for warnings: the first occurrence, then at most one every [`WARN_EVERY`].
#[derive(Debug, Default)]
pub(crate) struct WarnGate {
    last: Option<Instant>,
    suppressed: u64,
}

/// Minimum interval between two warnings of the same kind on one link.
pub(crate) const WARN_EVERY: Duration = Duration::from_secs(5);

impl WarnGate {
    /// `Some(n)` when a warning may be logged now (`n` = occurrences suppressed since the last).
    pub(crate) fn ready(&mut self) -> Option<u64> {
        let now = Instant::now();
        match self.last {
            Some(t) if now.duration_since(t) < WARN_EVERY => {
                self.suppressed += 1;
                None
            }
            _ => {
                self.last = Some(now);
                let n = self.suppressed;
                self.suppressed = 0;
                Some(n)
            }
        }
    }

    /// Forget the history, so the next fault of this kind is logged at once (after recovery).
    pub(crate) fn reset(&mut self) {
        self.last = None;
        self.suppressed = 0;
    }
}

/// Exponential reconnect backoff: 100 ms doubling to 2 s for links ([`Backoff::new`]), to
/// [`crate::port::PORT_BACKOFF_MAX`] for [`crate::port::Port`]'s devices.
#[derive(Debug)]
pub(crate) struct Backoff {
    delay: Duration,
    next: Instant,
    max: Duration,
}

pub(crate) const BACKOFF_MIN: Duration = Duration::from_millis(100);
pub(crate) const BACKOFF_MAX: Duration = Duration::from_secs(2);

impl Backoff {
    pub(crate) fn new() -> Self {
        Self::with_max(BACKOFF_MAX)
    }

    /// Doubling from [`BACKOFF_MIN`] up to `max`.
    pub(crate) fn with_max(max: Duration) -> Self {
        Backoff {
            delay: BACKOFF_MIN,
            next: Instant::now(),
            max,
        }
    }

    /// A failure (or a loss) now: the next attempt waits the current delay, which then doubles.
    pub(crate) fn fail(&mut self) {
        self.next = Instant::now() + self.delay;
        self.delay = (self.delay * 2).min(self.max);
    }

    pub(crate) fn reset(&mut self) {
        self.delay = BACKOFF_MIN;
    }

    pub(crate) fn ready(&self) -> bool {
        Instant::now() >= self.next
    }
}

/// True for the error kinds that mean "try again later" rather than a fault.
pub(crate) fn is_transient(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock
            | std::io::ErrorKind::TimedOut
            | std::io::ErrorKind::Interrupted
    )
}

#[cfg(test)]
pub(crate) mod test_util {
    use mavlink::MavHeader;
    use mavlink::dialects::common::{
        COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavState,
        MavType,
    };

    pub fn ours(seq: u8) -> MavHeader {
        MavHeader {
            system_id: 1,
            component_id: 158,
            sequence: seq,
        }
    }

    pub fn gcs(seq: u8) -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: seq,
        }
    }

    pub fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    pub fn command_long() -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_REQUEST_MESSAGE,
            param1: 106.0,
            target_system: 1,
            target_component: 158,
            ..Default::default()
        })
    }

    pub fn frame(header: MavHeader, msg: &MavMessage) -> Vec<u8> {
        let mut v = Vec::new();
        let r = mavlink::write_v2_msg(&mut v, header, msg);
        assert!(r.is_ok());
        v
    }

    /// Decodes every frame of a byte stream with MavlinkReader.
    pub fn decode_all(bytes: &[u8]) -> Vec<(MavHeader, MavMessage)> {
        let mut rd = mavlink::MavlinkReader::new(bytes);
        let mut out = Vec::new();
        while let Ok(m) = rd.read_any_message::<MavMessage>() {
            out.push(m);
        }
        out
    }

    pub fn is_heartbeat_from_us(h: &MavHeader, m: &MavMessage) -> bool {
        h.system_id == 1 && h.component_id == 158 && matches!(m, MavMessage::HEARTBEAT(_))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conn_spec_round_trip() {
        for s in [
            "serial:/dev/ttyUSB0:921600",
            "serial:/dev/serial/by-id/usb-ArduPilot:if00:57600",
            "udpout:127.0.0.1:14550",
            "udpin:0.0.0.0:14551",
            "tcpout:localhost:5760",
            "tcpin:[::1]:5760",
            "pty",
            "file:out.bin",
            "tlog:/tmp/x y.tlog",
        ] {
            let spec: ConnSpec = s.parse().unwrap_or_else(|e| panic!("{s}: {e}"));
            assert_eq!(spec.to_string(), s);
            assert_eq!(spec.to_string().parse::<ConnSpec>().ok(), Some(spec));
        }
        assert_eq!(
            "serial:/dev/ttyACM0:115200".parse::<ConnSpec>().ok(),
            Some(ConnSpec::Serial {
                path: "/dev/ttyACM0".into(),
                baud: 115200
            })
        );
        assert_eq!(
            "udpout:127.0.0.1:14550".parse::<ConnSpec>().ok(),
            Some(ConnSpec::UdpOut {
                addr: "127.0.0.1:14550".into()
            })
        );
    }

    #[test]
    fn conn_spec_errors_name_the_problem() {
        let cases = [
            ("", "unknown output form"),
            ("bogus", "unknown output form"),
            ("http:x:1", "unknown output form `http:`"),
            ("serial:/dev/ttyUSB0", "expected serial:PATH:BAUD"),
            ("serial:/dev/ttyUSB0:fast", "baud rate `fast`"),
            ("serial:/dev/ttyUSB0:0", "baud rate `0`"),
            ("serial::115200", "device path is empty"),
            ("udpout:127.0.0.1", "expected udpout:HOST:PORT"),
            ("udpout:127.0.0.1:x", "port `x` is not a number"),
            ("udpout:127.0.0.1:99999", "port `99999`"),
            ("udpin::14550", "host is empty"),
            ("tcpout:host", "expected tcpout:HOST:PORT"),
            ("tcpin:nohost:x", "port `x`"),
            ("tcpin:", "expected tcpin:HOST:PORT"),
            ("file:", "file path is empty"),
            ("tlog:", "file path is empty"),
            ("pty:/dev/x", "pty takes no argument"),
        ];
        for (s, want) in cases {
            match s.parse::<ConnSpec>() {
                Ok(v) => panic!("{s:?} parsed as {v:?}"),
                Err(e) => {
                    let msg = e.to_string();
                    assert!(msg.contains(want), "{s:?}: {msg}");
                    assert!(msg.contains(&format!("`{s}`")), "{s:?}: {msg}");
                }
            }
        }
    }

    #[test]
    fn warn_gate_limits() {
        let mut g = WarnGate::default();
        assert_eq!(g.ready(), Some(0));
        assert_eq!(g.ready(), None);
        assert_eq!(g.ready(), None);
        g.reset();
        assert_eq!(g.ready(), Some(0));
    }

    #[test]
    fn open_errors_name_the_conn() {
        let e = open(
            &ConnSpec::File {
                path: "/nonexistent-dir-totflow/x.bin".into(),
            },
            true,
        );
        match e {
            Err(e) => assert!(
                e.to_string()
                    .contains("file:/nonexistent-dir-totflow/x.bin")
            ),
            Ok(_) => panic!("opened a file in a missing directory"),
        }
        let missing = ConnSpec::Serial {
            path: "/dev/totflow-no-such-port".into(),
            baud: 115200,
        };
        match open(&missing, false) {
            Err(e) => assert!(
                e.to_string()
                    .contains("serial:/dev/totflow-no-such-port:115200")
            ),
            Ok(_) => panic!("opened a missing serial port"),
        }
        // Waiting for it instead: a link whose frames are dropped (counted) until it appears.
        match open(&missing, true) {
            Ok(mut o) => {
                assert_eq!(o.link.send(0, &[0xFD, 0, 0]).ok(), Some(false));
                assert_eq!(o.link.describe(), "serial:/dev/totflow-no-such-port:115200");
            }
            Err(e) => panic!("waiting for a missing serial port failed: {e}"),
        }
    }
}
