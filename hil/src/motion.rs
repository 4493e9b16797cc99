//! Motion: what makes the image move, as functions of simulated time.
//!
//! Two kinds:
//! - [`OfProfile`]: an OF profile in °/s (signed) for the moving-pattern bench (paper §4), segment by
//!   segment, each segment at its own pattern distance;
//! - [`Flight`]: a downward-looking sensor on a quadrotor (paper §5) with forward speed v, height h and
//!   pitch rate q.
//!
//! ## Flight OF sign (derivation)
//! Body frame FRD (x forward, y right, z down); the sensor looks along +z with its x axis along body x.
//! A direction d seen by the sensor has retina angle θ = atan2(d·x̂, d·ẑ).
//! - Translation: a ground point at nadir, vehicle moving forward at v, height h: d = (x_g − x_v, 0, h),
//!   θ = atan((x_g − x_v)/h), dθ/dt = −v/h at nadir. The image moves towards −x.
//! - Pitch: nose-up rotation by α about body y: x̂ = (cos α, 0, −sin α), ẑ = (sin α, 0, cos α) in the old
//!   frame. The nadir direction (0, 0, 1) then has d·x̂ = −sin α, d·ẑ = cos α, so θ = −α and
//!   dθ/dt = −q. Nose-up pitch also moves the image towards −x (the boresight swings forward, what was
//!   under the sensor falls behind).
//!
//! Hence **OF_x = −(v/h + q)** (rad/s, × 180/π for °/s). This matches `mavlink.md`: the body flow about
//! y is −OF_x = v/h + q, equal to the gyro rate in a pure rotation and positive for forward motion.
//! (The issue text wrote `−(v/h) + q`; the geometry above and the MAVLink rule both give `−q`.)
//! Neglected: the cos² fall-off of translational flow off the boresight, the tilt of the boresight
//! (h / cos α), and the x component of yaw-induced flow (r·y, ≤ 3 °/s on row B at 45 °/s yaw).

use core::f64::consts::PI;

const RAD_TO_DEG: f64 = 180.0 / PI;

/// One segment of an OF profile.
#[derive(Debug, Clone, PartialEq)]
pub enum OfShape {
    /// Constant OF.
    Hold {
        /// OF, °/s.
        of_dps: f64,
    },
    /// Linear ramp (constant OF acceleration).
    Ramp {
        /// OF at the start, °/s.
        from_dps: f64,
        /// OF at the end, °/s.
        to_dps: f64,
    },
    /// Paper Eq. 2: `OF = 180/π · ((Vmax − Vmin)/(2d)·cos(2πft + π) + (Vmax + Vmin)/(2d))`, t from the
    /// segment's start (so it starts at its minimum).
    PatternSine {
        /// Minimum pattern speed, m/s.
        v_min_m_s: f64,
        /// Maximum pattern speed, m/s.
        v_max_m_s: f64,
        /// Frequency f, Hz.
        freq_hz: f64,
    },
}

/// A segment: a shape for a duration at a pattern distance.
#[derive(Debug, Clone, PartialEq)]
pub struct OfSegment {
    /// Duration, s.
    pub duration_s: f64,
    /// Pattern distance d, metres (sets the texture's angular scale, and the OF of `PatternSine`).
    pub distance_m: f64,
    /// The OF over the segment.
    pub shape: OfShape,
}

/// A piecewise OF profile. Past its end it holds the last segment's final OF.
#[derive(Debug, Clone, PartialEq)]
pub struct OfProfile {
    segments: Vec<OfSegment>,
    starts_s: Vec<f64>,
}

impl OfProfile {
    /// Build from segments (at least one, positive durations and distances).
    pub fn new(segments: Vec<OfSegment>) -> Result<Self, String> {
        if segments.is_empty() {
            return Err("an OF profile needs at least one segment".into());
        }
        let mut starts_s = Vec::with_capacity(segments.len());
        let mut t = 0.0;
        for s in &segments {
            if !(s.duration_s > 0.0 && s.distance_m > 0.0) {
                return Err(format!("bad OF segment {s:?}"));
            }
            starts_s.push(t);
            t += s.duration_s;
        }
        Ok(Self { segments, starts_s })
    }

    /// Total duration, s.
    pub fn duration_s(&self) -> f64 {
        self.starts_s.last().copied().unwrap_or(0.0)
            + self.segments.last().map(|s| s.duration_s).unwrap_or(0.0)
    }

    /// The segments.
    pub fn segments(&self) -> &[OfSegment] {
        &self.segments
    }

