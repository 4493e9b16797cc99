//! The vehicle's body rates over the last seconds, to look up what they were at a past moment.
//!
//! The slow method's estimates describe a moment ≈ 0.1–0.2 s before they are made
//! ([`crate::slow::SlowEstimate::described`]); comparing them with the rotation the gyro saw
//! *then* (not now) is what lets the gyro calibrate them ([`crate::rig::Rig::calibrate_gyro`]):
//! at a 1 Hz wobble, 0.1 s of misalignment alone would read the gain 20 % low (cos 36°).
//!
//! A fixed ring of `(t, p, q)` (rad/s, the MAVLink body rates about x and y), filled in time
//! order (a sample not newer than the newest is ignored), read by linear interpolation. Sized at
//! construction; no allocation per sample.

use alloc::vec::Vec;

use crate::time::TimeUs;

/// Body rates `(p, q)` in rad/s over time (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct RateHistory {
    buf: Vec<(TimeUs, f64, f64)>,
    head: usize,
    len: usize,
    max_gap_us: i64,
}

impl RateHistory {
    /// A history of up to `capacity` samples (≥ 2); two neighbours farther apart than
    /// `max_gap_us` are not interpolated across (the rates were not known in between).
    pub fn new(capacity: usize, max_gap_us: i64) -> RateHistory {
        RateHistory {
            buf: alloc::vec![(TimeUs(0), 0.0, 0.0); capacity.max(2)],
            head: 0,
            len: 0,
            max_gap_us,
        }
    }

