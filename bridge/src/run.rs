//! The pump: feeds → estimator → fusion → rig → peripheral → links, plus inbound MAVLink from
//! every link, logs, the live status line and the summary. Time comes from the [`Pacer`] of the
//! speed mode (the only clock reads are there and in the wall-clock timing statistics).
//!
//! Time bases: in `max` everything follows sample time. Paced (real time or a factor) file and
//! simulator sources are released at the wall time their timestamps ask for and the schedule runs
//! on the same mapping. A live board has its own clock: its timestamps drive the estimator (exact
//! sample spacing), while the fusion and the schedule run on the host's monotonic clock, each
//! measurement stamped with the host time of the pass that took its sample in — so messages keep
//! their rate (with quality falling to 0) while the board is unplugged.

use std::fs::File;
use std::io::{BufWriter, IsTerminal, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::MavMessage;
use nalgebra::Vector2;
use totflow_core::rates::RateHistory;
use totflow_core::rig::{GainSource, Rig, RigConfig, RigEstimate, RotDelta};
use totflow_core::{
    Estimate, Estimator, Fusion, Measurement, MethodKind, Sample, SlowEstimate, TimeUs,
};

use crate::config::{RunConfig, Speed};
use crate::link::{self, Link, LinkStats};
use crate::machine::{Snapshot, Taken};
use crate::pacer::{Event, Feed, Mapping, Pacer};
use crate::params::{self, ParamFile, Params, Setting};
use crate::peripheral::{Emitted, MessageSet, Peripheral, PeripheralStats, Transmit};
use crate::signing::{self, Signer, Verifier};
use crate::source::{self, SourceStats};

/// A latency histogram with 1 µs bins up to 100 ms (exact percentiles, no allocation per value).
#[derive(Clone, Debug)]
pub struct Hist {
    bins: Vec<u32>,
    n: u64,
}

impl Default for Hist {
    fn default() -> Self {
        Hist {
            bins: vec![0; 100_001],
            n: 0,
        }
    }
}

impl Hist {
    /// Adds one value in µs (clamped to 0…100 ms).
    pub fn add(&mut self, us: i64) {
        let i = us.clamp(0, 100_000) as usize;
        self.bins[i] = self.bins[i].saturating_add(1);
        self.n += 1;
    }
    /// The `q` quantile in µs (`None` when empty).
    pub fn quantile(&self, q: f64) -> Option<u32> {
        if self.n == 0 {
            return None;
        }
        let target = ((self.n as f64) * q).ceil().max(1.0) as u64;
        let mut acc = 0u64;
        for (i, &c) in self.bins.iter().enumerate() {
            acc += u64::from(c);
            if acc >= target {
                return Some(i as u32);
            }
        }
        Some(100_000)
    }
    fn show(&self) -> String {
        match (self.quantile(0.5), self.quantile(0.99), self.quantile(1.0)) {
            (Some(a), Some(b), Some(c)) => {
                format!("p50 {a} µs, p99 {b} µs, max {c} µs ({} values)", self.n)
            }
            _ => "no data".into(),
        }
    }
}

/// Wall-clock timing of a paced or live run.
#[derive(Clone, Debug, Default)]
pub struct Timing {
    /// From taking a sample in to its measurements being in the fusion.
    pub processing: Hist,
    /// From a message's due time to its hand-over to every output.
    pub lateness: Hist,
    /// Age of the newest sample when a flow message is handed to the outputs
    /// (sample to wire: waiting for the message slot + processing + lateness).
    pub sample_to_wire: Hist,
    /// Passes that found a message due a whole period or more ago (the missed slots are
    /// skipped, not burst).
    pub stalls: Stalls,
}

/// Where the schedule fell behind by a whole period or more: how long, and what the machine took
/// of it over the passes that found them ([`crate::machine`]): the bridge's thread runnable but
/// waiting for a CPU (Linux `/proc/thread-self/schedstat`), its timed waits woken late, the
/// hypervisor's steal from the CPUs. The rest was the bridge's own: blocked in a call, or
/// computing.
#[derive(Clone, Copy, Debug, Default)]
pub struct Stalls {
    /// How many.
    pub count: u64,
    /// The longest, µs late.
    pub longest_us: i64,
    /// All of them, µs late.
    pub total_us: i64,
    /// What the machine took over the passes that found them, µs (see [`Taken`]; `None`s:
    /// not measurable here).
    pub taken: Taken,
}

impl Stalls {
    fn show(&self) -> String {
        if self.count == 0 {
            return "0".into();
        }
        let ms = |us: Option<i64>, what: &str| {
            us.map_or_else(
                || format!("{what} not measurable"),
                |w| format!("{:.1} ms {what}", w as f64 * 1e-3),
            )
        };
        let t = &self.taken;
        format!(
            "{} (longest {:.1} ms, {:.1} ms in all, {}, {}, {})",
            self.count,
            self.longest_us as f64 * 1e-3,
            self.total_us as f64 * 1e-3,
            ms(t.cpu_wait_us, "of it waiting for a CPU"),
            ms(Some(t.late_wake_us), "woken late"),
            ms(t.stolen_us, "stolen from a CPU by the hypervisor"),
        )
    }

    /// Counts one stall `late_us` long, over which the machine took `taken`.
    fn add(&mut self, late_us: i64, taken: Taken) {
        let sum = |a: Option<i64>, b: Option<i64>| {
            if self.count == 0 {
                b
            } else {
                a.zip(b).map(|(a, b)| a + b)
            }
        };
        self.taken = Taken {
            cpu_wait_us: sum(self.taken.cpu_wait_us, taken.cpu_wait_us),
            late_wake_us: self.taken.late_wake_us + taken.late_wake_us,
            stolen_us: sum(self.taken.stolen_us, taken.stolen_us),
        };
        self.count += 1;
        self.longest_us = self.longest_us.max(late_us);
        self.total_us += late_us;
    }
}

/// What a run did, for the summary and the tests.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    /// Samples handed to the estimator.
    pub samples: u64,
    /// Bad input skipped: malformed rows, corrupt frames, bad values, rejected timestamps.
    pub bad_input: u64,
    /// Thresholding measurements.
    pub threshold_measurements: u64,
    /// Cross-correlation measurements.
    pub xcorr_measurements: u64,
    /// Time-of-travel measurements dropped by the light-change gate (all retinas).
    pub light_gated: u64,
    /// Cross-correlation measurements dropped by the energy-transient test (all retinas;
    /// `EstimatorConfig::max_energy_ratio`: a shadow's edge).
    pub energy_transient: u64,
    /// Samples whose common mode was subtracted (all retinas).
    pub common_mode_rejected: u64,
    /// Of those, samples the zero-delay test caught (light reaching every pixel at once).
    pub common_mode_zero_delay: u64,
    /// Samples from which a line of the common mode (aliased flicker) was taken out (all
    /// retinas; `EstimatorConfig::line_cancel`).
    pub line_cancelled: u64,
    /// Cross-correlation argmaxes dropped as ambiguous or without a distinct peak (all
    /// retinas; `XcorrConfig::reject_ambiguous`, `min_peak_contrast`).
    pub xcorr_no_peak: u64,
    /// Flow messages in which the slow method vetoed a retina's time of travel
    /// (`RigConfig::slow_veto_ratio`), summed over retinas.
    pub slow_vetoes: u64,
    /// Lattice time-of-travel events (`totflow_core::lattice`): taken by the rig's translation
    /// track, and gated out as chance matches.
    pub lattice_accepted: u64,
    /// See `lattice_accepted`.
    pub lattice_gated: u64,
    /// Messages sent, by type, and inbound counters.
    pub peripheral: PeripheralStats,
    /// Per output: description and counters.
    pub links: Vec<(String, LinkStats)>,
    /// Per source: description and counters.
    pub sources: Vec<(String, SourceStats)>,
    /// Duration in the schedule's time base, s.
    pub duration_s: f64,
    /// Wall-clock timing (paced and live runs only).
    pub timing: Option<Timing>,
    /// Schedule times of the first and last scheduled flow message.
    pub flow_span: Option<(TimeUs, TimeUs)>,
    /// Scheduled flow messages (OPTICAL_FLOW, or OPTICAL_FLOW_RAD when only that is on).
    pub flow_ticks: u64,
    /// Per retina: the slow method's gain in use, where it comes from, the time-of-travel
    /// calibration's consistency (R²) and the gyro calibration (gain, standard error).
    pub slow_gains: Vec<SlowGainReport>,
    /// With signing: the last signing timestamp used.
    pub signing_timestamp: Option<u64>,
}

