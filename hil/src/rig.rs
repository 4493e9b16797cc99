//! The rig simulator: several retinas on one vehicle, driven by a pose source, over a flat ground.
//!
//! Each retina (a mount yaw, `spec/two-axis.md`) has the same pixel model as the single-retina
//! [`crate::sim::Simulator`] ([`crate::pixel`]: Michaelis–Menten with shared adaptation, dark current,
//! shot noise, 1 % gain mismatch, 10-bit ADC), its own mismatch and noise streams from the seed, and
//! sees the ground through the [`crate::render`]er. The light is [`crate::lighting`]'s base irradiance
//! and flicker (light bands are scene-fixed in degrees, a 1-D notion: refused here).
//!
//! Time is data, as in `sim.rs`: [`RigSimulator::step`] moves simulated time to the next sampling
//! instant `t0 + i/Fe`, the physics (rendering and adaptation) advancing in sub-steps of at most
//! `max_substep_s`; a sample is the instantaneous reading at its instant.
//!
//! Pose sources ([`PoseSource`]): a scripted [`Trajectory`] (always available), or a [`PoseTrack`] fed
//! from outside (a SITL's state stream): then an instant is simulated only once the track covers it
//! ([`RigStep::Waiting`] otherwise, nothing advanced), and the poses no longer needed are dropped.

use std::fmt::Write as _;
use std::io::{self, Write};
use std::sync::Arc;

use totflow_core::TimeUs;

use crate::ground::{Ground, GroundError};
use crate::lighting::Lighting;
use crate::optics::OpticsConfig;
use crate::pixel::{PixelArray, PixelConfig};
use crate::pose::{Pose, PoseError, PoseTrack};
use crate::render::{BodyFlow, Renderer, RetinaGeometry, body_flow, retina_of_dps};
use crate::rng::Rng;
use crate::sample::{N_PIXELS, Sample};
use crate::sim::{sample_of_codes, substep_end};
use crate::trajectory::Trajectory;

/// Errors building or feeding a rig simulation.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    /// A configuration value is invalid.
    #[error("invalid rig setting: {0}")]
    Config(String),
    /// Unknown rig scenario name.
    #[error("unknown rig scenario {0:?} (see `totflow-hil scenarios`)")]
    UnknownScenario(String),
    /// The ground could not be built.
    #[error(transparent)]
    Ground(#[from] GroundError),
    /// A pose was refused.
    #[error(transparent)]
    Pose(#[from] PoseError),
}

/// Settings of a rig simulation.
#[derive(Debug, Clone, PartialEq)]
pub struct RigConfig {
    /// Sampling rate Fe of every retina, Hz.
    pub fe_hz: f64,
    /// Seed of the pixels' mismatch and noise (the ground has its own, see [`ground_seed`]).
    pub seed: u64,
    /// Simulated duration from the first instant, s; `None`: until the pose source ends (never, for
    /// a track).
    pub duration_s: Option<f64>,
    /// Time of the first instant, s; `None`: 0 for a script, the first pose's time for a track.
    pub start_s: Option<f64>,
    /// Longest physics sub-step, s. \[D\] 0.5 ms, as the single-retina simulator.
    pub max_substep_s: f64,
    /// Optics (Δφ, Δρ, row layout) of every retina.
    pub optics: OpticsConfig,
    /// Pixels and ADC of every retina.
    pub pixel: PixelConfig,
}

impl RigConfig {
    /// Defaults with the given rate, seed and duration.
    pub fn new(fe_hz: f64, seed: u64, duration_s: Option<f64>) -> Self {
        Self {
            fe_hz,
            seed,
            duration_s,
            start_s: None,
            max_substep_s: 5e-4,
            optics: OpticsConfig::default(),
            pixel: PixelConfig::default(),
        }
    }

    fn validate(&self) -> Result<(), RigError> {
        let bad = |m: String| Err(RigError::Config(m));
        if !(self.fe_hz.is_finite() && (1.0..=100_000.0).contains(&self.fe_hz)) {
            return bad(format!(
                "fe_hz must be in [1, 100000] Hz, got {}",
                self.fe_hz
            ));
        }
        if let Some(d) = self.duration_s
            && !(d.is_finite() && d > 0.0)
        {
            return bad(format!("duration must be > 0 s, got {d}"));
        }
        if let Some(t) = self.start_s
            && !t.is_finite()
        {
            return bad(format!("start time must be finite, got {t}"));
        }
        if !(self.max_substep_s > 0.0 && self.max_substep_s <= 0.01) {
            return bad("max_substep_s must be in (0, 10 ms]".into());
        }
        self.optics.validate().map_err(RigError::Config)?;
        self.pixel.validate().map_err(RigError::Config)
    }
}

/// The seed of the ground texture for a simulation seed (its own stream, so that the ground does not
/// change when, e.g., the number of retinas does).
pub fn ground_seed(seed: u64) -> u64 {
    Rng::stream(seed, STREAM_GROUND).next_u64()
}

const STREAM_GROUND: u64 = 0x5249_4701;
const STREAM_RETINA: u64 = 0x5249_4800;

/// Where the vehicle's pose comes from.
#[derive(Debug, Clone)]
pub enum PoseSource {
    /// A scripted trajectory, defined at every time (it ends at its duration).
    Scripted(Trajectory),
    /// Poses pushed from outside ([`RigSimulator::push_pose`]), interpolated.
    Track(PoseTrack),
}

impl PoseSource {
    fn covers(&self, t_s: f64) -> bool {
        match self {
            PoseSource::Scripted(_) => true,
            PoseSource::Track(tr) => tr.covers(t_s),
        }
    }

    fn pose_at(&self, t_s: f64) -> Option<Pose> {
        match self {
            PoseSource::Scripted(tr) => Some(tr.pose(t_s)),
            PoseSource::Track(tr) => tr.at(t_s),
        }
    }

    fn phase(&self, t_s: f64) -> &'static str {
        match self {
            PoseSource::Scripted(tr) => tr.phase(t_s),
            PoseSource::Track(_) => "track",
        }
    }
}

