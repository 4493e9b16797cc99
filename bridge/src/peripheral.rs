//! The MAVLink peripheral: a sans-I/O state machine (time, body flow and inbound messages in,
//! encoded frames out). It owns the output schedule (each flow message at its own rate, steady
//! in sample time, whatever the measurement rate), the command protocol (`SET_MESSAGE_INTERVAL`,
//! `REQUEST_MESSAGE`, `COMMAND_ACK`) and the autopilot's inputs we use (body rates, rangefinder),
//! each checked before it is stored.
//!
//! Driving it: call [`Peripheral::next_due`] to learn when it next wants to send; at that time
//! `t`, pass the body flow for `t` to [`Peripheral::handle_timeout`]; pass inbound messages to
//! [`Peripheral::handle_message`]; drain [`Peripheral::poll_transmit`] after each call and write
//! each frame's bytes to its destination, and [`Peripheral::poll_notice`] to log rejections. Both
//! `handle_*` calls return what they queued ([`Emitted`]). Nothing here reads a clock or touches a
//! port. Every frame is encoded once, here, with the one sequence counter of the component.
//!
//! `OPTICAL_FLOW_RAD` intervals are contiguous per destination: a `REQUEST_MESSAGE(106)` answered
//! on one link ends that link's interval only; the next scheduled message then carries, for that
//! link, the interval since the answer and, for every other link, the interval since the previous
//! scheduled message — after which all links are aligned again.
//!
//! Inbound values are validated before use: body rates finite and within a gyro's range
//! ([`MAX_BODY_RATE_RAD_S`]), rails of integer fields refused, distances within the message's own
//! min/max and [`MAX_DISTANCE_M`], time fields increasing per source. A rejected message is
//! ignored, counted per kind ([`PeripheralStats::rejected`]) and reported once per peer and kind
//! ([`Peripheral::poll_notice`]). Whatever arrives, every outgoing field is finite and within the
//! ranges documented on the constants below.

use std::collections::VecDeque;

use mavlink::MavHeader;
use mavlink::dialects::common::{
    COMMAND_ACK_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavParamType,
    MavResult, MavSensorOrientation, MavState, MavType, OPTICAL_FLOW_DATA, OPTICAL_FLOW_RAD_DATA,
    PARAM_VALUE_DATA,
};
use totflow_core::{BodyFlow, TimeUs};

use crate::link::Inbound;
use crate::params::{MSG_FLOW, MSG_FLOW_RAD, MSG_HEARTBEAT, ParamType, Params, Setting};
use crate::signing::{Signer, Verdict, Verifier};

/// HEARTBEAT.
pub const ID_HEARTBEAT: u32 = 0;
/// OPTICAL_FLOW (ArduPilot).
pub const ID_OPTICAL_FLOW: u32 = 100;
/// OPTICAL_FLOW_RAD (PX4).
pub const ID_OPTICAL_FLOW_RAD: u32 = 106;
/// PARAM_VALUE.
pub const ID_PARAM_VALUE: u32 = 22;
/// The default component id: `MAV_COMP_ID_ONBOARD_COMPUTER2`. We implement the parameter
/// microservice, so not 158 (`MAV_COMP_ID_PERIPHERAL`, "for devices that do not implement the
/// parameter microservice", still available with `--compid 158`); we run on a companion computer
/// and say so in HEARTBEAT (`MAV_TYPE_ONBOARD_CONTROLLER`), and the id of that type that other
/// companion software takes first is 191, so we take the next one.
pub const DEFAULT_COMPID: u8 = 192;

/// Body rates older than this are not used, µs.
const RATES_MAX_AGE_US: i64 = 500_000;
/// Rangefinder readings older than this are not used, µs.
const DISTANCE_MAX_AGE_US: i64 = 1_000_000;
/// Highest message rate accepted, Hz.
pub const MAX_RATE_HZ: f64 = 1000.0;
/// Lowest flow message rate accepted, Hz (PX4 rejects integration intervals ≥ 1 s).
pub const MIN_RATE_HZ: f64 = 1.0;
/// Largest body rate accepted from the autopilot, rad/s (a 2000 °/s gyro's range is 34.9 rad/s).
pub const MAX_BODY_RATE_RAD_S: f64 = 35.0;
/// Largest distance accepted from a rangefinder, m (flow is useless far beyond this).
pub const MAX_DISTANCE_M: f64 = 100.0;
/// Largest |flow| sent, rad/s: the estimator's grid ends at 1200 °/s (21 rad/s), plus a gyro's
/// range for the unmeasured axis; anything beyond is clamped (and cannot occur from valid input).
pub const MAX_FLOW_RAD_S: f64 = 60.0;
/// Time fields going backwards this many times in a row are a new time base (autopilot reboot).
const BACKWARDS_RESTART: u32 = 3;

/// Which messages are sent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MessageSet {
    /// OPTICAL_FLOW (100), read by ArduPilot.
    pub flow: bool,
    /// OPTICAL_FLOW_RAD (106), read by PX4.
    pub flow_rad: bool,
    /// HEARTBEAT at 1 Hz.
    pub heartbeat: bool,
}

impl MessageSet {
    /// From `TF_MSGS` bits ([`MSG_FLOW`], [`MSG_FLOW_RAD`], [`MSG_HEARTBEAT`]).
    pub fn from_bits(bits: u8) -> MessageSet {
        MessageSet {
            flow: bits & MSG_FLOW != 0,
            flow_rad: bits & MSG_FLOW_RAD != 0,
            heartbeat: bits & MSG_HEARTBEAT != 0,
        }
    }

    /// As `TF_MSGS` bits.
    pub fn bits(&self) -> u8 {
        u8::from(self.flow) * MSG_FLOW
            + u8::from(self.flow_rad) * MSG_FLOW_RAD
            + u8::from(self.heartbeat) * MSG_HEARTBEAT
    }
}

/// Peripheral settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PeripheralConfig {
    /// System id (the vehicle's), 1..=255.
    pub sysid: u8,
    /// Component id, default [`DEFAULT_COMPID`].
    pub compid: u8,
    /// Default rate of each flow message, Hz.
    pub rate_hz: f64,
    /// Messages enabled at start.
    pub messages: MessageSet,
    /// Ask the autopilot for ATTITUDE at this rate (SET_MESSAGE_INTERVAL to its component 1,
    /// every 5 s while no body rates arrive): the unmeasured axis and the slow method's gyro
    /// calibration use them. `None`: never ask.
    pub request_rates_hz: Option<f64>,
}

/// Where an outgoing frame goes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Dest {
    /// Every output.
    All,
    /// Every output but these link indices (they get their own frame).
    AllExcept(Vec<usize>),
    /// Only this link (the one a command came from).
    Link(usize),
}

impl Dest {
    /// Whether link `i` gets the frame.
    pub fn includes(&self, i: usize) -> bool {
        match self {
            Dest::All => true,
            Dest::AllExcept(v) => !v.contains(&i),
            Dest::Link(l) => *l == i,
        }
    }
}

/// One encoded MAVLink 2 frame and where it goes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Transmit {
    /// Destination.
    pub dest: Dest,
    /// Message id (for counting).
    pub msg_id: u32,
    /// The frame, STX to CRC.
    pub bytes: Vec<u8>,
}

/// What one `handle_*` call queued, by message type.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Emitted {
    /// OPTICAL_FLOW frames.
    pub flow: u32,
    /// OPTICAL_FLOW_RAD frames.
    pub flow_rad: u32,
    /// HEARTBEAT frames.
    pub heartbeat: u32,
    /// COMMAND_ACK frames.
    pub acks: u32,
    /// PARAM_VALUE frames.
    pub params: u32,
}

impl Emitted {
    /// Whether a flow message (either kind) went out on its schedule.
    pub fn any_flow(&self) -> bool {
        self.flow + self.flow_rad > 0
    }
}

/// Inbound messages refused, by kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Rejected {
    /// ATTITUDE with non-finite or out-of-range rates, or time going backwards.
    pub attitude: u64,
    /// HIGHRES_IMU likewise.
    pub highres_imu: u64,
    /// SCALED_IMU likewise (a rail value ±32767 mrad/s is refused).
    pub scaled_imu: u64,
    /// DISTANCE_SENSOR outside its own min/max or our ceiling, min ≥ max, or time backwards.
    pub distance_sensor: u64,
}

impl Rejected {
    /// All kinds together.
    pub fn total(&self) -> u64 {
        self.attitude + self.highres_imu + self.scaled_imu + self.distance_sensor
    }
}

/// Counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PeripheralStats {
    /// OPTICAL_FLOW sent.
    pub flow_sent: u64,
    /// OPTICAL_FLOW_RAD sent.
    pub flow_rad_sent: u64,
    /// HEARTBEAT sent.
    pub heartbeat_sent: u64,
    /// Commands addressed to us that we answered.
    pub commands: u64,
    /// Commands answered UNSUPPORTED.
    pub unsupported: u64,
    /// Inbound messages ignored (not for us, not used, our own loopback).
    pub ignored: u64,
    /// Inbound values refused by validation.
    pub rejected: Rejected,
    /// Frames that could not be encoded (none expected; counted, not sent).
    pub encode_errors: u64,
    /// Requests for the autopilot's ATTITUDE sent.
    pub rate_requests: u64,
    /// Body-rate messages (ATTITUDE, HIGHRES_IMU, SCALED_IMU) taken.
    pub rates_taken: u64,
    /// PARAM_VALUE sent.
    pub param_values_sent: u64,
    /// PARAM_SET accepted.
    pub param_sets: u64,
    /// PARAM_SET refused (value out of range, not an integer…): answered with the current value.
    pub param_sets_refused: u64,
    /// Parameter requests for a name or index we do not have (not answered).
    pub param_unknown: u64,
    /// With a signing key: inbound messages refused as unsigned.
    pub unsigned_refused: u64,
    /// With a signing key: inbound messages refused for a bad signature, a replay or a stale
    /// timestamp.
    pub bad_signature: u64,
}

/// A rejection, reported once per peer and kind (for the log).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Notice {
    /// The sender's system id.
    pub sysid: u8,
    /// The sender's component id.
    pub compid: u8,
    /// Message name.
    pub message: &'static str,
    /// Why it was refused.
    pub reason: &'static str,
}

#[derive(Clone, Copy, Debug)]
struct Rates {
    p: f64,
    q: f64,
    t: TimeUs,
}

