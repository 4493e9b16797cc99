//! The simulator: a streaming source of retina samples and their ground truth.
//!
//! Time is data: [`Simulator::next_sample`] steps *simulated* time to the next sampling instant; nothing
//! here reads a clock. Between samples the physics (image displacement and the pixels' adaptation)
//! advances in sub-steps of at most `max_substep_s`, so the continuous-time model behaves the same at any
//! sampling rate. Sampling at Fe is therefore what the paper's offline down-sampling of 1 kHz records
//! does (instantaneous samples, no anti-alias filter), with fresh noise.

use crate::lighting::Lighting;
use crate::motion::Motion;
use crate::optics::{OpticsConfig, View};
use crate::pixel::{PixelArray, PixelConfig};
use crate::rng::Rng;
use crate::sample::{ADC_FULL_SCALE, FlightTruth, N_PIXELS, Sample, Truth};
use crate::scene::{Image, Natural, NaturalConfig, SceneError, SceneKind};
use totflow_core::TimeUs;
use totflow_core::wire::frame::Frame;

/// Errors building a simulation.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A configuration value is invalid.
    #[error("invalid simulation setting: {0}")]
    Config(String),
    /// Unknown scenario name.
    #[error("unknown scenario {0:?} (see `totflow-hil scenarios`)")]
    UnknownScenario(String),
    /// Scene problem.
    #[error(transparent)]
    Scene(#[from] SceneError),
}

/// Injected faults, for testing readers and the bridge's robustness. All off by default.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultConfig {
    /// Standard deviation of the sampling-instant jitter, s (clamped to ±0.45 Te so time still
    /// increases). \[D\] 0; the replay spec asks readers to tolerate tens of µs.
    pub jitter_s: f64,
    /// Probability that a sample is dropped (never emitted; the physics goes on). \[D\] 0.
    pub drop_rate: f64,
    /// Probability that a sample carries one glitched pixel (NaN, > 1 or < 0). \[D\] 0.
    pub glitch_rate: f64,
}

/// Simulation settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Sampling rate Fe, Hz. \[P\] 100 Hz … 1 kHz in the paper; default: the scenario's.
    pub fe_hz: f64,
    /// Seed of every random draw (scene, pixel mismatch, noise, faults).
    pub seed: u64,
    /// Simulated duration, s; default: the scenario's natural duration.
    pub duration_s: f64,
    /// Longest physics sub-step, s. \[D\] 0.5 ms: resolves 100 Hz flicker and 1000 °/s motion
    /// (0.5° per step, well below σ = 1.27°).
    pub max_substep_s: f64,
    /// Optics.
    pub optics: OpticsConfig,
    /// Pixels and ADC.
    pub pixel: PixelConfig,
    /// Fault injection.
    pub faults: FaultConfig,
}

impl SimConfig {
    /// Defaults with the given rate, seed and duration.
    pub fn new(fe_hz: f64, seed: u64, duration_s: f64) -> Self {
        Self {
            fe_hz,
            seed,
            duration_s,
            max_substep_s: 5e-4,
            optics: OpticsConfig::default(),
            pixel: PixelConfig::default(),
            faults: FaultConfig::default(),
        }
    }

    fn validate(&self) -> Result<(), SimError> {
        let bad = |m: String| Err(SimError::Config(m));
        if !(self.fe_hz.is_finite() && self.fe_hz >= 1.0 && self.fe_hz <= 100_000.0) {
            return bad(format!(
                "fe_hz must be in [1, 100000] Hz, got {}",
                self.fe_hz
            ));
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0) {
            return bad(format!("duration must be > 0 s, got {}", self.duration_s));
        }
        if !(self.max_substep_s > 0.0 && self.max_substep_s <= 0.01) {
            return bad("max_substep_s must be in (0, 10 ms]".into());
        }
        let f = &self.faults;
        if !(f.jitter_s >= 0.0 && f.jitter_s.is_finite()) {
            return bad("jitter must be ≥ 0".into());
        }
        for (n, p) in [("drop_rate", f.drop_rate), ("glitch_rate", f.glitch_rate)] {
            if !(0.0..=1.0).contains(&p) {
                return bad(format!("{n} must be in [0, 1], got {p}"));
            }
        }
        self.optics.validate().map_err(SimError::Config)?;
        self.pixel.validate().map_err(SimError::Config)
    }
}

