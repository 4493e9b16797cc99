//! The estimator: samples in, per-LMS measurements out.
//!
//! ```text
//! Sample ─▶ validity check ─▶ SampleClock ─▶ fill short gaps ─▶ band-pass ×12
//!     ─▶ hysteresis ×12 ─▶ ThresholdLms ×10 ─┐
//!     ─▶ (decimate) quantise ─▶ xcorr ×10 ───┴▶ measurement queue ─▶ poll_measurement()
//! ```
//! A sample with a NaN, an infinity or a value outside [0, 1] is counted and
//! dropped; it never reaches a filter, so it never produces a measurement,
//! and its absence is a one-sample gap like any other. Gaps of up to
//! [`EstimatorConfig::max_fill_samples`] are filled by linear interpolation
//! of the raw pixel values (no measurement is emitted on a filled sample);
//! longer gaps reset every filter and detector.

use alloc::collections::VecDeque;
use alloc::vec::Vec;

use crate::bandpass::{Bandpass, BandpassCoeffs, Notch, NotchCoeffs, NotchTaps, Taps};
use crate::clock::{ClockConfig, ClockStats, SampleClock, Tick};
use crate::config::{ConfigError, EstimatorConfig, Method};
use crate::line::LineCanceller;
use crate::retina::{N_PIXELS, lms_pixels};
use crate::signal::Signal;
use crate::slow::{SlowEstimate, SlowLk};
use crate::threshold::{Hysteresis, PixelEvents, ThresholdLms};
use crate::time::TimeUs;
use crate::xcorr::{DirectXcorr, Grid, GridSpec, Hit, Miss, RunningXcorr, quantise};

/// One retina sample: a timestamp and the 12 pixel outputs normalised to
/// [0, 1] of full scale (Michaelis–Menten V/Vmax), pixel order of the spec.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    /// Sample time.
    pub t: TimeUs,
    /// `p0..p11`.
    pub px: [f32; N_PIXELS],
}

impl Sample {
    /// True when every value is a number in [0, 1] (what the estimator accepts).
    pub fn is_valid(&self) -> bool {
        self.px.iter().all(|v| (0.0..=1.0).contains(v))
    }
}

/// Which method produced a measurement.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MethodKind {
    /// Thresholding (paper §3.1).
    Threshold,
    /// Cross-correlation (paper §3.2).
    Xcorr,
}

impl MethodKind {
    /// The name used in the measurement log (`files.md`).
    pub fn as_str(self) -> &'static str {
        match self {
            MethodKind::Threshold => "threshold",
            MethodKind::Xcorr => "xcorr",
        }
    }
}

/// One per-LMS optical-flow measurement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Measurement {
    /// Time of the sample the measurement was completed on.
    pub t: TimeUs,
    /// The moment the measurement describes (≤ `t`): a correlation window's centre, a
    /// thresholding pair's midpoint, less the band-pass's delay
    /// ([`EstimatorConfig::filter_delay_s`]). The fusion extrapolates from it to the present.
    pub described: TimeUs,
    /// LMS index: 0..10 the rows, 10..21 the diagonal pairs (`--lms hex`,
    /// [`crate::retina::lms_pixels`]).
    pub lms: u8,
    /// Method.
    pub method: MethodKind,
    /// Signed optical flow, °/s (positive: `p0` sees a contrast before `p1`).
    pub of_dps: f32,
    /// ρ for cross-correlation; for thresholding the ratio of the two
    /// crossings' slopes (1 = identical contrasts), or its median-filtered value.
    pub score: f32,
}

/// Counters of everything the estimator saw and dropped.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EstimatorStats {
    /// Samples handed in.
    pub samples: u64,
    /// Samples with NaN, ±inf or values outside [0, 1] (dropped).
    pub bad_values: u64,
    /// Samples processed by the detectors.
    pub processed: u64,
    /// Missing samples filled by interpolation.
    pub filled: u64,
    /// Detector resets (gaps, timing errors, new time bases), the first start excluded.
    pub resets: u64,
    /// Sample-clock counters (rejected timestamps, locking, timing errors…).
    pub clock: ClockStats,
    /// Thresholding pairs with Δt outside the accepted range.
    pub threshold_outliers: u64,
    /// Thresholding measurements emitted.
    pub threshold_measurements: u64,
    /// Cross-correlation evaluations whose best ρ was ≤ ρ_min.
    pub xcorr_low_rho: u64,
    /// Cross-correlation argmaxes on a grid edge (rejected).
    pub xcorr_edge: u64,
    /// Cross-correlation evaluations on a flat window.
    pub xcorr_flat: u64,
    /// Cross-correlation argmaxes dropped as ambiguous: both directions passed ρ_min
    /// ([`crate::xcorr::Hit::ambiguous`], [`crate::XcorrConfig::reject_ambiguous`]).
    pub xcorr_ambiguous: u64,
    /// Cross-correlation argmaxes dropped for a peak that does not stand out of the zero-lag
    /// correlation ([`crate::XcorrConfig::min_peak_contrast`]).
    pub xcorr_flat_peak: u64,
    /// Cross-correlation measurements emitted.
    pub xcorr_measurements: u64,
    /// Samples whose common mode was subtracted ([`EstimatorConfig::common_mode_ratio`]).
    pub common_mode_rejected: u64,
    /// Of those, samples whose common mode the zero-delay test removed
    /// ([`EstimatorConfig::flicker_zero_delay`]).
    pub common_mode_zero_delay: u64,
    /// Samples from which a line of the common mode — aliased flicker — was taken out
    /// ([`EstimatorConfig::line_cancel`]).
    pub line_cancelled: u64,
    /// Samples the light-change gate flagged ([`EstimatorConfig::light_gate_ratio`],
    /// [`EstimatorConfig::light_step_decades`]).
    pub light_change_samples: u64,
    /// Measurements (either method) dropped because their window spanned a light change.
    pub light_gated: u64,
    /// Cross-correlation measurements dropped by the energy-transient test
    /// ([`EstimatorConfig::max_energy_ratio`]).
    pub energy_transient: u64,
    /// Measurements dropped because nobody polled the queue.
    pub dropped: u64,
}

