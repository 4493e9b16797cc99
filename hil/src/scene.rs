//! Scenes: reflectance patterns the retina looks at.
//!
//! Two kinds: a seeded procedural "natural-like" texture (octaves of value noise weighted so that the
//! amplitude spectrum falls as 1/f^α, α = 1 for natural images: equal variance in every octave), and
//! real photographed CC0 textures (grass, gravel,
//! brick; see `data/textures/README.md`), embedded in the binary and linearised from sRGB.
//! Coordinates are pattern metres; the optics turn them into angles for a viewing distance.

use crate::rng::Rng;

/// A reflectance pattern, periodic along x.
pub trait Surface {
    /// Reflectance in [0, 1] at pattern position (x, y), metres. `resolution_m` is the sampling step the
    /// caller uses: detail much finer than that may be left out (it would be averaged away anyway).
    fn reflectance(&self, x_m: f64, y_m: f64, resolution_m: f64) -> f64;
    /// Period along x, metres.
    fn period_x_m(&self) -> f64;
}

/// Errors building a scene.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// An embedded texture failed to decode (a build problem, not a user one).
    #[error("texture {name}: {reason}")]
    Texture {
        /// Texture name.
        name: &'static str,
        /// What went wrong.
        reason: String,
    },
    /// A configuration value is out of range.
    #[error("scene: {0}")]
    Config(String),
}

/// Which scene to look at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SceneKind {
    /// Procedural 1/f texture (seeded).
    Natural,
    /// Photographed grass (CC0).
    Grass,
    /// Photographed gravel (CC0).
    Gravel,
    /// Photographed brick wall (CC0): strong regular edges.
    Brick,
}

impl SceneKind {
    /// All kinds with their names, for the CLI.
    pub const ALL: [(SceneKind, &'static str); 4] = [
        (SceneKind::Natural, "natural"),
        (SceneKind::Grass, "grass"),
        (SceneKind::Gravel, "gravel"),
        (SceneKind::Brick, "brick"),
    ];

    /// Name as used on the command line.
    pub fn name(self) -> &'static str {
        SceneKind::ALL
            .iter()
            .find(|(k, _)| *k == self)
            .map(|(_, n)| *n)
            .unwrap_or("natural")
    }

    /// Parse a command-line name.
    pub fn from_name(name: &str) -> Option<Self> {
        SceneKind::ALL
            .iter()
            .find(|(_, n)| *n == name)
            .map(|(k, _)| *k)
    }
}

/// Parameters of the procedural texture.
#[derive(Debug, Clone, PartialEq)]
pub struct NaturalConfig {
    /// Period along x, metres. \[D\] 4 m (573° at 0.4 m; the flight's 14 m path crosses it ~3.5 times).
    pub period_m: f64,
    /// Longest wavelength (coarsest octave), metres. \[D\] 0.5 m.
    pub coarsest_m: f64,
    /// Shortest wavelength (finest octave), metres. \[D\] 1 mm (0.14° at 0.4 m, far below σ = 1.27°).
    pub finest_m: f64,
    /// Exponent α of the amplitude spectrum `A(f) ∝ 1/f^α`. \[D\] 1, natural images (Field 1987;
    /// measured α ≈ 0.8–1.5). In 2-D an octave's variance then scales as `f^(2 − 2α)`: α = 1 gives every
    /// octave the same amplitude (scale invariance).
    pub spectrum_exponent: f64,
    /// Mean reflectance. \[D\] 0.4.
    pub mean_reflectance: f64,
    /// RMS contrast (std / mean) of the reflectance. \[D\] 0.35, typical of natural ground scenes.
    pub rms_contrast: f64,
    /// Distance at which `period_m` applies, m. Nearer views get a texture with a proportionally
    /// shorter period (and coarsest wavelength), so the precomputed strip stays ≤ 573° long; the 1/f
    /// texture is scale-invariant, so only its band limits change. \[D\] 0.4 m.
    pub reference_distance_m: f64,
}

impl NaturalConfig {
    /// The configuration for a view at `distance_m` (see `reference_distance_m`).
    pub fn for_distance(&self, distance_m: f64) -> NaturalConfig {
        let scale = (distance_m / self.reference_distance_m).min(1.0);
        let period_m = self.period_m * scale;
        NaturalConfig {
            period_m,
            coarsest_m: self.coarsest_m.min(period_m),
            finest_m: self.finest_m.min(self.coarsest_m.min(period_m)),
            ..self.clone()
        }
    }
}

