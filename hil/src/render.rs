//! Pose-driven rendering: what each pixel of a downward retina sees of the [`Ground`], and the true
//! optical flow for a pose.
//!
//! ## Geometry (`spec/two-axis.md`)
//! - A retina faces down (its optical axis is body +z) with its x axis at mount yaw ψ from forward,
//!   towards the right for ψ > 0: `x̂_r = (cos ψ, sin ψ, 0)`, `ŷ_r = (−sin ψ, cos ψ, 0)`, `ẑ_r = (0, 0, 1)`
//!   in the body frame (FRD).
//! - Pixel k sits at the spec's retina angles (`p_k = (k·Δφ, 0)` for row A, row B half a pixel along and
//!   `Δφ·√3/2` towards −ŷ_r), taken relative to the centre of the 12 pixels, which is on the optical
//!   axis (11.8° along x̂_r from p0, 1.9° across). An angle vector `a = (a_x, a_y)` becomes the direction
//!   `sin|a|·(a_x x̂_r + a_y ŷ_r)/|a| + cos|a|·ẑ_r` (azimuthal equidistant: `|a|` is the true angle from
//!   the axis, so neighbours along a row are Δφ apart).
//! - The direction goes to the world by the attitude, the ray meets the ground at range ρ, and the
//!   pixel sees the ground blurred by its Gaussian acceptance: σ_ground = ρ·σ_θ. **Approximation**:
//!   the footprint of a tilted ray is elongated by 1/cos i along its plane of incidence (i the
//!   incidence angle: +1.5 % at 10°, +6 % at 20°); we use the isotropic σ = ρ·σ_θ (the narrow axis).
//! - A ray at or above the horizon (or meeting the ground beyond 10 km) sees the ground's mean.
//! - The retinas sit at the vehicle's origin (no lever arm).
//!
//! ## True flow
//! For the optical axis `u = ẑ_b` at range `D = h / cos(tilt)` to the ground, a ground point's
//! direction in the body frame changes as `du/dt = −ω × u − (I − uuᵀ)·v_b / D`, which in the spec's
//! (forward, right) image angles is the image velocity `(−q − v_x/D, p − v_y/D)`; with `image velocity =
//! (−flow_y, flow_x)` this gives the MAVLink body flow
//!
//! `flow_rate_x = p − v_y/D`, `flow_rate_y = q + v_x/D`
//!
//! (a pure rotation gives the gyro, forward motion +flow_y, rightward motion −flow_x), and each
//! retina's 1-D OF `OF = sin ψ·flow_x − cos ψ·flow_y` (positive when p0 sees a contrast before p1).
//! Off the axis the pixels see slightly different flow (translation falls as cos² of the angle
//! from nadir, ≤ 3.5 % at the array's ends; yaw adds ±r·1.9° across the rows, opposite on the two rows):
//! the truth is the axis'.

use std::sync::Arc;

use crate::ground::Ground;
use crate::optics::OpticsConfig;
use crate::pose::{Pose, mat_t_vec, mat_vec};
use crate::sample::N_PIXELS;

/// Rays meeting the ground beyond this range see the ground's mean, m.
const MAX_RANGE_M: f64 = 1e4;

/// The true flow for a pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyFlow {
    /// MAVLink `flow_rate_x`, rad/s (about body x: `p − v_y/D`).
    pub flow_rate_x: f64,
    /// MAVLink `flow_rate_y`, rad/s (about body y: `q + v_x/D`).
    pub flow_rate_y: f64,
    /// Range along the optical axis to the ground, m (`h / cos tilt`; infinite when the axis does
    /// not point below the horizon).
    pub range_m: f64,
}

/// The true body flow at the optical axis (body +z), including the tilt's longer range.
pub fn body_flow(pose: &Pose) -> BodyFlow {
    let rot = pose.body_to_world();
    // Down component of the body z axis = cos(tilt).
    let cos_tilt = rot[2][2];
    let range_m = if cos_tilt > pose.height_m / MAX_RANGE_M {
        pose.height_m / cos_tilt
    } else {
        f64::INFINITY
    };
    let v = mat_t_vec(&rot, [pose.vel_n, pose.vel_e, pose.vel_d]);
    BodyFlow {
        flow_rate_x: pose.p - v[1] / range_m,
        flow_rate_y: pose.q + v[0] / range_m,
        range_m,
    }
}

/// A retina's 1-D OF, °/s, for a body flow: `sin ψ·flow_x − cos ψ·flow_y`.
pub fn retina_of_dps(mount_yaw_deg: f64, flow: &BodyFlow) -> f64 {
    let (s, c) = libm::sincos(mount_yaw_deg.to_radians());
    (s * flow.flow_rate_x - c * flow.flow_rate_y).to_degrees()
}