impl Summary {
    /// Achieved flow-message rate over the run, Hz (from the schedule times of the messages).
    pub fn flow_rate_hz(&self) -> f64 {
        // n messages span n − 1 periods between the first and the last.
        let n = self.flow_ticks.saturating_sub(1) as f64;
        match self.flow_span {
            Some((a, b)) if b > a => n / ((b - a) as f64 * 1e-6),
            _ => 0.0,
        }
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "totflow summary ({:.2} s)", self.duration_s)?;
        writeln!(f, "  samples in          {}", self.samples)?;
        writeln!(f, "  bad input skipped   {}", self.bad_input)?;
        for (name, s) in &self.sources {
            // A board's sequence numbers count the frames that never arrived whole (a corrupt
            // frame, bytes lost in a cable pulled out) — what "bad input" cannot see.
            writeln!(
                f,
                "  source {name}: {} samples, {} bad skipped, {} frames missing by sequence, reopened {} time(s)",
                s.samples, s.bad, s.missing, s.reconnects
            )?;
        }
        writeln!(
            f,
            "  measurements        {} xcorr, {} threshold",
            self.xcorr_measurements, self.threshold_measurements
        )?;
        if self.common_mode_rejected > 0 {
            writeln!(
                f,
                "  common mode removed {} samples ({} by the zero-delay test: light reaching every pixel at once)",
                self.common_mode_rejected, self.common_mode_zero_delay
            )?;
        }
        if self.line_cancelled > 0 {
            writeln!(
                f,
                "  flicker line        taken out of {} samples (one frequency common to all pixels: aliased flicker)",
                self.line_cancelled
            )?;
        }
        if self.xcorr_no_peak > 0 {
            writeln!(
                f,
                "  xcorr no clear peak {} argmaxes dropped (ambiguous, or no better than no delay)",
                self.xcorr_no_peak
            )?;
        }
        if self.slow_vetoes > 0 {
            writeln!(
                f,
                "  slow-method veto    {} retina-ticks of time of travel overruled",
                self.slow_vetoes
            )?;
        }
        if self.lattice_accepted + self.lattice_gated > 0 {
            writeln!(
                f,
                "  lattice events      {} taken, {} gated out (hover translation track)",
                self.lattice_accepted, self.lattice_gated
            )?;
        }
        if self.light_gated > 0 {
            writeln!(f, "  light-change gated  {} measurements", self.light_gated)?;
        }
        if self.energy_transient > 0 {
            writeln!(
                f,
                "  energy transients   {} measurements (an edge far stronger than the texture)",
                self.energy_transient
            )?;
        }
        let c = &self.peripheral;
        writeln!(
            f,
            "  messages sent       {} OPTICAL_FLOW, {} OPTICAL_FLOW_RAD, {} HEARTBEAT",
            c.flow_sent, c.flow_rad_sent, c.heartbeat_sent
        )?;
        writeln!(f, "  achieved flow rate  {:.2} Hz", self.flow_rate_hz())?;
        writeln!(
            f,
            "  commands answered   {} ({} unsupported), inbound ignored {}",
            c.commands, c.unsupported, c.ignored
        )?;
        writeln!(
            f,
            "  body rates taken    {} (asked the autopilot {} times)",
            c.rates_taken, c.rate_requests
        )?;
        let r = &c.rejected;
        writeln!(
            f,
            "  inbound refused     {} ATTITUDE, {} HIGHRES_IMU, {} SCALED_IMU, {} DISTANCE_SENSOR",
            r.attitude, r.highres_imu, r.scaled_imu, r.distance_sensor
        )?;
        if c.param_values_sent + c.param_sets + c.param_sets_refused + c.param_unknown > 0 {
            writeln!(
                f,
                "  parameters          {} PARAM_VALUE sent, {} set, {} refused, {} unknown asked",
                c.param_values_sent, c.param_sets, c.param_sets_refused, c.param_unknown
            )?;
        }
        if let Some(ts) = self.signing_timestamp {
            writeln!(
                f,
                "  signing             every frame signed (last timestamp {ts}); inbound refused: {} unsigned, {} bad signature or replay",
                c.unsigned_refused, c.bad_signature
            )?;
        }
        if let Some(t) = &self.timing {
            writeln!(f, "  timing: sample processing   {}", t.processing.show())?;
            writeln!(f, "  timing: message lateness    {}", t.lateness.show())?;
            writeln!(
                f,
                "  timing: sample to wire      {}",
                t.sample_to_wire.show()
            )?;
            writeln!(f, "  timing: stalls              {}", t.stalls.show())?;
        }
        for (i, (g, source, c, gyro)) in self.slow_gains.iter().enumerate() {
            writeln!(
                f,
                "  retina {i}: slow method gain {g:.2} ({}){}{}",
                match source {
                    GainSource::Gyro => "calibrated by the gyro",
                    GainSource::TimeOfTravel => "calibrated by time of travel",
                    GainSource::Prior => "prior",
                },
                c.map_or(String::new(), |c| format!(
                    "; time-of-travel calibration R² {c:.2}"
                )),
                gyro.map_or(String::new(), |(g, se)| format!(
                    "; gyro calibration {g:.2} ± {se:.2}"
                ))
            )?;
        }
        for (name, s) in &self.links {
            writeln!(
                f,
                "  out {name}: {} frames sent, {} dropped, {} send errors, {} received, {} bad",
                s.frames_sent, s.frames_dropped, s.send_errors, s.frames_received, s.bad_frames
            )?;
        }
        Ok(())
    }
}

