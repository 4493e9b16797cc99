//! Cross-correlation time of travel (paper §3.2), per LMS.
//!
//! Both band-passed pixel signals of an LMS (`a` = lower-index pixel, `b` =
//! the other) are correlated over a window of N = Tw·Fe samples: for a
//! positive OF `b(t) ≈ a(t − Δt)`, so `b` is correlated with `a` delayed by
//! each `Δt_i = Δφ / OF_i` of a constant-step OF grid (fractional delays by
//! linear interpolation between samples); for a negative OF the roles swap.
//! The delay with the largest Pearson ρ is the output when ρ > ρ_min (0.99)
//! and it does not sit on an edge of the grid; at most one output per LMS
//! per sample. Each output also says whether the other direction passed ρ_min
//! too ([`Hit::ambiguous`]) and the zero-lag ρ ([`Hit::rho_zero`]), for the
//! estimator's tests of a peak that is a delay.
//!
//! Two implementations with the same inputs and outputs:
//! - [`DirectXcorr`]: the paper's computation, every ρ over the whole window
//!   every sample, O(G·N). The reference for tests and benchmarks.
//! - [`RunningXcorr`]: the production one, O(G + L) per sample (L = distinct
//!   integer lags, ≤ 2G). Window sums Σu, Σu², Σv, Σv², Σv·v₋₁ and the lag
//!   products Σu·v₋ₘ slide by one add and one subtract per sample. They stay
//!   **exact** for ever: the estimator quantises the filtered signals to
//!   integers (2⁻²⁰ of full scale, see [`QUANT_SCALE`]) held in `f64`, and every
//!   partial sum stays below 2⁵³, so additions and subtractions never round and
//!   nothing drifts however long it runs. Only the final ρ of each grid point
//!   is computed in floating point, afresh each sample. The sums can also be
//!   held in `i64` ([`Acc`], [`crate::XcorrConfig::integer_sums`]): as exact,
//!   and cheap on a microcontroller whose FPU has no `f64` (Cortex-M4F).
//!
//! Neither allocates after construction.

use alloc::vec;
use alloc::vec::Vec;
use core::ops::{Add, Mul, Sub};

/// Scale of the integer quantisation of band-passed signals: one unit is
/// 2⁻²⁰ of the pixel full scale (≈ 1e-6, far below a 10-bit ADC step).
pub const QUANT_SCALE: f64 = 1_048_576.0;
/// Largest magnitude of a quantised sample (= 2 × full scale).
pub const QUANT_MAX: f64 = 2_097_152.0;
/// Longest window for which the exact-sum bound holds: N·QUANT_MAX² < 2⁵³/2.
pub const MAX_WINDOW: usize = 1023;

/// The number type of the running sums: `f64` holding integers (the default; exact below 2⁵³)
/// or `i64` (exact by construction). Both give the same sums; the `i64` path also forms the
/// per-lag products N·Σuv − Σu·Σv exactly before the one conversion to `f64`.
pub trait Acc:
    Copy
    + Default
    + PartialEq
    + core::fmt::Debug
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
{
    /// A quantised sample (an integer held in `f64`, |q| ≤ [`QUANT_MAX`]).
    fn from_q(q: f64) -> Self;
    /// A count (the window length).
    fn from_count(n: usize) -> Self;
    /// `n·a − b·c` as `f64` (for `f64`: computed in `f64`, in that order; for `i64`: exactly,
    /// then rounded once).
    fn det(n: Self, a: Self, b: Self, c: Self) -> f64;
    /// As `f64`.
    fn to_f64(self) -> f64;
}

impl Acc for f64 {
    #[inline(always)]
    fn from_q(q: f64) -> f64 {
        q
    }
    #[inline(always)]
    fn from_count(n: usize) -> f64 {
        n as f64
    }
    #[inline(always)]
    fn det(n: f64, a: f64, b: f64, c: f64) -> f64 {
        n * a - b * c
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
}

impl Acc for i64 {
    #[inline(always)]
    fn from_q(q: f64) -> i64 {
        q as i64
    }
    #[inline(always)]
    fn from_count(n: usize) -> i64 {
        n as i64
    }
    #[inline(always)]
    fn det(n: i64, a: i64, b: i64, c: i64) -> f64 {
        // |n·a| and |b·c| ≤ N²·QUANT_MAX² < 2⁶², and so is the result (Cauchy–Schwarz):
        // wrapping arithmetic gives the exact value.
        n.wrapping_mul(a).wrapping_sub(b.wrapping_mul(c)) as f64
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
}

/// Quantises a band-passed value to the integer grid the correlators use.
#[inline]
pub fn quantise(y: f64) -> f64 {
    libm::round(y * QUANT_SCALE).clamp(-QUANT_MAX, QUANT_MAX)
}

/// The constant-step signed OF grid and its delays at one sampling rate.
#[derive(Clone, Debug)]
pub struct Grid {
    /// Window length N in samples.
    pub n: usize,
    /// Grid OF values, °/s: negative half (−of_max … −of_min) then positive
    /// half (of_min … of_max). Index `g` throughout.
    pub of_dps: Vec<f64>,
    /// Delay of each grid point, in samples (fractional).
    pub delay: Vec<f64>,
    /// Integer part of the delay.
    pub m: Vec<usize>,
    /// Fractional part of the delay.
    pub f: Vec<f64>,
    /// Number of grid points per sign.
    pub per_sign: usize,
    /// Largest integer lag used (+1 for the interpolation neighbour).
    pub max_lag: usize,
    /// History depth the correlators need: N + max_lag + 1.
    pub history: usize,
    /// Smallest window variance (N·Σ(x − x̄)², quantised units) treated as a
    /// signal; below it ρ is not computed (see [`Grid::set_min_std`]).
    pub min_var: f64,
}

/// Why a grid cannot be built.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum GridError {
    /// Window shorter than 3 samples or longer than [`MAX_WINDOW`].
    #[error("cross-correlation window of {0} samples is outside 3..={MAX_WINDOW}")]
    Window(usize),
    /// Parameters that give no grid.
    #[error("empty or invalid OF grid")]
    Empty,
}

/// What a grid is made of (everything but the sampling rate).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridSpec {
    /// Inter-pixel angle Δφ, degrees.
    pub delta_phi_deg: f64,
    /// Correlation window Tw, s.
    pub window_s: f64,
    /// Smallest |OF| of the grid, °/s.
    pub of_min_dps: f64,
    /// Largest |OF| of the grid, °/s.
    pub of_max_dps: f64,
    /// Grid step, °/s.
    pub of_step_dps: f64,
}

