//! The slow-motion method: optical flow from 0 to ~30 °/s, where time of travel is blind.
//!
//! A Lucas–Kanade least squares over the hexagonal lattice of the 12 **raw** pixels (not the
//! 3–30 Hz band-passed signals: in hover the image hardly changes, and the band-pass would remove
//! exactly that). The lattice (`two-axis.md`: row A at `(k·Δφ, 0)`, row B at `((j + ½)·Δφ,
//! −Δφ·√3/2)`) tiles into 10 equilateral triangles; on each, the three pixels fit a plane, whose
//! slope is the image gradient `G` there. Brightness constancy says `∂f/∂t = −G·v` for an image
//! velocity `v = (v_x, v_y)` (°/s, retina frame: `v_x` is the paper's OF along the rows). A third
//! unknown absorbs what is not motion: a common rate `d` (`∂f/∂t = −G·v + d`: light changes and
//! the shared adaptation move all pixels together). A common *gain* rate was tried as a fourth
//! unknown and dropped: over the 21° of the array, less than one period of most textures, it is
//! not separable from motion (a test moving at 3.8 °/s read 1.5 °/s with it). The normal
//! equations of `θ = (v_x, v_y, d)` are accumulated with exponential
//! forgetting (time constant [`SlowConfig::window_s`]) — leaky sums never drift — and solved with
//! `nalgebra` at [`SlowConfig::output_hz`].
//!
//! The estimate's covariance is the residual variance times the inverse normal matrix, inflated
//! for the correlation of neighbouring samples and triangles, plus a model term growing with
//! `|v|` (the lattice's finite-difference gradient underestimates the true one on textures
//! finer than a few Δφ, and the linearisation fails as the image moves more than the blur per
//! step), so that time of travel takes over smoothly above ~30 °/s when both are fused by σ.
//! It says nothing (invalid) when it cannot: over a featureless floor (gradient energy below
//! [`SlowConfig::min_gradient_fs_per_deg`], above the pixels' fixed-pattern mismatch), with
//! saturated pixels, or when its σ exceeds [`SlowConfig::max_sigma_dps`] (darkness: noise).

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

use crate::config::ConfigError;
use crate::lattice::{LatticeConfig, LatticeEvent, LatticeMatcher};
use crate::retina::N_PIXELS;
use crate::time::TimeUs;

/// Parameters of the slow method.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SlowConfig {
    /// Run it. \[D\] on.
    pub enabled: bool,
    /// Rate of its internal steps, Hz (the raw pixels are low-passed, averaged over each step
    /// and decimated to it). \[D\] 100 Hz: the 10 ms average nulls 100 Hz mains flicker, and at
    /// 30 °/s the image moves 0.3° per step, well within the 1.3° blur.
    pub step_hz: f64,
    /// Low-pass corner on the raw pixels, Hz (2nd-order Butterworth): noise and mains flicker
    /// out. \[D\] 20 Hz (100 Hz flicker −28 dB).
    pub lowpass_hz: f64,
    /// Forgetting time constant of the normal equations, s. \[D\] 0.15 s.
    pub window_s: f64,
    /// Output rate, Hz. \[D\] 50 Hz.
    pub output_hz: f64,
    /// Smallest RMS image gradient for an estimate, full scale per degree. \[D\] 0.002 FS/°
    /// (9 ADC codes between neighbours): natural floors give ≈ 0.01–0.03, the 1 % gain
    /// mismatch of the pixels ≈ 0.0008.
    pub min_gradient_fs_per_deg: f64,
    /// Largest σ (either axis) of a valid estimate, °/s. \[D\] 20 °/s. At 12 °/s (the default
    /// before) a hover drifting at 15–25 °/s — where σ grows with the model term and time of
    /// travel is still blind, worst along the diagonals — lost its flow: in one ArduCopter SITL
    /// hold the flow went invalid, EKF3 stopped aiding and the vehicle flew 50 m away (replayed
    /// offline: valid 70 % → 100 % of that window at 20). Measured by `check`: `square` valid
    /// 83 → 96 %, `circle` 64 → 93 %, `diagonal` 44 → 56 %, `hover-dark` and `hover-blank` still
    /// 0 %, the 1-D scenarios unchanged; the SITL holds replayed offline valid 89–94 → 98 % with
    /// lower errors. A larger σ is a lower quality, not a wrong value.
    pub max_sigma_dps: f64,
    /// Largest speed it answers for, °/s. \[D\] 30 °/s: beyond, the image moves more than the
    /// blur per step and the gradients' errors leak into the other axis (≈ 12 % measured).
    pub max_speed_dps: f64,
    /// Largest brightness change the fit may leave unexplained ([`SlowEstimate::unexplained_dps`])
    /// at rest, °/s; it grows by [`SlowConfig::unexplained_per_speed`] per °/s of the estimate
    /// (the linearisation's own error). Beyond it the image is not one slow motion and the
    /// estimate is invalid: an edge standing still in the image (a shadow's) over a texture in
    /// fast motion holds the fit near 0 while most of the change stays unexplained. \[D\] 15 °/s.
    /// 0 disables the test.
    pub max_unexplained_dps: f64,
    /// Growth of that bound per °/s of the estimate. \[D\] 2.5.
    pub unexplained_per_speed: f64,
    /// How the image gradient at the pixels is estimated. \[D\] [`Gradient::Kriging`].
    pub gradient: Gradient,
    /// Kriging's prior: σ of the optics' Gaussian blur, degrees. \[P\] Δρ = 3° FWHM → 1.274°.
    pub blur_sigma_deg: f64,
    /// Kriging's prior: the image's power spectrum falls as `k^−α`. \[D\] 2 (natural images:
    /// amplitude 1/f). Measured (simulated rig floor, grass, the paper's scenes): α from 1 to 3
    /// moves the slow method's gain on every texture together by −15…+25 %, and leaves the
    /// spread between textures (the real problem, calibrated against time of travel) as it is.
    pub prior_power_exponent: f64,
    /// Smallest texture smoothness ([`SlowEstimate::smoothness`]) of a valid estimate. \[D\] 0
    /// (off). Measured on the simulator, the slow method reads 0.55–0.65 of the true flow on the
    /// procedural 1/f floor at 0.4 m (smoothness 1.2–2.0) but 0.12 on the photographed grass at
    /// 0.4 m (1.0–1.5), whose detail is as fine as the lattice and aliases; the two overlap, so
    /// the gain is calibrated against time of travel instead ([`crate::rig`]).
    pub min_smoothness: f64,
    /// Variance inflation for correlated equations (neighbouring steps through the low-pass,
    /// triangles sharing pixels). \[D\] 8.
    pub correlation_inflation: f64,
    /// Model error per unit of |v| (the lattice gradient's bias on fine textures), σ/|v|. \[D\] 0.3.
    pub model_rel_sigma: f64,
    /// A pixel at or above `1 − saturation_margin` (or at or below it) within the window makes
    /// the estimate invalid. \[D\] 0.01.
    pub saturation_margin: f64,
    /// Lattice time of travel on the same frames ([`crate::lattice`]): displacement events that
    /// the rig turns into the hover's translation.
    pub lattice: LatticeConfig,
}

