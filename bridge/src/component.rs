//! The MAVLink component: a sans-I/O state machine (time and messages in,
//! messages out). It owns the output schedule (each flow message at its own
//! rate, steady in sample time, whatever the measurement rate), the mapping
//! of the retina's axis onto the body frame, and the command protocol
//! (`SET_MESSAGE_INTERVAL`, `REQUEST_MESSAGE`, `COMMAND_ACK`).
//!
//! Driving it: call [`Component::next_due`] to learn when it next wants to
//! send; at that time `t`, pass the fused estimate for `t` to
//! [`Component::handle_timeout`]; pass inbound messages to
//! [`Component::handle_message`]; drain [`Component::poll_output`] after each
//! call. Nothing here reads a clock or touches a port.
//!
//! Axes and signs (`mavlink.md`): flow about a body axis is positive for a
//! right-hand rotation about it, so a pure rotation reports the gyro rate,
//! forward motion gives +Y and rightward motion −X. The retina measures OF
//! along its own x axis; mounted facing down with its x axis at yaw ψ from
//! the body's forward axis, its reading is the component of the body flow
//! along `u = (sin ψ, −cos ψ)` (ψ = 0: `flow_y = −OF`). The other component
//! (along `u⊥ = (cos ψ, sin ψ)`) is not measured: it is filled with the
//! rotational flow the autopilot's body rates predict (zero translation
//! along it) when ATTITUDE / HIGHRES_IMU / SCALED_IMU arrived in the last
//! 0.5 s, and with 0 otherwise.

use std::collections::VecDeque;

use mavlink::MavHeader;
use mavlink::dialects::common::{
    COMMAND_ACK_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavResult,
    MavSensorOrientation, MavState, MavType, OPTICAL_FLOW_DATA, OPTICAL_FLOW_RAD_DATA,
};
use totflow_core::{Estimate, TimeUs};

/// Message ids we emit.
pub const ID_HEARTBEAT: u32 = 0;
/// OPTICAL_FLOW (ArduPilot).
pub const ID_OPTICAL_FLOW: u32 = 100;
/// OPTICAL_FLOW_RAD (PX4).
pub const ID_OPTICAL_FLOW_RAD: u32 = 106;

/// Body rates older than this are not used, µs.
const RATES_MAX_AGE_US: i64 = 500_000;
/// Rangefinder readings older than this are not used, µs.
const DISTANCE_MAX_AGE_US: i64 = 1_000_000;
/// Highest message rate accepted, Hz.
pub const MAX_RATE_HZ: f64 = 1000.0;
/// Lowest flow message rate accepted, Hz (PX4 rejects integration intervals ≥ 1 s).
pub const MIN_RATE_HZ: f64 = 1.0;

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

/// Component settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ComponentConfig {
    /// System id (the vehicle's), 1..=255.
    pub sysid: u8,
    /// Component id, default 158 (MAV_COMP_ID_PERIPHERAL).
    pub compid: u8,
    /// Default rate of each flow message, Hz.
    pub rate_hz: f64,
    /// Messages enabled at start.
    pub messages: MessageSet,
    /// Yaw of the sensor's x axis from the body's forward axis, degrees, sensor facing down.
    pub mount_yaw_deg: f64,
}

/// Where an outgoing message goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dest {
    /// Every output.
    All,
    /// Only the link (index) a command came from.
    Link(usize),
}

/// One message to send.
#[derive(Clone, Debug, PartialEq)]
pub struct Outgoing {
    /// Destination.
    pub dest: Dest,
    /// Header (our ids, the component's sequence number).
    pub header: MavHeader,
    /// The message.
    pub msg: MavMessage,
}

/// Counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ComponentStats {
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
    fn set_rate(&mut self, rate_hz: Option<f64>, now: TimeUs) {
        self.period_us = rate_hz.map(|r| 1e6 / r);
        self.next = self.period_us.map(|p| now.0 as f64 + p);
    }
    fn due(&self) -> Option<TimeUs> {
        self.next.map(|n| TimeUs(n.ceil() as i64))
    }
    /// Whether it fires at `now`; advances by whole periods (no drift, no bursts
    /// after a stall: missed slots are skipped).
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

