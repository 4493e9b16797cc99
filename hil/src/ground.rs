//! An unbounded flat textured ground, in metres (north, east), looked up already blurred by the
//! pixels' Gaussian acceptance.
//!
//! A pixel with a Gaussian angular sensitivity of σ_θ (Δρ = 3° FWHM → σ_θ = 1.274° = 0.0222 rad) sees
//! the ground at range ρ blurred by a Gaussian of σ ≈ ρ·σ_θ: 6.7 mm at 0.3 m, 3.3 cm at 1.5 m, 0.89 m at
//! 40 m. Heights of 0.3–40 m therefore need texture over more than three decades of scale, and a
//! lookup that costs the same whatever σ. So the ground is a sum of **layers**, each a periodic image
//! stored as a Gaussian pyramid (mip-map): level 0 is the image, level l + 1 is level l blurred and
//! decimated by 2, with a total blur of σ_l = 1 texel of its own (2^l texels of level 0). A lookup at
//! σ interpolates bilinearly in the two levels around σ and blends them with the weight that gives
//! the blend kernel exactly the variance σ² (counting the texel²/6 a bilinear reconstruction adds):
//! 16 texel reads per layer, whatever σ.
//!
//! The default layers ([`GroundConfig::default`]):
//! - two photographs (the embedded CC0 textures, linearised, mirror-tiled so they are seamless):
//!   grass covering **2 m** (3.9 mm per texel, period 4 m) and gravel covering **6 m** (1.2 cm per
//!   texel, period 12 m), rotated against each other;
//! - a procedural 1/f texture: 12 octaves of seeded value noise ([`crate::rng`]) with cells from
//!   **5 mm to 10.24 m** (dominant wavelengths ≈ 2 cells: ≈ 1 cm to ≈ 20 m), equal variance per octave
//!   (the amplitude spectrum of natural images, ∝ 1/f), three octaves per 512 × 512 layer; the layers'
//!   periods are 0.64 m, 5.1 m, 41 m and 328 m, each layer rotated and shifted at random (seeded) so
//!   that no two repeat along the same axis.
//!
//! Blurring is linear, so the layers, stored as zero-mean relative contrasts, are blurred one by one
//! and summed: `R = R̄·(1 + Σ layers)`, clamped to [0.01, 0.99] (rarely reached).
//! The result keeps an RMS contrast ≥ 0.1 for every height in 0.3–40 m (unit tests), far above
//! what the 10-bit pixels resolve (`R/(R + R̄)` moves by ≈ 1023/4 codes per unit of contrast).

use core::f64::consts::{PI, TAU};

use crate::rng::Rng;
use crate::scene::{Image, SceneError, SceneKind, Surface};

/// Variance a bilinear reconstruction adds, texels² per axis (a tent kernel one texel wide).
const BILINEAR_VAR_TEXELS2: f64 = 1.0 / 6.0;

