//! The vehicle's pose, and a track of timestamped poses pushed from outside.
//!
//! Conventions are MAVLink's (`spec/two-axis.md`): the world frame is NED (north, east, down) over a
//! flat ground at down = 0, the body frame FRD (x forward, y right, z down), the attitude ZYX Euler
//! angles (yaw ψ, then pitch θ, then roll φ): `v_world = Rz(ψ)·Ry(θ)·Rx(φ)·v_body`. Body rates p, q, r
//! are right-handed about body x, y, z (what a gyro reads).
//!
//! [`PoseTrack`] exists for the closed loop: a SITL reports its state at ≥ 50 Hz while the retinas are
//! sampled at 1 kHz, so the renderer asks for the pose at any instant between two reports.

use std::collections::VecDeque;

use core::f64::consts::{PI, TAU};

/// A 3×3 matrix, row-major: `m[row][col]`.
pub type Mat3 = [[f64; 3]; 3];

/// `m · v`.
#[inline]
pub fn mat_vec(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

/// `mᵀ · v` (the inverse rotation).
#[inline]
pub fn mat_t_vec(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

/// An angle wrapped to (−π, π].
pub fn wrap_pi(a: f64) -> f64 {
    let w = a - TAU * libm::floor((a + PI) / TAU);
    // floor maps exactly −π to −π; keep the half-open interval (−π, π].
    if w <= -PI { w + TAU } else { w }
}

/// The vehicle's state at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// Time, s (the clock of whoever produces the poses; the retina samples carry it).
    pub t_s: f64,
    /// Position north of the world origin, m.
    pub north_m: f64,
    /// Position east of the world origin, m.
    pub east_m: f64,
    /// Height of the retinas above the flat ground, m (> 0).
    pub height_m: f64,
    /// Roll φ, rad (right wing down positive).
    pub roll: f64,
    /// Pitch θ, rad (nose up positive).
    pub pitch: f64,
    /// Yaw ψ, rad (heading from north towards east).
    pub yaw: f64,
    /// Body roll rate, rad/s (about body x).
    pub p: f64,
    /// Body pitch rate, rad/s (about body y).
    pub q: f64,
    /// Body yaw rate, rad/s (about body z, down).
    pub r: f64,
    /// Velocity north, m/s.
    pub vel_n: f64,
    /// Velocity east, m/s.
    pub vel_e: f64,
    /// Velocity down, m/s.
    pub vel_d: f64,
}

/// Errors of poses and pose tracks.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseError {
    /// A field is NaN or infinite.
    #[error("pose at t = {t_s} s: {field} is not a finite number")]
    NotFinite {
        /// The pose's time (may itself be the bad field).
        t_s: f64,
        /// Which field.
        field: &'static str,
    },
    /// The height is not above the ground.
    #[error("pose at t = {t_s} s: height {height_m} m is not above the ground (must be > 0)")]
    BelowGround {
        /// The pose's time.
        t_s: f64,
        /// The height given.
        height_m: f64,
    },
    /// Poses must be pushed in strictly increasing time.
    #[error("pose at t = {t_s} s pushed after one at t = {last_t_s} s (time must increase)")]
    OutOfOrder {
        /// The refused pose's time.
        t_s: f64,
        /// The last accepted pose's time.
        last_t_s: f64,
    },
}

/// Header of the pose CSV ([`Pose::csv_row`], [`read_pose_csv`]): the fields of [`Pose`] in
/// order, SI units (m, rad, rad/s, m/s).
pub const POSE_CSV_HEADER: &str =
    "t_s,north_m,east_m,height_m,roll,pitch,yaw,p,q,r,vel_n,vel_e,vel_d";

/// Reads a pose CSV (`fly --report`'s `*-poses.csv`, or any file with [`POSE_CSV_HEADER`]'s
/// columns): `#` comments and the header line are skipped; every other line is 13 numbers.
/// A bad line is an error naming its number and what was wrong; so is a pose refused by
/// [`Pose::validate`].
pub fn read_pose_csv(text: &str) -> Result<Vec<Pose>, String> {
    let mut out = Vec::new();
    let mut header = false;
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        if !header {
            if l != POSE_CSV_HEADER {
                return Err(format!(
                    "line {}: expected the header '{POSE_CSV_HEADER}', got '{l}'",
                    i + 1
                ));
            }
            header = true;
            continue;
        }
        let v: Vec<f64> = l
            .split(',')
            .map(|f| f.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| format!("line {}: {e} in '{l}'", i + 1))?;
        let [
            t_s,
            north_m,
            east_m,
            height_m,
            roll,
            pitch,
            yaw,
            p,
            q,
            r,
            vel_n,
            vel_e,
            vel_d,
        ] = v[..]
        else {
            return Err(format!("line {}: {} fields, expected 13", i + 1, v.len()));
        };
        let pose = Pose {
            t_s,
            north_m,
            east_m,
            height_m,
            roll,
            pitch,
            yaw,
            p,
            q,
            r,
            vel_n,
            vel_e,
            vel_d,
        };
        pose.validate()
            .map_err(|e| format!("line {}: {e}", i + 1))?;
        out.push(pose);
    }
    if !header {
        return Err(format!("no header '{POSE_CSV_HEADER}' and no poses"));
    }
    Ok(out)
}

