//! The pump: source → estimator → fusion → component (scheduler) → links,
//! plus inbound MAVLink from every link, logs, the live status line and the
//! summary. This is the only place that reads the wall clock.
//!
//! Time bases: in `max` everything follows sample time. Paced (real time or
//! a factor) file and simulator sources are released at the wall time their
//! timestamps ask for and the schedule runs on the same mapping. A live board
//! has its own clock: its timestamps drive the estimator (exact sample
//! spacing), while the fusion and the schedule run on the host's monotonic
//! clock, each measurement stamped with the host time of the sample that
//! completed it — so messages keep their rate (with quality falling to 0)
//! while the board is unplugged.

use std::fs::File;
use std::io::{BufWriter, IsTerminal, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::MavMessage;
use totflow_core::{Estimate, Estimator, Fusion, MethodKind, Sample, TimeUs};

use crate::component::{Component, ComponentStats, Dest};
use crate::config::{RunConfig, Speed};
use crate::link::{self, Link, LinkStats};
use crate::source::{self, Source, SourceEvent, SourceStats};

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
            acc += c as u64;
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
    /// Messages sent, by type.
    pub component: ComponentStats,
    /// Per output: description and counters.
    pub links: Vec<(String, LinkStats)>,
    /// Source counters.
    pub source: SourceStats,
    /// Duration in the schedule's time base, s.
    pub duration_s: f64,
    /// Wall-clock timing (paced and live runs only).
    pub timing: Option<Timing>,
    /// Schedule times of the first and last OPTICAL_FLOW (or _RAD when flow is off).
    pub flow_span: Option<(TimeUs, TimeUs)>,
}

