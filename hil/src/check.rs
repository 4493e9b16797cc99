//! `totflow-hil check`: run the real chain for a scenario and compare the decoded MAVLink stream with
//! the simulator's truth.
//!
//! Two modes, both with `totflow` as a separate process:
//! - **fast** (`--speed max`): the scenario is simulated into a replay file, `totflow --source
//!   replay:FILE --speed max --out file:OUT` runs it as fast as it can, and the raw MAVLink bytes it
//!   wrote are decoded. Message `time_usec` is then sample time, so each message is compared with the
//!   truth at its own timestamp. A live board cannot go faster than real time, which is why this mode
//!   uses a replay file and not the board;
//! - **realtime** (`--speed realtime`): `totflow --source pty --out pty` (plus `--out
//!   udpout:127.0.0.1:PORT` for the scenario that asks for it), the virtual board
//!   ([`crate::board`]) streams the scenario in real time into the bridge's source pty from this
//!   process, and the bridge's output pty (and UDP socket) is read in threads, each chunk stamped on
//!   arrival. `time_usec` is the bridge's host clock there, so messages are placed on the truth's
//!   time axis by **arrival time** relative to the instant the board started streaming (the board
//!   sends sample `t` at that instant + `t`).
//!
//! **Latency** (both modes) is the lag `L` in 0…500 ms (1 ms steps) that minimises the mean absolute
//! error between the decoded flow at `t` and the truth at `t − L`, over the valid messages. In fast
//! mode that is the estimator's intrinsic delay (the cross-correlation window covers the last
//! Tw + Δt); in realtime it also holds the transport and scheduling (board → pty → bridge → pty →
//! us). It is only reported when the truth varies (≥ 20 °/s range) over the compared messages. The
//! error statistics compare with the truth lagged by `L` (the delay an autopilot would configure as
//! `EK3_FLOW_DELAY` / `EKF2_OF_DELAY`); the raw bias (lag 0) is reported too.
//!
//! Truth → message: the retina OF (°/s, positive when p0 sees a contrast before p1) gives, with the
//! default mounting, `flow_rate_y = −OF·π/180` and `flow_rate_x = 0` (README, "Signs"). For
//! OPTICAL_FLOW_RAD the rate is `integrated_y / integration_time`, placed at the middle of its
//! integration interval.
//!
//! What is compared (see [`tolerances`] for the limits and their sources):
//! - phases the paper excludes (the hover-yaw zones of `paper-flight`, §5.2 / Fig. 9) are left out
//!   of everything but the rate and gap counts;
//! - quality 0 messages count in the valid share only; the valid share is taken over the messages
//!   whose truth is at least 25 °/s (the paper's lowest OF), or over all messages when the truth
//!   never gets there (`still`);
//! - relative errors (CV, outliers > 30 %, sign) use |truth| ≥ 25 °/s;
//! - after a jump of the true OF (a step), the window `Tw + 2·Δt + fusion window` around it (the
//!   time the cross-correlation window or a thresholding pair needs to see only the new speed,
//!   paper §3) is left out of the error statistics, as the paper's per-step statistics (Fig. 6) are
//!   of steady steps; it stays in the latency search, where it is the signal.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::fs::File;
use std::io::{self, BufRead, BufReader, BufWriter, Read, Write};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

use mavlink::MavlinkVersion;
use mavlink::dialects::common::MavMessage;

use crate::board::{self, Board, BoardError, BoardFaults, BoardPort};
use crate::replay::ReplayWriter;
use crate::scenario::{SCENARIOS, Scenario, SimOptions};
use crate::sim::SimError;

/// Cross-correlation window Tw, s (paper §3.2).
const TW_S: f64 = 0.14;
/// Inter-pixel angle Δφ, degrees (paper §2).
const DELTA_PHI_DEG: f64 = 4.3;
/// The fusion's measurement window, s (README, "Fusion and quality").
const FUSION_WINDOW_S: f64 = 0.04;
/// The fusion holds an estimate this long after its newest measurement, s.
const FUSION_MAX_AGE_S: f64 = 0.25;
/// Message rate asked of the bridge, Hz (its default).
const RATE_HZ: f64 = 100.0;
/// Lowest |truth| for relative errors and the valid share, °/s (the paper's lowest OF, §4).
const MIN_REL_DPS: f64 = 25.0;
/// An error above this share of |truth| is an outlier (issue 5).
const OUTLIER_REL: f64 = 0.3;
/// Longest lag searched, s.
const MAX_LAG_S: f64 = 0.5;
/// Lag search step, s.
const LAG_STEP_S: f64 = 0.001;
/// A change of the truth larger than this between two samples is a step, °/s.
const JUMP_DPS: f64 = 10.0;

/// Errors of a check run.
#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    /// Scenario or simulation problem.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// File or process I/O.
    #[error("{what}: {source}")]
    Io {
        /// What we were doing.
        what: String,
        /// The error.
        source: io::Error,
    },
    /// The bridge did not behave (did not start, print its ports, or exit).
    #[error("totflow ({bin}): {why}")]
    Bridge {
        /// The binary.
        bin: String,
        /// What went wrong.
        why: String,
    },
    /// The virtual board failed.
    #[error(transparent)]
    Board(#[from] BoardError),
    /// Opening the bridge's output port failed.
    #[error("opening {path}: {source}")]
    Serial {
        /// Port.
        path: String,
        /// Error.
        source: serialport::Error,
    },
    /// A bad option.
    #[error("{0}")]
    Usage(String),
}

fn io_err(what: impl Into<String>) -> impl FnOnce(io::Error) -> CheckError {
    let what = what.into();
    move |source| CheckError::Io { what, source }
}

/// Fast (replay at `--speed max`) or real time (board → pty).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Replay file, as fast as possible.
    Max,
    /// The virtual board in real time.
    Realtime,
}

impl Mode {
    /// `max` or `realtime`.
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "max" => Some(Mode::Max),
            "realtime" => Some(Mode::Realtime),
            _ => None,
        }
    }
    fn as_str(self) -> &'static str {
        match self {
            Mode::Max => "max",
            Mode::Realtime => "realtime",
        }
    }
}

/// What to check.
#[derive(Debug, Clone)]
pub struct CheckOptions {
    /// Scenarios to run.
    pub scenarios: Vec<&'static Scenario>,
    /// `threshold`, `xcorr` or `hybrid` (passed to `totflow --method`).
    pub method: String,
    /// Sampling rate, Hz (default: each scenario's).
    pub fe_hz: Option<f64>,
    /// Shorten (or lengthen) every scenario to this many seconds.
    pub duration_s: Option<f64>,
    /// Seed of the simulation.
    pub seed: u64,
    /// Fast or real time.
    pub mode: Mode,
    /// Write CSV reports here.
    pub report_dir: Option<PathBuf>,
    /// The `totflow` binary.
    pub totflow_bin: PathBuf,
}

impl CheckOptions {
    /// Scenario list from `NAME` or `all`.
    pub fn scenarios_from(name: &str) -> Result<Vec<&'static Scenario>, CheckError> {
        if name == "all" {
            Ok(SCENARIOS.iter().collect())
        } else {
            name.split(',')
                .map(|n| Scenario::by_name(n.trim()).map_err(CheckError::from))
                .collect()
        }
    }

    /// `$TOTFLOW_BIN`, else `totflow` next to the running executable.
    pub fn default_totflow_bin() -> Result<PathBuf, CheckError> {
        if let Some(p) = std::env::var_os("TOTFLOW_BIN") {
            return Ok(PathBuf::from(p));
        }
        let exe = std::env::current_exe().map_err(io_err("finding the running executable"))?;
        Ok(exe.with_file_name(format!("totflow{}", std::env::consts::EXE_SUFFIX)))
    }
}

// ---------------------------------------------------------------------------------------------
// Tolerances
// ---------------------------------------------------------------------------------------------

/// Limits a scenario must hold. `None`: not checked (the reason is in [`tolerances`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tolerances {
    /// Printed, never failing.
    pub informational: bool,
    /// Why it is informational.
    pub note: &'static str,
    /// Least share of valid (quality > 0) messages.
    pub min_valid: Option<f64>,
    /// Largest share of valid messages (for `still`: a valid message there is invented flow).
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
}

