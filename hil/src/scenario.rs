//! Named scenarios: the paper's experiments (§4, §5) and a few stress cases.
//!
//! ```no_run
//! use totflow_hil::scenario::{Scenario, SimOptions};
//! let mut sim = Scenario::by_name("paper-flight")?.simulator(&SimOptions { fe_hz: Some(500.0), ..SimOptions::default() })?;
//! while let Some(s) = sim.next_sample() {
//!     // s.sample.t_s, s.sample.v, s.truth.of_dps …
//! }
//! # Ok::<(), totflow_hil::sim::SimError>(())
//! ```

use crate::lighting::{LightBand, Lighting};
use crate::motion::{
    Flight, FlightConfig, FlightPhase, Manoeuvre, Motion, OfProfile, OfSegment, OfShape,
};
use crate::scene::{NaturalConfig, SceneKind};
use crate::sim::{FaultConfig, SimConfig, SimError, Simulator, World};

/// A named scenario.
#[derive(Debug, Clone, Copy)]
pub struct Scenario {
    /// Name used on the command line.
    pub name: &'static str,
    /// One-line description.
    pub description: &'static str,
    /// Default sampling rate, Hz.
    pub default_fe_hz: u32,
    build: fn() -> Result<World, String>,
}

/// Every scenario, in listing order.
pub const SCENARIOS: &[Scenario] = &[
    Scenario {
        name: "paper-sine",
        description: "Eq. 2 moving pattern at 0.4 m, OF 25…175 °/s sinusoid (5 s period), 2 periods at each of 5 irradiances 6e-7…1.6e-2 W/cm²",
        default_fe_hz: 1000,
        build: paper_sine,
    },
    Scenario {
        name: "paper-steps",
        description: "OF steps 25, 50, 100 … 1000 °/s (2 s each) at 7e-4 W/cm²; pattern at 0.4 m up to 200 °/s, 0.08 m above",
        default_fe_hz: 1000,
        build: paper_steps,
    },
    Scenario {
        name: "paper-flight",
        description: "two half-moon laps at 0.4 m over grass (arc 0.5 m/s, hover+yaw, straight 0→1.5→0 m/s), pitch oscillations, light bands then dimmed tubes (36 s)",
        default_fe_hz: 1000,
        build: paper_flight,
    },
    Scenario {
        name: "light-step",
        description: "constant 100 °/s with irradiance steps of ±2…3 decades every 3 s between 1e-5 and 1e-1 W/cm²",
        default_fe_hz: 1000,
        build: light_step,
    },
    Scenario {
        name: "reverse",
        description: "+150 °/s, ramp through zero to −150 °/s, then an instant flip back to +150 °/s (7e-4 W/cm²)",
        default_fe_hz: 500,
        build: reverse,
    },
    Scenario {
        name: "accel",
        description: "OF ramps at 300, −500, 1000 and −500 °/s² between 100 and 600 °/s (above the paper's 260 °/s² gap limit)",
        default_fe_hz: 250,
        build: accel,
    },
    Scenario {
        name: "still",
        description: "no motion (OF 0) under 1e-3 W/cm² with 10 % 100 Hz flicker: an estimator must not invent flow",
        default_fe_hz: 1000,
        build: still,
    },
];

/// Options of a run; `None` means the scenario's default.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SimOptions {
    /// Sampling rate, Hz.
    pub fe_hz: Option<f64>,
    /// Seed.
    pub seed: u64,
    /// Duration, s (may exceed the scenario's: the last state is held).
    pub duration_s: Option<f64>,
    /// Scene override.
    pub scene: Option<SceneKind>,
    /// Fault injection.
    pub faults: FaultConfig,
}

