//! The limits each scenario is held to, each with its source, and the per-scenario settings of the
//! comparison.
//!
//! The estimator and fusion constants the limits are built from (Tw, Δφ, the grid's slowest OF,
//! the low-pass corner, the lock length, the fusion window and age) are read from
//! [`EstimatorConfig::default`] and [`FusionConfig::default`]: `check` runs the bridge with its
//! defaults (it passes only `--method` and `--rate`), so these are the values the chain runs with.
//! Nothing here may come from our own output: a scenario that misses is a finding.

use totflow_core::{EstimatorConfig, FusionConfig};

use super::Mode;

/// Message rate asked of the bridge, Hz (passed as `--rate`; also its default).
pub(super) const RATE_HZ: f64 = 100.0;
/// Lowest |truth| for relative errors and the valid share, °/s (the paper's lowest OF, §4).
pub(super) const MIN_REL_DPS: f64 = 25.0;
/// An error above this share of |truth| is an outlier (issue 5).
pub(super) const OUTLIER_REL: f64 = 0.3;
/// The light issue's target for the flow to be valid again after a light step of up to ±3
/// decades, s (the pixels' adaptation τ). Reported, not enforced: not met yet (README, known
/// limits).
pub(super) const LIGHT_RECOVERY_TARGET_S: f64 = 0.5;
/// A change of the truth larger than this between two samples is a step, °/s.
pub(super) const JUMP_DPS: f64 = 10.0;
/// Shortest stream over which the wall-clock rate is measured, s: over a shorter one the
/// uncertainty of its two ends ([`SCHED_GRANULARITY_S`] each) is too large a share.
pub(super) const WALL_MIN_SPAN_S: f64 = 10.0;
/// How late a runnable reader may get the CPU on a busy 2-core machine, s: a 4 ms timer tick (HZ
/// = 250) or a few scheduler slices (EEVDF: 0.75 ms × (1 + log₂ 2) per competing task), rounded up
/// to 10 ms for a handful of runnable tasks per core. The wall-clock rate's tolerance is derived from
/// it (one at each end of the measured span).
pub(super) const SCHED_GRANULARITY_S: f64 = 0.010;

/// The estimator and fusion settings the bridge runs with (the core's defaults; see the module doc).
#[derive(Debug, Clone, Copy)]
pub(super) struct Chain {
    /// The estimator's.
    pub est: EstimatorConfig,
    /// The fusion's.
    pub fusion: FusionConfig,
}

impl Chain {
    /// What `totflow` runs when given only `--method` and `--rate`.
    pub fn bridge_defaults() -> Self {
        Chain {
            est: EstimatorConfig::default(),
            fusion: FusionConfig::default(),
        }
    }

    /// Time of travel Δt = Δφ / OF, s.
    pub fn travel_s(&self, of_dps: f64) -> f64 {
        self.est.delta_phi_deg / of_dps.abs().max(1e-9)
    }

    /// Cross-correlation window Tw, s (paper §3.2).
    pub fn tw_s(&self) -> f64 {
        self.est.xcorr.window_s
    }

    /// Group delay of the second-order Butterworth low-pass at low frequency, √2 / (2π·f_c), s
    /// (paper §3.1 band-pass; 7.5 ms at 30 Hz).
    pub fn lowpass_delay_s(&self) -> f64 {
        std::f64::consts::SQRT_2 / (2.0 * std::f64::consts::PI * self.est.lowpass_hz)
    }

    /// Time from the first sample to the first possible output, s: the cross-correlation needs a
    /// full history of Tw plus the longest delay of its grid (Δφ / its slowest OF: 4.3° / 10 °/s =
    /// 0.43 s) before it evaluates, after the sample clock has locked on its first intervals (README,
    /// pipeline 1 and 5).
    pub fn startup_s(&self, fe_hz: f64) -> f64 {
        self.tw_s()
            + self.est.delta_phi_deg / self.est.xcorr.of_min_dps
            + f64::from(self.est.lock_intervals) / fe_hz
    }

    /// The window around a step of the truth from `from_dps` to `to_dps` left out of the error
    /// statistics, s: Tw + 2 Δt + the fusion window, the time the cross-correlation window or a
    /// thresholding pair needs to see only the new speed (paper §3), Δt at the slower side floored
    /// at the paper's lowest OF.
    pub fn settling_s(&self, from_dps: f64, to_dps: f64) -> f64 {
        let slow = from_dps.abs().min(to_dps.abs()).max(MIN_REL_DPS);
        self.tw_s() + 2.0 * self.travel_s(slow) + self.fusion.window_s
    }
}

