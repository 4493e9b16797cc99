//! Retina optics: where the 12 pixels look and what each one integrates.
//!
//! Each pixel's photocurrent is the scene's reflectance weighted by a circular Gaussian angular
//! sensitivity (FWHM = acceptance angle Δρ). The image only moves along the retina's x axis, so each row
//! of pixels only ever sees one horizontal strip of the scene. A circular Gaussian is separable, so the
//! 2-D integral for a row is precomputed once as a periodic 1-D profile:
//!
//! `P_row(ξ) = ∫∫ G(u) G(v) R(ξ − u, y_row + v) du dv`,
//!
//! and a pixel's response at image displacement `s` is `P_row(x_k − s)`, one linear interpolation per
//! pixel and sample. Angles map to pattern metres with the small-angle rule `m = d · θ` (the paper's
//! `OF = V/d`); over the ±11° of the array the exact flat-ground flow differs by at most cos²(11°) ≈ 3.5 %,
//! which we do not model.

use crate::sample::N_PIXELS;
use crate::scene::Surface;

/// FWHM / σ of a Gaussian: 2·√(2 ln 2).
const FWHM_PER_SIGMA: f64 = 2.354_820_045_030_949;

/// Optical configuration of the retina.
#[derive(Debug, Clone, PartialEq)]
pub struct OpticsConfig {
    /// Inter-pixel angle Δφ, degrees. \[P\] §2: 4.3°.
    pub inter_pixel_deg: f64,
    /// Acceptance angle Δρ (FWHM of the Gaussian angular sensitivity), degrees. \[P\] §2: 3.0°.
    pub acceptance_deg: f64,
    /// Distance of row B below row A, degrees. \[D\] Δφ·√3/2 (hexagonal packing), spec.
    pub row_b_below_deg: f64,
    /// Gaussian kernel truncated at this many σ. \[D\] 3.5 (weights beyond are < 0.22 % of the peak).
    pub kernel_radius_sigmas: f64,
    /// Sampling step of the precomputed strip profile along x, degrees. \[D\] 0.05° (σ/25).
    pub strip_step_deg: f64,
    /// Integration step across the strip (y), degrees. \[D\] 0.25° (σ/5).
    pub y_step_deg: f64,
}

impl Default for OpticsConfig {
    fn default() -> Self {
        let inter_pixel_deg = 4.3;
        Self {
            inter_pixel_deg,
            acceptance_deg: 3.0,
            row_b_below_deg: inter_pixel_deg * 3f64.sqrt() / 2.0,
            kernel_radius_sigmas: 3.5,
            strip_step_deg: 0.05,
            y_step_deg: 0.25,
        }
    }
}

impl OpticsConfig {
    /// σ of the Gaussian angular sensitivity, degrees (Δρ / 2.3548 = 1.274° by default).
    pub fn sigma_deg(&self) -> f64 {
        self.acceptance_deg / FWHM_PER_SIGMA
    }

    /// Viewing direction of pixel k, `(x_deg, y_deg)`: `x = k·Δφ` for row A (k < 6, y = 0),
    /// `x = (k−6)·Δφ + Δφ/2` for row B (y = −row_b_below_deg).
    pub fn pixel_direction_deg(&self, k: usize) -> (f64, f64) {
        if k < N_PIXELS / 2 {
            (k as f64 * self.inter_pixel_deg, 0.0)
        } else {
            (
                (k - N_PIXELS / 2) as f64 * self.inter_pixel_deg + self.inter_pixel_deg / 2.0,
                -self.row_b_below_deg,
            )
        }
    }

    /// Mean x direction of the 12 pixels (the array's centre along x), degrees.
    pub fn centre_x_deg(&self) -> f64 {
        (0..N_PIXELS)
            .map(|k| self.pixel_direction_deg(k).0)
            .sum::<f64>()
            / N_PIXELS as f64
    }