/// Errors building a ground.
#[derive(Debug, thiserror::Error)]
pub enum GroundError {
    /// A configuration value is out of range.
    #[error("ground: {0}")]
    Config(String),
    /// An embedded texture failed to decode.
    #[error(transparent)]
    Scene(#[from] SceneError),
}

/// One level of a pyramid: `n × n` texels of `texel_m`, periodic.
#[derive(Debug, Clone)]
struct Level {
    n: usize,
    mask: usize,
    inv_texel: f64,
    /// Total blur of a bilinear lookup in this level, m (σ of the level + the reconstruction).
    sigma_eff_m: f64,
    data: Vec<f32>,
}

impl Level {
    #[inline]
    fn bilinear(&self, u_m: f64, v_m: f64) -> f64 {
        // Texel i covers [i, i + 1) texels; its value sits at its centre.
        let x = u_m * self.inv_texel - 0.5;
        let y = v_m * self.inv_texel - 0.5;
        let (fx, fy) = (floor_i64(x), floor_i64(y));
        let (tx, ty) = (x - fx as f64, y - fy as f64);
        // Two's complement: `& mask` wraps negative indices too (n is a power of two).
        let ix0 = (fx as usize) & self.mask;
        let iy0 = (fy as usize) & self.mask;
        let ix1 = (ix0 + 1) & self.mask;
        let iy1 = (iy0 + 1) & self.mask;
        let (r0, r1) = (iy0 * self.n, iy1 * self.n);
        let d = &self.data;
        let a = f64::from(d[r0 + ix0]);
        let b = f64::from(d[r0 + ix1]);
        let c = f64::from(d[r1 + ix0]);
        let e = f64::from(d[r1 + ix1]);
        let top = a + (b - a) * tx;
        let bottom = c + (e - c) * tx;
        top + (bottom - top) * ty
    }
}

/// ⌊x⌋ as an integer, exact for |x| < 2⁶³ (a cast and a compare: the lookups' hot path; `libm::floor`
/// is a call). NaN gives 0.
#[inline]
fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

fn gaussian_taps(sigma_texels: f64) -> (i64, Vec<f64>) {
    // Taps at offsets k − 0.5 (k = −r+1 ..= r) from the point between two texels.
    let r = libm::ceil(3.5 * sigma_texels) as i64 + 1;
    let mut w: Vec<f64> = (-r + 1..=r)
        .map(|k| {
            let u = k as f64 - 0.5;
            libm::exp(-0.5 * u * u / (sigma_texels * sigma_texels))
        })
        .collect();
    let sum: f64 = w.iter().sum();
    w.iter_mut().for_each(|x| *x /= sum);
    (r, w)
}

/// Blur a periodic `n × n` image by a Gaussian of `sigma_texels` and decimate it by 2, each output
/// texel centred between two input texels (so the pyramid stays aligned: output texel j covers input
/// texels 2j and 2j + 1).
fn blur_decimate(src: &[f32], n: usize, sigma_texels: f64) -> Vec<f32> {
    let m = n / 2;
    let (r, w) = gaussian_taps(sigma_texels);
    // n is a power of two: `& (n − 1)` wraps, negative indices included (two's complement).
    let mask = n - 1;
    let wrap = |i: i64| (i as usize) & mask;
    // Horizontal: n rows × m columns.
    let mut tmp = vec![0.0f64; n * m];
    for y in 0..n {
        let row = &src[y * n..(y + 1) * n];
        for j in 0..m {
            let base = 2 * j as i64 - r + 1;
            let mut s = 0.0;
            for (k, wk) in w.iter().enumerate() {
                s += wk * f64::from(row[wrap(base + k as i64)]);
            }
            tmp[y * m + j] = s;
        }
    }
    // Vertical: m rows × m columns.
    let mut out = vec![0.0f32; m * m];
    for jy in 0..m {
        let base = 2 * jy as i64 - r + 1;
        for jx in 0..m {
            let mut s = 0.0;
            for (k, wk) in w.iter().enumerate() {
                s += wk * tmp[wrap(base + k as i64) * m + jx];
            }
            out[jy * m + jx] = s as f32;
        }
    }
    out
}

/// A periodic image on the ground with its Gaussian pyramid, placed by a rotation and a shift.
#[derive(Debug, Clone)]
pub struct MipLayer {
    levels: Vec<Level>,
    cos: f64,
    sin: f64,
    u0_m: f64,
    v0_m: f64,
    texel_m: f64,
}

impl MipLayer {
    /// A layer from a periodic `size × size` image (row-major, `data[v·size + u]`, size a power of
    /// two ≥ 2) of texels `texel_m` wide. Ground point (n, e) maps to image coordinates
    /// `u = cos a·n + sin a·e + u0`, `v = −sin a·n + cos a·e + v0` (metres), `a = angle_rad`.
    pub fn new(
        texel_m: f64,
        size: usize,
        data: Vec<f32>,
        angle_rad: f64,
        offset_m: (f64, f64),
    ) -> Result<Self, GroundError> {
        if !(size >= 2 && size.is_power_of_two() && data.len() == size * size) {
            return Err(GroundError::Config(format!(
                "a layer needs a power-of-two size ≥ 2 and size² values, got size {size} and {} values",
                data.len()
            )));
        }
        let finite = texel_m.is_finite()
            && angle_rad.is_finite()
            && offset_m.0.is_finite()
            && offset_m.1.is_finite()
            && data.iter().all(|v| v.is_finite());
        if !(finite && texel_m > 0.0) {
            return Err(GroundError::Config(
                "a layer needs a positive texel size and finite values".into(),
            ));
        }
        let mut levels = vec![Level {
            n: size,
            mask: size - 1,
            inv_texel: 1.0 / texel_m,
            sigma_eff_m: texel_m * libm::sqrt(BILINEAR_VAR_TEXELS2),
            data,
        }];
        let mut texel = texel_m;
        let mut sigma_m = 0.0;
        while let Some(prev) = levels.last().filter(|l| l.n >= 2) {
            // The next level's blur is one of its texels (two of this level's): aliasing at its
            // Nyquist wavelength is then exp(−2π²·(1/2)²) ≈ 0.7 %.
            let target = 2.0 * texel;
            let inc_texels = libm::sqrt(target * target - sigma_m * sigma_m) / texel;
            let data = blur_decimate(&prev.data, prev.n, inc_texels);
            let n = prev.n / 2;
            texel *= 2.0;
            sigma_m = target;
            levels.push(Level {
                n,
                mask: n - 1,
                inv_texel: 1.0 / texel,
                sigma_eff_m: libm::sqrt(sigma_m * sigma_m + BILINEAR_VAR_TEXELS2 * texel * texel),
                data,
            });
        }
        let (sin, cos) = libm::sincos(angle_rad);
        Ok(Self {
            levels,
            cos,
            sin,
            u0_m: offset_m.0,
            v0_m: offset_m.1,
            texel_m,
        })
    }

