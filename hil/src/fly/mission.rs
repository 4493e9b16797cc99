//! The missions: ArduPilot's optical-flow autotest sequences (`OpticalFlowLimits`, and hold /
//! box flights in LOITER), flown on our sensor or on SITL's ideal one, and their tolerances.

use std::time::Duration;

use super::gcs::mode;
use super::px4::{self, FlagCounts, Px4, find_px4};
use super::sitl::{self, FLOW_PORT, GCS_PORT, Sitl, TempDir};
use super::{Autopilot, FlyError, FlyOptions, World, attach, attach_px4, cpu_s, start_sensor};

/// A flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mission {
    /// Take off in ALT_HOLD, LOITER, hold position (`--duration`, default 60 s), land.
    Hold,
    /// LOITER at 5 m, full forward pitch for 30 s (speed ≤ alt·1.5 + 2 m/s), then climb 30 s.
    Limits,
    /// LOITER at 3 m, a 4 m × 4 m box flown with the sticks, back to the start.
    Box,
    /// Render only, for someone else's flight.
    None,
}

impl Mission {
    /// Its name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Mission::Hold => "hold",
            Mission::Limits => "limits",
            Mission::Box => "box",
            Mission::None => "none",
        }
    }
}

/// Which flow sensor the SITL flies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sensor {
    /// totflow (`FLOW_TYPE 5`, our retinas and bridge).
    Totflow,
    /// SITL's ideal flow sensor (`FLOW_TYPE 10`, `SIM_FLOW_ENABLE 1`): the baseline.
    Ideal,
    /// PX4 on its own simulated GPS, no flow: PX4's baseline.
    Gps,
}

impl Sensor {
    /// Its name in the table.
    pub fn name(self) -> &'static str {
        match self {
            Sensor::Totflow => "totflow",
            Sensor::Ideal => "ideal",
            Sensor::Gps => "gps",
        }
    }
}

/// What a mission measured.
#[derive(Debug, Clone)]
pub struct MissionResult {
    /// The mission.
    pub mission: Mission,
    /// The sensor.
    pub sensor: Sensor,
    /// Hold: largest distance of the true position from where LOITER settled, m.
    pub hold_drift_max_m: Option<f64>,
    /// Hold: that distance at the end, m.
    pub hold_drift_end_m: Option<f64>,
    /// Box: distance between the true start and end, m.
    pub box_closure_m: Option<f64>,
    /// The EKF's displacement against the true one over the mission, m.
    pub ekf_error_end_m: Option<f64>,
    /// True path length over the mission, m.
    pub distance_flown_m: Option<f64>,
    /// Limits: the largest horizontal speed, m/s.
    pub max_speed_ms: Option<f64>,
    /// Limits: the EKF's flow speed limit at that moment (alt·1.5 + 2), m/s.
    pub speed_limit_ms: Option<f64>,
    /// Limits: speed samples above their limit.
    pub speed_violations: usize,
    /// Largest true height, m.
    pub max_height_m: Option<f64>,
    /// "fusing optical flow" seen.
    pub fusing: bool,
    /// Share of SYS_STATUS with the flow sensor healthy, from LOITER on.
    pub flow_healthy_share: f64,
    /// Largest EKF velocity innovation test ratio from LOITER on.
    pub ekf_velocity_ratio_max: Option<f64>,
    /// Our flow against the true body flow, per axis (x, y): the regression gain (ours ÷ true)
    /// and the correlation, over the samples with quality > 0 above 1 m (`None` with too few).
    pub flow_fit: Option<[FlowFit; 2]>,
    /// Failsafe / EKF messages.
    pub failsafes: Vec<String>,
    /// CPU, % of one core: SITL, totflow, harness.
    pub cpu_pct: (f64, f64, f64),
    /// What went wrong or is worth knowing.
    pub notes: Vec<String>,
    /// Whether every tolerance held (set by [`MissionResult::judge`]).
    pub pass: bool,
}

impl MissionResult {
    /// A mission that could not be flown (a peer did not start, a link failed): failed, with why.
    pub fn failed(mission: Mission, sensor: Sensor, why: String) -> MissionResult {
        MissionResult {
            notes: vec![format!("not flown: {why}")],
            ..MissionResult::blank(mission, sensor)
        }
    }