fn create_log(path: &std::path::Path, header: &str) -> anyhow::Result<BufWriter<File>> {
    let f =
        File::create(path).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", path.display()))?;
    let mut w = BufWriter::new(f);
    writeln!(w, "{header}")?;
    Ok(w)
}

/// One retina: its estimator and fusions (its mounting is in the rig), and its newest
/// slow-method estimate.
struct Retina {
    est: Estimator,
    /// One fusion per direction its LMSs point in (`--lms hex`: the rows, the 120° and the 60°
    /// pairs; [`totflow_core::retina::lms_direction`]), each the rig's channel
    /// [`Rig::channel`]`(retina, direction)`.
    fusions: Vec<Fusion>,
    slow: Option<SlowEstimate>,
    /// The rotation `slow` saw (rates through its window), looked up once when it arrived.
    slow_rot_seen: Option<(f64, f64)>,
}

/// A slow-method estimate older than this is not used, µs (its output period is 20 ms).
const SLOW_MAX_AGE_US: i64 = 100_000;

struct Status {
    printed: bool,
    next: Instant,
    meas_at_last: u64,
    flow_at_last: u64,
    last: Instant,
}

/// Everything the pump owns.
struct Pump {
    retinas: Vec<Retina>,
    rig: Rig,
    /// Each rig channel's latest fused estimate and fresh slow estimate (scratch, one per
    /// channel: a retina's rows, and with `--lms hex` its diagonal directions after every
    /// retina's rows; a diagonal channel has no slow estimate).
    estimates: Vec<Estimate>,
    slows: Vec<Option<SlowEstimate>>,
    last_rig: RigEstimate,
    periph: Peripheral,
    links: Vec<Box<dyn Link>>,
    meas_log: Option<BufWriter<File>>,
    fused_log: Option<BufWriter<File>>,
    slow_log: Option<BufWriter<File>>,
    /// Live runs: the host clock, on which measurements are stamped when their sample is taken in.
    live_clock: Option<Mapping>,
    /// Wall time of tlog stamps when paced at real time (sample time otherwise).
    wall_tlog: Option<(Instant, u64)>,
    map: Option<Mapping>,
    last_est: Estimate,
    sum: Summary,
    status: Option<Status>,
    timing: Option<Timing>,
    /// Wall instant of the newest sample taken in (paced and live).
    last_sample_wall: Option<Instant>,
    /// The newest sample's instant when the previous flow message left.
    last_flow_sample: Option<Instant>,
    /// The machine's counters at the previous `emit_due` (paced and live runs).
    machine_prev: Option<Snapshot>,
    started: bool,
    /// The body rates over the last seconds (a replay's gyro columns, the autopilot's
    /// ATTITUDE/IMU), to compare the slow method with the rotation it saw
    /// ([`Rig::calibrate_gyro`]).
    rate_hist: RateHistory,
    /// Per retina, scratch: the gyro's corrections of its estimates (see `emit_due`).
    rot_delta: Vec<RotDelta>,
    /// The estimators' configuration (its method changes with `TF_METHOD`).
    est_cfg: totflow_core::EstimatorConfig,
    /// `--params FILE`.
    param_file: Option<ParamFile>,
    /// With signing: where the last timestamp is kept, and when it was last written.
    sign_state: Option<(std::path::PathBuf, Instant)>,
}

