//! A spectral line in the light: aliased flicker that is common to all pixels.
//!
//! An LED dimmer's PWM at ≈ 1 kHz, sampled at Fe ≈ 1 kHz, lands at its difference frequency — a
//! few Hz, inside time of travel's 3–30 Hz band — with the same phase on all 12 pixels. In a
//! pair's cross-correlation it adds a broad hump around zero delay, which pulls the peak
//! towards a faster flow (+13.8 °/s at 100 °/s under 10 % PWM, `check --scenario
//! flicker-pwm-10`, before this). The energy tests of [`crate::estimator`] catch it only when
//! it is as strong as the texture's differences; a weaker one is still a bias.
//!
//! What tells it from motion is that it is a **line**: one frequency, held for seconds, in the
//! pixels' common mode, while a texture's common mode is broad and wanders. [`LineTracker`]
//! follows the strongest line of the common mode with constrained second-order adaptive notches
//! (Nehorai 1985: zeros on the unit circle at ±ω, poles at radius ρ on the same angle; `a =
//! −2 cos ω` adapted by a normalised gradient through the notch's recursion): a wide one
//! ([`LINE_ACQUIRE_BANDWIDTH_HZ`]) finds the line — a notch only feels a line within a few of
//! its bandwidths — and a narrow one ([`LINE_BANDWIDTH_HZ`]) follows it, moved to the wide
//! one's frequency while unlocked and more than [`LINE_RESEED_HZ`] from it. They adapt on the
//! common mode through two high-passes at [`LINE_PREFILTER_HZ`] (a texture's common mode has
//! most of its energy below the band, on the band-pass's skirt, and a notch followed it to
//! 2 Hz on two seeds of four); the line taken out comes from the narrow notch on the unfiltered
//! common mode, so it has the line's own phase. It **locks** when the frequency's jitter about
//! its 0.15 s mean stays below [`LINE_MAX_JITTER_HZ`] inside [`LINE_LOCK_RANGE_HZ`] and the line
//! carries at least [`LINE_MIN_SHARE`] of the pixels' energy, with hysteresis to unlock. While
//! locked, [`LineCanceller`] takes the line out of every band-passed pixel, fading in and out;
//! a notch 0.64 Hz wide takes little of a texture even on a false lock.
//!
//! Measured (`check --scenario flicker-pwm-10 --seed N`, N = 1…4, `--no-flicker-line` →
//! default): valid 83.7, 84.4, 75.6, 74.2 → 95.0, 97.0, 96.0, 97.0 %, bias +13.8, +6.5, +6.5,
//! +12.4 → +1.3, +0.4, +0.4, +0.3 °/s, CV 0.12–0.31 → 0.014–0.049, outliers 5.6–14.9 → 0–0.9 %.
//! It locks ≈ 2 s after the start there (3 s over the unit tests' harsher texture).

use crate::signal::Signal;