    fn locate(&self, t_s: f64) -> (usize, f64) {
        let i = self
            .starts_s
            .partition_point(|&s| s <= t_s)
            .saturating_sub(1);
        let seg = &self.segments[i];
        (i, (t_s - self.starts_s[i]).clamp(0.0, seg.duration_s))
    }

    /// OF at time t, °/s, and the segment's distance.
    pub fn at(&self, t_s: f64) -> (f64, f64) {
        let (i, tau) = self.locate(t_s);
        let seg = &self.segments[i];
        let of = match seg.shape {
            OfShape::Hold { of_dps } => of_dps,
            OfShape::Ramp { from_dps, to_dps } => {
                from_dps + (to_dps - from_dps) * tau / seg.duration_s
            }
            OfShape::PatternSine {
                v_min_m_s,
                v_max_m_s,
                freq_hz,
            } => {
                let d = seg.distance_m;
                RAD_TO_DEG
                    * ((v_max_m_s - v_min_m_s) / (2.0 * d)
                        * libm::cos(2.0 * PI * freq_hz * tau + PI)
                        + (v_max_m_s + v_min_m_s) / (2.0 * d))
            }
        };
        (of, seg.distance_m)
    }
}

/// A flight manoeuvre.
#[derive(Debug, Clone, PartialEq)]
pub enum Manoeuvre {
    /// Forward flight along the half circle: speed blends 0 → v, holds, blends v → 0.
    Arc {
        /// Cruise speed, m/s. \[P\] §5.1: 0.5 m/s.
        speed_m_s: f64,
        /// Duration of each speed blend, s. \[D\] 1.5 s in `paper-flight` (peak pitch rate ≈ 6 °/s).
        blend_s: f64,
    },
    /// Straight segment: speed 0 → v_peak → 0 with sin² blends (half the duration each).
    Straight {
        /// Peak speed, m/s. \[P\] §5.1: 1.5 m/s.
        peak_m_s: f64,
    },
    /// Hover with a yaw turn.
    HoverYaw {
        /// Yaw angle turned, degrees. \[P\] §5.2: 90°.
        yaw_deg: f64,
    },
}

/// A manoeuvre for a duration.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightPhase {
    /// Duration, s.
    pub duration_s: f64,
    /// What the vehicle does.
    pub manoeuvre: Manoeuvre,
}

/// Flight parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightConfig {
    /// Height above ground, m. \[P\] §5.1: 0.4 m.
    pub height_m: f64,
    /// Gravity, m/s² (pitch needed for an acceleration a is −a/g, nose-down to accelerate).
    pub gravity_m_s2: f64,
    /// Attitude-control pitch oscillation: (amplitude °, frequency Hz) pairs. \[D\] (1.5°, 1.3 Hz) and
    /// (0.3°, 3.7 Hz), ±19 °/s of pitch rate: the paper (§5.2) attributes the OF oscillations on the
    /// arcs to them.
    pub pitch_oscillations: Vec<(f64, f64)>,
}

impl Default for FlightConfig {
    fn default() -> Self {
        Self {
            height_m: 0.4,
            gravity_m_s2: 9.81,
            pitch_oscillations: vec![(1.5, 1.3), (0.3, 3.7)],
        }
    }
}

/// Kinematic state of the vehicle at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightState {
    /// Forward speed, m/s.
    pub speed_m_s: f64,
    /// Forward acceleration, m/s².
    pub accel_m_s2: f64,
    /// Pitch rate (nose-up positive), rad/s.
    pub pitch_rate_rad_s: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate_rad_s: f64,
    /// Phase label.
    pub phase: &'static str,
}

/// A flight: phases one after another; past the end it hovers.
#[derive(Debug, Clone, PartialEq)]
pub struct Flight {
    cfg: FlightConfig,
    phases: Vec<FlightPhase>,
    starts_s: Vec<f64>,
}

/// sin² blend from 0 to 1 over [0, T]: value, first and second derivative.
fn blend(tau: f64, t: f64) -> (f64, f64, f64) {
    let x = (tau / t).clamp(0.0, 1.0);
    let s = libm::sin(PI * x / 2.0);
    (
        s * s,
        PI / (2.0 * t) * libm::sin(PI * x),
        PI * PI / (2.0 * t * t) * libm::cos(PI * x),
    )
}