/// One retina's reading at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetinaSample {
    /// The retina's mount yaw, degrees.
    pub mount_yaw_deg: f64,
    /// The sample (time in µs, values normalised), what a reader of this retina's stream sees.
    pub sample: Sample,
    /// The 10-bit codes.
    pub codes: [u16; N_PIXELS],
    /// True 1-D OF along the retina's x axis, °/s (`sin ψ·flow_x − cos ψ·flow_y`).
    pub of_dps: f64,
}

/// Ground truth of one instant, shared by every retina.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigTruth {
    /// Time, s (the samples' time, before rounding to µs).
    pub t_s: f64,
    /// MAVLink body flow about x, rad/s.
    pub flow_rate_x: f64,
    /// MAVLink body flow about y, rad/s.
    pub flow_rate_y: f64,
    /// Range along the optical axis, m.
    pub range_m: f64,
    /// Height above the ground, m.
    pub height_m: f64,
    /// The pose.
    pub pose: Pose,
    /// Phase label (`hold`, `hover`, `accel`, `cruise`, `decel`, `stop`, `circle`; `track` for a track).
    pub phase: &'static str,
    /// Base irradiance on the ground (no flicker), W·cm⁻².
    pub irradiance_w_cm2: f64,
}

/// Every retina's reading at one instant, in mount order, and the truth.
#[derive(Debug, Clone, PartialEq)]
pub struct RigSample {
    /// One per retina, in the order of the mount yaws.
    pub retinas: Vec<RetinaSample>,
    /// The truth.
    pub truth: RigTruth,
}

/// What [`RigSimulator::step`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum RigStep {
    /// The next instant, simulated.
    Sample(RigSample),
    /// The pose track does not reach the next instant yet (`t_s`; `None` before the first pose):
    /// push poses and call again. Nothing was advanced.
    Waiting {
        /// Time the track must reach, s.
        t_s: Option<f64>,
    },
    /// The duration is over.
    End,
}

#[derive(Debug, Clone)]
struct Retina {
    geom: RetinaGeometry,
    pixels: PixelArray,
    noise: Rng,
    refl: [f64; N_PIXELS],
    currents: [f64; N_PIXELS],
}