impl Summary {
    /// Achieved OPTICAL_FLOW rate over the run, Hz.
    pub fn flow_rate_hz(&self) -> f64 {
        // n messages span n − 1 periods between the first and the last.
        let n = self
            .component
            .flow_sent
            .max(self.component.flow_rad_sent)
            .saturating_sub(1) as f64;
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
        writeln!(
            f,
            "  measurements        {} xcorr, {} threshold",
            self.xcorr_measurements, self.threshold_measurements
        )?;
        let c = &self.component;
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
        if let Some(t) = &self.timing {
            writeln!(f, "  timing: sample processing   {}", t.processing.show())?;
            writeln!(f, "  timing: message lateness    {}", t.lateness.show())?;
            writeln!(
                f,
                "  timing: sample to wire      {}",
                t.sample_to_wire.show()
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

struct Logs {
    meas: Option<BufWriter<File>>,
    fused: Option<BufWriter<File>>,
}

fn create_log(path: &std::path::Path, header: &str) -> anyhow::Result<BufWriter<File>> {
    let f =
        File::create(path).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", path.display()))?;
    let mut w = BufWriter::new(f);
    writeln!(w, "{header}")?;
    Ok(w)
}

/// Everything the pump owns.
struct Pump {
    est: Estimator,
    fusion: Fusion,
    comp: Component,
    links: Vec<Box<dyn Link>>,
    logs: Logs,
    live: bool,
    speed: Speed,
    start: Instant,
    epoch_us: u64,
    last_est: Estimate,
    sum: Summary,
    status: Option<Status>,
    timing: Timing,
    /// Wall instant of the newest sample taken in.
    last_sample_wall: Option<Instant>,
    /// The newest sample's instant when the previous flow message left.
    last_flow_sample: Option<Instant>,
    /// Maps schedule time to wall time (paced and live), for lateness.
    sched_wall: Option<(TimeUs, Instant, f64)>,
}

struct Status {
    next: Instant,
    meas_at_last: u64,
    flow_at_last: u64,
    last: Instant,
}

impl Pump {
    fn host_us(&self) -> i64 {
        self.start.elapsed().as_micros() as i64
    }

    /// Timestamp for tlog: wall clock when paced, schedule time in max.
    fn tlog_us(&self, now: TimeUs) -> u64 {
        match self.speed {
            Speed::Max => now.0.max(0) as u64,
            Speed::Paced { factor } if factor > 1.0 => now.0.max(0) as u64,
            Speed::Paced { .. } => self.epoch_us + self.start.elapsed().as_micros() as u64,
        }
    }

    fn process(&mut self, s: &Sample) -> anyhow::Result<()> {
        let t_in = Instant::now();
        self.sum.samples += 1;
        self.est.handle_sample(s);
        let host = self.live.then(|| TimeUs(self.host_us()));
        while let Some(m) = self.est.poll_measurement() {
            match m.method {
                MethodKind::Threshold => self.sum.threshold_measurements += 1,
                MethodKind::Xcorr => self.sum.xcorr_measurements += 1,
            }
            if let Some(w) = &mut self.logs.meas {
                writeln!(
                    w,
                    "{:.6},{},{},{},{}",
                    m.t.as_secs_f64(),
                    m.lms,
                    m.method.as_str(),
                    m.of_dps,
                    m.score
                )?;
            }
            let mut fm = m;
            if let Some(h) = host {
                fm.t = h;
            }
            self.fusion.push(&fm);
        }
        if self.speed != Speed::Max {
            self.timing
                .processing
                .add(t_in.elapsed().as_micros() as i64);
            self.last_sample_wall = Some(t_in);
        }
        Ok(())
    }

    /// Emits every message due at or before `now`.
    fn emit_due(&mut self, now: TimeUs) -> anyhow::Result<()> {
        while let Some(due) = self.comp.next_due() {
            if due > now {
                break;
            }
            let e = self.fusion.estimate(due);
            let before = self.comp.stats();
            self.comp.handle_timeout(due, &e);
            let after = self.comp.stats();
            self.last_est = e;
            let sent_flow = if after.flow_sent + before.flow_sent > 0 {
                after.flow_sent > before.flow_sent
            } else {
                after.flow_rad_sent > before.flow_rad_sent
            };
            if sent_flow {
                let first = self.sum.flow_span.map_or(due, |s| s.0);
                self.sum.flow_span = Some((first, due));
            }
            if (after.flow_sent > before.flow_sent || after.flow_rad_sent > before.flow_rad_sent)
                && let Some(w) = &mut self.logs.fused
            {
                writeln!(
                    w,
                    "{:.6},{},{},{},{},{},{}",
                    due.as_secs_f64(),
                    e.of_dps,
                    if e.valid { e.quality } else { 0 },
                    e.n_used,
                    e.spread_dps,
                    e.age_s,
                    e.valid as u8
                )?;
            }
            self.flush_outputs(due);
            if let Some((t_ref, w_ref, factor)) = self.sched_wall {
                let wall_due = w_ref
                    + Duration::from_secs_f64(((due - t_ref) as f64 * 1e-6 / factor).max(0.0));
                let now = Instant::now();
                self.timing
                    .lateness
                    .add(now.saturating_duration_since(wall_due).as_micros() as i64);
                // Only messages that carry a sample newer than the previous
                // message's (not those sent while a board is away).
                if after.flow_sent > before.flow_sent
                    && let Some(ls) = self.last_sample_wall
                {
                    if self.last_flow_sample != Some(ls) {
                        self.timing
                            .sample_to_wire
                            .add(now.saturating_duration_since(ls).as_micros() as i64);
                    }
                    self.last_flow_sample = Some(ls);
                }
            }
        }
        Ok(())
    }

    fn flush_outputs(&mut self, now: TimeUs) {
        let t_us = self.tlog_us(now);
        while let Some(o) = self.comp.poll_output() {
            for (i, l) in self.links.iter_mut().enumerate() {
                if o.dest == Dest::All || o.dest == Dest::Link(i) {
                    // Send errors are counted inside the link; a bad link never stops the others.
                    if let Err(e) = l.send(t_us, o.header, &o.msg) {
                        tracing::debug!("{}: {e}", l.describe());
                    }
                }
            }
        }
    }

    fn inbound(&mut self, now: TimeUs) {
        for i in 0..self.links.len() {
            // Bounded per pass so a flood on one link cannot starve the schedule.
            for _ in 0..64 {
                let Some((h, msg)) = self.links[i].try_recv() else {
                    break;
                };
                if let MavMessage::COMMAND_LONG(c) = &msg {
                    tracing::info!(
                        "command {:?} from {}/{} on {}",
                        c.command,
                        h.system_id,
                        h.component_id,
                        self.links[i].describe()
                    );
                }
                self.comp.handle_message(now, i, &h, &msg);
            }
        }
        self.flush_outputs(now);
    }

    fn status_line(&mut self, now: TimeUs) {
        let Some(st) = &mut self.status else { return };
        let wall = Instant::now();
        if wall < st.next {
            return;
        }
        let dt = (wall - st.last).as_secs_f64().max(1e-3);
        let meas = self.sum.threshold_measurements + self.sum.xcorr_measurements;
        let flows = self.comp.stats().flow_sent + self.comp.stats().flow_rad_sent;
        let e = &self.last_est;
        let s = self.est.stats();
        let bad = self.sum.bad_input + s.bad_values + s.clock.rejected;
        eprint!(
            "\r\x1b[2Kt {:8.2} s | OF {:+8.1} °/s | q {:3} | {:6.0} meas/s | {:5.0} msg/s | bad {}",
            now.as_secs_f64(),
            e.of_dps,
            if e.valid { e.quality } else { 0 },
            (meas - st.meas_at_last) as f64 / dt,
            (flows - st.flow_at_last) as f64 / dt,
            bad
        );
        st.meas_at_last = meas;
        st.flow_at_last = flows;
        st.last = wall;
        st.next = wall + Duration::from_millis(250);
    }
}

/// Takes in what a live source has (bounded, so a flood cannot starve the
/// schedule), waiting at most `wait` for the first read. True at its end.
fn drain_live(p: &mut Pump, src: &mut dyn Source, wait: Duration) -> anyhow::Result<bool> {
    let mut w = wait;
    for _ in 0..1000 {
        let ev = src.poll(w);
        w = Duration::ZERO;
        match ev {
            SourceEvent::Sample(s) => p.process(&s)?,
            SourceEvent::Restart => p.est.restart_time_base(),
            SourceEvent::Bad(why) => {
                p.sum.bad_input += 1;
                tracing::debug!("{why}");
            }
            SourceEvent::Idle => break,
            SourceEvent::End => return Ok(true),
            SourceEvent::Fatal(why) => anyhow::bail!("{why}"),
        }
    }
    Ok(false)
}

/// Runs the bridge until the source ends, `--duration` passes or `stop` is set.
pub fn run(cfg: &RunConfig, stop: Arc<AtomicBool>) -> anyhow::Result<Summary> {
    let mut src: Box<dyn Source> = source::open(&cfg.source, cfg.strict)?;
    let live = src.is_live();
    tracing::info!("source {}", src.describe());
    if matches!(cfg.source, crate::source::SourceSpec::Pty) {
        println!("SOURCE PTY {}", src.describe().trim_start_matches("pty "));
    }
    let mut links = Vec::new();
    for spec in &cfg.outputs {
        let l = link::open(spec).map_err(|e| anyhow::anyhow!("--out {spec}: {e}"))?;
        if matches!(spec, link::ConnSpec::Pty) {
            println!("OUT PTY {}", l.describe().trim_start_matches("pty "));
        }
        tracing::info!("output {}", l.describe());
        links.push(l);
    }
    let _ = std::io::stdout().flush();
    let logs = Logs {
        meas: cfg
            .measurements
            .as_deref()
            .map(|p| create_log(p, "t_s,lms,method,of_dps,score"))
            .transpose()?,
        fused: cfg
            .fused
            .as_deref()
            .map(|p| create_log(p, "t_s,of_dps,quality,n_meas,spread_dps,age_s,valid"))
            .transpose()?,
    };
    let epoch_us = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64);
    let mut p = Pump {
        est: Estimator::new(cfg.estimator)?,
        fusion: Fusion::new(cfg.fusion)?,
        comp: Component::new(cfg.component),
        links,
        logs,
        live,
        speed: cfg.speed,
        start: Instant::now(),
        epoch_us,
        last_est: Estimate::default(),
        sum: Summary::default(),
        status: std::io::stderr().is_terminal().then(|| Status {
            next: Instant::now(),
            meas_at_last: 0,
            flow_at_last: 0,
            last: Instant::now(),
        }),
        timing: Timing::default(),
        last_sample_wall: None,
        last_flow_sample: None,
        sched_wall: None,
    };
    let mut t0: Option<TimeUs> = None;
    let mut now = TimeUs(0);
    let mut pending: Option<Sample> = None;
    let mut ended = false;
    let mut started = false;
    let dur_us = cfg.duration_s.map(|d| (d * 1e6).round() as i64);
    let factor = match cfg.speed {
        Speed::Paced { factor } => factor,
        Speed::Max => 0.0,
    };
    let mut wall0 = Instant::now();
    if live {
        // The schedule runs on host time from the start, samples or not.
        now = TimeUs(0);
        t0 = Some(now);
    }
    loop {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        // 1. Take in samples.
        let max = cfg.speed == Speed::Max;
        if live {
            // Block on the port until data comes or the next message is due
            // (the port's timeout is millisecond-grained: messages may leave up
            // to ~1 ms late; the rate does not drift, as due times are fixed),
            // then take in everything that has arrived.
            let until = p.comp.next_due().map_or(5_000, |d| d.0 - p.host_us());
            let wait = Duration::from_micros(until.clamp(0, 5_000) as u64);
            ended |= drain_live(&mut p, src.as_mut(), wait)?;
            now = TimeUs(p.host_us().max(now.0));
        } else {
            // Files and the simulator: samples are released at their due time
            // (all of them at once when running flat out; at most a burst of
            // 1000 per pass, so commands and the schedule are served meanwhile).
            for _ in 0..1000 {
                if pending.is_none() && !ended {
                    loop {
                        match src.poll(Duration::ZERO) {
                            SourceEvent::Sample(s) => {
                                pending = Some(s);
                                break;
                            }
                            SourceEvent::Restart => p.est.restart_time_base(),
                            SourceEvent::Bad(why) => {
                                p.sum.bad_input += 1;
                                tracing::warn!("skipped: {why}");
                            }
                            SourceEvent::Idle => break,
                            SourceEvent::End => {
                                ended = true;
                                break;
                            }
                            SourceEvent::Fatal(why) => anyhow::bail!("{why}"),
                        }
                    }
                }
                let Some(s) = pending else { break };
                if t0.is_none() {
                    t0 = Some(s.t);
                    wall0 = Instant::now();
                }
                let release = max || {
                    let due = (s.t - t0.unwrap_or(s.t)) as f64 / factor;
                    wall0.elapsed().as_secs_f64() * 1e6 >= due
                };
                if !release {
                    break;
                }
                p.process(&s)?;
                pending = None;
                if max {
                    // In max mode the schedule follows each sample.
                    now = s.t;
                    break;
                }
            }
            if !max && let Some(t) = t0 {
                let mapped = t.0 + (wall0.elapsed().as_secs_f64() * 1e6 * factor) as i64;
                now = TimeUs(mapped.max(now.0));
            }
        }
        // 2. Messages due, inbound commands, status.
        if !started && t0.is_some() {
            p.comp.start(now);
            started = true;
            if !max {
                // Schedule time `now` is this wall instant (live: host clock; paced: the mapping).
                let (t_ref, w_ref) = if live {
                    (TimeUs(0), p.start)
                } else {
                    (t0.unwrap_or(now), wall0)
                };
                p.sched_wall = Some((t_ref, w_ref, if live { 1.0 } else { factor }));
            }
        }
        p.emit_due(now)?;
        p.inbound(now);
        p.status_line(now);
        if let (Some(d), Some(t)) = (dur_us, t0)
            && now - t >= d
        {
            break;
        }
        if ended && pending.is_none() {
            break;
        }
        // 3. Sleep until the next event when paced.
        if !max && !live {
            let next_sample_wall =
                pending.map(|s| (s.t - t0.unwrap_or(s.t)) as f64 / factor * 1e-6);
            let next_msg_wall = p
                .comp
                .next_due()
                .map(|d| (d - t0.unwrap_or(d)) as f64 / factor * 1e-6);
            let next = [next_sample_wall, next_msg_wall]
                .into_iter()
                .flatten()
                .fold(f64::INFINITY, f64::min);
            let el = wall0.elapsed().as_secs_f64();
            if next.is_finite() && next > el {
                std::thread::sleep(Duration::from_secs_f64((next - el).min(0.005)));
            }
        }
    }
    if let Some(st) = &p.status
        && st.last > p.start
    {
        eprintln!();
    }
    for l in p.links.iter_mut() {
        if let Err(e) = l.flush() {
            tracing::warn!("{}: {e}", l.describe());
        }
    }
    if let Some(w) = &mut p.logs.meas {
        w.flush()?;
    }
    if let Some(w) = &mut p.logs.fused {
        w.flush()?;
    }
    let s = p.est.stats();
    let mut sum = p.sum.clone();
    sum.bad_input += s.bad_values + s.clock.rejected;
    sum.component = p.comp.stats();
    sum.links = p.links.iter().map(|l| (l.describe(), l.stats())).collect();
    sum.source = src.stats();
    sum.duration_s = (now - t0.unwrap_or(now)) as f64 * 1e-6;
    sum.timing = (cfg.speed != Speed::Max).then(|| p.timing.clone());
    Ok(sum)
}
