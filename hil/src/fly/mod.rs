//! `totflow-hil fly`: the closed loop with an ArduCopter SITL (`spec/cli.md`).
//!
//! ```text
//! SITL ──SIM_STATE (100 Hz, GCS link)──▶ pose track ─▶ rig simulator (1 kHz, every retina)
//!   ▲                                                        │ sensor-board frames, one pty per retina
//!   │ OPTICAL_FLOW (FLOW_TYPE 5, SITL serial 1)               ▼
//!   └─────────────────────────────────────────── `totflow` (a separate process) ◀┘
//! ```
//! The harness is also the pilot: over the GCS link it sets modes, arms, keeps
//! `RC_CHANNELS_OVERRIDE` alive and flies a mission, while it records the truth (`SIM_STATE`),
//! the EKF's view (`LOCAL_POSITION_NED`, `EKF_STATUS_REPORT`), the autopilot's flow health
//! (`SYS_STATUS`), its STATUSTEXTs and the flow messages it forwards. Pose times are the arrival
//! times of `SIM_STATE` on the harness's monotonic clock (the SITL runs at speed-up 1); the
//! retina samples and board frames carry that clock, as a real sensor board's would carry its own.
//!
//! Missions ([`Mission`]): `hold`, `limits`, `box` (ArduPilot's optical-flow autotests' sequence,
//! flown on our sensor, `FLOW_TYPE 5`), `baseline` (the same `hold` and `box` on SITL's ideal flow
//! sensor, `FLOW_TYPE 10`), and `none` (only close the sensor loop for someone else's flight).

mod gcs;
mod mission;
mod plot;
mod px4;
mod sitl;

pub use gcs::{EkfStatus, Gcs, Inbound};
pub use mission::{Mission, MissionResult, Sensor};
pub use px4::{FlagCounts, Px4, find_px4};
pub use sitl::{NETNS_ENV, Netns, PeerError, Sitl, find_sitl, reexec_in_netns};

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mavlink::dialects::common::MavMessage;
use totflow_core::wire::frame::{FLAG_RESTART, Frame};

use crate::board::BoardPort;
use crate::pose::Pose;
use crate::render::body_flow;
use crate::rig::{RigSimulator, RigStep};
use crate::scenario::{RigScenario, SimOptions};

/// The component id `totflow` is started with (its default, named: the stream from the
/// autopilot tells our OPTICAL_FLOW from ArduPilot's own by it).
const TOTFLOW_COMPID: u8 = 192;

/// Errors of `fly`.
#[derive(Debug, thiserror::Error)]
pub enum FlyError {
    /// A peer could not be started or talked to.
    #[error(transparent)]
    Peer(#[from] PeerError),
    /// The rig simulator refused something.
    #[error("rig simulator: {0}")]
    Rig(#[from] crate::rig::RigError),
    /// A board port.
    #[error("sensor board: {0}")]
    Board(#[from] crate::board::BoardError),
    /// The MAVLink link.
    #[error("MAVLink link to the SITL: {0}")]
    Link(String),
    /// A bad option.
    #[error("{0}")]
    Option(String),
    /// A plot.
    #[error("report: {0}")]
    Plot(String),
}

impl From<std::io::Error> for FlyError {
    fn from(e: std::io::Error) -> Self {
        FlyError::Link(e.to_string())
    }
}

/// Which autopilot flies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Autopilot {
    /// ArduCopter SITL (truth `SIM_STATE`, TCP links, RC overrides, `OPTICAL_FLOW`).
    ArduPilot,
    /// PX4 SITL with SIH (truth `HIL_STATE_QUATERNION`, UDP links, Offboard position setpoints,
    /// `OPTICAL_FLOW_RAD`).
    Px4,
}

impl Autopilot {
    /// Its name on the command line and in the table.
    pub fn name(self) -> &'static str {
        match self {
            Autopilot::ArduPilot => "ardupilot",
            Autopilot::Px4 => "px4",
        }
    }
}

/// What `fly` is asked to do.
#[derive(Debug, Clone)]
pub struct FlyOptions {
    /// The autopilot.
    pub autopilot: Autopilot,
    /// The PX4 tree (None: [`find_px4`]).
    pub px4: Option<PathBuf>,
    /// Missions and the sensor each flies on, in order.
    pub missions: Vec<(Mission, Sensor)>,
    /// The SITL binary (None: [`find_sitl`]).
    pub ardupilot: Option<PathBuf>,
    /// The rig: one mount yaw per retina, degrees.
    pub mount_yaws_deg: Vec<f64>,
    /// `none`: the SITL link to read the true state from (`tcpout:HOST:PORT`).
    pub state: Option<String>,
    /// `none`: where `totflow` sends the flow (`tcpout:HOST:PORT`, a SITL serial port).
    pub flow: Option<String>,
    /// Length of `hold` (and of `none`), s.
    pub duration_s: Option<f64>,
    /// The height `hold` and `box` take off to, m (2–4 m, the issue's hold band).
    pub height_m: f64,
    /// Where to write plots and CSVs.
    pub report: Option<PathBuf>,
    /// The `totflow` binary.
    pub totflow_bin: PathBuf,
    /// The rig scenario whose ground and light the retinas see.
    pub ground: String,
    /// `EK3_FLOW_DELAY` given to the SITL, ms (our measured latency).
    pub flow_delay_ms: f64,
    /// More arguments for the `totflow` process (after the harness's own).
    pub totflow_args: Vec<String>,
    /// More autopilot parameters (`--param NAME=VALUE`), applied after the mission's own.
    pub params: Vec<(String, f64)>,
}

/// `NAME=VALUE` of `--param`: a MAVLink parameter name (1…16 characters of `A–Z`, `0–9`, `_`,
/// as ArduPilot and PX4 name theirs) and a number a 32-bit float holds. Whether the autopilot
/// knows the name is not checked here (ArduPilot skips an unknown name in its defaults file,
/// PX4 logs a failed `param set`).
pub fn parse_param(s: &str) -> Result<(String, f64), FlyError> {
    let bad = |why: &str| FlyError::Option(format!("--param '{s}': {why}"));
    let (name, value) = s
        .split_once('=')
        .ok_or_else(|| bad("expected NAME=VALUE"))?;
    let name = name.trim();
    if name.is_empty()
        || name.len() > 16
        || !name
            .chars()
            .all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_')
    {
        return Err(bad(
            "the name must be 1–16 characters of A–Z, 0–9 and _ (a MAVLink parameter id)",
        ));
    }
    let v: f64 = value
        .trim()
        .parse()
        .map_err(|_| bad("the value must be a number"))?;
    // Both autopilots store parameters as f32.
    if !(v.is_finite() && v.abs() <= f64::from(f32::MAX)) {
        return Err(bad(
            "the value must be finite (within a 32-bit float's range)",
        ));
    }
    Ok((name.to_owned(), v))
}

/// `base` with `extra` applied: a name in both takes `extra`'s value (the last one given).
pub fn with_params<'a>(base: &[(&'a str, f64)], extra: &'a [(String, f64)]) -> Vec<(&'a str, f64)> {
    let mut out: Vec<(&str, f64)> = base
        .iter()
        .filter(|(k, _)| !extra.iter().any(|(e, _)| e == k))
        .copied()
        .collect();
    for (i, (k, v)) in extra.iter().enumerate() {
        if !extra[i + 1..].iter().any(|(e, _)| e == k) {
            out.push((k.as_str(), *v));
        }
    }
    out
}