impl GridSpec {
    /// The grid an estimator configuration asks for.
    pub fn from_config(cfg: &crate::config::EstimatorConfig) -> GridSpec {
        GridSpec {
            delta_phi_deg: cfg.delta_phi_deg,
            window_s: cfg.xcorr.window_s,
            of_min_dps: cfg.xcorr.of_min_dps,
            of_max_dps: cfg.xcorr.of_max_dps,
            of_step_dps: cfg.xcorr.of_step_dps,
        }
    }
}

impl Grid {
    /// Builds the grid of `spec` for the rate `fe_hz`.
    pub fn new(spec: &GridSpec, fe_hz: f64) -> Result<Grid, GridError> {
        let mut g = Grid {
            n: 0,
            of_dps: Vec::new(),
            delay: Vec::new(),
            m: Vec::new(),
            f: Vec::new(),
            per_sign: 0,
            max_lag: 0,
            history: 0,
            min_var: MIN_VAR,
        };
        g.rebuild(spec, fe_hz)?;
        Ok(g)
    }

    /// Rebuilds in place (reusing capacity) for a new sampling rate.
    pub fn rebuild(&mut self, spec: &GridSpec, fe_hz: f64) -> Result<(), GridError> {
        let GridSpec {
            delta_phi_deg,
            window_s,
            of_min_dps,
            of_max_dps,
            of_step_dps,
        } = *spec;
        let n = libm::round(window_s * fe_hz) as usize;
        if !(3..=MAX_WINDOW).contains(&n) {
            return Err(GridError::Window(n));
        }
        if !(of_min_dps > 0.0 && of_max_dps > of_min_dps && of_step_dps > 0.0) {
            return Err(GridError::Empty);
        }
        let per_sign = (libm::floor((of_max_dps - of_min_dps) / of_step_dps + 1e-9) as usize) + 1;
        if per_sign < 3 {
            return Err(GridError::Empty);
        }
        self.n = n;
        self.per_sign = per_sign;
        self.of_dps.clear();
        for j in (0..per_sign).rev() {
            self.of_dps.push(-(of_min_dps + j as f64 * of_step_dps));
        }
        for j in 0..per_sign {
            self.of_dps.push(of_min_dps + j as f64 * of_step_dps);
        }
        self.delay.clear();
        self.m.clear();
        self.f.clear();
        let mut max_lag = 0;
        for &of in &self.of_dps {
            let d = delta_phi_deg / libm::fabs(of) * fe_hz;
            let m = libm::floor(d) as usize;
            self.delay.push(d);
            self.m.push(m);
            self.f.push(d - m as f64);
            max_lag = max_lag.max(m + 1);
        }
        self.max_lag = max_lag;
        self.history = n + max_lag + 1;
        Ok(())
    }

    /// Sets the noise gate: windows whose standard deviation is below
    /// `min_std` (fraction of full scale) on either signal give no output.
    pub fn set_min_std(&mut self, min_std: f64) {
        let s = min_std * QUANT_SCALE * self.n as f64;
        self.min_var = (s * s).max(MIN_VAR);
    }

    /// Number of grid points (both signs).
    pub fn len(&self) -> usize {
        self.of_dps.len()
    }

    /// Always false for a built grid.
    pub fn is_empty(&self) -> bool {
        self.of_dps.is_empty()
    }

    /// Whether grid point `g` is on an edge of the grid (±of_min, ±of_max),
    /// where an argmax is rejected \[D\].
    pub fn is_edge(&self, g: usize) -> bool {
        g == 0 || g + 1 == self.len() || g + 1 == self.per_sign || g == self.per_sign
    }

