//! Scripted vehicle trajectories: a pose at any time, for the rig scenarios (`hover`, `square`, …).
//!
//! A trajectory is a horizontal path at a constant height and heading, flown like a multicopter
//! flies: the attitude tilts the thrust to give the path's acceleration (pitch = atan2(−a_fwd, g),
//! roll = asin(a_right/|a − g|)), plus small attitude-control oscillations ("wobble"). Positions,
//! velocities and accelerations are analytic; the body rates come from central differences of the
//! attitude (step 0.1 ms; the paths are smooth, the error is below 1e-6 rad/s) through the ZYX
//! kinematics `p = φ̇ − ψ̇ sin θ`, `q = θ̇ cos φ + ψ̇ cos θ sin φ`, `r = −θ̇ sin φ + ψ̇ cos θ cos φ`.
//!
//! Moves start and stop with smooth speed blends (continuous acceleration and jerk, so the attitude
//! and the body rates are continuous too). Past its end a trajectory holds its last position.

use core::f64::consts::TAU;

use crate::pose::{Pose, wrap_pi};

/// A 1-D move over `length_m`: a smooth blend from rest to `cruise_m_s` over `blend_s` (speed
/// `v·(10x³ − 15x⁴ + 6x⁵)`, peak acceleration 1.875·v/T: the acceleration *and* the jerk are zero at
/// both ends, so the tilt and the body rates are continuous), cruise, blend back to rest. Each blend
/// covers v·T/2. When the length is too short to reach the cruise speed the peak is lowered.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Move {
    length_m: f64,
    cruise_m_s: f64,
    blend_s: f64,
}

impl Move {
    fn new(length_m: f64, cruise_m_s: f64, blend_s: f64) -> Self {
        // The two blends cover cruise·blend together.
        let cruise_m_s = cruise_m_s.min(length_m / blend_s);
        Self {
            length_m,
            cruise_m_s,
            blend_s,
        }
    }

    fn duration_s(&self) -> f64 {
        if self.cruise_m_s <= 0.0 {
            return 0.0;
        }
        self.length_m / self.cruise_m_s + self.blend_s
    }

    /// (distance, speed, acceleration, phase) at τ s into the move.
    fn at(&self, tau: f64) -> (f64, f64, f64, &'static str) {
        let (v, t, d) = (self.cruise_m_s, self.blend_s, self.duration_s());
        let tau = tau.clamp(0.0, d);
        // Speed v·(10x³ − 15x⁴ + 6x⁵), x = τ/T: acceleration and jerk vanish at both ends.
        let blend = |tau: f64| {
            let x = tau / t;
            let (x2, x3) = (x * x, x * x * x);
            (
                v * t * x2 * x2 * (2.5 - 3.0 * x + x2),
                v * x3 * (10.0 - 15.0 * x + 6.0 * x2),
                v / t * 30.0 * x2 * (1.0 - x) * (1.0 - x),
            )
        };
        if tau < t {
            let (s, ds, dds) = blend(tau);
            (s, ds, dds, "accel")
        } else if tau > d - t {
            let (s, ds, dds) = blend(d - tau);
            (self.length_m - s, ds, -dds, "decel")
        } else {
            (v * t / 2.0 + v * (tau - t), v, 0.0, "cruise")
        }
    }
}

/// The horizontal path, starting at the origin (north 0, east 0).
#[derive(Debug, Clone, PartialEq)]
pub enum Path {
    /// Station keeping with a slow drift: `(A_n sin 2πf_n t, A_e sin 2πf_e t)`.
    Hover {
        /// Drift amplitudes (north, east), m.
        amplitude_m: (f64, f64),
        /// Drift frequencies (north, east), Hz.
        freq_hz: (f64, f64),
        /// Duration, s.
        duration_s: f64,
    },
    /// Straight legs through waypoints (the origin first), stopping at each.
    Legs {
        /// Waypoints after the origin, (north, east) m.
        waypoints: Vec<(f64, f64)>,
        /// Cruise speed, m/s.
        cruise_m_s: f64,
        /// Duration of each speed blend, s.
        blend_s: f64,
        /// Stop at each waypoint, s.
        dwell_s: f64,
    },
    /// A circle through the origin (centre `radius` south of it), flown clockwise seen from above
    /// (north → east), with the heading fixed: the motion turns through every body direction.
    Circle {
        /// Radius, m.
        radius_m: f64,
        /// Cruise speed, m/s.
        speed_m_s: f64,
        /// Number of laps.
        laps: f64,
        /// Duration of the speed blends at start and end, s.
        blend_s: f64,
    },
}