    /// Level-0 texel size, m.
    pub fn texel_m(&self) -> f64 {
        self.texel_m
    }

    /// Period of the layer, m.
    pub fn period_m(&self) -> f64 {
        self.texel_m * self.levels[0].n as f64
    }

    /// The blur of each pyramid level as looked up, m (σ of the level and of the bilinear
    /// reconstruction): the σ a lookup can give without blending.
    pub fn level_sigmas_m(&self) -> Vec<f64> {
        self.levels.iter().map(|l| l.sigma_eff_m).collect()
    }

    /// The layer at ground point (north, east), blurred by a Gaussian of `sigma_m`. Below the finest
    /// level's own blur (≈ 0.41 texel) the result is that level's; above the coarsest level's, the
    /// layer's mean.
    #[inline]
    pub fn at(&self, north_m: f64, east_m: f64, sigma_m: f64) -> f64 {
        let u = self.cos * north_m + self.sin * east_m + self.u0_m;
        let v = -self.sin * north_m + self.cos * east_m + self.v0_m;
        let lv = &self.levels;
        // A NaN σ goes to the finest level too.
        if sigma_m.is_nan() || sigma_m <= lv[0].sigma_eff_m {
            return lv[0].bilinear(u, v);
        }
        let top = lv.len() - 1;
        if sigma_m >= lv[top].sigma_eff_m {
            return f64::from(lv[top].data[0]);
        }
        let mut l = 0;
        while lv[l + 1].sigma_eff_m <= sigma_m {
            l += 1;
        }
        let (a, b) = (&lv[l], &lv[l + 1]);
        let (sa2, sb2) = (a.sigma_eff_m * a.sigma_eff_m, b.sigma_eff_m * b.sigma_eff_m);
        // Variance-matched blend: w·σa² + (1 − w)·σb² = σ².
        let w = (sb2 - sigma_m * sigma_m) / (sb2 - sa2);
        let vb = if b.n == 1 {
            f64::from(b.data[0])
        } else {
            b.bilinear(u, v)
        };
        w * a.bilinear(u, v) + (1.0 - w) * vb
    }
}

/// A photograph laid on the ground.
#[derive(Debug, Clone, PartialEq)]
pub struct PhotoLayer {
    /// Which embedded photograph (grass, gravel or brick).
    pub kind: SceneKind,
    /// Width (and height) the 512 × 512 photograph covers, m; mirror-tiled, so the period is twice that.
    pub width_m: f64,
    /// Weight of its relative contrast `P/P̄ − 1` in the ground (the photographs' own RMS contrast is
    /// ≈ 0.55–0.6 once linearised).
    pub weight: f64,
    /// Rotation on the ground, degrees.
    pub angle_deg: f64,
}

/// The procedural 1/f texture.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseConfig {
    /// Cell of the finest octave, m. \[D\] 5 mm (wavelengths ≈ 1 cm: 1.5 σ at 0.3 m).
    pub finest_cell_m: f64,
    /// Number of octaves (each doubles the cell). \[D\] 12: up to 10.24 m cells, ≈ 20 m wavelengths.
    pub octaves: u32,
    /// Exponent α of the amplitude spectrum `A(f) ∝ 1/f^α`. \[D\] 1 (natural images; equal variance per
    /// octave in 2-D).
    pub spectrum_exponent: f64,
    /// RMS relative contrast of all octaves together. \[D\] 0.3.
    pub rms_contrast: f64,
}