impl Default for SlowConfig {
    fn default() -> Self {
        Self::DEFAULT
    }
}

impl SlowConfig {
    /// The defaults (see each field).
    pub const DEFAULT: SlowConfig = SlowConfig {
        enabled: true,
        step_hz: 100.0,
        lowpass_hz: 20.0,
        window_s: 0.15,
        output_hz: 50.0,
        min_gradient_fs_per_deg: 0.002,
        max_sigma_dps: 20.0,
        min_smoothness: 0.0,
        gradient: Gradient::Kriging,
        blur_sigma_deg: 3.0 / 2.354_820_045,
        prior_power_exponent: 2.0,
        max_speed_dps: 30.0,
        max_unexplained_dps: 15.0,
        unexplained_per_speed: 2.5,
        correlation_inflation: 8.0,
        model_rel_sigma: 0.3,
        saturation_margin: 0.01,
        lattice: LatticeConfig::DEFAULT,
    };

    /// Checks every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field, value, why| Err(ConfigError::Invalid { field, value, why });
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.step_hz) || self.step_hz > 2000.0 {
            return bad("slow.step_hz", self.step_hz, "0 < rate ≤ 2000 Hz");
        }
        if !pos(self.lowpass_hz) || self.lowpass_hz >= 0.5 * self.step_hz {
            return bad(
                "slow.lowpass_hz",
                self.lowpass_hz,
                "0 < corner < step_hz / 2",
            );
        }
        if !pos(self.window_s) || self.window_s > 10.0 {
            return bad("slow.window_s", self.window_s, "0 < window ≤ 10 s");
        }
        if !pos(self.output_hz) || self.output_hz > self.step_hz {
            return bad("slow.output_hz", self.output_hz, "0 < rate ≤ step_hz");
        }
        for (f, v) in [
            ("slow.min_gradient_fs_per_deg", self.min_gradient_fs_per_deg),
            ("slow.max_sigma_dps", self.max_sigma_dps),
            ("slow.correlation_inflation", self.correlation_inflation),
        ] {
            if !pos(v) {
                return bad(f, v, "> 0");
            }
        }
        for (f, v) in [
            ("slow.max_unexplained_dps", self.max_unexplained_dps),
            ("slow.unexplained_per_speed", self.unexplained_per_speed),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(f, v, "≥ 0");
            }
        }
        if !(self.model_rel_sigma.is_finite() && self.model_rel_sigma >= 0.0) {
            return bad("slow.model_rel_sigma", self.model_rel_sigma, "≥ 0");
        }
        if !pos(self.blur_sigma_deg) || self.blur_sigma_deg > 20.0 {
            return bad("slow.blur_sigma_deg", self.blur_sigma_deg, "0 < σ ≤ 20°");
        }
        if !(self.prior_power_exponent.is_finite()
            && (0.5..=4.0).contains(&self.prior_power_exponent))
        {
            return bad(
                "slow.prior_power_exponent",
                self.prior_power_exponent,
                "0.5 ≤ α ≤ 4",
            );
        }
        if !(0.0..0.5).contains(&self.saturation_margin) {
            return bad(
                "slow.saturation_margin",
                self.saturation_margin,
                "0 ≤ margin < 0.5",
            );
        }
        self.lattice.validate()?;
        Ok(())
    }
}

/// How the slow method estimates the image gradient at the pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Gradient {
    /// A plane through the three pixels of each of the 10 lattice triangles (finite
    /// differences over Δφ). On textures with detail near the lattice's Nyquist period (2Δφ)
    /// it reads the gradient low — measured on the simulator's floors, the speed came out 0.2–0.6
    /// of the truth.
    Triangles,
    /// The best linear estimate of the gradient at each pixel from all 12 pixels (ordinary
    /// kriging) under a prior of natural images: an isotropic 1/f amplitude spectrum through the
    /// optics' Gaussian blur. The least squares on such gradients is unbiased when the prior
    /// holds (the gradient's posterior mean is uncorrelated with its error).
    Kriging,
}

