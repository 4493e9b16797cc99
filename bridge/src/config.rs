//! Configuration: command line and TOML file (same keys; the command line
//! wins), validated into a [`RunConfig`] before anything is opened.

use std::path::PathBuf;

use clap::Parser;
use serde::Deserialize;
use totflow_core::{EstimatorConfig, FusionConfig, Method};

use crate::link::ConnSpec;
use crate::peripheral::{MAX_RATE_HZ, MIN_RATE_HZ, MessageSet, PeripheralConfig};
use crate::source::SourceSpec;

/// Default output: a GCS or SITL listening on the standard port.
pub const DEFAULT_OUT: &str = "udpout:127.0.0.1:14550";

/// The options of `totflow [run]` (the command itself is [`crate::cli`]'s).
#[derive(Parser, Debug, Default, Clone)]
#[command(name = "totflow")]
pub struct Args {
    /// Sample source, one per retina (repeatable): sim[:SCENARIO] | replay:PATH.csv | serial:PATH:BAUD |
    /// pty [default: sim:paper-flight]. Several `sim:` sources are retinas of one simulated vehicle
    #[allow(rustdoc::broken_intra_doc_links)] // `sim[:SCENARIO]` is `--help` text, not a link
    #[arg(long = "source", value_name = "SRC")]
    pub source: Vec<String>,
    /// Output, repeatable; each gets the same stream: serial:PATH:BAUD, udpout:HOST:PORT, udpin:HOST:PORT,
    /// tcpout:HOST:PORT, tcpin:HOST:PORT, pty, file:PATH, tlog:PATH [default: udpout:127.0.0.1:14550]
    #[arg(long = "out", value_name = "CONN")]
    pub out: Vec<String>,
    /// Rate of each flow message, Hz (1…1000); changeable at run time with MAV_CMD_SET_MESSAGE_INTERVAL [default: 100]
    #[arg(long, value_name = "HZ", allow_hyphen_values = true)]
    pub rate: Option<f64>,
    /// Time-of-travel method: threshold | xcorr | hybrid [default: xcorr]
    #[arg(long, value_name = "M")]
    pub method: Option<String>,
    /// Messages to send, comma-separated: flow (OPTICAL_FLOW, ArduPilot), flow_rad (OPTICAL_FLOW_RAD, PX4),
    /// heartbeat [default: flow,flow_rad,heartbeat]
    #[arg(long, value_name = "LIST")]
    pub messages: Option<String>,
    /// MAVLink system id: the vehicle's, 1…255 [default: 1]
    #[arg(long, value_name = "N")]
    pub sysid: Option<u32>,
    /// MAVLink component id, 1…255 [default: 192 = MAV_COMP_ID_ONBOARD_COMPUTER2: we serve parameters;
    /// 158 = MAV_COMP_ID_PERIPHERAL, the id of devices without parameters, works too]
    #[arg(long, value_name = "N")]
    pub compid: Option<u32>,
    /// Yaw of each retina's x axis from the vehicle's forward axis, degrees, facing down: one angle per
    /// --source, comma-separated, in order (e.g. 0,90) [default: 0]
    #[arg(
        long = "mount-yaw",
        value_name = "DEG[,DEG…]",
        allow_hyphen_values = true
    )]
    pub mount_yaw: Option<String>,
    /// realtime | max | FACTOR (e.g. 4 = four times real time). In max, message times and rates follow
    /// sample time [default: realtime]
    #[arg(long, value_name = "SPEED")]
    pub speed: Option<String>,
    /// Stop after S seconds of sample time [default: run until the source ends or Ctrl-C]
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    pub duration: Option<f64>,
    /// Write every per-LMS measurement to this CSV (t_s,lms,method,of_dps,score)
    #[arg(long, value_name = "PATH")]
    pub measurements: Option<PathBuf>,
    /// Write one row per flow output to this CSV (t_s,of_dps,quality,n_meas,…)
    #[arg(long, value_name = "PATH")]
    pub fused: Option<PathBuf>,
    /// Write every slow-method estimate (hover and slow motion) to this CSV
    /// (t_s,retina,described_s,vx_dps,vy_dps,sx_dps,sy_dps,measured,valid,p_seen_dps,q_seen_dps,unexplained_dps)
    #[arg(long, value_name = "PATH")]
    pub slow: Option<PathBuf>,
    /// Stop at the first malformed replay row instead of counting and skipping it
    #[arg(long)]
    pub strict: bool,
    /// Exit at once when a serial source or output is not there at start, instead of waiting for
    /// it to appear (a sensor that enumerates after the companion computer boots)
    #[arg(long = "fail-fast")]
    pub fail_fast: bool,
    /// LMSs: rows (the paper's 10, along each retina's rows) | hex (also the 11 diagonal pixel pairs of
    /// the hexagonal lattice, at 60° and 120°: time of travel along three directions, both axes from
    /// one retina) [default: rows]
    #[arg(long, value_name = "SET")]
    pub lms: Option<String>,
    /// Lattice time of travel (experimental, off by default): track the hover's translation
    /// from the moments the image has moved by exactly one inter-pixel vector, and fuse it
    #[arg(long)]
    pub lattice: bool,
    /// Lowest fused quality sent as valid (0…255, 0 = no gate); below it the message carries quality 0 [default: 20]
    #[arg(long = "min-quality", value_name = "Q")]
    pub min_quality: Option<u32>,
    /// Latency compensation: the fraction (0…1) of each fused estimate's lag extrapolated along
    /// its recent trend, 0 = off [default: 0.5]
    #[arg(long = "lag-compensation", value_name = "F")]
    pub lag_compensation: Option<f64>,
    /// Latency compensation: the span of recent measurements its trend is fitted over, s
    /// (0.05…2) [default: 0.3]
    #[arg(long = "lag-window", value_name = "S")]
    pub lag_window: Option<f64>,
    /// Latency compensation: the lowest fused quality (0…255) that is extrapolated; a weaker
    /// estimate is sent as measured [default: 200]
    #[arg(long = "lag-min-quality", value_name = "Q")]
    pub lag_min_quality: Option<u32>,
    /// Quality factor of the 100 and 120 Hz mains-flicker notches after the band-pass
    /// (0.5…50), 0 = no notches [default: 5]
    #[arg(long = "mains-notch-q", value_name = "Q")]
    pub mains_notch_q: Option<f64>,
    /// How long a jump of the fused flow (more than 30 % from the estimate before) must hold
    /// before it is sent valid, s (0…1; 0 = from the first estimate that agrees with it)
    /// [default: 0]
    #[arg(long = "jump-confirm", value_name = "S")]
    pub jump_confirm: Option<f64>,
    /// Hold a fused estimate whose measurements stopped only if it agrees (within 30 %) with
    /// the estimate of S to 2·S before it and, with the latency compensation, its trend would
    /// not carry it beyond 30 % over the hold, s (0…1; 0 = always hold) [default: 0.05]
    #[arg(long = "hold-steady", value_name = "S")]
    pub hold_steady: Option<f64>,
    /// For S after a light change, a fused estimate from one LMS alone, or one after a gap, is
    /// sent valid when it agrees (within 30 %) with the flow sent before: light does not move
    /// the vehicle, s (0…5; 0 = off) [default: 1]
    #[arg(long = "light-recall", value_name = "S")]
    pub light_recall: Option<f64>,
    /// For the light recall's time after a light change, a fused estimate that jumps (by more
    /// than 30 %) from the flow before is sent valid only once the jump has lasted S: a jump
    /// right after a light step is more often a chance match on the adaptation, s (0…1; 0 =
    /// off) [default: 0.1]
    #[arg(long = "light-jump-confirm", value_name = "S")]
    pub light_jump_confirm: Option<f64>,
    /// A fused estimate that jumps (by more than 30 %) to a rival — measurements the estimate
    /// had been rejecting, within 0.25 s, while the flow sent stood for 0.5 s — is sent valid
    /// only once the jump has lasted S or 4 LMSs agree with it: a shadow edge crossing the
    /// retina is seen by a few LMSs at a time, s (0…1; 0 = off) [default: 0.2]
    #[arg(long = "rival-confirm", value_name = "S")]
    pub rival_confirm: Option<f64>,
    /// For 1 s after the estimator dropped a measurement as an energy transient (an edge of
    /// light far stronger than the texture: a shadow's, crossing the retina), a fused estimate
    /// that jumps (by more than 30 %) is sent valid only once the jump has lasted S, s (0…1;
    /// 0 = off) [default: 0.05]
    #[arg(long = "transient-jump-confirm", value_name = "S")]
    pub transient_jump_confirm: Option<f64>,
    /// Do not take a line (one frequency common to all pixels: an LED's PWM aliased into the
    /// band) out of the band-passed pixels [default: taken out while one is locked]
    #[arg(long = "no-flicker-line")]
    pub no_flicker_line: bool,
    /// Keep the parameters set over MAVLink (PARAM_SET: TF_RATE, TF_MIN_QUAL, TF_METHOD, TF_MSGS,
    /// TF_YAW1…) in this TOML file, written atomically; at start they override the command line
    /// [default: not kept]
    #[arg(long, value_name = "FILE")]
    pub params: Option<PathBuf>,
    /// MAVLink 2 signing key file: 64 hex digits, or one line of passphrase (key = SHA-256 of it, as
    /// MAVProxy's `signing setup`). Every frame sent is signed; inbound messages are obeyed only when
    /// signed with it. The last timestamp is kept in FILE.timestamp [default: no signing]
    #[arg(long = "signing-key", value_name = "FILE")]
    pub signing_key: Option<PathBuf>,
    /// TOML file with the same keys as these options (mount_yaw for --mount-yaw; out is a list)
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