/// The true state's frame: the first message's position is the origin of north/east/height,
/// times are on the harness's clock from `t0`.
#[derive(Debug, Clone, Copy)]
pub struct TruthFrame {
    t0: Instant,
    /// First (lat 1e-7°, lon 1e-7°, alt m).
    origin: Option<(i32, i32, f64)>,
}

impl TruthFrame {
    /// A frame whose clock starts at `t0`.
    pub fn new(t0: Instant) -> TruthFrame {
        TruthFrame { t0, origin: None }
    }

    /// ArduPilot's `SIM_STATE` (lat/lon 1e-7°, alt m, Euler rad, rates rad/s, NED m/s). Its
    /// vehicle's origin sits ≈ 0.1 m above the ground on its landing gear.
    pub fn sim_state(
        &mut self,
        at: Instant,
        s: &mavlink::dialects::common::SIM_STATE_DATA,
    ) -> Pose {
        self.pose(
            at,
            (s.lat_int, s.lon_int, f64::from(s.alt)),
            0.1,
            [s.roll, s.pitch, s.yaw].map(f64::from),
            [s.xgyro, s.ygyro, s.zgyro].map(f64::from),
            [s.vn, s.ve, s.vd].map(f64::from),
        )
    }

    /// PX4 SIH's ground truth (`HIL_STATE_QUATERNION`: attitude quaternion w, x, y, z; body
    /// rates rad/s; lat/lon 1e-7°; alt mm MSL; NED velocity cm/s). Its `time_usec` is 0 on the
    /// shared build (measured), so the arrival time stamps it, as for ArduPilot's `SIM_STATE`.
    /// SIH's vehicle origin is on the ground at rest (its range sensor reads the height of that
    /// origin), so no gear offset.
    pub fn hil_state(
        &mut self,
        at: Instant,
        h: &mavlink::dialects::common::HIL_STATE_QUATERNION_DATA,
    ) -> Pose {
        let [qw, qx, qy, qz] = h.attitude_quaternion.map(f64::from);
        let (roll, pitch, yaw) = quat_to_euler(qw, qx, qy, qz);
        self.pose(
            at,
            (h.lat, h.lon, f64::from(h.alt) * 1e-3),
            0.0,
            [roll, pitch, yaw],
            [h.rollspeed, h.pitchspeed, h.yawspeed].map(f64::from),
            [h.vx, h.vy, h.vz].map(|v| f64::from(v) * 0.01),
        )
    }

