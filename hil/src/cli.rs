//! The `totflow-hil` command line (`spec/cli.md`); the binary is a thin `main` in the root
//! package. anyhow lives here only, at the binary's edge.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};

use crate::board::{self, Board, BoardFaults, BoardPort};
use crate::check;
use crate::replay::{ReplayWriter, TruthWriter};
use crate::rig::RigTruthWriter;
use crate::scenario::{RIG_SCENARIOS, RigScenario, SCENARIOS, Scenario, SimOptions};
use crate::scene::SceneKind;
use crate::sim::FaultConfig;

#[derive(Parser)]
#[command(
    name = "totflow-hil",
    version,
    about = "Simulated M²APix retina, virtual sensor board and stream checker for totflow"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the scenarios: name, default sampling rate, duration, description; then the rig scenarios
    /// (a vehicle over a textured ground, one retina per mount yaw) with their default rig.
    Scenarios,
    /// Simulate a scenario into a replay file (spec/files.md, replay v1), as fast as possible; a rig
    /// scenario into one replay file per retina.
    Sim(SimArgs),
    /// Stream a scenario in real time as sensor-board frames on a serial port (a virtual board).
    Board(BoardArgs),
    /// Run the chain (board or replay → `totflow` → MAVLink → decoder) and compare with the truth.
    Check(CheckArgs),
    /// Replicate the paper's experiments: PNG plots, CSV data and summary.md with the paper's numbers beside ours.
    Report(ReportArgs),
    /// Soak test: the virtual board streams into `totflow --source pty --out pty` in real time for
    /// a long time (30 min by default), leaving every minute and corrupting bytes; prints RSS
    /// growth, rate error, OPTICAL_FLOW_RAD interval contiguity, reconnect times and samples
    /// sent vs taken in, and exits 1 when a target is missed.
    Soak(SoakArgs),
    /// Close the loop with an ArduCopter SITL: render the rig's retinas from the SITL's true state,
    /// feed them as virtual boards to `totflow` (a separate process) whose flow goes to the SITL,
    /// and fly a mission on it (spec/cli.md). Needs root (a private network namespace) unless
    /// --no-netns or --mission none.
    Fly(FlyArgs),
}