/// A periodic message schedule in sample time.
#[derive(Clone, Copy, Debug)]
struct Schedule {
    period_us: Option<f64>,
    next: Option<f64>,
}

impl Schedule {
    fn new(rate_hz: Option<f64>) -> Schedule {
        Schedule {
            period_us: rate_hz.map(|r| 1e6 / r),
            next: None,
        }
    }
    fn rate_hz(&self) -> Option<f64> {
        self.period_us.map(|p| 1e6 / p)
    }
    fn set_rate(&mut self, rate_hz: Option<f64>, now: TimeUs) {
        self.period_us = rate_hz.map(|r| 1e6 / r);
        self.next = self.period_us.map(|p| now.0 as f64 + p);
    }
    fn start(&mut self, now: TimeUs) {
        if self.period_us.is_some() && self.next.is_none() {
            self.next = Some(now.0 as f64);
        }
    }
    fn due(&self) -> Option<TimeUs> {
        self.next.map(|n| TimeUs(n.ceil() as i64))
    }
    /// Whether it fires at `now`; advances by whole periods (no drift, no bursts after a stall:
    /// missed slots are skipped).
    fn fire(&mut self, now: TimeUs) -> bool {
        let Some(p) = self.period_us else {
            return false;
        };
        let Some(next) = self.next else {
            self.next = Some(now.0 as f64 + p);
            return true;
        };
        if (now.0 as f64) < next.ceil() {
            return false;
        }
        let mut n = next + p;
        if (now.0 as f64) >= n {
            n = next + p * ((now.0 as f64 - next) / p).floor().max(0.0) + p;
        }
        self.next = Some(n);
        true
    }
}

/// One OPTICAL_FLOW_RAD integration interval: its start and the angles so far.
#[derive(Clone, Copy, Debug)]
struct Interval {
    start: TimeUs,
    x: f64,
    y: f64,
}

impl Interval {
    fn new(start: TimeUs) -> Interval {
        Interval {
            start,
            x: 0.0,
            y: 0.0,
        }
    }
}

/// The last time field seen from one source for one message kind.
#[derive(Clone, Copy, Debug)]
struct SourceTime {
    key: (u8, u8, u32),
    last: u64,
    backwards: u32,
}

/// The peripheral (see the module docs).
pub struct Peripheral {
    cfg: PeripheralConfig,
    seq: u8,
    heartbeat: Schedule,
    flow_sched: Schedule,
    flow_rad_sched: Schedule,
    /// The interval every link shares (opened by the first tick).
    rad: Option<Interval>,
    /// Links whose interval was ended early by a REQUEST_MESSAGE(106), with their own interval.
    rad_own: Vec<(usize, Interval)>,
    last_tick: Option<TimeUs>,
    flow: BodyFlow,
    rates: Option<Rates>,
    distance: Option<(f64, TimeUs)>,
    times: Vec<SourceTime>,
    noticed: Vec<(u8, u8, &'static str)>,
    out: VecDeque<Transmit>,
    notices: VecDeque<Notice>,
    stats: PeripheralStats,
    last_rate_request: Option<TimeUs>,
    params: Option<Params>,
    /// Settings changed by PARAM_SET, for the owner to apply (and persist).
    changes: VecDeque<Setting>,
    signing: Option<(Signer, Verifier)>,
    /// The signing timestamp of now (10 µs since 2015), given by the owner.
    sign_clock: u64,
}

/// Why an inbound value was refused.
type Refusal = &'static str;

fn check_rates(p: f32, q: f32, r: f32) -> Result<(f64, f64), Refusal> {
    if !(p.is_finite() && q.is_finite() && r.is_finite()) {
        return Err("non-finite body rate");
    }
    let max = MAX_BODY_RATE_RAD_S as f32;
    if p.abs() > max || q.abs() > max || r.abs() > max {
        return Err("body rate beyond a gyro's range (35 rad/s)");
    }
    Ok((f64::from(p), f64::from(q)))
}

fn clamp_flow(f: f64) -> f64 {
    if f.is_finite() {
        f.clamp(-MAX_FLOW_RAD_S, MAX_FLOW_RAD_S)
    } else {
        0.0
    }
}

impl Peripheral {
    /// A peripheral with the given settings (validated by the configuration layer).
    pub fn new(cfg: PeripheralConfig) -> Peripheral {
        let m = cfg.messages;
        Peripheral {
            heartbeat: Schedule::new(m.heartbeat.then_some(1.0)),
            flow_sched: Schedule::new(m.flow.then_some(cfg.rate_hz)),
            flow_rad_sched: Schedule::new(m.flow_rad.then_some(cfg.rate_hz)),
            cfg,
            seq: 0,
            rad: None,
            rad_own: Vec::new(),
            last_tick: None,
            flow: BodyFlow::default(),
            rates: None,
            distance: None,
            times: Vec::new(),
            noticed: Vec::new(),
            out: VecDeque::new(),
            notices: VecDeque::new(),
            stats: PeripheralStats::default(),
            last_rate_request: None,
            params: None,
            changes: VecDeque::new(),
            signing: None,
            sign_clock: 0,
        }
    }

    /// Serves these parameters (PARAM_REQUEST_LIST/READ, PARAM_SET → PARAM_VALUE). Their
    /// values must be the ones the peripheral was configured with (rate, messages).
    pub fn with_params(mut self, params: Params) -> Peripheral {
        self.params = Some(params);
        self
    }

    /// Signs every frame with `signer`, and obeys only inbound messages `verifier` accepts.
    pub fn with_signing(mut self, signer: Signer, verifier: Verifier) -> Peripheral {
        self.signing = Some((signer, verifier));
        self
    }

    /// Sets the signing clock: the signing timestamp of now ([`crate::signing::timestamp_of_unix_us`]).
    pub fn set_signing_clock(&mut self, ts: u64) {
        self.sign_clock = ts;
    }

    /// The last signing timestamp used (to persist across restarts), when signing.
    pub fn signing_timestamp(&self) -> Option<u64> {
        self.signing.as_ref().map(|s| s.0.last_timestamp())
    }

    /// The parameters served.
    pub fn params(&self) -> Option<&Params> {
        self.params.as_ref()
    }

    /// The next setting changed by a PARAM_SET that the owner applies (min quality, method,
    /// mount yaw; rate and messages the peripheral applied itself) and persists (all).
    #[must_use]
    pub fn poll_change(&mut self) -> Option<Setting> {
        self.changes.pop_front()
    }

    /// Counters.
    pub fn stats(&self) -> PeripheralStats {
        self.stats
    }

    fn schedule(&self, id: u32) -> Option<&Schedule> {
        match id {
            ID_HEARTBEAT => Some(&self.heartbeat),
            ID_OPTICAL_FLOW => Some(&self.flow_sched),
            ID_OPTICAL_FLOW_RAD => Some(&self.flow_rad_sched),
            _ => None,
        }
    }

    /// Current rate of message `id` (0, 100, 106), Hz, `None` when disabled or unknown.
    pub fn rate_hz(&self, id: u32) -> Option<f64> {
        self.schedule(id).and_then(Schedule::rate_hz)
    }

    /// The shortest period of the enabled schedules, µs (1 s when none is enabled).
    pub fn shortest_period_us(&self) -> i64 {
        [&self.heartbeat, &self.flow_sched, &self.flow_rad_sched]
            .into_iter()
            .filter_map(|s| s.period_us)
            .fold(1e6, f64::min)
            .ceil() as i64
    }

    /// Starts the schedule: every enabled message is first due at `now`.
    pub fn start(&mut self, now: TimeUs) {
        self.heartbeat.start(now);
        self.flow_sched.start(now);
        self.flow_rad_sched.start(now);
    }

    /// The earliest time a scheduled message is due (after [`Peripheral::start`]).
    pub fn next_due(&self) -> Option<TimeUs> {
        [&self.heartbeat, &self.flow_sched, &self.flow_rad_sched]
            .into_iter()
            .filter_map(Schedule::due)
            .min()
    }

    /// The next frame to send, oldest first.
    #[must_use]
    pub fn poll_transmit(&mut self) -> Option<Transmit> {
        self.out.pop_front()
    }

    /// The next rejection to log (each peer and kind once).
    #[must_use]
    pub fn poll_notice(&mut self) -> Option<Notice> {
        self.notices.pop_front()
    }

    /// The autopilot's newest body rates: (arrival time, p, q), rad/s.
    pub fn latest_rates(&self) -> Option<(TimeUs, f64, f64)> {
        self.rates.map(|r| (r.t, r.p, r.q))
    }

    /// The autopilot's body rates `(p, q)`, rad/s, when fresh at `now`.
    pub fn body_rates(&self, now: TimeUs) -> Option<(f64, f64)> {
        self.rates
            .filter(|r| now - r.t <= RATES_MAX_AGE_US && now >= r.t)
            .map(|r| (r.p, r.q))
    }

    fn distance_m(&self, now: TimeUs) -> Option<(f64, i64)> {
        self.distance
            .filter(|d| now - d.1 <= DISTANCE_MAX_AGE_US && now >= d.1)
            .map(|d| (d.0, now - d.1))
    }

    fn push(&mut self, dest: Dest, msg: &MavMessage, em: &mut Emitted) {
        let header = MavHeader {
            system_id: u32::from(self.cfg.sysid),
            component_id: self.cfg.compid,
            sequence: self.seq,
        };
        let mut bytes = Vec::with_capacity(64);
        if mavlink::write_v2_msg(&mut bytes, header, msg).is_err() {
            self.stats.encode_errors += 1;
            return;
        }
        let msg_id = mavlink::Message::message_id(msg);
        if let Some((signer, _)) = &mut self.signing
            && !signer.sign(
                &mut bytes,
                <MavMessage as mavlink::Message>::extra_crc(msg_id),
                self.sign_clock,
            )
        {
            self.stats.encode_errors += 1;
            return;
        }
        self.seq = self.seq.wrapping_add(1);
        match msg_id {
            ID_OPTICAL_FLOW => {
                self.stats.flow_sent += 1;
                em.flow += 1;
            }
            ID_OPTICAL_FLOW_RAD => {
                self.stats.flow_rad_sent += 1;
                em.flow_rad += 1;
            }
            ID_HEARTBEAT => {
                self.stats.heartbeat_sent += 1;
                em.heartbeat += 1;
            }
            77 => em.acks += 1,
            ID_PARAM_VALUE => {
                self.stats.param_values_sent += 1;
                em.params += 1;
            }
            _ => {}
        }
        self.out.push_back(Transmit {
            dest,
            msg_id,
            bytes,
        });
    }