/// Limits a scenario must hold. `None`: not checked (the reason is in [`tolerances`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tolerances {
    /// Printed, never failing.
    pub informational: bool,
    /// Why it is informational.
    pub note: &'static str,
    /// Least share of valid (quality > 0) messages.
    pub min_valid: Option<f64>,
    /// Largest share of valid messages that read motion, > 2 °/s on either axis (for `still`:
    /// such a message is invented flow).
    pub max_valid: Option<f64>,
    /// Largest |bias| / mean |truth|.
    pub max_rel_bias: Option<f64>,
    /// Largest σ of the error, °/s.
    pub max_sigma_dps: Option<f64>,
    /// Largest CV (σ of error / |truth|).
    pub max_cv: Option<f64>,
    /// Least |truth| for the CV, °/s.
    pub cv_min_dps: f64,
    /// Largest share of outliers (> 30 % error).
    pub max_outliers: Option<f64>,
    /// Least share of valid messages with the truth's sign.
    pub min_sign: Option<f64>,
    /// Largest relative deviation of the achieved rate from the 100 Hz asked.
    pub max_rate_dev: f64,
    /// Largest interval between two messages, ms.
    pub max_gap_ms: f64,
    /// Largest latency, ms (checked when it could be measured).
    pub max_latency_ms: Option<f64>,
}

impl Tolerances {
    /// Largest relative deviation from the asked rate of the rate measured against the wall clock
    /// over `span_s` (real time): the rate contract plus the uncertainty of the span's two ends,
    /// one scheduling granularity each (`SCHED_GRANULARITY_S`).
    pub fn max_wall_rate_dev(&self, span_s: f64) -> f64 {
        self.max_rate_dev + 2.0 * SCHED_GRANULARITY_S / span_s.max(1e-9)
    }
}

/// What a scenario's tolerances may depend on.
#[derive(Debug, Clone, Copy)]
pub struct TolContext<'a> {
    /// Method.
    pub method: &'a str,
    /// Sampling rate, Hz.
    pub fe_hz: f64,
    /// Simulated duration, s.
    pub duration_s: f64,
    /// Fast or real time.
    pub mode: Mode,
    /// Irradiance steps (> ×3 between two samples) within the run.
    pub light_steps: usize,
    /// Adaptation time constant τ of the simulated pixels, s (paper §2: 0.5 s).
    pub pixel_tau_s: f64,
    /// The bridge's own account of its stalls (real time only; zero otherwise).
    pub stalls: BridgeStalls,
}

/// The bridge's own account of where its schedule fell a period or more behind (its summary's
/// `timing: stalls` line): how many, the longest, all of them, and how much of that its thread
/// spent runnable but waiting for a CPU (Linux schedstat).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BridgeStalls {
    /// How many.
    pub count: f64,
    /// The longest, ms late.
    pub longest_ms: f64,
    /// All of them, ms late.
    pub total_ms: f64,
    /// Of that, ms waiting for a CPU (0 when not measurable).
    pub cpu_wait_ms: f64,
    /// Over the same passes, ms its timed waits woke later than asked (the machine's: a CPU
    /// wait at the wake-up, or a virtual CPU the hypervisor stopped, which the CPU wait does
    /// not see; 0 from a bridge that does not report it).
    pub late_wake_ms: f64,
    /// Over the same passes, the most steal time one CPU had, ms (the hypervisor stopping a
    /// virtual CPU while the bridge ran on it, which neither of the others sees; 0 when not
    /// reported).
    pub stolen_ms: f64,
}

impl BridgeStalls {
    /// From the bridge's summary (any text holding its lines); zero without a stall line (a run
    /// without wall-clock timing) or with one that cannot be read.
    pub fn from_summary(summary: &str) -> BridgeStalls {
        let Some(l) = summary
            .lines()
            .find_map(|l| l.split_once("timing: stalls").map(|x| x.1))
        else {
            return BridgeStalls::default();
        };
        // "N (longest X ms, Y ms in all, Z ms of it waiting for a CPU, W ms woken late, S ms
        // stolen from a CPU by the hypervisor)"; a part may read "… not measurable".
        let num = |s: &str| s.split_whitespace().next()?.parse::<f64>().ok();
        let mut parts = l.trim().trim_end_matches(')').split([',', '(']);
        let Some(count) = parts.next().and_then(num) else {
            return BridgeStalls::default();
        };
        let mut st = BridgeStalls {
            count,
            ..BridgeStalls::default()
        };
        for p in parts {
            let p = p.trim();
            if let Some(v) = p.strip_prefix("longest").and_then(num) {
                st.longest_ms = v;
            } else if p.ends_with("in all") {
                st.total_ms = num(p).unwrap_or(0.0);
            } else if p.ends_with("waiting for a CPU") {
                st.cpu_wait_ms = num(p).unwrap_or(0.0);
            } else if p.ends_with("woken late") {
                st.late_wake_ms = num(p).unwrap_or(0.0);
            } else if p.ends_with("by the hypervisor") {
                st.stolen_ms = num(p).unwrap_or(0.0);
            }
        }
        st
    }