/// Time of travel Δt = Δφ / OF, s.
fn travel_s(of_dps: f64) -> f64 {
    DELTA_PHI_DEG / of_dps.abs().max(1e-9)
}

/// Group delay of the 30 Hz second-order Butterworth low-pass at low frequency, √2 / (2π·30 Hz), s
/// (paper §3.1 band-pass).
const LOWPASS_DELAY_S: f64 = std::f64::consts::SQRT_2 / (2.0 * std::f64::consts::PI * 30.0);
/// Slowest OF of the cross-correlation grid, °/s (README, estimator configuration).
const XCORR_OF_MIN_DPS: f64 = 10.0;

/// Time from the first sample to the first possible output, s: the cross-correlation needs a
/// full history of Tw plus the longest delay of its grid (Δφ / 10 °/s = 0.43 s) before it
/// evaluates, after the sample clock has locked on 16 intervals (README, pipeline 1 and 5).
fn startup_s(fe_hz: f64) -> f64 {
    TW_S + DELTA_PHI_DEG / XCORR_OF_MIN_DPS + 16.0 / fe_hz
}

/// Physical upper bound on the latency for a scenario whose slowest relevant OF is `of_ref`:
/// - cross-correlation: a measurement covers the last Tw + Δt (paper §3.2); after a step it needs
///   that whole window of the new motion to pass ρ ≥ 0.99, so the bound is the full window (a ramp
///   lags by only half of it);
/// - thresholding: a pair is confirmed once its own gap Δt has elapsed after the second crossing
///   (README, pipeline 4): 2 Δt after the first;
/// - plus the low-pass group delay (7.5 ms), half the fusion window (20 ms), one message period
///   (OPTICAL_FLOW_RAD integrates the estimate held over the previous period), and in real time
///   20 ms of transport (PX4's default `EKF2_OF_DELAY`, what an autopilot assumes unconfigured).
fn latency_bound_ms(ctx: &TolContext, of_ref: f64) -> f64 {
    let dt = travel_s(of_ref);
    let xcorr = TW_S + dt;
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
    (est + LOWPASS_DELAY_S + FUSION_WINDOW_S / 2.0 + 1.0 / RATE_HZ + transport) * 1e3
}

/// Table 1 precision σ of the flight, °/s, by method and the nearest tabulated Fe. For xcorr at
/// 1 kHz the paper has no number (CPU overload), so the 500 Hz value is used; hybrid runs its
/// cross-correlation at ≥ 250 Hz (README, Methods), so it gets the 250 Hz xcorr value.
fn table1_sigma(method: &str, fe_hz: f64) -> f64 {
    let col = [1000.0, 500.0, 250.0, 100.0]
        .iter()
        .enumerate()
        .min_by(|a, b| (a.1 - fe_hz).abs().total_cmp(&(b.1 - fe_hz).abs()))
        .map_or(0, |(i, _)| i);
    match method {
        "threshold" => [43.0, 44.0, 49.0, 47.0][col],
        "hybrid" => 17.0,
        _ => [16.0, 16.0, 17.0, 20.0][col],
    }
}

/// The tolerance table: one entry per scenario, each limit with its source. None of these numbers
/// comes from our own output.
///
/// Common to all (unless the entry says otherwise):
/// - rate within 1 % of the 100 Hz asked: the contract says the rate is the rate asked for, steady
///   (`spec/cli.md`); in max mode nothing can even be late;
/// - gaps: fast mode ≤ 10.5 ms (one period: in max mode the schedule follows sample time and missed
///   slots cannot happen); real time ≤ 100 ms, a fifth of the 500 ms after which ArduPilot zeroes
///   the flow and marks the sensor unhealthy (`spec/mavlink.md`);
/// - relative bias ≤ 5 %: §4.2 / Fig. 6 say μ is "very close to the ground truth" for both methods;
///   we read that as well inside the 10 % precision mark, i.e. half of it;
/// - a wrong sign at |truth| ≥ 25 °/s is an error > 100 %, so it is an outlier: the sign share must
///   be at least 1 − the outlier budget unless an entry derives its own.
/// - cross-correlation on the bench: CV < 0.1 (Fig. 6b, §4.2, §6) except at 25 °/s; with CV 0.1 a
///   30 % error is 3σ (0.3 % of a Gaussian); the outlier budget is 5 % to leave room for the
///   non-Gaussian tail at the lowest speeds where the paper's CV rises (Fig. 6b, 25 °/s).
pub fn tolerances(name: &str, ctx: &TolContext) -> Tolerances {
    let dur = ctx.duration_s.max(1e-3);
    let threshold = ctx.method == "threshold";
    let mut t = Tolerances {
        cv_min_dps: MIN_REL_DPS,
        max_rate_dev: 0.01,
        max_gap_ms: if ctx.mode == Mode::Max { 10.5 } else { 100.0 },
        max_rel_bias: Some(0.05),
        ..Tolerances::default()
    };
    // Bench defaults by method (see above); thresholding: the paper gives only CV > 0.1 (Fig. 6a)
    // and σ = 43 °/s in flight (Table 1) — so on the bench we hold it to the flight σ, which the
    // bench (no vibration, steady light) should not exceed, and no CV or outlier limit (with σ 43
    // at 72–150 °/s a 30 % error is within 1σ: the paper's own numbers predict many "outliers").
    let bench = |t: &mut Tolerances, outliers: f64| {
        if threshold {
            t.max_sigma_dps = Some(table1_sigma("threshold", ctx.fe_hz));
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
            t.max_latency_ms = Some(latency_bound_ms(ctx, 25.0));
        }
        "paper-steps" => {
            // Fig. 6: CV < 0.1 (xcorr) at every step but 25 °/s, where both methods "strongly lack
            // precision" (§6) and ρ ≥ 0.99 may not be reached (§4.2): the 25 °/s step (the first
            // 2 s, which also hold the start-up) may be invalid or all outliers.
            let lost = 2.0_f64.max(startup_s(ctx.fe_hz)) / dur;
            bench(&mut t, 0.05 + 2.0 / dur);
            t.cv_min_dps = 50.0;
            t.min_valid = Some((1.0 - lost).max(0.0));
            t.max_latency_ms = Some(latency_bound_ms(ctx, 25.0));
        }
        "paper-flight" => {
            // §5.2 / Table 1: σ = 16 °/s (xcorr, 500 Hz; 17 at 250, 20 at 100) and 43 °/s
            // (thresholding, 1 kHz; 44, 49, 47), per LMS measurement over the forward phases; our
            // fused output should be no worse than one LMS.
            let sigma = table1_sigma(ctx.method, ctx.fe_hz);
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
            t.max_latency_ms = Some(latency_bound_ms(ctx, 72.0));
        }
        "light-step" => {
            // Constant 100 °/s under ±2…3-decade light steps: the pixels adapt with τ = 0.5 s (§2):
            // each step may cost up to τ of valid output, and one cross-correlation window (0.14 s)
            // of disturbed signal may give outliers.
            let steps = ctx.light_steps as f64;
            t.min_valid = Some((1.0 - (startup_s(ctx.fe_hz) + steps * 0.5) / dur).max(0.0));
            bench(&mut t, 0.003 + steps * TW_S / dur);
            // Constant truth: no latency to measure.
        }
        "reverse" => {
            // ±150 °/s with a ramp through zero and an instant flip: a bench scenario at the
            // paper-steps irradiance (7e-4 W·cm⁻²), so Fig. 6b's CV < 0.1 applies. Valid: the
            // start-up and the passage of the ramp through 25 ≤ |OF| < 50 °/s (0.33 s at
            // 150 °/s², the speeds where the paper's CV rises) may be invalid.
            let lost = (startup_s(ctx.fe_hz) + 50.0 / 150.0) / dur;
            t.min_valid = Some((1.0 - lost).max(0.0));
            bench(&mut t, 0.05);
            t.max_latency_ms = Some(latency_bound_ms(ctx, 150.0));
        }
        "accel" => {
            // Ramps at 300…1000 °/s², above the 260 °/s² beyond which the paper saw brief
            // cross-correlation gaps at Fe = 250 Hz (§6, Fig. 10b1): if every one of the 3.1 s of
            // such ramps were a gap, 71 % would still be valid (less the start-up).
            let fast_ramps = 3.1_f64.min(dur);
            t.min_valid = Some((1.0 - (fast_ramps + startup_s(ctx.fe_hz)) / dur).max(0.0));
            bench(&mut t, 0.05);
            t.max_latency_ms = Some(latency_bound_ms(ctx, 100.0));
        }
        "still" => {
            // No motion, flickering light: physics gives no time of travel at all. We allow at most
            // one spurious measurement's worth of valid messages: the fusion holds an estimate
            // 0.25 s (README, fusion ageing) — 0.25 s of the run.
            t.max_valid = Some(FUSION_MAX_AGE_S / dur);
            t.max_rel_bias = None;
        }
        _ => {
            t.informational = true;
            t.note = "no tolerances declared for this scenario";
        }
    }
    t
}