/// A TOML value given as one item or a list (`source = "sim"` or `source = ["a", "b"]`).
#[derive(Deserialize, Debug, Clone)]
#[serde(untagged)]
enum OneOrMany<T> {
    One(T),
    Many(Vec<T>),
}

impl<T> OneOrMany<T> {
    fn into_vec(self) -> Vec<T> {
        match self {
            OneOrMany::One(x) => vec![x],
            OneOrMany::Many(v) => v,
        }
    }
}

/// The TOML file: the same keys as the flags.
#[derive(Deserialize, Debug, Default)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    source: Option<OneOrMany<String>>,
    out: Option<Vec<String>>,
    rate: Option<f64>,
    method: Option<String>,
    messages: Option<String>,
    sysid: Option<u32>,
    compid: Option<u32>,
    mount_yaw: Option<OneOrMany<f64>>,
    speed: Option<String>,
    duration: Option<f64>,
    measurements: Option<PathBuf>,
    fused: Option<PathBuf>,
    slow: Option<PathBuf>,
    strict: Option<bool>,
    fail_fast: Option<bool>,
    lms: Option<String>,
    lattice: Option<bool>,
    min_quality: Option<u32>,
    lag_compensation: Option<f64>,
    lag_window: Option<f64>,
    lag_min_quality: Option<u32>,
    mains_notch_q: Option<f64>,
    flicker_line: Option<bool>,
    jump_confirm: Option<f64>,
    hold_steady: Option<f64>,
    light_recall: Option<f64>,
    light_jump_confirm: Option<f64>,
    rival_confirm: Option<f64>,
    transient_jump_confirm: Option<f64>,
    params: Option<PathBuf>,
    signing_key: Option<PathBuf>,
}