#[derive(Args)]
#[command(after_help = "\
Run: cargo run --release --bin totflow-hil -- soak (the issue's 30 min; `cargo test --release \
--test soak` runs a 60 s version). Figures, all from the messages' own time_usec (never from when they were read): RSS (VmRSS of \
the totflow process) after the warm-up, at the end, growth and max; the OPTICAL_FLOW rate over \
the run vs --rate; OPTICAL_FLOW_RAD contiguity (each interval starts where the previous ended; \
frames lost on the pty, seen as MAVLink sequence jumps, are counted as lost, other gaps are \
classified as inside a board absence or not); per absence the time from the board's return to \
the first valid OPTICAL_FLOW, less the run's cold start (the estimator's refill, ≈ 0.6 s at \
100 °/s); samples the board sent intact vs the bridge's 'samples in'. Targets: RSS growth ≤ 1 \
MiB, rate error ≤ 0.1 %, no RAD gap outside absences, reconnect ≤ 1 s, every sample accounted \
for. Ctrl-C stops early and reports what was measured.")]
struct SoakArgs {
    /// Run for M minutes of streaming [default: 30].
    #[arg(long, value_name = "M", conflicts_with = "seconds")]
    minutes: Option<f64>,
    /// Run for S seconds of streaming instead of --minutes (extended by 3 s after an absence's
    /// return so every return is judged).
    #[arg(long, value_name = "S")]
    seconds: Option<f64>,
    /// The board leaves every S seconds (away for --away s before each multiple of S); 0 = never.
    #[arg(long, value_name = "S", default_value_t = 60.0)]
    disconnect_every: f64,
    /// Each absence lasts S seconds (the board closes the bridge's source pty, then reopens it
    /// and flags its next frame RESTART).
    #[arg(long, value_name = "S", default_value_t = 2.0)]
    away: f64,
    /// Probability that each byte the board sends is corrupted (0.001 = 0.1 %; a 42-byte frame
    /// is then lost to its CRC with probability ≈ 4.1 %).
    #[arg(long, value_name = "P", default_value_t = 0.001)]
    corrupt_bytes: f64,
    /// totflow --rate: OPTICAL_FLOW and OPTICAL_FLOW_RAD messages per second, Hz.
    #[arg(long, value_name = "HZ", default_value_t = 100.0)]
    rate: f64,
    /// Single-retina scenario the board streams, held in its last state past its own end
    /// (`constant`: 100 °/s for ever), at its sampling rate (1 kHz).
    #[arg(long, value_name = "NAME", default_value = "constant")]
    scenario: String,
    /// Seed of the simulation and of the corrupted bytes.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Unplug the board for real: it is a pty behind a symlink (as udev names a USB adapter) that
    /// hangs up and disappears when it leaves and comes back as a new pty, which totflow must
    /// reopen (`--source serial:LINK`). Without it the board writes to totflow's own source pty
    /// and leaving is silence
    #[arg(long)]
    replug: bool,
    /// RSS growth counts from the first sample at or after S seconds [default: 60, or a third
    /// of a run shorter than 3 min].
    #[arg(long, value_name = "S")]
    rss_warmup: Option<f64>,
    /// Target: largest RSS growth after the warm-up, MiB.
    #[arg(long, value_name = "MIB", default_value_t = 1.0)]
    max_rss_growth: f64,
    /// Target: largest |rate error|, percent.
    #[arg(long, value_name = "PCT", default_value_t = 0.1)]
    max_rate_error: f64,
    /// Target: largest reconnect time (return to valid less the cold start), seconds.
    #[arg(long, value_name = "S", default_value_t = 1.0)]
    max_reconnect: f64,
}

#[derive(Args)]
struct FlyArgs {
    /// hold | limits | box | baseline (hold and box on SITL's ideal flow sensor) | all | none, or a
    /// comma-separated list.
    #[arg(long, default_value = "hold")]
    mission: String,
    /// The ArduCopter SITL binary [default: $ARDUPILOT_SITL, else ../shared/tools/ardupilot/arducopter].
    #[arg(long, value_name = "PATH")]
    ardupilot: Option<PathBuf>,
    /// Which autopilot flies: ardupilot (ArduCopter SITL) or px4 (PX4 SITL with SIH: hold, box,
    /// baseline on its GPS, none).
    #[arg(long, default_value = "ardupilot")]
    autopilot: String,
    /// The PX4 SITL tree (bin/px4, etc/) [default: $PX4_SITL, else ../shared/tools/px4].
    #[arg(long, value_name = "PATH")]
    px4: Option<PathBuf>,
    /// The rig: one mount yaw per retina, degrees, comma-separated.
    #[arg(
        long = "mount-yaw",
        value_name = "LIST",
        default_value = "0,90",
        allow_hyphen_values = true
    )]
    mount_yaw: String,
    /// `none`: the SITL link carrying its true state (e.g. tcpout:127.0.0.1:5763; SIM_STATE is
    /// asked for; PX4: udpin:127.0.0.1:14550, HIL_STATE_QUATERNION).
    #[arg(long, value_name = "CONN")]
    state: Option<String>,
    /// `none`: where totflow sends the flow (e.g. tcpout:127.0.0.1:5762, a SITL serial port with
    /// FLOW_TYPE 5; PX4: udpout:127.0.0.1:14580, its onboard link).
    #[arg(long, value_name = "CONN")]
    flow: Option<String>,
    /// `hold`: seconds of position hold [default: 60]; `none`: stop after this many seconds [default: never].
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
    /// `hold` and `box`: the height to take off to, m (2–4; `limits` flies at 5 m) [default: 2
    /// for ardupilot, 3 for px4].
    #[arg(long, value_name = "M")]
    height: Option<f64>,
    /// Write the top view and flow plots (PNG), the tracks (CSV) and table.md here.
    #[arg(long, value_name = "DIR")]
    report: Option<PathBuf>,
    /// The rig scenario whose ground and light the retinas see.
    #[arg(long, default_value = "hover")]
    ground: String,
    /// The flow delay given to the autopilot, ms: ArduPilot's EK3_FLOW_DELAY, PX4's
    /// EKF2_OF_DELAY. 250 matches the lag of the hover translation in the loop (README, "SITL
    /// testing"); the open-loop latency with body rates is far less.
    #[arg(long = "flow-delay-ms", default_value_t = 250.0)]
    flow_delay_ms: f64,
    /// One more argument for the `totflow` process, repeatable (e.g. `--totflow-arg=--lattice`).
    #[arg(long = "totflow-arg", value_name = "ARG", allow_hyphen_values = true)]
    totflow_arg: Vec<String>,
    /// One more autopilot parameter for the SITL it starts, repeatable (e.g. `--param
    /// EK3_FLOW_M_NSE=0.5`); it overrides the mission's own (after `--flow-delay-ms`).
    #[arg(long = "param", value_name = "NAME=VALUE", allow_hyphen_values = true)]
    param: Vec<String>,
    /// Run the SITL on the host's loopback instead of a private network namespace (it binds ports
    /// on every interface).
    #[arg(long)]
    no_netns: bool,
}

#[derive(Args)]
struct ScenarioArgs {
    /// Scenario name (see `totflow-hil scenarios`).
    #[arg(long)]
    scenario: String,
    /// Sampling rate Fe in Hz [default: the scenario's, see `scenarios`].
    #[arg(long)]
    fe: Option<f64>,
    /// Seed of all random draws (scene, mismatch, noise, faults).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Duration in seconds of simulated time [default: the scenario's].
    #[arg(long)]
    duration: Option<f64>,
    /// Scene: natural (procedural 1/f), grass, gravel or brick [default: the scenario's].
    #[arg(long)]
    scene: Option<String>,
}