    /// Nothing measured yet, not passed.
    fn blank(mission: Mission, sensor: Sensor) -> MissionResult {
        MissionResult {
            mission,
            sensor,
            hold_drift_max_m: None,
            hold_drift_end_m: None,
            box_closure_m: None,
            ekf_error_end_m: None,
            distance_flown_m: None,
            max_speed_ms: None,
            speed_limit_ms: None,
            speed_violations: 0,
            max_height_m: None,
            fusing: false,
            flow_healthy_share: 0.0,
            ekf_velocity_ratio_max: None,
            flow_fit: None,
            failsafes: Vec::new(),
            cpu_pct: (0.0, 0.0, 0.0),
            notes: Vec::new(),
            pass: false,
        }
    }

    /// Whether it passed.
    pub fn passed(&self) -> bool {
        self.pass
    }

    /// Applies the tolerances (the targets): hold drift ≤ 0.5 m; limits speed ≤
    /// alt·1.5 + 2 m/s; box closure ≤ 1 m and EKF error ≤ 10 % of the distance flown; no failsafe;
    /// flow fused and healthy ≥ 99 % of the time.
    pub fn judge(&mut self) {
        let mut ok = true;
        let mut fail = |cond: bool, why: String, notes: &mut Vec<String>| {
            if !cond {
                ok = false;
                notes.push(why);
            }
        };
        let mut notes = std::mem::take(&mut self.notes);
        if self.mission == Mission::None {
            self.notes = notes;
            self.pass = true;
            return;
        }
        // PX4's GPS reference flies without flow.
        let flow = self.sensor != Sensor::Gps;
        fail(
            !flow || self.fusing,
            "the EKF never fused our flow (ArduPilot's \"fusing optical flow\", PX4's cs_opt_flow)"
                .into(),
            &mut notes,
        );
        fail(
            !flow || self.flow_healthy_share >= 0.99,
            format!(
                "flow healthy {:.1} % < 99 %",
                100.0 * self.flow_healthy_share
            ),
            &mut notes,
        );
        fail(
            self.failsafes.is_empty(),
            format!("failsafe / EKF messages: {}", self.failsafes.join("; ")),
            &mut notes,
        );
        match self.mission {
            Mission::Hold => fail(
                self.hold_drift_max_m.is_some_and(|d| d <= 0.5),
                format!("hold drift max {} m > 0.5 m", metres(self.hold_drift_max_m)),
                &mut notes,
            ),
            Mission::Limits => fail(
                self.max_speed_ms.is_some() && self.speed_violations == 0,
                format!(
                    "{} speed samples above alt·1.5 + 2 m/s",
                    self.speed_violations
                ),
                &mut notes,
            ),
            Mission::Box => {
                fail(
                    self.box_closure_m.is_some_and(|c| c <= 1.0),
                    format!("box closure {} m > 1 m", metres(self.box_closure_m)),
                    &mut notes,
                );
                let lim = self.distance_flown_m.map(|d| 0.1 * d);
                fail(
                    matches!((self.ekf_error_end_m, lim), (Some(e), Some(l)) if e <= l),
                    format!(
                        "EKF error {} m > 10 % of {} m flown",
                        metres(self.ekf_error_end_m),
                        metres(self.distance_flown_m)
                    ),
                    &mut notes,
                );
            }
            Mission::None => {}
        }
        self.notes = notes;
        self.pass = ok;
    }
}

/// One axis of [`MissionResult::flow_fit`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowFit {
    /// Least-squares gain through the origin of our flow on the true flow.
    pub gain: f64,
    /// Correlation (about zero, as the gain): 1 follows it, < 0 a sign error, ≈ 0 an axis error.
    /// Not robust: one wild message pulls it down.
    pub r: f64,
    /// Share of the samples where the true flow on this axis is ≥ 0.1 rad/s (5.7 °/s) whose sign
    /// ours shares (robust: a sign or axis error gives ≤ ½).
    pub sign: f64,
}

/// [`MissionResult::flow_fit`] from the track: the flow the autopilot forwarded against the true
/// body flow at the same moment, where our quality > 0 and the vehicle is above 1 m.
pub fn flow_fit(track: &[super::TrackPoint]) -> Option<[FlowFit; 2]> {
    let mut s = [[0.0f64; 3]; 2];
    let mut signs = [(0usize, 0usize); 2];
    let mut n = 0usize;
    for p in track {
        let (t, o) = ([p.true_flow.0, p.true_flow.1], [p.our_flow.0, p.our_flow.1]);
        if p.our_quality == 0 || p.height_m < 1.0 || !t.iter().chain(&o).all(|v| v.is_finite()) {
            continue;
        }
        n += 1;
        for a in 0..2 {
            s[a][0] += t[a] * o[a];
            s[a][1] += t[a] * t[a];
            s[a][2] += o[a] * o[a];
            if t[a].abs() >= 0.1 {
                signs[a].0 += 1;
                signs[a].1 += usize::from((t[a] > 0.0) == (o[a] > 0.0));
            }
        }
    }
    // ≥ 2 s of the 100 Hz stream, with flow on both axes.
    if n < 200 || s.iter().any(|a| a[1] <= 0.0 || a[2] <= 0.0) {
        return None;
    }
    Some([0, 1].map(|i| FlowFit {
        gain: s[i][0] / s[i][1],
        r: s[i][0] / (s[i][1] * s[i][2]).sqrt(),
        sign: if signs[i].0 > 0 {
            signs[i].1 as f64 / signs[i].0 as f64
        } else {
            f64::NAN
        },
    }))
}