/// One estimate of the slow method.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SlowEstimate {
    /// Time of the sample it was made on.
    pub t: TimeUs,
    /// The moment it describes (the forgetting window's mean age and the low-pass's delay back).
    pub described: TimeUs,
    /// Image velocity in the retina frame, °/s: `[v_x, v_y]` (`v_x` = the paper's OF).
    pub v_dps: [f64; 2],
    /// Its covariance, (°/s)².
    pub cov_dps2: [[f64; 2]; 2],
    /// σ from the residuals alone, °/s (the larger of its x/y σ without the model term):
    /// the pixels' noise against the texture, large in the dark.
    pub noise_sigma_dps: f64,
    /// RMS image gradient, full scale per degree (texture strength).
    pub gradient_fs_per_deg: f64,
    /// The brightness change the fit leaves unexplained, as a speed, °/s: the residuals' RMS
    /// over the RMS gradient.
    pub unexplained_dps: f64,
    /// Texture scale: mean squared pixel difference over 2Δφ ÷ over Δφ (4: smooth at the
    /// lattice's scale; ≈ 1–2: as fine as the lattice, where gradients alias).
    pub smoothness: f64,
    /// Whether it may be used.
    pub valid: bool,
    /// Whether it measured at all (texture, no saturation, a solution), whatever its σ or speed:
    /// such estimates may calibrate its gain against time of travel ([`crate::rig`]).
    pub measured: bool,
}

impl SlowEstimate {
    /// The velocity as a vector.
    pub fn v(&self) -> Vector2<f64> {
        Vector2::new(self.v_dps[0], self.v_dps[1])
    }
    /// The covariance as a matrix.
    pub fn cov(&self) -> Matrix2<f64> {
        Matrix2::new(
            self.cov_dps2[0][0],
            self.cov_dps2[0][1],
            self.cov_dps2[1][0],
            self.cov_dps2[1][1],
        )
    }
}

/// Second-order Butterworth low-pass, bilinear with pre-warping (Direct Form I).
#[derive(Clone, Copy, Debug, Default)]
struct Lowpass2 {
    b: [f64; 3],
    a: [f64; 2],
}

impl Lowpass2 {
    fn new(fc: f64, fs: f64) -> Lowpass2 {
        let k = libm::tan(core::f64::consts::PI * fc / fs);
        let q = core::f64::consts::FRAC_1_SQRT_2;
        let norm = 1.0 / (1.0 + k / q + k * k);
        let b0 = k * k * norm;
        Lowpass2 {
            b: [b0, 2.0 * b0, b0],
            a: [2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm],
        }
    }
}

#[derive(Clone, Copy, Debug, Default)]
struct Lp2State {
    x: [f64; 2],
    y: [f64; 2],
}

impl Lp2State {
    fn step(&mut self, c: &Lowpass2, x: f64) -> f64 {
        let y = c.b[0] * x + c.b[1] * self.x[0] + c.b[2] * self.x[1]
            - c.a[0] * self.y[0]
            - c.a[1] * self.y[1];
        self.x = [x, self.x[0]];
        self.y = [y, self.y[0]];
        y
    }
    fn prime(&mut self, x: f64) {
        self.x = [x; 2];
        self.y = [x; 2];
    }
}

/// The 10 triangles of the lattice: pixel indices (first, second, third).
const TRIANGLES: [[usize; 3]; 10] = [
    // "Down": A_j, A_{j+1}, B_j.
    [0, 1, 6],
    [1, 2, 7],
    [2, 3, 8],
    [3, 4, 9],
    [4, 5, 10],
    // "Up": B_j, B_{j+1}, A_{j+1}.
    [6, 7, 1],
    [7, 8, 2],
    [8, 9, 3],
    [9, 10, 4],
    [10, 11, 5],
];

/// Covariance of the blurred natural image at distance `r` (°) and its derivative, up to a
/// constant: power spectrum `k⁻²·exp(−σ²k²)` (1/f amplitude through a Gaussian blur σ), i.e.
/// `C(r) = ∫ k⁻¹ e^{−σ²k²} J₀(kr) dk` and `C'(r) = −∫ e^{−σ²k²} J₁(kr) dk`, integrated in
/// `ln k` from a 200° scale (ordinary kriging does not see the constant) to where the blur
/// leaves nothing.
fn image_covariance(r: f64, sigma: f64, alpha: f64) -> (f64, f64) {
    let (lo, hi) = (
        libm::log(core::f64::consts::TAU / 200.0),
        libm::log(6.0 / sigma),
    );
    let n = 1200;
    let h = (hi - lo) / n as f64;
    let (mut c, mut d) = (0.0, 0.0);
    for i in 0..=n {
        let w = if i == 0 || i == n { 0.5 } else { 1.0 };
        let k = libm::exp(lo + i as f64 * h);
        let g = libm::exp(-sigma * sigma * k * k) * libm::pow(k, 2.0 - alpha);
        c += w * g * libm::j0(k * r);
        d -= w * g * libm::j1(k * r) * k;
    }
    (c * h, d * h)
}