    /// Forgets everything (a new time base).
    pub fn clear(&mut self) {
        self.len = 0;
        self.head = 0;
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether it holds nothing.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn get(&self, k: usize) -> (TimeUs, f64, f64) {
        // k = 0 is the oldest.
        let cap = self.buf.len();
        self.buf[(self.head + cap - self.len + k) % cap]
    }

    /// The newest sample's time.
    pub fn newest(&self) -> Option<TimeUs> {
        (self.len > 0).then(|| self.get(self.len - 1).0)
    }

    /// Adds the rates at `t`. Returns false (and keeps nothing) when `t` is not newer than the
    /// newest sample or a rate is not finite.
    pub fn push(&mut self, t: TimeUs, p: f64, q: f64) -> bool {
        if !(p.is_finite() && q.is_finite()) || self.newest().is_some_and(|n| t <= n) {
            return false;
        }
        let cap = self.buf.len();
        self.buf[self.head] = (t, p, q);
        self.head = (self.head + 1) % cap;
        self.len = (self.len + 1).min(cap);
        true
    }

    /// The rates at `t`, interpolated between the two samples around it; at the newest sample's
    /// time or up to `max_gap_us` after it, the newest. `None` before the oldest, across a gap,
    /// or too long after the newest.
    pub fn at(&self, t: TimeUs) -> Option<(f64, f64)> {
        if self.len == 0 {
            return None;
        }
        let last = self.get(self.len - 1);
        if t >= last.0 {
            return (t - last.0 <= self.max_gap_us).then_some((last.1, last.2));
        }
        // Binary search for the first sample newer than t.
        let (mut lo, mut hi) = (0usize, self.len - 1);
        if self.get(0).0 > t {
            return None;
        }
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            if self.get(mid).0 > t {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let (a, b) = (self.get(lo), self.get(hi));
        let span = b.0 - a.0;
        if span > self.max_gap_us || span <= 0 {
            return None;
        }
        let f = (t - a.0) as f64 / span as f64;
        Some((a.1 + f * (b.1 - a.1), a.2 + f * (b.2 - a.2)))
    }
}

impl RateHistory {
    /// The index of the first sample whose time is not `before` (binary search; `before` true
    /// for a prefix of the samples).
    fn partition_point(&self, before: impl Fn(TimeUs) -> bool) -> usize {
        let (mut lo, mut hi) = (0usize, self.len);
        while lo < hi {
            let mid = (lo + hi) / 2;
            if before(self.get(mid).0) {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        lo
    }

    /// The mean rates over `[t0, t1]`: the integral of the interpolated rates (trapezoids
    /// between the samples, [`RateHistory::at`] at the ends) over the interval's length — the
    /// rotation over a lattice event's lag ([`crate::rig::Rig::lattice_event`]). `None` when an
    /// end is not covered or a gap lies within; `t0 = t1` gives the rates there.
    pub fn mean_between(&self, t0: TimeUs, t1: TimeUs) -> Option<(f64, f64)> {
        if t1 < t0 {
            return None;
        }
        let a = self.at(t0)?;
        let b = self.at(t1)?;
        if t1 == t0 {
            return Some(a);
        }
        // The samples strictly inside (t0, t1), in order.
        let lo = self.partition_point(|t| t <= t0);
        let (mut sp, mut sq) = (0.0, 0.0);
        let mut prev = (t0, a.0, a.1);
        for k in lo..self.len {
            let s = self.get(k);
            if s.0 >= t1 {
                break;
            }
            if s.0 - prev.0 > self.max_gap_us {
                return None;
            }
            let dt = (s.0 - prev.0) as f64;
            sp += 0.5 * (prev.1 + s.1) * dt;
            sq += 0.5 * (prev.2 + s.2) * dt;
            prev = s;
        }
        let dt = (t1 - prev.0) as f64;
        sp += 0.5 * (prev.1 + b.0) * dt;
        sq += 0.5 * (prev.2 + b.1) * dt;
        let span = (t1 - t0) as f64;
        Some((sp / span, sq / span))
    }

    /// The rates as seen through an exponential window of time constant `tau_us` ending at
    /// `t_end`: `∫ r(t)·e^{−(t_end − t)/τ} dt / ∫ e^{−(t_end − t)/τ} dt` over the samples within
    /// 5τ (each weighted by the time it stands for). The slow method's forgetting window sees
    /// the flow this way, so this is the rotation its estimate holds (a 1 Hz wobble through a
    /// 0.15 s window keeps 73 % of its amplitude). `None` when the history does not cover the
    /// window to within one gap or `t_end` is past the newest sample by more than a gap.
    pub fn window_mean(&self, t_end: TimeUs, tau_us: i64) -> Option<(f64, f64)> {
        if self.len < 2 || tau_us <= 0 {
            return None;
        }
        let newest = self.get(self.len - 1).0;
        let start = t_end + -(5 * tau_us);
        if t_end - newest > self.max_gap_us || self.get(0).0 - start > self.max_gap_us {
            return None;
        }
        // The first sample at or after `start`, then only the window's samples.
        let lo = self.partition_point(|t| t < start);
        let (mut sw, mut sp, mut sq) = (0.0, 0.0, 0.0);
        let mut prev: Option<TimeUs> = lo.checked_sub(1).map(|k| self.get(k).0);
        for k in lo..self.len {
            let (t, p, q) = self.get(k);
            if t > t_end {
                break;
            }
            let dt = prev.map_or(0, |pt| t - pt);
            prev = Some(t);
            if dt > self.max_gap_us {
                return None;
            }
            // Each sample stands for the interval before it (the first kept: its neighbour's).
            let w = libm::exp(-((t_end - t) as f64) / tau_us as f64) * (dt.max(1) as f64);
            sw += w;
            sp += w * p;
            sq += w * q;
        }
        (sw > 0.0).then(|| (sp / sw, sq / sw))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_and_refuses_outside_what_it_saw() {
        let mut h = RateHistory::new(4, 100_000);
        assert_eq!(h.at(TimeUs(0)), None);
        for k in 0..6 {
            assert!(h.push(TimeUs(k * 20_000), k as f64, -(k as f64)));
        }
        // Capacity 4: samples 2…5 kept (40…100 ms).
        assert_eq!(h.len(), 4);
        assert_eq!(h.at(TimeUs(39_999)), None, "older than the oldest kept");
        assert_eq!(h.at(TimeUs(40_000)), Some((2.0, -2.0)));
        assert_eq!(h.at(TimeUs(50_000)), Some((2.5, -2.5)));
        assert_eq!(h.at(TimeUs(100_000)), Some((5.0, -5.0)));
        assert_eq!(
            h.at(TimeUs(200_000)),
            Some((5.0, -5.0)),
            "held up to the gap"
        );
        assert_eq!(h.at(TimeUs(200_001)), None, "stale");
        // Out of order, repeated and non-finite samples are ignored.
        assert!(!h.push(TimeUs(100_000), 9.0, 9.0));
        assert!(!h.push(TimeUs(90_000), 9.0, 9.0));
        assert!(!h.push(TimeUs(120_000), f64::NAN, 0.0));
        assert_eq!(h.at(TimeUs(100_000)), Some((5.0, -5.0)));
        // A gap longer than max_gap is not bridged.
        assert!(h.push(TimeUs(400_000), 1.0, 1.0));
        assert_eq!(h.at(TimeUs(300_000)), None);
        assert_eq!(h.at(TimeUs(400_000)), Some((1.0, 1.0)));
        h.clear();
        assert!(h.is_empty() && h.at(TimeUs(400_000)).is_none());
    }

    #[test]
    fn window_mean_is_the_exponential_filter_of_the_rates() {
        // A 1 Hz sine at 1 kHz through a 0.15 s window: amplitude 1/√(1 + (ωτ)²), phase lag
        // atan(ωτ) — the first-order low-pass the window is.
        let mut h = RateHistory::new(4096, 10_000);
        let w = core::f64::consts::TAU;
        for k in 0..3000 {
            let t = k as f64 * 1e-3;
            h.push(TimeUs(k * 1000), libm::sin(w * t), 2.0);
        }
        let tau = 0.15;
        let (a, phi) = (
            1.0 / libm::sqrt(1.0 + (w * tau) * (w * tau)),
            libm::atan(w * tau),
        );
        for t_end in [2.0, 2.3, 2.61] {
            let (p, q) = h
                .window_mean(TimeUs::from_secs_f64(t_end), 150_000)
                .unwrap();
            let want = a * libm::sin(w * t_end - phi);
            // 5τ of memory leaves e^−5 of the response out.
            assert!((p - want).abs() < 0.01, "{t_end}: {p} vs {want}");
            assert!((q - 2.0).abs() < 1e-9);
        }
        // Not covered: the window starts before the history.
        assert!(h.window_mean(TimeUs(500_000), 150_000).is_none());
        assert!(h.window_mean(TimeUs(3_100_000), 150_000).is_none());
    }

    #[test]
    fn the_mean_between_two_moments_integrates_the_rates() {
        // A ramp p = t (s), q = 2 − t, sampled every 10 ms: its mean over [0.105, 0.505] is the
        // value at the middle, exactly (the trapezoids integrate a line exactly).
        let mut h = RateHistory::new(256, 20_000);
        for k in 0..100 {
            let t = k as f64 * 0.01;
            h.push(TimeUs(k * 10_000), t, 2.0 - t);
        }
        let (p, q) = h.mean_between(TimeUs(105_000), TimeUs(505_000)).unwrap();
        assert!(
            (p - 0.305).abs() < 1e-12 && (q - 1.695).abs() < 1e-12,
            "{p} {q}"
        );
        assert_eq!(
            h.mean_between(TimeUs(200_000), TimeUs(200_000)),
            h.at(TimeUs(200_000))
        );
        // Before the oldest, backwards, or across a gap: nothing.
        assert!(h.mean_between(TimeUs(-10_000), TimeUs(100_000)).is_none());
        assert!(h.mean_between(TimeUs(300_000), TimeUs(200_000)).is_none());
        let mut g = RateHistory::new(16, 20_000);
        for t in [0, 10_000, 20_000, 100_000, 110_000] {
            g.push(TimeUs(t), 1.0, 1.0);
        }
        assert!(g.mean_between(TimeUs(5_000), TimeUs(105_000)).is_none());
        assert_eq!(g.mean_between(TimeUs(0), TimeUs(15_000)), Some((1.0, 1.0)));
    }
}