/// −3 dB bandwidth of the notch, Hz: the pole radius is `exp(−π·B/Fe)`.
pub const LINE_BANDWIDTH_HZ: f64 = 0.64;
/// The frequencies the tracker may take, Hz (time of travel's band, with a margin).
pub const LINE_RANGE_HZ: (f64, f64) = (2.0, 40.0);
/// A locked line lies in this range, Hz (the band-pass leaves little of anything outside it).
pub const LINE_LOCK_RANGE_HZ: (f64, f64) = (3.0, 35.0);
/// Largest jitter of the tracked frequency (its RMS about its own mean, both over 0.15 s) for
/// a lock, Hz. Measured on `check`'s band-passed pixels (1 s statistics, before the pre-filter):
/// an aliased PWM 0.012–0.023 Hz (median), the textures of `constant`, `paper-flight`,
/// `shadow-sweep` and `light-steps-200` 0.11–0.46 Hz.
pub const LINE_MAX_JITTER_HZ: f64 = 0.05;
/// A locked line unlocks when its jitter exceeds this many times the locking bound.
pub const LINE_UNLOCK_JITTER: f64 = 4.0;
/// Smallest share of the pixels' mean energy the line must carry for a lock (a line too weak
/// to move a correlation peak is left alone). Measured: 10 % PWM 0.09–0.19, textures' lines
/// 0.006–0.10 (median; the printed pattern of `light-steps-800` 0.10, which the estimator's
/// stand-down covers).
pub const LINE_MIN_SHARE: f64 = 0.03;
/// Largest share of the pixels' mean energy at which a line starts being taken out: a
/// stronger one is the energy tests' of [`crate::estimator`] (measured: 10 % PWM 0.14 median,
/// 0.35 over dark texture; 30 % 0.49–0.67).
pub const LINE_MAX_SHARE: f64 = 0.3;
/// Largest share at which a line that is being taken out keeps being so.
pub const LINE_MAX_SHARE_HELD: f64 = 0.45;
/// Memory of the lock's statistics (leaky means), s.
pub const LINE_MEMORY_S: f64 = 0.5;
/// −3 dB bandwidth of the wide notch that finds a line for the narrow one, Hz.
pub const LINE_ACQUIRE_BANDWIDTH_HZ: f64 = 4.0;
/// While unlocked, the narrow notch is moved to the wide one's frequency when further from it
/// than this, Hz.
pub const LINE_RESEED_HZ: f64 = 1.0;
/// Corner of the high-passes before the adaptation, Hz.
pub const LINE_PREFILTER_HZ: f64 = 3.5;
/// Memory of the frequency's mean the jitter is measured about, and of the jitter, s (0.25
/// locked later: `flicker-pwm-10` at 94.0 % valid instead of 95.5 %).
const LINE_FAST_S: f64 = 0.15;
/// Time constant of the cancellation's fade in and out, s.
pub const LINE_FADE_S: f64 = 0.1;
/// Normalised step of the frequency's gradient, per second of samples (`μ = this / Fe`; 4 and
/// 8 jittered past the lock on `flicker-pwm-10`, 1 took ≈ 5 s to come from 12 Hz).
const LINE_STEP_PER_S: f64 = 2.0;

/// One constrained adaptive notch (zeros `1 + a z⁻¹ + z⁻²`, poles at radius ρ on the same
/// angle), adapted by a normalised gradient through its recursion.
#[derive(Clone, Copy, Debug, Default)]
struct Anf<S: Signal> {
    /// `a = −2 cos ω`.
    a: S,
    rho: S,
    rho2: S,
    mu: S,
    a_min: S,
    a_max: S,
    x1: S,
    x2: S,
    e1: S,
    e2: S,
    s1: S,
    s2: S,
    /// Leaky power of the gradient signal (its normalisation), 0.1 s; `a` is held until it
    /// has seen 0.2 s (a normalisation from a few samples threw `a` anywhere in the range).
    pow: S,
    pow_alpha: S,
    seen: u32,
    seen_needed: u32,
}

impl<S: Signal> Anf<S> {
    fn new(fe: f64, bandwidth_hz: f64, step_per_s: f64, a0: S, (a_min, a_max): (S, S)) -> Anf<S> {
        let rho = libm::exp(-core::f64::consts::PI * bandwidth_hz / fe);
        Anf {
            a: a0,
            rho: S::from_f64(rho),
            rho2: S::from_f64(rho * rho),
            mu: S::from_f64(step_per_s / fe),
            a_min,
            a_max,
            pow_alpha: S::from_f64(libm::exp(-1.0 / (0.1 * fe))),
            seen_needed: (0.2 * fe) as u32,
            ..Anf::default()
        }
    }

