//! Thresholding time of travel (paper §3.1), made bidirectional.
//!
//! Each band-passed pixel signal goes through a hysteresis comparator
//! ([`Hysteresis`]): an **ON** event when it rises through `+high`, re-armed
//! when it falls back below `+low`; an **OFF** event when it falls through
//! `−high`, re-armed above `−low` (high = 5 % of full scale, low = half of
//! it). Per LMS ([`ThresholdLms`]) and per polarity, a crossing of one pixel
//! followed by a crossing of the other gives Δt = t₂ − t₁, signed positive
//! when the lower-index pixel led (see [`ThresholdLms`] for how the pairs are
//! chosen in a bidirectional LMS). Δt outside [4 ms, 717 ms] is an outlier
//! (no output). Crossing times are sub-sample (linear
//! interpolation between the two samples around the threshold) when enabled,
//! else whole samples — Δt is then a multiple of Te, as in the paper.

use crate::median::Median;
use crate::signal::Signal;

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

/// Per-pixel hysteresis comparator, on values in the precision `S` (`f64` by default; a
/// crossing's time and slope are computed in `f64` whatever `S`).
#[derive(Clone, Copy, Debug, Default)]
pub struct Hysteresis<S = f64> {
    prev: S,
    on_armed: bool,
    off_armed: bool,
    started: bool,
}

impl<S: Signal> Hysteresis<S> {
    /// Forgets the past (a signal that is already beyond a threshold after a
    /// reset does not count as a crossing).
    pub fn reset(&mut self) {
        *self = Hysteresis::default();
    }