impl ScenarioArgs {
    fn options(&self, faults: FaultConfig) -> Result<(&'static Scenario, SimOptions)> {
        let scenario = Scenario::by_name(&self.scenario)?;
        Ok((scenario, self.sim_options(faults)?))
    }

    fn sim_options(&self, faults: FaultConfig) -> Result<SimOptions> {
        let scene = match &self.scene {
            None => None,
            Some(name) => Some(SceneKind::from_name(name).with_context(|| {
                format!("unknown scene {name:?}: use natural, grass, gravel or brick")
            })?),
        };
        Ok(SimOptions {
            fe_hz: self.fe,
            seed: self.seed,
            duration_s: self.duration,
            scene,
            faults,
        })
    }
}

#[derive(Args)]
struct SimArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Replay file to write (CSV, replay v1). A rig scenario writes one per retina: repeat `--out`,
    /// in the order of `--mount-yaw`.
    #[arg(long, required = true, value_name = "PATH")]
    out: Vec<PathBuf>,
    /// Rig scenarios only: the retinas' mount yaws in degrees, comma-separated, one per retina
    /// (positive turns the retina's x axis from forward towards the right, facing down), e.g.
    /// `0,90` [default: the scenario's rig, see `scenarios`].
    #[arg(long, value_name = "LIST", allow_hyphen_values = true)]
    mount_yaw: Option<String>,
    /// Also write the ground truth (CSV: t_s, of_dps, displacement, irradiance, distance, phase,
    /// flight). For a rig scenario: t_s, flow_rate_x, flow_rate_y (rad/s, MAVLink body flow),
    /// of_dps_0… (each retina's OF, °/s), height_m, phase, range_m, irradiance_w_cm2 and the pose.
    #[arg(long)]
    truth: Option<PathBuf>,
    /// Add of_true_dps, gyro_y_dps (body pitch rate) and irradiance_w_cm2 columns to the replay file
    /// (rig scenarios: of_true_dps, gyro_x_dps, gyro_y_dps, gyro_z_dps, irradiance_w_cm2).
    #[arg(long)]
    truth_columns: bool,
    /// Sampling-time jitter, standard deviation in µs.
    #[arg(long, default_value_t = 0.0)]
    jitter_us: f64,
    /// Probability that a sample is dropped.
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Probability that a sample has a glitched pixel (NaN, > 1, < 0).
    #[arg(long, default_value_t = 0.0)]
    glitch_rate: f64,
    /// Rig scenarios only: fly these poses (a pose CSV, e.g. `fly --report`'s `*-poses.csv`)
    /// over the scenario's ground and light instead of its scripted flight, from the first pose to
    /// the last (`--duration` shortens it).
    #[arg(long, value_name = "FILE")]
    poses: Option<PathBuf>,
}

#[derive(Args)]
struct BoardArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// `pty` (create a virtual serial port pair, print `PTY <path>` first) or a serial device path.
    #[arg(long)]
    port: String,
    /// Baud rate for a device (a pty ignores it). 1 kHz needs ≥ 460800 (42-byte frames).
    #[arg(long, default_value_t = 921_600)]
    baud: u32,
    /// Probability that a frame is corrupted (bit flip, garbage before it, or cut).
    #[arg(long, default_value_t = 0.0)]
    corrupt_rate: f64,
    /// Probability that each byte sent is corrupted (XOR with a random non-zero value), line
    /// noise independent of --corrupt-rate.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    corrupt_bytes: f64,
    /// Probability that a frame is not sent (sequence gap).
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Disconnect after S seconds of streaming [default: never].
    #[arg(long, value_name = "S")]
    disconnect_after: Option<f64>,
    /// Reconnect S seconds after a disconnection, then repeat the cycle [default: stop at the first
    /// disconnection]. A pty stays open and goes silent; a device is closed and reopened.
    #[arg(long, value_name = "S")]
    reconnect_after: Option<f64>,
}

#[derive(Args)]
struct CheckArgs {
    /// Scenario name, a comma-separated list, or `all`.
    #[arg(long)]
    scenario: String,
    /// Time-of-travel method given to `totflow --method`: threshold, xcorr or hybrid.
    #[arg(long, default_value = "xcorr")]
    method: String,
    /// Sampling rate Fe in Hz [default: each scenario's].
    #[arg(long)]
    fe: Option<f64>,
    /// `max`: simulate a replay file and run `totflow --speed max` on it (fast, message times are
    /// sample times); `realtime`: the virtual board streams into `totflow --source pty` in real
    /// time and the output pty (and UDP for `reverse`) is decoded on arrival.
    #[arg(long, default_value = "max")]
    speed: String,
    /// Run each scenario for S seconds of simulated time instead of its full length.
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
    /// Seed of the simulation.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write check.csv (one row per scenario and stream) and NAME.csv (t, truth, flow, quality).
    #[arg(long, value_name = "DIR")]
    report: Option<PathBuf>,
    /// Rig scenarios: leave the vehicle's gyro out of the replay files (by default they carry
    /// `gyro_x_dps,gyro_y_dps`, the body rates an autopilot would send; `totflow` uses them for
    /// the unmeasured axis and to calibrate the slow method)
    #[arg(long)]
    no_gyro: bool,
}