/// Standard normal CDF (Abramowitz–Stegun 7.1.26 erf, |error| < 1.5e-7).
fn phi(z: f64) -> f64 {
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
struct Spec {
    /// Phases left out (the paper's gray zones).
    excluded_phases: &'static [&'static str],
    /// Also send and check UDP in real time.
    udp: bool,
}

fn spec(name: &str) -> Spec {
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

// ---------------------------------------------------------------------------------------------
// Truth
// ---------------------------------------------------------------------------------------------

/// The truth of a run, one entry per sample.
struct TruthSeries {
    t: Vec<f64>,
    of: Vec<f64>,
    phase: Vec<&'static str>,
    /// Steps of the truth: (time, settling window W).
    jumps: Vec<(f64, f64)>,
    light_steps: usize,
    dt: f64,
}

impl TruthSeries {
    fn new(dt: f64) -> Self {
        TruthSeries {
            t: Vec::new(),
            of: Vec::new(),
            phase: Vec::new(),
            jumps: Vec::new(),
            light_steps: 0,
            dt,
        }
    }

    fn push(&mut self, t: &crate::sample::Truth, last_irr: &mut Option<f64>) {
        if let Some(&prev) = self.of.last()
            && (t.of_dps - prev).abs() > JUMP_DPS
        {
            // Travel time at the slower side, floored at the paper's lowest OF.
            let slow = prev.abs().min(t.of_dps.abs()).max(MIN_REL_DPS);
            let w = TW_S + 2.0 * travel_s(slow) + FUSION_WINDOW_S;
            self.jumps.push((t.t_s, w));
        }
        if let Some(prev) = *last_irr {
            let r = t.irradiance_w_cm2 / prev.max(1e-30);
            if !(1.0 / 3.0..=3.0).contains(&r) {
                self.light_steps += 1;
            }
        }
        *last_irr = Some(t.irradiance_w_cm2);
        self.t.push(t.t_s);
        self.of.push(t.of_dps);
        self.phase.push(t.phase);
    }

    /// Truth nearest to `t`, None outside the run.
    fn at(&self, t: f64) -> Option<(f64, &'static str)> {
        let (first, last) = (*self.t.first()?, *self.t.last()?);
        if t < first - self.dt || t > last + self.dt {
            return None;
        }
        let i = self.t.partition_point(|&x| x < t);
        let j = if i == 0 {
            0
        } else if i >= self.t.len() || (t - self.t[i - 1]) <= (self.t[i] - t) {
            i - 1
        } else {
            i
        };
        Some((self.of[j], self.phase[j]))
    }

    fn settling(&self, t: f64) -> bool {
        self.jumps.iter().any(|&(tj, w)| (t - tj).abs() <= w / 2.0)
    }
}

// ---------------------------------------------------------------------------------------------
// Decoded messages
// ---------------------------------------------------------------------------------------------

/// One decoded flow message on the truth's time axis.
#[derive(Debug, Clone, Copy)]
struct Obs {
    /// Time on the truth's axis, s.
    t: f64,
    /// Retina OF it reports, °/s.
    of: f64,
    quality: u8,
    /// The unmeasured axis, rad/s.
    x: f64,
}

/// Messages decoded from one output.
#[derive(Debug, Default)]
struct Decoded {
    flow: Vec<Obs>,
    rad: Vec<Obs>,
    /// OPTICAL_FLOW_RAD intervals that do not start where the previous one ended.
    rad_not_contiguous: usize,
    heartbeats: usize,
    bad_frames: usize,
    /// (time_usec, flow_rate_y bits) of each OPTICAL_FLOW, to compare outputs.
    keys: Vec<(u64, u32)>,
}

/// Splits `bytes` into MAVLink 2 frames and decodes each; returns (end offset, message) and the
/// number of frames that did not decode.
fn split_v2(bytes: &[u8]) -> (Vec<(usize, MavMessage)>, usize) {
    let (frames, bad) = split_v2_frames(bytes);
    (
        frames.into_iter().map(|(end, _, m)| (end, m)).collect(),
        bad,
    )
}

/// Splits a byte stream into MAVLink 2 frames (length from the header, signed frames included)
/// and decodes each exact frame with the `mavlink` crate: (end offset, header, message) and the
/// number of candidate frames that did not decode. Shared with the end-to-end tests.
pub fn split_v2_frames(bytes: &[u8]) -> (Vec<(usize, mavlink::MavHeader, MavMessage)>, usize) {
    let mut out = Vec::new();
    let mut bad = 0;
    let mut i = 0;
    while i + 10 <= bytes.len() {
        if bytes[i] != 0xFD {
            i += 1;
            continue;
        }
        let len = 12 + bytes[i + 1] as usize + if bytes[i + 2] & 1 != 0 { 13 } else { 0 };
        if i + len > bytes.len() {
            break;
        }
        let mut rd = mavlink::MavlinkReader::new(&bytes[i..i + len]);
        match rd.read_message::<MavMessage>(MavlinkVersion::V2) {
            Ok((h, m)) => {
                out.push((i + len, h, m));
                i += len;
            }
            Err(_) => {
                bad += 1;
                i += 1;
            }
        }
    }
    (out, bad)
}

/// Builds [`Decoded`] from messages with their time on the truth axis (`None`: use `time_usec`).
fn collect(msgs: impl IntoIterator<Item = (Option<f64>, MavMessage)>, bad: usize) -> Decoded {
    let mut d = Decoded {
        bad_frames: bad,
        ..Decoded::default()
    };
    let mut last_rad_end: Option<u64> = None;
    for (arrival, m) in msgs {
        match m {
            MavMessage::OPTICAL_FLOW(f) => {
                let t = arrival.unwrap_or(f.time_usec as f64 * 1e-6);
                d.flow.push(Obs {
                    t,
                    of: -(f.flow_rate_y as f64).to_degrees(),
                    quality: f.quality,
                    x: f.flow_rate_x as f64,
                });
                d.keys.push((f.time_usec, f.flow_rate_y.to_bits()));
            }
            MavMessage::OPTICAL_FLOW_RAD(r) => {
                let dt = r.integration_time_us as f64 * 1e-6;
                if let Some(end) = last_rad_end
                    && r.time_usec.checked_sub(r.integration_time_us as u64) != Some(end)
                {
                    d.rad_not_contiguous += 1;
                }
                last_rad_end = Some(r.time_usec);
                if dt <= 0.0 {
                    continue;
                }
                let t = arrival.unwrap_or(r.time_usec as f64 * 1e-6) - dt / 2.0;
                d.rad.push(Obs {
                    t,
                    of: -(r.integrated_y as f64 / dt).to_degrees(),
                    quality: r.quality,
                    x: r.integrated_x as f64 / dt,
                });
            }
            MavMessage::HEARTBEAT(_) => d.heartbeats += 1,
            _ => {}
        }
    }
    d
}

// ---------------------------------------------------------------------------------------------
// Statistics
// ---------------------------------------------------------------------------------------------

/// The comparison of one stream with the truth.
#[derive(Debug, Clone, Default)]
pub struct StreamStats {
    /// Messages compared (in the run, excluded phases left out).
    pub n: usize,
    /// Share with quality > 0 (see the module doc for the denominator).
    pub valid: f64,
    /// Mean error against the unlagged truth, °/s.
    pub raw_bias_dps: Option<f64>,
    /// Mean error against the truth lagged by the latency, °/s.
    pub bias_dps: Option<f64>,
    /// Mean |truth| over the same messages, °/s.
    pub mean_truth_dps: Option<f64>,
    /// σ of the error, °/s.
    pub sigma_dps: Option<f64>,
    /// σ of the relative error.
    pub cv: Option<f64>,
    /// Share of errors > 30 %.
    pub outliers: Option<f64>,
    /// Share of valid messages with the truth's sign.
    pub sign: Option<f64>,
    /// Achieved rate, Hz.
    pub rate_hz: f64,
    /// Longest interval between messages, ms.
    pub max_gap_ms: f64,
    /// Longest run of invalid messages while |truth| ≥ 25 °/s, ms.
    pub invalid_run_ms: f64,
    /// Lag minimising the error, ms (None when the truth does not vary enough).
    pub latency_ms: Option<f64>,
    /// Largest |rate| on the unmeasured axis, rad/s.
    pub max_abs_x: f64,
}

fn mean_sd(v: &[f64]) -> Option<(f64, f64)> {
    if v.is_empty() {
        return None;
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    Some((m, var.sqrt()))
}

/// Compares `obs` with `truth`; `window` restricts the rate and gap counts to the run.
fn evaluate(obs: &[Obs], truth: &TruthSeries, spec: &Spec, cv_min: f64) -> StreamStats {
    let included = |o: &Obs| -> Option<f64> {
        let (of, phase) = truth.at(o.t)?;
        (!spec.excluded_phases.contains(&phase)).then_some(of)
    };
    let in_run: Vec<&Obs> = obs.iter().filter(|o| truth.at(o.t).is_some()).collect();
    let mut s = StreamStats::default();
    // Rate and gaps over the whole run.
    if in_run.len() >= 2 {
        let span = in_run[in_run.len() - 1].t - in_run[0].t;
        s.rate_hz = (in_run.len() - 1) as f64 / span.max(1e-9);
        s.max_gap_ms = in_run
            .windows(2)
            .map(|w| (w[1].t - w[0].t) * 1e3)
            .fold(0.0, f64::max);
    }
    s.max_abs_x = obs.iter().map(|o| o.x.abs()).fold(0.0, f64::max);
    let cmp: Vec<(&Obs, f64)> = in_run
        .iter()
        .filter_map(|o| included(o).map(|of| (*o, of)))
        .collect();
    s.n = cmp.len();
    // Valid share.
    let moving: Vec<&(&Obs, f64)> = cmp
        .iter()
        .filter(|(_, of)| of.abs() >= MIN_REL_DPS)
        .collect();
    let denom: Vec<&(&Obs, f64)> = if moving.is_empty() {
        cmp.iter().collect()
    } else {
        moving
    };
    if !denom.is_empty() {
        s.valid = denom.iter().filter(|(o, _)| o.quality > 0).count() as f64 / denom.len() as f64;
    }
    // Longest invalid run while the truth moves.
    let (mut run_start, mut longest) = (None::<f64>, 0.0f64);
    for (o, of) in &cmp {
        if o.quality == 0 && of.abs() >= MIN_REL_DPS {
            let st = *run_start.get_or_insert(o.t);
            longest = longest.max(o.t - st + 1.0 / RATE_HZ);
        } else {
            run_start = None;
        }
    }
    s.invalid_run_ms = longest * 1e3;
    let valid: Vec<&Obs> = cmp
        .iter()
        .filter(|(o, _)| o.quality > 0)
        .map(|(o, _)| *o)
        .collect();
    if valid.is_empty() {
        return s;
    }
    // Latency: the lag that minimises the mean absolute error (errors clipped at 200 °/s so a few
    // wild values cannot pull it).
    let truth_lagged = |o: &Obs, lag: f64| -> Option<f64> {
        let (of, phase) = truth.at(o.t - lag)?;
        (!spec.excluded_phases.contains(&phase)).then_some(of)
    };
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for o in &valid {
        if let Some(of) = truth_lagged(o, 0.0) {
            lo = lo.min(of);
            hi = hi.max(of);
        }
    }
    let mut lag = 0.0;
    if hi - lo >= 20.0 {
        let mut best = (f64::INFINITY, 0.0);
        let steps = (MAX_LAG_S / LAG_STEP_S).round() as usize;
        for k in 0..=steps {
            let l = k as f64 * LAG_STEP_S;
            let (mut sum, mut n) = (0.0, 0usize);
            for o in &valid {
                if let Some(of) = truth_lagged(o, l) {
                    sum += (o.of - of).abs().min(200.0);
                    n += 1;
                }
            }
            if n > valid.len() / 2 {
                let mae = sum / n as f64;
                if mae < best.0 {
                    best = (mae, l);
                }
            }
        }
        if best.0.is_finite() {
            lag = best.1;
            s.latency_ms = Some(lag * 1e3);
        }
    }
    // Errors against the truth lagged by `lag`, settling windows left out.
    let raw: Vec<f64> = valid
        .iter()
        .filter_map(|o| truth_lagged(o, 0.0).map(|of| o.of - of))
        .collect();
    s.raw_bias_dps = mean_sd(&raw).map(|m| m.0);
    let pairs: Vec<(f64, f64)> = valid
        .iter()
        .filter(|o| !truth.settling(o.t - lag))
        .filter_map(|o| truth_lagged(o, lag).map(|of| (o.of, of)))
        .collect();
    let err: Vec<f64> = pairs.iter().map(|(e, t)| e - t).collect();
    if let Some((m, sd)) = mean_sd(&err) {
        s.bias_dps = Some(m);
        s.sigma_dps = Some(sd);
        s.mean_truth_dps = Some(pairs.iter().map(|p| p.1.abs()).sum::<f64>() / pairs.len() as f64);
    }
    let rel: Vec<f64> = pairs
        .iter()
        .filter(|(_, t)| t.abs() >= cv_min)
        .map(|(e, t)| (e - t) / t.abs())
        .collect();
    s.cv = mean_sd(&rel).map(|m| m.1);
    let moving: Vec<&(f64, f64)> = pairs
        .iter()
        .filter(|(_, t)| t.abs() >= MIN_REL_DPS)
        .collect();
    if !moving.is_empty() {
        let n = moving.len() as f64;
        s.outliers = Some(
            moving
                .iter()
                .filter(|(e, t)| (e - t).abs() > OUTLIER_REL * t.abs())
                .count() as f64
                / n,
        );
        s.sign = Some(
            moving
                .iter()
                .filter(|(e, t)| e.signum() == t.signum())
                .count() as f64
                / n,
        );
    }
    s
}

/// The limits `s` breaks, as text.
fn failures(s: &StreamStats, t: &Tolerances, what: &str) -> Vec<String> {
    let mut f = Vec::new();
    let pct = |x: f64| x * 100.0;
    if s.n == 0 {
        f.push(format!("{what}: no messages decoded"));
        return f;
    }
    if let Some(m) = t.min_valid
        && s.valid < m
    {
        f.push(format!(
            "{what}: valid {:.1} % < {:.1} %",
            pct(s.valid),
            pct(m)
        ));
    }
    if let Some(m) = t.max_valid
        && s.valid > m
    {
        f.push(format!(
            "{what}: valid {:.1} % > {:.1} % (invented flow)",
            pct(s.valid),
            pct(m)
        ));
    }
    if let (Some(m), Some(b), Some(mt)) = (t.max_rel_bias, s.bias_dps, s.mean_truth_dps)
        && mt > 0.0
        && b.abs() / mt > m
    {
        f.push(format!(
            "{what}: bias {b:+.1} °/s > {:.0} % of mean |truth| {mt:.0} °/s",
            pct(m)
        ));
    }
    let need = |f: &mut Vec<String>, name: &str, v: Option<f64>| {
        if v.is_none() {
            f.push(format!("{what}: no valid message to compute {name}"));
        }
    };
    if let Some(m) = t.max_sigma_dps {
        match s.sigma_dps {
            Some(v) if v > m => f.push(format!("{what}: σ {v:.1} °/s > {m:.1} °/s")),
            v => need(&mut f, "σ", v),
        }
    }
    if let Some(m) = t.max_cv {
        match s.cv {
            Some(v) if v > m => f.push(format!("{what}: CV {v:.3} > {m:.3}")),
            v => need(&mut f, "CV", v),
        }
    }
    if let Some(m) = t.max_outliers {
        match s.outliers {
            Some(v) if v > m => f.push(format!(
                "{what}: outliers {:.1} % > {:.1} %",
                pct(v),
                pct(m)
            )),
            v => need(&mut f, "outliers", v),
        }
    }
    if let Some(m) = t.min_sign {
        match s.sign {
            Some(v) if v < m => f.push(format!("{what}: sign {:.1} % < {:.1} %", pct(v), pct(m))),
            v => need(&mut f, "sign", v),
        }
    }
    if (s.rate_hz / RATE_HZ - 1.0).abs() > t.max_rate_dev {
        f.push(format!(
            "{what}: rate {:.2} Hz not within {:.0} % of {RATE_HZ} Hz",
            s.rate_hz,
            pct(t.max_rate_dev)
        ));
    }
    if s.max_gap_ms > t.max_gap_ms {
        f.push(format!(
            "{what}: gap {:.1} ms > {:.1} ms",
            s.max_gap_ms, t.max_gap_ms
        ));
    }
    if let (Some(m), Some(l)) = (t.max_latency_ms, s.latency_ms)
        && l > m
    {
        f.push(format!("{what}: latency {l:.0} ms > {m:.0} ms"));
    }
    if s.max_abs_x > 1e-6 {
        f.push(format!(
            "{what}: flow on the unmeasured x axis ({:.3} rad/s) with no body rates",
            s.max_abs_x
        ));
    }
    f
}

// ---------------------------------------------------------------------------------------------
// Running the chain
// ---------------------------------------------------------------------------------------------

/// Kills and reaps the child when dropped (no orphans, whatever happens).
struct Reaper {
    child: Option<Child>,
}

impl Reaper {
    fn new(child: Child) -> Self {
        Reaper { child: Some(child) }
    }

    /// Waits up to `timeout` for the child to exit; kills it afterwards. Returns its exit status
    /// if it exited by itself.
    fn finish(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let mut child = self.child.take()?;
        let start = Instant::now();
        loop {
            match child.try_wait() {
                Ok(Some(st)) => return Some(st),
                Ok(None) if start.elapsed() < timeout => thread::sleep(Duration::from_millis(10)),
                _ => {
                    let _ = child.kill();
                    let _ = child.wait();
                    return None;
                }
            }
        }
    }
}

impl Drop for Reaper {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Stdout lines of a child, read in a thread.
fn line_reader(
    out: impl Read + Send + 'static,
) -> (mpsc::Receiver<String>, thread::JoinHandle<()>) {
    let (tx, rx) = mpsc::channel();
    let h = thread::spawn(move || {
        for line in BufReader::new(out).lines() {
            match line {
                Ok(l) => {
                    if tx.send(l).is_err() {
                        break;
                    }
                }
                Err(_) => break,
            }
        }
    });
    (rx, h)
}

fn wait_prefix(
    rx: &mpsc::Receiver<String>,
    prefix: &str,
    deadline: Instant,
    bin: &str,
) -> Result<String, CheckError> {
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) => {
                if let Some(rest) = line.trim().strip_prefix(prefix) {
                    return Ok(rest.trim().to_string());
                }
            }
            Err(_) => {
                return Err(CheckError::Bridge {
                    bin: bin.to_string(),
                    why: format!("did not print '{prefix} …'"),
                });
            }
        }
    }
}