#[derive(Clone)]
enum Engine {
    Running(Vec<RunningXcorr>),
    /// Running sums in `i64` ([`crate::XcorrConfig::integer_sums`]).
    RunningInt(Vec<RunningXcorr<i64>>),
    Direct(Vec<DirectXcorr>),
}

/// The per-sample front end in one precision ([`EstimatorConfig::single_precision`]): the
/// band-pass filters, the common-mode statistics and the hysteresis comparators.
#[derive(Clone, Copy, Debug, Default)]
struct Front<S: Signal> {
    taps: Taps<S>,
    bp: [Bandpass<S>; N_PIXELS],
    /// The mains notches after the band-pass ([`EstimatorConfig::mains_notch_q`]).
    notch_q: f64,
    notch_taps: NotchTaps<S>,
    notch: [Notch<S>; N_PIXELS],
    hyst: [Hysteresis<S>; N_PIXELS],
    /// The aliased-flicker line canceller ([`EstimatorConfig::line_cancel`]).
    line_on: bool,
    line: LineCanceller<S>,
    /// Leaky 0.5 s means of the band-passed common mode's and differences' energy.
    cm_c2: S,
    cm_d2: S,
    cm_alpha: S,
    /// The zero-delay test ([`EstimatorConfig::flicker_zero_delay`]), per row: the row mean's
    /// previous sample and the 0.5 s mean energies of the row mean and of its sample-to-sample
    /// change; per pixel the 0.5 s means of its difference from its row's mean times that mean
    /// (`cm_b`) and times its change (`cm_a`).
    cm_prev: [S; 2],
    cm_row_c2: [S; 2],
    cm_row_dc2: [S; 2],
    cm_a: [S; N_PIXELS],
    cm_b: [S; N_PIXELS],
    /// Each pixel's regression on the common mode over [`FLICKER_GAIN_MEMORY_S`]: the mean of
    /// its difference from the common mode times it (`cm_beta`) and the common mode's energy.
    cm_beta: [S; N_PIXELS],
    cm_c2_long: S,
    cm_alpha_long: S,
    flicker_ratio: S,
    flicker_zero_delay: S,
    high: S,
    low: S,
    light_gate_ratio: S,
    common_mode_ratio: S,
    min_std: S,
    /// The energy-transient test ([`EstimatorConfig::max_energy_ratio`]): each pixel's leaky
    /// means of its filtered value squared over a correlation window (`e_short`) and over
    /// [`ENERGY_MEMORY_S`] (`e_long`), their decay factors, and those factors to the power of
    /// the samples seen (to unbias both while they fill).
    energy_on: bool,
    e_short: [S; N_PIXELS],
    e_long: [S; N_PIXELS],
    e_alpha: [S; 2],
    e_fill: [S; 2],
    /// The instant-step test ([`EstimatorConfig::light_step_decades`]): its size in ln E (0 =
    /// off), the raw pixels of the last [`LIGHT_STEP_SPAN_S`] (a ring, `raw_len` of them filled,
    /// the oldest at `raw_pos`), the samples the gate still holds and how many a step holds it.
    light_step_ln: f64,
    raw_ring: [[S; N_PIXELS]; STEP_RING],
    raw_span: usize,
    raw_pos: usize,
    raw_len: usize,
    step_left: u32,
    step_hold: u32,
}

/// Memory of the front end's common-mode statistics (their leaky means), s: the energy tests and
/// the zero-delay test need about this long to tell light that changes from motion.
pub const COMMON_MODE_MEMORY_S: f64 = 0.5;

/// Memory of each pixel's regression on the common mode (s): long enough that the texture's
/// chance correlation with the common mode averages out (0.5 s left flicker-pwm at 92 % valid,
/// 2 s 95.5 %, 5 s 95.2 % with light-steps-50's CV 0.018 → 0.37: the gains change at a step).
const FLICKER_GAIN_MEMORY_S: f64 = 2.0;

/// Memory of the energy-transient test's reference (s): each pixel's band-passed energy over
/// this long is what a correlation window's is compared with
/// ([`EstimatorConfig::max_energy_ratio`]).
pub const ENERGY_MEMORY_S: f64 = 2.0;

/// How long the light-change gate holds after an instant step of the light
/// ([`EstimatorConfig::light_step_decades`]), s: the band-pass rings after it (its 3 Hz
/// high-pass, τ = 53 ms, and the adaptation's recovery behind it), and a pair then correlates
/// on the ringing's per-pixel shares. `light-steps-50` seed 3's −3-decade step, which the ratio
/// test never flagged, gave matches at 430–825 °/s with ρ = 1.00 from 0.158 s after the step.
/// 0.15 s and 0.2 s both remove them (`check --scenario light-step,light-steps-50,
/// light-steps-200,light-steps-800 --seed N`, N = 1…4); 0.15 s keeps 0.2–0.6 points more of
/// those scenarios' valid share.
pub const LIGHT_STEP_HOLD_S: f64 = 0.15;