impl Default for NaturalConfig {
    fn default() -> Self {
        Self {
            period_m: 4.0,
            coarsest_m: 0.5,
            finest_m: 0.001,
            spectrum_exponent: 1.0,
            mean_reflectance: 0.4,
            rms_contrast: 0.35,
            reference_distance_m: 0.4,
        }
    }
}

/// Seeded procedural texture: Σ_o a_o·noise_o over octaves o, `a_o ∝ f_o^(1 − α)` (amplitude
/// spectrum ∝ 1/f^α).
#[derive(Debug, Clone)]
pub struct Natural {
    cfg: NaturalConfig,
    seed: u64,
    /// (cells per period along x, cells per metre, amplitude)
    octaves: Vec<(u64, f64, f64)>,
    norm: f64,
}

fn hash2(seed: u64, ix: u64, iy: i64) -> f64 {
    let mut z = seed
        ^ ix.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    // Uniform in [-1, 1).
    (z >> 11) as f64 * (2.0 / (1u64 << 53) as f64) - 1.0
}

#[inline]
fn quintic(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

impl Natural {
    /// Build a texture for `seed`.
    pub fn new(seed: u64, cfg: NaturalConfig) -> Result<Self, SceneError> {
        if !(cfg.period_m > 0.0
            && cfg.coarsest_m > 0.0
            && cfg.finest_m > 0.0
            && cfg.finest_m <= cfg.coarsest_m
            && cfg.coarsest_m <= cfg.period_m
            && (0.0..=3.0).contains(&cfg.spectrum_exponent))
        {
            return Err(SceneError::Config(format!(
                "natural texture needs 0 < finest_m ≤ coarsest_m ≤ period_m and 0 ≤ α ≤ 3, got {cfg:?}"
            )));
        }
        let mut octaves = Vec::new();
        let mut wavelength = cfg.coarsest_m;
        let mut sum_sq = 0.0;
        while wavelength >= cfg.finest_m * 0.999 {
            // Whole cells per period keep the texture seamless along x.
            let cells = (cfg.period_m / wavelength).round().max(1.0) as u64;
            let per_m = cells as f64 / cfg.period_m;
            let amp = libm::pow(per_m * cfg.coarsest_m, 1.0 - cfg.spectrum_exponent);
            sum_sq += amp * amp;
            octaves.push((cells, per_m, amp));
            wavelength /= 2.0;
        }
        let mut tex = Self {
            cfg,
            seed,
            octaves,
            norm: 1.0,
        };
        // Normalise to unit standard deviation, measured on 4096 seeded random points (deterministic).
        let mut rng = Rng::stream(seed, 0x5CE7E);
        let n = 4096;
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let x = rng.uniform() * tex.cfg.period_m;
            let y = (rng.uniform() - 0.5) * tex.cfg.period_m;
            let z = tex.raw(x, y, 0.0);
            s1 += z;
            s2 += z * z;
        }
        let mean = s1 / n as f64;
        let var = (s2 / n as f64 - mean * mean).max(1e-12 * sum_sq);
        tex.norm = 1.0 / var.sqrt();
        Ok(tex)
    }

    fn raw(&self, x_m: f64, y_m: f64, resolution_m: f64) -> f64 {
        let mut sum = 0.0;
        for (o, &(cells, per_m, amp)) in self.octaves.iter().enumerate() {
            // Octaves with wavelength below two sampling steps are averaged away by the optics.
            if 1.0 / per_m < 2.0 * resolution_m {
                break;
            }
            let seed = self
                .seed
                .wrapping_add((o as u64 + 1).wrapping_mul(0xA24B_AED4_963E_E407));
            let u = x_m * per_m;
            let v = y_m * per_m;
            let fu = libm::floor(u);
            let fv = libm::floor(v);
            let (tx, ty) = (quintic(u - fu), quintic(v - fv));
            let ix0 = (fu as i64).rem_euclid(cells as i64) as u64;
            let ix1 = (ix0 + 1) % cells;
            let iy0 = fv as i64;
            let a = hash2(seed, ix0, iy0);
            let b = hash2(seed, ix1, iy0);
            let c = hash2(seed, ix0, iy0 + 1);
            let d = hash2(seed, ix1, iy0 + 1);
            let top = a + (b - a) * tx;
            let bottom = c + (d - c) * tx;
            sum += amp * (top + (bottom - top) * ty);
        }
        sum
    }
}