impl Pose {
    /// A level, motionless pose at `height_m` over the origin at time `t_s`.
    pub fn hover(t_s: f64, height_m: f64) -> Pose {
        Pose {
            t_s,
            height_m,
            ..Pose::default()
        }
    }

    /// This pose as one line of the pose CSV ([`POSE_CSV_HEADER`]), without the newline; full
    /// precision, so that [`read_pose_csv`] gives it back exactly.
    pub fn csv_row(&self) -> String {
        [
            self.t_s,
            self.north_m,
            self.east_m,
            self.height_m,
            self.roll,
            self.pitch,
            self.yaw,
            self.p,
            self.q,
            self.r,
            self.vel_n,
            self.vel_e,
            self.vel_d,
        ]
        .map(|v| v.to_string())
        .join(",")
    }

    /// Checks that every field is finite and the height positive (the renderer divides by it).
    pub fn validate(&self) -> Result<(), PoseError> {
        let fields = [
            ("t_s", self.t_s),
            ("north_m", self.north_m),
            ("east_m", self.east_m),
            ("height_m", self.height_m),
            ("roll", self.roll),
            ("pitch", self.pitch),
            ("yaw", self.yaw),
            ("p", self.p),
            ("q", self.q),
            ("r", self.r),
            ("vel_n", self.vel_n),
            ("vel_e", self.vel_e),
            ("vel_d", self.vel_d),
        ];
        if let Some((field, _)) = fields.iter().find(|(_, v)| !v.is_finite()) {
            return Err(PoseError::NotFinite {
                t_s: self.t_s,
                field,
            });
        }
        if self.height_m <= 0.0 {
            return Err(PoseError::BelowGround {
                t_s: self.t_s,
                height_m: self.height_m,
            });
        }
        Ok(())
    }

    /// The rotation body → world (NED), `Rz(yaw)·Ry(pitch)·Rx(roll)`.
    pub fn body_to_world(&self) -> Mat3 {
        let (sf, cf) = libm::sincos(self.roll);
        let (st, ct) = libm::sincos(self.pitch);
        let (sp, cp) = libm::sincos(self.yaw);
        [
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf],
        ]
    }

    /// The velocity in the body frame (forward, right, down), m/s.
    pub fn velocity_body(&self) -> [f64; 3] {
        mat_t_vec(&self.body_to_world(), [self.vel_n, self.vel_e, self.vel_d])
    }

    /// The pose a fraction `x` (0 → `a`, 1 → `b`) of the way from `a` to `b`: linear for the
    /// position, height, velocity and rates, the angles along the shortest arc (so a yaw from 179° to
    /// −179° turns through 180°, not back through 0°).
    pub fn lerp(a: &Pose, b: &Pose, x: f64) -> Pose {
        let lin = |u: f64, v: f64| u + (v - u) * x;
        let ang = |u: f64, v: f64| wrap_pi(u + wrap_pi(v - u) * x);
        Pose {
            t_s: lin(a.t_s, b.t_s),
            north_m: lin(a.north_m, b.north_m),
            east_m: lin(a.east_m, b.east_m),
            height_m: lin(a.height_m, b.height_m),
            roll: ang(a.roll, b.roll),
            pitch: ang(a.pitch, b.pitch),
            yaw: ang(a.yaw, b.yaw),
            p: lin(a.p, b.p),
            q: lin(a.q, b.q),
            r: lin(a.r, b.r),
            vel_n: lin(a.vel_n, b.vel_n),
            vel_e: lin(a.vel_e, b.vel_e),
            vel_d: lin(a.vel_d, b.vel_d),
        }
    }
}

/// Timestamped poses pushed in time order, interpolated in between.
///
/// Memory stays bounded when the consumer calls [`PoseTrack::discard_before`] as it advances (the
/// rig simulator does).
#[derive(Debug, Clone, Default)]
pub struct PoseTrack {
    poses: VecDeque<Pose>,
}