/// Span over which the instant-step test compares the raw pixels, s: a lamp switched on or off
/// takes a few milliseconds; texture moves a pixel's logit by at most ≈ 0.8 per ms (a
/// full-contrast edge crossing its ≈ 4° acceptance in 5 ms at 800 °/s) and never all 12 the
/// same way.
pub const LIGHT_STEP_SPAN_S: f64 = 0.005;

/// Capacity of the instant-step test's ring of raw samples: [`LIGHT_STEP_SPAN_S`] up to 3.2 kHz
/// (above, the span shortens to 16 samples).
const STEP_RING: usize = 16;

/// The instant-step test's cheap first test: each pixel's change over [`LIGHT_STEP_SPAN_S`] must
/// exceed this many times its first-order logit scale V(1 − V) (see `Front::instant_step`)…
const LIGHT_STEP_PRE: f64 = 0.5;

/// … plus this, fraction of full scale (2 codes of 10 bits: a pixel near 0 or 1, whose scale is
/// ≈ 0, does not pass on its noise).
const LIGHT_STEP_MIN_FS: f64 = 2.0 / 1023.0;

/// Smallest instant step the fusion is told of ([`Estimator::poll_light_change`]) without the
/// gate holding, in ln E: half a decade. `light-steps-50` seed 4's −1-decade step, which neither
/// the ratio test nor the hold saw, gave two LMSs a chance match at −25 °/s 0.15 s after it, and
/// the fusion sent it (−50 °/s with its trend, quality 207) on the next estimate that agreed
/// ([`crate::FusionConfig::light_jump_confirm_s`]).
pub const LIGHT_STEP_TELL_LN: f64 = 0.5 * core::f64::consts::LN_10;

/// Where a pixel's logit is clamped: half a 10-bit code from either end.
const LOGIT_CLAMP: f64 = 0.5 / 1023.0;

/// What the front end found in one sample besides the filtered values.
struct FrontOut {
    light_change: bool,
    /// An instant step of the light too small to hold the gate for, but one the fusion should
    /// know of ([`LIGHT_STEP_TELL_LN`]).
    light_step: bool,
    /// A line of the common mode was taken out ([`crate::line`]).
    line_cancelled: bool,
    common_mode_rejected: bool,
    /// The common mode was removed under the zero-delay test.
    zero_delay: bool,
}

impl<S: Signal> Front<S> {
    fn new(cfg: &EstimatorConfig) -> Front<S> {
        let t = &cfg.threshold;
        Front {
            high: S::from_f64(t.full_scale * t.high_frac),
            low: S::from_f64(t.full_scale * t.high_frac * t.low_of_high),
            light_gate_ratio: S::from_f64(cfg.light_gate_ratio),
            notch_q: cfg.mains_notch_q,
            line_on: cfg.line_cancel,
            common_mode_ratio: S::from_f64(cfg.common_mode_ratio),
            flicker_ratio: S::from_f64(cfg.flicker_ratio),
            flicker_zero_delay: S::from_f64(cfg.flicker_zero_delay),
            min_std: S::from_f64(cfg.xcorr.min_std),
            light_step_ln: cfg.light_step_decades * core::f64::consts::LN_10,
            // Only cross-correlation reads it ([`EstimatorConfig::max_energy_ratio`]).
            energy_on: cfg.max_energy_ratio > 0.0 && cfg.method != Method::Threshold,
            ..Front::default()
        }
    }

    fn restart(&mut self, coeffs: &BandpassCoeffs, fe: f64, window_s: f64) {
        self.taps = coeffs.taps();
        self.bp.iter_mut().for_each(Bandpass::reset);
        self.notch_taps = NotchCoeffs::mains(self.notch_q, fe).taps();
        self.notch.iter_mut().for_each(Notch::reset);
        self.line = LineCanceller::new(fe);
        self.hyst.iter_mut().for_each(Hysteresis::reset);
        self.cm_c2 = S::ZERO;
        self.cm_d2 = S::ZERO;
        self.cm_prev = [S::ZERO; 2];
        self.cm_row_c2 = [S::ZERO; 2];
        self.cm_row_dc2 = [S::ZERO; 2];
        self.cm_a = [S::ZERO; N_PIXELS];
        self.cm_b = [S::ZERO; N_PIXELS];
        self.cm_beta = [S::ZERO; N_PIXELS];
        self.cm_c2_long = S::ZERO;
        self.cm_alpha_long = S::from_f64(libm::exp(-1.0 / (FLICKER_GAIN_MEMORY_S * fe)));
        self.cm_alpha = S::from_f64(libm::exp(-1.0 / (COMMON_MODE_MEMORY_S * fe)));
        self.e_short = [S::ZERO; N_PIXELS];
        self.e_long = [S::ZERO; N_PIXELS];
        self.e_alpha = [
            S::from_f64(libm::exp(-1.0 / (window_s * fe))),
            S::from_f64(libm::exp(-1.0 / (ENERGY_MEMORY_S * fe))),
        ];
        self.e_fill = [S::ONE; 2];
        self.raw_span = if self.light_step_ln > 0.0 {
            (libm::round(LIGHT_STEP_SPAN_S * fe) as usize).clamp(1, STEP_RING)
        } else {
            0
        };
        self.raw_pos = 0;
        self.raw_len = 0;
        self.step_left = 0;
        self.step_hold = libm::round(LIGHT_STEP_HOLD_S * fe) as u32;
    }