impl Default for NoiseConfig {
    fn default() -> Self {
        Self {
            finest_cell_m: 0.005,
            octaves: 12,
            spectrum_exponent: 1.0,
            rms_contrast: 0.3,
        }
    }
}

/// What a textured ground is made of.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundConfig {
    /// Mean reflectance R̄. \[D\] 0.3 (grass, bare soil ≈ 0.2–0.3).
    pub mean_reflectance: f64,
    /// Photographs. \[D\] grass over 2 m (weight 0.4) and gravel over 6 m (weight 0.3, turned 37°).
    pub photos: Vec<PhotoLayer>,
    /// The procedural texture; `None` for photographs only.
    pub noise: Option<NoiseConfig>,
}

impl Default for GroundConfig {
    fn default() -> Self {
        Self {
            mean_reflectance: 0.3,
            photos: vec![
                PhotoLayer {
                    kind: SceneKind::Grass,
                    width_m: 2.0,
                    weight: 0.4,
                    angle_deg: 0.0,
                },
                PhotoLayer {
                    kind: SceneKind::Gravel,
                    width_m: 6.0,
                    weight: 0.3,
                    angle_deg: 37.0,
                },
            ],
            noise: Some(NoiseConfig::default()),
        }
    }
}

/// Octaves per procedural layer, and the layers' size: 512² texels, 4 texels per finest cell, so the
/// coarsest octave of a layer has 32 cells per period.
const NOISE_OCTAVES_PER_LAYER: u32 = 3;
const NOISE_TILE: usize = 512;
const NOISE_TEXELS_PER_CELL: usize = 4;

