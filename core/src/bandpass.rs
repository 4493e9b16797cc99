//! The 3–30 Hz band-pass of paper §3.1: a first-order high-pass followed by a
//! second-order Butterworth low-pass, both discretised with the bilinear
//! transform pre-warped at their corner frequency for the running sampling
//! rate (spec: \[D\]), so that the corners sit exactly at 3 and 30 Hz whatever
//! Fe (100 Hz … 2 kHz).
//!
//! Coefficients ([`BandpassCoeffs`]) are computed once and validated; the
//! per-pixel state ([`Bandpass`]) is separate and resettable. The same filter
//! on both pixels of a pair leaves their time of travel unchanged.

use core::f64::consts::{PI, SQRT_2};

use crate::signal::Signal;

/// Validated coefficients for one sampling rate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BandpassCoeffs {
    // High-pass: y = hb0·(x − x1) − ha1·y1.
    hb0: f64,
    ha1: f64,
    // Low-pass biquad (direct form I): b0, b1, b2, a1, a2.
    lb: [f64; 3],
    la: [f64; 2],
    fe_hz: f64,
}

/// Why coefficients cannot be built.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
#[error(
    "band-pass {low_hz}–{high_hz} Hz impossible at Fe = {fe_hz} Hz (need 0 < low < high < 0.5·Fe)"
)]
pub struct BandpassError {
    /// High-pass corner asked.
    pub low_hz: f64,
    /// Low-pass corner asked.
    pub high_hz: f64,
    /// Sampling rate.
    pub fe_hz: f64,
}

impl BandpassCoeffs {
    /// Coefficients for corners `low_hz` (high-pass) and `high_hz`
    /// (low-pass) at sampling rate `fe_hz`.
    pub fn new(low_hz: f64, high_hz: f64, fe_hz: f64) -> Result<Self, BandpassError> {
        let ok = low_hz.is_finite()
            && high_hz.is_finite()
            && fe_hz.is_finite()
            && low_hz > 0.0
            && low_hz < high_hz
            && high_hz < 0.5 * fe_hz;
        if !ok {
            return Err(BandpassError {
                low_hz,
                high_hz,
                fe_hz,
            });
        }
        // Pre-warped analog corners: K = tan(π f / Fe).
        let kh = libm::tan(PI * low_hz / fe_hz);
        let hb0 = 1.0 / (1.0 + kh);
        let ha1 = (kh - 1.0) / (kh + 1.0);
        let kl = libm::tan(PI * high_hz / fe_hz);
        let k2 = kl * kl;
        let norm = 1.0 / (1.0 + SQRT_2 * kl + k2);
        let b0 = k2 * norm;
        Ok(BandpassCoeffs {
            hb0,
            ha1,
            lb: [b0, 2.0 * b0, b0],
            la: [2.0 * (k2 - 1.0) * norm, (1.0 - SQRT_2 * kl + k2) * norm],
            fe_hz,
        })
    }

    /// The sampling rate these coefficients are for.
    pub fn fe_hz(&self) -> f64 {
        self.fe_hz
    }

    /// The coefficients in the precision `S` runs in (rounded once, here).
    pub fn taps<S: Signal>(&self) -> Taps<S> {
        Taps {
            hb0: S::from_f64(self.hb0),
            ha1: S::from_f64(self.ha1),
            lb: self.lb.map(S::from_f64),
            la: self.la.map(S::from_f64),
        }
    }

    /// Magnitude of the digital transfer function at `f_hz` (evaluated on the
    /// unit circle from the coefficients).
    pub fn gain_at(&self, f_hz: f64) -> f64 {
        let w = 2.0 * PI * f_hz / self.fe_hz;
        // z^-1 = e^{-jw}
        let (c1, s1) = (libm::cos(w), -libm::sin(w));
        let (c2, s2) = (libm::cos(2.0 * w), -libm::sin(2.0 * w));
        // High-pass: hb0 (1 − z^-1) / (1 + ha1 z^-1)
        let hn = cabs(self.hb0 * (1.0 - c1), -self.hb0 * s1);
        let hd = cabs(1.0 + self.ha1 * c1, self.ha1 * s1);
        let ln = cabs(
            self.lb[0] + self.lb[1] * c1 + self.lb[2] * c2,
            self.lb[1] * s1 + self.lb[2] * s2,
        );
        let ld = cabs(
            1.0 + self.la[0] * c1 + self.la[1] * c2,
            self.la[0] * s1 + self.la[1] * s2,
        );
        hn / hd * ln / ld
    }
}

fn cabs(re: f64, im: f64) -> f64 {
    libm::sqrt(re * re + im * im)
}