/// Where the 12 pixels of one retina look, in the body frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RetinaGeometry {
    mount_yaw_deg: f64,
    angles_deg: [(f64, f64); N_PIXELS],
    dirs_body: [[f64; 3]; N_PIXELS],
}

impl RetinaGeometry {
    /// The pixels of a retina with `optics` mounted at yaw `mount_yaw_deg`.
    pub fn new(optics: &OpticsConfig, mount_yaw_deg: f64) -> Self {
        let (s, c) = libm::sincos(mount_yaw_deg.to_radians());
        let (xr, yr) = ([c, s, 0.0], [-s, c, 0.0]);
        let xc = optics.centre_x_deg();
        let yc = (0..N_PIXELS)
            .map(|k| optics.pixel_direction_deg(k).1)
            .sum::<f64>()
            / N_PIXELS as f64;
        let mut angles_deg = [(0.0, 0.0); N_PIXELS];
        let mut dirs_body = [[0.0; 3]; N_PIXELS];
        for k in 0..N_PIXELS {
            let (x, y) = optics.pixel_direction_deg(k);
            let (ax, ay) = (x - xc, y - yc);
            angles_deg[k] = (ax, ay);
            let theta = libm::hypot(ax, ay).to_radians();
            let (st, ct) = libm::sincos(theta);
            let (ex, ey) = if theta > 0.0 {
                (ax.to_radians() / theta * st, ay.to_radians() / theta * st)
            } else {
                (0.0, 0.0)
            };
            dirs_body[k] = [ex * xr[0] + ey * yr[0], ex * xr[1] + ey * yr[1], ct];
        }
        Self {
            mount_yaw_deg,
            angles_deg,
            dirs_body,
        }
    }

    /// The mount yaw, degrees.
    pub fn mount_yaw_deg(&self) -> f64 {
        self.mount_yaw_deg
    }

    /// Pixel k's angles from the optical axis along x̂_r and ŷ_r, degrees.
    pub fn angles_deg(&self, k: usize) -> (f64, f64) {
        self.angles_deg[k]
    }

    /// Pixel k's unit viewing direction in the body frame (forward, right, down).
    pub fn direction_body(&self, k: usize) -> [f64; 3] {
        self.dirs_body[k]
    }
}

/// Renders pixel reflectances from poses over one ground.
#[derive(Debug, Clone)]
pub struct Renderer {
    ground: Arc<Ground>,
    sigma_rad: f64,
}

impl Renderer {
    /// A renderer over `ground` for pixels with the acceptance of `optics`.
    pub fn new(ground: Arc<Ground>, optics: &OpticsConfig) -> Self {
        Self {
            ground,
            sigma_rad: optics.sigma_deg().to_radians(),
        }
    }

    /// The ground.
    pub fn ground(&self) -> &Arc<Ground> {
        &self.ground
    }

    /// Where a body-frame direction meets the ground from `pose`: (north, east, range), or `None` at
    /// or above the horizon and beyond 10 km.
    pub fn ground_point(pose: &Pose, dir_body: [f64; 3]) -> Option<(f64, f64, f64)> {
        let d = mat_vec(&pose.body_to_world(), dir_body);
        Self::hit(pose, d)
    }

    #[inline]
    fn hit(pose: &Pose, d_world: [f64; 3]) -> Option<(f64, f64, f64)> {
        if d_world[2] * MAX_RANGE_M <= pose.height_m {
            return None;
        }
        let range = pose.height_m / d_world[2];
        Some((
            pose.north_m + range * d_world[0],
            pose.east_m + range * d_world[1],
            range,
        ))
    }