    /// Feeds sample number `n` (since reset) of value `y`.
    #[inline]
    pub fn step(&mut self, y: S, n: f64, high: S, low: S, interpolate: bool) -> PixelEvents {
        let mut ev = PixelEvents::default();
        if self.started {
            let p = self.prev;
            let slope = y - p;
            let at = |level: S| {
                let (level, p, slope): (f64, f64, f64) = (level.into(), p.into(), slope.into());
                if interpolate && slope != 0.0 {
                    n - 1.0 + ((level - p) / slope).clamp(0.0, 1.0)
                } else {
                    n
                }
            };
            if self.on_armed && y >= high && p < high {
                ev.on = Some(Crossing {
                    t: at(high),
                    slope: libm::fabs(slope.into()),
                });
                self.on_armed = false;
            }
            if self.off_armed && y <= -high && p > -high {
                ev.off = Some(Crossing {
                    t: at(-high),
                    slope: libm::fabs(slope.into()),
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

fn slope_ratio(x: f64, y: f64) -> f64 {
    let (lo, hi) = if x < y { (x, y) } else { (y, x) };
    if hi > 0.0 { lo / hi } else { 1.0 }
}

/// The result of one LMS for one sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ThresholdOutput {
    /// Up to one measurement per polarity: (signed Δt in seconds, score, the pair's midpoint as
    /// a sample index of the same time base as `now`: the moment the measurement describes).
    pub dt: [Option<(f64, f64, f64)>; 2],
    /// Matched pairs whose Δt fell outside the accepted range.
    pub outliers: u32,
}

/// A crossing of pixel `a` (`px = 0`) or `b` (`px = 1`).
#[derive(Clone, Copy, Debug)]
struct Tagged {
    px: u8,
    c: Crossing,
}

/// The crossings of one polarity of one LMS, merged in time order.
#[derive(Clone, Copy, Debug, Default)]
struct Chain {
    /// The newest crossing not yet paired for good.
    last: Option<Tagged>,
    /// When `last` is the second crossing of a candidate pair, its first one.
    first: Option<Tagged>,
}

/// Per-LMS matcher of the two pixels' crossings.
///
/// In the merged, time-ordered crossings of one polarity, a pair is two
/// adjacent crossings of different pixels; the time of travel is their gap.
/// Which gaps are travels is ambiguous for a bidirectional LMS: for a
/// rightward motion `a₁ b₁ a₂ b₂ …` the travels are the a→b gaps, but a
/// leftward reading pairs `b₁ a₂`. A "first crossing starts, next one
/// stops" counter gets this wrong for ever after a single crossing missed by
/// the leading pixel (each orphan of the trailing pixel captures the next
/// contrast: a run of wrong-sign outputs). Here a candidate pair is kept only
/// until a **shorter** adjacent pair competes for its second crossing, and is
/// confirmed once no such pair can come any more (its own gap has elapsed
/// after its second crossing). The travel of one contrast is shorter than
/// the interval between successive contrasts wherever the sampling of the
/// texture is unambiguous (Δφ below half the contrast spacing), so this picks
/// the right pairs and drops orphans at once; outputs come Δt late.
#[derive(Clone, Copy, Debug)]
pub struct ThresholdLms {
    chains: [Chain; 2],
    median: Option<Median>,
}

impl ThresholdLms {
    /// With an optional median filter of `median` outputs.
    pub fn new(median: Option<usize>) -> ThresholdLms {
        ThresholdLms {
            chains: [Chain::default(); 2],
            median: median.map(Median::new),
        }
    }

    /// Forgets pending crossings and the median history.
    pub fn reset(&mut self) {
        self.chains = [Chain::default(); 2];
        if let Some(m) = &mut self.median {
            m.reset();
        }
    }

    /// Handles sample number `now` (same time base as the crossings) and its
    /// crossings of pixel `a` (lower index) and `b`. `te_s` converts samples
    /// to seconds; Δt must lie in `[dt_min_s, dt_max_s]`.
    #[inline]
    pub fn handle(
        &mut self,
        now: f64,
        ea: &PixelEvents,
        eb: &PixelEvents,
        te_s: f64,
        dt_min_s: f64,
        dt_max_s: f64,
    ) -> ThresholdOutput {
        let mut out = ThresholdOutput::default();
        // Each polarity's pair taken where it lies: an array of the four crossings put through
        // an iterator was copied in and out at every sample, for every LMS (113 of the M4F's
        // 879 instructions per LMS-sample, hil/firmware/README.md).
        for pol in 0..2 {
            let (ca, cb) = if pol == 0 {
                (ea.on, eb.on)
            } else {
                (ea.off, eb.off)
            };
            let ch = &mut self.chains[pol];
            if ch.last.is_none() && ca.is_none() && cb.is_none() {
                continue;
            }
            // Crossings of the same sample are taken in time order.
            let mut evs = [(0u8, ca), (1u8, cb)];
            if let (Some(x), Some(y)) = (ca, cb)
                && y.t < x.t
            {
                evs.swap(0, 1);
            }
            let mut done: Option<(Tagged, Tagged)> = None;
            for (px, c) in evs {
                let Some(c) = c else { continue };
                let new = Tagged { px, c };
                match (ch.first, ch.last) {
                    (Some(f), Some(l)) => {
                        let g0 = l.c.t - f.c.t;
                        let g = c.t - l.c.t;
                        if l.px != px && g < g0 {
                            // A shorter pair takes `l`: `f` was an orphan.
                            ch.first = Some(l);
                        } else {
                            done = Some((f, l));
                            ch.first = None;
                        }
                    }
                    // The gap in seconds: a product, when a crossing needs it (the largest gap
                    // in samples was a soft-float division on a Cortex-M4F at every call).
                    (None, Some(l)) if l.px != px && (c.t - l.c.t) * te_s <= dt_max_s => {
                        ch.first = Some(l)
                    }
                    _ => ch.first = None,
                }
                ch.last = Some(new);
            }
            // A candidate whose gap has elapsed after its second crossing can
            // no longer be beaten: confirm it.
            if let (Some(f), Some(l)) = (ch.first, ch.last)
                && now - l.c.t >= l.c.t - f.c.t
            {
                if done.is_some() {
                    // Two pairs in one sample (a rare burst): keep the newer.
                    out.outliers += 1;
                }
                done = Some((f, l));
                ch.first = None;
                ch.last = None;
            }
            let Some((f, l)) = done else { continue };
            let dt = (l.c.t - f.c.t) * te_s;
            if dt < dt_min_s || dt > dt_max_s {
                out.outliers += 1;
                continue;
            }
            // The first crossing was `a`: positive OF.
            let sdt = if f.px == 0 { dt } else { -dt };
            let mid = 0.5 * (f.c.t + l.c.t);
            out.dt[pol] = Some((sdt, slope_ratio(f.c.slope, l.c.slope), mid));
        }
        if let Some(m) = &mut self.median {
            for slot in out.dt.iter_mut() {
                if let Some((dt, score, mid)) = *slot {
                    // The median runs on OF (the quantity that outliers corrupt),
                    // back-converted to a signed Δt.
                    *slot = m.push(1.0 / dt).map(|inv| (1.0 / inv, score, mid));
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec;
    use alloc::vec::Vec;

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

    /// Runs sample ticks 0..until with ON crossings of pixel 0 (`a`) or 1
    /// (`b`) at the given integer samples; returns (tick, signed Δt in ms) and
    /// the outlier count.
    fn drive(l: &mut ThresholdLms, crossings: &[(u32, u8)], until: u32) -> (Vec<(u32, f64)>, u32) {
        let mut out = Vec::new();
        let mut outliers = 0;
        for n in 0..until {
            let mut e = [NONE, NONE];
            for &(t, px) in crossings.iter().filter(|c| c.0 == n) {
                e[px as usize] = ev(t as f64);
            }
            let o = l.handle(n as f64, &e[0], &e[1], 1e-3, 0.004, 0.717);
            outliers += o.outliers;
            if let Some((dt, _, _)) = o.dt[0] {
                out.push((n, (dt * 1e3 * 1e6).round() / 1e6));
            }
        }
        (out, outliers)
    }

    #[test]
    fn signed_in_both_directions_confirmed_after_their_gap() {
        let mut l = ThresholdLms::new(None);
        let (o, _) = drive(&mut l, &[(10, 0), (53, 1), (100, 1), (120, 0)], 300);
        assert_eq!(o, vec![(96, 43.0), (140, -20.0)]);
    }

    #[test]
    fn an_orphan_does_not_start_a_run_of_wrong_signs() {
        // Rightward motion, Δt = 5 samples, contrasts every 100; `a` misses the one at 100.
        let mut l = ThresholdLms::new(None);
        let cs = [
            (0, 0),
            (5, 1),
            (105, 1),
            (200, 0),
            (205, 1),
            (300, 0),
            (305, 1),
            (400, 0),
            (405, 1),
        ];
        let (o, outliers) = drive(&mut l, &cs, 600);
        assert_eq!(o, vec![(10, 5.0), (210, 5.0), (310, 5.0), (410, 5.0)]);
        assert_eq!(outliers, 0);
        // The same for a leftward motion.
        let mut l = ThresholdLms::new(None);
        let cs: Vec<(u32, u8)> = cs.iter().map(|&(t, p)| (t, 1 - p)).collect();
        let (o, _) = drive(&mut l, &cs, 600);
        assert_eq!(o, vec![(10, -5.0), (210, -5.0), (310, -5.0), (410, -5.0)]);
    }

    #[test]
    fn gate_and_stale_crossings() {
        let mut l = ThresholdLms::new(None);
        // Too fast (2 ms < 4 ms): an outlier, both consumed.
        let (o, outliers) = drive(&mut l, &[(0, 0), (2, 1)], 10);
        assert_eq!((o.len(), outliers), (0, 1));
        // Too slow: the late crossing pairs with the next one instead.
        let mut l = ThresholdLms::new(None);
        let (o, outliers) = drive(&mut l, &[(10, 0), (900, 1), (950, 0)], 1100);
        assert_eq!((o, outliers), (vec![(1000, -50.0)], 0));
        // Same pixel twice: the newer crossing is the partner.
        let mut l = ThresholdLms::new(None);
        let (o, _) = drive(&mut l, &[(0, 0), (100, 0), (110, 1)], 200);
        assert_eq!(o, vec![(120, 10.0)]);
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