impl PoseTrack {
    /// An empty track.
    pub fn new() -> Self {
        Self::default()
    }

    /// Append a pose; it must be valid ([`Pose::validate`]) and later than the last one.
    pub fn push(&mut self, pose: Pose) -> Result<(), PoseError> {
        pose.validate()?;
        if let Some(last) = self.poses.back()
            && pose.t_s <= last.t_s
        {
            return Err(PoseError::OutOfOrder {
                t_s: pose.t_s,
                last_t_s: last.t_s,
            });
        }
        self.poses.push_back(pose);
        Ok(())
    }

    /// Number of poses held.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// True when no pose is held.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Time of the first pose held.
    pub fn first_t_s(&self) -> Option<f64> {
        self.poses.front().map(|p| p.t_s)
    }

    /// Time of the last pose held.
    pub fn last_t_s(&self) -> Option<f64> {
        self.poses.back().map(|p| p.t_s)
    }

    /// True when `t_s` lies within the poses held (first ≤ t ≤ last).
    pub fn covers(&self, t_s: f64) -> bool {
        match (self.first_t_s(), self.last_t_s()) {
            (Some(a), Some(b)) => a <= t_s && t_s <= b,
            _ => false,
        }
    }

    /// The interpolated pose at `t_s` ([`Pose::lerp`] between the two poses around it), `None` outside
    /// the poses held (no extrapolation: the caller waits for the next report).
    pub fn at(&self, t_s: f64) -> Option<Pose> {
        if !self.covers(t_s) {
            return None;
        }
        // First index with a time > t; t ≥ first, so i ≥ 1 unless there is one pose.
        let i = self.poses.partition_point(|p| p.t_s <= t_s);
        if i == self.poses.len() {
            return self.poses.back().map(|p| Pose { t_s, ..*p });
        }
        let (a, b) = (&self.poses[i - 1], &self.poses[i]);
        let x = (t_s - a.t_s) / (b.t_s - a.t_s);
        Some(Pose {
            t_s,
            ..Pose::lerp(a, b, x)
        })
    }

