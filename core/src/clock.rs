//! The sample clock: maps timestamps onto a uniform sample grid.
//!
//! The sampling rate is derived from the timestamps (locked on the mean of
//! the first intervals, then refined over the running segment) unless the
//! configuration fixes it. Each new timestamp is classified to the nearest
//! whole number of periods: one period is the next sample, several mean
//! missing samples (short gaps are filled by the estimator, long ones reset
//! it), an interval that is neither (beyond the jitter tolerance) or a rate
//! that drifts away from the locked one restarts the lock. Timestamps that do
//! not increase are rejected; many in a row are taken as a new time base.

use crate::time::TimeUs;

/// What the clock makes of a sample's timestamp.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tick {
    /// Not after the previous accepted timestamp (or less than half a period
    /// after it): drop the sample.
    Reject,
    /// Rate not locked yet: the sample only serves the lock.
    Locking,
    /// First sample of a new contiguous segment: (re)start the detectors.
    Fresh,
    /// The next sample, after `missing` missing ones (0 = contiguous).
    Next {
        /// Samples missing between the previous one and this one.
        missing: u32,
    },
}

/// Counters kept by the clock.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ClockStats {
    /// Timestamps rejected for not increasing (or arriving too early).
    pub rejected: u64,
    /// Samples spent locking the rate.
    pub locking: u64,
    /// Locks that failed because the rate was outside the accepted range.
    pub rate_out_of_range: u64,
    /// Intervals beyond the jitter tolerance, or rate drifts, that restarted the lock.
    pub timing_errors: u64,
    /// Gaps too long to fill.
    pub long_gaps: u64,
    /// New time bases accepted after a run of non-increasing timestamps.
    pub time_base_restarts: u64,
}

/// What the clock is told (the matching [`crate::EstimatorConfig`] fields).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClockConfig {
    /// A fixed sampling rate, Hz; `None` derives it from the timestamps.
    pub fe_hz: Option<f64>,
    /// Lowest rate that is locked, Hz.
    pub min_fe_hz: f64,
    /// Highest rate that is locked, Hz.
    pub max_fe_hz: f64,
    /// Intervals averaged to lock the rate.
    pub lock_intervals: u32,
    /// Timestamp jitter tolerated, µs.
    pub jitter_us: i64,
    /// Longest gap (missing samples) still filled.
    pub max_fill: u32,
    /// Non-increasing timestamps in a row taken as a new time base.
    pub backwards_restart: u32,
}

/// The clock (see the module docs).
#[derive(Clone, Debug)]
pub struct SampleClock {
    fixed_te_us: Option<f64>,
    min_te_us: f64,
    max_te_us: f64,
    lock_intervals: u32,
    jitter_us: f64,
    max_fill: u32,
    backwards_restart: u32,

    last: Option<TimeUs>,
    locked: bool,
    te_lock_us: f64,
    te_ref_us: f64,
    lock_t0: TimeUs,
    lock_n: u32,
    anchor: TimeUs,
    idx: u64,
    backwards: u32,
    /// Counters.
    pub stats: ClockStats,
}

/// Intervals after which the running period estimate replaces the lock's.
const REFINE_AFTER: u64 = 256;
/// Relative drift of the refined period that forces a new lock.
const MAX_DRIFT: f64 = 0.02;

impl SampleClock {
    /// A clock; `cfg.fe_hz` fixes the rate, else it is derived.
    pub fn new(cfg: ClockConfig) -> SampleClock {
        let fixed = cfg.fe_hz.map(|f| 1e6 / f);
        SampleClock {
            fixed_te_us: fixed,
            min_te_us: 1e6 / cfg.max_fe_hz,
            max_te_us: 1e6 / cfg.min_fe_hz,
            lock_intervals: cfg.lock_intervals,
            jitter_us: cfg.jitter_us as f64,
            max_fill: cfg.max_fill,
            backwards_restart: cfg.backwards_restart,
            last: None,
            locked: fixed.is_some(),
            te_lock_us: fixed.unwrap_or(0.0),
            te_ref_us: fixed.unwrap_or(0.0),
            lock_t0: TimeUs(0),
            lock_n: 0,
            anchor: TimeUs(0),
            idx: 0,
            backwards: 0,
            stats: ClockStats::default(),
        }
    }

    /// Whether a rate is locked.
    pub fn is_locked(&self) -> bool {
        self.locked
    }

    /// Locked sampling rate, Hz (what filters and grids are built for).
    pub fn fe_hz(&self) -> f64 {
        1e6 / self.te_lock_us
    }

    /// Best estimate of the sampling period, s (used to turn samples into seconds).
    pub fn te_s(&self) -> f64 {
        self.te_ref_us * 1e-6
    }

    fn start_segment(&mut self, t: TimeUs) -> Tick {
        self.last = Some(t);
        self.anchor = t;
        self.idx = 0;
        if self.fixed_te_us.is_some() {
            Tick::Fresh
        } else {
            self.locked = false;
            self.lock_t0 = t;
            self.lock_n = 0;
            self.stats.locking += 1;
            Tick::Locking
        }
    }

    /// Forgets the time base: the next timestamp starts a new segment whatever its value (a
    /// sensor board that says it restarted). Counted as a time-base restart.
    pub fn restart(&mut self) {
        if self.last.is_some() {
            self.stats.time_base_restarts += 1;
        }
        self.last = None;
        self.backwards = 0;
    }