    /// The most delays the grid of `spec` may need for any rate up to `fe_hz`.
    pub fn capacity_for(spec: &GridSpec, fe_hz: f64) -> usize {
        let n = libm::round(spec.window_s * fe_hz) as usize;
        n + libm::ceil(spec.delta_phi_deg / spec.of_min_dps * fe_hz) as usize + 3
    }
}

/// One cross-correlation output.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Grid index of the argmax.
    pub g: usize,
    /// Its delay in samples (signed: positive for positive OF).
    pub delay_samples: f64,
    /// Pearson ρ at the argmax.
    pub rho: f64,
    /// The other direction's best ρ also exceeds ρ_min: both `b(t) ≈ a(t − Δt₁)` and
    /// `a(t) ≈ b(t − Δt₂)` fit. Real motion does not do that (the mirror delay's ρ is the
    /// signals' autocorrelation at Δt₁ + Δt₂, low for anything the band-pass lets through at
    /// the delays of the grid); signals too slow for the window (a hover's wobble, ramps) do,
    /// and their argmax is then set by noise. The estimator drops such hits
    /// ([`crate::XcorrConfig::reject_ambiguous`]).
    pub ambiguous: bool,
    /// Pearson ρ of the two signals over the window with no delay. A real delay Δt makes the
    /// peak stand out of it: `1 − ρ₀` is the signals' decorrelation over Δt, many times the
    /// peak's `1 − ρ`. Signals too slow for the window correlate almost as well at every small
    /// lag, and the argmax among them is noise ([`crate::XcorrConfig::min_peak_contrast`]).
    pub rho_zero: f64,
}

impl Hit {
    /// Whether the peak stands out of the zero-lag correlation by `min_contrast`:
    /// `1 − ρ₀ ≥ min_contrast·(1 − ρ)` ([`Hit::rho_zero`]). A NaN ρ₀ does not.
    pub fn stands_out(&self, min_contrast: f64) -> bool {
        let decorrelation = 1.0 - self.rho_zero;
        decorrelation >= min_contrast * (1.0 - self.rho)
    }
}

/// Why an evaluation produced no output (for statistics).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Miss {
    /// Not enough history since the last reset.
    Warmup,
    /// A signal is flat over the window (ρ undefined).
    Flat,
    /// Best ρ below ρ_min.
    LowRho,
    /// The argmax is on an edge of the grid.
    Edge,
}

/// A power-of-two ring indexed by the absolute sample counter.
#[derive(Clone, Debug)]
struct Ring<T = f64> {
    buf: Vec<T>,
    mask: usize,
}

impl<T: Copy + Default> Ring<T> {
    fn new(min_len: usize) -> Ring<T> {
        let len = min_len.next_power_of_two().max(8);
        Ring {
            buf: vec![T::default(); len],
            mask: len - 1,
        }
    }
    #[inline(always)]
    fn at(&self, i: usize) -> T {
        self.buf[i & self.mask]
    }
    #[inline(always)]
    fn set(&mut self, i: usize, v: T) {
        let m = self.mask;
        self.buf[i & m] = v;
    }
    fn clear(&mut self) {
        self.buf.iter_mut().for_each(|x| *x = T::default());
    }
}

/// History of both quantised signals of one LMS; shared by both
/// implementations. Sample `i` (absolute counter) is at `ring.at(i)`; samples
/// before the last reset read as 0, which keeps the sliding sums exact from
/// the first sample on.
#[derive(Clone, Debug)]
struct History<T = f64> {
    a: Ring<T>,
    b: Ring<T>,
    /// Absolute index of the newest sample (valid when `len > 0`).
    n: usize,
    /// Samples pushed since the last reset.
    len: usize,
}

impl<T: Copy + Default> History<T> {
    fn new(cap: usize) -> History<T> {
        History {
            a: Ring::new(cap),
            b: Ring::new(cap),
            n: 0,
            len: 0,
        }
    }
    fn reset(&mut self) {
        self.a.clear();
        self.b.clear();
        self.n = 0;
        self.len = 0;
    }
    #[inline]
    fn push(&mut self, a: T, b: T) {
        if self.len > 0 {
            self.n = self.n.wrapping_add(1);
        } else {
            // Start far enough from 0 that n − depth never wraps below the zeroed past.
            self.n = self.a.buf.len() * 2;
        }
        self.len += 1;
        self.a.set(self.n, a);
        self.b.set(self.n, b);
    }
    fn capacity(&self) -> usize {
        self.a.buf.len()
    }
}

/// Picks the best grid point from (g, ρ) candidates with the paper's rules.
#[inline]
fn select(grid: &Grid, per_dir: [Option<(usize, f64)>; 2], rho_min: f64) -> Result<Hit, Miss> {
    let best = match per_dir {
        [Some(a), Some(b)] => Some(if b.1 > a.1 { b } else { a }),
        [a, b] => a.or(b),
    };
    let ambiguous = per_dir
        .iter()
        .all(|d| d.is_some_and(|(_, rho)| rho > rho_min));
    match best {
        None => Err(Miss::LowRho),
        Some((g, rho)) => {
            if rho <= rho_min {
                Err(Miss::LowRho)
            } else if grid.is_edge(g) {
                Err(Miss::Edge)
            } else {
                let sign = if grid.of_dps[g] > 0.0 { 1.0 } else { -1.0 };
                Ok(Hit {
                    g,
                    delay_samples: sign * grid.delay[g],
                    rho,
                    ambiguous,
                    rho_zero: f64::NAN,
                })
            }
        }
    }
}

