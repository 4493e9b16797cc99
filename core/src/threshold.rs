//! Thresholding time of travel (paper §3.1), made bidirectional.
//!
//! Each band-passed pixel signal goes through a hysteresis comparator
//! ([`Hysteresis`]): an **ON** event when it rises through `+high`, re-armed
//! when it falls back below `+low`; an **OFF** event when it falls through
//! `−high`, re-armed above `−low` (high = 5 % of full scale, low = half of
//! it). Per LMS ([`ThresholdLms`]) and per polarity, the first pixel to cross
//! starts the counter and the other pixel's crossing of the same polarity
//! stops it: Δt = t₂ − t₁, signed positive when the lower-index pixel led.
//! Δt outside [4 ms, 717 ms] is an outlier (no output); crossings wait at
//! most 717 ms for their partner (see [`ThresholdLms`] for how partners are
//! chosen). Crossing times are sub-sample (linear
//! interpolation between the two samples around the threshold) when enabled,
//! else whole samples — Δt is then a multiple of Te, as in the paper.

use crate::median::Median;

/// One threshold crossing of one pixel.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Crossing {
    /// Crossing time in samples since the last reset (fractional when interpolated).
    pub t: f64,
    /// |slope| at the crossing, per sample.
    pub slope: f64,
}

/// ON and OFF crossings of one pixel in one sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PixelEvents {
    /// Rising through +high.
    pub on: Option<Crossing>,
    /// Falling through −high.
    pub off: Option<Crossing>,
}

/// Per-pixel hysteresis comparator.
#[derive(Clone, Copy, Debug, Default)]
pub struct Hysteresis {
    prev: f64,
    on_armed: bool,
    off_armed: bool,
    started: bool,
}

impl Hysteresis {
    /// Forgets the past (a signal that is already beyond a threshold after a
    /// reset does not count as a crossing).
    pub fn reset(&mut self) {
        *self = Hysteresis::default();
    }

    /// Feeds sample number `n` (since reset) of value `y`.
    #[inline]
    pub fn step(&mut self, y: f64, n: f64, high: f64, low: f64, interpolate: bool) -> PixelEvents {
        let mut ev = PixelEvents::default();
        if self.started {
            let p = self.prev;
            let slope = y - p;
            let at = |level: f64| {
                if interpolate && slope != 0.0 {
                    n - 1.0 + ((level - p) / slope).clamp(0.0, 1.0)
                } else {
                    n
                }
            };
            if self.on_armed && y >= high && p < high {
                ev.on = Some(Crossing {
                    t: at(high),
                    slope: slope.abs(),
                });
                self.on_armed = false;
            }
            if self.off_armed && y <= -high && p > -high {
                ev.off = Some(Crossing {
                    t: at(-high),
                    slope: slope.abs(),
                });
                self.off_armed = false;
            }
        }
        if y < low {
            self.on_armed = true;
        }
        if y > -low {
            self.off_armed = true;
        }
        self.prev = y;
        self.started = true;
        ev
    }
}

/// Unmatched crossings kept per pixel and polarity.
const QUEUE: usize = 4;

/// Recent unmatched crossings of one pixel and one polarity, oldest first.
#[derive(Clone, Copy, Debug, Default)]
struct Queue {
    c: [Option<Crossing>; QUEUE],
    len: usize,
}

impl Queue {
    fn push(&mut self, c: Crossing) {
        if self.len == QUEUE {
            self.c.copy_within(1.., 0);
            self.len -= 1;
        }
        self.c[self.len] = Some(c);
        self.len += 1;
    }
    /// Drops crossings older than `max_age` samples before `now`.
    fn expire(&mut self, now: f64, max_age: f64) {
        let keep = self.c[..self.len]
            .iter()
            .position(|c| c.is_some_and(|c| now - c.t <= max_age));
        let first = keep.unwrap_or(self.len);
        self.c.copy_within(first..self.len, 0);
        self.len -= first;
    }
    /// Removes entries `0..=j` and returns entry `j`.
    fn take_through(&mut self, j: usize) -> Option<Crossing> {
        let c = self.c[j];
        self.c.copy_within(j + 1..self.len, 0);
        self.len -= j + 1;
        c
    }
    fn clear(&mut self) {
        self.len = 0;
    }
}

fn slope_ratio(x: f64, y: f64) -> f64 {
    let (lo, hi) = if x < y { (x, y) } else { (y, x) };
    if hi > 0.0 { lo / hi } else { 1.0 }
}