/// Horizontal kinematics at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Horizontal {
    pos: (f64, f64),
    vel: (f64, f64),
    acc: (f64, f64),
    phase: &'static str,
}

impl Path {
    fn duration_s(&self) -> f64 {
        match self {
            Path::Hover { duration_s, .. } => *duration_s,
            Path::Legs {
                waypoints,
                cruise_m_s,
                blend_s,
                dwell_s,
            } => legs(waypoints)
                .map(|(_, _, l)| Move::new(l, *cruise_m_s, *blend_s).duration_s() + dwell_s)
                .sum(),
            Path::Circle {
                radius_m,
                speed_m_s,
                laps,
                blend_s,
            } => Move::new(laps * TAU * radius_m, *speed_m_s, *blend_s).duration_s(),
        }
    }

    fn at(&self, tau: f64) -> Horizontal {
        match self {
            Path::Hover {
                amplitude_m: (an, ae),
                freq_hz: (fnn, fe),
                ..
            } => {
                let (wn, we) = (TAU * fnn, TAU * fe);
                let (sn, cn) = libm::sincos(wn * tau);
                let (se, ce) = libm::sincos(we * tau);
                Horizontal {
                    pos: (an * sn, ae * se),
                    vel: (an * wn * cn, ae * we * ce),
                    acc: (-an * wn * wn * sn, -ae * we * we * se),
                    phase: "hover",
                }
            }
            Path::Legs {
                waypoints,
                cruise_m_s,
                blend_s,
                dwell_s,
            } => {
                let mut t0 = 0.0;
                let mut at = (0.0, 0.0);
                for (from, to, l) in legs(waypoints) {
                    let mv = Move::new(l, *cruise_m_s, *blend_s);
                    let d = mv.duration_s();
                    if tau < t0 + d {
                        let (s, ds, dds, phase) = mv.at(tau - t0);
                        let u = ((to.0 - from.0) / l, (to.1 - from.1) / l);
                        return Horizontal {
                            pos: (from.0 + s * u.0, from.1 + s * u.1),
                            vel: (ds * u.0, ds * u.1),
                            acc: (dds * u.0, dds * u.1),
                            phase,
                        };
                    }
                    at = to;
                    if tau < t0 + d + dwell_s {
                        break;
                    }
                    t0 += d + dwell_s;
                }
                // Stopped at a waypoint (or past the end, at the last one).
                Horizontal {
                    pos: at,
                    vel: (0.0, 0.0),
                    acc: (0.0, 0.0),
                    phase: "stop",
                }
            }
            Path::Circle {
                radius_m,
                speed_m_s,
                laps,
                blend_s,
            } => {
                let r = *radius_m;
                let mv = Move::new(laps * TAU * r, *speed_m_s, *blend_s);
                let (s, ds, dds, phase) = mv.at(tau);
                let th = s / r;
                let (st, ct) = libm::sincos(th);
                Horizontal {
                    pos: (-r + r * ct, r * st),
                    vel: (-ds * st, ds * ct),
                    acc: (-dds * st - ds * ds / r * ct, dds * ct - ds * ds / r * st),
                    phase: if phase == "cruise" { "circle" } else { phase },
                }
            }
        }
    }

    fn validate(&self) -> Result<(), String> {
        let pos = |x: f64| x.is_finite() && x > 0.0;
        let ok = match self {
            Path::Hover {
                amplitude_m,
                freq_hz,
                duration_s,
            } => {
                pos(*duration_s)
                    && [amplitude_m.0, amplitude_m.1, freq_hz.0, freq_hz.1]
                        .iter()
                        .all(|x| x.is_finite() && *x >= 0.0)
            }
            Path::Legs {
                waypoints,
                cruise_m_s,
                blend_s,
                dwell_s,
            } => {
                !waypoints.is_empty()
                    && pos(*cruise_m_s)
                    && pos(*blend_s)
                    && dwell_s.is_finite()
                    && *dwell_s >= 0.0
                    && legs(waypoints).all(|(_, _, l)| pos(l))
            }
            Path::Circle {
                radius_m,
                speed_m_s,
                laps,
                blend_s,
            } => pos(*radius_m) && pos(*speed_m_s) && pos(*laps) && pos(*blend_s),
        };
        if ok {
            Ok(())
        } else {
            Err(format!(
                "bad path {self:?} (positive sizes, speeds and durations, distinct waypoints)"
            ))
        }
    }
}