/// Smallest variance (in quantised units², times N²) treated as a signal:
/// below it the window is flat and ρ is undefined.
const MIN_VAR: f64 = 1e6;

/// The paper's direct computation: every ρ over the whole window, every sample.
#[derive(Clone, Debug)]
pub struct DirectXcorr {
    h: History,
    // Scratch: the delayed signal over the window.
    v: Vec<f64>,
}

impl DirectXcorr {
    /// With room for grids needing up to `history` samples.
    pub fn new(history: usize) -> DirectXcorr {
        DirectXcorr {
            h: History::new(history),
            v: vec![0.0; history],
        }
    }

    /// Forgets the past.
    pub fn reset(&mut self) {
        self.h.reset();
    }

    /// Adds one quantised sample of each pixel.
    #[inline]
    pub fn push(&mut self, a: f64, b: f64) {
        self.h.push(a, b);
    }

    /// ρ of grid point `g` by the textbook two-pass formula, or `None` when
    /// a signal is flat.
    fn rho(&mut self, grid: &Grid, g: usize) -> Option<f64> {
        let n = grid.n;
        let (m, f) = (grid.m[g], grid.f[g]);
        let (u, d) = if grid.of_dps[g] > 0.0 {
            (&self.h.b, &self.h.a)
        } else {
            (&self.h.a, &self.h.b)
        };
        let end = self.h.n;
        let start = end.wrapping_sub(n - 1);
        let mut mu = 0.0;
        let mut mv = 0.0;
        for k in 0..n {
            let i = start.wrapping_add(k);
            let x = (1.0 - f) * d.at(i.wrapping_sub(m)) + f * d.at(i.wrapping_sub(m + 1));
            self.v[k] = x;
            mu += u.at(i);
            mv += x;
        }
        mu /= n as f64;
        mv /= n as f64;
        let (mut suv, mut suu, mut svv) = (0.0, 0.0, 0.0);
        for k in 0..n {
            let du = u.at(start.wrapping_add(k)) - mu;
            let dv = self.v[k] - mv;
            suv += du * dv;
            suu += du * du;
            svv += dv * dv;
        }
        // Same scale as the running sums' N·Σu² − (Σu)² = N·Σ(u − ū)².
        let nf = n as f64;
        if suu * nf < grid.min_var || svv * nf < grid.min_var {
            return None;
        }
        Some(suv / libm::sqrt(suu * svv))
    }

    /// ρ of every grid point (NaN where undefined); for tests.
    pub fn rho_grid(&mut self, grid: &Grid, out: &mut [f64]) {
        for (g, o) in out.iter_mut().enumerate().take(grid.len()) {
            *o = self.rho(grid, g).unwrap_or(f64::NAN);
        }
    }

    /// Evaluates the newest window.
    pub fn evaluate(&mut self, grid: &Grid, rho_min: f64) -> Result<Hit, Miss> {
        if self.h.len < grid.history {
            return Err(Miss::Warmup);
        }
        let mut best: [Option<(usize, f64)>; 2] = [None; 2];
        let mut any = false;
        for g in 0..grid.len() {
            if let Some(r) = self.rho(grid, g) {
                any = true;
                let d = &mut best[usize::from(grid.of_dps[g] > 0.0)];
                if d.is_none_or(|(_, b)| r > b) {
                    *d = Some((g, r));
                }
            }
        }
        if !any {
            return Err(Miss::Flat);
        }
        select(grid, best, rho_min).map(|mut hit| {
            hit.rho_zero = self.rho_zero(grid.n);
            hit
        })
    }

    /// Pearson ρ of both signals over the newest window, no delay (two-pass).
    fn rho_zero(&self, n: usize) -> f64 {
        let start = self.h.n.wrapping_sub(n - 1);
        let at = |r: &Ring, k: usize| r.at(start.wrapping_add(k));
        let (mut ma, mut mb) = (0.0, 0.0);
        for k in 0..n {
            ma += at(&self.h.a, k);
            mb += at(&self.h.b, k);
        }
        ma /= n as f64;
        mb /= n as f64;
        let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
        for k in 0..n {
            let (da, db) = (at(&self.h.a, k) - ma, at(&self.h.b, k) - mb);
            sab += da * db;
            saa += da * da;
            sbb += db * db;
        }
        sab / libm::sqrt(saa * sbb)
    }
}

/// Per-direction state of the running implementation.
#[derive(Clone, Debug)]
struct Direction<A> {
    /// Sorted distinct integer lags this direction needs.
    lags: Vec<usize>,
    /// For each grid point of this direction, the index in `lags` of its m.
    li: Vec<usize>,
    /// Exact sliding sums Σ_{k∈W} u[k]·v[k − lag] per lag.
    c: Vec<A>,
    /// Per-lag scratch: K = N·C − Su·W1v(lag), V = N·W2v − W1v², X = N·W11v − W1v(lag)·W1v(lag+1).
    k: Vec<f64>,
    var: Vec<f64>,
    x: Vec<f64>,
    /// Grid indices of this direction: `g0 .. g0 + li.len()`.
    g0: usize,
    /// Runs of consecutive grid points sharing the same lag pair:
    /// (index in `lags` of m, first j, end j). The grid is monotonic in
    /// delay, so each lag's points are contiguous.
    runs: Vec<(usize, usize, usize)>,
    /// Fractional delay f of each grid point of this direction.
    f: Vec<f64>,
}