/// One retina's slow-method gain in the summary: the gain in use, where it comes from, the
/// time-of-travel calibration's R² and the gyro calibration (gain, standard error).
pub type SlowGainReport = (f64, GainSource, Option<f64>, Option<(f64, f64)>);

/// The signing timestamp is written this often (and at the end); a restart starts this much past
/// the one written, so it never repeats one sent after the last write.
const SIGN_SAVE_EVERY: Duration = Duration::from_secs(10);
/// [`SIGN_SAVE_EVERY`] in signing-timestamp units (10 µs), plus a second of margin.
const SIGN_RESTART_STEP: u64 = 11 * 100_000;

/// Body-rate samples kept: 4 s of a replay's 1 kHz gyro, a minute of 50 Hz ATTITUDE.
const RATE_HISTORY_LEN: usize = 4096;
/// Two body-rate samples farther apart than this are not interpolated across, µs.
const RATE_MAX_GAP_US: i64 = 100_000;

impl Pump {
    /// Timestamp for tlog: wall clock when paced at real time or slower, schedule time otherwise.
    fn tlog_us(&self, now: TimeUs) -> u64 {
        match self.wall_tlog {
            Some((start, epoch_us)) => epoch_us + start.elapsed().as_micros() as u64,
            None => now.0.max(0) as u64,
        }
    }

    fn event(&mut self, i: usize, ev: Event) -> anyhow::Result<()> {
        match ev {
            Event::Sample(s) => self.process(i, &s),
            Event::Restart => {
                tracing::info!("source {i}: the board restarted (new time base)");
                self.retinas[i].est.restart_time_base();
                Ok(())
            }
            Event::Bad(n, why) => {
                self.sum.bad_input += n;
                tracing::debug!("skipped: {why}");
                Ok(())
            }
            Event::Rates(t, p, q) => {
                // A live board's clock is mapped onto the host's, as its samples are.
                let t = self.live_clock.map_or(t, |m| m.sample_time(Instant::now()));
                self.rate_hist.push(t, p, q);
                Ok(())
            }
        }
    }

    /// One slow-method estimate of retina `retina`, with the body rates it saw (rad/s).
    fn log_slow(
        &mut self,
        retina: usize,
        e: &SlowEstimate,
        seen: Option<(f64, f64)>,
    ) -> anyhow::Result<()> {
        let Some(w) = &mut self.slow_log else {
            return Ok(());
        };
        let (p, q) = seen.map_or((String::new(), String::new()), |(p, q)| {
            (
                format!("{:.4}", p.to_degrees()),
                format!("{:.4}", q.to_degrees()),
            )
        });
        writeln!(
            w,
            "{:.6},{retina},{:.6},{:.4},{:.4},{:.4},{:.4},{},{},{p},{q},{:.4}",
            e.t.as_secs_f64(),
            e.described.as_secs_f64(),
            e.v_dps[0],
            e.v_dps[1],
            e.cov_dps2[0][0].max(0.0).sqrt(),
            e.cov_dps2[1][1].max(0.0).sqrt(),
            u8::from(e.measured),
            u8::from(e.valid),
            e.unexplained_dps,
        )?;
        Ok(())
    }

    fn log_measurement(&mut self, retina: usize, m: &Measurement) -> anyhow::Result<()> {
        if let Some(w) = &mut self.meas_log {
            writeln!(
                w,
                "{:.6},{},{},{},{},{},{:.6}",
                m.t.as_secs_f64(),
                m.lms,
                m.method.as_str(),
                m.of_dps,
                m.score,
                retina,
                m.described.as_secs_f64()
            )?;
        }
        Ok(())
    }

    fn process(&mut self, i: usize, s: &Sample) -> anyhow::Result<()> {
        let t_in = (self.timing.is_some() || self.live_clock.is_some()).then(Instant::now);
        let host = self.live_clock.zip(t_in).map(|(m, w)| m.sample_time(w));
        self.sum.samples += 1;
        self.retinas[i].est.handle_sample(s);
        // The estimator's light changes and energy transients, in host time as the
        // measurements are.
        let to_host = |t: TimeUs| host.map_or(t, |h| h + -(s.t - t));
        let r = &mut self.retinas[i];
        if let Some(t) = r.est.poll_light_change().map(to_host) {
            r.fusions.iter_mut().for_each(|f| f.light_changed(t));
        }
        if let Some(t) = r.est.poll_energy_transient().map(to_host) {
            r.fusions.iter_mut().for_each(|f| f.energy_transient(t));
        }
        while let Some(m) = self.retinas[i].est.poll_measurement() {
            match m.method {
                MethodKind::Threshold => self.sum.threshold_measurements += 1,
                MethodKind::Xcorr => self.sum.xcorr_measurements += 1,
            }
            self.log_measurement(i, &m)?;
            let mut fm = m;
            if let Some(h) = host {
                // Board time → host time, keeping how far back the measurement looks.
                fm.described = h + -(m.t - m.described);
                fm.t = h;
            }
            // The rotation along this LMS's direction when the measurement's moment was: the
            // fusion swaps it for the present one (`Fusion::estimate_with_rotation`).
            let d = totflow_core::retina::lms_direction(usize::from(m.lms));
            let (Some(ch), Some(f)) = (self.rig.channel(i, d), self.retinas[i].fusions.get_mut(d))
            else {
                continue;
            };
            let u = self.rig.mounts()[ch].axis();
            let rot = self
                .rate_hist
                .at(fm.described)
                .map_or(f64::NAN, |(p, q)| u.dot(&Vector2::new(p, q)).to_degrees());
            f.push_with_rotation(&fm, rot);
        }
        while let Some(mut l) = self.retinas[i].est.poll_lattice() {
            if let Some(h) = host {
                // Board time → host time, as for the measurements (the event's frame lies a
                // little before the sample that completed it).
                l.t = h + -(s.t - l.t);
            }
            // The rotation over the event's lag, to leave the translation.
            let tau_us = (l.tau_s * 1e6).round() as i64;
            let rot = self.rate_hist.mean_between(l.t + -tau_us, l.t);
            self.rig.lattice_event(i, &l, rot);
        }
        if let Some(mut e) = self.retinas[i].est.poll_slow() {
            if let Some(h) = host {
                e.described = h + -(e.t - e.described);
                e.t = h;
            }
            // The rotation as the slow method saw it: through its forgetting window, which
            // ends where `described` starts its window's mean age.
            let tau = self.retinas[i].est.config().slow.window_s;
            let tau_us = (tau * 1e6).round() as i64;
            let seen = self.rate_hist.window_mean(e.described + tau_us, tau_us);
            if let Some(r) = seen {
                self.rig.calibrate_gyro(i, &e, r);
            }
            self.log_slow(i, &e, seen)?;
            self.retinas[i].slow = Some(e);
            self.retinas[i].slow_rot_seen = seen;
        }
        if let (Some(t_in), Some(t)) = (t_in, &mut self.timing) {
            t.processing.add(t_in.elapsed().as_micros() as i64);
            self.last_sample_wall = Some(t_in);
        }
        Ok(())
    }