    /// Adapts `a` to one sample `x`.
    #[inline]
    fn adapt(&mut self, x: S) {
        let (a, rho, rho2) = (self.a, self.rho, self.rho2);
        let e = x + a * self.x1 + self.x2 - rho * a * self.e1 - rho2 * self.e2;
        // ∂e/∂a through the recursion.
        let s = self.x1 - rho * self.e1 - rho * a * self.s1 - rho2 * self.s2;
        let pa = self.pow_alpha;
        self.pow = pa * self.pow + (S::ONE - pa) * s * s;
        self.seen = self.seen.saturating_add(1);
        if self.seen >= self.seen_needed && self.pow > S::ZERO {
            let na = a - self.mu * e * s / self.pow;
            // `a` grows with the frequency (−2 cos ω).
            self.a = if na < self.a_min {
                self.a_min
            } else if na > self.a_max {
                self.a_max
            } else {
                na
            };
        }
        (self.x2, self.x1) = (self.x1, x);
        (self.e2, self.e1) = (self.e1, e);
        (self.s2, self.s1) = (self.s1, s);
    }
}

/// Tracks the strongest line of one signal and tells whether it is locked.
#[derive(Clone, Copy, Debug, Default)]
pub struct LineTracker<S: Signal> {
    /// The narrow notch that follows the line, and a wide one ([`LINE_ACQUIRE_BANDWIDTH_HZ`])
    /// that finds it: a notch only feels a line within a few of its bandwidths, and on its
    /// own the narrow one wandered off over a broadband common mode.
    narrow: Anf<S>,
    wide: Anf<S>,
    /// `(2π·LINE_RESEED_HZ/Fe)²`: the narrow notch is moved to the wide one's frequency while
    /// unlocked and further from it than [`LINE_RESEED_HZ`].
    reseed_k: S,
    lock_lo: S,
    lock_hi: S,
    /// `(2π·LINE_MAX_JITTER_HZ/Fe)²`: the bound on the jitter of `a` is this times `4 − a²`
    /// (`da = 2 sin ω dω`).
    var_k: S,
    /// The adaptation's input: the signal through two 2nd-order Butterworth high-passes at
    /// [`LINE_PREFILTER_HZ`] (coefficients `hp_b`, `hp_a`; states per stage).
    hp_b: [S; 3],
    hp_a: [S; 2],
    hp: [[S; 4]; 2],
    /// `a`'s leaky mean and its squared deviation from it over `LINE_FAST_S`.
    a_fast: S,
    fast_alpha: S,
    jitter: S,
    warm: u32,
    warm_needed: u32,
    locked: bool,
}

impl<S: Signal> LineTracker<S> {
    /// A tracker for a signal sampled at `fe` Hz, starting at `f0` Hz.
    pub fn new(fe: f64, f0: f64) -> LineTracker<S> {
        let two_pi = 2.0 * core::f64::consts::PI;
        let a_of = |f: f64| -2.0 * libm::cos(two_pi * f / fe);
        let hi = LINE_RANGE_HZ.1.min(0.45 * fe);
        let lock_hi = LINE_LOCK_RANGE_HZ.1.min(0.4 * fe);
        let a0 = S::from_f64(a_of(f0.clamp(LINE_RANGE_HZ.0, hi)));
        let range = (S::from_f64(a_of(LINE_RANGE_HZ.0)), S::from_f64(a_of(hi)));
        let leak = |s: f64| S::from_f64(libm::exp(-1.0 / (s * fe)));
        let k = libm::tan(core::f64::consts::PI * LINE_PREFILTER_HZ.min(0.2 * fe) / fe);
        let sq2 = core::f64::consts::SQRT_2;
        let norm = 1.0 / (1.0 + sq2 * k + k * k);
        LineTracker {
            narrow: Anf::new(fe, LINE_BANDWIDTH_HZ, LINE_STEP_PER_S, a0, range),
            wide: Anf::new(
                fe,
                LINE_ACQUIRE_BANDWIDTH_HZ,
                4.0 * LINE_STEP_PER_S,
                a0,
                range,
            ),
            reseed_k: S::from_f64(libm::pow(two_pi * LINE_RESEED_HZ / fe, 2.0)),
            hp_b: [
                S::from_f64(norm),
                S::from_f64(-2.0 * norm),
                S::from_f64(norm),
            ],
            hp_a: [
                S::from_f64(2.0 * (k * k - 1.0) * norm),
                S::from_f64((1.0 - sq2 * k + k * k) * norm),
            ],
            a_fast: a0,
            lock_lo: S::from_f64(a_of(LINE_LOCK_RANGE_HZ.0)),
            lock_hi: S::from_f64(a_of(lock_hi)),
            var_k: S::from_f64(libm::pow(two_pi * LINE_MAX_JITTER_HZ / fe, 2.0)),
            fast_alpha: leak(LINE_FAST_S),
            warm_needed: (LINE_MEMORY_S * fe) as u32,
            ..LineTracker::default()
        }
    }