    /// The instant-step test ([`EstimatorConfig::light_step_decades`]) on one raw sample: when
    /// every pixel moved the same way over [`LIGHT_STEP_SPAN_S`] and their logits
    /// ln(V/(1 − V)) by `light_step_ln` on average (a Michaelis–Menten pixel's logit moves by
    /// exactly the light's Δln E while σ has not moved yet), the gate holds for
    /// [`LIGHT_STEP_HOLD_S`]. A cheap test comes first, and stops at the first pixel that fails
    /// it (most samples: pixel 0): each pixel's change against its first-order logit scale,
    /// `|ΔV| > LIGHT_STEP_PRE·V(1 − V) + LIGHT_STEP_MIN_FS`, one sign for all. Every step of
    /// ≥ 0.5 decade passes it (its first-order change ΔV / V(1 − V) is ≥ 0.7 for V in
    /// 0.04…0.96, both ways), flicker of ≤ 30 % does not (≤ 0.36), texture never moves the 12
    /// together; the logarithms are only taken when it passes.
    ///
    /// Returns whether the light stepped by [`LIGHT_STEP_TELL_LN`] or more (held or not).
    fn instant_step(&mut self, px: &[f32; N_PIXELS]) -> bool {
        let mut stepped = false;
        let (span, pos) = (self.raw_span, self.raw_pos);
        if self.raw_len == span {
            let old = &self.raw_ring[pos];
            let (pre, floor) = (S::from_f64(LIGHT_STEP_PRE), S::from_f64(LIGHT_STEP_MIN_FS));
            let mut sign = 0i8;
            let mut all = true;
            for k in 0..N_PIXELS {
                let (v, o) = (S::from_f32(px[k]), old[k]);
                let (d, margin) = (v - o, pre * o * (S::ONE - o) + floor);
                let s = if d > margin {
                    1
                } else if d < -margin {
                    -1
                } else {
                    0
                };
                if s == 0 || (sign != 0 && s != sign) {
                    all = false;
                    break;
                }
                sign = s;
            }
            if all {
                let logit = |v: f64| {
                    let v = v.clamp(LOGIT_CLAMP, 1.0 - LOGIT_CLAMP);
                    libm::log(v / (1.0 - v))
                };
                let dlog = (0..N_PIXELS)
                    .map(|k| logit(f64::from(px[k])) - logit(old[k].to_f64()))
                    .sum::<f64>()
                    / N_PIXELS as f64;
                if libm::fabs(dlog) >= self.light_step_ln {
                    self.step_left = self.step_hold;
                }
                stepped = libm::fabs(dlog) >= LIGHT_STEP_TELL_LN;
            }
        } else {
            self.raw_len += 1;
        }
        self.raw_ring[pos] = core::array::from_fn(|k| S::from_f32(px[k]));
        self.raw_pos = (pos + 1) % span;
        stepped
    }

    /// Pixels `a` and `b`'s band-passed energy over the last correlation window over their
    /// energy over [`ENERGY_MEMORY_S`] (1 before any energy).
    fn energy_ratio(&self, a: usize, b: usize) -> f64 {
        let short = (self.e_short[a] + self.e_short[b]).to_f64() / (1.0 - self.e_fill[0].to_f64());
        let long = (self.e_long[a] + self.e_long[b]).to_f64() / (1.0 - self.e_fill[1].to_f64());
        if long > 0.0 && short.is_finite() {
            short / long
        } else {
            1.0
        }
    }