/// A distance for a message: two decimals, or "(not measured)".
fn metres(v: Option<f64>) -> String {
    v.map_or_else(|| "(not measured)".to_owned(), |v| format!("{v:.2}"))
}

/// The result skeleton from what the world recorded.
pub fn summarise(mission: Mission, sensor: Sensor, w: &World) -> MissionResult {
    MissionResult {
        max_height_m: w.track.iter().map(|p| p.height_m).reduce(f64::max),
        fusing: w.fusing,
        flow_healthy_share: if w.flow_health.0 > 0 {
            w.flow_health.1 as f64 / w.flow_health.0 as f64
        } else {
            0.0
        },
        ekf_velocity_ratio_max: w
            .ekf_status
            .iter()
            .map(|e| f64::from(e.velocity))
            .reduce(f64::max),
        flow_fit: match sensor {
            Sensor::Totflow => flow_fit(&w.track),
            Sensor::Ideal | Sensor::Gps => None,
        },
        failsafes: w.failsafes.clone(),
        ..MissionResult::blank(mission, sensor)
    }
}

/// SITL parameters common to every mission: no GPS, flow-only EKF3 sources, SITL's analog
/// rangefinder (ArduPilot's `configure_EKFs_to_use_optical_flow_instead_of_GPS` and
/// `set_analog_rangefinder_parameters`).
fn params(sensor: Sensor, flow_delay_ms: f64) -> Vec<(&'static str, f64)> {
    let mut p = vec![
        ("SIM_GPS1_ENABLE", 0.0),
        ("SIM_TERRAIN", 0.0),
        ("EK3_SRC1_POSXY", 0.0),
        ("EK3_SRC1_VELXY", 5.0),
        ("EK3_SRC1_VELZ", 0.0),
        ("RNGFND1_TYPE", 1.0),
        ("RNGFND1_PIN", 0.0),
        ("RNGFND1_SCALING", 12.12),
        ("RNGFND1_MIN", 0.0),
        ("RNGFND1_MAX", 40.0),
        ("ARMING_CHECK", 0.0),
        ("LOG_DISARMED", 0.0),
    ];
    match sensor {
        Sensor::Totflow => {
            p.push(("FLOW_TYPE", 5.0));
            p.push(("SERIAL1_PROTOCOL", 2.0));
            p.push(("FLOW_ORIENT_YAW", 0.0));
            p.push(("EK3_FLOW_DELAY", flow_delay_ms));
        }
        // (PX4's GPS baseline never reaches ArduPilot: `fly_missions` maps baseline to Ideal.)
        Sensor::Ideal | Sensor::Gps => {
            p.push(("FLOW_TYPE", 10.0));
            p.push(("SIM_FLOW_ENABLE", 1.0));
        }
    }
    p
}

fn horiz(w: &World) -> Option<(f64, f64)> {
    w.truth.map(|p| (p.north_m, p.east_m))
}

fn ekf_ne(w: &World) -> Option<(f64, f64)> {
    w.ekf.map(|e| (e.0, e.1))
}

fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

/// ALT_HOLD, arm, climb to `height_m`, hold the throttle.
fn takeoff(w: &mut World, height_m: f64, notes: &mut Vec<String>) -> Result<bool, FlyError> {
    w.sticks(1500, 1500, 1000, 1500);
    w.wait(1.0)?;
    for _ in 0..5 {
        w.gcs().set_mode(mode::ALT_HOLD)?;
        if w.until(2.0, |w| w.mode == mode::ALT_HOLD)? {
            break;
        }
    }
    for _ in 0..5 {
        w.gcs().arm()?;
        if w.until(2.0, |w| w.armed)? {
            break;
        }
    }
    if !w.armed {
        notes.push("did not arm".into());
        return Ok(false);
    }
    w.sticks(1500, 1500, 1750, 1500);
    let up = w.until(40.0, |w| {
        w.truth.is_some_and(|p| p.height_m >= height_m - 0.2)
    })?;
    w.sticks(1500, 1500, 1500, 1500);
    if !up {
        notes.push(format!("did not climb to {height_m} m"));
        return Ok(false);
    }
    w.wait(2.0)?;
    Ok(true)
}