    /// Whether the stalls were the machine's: for most of them the bridge's thread was runnable
    /// but waiting for a CPU (descheduled), asleep in a timed wait that woke that much later
    /// than asked, or on a CPU the hypervisor stopped — not blocked in a call of its own, nor
    /// computing. The three may overlap (a late wake-up's CPU wait is in two, a stopped CPU's
    /// late wake-up too), so the largest stands for the machine's share.
    pub fn descheduled(&self) -> bool {
        self.total_ms > 0.0
            && self.cpu_wait_ms.max(self.late_wake_ms).max(self.stolen_ms) >= 0.5 * self.total_ms
    }

    /// The real-time budget: the longest gap a run may show, ms, and the slots at `hz` its stalls
    /// may skip. One stall of [`STALL_MS`] always; more when the bridge reports it was
    /// descheduled for longer ([`BridgeStalls::descheduled`]): that is the machine, measured by
    /// the bridge itself, not a fault of its schedule.
    pub fn budget(&self, hz: f64) -> (f64, f64) {
        let period_ms = 1e3 / hz;
        let (mut gap, mut slots) = (STALL_MS, (STALL_MS / period_ms - 1.0).max(0.0));
        if self.descheduled() {
            gap = gap.max(self.longest_ms + period_ms);
            slots = slots.max(self.total_ms / period_ms + self.count);
        }
        (gap, slots)
    }
}

/// The longest one stall may last in a real-time run, ms: a fifth of the 500 ms after which
/// ArduPilot zeroes the flow and marks the sensor unhealthy (`spec/mavlink.md`).
pub const STALL_MS: f64 = 100.0;

/// Physical upper bound on the latency for a scenario whose slowest relevant OF is `of_ref`:
/// - cross-correlation: a measurement covers the last Tw + Δt (paper §3.2); after a step it needs
///   that whole window of the new motion to pass ρ ≥ 0.99, so the bound is the full window (a ramp
///   lags by only half of it);
/// - thresholding: a pair is confirmed once its own gap Δt has elapsed after the second crossing
///   (README, pipeline 4): 2 Δt after the first;
/// - plus the low-pass group delay (7.5 ms), half the fusion window (20 ms), one message period
///   (OPTICAL_FLOW_RAD integrates the estimate held over the previous period), and in real time
///   20 ms of transport (PX4's default `EKF2_OF_DELAY`, what an autopilot assumes unconfigured).
fn latency_bound_ms(chain: &Chain, ctx: &TolContext, of_ref: f64) -> f64 {
    let dt = chain.travel_s(of_ref);
    let xcorr = chain.tw_s() + dt;
    let thr = 2.0 * dt;
    let est = match ctx.method {
        "threshold" => thr,
        "hybrid" => xcorr.max(thr),
        _ => xcorr,
    };
    let transport = if ctx.mode == Mode::Realtime {
        0.02
    } else {
        0.0
    };
    (est + chain.lowpass_delay_s() + chain.fusion.window_s / 2.0 + 1.0 / RATE_HZ + transport) * 1e3
}

/// Table 1 precision σ of the flight, °/s, by method and the nearest tabulated Fe. For xcorr at
/// 1 kHz the paper has no number (CPU overload), so the 500 Hz value is used; hybrid runs its
/// cross-correlation at ≥ 250 Hz (`hybrid_min_rate_hz`, README, Methods), so it gets the xcorr value
/// at that rate.
fn table1_sigma(chain: &Chain, method: &str, fe_hz: f64) -> f64 {
    let col = [1000.0, 500.0, 250.0, 100.0]
        .iter()
        .enumerate()
        .min_by(|a, b| (a.1 - fe_hz).abs().total_cmp(&(b.1 - fe_hz).abs()))
        .map_or(0, |(i, _)| i);
    match method {
        "threshold" => [43.0, 44.0, 49.0, 47.0][col],
        "hybrid" => table1_sigma(chain, "xcorr", chain.est.xcorr.hybrid_min_rate_hz),
        _ => [16.0, 16.0, 17.0, 20.0][col],
    }
}

/// The rate and gap limits of a run (see [`tolerances`]): in max mode 1 % and one period; in real
/// time the gap may reach 100 ms once (a bridge descheduled that long skips the slots it missed,
/// it does not burst them), so the rate on the wire may also fall short by that stall's missing
/// messages over the run: 1 % + (100 ms − one period) / duration.
fn rate_and_gap_limits(ctx: &TolContext) -> (f64, f64) {
    const PERIOD_MS: f64 = 1000.0 / RATE_HZ;
    if ctx.mode == Mode::Max {
        (0.01, PERIOD_MS + 0.5)
    } else {
        let (gap_ms, slots) = ctx.stalls.budget(RATE_HZ);
        (
            0.01 + slots * PERIOD_MS / (1000.0 * ctx.duration_s.max(1.0)),
            gap_ms,
        )
    }
}