#[inline]
fn quintic(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// One octave of periodic value noise (cells × cells lattice of normal deviates, quintic
/// interpolation), sampled at the texel centres of a `tile × tile` image, normalised to zero mean and
/// unit standard deviation.
fn value_noise_octave(rng: &mut Rng, tile: usize, texels_per_cell: usize) -> Vec<f64> {
    let cells = tile / texels_per_cell;
    let lattice: Vec<f64> = (0..cells * cells).map(|_| rng.normal()).collect();
    // Per-texel interpolation weights along one axis (the same for x and y).
    let axis: Vec<(usize, usize, f64)> = (0..tile)
        .map(|i| {
            let x = (i as f64 + 0.5) / texels_per_cell as f64;
            let c = libm::floor(x);
            let c0 = (c as usize) % cells;
            (c0, (c0 + 1) % cells, quintic(x - c))
        })
        .collect();
    let mut out = vec![0.0; tile * tile];
    for (y, &(cy0, cy1, ty)) in axis.iter().enumerate() {
        for (x, &(cx0, cx1, tx)) in axis.iter().enumerate() {
            let a = lattice[cy0 * cells + cx0];
            let b = lattice[cy0 * cells + cx1];
            let c = lattice[cy1 * cells + cx0];
            let d = lattice[cy1 * cells + cx1];
            let top = a + (b - a) * tx;
            let bottom = c + (d - c) * tx;
            out[y * tile + x] = top + (bottom - top) * ty;
        }
    }
    let n = out.len() as f64;
    let mean = out.iter().sum::<f64>() / n;
    let sd = libm::sqrt(out.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n).max(1e-12);
    out.iter_mut().for_each(|v| *v = (*v - mean) / sd);
    out
}

/// A flat ground: uniform, or a sum of blurred-on-demand layers.
#[derive(Debug, Clone)]
pub struct Ground {
    mean: f64,
    layers: Vec<MipLayer>,
}

impl Ground {
    /// A featureless ground of uniform reflectance (nothing to see, whatever the motion).
    pub fn uniform(reflectance: f64) -> Result<Self, GroundError> {
        Self::from_layers(reflectance, Vec::new())
    }

    /// A ground `R̄·(1 + Σ layers)` from layers of zero-mean relative contrast.
    pub fn from_layers(mean_reflectance: f64, layers: Vec<MipLayer>) -> Result<Self, GroundError> {
        if !(mean_reflectance > 0.0 && mean_reflectance <= 1.0) {
            return Err(GroundError::Config(format!(
                "mean reflectance must be in (0, 1], got {mean_reflectance}"
            )));
        }
        Ok(Self {
            mean: mean_reflectance,
            layers,
        })
    }

    /// The textured ground of `cfg`, its random placements and noise drawn from `seed`.
    pub fn textured(cfg: &GroundConfig, seed: u64) -> Result<Self, GroundError> {
        let mut rng = Rng::new(seed);
        let mut layers = Vec::new();
        for photo in &cfg.photos {
            if !(photo.width_m.is_finite()
                && photo.width_m > 0.0
                && photo.weight.is_finite()
                && photo.weight >= 0.0
                && photo.angle_deg.is_finite())
            {
                return Err(GroundError::Config(format!("bad photo layer {photo:?}")));
            }
            let img = Image::embedded(photo.kind, photo.width_m)?;
            // The embedded photographs are 512 × 512; their mirror tiling has period 1024 texels.
            let n = 512usize;
            let texel = photo.width_m / n as f64;
            let size = 2 * n;
            let mut data = Vec::with_capacity(size * size);
            for j in 0..size {
                // The image's y = 0 is its middle row: texel row j's centre is at (j + 0.5 − n/2)·texel.
                let y = (j as f64 + 0.5 - n as f64 / 2.0) * texel;
                for i in 0..size {
                    data.push(img.reflectance((i as f64 + 0.5) * texel, y, 0.0));
                }
            }
            let mean = data.iter().sum::<f64>() / data.len() as f64;
            if mean <= 0.0 {
                return Err(GroundError::Config(format!(
                    "photo {:?} is black",
                    photo.kind
                )));
            }
            let rel = data
                .iter()
                .map(|&r| (photo.weight * (r / mean - 1.0)) as f32)
                .collect();
            let period = size as f64 * texel;
            let offset = (rng.uniform() * period, rng.uniform() * period);
            layers.push(MipLayer::new(
                texel,
                size,
                rel,
                photo.angle_deg.to_radians(),
                offset,
            )?);
        }
        if let Some(nc) = &cfg.noise {
            layers.extend(noise_layers(nc, &mut rng)?);
        }
        Self::from_layers(cfg.mean_reflectance, layers)
    }

    /// Mean reflectance R̄ (what a ray that never meets the ground, or an infinite blur, sees).
    pub fn mean_reflectance(&self) -> f64 {
        self.mean
    }

    /// The layers (for inspection: periods, texel sizes).
    pub fn layers(&self) -> &[MipLayer] {
        &self.layers
    }

    /// Reflectance at ground point (north, east), m, blurred by a Gaussian of `sigma_m` metres.
    #[inline]
    pub fn reflectance(&self, north_m: f64, east_m: f64, sigma_m: f64) -> f64 {
        if self.layers.is_empty() {
            return self.mean;
        }
        let rel: f64 = self
            .layers
            .iter()
            .map(|l| l.at(north_m, east_m, sigma_m))
            .sum();
        let r = self.mean * (1.0 + rel);
        // A NaN position (never from a validated pose) sees the mean rather than poisoning the pixels.
        if r.is_nan() {
            self.mean
        } else {
            r.clamp(0.01, 0.99)
        }
    }
}

fn noise_layers(nc: &NoiseConfig, rng: &mut Rng) -> Result<Vec<MipLayer>, GroundError> {
    if !(nc.finest_cell_m.is_finite()
        && nc.finest_cell_m > 0.0
        && (1..=24).contains(&nc.octaves)
        && (0.0..=3.0).contains(&nc.spectrum_exponent)
        && nc.rms_contrast.is_finite()
        && nc.rms_contrast >= 0.0)
    {
        return Err(GroundError::Config(format!(
            "noise needs a positive finest cell, 1–24 octaves, 0 ≤ α ≤ 3 and a contrast ≥ 0, got {nc:?}"
        )));
    }
    // Amplitude of octave o ∝ f^(1 − α) = cell^(α − 1); normalised so all of them give rms_contrast.
    let amps: Vec<f64> = (0..nc.octaves)
        .map(|o| libm::pow(2f64.powi(o as i32), nc.spectrum_exponent - 1.0))
        .collect();
    let norm = nc.rms_contrast / libm::sqrt(amps.iter().map(|a| a * a).sum::<f64>());
    let mut layers = Vec::new();
    let mut o = 0;
    while o < nc.octaves {
        let texel = nc.finest_cell_m * 2f64.powi(o as i32) / NOISE_TEXELS_PER_CELL as f64;
        let mut sum = vec![0.0; NOISE_TILE * NOISE_TILE];
        let in_layer = NOISE_OCTAVES_PER_LAYER.min(nc.octaves - o);
        for k in 0..in_layer {
            let tpc = NOISE_TEXELS_PER_CELL << k;
            let oct = value_noise_octave(rng, NOISE_TILE, tpc);
            let a = norm * amps[(o + k) as usize];
            sum.iter_mut().zip(&oct).for_each(|(s, v)| *s += a * v);
        }
        let period = NOISE_TILE as f64 * texel;
        let angle = rng.uniform() * TAU;
        let offset = (rng.uniform() * period, rng.uniform() * period);
        layers.push(MipLayer::new(
            texel,
            NOISE_TILE,
            sum.into_iter().map(|v| v as f32).collect(),
            angle,
            offset,
        )?);
        o += in_layer;
    }
    Ok(layers)
}

/// Gaussian attenuation of a sinusoid of wavelength λ by a blur of σ: `exp(−2π²σ²/λ²)`.
pub fn gaussian_attenuation(sigma_m: f64, wavelength_m: f64) -> f64 {
    libm::exp(-2.0 * PI * PI * sigma_m * sigma_m / (wavelength_m * wavelength_m))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grating `cos(2π·u/λ)` on a periodic layer of `size` texels, λ = `period_texels` texels.
    fn grating(size: usize, period_texels: usize, angle: f64) -> MipLayer {
        let data = (0..size * size)
            .map(|i| {
                let u = (i % size) as f64 + 0.5;
                libm::cos(TAU * u / period_texels as f64) as f32
            })
            .collect();
        MipLayer::new(0.01, size, data, angle, (0.0, 0.0)).unwrap()
    }

    /// Amplitude of the blurred grating: half the peak-to-peak along u over one period.
    fn amplitude(l: &MipLayer, wavelength: f64, sigma: f64, angle: f64) -> f64 {
        let (s, c) = libm::sincos(angle);
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for i in 0..400 {
            let u = wavelength * i as f64 / 400.0 + 0.0123;
            // u along the rotated axis: (n, e) = u·(cos a, sin a).
            let v = l.at(u * c, u * s, sigma);
            lo = lo.min(v);
            hi = hi.max(v);
        }
        (hi - lo) / 2.0
    }

    #[test]
    fn blurred_lookup_attenuates_a_grating_like_a_gaussian() {
        // λ = 32 texels of 1 cm = 0.32 m, on a 256-texel layer.
        let lambda = 0.32;
        let mut worst: f64 = 0.0;
        for angle in [0.0, 0.7] {
            let l = grating(256, 32, angle);
            for sigma in [0.001, 0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08] {
                let want = gaussian_attenuation(sigma, lambda);
                let got = amplitude(&l, lambda, sigma, angle);
                // Level 0 cannot sharpen below its own reconstruction blur (0.41 texel).
                let floor = gaussian_attenuation(0.01 * BILINEAR_VAR_TEXELS2.sqrt(), lambda);
                let want = want.min(floor);
                assert!(
                    (got - want).abs() < 0.04,
                    "σ = {sigma} m, angle {angle}: amplitude {got:.4}, Gaussian {want:.4}"
                );
                worst = worst.max((got - want).abs());
            }
            // Far beyond the grating: its mean, 0.
            assert!(amplitude(&l, lambda, 1.0, angle) < 1e-3);
        }
        eprintln!("grating λ = 32 texels: worst |amplitude − Gaussian| = {worst:.4}");
    }

    #[test]
    fn pyramid_levels_are_one_texel_of_blur_each_and_preserve_the_mean() {
        let l = grating(64, 8, 0.0);
        let s = l.level_sigmas_m();
        assert_eq!(s.len(), 7); // 64, 32, …, 1
        assert!((s[0] - 0.01 * (1.0f64 / 6.0).sqrt()).abs() < 1e-12);
        for (i, &si) in s.iter().enumerate().skip(1) {
            let texel = 0.01 * 2f64.powi(i as i32);
            assert!((si - texel * (7.0f64 / 6.0).sqrt()).abs() < 1e-12);
        }
        assert!((l.period_m() - 0.64).abs() < 1e-12);
        // Mean of a grating is 0 at every blur.
        for sigma in [0.0, 0.01, 0.05] {
            let n = 64;
            let mean: f64 = (0..n)
                .map(|i| l.at(0.64 * i as f64 / n as f64 + 0.001, 0.3, sigma))
                .sum::<f64>()
                / n as f64;
            assert!(mean.abs() < 1e-3, "σ {sigma}: mean {mean}");
        }
        assert!(MipLayer::new(0.01, 3, vec![0.0; 9], 0.0, (0.0, 0.0)).is_err());
        assert!(MipLayer::new(0.0, 2, vec![0.0; 4], 0.0, (0.0, 0.0)).is_err());
        assert!(MipLayer::new(0.01, 2, vec![f32::NAN; 4], 0.0, (0.0, 0.0)).is_err());
    }

    /// RMS contrast (std/mean) of the blurred ground seen from `h` (σ = h·σ_θ), along a line sampled
    /// every 0.7 σ over 2000 points, in a few directions.
    fn contrast_at_height(g: &Ground, h: f64) -> f64 {
        let sigma = h * 1.274f64.to_radians();
        let mut v = Vec::new();
        for dir in [0.0f64, 1.0, 2.2] {
            let (s, c) = dir.sin_cos();
            for i in 0..2000 {
                let d = 0.7 * sigma * i as f64;
                v.push(g.reflectance(3.0 + d * c, -7.0 + d * s, sigma));
            }
        }
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        sd / m
    }

    #[test]
    fn default_ground_has_visible_contrast_from_0_3_to_40_m() {
        let g = Ground::textured(&GroundConfig::default(), 1).unwrap();
        assert_eq!(g.layers().len(), 2 + 4);
        for h in [0.3, 0.6, 1.5, 4.0, 10.0, 20.0, 40.0] {
            let c = contrast_at_height(&g, h);
            eprintln!("height {h:5.1} m: blurred RMS contrast {c:.3}");
            assert!((0.1..0.7).contains(&c), "height {h} m: contrast {c}");
        }
        // Seeded: same seed same ground, another seed another one.
        let g2 = Ground::textured(&GroundConfig::default(), 1).unwrap();
        let g3 = Ground::textured(&GroundConfig::default(), 2).unwrap();
        assert_eq!(
            g.reflectance(1.1, 2.2, 0.03),
            g2.reflectance(1.1, 2.2, 0.03)
        );
        assert_ne!(
            g.reflectance(1.1, 2.2, 0.03),
            g3.reflectance(1.1, 2.2, 0.03)
        );
        // Unbounded: far away it still has texture and stays in range.
        let far: Vec<f64> = (0..50)
            .map(|i| g.reflectance(1e5 + i as f64 * 0.05, -3e4, 0.03))
            .collect();
        assert!(far.iter().all(|r| (0.01..=0.99).contains(r)));
        assert!(far.iter().any(|&r| (r - far[0]).abs() > 0.01));
    }

    #[test]
    fn uniform_ground_is_featureless_and_bad_configs_are_refused() {
        let g = Ground::uniform(0.3).unwrap();
        assert_eq!(g.reflectance(12.0, -5.0, 0.0), 0.3);
        assert_eq!(g.reflectance(-1e6, 3.0, 10.0), 0.3);
        let t = Ground::textured(&GroundConfig::default(), 3).unwrap();
        assert_eq!(t.reflectance(f64::NAN, 1.0, 0.01), t.mean_reflectance());
        assert!((0.01..=0.99).contains(&t.reflectance(1.0, 1.0, f64::NAN)));
        assert!(Ground::uniform(0.0).is_err() && Ground::uniform(1.5).is_err());
        let mut cfg = GroundConfig::default();
        cfg.photos[0].width_m = -1.0;
        assert!(Ground::textured(&cfg, 1).is_err());
        let cfg = GroundConfig {
            noise: Some(NoiseConfig {
                octaves: 0,
                ..NoiseConfig::default()
            }),
            ..GroundConfig::default()
        };
        assert!(Ground::textured(&cfg, 1).is_err());
    }
}