/// The world a scenario describes: motion, light and scene.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    /// What moves the image.
    pub motion: Motion,
    /// Irradiance.
    pub lighting: Lighting,
    /// Which scene.
    pub scene: SceneKind,
    /// Parameters of the procedural scene.
    pub natural: NaturalConfig,
    /// Physical width of a photographed texture, m. \[D\] 1 m (≈ 2 mm per texel, 0.28° at 0.4 m).
    pub texture_width_m: f64,
}

/// One simulated sample with what produced it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimSample {
    /// The sample as a reader would see it (normalised values, glitches included).
    pub sample: Sample,
    /// The 10-bit codes (a glitched pixel has a code above 1023).
    pub codes: [u16; N_PIXELS],
    /// Ground truth at the sample time.
    pub truth: Truth,
}

/// Random-stream labels.
const STREAM_SCENE: u64 = 1;
const STREAM_PIXELS: u64 = 2;
const STREAM_NOISE: u64 = 3;
const STREAM_FAULTS: u64 = 4;

/// A running simulation. Iterate it, or call [`Simulator::next_sample`].
#[derive(Debug, Clone)]
pub struct Simulator {
    cfg: SimConfig,
    world: World,
    views: Vec<View>,
    view: usize,
    pixels: PixelArray,
    noise: Rng,
    faults: Rng,
    centre_x_deg: f64,
    next_index: u64,
    last_t_s: f64,
    t_phys_s: f64,
    s_deg: f64,
    of_dps: f64,
    currents: [f64; N_PIXELS],
}

impl Simulator {
    /// Build the simulation (precomputes the optics for every viewing distance of the motion).
    pub fn new(world: World, cfg: SimConfig) -> Result<Self, SimError> {
        cfg.validate()?;
        world.lighting.validate().map_err(SimError::Config)?;
        let image = match world.scene {
            SceneKind::Natural => None,
            kind => Some(Image::embedded(kind, world.texture_width_m)?),
        };
        let scene_seed = Rng::stream(cfg.seed, STREAM_SCENE).next_u64();
        let mut views = Vec::new();
        for d in world.motion.distances_m() {
            let view = match &image {
                Some(img) => View::build(img, d, &cfg.optics),
                None => {
                    let tex = Natural::new(scene_seed, world.natural.for_distance(d))?;
                    View::build(&tex, d, &cfg.optics)
                }
            };
            views.push(view);
        }
        let pixels = PixelArray::new(cfg.pixel.clone(), &mut Rng::stream(cfg.seed, STREAM_PIXELS));
        let centre_x_deg = cfg.optics.centre_x_deg();
        let mut sim = Self {
            noise: Rng::stream(cfg.seed, STREAM_NOISE),
            faults: Rng::stream(cfg.seed, STREAM_FAULTS),
            cfg,
            world,
            views,
            view: 0,
            pixels,
            centre_x_deg,
            next_index: 0,
            last_t_s: f64::NEG_INFINITY,
            t_phys_s: 0.0,
            s_deg: 0.0,
            of_dps: 0.0,
            currents: [0.0; N_PIXELS],
        };
        let st = sim.world.motion.state(0.0);
        sim.of_dps = st.of_dps;
        sim.select_view(st.distance_m);
        sim.update_currents(0.0);
        sim.pixels.adapt(mean(&sim.currents), 0.0);
        Ok(sim)
    }

    /// Settings in use.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// The world simulated.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// Number of sampling instants so far (emitted + dropped).
    pub fn instants(&self) -> u64 {
        self.next_index
    }

    fn select_view(&mut self, distance_m: f64) {
        if self.views[self.view].distance_m != distance_m
            && let Some(i) = self.views.iter().position(|v| v.distance_m == distance_m)
        {
            self.view = i;
        }
    }

    fn update_currents(&mut self, t_s: f64) {
        let view = &self.views[self.view];
        let mut refl = [0.0; N_PIXELS];
        view.reflectances(self.s_deg, &mut refl);
        let l = &self.world.lighting;
        let e = l.base_w_cm2(t_s) * l.flicker(t_s);
        let mut light = [0.0; N_PIXELS];
        for k in 0..N_PIXELS {
            let g = if l.bands.is_empty() {
                1.0
            } else {
                l.band_gain(t_s, view.scene_x_deg(k, self.s_deg))
            };
            light[k] = e * g * refl[k];
        }
        self.pixels.photocurrents(&light, &mut self.currents);
    }