impl Scenario {
    /// Look a scenario up by name.
    pub fn by_name(name: &str) -> Result<&'static Scenario, SimError> {
        SCENARIOS
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| SimError::UnknownScenario(name.to_string()))
    }

    /// The scenario's world (motion, light, scene).
    pub fn world(&self) -> Result<World, SimError> {
        (self.build)().map_err(SimError::Config)
    }

    /// The scenario's natural duration, s.
    pub fn duration_s(&self) -> Result<f64, SimError> {
        Ok(self.world()?.motion.duration_s())
    }

    /// The full settings a run with `opts` uses.
    pub fn config(&self, world: &World, opts: &SimOptions) -> SimConfig {
        let mut cfg = SimConfig::new(
            opts.fe_hz.unwrap_or(f64::from(self.default_fe_hz)),
            opts.seed,
            opts.duration_s.unwrap_or(world.motion.duration_s()),
        );
        cfg.faults = opts.faults.clone();
        cfg
    }

    /// A ready simulator.
    pub fn simulator(&self, opts: &SimOptions) -> Result<Simulator, SimError> {
        let mut world = self.world()?;
        if let Some(scene) = opts.scene {
            world.scene = scene;
        }
        let cfg = self.config(&world, opts);
        Simulator::new(world, cfg)
    }
}

fn world(motion: Motion, lighting: Lighting, scene: SceneKind) -> World {
    World {
        motion,
        lighting,
        scene,
        natural: NaturalConfig::default(),
        texture_width_m: 1.0,
    }
}

/// Step keyframes: each level held for `seg_s`, instant steps between.
fn steps(levels: &[f64], seg_s: f64) -> Vec<(f64, f64)> {
    let mut k = Vec::new();
    for (i, &e) in levels.iter().enumerate() {
        k.push((i as f64 * seg_s, e));
        k.push(((i + 1) as f64 * seg_s, e));
    }
    k
}

fn hold(duration_s: f64, of_dps: f64) -> OfSegment {
    OfSegment {
        duration_s,
        distance_m: 0.4,
        shape: OfShape::Hold { of_dps },
    }
}

fn ramp(duration_s: f64, from_dps: f64, to_dps: f64) -> OfSegment {
    OfSegment {
        duration_s,
        distance_m: 0.4,
        shape: OfShape::Ramp { from_dps, to_dps },
    }
}

/// \[P\] §4.1: d = 0.4 m, V 0.18…1.22 m/s, five levels 6e-7…1.6e-2 W/cm² (\[P\] ends and 7e-6; the three
/// between are \[D\]), 5-s period \[D\] (see the spec). 2 periods per level \[D\] (the paper ran 10).
fn paper_sine() -> Result<World, String> {
    const LEVELS: [f64; 5] = [6e-7, 7e-6, 7e-5, 7e-4, 1.6e-2];
    const PERIODS_PER_LEVEL: f64 = 2.0;
    let period_s = 5.0;
    let seg = OfSegment {
        duration_s: PERIODS_PER_LEVEL * period_s,
        distance_m: 0.4,
        shape: OfShape::PatternSine {
            v_min_m_s: 0.18,
            v_max_m_s: 1.22,
            freq_hz: 1.0 / period_s,
        },
    };
    let motion = Motion::Pattern(OfProfile::new(vec![seg; LEVELS.len()])?);
    let lighting = Lighting {
        keyframes: steps(&LEVELS, PERIODS_PER_LEVEL * period_s),
        ..Lighting::constant(1.0)
    };
    Ok(world(motion, lighting, SceneKind::Natural))
}

/// \[P\] §4.2: 25 °/s then 50…1000 °/s in 50 °/s steps at 7e-4 W/cm², d = 0.4 m up to 200 °/s, 0.08 m
/// above. 2 s per step \[D\].
fn paper_steps() -> Result<World, String> {
    let mut levels = vec![25.0];
    levels.extend((1..=20).map(|i| 50.0 * i as f64));
    let segments = levels
        .into_iter()
        .map(|of_dps| OfSegment {
            duration_s: 2.0,
            distance_m: if of_dps <= 200.0 { 0.4 } else { 0.08 },
            shape: OfShape::Hold { of_dps },
        })
        .collect();
    Ok(world(
        Motion::Pattern(OfProfile::new(segments)?),
        Lighting::constant(7e-4),
        SceneKind::Natural,
    ))
}