    /// Drop the poses no longer needed for times ≥ `t_s` (keeps the last one at or before it).
    pub fn discard_before(&mut self, t_s: f64) {
        while self.poses.len() >= 2 && self.poses[1].t_s <= t_s {
            self.poses.pop_front();
        }
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn pose_csv_rows_read_back_exactly_and_bad_lines_are_named() {
        let a = Pose {
            t_s: 12.016138475,
            north_m: -1.25,
            east_m: 3.0e-7,
            height_m: 2.9,
            roll: 0.01,
            pitch: -0.02,
            yaw: 3.1,
            p: 0.3,
            q: -0.1,
            r: 1e-9,
            vel_n: 0.5,
            vel_e: -0.25,
            vel_d: 0.0,
        };
        let b = Pose { t_s: 12.03, ..a };
        let text = format!(
            "# a comment\n{POSE_CSV_HEADER}\n{}\n\n{}\n",
            a.csv_row(),
            b.csv_row()
        );
        assert_eq!(read_pose_csv(&text).unwrap(), vec![a, b]);
        let bad = |t: &str| read_pose_csv(t).unwrap_err();
        assert!(bad("t_s,x\n").contains("line 1: expected the header"));
        assert!(bad("# only a comment\n").contains("no header"));
        let e = bad(&format!("{POSE_CSV_HEADER}\n1,2,3\n"));
        assert!(e.contains("line 2: 3 fields, expected 13"), "{e}");
        let e = bad(&format!(
            "{POSE_CSV_HEADER}\n{}\n",
            a.csv_row().replacen("2.9", "x", 1)
        ));
        assert!(e.starts_with("line 2: invalid float"), "{e}");
        let e = bad(&format!(
            "{POSE_CSV_HEADER}\n{}\n",
            Pose {
                height_m: -1.0,
                ..a
            }
            .csv_row()
        ));
        assert!(
            e.contains("line 2") && e.contains("not above the ground"),
            "{e}"
        );
    }
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn wrap_keeps_angles_in_minus_pi_pi() {
        assert!(close(wrap_pi(3.0 * PI / 2.0), -PI / 2.0, 1e-12));
        assert!(close(wrap_pi(-PI), PI, 1e-12));
        assert!(close(wrap_pi(PI), PI, 1e-12));
        assert!(close(wrap_pi(7.0 * TAU + 0.25), 0.25, 1e-9));
    }

    #[test]
    fn rotation_is_zyx_body_to_ned() {
        // Yaw 90°: body forward points east.
        let p = Pose {
            yaw: PI / 2.0,
            ..Pose::hover(0.0, 1.0)
        };
        let f = mat_vec(&p.body_to_world(), [1.0, 0.0, 0.0]);
        assert!(close(f[0], 0.0, 1e-12) && close(f[1], 1.0, 1e-12));
        // Pitch up 30°: body forward points up (negative down).
        let p = Pose {
            pitch: PI / 6.0,
            ..Pose::hover(0.0, 1.0)
        };
        let f = mat_vec(&p.body_to_world(), [1.0, 0.0, 0.0]);
        assert!(close(f[2], -0.5, 1e-12));
        // Roll right 30°: body down swings towards the west (the right wing goes down, the belly left).
        let p = Pose {
            roll: PI / 6.0,
            ..Pose::hover(0.0, 1.0)
        };
        let d = mat_vec(&p.body_to_world(), [0.0, 0.0, 1.0]);
        assert!(close(d[1], -0.5, 1e-12) && close(d[2], 0.75f64.sqrt(), 1e-12));
        // Orthonormal: Rᵀ·R·v = v.
        let p = Pose {
            roll: 0.3,
            pitch: -0.2,
            yaw: 2.0,
            ..Pose::hover(0.0, 1.0)
        };
        let v = [0.3, -1.2, 0.7];
        let back = mat_t_vec(&p.body_to_world(), mat_vec(&p.body_to_world(), v));
        assert!((0..3).all(|i| close(back[i], v[i], 1e-12)));
    }

    #[test]
    fn track_interpolates_linearly_and_angles_on_the_shortest_arc() {
        let mut tr = PoseTrack::new();
        let a = Pose {
            t_s: 10.0,
            north_m: 1.0,
            height_m: 2.0,
            yaw: 179f64.to_radians(),
            roll: -0.1,
            q: 0.2,
            vel_e: -1.0,
            ..Pose::default()
        };
        let b = Pose {
            t_s: 10.02,
            north_m: 2.0,
            height_m: 3.0,
            yaw: -179f64.to_radians(),
            roll: 0.1,
            q: 0.4,
            vel_e: 1.0,
            ..Pose::default()
        };
        tr.push(a).unwrap();
        tr.push(b).unwrap();
        let m = tr.at(10.005).unwrap();
        assert!(close(m.t_s, 10.005, 1e-12));
        assert!(close(m.north_m, 1.25, 1e-9));
        assert!(close(m.height_m, 2.25, 1e-9));
        assert!(close(m.q, 0.25, 1e-9));
        assert!(close(m.vel_e, -0.5, 1e-9));
        assert!(close(m.roll, -0.05, 1e-9));
        // 179° → −179° goes through 180°: a quarter of the way is 179.5°.
        assert!(
            close(m.yaw.to_degrees(), 179.5, 1e-9),
            "{}",
            m.yaw.to_degrees()
        );
        let m = tr.at(10.015).unwrap();
        assert!(close(m.yaw.to_degrees(), -179.5, 1e-9));
        // Ends included, nothing outside.
        assert_eq!(tr.at(10.0).unwrap().north_m, 1.0);
        assert_eq!(tr.at(10.02).unwrap().north_m, 2.0);
        assert!(tr.at(9.999).is_none() && tr.at(10.021).is_none());
    }

    #[test]
    fn track_refuses_bad_poses_and_discards_old_ones() {
        let mut tr = PoseTrack::new();
        assert!(tr.at(0.0).is_none() && !tr.covers(0.0));
        for i in 0..5 {
            tr.push(Pose::hover(i as f64 * 0.02, 1.0)).unwrap();
        }
        assert!(matches!(
            tr.push(Pose::hover(0.08, 1.0)),
            Err(PoseError::OutOfOrder { .. })
        ));
        assert!(matches!(
            tr.push(Pose::hover(0.1, 0.0)),
            Err(PoseError::BelowGround { .. })
        ));
        let nan = Pose {
            vel_d: f64::NAN,
            ..Pose::hover(0.1, 1.0)
        };
        assert!(matches!(
            tr.push(nan),
            Err(PoseError::NotFinite { field: "vel_d", .. })
        ));
        assert_eq!(tr.len(), 5);
        tr.discard_before(0.05);
        // The pose at 0.04 is kept: 0.05 lies between it and 0.06.
        assert_eq!(tr.first_t_s(), Some(0.04));
        assert!(tr.at(0.05).is_some());
        tr.discard_before(1.0);
        assert_eq!(tr.len(), 1);
        assert_eq!(tr.at(0.08).map(|p| p.height_m), Some(1.0));
    }
}