    /// Emits every message due at or before `now`.
    fn emit_due(&mut self, now: TimeUs) -> anyhow::Result<()> {
        let machine = self.timing.is_some().then(Snapshot::now);
        let mut stall_seen = false;
        while let Some(mut due) = self.periph.next_due() {
            if due > now {
                break;
            }
            // Paced or live and late by a whole period (the process was descheduled): skip the
            // missed slots rather than send them in a burst. The peripheral's schedules advance
            // by whole periods past `now` (no drift); the OPTICAL_FLOW_RAD interval stretches
            // over the stall, so it stays contiguous. In `max` every slot is sent (sample time
            // is not late).
            if self.map.is_some() && now - due >= self.periph.shortest_period_us() {
                if !stall_seen && let (Some(t), Some(m)) = (&mut self.timing, &machine) {
                    stall_seen = true;
                    let taken = self.machine_prev.map(|p| m.since(&p)).unwrap_or_default();
                    t.stalls.add(now - due, taken);
                }
                due = now;
            }
            if let Some((t, p, q)) = self.periph.latest_rates() {
                self.rate_hist.push(t, p, q);
            }
            let rates = self
                .periph
                .body_rates(due)
                .or_else(|| self.rate_hist.at(due));
            for (i, r) in self.retinas.iter_mut().enumerate() {
                for (d, f) in r.fusions.iter_mut().enumerate() {
                    let Some(ch) = self.rig.channel(i, d) else {
                        continue;
                    };
                    let m = self.rig.mounts()[ch];
                    let rot_now =
                        rates.map(|(p, q)| m.axis().dot(&Vector2::new(p, q)).to_degrees());
                    self.estimates[ch] = f.estimate_with_rotation(due, rot_now);
                    self.slows[ch] = if d == 0 {
                        r.slow
                            .filter(|s| due >= s.t && due - s.t <= SLOW_MAX_AGE_US)
                    } else {
                        None
                    };
                }
            }
            self.rig.calibrate(&self.estimates, &self.slows);
            // The gyro brings each estimate to the present (`Rig::estimate_compensated`).
            self.rot_delta.clear();
            if let Some((p, q)) = rates {
                let now = Vector2::new(p, q);
                let seen = |r: Option<(f64, f64)>| r.map(|(p, q)| now - Vector2::new(p, q));
                for (i, (e, s)) in self.estimates.iter().zip(&self.slows).enumerate() {
                    // A fresh fused estimate is at the present rotation already (its
                    // measurements were swapped in the fusion); a held one carries the
                    // rotation of when it was fused.
                    let tot = (e.valid && e.n_used == 0)
                        .then(|| seen(self.rate_hist.at(e.rotation_at)))
                        .flatten();
                    let slow = s.and(self.retinas.get(i).and_then(|r| seen(r.slow_rot_seen)));
                    self.rot_delta.push((tot, slow));
                }
            }
            self.rig.advance(due, &self.estimates, &self.slows);
            let rig =
                self.rig
                    .estimate_compensated(&self.estimates, &self.slows, rates, &self.rot_delta);
            let em = self.periph.handle_timeout(due, &rig.flow);
            self.last_est = self.estimates[0];
            self.sum.slow_vetoes += u64::from(rig.vetoed);
            self.last_rig = rig;
            self.account(due, &em)?;
            self.transmit(due);
            if let (Some(m), Some(t)) = (self.map, &mut self.timing) {
                let wall = Instant::now();
                t.lateness
                    .add(wall.saturating_duration_since(m.wall(due)).as_micros() as i64);
                // Only messages that carry a sample newer than the previous message's (not those
                // sent while a board is away).
                if em.flow > 0
                    && let Some(ls) = self.last_sample_wall
                {
                    if self.last_flow_sample != Some(ls) {
                        t.sample_to_wire
                            .add(wall.saturating_duration_since(ls).as_micros() as i64);
                    }
                    self.last_flow_sample = Some(ls);
                }
            }
        }
        if machine.is_some() {
            self.machine_prev = machine;
        }
        Ok(())
    }