/// One scenario's result.
#[derive(Debug, Clone)]
pub struct ScenarioResult {
    /// Scenario name.
    pub name: &'static str,
    /// Method.
    pub method: String,
    /// Sampling rate, Hz.
    pub fe_hz: f64,
    /// OPTICAL_FLOW.
    pub flow: StreamStats,
    /// OPTICAL_FLOW_RAD.
    pub rad: StreamStats,
    /// The limits.
    pub tol: Tolerances,
    /// Limits broken (empty: pass).
    pub failures: Vec<String>,
    /// Other remarks (UDP, summary).
    pub notes: Vec<String>,
    /// Per OPTICAL_FLOW, for the report.
    series: Vec<SeriesRow>,
}

impl ScenarioResult {
    /// PASS, FAIL or INFO.
    pub fn verdict(&self) -> &'static str {
        match (self.failures.is_empty(), self.tol.informational) {
            (true, _) => "PASS",
            (false, true) => "INFO",
            (false, false) => "FAIL",
        }
    }
    /// True unless a non-informational limit broke.
    pub fn ok(&self) -> bool {
        self.failures.is_empty() || self.tol.informational
    }
}

/// One OPTICAL_FLOW message in the report.
#[derive(Debug, Clone)]
struct SeriesRow {
    t: f64,
    truth: Option<f64>,
    truth_lagged: Option<f64>,
    flow: f64,
    quality: u8,
    phase: &'static str,
    /// In the error statistics (valid, phase kept, not settling).
    used: bool,
}