    /// Advance the physics to `t_s`.
    fn advance(&mut self, t_s: f64) {
        while self.t_phys_s < t_s {
            let t1 = substep_end(self.t_phys_s, t_s, self.cfg.max_substep_s);
            let dt = t1 - self.t_phys_s;
            let st = self.world.motion.state(t1);
            self.s_deg += 0.5 * (self.of_dps + st.of_dps) * dt;
            self.of_dps = st.of_dps;
            self.select_view(st.distance_m);
            self.t_phys_s = t1;
            self.update_currents(t1);
            self.pixels.adapt(mean(&self.currents), dt);
        }
    }

    fn truth(&self, t_s: f64) -> Truth {
        let st = self.world.motion.state(t_s);
        let l = &self.world.lighting;
        let xi = self.centre_x_deg - self.s_deg;
        Truth {
            t_s,
            of_dps: st.of_dps,
            displacement_deg: self.s_deg,
            irradiance_w_cm2: l.base_w_cm2(t_s) * l.band_gain(t_s, xi),
            distance_m: st.distance_m,
            phase: st.phase,
            flight: st.flight.map(|f| FlightTruth {
                pitch_rate_dps: f.pitch_rate_rad_s.to_degrees(),
                yaw_rate_dps: f.yaw_rate_rad_s.to_degrees(),
                height_m: st.distance_m,
                speed_m_s: f.speed_m_s,
            }),
        }
    }

    /// The next sample, or None at the end of the duration.
    pub fn next_sample(&mut self) -> Option<SimSample> {
        loop {
            let te = 1.0 / self.cfg.fe_hz;
            let t_nominal = self.next_index as f64 * te;
            if t_nominal >= self.cfg.duration_s {
                return None;
            }
            self.next_index += 1;
            let f = &self.cfg.faults;
            let mut t_s = t_nominal;
            if f.jitter_s > 0.0 {
                t_s += (f.jitter_s * self.faults.normal()).clamp(-0.45 * te, 0.45 * te);
                t_s = t_s.max(0.0);
            }
            if t_s <= self.last_t_s {
                // Only possible for the very first samples around 0 with jitter: keep time increasing.
                t_s = self.last_t_s + 0.1 * te;
            }
            self.advance(t_s);
            let mut codes = self.pixels.sample(&self.currents, &mut self.noise);
            if self.faults.chance(self.cfg.faults.drop_rate) {
                continue;
            }
            self.last_t_s = t_s;
            let mut sample = sample_of_codes(codes, TimeUs::from_secs_f64(t_s));
            if self.faults.chance(self.cfg.faults.glitch_rate) {
                let k = self.faults.below(N_PIXELS as u64) as usize;
                let (v, c) = match self.faults.below(3) {
                    0 => (f32::NAN, u16::MAX),
                    1 => (1.5, ADC_FULL_SCALE + ADC_FULL_SCALE / 2),
                    _ => (-0.25, u16::MAX),
                };
                sample.px[k] = v;
                codes[k] = c;
            }
            return Some(SimSample {
                sample,
                codes,
                truth: self.truth(t_s),
            });
        }
    }
}

impl Iterator for Simulator {
    type Item = SimSample;
    fn next(&mut self) -> Option<SimSample> {
        self.next_sample()
    }
}

/// The end of the next physics sub-step from `t_phys_s` towards `t_s`: `t_s` itself when it is at
/// most `max_substep_s` away.
pub(crate) fn substep_end(t_phys_s: f64, t_s: f64, max_substep_s: f64) -> f64 {
    if t_s - t_phys_s <= max_substep_s {
        t_s
    } else {
        t_phys_s + max_substep_s
    }
}

/// The sample the 10-bit `codes` read at `t`: the values a board frame of them decodes to.
pub(crate) fn sample_of_codes(codes: [u16; N_PIXELS], t: TimeUs) -> Sample {
    let mut sample = Frame {
        flags: 0,
        seq: 0,
        t_us: 0,
        codes,
    }
    .sample();
    sample.t = t;
    sample
}

fn mean(x: &[f64; N_PIXELS]) -> f64 {
    x.iter().sum::<f64>() / N_PIXELS as f64
}