/// Ordinary-kriging weights of the gradient at every pixel from all pixels (see
/// [`Gradient::Kriging`]); a little nugget (1 % of the variance) stands for noise and the pixels'
/// mismatch.
fn kriging_weights(delta_phi_deg: f64, sigma: f64, alpha: f64) -> [[[f64; N_PIXELS]; 2]; N_PIXELS] {
    use nalgebra::{SMatrix, SVector};
    let pos: [Vector2<f64>; N_PIXELS] = core::array::from_fn(|k| {
        let (x, y) = pixel_position_deg(k, delta_phi_deg);
        Vector2::new(x, y)
    });
    // The covariance depends on the distance only, and 12 lattice points have few distinct
    // distances: each is integrated once (a 1201-point quadrature of Bessel functions; doing it
    // for every pair and right-hand side took 33 ms on a PC). Keyed on the exact bits of r, so
    // the weights are the same to the last bit as without the cache.
    // 12 points have at most 66 pairwise distances, plus 0; a miss beyond the cache computes.
    let mut memo: [(u64, (f64, f64)); 72] = [(u64::MAX, (0.0, 0.0)); 72];
    let mut cov = |r: f64| -> (f64, f64) {
        let key = r.to_bits();
        for slot in memo.iter_mut() {
            if slot.0 == key {
                return slot.1;
            }
            if slot.0 == u64::MAX {
                *slot = (key, image_covariance(r, sigma, alpha));
                return slot.1;
            }
        }
        image_covariance(r, sigma, alpha)
    };
    let c0 = cov(0.0).0;
    let mut m = SMatrix::<f64, 13, 13>::zeros();
    for i in 0..N_PIXELS {
        for j in 0..N_PIXELS {
            m[(i, j)] = cov((pos[i] - pos[j]).norm()).0 + if i == j { 0.01 * c0 } else { 0.0 };
        }
        m[(i, 12)] = 1.0;
        m[(12, i)] = 1.0;
    }
    let mut out = [[[0.0; N_PIXELS]; 2]; N_PIXELS];
    let Some(lu) = Some(m.lu()) else { return out };
    for (k, w) in out.iter_mut().enumerate() {
        for (comp, wc) in w.iter_mut().enumerate() {
            let mut rhs = SVector::<f64, 13>::zeros();
            for i in 0..N_PIXELS {
                let d = pos[k] - pos[i];
                let r = d.norm();
                if r > 0.0 {
                    // Cov(∂_c I(p_k), I(p_i)) = C'(r)·(p_k − p_i)_c / r.
                    rhs[i] = cov(r).1 * d[comp] / r;
                }
            }
            if let Some(sol) = lu.solve(&rhs) {
                for i in 0..N_PIXELS {
                    wc[i] = sol[i];
                }
            }
        }
    }
    out
}

/// Lattice events held for the caller (a few steps' worth).
const PENDING: usize = 8;

/// Pixel `k`'s position in the retina frame, degrees (`two-axis.md`).
pub fn pixel_position_deg(k: usize, delta_phi_deg: f64) -> (f64, f64) {
    if k < 6 {
        (k as f64 * delta_phi_deg, 0.0)
    } else {
        (
            ((k - 6) as f64 + 0.5) * delta_phi_deg,
            -delta_phi_deg * libm::sqrt(3.0) / 2.0,
        )
    }
}

/// The slow-motion estimator of one retina (see the module docs). Fed with the raw samples at
/// the estimator's locked rate; sized at construction, no allocation per sample.
#[derive(Clone, Debug)]
pub struct SlowLk {
    cfg: SlowConfig,
    /// Per triangle: the 2×2 matrix turning (f2 − f1, f3 − f1) into the gradient.
    grad: [Matrix2<f64>; 10],
    /// Kriging weights: gradient (x, y) at pixel k = `krig[k][c] · f`.
    krig: [[[f64; N_PIXELS]; 2]; N_PIXELS],
    lp: Lowpass2,
    lp_state: [Lp2State; N_PIXELS],
    fe_hz: f64,
    decim: u32,
    phase: u32,
    out_every: u32,
    out_phase: u32,
    prev: Option<[f64; N_PIXELS]>,
    block: [f64; N_PIXELS],
    lambda: f64,
    a: Matrix3<f64>,
    b: Vector3<f64>,
    yy: f64,
    n: f64,
    g2: f64,
    /// Forgetful sums of squared pixel differences along the rows at Δφ and 2Δφ (texture scale).
    d1: f64,
    d2: f64,
    saturated_s: f64,
    step_s: f64,
    latest: Option<SlowEstimate>,
    /// Boxed: 13 KB of frames that a disabled matcher does not take.
    matcher: Option<alloc::boxed::Box<LatticeMatcher>>,
    /// Events not yet taken ([`SlowLk::poll_lattice`]), oldest first; the oldest is dropped
    /// when full.
    pending: [LatticeEvent; PENDING],
    n_pending: usize,
    /// The frames' delay behind the sample that completes them (half a step and the low-pass).
    frame_delay_us: i64,
    /// Σ (raw − low-passed)² over the step's samples and pixels: the noise above the low-pass.
    hf_acc: f64,
    /// Leaky mean of the raw samples' noise variance (per pixel, full scale²).
    noise_raw: f64,
    /// The fraction of white noise power the low-pass keeps (2·ENBW/fs).
    lp_noise_gain: f64,
}