struct Run {
    truth: TruthSeries,
    outputs: Vec<(String, Decoded)>,
    notes: Vec<String>,
}

fn simulate_truth(
    scenario: &Scenario,
    opts: &SimOptions,
    mut replay: Option<&mut ReplayWriter<BufWriter<File>>>,
) -> Result<(TruthSeries, f64), CheckError> {
    let mut sim = scenario.simulator(opts)?;
    let fe = sim.config().fe_hz;
    let mut truth = TruthSeries::new(1.0 / fe);
    let mut last_irr = None;
    while let Some(s) = sim.next_sample() {
        if let Some(w) = replay.as_mut() {
            w.write(&s.sample, &[])
                .map_err(io_err("writing the replay file"))?;
        }
        truth.push(&s.truth, &mut last_irr);
    }
    Ok((truth, fe))
}

fn run_fast(
    scenario: &Scenario,
    opts: &SimOptions,
    o: &CheckOptions,
    work: &Path,
) -> Result<Run, CheckError> {
    let replay = work.join(format!("{}.csv", scenario.name));
    let out = work.join(format!("{}.mavlink", scenario.name));
    let comments = vec![format!(
        "totflow-hil check: scenario={} seed={}",
        scenario.name, opts.seed
    )];
    let mut w = ReplayWriter::create(&replay, &comments, &[]).map_err(|e| CheckError::Io {
        what: format!("creating {}", replay.display()),
        source: io::Error::other(e.to_string()),
    })?;
    let (truth, _) = simulate_truth(scenario, opts, Some(&mut w))?;
    w.finish()
        .map_err(io_err(format!("writing {}", replay.display())))?;
    let bin = o.totflow_bin.display().to_string();
    let child = Command::new(&o.totflow_bin)
        .arg("--source")
        .arg(format!("replay:{}", replay.display()))
        .args(["--speed", "max", "--method", &o.method])
        .arg("--out")
        .arg(format!("file:{}", out.display()))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(io_err(format!("starting {bin}")))?;
    let mut reaper = Reaper::new(child);
    let (stdout_rx, h1) = match reaper.child.as_mut().and_then(|c| c.stdout.take()) {
        Some(s) => {
            let (rx, h) = line_reader(s);
            (Some(rx), Some(h))
        }
        None => (None, None),
    };
    let (stderr_rx, h2) = match reaper.child.as_mut().and_then(|c| c.stderr.take()) {
        Some(s) => {
            let (rx, h) = line_reader(s);
            (Some(rx), Some(h))
        }
        None => (None, None),
    };
    // Generous: the whole paper-sine takes about a second.
    let status = reaper.finish(Duration::from_secs(300));
    for h in [h1, h2].into_iter().flatten() {
        let _ = h.join();
    }
    let stdout: Vec<String> = stdout_rx
        .map(|r| r.try_iter().collect())
        .unwrap_or_default();
    let stderr: Vec<String> = stderr_rx
        .map(|r| r.try_iter().collect())
        .unwrap_or_default();
    match status {
        Some(st) if st.success() => {}
        Some(st) => {
            return Err(CheckError::Bridge {
                bin,
                why: format!("exited with {st}: {}", stderr.join(" | ")),
            });
        }
        None => {
            return Err(CheckError::Bridge {
                bin,
                why: "did not finish within 300 s (killed)".into(),
            });
        }
    }
    let bytes = std::fs::read(&out).map_err(io_err(format!("reading {}", out.display())))?;
    let (msgs, bad) = split_v2(&bytes);
    let decoded = collect(msgs.into_iter().map(|(_, m)| (None, m)), bad);
    let notes = stdout
        .iter()
        .filter(|l| l.contains("achieved flow rate"))
        .map(|l| format!("bridge: {}", l.trim()))
        .collect();
    Ok(Run {
        truth,
        outputs: vec![("file".into(), decoded)],
        notes,
    })
}