/// Switches to LOITER (after the EKF fuses flow) and lets it settle.
fn loiter(w: &mut World, notes: &mut Vec<String>) -> Result<bool, FlyError> {
    let _ = w.until(15.0, |w| w.fusing)?;
    for _ in 0..5 {
        w.gcs().set_mode(mode::LOITER)?;
        if w.until(2.0, |w| w.mode == mode::LOITER)? {
            w.wait(3.0)?;
            // Health and failsafes are judged from here on.
            w.flow_health = (0, 0);
            w.ekf_status.clear();
            return Ok(true);
        }
    }
    notes.push("LOITER refused (flow not healthy?)".into());
    Ok(false)
}

fn land(w: &mut World) -> Result<(), FlyError> {
    w.sticks(1500, 1500, 1500, 1500);
    w.gcs().set_mode(mode::LAND)?;
    let _ = w.until(20.0, |w| w.truth.is_some_and(|p| p.height_m < 0.3))?;
    Ok(())
}

/// Flies `mission` on `sensor` with a fresh SITL of `opts.autopilot`; everything it started is
/// stopped on return.
pub fn fly(mission: Mission, sensor: Sensor, opts: &FlyOptions) -> Result<MissionResult, FlyError> {
    match opts.autopilot {
        Autopilot::ArduPilot => fly_ardupilot(mission, sensor, opts),
        Autopilot::Px4 => fly_px4(mission, sensor, opts),
    }
}

fn fly_ardupilot(
    mission: Mission,
    sensor: Sensor,
    opts: &FlyOptions,
) -> Result<MissionResult, FlyError> {
    let bin = sitl::find_sitl(opts.ardupilot.as_deref()).ok_or_else(|| {
        FlyError::Option(
            "no ArduCopter SITL binary: give --ardupilot PATH or set $ARDUPILOT_SITL".into(),
        )
    })?;
    let tmp = TempDir::new("fly")?;
    let mut sitl = Sitl::start(
        &bin,
        &super::with_params(&params(sensor, opts.flow_delay_ms), &opts.params),
    )?;
    let mut w = match attach(&format!("127.0.0.1:{GCS_PORT}")) {
        Ok(w) => w,
        Err(e) => {
            return Err(FlyError::Link(format!(
                "{e}; SITL log:\n{}",
                sitl.log_tail(20)
            )));
        }
    };
    if sensor == Sensor::Totflow {
        start_sensor(
            &mut w,
            opts,
            &format!("tcpout:127.0.0.1:{FLOW_PORT}"),
            tmp.path(),
        )?;
    }
    // The EKF aligns on the ground; the sensor gets a few seconds to stream.
    w.wait(6.0)?;
    let cpu = CpuMeter::start(&w, sitl.pid());
    let mut notes = Vec::new();
    let r = match mission {
        Mission::Hold => hold(
            &mut w,
            opts.height_m,
            opts.duration_s.unwrap_or(60.0),
            &mut notes,
        )?,
        Mission::Limits => limits(&mut w, &mut notes)?,
        Mission::Box => fly_box(&mut w, opts.height_m, &mut notes)?,
        Mission::None => Metrics::default(),
    };
    let cpu_pct = cpu.finish();
    if !sitl.alive() {
        notes.push(format!("the SITL died; its log:\n{}", sitl.log_tail(20)));
    }
    let res = finish(
        mission,
        sensor,
        opts,
        w,
        r,
        notes,
        cpu_pct,
        tmp.path(),
        None,
    )?;
    drop(sitl);
    Ok(res)
}

/// CPU use of the peers over a mission (% of one core): autopilot, totflow, the harness.
struct CpuMeter {
    pids: (Option<u32>, Option<u32>, u32),
    at: (Option<f64>, Option<f64>, Option<f64>),
    t0: std::time::Instant,
}

impl CpuMeter {
    fn start(w: &World, autopilot_pid: Option<u32>) -> CpuMeter {
        let pids = (
            autopilot_pid,
            w.sensor.as_ref().map(|s| s.totflow.id()),
            std::process::id(),
        );
        CpuMeter {
            at: (
                pids.0.and_then(cpu_s),
                pids.1.and_then(cpu_s),
                cpu_s(pids.2),
            ),
            pids,
            t0: std::time::Instant::now(),
        }
    }