/// A running rig simulation. Call [`RigSimulator::step`] (or iterate, for a script).
#[derive(Debug, Clone)]
pub struct RigSimulator {
    cfg: RigConfig,
    renderer: Renderer,
    lighting: Lighting,
    source: PoseSource,
    retinas: Vec<Retina>,
    t0_s: Option<f64>,
    next_index: u64,
    t_phys_s: f64,
    pose: Pose,
}

impl RigSimulator {
    /// A simulation of retinas at `mount_yaws_deg` (degrees, one per retina, ≥ 1) on a vehicle
    /// whose pose comes from `poses`, over `ground`, under `lighting` (no bands).
    pub fn with_pose_source(
        cfg: RigConfig,
        ground: Arc<Ground>,
        lighting: Lighting,
        mount_yaws_deg: &[f64],
        poses: PoseSource,
    ) -> Result<Self, RigError> {
        cfg.validate()?;
        lighting.validate().map_err(RigError::Config)?;
        if !lighting.bands.is_empty() {
            return Err(RigError::Config(
                "light bands and shadows are in scene degrees (single-retina scenes); the rig takes levels and flicker only".into(),
            ));
        }
        if mount_yaws_deg.is_empty() {
            return Err(RigError::Config("a rig needs at least one retina".into()));
        }
        if let Some(y) = mount_yaws_deg
            .iter()
            .find(|y| !(y.is_finite() && y.abs() <= 360.0))
        {
            return Err(RigError::Config(format!(
                "mount yaw {y}° must be a number within ±360°"
            )));
        }
        if let PoseSource::Scripted(tr) = &poses {
            tr.validate().map_err(RigError::Config)?;
        }
        let retinas = mount_yaws_deg
            .iter()
            .enumerate()
            .map(|(i, &yaw)| {
                let label = STREAM_RETINA + 2 * i as u64;
                Retina {
                    geom: RetinaGeometry::new(&cfg.optics, yaw),
                    pixels: PixelArray::new(cfg.pixel.clone(), &mut Rng::stream(cfg.seed, label)),
                    noise: Rng::stream(cfg.seed, label + 1),
                    refl: [0.0; N_PIXELS],
                    currents: [0.0; N_PIXELS],
                }
            })
            .collect();
        Ok(Self {
            renderer: Renderer::new(ground, &cfg.optics),
            cfg,
            lighting,
            source: poses,
            retinas,
            t0_s: None,
            next_index: 0,
            t_phys_s: 0.0,
            pose: Pose::default(),
        })
    }

    /// Settings in use.
    pub fn config(&self) -> &RigConfig {
        &self.cfg
    }

    /// The mount yaws, degrees, in retina order.
    pub fn mount_yaws_deg(&self) -> Vec<f64> {
        self.retinas
            .iter()
            .map(|r| r.geom.mount_yaw_deg())
            .collect()
    }

    /// Number of retinas.
    pub fn retina_count(&self) -> usize {
        self.retinas.len()
    }

    /// The ground the retinas see.
    pub fn ground(&self) -> &Arc<Ground> {
        self.renderer.ground()
    }

    /// The lighting.
    pub fn lighting(&self) -> &Lighting {
        &self.lighting
    }

    /// The pose source.
    pub fn pose_source(&self) -> &PoseSource {
        &self.source
    }

    /// The pose track, when the poses come from outside.
    pub fn pose_track_mut(&mut self) -> Option<&mut PoseTrack> {
        match &mut self.source {
            PoseSource::Track(tr) => Some(tr),
            PoseSource::Scripted(_) => None,
        }
    }

    /// Push a pose onto the track (in time order; see [`PoseTrack::push`]).
    pub fn push_pose(&mut self, pose: Pose) -> Result<(), RigError> {
        match &mut self.source {
            PoseSource::Track(tr) => Ok(tr.push(pose)?),
            PoseSource::Scripted(_) => Err(RigError::Config(
                "this rig follows a scripted trajectory; poses cannot be pushed".into(),
            )),
        }
    }

    /// Number of sampling instants so far.
    pub fn instants(&self) -> u64 {
        self.next_index
    }

    fn start_time(&self) -> Option<f64> {
        self.t0_s.or(self.cfg.start_s).or(match &self.source {
            PoseSource::Scripted(_) => Some(0.0),
            // Whole microseconds, so the first sample's time is the instant itself.
            PoseSource::Track(tr) => tr.first_t_s().map(|t| libm::ceil(t * 1e6) / 1e6),
        })
    }

