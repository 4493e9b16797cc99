//! Lattice time of travel: the image's displacement in hover, measured where the lattice makes it
//! exact.
//!
//! The slow method ([`crate::slow`]) reads the image velocity from gradients, and on textures
//! with detail as fine as the lattice (2Δφ) its gradients alias: measured on the SITL holds
//! replayed offline, it read 0.4–0.85 of the true flow, with whole seconds of the wrong value.
//! Time of travel (paper §3) has no such bias — the inter-pixel angle Δφ is the ruler — but on
//! band-passed signals, within a 0.14 s window, it is blind below ≈ 25 °/s.
//!
//! This module applies time of travel's ruler to hover. Every step of the slow method (100 Hz),
//! the 12 low-passed pixels form a frame, its mean removed (the light and the shared adaptation
//! move all pixels together). When the image has moved by exactly one lattice vector `L` (six of
//! them: `(±Δφ, 0)`, `(±Δφ/2, ±Δφ·√3/2)`, `two-axis.md`) between a past frame and the present
//! one, the pixels the vector joins read the same values: pixel `b` now reads what pixel `a`
//! read `τ` ago, for every pair with `p_b − p_a = L`. For each vector and each lag τ the
//! normalised mismatch
//!
//! `m_L(τ) = Σ_pairs (g_b(t) − g_a(t − τ))² / (n_pairs · (E(t) + E(t − τ)))`
//!
//! (`g` the mean-removed frame, `E` its mean square) is ≈ 1 for unrelated frames and ≈ 0 for a
//! match. The smallest over all vectors and lags is an **event** — the image moved by `L` in
//! `τ`, a mean velocity `L/τ` over `[t − τ, t]` — when it is small
//! ([`LatticeConfig::max_mismatch`]), much smaller than the mismatch without a shift at the
//! same lag (the image did change: [`LatticeConfig::max_zero_ratio`]), smaller than the best
//! of any other vector ([`LatticeConfig::max_other_ratio`]: one answer), and not at the edge of
//! the lag range; a parabola through the neighbouring lags refines τ. The motion need not be
//! steady: the match holds whatever path the image took between the two frames, which suits a
//! hover's wobble. Off the lattice's directions the frames never match exactly and the tests
//! drop most such moments (`hex-lms.md`: ρ falls off-axis).
//!
//! Measured on a 30 s ArduCopter SITL hold replayed offline (`tests/data`, `totflow --lattice`):
//! 1042 events on the two retinas (≈ 17/s each), 100 of them gated out by the rig's filter
//! ([`crate::rig`]); along the rows 2–3 % are ≥ 3° off the true displacement, on the diagonals
//! 14–32 %. A first prototype (stricter thresholds, no two-frame rule) read event speed ÷ true
//! speed median 1.00 (IQR 0.91–1.11). The cost, counted (not benchmarked): 6 vectors × ≈ 90
//! lags × 5–10 pairs, ≈ 4 k multiply-adds per frame, 100 frames/s per retina.

use crate::retina::N_PIXELS;
use crate::time::TimeUs;

/// Longest lag kept, frames.
pub const MAX_LAG_FRAMES: usize = 128;