/// The result of one LMS for one sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ThresholdOutput {
    /// Up to one measurement per polarity: (signed Δt in seconds, score).
    pub dt: [Option<(f64, f64)>; 2],
    /// Matched pairs whose Δt fell outside the accepted range.
    pub outliers: u32,
}

/// Per-LMS matcher of the two pixels' crossings.
///
/// A crossing of one pixel is matched with an unmatched crossing of the same
/// polarity of the other pixel from the last `dt_max`: of those, the one with
/// the most similar slope (the same contrast, band-passed by the same filter,
/// gives the same slope on both pixels). Older unmatched crossings are then
/// dropped as missed. This keeps the pairs aligned when the next contrast
/// reaches the first pixel before the previous one reached the second (Δt
/// longer than the spacing of contrasts), where a single "start/stop" counter
/// would pair the wrong crossings and, in a bidirectional LMS, report the
/// wrong sign. With no candidate, the crossing waits for its partner.
#[derive(Clone, Copy, Debug)]
pub struct ThresholdLms {
    // [polarity][0 = pixel a, 1 = pixel b]
    q: [[Queue; 2]; 2],
    median: Option<Median>,
}

impl ThresholdLms {
    /// With an optional median filter of `median` outputs.
    pub fn new(median: Option<usize>) -> ThresholdLms {
        ThresholdLms {
            q: Default::default(),
            median: median.map(Median::new),
        }
    }

    /// Forgets pending crossings and the median history.
    pub fn reset(&mut self) {
        self.q.iter_mut().flatten().for_each(Queue::clear);
        if let Some(m) = &mut self.median {
            m.reset();
        }
    }