/// The tolerance table: one entry per scenario, each limit with its source. None of these numbers
/// comes from our own output.
///
/// Common to all (unless the entry says otherwise):
/// - rate within 1 % of the 100 Hz asked: the contract says the rate is the rate asked for, steady
///   (`spec/cli.md`); in max mode nothing can even be late; in real time, plus the messages one
///   allowed stall skips (`rate_and_gap_limits`). The rate and the gaps are taken from
///   the messages' own `time_usec` (what is on the wire), in both modes; in real time the rate
///   against the wall clock is checked too, over ≥ 10 s ([`Tolerances::max_wall_rate_dev`]);
/// - gaps: fast mode ≤ 10.5 ms (one period: in max mode the schedule follows sample time and missed
///   slots cannot happen); real time ≤ 100 ms ([`STALL_MS`]), or longer where the bridge reports
///   it was descheduled that long ([`BridgeStalls::budget`]);
/// - relative bias ≤ 5 %: §4.2 / Fig. 6 say μ is "very close to the ground truth" for both methods;
///   we read that as well inside the 10 % precision mark, i.e. half of it;
/// - a wrong sign at |truth| ≥ 25 °/s is an error > 100 %, so it is an outlier: the sign share must
///   be at least 1 − the outlier budget unless an entry derives its own.
/// - cross-correlation on the bench: CV < 0.1 (Fig. 6b, §4.2, §6) except at 25 °/s; with CV 0.1 a
///   30 % error is 3σ (0.3 % of a Gaussian); the outlier budget is 5 % to leave room for the
///   non-Gaussian tail at the lowest speeds where the paper's CV rises (Fig. 6b, 25 °/s).
pub fn tolerances(name: &str, ctx: &TolContext) -> Tolerances {
    let chain = Chain::bridge_defaults();
    let dur = ctx.duration_s.max(1e-3);
    let threshold = ctx.method == "threshold";
    let (max_rate_dev, max_gap_ms) = rate_and_gap_limits(ctx);
    let mut t = Tolerances {
        cv_min_dps: MIN_REL_DPS,
        max_rate_dev,
        max_gap_ms,
        max_rel_bias: Some(0.05),
        ..Tolerances::default()
    };
    // Bench defaults by method (see above); thresholding: the paper gives only CV > 0.1 (Fig. 6a)
    // and σ = 43 °/s in flight (Table 1) — so on the bench we hold it to the flight σ, which the
    // bench (no vibration, steady light) should not exceed, and no CV or outlier limit (with σ 43
    // at 72–150 °/s a 30 % error is within 1σ: the paper's own numbers predict many "outliers").
    let bench = |t: &mut Tolerances, outliers: f64| {
        if threshold {
            t.max_sigma_dps = Some(table1_sigma(&chain, "threshold", ctx.fe_hz));
        } else {
            t.max_cv = Some(0.1);
            t.max_outliers = Some(outliers);
            t.min_sign = Some(1.0 - outliers);
        }
    };
    match name {
        "paper-sine" => {
            // Fig. 5: 25…175 °/s at five irradiances. Informational: the run includes the
            // 6e-7 W·cm⁻² level where the paper says both methods are strongly deteriorated
            // (§4.2) and the sensor no longer delivers visual signals (§6, limit ≈ 1e-6). The
            // limits below are those the four brighter levels should hold; they are printed as
            // what the paper leads one to expect, not enforced.
            t.informational = true;
            t.note = "includes 6e-7 W/cm², where the paper says the sensor stops working";
            bench(&mut t, 0.05);
            // One level of five (the darkest) may give nothing.
            t.min_valid = Some(0.8);
            t.max_latency_ms = Some(latency_bound_ms(&chain, ctx, 25.0));
        }
        "paper-steps" => {
            // Fig. 6: CV < 0.1 (xcorr) at every step but 25 °/s, where both methods "strongly lack
            // precision" (§6) and ρ ≥ 0.99 may not be reached (§4.2): the 25 °/s step (the first
            // 2 s, which also hold the start-up) may be invalid or all outliers.
            let lost = 2.0_f64.max(chain.startup_s(ctx.fe_hz)) / dur;
            bench(&mut t, 0.05 + 2.0 / dur);
            t.cv_min_dps = 50.0;
            t.min_valid = Some((1.0 - lost).max(0.0));
            t.max_latency_ms = Some(latency_bound_ms(&chain, ctx, 25.0));
        }
        "paper-flight" => {
            // §5.2 / Table 1: σ = 16 °/s (xcorr, 500 Hz; 17 at 250, 20 at 100) and 43 °/s
            // (thresholding, 1 kHz; 44, 49, 47), per LMS measurement over the forward phases; our
            // fused output should be no worse than one LMS.
            let sigma = table1_sigma(&chain, ctx.method, ctx.fe_hz);
            t.max_sigma_dps = Some(sigma);
            // Outliers: with Gaussian errors of that σ at the arc's 72 °/s (0.5 m/s at 0.4 m), a
            // 30 % (21.6 °/s) error is exceeded with probability 2·(1 − Φ(21.6/σ)): 18 % for
            // σ = 16. For thresholding (σ 43: 62 %) the check says nothing: not checked.
            if !threshold {
                t.max_outliers = Some(2.0 * (1.0 - phi(21.6 / sigma)));
            }
            // A wrong sign at the 25 °/s floor needs an error beyond 25 °/s, one-sided:
            // 1 − Φ(25/σ) (6 % for σ 16, 28 % for σ 43); far less at the arc's 72 °/s.
            t.min_sign = Some(phi(25.0 / sigma));
            // Thresholding gave "a virtually uninterrupted stream" (§5.2): 95 %; xcorr
            // "occasionally gave rise to measurement gaps" (§5.2): we allow 10 %.
            t.min_valid = Some(if threshold { 0.95 } else { 0.9 });
            // The slowest forward OF is the arc's 72 °/s (§5.2: 72…215 °/s).
            t.max_latency_ms = Some(latency_bound_ms(&chain, ctx, 72.0));
        }
        "light-step" | "light-steps-50" | "light-steps-200" | "light-steps-800" => {
            // Constant 100 °/s under ±2…3-decade light steps: the pixels adapt with τ (0.5 s, §2):
            // each step may cost up to τ of valid output, and one cross-correlation window Tw
            // of disturbed signal may give outliers.
            let steps = ctx.light_steps as f64;
            t.min_valid =
                Some((1.0 - (chain.startup_s(ctx.fe_hz) + steps * ctx.pixel_tau_s) / dur).max(0.0));
            bench(&mut t, 0.003 + steps * chain.tw_s() / dur);
            // Constant truth: no latency to measure.
        }
        "constant" => {
            // 100 °/s at the paper-steps irradiance: Fig. 6b's CV < 0.1 (the bench's 5 %
            // outliers); only the start-up and the fusion's first window may be invalid.
            // Constant truth: no latency.
            t.min_valid =
                Some((1.0 - (chain.startup_s(ctx.fe_hz) + chain.fusion.window_s) / dur).max(0.0));
            bench(&mut t, 0.05);
        }
        "flicker-100" | "flicker-120" | "flicker-100-10" | "flicker-120-10" => {
            // `constant` under 30 % (10 %) mains flicker: the same bench limits (Fig. 6b's
            // CV < 0.1, 5 % outliers — a flicker-locked value, e.g. ±215/±430 °/s at 100 Hz,
            // would be an outlier) and valid share (the band-pass takes 100/120 Hz out).
            t.min_valid =
                Some((1.0 - (chain.startup_s(ctx.fe_hz) + chain.fusion.window_s) / dur).max(0.0));
            bench(&mut t, 0.05);
            // And no bias: what the 30 Hz low-pass leaves of 100/120 Hz is periodic and pulls
            // every cross-correlation peak towards a multiple of its period (+4.9 °/s at 100 °/s
            // under 30 % at 100 Hz before the mains notches, `EstimatorConfig::mains_notch_q`;
            // 0.0 with them), so the clean scenario's 1 %, not the paper's 5 %.
            t.max_rel_bias = Some(0.01);
        }
        "flicker-pwm" | "flicker-pwm-10" => {
            // The same under an LED's PWM aliased to 5 Hz, inside the band: the start-up is
            // lengthened by the memory of the front end's common-mode statistics, which must
            // see the swing before they can tell it from motion (`COMMON_MODE_MEMORY_S`).
            t.min_valid = Some(
                (1.0 - (chain.startup_s(ctx.fe_hz)
                    + chain.fusion.window_s
                    + totflow_core::estimator::COMMON_MODE_MEMORY_S)
                    / dur)
                    .max(0.0),
            );
            bench(&mut t, 0.05);
        }
        "dusk" => {
            // 100 °/s while the light falls 4 decades to 1e-6 W/cm² and comes back (log-linear,
            // 3.5 s per decade). The issue: quality falls to 0 near the floor and comes back,
            // never a valid wrong value — outliers (> 30 %) ≤ 1 % of the valid messages and the
            // bench CV < 0.1 on them. Valid: at least the time the light is above 1e-5 W/cm²
            // (light-step's lowest level, where the chain is known to work): 36 s less 3.5 s
            // down, the 4 s at the floor and 3.5 s up, less the start-up.
            bench(&mut t, 0.01);
            t.min_valid =
                Some((1.0 - (11.0 + chain.startup_s(ctx.fe_hz)) / dur.max(11.0)).max(0.0));
        }
        "shadow-sweep" | "shadow-still" => {
            // `constant` under shadows (7× darker, soft) that move over the floor or stand still
            // on it or in the image. The issue: spurious valid messages (|error| > 30 %) ≤ 2 %,
            // the bench CV < 0.1 on the valid ones. Valid as `constant`, less one
            // pixel-adaptation τ for each time the vehicle's own shadow (`shadow-still`, fixed
            // in the image over half the retina) appears or goes: a 7× step for half the pixels,
            // like a light step. Shadows that sweep over the retina get no allowance: what they
            // cost is measured against `constant`'s share (each pixel's light changes over its
            // penumbra's crossing, 30–270 ms, not as one step of the whole array).
            let steps = if name == "shadow-still" { 2.0 } else { 0.0 };
            t.min_valid = Some(
                (1.0 - (chain.startup_s(ctx.fe_hz)
                    + chain.fusion.window_s
                    + steps * ctx.pixel_tau_s)
                    / dur)
                    .max(0.0),
            );
            bench(&mut t, 0.02);
        }
        "reverse" => {
            // ±150 °/s with a ramp through zero and an instant flip: a bench scenario at the
            // paper-steps irradiance (7e-4 W·cm⁻²), so Fig. 6b's CV < 0.1 applies. Valid: the
            // start-up and the passage of the ramp through 25 ≤ |OF| < 50 °/s (0.33 s at
            // 150 °/s², the speeds where the paper's CV rises) may be invalid.
            let lost = (chain.startup_s(ctx.fe_hz) + 50.0 / 150.0) / dur;
            t.min_valid = Some((1.0 - lost).max(0.0));
            bench(&mut t, 0.05);
            t.max_latency_ms = Some(latency_bound_ms(&chain, ctx, 150.0));
        }
        "accel" => {
            // Ramps at 300…1000 °/s², above the 260 °/s² beyond which the paper saw brief
            // cross-correlation gaps at Fe = 250 Hz (§6, Fig. 10b1): if every one of the 3.1 s of
            // such ramps were a gap, 71 % would still be valid (less the start-up).
            let fast_ramps = 3.1_f64.min(dur);
            t.min_valid = Some((1.0 - (fast_ramps + chain.startup_s(ctx.fe_hz)) / dur).max(0.0));
            bench(&mut t, 0.05);
            t.max_latency_ms = Some(latency_bound_ms(&chain, ctx, 100.0));
        }
        "still" => {
            // No motion, flickering light: physics gives no time of travel at all, and the slow
            // method (raw pixels, hover) must read ≈ 0 with a quality > 0 — the issue's hover
            // target, valid ≥ 90 %. What must not appear is motion: we allow at most one spurious
            // measurement's worth of valid messages reading > 2 °/s — the fusion holds an
            // estimate `max_age_s` (0.25 s, README, fusion ageing) — that much of the run.
            t.max_valid = Some(chain.fusion.max_age_s / dur);
            t.min_valid = Some(0.9);
            t.max_rel_bias = None;
        }
        _ => {
            t.informational = true;
            t.note = "no tolerances declared for this scenario";
        }
    }
    t
}