/// Magnitude of the analog prototype (1st-order high-pass at `low_hz` ×
/// 2nd-order Butterworth low-pass at `high_hz`) at `f_hz`.
pub fn analog_gain(low_hz: f64, high_hz: f64, f_hz: f64) -> f64 {
    let r = f_hz / low_hz;
    let hp = r / libm::sqrt(1.0 + r * r);
    let q = f_hz / high_hz;
    let lp = 1.0 / libm::sqrt(1.0 + q * q * q * q);
    hp * lp
}

/// The frequency at which the analog prototype has the same gain as the
/// pre-warped digital filter at `f_hz` (the bilinear frequency warping, exact
/// at both corners): used to state the analytic response of the digital
/// filter per section.
pub fn warped_hz(corner_hz: f64, f_hz: f64, fe_hz: f64) -> f64 {
    corner_hz * libm::tan(PI * f_hz / fe_hz) / libm::tan(PI * corner_hz / fe_hz)
}

/// Mains flicker: lamps on 50 Hz and 60 Hz mains flicker at twice that, 100 Hz and 120 Hz.
pub const MAINS_FLICKER_HZ: [f64; 2] = [100.0, 120.0];

/// Notches at the mains flicker frequencies, after the band-pass (see
/// [`crate::EstimatorConfig::mains_notch_q`]): second-order notches (bilinear, the "cookbook"
/// form: zeros on the unit circle at `f0`, poles just inside at the same angle, unity gain
/// away from it), one per frequency of [`MAINS_FLICKER_HZ`] below `0.45·Fe` (at lower rates
/// a frequency is at or beyond Nyquist and aliases: a notch there would cut the band instead).
///
/// Why: the 30 Hz low-pass leaves −28 dB of 100 Hz (−31 dB of 120 Hz), and that residue is
/// periodic: in a pair's cross-correlation it adds a cosine of period 10 ms (8.3 ms) whose
/// crest pulls the peak towards the nearest multiple of it — at 100 °/s (Δt = 43 ms) towards
/// 40 ms, i.e. +7.5 %. Measured on `check`'s `flicker-100` (30 % depth): bias +4.9 °/s at
/// 100 °/s, `flicker-120` +2.5 °/s; the replays filtered by such notches before `totflow`: 0.00.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NotchCoeffs {
    /// Per notch, normalised by `a0`: `b0 = b2`, `b1 = a1` (a notch's numerator is
    /// `1 − 2cos ω0·z⁻¹ + z⁻²`), `a2`.
    s: [NotchSection<f64>; 2],
    n: usize,
    fe_hz: f64,
}

/// One notch's coefficients: `H(z) = (b0 + a1 z⁻¹ + b0 z⁻²) / (1 + a1 z⁻¹ + a2 z⁻²)`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct NotchSection<S> {
    b0: S,
    a1: S,
    a2: S,
}

impl NotchCoeffs {
    /// Notches of quality factor `q` (centre ÷ −3 dB width) at every frequency of
    /// [`MAINS_FLICKER_HZ`] below `0.45·fe_hz`; none when `q` is 0 (off) or not finite.
    pub fn mains(q: f64, fe_hz: f64) -> NotchCoeffs {
        let mut c = NotchCoeffs {
            fe_hz,
            ..Default::default()
        };
        if !(q.is_finite() && q > 0.0 && fe_hz.is_finite() && fe_hz > 0.0) {
            return c;
        }
        for f0 in MAINS_FLICKER_HZ {
            if f0 >= 0.45 * fe_hz {
                continue;
            }
            let w0 = 2.0 * PI * f0 / fe_hz;
            let alpha = libm::sin(w0) / (2.0 * q);
            let a0 = 1.0 + alpha;
            c.s[c.n] = NotchSection {
                b0: 1.0 / a0,
                a1: -2.0 * libm::cos(w0) / a0,
                a2: (1.0 - alpha) / a0,
            };
            c.n += 1;
        }
        c
    }

    /// How many notches there are (0, 1 or 2).
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether there is none.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The coefficients in the precision `S` runs in.
    pub fn taps<S: Signal>(&self) -> NotchTaps<S> {
        let conv = |s: &NotchSection<f64>| NotchSection {
            b0: S::from_f64(s.b0),
            a1: S::from_f64(s.a1),
            a2: S::from_f64(s.a2),
        };
        NotchTaps {
            s: [conv(&self.s[0]), conv(&self.s[1])],
            n: self.n,
        }
    }

    /// Magnitude of the notches' transfer function at `f_hz`.
    pub fn gain_at(&self, f_hz: f64) -> f64 {
        let w = 2.0 * PI * f_hz / self.fe_hz;
        let (c1, s1) = (libm::cos(w), -libm::sin(w));
        let (c2, s2) = (libm::cos(2.0 * w), -libm::sin(2.0 * w));
        self.s[..self.n]
            .iter()
            .map(|s| {
                cabs(s.b0 + s.a1 * c1 + s.b0 * c2, s.a1 * s1 + s.b0 * s2)
                    / cabs(1.0 + s.a1 * c1 + s.a2 * c2, s.a1 * s1 + s.a2 * s2)
            })
            .product()
    }
}