/// \[P\] §5: two half-moon laps at 0.4 m, like Fig. 9: arc 0–10 s at 0.5 m/s, hover+yaw, straight
/// 13–16 s (0→1.5→0 m/s), hover+yaw; again from 18 s. Light \[P\]: first lap 1e-3 with daylight bands up
/// to 1e-1 between 3 and 8 s, blinds closed at 10 s, then dimmed tubes 9e-5…2e-3. Band layout, the
/// dimmer's course and 5 % flicker are \[D\]. Ground: the grass photograph (a natural texture, like the
/// paper's arena floor).
fn paper_flight() -> Result<World, String> {
    let arc = FlightPhase {
        duration_s: 10.0,
        manoeuvre: Manoeuvre::Arc {
            speed_m_s: 0.5,
            blend_s: 1.5,
        },
    };
    let lap = [
        arc,
        FlightPhase {
            duration_s: 3.0,
            manoeuvre: Manoeuvre::HoverYaw { yaw_deg: 90.0 },
        },
        FlightPhase {
            duration_s: 3.0,
            manoeuvre: Manoeuvre::Straight { peak_m_s: 1.5 },
        },
        FlightPhase {
            duration_s: 2.0,
            manoeuvre: Manoeuvre::HoverYaw { yaw_deg: 90.0 },
        },
    ];
    let phases = lap.iter().chain(lap.iter()).cloned().collect();
    let motion = Motion::Flight(Flight::new(FlightConfig::default(), phases)?);
    // Bands fixed on the ground where the sensor passes between 3 and 8 s.
    let centre_deg = crate::optics::OpticsConfig::default().centre_x_deg();
    let xi = |t: f64| centre_deg - motion.displacement_deg(t, 1e-3);
    let (xi3, xi8) = (xi(3.0), xi(8.0));
    let slot = (xi8 - xi3) / 4.0;
    let bands = [85.0, 35.0, 85.0, 20.0]
        .iter()
        .enumerate()
        .map(|(i, &gain)| LightBand {
            from_deg: xi3 + i as f64 * slot,
            to_deg: xi3 + (i as f64 + 0.6) * slot,
            gain,
            edge_deg: 2.0,
            on_s: 0.0,
            off_s: 10.0,
        })
        .collect();
    let lighting = Lighting {
        keyframes: vec![
            (0.0, 1.2e-3),
            (10.0, 1.0e-3),
            (10.3, 2.0e-3),
            (16.0, 2.0e-3),
            (20.0, 3.0e-4),
            (24.0, 9.0e-5),
            (28.0, 9.0e-5),
            (31.0, 6.0e-4),
            (36.0, 2.0e-3),
        ],
        bands,
        flicker_depth: 0.05,
        flicker_hz: 100.0,
    };
    Ok(world(motion, lighting, SceneKind::Grass))
}

/// \[P\] §1/§2: the pixels respond to ±3-decade steps. \[D\] levels and timing.
fn light_step() -> Result<World, String> {
    Ok(world(
        Motion::Pattern(OfProfile::new(vec![hold(18.0, 100.0)])?),
        Lighting {
            keyframes: steps(&[1e-4, 1e-1, 1e-4, 1e-2, 1e-5, 1e-4], 3.0),
            ..Lighting::constant(1.0)
        },
        SceneKind::Natural,
    ))
}

/// \[D\] sign change, smooth and abrupt.
fn reverse() -> Result<World, String> {
    Ok(world(
        Motion::Pattern(OfProfile::new(vec![
            hold(3.0, 150.0),
            ramp(2.0, 150.0, -150.0),
            hold(3.0, -150.0),
            hold(3.0, 150.0),
        ])?),
        Lighting::constant(7e-4),
        SceneKind::Natural,
    ))
}

/// \[P\] §6: cross-correlation gaps when OF accelerates beyond 260 °/s². \[D\] ramps.
fn accel() -> Result<World, String> {
    Ok(world(
        Motion::Pattern(OfProfile::new(vec![
            hold(2.0, 100.0),
            ramp(1.0, 100.0, 400.0),
            hold(1.5, 400.0),
            ramp(0.6, 400.0, 100.0),
            hold(1.5, 100.0),
            ramp(0.5, 100.0, 600.0),
            hold(1.5, 600.0),
            ramp(1.0, 600.0, 100.0),
            hold(1.0, 100.0),
        ])?),
        Lighting::constant(7e-4),
        SceneKind::Natural,
    ))
}

/// \[D\] no motion, flickering light.
fn still() -> Result<World, String> {
    Ok(world(
        Motion::Pattern(OfProfile::new(vec![hold(10.0, 0.0)])?),
        Lighting {
            flicker_depth: 0.1,
            ..Lighting::constant(1e-3)
        },
        SceneKind::Natural,
    ))
}
