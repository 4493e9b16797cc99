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
//!   arrival. `time_usec` is the bridge's host clock there; a message is placed on the truth's time
//!   axis (whose origin is the instant the board started streaming: it sends sample `t` at that
//!   instant + `t`) at its `time_usec` plus one constant per output, the median delay of arrival
//!   after `time_usec`.
//!
//! **On the wire, not on arrival** (both modes): rates, gaps and the contiguity of the
//! OPTICAL_FLOW_RAD intervals are computed from the messages' own `time_usec` and
//! `integration_time_us`, never from when a reader (which a busy machine may deschedule) got them.
//! In real time the rate against the wall clock is checked as well, over at least 10 s of messages
//! and with a tolerance derived from the scheduling granularity (`stats.rs`, `tolerances.rs`).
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
//! What is compared (see [`tolerances()`] for the limits and their sources):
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
//!
//! **Rig (two-axis) scenarios** ([`CheckScenario::Rig`]: the [`crate::scenario::RIG_SCENARIOS`]
//! and the check-only `hover-dark`), fast mode only: one replay file per retina of the scenario's
//! default rig, `totflow` with one `--source replay:FILE` per retina and `--mount-yaw` the rig's
//! yaws (`hex-*`: one retina, `--lms hex` when the bridge has the option), and both axes of
//! OPTICAL_FLOW (`flow_rate_x/y`) and OPTICAL_FLOW_RAD (`integrated_x/y ÷ integration_time`)
//! compared with the truth's body flow `flow_rate_x, flow_rate_y` (`spec/two-axis.md`). The
//! statistics are defined in `rig_stats.rs`, the limits in [`rig_tolerances()`]; they get their
//! own table ([`rig_header`], [`rig_row`]) after the one-axis one.
//!
//! The parts, one job each:
//! - `scenarios.rs`: what can be checked ([`CheckScenario`]: one-axis scenarios and rig checks,
//!   with the check-only light variants);
//! - `tolerances.rs`: the limit tables ([`tolerances()`], [`rig_tolerances()`]) with their sources,
//!   the per-scenario comparison settings, and the estimator/fusion constants read from the core's
//!   defaults;
//! - `truth.rs`: the simulated truth of a run (OF, phases, steps, light steps; the rig's body flow);
//! - `decode.rs`: MAVLink frames from bytes with the `mavlink` crate's reader ([`read_v2_frames`],
//!   also used by the end-to-end tests) and the flow messages with their wire and truth times;
//! - `stats.rs`: one stream against the truth ([`StreamStats`]), broken limits, the
//!   wall-clock rate; `rig_stats.rs`: one two-axis stream against the rig truth ([`RigStats`]);
//! - `process.rs`: spawning, reading and always reaping the `totflow` child;
//! - `runners.rs`: the fast and the real-time runs of one scenario, the fast run of a rig one;
//! - `output.rs`: the tables ([`header`], [`row`]; [`rig_header`], [`rig_row`]), the details below
//!   them and the `--report` files;
//! - this file: options, errors, one scenario's verdict ([`check_scenario`],
//!   [`check_rig_scenario`]) and the whole run ([`run`]).

mod decode;
mod output;
pub(crate) mod process;
mod rig_stats;
mod runners;
mod scenarios;
mod stats;
mod tolerances;
mod truth;

use std::collections::HashMap;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::board::BoardError;
use crate::rig::RigError;
use crate::scenario::{Scenario, SimOptions};
use crate::sim::SimError;

pub use decode::{V2Frame, V2Frames, read_v2_frames};
pub use output::{header, rig_header, rig_row, row};
pub use rig_stats::{AxisStats, RigStats};
pub use scenarios::{CheckScenario, RigCheck, rig_checks};
pub use stats::StreamStats;
pub use tolerances::{
    BridgeStalls, RigTolerances, STALL_MS, TolContext, Tolerances, rig_tolerances, tolerances,
};

use decode::Decoded;
use rig_stats::{evaluate_rig, rig_failures};
use runners::{run_fast, run_realtime, run_rig_fast};
use stats::{evaluate, failures, wall_clock};
use tolerances::{RATE_HZ, WALL_MIN_SPAN_S, spec};

/// Errors of a check run.
#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    /// Scenario or simulation problem.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// Rig scenario or rig simulation problem.
    #[error(transparent)]
    Rig(#[from] RigError),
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
    /// Scenarios to run (one-axis and rig; the rig ones only in fast mode).
    pub scenarios: Vec<CheckScenario>,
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
    /// Rig scenarios (fast mode): the replay files carry the vehicle's gyro (`gyro_x_dps`,
    /// `gyro_y_dps`: what an autopilot's ATTITUDE gives `totflow` on a vehicle).
    pub gyro: bool,
    /// The `totflow` binary.
    pub totflow_bin: PathBuf,
}