/// The legs (from, to, length) of a waypoint list that starts at the origin.
fn legs(waypoints: &[(f64, f64)]) -> impl Iterator<Item = ((f64, f64), (f64, f64), f64)> + '_ {
    core::iter::once((0.0, 0.0))
        .chain(waypoints.iter().copied())
        .zip(waypoints.iter().copied())
        .map(|(a, b)| (a, b, libm::hypot(b.0 - a.0, b.1 - a.1)))
}

/// Attitude-control oscillations: `(amplitude °, frequency Hz)` pairs per axis, `a·sin(2πft)`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Wobble {
    /// Roll oscillations.
    pub roll: Vec<(f64, f64)>,
    /// Pitch oscillations.
    pub pitch: Vec<(f64, f64)>,
    /// Yaw oscillations.
    pub yaw: Vec<(f64, f64)>,
}

impl Wobble {
    /// \[D\] A few °/s on each axis, like a small multicopter holding its attitude: roll 0.25° at
    /// 1.1 Hz + 0.08° at 3.3 Hz, pitch 0.25° at 1.3 Hz + 0.08° at 3.7 Hz (≈ 1.7–2 °/s each term), yaw
    /// 0.5° at 0.3 Hz (0.9 °/s).
    pub fn small() -> Self {
        Self {
            roll: vec![(0.25, 1.1), (0.08, 3.3)],
            pitch: vec![(0.25, 1.3), (0.08, 3.7)],
            yaw: vec![(0.5, 0.3)],
        }
    }

    fn sum(terms: &[(f64, f64)], t: f64) -> f64 {
        terms
            .iter()
            .map(|&(a, f)| a.to_radians() * libm::sin(TAU * f * t))
            .sum()
    }
}

/// A scripted flight: a path at a height and heading, with wobble.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The horizontal path.
    pub path: Path,
    /// Height above the ground, m.
    pub height_m: f64,
    /// Heading (yaw), degrees from north.
    pub heading_deg: f64,
    /// Hover at the origin before the path starts, s.
    pub hold_s: f64,
    /// Attitude oscillations.
    pub wobble: Wobble,
    /// Gravity, m/s².
    pub gravity_m_s2: f64,
}

/// Step of the central differences giving the body rates, s.
const RATE_STEP_S: f64 = 1e-4;

impl Trajectory {
    /// A trajectory with 9.81 m/s² gravity.
    pub fn new(
        path: Path,
        height_m: f64,
        heading_deg: f64,
        hold_s: f64,
        wobble: Wobble,
    ) -> Result<Self, String> {
        let t = Self {
            path,
            height_m,
            heading_deg,
            hold_s,
            wobble,
            gravity_m_s2: 9.81,
        };
        t.validate()?;
        Ok(t)
    }

    /// Checks the values.
    pub fn validate(&self) -> Result<(), String> {
        self.path.validate()?;
        let w = &self.wobble;
        if !(self.height_m.is_finite()
            && self.height_m > 0.0
            && self.heading_deg.is_finite()
            && self.hold_s.is_finite()
            && self.hold_s >= 0.0
            && self.gravity_m_s2 > 0.0
            && w.roll
                .iter()
                .chain(&w.pitch)
                .chain(&w.yaw)
                .all(|(a, f)| a.is_finite() && f.is_finite()))
        {
            return Err(format!(
                "bad trajectory (height > 0, finite heading, hold ≥ 0, finite wobble): {self:?}"
            ));
        }
        Ok(())
    }

    /// Total duration (hold + path), s.
    pub fn duration_s(&self) -> f64 {
        self.hold_s + self.path.duration_s()
    }

    fn horizontal(&self, t_s: f64) -> Horizontal {
        let tau = t_s - self.hold_s;
        if tau < 0.0 {
            let mut h = self.path.at(0.0);
            h.phase = "hold";
            return h;
        }
        let mut h = self.path.at(tau);
        if tau >= self.path.duration_s() && !matches!(self.path, Path::Hover { .. }) {
            h.phase = "hold";
        }
        h
    }