impl<A: Acc> Direction<A> {
    fn with_capacity(cap: usize) -> Direction<A> {
        Direction {
            lags: Vec::with_capacity(cap),
            li: Vec::with_capacity(cap),
            c: Vec::with_capacity(cap),
            k: Vec::with_capacity(cap),
            var: Vec::with_capacity(cap),
            x: Vec::with_capacity(cap),
            g0: 0,
            runs: Vec::with_capacity(cap),
            f: Vec::with_capacity(cap),
        }
    }

    fn configure(&mut self, grid: &Grid, g0: usize) {
        let gs = g0..g0 + grid.per_sign;
        self.g0 = g0;
        self.lags.clear();
        for g in gs.clone() {
            self.lags.push(grid.m[g]);
            self.lags.push(grid.m[g] + 1);
        }
        self.lags.sort_unstable();
        self.lags.dedup();
        self.li.clear();
        self.f.clear();
        for g in gs {
            // Both m and m+1 are in `lags`, adjacent since it is sorted and deduplicated.
            let i = self.lags.partition_point(|&l| l < grid.m[g]);
            self.li.push(i);
            self.f.push(grid.f[g]);
        }
        self.runs.clear();
        let mut j0 = 0;
        for j in 1..=self.li.len() {
            if j == self.li.len() || self.li[j] != self.li[j0] {
                self.runs.push((self.li[j0], j0, j));
                j0 = j;
            }
        }
        let nl = self.lags.len();
        self.c.clear();
        self.c.resize(nl, A::default());
        for v in [&mut self.k, &mut self.var, &mut self.x] {
            v.clear();
            v.resize(nl, 0.0);
        }
    }
}

/// Exact window sums of one signal and their history (one entry per sample).
#[derive(Clone, Debug)]
struct WindowSums<A> {
    s1: A,
    s2: A,
    s11: A,
    h1: Ring<A>,
    h2: Ring<A>,
    h11: Ring<A>,
}

impl<A: Acc> WindowSums<A> {
    fn new(cap: usize) -> WindowSums<A> {
        WindowSums {
            s1: A::default(),
            s2: A::default(),
            s11: A::default(),
            h1: Ring::new(cap),
            h2: Ring::new(cap),
            h11: Ring::new(cap),
        }
    }
    fn reset(&mut self) {
        self.s1 = A::default();
        self.s2 = A::default();
        self.s11 = A::default();
        self.h1.clear();
        self.h2.clear();
        self.h11.clear();
    }
    #[inline(always)]
    fn slide(&mut self, sig: &Ring<A>, n: usize, w: usize) {
        let x = sig.at(n);
        let x1 = sig.at(n.wrapping_sub(1));
        let o = sig.at(n.wrapping_sub(w));
        let o1 = sig.at(n.wrapping_sub(w + 1));
        // Each term and each partial sum is an integer below 2⁵³: exact.
        self.s1 = self.s1 + (x - o);
        self.s2 = self.s2 + (x * x - o * o);
        self.s11 = self.s11 + (x * x1 - o * o1);
        self.h1.set(n, self.s1);
        self.h2.set(n, self.s2);
        self.h11.set(n, self.s11);
    }
}

/// The production cross-correlator: exact sliding sums, O(G + L) per sample, held in `A`
/// (`f64` by default, `i64` with [`crate::XcorrConfig::integer_sums`]).
#[derive(Clone, Debug)]
pub struct RunningXcorr<A = f64> {
    h: History<A>,
    wa: WindowSums<A>,
    wb: WindowSums<A>,
    /// dirs[0]: positive OF (u = b, v = a delayed); dirs[1]: negative (u = a, v = b).
    dirs: [Direction<A>; 2],
    /// Exact sliding Σ a·b over the window (zero lag).
    c0: A,
    n: usize,
}

impl<A: Acc> RunningXcorr<A> {
    /// With room for grids needing up to `history` samples and `grid_len`
    /// grid points.
    pub fn new(history: usize, grid_len: usize) -> RunningXcorr<A> {
        let cap = grid_len + 2;
        RunningXcorr {
            h: History::new(history),
            wa: WindowSums::new(history),
            wb: WindowSums::new(history),
            dirs: [Direction::with_capacity(cap), Direction::with_capacity(cap)],
            c0: A::default(),
            n: 0,
        }
    }

    /// Sets up for `grid` (capacity must suffice) and resets.
    pub fn configure(&mut self, grid: &Grid) {
        debug_assert!(grid.history <= self.h.capacity());
        self.n = grid.n;
        // Positive half is the second half of the grid.
        self.dirs[0].configure(grid, grid.per_sign);
        self.dirs[1].configure(grid, 0);
        self.reset();
    }