impl Surface for Natural {
    fn reflectance(&self, x_m: f64, y_m: f64, resolution_m: f64) -> f64 {
        let z = self.raw(x_m, y_m, resolution_m) * self.norm;
        (self.cfg.mean_reflectance * (1.0 + self.cfg.rms_contrast * z)).clamp(0.02, 0.98)
    }
    fn period_x_m(&self) -> f64 {
        self.cfg.period_m
    }
}

/// A photographed texture: linear reflectance on a grid, mirror-tiled (seamless) in both directions.
#[derive(Debug, Clone)]
pub struct Image {
    width: usize,
    height: usize,
    texel_m: f64,
    data: Vec<f32>,
}

// Binary PGM (P5, 8-bit grey, sRGB-encoded): a lossless copy of the PNGs of
// `shared/data/textures/`, so that the simulator needs no image decoder (the bridge links it).
const GRASS_PGM: &[u8] = include_bytes!("../data/textures/grass.pgm");
const GRAVEL_PGM: &[u8] = include_bytes!("../data/textures/gravel.pgm");
const BRICK_PGM: &[u8] = include_bytes!("../data/textures/brick.pgm");

/// sRGB transfer function inverse: encoded value in [0, 1] → linear.
pub fn srgb_to_linear(c: f64) -> f64 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        libm::pow((c + 0.055) / 1.055, 2.4)
    }
}

impl Image {
    /// Decode a binary PGM (`P5`, maxval 255, sRGB-encoded grey) into linear reflectance.
    /// `width_m` is the physical width the image covers.
    pub fn from_pgm(name: &'static str, bytes: &[u8], width_m: f64) -> Result<Self, SceneError> {
        let err = |reason: String| SceneError::Texture { name, reason };
        // Header: "P5", width, height, maxval, separated by whitespace, then one whitespace byte.
        let mut fields = [0usize; 3];
        let mut pos = 2;
        if bytes.get(..2) != Some(b"P5") {
            return Err(err("not a binary PGM (P5)".into()));
        }
        for f in fields.iter_mut() {
            while bytes.get(pos).is_some_and(u8::is_ascii_whitespace) {
                pos += 1;
            }
            let start = pos;
            while bytes.get(pos).is_some_and(u8::is_ascii_digit) {
                pos += 1;
            }
            *f = std::str::from_utf8(&bytes[start..pos])
                .ok()
                .and_then(|t| t.parse().ok())
                .ok_or_else(|| err("bad PGM header".into()))?;
        }
        let [w, h, maxval] = fields;
        if maxval != 255 {
            return Err(err(format!("maxval {maxval}: only 8-bit PGM is supported")));
        }
        let data = bytes
            .get(pos + 1..)
            .filter(|d| d.len() == w * h)
            .ok_or_else(|| err("truncated image data".into()))?;
        if w < 2 || h < 2 || !width_m.is_finite() || width_m <= 0.0 {
            return Err(err(format!("bad size {w}x{h} / width {width_m} m")));
        }
        let lut: Vec<f32> = (0..256)
            .map(|c| srgb_to_linear(c as f64 / 255.0) as f32)
            .collect();
        Ok(Self {
            width: w,
            height: h,
            texel_m: width_m / w as f64,
            data: data.iter().map(|&c| lut[c as usize]).collect(),
        })
    }

    /// One of the embedded textures.
    pub fn embedded(kind: SceneKind, width_m: f64) -> Result<Self, SceneError> {
        match kind {
            SceneKind::Grass => Self::from_pgm("grass.pgm", GRASS_PGM, width_m),
            SceneKind::Gravel => Self::from_pgm("gravel.pgm", GRAVEL_PGM, width_m),
            SceneKind::Brick => Self::from_pgm("brick.pgm", BRICK_PGM, width_m),
            SceneKind::Natural => Err(SceneError::Config(
                "the natural scene is procedural, not an image".into(),
            )),
        }
    }

    fn texel(&self, ix: i64, iy: i64) -> f64 {
        // Mirror tiling: period 2·n, seamless.
        let mirror = |i: i64, n: usize| {
            let p = 2 * n as i64;
            let m = i.rem_euclid(p) as usize;
            if m < n { m } else { 2 * n - 1 - m }
        };
        f64::from(self.data[mirror(iy, self.height) * self.width + mirror(ix, self.width)])
    }
}

