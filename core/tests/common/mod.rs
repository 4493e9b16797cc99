//! Synthetic retina signals for the core's tests and benchmarks: a moving
//! 1/f ("natural-like") or bar texture seen through the 12 Gaussian pixels,
//! Michaelis–Menten-normalised, with pixel noise and 10-bit codes. Much
//! simpler than the hil simulator (no 2-D optics, no light adaptation
//! dynamics) and independent of it: the core's tests must not depend on the
//! simulator they are later checked against.
#![allow(dead_code)]

use totflow_core::retina::{N_PIXELS, pixel_x_deg};
use totflow_core::{Sample, TimeUs};

/// Texture table resolution, degrees per entry.
const RES_DEG: f64 = 0.05;
/// Texture period, entries (1638°).
const LEN: usize = 1 << 15;

/// Small deterministic PRNG (xorshift64*).
#[derive(Clone)]
pub struct Rng(u64);
impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn gauss(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// A texture already blurred by the pixels' Gaussian acceptance (FWHM Δρ = 3°).
#[derive(Clone)]
pub struct Texture {
    table: Vec<f64>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Kind {
    /// 1/f amplitude spectrum, random phases.
    Natural,
    /// Random-width black/white bars (sharp edges before the optics).
    Bars,
}

impl Texture {
    pub fn new(kind: Kind, seed: u64) -> Texture {
        let sigma = 3.0 / 2.3548; // Gaussian σ of the acceptance angle, degrees
        let mut rng = Rng::new(seed);
        let mut table = vec![0.0; LEN];
        match kind {
            Kind::Natural => {
                // Σ_k (1/f_k)·MTF(f_k)·cos(2π f_k x + φ_k), f_k = k / period.
                let period = LEN as f64 * RES_DEG;
                for k in 1..=(LEN / 40) {
                    let f = k as f64 / period; // cycles per degree
                    let mtf = (-2.0 * (std::f64::consts::PI * sigma * f).powi(2)).exp();
                    if mtf < 1e-4 {
                        break;
                    }
                    let amp = mtf / f;
                    let phi = rng.uniform() * std::f64::consts::TAU;
                    let w = std::f64::consts::TAU * f * RES_DEG;
                    // Rotating phasor instead of a cos per entry.
                    let (mut c, mut s) = (phi.cos(), phi.sin());
                    let (cw, sw) = (w.cos(), w.sin());
                    for v in table.iter_mut() {
                        *v += amp * c;
                        let c2 = c * cw - s * sw;
                        s = s * cw + c * sw;
                        c = c2;
                    }
                }
            }
            Kind::Bars => {
                let mut raw = vec![0.0; LEN];
                let mut i = 0;
                let mut level = 1.0;
                while i < LEN {
                    let w = (2.0 + rng.uniform() * 18.0) / RES_DEG; // 2°…20° bars
                    let end = (i + w as usize).min(LEN);
                    raw[i..end].iter_mut().for_each(|v| *v = level);
                    level = -level;
                    i = end;
                }
                let half = (4.0 * sigma / RES_DEG) as isize;
                let ker: Vec<f64> = (-half..=half)
                    .map(|j| (-0.5 * (j as f64 * RES_DEG / sigma).powi(2)).exp())
                    .collect();
                let ks: f64 = ker.iter().sum();
                for (i, v) in table.iter_mut().enumerate() {
                    let mut acc = 0.0;
                    for (j, k) in ker.iter().enumerate() {
                        let idx =
                            (i as isize + j as isize - half).rem_euclid(LEN as isize) as usize;
                        acc += k * raw[idx];
                    }
                    *v = acc / ks;
                }
            }
        }
        // Normalise to zero mean, unit standard deviation.
        let mean = table.iter().sum::<f64>() / LEN as f64;
        let var = table.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / LEN as f64;
        let sd = var.sqrt();
        table.iter_mut().for_each(|v| *v = (*v - mean) / sd);
        Texture { table }
    }

    /// Value at angle `x_deg` (periodic, linear interpolation).
    pub fn at(&self, x_deg: f64) -> f64 {
        let p = (x_deg / RES_DEG).rem_euclid(LEN as f64);
        let i = p.floor() as usize;
        let f = p - i as f64;
        let a = self.table[i % LEN];
        let b = self.table[(i + 1) % LEN];
        a + (b - a) * f
    }
}

/// A synthetic retina moving over two textures (one per row).
pub struct Retina {
    rows: [Texture; 2],
    /// Reflectance contrast (standard deviation around 0.5).
    pub contrast: f64,
    /// Pixel noise, standard deviation in normalised units.
    pub noise: f64,
    /// 10-bit output codes.
    pub adc_bits: u32,
    /// Image displacement, degrees.
    pub s_deg: f64,
    /// Illuminance relative to the one the pixels are adapted to (1): it multiplies every
    /// reflectance before the pixels' Michaelis–Menten response, as a lamp's flicker does.
    pub light: f64,
    rng: Rng,
}

impl Retina {
    pub fn new(kind: Kind, seed: u64) -> Retina {
        Retina {
            rows: [
                Texture::new(kind, seed),
                Texture::new(kind, seed ^ 0xABCDEF),
            ],
            contrast: 0.25,
            noise: 0.002,
            adc_bits: 10,
            s_deg: 0.0,
            light: 1.0,
            rng: Rng::new(seed ^ 0x5555),
        }
    }

    /// Pixel outputs for the current displacement.
    pub fn pixels(&mut self) -> [f32; N_PIXELS] {
        let mut px = [0.0f32; N_PIXELS];
        let full = ((1u32 << self.adc_bits) - 1) as f64;
        for (k, p) in px.iter_mut().enumerate() {
            let row = &self.rows[k / 6];
            // Positive OF moves the image towards +x: pixel k sees the scene
            // point x_k − s, so p0 sees a feature before p1.
            let r =
                (0.5 + self.contrast * row.at(pixel_x_deg(k, 4.3) - self.s_deg)).clamp(0.02, 0.98);
            // Michaelis–Menten with the adaptation level at the mean (0.5), n = 1.
            let e = r * self.light;
            let v = e / (e + 0.5) + self.noise * self.rng.gauss();
            *p = ((v.clamp(0.0, 1.0) * full).round() / full) as f32;
        }
        px
    }

    /// Advances by `dt_s` at `of_dps` and returns the sample at time `t_us`.
    pub fn step(&mut self, t_us: i64, of_dps: f64, dt_s: f64) -> Sample {
        self.s_deg += of_dps * dt_s;
        Sample {
            t: TimeUs(t_us),
            px: self.pixels(),
        }
    }
}

/// Median of a slice (NaN-free).
pub fn median(v: &mut [f64]) -> f64 {
    v.sort_unstable_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}