    /// Advances time to `now` with the body flow for `now`, and queues every message due.
    pub fn handle_timeout(&mut self, now: TimeUs, flow: &BodyFlow) -> Emitted {
        let mut em = Emitted::default();
        // Integrate the previous flow over the elapsed interval (rectangle rule on the estimate
        // held since the previous tick), into every open interval.
        if let Some(t0) = self.last_tick
            && now > t0
        {
            let dt = (now - t0) as f64 * 1e-6;
            let (fx, fy) = (self.flow.x_rad_s * dt, self.flow.y_rad_s * dt);
            for i in self
                .rad
                .iter_mut()
                .chain(self.rad_own.iter_mut().map(|o| &mut o.1))
            {
                i.x += fx;
                i.y += fy;
            }
        }
        if self.last_tick.is_none_or(|t| now > t) {
            self.last_tick = Some(now);
        }
        self.flow = if flow.valid {
            BodyFlow {
                x_rad_s: clamp_flow(flow.x_rad_s),
                y_rad_s: clamp_flow(flow.y_rad_s),
                quality: flow.quality.max(1),
                valid: true,
            }
        } else {
            BodyFlow::default()
        };
        if self.rad.is_none() {
            self.rad = Some(Interval::new(now));
        }
        if self.heartbeat.fire(now) {
            self.send_heartbeat(Dest::All, &mut em);
        }
        if let Some(hz) = self.cfg.request_rates_hz
            && self.rates.is_none_or(|r| now - r.t > 2_000_000)
            && self.last_rate_request.is_none_or(|t| now - t >= 5_000_000)
        {
            self.last_rate_request = Some(now);
            self.stats.rate_requests += 1;
            let ask = MavMessage::COMMAND_LONG(mavlink::dialects::common::COMMAND_LONG_DATA {
                param1: 30.0, // ATTITUDE
                param2: (1e6 / hz) as f32,
                command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                target_system: self.cfg.sysid,
                target_component: 1,
                ..Default::default()
            });
            self.push(Dest::All, &ask, &mut em);
        }
        if self.flow_sched.fire(now) {
            self.send_flow(now, Dest::All, &mut em);
        }
        // The first tick only opens the integration interval.
        if self.flow_rad_sched.fire(now) && self.rad.is_some_and(|i| now > i.start) {
            let own = std::mem::take(&mut self.rad_own);
            for (link, iv) in &own {
                self.send_flow_rad(now, iv, Dest::Link(*link), &mut em);
            }
            if let Some(iv) = self.rad {
                let dest = if own.is_empty() {
                    Dest::All
                } else {
                    Dest::AllExcept(own.iter().map(|o| o.0).collect())
                };
                self.send_flow_rad(now, &iv, dest, &mut em);
            }
            self.rad = Some(Interval::new(now));
        }
        em
    }