    /// Forgets the past.
    pub fn reset(&mut self) {
        self.h.reset();
        self.wa.reset();
        self.wb.reset();
        self.c0 = A::default();
        for d in &mut self.dirs {
            d.c.iter_mut().for_each(|x| *x = A::default());
        }
    }

    /// Adds one quantised sample of each pixel and slides every sum.
    #[inline]
    pub fn push(&mut self, a: f64, b: f64) {
        self.h.push(A::from_q(a), A::from_q(b));
        let n = self.h.n;
        let w = self.n;
        self.wa.slide(&self.h.a, n, w);
        self.wb.slide(&self.h.b, n, w);
        let old = n.wrapping_sub(w);
        let (ha, hb) = (&self.h.a, &self.h.b);
        self.c0 = self.c0 + (ha.at(n) * hb.at(n) - ha.at(old) * hb.at(old));
        let (un, uo) = (hb.at(n), hb.at(old));
        slide_lags(&mut self.dirs[0], un, uo, ha, n, old);
        let (un, uo) = (ha.at(n), ha.at(old));
        slide_lags(&mut self.dirs[1], un, uo, hb, n, old);
    }

    /// Evaluates the newest window.
    pub fn evaluate(&mut self, grid: &Grid, rho_min: f64) -> Result<Hit, Miss> {
        if self.h.len < grid.history {
            return Err(Miss::Warmup);
        }
        let na = A::from_count(self.n);
        let thr = rho_min * rho_min;
        let mut best: [Option<(usize, f64)>; 2] = [None; 2];
        let mut any = false;
        let n = self.h.n;
        for (di, (u, v)) in [(&self.wb, &self.wa), (&self.wa, &self.wb)]
            .into_iter()
            .enumerate()
        {
            let d = &mut self.dirs[di];
            let varu = A::det(na, u.s2, u.s1, u.s1);
            if varu < grid.min_var {
                continue;
            }
            any = true;
            prepare_lags(d, u.s1, v, n, na);
            // Pass 1 (no division): keep only grid points that can beat ρ_min;
            // the argmax is among them whenever there is an output at all.
            // Grid points are visited by runs sharing one lag pair, so the
            // inner loop reads contiguous weights only.
            let tv = thr * varu;
            for &(i, j0, j1) in &d.runs {
                // With v = (1−f)·v[m] + f·v[m+1]:
                //   cov(f)  = K0 + f·(K1 − K0)
                //   varv(f) = V0 + f·(2(X0 − V0) + f·(V0 + V1 − 2X0))
                let (k0, dk) = (d.k[i], d.k[i + 1] - d.k[i]);
                let (v0, x0, v1) = (d.var[i], d.x[i], d.var[i + 1]);
                let (b, c) = (2.0 * (x0 - v0), v0 + v1 - 2.0 * x0);
                // Skip the run when no point of it can pass: cov is linear in f
                // (its max is at an end) and varv is convex in f (c = N·Σ(Δv)²-like
                // ≥ 0), so max cov² / min varv bounds every ρ² of the run.
                let kmax = k0.max(k0 + dk);
                if kmax <= 0.0 {
                    continue;
                }
                let vmin = if c > 0.0 {
                    let fs = (-b / (2.0 * c)).clamp(0.0, 1.0);
                    v0 + fs * (b + fs * c)
                } else {
                    v0.min(v1)
                };
                if kmax * kmax <= tv * vmin {
                    continue;
                }
                for (j, &f) in d.f[j0..j1].iter().enumerate() {
                    let cov = k0 + f * dk;
                    let varv = v0 + f * (b + f * c);
                    if (cov > 0.0) & (cov * cov > tv * varv) & (varv >= grid.min_var) {
                        let rho = cov / libm::sqrt(varu * varv);
                        if best[di].is_none_or(|(_, b)| rho > b) {
                            best[di] = Some((d.g0 + j0 + j, rho));
                        }
                    }
                }
            }
        }
        if !any {
            return Err(Miss::Flat);
        }
        select(grid, best, rho_min).map(|mut hit| {
            let va = A::det(na, self.wa.s2, self.wa.s1, self.wa.s1);
            let vb = A::det(na, self.wb.s2, self.wb.s1, self.wb.s1);
            hit.rho_zero = A::det(na, self.c0, self.wa.s1, self.wb.s1) / libm::sqrt(va * vb);
            hit
        })
    }

    /// ρ of every grid point (NaN where undefined), from the running sums;
    /// for tests.
    pub fn rho_grid(&mut self, out: &mut [f64]) {
        let na = A::from_count(self.n);
        let n = self.h.n;
        for (di, (u, v)) in [(&self.wb, &self.wa), (&self.wa, &self.wb)]
            .into_iter()
            .enumerate()
        {
            let d = &mut self.dirs[di];
            let varu = A::det(na, u.s2, u.s1, u.s1);
            prepare_lags(d, u.s1, v, n, na);
            for (j, (&i, &f)) in d.li.iter().zip(&d.f).enumerate() {
                let cov = (1.0 - f) * d.k[i] + f * d.k[i + 1];
                let varv = (1.0 - f) * (1.0 - f) * d.var[i]
                    + 2.0 * f * (1.0 - f) * d.x[i]
                    + f * f * d.var[i + 1];
                out[d.g0 + j] = if varu < MIN_VAR || varv < MIN_VAR {
                    f64::NAN
                } else {
                    cov / libm::sqrt(varu * varv)
                };
            }
        }
    }