/// The component (see the module docs).
pub struct Component {
    cfg: ComponentConfig,
    seq: u8,
    sched: [Schedule; 3],
    /// Start of the OPTICAL_FLOW_RAD integration interval and the angles so far.
    rad_start: Option<TimeUs>,
    integ: (f64, f64),
    last_tick: Option<TimeUs>,
    /// Body flow (x, y) rad/s of the latest estimate, its quality and validity.
    flow: (f64, f64),
    quality: u8,
    valid: bool,
    rates: Option<Rates>,
    distance: Option<(f64, TimeUs)>,
    out: VecDeque<Outgoing>,
    stats: ComponentStats,
}

fn flow_rate(cfg_rate: f64, enabled: bool) -> Option<f64> {
    enabled.then_some(cfg_rate)
}

impl Component {
    /// A component with the given settings (validated by the configuration layer).
    pub fn new(cfg: ComponentConfig) -> Component {
        let m = cfg.messages;
        Component {
            sched: [
                Schedule::new(m.heartbeat.then_some(1.0)),
                Schedule::new(flow_rate(cfg.rate_hz, m.flow)),
                Schedule::new(flow_rate(cfg.rate_hz, m.flow_rad)),
            ],
            cfg,
            seq: 0,
            rad_start: None,
            integ: (0.0, 0.0),
            last_tick: None,
            flow: (0.0, 0.0),
            quality: 0,
            valid: false,
            rates: None,
            distance: None,
            out: VecDeque::new(),
            stats: ComponentStats::default(),
        }
    }

    /// Counters.
    pub fn stats(&self) -> ComponentStats {
        self.stats
    }

    /// Current rate of message `id` (0, 100, 106), Hz, `None` when disabled.
    pub fn rate_hz(&self, id: u32) -> Option<f64> {
        let i = Self::slot(id)?;
        self.sched[i].period_us.map(|p| 1e6 / p)
    }

    fn slot(id: u32) -> Option<usize> {
        match id {
            ID_HEARTBEAT => Some(0),
            ID_OPTICAL_FLOW => Some(1),
            ID_OPTICAL_FLOW_RAD => Some(2),
            _ => None,
        }
    }

    /// Starts the schedule: every enabled message is first due at `now`.
    pub fn start(&mut self, now: TimeUs) {
        for s in self.sched.iter_mut() {
            if s.period_us.is_some() && s.next.is_none() {
                s.next = Some(now.0 as f64);
            }
        }
    }

    /// The earliest time a scheduled message is due (after [`Component::start`]).
    pub fn next_due(&self) -> Option<TimeUs> {
        self.sched.iter().filter_map(Schedule::due).min()
    }

    /// The next message to send, oldest first.
    #[must_use]
    pub fn poll_output(&mut self) -> Option<Outgoing> {
        self.out.pop_front()
    }