/// [`NotchCoeffs`] in one precision.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NotchTaps<S> {
    s: [NotchSection<S>; 2],
    n: usize,
}

/// Per-pixel state of the notches (transposed Direct Form II: two values per notch), in the
/// precision `S`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Notch<S = f64> {
    z: [[S; 2]; 2],
}

impl<S: Signal> Notch<S> {
    /// Forgets the past (the band-pass's output it follows starts at 0).
    pub fn reset(&mut self) {
        *self = Notch::default();
    }

    /// Filters one value through every notch.
    #[inline]
    pub fn step(&mut self, c: &NotchTaps<S>, mut v: S) -> S {
        // `n` is at most 2 by construction; saying so lets the compiler drop the slice's bounds
        // check (measured on the Cortex-M4F: 838 → 833 instructions per LMS-sample).
        for (s, z) in c.s[..c.n.min(2)].iter().zip(self.z.iter_mut()) {
            let y = s.b0 * v + z[0];
            z[0] = s.a1 * (v - y) + z[1];
            z[1] = s.b0 * v - s.a2 * y;
            v = y;
        }
        v
    }
}

/// The coefficients in one precision ([`BandpassCoeffs::taps`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Taps<S> {
    hb0: S,
    ha1: S,
    lb: [S; 3],
    la: [S; 2],
}

/// Per-pixel filter state, in the precision `S` (`f64` by default; `f32` for a
/// single-precision FPU, see [`crate::signal`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Bandpass<S = f64> {
    x1: S,
    hy1: S,
    lx: [S; 2],
    ly: [S; 2],
    primed: bool,
}

impl<S: Signal> Bandpass<S> {
    /// Forgets the past; the next sample is taken as the new steady level
    /// (output starts at 0 instead of with a step transient).
    pub fn reset(&mut self) {
        *self = Bandpass::default();
    }

    /// Filters one input value with coefficients in the same precision.
    #[inline]
    pub fn step_taps(&mut self, c: &Taps<S>, x: S) -> S {
        if !self.primed {
            self.x1 = x;
            self.primed = true;
        }
        let h = c.hb0 * (x - self.x1) - c.ha1 * self.hy1;
        self.x1 = x;
        self.hy1 = h;
        let y = c.lb[0] * h + c.lb[1] * self.lx[0] + c.lb[2] * self.lx[1]
            - c.la[0] * self.ly[0]
            - c.la[1] * self.ly[1];
        self.lx = [h, self.lx[0]];
        self.ly = [y, self.ly[0]];
        y
    }
}