/// How fast sample time runs against the wall clock.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Speed {
    /// Paced by the wall clock, times `factor` (1 = real time).
    Paced {
        /// Sample seconds per wall second.
        factor: f64,
    },
    /// As fast as possible; everything follows sample time.
    Max,
}

/// A validated configuration.
#[derive(Clone, Debug)]
pub struct RunConfig {
    /// Where samples come from: one source per retina.
    pub sources: Vec<SourceSpec>,
    /// Outputs.
    pub outputs: Vec<ConnSpec>,
    /// Estimator settings.
    pub estimator: EstimatorConfig,
    /// Fusion settings.
    pub fusion: FusionConfig,
    /// MAVLink peripheral settings.
    pub peripheral: PeripheralConfig,
    /// Yaw of each retina's x axis from the vehicle's forward axis, degrees, facing down (one per
    /// source, in order).
    pub mount_yaws_deg: Vec<f64>,
    /// Pacing.
    pub speed: Speed,
    /// Sample-time limit, s.
    pub duration_s: Option<f64>,
    /// Measurement log.
    pub measurements: Option<PathBuf>,
    /// Fused output log.
    pub fused: Option<PathBuf>,
    /// Slow-method estimate log.
    pub slow: Option<PathBuf>,
    /// Strict replay.
    pub strict: bool,
    /// Serial devices missing at start are an error instead of waited for.
    pub fail_fast: bool,
    /// Where the parameters set over MAVLink are kept.
    pub params_file: Option<PathBuf>,
    /// MAVLink 2 signing: the key and its file (the timestamp is kept beside it).
    pub signing: Option<(crate::signing::SigningKey, PathBuf)>,
}

/// A configuration that cannot run.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A value is wrong; the message names the option.
    #[error("{0}")]
    Invalid(String),
    /// The TOML file cannot be read or parsed.
    #[error("config file {path}: {why}")]
    File {
        /// The file.
        path: String,
        /// What went wrong.
        why: String,
    },
}

fn invalid(s: String) -> ConfigError {
    ConfigError::Invalid(s)
}