    /// Band-pass, light-change gate and common-mode rejection of one sample into `y`.
    #[inline]
    fn filter(&mut self, px: &[f32; N_PIXELS], y: &mut [S; N_PIXELS]) -> FrontOut {
        for k in 0..N_PIXELS {
            let v = self.bp[k].step_taps(&self.taps, S::from_f32(px[k]));
            y[k] = self.notch[k].step(&self.notch_taps, v);
        }
        let mut out = FrontOut {
            light_change: false,
            light_step: false,
            line_cancelled: false,
            common_mode_rejected: false,
            zero_delay: false,
        };
        if self.raw_span > 0 {
            out.light_step = self.instant_step(px);
            if self.step_left > 0 {
                self.step_left -= 1;
                out.light_change = true;
            }
        }
        let (gate, cm) = (
            self.light_gate_ratio > S::ZERO,
            self.common_mode_ratio > S::ZERO || self.flicker_ratio > S::ZERO,
        );
        if gate || cm {
            let n = S::from_f64(N_PIXELS as f64);
            let mut c = y.iter().fold(S::NEG_ZERO, |a, &v| a + v) / n;
            let d2 = y.iter().fold(S::NEG_ZERO, |a, &v| a + (v - c) * (v - c)) / n;
            if self.line_on && cm {
                // The line canceller ([`crate::line`]) covers what the energy tests below cannot
                // see: a line too weak for them (a strong one they take out better, harmonics and
                // all: `flicker-pwm`'s 30 % PWM at 94.0 % valid and +2.8 °/s with the canceller in
                // their place, 95.0 % and +0.1 without; the canceller leaves lines above a share
                // of the pixels' energy to them). It stands down while the common mode is strong
                // without its line (large features in motion: `light-steps-800`'s printed pattern
                // has a line of its own at constant speed, and taking it out raised that
                // scenario's σ 4.4 → 19 °/s). Their statistics (of the sample before) see the
                // pixels after it; what it takes out is common to all, so it moves their mean and
                // leaves their differences.
                let line = self.line.track(c, c * c + d2);
                let without_line = self.cm_c2 - self.line.line_energy();
                let allowed = !(self.flicker_ratio > S::ZERO
                    && without_line > self.flicker_ratio * self.cm_d2);
                let taken = self.line.apply(y, line, allowed);
                out.line_cancelled = taken != S::ZERO;
                c -= taken;
            }
            if gate && c * c > self.light_gate_ratio * d2 && c.abs() > self.min_std {
                out.light_change = true;
            }
            if cm {
                let (a, al) = (self.cm_alpha, self.cm_alpha_long);
                let (b, bl) = (S::ONE - a, S::ONE - al);
                self.cm_c2 = a * self.cm_c2 + b * c * c;
                self.cm_d2 = a * self.cm_d2 + b * d2;
                self.cm_c2_long = al * self.cm_c2_long + bl * c * c;
                // Per row (the two rows see different lines of the ground, and what differs
                // between them is simultaneous without being light): its mean, its change,
                // and each pixel's difference from its row's mean against both.
                let half = N_PIXELS / 2;
                let six = S::from_f64(half as f64);
                let (mut ec, mut ed) = (S::NEG_ZERO, S::NEG_ZERO);
                for (r, row) in y.chunks_exact(half).enumerate() {
                    let cr = row.iter().fold(S::NEG_ZERO, |s, &v| s + v) / six;
                    let dcr = cr - self.cm_prev[r];
                    self.cm_prev[r] = cr;
                    self.cm_row_c2[r] = a * self.cm_row_c2[r] + b * cr * cr;
                    self.cm_row_dc2[r] = a * self.cm_row_dc2[r] + b * dcr * dcr;
                    let (mut er, mut dr) = (S::NEG_ZERO, S::NEG_ZERO);
                    for (j, &v) in row.iter().enumerate() {
                        let k = r * half + j;
                        let dev = v - cr;
                        let (bk, ak) = (&mut self.cm_b[k], &mut self.cm_a[k]);
                        *bk = a * *bk + b * dev * cr;
                        *ak = a * *ak + b * dev * dcr;
                        self.cm_beta[k] = al * self.cm_beta[k] + bl * (v - c) * c;
                        er = er + *bk * *bk;
                        dr = dr + *ak * *ak;
                    }
                    // The differences' energy explained by the row's mean itself and by its
                    // change.
                    if self.cm_row_c2[r] > S::ZERO && self.cm_row_dc2[r] > S::ZERO {
                        ec = ec + er / self.cm_row_c2[r];
                        ed = ed + dr / self.cm_row_dc2[r];
                    }
                }
                let zero_delay = self.flicker_ratio > S::ZERO
                    && self.cm_c2 > self.flicker_ratio * self.cm_d2
                    && ec > self.flicker_zero_delay * ed;
                let strong = self.common_mode_ratio > S::ZERO
                    && self.cm_c2 > self.common_mode_ratio * self.cm_d2;
                if strong || zero_delay {
                    for (k, v) in y.iter_mut().enumerate() {
                        // Light that changes reaches each pixel through its own gain (the
                        // Michaelis–Menten response compresses the bright ones): under the
                        // zero-delay test each pixel loses its own share, its regression on
                        // the common mode; under the energy test alone the common mode itself
                        // (what made `light-steps-800` lose 2 % of its valid messages otherwise).
                        let beta = if zero_delay && self.cm_c2_long > S::ZERO {
                            S::ONE + self.cm_beta[k] / self.cm_c2_long
                        } else {
                            S::ONE
                        };
                        *v -= beta * c;
                    }
                    out.common_mode_rejected = true;
                    out.zero_delay = zero_delay;
                }
            }
        }
        if self.energy_on {
            let [a_s, a_l] = self.e_alpha;
            let (b_s, b_l) = (S::ONE - a_s, S::ONE - a_l);
            for (k, &v) in y.iter().enumerate() {
                self.e_short[k] = a_s * self.e_short[k] + b_s * v * v;
                self.e_long[k] = a_l * self.e_long[k] + b_l * v * v;
            }
            // The fill factors only unbias the means while they fill: past 1e-12 they are 0
            // (no more products, no subnormals on the hot path).
            let tiny = S::from_f64(1e-12);
            for (f, a) in self.e_fill.iter_mut().zip([a_s, a_l]) {
                *f = if *f > tiny { *f * a } else { S::ZERO };
            }
        }
        out
    }

    /// The hysteresis comparators' crossings of one filtered sample (sample number `idx`).
    #[inline]
    fn events(
        &mut self,
        y: &[S; N_PIXELS],
        idx: f64,
        interpolate: bool,
    ) -> [PixelEvents; N_PIXELS] {
        let mut ev = [PixelEvents::default(); N_PIXELS];
        for k in 0..N_PIXELS {
            ev[k] = self.hyst[k].step(y[k], idx, self.high, self.low, interpolate);
        }
        ev
    }
}

/// Capacity of the measurement queue per LMS: 64 samples' worth of the most one sample can
/// give (1 xcorr + 2 thresholding).
const QUEUE_PER_LMS: usize = 64 * 3;