    /// One sample `raw` of the signal: adapts the notches and the lock's statistics.
    #[inline]
    pub fn step(&mut self, raw: S) {
        // The adaptation runs on the high-passed signal: a texture's common mode has most of
        // its energy below the band (the band-pass's skirt), and the notch would follow it.
        let mut x = raw;
        for st in self.hp.iter_mut() {
            let y = self.hp_b[0] * x + self.hp_b[1] * st[0] + self.hp_b[2] * st[1]
                - self.hp_a[0] * st[2]
                - self.hp_a[1] * st[3];
            *st = [x, st[0], y, st[2]];
            x = y;
        }
        self.wide.adapt(x);
        self.narrow.adapt(x);
        let gap = self.narrow.a - self.wide.a;
        let four = S::from_f64(4.0);
        if !self.locked && gap * gap > self.reseed_k * (four - self.wide.a * self.wide.a) {
            self.narrow.a = self.wide.a;
        }
        let fa = self.fast_alpha;
        self.a_fast = fa * self.a_fast + (S::ONE - fa) * self.narrow.a;
        let d = self.narrow.a - self.a_fast;
        // Winsorised at twice the unlocking level: the acquisition's sweep must not take
        // seconds to be forgotten once the line is held.
        let cap = S::from_f64(2.0 * LINE_UNLOCK_JITTER) * self.jitter_bound();
        let d2 = if d * d > cap { cap } else { d * d };
        self.jitter = fa * self.jitter + (S::ONE - fa) * d2;
        self.warm = self.warm.saturating_add(1);
    }

    /// Whether a line is locked, updated with `line2` and `pixel_energy` (the line's and the
    /// pixels' mean energies over [`LINE_MEMORY_S`]): it locks when the tracked line held its
    /// frequency inside the band (jitter below [`LINE_MAX_JITTER_HZ`]) and carries at least
    /// [`LINE_MIN_SHARE`] of the pixels' energy, and unlocks when the jitter exceeds [`LINE_UNLOCK_JITTER`]× the bound, the share
    /// falls below half of its floor or the frequency leaves the band: a lock that dropped on
    /// every wobble would let the line back into the pixels each time.
    #[inline]
    pub fn update_lock(&mut self, line2: S, pixel_energy: S) -> bool {
        let in_band = self.a_fast >= self.lock_lo && self.a_fast <= self.lock_hi;
        let share = S::from_f64(LINE_MIN_SHARE) * pixel_energy;
        let bound = self.jitter_bound();
        self.locked = self.warm >= self.warm_needed
            && in_band
            && if self.locked {
                self.jitter < S::from_f64(LINE_UNLOCK_JITTER) * bound
                    && line2 > S::from_f64(0.5) * share
            } else {
                self.jitter < bound && line2 > share
            };
        self.locked
    }

    /// The bound on the jitter of `a` at the present frequency.
    #[inline]
    fn jitter_bound(&self) -> S {
        self.var_k * (S::from_f64(4.0) - self.a_fast * self.a_fast)
    }