impl SlowLk {
    /// A slow estimator for inter-pixel angle `delta_phi_deg`.
    pub fn new(cfg: SlowConfig, delta_phi_deg: f64) -> Result<SlowLk, ConfigError> {
        cfg.validate()?;
        let mut grad = [Matrix2::zeros(); 10];
        for (g, t) in grad.iter_mut().zip(TRIANGLES) {
            let p = |k: usize| {
                let (x, y) = pixel_position_deg(k, delta_phi_deg);
                Vector2::new(x, y)
            };
            let d2 = p(t[1]) - p(t[0]);
            let d3 = p(t[2]) - p(t[0]);
            // [d2ᵀ; d3ᵀ]·G = (f2 − f1, f3 − f1).
            let m = Matrix2::new(d2.x, d2.y, d3.x, d3.y);
            *g = m.try_inverse().ok_or(ConfigError::Invalid {
                field: "delta_phi_deg",
                value: delta_phi_deg,
                why: "> 0",
            })?;
        }
        let krig = kriging_weights(delta_phi_deg, cfg.blur_sigma_deg, cfg.prior_power_exponent);
        Ok(SlowLk {
            cfg,
            grad,
            krig,
            lp: Lowpass2::default(),
            lp_state: [Lp2State::default(); N_PIXELS],
            fe_hz: 0.0,
            decim: 1,
            phase: 0,
            out_every: 1,
            out_phase: 0,
            prev: None,
            block: [0.0; N_PIXELS],
            lambda: 0.0,
            a: Matrix3::zeros(),
            b: Vector3::zeros(),
            yy: 0.0,
            n: 0.0,
            g2: 0.0,
            d1: 0.0,
            d2: 0.0,
            saturated_s: f64::INFINITY,
            step_s: 0.0,
            latest: None,
            matcher: cfg
                .lattice
                .enabled
                .then(|| alloc::boxed::Box::new(LatticeMatcher::new(cfg.lattice, delta_phi_deg))),
            pending: [LatticeEvent::default(); PENDING],
            n_pending: 0,
            frame_delay_us: 0,
            hf_acc: 0.0,
            noise_raw: f64::NAN,
            lp_noise_gain: 0.0,
        })
    }

    /// Restarts for a sampling rate (a new segment of the sample clock).
    pub fn restart(&mut self, fe_hz: f64) {
        let c = &self.cfg;
        self.decim = libm::round(fe_hz / c.step_hz).max(1.0) as u32;
        let fs = fe_hz / self.decim as f64;
        self.fe_hz = fe_hz;
        self.step_s = 1.0 / fs;
        // The low-pass runs at the full rate, before decimation (no aliasing of flicker).
        self.lp = Lowpass2::new(c.lowpass_hz.min(0.45 * fe_hz), fe_hz);
        self.lp_state = [Lp2State::default(); N_PIXELS];
        self.out_every = libm::round(fs / c.output_hz).max(1.0) as u32;
        self.phase = 0;
        self.out_phase = 0;
        self.prev = None;
        self.block = [0.0; N_PIXELS];
        self.lambda = libm::exp(-self.step_s / c.window_s);
        self.a = Matrix3::zeros();
        self.b = Vector3::zeros();
        self.yy = 0.0;
        self.n = 0.0;
        self.g2 = 0.0;
        self.d1 = 0.0;
        self.d2 = 0.0;
        self.saturated_s = f64::INFINITY;
        self.latest = None;
        self.n_pending = 0;
        let lp_fc = c.lowpass_hz.min(0.45 * fe_hz);
        let delay_s = 0.5 * self.step_s + libm::sqrt(2.0) / (core::f64::consts::TAU * lp_fc);
        self.frame_delay_us = libm::round(delay_s * 1e6) as i64;
        // A 2nd-order Butterworth's equivalent noise bandwidth is fc·(π/4)/sin(π/4).
        let enbw = lp_fc * core::f64::consts::FRAC_PI_4 / core::f64::consts::FRAC_1_SQRT_2;
        self.lp_noise_gain = (2.0 * enbw / fe_hz).min(1.0);
        self.hf_acc = 0.0;
        self.noise_raw = f64::NAN;
        if let Some(m) = &mut self.matcher {
            m.restart(self.step_s);
        }
    }

    /// The oldest lattice event ([`crate::lattice`]) not yet taken.
    pub fn poll_lattice(&mut self) -> Option<LatticeEvent> {
        if self.n_pending == 0 {
            return None;
        }
        let e = self.pending[0];
        self.pending.copy_within(1..self.n_pending, 0);
        self.n_pending -= 1;
        Some(e)
    }

    /// The newest estimate, if any (taking it does not remove it).
    pub fn latest(&self) -> Option<SlowEstimate> {
        self.latest
    }