    /// Checks that the values make sense (positive, finite).
    pub fn validate(&self) -> Result<(), String> {
        let fields = [
            ("inter_pixel_deg", self.inter_pixel_deg),
            ("acceptance_deg", self.acceptance_deg),
            ("kernel_radius_sigmas", self.kernel_radius_sigmas),
            ("strip_step_deg", self.strip_step_deg),
            ("y_step_deg", self.y_step_deg),
        ];
        for (name, v) in fields {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("optics.{name} must be a positive number, got {v}"));
            }
        }
        if !self.row_b_below_deg.is_finite() {
            return Err("optics.row_b_below_deg must be finite".into());
        }
        Ok(())
    }
}

fn gaussian_weights(sigma: f64, step: f64, radius: f64) -> Vec<f64> {
    let half = (radius / step).ceil() as i64;
    let mut w: Vec<f64> = (-half..=half)
        .map(|j| {
            let u = j as f64 * step;
            libm::exp(-0.5 * u * u / (sigma * sigma))
        })
        .collect();
    let sum: f64 = w.iter().sum();
    w.iter_mut().for_each(|x| *x /= sum);
    w
}

/// The precomputed, Gaussian-blurred, periodic reflectance profile one row of pixels sees.
#[derive(Debug, Clone)]
pub struct Strip {
    step_deg: f64,
    values: Vec<f32>,
}

impl Strip {
    /// Blur `surface` seen from `distance_m` along the row at `y_deg`.
    pub fn build(
        surface: &dyn Surface,
        distance_m: f64,
        y_deg: f64,
        optics: &OpticsConfig,
    ) -> Self {
        let deg_to_m = distance_m * core::f64::consts::PI / 180.0;
        let period_deg = surface.period_x_m() / deg_to_m;
        let n = ((period_deg / optics.strip_step_deg).ceil() as usize).max(2);
        let step_deg = period_deg / n as f64;
        let sigma = optics.sigma_deg();
        let radius = optics.kernel_radius_sigmas * sigma;
        let wy = gaussian_weights(sigma, optics.y_step_deg, radius);
        let half_y = (wy.len() / 2) as f64;
        // Detail finer than σ is invisible through the optics (Gaussian transfer < 1e-8 at λ = σ), so
        // the scene may leave out wavelengths below 2 × σ/2.
        let resolution_m = 0.5 * sigma * deg_to_m;
        // 1. Integrate across the strip (y) at every x sample.
        let q: Vec<f64> = (0..n)
            .map(|i| {
                let x_m = i as f64 * step_deg * deg_to_m;
                wy.iter()
                    .enumerate()
                    .map(|(j, w)| {
                        let y = y_deg + (j as f64 - half_y) * optics.y_step_deg;
                        w * surface.reflectance(x_m, y * deg_to_m, resolution_m)
                    })
                    .sum()
            })
            .collect();
        // 2. Blur along x (periodic convolution).
        let wx = gaussian_weights(sigma, step_deg, radius);
        let half_x = wx.len() / 2;
        let values = (0..n)
            .map(|i| {
                wx.iter()
                    .enumerate()
                    .map(|(k, w)| w * q[(i + n * (half_x / n + 1) + k - half_x) % n])
                    .sum::<f64>() as f32
            })
            .collect();
        Self { step_deg, values }
    }

    /// Period of the profile, degrees.
    pub fn period_deg(&self) -> f64 {
        self.step_deg * self.values.len() as f64
    }

    /// Blurred reflectance at scene position `xi_deg` (periodic, linear interpolation).
    #[inline]
    pub fn at(&self, xi_deg: f64) -> f64 {
        let n = self.values.len();
        let u = (xi_deg / self.step_deg).rem_euclid(n as f64);
        // rem_euclid can return exactly n for tiny negative inputs; wrap it.
        let i = (u as usize) % n;
        let frac = u - libm::floor(u);
        let a = f64::from(self.values[i]);
        let b = f64::from(self.values[(i + 1) % n]);
        a + (b - a) * frac
    }
}