    fn push(&mut self, dest: Dest, msg: MavMessage) {
        let header = MavHeader {
            system_id: self.cfg.sysid as u32,
            component_id: self.cfg.compid,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        self.out.push_back(Outgoing { dest, header, msg });
    }

    fn body_rates(&self, now: TimeUs) -> Option<(f64, f64)> {
        self.rates
            .filter(|r| now - r.t <= RATES_MAX_AGE_US && now >= r.t)
            .map(|r| (r.p, r.q))
    }

    fn distance_m(&self, now: TimeUs) -> Option<(f64, i64)> {
        self.distance
            .filter(|d| now - d.1 <= DISTANCE_MAX_AGE_US && now >= d.1)
            .map(|d| (d.0, now - d.1))
    }

    /// Body-frame flow (x, y) in rad/s from the retina's OF (°/s).
    pub fn body_flow(&self, of_dps: f64, rates: Option<(f64, f64)>) -> (f64, f64) {
        let m = of_dps.to_radians();
        let (s, c) = self.cfg.mount_yaw_deg.to_radians().sin_cos();
        // Measured along u = (sin ψ, −cos ψ); the other component along u⊥ = (cos ψ, sin ψ).
        let perp = rates.map_or(0.0, |(p, q)| p * c + q * s);
        (m * s + perp * c, -m * c + perp * s)
    }

    /// Advances time to `now` with the fused estimate for `now`, and queues
    /// every message due.
    pub fn handle_timeout(&mut self, now: TimeUs, est: &Estimate) {
        // Integrate the previous flow over the elapsed interval (rectangle rule
        // on the estimate held since the previous tick).
        if let Some(t0) = self.last_tick
            && now > t0
        {
            let dt = (now - t0) as f64 * 1e-6;
            self.integ.0 += self.flow.0 * dt;
            self.integ.1 += self.flow.1 * dt;
        }
        if self.last_tick.is_none_or(|t| now > t) {
            self.last_tick = Some(now);
        }
        self.valid = est.valid;
        self.quality = if est.valid { est.quality.max(1) } else { 0 };
        self.flow = if est.valid {
            self.body_flow(est.of_dps as f64, self.body_rates(now))
        } else {
            (0.0, 0.0)
        };
        if self.rad_start.is_none() {
            self.rad_start = Some(now);
        }
        if self.sched[0].fire(now) {
            self.send_heartbeat(Dest::All);
        }
        if self.sched[1].fire(now) {
            self.send_flow(now, Dest::All);
        }
        // The first tick only opens the integration interval.
        if self.sched[2].fire(now) && self.rad_start.is_some_and(|s| now > s) {
            self.send_flow_rad(now, Dest::All);
        }
    }

    fn send_heartbeat(&mut self, dest: Dest) {
        let status = if self.valid {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        };
        self.stats.heartbeat_sent += 1;
        self.push(
            dest,
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: status,
                mavlink_version: 3,
            }),
        );
    }

    fn send_flow(&mut self, now: TimeUs, dest: Dest) {
        let rate = self.rate_hz(ID_OPTICAL_FLOW).unwrap_or(self.cfg.rate_hz);
        let (fx, fy) = self.flow;
        // Older ArduPilot reads only flow_x/y and computes rad/s = flow × message
        // period (one message per 200 Hz update): so flow = rad/s × rate.
        let legacy = |f: f64| (f * rate).round().clamp(i16::MIN as f64, i16::MAX as f64) as i16;
        let dist = self.distance_m(now);
        // Translational ground speed (m/s): flow minus the rotational part, times height.
        let (cx, cy) = match (dist, self.body_rates(now)) {
            (Some((h, _)), Some((p, q))) => ((fx - p) * h, (fy - q) * h),
            (Some((h, _)), None) => (fx * h, fy * h),
            _ => (0.0, 0.0),
        };
        self.stats.flow_sent += 1;
        self.push(
            dest,
            MavMessage::OPTICAL_FLOW(OPTICAL_FLOW_DATA {
                time_usec: now.0.max(0) as u64,
                flow_comp_m_x: cx as f32,
                flow_comp_m_y: cy as f32,
                ground_distance: dist.map_or(-1.0, |d| d.0 as f32),
                flow_x: legacy(fx),
                flow_y: legacy(fy),
                sensor_id: 0,
                quality: self.quality,
                flow_rate_x: fx as f32,
                flow_rate_y: fy as f32,
            }),
        );
    }

    fn send_flow_rad(&mut self, now: TimeUs, dest: Dest) {
        let start = self.rad_start.unwrap_or(now);
        let dt_us = (now - start).max(0);
        let (ix, iy) = self.integ;
        self.integ = (0.0, 0.0);
        self.rad_start = Some(now);
        let dist = self.distance_m(now);
        self.stats.flow_rad_sent += 1;
        self.push(
            dest,
            MavMessage::OPTICAL_FLOW_RAD(OPTICAL_FLOW_RAD_DATA {
                time_usec: now.0.max(0) as u64,
                integration_time_us: dt_us.min(u32::MAX as i64) as u32,
                integrated_x: ix as f32,
                integrated_y: iy as f32,
                // We have no gyro of our own: NaN tells PX4 to use its own.
                integrated_xgyro: f32::NAN,
                integrated_ygyro: f32::NAN,
                integrated_zgyro: f32::NAN,
                time_delta_distance_us: dist.map_or(0, |d| d.1.clamp(0, u32::MAX as i64) as u32),
                distance: dist.map_or(-1.0, |d| d.0 as f32),
                temperature: 0,
                sensor_id: 0,
                quality: if dt_us > 0 { self.quality } else { 0 },
            }),
        );
    }

    /// Handles one inbound message that arrived on link `link` at `now`.
    pub fn handle_message(&mut self, now: TimeUs, link: usize, h: &MavHeader, msg: &MavMessage) {
        if h.system_id == self.cfg.sysid as u32 && h.component_id == self.cfg.compid {
            self.stats.ignored += 1; // our own messages echoed back
            return;
        }
        match msg {
            MavMessage::COMMAND_LONG(c) => {
                let for_us = (c.target_system == 0 || c.target_system == self.cfg.sysid)
                    && (c.target_component == 0 || c.target_component == self.cfg.compid);
                if !for_us {
                    self.stats.ignored += 1;
                    return;
                }
                self.stats.commands += 1;
                let result = match c.command {
                    MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                        self.set_interval(now, c.param1, c.param2)
                    }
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
                self.push(
                    Dest::Link(link),
                    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                        command: c.command,
                        result,
                        progress: 0,
                        result_param2: 0,
                        target_system: h.system_id.min(255) as u8,
                        target_component: h.component_id,
                    }),
                );
                if c.command == MavCmd::MAV_CMD_REQUEST_MESSAGE
                    && let Some(id) = self.request(c.param1)
                {
                    match id {
                        ID_HEARTBEAT => self.send_heartbeat(Dest::Link(link)),
                        ID_OPTICAL_FLOW => self.send_flow(now, Dest::Link(link)),
                        // Ends the current integration interval early: the
                        // next scheduled message starts where this one ends,
                        // so the intervals stay contiguous.
                        _ => self.send_flow_rad(now, Dest::Link(link)),
                    }
                }
            }
            MavMessage::ATTITUDE(a) => {
                self.rates = Some(Rates {
                    p: a.rollspeed as f64,
                    q: a.pitchspeed as f64,
                    t: now,
                });
            }
            MavMessage::HIGHRES_IMU(i) => {
                self.rates = Some(Rates {
                    p: i.xgyro as f64,
                    q: i.ygyro as f64,
                    t: now,
                });
            }
            MavMessage::SCALED_IMU(i) => {
                self.rates = Some(Rates {
                    p: i.xgyro as f64 * 1e-3,
                    q: i.ygyro as f64 * 1e-3,
                    t: now,
                });
            }
            MavMessage::DISTANCE_SENSOR(d) => {
                let down = d.orientation == MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270;
                let in_range =
                    d.current_distance >= d.min_distance && d.current_distance <= d.max_distance;
                if down && in_range {
                    self.distance = Some((d.current_distance as f64 * 0.01, now));
                } else {
                    self.stats.ignored += 1;
                }
            }
            _ => self.stats.ignored += 1,
        }
    }

    /// The message id a REQUEST_MESSAGE asks for, if we can send it.
    fn request(&self, p1: f32) -> Option<u32> {
        let id = p1 as u32;
        (p1.is_finite() && p1 >= 0.0 && Self::slot(id).is_some()).then_some(id)
    }

    fn set_interval(&mut self, now: TimeUs, p1: f32, p2: f32) -> MavResult {
        if !(p1.is_finite() && p2.is_finite() && p1 >= 0.0) {
            return MavResult::MAV_RESULT_DENIED;
        }
        let Some(i) = Self::slot(p1 as u32) else {
            return MavResult::MAV_RESULT_DENIED;
        };
        let default = if i == 0 { 1.0 } else { self.cfg.rate_hz };
        let rate = if p2 == -1.0 {
            None
        } else if p2 == 0.0 {
            Some(default)
        } else if p2 > 0.0 {
            let r = 1e6 / p2 as f64;
            let min = if i == 0 { 0.1 } else { MIN_RATE_HZ };
            if !(min..=MAX_RATE_HZ).contains(&r) {
                return MavResult::MAV_RESULT_DENIED;
            }
            Some(r)
        } else {
            return MavResult::MAV_RESULT_DENIED;
        };
        if i == 2 && self.sched[2].period_us.is_none() && rate.is_some() {
            // Re-enabled: a fresh, contiguous integration interval from now.
            self.rad_start = Some(now);
            self.integ = (0.0, 0.0);
        }
        self.sched[i].set_rate(rate, now);
        MavResult::MAV_RESULT_ACCEPTED
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{ATTITUDE_DATA, COMMAND_LONG_DATA};

    fn cfg(yaw: f64) -> ComponentConfig {
        ComponentConfig {
            sysid: 1,
            compid: 158,
            rate_hz: 100.0,
            messages: MessageSet {
                flow: true,
                flow_rad: true,
                heartbeat: true,
            },
            mount_yaw_deg: yaw,
        }
    }

    fn est(of: f32) -> Estimate {
        Estimate {
            of_dps: of,
            quality: 200,
            valid: true,
            n_used: 10,
            ..Default::default()
        }
    }

    /// Runs the component for `secs` of sample time at constant OF.
    fn run(c: &mut Component, from_us: i64, secs: f64, of: f32) -> Vec<Outgoing> {
        let mut out = Vec::new();
        let end = from_us + (secs * 1e6) as i64;
        while let Some(t) = c.next_due().or(Some(TimeUs(from_us))) {
            if t.0 > end {
                break;
            }
            c.handle_timeout(t, &est(of));
            while let Some(o) = c.poll_output() {
                out.push(o);
            }
        }
        out
    }

    #[test]
    fn rates_are_exact_and_rad_intervals_contiguous() {
        let mut c = Component::new(cfg(0.0));
        let out = run(&mut c, 0, 10.0, -57.29578);
        let flows = out
            .iter()
            .filter(|o| matches!(o.msg, MavMessage::OPTICAL_FLOW(_)))
            .count();
        let hb = out
            .iter()
            .filter(|o| matches!(o.msg, MavMessage::HEARTBEAT(_)))
            .count();
        assert_eq!(flows, 1001);
        assert_eq!(hb, 11);
        let mut last_end = None;
        let mut total = 0u64;
        for o in &out {
            if let MavMessage::OPTICAL_FLOW_RAD(r) = &o.msg {
                if let Some(e) = last_end {
                    assert_eq!(r.time_usec - r.integration_time_us as u64, e, "contiguous");
                    assert_eq!(r.integration_time_us, 10_000);
                    // −1 rad/s of retina OF (−57.3 °/s) is +1 rad/s about body y.
                    assert!((r.integrated_y - 0.01).abs() < 1e-6, "{}", r.integrated_y);
                    assert!(r.integrated_x.abs() < 1e-9);
                    assert!(r.integrated_xgyro.is_nan() && r.distance < 0.0 && r.quality == 200);
                }
                total += r.integration_time_us as u64;
                last_end = Some(r.time_usec);
            }
            if let MavMessage::OPTICAL_FLOW(f) = &o.msg {
                assert!((f.flow_rate_y - 1.0).abs() < 1e-5 && f.flow_rate_x.abs() < 1e-6);
                // Older ArduPilot: flow_y × period = rad/s.
                assert_eq!(f.flow_y, 100);
                assert!(f.ground_distance < 0.0);
            }
        }
        assert_eq!(total, 10_000_000);
        // Sequence numbers increase by one per message.
        for w in out.windows(2) {
            assert_eq!(w[1].header.sequence, w[0].header.sequence.wrapping_add(1));
        }
        assert!(
            out.iter()
                .all(|o| o.header.system_id == 1 && o.header.component_id == 158)
        );
    }

    #[test]
    fn sign_rules_for_default_and_rotated_mounts() {
        // Forward flight: ground features move towards −x in the sensor → +Y body flow.
        let c = Component::new(cfg(0.0));
        let (x, y) = c.body_flow(-100.0, None);
        assert!(x.abs() < 1e-12 && y > 0.0);
        // Pure pitch rotation q: the retina sees OF = −q; the body flow equals the gyro.
        let q = 0.5f64;
        let (x, y) = c.body_flow(-q.to_degrees(), Some((0.0, q)));
        assert!((y - q).abs() < 1e-12 && x.abs() < 1e-12);
        // Sensor x along the body's right (yaw 90°): rightward motion moves features
        // towards −x in the sensor → −X body flow.
        let c = Component::new(cfg(90.0));
        let (x, y) = c.body_flow(-100.0, None);
        assert!(x < 0.0 && y.abs() < 1e-12, "{x} {y}");
        // Pure roll rotation p (right wing down) with that mounting: the optical
        // axis tips left, features move right, towards +x in the sensor: OF = +p.
        // The reported flow equals the gyro (p, q), q filled from the rates.
        let (p, q) = (0.3f64, -0.2f64);
        let (x, y) = c.body_flow(p.to_degrees(), Some((p, q)));
        assert!((x - p).abs() < 1e-12 && (y - q).abs() < 1e-12, "{x} {y}");
        // 45°: a pure rotation still reports the gyro.
        let c = Component::new(cfg(45.0));
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let of = (p * s - q * s).to_degrees(); // measured = flow·u, u = (sin ψ, −cos ψ)
        let (x, y) = c.body_flow(of, Some((p, q)));
        assert!((x - p).abs() < 1e-12 && (y - q).abs() < 1e-12, "{x} {y}");
    }

    #[test]
    fn commands_are_acked_and_change_rates() {
        let mut c = Component::new(cfg(0.0));
        let _ = run(&mut c, 0, 1.0, 10.0);
        let gcs = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        let cmd = |command, p1: f32, p2: f32| {
            MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: p1,
                param2: p2,
                command,
                target_system: 1,
                target_component: 158,
                ..Default::default()
            })
        };
        c.handle_message(
            TimeUs(1_000_000),
            2,
            &gcs,
            &cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 100.0, 20_000.0),
        );
        let ack = c.poll_output().unwrap();
        assert_eq!(ack.dest, Dest::Link(2));
        match ack.msg {
            MavMessage::COMMAND_ACK(a) => {
                assert_eq!(a.result, MavResult::MAV_RESULT_ACCEPTED);
                assert_eq!((a.target_system, a.target_component), (255, 190));
            }
            m => panic!("{m:?}"),
        }
        assert_eq!(c.rate_hz(100), Some(50.0));
        let out = run(&mut c, 1_000_000, 2.0, 10.0);
        let flows = out
            .iter()
            .filter(|o| matches!(o.msg, MavMessage::OPTICAL_FLOW(_)))
            .count();
        assert!((100..=101).contains(&flows), "{flows}");
        // −1 disables, 0 restores the default.
        c.handle_message(
            TimeUs(3_000_000),
            0,
            &gcs,
            &cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 106.0, -1.0),
        );
        assert_eq!(c.rate_hz(106), None);
        c.handle_message(
            TimeUs(3_000_000),
            0,
            &gcs,
            &cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 100.0, 0.0),
        );
        assert_eq!(c.rate_hz(100), Some(100.0));
        // Unknown message id: denied; an unsupported command: UNSUPPORTED.
        c.handle_message(
            TimeUs(3_000_000),
            0,
            &gcs,
            &cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 33.0, 0.0),
        );
        c.handle_message(
            TimeUs(3_000_000),
            0,
            &gcs,
            &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0),
        );
        let results: Vec<MavResult> = std::iter::from_fn(|| c.poll_output())
            .filter_map(|o| match o.msg {
                MavMessage::COMMAND_ACK(a) => Some(a.result),
                _ => None,
            })
            .collect();
        assert_eq!(
            results,
            vec![
                MavResult::MAV_RESULT_ACCEPTED,
                MavResult::MAV_RESULT_ACCEPTED,
                MavResult::MAV_RESULT_DENIED,
                MavResult::MAV_RESULT_UNSUPPORTED
            ]
        );
        // REQUEST_MESSAGE: ACK then the message, on that link only.
        c.handle_message(
            TimeUs(3_000_000),
            1,
            &gcs,
            &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 0.0, 0.0),
        );
        let a = c.poll_output().unwrap();
        let m = c.poll_output().unwrap();
        assert!(matches!(a.msg, MavMessage::COMMAND_ACK(_)));
        assert!(matches!(m.msg, MavMessage::HEARTBEAT(_)) && m.dest == Dest::Link(1));
        // Not for us: ignored, no answer.
        let mut other = cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 0.0, 0.0);
        if let MavMessage::COMMAND_LONG(c) = &mut other {
            c.target_component = 1;
        }
        c.handle_message(TimeUs(3_000_000), 1, &gcs, &other);
        assert!(c.poll_output().is_none());
        assert_eq!(c.stats().unsupported, 1);
    }

    #[test]
    fn unmeasured_axis_uses_autopilot_rates_while_fresh() {
        let mut c = Component::new(cfg(0.0));
        let ap = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        let att = MavMessage::ATTITUDE(ATTITUDE_DATA {
            rollspeed: 0.4,
            pitchspeed: 0.0,
            ..Default::default()
        });
        c.handle_message(TimeUs(0), 0, &ap, &att);
        let last_flow = |c: &mut Component, t: i64| {
            c.handle_timeout(TimeUs(t), &est(0.0));
            std::iter::from_fn(|| c.poll_output())
                .filter_map(|o| match o.msg {
                    MavMessage::OPTICAL_FLOW(f) => Some(f),
                    _ => None,
                })
                .last()
        };
        last_flow(&mut c, 0);
        let f = last_flow(&mut c, 10_000).unwrap();
        assert!((f.flow_rate_x - 0.4).abs() < 1e-6);
        // Stale after 0.5 s: back to 0.
        let f = last_flow(&mut c, 700_000).unwrap();
        assert_eq!(f.flow_rate_x, 0.0);
    }

    #[test]
    fn a_downward_rangefinder_fills_distances_for_a_second() {
        use mavlink::dialects::common::DISTANCE_SENSOR_DATA;
        let mut c = Component::new(cfg(0.0));
        let ap = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        let d = |cm: u16, orientation| {
            MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
                min_distance: 10,
                max_distance: 400,
                current_distance: cm,
                orientation,
                ..Default::default()
            })
        };
        // Facing forward, or out of range: not ours to use.
        c.handle_message(
            TimeUs(0),
            0,
            &ap,
            &d(40, MavSensorOrientation::MAV_SENSOR_ROTATION_NONE),
        );
        c.handle_message(
            TimeUs(0),
            0,
            &ap,
            &d(5, MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270),
        );
        c.handle_message(
            TimeUs(0),
            0,
            &ap,
            &d(40, MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270),
        );
        c.start(TimeUs(0));
        let mut at = |t: i64| {
            c.handle_timeout(TimeUs(t), &est(-57.29578));
            std::iter::from_fn(|| c.poll_output()).collect::<Vec<_>>()
        };
        at(0);
        let out = at(10_000);
        for o in &out {
            match &o.msg {
                MavMessage::OPTICAL_FLOW(f) => {
                    assert!((f.ground_distance - 0.4).abs() < 1e-6);
                    // 1 rad/s about Y at 0.4 m, no body rates known: 0.4 m/s forward.
                    assert!((f.flow_comp_m_y - 0.4).abs() < 1e-5 && f.flow_comp_m_x == 0.0);
                }
                MavMessage::OPTICAL_FLOW_RAD(r) => {
                    assert!((r.distance - 0.4).abs() < 1e-6 && r.time_delta_distance_us == 10_000);
                }
                _ => {}
            }
        }
        assert_eq!(out.len(), 2);
        // Stale after 1 s.
        let out = at(1_200_000);
        assert!(out.iter().all(|o| match &o.msg {
            MavMessage::OPTICAL_FLOW(f) => f.ground_distance < 0.0,
            MavMessage::OPTICAL_FLOW_RAD(r) => r.distance < 0.0,
            _ => true,
        }));
    }

    #[test]
    fn invalid_estimates_send_quality_zero() {
        let mut c = Component::new(cfg(0.0));
        let bad = Estimate::default();
        c.handle_timeout(TimeUs(0), &bad);
        c.handle_timeout(TimeUs(10_000), &bad);
        for o in std::iter::from_fn(|| c.poll_output()) {
            match o.msg {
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