#[derive(Args)]
struct ReportArgs {
    /// Directory for fig5/fig6/flight/errors PNGs, their CSV data and summary.md (created if missing).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

fn report_cmd(a: ReportArgs) -> Result<ExitCode> {
    let bar = indicatif::ProgressBar::new(1);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} {msg} [{elapsed}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let t0 = Instant::now();
    let r = crate::report::report(&a.out, |done, total, label| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
        bar.set_message(label.to_string());
    });
    bar.finish_and_clear();
    let r = r.with_context(|| format!("report into {}", a.out.display()))?;
    for f in &r.files {
        println!("{}", f.display());
    }
    eprintln!(
        "report written to {} in {:.1} s",
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

/// The `totflow-hil` command line (the root package's `totflow-hil` binary calls this).
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("totflow-hil: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The command line from `args` (the program name first), for tests: like [`main`], but the error is
/// returned instead of printed, and a command line that does not parse is an error too.
pub fn run_args<I, T>(args: I) -> Result<ExitCode>
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    run(Cli::try_parse_from(args)?)
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Scenarios => {
            let mut out = std::io::stdout().lock();
            writeln!(
                out,
                "{:<13} {:>7} {:>8}  description",
                "name", "fe_hz", "dur_s"
            )?;
            for s in SCENARIOS {
                writeln!(
                    out,
                    "{:<13} {:>7} {:>8.1}  {}",
                    s.name,
                    s.default_fe_hz,
                    s.duration_s()?,
                    s.description
                )?;
            }
            writeln!(
                out,
                "rig scenarios: a vehicle over a textured ground, one retina per --mount-yaw (default rig in brackets)"
            )?;
            for s in RIG_SCENARIOS {
                writeln!(
                    out,
                    "{:<13} {:>7} {:>8.1}  [{}] {}",
                    s.name,
                    s.default_fe_hz,
                    s.duration_s()?,
                    yaw_list(s.default_mount_yaws_deg),
                    s.description
                )?;
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Sim(a) => sim(a),
        Command::Board(a) => board_cmd(a),
        Command::Check(a) => check_cmd(a),
        Command::Report(a) => report_cmd(a),
        Command::Fly(a) => fly_cmd(a),
        Command::Soak(a) => soak_cmd(a),
    }
}

fn sim(a: SimArgs) -> Result<ExitCode> {
    if let Some(rig) = RigScenario::find(&a.scenario.scenario) {
        return rig_sim(rig, a);
    }
    if a.mount_yaw.is_some() || a.poses.is_some() {
        bail!(
            "--mount-yaw and --poses are for rig scenarios (see `totflow-hil scenarios`); {} has a single retina",
            a.scenario.scenario
        );
    }
    let [out_path] = a.out.as_slice() else {
        bail!(
            "{} has a single retina: give one --out, not {}",
            a.scenario.scenario,
            a.out.len()
        );
    };
    if !(a.jitter_us >= 0.0 && a.jitter_us.is_finite()) {
        bail!("--jitter-us must be ≥ 0");
    }
    let faults = FaultConfig {
        jitter_s: a.jitter_us * 1e-6,
        drop_rate: a.drop_rate,
        glitch_rate: a.glitch_rate,
    };
    let (scenario, opts) = a.scenario.options(faults)?;
    let wall = Instant::now();
    let mut sim = scenario.simulator(&opts)?;
    let cfg = sim.config().clone();
    let comments = vec![
        format!("totflow-hil {} sim", env!("CARGO_PKG_VERSION")),
        format!(
            "scenario={} fe_hz={} seed={} duration_s={} scene={}",
            scenario.name,
            cfg.fe_hz,
            cfg.seed,
            cfg.duration_s,
            sim.world().scene.name()
        ),
        format!(
            "faults: jitter_s={} drop_rate={} glitch_rate={}",
            cfg.faults.jitter_s, cfg.faults.drop_rate, cfg.faults.glitch_rate
        ),
        scenario.description.to_string(),
    ];
    let extra: &[&str] = if a.truth_columns {
        &["of_true_dps", "gyro_y_dps", "irradiance_w_cm2"]
    } else {
        &[]
    };
    let mut out = ReplayWriter::create(out_path, &comments, extra)?;
    let mut truth = match &a.truth {
        Some(p) => {
            let f = File::create(p).with_context(|| format!("creating {}", p.display()))?;
            Some(TruthWriter::new(BufWriter::new(f), &comments)?)
        }
        None => None,
    };
    let mut n = 0u64;
    let mut last_t = 0.0;
    while let Some(s) = sim.next_sample() {
        let x = [
            s.truth.of_dps,
            s.truth.flight.map(|f| f.pitch_rate_dps).unwrap_or(0.0),
            s.truth.irradiance_w_cm2,
        ];
        out.write(&s.sample, &x)
            .with_context(|| format!("writing {}", out_path.display()))?;
        if let Some(t) = truth.as_mut() {
            t.write(&s.truth).context("writing the truth file")?;
        }
        n += 1;
        last_t = s.sample.t.as_secs_f64();
    }
    out.finish()
        .with_context(|| format!("writing {}", out_path.display()))?;
    if let Some(t) = truth {
        t.finish().context("writing the truth file")?;
    }
    let secs = wall.elapsed().as_secs_f64();
    let simulated = cfg.duration_s.min(last_t + 1.0 / cfg.fe_hz);
    eprintln!(
        "{}: {n} samples, {simulated:.3} s simulated at {} Hz in {secs:.3} s wall ({:.0}× real time) -> {}",
        scenario.name,
        cfg.fe_hz,
        simulated / secs.max(1e-9),
        out_path.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// `0,90` from a list of yaws.
fn yaw_list(yaws: &[f64]) -> String {
    yaws.iter()
        .map(|y| y.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

/// Parse `--mount-yaw LIST`: comma-separated degrees, each a number within ±360°.
fn parse_mount_yaws(list: &str) -> Result<Vec<f64>> {
    list.split(',')
        .map(|item| {
            let item = item.trim();
            match item.parse::<f64>() {
                Ok(y) if y.is_finite() && y.abs() <= 360.0 => Ok(y),
                _ => bail!("--mount-yaw {list:?}: {item:?} is not an angle in degrees within ±360"),
            }
        })
        .collect()
}

/// `sim` for a rig scenario: one replay file per retina, the 2-D truth.
fn rig_sim(rig: &'static RigScenario, a: SimArgs) -> Result<ExitCode> {
    if a.jitter_us != 0.0 || a.drop_rate != 0.0 || a.glitch_rate != 0.0 {
        bail!(
            "--jitter-us, --drop-rate and --glitch-rate are for single-retina scenarios; {} is a rig scenario",
            rig.name
        );
    }
    let yaws = match &a.mount_yaw {
        Some(list) => parse_mount_yaws(list)?,
        None => rig.default_mount_yaws_deg.to_vec(),
    };
    if a.out.len() != yaws.len() {
        bail!(
            "{} retina(s) (mount yaws {}) but {} --out file(s): give one --out per retina, in order",
            yaws.len(),
            yaw_list(&yaws),
            a.out.len()
        );
    }
    let opts = a.scenario.sim_options(FaultConfig::default())?;
    let wall = Instant::now();
    let mut pose_span = None;
    let mut sim = match &a.poses {
        None => rig.simulator(&opts, &yaws)?,
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading --poses {}", path.display()))?;
            let poses = crate::pose::read_pose_csv(&text)
                .map_err(|e| anyhow::anyhow!("--poses {}: {e}", path.display()))?;
            if poses.len() < 2 {
                bail!(
                    "--poses {}: {} pose(s); a flight needs at least two",
                    path.display(),
                    poses.len()
                );
            }
            pose_span = Some(poses[poses.len() - 1].t_s - poses[0].t_s);
            let mut sim = rig.track_simulator(&opts, &yaws)?;
            for (i, p) in poses.into_iter().enumerate() {
                sim.push_pose(p).map_err(|e| {
                    anyhow::anyhow!("--poses {}: pose {}: {e}", path.display(), i + 1)
                })?;
            }
            sim
        }
    };
    let cfg = sim.config().clone();
    let duration_s = match (cfg.duration_s, pose_span) {
        (Some(d), Some(span)) => d.min(span),
        (d, span) => d.or(span).unwrap_or(0.0),
    };
    let scene = opts.scene.map(SceneKind::name).unwrap_or("default");
    let mut common = vec![
        format!("totflow-hil {} sim", env!("CARGO_PKG_VERSION")),
        format!(
            "scenario={} fe_hz={} seed={} duration_s={duration_s} scene={scene} mount_yaw_deg={}",
            rig.name,
            cfg.fe_hz,
            cfg.seed,
            yaw_list(&yaws)
        ),
        rig.description.to_string(),
    ];
    if let Some(p) = &a.poses {
        common.push(format!(
            "poses={} (the scenario's ground and light, these poses instead of its flight)",
            p.display()
        ));
    }
    let extra: &[&str] = if a.truth_columns {
        &[
            "of_true_dps",
            "gyro_x_dps",
            "gyro_y_dps",
            "gyro_z_dps",
            "irradiance_w_cm2",
        ]
    } else {
        &[]
    };
    let mut outs = Vec::with_capacity(yaws.len());
    for (i, (path, yaw)) in a.out.iter().zip(&yaws).enumerate() {
        let mut comments = common.clone();
        comments.push(format!("retina {i} of {}: mount_yaw_deg={yaw}", yaws.len()));
        outs.push((path, ReplayWriter::create(path, &comments, extra)?));
    }
    let mut truth = match &a.truth {
        Some(p) => {
            let f = File::create(p).with_context(|| format!("creating {}", p.display()))?;
            Some(RigTruthWriter::new(BufWriter::new(f), &common, yaws.len())?)
        }
        None => None,
    };
    let mut n = 0u64;
    let mut last_t = 0.0;
    while let Some(s) = sim.next_instant() {
        let p = &s.truth.pose;
        for ((path, w), r) in outs.iter_mut().zip(&s.retinas) {
            let x = [
                r.of_dps,
                p.p.to_degrees(),
                p.q.to_degrees(),
                p.r.to_degrees(),
                s.truth.irradiance_w_cm2,
            ];
            w.write(&r.sample, &x)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        if let Some(t) = truth.as_mut() {
            t.write(&s).context("writing the truth file")?;
        }
        n += 1;
        last_t = s.truth.t_s;
    }
    for (path, w) in outs {
        w.finish()
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(t) = truth {
        t.finish().context("writing the truth file")?;
    }
    let secs = wall.elapsed().as_secs_f64();
    let simulated = match pose_span {
        // The track's clock starts at its first pose.
        Some(_) => duration_s,
        None => duration_s.min(last_t + 1.0 / cfg.fe_hz),
    };
    eprintln!(
        "{}: {n} instants × {} retinas, {simulated:.3} s simulated at {} Hz in {secs:.3} s wall ({:.0}× real time) -> {}",
        rig.name,
        yaws.len(),
        cfg.fe_hz,
        simulated / secs.max(1e-9),
        a.out
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(ExitCode::SUCCESS)
}

fn check_cmd(a: CheckArgs) -> Result<ExitCode> {
    let mode = check::Mode::from_name(&a.speed)
        .with_context(|| format!("--speed {:?}: use max or realtime", a.speed))?;
    if let Some(d) = a.duration
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration must be > 0 s");
    }
    let opts = check::CheckOptions {
        scenarios: check::CheckOptions::scenarios_from(&a.scenario)?,
        method: a.method,
        fe_hz: a.fe,
        duration_s: a.duration,
        seed: a.seed,
        mode,
        report_dir: a.report,
        gyro: !a.no_gyro,
        totflow_bin: check::CheckOptions::default_totflow_bin()?,
    };
    let mut out = std::io::stdout().lock();
    let ok = check::run(&opts, &mut out)?;
    Ok(if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn board_cmd(a: BoardArgs) -> Result<ExitCode> {
    let (scenario, opts) = a.scenario.options(FaultConfig::default())?;
    let faults = BoardFaults {
        corrupt_rate: a.corrupt_rate,
        byte_corrupt_rate: a.corrupt_bytes,
        drop_rate: a.drop_rate,
        disconnect_after_s: a.disconnect_after,
        reconnect_after_s: a.reconnect_after,
    };
    let sim = scenario.simulator(&opts)?;
    let fe = sim.config().fe_hz;
    let mut board = Board::new(sim, faults, opts.seed).map_err(anyhow::Error::msg)?;
    let mut link = if a.port == "pty" {
        let link = BoardPort::pty()?;
        println!("PTY {}", link.name());
        link
    } else {
        let link = BoardPort::device(PathBuf::from(&a.port), a.baud)?;
        println!("PORT {}", link.name());
        link
    };
    std::io::stdout().flush()?;
    eprintln!(
        "{}: streaming at {fe} Hz on {} (Ctrl-C to stop)",
        scenario.name,
        link.name()
    );
    let report = board::stream(&mut board, &mut link, || true)?;
    let b = report.board;
    eprintln!(
        "sent {} frames ({} corrupted, {} with corrupted bytes ({} bytes), {} dropped, {} while disconnected, {} disconnections), {} refused by the port (nobody reading)",
        b.frames_sent,
        b.frames_corrupted,
        b.frames_byte_corrupted,
        b.bytes_corrupted,
        b.frames_dropped,
        b.frames_while_disconnected,
        b.disconnections,
        report.tx_timeouts
    );
    Ok(ExitCode::SUCCESS)
}

fn soak_cmd(a: SoakArgs) -> Result<ExitCode> {
    use crate::soak::{self, SoakOptions, SoakTargets};
    let duration_s = match (a.minutes, a.seconds) {
        (_, Some(s)) => s,
        (Some(m), None) => m * 60.0,
        (None, None) => 1800.0,
    };
    if !(duration_s.is_finite() && duration_s > 0.0) {
        bail!("--minutes/--seconds must give a duration > 0");
    }
    if !(a.max_rss_growth.is_finite() && a.max_rss_growth >= 0.0) {
        bail!("--max-rss-growth must be ≥ 0 MiB");
    }
    let rss_warmup_s = a.rss_warmup.unwrap_or(if duration_s < 180.0 {
        duration_s / 3.0
    } else {
        60.0
    });
    let opts = SoakOptions {
        duration_s,
        disconnect_every_s: a.disconnect_every,
        away_s: a.away,
        corrupt_bytes: a.corrupt_bytes,
        rate_hz: a.rate,
        scenario: a.scenario,
        seed: a.seed,
        replug: a.replug,
        rss_warmup_s,
        progress_every_s: Some(60.0),
        targets: SoakTargets {
            rss_growth_kib: (a.max_rss_growth * 1024.0).round() as u64,
            rate_error: a.max_rate_error / 100.0,
            reconnect_s: a.max_reconnect,
        },
        ..SoakOptions::new(check::CheckOptions::default_totflow_bin()?)
    };
    ctrlc::set_handler(|| soak::STOP.store(true, std::sync::atomic::Ordering::Relaxed))?;
    let mut out = std::io::stdout().lock();
    let report = soak::run(&opts, &mut out)?;
    let failures = report.failures(&opts.targets);
    if failures.is_empty() {
        writeln!(out, "soak: all targets met")?;
        Ok(ExitCode::SUCCESS)
    } else {
        for f in &failures {
            writeln!(out, "soak: MISSED: {f}")?;
        }
        Ok(ExitCode::FAILURE)
    }
}

/// The height `hold` and `box` take off to, m: `--height` within the issue's 2–4 m band, else
/// the autopilot's default. ArduCopter holds tighter at 2 m (it overshoots to ≈ 2.5 m) than at
/// 3 m (≈ 3.5 m), measured with `fly --mission hold` (README, "SITL testing"); PX4's Offboard
/// takeoff at 2 m was not better (one hold of two did not climb), so it keeps 3 m.
fn fly_height(given: Option<f64>, autopilot: crate::fly::Autopilot) -> Result<f64> {
    let h = given.unwrap_or(match autopilot {
        crate::fly::Autopilot::ArduPilot => 2.0,
        crate::fly::Autopilot::Px4 => 3.0,
    });
    if !(h.is_finite() && (2.0..=4.0).contains(&h)) {
        bail!("--height {h}: hold and box fly at 2…4 m");
    }
    Ok(h)
}

fn fly_missions(
    list: &str,
    autopilot: crate::fly::Autopilot,
) -> Result<Vec<(crate::fly::Mission, crate::fly::Sensor)>> {
    use crate::fly::{Autopilot, Mission as M, Sensor as S};
    let px4 = autopilot == Autopilot::Px4;
    // ArduPilot's baseline is SITL's ideal flow sensor; PX4's is its own simulated GPS.
    let base = if px4 { S::Gps } else { S::Ideal };
    let mut v = Vec::new();
    for m in list.split(',').map(str::trim) {
        match m {
            "hold" => v.push((M::Hold, S::Totflow)),
            "limits" if px4 => bail!(
                "--mission limits is ArduPilot's OpticalFlowLimits sequence; --autopilot px4 flies hold, box, baseline, all or none"
            ),
            "limits" => v.push((M::Limits, S::Totflow)),
            "box" => v.push((M::Box, S::Totflow)),
            "baseline" => v.extend([(M::Hold, base), (M::Box, base)]),
            "all" if px4 => v.extend([
                (M::Hold, S::Totflow),
                (M::Box, S::Totflow),
                (M::Hold, base),
                (M::Box, base),
            ]),
            "all" => v.extend([
                (M::Hold, S::Totflow),
                (M::Limits, S::Totflow),
                (M::Box, S::Totflow),
                (M::Hold, base),
                (M::Box, base),
            ]),
            "none" => v.push((M::None, S::Totflow)),
            other => {
                bail!("--mission '{other}': expected hold, limits, box, baseline, all or none")
            }
        }
    }
    if v.iter().any(|m| m.0 == M::None) && v.len() > 1 {
        bail!("--mission none cannot be combined with other missions");
    }
    Ok(v)
}

fn fly_cmd(a: FlyArgs) -> Result<ExitCode> {
    use crate::fly::{self, Autopilot, Mission};
    let autopilot = match a.autopilot.as_str() {
        "ardupilot" => Autopilot::ArduPilot,
        "px4" => Autopilot::Px4,
        other => bail!("--autopilot '{other}': expected ardupilot or px4"),
    };
    let missions = fly_missions(&a.mission, autopilot)?;
    let mount_yaws_deg: Vec<f64> = a
        .mount_yaw
        .split(',')
        .map(|y| y.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| {
            format!(
                "--mount-yaw '{}': expected degrees, comma-separated",
                a.mount_yaw
            )
        })?;
    if mount_yaws_deg.is_empty() || mount_yaws_deg.len() > 8 {
        bail!("--mount-yaw: 1…8 retinas");
    }
    let height_m = fly_height(a.height, autopilot)?;
    if !(a.flow_delay_ms.is_finite() && (0.0..=250.0).contains(&a.flow_delay_ms)) {
        bail!(
            "--flow-delay-ms {}: EK3_FLOW_DELAY takes 0…250 ms",
            a.flow_delay_ms
        );
    }
    if let Some(d) = a.duration
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration {d}: expected seconds > 0");
    }
    let params = a
        .param
        .iter()
        .map(|p| fly::parse_param(p))
        .collect::<Result<Vec<_>, _>>()?;
    let none = missions.iter().any(|m| m.0 == Mission::None);
    if none && !params.is_empty() {
        bail!("--param: --mission none starts no SITL (set parameters on the SITL you run)");
    }
    if none && (a.state.is_none() || a.flow.is_none()) {
        bail!("--mission none needs --state CONN and --flow CONN (the SITL runs elsewhere)");
    }
    crate::scenario::RigScenario::by_name(&a.ground)?;
    // Everything the SITL binds stays in a private namespace: re-run there.
    if !none && !a.no_netns && std::env::var_os(fly::NETNS_ENV).is_none() {
        let args: Vec<std::ffi::OsString> = std::env::args_os().skip(1).collect();
        let status = fly::reexec_in_netns(&args)?;
        return Ok(ExitCode::from(
            status.code().unwrap_or(1).clamp(0, 255) as u8
        ));
    }
    let opts = fly::FlyOptions {
        autopilot,
        px4: a.px4,
        missions,
        ardupilot: a.ardupilot,
        mount_yaws_deg,
        state: a.state,
        flow: a.flow,
        duration_s: a.duration,
        height_m,
        report: a.report.clone(),
        totflow_bin: check::CheckOptions::default_totflow_bin()?,
        ground: a.ground,
        flow_delay_ms: a.flow_delay_ms,
        totflow_args: a.totflow_arg,
        params,
    };
    ctrlc::set_handler(|| fly::STOP.store(true, std::sync::atomic::Ordering::Relaxed))?;
    let results = if none {
        vec![fly::attach_only(&opts, &fly::STOP)?]
    } else {
        fly::run(&opts)?
    };
    let table = fly::table(&results);
    print!("{table}");
    if let Some(dir) = &a.report {
        std::fs::create_dir_all(dir)?;
        std::fs::write(dir.join("table.md"), format!("```\n{table}```\n"))?;
    }
    Ok(if results.iter().all(|r| r.passed()) {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

#[cfg(test)]
mod tests {
    use super::{fly_height, fly_missions};
    use crate::fly::{Autopilot, Mission as M, Sensor as S};

    #[test]
    fn each_autopilot_flies_its_own_missions_and_baseline() {
        let ap = fly_missions("all", Autopilot::ArduPilot).unwrap();
        assert_eq!(ap.len(), 5);
        assert!(ap.contains(&(M::Limits, S::Totflow)) && ap.contains(&(M::Box, S::Ideal)));
        // PX4: no ArduPilot autotest, and its baseline is its own GPS.
        let px = fly_missions("all", Autopilot::Px4).unwrap();
        assert_eq!(
            px,
            vec![
                (M::Hold, S::Totflow),
                (M::Box, S::Totflow),
                (M::Hold, S::Gps),
                (M::Box, S::Gps)
            ]
        );
        assert_eq!(
            fly_missions("baseline", Autopilot::Px4).unwrap(),
            vec![(M::Hold, S::Gps), (M::Box, S::Gps)]
        );
        let e = fly_missions("hold,limits", Autopilot::Px4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("limits") && e.contains("px4"), "{e}");
        assert!(fly_missions("none,hold", Autopilot::Px4).is_err());
        assert!(fly_missions("hover", Autopilot::ArduPilot).is_err());
    }

    #[test]
    fn the_hold_height_defaults_per_autopilot_and_stays_in_the_band() {
        assert_eq!(fly_height(None, Autopilot::ArduPilot).unwrap(), 2.0);
        assert_eq!(fly_height(None, Autopilot::Px4).unwrap(), 3.0);
        assert_eq!(fly_height(Some(3.5), Autopilot::ArduPilot).unwrap(), 3.5);
        for bad in [1.9, 4.1, f64::NAN, f64::INFINITY, -2.0] {
            let e = fly_height(Some(bad), Autopilot::Px4)
                .unwrap_err()
                .to_string();
            assert!(e.contains("--height") && e.contains("2…4 m"), "{e}");
        }
    }
}