    fn duration_end(&self) -> Option<f64> {
        match (&self.source, self.cfg.duration_s) {
            (_, Some(d)) => Some(d),
            (PoseSource::Scripted(tr), None) => Some(tr.duration_s()),
            (PoseSource::Track(_), None) => None,
        }
    }

    /// Time of the next sampling instant, s (`None` before a track's first pose, or at the end).
    pub fn next_instant_t_s(&self) -> Option<f64> {
        let t0 = self.start_time()?;
        let rel = self.next_index as f64 / self.cfg.fe_hz;
        match self.duration_end() {
            Some(d) if rel >= d => None,
            _ => Some(t0 + rel),
        }
    }

    /// True once the duration is over.
    pub fn is_finished(&self) -> bool {
        self.start_time().is_some() && self.next_instant_t_s().is_none()
    }

    fn render(&mut self, t_s: f64, pose: &Pose) {
        let e = self.lighting.base_w_cm2(t_s) * self.lighting.flicker(t_s);
        for r in &mut self.retinas {
            self.renderer.reflectances(pose, &r.geom, &mut r.refl);
            let light = r.refl.map(|x| e * x);
            r.pixels.photocurrents(&light, &mut r.currents);
        }
    }

    fn adapt(&mut self, dt_s: f64) {
        for r in &mut self.retinas {
            let mean = r.currents.iter().sum::<f64>() / N_PIXELS as f64;
            r.pixels.adapt(mean, dt_s);
        }
    }

    /// Advance the physics to `t_s` (the pose source covers [t_phys, t_s]).
    fn advance(&mut self, t_s: f64) {
        while self.t_phys_s < t_s {
            let t1 = substep_end(self.t_phys_s, t_s, self.cfg.max_substep_s);
            let dt = t1 - self.t_phys_s;
            if let Some(p) = self.source.pose_at(t1) {
                self.pose = p;
            }
            self.t_phys_s = t1;
            let pose = self.pose;
            self.render(t1, &pose);
            self.adapt(dt);
        }
    }

    /// Simulate the next instant if the pose source covers it.
    pub fn step(&mut self) -> RigStep {
        let Some(t0) = self.start_time() else {
            return RigStep::Waiting { t_s: None };
        };
        // Instants before a track's first pose can never be rendered: skip them.
        if let PoseSource::Track(tr) = &self.source
            && let Some(first) = tr.first_t_s()
            && self.t0_s.is_none()
            && t0 + self.next_index as f64 / self.cfg.fe_hz < first
        {
            self.next_index = libm::ceil((first - t0) * self.cfg.fe_hz - 1e-9).max(0.0) as u64;
        }
        let Some(t_s) = self.next_instant_t_s() else {
            return RigStep::End;
        };
        if !self.source.covers(t_s) {
            return RigStep::Waiting { t_s: Some(t_s) };
        }
        if self.t0_s.is_none() {
            // The first instant: the sensor was on and adapted to what it sees.
            self.t0_s = Some(t0);
            self.t_phys_s = t_s;
            if let Some(p) = self.source.pose_at(t_s) {
                self.pose = p;
            }
            let pose = self.pose;
            self.render(t_s, &pose);
            self.adapt(0.0);
        } else {
            self.advance(t_s);
        }
        self.next_index += 1;
        let flow = body_flow(&self.pose);
        let t_us = TimeUs::from_secs_f64(t_s);
        let retinas = self
            .retinas
            .iter_mut()
            .map(|r| {
                let codes = r.pixels.sample(&r.currents, &mut r.noise);
                let sample = sample_of_codes(codes, t_us);
                RetinaSample {
                    mount_yaw_deg: r.geom.mount_yaw_deg(),
                    sample,
                    codes,
                    of_dps: retina_of_dps(r.geom.mount_yaw_deg(), &flow),
                }
            })
            .collect();
        let truth = self.truth(t_s, &flow);
        if let PoseSource::Track(tr) = &mut self.source {
            tr.discard_before(t_s);
        }
        RigStep::Sample(RigSample { retinas, truth })
    }