/// The estimator (see the module docs). `Clone` copies its whole state (a snapshot, or a
/// built prototype to start many runs from without paying construction again).
#[derive(Clone)]
pub struct Estimator {
    cfg: EstimatorConfig,
    clock: SampleClock,
    coeffs: Option<BandpassCoeffs>,
    /// The front end in `f64` (the default) and in `f32` (`single_precision`); only one runs.
    f64f: Front<f64>,
    f32f: Front<f32>,
    /// One per LMS that runs ([`crate::retina::LmsSet::count`]).
    thr: Vec<ThresholdLms>,
    grid: Grid,
    xc: Engine,
    /// Rate the filters and grid are built for (0 = none yet).
    built_fe: f64,
    decimation: u32,
    dec_phase: u32,
    interpolate: bool,
    idx: f64,
    active: bool,
    started: bool,
    last_px: [f32; N_PIXELS],
    queue: VecDeque<Measurement>,
    slow: Option<SlowLk>,
    slow_queue: Option<SlowEstimate>,
    /// The next processed sample is the first of a segment.
    fresh: bool,
    /// Index (`idx`) of the newest sample the light-change gate flagged.
    light_idx: Option<f64>,
    /// The time of the newest flagged sample not yet polled ([`Estimator::poll_light_change`]).
    light_t: Option<TimeUs>,
    /// The time of the newest energy transient not yet polled
    /// ([`Estimator::poll_energy_transient`]).
    transient_t: Option<TimeUs>,
    stats: EstimatorStats,
}

impl Estimator {
    /// A production estimator (running-sums cross-correlation).
    pub fn new(cfg: EstimatorConfig) -> Result<Estimator, ConfigError> {
        Self::build(cfg, false)
    }

    /// The same estimator with the paper's direct O(G·N) cross-correlation:
    /// for tests and benchmarks only.
    pub fn with_direct_xcorr(cfg: EstimatorConfig) -> Result<Estimator, ConfigError> {
        Self::build(cfg, true)
    }