    /// Counts a scheduled tick's messages and logs the fused estimate it carried.
    fn account(&mut self, due: TimeUs, em: &Emitted) -> anyhow::Result<()> {
        let m = self.periph.stats();
        // The flow span follows OPTICAL_FLOW, or OPTICAL_FLOW_RAD when OPTICAL_FLOW is off.
        let ticked = if m.flow_sent > 0 {
            em.flow > 0
        } else {
            em.flow_rad > 0
        };
        if ticked {
            let first = self.sum.flow_span.map_or(due, |s| s.0);
            self.sum.flow_span = Some((first, due));
            self.sum.flow_ticks += 1;
        }
        if em.any_flow()
            && let Some(w) = &mut self.fused_log
        {
            // Retina 0's fused estimate (the columns of files.md), then what was sent.
            let e = &self.estimates[0];
            let f = &self.last_rig.flow;
            writeln!(
                w,
                "{:.6},{},{},{},{},{},{},{:.6},{:.6},{},{}",
                due.as_secs_f64(),
                e.of_dps,
                if e.valid { e.quality } else { 0 },
                e.n_used,
                e.spread_dps,
                e.age_s,
                u8::from(e.valid),
                f.x_rad_s,
                f.y_rad_s,
                f.quality,
                self.last_rig.axes
            )?;
        }
        Ok(())
    }

    /// Writes every queued frame to its links (encoded once by the peripheral).
    fn transmit(&mut self, now: TimeUs) {
        let t_us = self.tlog_us(now);
        while let Some(Transmit { dest, bytes, .. }) = self.periph.poll_transmit() {
            for (i, l) in self.links.iter_mut().enumerate() {
                if dest.includes(i) {
                    // Send errors are counted inside the link; a bad link never stops the others.
                    if let Err(e) = l.send(t_us, &bytes) {
                        tracing::debug!("{}: {e}", l.describe());
                    }
                }
            }
        }
        while let Some(n) = self.periph.poll_notice() {
            tracing::warn!(
                "refusing {} from {}/{}: {} (counted; logged once per peer)",
                n.message,
                n.sysid,
                n.compid,
                n.reason
            );
        }
    }

    fn inbound(&mut self, now: TimeUs) {
        for i in 0..self.links.len() {
            // Bounded per pass so a flood on one link cannot starve the schedule.
            for _ in 0..64 {
                let Some(inb) = self.links[i].try_recv_frame() else {
                    break;
                };
                let em = self.periph.handle_inbound(now, i, &inb);
                if em.acks > 0
                    && let MavMessage::COMMAND_LONG(c) = &inb.msg
                {
                    tracing::info!(
                        "command {:?} from {}/{} on {}{}",
                        c.command,
                        inb.header.system_id,
                        inb.header.component_id,
                        self.links[i].describe(),
                        if inb.signature.is_some() {
                            " (signed)"
                        } else {
                            ""
                        }
                    );
                }
            }
        }
        self.apply_changes();
        self.transmit(now);
    }

    /// Applies the settings PARAM_SET changed that live outside the peripheral, and keeps them.
    fn apply_changes(&mut self) {
        let mut changed = false;
        while let Some(s) = self.periph.poll_change() {
            changed = true;
            let Some(v) = self.periph.params().and_then(|p| p.value(s)) else {
                continue;
            };
            let name = self.periph.params().map_or(String::new(), |p| p.name_of(s));
            tracing::info!("{name} set to {v} over MAVLink");
            match s {
                Setting::MinQuality => {
                    for r in &mut self.retinas {
                        r.fusions
                            .iter_mut()
                            .for_each(|f| f.set_min_quality(v as u8));
                    }
                }
                Setting::Method => {
                    let cfg = totflow_core::EstimatorConfig {
                        method: params::method_of_code(v),
                        ..self.est_cfg
                    };
                    match cfg.validate() {
                        Ok(()) => {
                            self.est_cfg = cfg;
                            for r in &mut self.retinas {
                                // A new estimator from the next sample on; the fusion keeps
                                // the measurements it has (they stay valid measurements).
                                if let Ok(e) = Estimator::new(cfg) {
                                    r.est = e;
                                    r.slow = None;
                                }
                            }
                        }
                        Err(e) => tracing::warn!("TF_METHOD {v}: {e}"),
                    }
                }
                Setting::MountYaw(i) => self.rig.set_mount_yaw(i, v),
                Setting::Rate | Setting::Messages => {} // the peripheral's own
            }
        }
        if changed && let (Some(f), Some(p)) = (&mut self.param_file, self.periph.params()) {
            match f.save(p) {
                Ok(()) => tracing::debug!("parameters written to {}", f.path().display()),
                Err(e) => tracing::warn!("params file {}: cannot write: {e}", f.path().display()),
            }
        }
    }