/// Parameters of the lattice matching.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LatticeConfig {
    /// Run it. \[D\] off (`totflow --lattice`): the events are right and the flow they give is
    /// measured better offline, but two ArduCopter SITL holds flown on it drifted more, not less
    /// (see [`crate::rig::RigConfig::use_lattice`]).
    pub enabled: bool,
    /// Shortest lag, s. \[D\] 0.12 s (12 frames at 100 Hz: up to 36 °/s along the rows). Above
    /// ≈ 30 °/s time of travel measures (paper §3) and the slow regime ends; at short lags a
    /// frame's 10 ms average and the low-pass blur the match (measured: with 0.04 s, events at
    /// 50–100 °/s in `check`'s 1-D scenarios overruled time of travel with wrong values).
    pub min_lag_s: f64,
    /// Longest lag, s. \[D\] 1 s (down to 4.3 °/s; a hover's translation changes over ≈ 1 s).
    pub max_lag_s: f64,
    /// Largest normalised mismatch of an event. \[D\] 0.1 (at 0.05: 40 % fewer events on the
    /// SITL hold, as many wrong).
    pub max_mismatch: f64,
    /// Largest ratio of the event's mismatch to the unshifted frames' at the same lag. \[D\] 0.3.
    pub max_zero_ratio: f64,
    /// Largest ratio of the event's mismatch to the best of any other vector. \[D\] 0.5.
    pub max_other_ratio: f64,
    /// Search the four diagonal vectors too (else the rows' two). \[D\] on. On two rows the
    /// diagonals join only 5–6 pairs, one row to the other, and an oriented texture matches
    /// them by chance — measured on the SITL hold, 14–32 % of diagonal events were ≥ 3° off
    /// against 2–3 % of the rows' — but without them a motion oblique to the rows is never
    /// matched (the displacement never passes a row vector): the rows alone left 5–6 s of that
    /// hold without an event, and the rig's gate ([`crate::rig::RigConfig::lattice_gate_sigmas`])
    /// drops the chance matches.
    pub diagonals: bool,
    /// Largest ratio of a frame's noise variance (from the pixels' content above the slow
    /// method's low-pass, [`crate::slow`]) to its mean square: the image must stand above the
    /// noise — in the dark the frames match by noise alone. \[D\] 0.2.
    pub max_noise_mismatch: f64,
    /// Smallest RMS of a mean-removed frame, full scale (a featureless floor, darkness). \[D\]
    /// 0.003 (3 ADC codes; the SITL's floor at 3.5 m gives ≈ 0.02).
    pub min_rms_fs: f64,
}

impl Default for LatticeConfig {
    fn default() -> Self {
        Self::DEFAULT
    }
}

impl LatticeConfig {
    /// The defaults (see each field).
    pub const DEFAULT: LatticeConfig = LatticeConfig {
        enabled: false,
        min_lag_s: 0.12,
        max_lag_s: 1.0,
        max_mismatch: 0.1,
        max_zero_ratio: 0.3,
        max_other_ratio: 0.5,
        diagonals: true,
        max_noise_mismatch: 0.2,
        min_rms_fs: 0.003,
    };

    /// Checks every field.
    pub fn validate(&self) -> Result<(), crate::config::ConfigError> {
        use crate::config::ConfigError;
        let bad = |field, value, why| Err(ConfigError::Invalid { field, value, why });
        if !(self.min_lag_s.is_finite() && self.min_lag_s > 0.0) {
            return bad("slow.lattice.min_lag_s", self.min_lag_s, "> 0");
        }
        if !(self.max_lag_s.is_finite()
            && self.max_lag_s > self.min_lag_s
            && self.max_lag_s <= 10.0)
        {
            return bad(
                "slow.lattice.max_lag_s",
                self.max_lag_s,
                "min_lag_s < lag ≤ 10 s",
            );
        }
        for (f, v) in [
            ("slow.lattice.max_mismatch", self.max_mismatch),
            ("slow.lattice.max_zero_ratio", self.max_zero_ratio),
            ("slow.lattice.max_other_ratio", self.max_other_ratio),
            ("slow.lattice.max_noise_mismatch", self.max_noise_mismatch),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                return bad(f, v, "0 < value ≤ 1");
            }
        }
        if !(self.min_rms_fs.is_finite() && self.min_rms_fs >= 0.0) {
            return bad("slow.lattice.min_rms_fs", self.min_rms_fs, "≥ 0");
        }
        Ok(())
    }
}

/// One match: the image moved by `disp_deg` between `t − tau_s` and `t`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LatticeEvent {
    /// The moment of the newer frame (the low-pass's delay and half a step back from the sample).
    pub t: TimeUs,
    /// The lag, s (refined between frames).
    pub tau_s: f64,
    /// The displacement, retina frame, degrees: one lattice vector.
    pub disp_deg: [f64; 2],
    /// Its normalised mismatch (0: exact).
    pub mismatch: f64,
}

impl LatticeEvent {
    /// The mean image velocity over the lag, retina frame, °/s.
    pub fn velocity_dps(&self) -> [f64; 2] {
        [self.disp_deg[0] / self.tau_s, self.disp_deg[1] / self.tau_s]
    }
}

/// The six unit lattice vectors and the pixel pairs `(a, b)` each joins (`p_b − p_a = L`).
#[derive(Clone, Copy, Debug)]
struct Shift {
    disp: [f64; 2],
    pairs: [(u8, u8); 10],
    n: usize,
}