impl CheckOptions {
    /// Scenario list from `NAME`, `NAME,NAME…` or `all` (the one-axis scenarios, then the rig
    /// checks: [`CheckScenario::all`]).
    pub fn scenarios_from(name: &str) -> Result<Vec<CheckScenario>, CheckError> {
        if name == "all" {
            Ok(CheckScenario::all())
        } else {
            name.split(',')
                .map(|n| CheckScenario::by_name(n.trim()))
                .collect()
        }
    }

    /// The simulation's options: the rate, seed and duration asked for.
    fn sim_options(&self) -> SimOptions {
        SimOptions {
            fe_hz: self.fe_hz,
            seed: self.seed,
            duration_s: self.duration_s,
            ..SimOptions::default()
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

/// PASS when no limit broke, INFO when only an informational scenario's did, else FAIL.
fn verdict(failures: &[String], informational: bool) -> &'static str {
    match (failures.is_empty(), informational) {
        (true, _) => "PASS",
        (false, true) => "INFO",
        (false, false) => "FAIL",
    }
}

/// True unless a non-informational limit broke.
fn held(failures: &[String], informational: bool) -> bool {
    failures.is_empty() || informational
}

impl ScenarioResult {
    /// PASS, FAIL or INFO.
    pub fn verdict(&self) -> &'static str {
        verdict(&self.failures, self.tol.informational)
    }
    /// True unless a non-informational limit broke.
    pub fn ok(&self) -> bool {
        held(&self.failures, self.tol.informational)
    }
}

/// One rig scenario's result (both axes).
#[derive(Debug, Clone)]
pub struct RigResult {
    /// Scenario name (the check's: a variant has its own).
    pub name: &'static str,
    /// Method.
    pub method: String,
    /// Sampling rate, Hz.
    pub fe_hz: f64,
    /// The rig: one mount yaw per retina, degrees.
    pub mount_yaws_deg: Vec<f64>,
    /// OPTICAL_FLOW (`flow_rate_x/y`).
    pub flow: RigStats,
    /// OPTICAL_FLOW_RAD (`integrated_x/y ÷ integration_time`).
    pub rad: RigStats,
    /// The limits.
    pub tol: RigTolerances,
    /// Limits broken (empty: pass).
    pub failures: Vec<String>,
    /// Other remarks (the bridge's summary, how long the run took).
    pub notes: Vec<String>,
    /// Simulation and bridge run, wall clock, s.
    pub wall_s: f64,
    /// Per OPTICAL_FLOW, for the report.
    series: Vec<RigSeriesRow>,
}

impl RigResult {
    /// PASS, FAIL or INFO (as [`ScenarioResult::verdict`]).
    pub fn verdict(&self) -> &'static str {
        verdict(&self.failures, self.tol.informational)
    }
    /// True unless a non-informational limit broke.
    pub fn ok(&self) -> bool {
        held(&self.failures, self.tol.informational)
    }
}

/// One OPTICAL_FLOW message of a rig scenario in the report, °/s.
#[derive(Debug, Clone)]
struct RigSeriesRow {
    t: f64,
    truth: Option<(f64, f64)>,
    flow: (f64, f64),
    quality: u8,
}

/// One OPTICAL_FLOW message in the report.
#[derive(Debug, Clone)]
struct SeriesRow {
    t: f64,
    truth: Option<f64>,
    truth_lagged: Option<f64>,
    flow: f64,
    /// The unmeasured (x) axis, °/s: its truth is 0.
    other: f64,
    quality: u8,
    phase: &'static str,
    /// In the error statistics (valid, phase kept, not settling).
    used: bool,
}

/// What an output `name` breaks as a stream over a run of `duration_s`: undecodable frames,
/// OPTICAL_FLOW_RAD intervals that do not tile time, HEARTBEAT below 1 Hz.
fn stream_failures(name: &str, d: &Decoded, duration_s: f64) -> Vec<String> {
    let mut fails = Vec::new();
    if d.bad_frames > 0 {
        fails.push(format!("{name}: {} undecodable frames", d.bad_frames));
    }
    if d.rad_not_contiguous > 0 {
        fails.push(format!(
            "OPTICAL_FLOW_RAD: {} integration intervals not contiguous",
            d.rad_not_contiguous
        ));
    }
    let hb_expected = duration_s.floor() as usize;
    if d.heartbeats + 1 < hb_expected {
        fails.push(format!(
            "HEARTBEAT: {} in {duration_s:.1} s (1 Hz expected)",
            d.heartbeats
        ));
    }
    fails
}