/// Limits of a rig (two-axis) scenario, compared on both axes of OPTICAL_FLOW and
/// OPTICAL_FLOW_RAD (definitions of the statistics in `rig_stats.rs`). `None`: not checked.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RigTolerances {
    /// Printed, never failing.
    pub informational: bool,
    /// Why it is informational.
    pub note: &'static str,
    /// Least valid share over the messages with |flow| ≥ 25 °/s.
    pub min_valid: Option<f64>,
    /// Least valid share over all messages.
    pub min_valid_all: Option<f64>,
    /// Largest valid share over all messages (nothing can be measured).
    pub max_valid_all: Option<f64>,
    /// Largest median, on each axis, of |error| / |flow| (raw, |flow| ≥ 25 °/s).
    pub max_axis_rel_err: Option<f64>,
    /// Largest median direction error of the 2-D vector, degrees (raw, |flow| ≥ 25 °/s).
    pub max_dir_err_deg: Option<f64>,
    /// Largest median |error vector|, °/s (all valid messages).
    pub max_err_median_dps: Option<f64>,
    /// Largest relative deviation of the achieved rate from the 100 Hz asked.
    pub max_rate_dev: f64,
    /// Largest interval between two messages, ms.
    pub max_gap_ms: f64,
    /// The issue's latency target at |flow| ≥ 100 °/s, ms: reported, informational for now.
    pub latency_target_ms: f64,
}