impl Flight {
    /// Build a flight.
    pub fn new(cfg: FlightConfig, phases: Vec<FlightPhase>) -> Result<Self, String> {
        if !(cfg.height_m > 0.0 && cfg.gravity_m_s2 > 0.0) || phases.is_empty() {
            return Err("a flight needs height > 0, g > 0 and at least one phase".into());
        }
        let mut starts_s = Vec::new();
        let mut t = 0.0;
        for p in &phases {
            let ok = p.duration_s > 0.0
                && match p.manoeuvre {
                    Manoeuvre::Arc { blend_s, .. } => {
                        blend_s > 0.0 && 2.0 * blend_s <= p.duration_s
                    }
                    _ => true,
                };
            if !ok {
                return Err(format!("bad flight phase {p:?}"));
            }
            starts_s.push(t);
            t += p.duration_s;
        }
        Ok(Self {
            cfg,
            phases,
            starts_s,
        })
    }

    /// Total duration, s.
    pub fn duration_s(&self) -> f64 {
        self.starts_s.last().copied().unwrap_or(0.0)
            + self.phases.last().map(|p| p.duration_s).unwrap_or(0.0)
    }

    /// Height, m.
    pub fn height_m(&self) -> f64 {
        self.cfg.height_m
    }

    /// Start time and phase at time t.
    pub fn phase_at(&self, t_s: f64) -> Option<(f64, &FlightPhase)> {
        if t_s >= self.duration_s() {
            return None;
        }
        let i = self
            .starts_s
            .partition_point(|&s| s <= t_s)
            .saturating_sub(1);
        Some((self.starts_s[i], &self.phases[i]))
    }

    /// Vehicle state at time t.
    pub fn state(&self, t_s: f64) -> FlightState {
        let (mut v, mut a, mut jerk, mut r, mut phase) = (0.0, 0.0, 0.0, 0.0, "hover");
        if let Some((t0, p)) = self.phase_at(t_s) {
            let tau = t_s - t0;
            let dur = p.duration_s;
            match p.manoeuvre {
                Manoeuvre::Arc { speed_m_s, blend_s } => {
                    phase = "arc";
                    let (b, db, ddb) = if tau < blend_s {
                        blend(tau, blend_s)
                    } else if tau > dur - blend_s {
                        let (b, db, ddb) = blend(dur - tau, blend_s);
                        (b, -db, ddb)
                    } else {
                        (1.0, 0.0, 0.0)
                    };
                    (v, a, jerk) = (speed_m_s * b, speed_m_s * db, speed_m_s * ddb);
                }
                Manoeuvre::Straight { peak_m_s } => {
                    phase = "straight";
                    let half = dur / 2.0;
                    let (b, db, ddb) = if tau < half {
                        blend(tau, half)
                    } else {
                        let (b, db, ddb) = blend(dur - tau, half);
                        (b, -db, ddb)
                    };
                    (v, a, jerk) = (peak_m_s * b, peak_m_s * db, peak_m_s * ddb);
                }
                Manoeuvre::HoverYaw { yaw_deg } => {
                    phase = "hover-yaw";
                    let (_, db, _) = blend(tau, dur);
                    r = yaw_deg.to_radians() * db;
                }
            }
        }
        // Pitch θ = −a/g (nose-down to accelerate) plus attitude-control oscillations.
        let mut q = -jerk / self.cfg.gravity_m_s2;
        for &(amp_deg, f_hz) in &self.cfg.pitch_oscillations {
            q += amp_deg.to_radians() * 2.0 * PI * f_hz * libm::cos(2.0 * PI * f_hz * t_s);
        }
        FlightState {
            speed_m_s: v,
            accel_m_s2: a,
            pitch_rate_rad_s: q,
            yaw_rate_rad_s: r,
            phase,
        }
    }

    /// Retina OF for a state: `OF_x = −(v/h + q)` (see the module doc), °/s.
    pub fn of_dps(&self, s: &FlightState) -> f64 {
        -(s.speed_m_s / self.cfg.height_m + s.pitch_rate_rad_s) * RAD_TO_DEG
    }
}

/// What moves the image.
#[derive(Debug, Clone, PartialEq)]
pub enum Motion {
    /// Moving-pattern bench.
    Pattern(OfProfile),
    /// Downward sensor on a flying vehicle.
    Flight(Flight),
}

/// Motion quantities at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionState {
    /// Retina OF, °/s.
    pub of_dps: f64,
    /// Viewing distance, m.
    pub distance_m: f64,
    /// Phase label.
    pub phase: &'static str,
    /// Flight state, for flights.
    pub flight: Option<FlightState>,
}

impl Motion {
    /// Natural duration, s.
    pub fn duration_s(&self) -> f64 {
        match self {
            Motion::Pattern(p) => p.duration_s(),
            Motion::Flight(f) => f.duration_s(),
        }
    }