    /// Recomputes every sliding sum from the stored history and compares it,
    /// bit for bit, with the running value; for the no-drift tests.
    pub fn sums_are_exact(&self) -> bool {
        let w = self.n;
        let n = self.h.n;
        let mut ok = true;
        for (ws, sig) in [(&self.wa, &self.h.a), (&self.wb, &self.h.b)] {
            let (mut s1, mut s2, mut s11) = (A::default(), A::default(), A::default());
            for k in 0..w {
                let i = n.wrapping_sub(k);
                let x = sig.at(i);
                s1 = s1 + x;
                s2 = s2 + x * x;
                s11 = s11 + x * sig.at(i.wrapping_sub(1));
            }
            ok &= s1 == ws.s1 && s2 == ws.s2 && s11 == ws.s11;
        }
        for (di, (u, v)) in [(&self.h.b, &self.h.a), (&self.h.a, &self.h.b)]
            .into_iter()
            .enumerate()
        {
            let d = &self.dirs[di];
            for (l, &lag) in d.lags.iter().enumerate() {
                let mut c = A::default();
                for k in 0..w {
                    let i = n.wrapping_sub(k);
                    c = c + u.at(i) * v.at(i.wrapping_sub(lag));
                }
                ok &= c == d.c[l];
            }
        }
        let mut c0 = A::default();
        for k in 0..w {
            let i = n.wrapping_sub(k);
            c0 = c0 + self.h.a.at(i) * self.h.b.at(i);
        }
        ok && c0 == self.c0
    }
}

#[inline(always)]
fn slide_lags<A: Acc>(d: &mut Direction<A>, un: A, uo: A, v: &Ring<A>, n: usize, old: usize) {
    for (c, &lag) in d.c.iter_mut().zip(&d.lags) {
        *c = *c + (un * v.at(n.wrapping_sub(lag)) - uo * v.at(old.wrapping_sub(lag)));
    }
}