/// Bytes read from a port with the arrival instant of each chunk (end offset, instant).
type Stamped = (Vec<u8>, Vec<(usize, Instant)>);

fn read_pty(path: String, stop: Arc<AtomicBool>) -> Result<Stamped, CheckError> {
    let mut port = serialport::new(path.clone(), 921_600)
        .timeout(Duration::from_millis(20))
        .open_native()
        .map_err(|source| CheckError::Serial {
            path: path.clone(),
            source,
        })?;
    let _ = port.set_exclusive(false);
    let mut buf = Vec::new();
    let mut stamps = Vec::new();
    let mut chunk = [0u8; 4096];
    while !stop.load(Ordering::Relaxed) {
        match port.read(&mut chunk) {
            Ok(n) if n > 0 => {
                buf.extend_from_slice(&chunk[..n]);
                stamps.push((buf.len(), Instant::now()));
            }
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut
                        | io::ErrorKind::WouldBlock
                        | io::ErrorKind::Interrupted
                ) => {}
            Err(_) => {
                // The bridge went away (hang-up): stop reading.
                break;
            }
        }
    }
    Ok((buf, stamps))
}

fn read_udp(sock: UdpSocket, stop: Arc<AtomicBool>) -> Vec<(Instant, Vec<u8>)> {
    let mut out = Vec::new();
    let mut buf = [0u8; 2048];
    while !stop.load(Ordering::Relaxed) {
        // Errors are the read timeout (and nothing else on a bound loopback socket).
        if let Ok(n) = sock.recv(&mut buf) {
            out.push((Instant::now(), buf[..n].to_vec()));
        }
    }
    out
}

fn run_realtime(
    scenario: &Scenario,
    opts: &SimOptions,
    o: &CheckOptions,
    spec: &Spec,
) -> Result<Run, CheckError> {
    let (truth, _) = simulate_truth(scenario, opts, None)?;
    let duration = truth.t.last().copied().unwrap_or(0.0) + truth.dt;
    let bin = o.totflow_bin.display().to_string();
    let udp = if spec.udp {
        let s = UdpSocket::bind("127.0.0.1:0").map_err(io_err("binding a UDP socket"))?;
        s.set_read_timeout(Some(Duration::from_millis(20)))
            .map_err(io_err("configuring the UDP socket"))?;
        Some(s)
    } else {
        None
    };
    let mut cmd = Command::new(&o.totflow_bin);
    // The bridge's --duration counts from its own start: the scenario plus time to start up.
    cmd.args(["--source", "pty", "--out", "pty", "--method", &o.method])
        .arg("--duration")
        .arg(format!("{:.3}", duration + 3.0));
    if let Some(s) = &udp {
        let port = s.local_addr().map_err(io_err("UDP socket address"))?.port();
        cmd.arg("--out").arg(format!("udpout:127.0.0.1:{port}"));
    }
    let child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .map_err(io_err(format!("starting {bin}")))?;
    let mut reaper = Reaper::new(child);
    let Some(stdout) = reaper.child.as_mut().and_then(|c| c.stdout.take()) else {
        return Err(CheckError::Bridge {
            bin,
            why: "no stdout".into(),
        });
    };
    let (rx, h_lines) = line_reader(stdout);
    let deadline = Instant::now() + Duration::from_secs(10);
    let src = wait_prefix(&rx, "SOURCE PTY", deadline, &bin)?;
    let out = wait_prefix(&rx, "OUT PTY", deadline, &bin)?;
    let stop = Arc::new(AtomicBool::new(false));
    let pty_thread = {
        let stop = stop.clone();
        thread::spawn(move || read_pty(out, stop))
    };
    let udp_thread = udp.map(|s| {
        let stop = stop.clone();
        thread::spawn(move || read_udp(s, stop))
    });
    // Let the reader open the port before the first frame.
    thread::sleep(Duration::from_millis(200));
    let board_result = (|| -> Result<(Instant, Instant), CheckError> {
        let sim = scenario.simulator(opts)?;
        let mut board =
            Board::new(sim, BoardFaults::default(), opts.seed).map_err(CheckError::Usage)?;
        let mut link = BoardPort::device(PathBuf::from(&src), 921_600)?;
        let start = Instant::now();
        board::stream(&mut board, &mut link, || true)?;
        Ok((start, Instant::now()))
    })();
    // Let the last messages through, then stop the readers and the bridge.
    thread::sleep(Duration::from_millis(500));
    stop.store(true, Ordering::Relaxed);
    let pty = pty_thread.join();
    let udp = udp_thread.map(|h| h.join());
    let _ = reaper.finish(Duration::from_secs(5));
    let summary: Vec<String> = rx.try_iter().collect();
    let _ = h_lines.join();
    let (start, _end) = board_result?;
    let since = |i: Instant| -> f64 {
        if i >= start {
            (i - start).as_secs_f64()
        } else {
            -(start - i).as_secs_f64()
        }
    };
    let mut outputs = Vec::new();
    let (bytes, stamps) = match pty {
        Ok(r) => r?,
        Err(_) => {
            return Err(CheckError::Bridge {
                bin,
                why: "the output reader thread panicked".into(),
            });
        }
    };
    let (msgs, bad) = split_v2(&bytes);
    let arrivals = msgs.into_iter().map(|(end, m)| {
        let i = stamps.partition_point(|(e, _)| *e < end);
        let t = stamps.get(i).map_or(f64::NAN, |(_, at)| since(*at));
        (Some(t), m)
    });
    outputs.push(("pty".to_string(), collect(arrivals, bad)));
    if let Some(Ok(datagrams)) = udp {
        let mut all = Vec::new();
        let mut bad = 0;
        for (at, d) in datagrams {
            let (msgs, b) = split_v2(&d);
            bad += b;
            all.extend(msgs.into_iter().map(|(_, m)| (Some(since(at)), m)));
        }
        outputs.push(("udp".to_string(), collect(all, bad)));
    }
    let notes = summary
        .iter()
        .filter(|l| l.contains("sample to wire") || l.contains("achieved flow rate"))
        .map(|l| format!("bridge: {}", l.trim()))
        .collect();
    Ok(Run {
        truth,
        outputs,
        notes,
    })
}