    /// The tracked frequency, Hz, at sampling rate `fe`.
    pub fn frequency_hz(&self, fe: f64) -> f64 {
        let a = self.narrow.a.to_f64();
        libm::acos((-a / 2.0).clamp(-1.0, 1.0)) * fe / (2.0 * core::f64::consts::PI)
    }

    /// The narrow notch: `a = −2 cos ω` (ω per sample), its pole radius ρ and ρ².
    #[inline]
    fn notch(&self) -> (S, S, S) {
        (self.narrow.a, self.narrow.rho, self.narrow.rho2)
    }
}

/// A [`LineTracker`] on the mean of several signals, whose line is taken out of every one while
/// it is locked: the line is the tracker's narrow notch run on the mean itself (unfiltered, so
/// that it has the line's own phase).
#[derive(Clone, Copy, Debug, Default)]
pub struct LineCanceller<S: Signal> {
    tracker: LineTracker<S>,
    fe: f64,
    /// The tracker's narrow notch run on the mean: its inputs and outputs.
    r1: S,
    r2: S,
    q1: S,
    q2: S,
    /// The line's and the signals' mean energies over [`LINE_MEMORY_S`].
    line2: S,
    energy: S,
    alpha: S,
    /// How much of the line is taken out (0…1), and its per-sample fade factor.
    weight: S,
    fade: S,
    /// Whether the line is being taken out (the weight's target).
    cancelling: bool,
}

impl<S: Signal> LineCanceller<S> {
    /// A canceller for signals sampled at `fe` Hz.
    pub fn new(fe: f64) -> LineCanceller<S> {
        LineCanceller {
            tracker: LineTracker::new(fe, 12.0),
            fe,
            alpha: S::from_f64(libm::exp(-1.0 / (LINE_MEMORY_S * fe))),
            fade: S::from_f64(libm::exp(-1.0 / (LINE_FADE_S * fe))),
            ..LineCanceller::default()
        }
    }

    /// One sample of the signals, given their `mean` and mean energy (`mean(v²)`): tracks the
    /// line of the mean; returns the line's part of it, for [`LineCanceller::apply`].
    #[inline]
    pub fn track(&mut self, mean: S, energy: S) -> S {
        let (a, b) = (self.alpha, S::ONE - self.alpha);
        self.energy = a * self.energy + b * energy;
        let (na, rho, rho2) = self.tracker.notch();
        let q = mean + na * self.r1 + self.r2 - rho * na * self.q1 - rho2 * self.q2;
        (self.r2, self.r1) = (self.r1, mean);
        (self.q2, self.q1) = (self.q1, q);
        let line = mean - q;
        self.line2 = a * self.line2 + b * line * line;
        self.tracker.step(mean);
        line
    }

    /// While the line is locked and `allowed`, takes `line` (from [`LineCanceller::track`] on
    /// the same sample) out of every signal — the same line from all: light reaches the pixels
    /// through gains equal within their mismatch, and a regression per pixel over 2 s,
    /// measured on `flicker-pwm-10`'s band-passed pixels, left 23–28 % of the line's energy in
    /// them by chance correlation with the texture, against 5 % this way. It fades in and out
    /// over [`LINE_FADE_S`] (switched abruptly, the line would step in every pixel). Returns
    /// what it took out of each (0 when nothing).
    #[inline]
    pub fn apply(&mut self, y: &mut [S], line: S, allowed: bool) -> S {
        // A line stronger than [`LINE_MAX_SHARE`] is left to the energy tests, with hysteresis:
        // one that is being taken out keeps being so up to [`LINE_MAX_SHARE_HELD`] (a darker
        // patch of texture raises the share; the energy tests' statistics, blind to the line
        // while it is taken out, would need 0.5 s to see it again).
        let max_share = if self.cancelling {
            S::from_f64(LINE_MAX_SHARE_HELD)
        } else {
            S::from_f64(LINE_MAX_SHARE)
        };
        let locked = self.tracker.update_lock(self.line2, self.energy);
        self.cancelling = locked && allowed && self.line2 < max_share * self.energy;
        let target = if self.cancelling { S::ONE } else { S::ZERO };
        self.weight = self.fade * self.weight + (S::ONE - self.fade) * target;
        if self.weight < S::from_f64(0.01) {
            return S::ZERO;
        }
        let l = self.weight * line;
        y.iter_mut().for_each(|v| *v -= l);
        l
    }