#[inline(always)]
fn prepare_lags<A: Acc>(d: &mut Direction<A>, su: A, v: &WindowSums<A>, n: usize, na: A) {
    let per_lag = d.k.iter_mut().zip(d.var.iter_mut()).zip(d.x.iter_mut());
    for (((k, var), x), (&lag, &c)) in per_lag.zip(d.lags.iter().zip(&d.c)) {
        let j = n.wrapping_sub(lag);
        let w1 = v.h1.at(j);
        let w1n = v.h1.at(j.wrapping_sub(1));
        *k = A::det(na, c, su, w1);
        *var = A::det(na, v.h2.at(j), w1, w1);
        *x = A::det(na, v.h11.at(j), w1, w1n);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC: GridSpec = GridSpec {
        delta_phi_deg: 4.3,
        window_s: 0.14,
        of_min_dps: 10.0,
        of_max_dps: 1200.0,
        of_step_dps: 5.0,
    };

    fn grid(fe: f64) -> Grid {
        Grid::new(&SPEC, fe).unwrap()
    }

    #[test]
    fn grid_is_signed_constant_step() {
        let g = grid(1000.0);
        assert_eq!(g.n, 140);
        assert_eq!(g.per_sign, 239);
        assert_eq!(g.len(), 478);
        assert_eq!(g.of_dps[0], -1200.0);
        assert_eq!(g.of_dps[238], -10.0);
        assert_eq!(g.of_dps[239], 10.0);
        assert_eq!(g.of_dps[477], 1200.0);
        assert!((g.delay[239] - 430.0).abs() < 1e-9);
        assert!(g.is_edge(0) && g.is_edge(238) && g.is_edge(239) && g.is_edge(477));
        assert!(!g.is_edge(1) && !g.is_edge(300));
        assert_eq!(g.history, 140 + 431 + 1);
        assert!(g.history <= Grid::capacity_for(&SPEC, 1000.0));
        assert_eq!(grid(500.0).n, 70);
        assert_eq!(grid(250.0).n, 35);
    }

    /// A deterministic band-limited test pair with `b` = `a` delayed by
    /// `delay` samples (integer), quantised.
    fn pair(len: usize, delay: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let mut s = seed;
        let mut noise = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let total = len + delay;
        let mut raw = vec![0.0; total];
        let (mut y1, mut y2) = (0.0, 0.0);
        for r in raw.iter_mut() {
            // Two-pole smoothing: band-limited.
            y1 += 0.15 * (noise() - y1);
            y2 += 0.15 * (y1 - y2);
            *r = y2;
        }
        let a: Vec<f64> = raw[delay..].iter().map(|&x| quantise(x)).collect();
        let b: Vec<f64> = raw[..len].iter().map(|&x| quantise(x)).collect();
        (a, b)
    }

    #[test]
    fn running_equals_direct_on_a_delayed_pair() {
        let g = grid(1000.0);
        for (delay, sign) in [(43usize, 1.0), (10, -1.0)] {
            let (a, b) = pair(3000, delay, 7 + delay as u64);
            let (a, b) = if sign > 0.0 { (a, b) } else { (b, a) };
            let mut r = RunningXcorr::<f64>::new(g.history, g.len());
            r.configure(&g);
            let mut ri = RunningXcorr::<i64>::new(g.history, g.len());
            ri.configure(&g);
            let mut d = DirectXcorr::new(g.history);
            let mut rho_r = vec![0.0; g.len()];
            let mut rho_d = vec![0.0; g.len()];
            let mut hits = 0;
            for i in 0..a.len() {
                r.push(a[i], b[i]);
                ri.push(a[i], b[i]);
                d.push(a[i], b[i]);
                let hr = r.evaluate(&g, 0.99);
                // The i64 sums are the f64 ones; only the per-lag products round differently.
                match (hr, ri.evaluate(&g, 0.99)) {
                    (Ok(x), Ok(y)) => {
                        assert_eq!(x.g, y.g, "sample {i}");
                        assert!((x.rho - y.rho).abs() < 1e-12, "sample {i}");
                        assert!((x.rho_zero - y.rho_zero).abs() < 1e-12, "sample {i}");
                        assert_eq!(x.ambiguous, y.ambiguous, "sample {i}");
                    }
                    (x, y) => assert_eq!(x, y, "sample {i}"),
                }
                if i % 37 == 0 || hr.is_ok() && i % 5 == 0 {
                    let hd = d.evaluate(&g, 0.99);
                    match (hr, hd) {
                        (Ok(x), Ok(y)) => {
                            assert_eq!(x.g, y.g);
                            assert!((x.rho - y.rho).abs() < 1e-9);
                            assert!((x.rho_zero - y.rho_zero).abs() < 1e-9);
                            assert_eq!(x.ambiguous, y.ambiguous);
                            // A real delay: the peak stands far out of the zero-lag ρ, and
                            // the other direction does not fit.
                            assert!(!x.ambiguous);
                            assert!(x.stands_out(10.0), "{x:?}");
                            let of = 4.3 / (x.delay_samples * 1e-3);
                            assert!(
                                (of - sign * 4300.0 / delay as f64).abs()
                                    < 0.05 * 4300.0 / delay as f64,
                                "{of}"
                            );
                            hits += 1;
                        }
                        (Err(x), Err(y)) => assert_eq!(x, y),
                        other => panic!("sample {i}: {other:?}"),
                    }
                    if i >= g.history {
                        r.rho_grid(&mut rho_r);
                        d.rho_grid(&g, &mut rho_d);
                        for (x, y) in rho_r.iter().zip(&rho_d) {
                            assert!((x - y).abs() < 1e-9, "{x} vs {y}");
                        }
                    }
                }
            }
            assert!(hits > 20, "hits {hits}");
            assert!(r.sums_are_exact());
            assert!(ri.sums_are_exact());
        }
    }

    /// A hover's band-passed signals: two slow, nearly identical ramps (a wobble far slower
    /// than the window) with a little independent noise. Some delay may pass ρ_min, but it
    /// does not stand out of the zero-lag ρ: the peak-contrast test catches it.
    #[test]
    fn slow_ramps_give_no_distinct_peak() {
        let g = grid(1000.0);
        let mut r = RunningXcorr::<f64>::new(g.history, g.len());
        r.configure(&g);
        let mut d = DirectXcorr::new(g.history);
        let mut s = 99u64;
        let mut noise = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let (mut hits, mut flat_peaks) = (0, 0);
        for i in 0..3000 {
            // A 1.5 Hz wobble: over the 140 ms window, a ramp; pixel b 0.5 ms behind a.
            let w = |t: f64| 0.02 * libm::sin(2.0 * core::f64::consts::PI * 1.5 * t);
            let t = i as f64 * 1e-3;
            let a = quantise(w(t) + 2e-4 * noise());
            let b = quantise(w(t - 5e-4) + 2e-4 * noise());
            r.push(a, b);
            d.push(a, b);
            if let Ok(h) = r.evaluate(&g, 0.99) {
                hits += 1;
                let hd = d.evaluate(&g, 0.99).expect("direct agrees");
                assert!((h.rho_zero - hd.rho_zero).abs() < 1e-9);
                if !h.stands_out(3.0) || h.ambiguous {
                    flat_peaks += 1;
                }
            }
        }
        assert!(
            hits >= 10,
            "the trap must be there to be caught: {hits} hits"
        );
        assert_eq!(
            flat_peaks, hits,
            "every such hit is ambiguous or has no distinct peak"
        );
    }

    #[test]
    fn warmup_and_flat_signals_give_no_output() {
        let g = grid(250.0);
        let mut r = RunningXcorr::<f64>::new(g.history, g.len());
        r.configure(&g);
        r.push(1.0, 2.0);
        assert_eq!(r.evaluate(&g, 0.99), Err(Miss::Warmup));
        for _ in 0..g.history {
            r.push(5.0, 5.0);
        }
        assert_eq!(r.evaluate(&g, 0.99), Err(Miss::Flat));
        let mut d = DirectXcorr::new(g.history);
        for _ in 0..=g.history {
            d.push(5.0, 5.0);
        }
        assert_eq!(d.evaluate(&g, 0.99), Err(Miss::Flat));
    }
}