    fn finish(&self) -> (f64, f64, f64) {
        let el = self.t0.elapsed().as_secs_f64().max(1e-3);
        let pct = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => 100.0 * (b - a) / el,
            _ => 0.0,
        };
        (
            pct(self.at.0, self.pids.0.and_then(cpu_s)),
            pct(self.at.1, self.pids.1.and_then(cpu_s)),
            pct(self.at.2, cpu_s(self.pids.2)),
        )
    }
}

/// The result of a flown mission: what the world recorded, the mission's metrics, the plots;
/// stops `totflow` (dropping the world) and keeps what its summary says. `px4_flags`: PX4's
/// own estimator flags, which stand in for ArduPilot's "fusing optical flow" and flow health.
#[allow(clippy::too_many_arguments)]
fn finish(
    mission: Mission,
    sensor: Sensor,
    opts: &FlyOptions,
    mut w: World,
    mut r: Metrics,
    mut notes: Vec<String>,
    cpu_pct: (f64, f64, f64),
    tmp: &std::path::Path,
    px4_flags: Option<FlagCounts>,
) -> Result<MissionResult, FlyError> {
    if !w.sensor_alive() {
        notes.push(format!("totflow died; its log:\n{}", w.sensor_log()));
    }
    let mut res = summarise(mission, sensor, &w);
    if let Some(f) = px4_flags {
        res.fusing = f.fusing > 0;
        res.flow_healthy_share = if f.polls > 0 {
            f.clean as f64 / f.polls as f64
        } else {
            0.0
        };
        notes.push(format!(
            "PX4 estimator_status_flags: {} polls, cs_opt_flow {} , with a flow rejection {}{}",
            f.polls,
            f.fusing,
            f.rejecting,
            if f.rejections.is_empty() {
                String::new()
            } else {
                format!(" ({})", f.rejections.join(", "))
            }
        ));
    }
    res.hold_drift_max_m = r.drift_max.take();
    res.hold_drift_end_m = r.drift_end.take();
    res.box_closure_m = r.closure.take();
    res.ekf_error_end_m = r.ekf_err.take();
    res.distance_flown_m = r.flown.take();
    res.max_speed_ms = r.max_speed.take();
    res.speed_limit_ms = r.speed_limit.take();
    res.speed_violations = r.violations;
    res.cpu_pct = cpu_pct;
    if let Some([x, y]) = res.flow_fit {
        notes.push(format!(
            "flow vs truth (quality > 0, above 1 m): x gain {:.2} r {:.2} sign {:.2}, y gain {:.2} r {:.2} sign {:.2}",
            x.gain, x.r, x.sign, y.gain, y.r, y.sign
        ));
    }
    res.notes = notes;
    let name = format!(
        "{}-{}-{}",
        opts.autopilot.name(),
        mission.name(),
        sensor.name()
    );
    let name = match opts.autopilot {
        // ArduPilot's files keep their names (docs/ shows them).
        Autopilot::ArduPilot => format!("{}-{}", mission.name(), sensor.name()),
        Autopilot::Px4 => name,
    };
    if let Some(dir) = &opts.report {
        super::plot::write(dir, &name, &w)?;
    }
    let texts = std::mem::take(&mut w.texts);
    drop(w);
    // totflow prints its summary (slow-method gains included) when it stops.
    let log = std::fs::read_to_string(tmp.join("totflow.log")).unwrap_or_default();
    for l in log.lines().filter(|l| l.contains("slow method gain")) {
        res.notes.push(format!("totflow: {}", l.trim()));
    }
    if let Some(dir) = &opts.report {
        let _ = std::fs::write(dir.join(format!("{name}-totflow.log")), &log);
        let texts: String = texts
            .iter()
            .map(|(t, m)| format!("{t:8.2} {m}\n"))
            .collect();
        let _ = std::fs::write(dir.join(format!("{name}-statustext.txt")), texts);
    }
    res.judge();
    Ok(res)
}

/// PX4 parameters of a mission: on our flow, GPS off (its simulated receiver and EKF2's use of
/// it), flow fusion on with our latency as its delay, range from SIH's distance sensor; on its
/// GPS (the reference), the airframe's defaults.
fn px4_params(sensor: Sensor, flow_delay_ms: f64) -> Vec<(&'static str, f64)> {
    match sensor {
        Sensor::Totflow => vec![
            ("SENS_EN_GPSSIM", 0.0),
            ("EKF2_GPS_CTRL", 0.0),
            ("EKF2_OF_CTRL", 1.0),
            ("EKF2_OF_DELAY", flow_delay_ms),
            ("EKF2_RNG_CTRL", 1.0),
            ("COM_ARM_WO_GPS", 1.0),
        ],
        Sensor::Ideal | Sensor::Gps => Vec::new(),
    }
}