    /// Classifies timestamp `t`.
    pub fn tick(&mut self, t: TimeUs) -> Tick {
        let Some(prev) = self.last else {
            return self.start_segment(t);
        };
        let d = (t - prev) as f64;
        if d <= 0.0 {
            self.backwards += 1;
            if self.backwards >= self.backwards_restart {
                self.backwards = 0;
                self.stats.time_base_restarts += 1;
                return self.start_segment(t);
            }
            self.stats.rejected += 1;
            return Tick::Reject;
        }
        self.backwards = 0;
        if !self.locked {
            self.last = Some(t);
            self.lock_n += 1;
            self.stats.locking += 1;
            let mean = (t - self.lock_t0) as f64 / self.lock_n as f64;
            if self.lock_n > 1 && (d < 0.7 * mean || d > 1.3 * mean) {
                // Irregular while locking: start again from here.
                return self.start_segment(t);
            }
            if self.lock_n >= self.lock_intervals {
                if mean < self.min_te_us || mean > self.max_te_us {
                    self.stats.rate_out_of_range += 1;
                    return self.start_segment(t);
                }
                self.locked = true;
                self.te_lock_us = mean;
                self.te_ref_us = mean;
                self.anchor = t;
                self.idx = 0;
                return Tick::Fresh;
            }
            return Tick::Locking;
        }
        let te = self.te_ref_us;
        let k = libm::round(d / te);
        if k < 1.0 {
            self.stats.rejected += 1;
            return Tick::Reject;
        }
        // Per-timestamp jitter ±j gives an interval error up to 2j; allow a
        // little for the period estimate itself.
        if libm::fabs(d - k * te) > 2.0 * self.jitter_us + 0.02 * te {
            self.stats.timing_errors += 1;
            return self.start_segment(t);
        }
        self.last = Some(t);
        let missing = k as u64 - 1;
        if missing > self.max_fill as u64 {
            self.stats.long_gaps += 1;
            // Same rate, new segment; the refinement baseline restarts too.
            self.anchor = t;
            self.idx = 0;
            return Tick::Fresh;
        }
        self.idx += k as u64;
        if self.fixed_te_us.is_none() && self.idx >= REFINE_AFTER {
            let r = (t - self.anchor) as f64 / self.idx as f64;
            if libm::fabs(r / self.te_lock_us - 1.0) > MAX_DRIFT {
                self.stats.timing_errors += 1;
                return self.start_segment(t);
            }
            self.te_ref_us = r;
        }
        Tick::Next {
            missing: missing as u32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clock(fe: Option<f64>) -> SampleClock {
        SampleClock::new(ClockConfig {
            fe_hz: fe,
            min_fe_hz: 100.0,
            max_fe_hz: 2000.0,
            lock_intervals: 16,
            jitter_us: 100,
            max_fill: 4,
            backwards_restart: 16,
        })
    }

    #[test]
    fn locks_on_jittery_timestamps_and_refines() {
        let mut c = clock(None);
        let mut s = 12345u64;
        let mut fresh = 0;
        for i in 0..5000i64 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let j = ((s >> 33) % 201) as i64 - 100; // ±100 µs
            match c.tick(TimeUs(1_000_000 + i * 1000 + j)) {
                Tick::Fresh => fresh += 1,
                Tick::Next { missing } => assert_eq!(missing, 0),
                Tick::Locking => assert!(i <= 16),
                Tick::Reject => panic!("rejected {i}"),
            }
        }
        assert_eq!(fresh, 1);
        assert!((c.te_s() - 1e-3).abs() < 1e-7, "{}", c.te_s());
        assert!((c.fe_hz() - 1000.0).abs() < 20.0);
    }

    #[test]
    fn gaps_fill_or_reset_and_time_going_back_is_rejected() {
        let mut c = clock(Some(500.0));
        assert_eq!(c.tick(TimeUs(0)), Tick::Fresh);
        assert_eq!(c.tick(TimeUs(2000)), Tick::Next { missing: 0 });
        assert_eq!(c.tick(TimeUs(8000)), Tick::Next { missing: 2 });
        assert_eq!(c.tick(TimeUs(8000)), Tick::Reject);
        assert_eq!(c.tick(TimeUs(7000)), Tick::Reject);
        assert_eq!(c.tick(TimeUs(8500)), Tick::Reject); // a quarter period: too early
        assert_eq!(c.tick(TimeUs(20000)), Tick::Fresh);
        assert_eq!(c.tick(TimeUs(22000)), Tick::Next { missing: 0 });
        // Off the grid by 40 % of a period: timing error, restart.
        assert_eq!(c.tick(TimeUs(24800)), Tick::Fresh);
        assert_eq!(c.stats.timing_errors, 1);
        assert_eq!(c.stats.long_gaps, 1);
        assert_eq!(c.stats.rejected, 3);
    }

    #[test]
    fn a_new_time_base_is_accepted_after_a_run_of_backward_stamps() {
        let mut c = clock(Some(1000.0));
        c.tick(TimeUs(10_000_000));
        for i in 0..15 {
            assert_eq!(c.tick(TimeUs(i * 1000)), Tick::Reject);
        }
        assert_eq!(c.tick(TimeUs(15_000)), Tick::Fresh);
        assert_eq!(c.tick(TimeUs(16_000)), Tick::Next { missing: 0 });
        assert_eq!(c.stats.time_base_restarts, 1);
    }

    #[test]
    fn out_of_range_rates_do_not_lock() {
        let mut c = clock(None);
        for i in 0..100 {
            assert_ne!(c.tick(TimeUs(i * 100)), Tick::Fresh); // 10 kHz
        }
        assert!(!c.is_locked());
        assert!(c.stats.rate_out_of_range > 0);
    }
}