/// The matcher of one retina (see the module docs). Fixed size, no allocation.
#[derive(Clone, Debug)]
pub struct LatticeMatcher {
    cfg: LatticeConfig,
    shifts: [Shift; 6],
    /// Ring of mean-removed frames and their mean squares.
    frames: [[f64; N_PIXELS]; MAX_LAG_FRAMES],
    energy: [f64; MAX_LAG_FRAMES],
    head: usize,
    len: usize,
    min_lag: usize,
    max_lag: usize,
    step_s: f64,
    /// Events found since construction.
    events: u64,
    /// The previous frame's best match that passed the tests: (vector, lag in frames).
    prev_match: Option<(usize, f64)>,
    /// The present frame's noise variance.
    noise_var: f64,
}

impl LatticeMatcher {
    /// A matcher for inter-pixel angle `delta_phi_deg`.
    pub fn new(cfg: LatticeConfig, delta_phi_deg: f64) -> LatticeMatcher {
        let pos: [(f64, f64); N_PIXELS] =
            core::array::from_fn(|k| crate::slow::pixel_position_deg(k, delta_phi_deg));
        let h = delta_phi_deg * libm::sqrt(3.0) / 2.0;
        let dirs = [
            [delta_phi_deg, 0.0],
            [-delta_phi_deg, 0.0],
            [0.5 * delta_phi_deg, -h],
            [-0.5 * delta_phi_deg, -h],
            [0.5 * delta_phi_deg, h],
            [-0.5 * delta_phi_deg, h],
        ];
        let shifts = dirs.map(|d| {
            let mut s = Shift {
                disp: d,
                pairs: [(0, 0); 10],
                n: 0,
            };
            for a in 0..N_PIXELS {
                for b in 0..N_PIXELS {
                    let (dx, dy) = (pos[b].0 - pos[a].0 - d[0], pos[b].1 - pos[a].1 - d[1]);
                    if libm::fabs(dx) < 1e-6 * delta_phi_deg
                        && libm::fabs(dy) < 1e-6 * delta_phi_deg
                        && s.n < 10
                    {
                        s.pairs[s.n] = (a as u8, b as u8);
                        s.n += 1;
                    }
                }
            }
            s
        });
        LatticeMatcher {
            cfg,
            shifts,
            frames: [[0.0; N_PIXELS]; MAX_LAG_FRAMES],
            energy: [0.0; MAX_LAG_FRAMES],
            head: 0,
            len: 0,
            min_lag: 4,
            max_lag: 100,
            step_s: 0.01,
            events: 0,
            prev_match: None,
            noise_var: 0.0,
        }
    }

    /// Restarts for a frame interval `step_s`.
    pub fn restart(&mut self, step_s: f64) {
        self.step_s = step_s;
        let lag = |s: f64| libm::round(s / step_s) as usize;
        self.max_lag = lag(self.cfg.max_lag_s).clamp(3, MAX_LAG_FRAMES - 2);
        self.min_lag = lag(self.cfg.min_lag_s).clamp(2, self.max_lag - 1);
        self.head = 0;
        self.len = 0;
        self.prev_match = None;
    }

    /// Events found since construction.
    pub fn events(&self) -> u64 {
        self.events
    }

    /// The number of pixel pairs each vector joins (10 along the rows, 6 and 5 on the diagonals).
    pub fn pairs_per_shift(&self) -> [usize; 6] {
        self.shifts.map(|s| s.n)
    }

    fn frame(&self, lag: usize) -> (&[f64; N_PIXELS], f64) {
        let k = (self.head + MAX_LAG_FRAMES - lag) % MAX_LAG_FRAMES;
        (&self.frames[k], self.energy[k])
    }