fn fly_px4(mission: Mission, sensor: Sensor, opts: &FlyOptions) -> Result<MissionResult, FlyError> {
    if matches!(mission, Mission::Limits) || sensor == Sensor::Ideal {
        return Err(FlyError::Option(format!(
            "--autopilot px4 flies hold, box and baseline (on its GPS); not {} on {}",
            mission.name(),
            sensor.name()
        )));
    }
    let tree = find_px4(opts.px4.as_deref()).ok_or_else(|| {
        FlyError::Option(
            "no PX4 SITL tree: give --px4 PATH or set $PX4_SITL (a tree with bin/px4 and etc/)"
                .into(),
        )
    })?;
    let tmp = TempDir::new("fly")?;
    let mut px4 = Px4::start(
        &tree,
        &super::with_params(&px4_params(sensor, opts.flow_delay_ms), &opts.params),
    )?;
    let mut w = attach_px4(&format!("127.0.0.1:{}", px4::GCS_LOCAL_PORT))
        .map_err(|e| FlyError::Link(format!("{e}; PX4 log:\n{}", px4.log_tail(20))))?;
    if sensor == Sensor::Totflow {
        start_sensor(
            &mut w,
            opts,
            &format!("udpout:127.0.0.1:{}", px4::ONBOARD_PORT),
            tmp.path(),
        )?;
    }
    let flags = px4.watch_flags(Duration::from_millis(500));
    // EKF2 aligns on the ground: a local position, and then on our flow `cs_opt_flow`; on its
    // GPS an absolute horizontal position.
    let _ = w.until(30.0, |w| w.ekf.is_some())?;
    let ready = match sensor {
        Sensor::Totflow => w.until(30.0, |_| flags.counts().fusing > 0)?,
        // ESTIMATOR_STATUS_FLAGS: ESTIMATOR_POS_HORIZ_ABS (16), a GPS position.
        _ => w.until(40.0, |w| {
            w.ekf_status.last().is_some_and(|e| e.flags & 16 != 0)
        })?,
    };
    w.wait(2.0)?;
    let cpu = CpuMeter::start(&w, Some(px4.pid()));
    let mut notes = Vec::new();
    let r = if !ready {
        notes.push(match sensor {
            Sensor::Totflow => {
                "EKF2 never fused our flow on the ground (no cs_opt_flow in 30 s): not flown".into()
            }
            _ => "EKF2 had no GPS position in 40 s: not flown".into(),
        });
        Metrics::default()
    } else {
        match mission {
            Mission::Hold => px4_hold(
                &mut w,
                &flags,
                opts.height_m,
                opts.duration_s.unwrap_or(60.0),
                &mut notes,
            )?,
            Mission::Box => px4_box(&mut w, &flags, opts.height_m, &mut notes)?,
            Mission::Limits | Mission::None => Metrics::default(),
        }
    };
    // Health and test ratios are judged up to here: the landing (touch-down, where EKF2 rightly
    // doubts the flow) is flown after.
    let counts = (sensor == Sensor::Totflow).then(|| flags.counts());
    let judged = w.ekf_status.len();
    if w.armed {
        px4_land(&mut w)?;
    }
    w.ekf_status.truncate(judged);
    let cpu_pct = cpu.finish();
    if !px4.alive() {
        notes.push(format!("PX4 died; its log:\n{}", px4.log_tail(20)));
    }
    drop(flags);
    let res = finish(
        mission,
        sensor,
        opts,
        w,
        r,
        notes,
        cpu_pct,
        tmp.path(),
        counts,
    )?;
    drop(px4);
    Ok(res)
}

