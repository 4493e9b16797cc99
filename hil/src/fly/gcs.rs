//! The ground-station side of the closed loop: one MAVLink TCP connection to the SITL's GCS port.
//!
//! A reader thread decodes every frame (the common dialect with the `mavlink` crate; ArduPilot's
//! `EKF_STATUS_REPORT`, id 193 of its own dialect, from the raw payload) and hands it, stamped with
//! its arrival on the harness's monotonic clock, to the flying thread through a channel. The
//! flying thread writes commands, RC overrides and heartbeats.

use std::io::Write;
use std::net::{TcpStream, UdpSocket};
use std::sync::mpsc::{self, Receiver};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavState,
    MavType, RC_CHANNELS_OVERRIDE_DATA,
};
use mavlink::{MAVLinkMessageRaw, MavHeader, MavlinkReader, MavlinkVersion, Message};

/// ArduPilot's EKF_STATUS_REPORT (ardupilotmega dialect, id 193): its flags and normalised
/// innovation test ratios ("variances" in the message's names).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EkfStatus {
    /// Velocity innovation test ratio.
    pub velocity: f32,
    /// Horizontal position innovation test ratio.
    pub pos_horiz: f32,
    /// Vertical position innovation test ratio.
    pub pos_vert: f32,
    /// Compass innovation test ratio.
    pub compass: f32,
    /// Terrain (rangefinder) innovation test ratio.
    pub terrain: f32,
    /// EKF_STATUS_FLAGS.
    pub flags: u16,
}

impl EkfStatus {
    /// Decodes the payload (fields by size: five f32, then the u16 flags; MAVLink 2 trims
    /// trailing zeros, so a short payload is zero-extended).
    pub fn parse(payload: &[u8]) -> EkfStatus {
        let mut b = [0u8; 22];
        let n = payload.len().min(22);
        b[..n].copy_from_slice(&payload[..n]);
        let f = |i: usize| f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        EkfStatus {
            velocity: f(0),
            pos_horiz: f(4),
            pos_vert: f(8),
            compass: f(12),
            terrain: f(16),
            flags: u16::from_le_bytes([b[20], b[21]]),
        }
    }
}

/// What arrived from the autopilot.
#[derive(Debug, Clone)]
pub enum Inbound {
    /// A common-dialect message.
    Msg(MavHeader, Box<MavMessage>),
    /// EKF_STATUS_REPORT.
    Ekf(EkfStatus),
    /// The connection ended (with why).
    Closed(String),
}

/// How the harness writes to the autopilot.
enum Out {
    /// ArduPilot's SITL: a TCP serial port.
    Tcp(TcpStream),
    /// PX4: its GCS link's UDP port (the socket is connected to it).
    Udp(UdpSocket),
}

/// One MAVLink connection to the autopilot (TCP for ArduPilot's SITL, UDP for PX4's).
pub struct Gcs {
    out: Out,
    /// Cleared on drop: the UDP reader (which holds the socket) ends at its next read timeout.
    open: std::sync::Arc<std::sync::atomic::AtomicBool>,
    /// The UDP reader, joined on drop so that its socket is closed before the next mission binds
    /// the same port.
    reader: Option<std::thread::JoinHandle<()>>,
    rx: Receiver<(Instant, Inbound)>,
    seq: u8,
    target: (u8, u8),
}

/// ArduCopter flight modes used here (custom_mode).
pub mod mode {
    /// ALT_HOLD.
    pub const ALT_HOLD: u32 = 2;
    /// LOITER.
    pub const LOITER: u32 = 5;
    /// LAND.
    pub const LAND: u32 = 9;
}

impl Drop for Gcs {
    fn drop(&mut self) {
        self.open.store(false, std::sync::atomic::Ordering::Relaxed);
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }
}