/// The two strips (row A, row B) of one scene at one viewing distance.
#[derive(Debug, Clone)]
pub struct View {
    /// Viewing distance, metres.
    pub distance_m: f64,
    rows: [Strip; 2],
    x_deg: [f64; N_PIXELS],
}

impl View {
    /// Precompute both rows' strips.
    pub fn build(surface: &dyn Surface, distance_m: f64, optics: &OpticsConfig) -> Self {
        let row_a = Strip::build(surface, distance_m, 0.0, optics);
        let row_b = Strip::build(surface, distance_m, -optics.row_b_below_deg, optics);
        let mut x_deg = [0.0; N_PIXELS];
        for (k, x) in x_deg.iter_mut().enumerate() {
            *x = optics.pixel_direction_deg(k).0;
        }
        Self {
            distance_m,
            rows: [row_a, row_b],
            x_deg,
        }
    }

    /// Scene position (degrees, scene frame) pixel k looks at when the image is displaced by `s_deg`.
    #[inline]
    pub fn scene_x_deg(&self, k: usize, s_deg: f64) -> f64 {
        self.x_deg[k] - s_deg
    }

    /// Blurred reflectance seen by every pixel at image displacement `s_deg`.
    pub fn reflectances(&self, s_deg: f64, out: &mut [f64; N_PIXELS]) {
        for (k, o) in out.iter_mut().enumerate() {
            *o = self.rows[k / (N_PIXELS / 2)].at(self.x_deg[k] - s_deg);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A surface with a single dark bar, to see the kernel directly.
    struct Bars;
    impl Surface for Bars {
        fn reflectance(&self, x_m: f64, _y_m: f64, _res: f64) -> f64 {
            // 1 m period at 1 m distance ≈ 57.3°, bar of 0.5° around x = 0.
            let x = x_m.rem_euclid(1.0);
            if !(0.004363..=1.0 - 0.004363).contains(&x) {
                0.0
            } else {
                1.0
            }
        }
        fn period_x_m(&self) -> f64 {
            1.0
        }
    }

    #[test]
    fn pixel_layout_matches_spec() {
        let o = OpticsConfig::default();
        assert_eq!(o.pixel_direction_deg(0), (0.0, 0.0));
        assert!((o.pixel_direction_deg(5).0 - 21.5).abs() < 1e-12);
        let (x6, y6) = o.pixel_direction_deg(6);
        assert!((x6 - 2.15).abs() < 1e-12);
        assert!((y6 + 4.3 * 0.866_025_403_784_438_6).abs() < 1e-12);
        assert!((o.sigma_deg() - 1.274).abs() < 1e-3);
    }

    #[test]
    fn blurred_bar_has_the_acceptance_angle_as_fwhm() {
        let o = OpticsConfig::default();
        let strip = Strip::build(&Bars, 1.0, 0.0, &o);
        // Dip depth profile: 1 − P(ξ) ∝ Gaussian (bar narrower than σ) with FWHM ≈ √(3.0² + bar²).
        let depth = |x: f64| 1.0 - strip.at(x);
        let d0 = depth(0.0);
        assert!(d0 > 0.1, "dip {d0}");
        // Find the half-depth point.
        let mut x = 0.0;
        while depth(x) > d0 / 2.0 {
            x += 0.005;
        }
        let fwhm = 2.0 * x;
        let expected = (3.0f64 * 3.0 + 0.5 * 0.5 / 3.0).sqrt();
        assert!(
            (fwhm - expected).abs() < 0.08,
            "FWHM {fwhm}, expected ≈ {expected}"
        );
        // Periodicity.
        assert!((strip.at(0.3) - strip.at(0.3 + strip.period_deg())).abs() < 1e-6);
        assert!((strip.at(-0.3) - strip.at(0.3)).abs() < 1e-3);
    }
}