    /// The blurred ground reflectance each pixel of `retina` sees from `pose` (the pixels' irradiance
    /// factor: a Lambertian ground lit by E gives the pixel E·R whatever the range).
    pub fn reflectances(&self, pose: &Pose, retina: &RetinaGeometry, out: &mut [f64; N_PIXELS]) {
        let rot = pose.body_to_world();
        for (o, dir) in out.iter_mut().zip(&retina.dirs_body) {
            *o = match Self::hit(pose, mat_vec(&rot, *dir)) {
                Some((n, e, range)) => self.ground.reflectance(n, e, range * self.sigma_rad),
                None => self.ground.mean_reflectance(),
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn pure_rotations_give_the_gyro_on_their_own_axis() {
        let roll = Pose {
            p: 0.7,
            ..Pose::hover(0.0, 1.5)
        };
        let f = body_flow(&roll);
        assert!(close(f.flow_rate_x, 0.7, 1e-12) && close(f.flow_rate_y, 0.0, 1e-12));
        let pitch = Pose {
            q: -0.4,
            ..Pose::hover(0.0, 1.5)
        };
        let f = body_flow(&pitch);
        assert!(close(f.flow_rate_x, 0.0, 1e-12) && close(f.flow_rate_y, -0.4, 1e-12));
        // Yaw rate: no flow at the optical axis.
        let yaw = Pose {
            r: 1.0,
            ..Pose::hover(0.0, 1.5)
        };
        let f = body_flow(&yaw);
        assert!(close(f.flow_rate_x, 0.0, 1e-12) && close(f.flow_rate_y, 0.0, 1e-12));
        // Rates are body rates: a tilted vehicle rolling still reports p on x.
        let tilted = Pose {
            p: 0.2,
            pitch: 0.3,
            yaw: 1.0,
            ..Pose::hover(0.0, 1.5)
        };
        assert!(close(body_flow(&tilted).flow_rate_x, 0.2, 1e-12));
    }

    #[test]
    fn translation_gives_v_over_range_with_the_mavlink_signs() {
        let (v, h) = (0.9, 1.5);
        // Forward (north, heading north): +flow_y = v/h; the yaw-0 retina reads −v/h.
        let fwd = Pose {
            vel_n: v,
            ..Pose::hover(0.0, h)
        };
        let f = body_flow(&fwd);
        assert!(close(f.flow_rate_y, v / h, 1e-12) && close(f.flow_rate_x, 0.0, 1e-12));
        assert!(close(f.range_m, h, 1e-12));
        assert!(close(retina_of_dps(0.0, &f), -(v / h).to_degrees(), 1e-9));
        assert!(close(retina_of_dps(90.0, &f), 0.0, 1e-9));
        // Rightward: −flow_x; the yaw-90 retina measures flow_x.
        let right = Pose {
            vel_e: v,
            ..Pose::hover(0.0, h)
        };
        let f = body_flow(&right);
        assert!(close(f.flow_rate_x, -v / h, 1e-12) && close(f.flow_rate_y, 0.0, 1e-12));
        assert!(close(
            retina_of_dps(90.0, &f),
            f.flow_rate_x.to_degrees(),
            1e-9
        ));
        assert!(close(retina_of_dps(0.0, &f), 0.0, 1e-9));
        // Heading east and flying east is forward flight.
        let east = Pose {
            vel_e: v,
            yaw: core::f64::consts::FRAC_PI_2,
            ..Pose::hover(0.0, h)
        };
        let f = body_flow(&east);
        assert!(close(f.flow_rate_y, v / h, 1e-12) && close(f.flow_rate_x, 0.0, 1e-12));
        // Tilt: the axis' range is h / cos(tilt); pitch 20° nose down, still flying north level.
        let tilt = 20f64.to_radians();
        let tilted = Pose {
            vel_n: v,
            pitch: -tilt,
            ..Pose::hover(0.0, h)
        };
        let f = body_flow(&tilted);
        let d = h / tilt.cos();
        assert!(close(f.range_m, d, 1e-12));
        // Body velocity: forward v·cos(tilt), the rest along the axis (no flow).
        assert!(close(f.flow_rate_y, v * tilt.cos() / d, 1e-12));
        // A 45° retina reads (sin 45·fx − cos 45·fy).
        let diag = Pose {
            vel_n: v,
            vel_e: -v,
            ..Pose::hover(0.0, h)
        };
        let f = body_flow(&diag);
        let want = (0.5f64.sqrt() * (v / h) - 0.5f64.sqrt() * (v / h)).to_degrees();
        assert!(close(retina_of_dps(45.0, &f), want, 1e-9));
        assert!(close(
            retina_of_dps(-45.0, &f),
            -(2f64.sqrt() * v / h).to_degrees(),
            1e-9
        ));
    }

    /// The flow formula against the geometry itself: advance a pose by dt (Euler rates from the body
    /// rates, position from the velocity), look at the ground point that was on the optical axis, and
    /// measure how fast its (forward, right) image angles move: that must be `(−flow_y, flow_x)`.
    #[test]
    fn flow_is_the_image_velocity_of_the_ground_point_on_the_axis() {
        let poses = [
            Pose {
                roll: 0.2,
                pitch: -0.15,
                yaw: 1.0,
                p: 0.3,
                q: -0.2,
                r: 0.5,
                vel_n: 1.0,
                vel_e: -0.5,
                vel_d: 0.2,
                ..Pose::hover(0.0, 1.7)
            },
            Pose {
                pitch: 0.3,
                yaw: -2.5,
                q: 0.4,
                vel_e: 2.0,
                ..Pose::hover(0.0, 0.4)
            },
            Pose {
                roll: -0.4,
                r: -1.0,
                vel_n: -3.0,
                ..Pose::hover(0.0, 25.0)
            },
        ];
        for a in poses {
            let dt = 1e-6;
            let (sf, cf) = a.roll.sin_cos();
            let (tt, ct) = (a.pitch.tan(), a.pitch.cos());
            let b = Pose {
                north_m: a.north_m + a.vel_n * dt,
                east_m: a.east_m + a.vel_e * dt,
                height_m: a.height_m - a.vel_d * dt,
                roll: a.roll + (a.p + (a.q * sf + a.r * cf) * tt) * dt,
                pitch: a.pitch + (a.q * cf - a.r * sf) * dt,
                yaw: a.yaw + (a.q * sf + a.r * cf) / ct * dt,
                ..a
            };
            let (gn, ge, _) = Renderer::ground_point(&a, [0.0, 0.0, 1.0]).unwrap();
            // The ground point seen from b, in b's body frame.
            let rel = [gn - b.north_m, ge - b.east_m, b.height_m];
            let d = mat_t_vec(&b.body_to_world(), rel);
            let image_vel = (d[0] / d[2] / dt, d[1] / d[2] / dt);
            let f = body_flow(&a);
            let tol = 1e-4 * (1.0 + f.flow_rate_x.abs() + f.flow_rate_y.abs());
            assert!(
                close(image_vel.0, -f.flow_rate_y, tol) && close(image_vel.1, f.flow_rate_x, tol),
                "{a:?}: image velocity {image_vel:?}, flow ({}, {})",
                f.flow_rate_x,
                f.flow_rate_y
            );
        }
    }

    #[test]
    fn pixels_look_where_the_spec_puts_them() {
        let o = OpticsConfig::default();
        let r0 = RetinaGeometry::new(&o, 0.0);
        // p0 → p1 is +x̂_r = forward for yaw 0; row B lies towards −ŷ_r = left.
        let (a0, a1) = (r0.angles_deg(0), r0.angles_deg(1));
        assert!(close(a1.0 - a0.0, 4.3, 1e-12) && close(a1.1, a0.1, 1e-12));
        let a6 = r0.angles_deg(6);
        assert!(close(a6.0 - a0.0, 2.15, 1e-12));
        assert!(close(a6.1 - a0.1, -4.3 * 0.75f64.sqrt(), 1e-12));
        let mean: (f64, f64) = (0..N_PIXELS)
            .map(|k| r0.angles_deg(k))
            .fold((0.0, 0.0), |s, a| (s.0 + a.0, s.1 + a.1));
        assert!(close(mean.0, 0.0, 1e-9) && close(mean.1, 0.0, 1e-9));
        let d0 = r0.direction_body(0);
        let d5 = r0.direction_body(5);
        assert!(d0[0] < 0.0 && d5[0] > 0.0, "p0 looks back, p5 forward");
        let angle = |a: [f64; 3], b: [f64; 3]| {
            (a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        };
        assert!(close(
            angle(r0.direction_body(2), r0.direction_body(3)),
            4.3,
            0.01
        ));
        // Yaw 90: the rows run along the body's right axis.
        let r90 = RetinaGeometry::new(&o, 90.0);
        let (d0, d5) = (r90.direction_body(0), r90.direction_body(5));
        assert!(d0[1] < 0.0 && d5[1] > 0.0 && close(d0[0], d5[0], 1e-4));
        assert!((0..N_PIXELS).all(|k| {
            let d = r90.direction_body(k);
            close(d[0] * d[0] + d[1] * d[1] + d[2] * d[2], 1.0, 1e-12)
        }));
    }

    #[test]
    fn rays_meet_the_ground_where_the_attitude_points_them() {
        let nadir = [0.0, 0.0, 1.0];
        let p = Pose {
            north_m: 5.0,
            east_m: -2.0,
            ..Pose::hover(0.0, 2.0)
        };
        let (n, e, r) = Renderer::ground_point(&p, nadir).unwrap();
        assert!(close(n, 5.0, 1e-12) && close(e, -2.0, 1e-12) && close(r, 2.0, 1e-12));
        // Pitched 45° nose down: the belly looks backwards (south) at 45°.
        let p = Pose {
            pitch: -core::f64::consts::FRAC_PI_4,
            ..Pose::hover(0.0, 2.0)
        };
        let (n, _, r) = Renderer::ground_point(&p, nadir).unwrap();
        assert!(close(n, -2.0, 1e-9) && close(r, 8f64.sqrt(), 1e-9));
        // Rolled past the horizon: no ground.
        let p = Pose {
            roll: 1.7,
            ..Pose::hover(0.0, 2.0)
        };
        assert!(Renderer::ground_point(&p, nadir).is_none());
        let g = Renderer::new(
            Arc::new(Ground::uniform(0.25).unwrap()),
            &OpticsConfig::default(),
        );
        let mut out = [0.0; N_PIXELS];
        g.reflectances(
            &p,
            &RetinaGeometry::new(&OpticsConfig::default(), 0.0),
            &mut out,
        );
        assert!(out.iter().all(|&r| r == 0.25));
    }
}