/// The rig (two-axis) tolerance table, keyed by the check's scenario name. The targets are the
/// two-axis issue's (quoted below, not derived from our output and not loosened); the rate and gap
/// limits are the one-axis ones ([`tolerances`]: the contract's steady 100 Hz, one period of gap in
/// fast mode).
///
/// - `square`, `circle`, `diagonal` (two retinas, `0,90`), issue: "per-axis median |error| ≤ 5 % of
///   |flow| where |flow| ≥ 25 °/s" — raw, no lag correction: the autopilot fuses the message when
///   it arrives, and a delay it is not told about is an error it sees; "direction error median
///   ≤ 3°"; "valid ≥ 95 %" where |flow| ≥ 25 °/s;
/// - `hover`, issue: "|error| ≤ 2 °/s median, valid ≥ 90 % of messages" (the slow method's regime:
///   ≤ 4.5 °/s of drift and a few °/s of wobble, nothing for time of travel to time);
/// - `hover-blank` (featureless floor) and `hover-dark` (1e-6 W·cm⁻², where the paper's sensor no
///   longer delivers visual signals, §6), issue: "valid ≤ 2 %": nothing can be measured, and a valid
///   message would be invented flow;
/// - `hex-*` (one retina, yaw 0, diagonal LMSs): informational — the issue calls the one-retina
///   two-axis method a stretch goal. The limits of the two-retina counterpart are printed and
///   measured as what the goal is, not enforced;
/// - latency, issue: "≤ 40 ms at |flow| ≥ 100 °/s" — informational for now (reported per axis; the
///   rig flights stay below 100 °/s, so it is measured only where a run reaches that speed).
pub fn rig_tolerances(name: &str, ctx: &TolContext) -> RigTolerances {
    let (max_rate_dev, max_gap_ms) = rate_and_gap_limits(ctx);
    let mut t = RigTolerances {
        max_rate_dev,
        max_gap_ms,
        latency_target_ms: 40.0,
        ..RigTolerances::default()
    };
    let flight = |t: &mut RigTolerances| {
        t.max_axis_rel_err = Some(0.05);
        t.max_dir_err_deg = Some(3.0);
        t.min_valid = Some(0.95);
    };
    let hover = |t: &mut RigTolerances| {
        t.max_err_median_dps = Some(2.0);
        t.min_valid_all = Some(0.9);
    };
    match name {
        "square" | "circle" | "diagonal" | "dash" => flight(&mut t),
        "hover" | "hover-3m" | "hover-steady" | "hover-3m-steady" => hover(&mut t),
        "hover-blank" | "hover-dark" => t.max_valid_all = Some(0.02),
        "hex-square" | "hex-circle" | "hex-diagonal" => {
            flight(&mut t);
            t.informational = true;
            t.note = "one retina for both axes: a stretch goal (the issue), measured, not enforced";
        }
        "hex-hover" => {
            hover(&mut t);
            t.informational = true;
            t.note = "one retina for both axes: a stretch goal (the issue), measured, not enforced";
        }
        _ => {
            t.informational = true;
            t.note = "no tolerances declared for this scenario";
        }
    }
    t
}