/// Runs one scenario and compares.
pub fn check_scenario(
    scenario: &'static Scenario,
    o: &CheckOptions,
    work: &Path,
) -> Result<ScenarioResult, CheckError> {
    let opts = o.sim_options();
    let sp = spec(scenario.name);
    let run = match o.mode {
        Mode::Max => run_fast(scenario, &opts, o, work)?,
        Mode::Realtime => run_realtime(scenario, &opts, o, &sp)?,
    };
    let fe = 1.0 / run.truth.dt;
    let duration = run.truth.duration_s();
    let tol = tolerances(
        scenario.name,
        &TolContext {
            method: &o.method,
            fe_hz: fe,
            duration_s: duration,
            mode: o.mode,
            light_steps: run.truth.light_step_times.len(),
            pixel_tau_s: run.truth.pixel_tau_s,
            stalls: run.stalls,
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
    fails.extend(stream_failures(primary_name, primary, duration));
    // In real time the bridge must also keep the rate against the wall clock (the wire times are
    // its own clock). A wall-clock property needs a long span: see `stats::wall_clock`.
    if o.mode == Mode::Realtime {
        match wall_clock(&primary.stamped_flow) {
            Some(w) => {
                let lim = tol.max_wall_rate_dev(w.span_s);
                notes.push(format!(
                    "{primary_name}: {:.2} Hz against the wall clock over {:.1} s (limit ±{:.2} %: the rate's plus one scheduling granularity at each end)",
                    w.rate_hz,
                    w.span_s,
                    lim * 100.0
                ));
                if (w.rate_hz / RATE_HZ - 1.0).abs() > lim {
                    fails.push(format!(
                        "{primary_name}: wall-clock rate {:.2} Hz over {:.1} s not within {:.2} % of {RATE_HZ} Hz",
                        w.rate_hz,
                        w.span_s,
                        lim * 100.0
                    ));
                }
            }
            None => notes.push(format!(
                "{primary_name}: wall-clock rate not measured (fewer than {WALL_MIN_SPAN_S} s of messages)"
            )),
        }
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
                other: ob.x.to_degrees(),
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

/// Runs one rig scenario (fast mode) and compares both axes of both streams with the truth.
pub fn check_rig_scenario(
    rc: &RigCheck,
    o: &CheckOptions,
    work: &Path,
) -> Result<RigResult, CheckError> {
    if o.mode != Mode::Max {
        return Err(CheckError::Usage(format!(
            "{}: rig scenarios run in fast mode only (--speed max)",
            rc.name
        )));
    }
    let opts = o.sim_options();
    let wall = Instant::now();
    let run = run_rig_fast(rc, &opts, o, work)?;
    let wall_s = wall.elapsed().as_secs_f64();
    let fe = 1.0 / run.truth.dt;
    let duration = run.truth.duration_s();
    let tol = rig_tolerances(
        rc.name,
        &TolContext {
            method: &o.method,
            fe_hz: fe,
            duration_s: duration,
            mode: o.mode,
            light_steps: 0,
            pixel_tau_s: crate::pixel::PixelConfig::default().tau_s,
            stalls: BridgeStalls::default(),
        },
    );
    let d = &run.decoded;
    let flow = evaluate_rig(&d.flow, &run.truth);
    let rad = evaluate_rig(&d.rad, &run.truth);
    let mut fails = rig_failures(&flow, &tol, "OPTICAL_FLOW");
    fails.extend(rig_failures(&rad, &tol, "OPTICAL_FLOW_RAD"));
    fails.extend(stream_failures("file", d, duration));
    let mut notes = run.notes;
    if let Some(level) = rc.irradiance_w_cm2 {
        notes.push(format!(
            "light: {level:e} W/cm² (the {} flight and flicker; check-only variant)",
            rc.rig.name
        ));
    }
    notes.push(format!(
        "took {wall_s:.2} s wall (simulation of {duration:.1} s + totflow --speed max)"
    ));
    let series = d
        .flow
        .iter()
        .map(|ob| RigSeriesRow {
            t: ob.t,
            truth: run.truth.at(ob.t),
            flow: (ob.x.to_degrees(), -ob.of),
            quality: ob.quality,
        })
        .collect();
    Ok(RigResult {
        name: rc.name,
        method: o.method.clone(),
        fe_hz: fe,
        mount_yaws_deg: rc.mount_yaws_deg().to_vec(),
        flow,
        rad,
        tol,
        failures: fails,
        notes,
        wall_s,
        series,
    })
}

fn table_err(source: io::Error) -> CheckError {
    CheckError::Io {
        what: "writing the table".into(),
        source,
    }
}

/// Checks `items` in turn, printing each one's row as soon as it is known, and returns their
/// results; `all_ok` keeps whether each held. The first check that fails stops the table and is
/// left in `outcome` (the caller cleans up before returning it); a failed write returns at once.
fn check_each<S, R>(
    out: &mut dyn Write,
    items: &[S],
    check: impl Fn(&S) -> Result<R, CheckError>,
    row: fn(&R) -> String,
    ok: fn(&R) -> bool,
    all_ok: &mut bool,
    outcome: &mut Result<(), CheckError>,
) -> Result<Vec<R>, CheckError> {
    let mut results = Vec::new();
    for s in items {
        match check(s) {
            Ok(r) => {
                writeln!(out, "{}", row(&r)).map_err(table_err)?;
                out.flush().map_err(table_err)?;
                *all_ok &= ok(&r);
                results.push(r);
            }
            Err(e) => {
                *outcome = Err(e);
                break;
            }
        }
    }
    Ok(results)
}

/// Runs every scenario, prints the tables to `out` (the one-axis table, then the rig table),
/// writes the report; returns true when every non-informational scenario held its tolerances.
///
/// Rig scenarios run in fast mode only: with `--speed realtime`, `all` means the one-axis
/// scenarios (a line says the rig ones were left out), and naming a rig scenario is an error.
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
    let axis: Vec<&'static Scenario> = o
        .scenarios
        .iter()
        .filter_map(|s| match s {
            CheckScenario::Axis(a) => Some(*a),
            CheckScenario::Rig(_) => None,
        })
        .collect();
    let mut rigs: Vec<RigCheck> = o
        .scenarios
        .iter()
        .filter_map(|s| match s {
            CheckScenario::Rig(r) => Some(*r),
            CheckScenario::Axis(_) => None,
        })
        .collect();
    let mut left_out = None;
    if o.mode != Mode::Max && !rigs.is_empty() {
        let names = |v: &[CheckScenario]| v.iter().map(CheckScenario::name).collect::<Vec<_>>();
        let is_all = names(&o.scenarios) == names(&CheckScenario::all());
        if !is_all {
            return Err(CheckError::Usage(format!(
                "{}: rig scenarios run in fast mode only (--speed max)",
                rigs.iter().map(|r| r.name).collect::<Vec<_>>().join(", ")
            )));
        }
        left_out = Some(rigs.len());
        rigs.clear();
    }
    let mut all_ok = true;
    let mut outcome = Ok(());
    if !axis.is_empty() {
        writeln!(out, "{}", header()).map_err(table_err)?;
    }
    let results = check_each(
        out,
        &axis,
        |s| check_scenario(s, o, &work),
        row,
        ScenarioResult::ok,
        &mut all_ok,
        &mut outcome,
    )?;
    let rig_results = if outcome.is_ok() && !rigs.is_empty() {
        if !axis.is_empty() {
            writeln!(out).map_err(table_err)?;
        }
        writeln!(out, "{}", rig_header()).map_err(table_err)?;
        check_each(
            out,
            &rigs,
            |rc| check_rig_scenario(rc, o, &work),
            rig_row,
            RigResult::ok,
            &mut all_ok,
            &mut outcome,
        )?
    } else {
        Vec::new()
    };
    let _ = std::fs::remove_dir_all(&work);
    outcome?;
    writeln!(out).map_err(table_err)?;
    output::write_details(out, &results).map_err(table_err)?;
    output::write_rig_details(out, &rig_results).map_err(table_err)?;
    if let Some(n) = left_out {
        writeln!(
            out,
            "rig scenarios: {n} left out (they run in fast mode only, --speed max)"
        )
        .map_err(table_err)?;
    }
    if !rig_results.is_empty() {
        let total: f64 = rig_results.iter().map(|r| r.wall_s).sum();
        writeln!(
            out,
            "rig scenarios: {} in {total:.1} s wall",
            rig_results.len()
        )
        .map_err(table_err)?;
    }
    if let Some(dir) = &o.report_dir {
        output::write_report(dir, &results, o.mode)?;
        output::write_rig_report(dir, &rig_results)?;
        writeln!(out, "report: {}", dir.display()).map_err(table_err)?;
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
    .map_err(table_err)?;
    Ok(all_ok)
}