    fn truth(&self, t_s: f64, flow: &BodyFlow) -> RigTruth {
        RigTruth {
            t_s,
            flow_rate_x: flow.flow_rate_x,
            flow_rate_y: flow.flow_rate_y,
            range_m: flow.range_m,
            height_m: self.pose.height_m,
            pose: self.pose,
            phase: self.source.phase(t_s),
            irradiance_w_cm2: self.lighting.base_w_cm2(t_s),
        }
    }

    /// The next instant, or `None` when waiting for poses or at the end (see [`RigSimulator::step`]
    /// to tell them apart).
    pub fn next_instant(&mut self) -> Option<RigSample> {
        match self.step() {
            RigStep::Sample(s) => Some(s),
            RigStep::Waiting { .. } | RigStep::End => None,
        }
    }
}

impl Iterator for RigSimulator {
    type Item = RigSample;
    fn next(&mut self) -> Option<RigSample> {
        self.next_instant()
    }
}

/// Header of the rig truth CSV for `n` retinas: `t_s,flow_rate_x,flow_rate_y,of_dps_0,…,height_m,
/// phase,range_m,irradiance_w_cm2,` then the pose.
pub fn rig_truth_columns(n: usize) -> String {
    let mut h = String::from("t_s,flow_rate_x,flow_rate_y");
    for i in 0..n {
        let _ = write!(h, ",of_dps_{i}");
    }
    h.push_str(
        ",height_m,phase,range_m,irradiance_w_cm2,north_m,east_m,roll_rad,pitch_rad,yaw_rad,\
         p_rad_s,q_rad_s,r_rad_s,vel_n_m_s,vel_e_m_s,vel_d_m_s",
    );
    h
}

/// Writes the rig truth CSV ([`rig_truth_columns`]): flows in rad/s (MAVLink convention), OF in °/s.
pub struct RigTruthWriter<W: Write> {
    out: W,
    retinas: usize,
    line: String,
}

impl<W: Write> RigTruthWriter<W> {
    /// Write `# ` comment lines and the header for `retinas` retinas.
    pub fn new(mut out: W, comments: &[String], retinas: usize) -> io::Result<Self> {
        for c in comments {
            for l in c.lines() {
                writeln!(out, "# {l}")?;
            }
        }
        writeln!(out, "{}", rig_truth_columns(retinas))?;
        Ok(Self {
            out,
            retinas,
            line: String::with_capacity(256),
        })
    }