    fn send_heartbeat(&mut self, dest: Dest, em: &mut Emitted) {
        let status = if self.flow.valid {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        };
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: status,
            mavlink_version: 3,
        });
        self.push(dest, &msg, em);
    }

    fn send_flow(&mut self, now: TimeUs, dest: Dest, em: &mut Emitted) {
        let rate = self.rate_hz(ID_OPTICAL_FLOW).unwrap_or(self.cfg.rate_hz);
        let (fx, fy) = (self.flow.x_rad_s, self.flow.y_rad_s);
        // Older ArduPilot reads only flow_x/y and computes rad/s = flow × message period (one
        // message per 200 Hz update): so flow = rad/s × rate.
        let legacy = |f: f64| (f * rate).round().clamp(i16::MIN as f64, i16::MAX as f64) as i16;
        let dist = self.distance_m(now);
        // Translational ground speed (m/s): flow minus the rotational part, times height.
        let (cx, cy) = match (dist, self.body_rates(now)) {
            (Some((h, _)), Some((p, q))) => ((fx - p) * h, (fy - q) * h),
            (Some((h, _)), None) => (fx * h, fy * h),
            _ => (0.0, 0.0),
        };
        let msg = MavMessage::OPTICAL_FLOW(OPTICAL_FLOW_DATA {
            time_usec: now.0.max(0) as u64,
            flow_comp_m_x: cx as f32,
            flow_comp_m_y: cy as f32,
            ground_distance: dist.map_or(-1.0, |d| d.0 as f32),
            flow_x: legacy(fx),
            flow_y: legacy(fy),
            sensor_id: 0,
            quality: self.flow.quality,
            flow_rate_x: fx as f32,
            flow_rate_y: fy as f32,
        });
        self.push(dest, &msg, em);
    }

    fn send_flow_rad(&mut self, now: TimeUs, iv: &Interval, dest: Dest, em: &mut Emitted) {
        let dt_us = (now - iv.start).max(0);
        let dist = self.distance_m(now);
        let msg = MavMessage::OPTICAL_FLOW_RAD(OPTICAL_FLOW_RAD_DATA {
            time_usec: now.0.max(0) as u64,
            integration_time_us: dt_us.min(i64::from(u32::MAX)) as u32,
            integrated_x: iv.x as f32,
            integrated_y: iv.y as f32,
            // We have no gyro of our own: NaN tells PX4 to use its own.
            integrated_xgyro: f32::NAN,
            integrated_ygyro: f32::NAN,
            integrated_zgyro: f32::NAN,
            time_delta_distance_us: dist.map_or(0, |d| d.1.clamp(0, i64::from(u32::MAX)) as u32),
            distance: dist.map_or(-1.0, |d| d.0 as f32),
            temperature: 0,
            sensor_id: 0,
            quality: if dt_us > 0 { self.flow.quality } else { 0 },
        });
        self.push(dest, &msg, em);
    }

    /// Accepts a time field from a source for one message kind when it increases (duplicates
    /// and steps back are refused; [`BACKWARDS_RESTART`] steps back in a row are a new time base;
    /// 0 means the sender does not fill it in).
    fn fresh_time(&mut self, h: &MavHeader, id: u32, t: u64) -> Result<(), Refusal> {
        if t == 0 {
            return Ok(()); // not filled in by the sender: nothing to check
        }
        let key = (h.system_id.min(255) as u8, h.component_id, id);
        let Some(e) = self.times.iter_mut().find(|e| e.key == key) else {
            if self.times.len() < 64 {
                self.times.push(SourceTime {
                    key,
                    last: t,
                    backwards: 0,
                });
            }
            return Ok(());
        };
        if t > e.last {
            e.last = t;
            e.backwards = 0;
            return Ok(());
        }
        if t == e.last {
            return Err("time field repeated (a duplicate)");
        }
        e.backwards += 1;
        if e.backwards >= BACKWARDS_RESTART {
            e.last = t;
            e.backwards = 0;
            return Ok(());
        }
        Err("time field going backwards")
    }

    fn refuse(&mut self, h: &MavHeader, message: &'static str, reason: Refusal) {
        let r = &mut self.stats.rejected;
        match message {
            "ATTITUDE" => r.attitude += 1,
            "HIGHRES_IMU" => r.highres_imu += 1,
            "SCALED_IMU" => r.scaled_imu += 1,
            _ => r.distance_sensor += 1,
        }
        let peer = (h.system_id.min(255) as u8, h.component_id, message);
        if !self.noticed.contains(&peer) && self.noticed.len() < 256 {
            self.noticed.push(peer);
            self.notices.push_back(Notice {
                sysid: peer.0,
                compid: peer.1,
                message,
                reason,
            });
        }
    }

    fn take_rates(
        &mut self,
        now: TimeUs,
        h: &MavHeader,
        message: &'static str,
        r: Result<(f64, f64), Refusal>,
        t: u64,
        id: u32,
    ) {
        match r.and_then(|pq| self.fresh_time(h, id, t).map(|_| pq)) {
            Ok((p, q)) => {
                self.rates = Some(Rates { p, q, t: now });
                self.stats.rates_taken += 1;
            }
            Err(why) if why.starts_with("time field repeated") => self.stats.ignored += 1,
            Err(why) => self.refuse(h, message, why),
        }
    }

    /// Handles one inbound message that arrived on link `link` at `now` (an unsigned one: with a
    /// signing key, refused).
    pub fn handle_message(
        &mut self,
        now: TimeUs,
        link: usize,
        h: &MavHeader,
        msg: &MavMessage,
    ) -> Emitted {
        self.handle_parts(now, link, h, msg, None)
    }

    /// Handles one inbound frame (with its signature, if any) that arrived on link `link`.
    pub fn handle_inbound(&mut self, now: TimeUs, link: usize, i: &Inbound) -> Emitted {
        self.handle_parts(now, link, &i.header, &i.msg, i.signature.as_ref())
    }

    fn handle_parts(
        &mut self,
        now: TimeUs,
        link: usize,
        h: &MavHeader,
        msg: &MavMessage,
        sig: Option<&crate::signing::SignatureBlock>,
    ) -> Emitted {
        let mut em = Emitted::default();
        if h.system_id == u32::from(self.cfg.sysid) && h.component_id == self.cfg.compid {
            self.stats.ignored += 1; // our own messages echoed back
            return em;
        }
        if !Self::used(msg) {
            self.stats.ignored += 1;
            return em;
        }
        if let Some((signer, verifier)) = &mut self.signing {
            let ours = self.sign_clock.max(signer.last_timestamp());
            let sysid = h.system_id.min(255) as u8;
            let v = verifier.verify(sysid, h.component_id, sig, ours);
            if v != Verdict::Good {
                if v == Verdict::Unsigned {
                    self.stats.unsigned_refused += 1;
                } else {
                    self.stats.bad_signature += 1;
                }
                let name = mavlink::Message::message_name(msg);
                let peer = (sysid, h.component_id, "signature");
                if !self.noticed.contains(&peer) && self.noticed.len() < 256 {
                    self.noticed.push(peer);
                    self.notices.push_back(Notice {
                        sysid,
                        compid: h.component_id,
                        message: name,
                        reason: v.reason(),
                    });
                }
                return em;
            }
        }
        match msg {
            MavMessage::COMMAND_LONG(c) => self.command(now, link, h, c, &mut em),
            MavMessage::PARAM_REQUEST_LIST(r) => {
                if self.params_for_us(r.target_system, r.target_component, true) {
                    let n = self.params.as_ref().map_or(0, Params::len);
                    for i in 0..n {
                        self.send_param(i, Dest::Link(link), &mut em);
                    }
                }
            }
            MavMessage::PARAM_REQUEST_READ(r) => {
                if self.params_for_us(r.target_system, r.target_component, true) {
                    match self.param_index(r.param_index, r.param_id.to_str().ok()) {
                        Some(i) => self.send_param(i, Dest::Link(link), &mut em),
                        None => self.stats.param_unknown += 1,
                    }
                }
            }
            MavMessage::PARAM_SET(r) => {
                if self.params_for_us(r.target_system, r.target_component, false) {
                    self.param_set(now, link, r.param_id.to_str().ok(), r.param_value, &mut em);
                }
            }
            MavMessage::FILE_TRANSFER_PROTOCOL(f) => self.ftp(link, h, f, &mut em),
            MavMessage::ATTITUDE(a) => {
                let r = check_rates(a.rollspeed, a.pitchspeed, a.yawspeed);
                let t = u64::from(a.time_boot_ms) * 1000;
                self.take_rates(now, h, "ATTITUDE", r, t, 30);
            }
            MavMessage::HIGHRES_IMU(i) => {
                let r = check_rates(i.xgyro, i.ygyro, i.zgyro);
                self.take_rates(now, h, "HIGHRES_IMU", r, i.time_usec, 105);
            }
            MavMessage::SCALED_IMU(i) => {
                let rail = |v: i16| v == i16::MAX || v <= -i16::MAX;
                let r = if rail(i.xgyro) || rail(i.ygyro) || rail(i.zgyro) {
                    Err("gyro at the rail of its field (±32767 mrad/s: saturated)")
                } else {
                    check_rates(
                        f32::from(i.xgyro) * 1e-3,
                        f32::from(i.ygyro) * 1e-3,
                        f32::from(i.zgyro) * 1e-3,
                    )
                };
                let t = u64::from(i.time_boot_ms) * 1000;
                self.take_rates(now, h, "SCALED_IMU", r, t, 26);
            }
            MavMessage::DISTANCE_SENSOR(d) => {
                if d.orientation != MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270 {
                    self.stats.ignored += 1; // not facing down: not ours to use
                    return em;
                }
                let ceiling_cm = (MAX_DISTANCE_M * 100.0) as u16;
                let why = if d.min_distance >= d.max_distance {
                    Some("min_distance ≥ max_distance")
                } else if d.current_distance < d.min_distance || d.current_distance > d.max_distance
                {
                    Some("distance outside the sensor's own min/max")
                } else if d.current_distance > ceiling_cm {
                    Some("distance beyond 100 m")
                } else {
                    None
                };
                let t = u64::from(d.time_boot_ms) * 1000;
                match why.map_or_else(|| self.fresh_time(h, 132, t), Err) {
                    Ok(()) => {
                        self.distance = Some((f64::from(d.current_distance) * 0.01, now));
                    }
                    Err(why) if why.starts_with("time field repeated") => self.stats.ignored += 1,
                    Err(why) => self.refuse(h, "DISTANCE_SENSOR", why),
                }
            }
            _ => self.stats.ignored += 1,
        }
        em
    }

    /// Whether we act on this kind of message at all (others are ignored before any check).
    fn used(msg: &MavMessage) -> bool {
        matches!(
            msg,
            MavMessage::COMMAND_LONG(_)
                | MavMessage::PARAM_REQUEST_LIST(_)
                | MavMessage::PARAM_REQUEST_READ(_)
                | MavMessage::PARAM_SET(_)
                | MavMessage::FILE_TRANSFER_PROTOCOL(_)
                | MavMessage::ATTITUDE(_)
                | MavMessage::HIGHRES_IMU(_)
                | MavMessage::SCALED_IMU(_)
                | MavMessage::DISTANCE_SENSOR(_)
        )
    }

    /// Whether a parameter message is for us (and we serve parameters); counted when not.
    /// Requests may be broadcast (component 0), a PARAM_SET only to us.
    fn params_for_us(&mut self, sys: u8, comp: u8, broadcast: bool) -> bool {
        let ok = self.params.is_some()
            && sys == self.cfg.sysid
            && (comp == self.cfg.compid || (broadcast && comp == 0));
        if !ok {
            self.stats.ignored += 1;
        }
        ok
    }

    /// The parameter a request names: by index when ≥ 0, else by name.
    fn param_index(&self, index: i16, name: Option<&str>) -> Option<usize> {
        let p = self.params.as_ref()?;
        if index >= 0 {
            let i = index as usize;
            return (i < p.len()).then_some(i);
        }
        p.index_of(name?)
    }

    fn send_param(&mut self, i: usize, dest: Dest, em: &mut Emitted) {
        let Some(p) = self.params.as_ref() else {
            return;
        };
        let (Some(param), n) = (p.get(i), p.len()) else {
            return;
        };
        let msg = MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: param.value as f32,
            param_count: n as u16,
            param_index: i as u16,
            param_id: param.name.as_str().into(),
            param_type: match param.ty {
                ParamType::Real32 => MavParamType::MAV_PARAM_TYPE_REAL32,
                ParamType::Int32 => MavParamType::MAV_PARAM_TYPE_INT32,
            },
        });
        self.push(dest, &msg, em);
    }

    /// PARAM_SET: a valid value is applied (rate and messages here, the rest by the owner via
    /// [`Peripheral::poll_change`]) and broadcast as PARAM_VALUE on every link; a refused one is
    /// answered with the current value on the asking link; an unknown name is not answered.
    fn param_set(
        &mut self,
        now: TimeUs,
        link: usize,
        name: Option<&str>,
        v: f32,
        em: &mut Emitted,
    ) {
        let Some(i) = self.param_index(-1, name) else {
            self.stats.param_unknown += 1;
            return;
        };
        let Some(p) = self.params.as_mut() else {
            return;
        };
        match p.set(i, f64::from(v)) {
            Ok(setting) => {
                self.stats.param_sets += 1;
                let value = p.value(setting).unwrap_or(f64::from(v));
                match setting {
                    Setting::Rate => self.apply_rate(value, now),
                    Setting::Messages => self.apply_messages(value as u8, now),
                    _ => {}
                }
                self.changes.push_back(setting);
                self.send_param(i, Dest::All, em);
            }
            Err(why) => {
                self.stats.param_sets_refused += 1;
                let name = p.get(i).map_or(String::new(), |q| q.name.clone());
                tracing::warn!("PARAM_SET {name} = {v} refused: {why}");
                self.send_param(i, Dest::Link(link), em);
            }
        }
    }

    /// MAVLink FTP: we have no files. Ground stations (MAVProxy, QGroundControl) first try to
    /// fetch parameters as `@PARAM/param.pck` over FTP; a prompt NAK (FileNotFound for an open,
    /// UnknownCommand for anything else; sessions reset and terminated are ACKed) makes them
    /// fall back to PARAM_REQUEST_LIST at once instead of after their FTP timeouts.
    fn ftp(
        &mut self,
        link: usize,
        h: &MavHeader,
        f: &mavlink::dialects::common::FILE_TRANSFER_PROTOCOL_DATA,
        em: &mut Emitted,
    ) {
        const OP_TERMINATE_SESSION: u8 = 1;
        const OP_RESET_SESSIONS: u8 = 2;
        const OP_OPEN_FILE_RO: u8 = 4;
        const OP_ACK: u8 = 128;
        const OP_NAK: u8 = 129;
        const ERR_UNKNOWN_COMMAND: u8 = 7;
        const ERR_FILE_NOT_FOUND: u8 = 10;
        if f.target_system != self.cfg.sysid || f.target_component != self.cfg.compid {
            self.stats.ignored += 1;
            return;
        }
        let p = &f.payload;
        let seq = u16::from_le_bytes([p[0], p[1]]);
        let (session, opcode) = (p[2], p[3]);
        if opcode == OP_ACK || opcode == OP_NAK {
            self.stats.ignored += 1;
            return;
        }
        let mut reply = [0u8; 251];
        reply[..2].copy_from_slice(&seq.wrapping_add(1).to_le_bytes());
        reply[2] = session;
        reply[5] = opcode; // req_opcode
        match opcode {
            OP_TERMINATE_SESSION | OP_RESET_SESSIONS => reply[3] = OP_ACK,
            _ => {
                reply[3] = OP_NAK;
                reply[4] = 1; // size
                reply[12] = if opcode == OP_OPEN_FILE_RO {
                    ERR_FILE_NOT_FOUND
                } else {
                    ERR_UNKNOWN_COMMAND
                };
            }
        }
        let msg = MavMessage::FILE_TRANSFER_PROTOCOL(
            mavlink::dialects::common::FILE_TRANSFER_PROTOCOL_DATA {
                target_network: 0,
                target_system: h.system_id.min(255) as u8,
                target_component: h.component_id,
                payload: reply,
            },
        );
        self.push(Dest::Link(link), &msg, em);
    }

    /// `TF_RATE`: the default rate of the flow messages, applied now to those enabled.
    fn apply_rate(&mut self, hz: f64, now: TimeUs) {
        self.cfg.rate_hz = hz;
        for s in [&mut self.flow_sched, &mut self.flow_rad_sched] {
            if s.period_us.is_some() {
                s.set_rate(Some(hz), now);
            }
        }
    }

    /// `TF_MSGS`: enables and disables messages (enabled ones at their default rate).
    fn apply_messages(&mut self, bits: u8, now: TimeUs) {
        let want = MessageSet::from_bits(bits);
        let rate = self.cfg.rate_hz;
        // Off now (by TF_MSGS or SET_MESSAGE_INTERVAL −1) and wanted: it comes back.
        let rad_back = want.flow_rad && self.flow_rad_sched.period_us.is_none();
        for (on, s, hz) in [
            (want.heartbeat, &mut self.heartbeat, 1.0),
            (want.flow, &mut self.flow_sched, rate),
            (want.flow_rad, &mut self.flow_rad_sched, rate),
        ] {
            if on != s.period_us.is_some() {
                s.set_rate(on.then_some(hz), now);
            }
        }
        if rad_back {
            // Re-enabled: a fresh, contiguous integration interval from now, on every link.
            self.rad = Some(Interval::new(now));
            self.rad_own.clear();
        }
        self.cfg.messages = want;
    }

    fn command(
        &mut self,
        now: TimeUs,
        link: usize,
        h: &MavHeader,
        c: &mavlink::dialects::common::COMMAND_LONG_DATA,
        em: &mut Emitted,
    ) {
        let for_us = (c.target_system == 0 || c.target_system == self.cfg.sysid)
            && (c.target_component == 0 || c.target_component == self.cfg.compid);
        if !for_us {
            self.stats.ignored += 1;
            return;
        }
        self.stats.commands += 1;
        let result = match c.command {
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => self.set_interval(now, c.param1, c.param2),
            // ACK first, then the message (below).
            MavCmd::MAV_CMD_REQUEST_MESSAGE => self
                .request(c.param1)
                .map_or(MavResult::MAV_RESULT_DENIED, |_| {
                    MavResult::MAV_RESULT_ACCEPTED
                }),
            _ => {
                self.stats.unsupported += 1;
                MavResult::MAV_RESULT_UNSUPPORTED
            }
        };
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: c.command,
            result,
            progress: 0,
            result_param2: 0,
            target_system: h.system_id.min(255) as u8,
            target_component: h.component_id,
        });
        self.push(Dest::Link(link), &ack, em);
        if c.command == MavCmd::MAV_CMD_REQUEST_MESSAGE
            && let Some(id) = self.request(c.param1)
        {
            match id {
                ID_HEARTBEAT => self.send_heartbeat(Dest::Link(link), em),
                ID_OPTICAL_FLOW => self.send_flow(now, Dest::Link(link), em),
                _ => self.answer_flow_rad(now, link, em),
            }
        }
    }

    /// A requested OPTICAL_FLOW_RAD ends the requesting link's interval only (see module docs).
    fn answer_flow_rad(&mut self, now: TimeUs, link: usize, em: &mut Emitted) {
        let iv = self
            .rad_own
            .iter()
            .find(|o| o.0 == link)
            .map(|o| o.1)
            .or(self.rad)
            .unwrap_or(Interval::new(now));
        self.send_flow_rad(now, &iv, Dest::Link(link), em);
        let fresh = Interval::new(now);
        match self.rad_own.iter_mut().find(|o| o.0 == link) {
            Some(o) => o.1 = fresh,
            None => self.rad_own.push((link, fresh)),
        }
    }

    /// The message id a REQUEST_MESSAGE asks for, if we can send it.
    fn request(&self, p1: f32) -> Option<u32> {
        let id = p1 as u32;
        (p1.is_finite() && p1 >= 0.0 && self.schedule(id).is_some()).then_some(id)
    }

    fn set_interval(&mut self, now: TimeUs, p1: f32, p2: f32) -> MavResult {
        if !(p1.is_finite() && p2.is_finite() && p1 >= 0.0) {
            return MavResult::MAV_RESULT_DENIED;
        }
        let id = p1 as u32;
        if self.schedule(id).is_none() {
            return MavResult::MAV_RESULT_DENIED;
        }
        let default = if id == ID_HEARTBEAT {
            1.0
        } else {
            self.cfg.rate_hz
        };
        let rate = if p2 == -1.0 {
            None
        } else if p2 == 0.0 {
            Some(default)
        } else if p2 > 0.0 {
            let r = 1e6 / f64::from(p2);
            let min = if id == ID_HEARTBEAT { 0.1 } else { MIN_RATE_HZ };
            if !(min..=MAX_RATE_HZ).contains(&r) {
                return MavResult::MAV_RESULT_DENIED;
            }
            Some(r)
        } else {
            return MavResult::MAV_RESULT_DENIED;
        };
        let sched = match id {
            ID_HEARTBEAT => &mut self.heartbeat,
            ID_OPTICAL_FLOW => &mut self.flow_sched,
            _ => &mut self.flow_rad_sched,
        };
        let reenabled = sched.period_us.is_none() && rate.is_some();
        sched.set_rate(rate, now);
        if id == ID_OPTICAL_FLOW_RAD && reenabled {
            // Re-enabled: a fresh, contiguous integration interval from now, on every link.
            self.rad = Some(Interval::new(now));
            self.rad_own.clear();
        }
        MavResult::MAV_RESULT_ACCEPTED
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{
        ATTITUDE_DATA, COMMAND_LONG_DATA, DISTANCE_SENSOR_DATA, HIGHRES_IMU_DATA,
        PARAM_REQUEST_LIST_DATA, PARAM_REQUEST_READ_DATA, PARAM_SET_DATA, SCALED_IMU_DATA,
    };

    fn cfg() -> PeripheralConfig {
        PeripheralConfig {
            request_rates_hz: None,
            sysid: 1,
            compid: 158,
            rate_hz: 100.0,
            messages: MessageSet {
                flow: true,
                flow_rad: true,
                heartbeat: true,
            },
        }
    }

    /// A valid body flow of `y` rad/s about body y.
    fn flow_y(y: f64) -> BodyFlow {
        BodyFlow {
            x_rad_s: 0.0,
            y_rad_s: y,
            quality: 200,
            valid: true,
        }
    }

    fn decode(t: &Transmit) -> (MavHeader, MavMessage) {
        let mut rd = mavlink::MavlinkReader::new(t.bytes.as_slice());
        let m = rd
            .read_message::<MavMessage>(mavlink::MavlinkVersion::V2)
            .expect("our own frames decode");
        assert_eq!(mavlink::Message::message_id(&m.1), t.msg_id);
        m
    }

    fn drain(p: &mut Peripheral) -> Vec<(Dest, MavHeader, MavMessage)> {
        std::iter::from_fn(|| p.poll_transmit())
            .map(|t| {
                let (h, m) = decode(&t);
                (t.dest, h, m)
            })
            .collect()
    }

    /// Runs the schedule for `secs` of sample time at a constant flow.
    fn run(
        p: &mut Peripheral,
        from_us: i64,
        secs: f64,
        f: BodyFlow,
    ) -> Vec<(Dest, MavHeader, MavMessage)> {
        let mut out = Vec::new();
        let end = from_us + (secs * 1e6) as i64;
        while let Some(t) = p.next_due().or(Some(TimeUs(from_us))) {
            if t.0 > end {
                break;
            }
            p.handle_timeout(t, &f);
            out.extend(drain(p));
        }
        out
    }

    const GCS: MavHeader = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    const AP: MavHeader = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };

    fn cmd(command: MavCmd, p1: f32, p2: f32) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p1,
            param2: p2,
            command,
            target_system: 1,
            target_component: 158,
            ..Default::default()
        })
    }

    pub(super) fn params_table() -> Params {
        Params::new(&crate::params::Initial {
            rate_hz: 100.0,
            min_quality: 20,
            method: totflow_core::Method::Xcorr,
            messages: 7,
            mount_yaws_deg: vec![0.0, 90.0],
        })
    }

    fn param_set(name: &str, v: f32, comp: u8) -> MavMessage {
        MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: v,
            target_system: 1,
            target_component: comp,
            param_id: name.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        })
    }

    fn values(out: &[(Dest, MavHeader, MavMessage)]) -> Vec<(Dest, String, f32, u16, u16)> {
        out.iter()
            .filter_map(|(d, _, m)| match m {
                MavMessage::PARAM_VALUE(v) => Some((
                    d.clone(),
                    v.param_id.to_str().unwrap().to_string(),
                    v.param_value,
                    v.param_index,
                    v.param_count,
                )),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn message_sets_and_their_bits() {
        for b in 0..8u8 {
            assert_eq!(MessageSet::from_bits(b).bits(), b);
        }
        assert!(MessageSet::from_bits(MSG_FLOW_RAD).flow_rad);
        assert!(!MessageSet::from_bits(MSG_FLOW_RAD).flow);
    }

    #[test]
    fn parameters_are_listed_read_and_set_within_their_ranges() {
        let mut p = Peripheral::new(cfg()).with_params(params_table());
        p.start(TimeUs(0));
        let _ = run(&mut p, 0, 0.05, flow_y(0.0));
        // The whole list on the asking link, indexed, with the count.
        let list = MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 0,
        });
        let em = p.handle_message(TimeUs(60_000), 2, &GCS, &list);
        assert_eq!(em.params, 6);
        let v = values(&drain(&mut p));
        let names: Vec<&str> = v.iter().map(|x| x.1.as_str()).collect();
        assert_eq!(
            names,
            [
                "TF_RATE",
                "TF_MIN_QUAL",
                "TF_METHOD",
                "TF_MSGS",
                "TF_YAW1",
                "TF_YAW2"
            ]
        );
        assert!(
            v.iter()
                .enumerate()
                .all(|(i, x)| x.0 == Dest::Link(2) && usize::from(x.3) == i && x.4 == 6)
        );
        assert_eq!((v[0].2, v[2].2, v[5].2), (100.0, 1.0, 90.0));
        // One by name, one by index.
        for (index, name) in [(-1i16, "TF_YAW2"), (1, "")] {
            let r = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                param_index: index,
                target_system: 1,
                target_component: 158,
                param_id: name.into(),
            });
            p.handle_message(TimeUs(61_000), 1, &GCS, &r);
        }
        let v = values(&drain(&mut p));
        assert_eq!(v.len(), 2);
        assert_eq!(
            (v[0].1.as_str(), v[1].1.as_str()),
            ("TF_YAW2", "TF_MIN_QUAL")
        );
        // TF_RATE 50: broadcast, and both flow messages at 50 Hz from now.
        p.handle_message(TimeUs(62_000), 1, &GCS, &param_set("TF_RATE", 50.0, 158));
        let v = values(&drain(&mut p));
        assert_eq!(v.len(), 1);
        assert_eq!((v[0].0.clone(), v[0].2), (Dest::All, 50.0));
        assert_eq!(p.rate_hz(ID_OPTICAL_FLOW), Some(50.0));
        assert_eq!(p.rate_hz(ID_OPTICAL_FLOW_RAD), Some(50.0));
        assert_eq!(p.poll_change(), Some(Setting::Rate));
        let out = run(&mut p, 62_000, 1.0, flow_y(0.1));
        let n = out
            .iter()
            .filter(|o| matches!(o.2, MavMessage::OPTICAL_FLOW(_)))
            .count();
        assert!((49..=51).contains(&n), "{n} OPTICAL_FLOW in 1 s at 50 Hz");
        // Refused: out of range, not an integer, no flow bit — the current value, to the asker only.
        for (name, bad, current) in [
            ("TF_RATE", 5000.0, 50.0),
            ("TF_MIN_QUAL", 20.5, 20.0),
            ("TF_MSGS", 4.0, 7.0),
            ("TF_YAW1", f32::NAN, 0.0),
        ] {
            p.handle_message(TimeUs(1_100_000), 3, &GCS, &param_set(name, bad, 158));
            let v = values(&drain(&mut p));
            assert_eq!(v.len(), 1, "{name}");
            assert_eq!((v[0].0.clone(), v[0].2), (Dest::Link(3), current), "{name}");
        }
        assert_eq!(p.stats().param_sets_refused, 4);
        assert_eq!(p.poll_change(), None);
        // Not ours: another component, or a name we do not have (not answered).
        p.handle_message(TimeUs(1_100_000), 3, &GCS, &param_set("TF_RATE", 20.0, 1));
        p.handle_message(TimeUs(1_100_000), 3, &GCS, &param_set("TF_NOPE", 1.0, 158));
        assert!(values(&drain(&mut p)).is_empty());
        assert_eq!(p.stats().param_unknown, 1);
        assert_eq!(p.rate_hz(ID_OPTICAL_FLOW), Some(50.0));
        // TF_MSGS 5: OPTICAL_FLOW_RAD off; 7 again: back, with a fresh interval.
        p.handle_message(TimeUs(1_200_000), 0, &GCS, &param_set("TF_MSGS", 5.0, 158));
        assert_eq!(p.rate_hz(ID_OPTICAL_FLOW_RAD), None);
        assert_eq!(p.rate_hz(ID_OPTICAL_FLOW), Some(50.0));
        p.handle_message(TimeUs(1_300_000), 0, &GCS, &param_set("TF_MSGS", 7.0, 158));
        assert_eq!(p.rate_hz(ID_OPTICAL_FLOW_RAD), Some(50.0));
        let _ = drain(&mut p);
        let out = run(&mut p, 1_300_000, 0.2, flow_y(0.1));
        let first = out.iter().find_map(|o| match &o.2 {
            MavMessage::OPTICAL_FLOW_RAD(r) => Some(r),
            _ => None,
        });
        let r = first.expect("OPTICAL_FLOW_RAD back");
        assert_eq!(r.time_usec - u64::from(r.integration_time_us), 1_300_000);
        // The owner's settings are queued for it.
        p.handle_message(
            TimeUs(1_600_000),
            0,
            &GCS,
            &param_set("TF_METHOD", 2.0, 158),
        );
        p.handle_message(
            TimeUs(1_600_000),
            0,
            &GCS,
            &param_set("TF_YAW2", -90.0, 158),
        );
        let ch: Vec<Setting> = std::iter::from_fn(|| p.poll_change()).collect();
        assert_eq!(
            ch,
            [
                Setting::Messages,
                Setting::Messages,
                Setting::Method,
                Setting::MountYaw(1)
            ]
        );
        assert_eq!(p.params().unwrap().value(Setting::MountYaw(1)), Some(-90.0));
        // Without a table, parameter messages are ignored.
        let mut bare = Peripheral::new(cfg());
        bare.handle_message(TimeUs(0), 0, &GCS, &list);
        assert!(drain(&mut bare).is_empty());
    }

    /// A GCS's signed frame of `msg` (its own signer: link 1).
    fn signed(s: &mut Signer, msg: &MavMessage, clock: u64) -> Inbound {
        let mut b = Vec::new();
        mavlink::write_v2_msg(&mut b, GCS, msg).unwrap();
        let id = mavlink::Message::message_id(msg);
        assert!(s.sign(
            &mut b,
            <MavMessage as mavlink::Message>::extra_crc(id),
            clock
        ));
        let mut f = crate::link::Framer::new();
        f.push(&b);
        f.next_frame().expect("a signed frame decodes")
    }

    #[test]
    fn with_a_key_every_frame_is_signed_and_only_signed_input_obeyed() {
        use crate::signing::{SignatureBlock, SigningKey};
        let key = SigningKey::from_passphrase("correct horse battery");
        let clock = 300_000_000_000; // 2015 + 35 days, in 10 µs
        let mut p = Peripheral::new(cfg())
            .with_params(params_table())
            .with_signing(
                Signer::with_floor(key.clone(), 0, 0),
                Verifier::new(key.clone()),
            );
        p.set_signing_clock(clock);
        p.start(TimeUs(0));
        // Outgoing: signed, verifiable, timestamps increasing from the clock.
        let mut check = Verifier::new(key.clone());
        let mut last = 0;
        let mut n = 0;
        let end = 300_000;
        while let Some(t) = p.next_due().filter(|t| t.0 <= end) {
            p.handle_timeout(t, &flow_y(0.2));
            while let Some(tx) = p.poll_transmit() {
                let b = SignatureBlock::of_frame(&tx.bytes).expect("signed");
                assert!(b.timestamp > last && b.timestamp >= clock);
                last = b.timestamp;
                assert_eq!(check.verify(1, 158, Some(&b), clock), Verdict::Good);
                n += 1;
            }
        }
        assert!(n >= 30, "{n}");
        assert_eq!(p.signing_timestamp(), Some(last));
        // Inbound: unsigned → ignored (no ACK), logged once.
        let slow = cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 100.0, 1e6);
        let em = p.handle_message(TimeUs(end), 0, &GCS, &slow);
        assert_eq!(em, Emitted::default());
        let em = p.handle_message(TimeUs(end), 0, &GCS, &param_set("TF_RATE", 1.0, 158));
        assert_eq!(em, Emitted::default());
        assert_eq!(p.stats().unsigned_refused, 2);
        let notice = p.poll_notice().expect("logged");
        assert!(notice.reason.contains("not signed"), "{notice:?}");
        assert!(p.poll_notice().is_none(), "once per peer");
        assert_eq!(p.rate_hz(ID_OPTICAL_FLOW), Some(100.0));
        // Signed with another key → refused; with ours → obeyed.
        let mut forger = Signer::with_floor(SigningKey::from_passphrase("not the key!"), 1, 0);
        let em = p.handle_inbound(TimeUs(end), 0, &signed(&mut forger, &slow, clock));
        assert_eq!(em.acks, 0);
        let mut gcs = Signer::with_floor(key.clone(), 1, 0);
        let good = signed(&mut gcs, &slow, clock + 5);
        let em = p.handle_inbound(TimeUs(end), 0, &good);
        assert_eq!(em.acks, 1);
        assert_eq!(p.rate_hz(ID_OPTICAL_FLOW), Some(1.0));
        // The same frame again is a replay; an old timestamp on a new stream is stale.
        let em = p.handle_inbound(TimeUs(end), 0, &good);
        assert_eq!(em.acks, 0);
        let mut old = Signer::with_floor(key.clone(), 2, 0);
        let em = p.handle_inbound(TimeUs(end), 0, &signed(&mut old, &slow, clock - 7_000_000));
        assert_eq!(em.acks, 0);
        assert_eq!(p.stats().bad_signature, 3);
        // A signed PARAM_SET works.
        let em = p.handle_inbound(
            TimeUs(end),
            0,
            &signed(&mut gcs, &param_set("TF_RATE", 20.0, 158), clock + 6),
        );
        assert_eq!(em.params, 1);
        assert_eq!(p.rate_hz(ID_OPTICAL_FLOW), Some(20.0));
    }

    #[test]
    fn rates_are_exact_and_rad_intervals_contiguous() {
        let mut p = Peripheral::new(cfg());
        let out = run(&mut p, 0, 10.0, flow_y(1.0));
        let count = |id| {
            out.iter()
                .filter(|o| mavlink::Message::message_id(&o.2) == id)
                .count()
        };
        assert_eq!(count(ID_OPTICAL_FLOW), 1001);
        assert_eq!(count(ID_HEARTBEAT), 11);
        let mut last_end = None;
        let mut total = 0u64;
        for (dest, _, m) in &out {
            assert_eq!(*dest, Dest::All);
            if let MavMessage::OPTICAL_FLOW_RAD(r) = m {
                if let Some(e) = last_end {
                    assert_eq!(r.time_usec - r.integration_time_us as u64, e, "contiguous");
                    assert_eq!(r.integration_time_us, 10_000);
                    assert!((r.integrated_y - 0.01).abs() < 1e-6, "{}", r.integrated_y);
                    assert!(r.integrated_x.abs() < 1e-9);
                    assert!(r.integrated_xgyro.is_nan() && r.distance < 0.0 && r.quality == 200);
                }
                total += r.integration_time_us as u64;
                last_end = Some(r.time_usec);
            }
            if let MavMessage::OPTICAL_FLOW(f) = m {
                assert!((f.flow_rate_y - 1.0).abs() < 1e-5 && f.flow_rate_x.abs() < 1e-6);
                // Older ArduPilot: flow_y × period = rad/s.
                assert_eq!(f.flow_y, 100);
                assert!(f.ground_distance < 0.0);
            }
        }
        assert_eq!(total, 10_000_000);
        // One sequence counter: +1 per frame.
        for w in out.windows(2) {
            assert_eq!(w[1].1.sequence, w[0].1.sequence.wrapping_add(1));
        }
        assert!(
            out.iter()
                .all(|o| o.1.system_id == 1 && o.1.component_id == 158)
        );
    }

    #[test]
    fn a_late_tick_skips_missed_slots_and_stretches_the_interval() {
        let mut p = Peripheral::new(cfg());
        p.start(TimeUs(0));
        p.handle_timeout(TimeUs(0), &flow_y(1.0));
        p.handle_timeout(TimeUs(10_000), &flow_y(1.0));
        let _ = drain(&mut p);
        // Descheduled for 45 ms: one tick at 55 ms instead of four bursts.
        let em = p.handle_timeout(TimeUs(55_000), &flow_y(1.0));
        assert_eq!((em.flow, em.flow_rad), (1, 1));
        for (_, _, m) in drain(&mut p) {
            if let MavMessage::OPTICAL_FLOW_RAD(r) = m {
                assert_eq!((r.time_usec, r.integration_time_us), (55_000, 45_000));
                assert!((r.integrated_y - 0.045).abs() < 1e-6);
            }
        }
        // Back on the original grid, no drift.
        assert_eq!(p.next_due(), Some(TimeUs(60_000)));
        assert_eq!(p.shortest_period_us(), 10_000);
    }

    #[test]
    fn asks_the_autopilot_for_body_rates_until_they_come() {
        let mut p = Peripheral::new(PeripheralConfig {
            request_rates_hz: Some(50.0),
            ..cfg()
        });
        p.start(TimeUs(0));
        let asks = |out: &[(Dest, MavHeader, MavMessage)]| {
            out.iter()
                .filter(|o| {
                    matches!(&o.2, MavMessage::COMMAND_LONG(c)
                    if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL && c.param1 == 30.0
                    && c.param2 == 20_000.0 && (c.target_system, c.target_component) == (1, 1))
                })
                .count()
        };
        let out = run(&mut p, 0, 12.0, flow_y(0.0));
        assert_eq!(asks(&out), 3, "at 0, 5 and 10 s");
        p.handle_message(TimeUs(12_000_000), 0, &AP, &attitude(100, 0.1, 0.0, 0.0));
        let out = run(&mut p, 12_000_000, 1.5, flow_y(0.0));
        assert_eq!(asks(&out), 0, "rates arrive: no more asking");
    }

    #[test]
    fn handle_calls_report_what_they_queued() {
        let mut p = Peripheral::new(cfg());
        p.start(TimeUs(0));
        let em = p.handle_timeout(TimeUs(0), &flow_y(0.0));
        // The first tick opens the RAD interval: heartbeat and OPTICAL_FLOW only.
        assert_eq!(
            em,
            Emitted {
                flow: 1,
                flow_rad: 0,
                heartbeat: 1,
                acks: 0,
                params: 0
            }
        );
        let em = p.handle_timeout(TimeUs(10_000), &flow_y(0.0));
        assert_eq!(
            em,
            Emitted {
                flow: 1,
                flow_rad: 1,
                heartbeat: 0,
                acks: 0,
                params: 0
            }
        );
        let em = p.handle_message(
            TimeUs(10_000),
            0,
            &GCS,
            &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 100.0, 0.0),
        );
        assert_eq!(
            em,
            Emitted {
                flow: 1,
                flow_rad: 0,
                heartbeat: 0,
                acks: 1,
                params: 0
            }
        );
        assert_eq!(drain(&mut p).len(), 6);
    }

    #[test]
    fn a_requested_flow_rad_keeps_every_links_intervals_contiguous() {
        let mut p = Peripheral::new(cfg());
        p.start(TimeUs(0));
        // Links 0 and 1 are outputs; link 1 asks for OPTICAL_FLOW_RAD twice, 3 ms and 7 ms into
        // a period.
        let mut got: [Vec<(u64, u32, f32)>; 2] = [Vec::new(), Vec::new()];
        let record = |out: Vec<(Dest, MavHeader, MavMessage)>,
                      got: &mut [Vec<(u64, u32, f32)>; 2]| {
            for (dest, _, m) in out {
                if let MavMessage::OPTICAL_FLOW_RAD(r) = m {
                    for (i, g) in got.iter_mut().enumerate() {
                        if dest.includes(i) {
                            g.push((r.time_usec, r.integration_time_us, r.integrated_y));
                        }
                    }
                }
            }
        };
        for k in 0..=100i64 {
            let t = TimeUs(k * 10_000);
            p.handle_timeout(t, &flow_y(2.0));
            record(drain(&mut p), &mut got);
            if k == 40 || k == 41 {
                for dt in [3_000, 7_000] {
                    p.handle_timeout(t + dt, &flow_y(2.0));
                    p.handle_message(
                        t + dt,
                        1,
                        &GCS,
                        &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 106.0, 0.0),
                    );
                    record(drain(&mut p), &mut got);
                }
            }
        }
        for (i, g) in got.iter().enumerate() {
            let mut total = 0u64;
            for w in g.windows(2) {
                let (end0, _, _) = w[0];
                let (end1, dt1, y1) = w[1];
                assert_eq!(end1 - u64::from(dt1), end0, "link {i}: contiguous");
                // 2 rad/s over the interval, whatever its length.
                assert!(
                    (f64::from(y1) - 2.0 * f64::from(dt1) * 1e-6).abs() < 1e-6,
                    "link {i}"
                );
                total += u64::from(dt1);
            }
            assert_eq!(total, 990_000, "link {i}: the intervals tile the run");
        }
        assert_eq!(got[0].len(), 100);
        assert_eq!(got[1].len(), 104);
    }

    #[test]
    fn commands_are_acked_and_change_rates() {
        let mut p = Peripheral::new(cfg());
        let _ = run(&mut p, 0, 1.0, flow_y(0.1));
        p.handle_message(
            TimeUs(1_000_000),
            2,
            &GCS,
            &cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 100.0, 20_000.0),
        );
        let out = drain(&mut p);
        assert_eq!(out[0].0, Dest::Link(2));
        match &out[0].2 {
            MavMessage::COMMAND_ACK(a) => {
                assert_eq!(a.result, MavResult::MAV_RESULT_ACCEPTED);
                assert_eq!((a.target_system, a.target_component), (255, 190));
            }
            m => panic!("{m:?}"),
        }
        assert_eq!(p.rate_hz(100), Some(50.0));
        let out = run(&mut p, 1_000_000, 2.0, flow_y(0.1));
        let flows = out
            .iter()
            .filter(|o| matches!(o.2, MavMessage::OPTICAL_FLOW(_)))
            .count();
        assert!((100..=101).contains(&flows), "{flows}");
        let at = TimeUs(3_000_000);
        // −1 disables, 0 restores the default; bad values and unknown ids are denied.
        for (p1, p2) in [
            (106.0, -1.0),
            (100.0, 0.0),
            (33.0, 0.0),
            (100.0, f32::NAN),
            (100.0, 1.0),
            (100.0, 1e12),
            (f32::INFINITY, 0.0),
            (100.0, -5.0),
        ] {
            p.handle_message(
                at,
                0,
                &GCS,
                &cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, p1, p2),
            );
        }
        p.handle_message(
            at,
            0,
            &GCS,
            &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0),
        );
        p.handle_message(
            at,
            0,
            &GCS,
            &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, f32::NAN, 0.0),
        );
        assert_eq!(p.rate_hz(106), None);
        assert_eq!(p.rate_hz(100), Some(100.0));
        let results: Vec<MavResult> = drain(&mut p)
            .into_iter()
            .filter_map(|o| match o.2 {
                MavMessage::COMMAND_ACK(a) => Some(a.result),
                _ => None,
            })
            .collect();
        use MavResult::*;
        assert_eq!(
            results,
            vec![
                MAV_RESULT_ACCEPTED,
                MAV_RESULT_ACCEPTED,
                MAV_RESULT_DENIED,
                MAV_RESULT_DENIED,
                MAV_RESULT_DENIED,
                MAV_RESULT_DENIED,
                MAV_RESULT_DENIED,
                MAV_RESULT_DENIED,
                MAV_RESULT_UNSUPPORTED,
                MAV_RESULT_DENIED
            ]
        );
        // REQUEST_MESSAGE: ACK then the message, on that link only.
        p.handle_message(at, 1, &GCS, &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 0.0, 0.0));
        let out = drain(&mut p);
        assert!(matches!(out[0].2, MavMessage::COMMAND_ACK(_)));
        assert!(matches!(out[1].2, MavMessage::HEARTBEAT(_)) && out[1].0 == Dest::Link(1));
        // Not for us: ignored, no answer.
        let mut other = cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 0.0, 0.0);
        if let MavMessage::COMMAND_LONG(c) = &mut other {
            c.target_component = 1;
        }
        p.handle_message(at, 1, &GCS, &other);
        assert!(p.poll_transmit().is_none());
        assert_eq!(p.stats().unsupported, 1);
    }

    fn attitude(t_ms: u32, p: f32, q: f32, r: f32) -> MavMessage {
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: t_ms,
            rollspeed: p,
            pitchspeed: q,
            yawspeed: r,
            ..Default::default()
        })
    }

    #[test]
    fn body_rates_are_used_while_fresh_and_only_when_sane() {
        let mut p = Peripheral::new(cfg());
        p.handle_message(TimeUs(0), 0, &AP, &attitude(10, 0.4, -0.2, 0.0));
        assert_eq!(
            p.body_rates(TimeUs(100_000)),
            Some((0.4f32 as f64, -0.2f32 as f64))
        );
        assert_eq!(p.body_rates(TimeUs(700_000)), None, "stale after 0.5 s");
        // Garbage is refused and does not replace the good value.
        for (i, m) in [
            attitude(20, f32::NAN, 0.0, 0.0),
            attitude(21, 0.0, f32::INFINITY, 0.0),
            attitude(22, 0.0, 0.0, 1e30),
            attitude(23, -1e30, 0.0, 0.0),
            attitude(5, 0.1, 0.1, 0.0), // time going backwards
        ]
        .iter()
        .enumerate()
        {
            p.handle_message(TimeUs(1000 + i as i64), 0, &AP, m);
        }
        assert_eq!(
            p.body_rates(TimeUs(10_000)),
            Some((0.4f32 as f64, -0.2f32 as f64))
        );
        p.handle_message(
            TimeUs(20_000),
            0,
            &AP,
            &MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
                time_usec: 1,
                xgyro: f32::NEG_INFINITY,
                ..Default::default()
            }),
        );
        p.handle_message(
            TimeUs(20_000),
            0,
            &AP,
            &MavMessage::SCALED_IMU(SCALED_IMU_DATA {
                time_boot_ms: 1,
                xgyro: 32767,
                ygyro: -32768,
                ..Default::default()
            }),
        );
        let r = p.stats().rejected;
        assert_eq!((r.attitude, r.highres_imu, r.scaled_imu), (5, 1, 1));
        // Reported once per peer and kind, with the reason.
        let notices: Vec<Notice> = std::iter::from_fn(|| p.poll_notice()).collect();
        assert_eq!(notices.len(), 3);
        assert_eq!(notices[0].message, "ATTITUDE");
        assert!(notices[0].reason.contains("non-finite"));
        // A reboot (time back three times in a row) is a new time base.
        for t in [1, 2, 3] {
            p.handle_message(TimeUs(30_000), 0, &AP, &attitude(t, 0.05, 0.0, 0.0));
        }
        assert_eq!(p.body_rates(TimeUs(30_000)), Some((0.05f32 as f64, 0.0)));
    }

    #[test]
    fn a_downward_rangefinder_fills_distances_for_a_second() {
        let mut p = Peripheral::new(cfg());
        let d = |cm: u16, min: u16, max: u16, orientation| {
            MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
                min_distance: min,
                max_distance: max,
                current_distance: cm,
                orientation,
                ..Default::default()
            })
        };
        let down = MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270;
        // Facing forward, out of range, min ≥ max, beyond 100 m: not used.
        p.handle_message(
            TimeUs(0),
            0,
            &AP,
            &d(40, 10, 400, MavSensorOrientation::MAV_SENSOR_ROTATION_NONE),
        );
        p.handle_message(TimeUs(0), 0, &AP, &d(5, 10, 400, down));
        p.handle_message(TimeUs(0), 0, &AP, &d(0, 0, 0, down));
        p.handle_message(TimeUs(0), 0, &AP, &d(65535, 10, 65535, down));
        p.handle_message(TimeUs(0), 0, &AP, &d(300, 400, 10, down));
        assert_eq!(p.stats().rejected.distance_sensor, 4);
        p.handle_message(TimeUs(0), 0, &AP, &d(40, 10, 400, down));
        p.start(TimeUs(0));
        p.handle_timeout(TimeUs(0), &flow_y(1.0));
        let _ = drain(&mut p);
        p.handle_timeout(TimeUs(10_000), &flow_y(1.0));
        let out = drain(&mut p);
        assert_eq!(out.len(), 2);
        for (_, _, m) in &out {
            match m {
                MavMessage::OPTICAL_FLOW(f) => {
                    assert!((f.ground_distance - 0.4).abs() < 1e-6);
                    // 1 rad/s about Y at 0.4 m, no body rates known: 0.4 m/s forward.
                    assert!((f.flow_comp_m_y - 0.4).abs() < 1e-5 && f.flow_comp_m_x == 0.0);
                }
                MavMessage::OPTICAL_FLOW_RAD(r) => {
                    assert!((r.distance - 0.4).abs() < 1e-6 && r.time_delta_distance_us == 10_000);
                }
                m => panic!("{m:?}"),
            }
        }
        // Stale after 1 s.
        p.handle_timeout(TimeUs(1_200_000), &flow_y(1.0));
        assert!(drain(&mut p).iter().all(|(_, _, m)| match m {
            MavMessage::OPTICAL_FLOW(f) => f.ground_distance < 0.0,
            MavMessage::OPTICAL_FLOW_RAD(r) => r.distance < 0.0,
            _ => true,
        }));
    }

    #[test]
    fn invalid_flow_sends_quality_zero_and_standby() {
        let mut p = Peripheral::new(cfg());
        p.handle_timeout(TimeUs(0), &BodyFlow::default());
        p.handle_timeout(TimeUs(10_000), &BodyFlow::default());
        for (_, _, m) in drain(&mut p) {
            match m {
                MavMessage::OPTICAL_FLOW(f) => assert_eq!(f.quality, 0),
                MavMessage::OPTICAL_FLOW_RAD(r) => assert_eq!(r.quality, 0),
                MavMessage::HEARTBEAT(h) => {
                    assert_eq!(h.system_status, MavState::MAV_STATE_STANDBY)
                }
                _ => {}
            }
        }
    }
}