impl Gcs {
    /// Connects to `addr` (retrying for up to `timeout`: the SITL binds its ports a moment after
    /// it starts) and starts the reader.
    pub fn connect(addr: &str, timeout: Duration) -> std::io::Result<Gcs> {
        let t0 = Instant::now();
        let stream = loop {
            match TcpStream::connect(addr) {
                Ok(s) => break s,
                Err(e) if t0.elapsed() < timeout => {
                    let _ = e;
                    std::thread::sleep(Duration::from_millis(200));
                }
                Err(e) => return Err(e),
            }
        };
        let _ = stream.set_nodelay(true);
        let reader = stream.try_clone()?;
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut rd = MavlinkReader::new(reader);
            loop {
                match rd.read_raw_message::<MavMessage>(MavlinkVersion::V2) {
                    Ok(MAVLinkMessageRaw::V2(raw)) => {
                        if let Some(ev) = decode(&raw)
                            && tx.send((Instant::now(), ev)).is_err()
                        {
                            return;
                        }
                    }
                    Ok(_) => {}
                    Err(mavlink::error::MessageReadError::Io(e))
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::UnexpectedEof
                                | std::io::ErrorKind::ConnectionReset
                                | std::io::ErrorKind::BrokenPipe
                        ) =>
                    {
                        let _ = tx.send((Instant::now(), Inbound::Closed(e.to_string())));
                        return;
                    }
                    Err(_) => {}
                }
            }
        });
        Ok(Gcs {
            open: Default::default(),
            reader: None,
            out: Out::Tcp(stream),
            rx,
            seq: 0,
            target: (1, 1),
        })
    }

    /// Binds the UDP address `local` (PX4's GCS link sends to 127.0.0.1:14550), waits up to
    /// `timeout` for the first datagram and from then on talks to its sender (PX4's link port,
    /// 18570 for instance 0). Each datagram holds whole frames.
    pub fn udp(local: &str, timeout: Duration) -> std::io::Result<Gcs> {
        // The previous mission's socket may not be closed yet (its reader is joined on drop,
        // but a run elsewhere may hold the port for a moment): retry for up to 10 s.
        let t0 = Instant::now();
        let sock = loop {
            match UdpSocket::bind(local) {
                Ok(s) => break s,
                Err(e)
                    if e.kind() == std::io::ErrorKind::AddrInUse
                        && t0.elapsed() < Duration::from_secs(10) =>
                {
                    std::thread::sleep(Duration::from_millis(100));
                }
                Err(e) => {
                    return Err(std::io::Error::new(
                        e.kind(),
                        format!("binding UDP {local}: {e}"),
                    ));
                }
            }
        };
        sock.set_read_timeout(Some(timeout))?;
        let mut probe = [0u8; 2048];
        let (_, peer) = sock.recv_from(&mut probe).map_err(|e| {
            std::io::Error::new(
                e.kind(),
                format!("nothing arrived on UDP {local} within {timeout:?} ({e})"),
            )
        })?;
        sock.connect(peer)?;
        sock.set_read_timeout(Some(Duration::from_millis(200)))?;
        let reader = sock.try_clone()?;
        let (tx, rx) = mpsc::channel();
        let open = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
        let still = open.clone();
        let reader = std::thread::spawn(move || {
            let mut buf = vec![0u8; 65536];
            while still.load(std::sync::atomic::Ordering::Relaxed) {
                let n = match reader.recv(&mut buf) {
                    Ok(n) => n,
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock
                                | std::io::ErrorKind::TimedOut
                                | std::io::ErrorKind::Interrupted
                        ) =>
                    {
                        continue;
                    }
                    // Nobody listens on the peer port yet (ICMP refused): keep waiting.
                    Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
                        std::thread::sleep(Duration::from_millis(50));
                        continue;
                    }
                    Err(e) => {
                        let _ = tx.send((Instant::now(), Inbound::Closed(e.to_string())));
                        return;
                    }
                };
                let now = Instant::now();
                let mut rd = MavlinkReader::new(std::io::Cursor::new(&buf[..n]));
                while let Ok(m) = rd.read_raw_message::<MavMessage>(MavlinkVersion::V2) {
                    if let MAVLinkMessageRaw::V2(raw) = m
                        && let Some(ev) = decode(&raw)
                        && tx.send((now, ev)).is_err()
                    {
                        return;
                    }
                }
            }
        });
        Ok(Gcs {
            open,
            reader: Some(reader),
            out: Out::Udp(sock),
            rx,
            seq: 0,
            target: (1, 1),
        })
    }

    /// Everything that arrived since the last call.
    pub fn drain(&self) -> Vec<(Instant, Inbound)> {
        self.rx.try_iter().collect()
    }

    /// Waits up to `timeout` for the next inbound item.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<(Instant, Inbound)> {
        self.rx.recv_timeout(timeout).ok()
    }

    fn send(&mut self, msg: &MavMessage) -> std::io::Result<()> {
        let h = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        let mut buf = Vec::with_capacity(64);
        mavlink::write_v2_msg(&mut buf, h, msg).map_err(std::io::Error::other)?;
        match &mut self.out {
            Out::Tcp(s) => s.write_all(&buf),
            Out::Udp(s) => match s.send(&buf) {
                Ok(_) => Ok(()),
                // The link is not up yet: a datagram lost, as on a radio.
                Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => Ok(()),
                Err(e) => Err(e),
            },
        }
    }

    /// A GCS heartbeat (keeps the autopilot's GCS failsafe quiet).
    pub fn heartbeat(&mut self) -> std::io::Result<()> {
        self.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }))
    }

    /// COMMAND_LONG to the autopilot.
    pub fn command(&mut self, command: MavCmd, p: [f32; 7]) -> std::io::Result<()> {
        let (ts, tc) = self.target;
        self.send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: ts,
            target_component: tc,
            confirmation: 0,
        }))
    }

    /// Asks for message `id` every `interval_us`.
    pub fn interval(&mut self, id: u32, interval_us: f32) -> std::io::Result<()> {
        self.command(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [id as f32, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// Switches to ArduCopter flight mode `custom_mode` (see `mode`).
    pub fn set_mode(&mut self, custom_mode: u32) -> std::io::Result<()> {
        // MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.
        self.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, custom_mode as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// Arms, forcing past the pre-arm checks (21196: ArduPilot's force magic) — no GPS here.
    pub fn arm(&mut self) -> std::io::Result<()> {
        self.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 21196.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// Arms through the autopilot's pre-arm checks (PX4: they must pass on flow and range).
    pub fn arm_checked(&mut self) -> std::io::Result<()> {
        self.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// Sets one parameter (REAL32 value).
    pub fn set_param(&mut self, name: &str, value: f32) -> std::io::Result<()> {
        let (ts, tc) = self.target;
        self.send(&MavMessage::PARAM_SET(
            mavlink::dialects::common::PARAM_SET_DATA {
                param_value: value,
                target_system: ts,
                target_component: tc,
                param_id: name.into(),
                param_type: mavlink::dialects::common::MavParamType::MAV_PARAM_TYPE_REAL32,
            },
        ))
    }

    /// PX4 Offboard: a local NED position setpoint (m; yaw rad) — positions only, the rest
    /// ignored.
    pub fn position_target(&mut self, n: f32, e: f32, d: f32, yaw: f32) -> std::io::Result<()> {
        use mavlink::dialects::common::{MavFrame, PositionTargetTypemask as M};
        let (ts, tc) = self.target;
        let ignore = M::POSITION_TARGET_TYPEMASK_VX_IGNORE
            | M::POSITION_TARGET_TYPEMASK_VY_IGNORE
            | M::POSITION_TARGET_TYPEMASK_VZ_IGNORE
            | M::POSITION_TARGET_TYPEMASK_AX_IGNORE
            | M::POSITION_TARGET_TYPEMASK_AY_IGNORE
            | M::POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | M::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE;
        self.send(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(
            mavlink::dialects::common::SET_POSITION_TARGET_LOCAL_NED_DATA {
                x: n,
                y: e,
                z: d,
                yaw,
                type_mask: ignore,
                target_system: ts,
                target_component: tc,
                coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
                ..Default::default()
            },
        ))
    }

    /// RC overrides: roll, pitch, throttle, yaw (µs); the other channels are left alone.
    pub fn rc(&mut self, roll: u16, pitch: u16, throttle: u16, yaw: u16) -> std::io::Result<()> {
        let (ts, tc) = self.target;
        let keep = u16::MAX; // "ignore this channel"
        self.send(&MavMessage::RC_CHANNELS_OVERRIDE(
            RC_CHANNELS_OVERRIDE_DATA {
                chan1_raw: roll,
                chan2_raw: pitch,
                chan3_raw: throttle,
                chan4_raw: yaw,
                chan5_raw: keep,
                chan6_raw: keep,
                chan7_raw: keep,
                chan8_raw: keep,
                target_system: ts,
                target_component: tc,
                ..Default::default()
            },
        ))
    }
}

/// One frame as what the flying thread takes: ArduPilot's EKF_STATUS_REPORT from its payload,
/// a common-dialect message parsed, anything else (other dialects' ids) `None`.
fn decode(raw: &mavlink::MAVLinkV2MessageRaw) -> Option<Inbound> {
    if raw.message_id() == 193 {
        return Some(Inbound::Ekf(EkfStatus::parse(raw.payload())));
    }
    MavMessage::parse(MavlinkVersion::V2, raw.message_id(), raw.payload())
        .ok()
        .map(|m| {
            Inbound::Msg(
                MavHeader {
                    system_id: raw.system_id(),
                    component_id: raw.component_id(),
                    sequence: raw.sequence(),
                },
                Box::new(m),
            )
        })
}