/// Offboard: stream a setpoint `height_m` above where the EKF is, switch to Offboard, arm,
/// climb; health and failsafes are judged from the moment it got there.
fn px4_takeoff(
    w: &mut World,
    flags: &super::px4::FlagWatch,
    height_m: f64,
    notes: &mut Vec<String>,
) -> Result<bool, FlyError> {
    if !w.until(30.0, |w| w.ekf.is_some() && w.truth.is_some())? {
        notes.push("no LOCAL_POSITION_NED from PX4 (EKF2 has no local position)".into());
        return Ok(false);
    }
    let (Some((n, e, d)), Some(p)) = (w.ekf, w.truth) else {
        return Ok(false);
    };
    w.setpoint = Some([n as f32, e as f32, (d - height_m) as f32, p.yaw as f32]);
    // PX4 takes Offboard only once setpoints stream.
    w.wait(1.5)?;
    for _ in 0..5 {
        w.gcs().set_mode(px4::mode::OFFBOARD >> 16)?;
        if w.until(2.0, |w| px4::mode::main(w.mode) == 6)? {
            break;
        }
    }
    if px4::mode::main(w.mode) != 6 {
        notes.push(format!("Offboard refused (mode {:#x})", w.mode));
        return Ok(false);
    }
    let texts_before = w.texts.len();
    for _ in 0..5 {
        // Through PX4's pre-arm checks: they must pass on flow and range alone.
        w.gcs().arm_checked()?;
        if w.until(2.0, |w| w.armed)? {
            break;
        }
    }
    if !w.armed {
        let said: Vec<&str> = w.texts[texts_before..].iter().map(|t| t.1.trim()).collect();
        notes.push(format!("PX4 refused to arm; it said: {}", said.join("; ")));
        return Ok(false);
    }
    let up = w.until(40.0, |w| {
        w.truth.is_some_and(|p| p.height_m >= height_m - 0.3)
    })?;
    if !up {
        notes.push(format!("did not climb to {height_m} m"));
        return Ok(false);
    }
    w.wait(5.0)?;
    w.flow_health = (0, 0);
    w.ekf_status.clear();
    w.failsafes.clear();
    flags.reset();
    Ok(true)
}

fn px4_land(w: &mut World) -> Result<(), FlyError> {
    w.gcs().command(
        mavlink::dialects::common::MavCmd::MAV_CMD_NAV_LAND,
        [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN],
    )?;
    let _ = w.until(25.0, |w| w.truth.is_some_and(|p| p.height_m < 0.3))?;
    Ok(())
}

fn px4_hold(
    w: &mut World,
    flags: &super::px4::FlagWatch,
    height_m: f64,
    secs: f64,
    notes: &mut Vec<String>,
) -> Result<Metrics, FlyError> {
    if !px4_takeoff(w, flags, height_m, notes)? {
        return Ok(Metrics::default());
    }
    hold_here(w, secs)
}

/// A 4 m × 4 m box of Offboard setpoints in EKF2's local frame (north, east, back, home): what
/// the EKF believes is a closed box; the truth says how closed it is.
fn px4_box(
    w: &mut World,
    flags: &super::px4::FlagWatch,
    height_m: f64,
    notes: &mut Vec<String>,
) -> Result<Metrics, FlyError> {
    let mut m = Metrics::default();
    if !px4_takeoff(w, flags, height_m, notes)? {
        return Ok(m);
    }
    let (Some(start), Some(e0), Some([_, _, d, yaw])) = (horiz(w), ekf_ne(w), w.setpoint) else {
        return Ok(m);
    };
    let t0 = w.now_s();
    for (dn, de) in [(4.0, 0.0), (4.0, 4.0), (0.0, 4.0), (0.0, 0.0)] {
        let target = (e0.0 + dn, e0.1 + de);
        w.setpoint = Some([target.0 as f32, target.1 as f32, d, yaw]);
        let reached = w.until(25.0, |w| ekf_ne(w).is_some_and(|e| dist(e, target) < 0.3))?;
        if !reached {
            notes.push("a box leg did not reach its setpoint in 25 s".into());
        }
        w.wait(4.0)?;
    }
    m.closure = horiz(w).map(|p| dist(p, start));
    m.ekf_err = ekf_error(w, start, Some(e0));
    m.flown = Some(path_length(w, t0));
    Ok(m)
}

#[derive(Debug, Default)]
struct Metrics {
    drift_max: Option<f64>,
    drift_end: Option<f64>,
    closure: Option<f64>,
    ekf_err: Option<f64>,
    flown: Option<f64>,
    max_speed: Option<f64>,
    speed_limit: Option<f64>,
    violations: usize,
}

fn ekf_error(w: &World, t0: (f64, f64), e0: Option<(f64, f64)>) -> Option<f64> {
    let (t1, e1) = (horiz(w)?, ekf_ne(w)?);
    let e0 = e0?;
    Some(dist((e1.0 - e0.0, e1.1 - e0.1), (t1.0 - t0.0, t1.1 - t0.1)))
}

