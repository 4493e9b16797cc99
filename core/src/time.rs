//! Time as data: microsecond timestamps owned by the core (no `std::time`).

use core::ops::{Add, Sub};

/// A point in sample time, in microseconds since an arbitrary origin chosen
/// by the source (the sensor board's clock, a replay file's `t_s`, …).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct TimeUs(pub i64);

impl TimeUs {
    /// From seconds (rounded to the nearest microsecond).
    pub fn from_secs_f64(t_s: f64) -> Self {
        TimeUs(libm::round(t_s * 1e6) as i64)
    }
    /// As seconds.
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-6
    }
}

impl Sub for TimeUs {
    type Output = i64;
    /// Difference in microseconds.
    fn sub(self, rhs: TimeUs) -> i64 {
        self.0 - rhs.0
    }
}

impl Add<i64> for TimeUs {
    type Output = TimeUs;
    fn add(self, rhs: i64) -> TimeUs {
        TimeUs(self.0 + rhs)
    }
}