/// Whatever arrives from the autopilot side, every field we send is finite and in range.
#[cfg(test)]
mod inbound_properties {
    use super::tests::params_table;
    use super::*;
    use mavlink::dialects::common::{
        ATTITUDE_DATA, COMMAND_LONG_DATA, DISTANCE_SENSOR_DATA, HIGHRES_IMU_DATA, PARAM_SET_DATA,
        SCALED_IMU_DATA,
    };
    use proptest::prelude::*;

    /// Floats with NaN, infinities and extremes well represented.
    fn wild_f32() -> impl Strategy<Value = f32> {
        prop_oneof![
            Just(f32::NAN),
            Just(f32::INFINITY),
            Just(f32::NEG_INFINITY),
            Just(f32::MAX),
            Just(f32::MIN),
            Just(1e30f32),
            Just(-1e30f32),
            Just(0.0f32),
            -50.0f32..50.0,
            any::<f32>(),
        ]
    }

    fn inbound() -> impl Strategy<Value = MavMessage> {
        prop_oneof![
            (any::<u32>(), wild_f32(), wild_f32(), wild_f32()).prop_map(|(t, p, q, r)| {
                MavMessage::ATTITUDE(ATTITUDE_DATA {
                    time_boot_ms: t,
                    rollspeed: p,
                    pitchspeed: q,
                    yawspeed: r,
                    ..Default::default()
                })
            }),
            (any::<u64>(), wild_f32(), wild_f32(), wild_f32()).prop_map(|(t, x, y, z)| {
                MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
                    time_usec: t,
                    xgyro: x,
                    ygyro: y,
                    zgyro: z,
                    ..Default::default()
                })
            }),
            (any::<u32>(), any::<i16>(), any::<i16>(), any::<i16>()).prop_map(|(t, x, y, z)| {
                MavMessage::SCALED_IMU(SCALED_IMU_DATA {
                    time_boot_ms: t,
                    xgyro: x,
                    ygyro: y,
                    zgyro: z,
                    ..Default::default()
                })
            }),
            (
                any::<u32>(),
                any::<u16>(),
                any::<u16>(),
                any::<u16>(),
                any::<bool>()
            )
                .prop_map(|(t, min, max, cur, down)| {
                    MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
                        time_boot_ms: t,
                        min_distance: min,
                        max_distance: max,
                        current_distance: cur,
                        orientation: if down {
                            MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270
                        } else {
                            MavSensorOrientation::MAV_SENSOR_ROTATION_NONE
                        },
                        ..Default::default()
                    })
                }),
            (
                wild_f32(),
                wild_f32(),
                prop_oneof![Just(511u16), Just(512u16), any::<u16>()]
            )
                .prop_map(|(p1, p2, c)| {
                    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                        param1: p1,
                        param2: p2,
                        command: if c == 511 {
                            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
                        } else if c == 512 {
                            MavCmd::MAV_CMD_REQUEST_MESSAGE
                        } else {
                            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
                        },
                        target_system: 1,
                        target_component: 158,
                        ..Default::default()
                    })
                }),
            (
                wild_f32(),
                prop_oneof![
                    Just("TF_RATE"),
                    Just("TF_MIN_QUAL"),
                    Just("TF_METHOD"),
                    Just("TF_MSGS"),
                    Just("TF_YAW1"),
                    Just("TF_NOPE")
                ]
            )
                .prop_map(|(v, name)| {
                    MavMessage::PARAM_SET(PARAM_SET_DATA {
                        param_value: v,
                        target_system: 1,
                        target_component: 158,
                        param_id: name.into(),
                        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
                    })
                }),
        ]
    }

    fn fine(x: f32, max: f64) -> bool {
        x.is_finite() && f64::from(x).abs() <= max
    }

    fn check_out(m: &MavMessage) -> Result<(), TestCaseError> {
        match m {
            MavMessage::OPTICAL_FLOW(f) => {
                prop_assert!(
                    fine(f.flow_rate_x, MAX_FLOW_RAD_S) && fine(f.flow_rate_y, MAX_FLOW_RAD_S),
                    "{f:?}"
                );
                let v = (MAX_FLOW_RAD_S + MAX_BODY_RATE_RAD_S) * MAX_DISTANCE_M;
                prop_assert!(
                    fine(f.flow_comp_m_x, v) && fine(f.flow_comp_m_y, v),
                    "{f:?}"
                );
                prop_assert!(
                    f.ground_distance == -1.0 || fine(f.ground_distance, MAX_DISTANCE_M),
                    "{f:?}"
                );
            }
            MavMessage::OPTICAL_FLOW_RAD(r) => {
                prop_assert!(r.integration_time_us <= 1_000_000, "{r:?}");
                let a = MAX_FLOW_RAD_S * f64::from(r.integration_time_us) * 1e-6 + 1e-6;
                prop_assert!(fine(r.integrated_x, a) && fine(r.integrated_y, a), "{r:?}");
                prop_assert!(
                    r.distance == -1.0 || fine(r.distance, MAX_DISTANCE_M),
                    "{r:?}"
                );
                prop_assert!(r.integrated_xgyro.is_nan(), "NaN = no gyro, by the spec");
            }
            MavMessage::PARAM_VALUE(v) => {
                let t = params_table();
                let i = t.index_of(v.param_id.to_str().unwrap_or("")).unwrap();
                prop_assert!(t.check(i, f64::from(v.param_value)).is_ok(), "{v:?}");
            }
            _ => {}
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]
        #[test]
        fn outgoing_fields_stay_finite_and_in_range(
            msgs in proptest::collection::vec((inbound(), 0u8..3), 1..60),
            flows in proptest::collection::vec((wild_f32(), wild_f32(), any::<bool>()), 1..20),
        ) {
            let mut p = Peripheral::new(PeripheralConfig {
                request_rates_hz: Some(50.0),
                sysid: 1,
                compid: 158,
                rate_hz: 100.0,
                messages: MessageSet { flow: true, flow_rad: true, heartbeat: true },
            })
            .with_params(params_table());
            p.start(TimeUs(0));
            let ap = MavHeader { system_id: 1, component_id: 1, sequence: 0 };
            let mut t = 0i64;
            let mut n_flow = 0;
            for (i, (m, link)) in msgs.iter().enumerate() {
                p.handle_message(TimeUs(t), usize::from(*link), &ap, m);
                let (x, y, valid) = flows[i % flows.len()];
                let f = BodyFlow { x_rad_s: f64::from(x), y_rad_s: f64::from(y), quality: 100, valid };
                while let Some(due) = p.next_due().filter(|d| d.0 <= t) {
                    p.handle_timeout(due, &f);
                }
                while let Some(tx) = p.poll_transmit() {
                    let (_, m) = mavlink::MavlinkReader::new(tx.bytes.as_slice())
                        .read_message::<MavMessage>(mavlink::MavlinkVersion::V2)
                        .map_err(|e| TestCaseError::fail(format!("{e:?}")))?;
                    if matches!(m, MavMessage::OPTICAL_FLOW(_)) {
                        n_flow += 1;
                    }
                    check_out(&m)?;
                }
                t += 7_000;
            }
            // OPTICAL_FLOW must have gone out by the last step once its first slot (10 ms at
            // the configured 100 Hz) has passed, unless an inbound message changed what is sent
            // or when: TF_RATE / TF_MSGS, or SET_MESSAGE_INTERVAL.
            let last_t = t - 7_000;
            let rescheduled = msgs.iter().any(|(m, _)| match m {
                MavMessage::PARAM_SET(ps) => {
                    matches!(ps.param_id.to_str().unwrap_or(""), "TF_RATE" | "TF_MSGS")
                }
                MavMessage::COMMAND_LONG(c) => c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                _ => false,
            });
            prop_assert!(
                n_flow > 0 || last_t < 10_000 || rescheduled,
                "no OPTICAL_FLOW by {last_t} µs at 100 Hz"
            );
        }
    }
}