    /// Matches this sample's crossings of pixel `a` (lower index) and `b`.
    /// `te_s` converts samples to seconds; Δt must lie in `[dt_min_s, dt_max_s]`.
    #[inline]
    pub fn handle(
        &mut self,
        ea: &PixelEvents,
        eb: &PixelEvents,
        te_s: f64,
        dt_min_s: f64,
        dt_max_s: f64,
    ) -> ThresholdOutput {
        let mut out = ThresholdOutput::default();
        if ea.on.is_none() && ea.off.is_none() && eb.on.is_none() && eb.off.is_none() {
            return out;
        }
        let max_age = dt_max_s / te_s;
        for (pol, (ca, cb)) in [(ea.on, eb.on), (ea.off, eb.off)].into_iter().enumerate() {
            // Crossings of the same sample are taken in time order.
            let mut evs = [(0usize, ca), (1usize, cb)];
            if let (Some(x), Some(y)) = (ca, cb)
                && y.t < x.t
            {
                evs.swap(0, 1);
            }
            for (px, c) in evs {
                let Some(c) = c else { continue };
                let other = &mut self.q[pol][1 - px];
                other.expire(c.t, max_age);
                let best = (0..other.len)
                    .filter_map(|j| other.c[j].map(|o| (j, slope_ratio(o.slope, c.slope))))
                    .max_by(|x, y| x.1.total_cmp(&y.1));
                match best {
                    Some((j, score)) => {
                        let Some(o) = other.take_through(j) else {
                            continue;
                        };
                        let dt = (c.t - o.t) * te_s;
                        if dt < dt_min_s {
                            out.outliers += 1;
                        } else {
                            // The other pixel led: it is `a` (positive OF) when this one is `b`.
                            let sdt = if px == 1 { dt } else { -dt };
                            out.dt[pol] = Some((sdt, score));
                        }
                    }
                    None => self.q[pol][px].push(c),
                }
            }
        }
        if let Some(m) = &mut self.median {
            for slot in out.dt.iter_mut() {
                if let Some((dt, score)) = *slot {
                    // The median runs on OF (the quantity that outliers corrupt),
                    // back-converted to a signed Δt.
                    *slot = m.push(1.0 / dt).map(|inv| (1.0 / inv, score));
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(t: f64) -> PixelEvents {
        PixelEvents {
            on: Some(Crossing { t, slope: 1.0 }),
            off: None,
        }
    }
    const NONE: PixelEvents = PixelEvents {
        on: None,
        off: None,
    };

    #[test]
    fn signed_in_both_directions() {
        let mut l = ThresholdLms::new(None);
        assert_eq!(l.handle(&ev(10.0), &NONE, 1e-3, 0.004, 0.717).dt[0], None);
        let o = l.handle(&NONE, &ev(53.0), 1e-3, 0.004, 0.717);
        assert!((o.dt[0].unwrap().0 - 0.043).abs() < 1e-12);
        l.handle(&NONE, &ev(100.0), 1e-3, 0.004, 0.717);
        let o = l.handle(&ev(120.0), &NONE, 1e-3, 0.004, 0.717);
        assert!((o.dt[0].unwrap().0 + 0.020).abs() < 1e-12);
    }

    #[test]
    fn gate_and_restart() {
        let mut l = ThresholdLms::new(None);
        l.handle(&ev(0.0), &NONE, 1e-3, 0.004, 0.717);
        // Too fast: outlier, both consumed.
        let o = l.handle(&NONE, &ev(2.0), 1e-3, 0.004, 0.717);
        assert_eq!((o.dt[0], o.outliers), (None, 1));
        // Too slow: the late crossing becomes the new start.
        l.handle(&ev(10.0), &NONE, 1e-3, 0.004, 0.717);
        let o = l.handle(&NONE, &ev(900.0), 1e-3, 0.004, 0.717);
        assert_eq!((o.dt[0], o.outliers), (None, 0));
        let o = l.handle(&ev(950.0), &NONE, 1e-3, 0.004, 0.717);
        assert!((o.dt[0].unwrap().0 + 0.050).abs() < 1e-12);
        // Same pixel twice with equal slopes: the newest crossing is the partner.
        l.handle(&ev(1000.0), &NONE, 1e-3, 0.004, 0.717);
        l.handle(&ev(1100.0), &NONE, 1e-3, 0.004, 0.717);
        let o = l.handle(&NONE, &ev(1110.0), 1e-3, 0.004, 0.717);
        assert!((o.dt[0].unwrap().0 - 0.010).abs() < 1e-12);
    }

    #[test]
    fn interleaved_contrasts_pair_by_slope() {
        let e = |t: f64, slope: f64| PixelEvents {
            on: Some(Crossing { t, slope }),
            off: None,
        };
        let mut l = ThresholdLms::new(None);
        // The second contrast reaches `a` before the first reaches `b`.
        l.handle(&e(0.0, 1.0), &NONE, 1e-3, 0.004, 0.717);
        l.handle(&e(30.0, 2.0), &NONE, 1e-3, 0.004, 0.717);
        let o1 = l.handle(&NONE, &e(43.0, 1.05), 1e-3, 0.004, 0.717);
        let o2 = l.handle(&NONE, &e(73.0, 1.9), 1e-3, 0.004, 0.717);
        assert!((o1.dt[0].unwrap().0 - 0.043).abs() < 1e-12, "{o1:?}");
        assert!((o2.dt[0].unwrap().0 - 0.043).abs() < 1e-12, "{o2:?}");
        // A crossing missed by `b`: the unmatched older one is dropped, not paired later.
        l.handle(&e(100.0, 1.0), &NONE, 1e-3, 0.004, 0.717);
        l.handle(&e(130.0, 3.0), &NONE, 1e-3, 0.004, 0.717);
        let o3 = l.handle(&NONE, &e(173.0, 3.0), 1e-3, 0.004, 0.717);
        assert!((o3.dt[0].unwrap().0 - 0.043).abs() < 1e-12, "{o3:?}");
        let o4 = l.handle(&NONE, &e(300.0, 1.0), 1e-3, 0.004, 0.717);
        assert_eq!(o4.dt[0], None);
    }

    #[test]
    fn hysteresis_needs_rearming() {
        let mut h = Hysteresis::default();
        let s = [0.0, 0.06, 0.04, 0.06, 0.02, 0.06, -0.06, -0.03, -0.06];
        let mut on = 0;
        let mut off = 0;
        for (i, &y) in s.iter().enumerate() {
            let e = h.step(y, i as f64, 0.05, 0.025, true);
            on += e.on.is_some() as u32;
            off += e.off.is_some() as u32;
        }
        // ON at 1, not at 3 (never fell below low), again at 5; OFF at 6, not at 8 (never rose above −low).
        assert_eq!((on, off), (2, 1));
        let mut h = Hysteresis::default();
        h.step(0.0, 0.0, 0.05, 0.025, true);
        let e = h.step(0.1, 1.0, 0.05, 0.025, true);
        assert!((e.on.unwrap().t - 0.5).abs() < 1e-12);
        let mut h = Hysteresis::default();
        h.step(0.0, 0.0, 0.05, 0.025, false);
        assert_eq!(h.step(0.1, 1.0, 0.05, 0.025, false).on.unwrap().t, 1.0);
    }
}