    /// Write one instant (its retina count must be the header's).
    pub fn write(&mut self, s: &RigSample) -> io::Result<()> {
        if s.retinas.len() != self.retinas {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!(
                    "{} retinas in a sample, {} in the header",
                    s.retinas.len(),
                    self.retinas
                ),
            ));
        }
        let t = &s.truth;
        let p = &t.pose;
        self.line.clear();
        // Writing to a String cannot fail.
        let _ = write!(
            self.line,
            "{:.6},{:.6},{:.6}",
            t.t_s, t.flow_rate_x, t.flow_rate_y
        );
        for r in &s.retinas {
            let _ = write!(self.line, ",{:.4}", r.of_dps);
        }
        let _ = write!(
            self.line,
            ",{:.4},{},{:.4},{:.4e},{:.4},{:.4},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.4},{:.4},{:.4}",
            t.height_m,
            t.phase,
            t.range_m,
            t.irradiance_w_cm2,
            p.north_m,
            p.east_m,
            p.roll,
            p.pitch,
            p.yaw,
            p.p,
            p.q,
            p.r,
            p.vel_n,
            p.vel_e,
            p.vel_d
        );
        self.line.push('\n');
        self.out.write_all(self.line.as_bytes())
    }

    /// Flush and hand back the writer.
    pub fn finish(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::{Path, Wobble};

    fn hover_track() -> Trajectory {
        Trajectory::new(
            Path::Hover {
                amplitude_m: (0.0, 0.0),
                freq_hz: (0.0, 0.0),
                duration_s: 1.0,
            },
            1.5,
            0.0,
            0.0,
            Wobble::default(),
        )
        .unwrap()
    }

    #[test]
    fn bad_settings_are_refused_with_the_reason() {
        let g = Arc::new(Ground::uniform(0.3).unwrap());
        let l = Lighting::constant(1e-3);
        let mk = |cfg: RigConfig, yaws: &[f64]| {
            RigSimulator::with_pose_source(
                cfg,
                g.clone(),
                l.clone(),
                yaws,
                PoseSource::Scripted(hover_track()),
            )
        };
        assert!(mk(RigConfig::new(1000.0, 1, None), &[0.0, 90.0]).is_ok());
        let e = mk(RigConfig::new(1000.0, 1, None), &[]).unwrap_err();
        assert!(e.to_string().contains("at least one retina"), "{e}");
        assert!(mk(RigConfig::new(1000.0, 1, None), &[f64::NAN]).is_err());
        assert!(mk(RigConfig::new(0.0, 1, None), &[0.0]).is_err());
        assert!(mk(RigConfig::new(1000.0, 1, Some(-1.0)), &[0.0]).is_err());
        let mut s = mk(RigConfig::new(1000.0, 1, None), &[0.0]).unwrap();
        assert!(s.push_pose(Pose::hover(0.0, 1.0)).is_err());
    }

    #[test]
    fn a_script_gives_one_sample_per_retina_per_instant_for_its_duration() {
        let g = Arc::new(Ground::uniform(0.3).unwrap());
        let s = RigSimulator::with_pose_source(
            RigConfig::new(500.0, 3, None),
            g,
            Lighting::constant(1e-3),
            &[0.0, 90.0, 45.0],
            PoseSource::Scripted(hover_track()),
        )
        .unwrap();
        let all: Vec<RigSample> = s.collect();
        assert_eq!(all.len(), 500);
        for (i, x) in all.iter().enumerate() {
            assert_eq!(x.retinas.len(), 3);
            let t = TimeUs::from_secs_f64(i as f64 / 500.0);
            assert!(
                x.retinas
                    .iter()
                    .all(|r| r.sample.t == t && r.sample.is_valid())
            );
            assert_eq!(x.truth.phase, "hover");
        }
        // Each retina has its own noise: a featureless ground still gives different codes.
        assert!(all.iter().any(|x| x.retinas[0].codes != x.retinas[1].codes));
    }

    #[test]
    fn a_track_is_rendered_only_where_it_has_poses() {
        let g = Arc::new(Ground::textured(&crate::ground::GroundConfig::default(), 5).unwrap());
        let mut s = RigSimulator::with_pose_source(
            RigConfig::new(1000.0, 1, None),
            g,
            Lighting::constant(1e-3),
            &[0.0],
            PoseSource::Track(PoseTrack::new()),
        )
        .unwrap();
        assert_eq!(s.step(), RigStep::Waiting { t_s: None });
        // A SITL-like stream at 50 Hz from t = 12.3456789 s, moving north at 1 m/s.
        let pose = |t: f64| Pose {
            t_s: t,
            north_m: t - 12.0,
            vel_n: 1.0,
            ..Pose::hover(t, 2.0)
        };
        let t_first = 12.345_678_9;
        s.push_pose(pose(t_first)).unwrap();
        // The first instant is the first whole microsecond at or after the first pose: not covered yet.
        assert_eq!(
            s.step(),
            RigStep::Waiting {
                t_s: Some(12.345_679)
            }
        );
        let mut got = Vec::new();
        for k in 1..=10 {
            s.push_pose(pose(t_first + k as f64 * 0.02)).unwrap();
            while let RigStep::Sample(x) = s.step() {
                assert!(x.truth.t_s <= t_first + k as f64 * 0.02 + 1e-12);
                got.push(x);
            }
        }
        // 0.2 s of poses at 1 kHz: 200 instants, from 12.345679 s on.
        assert_eq!(got.len(), 200);
        assert_eq!(got[0].retinas[0].sample.t, TimeUs(12_345_679));
        assert_eq!(got[199].retinas[0].sample.t, TimeUs(12_544_679));
        assert!((got[50].truth.flow_rate_y - 0.5).abs() < 1e-12);
        assert!((got[50].truth.pose.north_m - (got[50].truth.t_s - 12.0)).abs() < 1e-9);
        // Old poses were dropped as the instants advanced.
        assert!(s.pose_track_mut().map(|t| t.len()).unwrap_or(0) <= 2);
        assert!(s.push_pose(pose(t_first)).is_err());
    }
}