    fn build(cfg: EstimatorConfig, direct: bool) -> Result<Estimator, ConfigError> {
        cfg.validate()?;
        let x = &cfg.xcorr;
        let max_fe = cfg.fe_hz.unwrap_or(cfg.max_fe_hz);
        let invalid = |field, value, why| ConfigError::Invalid { field, value, why };
        if x.window_s * max_fe > crate::xcorr::MAX_WINDOW as f64 {
            return Err(invalid(
                "xcorr.window_s",
                x.window_s,
                "window_s × max rate must stay ≤ 1023 samples",
            ));
        }
        let spec = GridSpec::from_config(&cfg);
        let grid = Grid::new(&spec, max_fe).map_err(|_| {
            invalid(
                "xcorr.window_s",
                x.window_s,
                "window must span 3 samples at the lowest xcorr rate",
            )
        })?;
        let hist = Grid::capacity_for(&spec, max_fe);
        let uses_xcorr = cfg.method != Method::Threshold;
        let n_lms = cfg.lms.count();
        let n_xc = if uses_xcorr { n_lms } else { 0 };
        let xc = if direct {
            Engine::Direct((0..n_xc).map(|_| DirectXcorr::new(hist)).collect())
        } else if x.integer_sums {
            Engine::RunningInt(
                (0..n_xc)
                    .map(|_| RunningXcorr::new(hist, grid.len()))
                    .collect(),
            )
        } else {
            Engine::Running(
                (0..n_xc)
                    .map(|_| RunningXcorr::new(hist, grid.len()))
                    .collect(),
            )
        };
        let t = &cfg.threshold;
        Ok(Estimator {
            f64f: Front::new(&cfg),
            f32f: Front::new(&cfg),
            clock: SampleClock::new(ClockConfig {
                fe_hz: cfg.fe_hz,
                min_fe_hz: cfg.min_fe_hz,
                max_fe_hz: cfg.max_fe_hz,
                lock_intervals: cfg.lock_intervals,
                jitter_us: cfg.jitter_us,
                max_fill: cfg.max_fill_samples,
                backwards_restart: cfg.backwards_restart,
            }),
            coeffs: None,
            thr: alloc::vec![ThresholdLms::new(t.median); n_lms],
            grid,
            xc,
            built_fe: 0.0,
            decimation: 1,
            dec_phase: 0,
            interpolate: false,
            idx: 0.0,
            active: false,
            started: false,
            last_px: [0.0; N_PIXELS],
            queue: VecDeque::with_capacity(QUEUE_PER_LMS * n_lms),
            slow: if cfg.slow.enabled {
                Some(SlowLk::new(cfg.slow, cfg.delta_phi_deg)?)
            } else {
                None
            },
            slow_queue: None,
            fresh: false,
            light_idx: None,
            light_t: None,
            transient_t: None,
            stats: EstimatorStats::default(),
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EstimatorConfig {
        &self.cfg
    }

    /// Whether pixels `a` and `b` carry an energy transient
    /// ([`EstimatorConfig::max_energy_ratio`]).
    fn energy_transient(&self, a: usize, b: usize) -> bool {
        let max = self.cfg.max_energy_ratio;
        max > 0.0
            && if self.cfg.single_precision {
                self.f32f.energy_ratio(a, b) > max
            } else {
                self.f64f.energy_ratio(a, b) > max
            }
    }

    /// Time of the newest sample the light-change gate flagged
    /// ([`EstimatorConfig::light_gate_ratio`], [`EstimatorConfig::light_step_decades`]), or of
    /// an instant step of the light too small for the gate to hold ([`LIGHT_STEP_TELL_LN`]),
    /// since the last poll, if any: for [`crate::Fusion::light_changed`].
    pub fn poll_light_change(&mut self) -> Option<TimeUs> {
        self.light_t.take()
    }

    /// The time of the newest sample at which the energy-transient test
    /// ([`EstimatorConfig::max_energy_ratio`]) dropped a cross-correlation measurement, once
    /// (`None` until the next): an edge of light far stronger than the texture is crossing
    /// the retina. The fusion makes a jump then wait ([`crate::Fusion::energy_transient`]).
    pub fn poll_energy_transient(&mut self) -> Option<TimeUs> {
        self.transient_t.take()
    }

    /// Counters.
    pub fn stats(&self) -> EstimatorStats {
        let mut s = self.stats;
        s.clock = self.clock.stats;
        s
    }

    /// The locked sampling rate, Hz, once there is one.
    pub fn fe_hz(&self) -> Option<f64> {
        self.clock.is_locked().then(|| self.clock.fe_hz())
    }

    /// The cross-correlation grid currently in use (built for the
    /// cross-correlation rate, i.e. after decimation).
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Hands in one sample. Measurements it completes are queued for
    /// [`Estimator::poll_measurement`].
    pub fn handle_sample(&mut self, s: &Sample) {
        self.stats.samples += 1;
        if !s.is_valid() {
            self.stats.bad_values += 1;
            return;
        }
        match self.clock.tick(s.t) {
            Tick::Reject => {}
            Tick::Locking => self.active = false,
            Tick::Fresh => {
                self.start_segment();
                self.process(s.t, &s.px, true);
            }
            Tick::Next { missing } => {
                if !self.active {
                    self.start_segment();
                } else if missing > 0 {
                    let n = missing + 1;
                    for j in 1..n {
                        let w = j as f32 / n as f32;
                        let mut px = [0.0f32; N_PIXELS];
                        for (k, p) in px.iter_mut().enumerate() {
                            *p = self.last_px[k] + (s.px[k] - self.last_px[k]) * w;
                        }
                        self.process(s.t, &px, false);
                        self.stats.filled += 1;
                    }
                }
                self.process(s.t, &s.px, true);
            }
        }
    }

    /// A new time base (the source restarted its clock, e.g. a sensor board's `RESTART` flag):
    /// the next sample starts a new segment, whatever its timestamp, instead of being rejected
    /// as going backwards or taken as a jump.
    pub fn restart_time_base(&mut self) {
        self.clock.restart();
        self.active = false;
    }

    /// The newest slow-method estimate not yet taken ([`crate::slow`]; at most one is kept: a
    /// newer one replaces it).
    #[must_use]
    pub fn poll_slow(&mut self) -> Option<SlowEstimate> {
        self.slow_queue.take()
    }

    /// The oldest lattice time-of-travel event not yet taken ([`crate::lattice`], found on the
    /// slow method's frames).
    pub fn poll_lattice(&mut self) -> Option<crate::lattice::LatticeEvent> {
        self.slow.as_mut().and_then(SlowLk::poll_lattice)
    }

    /// The oldest queued measurement. Each call removes it from the queue;
    /// the queue holds the measurements of the last 64 samples at least.
    #[must_use]
    pub fn poll_measurement(&mut self) -> Option<Measurement> {
        self.queue.pop_front()
    }

    /// Starts a contiguous segment: rebuilds filters and grid if the rate
    /// changed, else resets their state.
    fn start_segment(&mut self) {
        if self.started {
            self.stats.resets += 1;
        }
        self.started = true;
        self.active = true;
        let fe = self.clock.fe_hz();
        if libm::fabs(fe / self.built_fe - 1.0) > 1e-3 || self.coeffs.is_none() {
            self.rebuild(fe);
        }
        self.thr.iter_mut().for_each(ThresholdLms::reset);
        match &mut self.xc {
            Engine::Running(v) => v.iter_mut().for_each(RunningXcorr::reset),
            Engine::RunningInt(v) => v.iter_mut().for_each(RunningXcorr::reset),
            Engine::Direct(v) => v.iter_mut().for_each(DirectXcorr::reset),
        }
        self.idx = 0.0;
        self.dec_phase = 0;
        self.fresh = true;
        self.light_idx = None;
        self.light_t = None;
        self.transient_t = None;
        if let Some(c) = &self.coeffs {
            if self.cfg.single_precision {
                self.f32f.restart(c, fe, self.cfg.xcorr.window_s);
            } else {
                self.f64f.restart(c, fe, self.cfg.xcorr.window_s);
            }
        }
        if let Some(sl) = &mut self.slow {
            sl.restart(fe);
        }
    }

    fn rebuild(&mut self, fe: f64) {
        let c = &self.cfg;
        // The config was validated against min_fe_hz and the clock only locks
        // within [min_fe_hz, max_fe_hz], so these cannot fail; if they ever
        // did, the detectors stay off rather than run on a wrong design.
        self.coeffs = BandpassCoeffs::new(c.highpass_hz, c.lowpass_hz, fe).ok();
        self.interpolate = c.threshold_interpolates(fe);
        self.decimation = c.xcorr_decimation(fe);
        let x = &c.xcorr;
        let fx = fe / self.decimation as f64;
        let ok = self.grid.rebuild(&GridSpec::from_config(c), fx).is_ok();
        self.grid.set_min_std(x.min_std);
        if !ok {
            self.coeffs = None;
        }
        match &mut self.xc {
            Engine::Running(v) => v.iter_mut().for_each(|r| r.configure(&self.grid)),
            Engine::RunningInt(v) => v.iter_mut().for_each(|r| r.configure(&self.grid)),
            Engine::Direct(_) => {}
        }
        self.built_fe = fe;
    }

    fn emit(&mut self, m: Measurement) {
        if self.queue.len() == QUEUE_PER_LMS * self.thr.len() {
            self.queue.pop_front();
            self.stats.dropped += 1;
        }
        self.queue.push_back(m);
    }

    fn process(&mut self, t: TimeUs, px: &[f32; N_PIXELS], emit: bool) {
        if self.coeffs.is_none() {
            return;
        }
        self.stats.processed += 1;
        self.last_px = *px;
        if let Some(sl) = &mut self.slow {
            let fresh = core::mem::replace(&mut self.fresh, false);
            if let Some(e) = sl.handle(t, px, fresh) {
                self.slow_queue = Some(e);
            }
        }
        let mut y = [0.0f64; N_PIXELS];
        let mut y32 = [0.0f32; N_PIXELS];
        let single = self.cfg.single_precision;
        let out = if single {
            let o = self.f32f.filter(px, &mut y32);
            if self.cfg.method != Method::Threshold {
                y = y32.map(f64::from);
            }
            o
        } else {
            self.f64f.filter(px, &mut y)
        };
        if out.light_step && !out.light_change {
            self.light_t = Some(t);
        }
        if out.light_change {
            self.light_idx = Some(self.idx);
            self.light_t = Some(t);
            self.stats.light_change_samples += 1;
        }
        if out.zero_delay {
            self.stats.common_mode_zero_delay += 1;
        }
        if out.line_cancelled {
            self.stats.line_cancelled += 1;
        }
        if out.common_mode_rejected {
            self.stats.common_mode_rejected += 1;
        }
        // Samples since the last light change (∞ without one).
        let since_light = self.light_idx.map_or(f64::INFINITY, |l| self.idx - l);
        let te = self.clock.te_s();
        let dphi = self.cfg.delta_phi_deg;
        if self.cfg.method != Method::Xcorr {
            let ev = if single {
                self.f32f.events(&y32, self.idx, self.interpolate)
            } else {
                self.f64f.events(&y, self.idx, self.interpolate)
            };
            let (dmin, dmax) = (self.cfg.threshold.dt_min_s, self.cfg.threshold.dt_max_s);
            for l in 0..self.thr.len() {
                let (a, b) = lms_pixels(l);
                let out = self.thr[l].handle(self.idx, &ev[a], &ev[b], te, dmin, dmax);
                self.stats.threshold_outliers += out.outliers as u64;
                if !emit {
                    continue;
                }
                for (dt, score, mid) in out.dt.into_iter().flatten() {
                    // The pair's first crossing (dt before the second, a few samples of
                    // hysteresis before that) must come after the light change.
                    if since_light <= dt / te + 2.0 {
                        self.stats.light_gated += 1;
                        continue;
                    }
                    self.stats.threshold_measurements += 1;
                    let back = (self.idx - mid).max(0.0) * te + self.cfg.filter_delay_s;
                    self.emit(Measurement {
                        t,
                        described: t + -(libm::round(back * 1e6) as i64),
                        lms: l as u8,
                        method: MethodKind::Threshold,
                        of_dps: (dphi / dt) as f32,
                        score: score as f32,
                    });
                }
            }
        }
        self.idx += 1.0;
        if self.cfg.method == Method::Threshold {
            return;
        }
        self.dec_phase += 1;
        if self.dec_phase < self.decimation {
            return;
        }
        self.dec_phase = 0;
        let rho_min = self.cfg.xcorr.rho_min;
        let tex = te * self.decimation as f64;
        for l in 0..self.thr.len() {
            let (a, b) = lms_pixels(l);
            let (qa, qb) = (quantise(y[a]), quantise(y[b]));
            let r: Result<Hit, Miss> = match &mut self.xc {
                Engine::Running(v) => {
                    v[l].push(qa, qb);
                    if !emit {
                        continue;
                    }
                    v[l].evaluate(&self.grid, rho_min)
                }
                Engine::RunningInt(v) => {
                    v[l].push(qa, qb);
                    if !emit {
                        continue;
                    }
                    v[l].evaluate(&self.grid, rho_min)
                }
                Engine::Direct(v) => {
                    v[l].push(qa, qb);
                    if !emit {
                        continue;
                    }
                    v[l].evaluate(&self.grid, rho_min)
                }
            };
            match r {
                Ok(hit)
                    if since_light
                        <= (self.grid.n as f64 + libm::fabs(hit.delay_samples))
                            * self.decimation as f64 =>
                {
                    self.stats.light_gated += 1;
                }
                Ok(_) if self.energy_transient(a, b) => {
                    self.stats.energy_transient += 1;
                    self.transient_t = Some(t);
                }
                Ok(hit) if hit.ambiguous && self.cfg.xcorr.reject_ambiguous => {
                    self.stats.xcorr_ambiguous += 1;
                }
                Ok(hit)
                    if self.cfg.xcorr.min_peak_contrast > 0.0
                        && !hit.stands_out(self.cfg.xcorr.min_peak_contrast) =>
                {
                    self.stats.xcorr_flat_peak += 1;
                }
                Ok(hit) => {
                    self.stats.xcorr_measurements += 1;
                    // The window spans [t − Tw, t] of one pixel and the same span Δt earlier of
                    // the other: it describes the motion around its centre.
                    let span = (self.grid.n as f64 + libm::fabs(hit.delay_samples)) * tex;
                    let back = 0.5 * span + self.cfg.filter_delay_s;
                    self.emit(Measurement {
                        t,
                        described: t + -(libm::round(back * 1e6) as i64),
                        lms: l as u8,
                        method: MethodKind::Xcorr,
                        of_dps: (dphi / (hit.delay_samples * tex)) as f32,
                        score: hit.rho as f32,
                    });
                }
                Err(Miss::LowRho) => self.stats.xcorr_low_rho += 1,
                Err(Miss::Edge) => self.stats.xcorr_edge += 1,
                Err(Miss::Flat) => self.stats.xcorr_flat += 1,
                Err(Miss::Warmup) => {}
            }
        }
    }
}