/// A duration option `flag`: the command line's value, else the file's, else `default`; an error
/// naming the flag unless it lies in `range`.
fn seconds_in(
    flag: &str,
    given: Option<f64>,
    default: f64,
    range: core::ops::RangeInclusive<f64>,
) -> Result<f64, ConfigError> {
    let v = given.unwrap_or(default);
    if range.contains(&v) {
        Ok(v)
    } else {
        Err(invalid(format!(
            "{flag} {v}: expected seconds {}…{}",
            range.start(),
            range.end()
        )))
    }
}

/// Parses a `--messages` list.
pub fn parse_messages(s: &str) -> Result<MessageSet, ConfigError> {
    let mut m = MessageSet {
        flow: false,
        flow_rad: false,
        heartbeat: false,
    };
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part {
            "flow" => m.flow = true,
            "flow_rad" => m.flow_rad = true,
            "heartbeat" => m.heartbeat = true,
            other => {
                return Err(invalid(format!(
                    "--messages: unknown message '{other}' (expected flow, flow_rad, heartbeat)"
                )));
            }
        }
    }
    if !(m.flow || m.flow_rad) {
        return Err(invalid(format!(
            "--messages '{s}': select at least one of flow, flow_rad"
        )));
    }
    Ok(m)
}

fn parse_speed(s: &str) -> Result<Speed, ConfigError> {
    match s {
        "realtime" => Ok(Speed::Paced { factor: 1.0 }),
        "max" => Ok(Speed::Max),
        f => match f.parse::<f64>() {
            Ok(x) if x.is_finite() && x > 0.0 && x <= 10_000.0 => Ok(Speed::Paced { factor: x }),
            _ => Err(invalid(format!(
                "--speed '{s}': expected realtime, max or a factor in (0, 10000]"
            ))),
        },
    }
}