fn path_length(w: &World, from_s: f64) -> f64 {
    let pts: Vec<(f64, f64)> = w
        .track
        .iter()
        .filter(|p| p.t_s >= from_s)
        .map(|p| (p.north_m, p.east_m))
        .collect();
    pts.windows(2).map(|v| dist(v[0], v[1])).sum()
}

fn hold(
    w: &mut World,
    height_m: f64,
    secs: f64,
    notes: &mut Vec<String>,
) -> Result<Metrics, FlyError> {
    if !takeoff(w, height_m, notes)? || !loiter(w, notes)? {
        return Ok(Metrics::default());
    }
    let m = hold_here(w, secs)?;
    land(w)?;
    Ok(m)
}

/// Holds for `secs` from where the vehicle is (the autopilot keeps it there), measuring the
/// true drift from that point, the EKF's error and the path flown.
fn hold_here(w: &mut World, secs: f64) -> Result<Metrics, FlyError> {
    let mut m = Metrics::default();
    let (Some(start), e0) = (horiz(w), ekf_ne(w)) else {
        return Ok(m);
    };
    let t0 = w.now_s();
    let mut max_d: f64 = 0.0;
    let end = std::time::Instant::now() + Duration::from_secs_f64(secs);
    while std::time::Instant::now() < end {
        w.step()?;
        if let Some(p) = horiz(w) {
            max_d = max_d.max(dist(p, start));
        }
    }
    m.drift_max = Some(max_d);
    m.drift_end = horiz(w).map(|p| dist(p, start));
    m.ekf_err = ekf_error(w, start, e0);
    m.flown = Some(path_length(w, t0));
    Ok(m)
}

fn limits(w: &mut World, notes: &mut Vec<String>) -> Result<Metrics, FlyError> {
    let mut m = Metrics::default();
    if !takeoff(w, 5.0, notes)? || !loiter(w, notes)? {
        return Ok(m);
    }
    w.sticks(1500, 1000, 1500, 1500);
    let mut best: Option<(f64, f64)> = None;
    let t_end = std::time::Instant::now() + Duration::from_secs(60);
    let t_climb = std::time::Instant::now() + Duration::from_secs(30);
    while std::time::Instant::now() < t_end {
        if std::time::Instant::now() >= t_climb {
            w.sticks(1500, 1000, 1900, 1500);
        }
        w.step()?;
        if let Some(p) = w.truth {
            let v = p.vel_n.hypot(p.vel_e);
            let lim = p.height_m * 1.5 + 2.0;
            if v > lim {
                m.violations += 1;
            }
            if best.is_none_or(|b| v > b.0) {
                best = Some((v, lim));
            }
        }
    }
    m.max_speed = best.map(|b| b.0);
    m.speed_limit = best.map(|b| b.1);
    land(w)?;
    Ok(m)
}

fn fly_box(w: &mut World, height_m: f64, notes: &mut Vec<String>) -> Result<Metrics, FlyError> {
    let mut m = Metrics::default();
    if !takeoff(w, height_m, notes)? || !loiter(w, notes)? {
        return Ok(m);
    }
    w.wait(2.0)?;
    let (Some(start), e0, Some(pose)) = (horiz(w), ekf_ne(w), w.truth) else {
        return Ok(m);
    };
    let t0 = w.now_s();
    let (s, c) = pose.yaw.sin_cos();
    // Legs in the body frame at the start: forward, right, back, left (4 m each); RC2 below
    // 1500 pitches forward, RC1 above 1500 rolls right.
    let legs: [((f64, f64), (u16, u16)); 4] = [
        ((c, s), (1500, 1400)),
        ((-s, c), (1600, 1500)),
        ((-c, -s), (1500, 1600)),
        ((s, -c), (1400, 1500)),
    ];
    for (dir, (roll, pitch)) in legs {
        let Some(from) = horiz(w) else { break };
        w.sticks(roll, pitch, 1500, 1500);
        // Let go ~0.6 m early: LOITER brakes over about that distance at these speeds.
        let done = w.until(25.0, |w| {
            horiz(w).is_some_and(|p| (p.0 - from.0) * dir.0 + (p.1 - from.1) * dir.1 >= 3.4)
        })?;
        w.sticks(1500, 1500, 1500, 1500);
        if !done {
            notes.push("a box leg did not reach 4 m in 25 s".into());
        }
        w.wait(4.0)?;
    }
    w.wait(3.0)?;
    m.closure = horiz(w).map(|p| dist(p, start));
    m.ekf_err = ekf_error(w, start, e0);
    m.flown = Some(path_length(w, t0));
    land(w)?;
    Ok(m)
}