    /// Takes one raw sample (values in [0, 1]) at time `t`; `fresh` = the first of a segment.
    /// Returns an estimate when one is due.
    pub fn handle(&mut self, t: TimeUs, px: &[f32; N_PIXELS], fresh: bool) -> Option<SlowEstimate> {
        if self.fe_hz <= 0.0 {
            return None;
        }
        let margin = self.cfg.saturation_margin as f32;
        if px.iter().any(|&v| v >= 1.0 - margin || v <= margin) {
            self.saturated_s = 0.0;
        }
        // The noise above the low-pass is only the lattice matcher's.
        let lattice = self.matcher.is_some();
        for (k, (s, &v)) in self.lp_state.iter_mut().zip(px).enumerate() {
            if fresh {
                s.prime(f64::from(v));
            }
            let y = s.step(&self.lp, f64::from(v));
            self.block[k] += y;
            if lattice {
                let hf = f64::from(v) - y;
                self.hf_acc += hf * hf;
            }
        }
        self.phase += 1;
        if self.phase < self.decim {
            return None;
        }
        // The mean over the step: a boxcar of 1/step_hz (10 ms) nulls mains flicker at 100 Hz
        // and its harmonics before the decimation (and 120 Hz by 16 dB more).
        let mut f = [0.0f64; N_PIXELS];
        for (fk, bk) in f.iter_mut().zip(self.block.iter_mut()) {
            *fk = *bk / self.phase as f64;
            *bk = 0.0;
        }
        let n_step = self.phase;
        self.phase = 0;
        self.saturated_s += self.step_s;
        if let Some(m) = &mut self.matcher {
            // The raw samples' noise (what lies above the low-pass: for the slow motions the
            // lattice matches, all of it is noise), a leaky mean over ≈ 10 steps; the frame
            // keeps the low-pass's share of it (an upper bound: the step's average removes more).
            let raw = self.hf_acc / (N_PIXELS as f64 * n_step as f64);
            self.hf_acc = 0.0;
            self.noise_raw = if self.noise_raw.is_finite() {
                0.9 * self.noise_raw + 0.1 * raw
            } else {
                raw
            };
            let noise_frame = self.noise_raw * self.lp_noise_gain;
            // The lattice matches only while this method sees the texture above the noise: its
            // latest estimate measured, with σ within its bound (in the dark the frames match
            // by noise; measured on `check`'s hover at 1e-6 W·cm⁻²).
            let sees = self.latest.is_some_and(|e| {
                e.measured
                    && libm::fmax(e.cov_dps2[0][0], e.cov_dps2[1][1])
                        <= self.cfg.max_sigma_dps * self.cfg.max_sigma_dps
            });
            if let Some(ev) = m.push(t + -self.frame_delay_us, &f, noise_frame)
                && self.saturated_s > 2.0 * self.step_s
                && sees
            {
                if self.n_pending == PENDING {
                    self.pending.copy_within(1.., 0);
                    self.n_pending -= 1;
                }
                self.pending[self.n_pending] = ev;
                self.n_pending += 1;
            }
        }
        let prev = self.prev.replace(f)?;
        self.accumulate(&prev, &f);
        self.out_phase += 1;
        if self.out_phase < self.out_every {
            return None;
        }
        self.out_phase = 0;
        let est = self.solve(t);
        self.latest = Some(est);
        Some(est)
    }

    fn accumulate(&mut self, prev: &[f64; N_PIXELS], cur: &[f64; N_PIXELS]) {
        let l = self.lambda;
        self.a *= l;
        self.b *= l;
        self.yy *= l;
        self.n *= l;
        self.g2 *= l;
        self.d1 *= l;
        self.d2 *= l;
        for row in [0usize, 6] {
            for k in row..row + 5 {
                self.d1 += (cur[k + 1] - cur[k]) * (cur[k + 1] - cur[k]);
            }
            for k in row..row + 4 {
                // Four pairs at 2Δφ per row against five at Δφ: scaled to the same count.
                self.d2 += 1.25 * (cur[k + 2] - cur[k]) * (cur[k + 2] - cur[k]);
            }
        }
        let inv_dt = 1.0 / self.step_s;
        // Centred in time: gradient and level from the mean of the two steps, derivative from
        // their difference.
        let mut mid = [0.0f64; N_PIXELS];
        for k in 0..N_PIXELS {
            mid[k] = 0.5 * (prev[k] + cur[k]);
        }
        let mut eq = |grad: Vector2<f64>, rate: f64| {
            let phi = Vector3::new(-grad.x, -grad.y, 1.0);
            self.a += phi * phi.transpose();
            self.b += phi * rate;
            self.yy += rate * rate;
            self.n += 1.0;
            self.g2 += grad.norm_squared();
        };
        match self.cfg.gradient {
            Gradient::Triangles => {
                for (g, tri) in self.grad.iter().zip(TRIANGLES) {
                    let [i, j, k] = tri;
                    let grad = g * Vector2::new(mid[j] - mid[i], mid[k] - mid[i]);
                    let rate = ((cur[i] - prev[i]) + (cur[j] - prev[j]) + (cur[k] - prev[k])) / 3.0
                        * inv_dt;
                    eq(grad, rate);
                }
            }
            Gradient::Kriging => {
                for (k, w) in self.krig.iter().enumerate() {
                    let dot =
                        |c: &[f64; N_PIXELS]| c.iter().zip(&mid).map(|(a, b)| a * b).sum::<f64>();
                    eq(
                        Vector2::new(dot(&w[0]), dot(&w[1])),
                        (cur[k] - prev[k]) * inv_dt,
                    );
                }
            }
        }
    }