/// Standard normal CDF (Abramowitz–Stegun 7.1.26 erf, |error| < 1.5e-7).
pub(super) fn phi(z: f64) -> f64 {
    let x = z.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x);
    let y = 1.0
        - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736) * t
            + 0.254_829_592)
            * t
            * (-x * x).exp();
    let erf = if z >= 0.0 { y } else { -y };
    0.5 * (1.0 + erf)
}

/// Per-scenario settings of the comparison (not tolerances).
pub(super) struct Spec {
    /// Phases left out (the paper's gray zones).
    pub excluded_phases: &'static [&'static str],
    /// Also send and check UDP in real time.
    pub udp: bool,
}

pub(super) fn spec(name: &str) -> Spec {
    match name {
        // §5.2, Fig. 9: statistics over the forward movement, the pure-yaw hovers excluded.
        "paper-flight" => Spec {
            excluded_phases: &["hover-yaw"],
            udp: false,
        },
        "reverse" => Spec {
            excluded_phases: &[],
            udp: true,
        },
        _ => Spec {
            excluded_phases: &[],
            udp: false,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bridges_stall_line_is_read_and_judged() {
        // A stall the hypervisor took: asleep, woken 95 ms late, hardly any CPU wait.
        let vm = BridgeStalls::from_summary(
            "  timing: stalls              3 (longest 93.1 ms, 278.7 ms in all, 0.6 ms of it \
             waiting for a CPU, 270.2 ms woken late)",
        );
        assert_eq!(
            (
                vm.count,
                vm.longest_ms,
                vm.total_ms,
                vm.cpu_wait_ms,
                vm.late_wake_ms
            ),
            (3.0, 93.1, 278.7, 0.6, 270.2)
        );
        assert!(vm.descheduled());
        assert_eq!(vm.budget(100.0), (103.1, 278.7 / 10.0 + 3.0));
        // Neither waiting nor asleep nor stopped: blocked in a call of its own (or computing) —
        // its fault.
        let own = BridgeStalls::from_summary(
            "timing: stalls 1 (longest 93.1 ms, 93.1 ms in all, 0.6 ms of it waiting for a CPU, \
             0.0 ms woken late, 0.0 ms stolen from a CPU by the hypervisor)",
        );
        assert!(!own.descheduled());
        assert_eq!(own.budget(100.0), (STALL_MS, STALL_MS / 10.0 - 1.0));
        // The CPU wait not measurable, an older bridge's line, none at all.
        let nm = BridgeStalls::from_summary(
            "timing: stalls 2 (longest 50.0 ms, 60.0 ms in all, CPU wait not measurable, \
             40.0 ms woken late)",
        );
        assert_eq!((nm.cpu_wait_ms, nm.late_wake_ms), (0.0, 40.0));
        assert!(nm.descheduled());
        // Stopped by the hypervisor while it ran: the steal says so.
        let st = BridgeStalls::from_summary(
            "timing: stalls 1 (longest 153.3 ms, 153.3 ms in all, 56.0 ms of it waiting for a \
             CPU, 0.0 ms woken late, 100.0 ms stolen from a CPU by the hypervisor)",
        );
        assert_eq!(
            (st.cpu_wait_ms, st.late_wake_ms, st.stolen_ms),
            (56.0, 0.0, 100.0)
        );
        assert!(st.descheduled());
        let old = BridgeStalls::from_summary(
            "timing: stalls 2 (longest 50.0 ms, 60.0 ms in all, 45.0 ms of it waiting for a CPU)",
        );
        assert_eq!((old.cpu_wait_ms, old.late_wake_ms), (45.0, 0.0));
        assert!(old.descheduled());
        assert_eq!(BridgeStalls::from_summary("timing: stalls 0").count, 0.0);
        assert_eq!(BridgeStalls::from_summary("no such line").total_ms, 0.0);
    }

    #[test]
    fn phi_matches_known_values() {
        assert!((phi(0.0) - 0.5).abs() < 1e-7);
        assert!((phi(1.96) - 0.975).abs() < 1e-4);
        assert!((phi(-1.0) - 0.158_655).abs() < 1e-5);
    }

    #[test]
    fn the_chain_constants_are_the_papers() {
        // The limits are derived from these; a change of a core default must be a conscious one.
        let c = Chain::bridge_defaults();
        assert_eq!(c.tw_s(), 0.14);
        assert_eq!(c.est.delta_phi_deg, 4.3);
        assert!((c.lowpass_delay_s() - 0.0075).abs() < 1e-4);
        assert!((c.startup_s(1000.0) - (0.14 + 0.43 + 0.016)).abs() < 1e-12);
        assert_eq!(table1_sigma(&c, "hybrid", 1000.0), 17.0);
        assert_eq!(table1_sigma(&c, "xcorr", 1000.0), 16.0);
        assert_eq!(table1_sigma(&c, "threshold", 240.0), 49.0);
    }

    #[test]
    fn the_rig_targets_are_the_issues_and_hex_is_informational() {
        let ctx = TolContext {
            method: "xcorr",
            fe_hz: 1000.0,
            duration_s: 25.0,
            mode: Mode::Max,
            light_steps: 0,
            pixel_tau_s: 0.5,
            stalls: Default::default(),
        };
        let sq = rig_tolerances("square", &ctx);
        assert_eq!(sq.max_axis_rel_err, Some(0.05));
        assert_eq!(sq.max_dir_err_deg, Some(3.0));
        assert_eq!(sq.min_valid, Some(0.95));
        assert!(!sq.informational);
        let h = rig_tolerances("hover", &ctx);
        assert_eq!(
            (h.max_err_median_dps, h.min_valid_all),
            (Some(2.0), Some(0.9))
        );
        for n in ["hover-blank", "hover-dark"] {
            assert_eq!(rig_tolerances(n, &ctx).max_valid_all, Some(0.02));
        }
        let hx = rig_tolerances("hex-square", &ctx);
        assert!(hx.informational && hx.max_dir_err_deg == Some(3.0));
        assert!(rig_tolerances("hex-hover", &ctx).informational);
        assert_eq!(sq.latency_target_ms, 40.0);
    }

    #[test]
    fn the_wall_clock_tolerance_shrinks_with_the_span() {
        let t = Tolerances {
            max_rate_dev: 0.01,
            ..Tolerances::default()
        };
        assert!((t.max_wall_rate_dev(10.0) - 0.012).abs() < 1e-12);
        assert!(t.max_wall_rate_dev(100.0) < t.max_wall_rate_dev(10.0));
    }
}