    /// State at time t.
    pub fn state(&self, t_s: f64) -> MotionState {
        match self {
            Motion::Pattern(p) => {
                let (of_dps, distance_m) = p.at(t_s);
                MotionState {
                    of_dps,
                    distance_m,
                    phase: "pattern",
                    flight: None,
                }
            }
            Motion::Flight(f) => {
                let s = f.state(t_s);
                MotionState {
                    of_dps: f.of_dps(&s),
                    distance_m: f.height_m(),
                    phase: s.phase,
                    flight: Some(s),
                }
            }
        }
    }

    /// All viewing distances the motion uses (deduplicated, in order of first use).
    pub fn distances_m(&self) -> Vec<f64> {
        let mut out: Vec<f64> = Vec::new();
        let all: Vec<f64> = match self {
            Motion::Pattern(p) => p.segments().iter().map(|s| s.distance_m).collect(),
            Motion::Flight(f) => vec![f.height_m()],
        };
        for d in all {
            if !out.contains(&d) {
                out.push(d);
            }
        }
        out
    }

    /// Image displacement at `t_s` by trapezoidal integration of the OF with steps ≤ `step_s`
    /// (used at build time, e.g. to place light bands on the ground).
    pub fn displacement_deg(&self, t_s: f64, step_s: f64) -> f64 {
        let n = (t_s / step_s).ceil().max(1.0) as usize;
        let h = t_s / n as f64;
        let mut s = 0.0;
        let mut prev = self.state(0.0).of_dps;
        for i in 1..=n {
            let of = self.state(i as f64 * h).of_dps;
            s += 0.5 * (prev + of) * h;
            prev = of;
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq2_sine_spans_25_to_175() {
        let p = OfProfile::new(vec![OfSegment {
            duration_s: 5.0,
            distance_m: 0.4,
            shape: OfShape::PatternSine {
                v_min_m_s: 0.18,
                v_max_m_s: 1.22,
                freq_hz: 0.2,
            },
        }])
        .unwrap();
        let (min, _) = p.at(0.0);
        let (max, _) = p.at(2.5);
        assert!((min - 25.78).abs() < 0.01, "{min}");
        assert!((max - 174.76).abs() < 0.01, "{max}");
    }

    #[test]
    fn forward_flight_and_nose_up_pitch_both_give_negative_retina_of() {
        let f = Flight::new(
            FlightConfig {
                pitch_oscillations: vec![],
                ..FlightConfig::default()
            },
            vec![FlightPhase {
                duration_s: 10.0,
                manoeuvre: Manoeuvre::Arc {
                    speed_m_s: 0.5,
                    blend_s: 0.5,
                },
            }],
        )
        .unwrap();
        let s = f.state(5.0);
        // 0.5 m/s at 0.4 m: 1.25 rad/s = 71.6 °/s, towards −x.
        assert!((f.of_dps(&s) + 71.62).abs() < 0.01);
        let pitch_up = FlightState {
            speed_m_s: 0.0,
            pitch_rate_rad_s: 0.1,
            ..s
        };
        assert!((f.of_dps(&pitch_up) + 0.1f64.to_degrees()).abs() < 1e-9);
    }

    #[test]
    fn straight_segment_peaks_at_215_dps_and_its_pitch_is_the_derivative_of_minus_a_over_g() {
        let cfg = FlightConfig {
            pitch_oscillations: vec![],
            ..FlightConfig::default()
        };
        let f = Flight::new(
            cfg,
            vec![FlightPhase {
                duration_s: 3.0,
                manoeuvre: Manoeuvre::Straight { peak_m_s: 1.5 },
            }],
        )
        .unwrap();
        let mid = f.state(1.5);
        assert!((mid.speed_m_s - 1.5).abs() < 1e-9);
        assert!((-mid.speed_m_s / 0.4 * RAD_TO_DEG + 214.86).abs() < 0.01);
        // q = d/dt(−a/g): numerical derivative check.
        let t = 0.7;
        let h = 1e-5;
        let num = -(f.state(t + h).accel_m_s2 - f.state(t - h).accel_m_s2) / (2.0 * h) / 9.81;
        assert!((f.state(t).pitch_rate_rad_s - num).abs() < 1e-5);
        // And a = dv/dt.
        let num_a = (f.state(t + h).speed_m_s - f.state(t - h).speed_m_s) / (2.0 * h);
        assert!((f.state(t).accel_m_s2 - num_a).abs() < 1e-5);
    }
}