    fn solve(&self, t: TimeUs) -> SlowEstimate {
        let c = &self.cfg;
        let back_s = c.window_s + libm::sqrt(2.0) / (2.0 * core::f64::consts::PI * c.lowpass_hz);
        let mut e = SlowEstimate {
            t,
            described: t + -(libm::round(back_s * 1e6) as i64),
            ..Default::default()
        };
        if self.n < 8.0 {
            return e;
        }
        let g_rms = libm::sqrt(self.g2 / self.n);
        e.gradient_fs_per_deg = g_rms;
        // Texture scale: differences over 2Δφ against Δφ — 4 for a texture smooth at the
        // lattice's scale, 1 for one as fine as the lattice (which aliases).
        e.smoothness = if self.d1 > 0.0 {
            self.d2 / self.d1
        } else {
            0.0
        };
        let Some(ai) = self.a.try_inverse() else {
            return e;
        };
        let theta = ai * self.b;
        if !theta.iter().all(|x| x.is_finite()) {
            return e;
        }
        // Residual variance at the optimum: Σy² − θᵀb, over the equations' effective count.
        let rss = (self.yy - theta.dot(&self.b)).max(0.0);
        let dof = (self.n - 3.0).max(1.0);
        let s2 = rss / dof * c.correlation_inflation;
        if g_rms > 0.0 {
            e.unexplained_dps = libm::sqrt(rss / self.n) / g_rms;
        }
        let v = Vector2::new(theta[0], theta[1]);
        let model = c.model_rel_sigma * v.norm();
        let cov = Matrix2::new(ai[(0, 0)], ai[(0, 1)], ai[(1, 0)], ai[(1, 1)]) * s2
            + Matrix2::identity() * (model * model);
        e.v_dps = [v.x, v.y];
        e.cov_dps2 = [[cov[(0, 0)], cov[(0, 1)]], [cov[(1, 0)], cov[(1, 1)]]];
        e.noise_sigma_dps = libm::sqrt(libm::fmax(ai[(0, 0)], ai[(1, 1)]) * s2);
        let s_max = libm::sqrt(libm::fmax(cov[(0, 0)], cov[(1, 1)]));
        e.measured = g_rms >= c.min_gradient_fs_per_deg && self.saturated_s > c.window_s;
        e.valid = e.measured
            && e.smoothness >= c.min_smoothness
            && v.norm() <= c.max_speed_dps
            && s_max <= c.max_sigma_dps
            && (c.max_unexplained_dps == 0.0
                || e.unexplained_dps <= c.max_unexplained_dps + c.unexplained_per_speed * v.norm());
        e
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec::Vec;

    /// A 2-D texture (a sum of plane waves, wave numbers in rad/°) seen by the lattice, moving at
    /// `v` °/s; mid-grey with ±0.15 contrast.
    fn render_waves(t: f64, v: (f64, f64), waves: &[(f64, f64, f64)]) -> [f32; N_PIXELS] {
        let mut px = [0.0f32; N_PIXELS];
        for (k, p) in px.iter_mut().enumerate() {
            let (x, y) = pixel_position_deg(k, 4.3);
            let (xs, ys) = (x - v.0 * t, y - v.1 * t);
            let s: f64 = waves
                .iter()
                .map(|&(kx, ky, ph)| libm::sin(kx * xs + ky * ys + ph))
                .sum();
            *p = (0.5 + 0.03 * s) as f32;
        }
        px
    }

    /// Smooth waves, periods 17–30°: well sampled by the 4.3° lattice.
    const SMOOTH: [(f64, f64, f64); 5] = [
        (0.21, 0.05, 0.3),
        (-0.07, 0.33, 1.1),
        (0.25, -0.2, 2.0),
        (0.12, 0.31, 0.7),
        (0.3, 0.15, 1.9),
    ];

    fn render(t: f64, v: (f64, f64)) -> [f32; N_PIXELS] {
        render_waves(t, v, &SMOOTH)
    }

    const TRIANGLES_CFG: SlowConfig = SlowConfig {
        gradient: Gradient::Triangles,
        ..SlowConfig::DEFAULT
    };

    fn run(v: (f64, f64), secs: f64, noise: f64) -> Vec<SlowEstimate> {
        run_with(TRIANGLES_CFG, v, secs, noise)
    }

    fn run_with(cfg: SlowConfig, v: (f64, f64), secs: f64, noise: f64) -> Vec<SlowEstimate> {
        let mut s = SlowLk::new(cfg, 4.3).unwrap();
        s.restart(1000.0);
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let mut out = Vec::new();
        for i in 0..(secs * 1000.0) as i64 {
            let t = i as f64 * 1e-3;
            let mut px = render(t, v);
            for p in px.iter_mut() {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                let u = (rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
                *p += (u * noise * 3.46) as f32;
            }
            if let Some(e) = s.handle(TimeUs(i * 1000), &px, i == 0) {
                out.push(e);
            }
        }
        out
    }

    #[test]
    fn recovers_slow_motion_in_every_direction() {
        for v in [
            (0.0, 0.0),
            (3.8, 0.0),
            (0.0, -3.8),
            (10.0, 10.0),
            (-20.0, 5.0),
        ] {
            let out = run(v, 2.0, 0.0);
            let last = out.last().unwrap();
            assert!(last.valid, "{v:?}: {last:?}");
            // Waves of 17–30° period: the lattice gradient (a finite difference over 4.3°)
            // reads them (kΔφ/2)/tan(kΔφ/2) = 0.83…0.95 of the truth.
            let tol = 0.2 * libm::hypot(v.0, v.1) + 0.05;
            assert!(
                (last.v_dps[0] - v.0).abs() < tol && (last.v_dps[1] - v.1).abs() < tol,
                "{v:?}: {:?}",
                last.v_dps
            );
            assert!(last.t - last.described > 150_000);
        }
    }

    /// The documented limit: waves near the lattice's Nyquist period (8.6°) are read with a
    /// gain well below 1 — the estimate keeps its direction but reads low.
    #[test]
    fn fine_textures_read_low_but_keep_the_direction() {
        let fine = [(0.6, 0.1, 0.3), (-0.2, 0.55, 1.1), (0.45, -0.4, 2.0)];
        let mut s = SlowLk::new(TRIANGLES_CFG, 4.3).unwrap();
        s.restart(1000.0);
        let mut last = None;
        for i in 0..2000i64 {
            let px = render_waves(i as f64 * 1e-3, (5.0, 0.0), &fine);
            last = s.handle(TimeUs(i * 1000), &px, i == 0).or(last);
        }
        let e = last.unwrap();
        assert!(e.v_dps[0] > 0.5 && e.v_dps[0] < 4.5, "{e:?}");
    }

    /// A random natural texture: plane waves of every direction with a 1/f amplitude spectrum
    /// through the optics' blur (the kriging prior), 2π/100° … 6/σ.
    fn natural_waves(seed: u64) -> Vec<(f64, f64, f64, f64)> {
        let mut r = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut u = move || {
            r ^= r << 13;
            r ^= r >> 7;
            r ^= r << 17;
            (r >> 11) as f64 / (1u64 << 53) as f64
        };
        let sigma = SlowConfig::default().blur_sigma_deg;
        let (lo, hi) = (
            libm::log(core::f64::consts::TAU / 100.0),
            libm::log(6.0 / sigma),
        );
        (0..300)
            .map(|_| {
                // Log-uniform wave numbers: equal amplitude per octave is a 1/f spectrum.
                let k = libm::exp(lo + (hi - lo) * u());
                let a = u() * core::f64::consts::TAU;
                let amp = libm::exp(-0.5 * sigma * sigma * k * k);
                (
                    k * libm::cos(a),
                    k * libm::sin(a),
                    u() * core::f64::consts::TAU,
                    amp,
                )
            })
            .collect()
    }

    #[test]
    fn kriging_reads_natural_textures_without_the_lattice_bias() {
        let mut gains = Vec::new();
        for seed in 1..=8u64 {
            let waves = natural_waves(seed);
            let norm: f64 = libm::sqrt(waves.iter().map(|w| w.3 * w.3).sum::<f64>() / 2.0);
            for (cfg, out) in [(SlowConfig::default(), &mut gains)] {
                let mut s = SlowLk::new(cfg, 4.3).unwrap();
                s.restart(1000.0);
                let v = (4.0, -3.0);
                let mut last = None;
                for i in 0..1500i64 {
                    let t = i as f64 * 1e-3;
                    let mut px = [0.0f32; N_PIXELS];
                    for (k, p) in px.iter_mut().enumerate() {
                        let (x, y) = pixel_position_deg(k, 4.3);
                        let (xs, ys) = (x - v.0 * t, y - v.1 * t);
                        let sum: f64 = waves
                            .iter()
                            .map(|&(kx, ky, ph, a)| a * libm::sin(kx * xs + ky * ys + ph))
                            .sum();
                        *p = (0.5 + 0.1 * sum / norm) as f32;
                    }
                    last = s.handle(TimeUs(i * 1000), &px, i == 0).or(last);
                }
                let e = last.unwrap();
                out.push((e.v_dps[0] * v.0 + e.v_dps[1] * v.1) / (v.0 * v.0 + v.1 * v.1));
            }
        }
        let mean = gains.iter().sum::<f64>() / gains.len() as f64;
        // Unbiased on average over textures drawn from its prior (each one varies).
        assert!(mean > 0.8 && mean < 1.25, "gains {gains:?}");
    }

    #[test]
    fn hover_reads_zero_with_noise_and_a_blank_view_is_invalid() {
        // ≈ 1 ADC code of noise: still a valid ≈ 0.
        let out = run((0.0, 0.0), 2.0, 1.0 / 1023.0);
        let late: Vec<_> = out.iter().filter(|e| e.t.0 > 1_000_000).collect();
        assert!(late.iter().all(|e| e.valid), "{:?}", late.first());
        assert!(
            late.iter().all(|e| e.v().norm() < 1.0),
            "{:?}",
            late.iter().map(|e| e.v_dps).collect::<Vec<_>>()
        );
        // A uniform view (plus noise): no gradient, no estimate.
        let mut s = SlowLk::new(SlowConfig::default(), 4.3).unwrap();
        s.restart(1000.0);
        let mut any_valid = false;
        for i in 0..2000i64 {
            let mut px = [0.5f32; N_PIXELS];
            px[(i % 12) as usize] += 0.001;
            if let Some(e) = s.handle(TimeUs(i * 1000), &px, i == 0) {
                any_valid |= e.valid;
            }
        }
        assert!(!any_valid);
        // Saturated pixels: invalid.
        let mut s = SlowLk::new(SlowConfig::default(), 4.3).unwrap();
        s.restart(1000.0);
        let mut last = None;
        for i in 0..2000i64 {
            let mut px = render(i as f64 * 1e-3, (2.0, 0.0));
            px[3] = 1.0;
            last = s.handle(TimeUs(i * 1000), &px, i == 0).or(last);
        }
        assert!(!last.unwrap().valid);
    }

    #[test]
    fn a_common_light_change_is_not_motion() {
        let mut s = SlowLk::new(SlowConfig::default(), 4.3).unwrap();
        s.restart(1000.0);
        let mut last = None;
        for i in 0..3000i64 {
            let t = i as f64 * 1e-3;
            let mut px = render(t, (0.0, 0.0));
            // A slow common drift and gain change (adaptation, dusk).
            for p in px.iter_mut() {
                *p = (f64::from(*p) * (1.0 + 0.1 * t) + 0.02 * t) as f32;
            }
            last = s.handle(TimeUs(i * 1000), &px, i == 0).or(last);
        }
        let e = last.unwrap();
        assert!(e.valid && e.v().norm() < 0.5, "{e:?}");
    }
}