/// Runs one scenario and compares.
pub fn check_scenario(
    scenario: &'static Scenario,
    o: &CheckOptions,
    work: &Path,
) -> Result<ScenarioResult, CheckError> {
    let opts = SimOptions {
        fe_hz: o.fe_hz,
        seed: o.seed,
        duration_s: o.duration_s,
        ..SimOptions::default()
    };
    let sp = spec(scenario.name);
    let run = match o.mode {
        Mode::Max => run_fast(scenario, &opts, o, work)?,
        Mode::Realtime => run_realtime(scenario, &opts, o, &sp)?,
    };
    let fe = 1.0 / run.truth.dt;
    let duration = run.truth.t.last().copied().unwrap_or(0.0) + run.truth.dt;
    let tol = tolerances(
        scenario.name,
        &TolContext {
            method: &o.method,
            fe_hz: fe,
            duration_s: duration,
            mode: o.mode,
            light_steps: run.truth.light_steps,
        },
    );
    let mut notes = run.notes;
    let Some((primary_name, primary)) = run.outputs.first() else {
        return Err(CheckError::Usage("no output decoded".into()));
    };
    let flow = evaluate(&primary.flow, &run.truth, &sp, tol.cv_min_dps);
    let rad = evaluate(&primary.rad, &run.truth, &sp, tol.cv_min_dps);
    let mut fails = failures(&flow, &tol, "OPTICAL_FLOW");
    fails.extend(failures(&rad, &tol, "OPTICAL_FLOW_RAD"));
    if primary.bad_frames > 0 {
        fails.push(format!(
            "{primary_name}: {} undecodable frames",
            primary.bad_frames
        ));
    }
    if primary.rad_not_contiguous > 0 {
        fails.push(format!(
            "OPTICAL_FLOW_RAD: {} integration intervals not contiguous",
            primary.rad_not_contiguous
        ));
    }
    let hb_expected = duration.floor() as usize;
    if primary.heartbeats + 1 < hb_expected {
        fails.push(format!(
            "HEARTBEAT: {} in {duration:.1} s (1 Hz expected)",
            primary.heartbeats
        ));
    }
    // Other outputs carry the same stream: same messages, same values.
    for (name, d) in run.outputs.iter().skip(1) {
        let theirs: HashMap<u64, u32> = d.keys.iter().copied().collect();
        let same = primary
            .keys
            .iter()
            .filter(|(t, v)| theirs.get(t) == Some(v))
            .count();
        let st = evaluate(&d.flow, &run.truth, &sp, tol.cv_min_dps);
        let share = same as f64 / primary.keys.len().max(1) as f64;
        notes.push(format!(
            "{name}: {} OPTICAL_FLOW, {same}/{} identical to the {primary_name}'s, {:.2} Hz, max gap {:.1} ms, latency {}",
            d.flow.len(),
            primary.keys.len(),
            st.rate_hz,
            st.max_gap_ms,
            st.latency_ms.map_or("-".into(), |l| format!("{l:.0} ms"))
        ));
        // Loopback UDP may lose a datagram under load, but not more than 1 %.
        if share < 0.99 {
            fails.push(format!(
                "{name}: only {:.1} % of the messages match the {primary_name}",
                share * 100.0
            ));
        }
        fails.extend(failures(&st, &tol, &format!("{name} OPTICAL_FLOW")));
    }
    let lag = flow.latency_ms.unwrap_or(0.0) * 1e-3;
    let series = primary
        .flow
        .iter()
        .map(|ob| {
            let now = run.truth.at(ob.t);
            let lagged = run.truth.at(ob.t - lag);
            let phase = now.map_or("", |x| x.1);
            SeriesRow {
                t: ob.t,
                truth: now.map(|x| x.0),
                truth_lagged: lagged.map(|x| x.0),
                flow: ob.of,
                quality: ob.quality,
                phase,
                used: ob.quality > 0
                    && lagged.is_some_and(|x| !sp.excluded_phases.contains(&x.1))
                    && now.is_some_and(|x| !sp.excluded_phases.contains(&x.1))
                    && !run.truth.settling(ob.t - lag),
            }
        })
        .collect();
    Ok(ScenarioResult {
        name: scenario.name,
        method: o.method.clone(),
        fe_hz: fe,
        flow,
        rad,
        tol,
        failures: fails,
        notes,
        series,
    })
}

// ---------------------------------------------------------------------------------------------
// Output
// ---------------------------------------------------------------------------------------------

fn opt(v: Option<f64>, prec: usize) -> String {
    v.map_or("-".into(), |x| format!("{x:.prec$}"))
}

fn opt_pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{:.1}", x * 100.0))
}

/// The table header.
pub fn header() -> String {
    format!(
        "{:<12} {:<9} {:>5} {:>5} {:>6} {:>7} {:>7} {:>6} {:>6} {:>6} {:>6} {:>7} {:>6} {:>7} {:>6}  result",
        "scenario",
        "method",
        "fe",
        "n",
        "valid%",
        "rawbias",
        "bias",
        "sigma",
        "CV",
        "out%",
        "sign%",
        "rate",
        "gap",
        "invalid",
        "lat"
    )
}

/// One row.
pub fn row(r: &ScenarioResult) -> String {
    let f = &r.flow;
    format!(
        "{:<12} {:<9} {:>5.0} {:>5} {:>6.1} {:>7} {:>7} {:>6} {:>6} {:>6} {:>6} {:>7.2} {:>6.1} {:>7.0} {:>6}  {}",
        r.name,
        r.method,
        r.fe_hz,
        f.n,
        f.valid * 100.0,
        opt(f.raw_bias_dps, 1),
        opt(f.bias_dps, 1),
        opt(f.sigma_dps, 1),
        opt(f.cv, 3),
        opt_pct(f.outliers),
        opt_pct(f.sign),
        f.rate_hz,
        f.max_gap_ms,
        f.invalid_run_ms,
        opt(f.latency_ms, 0),
        r.verdict()
    )
}

fn limits(t: &Tolerances) -> String {
    let mut s = String::new();
    let mut add = |k: &str, v: String| {
        let _ = write!(s, "{}{k} {v}", if s.is_empty() { "" } else { ", " });
    };
    if let Some(v) = t.min_valid {
        add("valid ≥", format!("{:.1} %", v * 100.0));
    }
    if let Some(v) = t.max_valid {
        add("valid ≤", format!("{:.1} %", v * 100.0));
    }
    if let Some(v) = t.max_rel_bias {
        add("|bias| ≤", format!("{:.0} % of |truth|", v * 100.0));
    }
    if let Some(v) = t.max_sigma_dps {
        add("σ ≤", format!("{v:.0} °/s"));
    }
    if let Some(v) = t.max_cv {
        add("CV ≤", format!("{v:.2} (|truth| ≥ {:.0})", t.cv_min_dps));
    }
    if let Some(v) = t.max_outliers {
        add("out ≤", format!("{:.1} %", v * 100.0));
    }
    if let Some(v) = t.min_sign {
        add("sign ≥", format!("{:.1} %", v * 100.0));
    }
    add("rate", format!("±{:.0} %", t.max_rate_dev * 100.0));
    add("gap ≤", format!("{:.1} ms", t.max_gap_ms));
    if let Some(v) = t.max_latency_ms {
        add("lat ≤", format!("{v:.0} ms"));
    }
    s
}

fn csv_row(r: &ScenarioResult, stream: &str, s: &StreamStats, mode: Mode) -> String {
    let o = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.6}"));
    format!(
        "{},{},{},{},{},{},{:.6},{},{},{},{},{},{},{},{:.4},{:.3},{:.1},{},{},\"{}\"",
        r.name,
        stream,
        r.method,
        mode.as_str(),
        r.fe_hz,
        s.n,
        s.valid,
        o(s.raw_bias_dps),
        o(s.bias_dps),
        o(s.sigma_dps),
        o(s.cv),
        o(s.outliers),
        o(s.sign),
        o(s.mean_truth_dps),
        s.rate_hz,
        s.max_gap_ms,
        s.invalid_run_ms,
        o(s.latency_ms),
        r.verdict(),
        r.failures.join("; ").replace('"', "'")
    )
}