impl Surface for Image {
    fn reflectance(&self, x_m: f64, y_m: f64, _resolution_m: f64) -> f64 {
        // y = 0 is the middle row of the image.
        let u = x_m / self.texel_m - 0.5;
        let v = y_m / self.texel_m + self.height as f64 / 2.0 - 0.5;
        let (fu, fv) = (libm::floor(u), libm::floor(v));
        let (tx, ty) = (u - fu, v - fv);
        let (ix, iy) = (fu as i64, fv as i64);
        let top = self.texel(ix, iy) + (self.texel(ix + 1, iy) - self.texel(ix, iy)) * tx;
        let bottom =
            self.texel(ix, iy + 1) + (self.texel(ix + 1, iy + 1) - self.texel(ix, iy + 1)) * tx;
        top + (bottom - top) * ty
    }
    fn period_x_m(&self) -> f64 {
        2.0 * self.width as f64 * self.texel_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_texture_is_seeded_periodic_and_has_the_asked_contrast() {
        let cfg = NaturalConfig::default();
        let a = Natural::new(3, cfg.clone()).unwrap();
        let b = Natural::new(3, cfg.clone()).unwrap();
        let c = Natural::new(4, cfg.clone()).unwrap();
        assert_eq!(
            a.reflectance(0.123, 0.01, 0.0),
            b.reflectance(0.123, 0.01, 0.0)
        );
        assert_ne!(
            a.reflectance(0.123, 0.01, 0.0),
            c.reflectance(0.123, 0.01, 0.0)
        );
        let x = 0.777;
        assert!(
            (a.reflectance(x, 0.02, 0.0) - a.reflectance(x + cfg.period_m, 0.02, 0.0)).abs() < 1e-9
        );
        let n = 20_000;
        let vals: Vec<f64> = (0..n)
            .map(|i| a.reflectance(i as f64 * cfg.period_m / n as f64, 0.0, 0.0))
            .collect();
        let mean = vals.iter().sum::<f64>() / n as f64;
        let sd = (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        assert!((mean - 0.4).abs() < 0.08, "mean {mean}");
        assert!(
            sd / mean > 0.15 && sd / mean < 0.6,
            "contrast {}",
            sd / mean
        );
    }

    #[test]
    fn embedded_textures_decode_and_are_linear() {
        for kind in [SceneKind::Grass, SceneKind::Gravel, SceneKind::Brick] {
            let img = Image::embedded(kind, 1.0).unwrap();
            assert_eq!((img.width, img.height), (512, 512));
            assert!(img.data.iter().all(|v| (0.0..=1.0).contains(v)));
            let mean = img.data.iter().map(|&v| f64::from(v)).sum::<f64>() / img.data.len() as f64;
            assert!(mean > 0.01 && mean < 0.9, "{kind:?} mean {mean}");
            assert!((img.period_x_m() - 2.0).abs() < 1e-12);
        }
        assert!((srgb_to_linear(0.5) - 0.214).abs() < 1e-3);
        assert!(Image::from_pgm("x", b"P5\n2 2\n255\n\x00\x01\x02", 1.0).is_err());
        assert!(Image::from_pgm("x", b"P6\n2 2\n255\n\x00\x01\x02\x03", 1.0).is_err());
        assert!(Image::from_pgm("x", b"P5\n2 2\n255\n\x00\x01\x02\x03", 1.0).is_ok());
    }

    /// The embedded PGMs are the shared PNGs, pixel for pixel (checked where `shared/` is present).
    #[test]
    fn embedded_pgms_are_the_shared_pngs() {
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/textures");
        for (name, pgm) in [
            ("grass", GRASS_PGM),
            ("gravel", GRAVEL_PGM),
            ("brick", BRICK_PGM),
        ] {
            let Ok(bytes) = std::fs::read(dir.join(format!("{name}.png"))) else {
                eprintln!("skipped: {} not found", dir.display());
                return;
            };
            let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
                .read_info()
                .unwrap();
            let mut buf = vec![0u8; reader.output_buffer_size().unwrap()];
            let info = reader.next_frame(&mut buf).unwrap();
            assert_eq!(
                (info.width, info.height, info.color_type),
                (512, 512, png::ColorType::Grayscale)
            );
            assert_eq!(&pgm[pgm.len() - 512 * 512..], &buf[..512 * 512], "{name}");
        }
    }
}