    /// (roll, pitch, yaw) at t, rad.
    fn attitude(&self, t_s: f64) -> (f64, f64, f64) {
        let h = self.horizontal(t_s);
        let (s, c) = libm::sincos(self.heading_deg.to_radians());
        let a_fwd = c * h.acc.0 + s * h.acc.1;
        let a_right = -s * h.acc.0 + c * h.acc.1;
        let g = self.gravity_m_s2;
        let f = libm::sqrt(a_fwd * a_fwd + a_right * a_right + g * g);
        let w = &self.wobble;
        (
            libm::asin(a_right / f) + Wobble::sum(&w.roll, t_s),
            libm::atan2(-a_fwd, g) + Wobble::sum(&w.pitch, t_s),
            wrap_pi(self.heading_deg.to_radians() + Wobble::sum(&w.yaw, t_s)),
        )
    }

    /// Phase label at t: `hold`, `hover`, `accel`, `cruise`, `decel`, `stop` or `circle`.
    pub fn phase(&self, t_s: f64) -> &'static str {
        self.horizontal(t_s).phase
    }

    /// The pose at t.
    pub fn pose(&self, t_s: f64) -> Pose {
        let h = self.horizontal(t_s);
        let (roll, pitch, yaw) = self.attitude(t_s);
        let (r0, p0, y0) = self.attitude(t_s - RATE_STEP_S);
        let (r1, p1, y1) = self.attitude(t_s + RATE_STEP_S);
        let k = 1.0 / (2.0 * RATE_STEP_S);
        let (dphi, dth, dpsi) = ((r1 - r0) * k, (p1 - p0) * k, wrap_pi(y1 - y0) * k);
        let (sf, cf) = libm::sincos(roll);
        let (st, ct) = libm::sincos(pitch);
        Pose {
            t_s,
            north_m: h.pos.0,
            east_m: h.pos.1,
            height_m: self.height_m,
            roll,
            pitch,
            yaw,
            p: dphi - dpsi * st,
            q: dth * cf + dpsi * ct * sf,
            r: -dth * sf + dpsi * ct * cf,
            vel_n: h.vel.0,
            vel_e: h.vel.1,
            vel_d: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f64::consts::PI;

    fn straight(cruise: f64) -> Trajectory {
        Trajectory::new(
            Path::Legs {
                waypoints: vec![(4.0, 0.0)],
                cruise_m_s: cruise,
                blend_s: 1.0,
                dwell_s: 0.0,
            },
            1.5,
            0.0,
            0.5,
            Wobble::default(),
        )
        .unwrap()
    }

    #[test]
    fn moves_reach_their_cruise_and_their_end_with_consistent_derivatives() {
        let tr = straight(1.0);
        // 4 m at 1 m/s with 1-s blends (0.5 m each): 5 s, plus the 0.5-s hold.
        assert!((tr.duration_s() - 5.5).abs() < 1e-12);
        assert_eq!(tr.phase(0.2), "hold");
        assert_eq!(tr.phase(1.0), "accel");
        assert_eq!(tr.phase(3.0), "cruise");
        assert_eq!(tr.phase(5.2), "decel");
        assert_eq!(tr.phase(6.0), "hold");
        let mid = tr.pose(3.0);
        assert!((mid.vel_n - 1.0).abs() < 1e-12 && mid.vel_e == 0.0);
        assert!((tr.pose(10.0).north_m - 4.0).abs() < 1e-9);
        // Velocity = d(position)/dt, acceleration tilts the vehicle nose down.
        for t in [0.7, 1.1, 2.0, 4.9, 5.3] {
            let h = 1e-5;
            let num = (tr.pose(t + h).north_m - tr.pose(t - h).north_m) / (2.0 * h);
            assert!((tr.pose(t).vel_n - num).abs() < 1e-6, "t {t}");
        }
        assert!(tr.pose(0.9).pitch < 0.0 && tr.pose(5.1).pitch > 0.0);
        // Pitch rate = d(pitch)/dt with no roll or yaw.
        let t = 1.2;
        let h = 1e-4;
        let num = (tr.pose(t + h).pitch - tr.pose(t - h).pitch) / (2.0 * h);
        assert!((tr.pose(t).q - num).abs() < 1e-5);
        assert!(tr.pose(t).p.abs() < 1e-9 && tr.pose(t).r.abs() < 1e-9);
    }

    #[test]
    fn a_short_leg_lowers_the_peak_speed_and_legs_stop_at_waypoints() {
        let tr = straight(10.0);
        // 4 m with 1-s blends: at most 4 m/s.
        let peak = (0..600)
            .map(|i| tr.pose(i as f64 * 0.01).vel_n)
            .fold(0.0, f64::max);
        assert!((peak - 4.0).abs() < 1e-3, "{peak}");
        let sq = Trajectory::new(
            Path::Legs {
                waypoints: vec![(2.0, 0.0), (2.0, 2.0)],
                cruise_m_s: 1.0,
                blend_s: 0.5,
                dwell_s: 0.5,
            },
            1.5,
            0.0,
            0.0,
            Wobble::default(),
        )
        .unwrap();
        // Leg 1: 2.5 s, dwell to 3.0 s at (2, 0), then east.
        assert_eq!(sq.phase(2.7), "stop");
        let p = sq.pose(2.7);
        assert!((p.north_m - 2.0).abs() < 1e-12 && p.east_m.abs() < 1e-12 && p.vel_n == 0.0);
        assert!(sq.pose(4.0).vel_e > 0.9);
        let end = sq.pose(100.0);
        assert!((end.north_m - 2.0).abs() < 1e-9 && (end.east_m - 2.0).abs() < 1e-9);
    }

    #[test]
    fn circle_turns_through_every_direction_at_constant_speed_with_the_heading_fixed() {
        let tr = Trajectory::new(
            Path::Circle {
                radius_m: 1.5,
                speed_m_s: 0.8,
                laps: 1.0,
                blend_s: 1.0,
            },
            1.5,
            0.0,
            0.0,
            Wobble::default(),
        )
        .unwrap();
        let mut dirs = Vec::new();
        for i in 0..100 {
            let t = 1.0 + i as f64 * (tr.duration_s() - 2.0) / 100.0;
            let p = tr.pose(t);
            let speed = p.vel_n.hypot(p.vel_e);
            assert!((speed - 0.8).abs() < 1e-9, "t {t}: {speed}");
            let r = (p.north_m + 1.5).hypot(p.east_m);
            assert!((r - 1.5).abs() < 1e-9);
            assert!(p.yaw.abs() < 1e-12);
            // Centripetal 0.43 m/s²: the tilt is asin(0.427/|f|) ≈ 2.5° towards the centre.
            let tilt = p.roll.hypot(p.pitch).to_degrees();
            assert!((tilt - 2.49).abs() < 0.05, "tilt {tilt}");
            dirs.push(p.vel_e.atan2(p.vel_n));
        }
        for q in 0..4 {
            let centre = -PI + (q as f64 + 0.5) * PI / 2.0;
            assert!(
                dirs.iter().any(|d| wrap_pi(d - centre).abs() < 0.3),
                "no motion towards {centre}"
            );
        }
    }

    #[test]
    fn wobble_rates_are_the_derivatives_of_the_angles() {
        let tr = Trajectory::new(
            Path::Hover {
                amplitude_m: (0.0, 0.0),
                freq_hz: (0.0, 0.0),
                duration_s: 10.0,
            },
            1.5,
            30.0,
            0.0,
            Wobble {
                roll: vec![(1.0, 1.0)],
                ..Wobble::default()
            },
        )
        .unwrap();
        // Roll = 1°·sin(2πt): p = 2π·1° cos(2πt) at small angles.
        let p = tr.pose(0.0);
        assert!((p.p - TAU * 1f64.to_radians()).abs() < 1e-6);
        assert!((p.yaw - 30f64.to_radians()).abs() < 1e-12);
        assert!(p.q.abs() < 1e-9 && p.r.abs() < 1e-9);
        assert!(
            Trajectory::new(
                Path::Circle {
                    radius_m: -1.0,
                    speed_m_s: 1.0,
                    laps: 1.0,
                    blend_s: 1.0
                },
                1.5,
                0.0,
                0.0,
                Wobble::default()
            )
            .is_err()
        );
    }
}
