//! A small running median over the last `n` values (n odd, ≤ 15), without
//! allocation after construction: removes isolated matching errors from a
//! thresholding LMS (Roubieu et al. 2013, cited in paper §6).

/// Largest window supported.
pub const MAX_MEDIAN: usize = 15;

/// Running median of the last `n` pushed values.
#[derive(Clone, Copy, Debug)]
pub struct Median {
    buf: [f64; MAX_MEDIAN],
    n: usize,
    len: usize,
    next: usize,
}

impl Median {
    /// Window of `n` values (clamped to 1..=15).
    pub fn new(n: usize) -> Median {
        Median {
            buf: [0.0; MAX_MEDIAN],
            n: n.clamp(1, MAX_MEDIAN),
            len: 0,
            next: 0,
        }
    }

    /// Forgets the past.
    pub fn reset(&mut self) {
        self.len = 0;
        self.next = 0;
    }

    /// Adds `x`; returns the median of the last `n` values once `n` have been seen.
    pub fn push(&mut self, x: f64) -> Option<f64> {
        self.buf[self.next] = x;
        self.next = (self.next + 1) % self.n;
        self.len = (self.len + 1).min(self.n);
        if self.len < self.n {
            return None;
        }
        let mut s = [0.0; MAX_MEDIAN];
        s[..self.n].copy_from_slice(&self.buf[..self.n]);
        let s = &mut s[..self.n];
        s.sort_unstable_by(|a, b| a.total_cmp(b));
        Some(s[self.n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn removes_an_isolated_outlier() {
        let mut m = Median::new(3);
        assert_eq!(m.push(100.0), None);
        assert_eq!(m.push(102.0), None);
        assert_eq!(m.push(900.0), Some(102.0));
        assert_eq!(m.push(101.0), Some(102.0));
        assert_eq!(m.push(99.0), Some(101.0));
        m.reset();
        assert_eq!(m.push(1.0), None);
    }
}