    /// With signing: gives the peripheral the time, and keeps the last timestamp every 10 s.
    fn signing_tick(&mut self, force: bool) {
        let Some((path, last)) = &mut self.sign_state else {
            return;
        };
        let unix_us = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_micros() as u64);
        self.periph
            .set_signing_clock(signing::timestamp_of_unix_us(unix_us));
        if force || last.elapsed() >= SIGN_SAVE_EVERY {
            *last = Instant::now();
            if let Some(ts) = self.periph.signing_timestamp()
                && let Err(e) = params::write_atomically(path, format!("{ts}\n").as_bytes())
            {
                tracing::warn!("signing timestamp {}: cannot write: {e}", path.display());
            }
        }
    }

    fn status_line(&mut self, now: TimeUs, feeds: &[Feed]) {
        let Some(st) = &mut self.status else { return };
        let wall = Instant::now();
        if wall < st.next {
            return;
        }
        // Devices missing since start, still awaited: said at the end of the line.
        let waiting: Vec<String> = feeds
            .iter()
            .filter(|f| f.source.stats().waiting)
            .map(|f| f.source.describe())
            .collect();
        let waiting = if waiting.is_empty() {
            String::new()
        } else {
            format!(" | waiting for {}", waiting.join(", "))
        };
        let dt = (wall - st.last).as_secs_f64().max(1e-3);
        let meas = self.sum.threshold_measurements + self.sum.xcorr_measurements;
        let ps = self.periph.stats();
        let flows = ps.flow_sent + ps.flow_rad_sent;
        let e = &self.last_est;
        let f = &self.last_rig.flow;
        let bad: u64 = self.sum.bad_input
            + self
                .retinas
                .iter()
                .map(|r| r.est.stats().bad_values + r.est.stats().clock.rejected)
                .sum::<u64>();
        eprint!(
            "\r\x1b[2Kt {:8.2} s | OF {:+8.1} °/s | flow {:+6.2} {:+6.2} rad/s | q {:3} | {:6.0} meas/s | {:5.0} msg/s | bad {} | refused {}",
            now.as_secs_f64(),
            e.of_dps,
            f.x_rad_s,
            f.y_rad_s,
            f.quality,
            (meas - st.meas_at_last) as f64 / dt,
            (flows - st.flow_at_last) as f64 / dt,
            bad,
            ps.rejected.total() + ps.unsigned_refused + ps.bad_signature
        );
        eprint!("{waiting}");
        st.printed = true;
        st.meas_at_last = meas;
        st.flow_at_last = flows;
        st.last = wall;
        st.next = wall + Duration::from_millis(250);
    }
}