impl RunConfig {
    /// Merges the TOML file (if any) under the command line and validates.
    pub fn from_args(args: &Args) -> Result<RunConfig, ConfigError> {
        match &args.config {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| ConfigError::File {
                    path: p.display().to_string(),
                    why: e.to_string(),
                })?;
                Self::from_args_and_text(args, &p.display().to_string(), &text)
            }
            None => Self::merge(args, FileConfig::default()),
        }
    }

    /// The same with the configuration file's `text` given (as read from `path`, named in errors).
    pub fn from_args_and_text(
        args: &Args,
        path: &str,
        text: &str,
    ) -> Result<RunConfig, ConfigError> {
        let file = toml::from_str::<FileConfig>(text).map_err(|e| ConfigError::File {
            path: path.to_string(),
            why: e.to_string(),
        })?;
        Self::merge(args, file)
    }

    fn merge(args: &Args, file: FileConfig) -> Result<RunConfig, ConfigError> {
        let sources: Vec<String> = if !args.source.is_empty() {
            args.source.clone()
        } else {
            file.source.map(OneOrMany::into_vec).unwrap_or_default()
        };
        let sources = if sources.is_empty() {
            vec!["sim".to_string()]
        } else {
            sources
        };
        let sources: Vec<SourceSpec> = sources
            .iter()
            .map(|s| {
                s.parse()
                    .map_err(|e: crate::source::SourceError| invalid(e.to_string()))
            })
            .collect::<Result<_, _>>()?;
        if sources.len() > crate::MAX_RETINAS {
            return Err(invalid(format!(
                "--source given {} times: at most {} retinas",
                sources.len(),
                crate::MAX_RETINAS
            )));
        }
        let sims: Vec<&str> = sources
            .iter()
            .filter_map(|s| match s {
                SourceSpec::Sim { scenario } => Some(scenario.as_str()),
                _ => None,
            })
            .collect();
        if sims.windows(2).any(|w| w[0] != w[1]) {
            return Err(invalid(format!(
                "--source sim:… given with different scenarios ({}): the sim retinas are one vehicle, \
                 so they share one scenario",
                sims.join(", ")
            )));
        }
        let outs = if !args.out.is_empty() {
            args.out.clone()
        } else {
            file.out.unwrap_or_default()
        };
        let outs = if outs.is_empty() {
            vec![DEFAULT_OUT.to_string()]
        } else {
            outs
        };
        let outputs = outs
            .iter()
            .map(|o| {
                o.parse::<ConnSpec>()
                    .map_err(|e| invalid(format!("--out '{o}': {e}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let rate = args.rate.or(file.rate).unwrap_or(100.0);
        if !(rate.is_finite() && (MIN_RATE_HZ..=MAX_RATE_HZ).contains(&rate)) {
            return Err(invalid(format!(
                "--rate {rate}: expected {MIN_RATE_HZ}…{MAX_RATE_HZ} Hz"
            )));
        }
        let method = match args
            .method
            .clone()
            .or(file.method)
            .as_deref()
            .unwrap_or("xcorr")
        {
            "threshold" => Method::Threshold,
            "xcorr" => Method::Xcorr,
            "hybrid" => Method::Hybrid,
            m => {
                return Err(invalid(format!(
                    "--method '{m}': expected threshold, xcorr or hybrid"
                )));
            }
        };
        let messages = parse_messages(
            args.messages
                .clone()
                .or(file.messages)
                .as_deref()
                .unwrap_or("flow,flow_rad,heartbeat"),
        )?;
        let id = |name: &str, v: Option<u32>, default: u32| -> Result<u8, ConfigError> {
            let v = v.unwrap_or(default);
            u8::try_from(v)
                .ok()
                .filter(|&x| x >= 1)
                .ok_or_else(|| invalid(format!("--{name} {v}: expected 1…255")))
        };
        let sysid = id("sysid", args.sysid.or(file.sysid), 1)?;
        let compid = id(
            "compid",
            args.compid.or(file.compid),
            u32::from(crate::peripheral::DEFAULT_COMPID),
        )?;
        if (sysid, compid) == (1, 1) {
            return Err(invalid(
                "--sysid 1 --compid 1 is the autopilot's own id: ArduPilot drops it as loopback"
                    .into(),
            ));
        }
        let mount_yaws_deg: Vec<f64> = match (&args.mount_yaw, file.mount_yaw) {
            (Some(list), _) => list
                .split(',')
                .map(|x| {
                    x.trim().parse::<f64>().map_err(|_| {
                        invalid(format!(
                            "--mount-yaw '{list}': expected degrees, comma-separated (e.g. 0,90)"
                        ))
                    })
                })
                .collect::<Result<_, _>>()?,
            (None, Some(v)) => v.into_vec(),
            (None, None) if sources.len() == 1 => vec![0.0],
            (None, None) => {
                return Err(invalid(format!(
                    "{} sources but no --mount-yaw: give one angle per source, e.g. --mount-yaw 0,90",
                    sources.len()
                )));
            }
        };
        if mount_yaws_deg.len() != sources.len() {
            return Err(invalid(format!(
                "--mount-yaw has {} angle(s) for {} source(s): give one angle per --source, in order",
                mount_yaws_deg.len(),
                sources.len()
            )));
        }
        for &y in &mount_yaws_deg {
            if !(y.is_finite() && (-360.0..=360.0).contains(&y)) {
                return Err(invalid(format!(
                    "--mount-yaw {y}: expected degrees in −360…360"
                )));
            }
        }
        let speed = parse_speed(
            args.speed
                .clone()
                .or(file.speed)
                .as_deref()
                .unwrap_or("realtime"),
        )?;
        let duration_s = args.duration.or(file.duration);
        if let Some(d) = duration_s
            && !(d.is_finite() && d > 0.0)
        {
            return Err(invalid(format!("--duration {d}: expected seconds > 0")));
        }
        let min_quality = args.min_quality.or(file.min_quality).unwrap_or(20);
        let min_quality = u8::try_from(min_quality)
            .map_err(|_| invalid(format!("--min-quality {min_quality}: expected 0…255")))?;
        let fusion_defaults = FusionConfig::default();
        let lag = args
            .lag_compensation
            .or(file.lag_compensation)
            .unwrap_or(fusion_defaults.extrapolation_gain);
        if !(0.0..=1.0).contains(&lag) {
            return Err(invalid(format!(
                "--lag-compensation {lag}: expected a fraction 0…1 (0 = off)"
            )));
        }
        let lag_window = seconds_in(
            "--lag-window",
            args.lag_window.or(file.lag_window),
            fusion_defaults.trend_window_s,
            0.05..=2.0,
        )?;
        let lag_min_quality = args
            .lag_min_quality
            .or(file.lag_min_quality)
            .unwrap_or(u32::from(fusion_defaults.lag_min_quality));
        let lag_min_quality = u8::try_from(lag_min_quality).map_err(|_| {
            invalid(format!(
                "--lag-min-quality {lag_min_quality}: expected 0…255"
            ))
        })?;
        let jump_confirm = seconds_in(
            "--jump-confirm",
            args.jump_confirm.or(file.jump_confirm),
            fusion_defaults.jump_confirm_s,
            0.0..=1.0,
        )?;
        let hold_steady = seconds_in(
            "--hold-steady",
            args.hold_steady.or(file.hold_steady),
            fusion_defaults.hold_steady_s,
            0.0..=1.0,
        )?;
        let light_recall = seconds_in(
            "--light-recall",
            args.light_recall.or(file.light_recall),
            fusion_defaults.light_recall_s,
            0.0..=5.0,
        )?;
        let light_jump_confirm = seconds_in(
            "--light-jump-confirm",
            args.light_jump_confirm.or(file.light_jump_confirm),
            fusion_defaults.light_jump_confirm_s,
            0.0..=1.0,
        )?;
        let rival_confirm = seconds_in(
            "--rival-confirm",
            args.rival_confirm.or(file.rival_confirm),
            fusion_defaults.rival_confirm_s,
            0.0..=1.0,
        )?;
        let transient_jump_confirm = seconds_in(
            "--transient-jump-confirm",
            args.transient_jump_confirm.or(file.transient_jump_confirm),
            fusion_defaults.transient_jump_confirm_s,
            0.0..=1.0,
        )?;
        let lms = match args.lms.clone().or(file.lms) {
            None => totflow_core::retina::LmsSet::Rows,
            Some(v) => totflow_core::retina::LmsSet::parse(v.trim())
                .ok_or_else(|| invalid(format!("--lms '{v}': expected rows or hex")))?,
        };
        let mut estimator = EstimatorConfig {
            method,
            lms,
            ..Default::default()
        };
        if let Some(q) = args.mains_notch_q.or(file.mains_notch_q) {
            if !(q == 0.0 || (0.5..=50.0).contains(&q)) {
                return Err(invalid(format!(
                    "--mains-notch-q {q}: expected 0.5…50, or 0 for no notches"
                )));
            }
            estimator.mains_notch_q = q;
        }
        estimator.line_cancel = !args.no_flicker_line && file.flicker_line.unwrap_or(true);
        estimator.slow.lattice.enabled = args.lattice || file.lattice.unwrap_or(false);
        estimator.validate().map_err(|e| invalid(e.to_string()))?;
        let signing = match args.signing_key.clone().or(file.signing_key) {
            Some(p) => Some((
                crate::signing::SigningKey::load(&p)
                    .map_err(|e| invalid(format!("--signing-key: {e}")))?,
                p,
            )),
            None => None,
        };
        let bidirectional = outputs
            .iter()
            .any(|o| !matches!(o, ConnSpec::File { .. } | ConnSpec::Tlog { .. }));
        Ok(RunConfig {
            sources,
            outputs,
            estimator,
            fusion: FusionConfig {
                min_quality,
                lag_compensation: lag > 0.0,
                extrapolation_gain: lag,
                trend_window_s: lag_window,
                lag_min_quality,
                jump_confirm_s: jump_confirm,
                hold_steady_s: hold_steady,
                light_recall_s: light_recall,
                light_jump_confirm_s: light_jump_confirm,
                rival_confirm_s: rival_confirm,
                transient_jump_confirm_s: transient_jump_confirm,
                ..fusion_defaults
            },
            peripheral: PeripheralConfig {
                // Only a link that carries traffic back can bring the rates.
                request_rates_hz: bidirectional.then_some(50.0),
                sysid,
                compid,
                rate_hz: rate,
                messages,
            },
            mount_yaws_deg,
            speed,
            duration_s,
            measurements: args.measurements.clone().or(file.measurements),
            fused: args.fused.clone().or(file.fused),
            slow: args.slow.clone().or(file.slow),
            strict: args.strict || file.strict.unwrap_or(false),
            fail_fast: args.fail_fast || file.fail_fast.unwrap_or(false),
            params_file: args.params.clone().or(file.params),
            signing,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(v: &[&str]) -> Result<RunConfig, ConfigError> {
        let mut a = vec!["totflow"];
        a.extend_from_slice(v);
        RunConfig::from_args(&Args::try_parse_from(a).map_err(|e| invalid(e.to_string()))?)
    }

    #[test]
    fn defaults() {
        let c = parse(&[]).unwrap();
        assert_eq!(c.sources.len(), 1);
        assert_eq!(c.sources[0].to_string(), "sim:paper-flight");
        assert_eq!(c.mount_yaws_deg, [0.0]);
        assert_eq!(c.outputs[0].to_string(), DEFAULT_OUT);
        assert_eq!(c.peripheral.rate_hz, 100.0);
        assert_eq!((c.peripheral.sysid, c.peripheral.compid), (1, 192));
        assert!(
            c.peripheral.messages.flow
                && c.peripheral.messages.flow_rad
                && c.peripheral.messages.heartbeat
        );
        assert_eq!(c.speed, Speed::Paced { factor: 1.0 });
        assert_eq!(c.estimator.lms, totflow_core::retina::LmsSet::Rows);
        let hex = parse(&["--lms", "hex"]).unwrap();
        assert_eq!(hex.estimator.lms, totflow_core::retina::LmsSet::Hex);
        // The latency compensation: on at half the lag, `--lag-compensation 0` turns it off.
        assert!(c.fusion.lag_compensation && c.fusion.extrapolation_gain == 0.5);
        let off = parse(&["--lag-compensation", "0"]).unwrap();
        assert!(!off.fusion.lag_compensation);
        let full = parse(&["--lag-compensation", "1"]).unwrap();
        assert!(full.fusion.lag_compensation && full.fusion.extrapolation_gain == 1.0);
        // Its trend window and quality floor, and the mains notches, keep the core's defaults
        // unless given.
        let (f, e) = (FusionConfig::default(), EstimatorConfig::default());
        assert_eq!(
            (c.fusion.trend_window_s, c.fusion.lag_min_quality),
            (f.trend_window_s, f.lag_min_quality)
        );
        assert_eq!(c.estimator.mains_notch_q, e.mains_notch_q);
        let tuned = parse(&[
            "--lag-window",
            "0.15",
            "--lag-min-quality",
            "0",
            "--mains-notch-q",
            "0",
        ])
        .unwrap();
        assert_eq!(tuned.fusion.trend_window_s, 0.15);
        assert_eq!(
            (c.fusion.jump_confirm_s, c.fusion.hold_steady_s),
            (f.jump_confirm_s, f.hold_steady_s)
        );
        let jumps = parse(&["--jump-confirm", "0.08", "--hold-steady", "0"]).unwrap();
        assert_eq!(
            (jumps.fusion.jump_confirm_s, jumps.fusion.hold_steady_s),
            (0.08, 0.0)
        );
        assert_eq!(c.fusion.light_recall_s, f.light_recall_s);
        let recall = parse(&["--light-recall", "0"]).unwrap();
        assert_eq!(recall.fusion.light_recall_s, 0.0);
        assert_eq!(c.fusion.light_jump_confirm_s, f.light_jump_confirm_s);
        let confirm = parse(&["--light-jump-confirm", "0"]).unwrap();
        assert_eq!(confirm.fusion.light_jump_confirm_s, 0.0);
        assert_eq!(c.fusion.rival_confirm_s, f.rival_confirm_s);
        let rival = parse(&["--rival-confirm", "0"]).unwrap();
        assert_eq!(rival.fusion.rival_confirm_s, 0.0);
        assert_eq!(
            c.fusion.transient_jump_confirm_s,
            f.transient_jump_confirm_s
        );
        let transient = parse(&["--transient-jump-confirm", "0"]).unwrap();
        assert_eq!(transient.fusion.transient_jump_confirm_s, 0.0);
        assert_eq!(tuned.fusion.lag_min_quality, 0);
        assert_eq!(tuned.estimator.mains_notch_q, 0.0);
        assert!(c.estimator.line_cancel);
        assert!(!parse(&["--no-flicker-line"]).unwrap().estimator.line_cancel);
        assert_eq!(
            parse(&["--mains-notch-q", "12"])
                .unwrap()
                .estimator
                .mains_notch_q,
            12.0
        );
    }

    #[test]
    fn bad_values_name_the_option() {
        for (args, what) in [
            (&["--rate", "0"][..], "--rate"),
            (&["--rate", "5000"], "--rate"),
            (&["--method", "magic"], "--method"),
            (&["--messages", "flow,oops"], "oops"),
            (&["--messages", "heartbeat"], "--messages"),
            (&["--sysid", "300"], "--sysid"),
            (&["--sysid", "1", "--compid", "1"], "loopback"),
            (&["--speed", "fast"], "--speed"),
            (&["--duration", "-1"], "--duration"),
            (&["--source", "usb"], "--source"),
            (&["--out", "carrier-pigeon:1"], "--out"),
            (&["--mount-yaw", "nan"], "--mount-yaw"),
            (&["--lag-window", "0"], "--lag-window"),
            (&["--jump-confirm", "1.5"], "--jump-confirm"),
            (&["--jump-confirm", "nan"], "--jump-confirm"),
            (&["--hold-steady", "2"], "--hold-steady"),
            (&["--light-recall", "6"], "--light-recall"),
            (&["--light-recall", "nan"], "--light-recall"),
            (&["--light-jump-confirm", "2"], "--light-jump-confirm"),
            (&["--light-jump-confirm", "nan"], "--light-jump-confirm"),
            (&["--rival-confirm", "1.5"], "--rival-confirm"),
            (&["--rival-confirm", "nan"], "--rival-confirm"),
            (
                &["--transient-jump-confirm", "1.5"],
                "--transient-jump-confirm",
            ),
            (
                &["--transient-jump-confirm", "nan"],
                "--transient-jump-confirm",
            ),
            (&["--lag-window", "5"], "--lag-window"),
            (&["--lag-min-quality", "256"], "--lag-min-quality"),
            (&["--mains-notch-q", "0.1"], "--mains-notch-q"),
            (&["--mains-notch-q", "nan"], "--mains-notch-q"),
            (&["--mount-yaw", "0,x"], "--mount-yaw"),
            (
                &["--source", "replay:a.csv", "--source", "replay:b.csv"],
                "no --mount-yaw",
            ),
            (
                &[
                    "--source",
                    "replay:a.csv",
                    "--source",
                    "replay:b.csv",
                    "--mount-yaw",
                    "90",
                ],
                "1 angle(s) for 2 source(s)",
            ),
            (&["--mount-yaw", "0,90"], "2 angle(s) for 1 source(s)"),
            (
                &[
                    "--source",
                    "sim:square",
                    "--source",
                    "sim:circle",
                    "--mount-yaw",
                    "0,90",
                ],
                "one vehicle",
            ),
            (&["--min-quality", "300"], "--min-quality"),
            (&["--lag-compensation", "1.5"], "--lag-compensation 1.5"),
            (&["--lag-compensation", "NaN"], "--lag-compensation NaN"),
            (&["--lms", "diagonal"], "--lms 'diagonal'"),
        ] {
            let e = parse(args).unwrap_err().to_string();
            assert!(e.contains(what), "{args:?}: {e}");
        }
    }

    #[test]
    fn toml_file_with_cli_override() {
        let dir = std::env::temp_dir().join(format!("totflow-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("c.toml");
        std::fs::write(
            &p,
            "source = \"sim:reverse\"\nout = [\"file:/tmp/x.bin\", \"pty\"]\nrate = 50\nmount_yaw = 90\nspeed = \"max\"\nlag_compensation = 0.5\nlag_window = 0.2\nlag_min_quality = 150\nmains_notch_q = 8\nflicker_line = false\njump_confirm = 0.05\nhold_steady = 0.1\nlight_recall = 0.5\nlight_jump_confirm = 0.2\nrival_confirm = 0.3\ntransient_jump_confirm = 0.1\n",
        )
        .unwrap();
        let c = parse(&["--config", p.to_str().unwrap(), "--rate", "200"]).unwrap();
        assert_eq!(c.fusion.extrapolation_gain, 0.5);
        assert_eq!(c.fusion.trend_window_s, 0.2);
        assert_eq!(c.fusion.lag_min_quality, 150);
        assert_eq!(c.estimator.mains_notch_q, 8.0);
        assert_eq!(
            (c.fusion.jump_confirm_s, c.fusion.hold_steady_s),
            (0.05, 0.1)
        );
        assert_eq!(c.fusion.light_recall_s, 0.5);
        assert_eq!(c.fusion.light_jump_confirm_s, 0.2);
        assert_eq!(c.fusion.rival_confirm_s, 0.3);
        assert_eq!(c.fusion.transient_jump_confirm_s, 0.1);
        assert!(!c.estimator.line_cancel);
        assert_eq!(c.sources[0].to_string(), "sim:reverse");
        assert_eq!(c.outputs.len(), 2);
        assert_eq!(c.peripheral.rate_hz, 200.0);
        assert_eq!(c.mount_yaws_deg, [90.0]);
        assert_eq!(c.speed, Speed::Max);
        // Several retinas: lists in TOML, the command line still wins.
        std::fs::write(
            &p,
            "source = [\"replay:f.csv\", \"replay:r.csv\"]\nmount_yaw = [0, 90.5]\nlms = \"hex\"\n",
        )
        .unwrap();
        let c = parse(&["--config", p.to_str().unwrap()]).unwrap();
        assert_eq!(c.sources.len(), 2);
        assert_eq!(c.mount_yaws_deg, [0.0, 90.5]);
        assert_eq!(c.estimator.lms, totflow_core::retina::LmsSet::Hex);
        let c = parse(&["--config", p.to_str().unwrap(), "--mount-yaw", "-10,80"]).unwrap();
        assert_eq!(c.mount_yaws_deg, [-10.0, 80.0]);
        std::fs::write(&p, "rat = 5\n").unwrap();
        let e = parse(&["--config", p.to_str().unwrap()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("rat"), "{e}");
    }
}