    /// Takes the frame of moment `t` (the low-passed pixels averaged over one step) and the
    /// variance of its noise (per pixel, full scale²), and returns an event when the present
    /// frame matches a past one shifted by a lattice vector.
    pub fn push(&mut self, t: TimeUs, f: &[f64; N_PIXELS], noise_var: f64) -> Option<LatticeEvent> {
        self.noise_var = noise_var;
        let mean = f.iter().sum::<f64>() / N_PIXELS as f64;
        let mut g = [0.0; N_PIXELS];
        for (gk, fk) in g.iter_mut().zip(f) {
            *gk = fk - mean;
        }
        let e = g.iter().map(|v| v * v).sum::<f64>() / N_PIXELS as f64;
        self.head = (self.head + 1) % MAX_LAG_FRAMES;
        self.frames[self.head] = g;
        self.energy[self.head] = e;
        self.len = (self.len + 1).min(MAX_LAG_FRAMES);
        let found = self.detect(t);
        // A match must hold on two frames in a row, on the same vector at about the same lag
        // (the image keeps moving, so the lag changes little between frames): a chance match
        // of a smooth texture rarely does.
        let ev = found.and_then(|(ev, q, lag)| {
            let ok = self.prev_match.is_some_and(|(pq, pl)| {
                pq == q && libm::fabs(pl - lag) <= libm::fmax(2.0, 0.1 * lag)
            });
            self.prev_match = Some((q, lag));
            ok.then_some(ev)
        });
        if found.is_none() {
            self.prev_match = None;
        }
        if ev.is_some() {
            self.events += 1;
        }
        ev
    }