/// Runs the bridge until the sources end, `--duration` passes or `stop` is set.
pub fn run(cfg: &RunConfig, stop: Arc<AtomicBool>) -> anyhow::Result<Summary> {
    let mut feeds = Vec::new();
    let mut live = false;
    for src in source::open_all(
        &cfg.sources,
        &cfg.mount_yaws_deg,
        cfg.strict,
        !cfg.fail_fast,
    )? {
        if let Some(p) = &src.pty_path {
            println!("SOURCE PTY {p}");
        }
        live |= src.source.is_live();
        tracing::info!("source {}", src.source.describe());
        feeds.push(Feed::new(src.source));
    }
    let mut links = Vec::new();
    for spec in &cfg.outputs {
        let o =
            link::open(spec, !cfg.fail_fast).map_err(|e| anyhow::anyhow!("--out {spec}: {e}"))?;
        if let Some(p) = &o.pty_path {
            println!("OUT PTY {p}");
        }
        tracing::info!("output {}", o.link.describe());
        links.push(o.link);
    }
    let _ = std::io::stdout().flush();
    let factor = match cfg.speed {
        Speed::Paced { factor } => Some(factor),
        Speed::Max => None,
    };
    let mut pacer = Pacer::new(live, factor);
    let epoch_us = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64);
    // The parameters: the command line's values, then those set over MAVLink earlier (`--params`).
    let mut table = Params::new(&params::Initial {
        rate_hz: cfg.peripheral.rate_hz,
        min_quality: cfg.fusion.min_quality,
        method: cfg.estimator.method,
        messages: cfg.peripheral.messages.bits(),
        mount_yaws_deg: cfg.mount_yaws_deg.clone(),
    });
    let param_file = cfg.params_file.as_deref().map(|path| {
        let (f, taken, msgs) = ParamFile::load(path, &mut table);
        for m in msgs {
            tracing::warn!("{m}");
        }
        for s in taken {
            if let Some(v) = table.value(s) {
                let name = table.name_of(s);
                tracing::info!(
                    "{name} = {v} from {} (set over MAVLink earlier)",
                    path.display()
                );
            }
        }
        f
    });
    let est_cfg = totflow_core::EstimatorConfig {
        method: params::method_of_code(
            table
                .value(Setting::Method)
                .unwrap_or(params::method_code(cfg.estimator.method)),
        ),
        ..cfg.estimator
    };
    let mut fusion_cfg = cfg.fusion;
    if let Some(q) = table.value(Setting::MinQuality) {
        fusion_cfg.min_quality = q as u8;
    }
    let yaws: Vec<f64> = (0..cfg.mount_yaws_deg.len())
        .map(|i| {
            table
                .value(Setting::MountYaw(i))
                .unwrap_or(cfg.mount_yaws_deg[i])
        })
        .collect();
    let mut pcfg = cfg.peripheral;
    pcfg.rate_hz = table.value(Setting::Rate).unwrap_or(pcfg.rate_hz);
    if let Some(b) = table.value(Setting::Messages) {
        pcfg.messages = MessageSet::from_bits(b as u8);
    }
    let mut periph = Peripheral::new(pcfg).with_params(table);
    let mut sign_state = None;
    if let Some((key, key_path)) = &cfg.signing {
        let mut ts_path = key_path.clone().into_os_string();
        ts_path.push(".timestamp");
        let ts_path = std::path::PathBuf::from(ts_path);
        let stored = match std::fs::read_to_string(&ts_path) {
            Ok(t) => match t.trim().parse::<u64>() {
                Ok(v) => Some(v),
                Err(_) => {
                    tracing::warn!(
                        "signing timestamp {}: not a number; starting from the clock",
                        ts_path.display()
                    );
                    None
                }
            },
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => {
                tracing::warn!(
                    "signing timestamp {}: {e}; starting from the clock",
                    ts_path.display()
                );
                None
            }
        };
        let clock = signing::timestamp_of_unix_us(epoch_us);
        let floor = stored
            .map_or(0, |t| t.saturating_add(SIGN_RESTART_STEP))
            .max(clock);
        tracing::info!(
            "MAVLink 2 signing with {} (timestamps from {floor})",
            key_path.display()
        );
        periph = periph.with_signing(
            Signer::with_floor(key.clone(), 0, floor),
            Verifier::new(key.clone()),
        );
        periph.set_signing_clock(clock);
        sign_state = Some((ts_path, Instant::now()));
    }
    // A retina's rows, and with `--lms hex` its two diagonal directions (`Rig::with_lms`).
    let channels = feeds.len() * est_cfg.lms.directions();
    let mut p = Pump {
        est_cfg,
        param_file,
        sign_state,
        retinas: (0..feeds.len())
            .map(|_| {
                Ok(Retina {
                    est: Estimator::new(est_cfg)?,
                    fusions: (0..est_cfg.lms.directions())
                        .map(|_| Fusion::new(fusion_cfg))
                        .collect::<Result<_, _>>()?,
                    slow: None,
                    slow_rot_seen: None,
                })
            })
            .collect::<anyhow::Result<_>>()?,
        rig: Rig::with_lms(RigConfig::default(), &yaws, est_cfg.lms),
        estimates: vec![Estimate::default(); channels],
        slows: vec![None; channels],
        rate_hist: RateHistory::new(RATE_HISTORY_LEN, RATE_MAX_GAP_US),
        rot_delta: Vec::with_capacity(channels),
        last_rig: RigEstimate::default(),
        periph,
        links,
        meas_log: cfg
            .measurements
            .as_deref()
            .map(|p| create_log(p, "t_s,lms,method,of_dps,score,retina,described_s"))
            .transpose()?,
        fused_log: cfg
            .fused
            .as_deref()
            .map(|p| {
                create_log(
                    p,
                    "t_s,of_dps,quality,n_meas,spread_dps,age_s,valid,flow_rate_x,flow_rate_y,flow_quality,axes",
                )
            })
            .transpose()?,
        slow_log: cfg
            .slow
            .as_deref()
            .map(|p| {
                create_log(
                    p,
                    "t_s,retina,described_s,vx_dps,vy_dps,sx_dps,sy_dps,measured,valid,p_seen_dps,q_seen_dps,unexplained_dps",
                )
            })
            .transpose()?,
        live_clock: if live { pacer.mapping() } else { None },
        wall_tlog: (live || factor.is_some_and(|f| f <= 1.0)).then(|| (Instant::now(), epoch_us)),
        map: None,
        last_est: Estimate::default(),
        sum: Summary::default(),
        status: std::io::stderr().is_terminal().then(|| Status {
            printed: false,
            next: Instant::now(),
            meas_at_last: 0,
            flow_at_last: 0,
            last: Instant::now(),
        }),
        timing: factor.is_some().then(Timing::default),
        last_sample_wall: None,
        last_flow_sample: None,
        machine_prev: None,
        started: false,
    };
    let dur_us = cfg.duration_s.map(|d| (d * 1e6).round() as i64);
    let mut t0: Option<TimeUs> = None;
    let mut now = TimeUs(0);
    let mut failed: Option<anyhow::Error> = None;
    loop {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        // 1. Take in what is due; the pacer says what time it is.
        let next_due = p.periph.next_due();
        let pass = pacer
            .pass(&mut feeds, next_due, &mut |i, ev| {
                if failed.is_none()
                    && let Err(e) = p.event(i, ev)
                {
                    failed = Some(e);
                }
            })
            .map_err(|why| anyhow::anyhow!("{why}"))?;
        if let Some(e) = failed.take() {
            return Err(e);
        }
        let Some(t) = pass.now else {
            if pass.ended {
                break;
            }
            pacer.idle(&feeds, None);
            continue;
        };
        now = TimeUs(t.0.max(now.0));
        // 2. Messages due, inbound commands, status.
        if !p.started {
            p.periph.start(now);
            p.started = true;
            p.map = pacer.mapping();
            t0 = Some(now);
        }
        p.signing_tick(false);
        p.emit_due(now)?;
        p.inbound(now);
        p.status_line(now, &feeds);
        if let (Some(d), Some(t0)) = (dur_us, t0)
            && now - t0 >= d
        {
            break;
        }
        if pass.ended {
            break;
        }
        // 3. Sleep until the next event when paced.
        pacer.idle(&feeds, p.periph.next_due());
    }
    if p.status.as_ref().is_some_and(|st| st.printed) {
        eprintln!();
    }
    p.signing_tick(true);
    for l in p.links.iter_mut() {
        if let Err(e) = l.flush() {
            tracing::warn!("{}: {e}", l.describe());
        }
    }
    for w in [&mut p.meas_log, &mut p.fused_log, &mut p.slow_log]
        .into_iter()
        .flatten()
    {
        w.flush()?;
    }
    let mut sum = p.sum.clone();
    for r in &p.retinas {
        let s = r.est.stats();
        sum.bad_input += s.bad_values + s.clock.rejected;
        sum.light_gated += s.light_gated;
        sum.energy_transient += s.energy_transient;
        sum.common_mode_rejected += s.common_mode_rejected;
        sum.common_mode_zero_delay += s.common_mode_zero_delay;
        sum.line_cancelled += s.line_cancelled;
        sum.xcorr_no_peak += s.xcorr_ambiguous + s.xcorr_flat_peak;
    }
    sum.lattice_accepted = p.rig.lattice().accepted;
    sum.lattice_gated = p.rig.lattice().gated;
    sum.peripheral = p.periph.stats();
    sum.signing_timestamp = p.periph.signing_timestamp();
    sum.links = p.links.iter().map(|l| (l.describe(), l.stats())).collect();
    sum.sources = feeds
        .iter()
        .map(|f| (f.source.describe(), f.source.stats()))
        .collect();
    sum.duration_s = (now - t0.unwrap_or(now)) as f64 * 1e-6;
    sum.timing = p.timing.clone();
    sum.slow_gains = (0..p.retinas.len())
        .map(|i| {
            let (g, source) = p.rig.slow_gain(i);
            (g, source, p.rig.slow_consistency(i), p.rig.gyro_gain_raw(i))
        })
        .collect();
    Ok(sum)
}