fn write_report(dir: &Path, results: &[ScenarioResult], mode: Mode) -> Result<(), CheckError> {
    std::fs::create_dir_all(dir).map_err(io_err(format!("creating {}", dir.display())))?;
    let path = dir.join("check.csv");
    let mut w = BufWriter::new(
        File::create(&path).map_err(io_err(format!("creating {}", path.display())))?,
    );
    let werr = io_err(format!("writing {}", path.display()));
    let mut text = String::from(
        "scenario,stream,method,speed,fe_hz,n,valid,raw_bias_dps,bias_dps,sigma_dps,cv,outliers,sign,mean_truth_dps,rate_hz,max_gap_ms,invalid_run_ms,latency_ms,verdict,failures\n",
    );
    for r in results {
        text.push_str(&csv_row(r, "OPTICAL_FLOW", &r.flow, mode));
        text.push('\n');
        text.push_str(&csv_row(r, "OPTICAL_FLOW_RAD", &r.rad, mode));
        text.push('\n');
    }
    w.write_all(text.as_bytes()).map_err(werr)?;
    w.flush()
        .map_err(io_err(format!("writing {}", path.display())))?;
    for r in results {
        let p = dir.join(format!("{}.csv", r.name));
        let mut w =
            BufWriter::new(File::create(&p).map_err(io_err(format!("creating {}", p.display())))?);
        let mut s = String::from("t_s,truth_dps,truth_lagged_dps,flow_dps,quality,phase,used\n");
        for x in &r.series {
            let o = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.3}"));
            let _ = writeln!(
                s,
                "{:.6},{},{},{:.3},{},{},{}",
                x.t,
                o(x.truth),
                o(x.truth_lagged),
                x.flow,
                x.quality,
                x.phase,
                u8::from(x.used)
            );
        }
        w.write_all(s.as_bytes())
            .and_then(|_| w.flush())
            .map_err(io_err(format!("writing {}", p.display())))?;
    }
    Ok(())
}

/// Runs every scenario, prints the table to `out`, writes the report; returns true when every
/// non-informational scenario held its tolerances.
pub fn run(o: &CheckOptions, out: &mut dyn Write) -> Result<bool, CheckError> {
    if !matches!(o.method.as_str(), "threshold" | "xcorr" | "hybrid") {
        return Err(CheckError::Usage(format!(
            "unknown method {:?}: use threshold, xcorr or hybrid",
            o.method
        )));
    }
    if !o.totflow_bin.exists() {
        return Err(CheckError::Bridge {
            bin: o.totflow_bin.display().to_string(),
            why: "not found (build it, or set $TOTFLOW_BIN)".into(),
        });
    }
    let work = std::env::temp_dir().join(format!("totflow-check-{}", std::process::id()));
    std::fs::create_dir_all(&work).map_err(io_err(format!("creating {}", work.display())))?;
    let pw = |e| CheckError::Io {
        what: "writing the table".into(),
        source: e,
    };
    writeln!(out, "{}", header()).map_err(pw)?;
    let mut results = Vec::new();
    let mut all_ok = true;
    let mut outcome = Ok(());
    for s in &o.scenarios {
        match check_scenario(s, o, &work) {
            Ok(r) => {
                writeln!(out, "{}", row(&r)).map_err(pw)?;
                out.flush().map_err(pw)?;
                all_ok &= r.ok();
                results.push(r);
            }
            Err(e) => {
                outcome = Err(e);
                break;
            }
        }
    }
    let _ = std::fs::remove_dir_all(&work);
    outcome?;
    writeln!(out).map_err(pw)?;
    for r in &results {
        writeln!(out, "{} [{}]: {}", r.name, r.verdict(), limits(&r.tol)).map_err(pw)?;
        if r.tol.informational && !r.tol.note.is_empty() {
            writeln!(out, "  informational: {}", r.tol.note).map_err(pw)?;
        }
        let rad = &r.rad;
        writeln!(
            out,
            "  OPTICAL_FLOW_RAD: n {}, valid {:.1} %, bias {} °/s, σ {} °/s, CV {}, {:.2} Hz, latency {} ms",
            rad.n,
            rad.valid * 100.0,
            opt(rad.bias_dps, 1),
            opt(rad.sigma_dps, 1),
            opt(rad.cv, 3),
            rad.rate_hz,
            opt(rad.latency_ms, 0)
        )
        .map_err(pw)?;
        for n in &r.notes {
            writeln!(out, "  {n}").map_err(pw)?;
        }
        for f in &r.failures {
            writeln!(out, "  ✗ {f}").map_err(pw)?;
        }
    }
    if let Some(dir) = &o.report_dir {
        write_report(dir, &results, o.mode)?;
        writeln!(out, "report: {}", dir.display()).map_err(pw)?;
    }
    writeln!(
        out,
        "{}",
        if all_ok {
            "check: all tolerances held"
        } else {
            "check: FAILED (a tolerance broke)"
        }
    )
    .map_err(pw)?;
    Ok(all_ok)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phi_matches_known_values() {
        assert!((phi(0.0) - 0.5).abs() < 1e-7);
        assert!((phi(1.96) - 0.975).abs() < 1e-4);
        assert!((phi(-1.0) - 0.158_655).abs() < 1e-5);
    }

    #[test]
    fn a_broken_limit_fails_unless_informational() {
        let ctx = TolContext {
            method: "xcorr",
            fe_hz: 500.0,
            duration_s: 11.0,
            mode: Mode::Max,
            light_steps: 0,
        };
        let mut t = tolerances("reverse", &ctx);
        let good = StreamStats {
            n: 1000,
            valid: 0.99,
            bias_dps: Some(0.5),
            mean_truth_dps: Some(120.0),
            sigma_dps: Some(5.0),
            cv: Some(0.05),
            outliers: Some(0.0),
            sign: Some(1.0),
            rate_hz: 100.0,
            max_gap_ms: 10.0,
            latency_ms: Some(120.0),
            ..StreamStats::default()
        };
        assert!(failures(&good, &t, "x").is_empty());
        let bad = StreamStats {
            cv: Some(0.2),
            max_gap_ms: 30.0,
            ..good.clone()
        };
        let f = failures(&bad, &t, "x");
        assert_eq!(f.len(), 2, "{f:?}");
        let mut r = ScenarioResult {
            name: "reverse",
            method: "xcorr".into(),
            fe_hz: 500.0,
            flow: bad.clone(),
            rad: bad,
            tol: t.clone(),
            failures: f,
            notes: vec![],
            series: vec![],
        };
        assert!(!r.ok() && r.verdict() == "FAIL");
        t.informational = true;
        r.tol = t;
        assert!(r.ok() && r.verdict() == "INFO");
    }

    #[test]
    fn truth_lookup_and_steps() {
        let mut tr = TruthSeries::new(0.001);
        let mut irr = None;
        for i in 0..2000 {
            let of = if i < 1000 { 100.0 } else { 200.0 };
            tr.push(
                &crate::sample::Truth {
                    t_s: i as f64 * 0.001,
                    of_dps: of,
                    displacement_deg: 0.0,
                    irradiance_w_cm2: 1e-3,
                    distance_m: 0.4,
                    phase: "pattern",
                    flight: None,
                },
                &mut irr,
            );
        }
        assert_eq!(tr.at(0.9994).map(|x| x.0), Some(100.0));
        assert_eq!(tr.at(1.0004).map(|x| x.0), Some(200.0));
        assert!(tr.at(-0.1).is_none() && tr.at(2.1).is_none());
        assert_eq!(tr.jumps.len(), 1);
        assert!(tr.settling(1.05) && !tr.settling(1.5));
    }

    #[test]
    fn a_delayed_copy_of_the_truth_gives_its_lag_and_no_error() {
        let mut tr = TruthSeries::new(0.001);
        let mut irr = None;
        for i in 0..6000 {
            let t = i as f64 * 0.001;
            tr.push(
                &crate::sample::Truth {
                    t_s: t,
                    of_dps: 100.0 + 50.0 * (t * 2.0).sin(),
                    displacement_deg: 0.0,
                    irradiance_w_cm2: 1e-3,
                    distance_m: 0.4,
                    phase: "pattern",
                    flight: None,
                },
                &mut irr,
            );
        }
        let obs: Vec<Obs> = (0..600)
            .map(|k| {
                let t = k as f64 * 0.01;
                let of = 100.0 + 50.0 * ((t - 0.08) * 2.0).sin();
                Obs {
                    t,
                    of,
                    quality: 100,
                    x: 0.0,
                }
            })
            .collect();
        let sp = spec("reverse");
        let s = evaluate(&obs, &tr, &sp, 25.0);
        assert!((s.latency_ms.unwrap_or(0.0) - 80.0).abs() < 0.5, "{s:?}");
        assert!(s.sigma_dps.unwrap_or(1.0) < 0.5, "{s:?}");
        assert!((s.rate_hz - 100.0).abs() < 1e-6 && s.valid == 1.0);
        assert_eq!(s.sign, Some(1.0));
    }
}