    /// The line's frequency, Hz (wherever the tracker is, locked or not).
    pub fn frequency_hz(&self) -> f64 {
        self.tracker.frequency_hz(self.fe)
    }

    /// The line's mean energy over [`LINE_MEMORY_S`] (in the signals' mean).
    #[inline]
    pub fn line_energy(&self) -> S {
        self.line2
    }

    /// The line's share of the signals' mean energy (both over [`LINE_MEMORY_S`]).
    #[inline]
    pub fn line_share(&self) -> S {
        if self.energy > S::ZERO {
            self.line2 / self.energy
        } else {
            S::ZERO
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    extern crate std;
    use std::vec::Vec;

    const FE: f64 = 1000.0;

    /// Per sample: the 12 pixels and the line in them.
    type Samples = Vec<([f64; 12], f64)>;
    /// Per sample: whether the canceller took the line out, and the energy of what it left.
    type Outcome = Vec<(bool, f64)>;

    /// A reproducible uniform draw in [−1, 1) (xorshift).
    fn noise(state: &mut u64) -> f64 {
        *state ^= *state << 13;
        *state ^= *state >> 7;
        *state ^= *state << 17;
        (*state >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }

    /// 12 "pixels": independent band-limited noise (a crude 1–8 Hz band-pass of white noise: a
    /// texture's band-passed signals, variance ≈ 0.008) plus a common line `amp·sin(2π·f·t)`
    /// from `on` to `off` seconds (0.05: a share ≈ 0.15 of the pixels' energy, as 10 % PWM
    /// over `check`'s textures). Returns each sample's pixels and the line in them.
    fn pixels(t_s: f64, amp: f64, f: f64, (on, off): (f64, f64), seed: u64) -> Samples {
        let mut st = seed | 1;
        let (mut lo, mut hi) = ([0.0f64; 12], [0.0f64; 12]);
        let k = |fc: f64| 1.0 - libm::exp(-2.0 * core::f64::consts::PI * fc / FE);
        let (k8, k1) = (k(8.0), k(1.0));
        (0..(t_s * FE) as usize)
            .map(|i| {
                let t = i as f64 / FE;
                let l = if (on..off).contains(&t) {
                    amp * libm::sin(2.0 * core::f64::consts::PI * f * t + 0.3)
                } else {
                    0.0
                };
                let mut y = [0.0; 12];
                for (p, v) in y.iter_mut().enumerate() {
                    hi[p] += k8 * (noise(&mut st) - hi[p]);
                    lo[p] += k1 * (hi[p] - lo[p]);
                    *v = hi[p] - lo[p] + l;
                }
                (y, l)
            })
            .collect()
    }

    /// Runs a canceller over `run`; returns, per sample, whether it took the line out and the
    /// energy of what it left of the line (each pixel against the line-free texture).
    fn cancel_all<S: Signal>(run: &[([f64; 12], f64)]) -> (LineCanceller<S>, Outcome) {
        let mut lc = LineCanceller::<S>::new(FE);
        let out = run
            .iter()
            .map(|(y, l)| {
                // [`LineCanceller::track`] then [`LineCanceller::apply`], as the estimator's
                // front end calls them (there with its own mean and energy).
                let mut ys = y.map(S::from_f64);
                let n = S::from_f64(ys.len() as f64);
                let mean = ys.iter().fold(S::NEG_ZERO, |s, &v| s + v) / n;
                let energy = ys.iter().fold(S::NEG_ZERO, |s, &v| s + v * v) / n;
                let line = lc.track(mean, energy);
                let did = lc.apply(&mut ys, line, true) != S::ZERO;
                let left = ys
                    .iter()
                    .zip(y.iter())
                    .map(|(c, v)| (c.to_f64() - (v - l)).powi(2))
                    .sum::<f64>();
                (did, left)
            })
            .collect();
        (lc, out)
    }

    /// The 5 Hz line of the tests over their texture, through a canceller in `S`: the canceller,
    /// and per sample whether it took the line out and what it left.
    fn five_hz<S: Signal>() -> (LineCanceller<S>, Outcome, Samples) {
        let run = pixels(10.0, 0.05, 5.0, (0.0, 10.0), 7);
        let (lc, out) = cancel_all::<S>(&run);
        let f = lc.frequency_hz();
        assert!((f - 5.0).abs() < 0.1, "{f} Hz");
        (lc, out, run)
    }

    #[test]
    fn a_common_line_is_found_locked_on_and_taken_out_of_every_pixel() {
        let (lc, out, run) = five_hz::<f64>();
        // From 12 Hz, over this texture (3.0 s measured; ≈ 2 s on `check`'s band-passed
        // pixels, whose common mode is weaker in the band).
        let first = out.iter().position(|o| o.0).expect("never locked");
        assert!(first as f64 / FE < 3.5, "locked at {} s", first as f64 / FE);
        // Held from 4 s on, with ≤ 10 % of the line's energy left in the pixels.
        let after = &out[4000..];
        assert!(after.iter().all(|o| o.0), "the lock dropped");
        let left: f64 = after.iter().map(|o| o.1).sum();
        let line: f64 = run[4000..].iter().map(|(_, l)| 12.0 * l * l).sum();
        assert!(
            left / line < 0.1,
            "left {:.3} of the line's energy",
            left / line
        );
        // And the line's share of the pixels' energy is what the estimator's hand-over reads.
        let share = lc.line_share();
        assert!((0.03..0.3).contains(&share), "share {share}");
    }

    #[test]
    fn a_texture_alone_is_not_a_line_and_is_left_as_it_was() {
        for seed in [11, 12, 13] {
            let run = pixels(20.0, 0.0, 5.0, (0.0, 0.0), seed);
            let (_, out) = cancel_all::<f64>(&run);
            let n = out.iter().filter(|o| o.0).count();
            assert_eq!(n, 0, "seed {seed}: took a line out of {n} samples of noise");
            assert!(out.iter().all(|o| o.1 == 0.0));
        }
    }

    #[test]
    fn a_line_that_stops_is_let_go_within_2_5_s() {
        // At 8 Hz, from 0 to 6 s: the lock ends when the line's share has decayed below half
        // of its floor (0.5 s memory) and the fade has run out (2.05 s measured).
        let run = pixels(12.0, 0.05, 8.0, (0.0, 6.0), 5);
        let (_, out) = cancel_all::<f64>(&run);
        assert!(
            out[4000..6000].iter().all(|o| o.0),
            "not locked on the line"
        );
        let last = out.iter().rposition(|o| o.0).unwrap();
        assert!(
            last < 8500,
            "still taking a line out at {} s",
            last as f64 / FE
        );
    }

    #[test]
    fn a_line_too_strong_is_left_to_the_energy_tests() {
        // 0.15 amplitude: the line carries more than the pixels' differences (30 % PWM did
        // 0.5–0.7 of their energy).
        let run = pixels(10.0, 0.15, 5.0, (0.0, 10.0), 7);
        let (lc, out) = cancel_all::<f64>(&run);
        assert!(lc.tracker.locked, "a strong line is locked on all the same");
        assert!(
            lc.line_share() > LINE_MAX_SHARE_HELD,
            "share {}",
            lc.line_share()
        );
        assert!(out.iter().all(|o| !o.0));
    }

    #[test]
    fn single_precision_tracks_the_same_line() {
        let (_, out, _) = five_hz::<f32>();
        assert!(out[4000..].iter().all(|o| o.0), "the f32 lock dropped");
    }
}