    fn detect(&self, t: TimeUs) -> Option<(LatticeEvent, usize, f64)> {
        let c = &self.cfg;
        let (lo, hi) = (self.min_lag - 1, self.max_lag + 1);
        if self.len <= hi {
            return None;
        }
        let (now, e_now) = self.frame(0);
        let floor = c.min_rms_fs * c.min_rms_fs;
        if e_now < floor {
            return None;
        }
        // NaN noise (none measured yet) passes as no noise; a NaN frame fails the floor above.
        if self.noise_var > c.max_noise_mismatch * e_now {
            return None;
        }
        // The mismatch of every vector at every lag: the best overall, and the best of each.
        let mut best = (f64::INFINITY, 0usize, 0usize);
        let mut best_per = [f64::INFINITY; 6];
        let mut table = [[f64::INFINITY; 6]; MAX_LAG_FRAMES];
        for (lag, row) in table.iter_mut().enumerate().take(hi + 1).skip(lo) {
            let (past, e_past) = self.frame(lag);
            if e_past < floor {
                continue;
            }
            let nrm = e_now + e_past;
            let n_shifts = if c.diagonals { 6 } else { 2 };
            for (q, s) in self.shifts.iter().enumerate().take(n_shifts) {
                let mut acc = 0.0;
                for &(a, b) in &s.pairs[..s.n] {
                    let d = now[b as usize] - past[a as usize];
                    acc += d * d;
                }
                let m = acc / (s.n as f64 * nrm);
                row[q] = m;
                if (self.min_lag..=self.max_lag).contains(&lag) {
                    if m < best.0 {
                        best = (m, q, lag);
                    }
                    if m < best_per[q] {
                        best_per[q] = m;
                    }
                }
            }
        }
        let (m, q, lag) = best;
        if m.is_nan() || m > c.max_mismatch || lag == self.min_lag || lag == self.max_lag {
            return None;
        }
        // Not at the edge of the range: a minimum in lag (the neighbours are no better).
        let (before, after) = (table[lag - 1][q], table[lag + 1][q]);
        if !(before >= m && after >= m) {
            return None;
        }
        let other = best_per
            .iter()
            .enumerate()
            .filter(|&(k, _)| k != q)
            .map(|(_, &v)| v)
            .fold(f64::INFINITY, f64::min);
        if m > c.max_other_ratio * other {
            return None;
        }
        let (past, e_past) = self.frame(lag);
        let zero = now
            .iter()
            .zip(past)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f64>()
            / (N_PIXELS as f64 * (e_now + e_past));
        if m > c.max_zero_ratio * zero {
            return None;
        }
        let den = before - 2.0 * m + after;
        let off = if den > 0.0 && before.is_finite() && after.is_finite() {
            (0.5 * (before - after) / den).clamp(-0.5, 0.5)
        } else {
            0.0
        };
        let lag = lag as f64 + off;
        let ev = LatticeEvent {
            t,
            tau_s: lag * self.step_s,
            disp_deg: self.shifts[q].disp,
            mismatch: m,
        };
        Some((ev, q, lag))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slow::pixel_position_deg;

    const DPHI: f64 = 4.3;

    /// A smooth texture (oblique sinusoids with periods of 6–20°, none a lattice period).
    fn texture(x: f64, y: f64) -> f64 {
        let waves = [
            (0.071, 0.023, 0.3, 0.05),
            (-0.043, 0.097, 1.1, 0.04),
            (0.129, -0.051, 2.0, 0.03),
            (0.037, 0.143, 0.7, 0.025),
            (-0.089, -0.061, 2.9, 0.02),
        ];
        0.5 + waves
            .iter()
            .map(|&(kx, ky, ph, a)| a * libm::sin(core::f64::consts::TAU * (kx * x + ky * y) + ph))
            .sum::<f64>()
    }

    fn frame_at(d: (f64, f64)) -> [f64; N_PIXELS] {
        core::array::from_fn(|k| {
            let (x, y) = pixel_position_deg(k, DPHI);
            texture(x - d.0, y - d.1)
        })
    }

    #[test]
    fn every_vector_joins_the_pixels_it_should() {
        let m = LatticeMatcher::new(LatticeConfig::default(), DPHI);
        assert_eq!(m.pairs_per_shift(), [10, 10, 6, 5, 5, 6]);
    }

    #[test]
    fn a_steady_drift_along_each_lattice_direction_gives_its_speed() {
        let h = DPHI * libm::sqrt(3.0) / 2.0;
        for (dir, speed) in [
            ((1.0, 0.0), 8.0),
            ((-1.0, 0.0), 15.0),
            ((0.5 * DPHI, -h), 6.0),
            ((-0.5 * DPHI, h), 10.0),
        ] {
            let n = libm::sqrt(dir.0 * dir.0 + dir.1 * dir.1);
            let u = (dir.0 / n, dir.1 / n);
            let mut m = LatticeMatcher::new(LatticeConfig::default(), DPHI);
            m.restart(0.01);
            let (mut n, mut right) = (0, 0);
            for k in 0..400 {
                let s = k as f64 * 0.01 * speed;
                let t = TimeUs((k * 10_000) as i64);
                if let Some(e) = m.push(t, &frame_at((u.0 * s, u.1 * s)), 0.0) {
                    let v = e.velocity_dps();
                    let along = v[0] * u.0 + v[1] * u.1;
                    let across = -v[0] * u.1 + v[1] * u.0;
                    n += 1;
                    if (along - speed).abs() < 0.03 * speed && across.abs() < 1e-9 {
                        right += 1;
                    }
                }
            }
            // A smooth texture seen by 12 pixels matches by chance now and then (the rig's
            // filter gates those): nearly all events are right, to 3 %.
            assert!(
                n > 100 && right as f64 >= 0.9 * n as f64,
                "{dir:?} at {speed} °/s: {right} of {n} events right"
            );
        }
    }

    #[test]
    fn a_still_or_featureless_image_gives_no_event() {
        let mut m = LatticeMatcher::new(LatticeConfig::default(), DPHI);
        m.restart(0.01);
        for k in 0..300 {
            let t = TimeUs((k * 10_000) as i64);
            assert!(m.push(t, &frame_at((0.0, 0.0)), 0.0).is_none());
            assert!(m.push(t, &[0.5; N_PIXELS], 0.0).is_none());
        }
        assert_eq!(m.events(), 0);
    }

    #[test]
    fn a_wobble_that_comes_back_is_measured_on_its_way() {
        // ±5° at 0.5 Hz along the rows: the image passes Δφ both ways; every event's velocity
        // is the mean over its lag.
        let mut m = LatticeMatcher::new(LatticeConfig::default(), DPHI);
        m.restart(0.01);
        let pos = |t: f64| 5.0 * libm::sin(core::f64::consts::PI * t);
        let mut errs = alloc::vec::Vec::new();
        for k in 0..1000 {
            let ts = k as f64 * 0.01;
            if let Some(e) = m.push(TimeUs((k * 10_000) as i64), &frame_at((pos(ts), 0.0)), 0.0) {
                let moved = pos(ts) - pos(ts - e.tau_s);
                assert!(
                    (moved - e.disp_deg[0]).abs() < 0.2 * DPHI && e.disp_deg[1] == 0.0,
                    "at {ts:.2} s: moved {moved:.2}° in {:.3} s, event {:?}",
                    e.tau_s,
                    e.disp_deg
                );
                errs.push((moved - e.disp_deg[0]).abs());
            }
        }
        errs.sort_by(f64::total_cmp);
        let n = errs.len();
        assert!(
            n > 30 && errs[n / 2] < 0.05 * DPHI,
            "{n} events, median error {:.2}°",
            errs[n / 2]
        );
    }
}