    /// A pose from a geodetic position (lat/lon 1e-7°, altitude m), the height of the retinas
    /// above the vehicle's origin at rest (`gear_m`), Euler angles (rad), body rates (rad/s)
    /// and NED velocity (m/s). The renderer needs a height above 0: at least 5 cm.
    fn pose(
        &mut self,
        at: Instant,
        (lat, lon, alt): (i32, i32, f64),
        gear_m: f64,
        [roll, pitch, yaw]: [f64; 3],
        [p, q, r]: [f64; 3],
        [vel_n, vel_e, vel_d]: [f64; 3],
    ) -> Pose {
        let origin = *self.origin.get_or_insert((lat, lon, alt));
        let lat0 = f64::from(origin.0) * 1e-7;
        let dlat = f64::from(lat.wrapping_sub(origin.0)) * 1e-7;
        let dlon = f64::from(lon.wrapping_sub(origin.1)) * 1e-7;
        Pose {
            t_s: at.saturating_duration_since(self.t0).as_secs_f64(),
            north_m: dlat.to_radians() * EARTH_R_M,
            east_m: dlon.to_radians() * EARTH_R_M * lat0.to_radians().cos(),
            height_m: (alt - origin.2 + gear_m).max(0.05),
            roll,
            pitch,
            yaw,
            p,
            q,
            r,
            vel_n,
            vel_e,
            vel_d,
        }
    }
}

/// Everything the harness knows during a flight.
pub struct World {
    gcs: Gcs,
    /// Who flies: what the truth message is, and how the harness pilots.
    pub autopilot: Autopilot,
    /// PX4 Offboard: the local NED position setpoint (m) and yaw (rad) kept alive by
    /// [`World::step`] at 10 Hz.
    pub setpoint: Option<[f32; 4]>,
    last_sp: Instant,
    t0: Instant,
    /// The origin and clock of the true poses.
    frame: TruthFrame,
    /// The newest true pose.
    pub truth: Option<Pose>,
    /// The newest EKF position (LOCAL_POSITION_NED north, east, down).
    pub ekf: Option<(f64, f64, f64)>,
    /// SYS_STATUS samples and how many had the optical-flow sensor healthy.
    pub flow_health: (u64, u64),
    /// "fusing optical flow" seen.
    pub fusing: bool,
    /// Failsafe and EKF error messages.
    pub failsafes: Vec<String>,
    /// Every STATUSTEXT (time, text).
    pub texts: Vec<(f64, String)>,
    /// EKF test ratios seen.
    pub ekf_status: Vec<EkfStatus>,
    /// Armed, and the flight mode (custom_mode).
    pub armed: bool,
    /// Current custom mode.
    pub mode: u32,
    /// Time series for the report.
    pub track: Vec<TrackPoint>,
    /// Every true pose, as the retinas were rendered from it (`--report`'s `*-poses.csv`:
    /// `totflow-hil sim --poses` renders the same flight again offline).
    pub poses: Vec<Pose>,
    sensor: Option<SensorRig>,
    rc: (u16, u16, u16, u16),
    last_rc: Instant,
    last_hb: Instant,
    link_closed: Option<String>,
}

/// One row of the recorded flight.
#[derive(Debug, Clone, Copy, Default)]
pub struct TrackPoint {
    /// Time since the start, s.
    pub t_s: f64,
    /// True north, east, height, m.
    pub north_m: f64,
    /// True east, m.
    pub east_m: f64,
    /// True height, m.
    pub height_m: f64,
    /// EKF north, east, m (NaN when unknown).
    pub ekf_north_m: f64,
    /// EKF east, m.
    pub ekf_east_m: f64,
    /// True body flow (the ideal sensor's), rad/s.
    pub true_flow: (f64, f64),
    /// Our newest OPTICAL_FLOW as forwarded by the autopilot, rad/s (NaN before any).
    pub our_flow: (f64, f64),
    /// Its quality.
    pub our_quality: u8,
}

/// The simulated retinas, their boards and the `totflow` process reading them.
struct SensorRig {
    sim: RigSimulator,
    ports: Vec<BoardPort>,
    seq: u32,
    totflow: Child,
    log: PathBuf,
    frames: u64,
}

impl SensorRig {
    fn start(opts: &FlyOptions, out: &str, tmp: &std::path::Path) -> Result<SensorRig, FlyError> {
        let sc = RigScenario::by_name(&opts.ground)?;
        let sim = sc.track_simulator(
            &SimOptions {
                seed: 1,
                fe_hz: Some(1000.0),
                ..Default::default()
            },
            &opts.mount_yaws_deg,
        )?;
        let mut ports = Vec::new();
        let mut cmd = Command::new(&opts.totflow_bin);
        for _ in &opts.mount_yaws_deg {
            let p = BoardPort::pty()?;
            cmd.arg("--source")
                .arg(format!("serial:{}:921600", p.name()));
            ports.push(p);
        }
        let yaws: Vec<String> = opts.mount_yaws_deg.iter().map(|y| format!("{y}")).collect();
        let log = tmp.join("totflow.log");
        let logf = std::fs::File::create(&log).map_err(|source| PeerError::Io {
            path: log.display().to_string(),
            source,
        })?;
        let child = cmd
            .args([
                "--mount-yaw",
                &yaws.join(","),
                "--rate",
                "100",
                "--compid",
                &TOTFLOW_COMPID.to_string(),
                "--out",
                out,
            ])
            // PX4 reads OPTICAL_FLOW_RAD only.
            .args(match opts.autopilot {
                Autopilot::ArduPilot => &[][..],
                Autopilot::Px4 => &["--messages", "flow_rad,heartbeat"][..],
            })
            .args(&opts.totflow_args)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(
                logf.try_clone()
                    .map_err(|e| FlyError::Link(e.to_string()))?,
            )
            .stderr(logf)
            .spawn()
            .map_err(|e| PeerError::Command {
                what: format!("starting {}", opts.totflow_bin.display()),
                why: e.to_string(),
            })?;
        Ok(SensorRig {
            sim,
            ports,
            seq: 0,
            totflow: child,
            log,
            frames: 0,
        })
    }