impl Bandpass<f64> {
    /// Filters one input value.
    #[inline]
    pub fn step(&mut self, c: &BandpassCoeffs, x: f64) -> f64 {
        let t = c.taps::<f64>();
        self.step_taps(&t, x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Steady-state amplitude of the filter's response to a unit sine.
    fn measured_gain(fe: f64, f: f64) -> f64 {
        let c = BandpassCoeffs::new(3.0, 30.0, fe).unwrap();
        let mut s = Bandpass::default();
        // Let the 3 Hz high-pass settle (τ ≈ 53 ms) then measure over whole periods.
        let settle = (2.0 * fe) as usize;
        let periods = libm::ceil(2.0 * f) as usize; // ≥ 2 s worth of cycles
        let n = (periods as f64 * fe / f) as usize;
        let (mut sc, mut ss) = (0.0, 0.0);
        for i in 0..settle + n {
            let ph = 2.0 * PI * f * i as f64 / fe;
            let y = s.step(&c, libm::sin(ph));
            if i >= settle {
                sc += y * libm::cos(ph);
                ss += y * libm::sin(ph);
            }
        }
        2.0 * libm::sqrt(sc * sc + ss * ss) / n as f64
    }

    #[test]
    fn gain_matches_analytic_response() {
        for fe in [100.0, 500.0, 1000.0] {
            let c = BandpassCoeffs::new(3.0, 30.0, fe).unwrap();
            for f in [1.0, 3.0, 10.0, 30.0, 100.0] {
                if f >= 0.5 * fe {
                    continue; // 100 Hz at Fe = 100 Hz is not a frequency the filter can see
                }
                let m = measured_gain(fe, f);
                let h = c.gain_at(f);
                // Measured (time domain) against the transfer function: DFT leakage only.
                assert!((m - h).abs() < 2e-3, "fe {fe} f {f}: measured {m} vs H {h}");
                // Transfer function against the analog prototype with bilinear
                // warping of each section (exact by construction).
                let hp_r = warped_hz(3.0, f, fe) / 3.0;
                let lp_r = warped_hz(30.0, f, fe) / 30.0;
                let analytic = hp_r / (1.0 + hp_r * hp_r).sqrt() / (1.0 + lp_r.powi(4)).sqrt();
                assert!(
                    (h - analytic).abs() < 1e-9,
                    "fe {fe} f {f}: H {h} vs analytic {analytic}"
                );
            }
            // Pre-warping puts both corners exactly at −3 dB of their section.
            let at3 =
                c.gain_at(3.0) / (1.0 / (1.0 + (warped_hz(30.0, 3.0, fe) / 30.0).powi(4)).sqrt());
            assert!(
                (at3 - core::f64::consts::FRAC_1_SQRT_2).abs() < 1e-9,
                "fe {fe}: {at3}"
            );
        }
        // At 1 kHz the digital response is close to the analog one everywhere in band.
        let c = BandpassCoeffs::new(3.0, 30.0, 1000.0).unwrap();
        for f in [1.0, 3.0, 10.0, 30.0, 100.0] {
            let rel = c.gain_at(f) / analog_gain(3.0, 30.0, f);
            assert!((rel - 1.0).abs() < 0.15, "f {f}: {rel}");
        }
        assert!((c.gain_at(10.0) - analog_gain(3.0, 30.0, 10.0)).abs() < 0.01);
    }

    #[test]
    fn mains_notches_null_100_and_120_hz_and_leave_the_band() {
        let c = NotchCoeffs::mains(5.0, 1000.0);
        assert_eq!(c.len(), 2);
        for f0 in MAINS_FLICKER_HZ {
            assert!(c.gain_at(f0) < 1e-9, "{f0} Hz: {}", c.gain_at(f0));
        }
        // The band (3–30 Hz) within 1 %.
        for f in [1.0, 3.0, 10.0, 30.0] {
            assert!(
                (c.gain_at(f) - 1.0).abs() < 0.01,
                "{f} Hz: {}",
                c.gain_at(f)
            );
        }
        // Mains is held within ±1 %: at 99–101 Hz and 119–121 Hz the flicker is cut ≥ 17 dB.
        for f in [99.0, 101.0, 119.0, 121.0] {
            assert!(c.gain_at(f) < 0.15, "{f} Hz: {}", c.gain_at(f));
        }
        // Time domain, in f32 as on a Cortex-M4F: a 100 Hz sine is gone after the transient,
        // a 10 Hz one passes.
        let t = c.taps::<f32>();
        for (f, lo, hi) in [(100.0, 0.0, 1e-3), (120.0, 0.0, 1e-3), (10.0, 0.99, 1.01)] {
            let mut s = Notch::<f32>::default();
            let mut peak = 0.0f32;
            for i in 0..2000 {
                let y = s.step(
                    &t,
                    libm::sinf(2.0 * core::f32::consts::PI * f * i as f32 / 1000.0),
                );
                if i >= 1000 {
                    peak = peak.max(y.abs());
                }
            }
            assert!((lo..=hi).contains(&peak), "{f} Hz: peak {peak}");
        }
        // At Fe = 250 Hz, 120 Hz is beyond 0.45·Fe (112.5 Hz: too near Nyquist for a notch that
        // would not cut into the band's neighbourhood): one notch, at 100 Hz.
        assert_eq!(NotchCoeffs::mains(5.0, 250.0).len(), 1);
        assert!(NotchCoeffs::mains(5.0, 200.0).is_empty());
        // Off, or nonsense: no notch, unity gain.
        for c in [
            NotchCoeffs::mains(0.0, 1000.0),
            NotchCoeffs::mains(f64::NAN, 1000.0),
        ] {
            assert!(c.is_empty());
            assert_eq!(c.gain_at(100.0), 1.0);
            let mut s = Notch::<f64>::default();
            assert_eq!(s.step(&c.taps(), 0.25), 0.25);
        }
    }

    #[test]
    fn rejects_impossible_corners() {
        assert!(BandpassCoeffs::new(3.0, 30.0, 50.0).is_err());
        assert!(BandpassCoeffs::new(30.0, 3.0, 1000.0).is_err());
        assert!(BandpassCoeffs::new(f64::NAN, 30.0, 1000.0).is_err());
        assert!(BandpassCoeffs::new(3.0, 30.0, 2000.0).is_ok());
    }

    #[test]
    fn constant_input_gives_zero_output() {
        let c = BandpassCoeffs::new(3.0, 30.0, 1000.0).unwrap();
        let mut s = Bandpass::default();
        for _ in 0..100 {
            assert_eq!(s.step(&c, 0.7), 0.0);
        }
    }
}