    /// Takes a pose and streams every retina sample it makes due, as board frames.
    fn feed(&mut self, pose: Pose) -> Result<(), FlyError> {
        if self.sim.push_pose(pose).is_err() {
            return Ok(()); // out of order (a duplicate arrival time): skipped
        }
        while let RigStep::Sample(s) = self.sim.step() {
            let flags = if self.seq == 0 { FLAG_RESTART } else { 0 };
            for (port, r) in self.ports.iter_mut().zip(&s.retinas) {
                let f = Frame {
                    flags,
                    seq: self.seq,
                    t_us: r.sample.t.0.max(0) as u64,
                    codes: r.codes,
                };
                // A full pty (nobody reading yet) drops the frame, as a real UART would.
                let _ = port.write_frame(&f.encode())?;
            }
            self.seq = self.seq.wrapping_add(1);
            self.frames += 1;
        }
        Ok(())
    }
}

impl Drop for SensorRig {
    fn drop(&mut self) {
        let _ = sitl::stop(&mut self.totflow, Duration::from_secs(2));
    }
}

/// Set by SIGTERM / Ctrl-C: every flight ends at its next step, stopping what it started.
pub static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Equatorial radius, m (the SITL's own flat-earth conversion uses it too).
const EARTH_R_M: f64 = 6_378_137.0;

impl World {
    fn new(gcs: Gcs, autopilot: Autopilot) -> World {
        let t0 = Instant::now();
        World {
            gcs,
            autopilot,
            setpoint: None,
            last_sp: Instant::now(),
            t0,
            frame: TruthFrame::new(t0),
            truth: None,
            ekf: None,
            flow_health: (0, 0),
            fusing: false,
            failsafes: Vec::new(),
            texts: Vec::new(),
            ekf_status: Vec::new(),
            armed: false,
            mode: 0,
            track: Vec::new(),
            poses: Vec::new(),
            sensor: None,
            rc: (1500, 1500, 1000, 1500),
            last_rc: Instant::now(),
            last_hb: Instant::now(),
            link_closed: None,
        }
    }

    /// Seconds since the start.
    pub fn now_s(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    /// Sets the RC sticks kept alive by [`World::step`].
    pub fn sticks(&mut self, roll: u16, pitch: u16, throttle: u16, yaw: u16) {
        self.rc = (roll, pitch, throttle, yaw);
    }

    /// The GCS link.
    pub fn gcs(&mut self) -> &mut Gcs {
        &mut self.gcs
    }

    /// Takes in everything that arrived, feeds the sensor, keeps RC and heartbeats alive.
    pub fn step(&mut self) -> Result<(), FlyError> {
        if STOP.load(std::sync::atomic::Ordering::Relaxed) {
            return Err(FlyError::Option("stopped by a signal".into()));
        }
        if self.autopilot == Autopilot::ArduPilot
            && self.last_rc.elapsed() >= Duration::from_millis(100)
        {
            let (r, p, t, y) = self.rc;
            self.gcs.rc(r, p, t, y)?;
            self.last_rc = Instant::now();
        }
        if let Some([n, e, d, yaw]) = self.setpoint
            && self.last_sp.elapsed() >= Duration::from_millis(100)
        {
            self.gcs.position_target(n, e, d, yaw)?;
            self.last_sp = Instant::now();
        }
        if self.last_hb.elapsed() >= Duration::from_secs(1) {
            self.gcs.heartbeat()?;
            self.last_hb = Instant::now();
        }
        let items = match self.gcs.recv_timeout(Duration::from_millis(5)) {
            Some(first) => {
                let mut v = vec![first];
                v.extend(self.gcs.drain());
                v
            }
            None => Vec::new(),
        };
        for (at, ev) in items {
            match ev {
                Inbound::Closed(why) => self.link_closed = Some(why),
                Inbound::Ekf(e) => self.ekf_status.push(e),
                Inbound::Msg(h, m) => self.take(at, h.component_id, *m)?,
            }
        }
        if let Some(why) = &self.link_closed {
            return Err(FlyError::Link(format!("closed: {why}")));
        }
        Ok(())
    }

    fn take(&mut self, at: Instant, compid: u8, m: MavMessage) -> Result<(), FlyError> {
        match m {
            MavMessage::SIM_STATE(s) if self.autopilot == Autopilot::ArduPilot => {
                let pose = self.frame.sim_state(at, &s);
                self.truth_arrived(pose)?;
            }
            MavMessage::HIL_STATE_QUATERNION(h) if self.autopilot == Autopilot::Px4 => {
                let pose = self.frame.hil_state(at, &h);
                self.truth_arrived(pose)?;
            }
            MavMessage::ESTIMATOR_STATUS(e) => self.ekf_status.push(EkfStatus {
                velocity: e.vel_ratio,
                pos_horiz: e.pos_horiz_ratio,
                pos_vert: e.pos_vert_ratio,
                compass: e.mag_ratio,
                terrain: e.hagl_ratio,
                flags: e.flags.bits(),
            }),
            // PX4's own view of the flow it takes (its vehicle_optical_flow, rotation included).
            MavMessage::OPTICAL_FLOW_RAD(f)
                if self.autopilot == Autopilot::Px4 && compid == 1 && f.integration_time_us > 0 =>
            {
                if let Some(p) = self.track.last_mut() {
                    let dt = f64::from(f.integration_time_us) * 1e-6;
                    p.our_flow = (
                        f64::from(f.integrated_x) / dt,
                        f64::from(f.integrated_y) / dt,
                    );
                    p.our_quality = f.quality;
                }
            }
            MavMessage::LOCAL_POSITION_NED(l) => {
                self.ekf = Some((f64::from(l.x), f64::from(l.y), f64::from(l.z)));
            }
            MavMessage::SYS_STATUS(s) => {
                // MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW = 1024.
                self.flow_health.0 += 1;
                if s.onboard_control_sensors_health.bits() & 1024 != 0 {
                    self.flow_health.1 += 1;
                }
            }
            MavMessage::HEARTBEAT(hb) if compid == 1 => {
                self.armed = hb.base_mode.bits() & 128 != 0;
                self.mode = hb.custom_mode;
            }
            MavMessage::STATUSTEXT(t) => {
                let text = t
                    .text
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string();
                let lower = text.to_lowercase();
                if lower.contains("fusing optical flow") {
                    self.fusing = true;
                }
                if lower.contains("failsafe")
                    || lower.contains("ekf variance")
                    || lower.contains("lane switch")
                {
                    self.failsafes.push(text.clone());
                }
                self.texts.push((self.now_s(), text));
            }
            MavMessage::OPTICAL_FLOW(f) if compid == TOTFLOW_COMPID => {
                if let Some(p) = self.track.last_mut() {
                    p.our_flow = (f64::from(f.flow_rate_x), f64::from(f.flow_rate_y));
                    p.our_quality = f.quality;
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn truth_arrived(&mut self, pose: Pose) -> Result<(), FlyError> {
        self.truth = Some(pose);
        // The pose file keeps strictly increasing times, as `sim --poses` (and the renderer)
        // takes them; two frames of one datagram share an arrival time.
        if self.poses.last().is_none_or(|l| pose.t_s > l.t_s) {
            self.poses.push(pose);
        }
        if let Some(rig) = &mut self.sensor {
            rig.feed(pose)?;
        }
        let f = body_flow(&pose);
        let (ours, q) = self
            .track
            .last()
            .map_or(((f64::NAN, f64::NAN), 0), |p| (p.our_flow, p.our_quality));
        let (en, ee) = self.ekf.map_or((f64::NAN, f64::NAN), |e| (e.0, e.1));
        self.track.push(TrackPoint {
            t_s: pose.t_s,
            north_m: pose.north_m,
            east_m: pose.east_m,
            height_m: pose.height_m,
            ekf_north_m: en,
            ekf_east_m: ee,
            true_flow: (f.flow_rate_x, f.flow_rate_y),
            our_flow: ours,
            our_quality: q,
        });
        Ok(())
    }

    /// Runs [`World::step`] for `secs`.
    pub fn wait(&mut self, secs: f64) -> Result<(), FlyError> {
        let end = Instant::now() + Duration::from_secs_f64(secs.max(0.0));
        while Instant::now() < end {
            self.step()?;
        }
        Ok(())
    }

    /// Runs [`World::step`] until `done` or `timeout_s`; true when done.
    pub fn until(
        &mut self,
        timeout_s: f64,
        mut done: impl FnMut(&World) -> bool,
    ) -> Result<bool, FlyError> {
        let end = Instant::now() + Duration::from_secs_f64(timeout_s);
        while Instant::now() < end {
            self.step()?;
            if done(self) {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// Whether `totflow` still runs (when it is in the loop).
    pub fn sensor_alive(&mut self) -> bool {
        self.sensor
            .as_mut()
            .is_none_or(|s| matches!(s.totflow.try_wait(), Ok(None)))
    }

    /// The tail of `totflow`'s log (for error messages).
    pub fn sensor_log(&self) -> String {
        self.sensor
            .as_ref()
            .and_then(|s| std::fs::read_to_string(&s.log).ok())
            .map(|t| {
                let v: Vec<&str> = t.lines().collect();
                v[v.len().saturating_sub(20)..].join("\n")
            })
            .unwrap_or_default()
    }
}

/// CPU time (user + system) of a process so far, s (Linux `/proc`).
pub fn cpu_s(pid: u32) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = s.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Connects the harness to a SITL's GCS link at `addr` and asks for the streams it records.
pub fn attach(addr: &str) -> Result<World, FlyError> {
    let mut gcs = Gcs::connect(addr, Duration::from_secs(30))?;
    // The SITL starts its clock once a GCS is there; wait for its first heartbeat.
    let t0 = Instant::now();
    let mut got = false;
    while t0.elapsed() < Duration::from_secs(30) && !got {
        got = matches!(gcs.recv_timeout(Duration::from_millis(200)), Some((_, Inbound::Msg(_, m))) if matches!(*m, MavMessage::HEARTBEAT(_)));
        gcs.heartbeat()?;
    }
    if !got {
        return Err(FlyError::Link(format!(
            "no heartbeat from {addr} within 30 s"
        )));
    }
    for (id, us) in [
        (108, 10_000.0),  // SIM_STATE at 100 Hz: the truth
        (32, 50_000.0),   // LOCAL_POSITION_NED
        (193, 100_000.0), // EKF_STATUS_REPORT
        (1, 200_000.0),   // SYS_STATUS
        (100, 50_000.0),  // its own OPTICAL_FLOW
    ] {
        gcs.interval(id, us)?;
    }
    Ok(World::new(gcs, Autopilot::ArduPilot))
}

/// Listens for a PX4 GCS link on the UDP address `local` (PX4 sends to 127.0.0.1:14550) and asks
/// for the streams the harness records: its SIH ground truth (`HIL_STATE_QUATERNION`) at 100 Hz,
/// `LOCAL_POSITION_NED`, `ESTIMATOR_STATUS`, `SYS_STATUS` and its own `OPTICAL_FLOW_RAD`.
pub fn attach_px4(local: &str) -> Result<World, FlyError> {
    let mut gcs = Gcs::udp(local, Duration::from_secs(60))?;
    let t0 = Instant::now();
    let mut got = false;
    while t0.elapsed() < Duration::from_secs(30) && !got {
        got = matches!(gcs.recv_timeout(Duration::from_millis(200)), Some((_, Inbound::Msg(h, m))) if h.component_id == 1 && matches!(*m, MavMessage::HEARTBEAT(_)));
        gcs.heartbeat()?;
    }
    if !got {
        return Err(FlyError::Link(format!(
            "no autopilot heartbeat on UDP {local} within 30 s"
        )));
    }
    for (id, us) in [
        (115, 10_000.0),  // HIL_STATE_QUATERNION: the truth
        (32, 50_000.0),   // LOCAL_POSITION_NED
        (230, 100_000.0), // ESTIMATOR_STATUS
        (1, 200_000.0),   // SYS_STATUS
        (106, 50_000.0),  // its OPTICAL_FLOW_RAD (what it took from us)
    ] {
        gcs.interval(id, us)?;
    }
    Ok(World::new(gcs, Autopilot::Px4))
}

/// Roll, pitch, yaw (rad, aerospace ZYX) of the unit quaternion (w, x, y, z).
pub fn quat_to_euler(w: f64, x: f64, y: f64, z: f64) -> (f64, f64, f64) {
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    (roll, pitch, yaw)
}

/// Parses `udpin:HOST:PORT` (or `HOST:PORT`) into `HOST:PORT` (where PX4's GCS link sends).
pub fn udp_addr(conn: &str) -> Result<String, FlyError> {
    let a = conn.strip_prefix("udpin:").unwrap_or(conn);
    if a.rsplit_once(':')
        .is_some_and(|(h, p)| !h.is_empty() && !h.contains(':') && p.parse::<u16>().is_ok())
    {
        Ok(a.to_string())
    } else {
        Err(FlyError::Option(format!(
            "'{conn}': expected udpin:HOST:PORT (where PX4's GCS link sends, e.g. udpin:127.0.0.1:14550)"
        )))
    }
}

/// Parses `tcpout:HOST:PORT` (or `HOST:PORT`) into `HOST:PORT`.
pub fn tcp_addr(conn: &str) -> Result<String, FlyError> {
    let a = conn.strip_prefix("tcpout:").unwrap_or(conn);
    if a.rsplit_once(':')
        .is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok())
    {
        Ok(a.to_string())
    } else {
        Err(FlyError::Option(format!(
            "'{conn}': expected tcpout:HOST:PORT (a SITL TCP port)"
        )))
    }
}

/// Starts the sensor loop on `world`: the retinas, their boards and `totflow` sending to `out`.
pub fn start_sensor(
    world: &mut World,
    opts: &FlyOptions,
    out: &str,
    tmp: &std::path::Path,
) -> Result<(), FlyError> {
    world.sensor = Some(SensorRig::start(opts, out, tmp)?);
    Ok(())
}

/// Runs every mission of `opts` (starting a SITL for each) and returns their results; a mission
/// that could not be flown is a failed row saying why.
pub fn run(opts: &FlyOptions) -> Result<Vec<MissionResult>, FlyError> {
    let mut out = Vec::new();
    for &(m, s) in &opts.missions {
        match mission::fly(m, s, opts) {
            Ok(r) => out.push(r),
            // A signal ends the run; anything else fails this mission and the next one flies.
            Err(e) if STOP.load(std::sync::atomic::Ordering::Relaxed) => return Err(e),
            Err(e) => out.push(MissionResult::failed(m, s, e.to_string())),
        }
    }
    Ok(out)
}

/// The results as a table (one row per mission).
pub fn table(results: &[MissionResult]) -> String {
    let mut s = String::from(
        "mission  sensor   drift_max drift_end closure ekf_err  flown  max_v  v_lim  max_h fusing healthy% vel_ratio failsafes  cpu(sitl/totflow/hil)%  result\n",
    );
    let f = |v: Option<f64>, w: usize| v.map_or(format!("{:>w$}", "-"), |x| format!("{x:>w$.2}"));
    for r in results {
        s.push_str(&format!(
            "{:<8} {:<8} {} {} {} {} {} {} {} {} {:>6} {:>8.1} {:>9} {:>9}  {:>22}  {}\n",
            r.mission.name(),
            r.sensor.name(),
            f(r.hold_drift_max_m, 9),
            f(r.hold_drift_end_m, 9),
            f(r.box_closure_m, 7),
            f(r.ekf_error_end_m, 7),
            f(r.distance_flown_m, 6),
            f(r.max_speed_ms, 6),
            f(r.speed_limit_ms, 6),
            f(r.max_height_m, 6),
            if r.fusing { "yes" } else { "no" },
            100.0 * r.flow_healthy_share,
            r.ekf_velocity_ratio_max
                .map_or("-".into(), |x| format!("{x:.2}")),
            r.failsafes.len(),
            format!("{:.0}/{:.0}/{:.0}", r.cpu_pct.0, r.cpu_pct.1, r.cpu_pct.2),
            if r.passed() { "PASS" } else { "FAIL" },
        ));
        for n in &r.notes {
            s.push_str(&format!("  {}: {n}\n", r.mission.name()));
        }
    }
    s
}

/// `none`: render the retinas from someone else's SITL (`--state`) and feed `totflow` (`--flow`),
/// flying nothing, until `duration_s` or `stop`.
pub fn attach_only(
    opts: &FlyOptions,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<MissionResult, FlyError> {
    let state = opts.state.as_deref().ok_or_else(|| {
        FlyError::Option("--mission none needs --state CONN and --flow CONN".into())
    })?;
    let flow = opts
        .flow
        .as_deref()
        .ok_or_else(|| FlyError::Option("--mission none needs --flow CONN".into()))?;
    let tmp = sitl::TempDir::new("fly")?;
    // Someone else flies: no RC overrides or setpoints from us.
    let (mut w, out) = match opts.autopilot {
        Autopilot::ArduPilot => (
            attach(&tcp_addr(state)?)?,
            format!("tcpout:{}", tcp_addr(flow)?),
        ),
        Autopilot::Px4 => (attach_px4(&udp_addr(state)?)?, flow.to_string()),
    };
    start_sensor(&mut w, opts, &out, tmp.path())?;
    let end = opts
        .duration_s
        .map(|d| Instant::now() + Duration::from_secs_f64(d));
    while !stop.load(std::sync::atomic::Ordering::Relaxed) && end.is_none_or(|e| Instant::now() < e)
    {
        // Heartbeats only: step() would also send RC overrides, which a pilot must not get.
        if w.last_hb.elapsed() >= Duration::from_secs(1) {
            w.gcs.heartbeat()?;
            w.last_hb = Instant::now();
        }
        if let Some((at, ev)) = w.gcs.recv_timeout(Duration::from_millis(5)) {
            let mut items = vec![(at, ev)];
            items.extend(w.gcs.drain());
            for (at, ev) in items {
                match ev {
                    Inbound::Msg(h, m) => w.take(at, h.component_id, *m)?,
                    Inbound::Ekf(e) => w.ekf_status.push(e),
                    Inbound::Closed(why) => return Err(FlyError::Link(why)),
                }
            }
        }
    }
    let mut r = mission::summarise(Mission::None, Sensor::Totflow, &w);
    r.judge();
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternions_give_the_euler_angles_they_were_built_from() {
        // ZYX: q = qz(yaw) · qy(pitch) · qx(roll).
        for &(roll, pitch, yaw) in &[
            (0.0, 0.0, 0.0),
            (0.1, -0.2, 0.3),
            (-0.5, 0.4, -2.9),
            (0.02, 0.01, 3.1),
        ] {
            let (cr, sr) = ((roll / 2.0_f64).cos(), (roll / 2.0_f64).sin());
            let (cp, sp) = ((pitch / 2.0_f64).cos(), (pitch / 2.0_f64).sin());
            let (cy, sy) = ((yaw / 2.0_f64).cos(), (yaw / 2.0_f64).sin());
            let w = cr * cp * cy + sr * sp * sy;
            let x = sr * cp * cy - cr * sp * sy;
            let y = cr * sp * cy + sr * cp * sy;
            let z = cr * cp * sy - sr * sp * cy;
            let (r, p, yw) = quat_to_euler(w, x, y, z);
            assert!((r - roll).abs() < 1e-12, "roll {r} vs {roll}");
            assert!((p - pitch).abs() < 1e-12, "pitch {p} vs {pitch}");
            assert!((yw - yaw).abs() < 1e-12, "yaw {yw} vs {yaw}");
        }
        // A slightly denormalised quaternion at gimbal lock stays finite.
        let (_, p, _) = quat_to_euler(0.7072, 0.0, 0.7072, 0.0);
        assert!((p - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
    }

    #[test]
    fn link_addresses_name_what_was_wrong() {
        assert_eq!(
            udp_addr("udpin:127.0.0.1:14550").unwrap(),
            "127.0.0.1:14550"
        );
        assert_eq!(udp_addr("127.0.0.1:14550").unwrap(), "127.0.0.1:14550");
        let e = udp_addr("udpin:127.0.0.1").unwrap_err().to_string();
        assert!(e.contains("udpin:HOST:PORT"), "{e}");
        // The harness listens: udpout/tcpout are the other side's.
        assert!(udp_addr("udpout:127.0.0.1:14550").is_err());
        assert_eq!(tcp_addr("tcpout:127.0.0.1:5763").unwrap(), "127.0.0.1:5763");
        assert!(tcp_addr("tcpout::5763").is_err());
    }

    /// PX4's HIL_STATE_QUATERNION units: alt mm, velocity cm/s, the origin at the first one,
    /// no gear offset (SIH's origin is on the ground); ArduPilot's origin sits 0.1 m up.
    #[test]
    fn px4_ground_truth_becomes_a_pose_in_metres() {
        let t = Instant::now();
        let mut w = TruthFrame::new(t);
        let mut d = mavlink::dialects::common::HIL_STATE_QUATERNION_DATA {
            attitude_quaternion: [1.0, 0.0, 0.0, 0.0],
            lat: 473_977_432,
            lon: 85_455_942,
            alt: 489_400,
            ..Default::default()
        };
        let p0 = w.hil_state(t, &d);
        // On the ground: the renderer's floor of 5 cm.
        assert!((p0.height_m - 0.05).abs() < 1e-9 && p0.north_m == 0.0 && p0.east_m == 0.0);
        d.alt += 2_500; // 2.5 m up
        d.lat += 90; // 9e-6° north ≈ 1.0 m
        d.vx = 150; // 1.5 m/s north
        d.vz = -20;
        d.yawspeed = 0.25;
        let p = w.hil_state(t, &d);
        assert!((p.height_m - 2.5).abs() < 1e-9, "{}", p.height_m);
        assert!((p.north_m - 1.0018).abs() < 1e-3, "{}", p.north_m);
        assert!((p.vel_n - 1.5).abs() < 1e-12 && (p.vel_d + 0.2).abs() < 1e-12);
        assert!((p.r - 0.25).abs() < 1e-7);
        let mut a = TruthFrame::new(t);
        let s = mavlink::dialects::common::SIM_STATE_DATA {
            alt: 584.0,
            ..Default::default()
        };
        assert!((a.sim_state(t, &s).height_m - 0.1).abs() < 1e-9);
    }

    #[test]
    fn params_parse_and_override_the_missions() {
        assert_eq!(
            parse_param("EK3_FLOW_M_NSE=0.5").unwrap(),
            ("EK3_FLOW_M_NSE".to_owned(), 0.5)
        );
        assert_eq!(parse_param(" EKF2_OF_QMIN = 10 ").unwrap().1, 10.0);
        for bad in [
            "EK3_FLOW_M_NSE",
            "=1",
            "ek3_flow=1",
            "A_NAME_LONGER_THAN_16=1",
            "EK3 FLOW=1",
            "X=abc",
            "X=inf",
            "X=NaN",
            "X=1e39",
        ] {
            let e = parse_param(bad).unwrap_err().to_string();
            assert!(e.contains(bad), "{bad}: {e}");
        }
        let extra = vec![
            ("EK3_FLOW_DELAY".to_owned(), 80.0),
            ("EK3_FLOW_M_NSE".to_owned(), 0.3),
            ("EK3_FLOW_M_NSE".to_owned(), 0.5),
        ];
        let p = with_params(&[("FLOW_TYPE", 5.0), ("EK3_FLOW_DELAY", 150.0)], &extra);
        assert_eq!(
            p,
            vec![
                ("FLOW_TYPE", 5.0),
                ("EK3_FLOW_DELAY", 80.0),
                ("EK3_FLOW_M_NSE", 0.5)
            ]
        );
    }
}
