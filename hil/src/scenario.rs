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
//!
//! The rig scenarios ([`RIG_SCENARIOS`], [`RigScenario`]) fly a vehicle with one or more downward
//! retinas over a flat textured ground ([`crate::ground`]), rendered from its pose ([`crate::render`]):
//!
//! ```no_run
//! use totflow_hil::scenario::{RigScenario, SimOptions};
//! let mut rig = RigScenario::by_name("square")?.simulator(&SimOptions::default(), &[0.0, 90.0])?;
//! while let Some(s) = rig.next_instant() {
//!     // s.retinas[i].sample (one per mount yaw), s.truth.flow_rate_x / flow_rate_y (rad/s) …
//! }
//! # Ok::<(), totflow_hil::rig::RigError>(())
//! ```

use crate::lighting::{LightBand, Lighting};
use crate::motion::{
    Flight, FlightConfig, FlightPhase, Manoeuvre, Motion, OfProfile, OfSegment, OfShape,
};
use std::sync::Arc;

use crate::ground::{Ground, GroundConfig, GroundError, PhotoLayer};
use crate::pose::PoseTrack;
use crate::rig::{PoseSource, RigConfig, RigError, RigSimulator, ground_seed};
use crate::scene::{NaturalConfig, SceneKind};
use crate::sim::{FaultConfig, SimConfig, SimError, Simulator, World};
use crate::trajectory::{Path, Trajectory, Wobble};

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
        name: "light-steps-50",
        description: "constant 50 °/s with irradiance steps of +1, −1, +2, −2, −1, +3, −3 decades every 3 s between 1e-4 and 1e-1 W/cm² (24 s)",
        default_fe_hz: 1000,
        build: light_steps_50,
    },
    Scenario {
        name: "light-steps-200",
        description: "constant 200 °/s with irradiance steps of +1, −1, +2, −2, −1, +3, −3 decades every 3 s between 1e-4 and 1e-1 W/cm² (24 s)",
        default_fe_hz: 1000,
        build: light_steps_200,
    },
    Scenario {
        name: "light-steps-800",
        description: "constant 800 °/s (pattern at 0.08 m, as in paper-steps) with irradiance steps of +1, −1, +2, −2, −1, +3, −3 decades every 3 s between 1e-4 and 1e-1 W/cm² (24 s)",
        default_fe_hz: 1000,
        build: light_steps_800,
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
        name: "constant",
        description: "constant 100 °/s at 7e-4 W/cm² (60 s): a steady flow for autopilot acceptance runs (PX4's EKF2 in the tests)",
        default_fe_hz: 1000,
        build: constant,
    },
    Scenario {
        name: "flicker-100",
        description: "constant 100 °/s at 7e-4 W/cm² under 30 % flicker at 100 Hz (50 Hz mains, full-wave) (20 s)",
        default_fe_hz: 1000,
        build: flicker_100,
    },
    Scenario {
        name: "flicker-120",
        description: "constant 100 °/s at 7e-4 W/cm² under 30 % flicker at 120 Hz (60 Hz mains) (20 s)",
        default_fe_hz: 1000,
        build: flicker_120,
    },
    Scenario {
        name: "flicker-pwm",
        description: "constant 100 °/s at 7e-4 W/cm² under 30 % flicker at 1005 Hz (an LED dimmer's PWM: aliases to 5 Hz at Fe = 1 kHz, inside the 3–30 Hz band) (20 s)",
        default_fe_hz: 1000,
        build: flicker_pwm,
    },
    Scenario {
        name: "flicker-100-10",
        description: "constant 100 °/s at 7e-4 W/cm² under 10 % flicker at 100 Hz (20 s)",
        default_fe_hz: 1000,
        build: flicker_100_10,
    },
    Scenario {
        name: "flicker-120-10",
        description: "constant 100 °/s at 7e-4 W/cm² under 10 % flicker at 120 Hz (20 s)",
        default_fe_hz: 1000,
        build: flicker_120_10,
    },
    Scenario {
        name: "flicker-pwm-10",
        description: "constant 100 °/s at 7e-4 W/cm² under 10 % flicker at 1005 Hz (an LED dimmer's PWM aliased to 5 Hz) (20 s)",
        default_fe_hz: 1000,
        build: flicker_pwm_10,
    },
    Scenario {
        name: "dusk",
        description: "constant 100 °/s while the light falls 4 decades (1e-2 → 1e-6 W/cm², the paper's floor) over 14 s, stays 4 s and comes back (36 s)",
        default_fe_hz: 1000,
        build: dusk,
    },
    Scenario {
        name: "shadow-sweep",
        description: "constant 100 °/s at 7e-4 W/cm² while soft shadows (7× darker, 30° wide, 8° penumbra) sweep over the floor at their own speed, crossing the retina at −60, +30, +160 and +250 °/s in the image (the texture moves at +100) (22 s)",
        default_fe_hz: 1000,
        build: shadow_sweep,
    },
    Scenario {
        name: "shadow-still",
        description: "constant 100 °/s at 7e-4 W/cm² over shadows that stand still on the floor (30° and 10° wide, 7× darker, 8° penumbra), then one standing still in the image over half the retina (the vehicle's own, when the sun comes out) from 12 to 17 s (20 s)",
        default_fe_hz: 1000,
        build: shadow_still,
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
        if let Some(rig) = RigScenario::find(name) {
            return Err(SimError::Config(format!(
                "{:?} is a rig scenario (a vehicle with {} retina(s) over a ground, see `RigScenario`), not a single-retina one",
                rig.name,
                rig.default_mount_yaws_deg.len()
            )));
        }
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
        .map(|(i, &gain)| {
            LightBand::fixed(
                xi3 + i as f64 * slot,
                xi3 + (i as f64 + 0.6) * slot,
                gain,
                2.0,
                0.0,
                10.0,
            )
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

/// \[D\] a steady flow at the paper-steps irradiance: what an autopilot must accept unchanged.
fn constant() -> Result<World, String> {
    Ok(world(
        Motion::Pattern(OfProfile::new(vec![hold(60.0, 100.0)])?),
        Lighting::constant(7e-4),
        SceneKind::Natural,
    ))
}

/// \[D\] `constant` under flicker of depth 0.3 at `hz` (the issue's 10–30 %: the deepest).
fn flickering(hz: f64) -> Result<World, String> {
    flickering_at(hz, 0.3)
}

fn flickering_at(hz: f64, depth: f64) -> Result<World, String> {
    Ok(world(
        Motion::Pattern(OfProfile::new(vec![hold(20.0, 100.0)])?),
        Lighting {
            flicker_depth: depth,
            flicker_hz: hz,
            ..Lighting::constant(7e-4)
        },
        SceneKind::Natural,
    ))
}

fn flicker_100() -> Result<World, String> {
    flickering(100.0)
}

fn flicker_120() -> Result<World, String> {
    flickering(120.0)
}

fn flicker_pwm() -> Result<World, String> {
    flickering(1005.0)
}

fn flicker_100_10() -> Result<World, String> {
    flickering_at(100.0, 0.1)
}

fn flicker_120_10() -> Result<World, String> {
    flickering_at(120.0, 0.1)
}

fn flicker_pwm_10() -> Result<World, String> {
    flickering_at(1005.0, 0.1)
}

/// \[D\] A soft shadow on the floor: 7× darker than the light around it (sun and shade outdoors
/// differ by 5–10×), `width_deg` wide with 8° penumbrae, moving over the floor at `speed_dps`
/// (scene degrees per second; 0: standing still on it), centred on the retina at `t_c`
/// (`xi(t)`: the scene position under the retina's centre) and present for ±`half_s` around
/// it — far enough out that it never appears or vanishes over the retina.
fn shadow(
    xi: &dyn Fn(f64) -> f64,
    t_c: f64,
    half_s: f64,
    width_deg: f64,
    speed_dps: f64,
) -> LightBand {
    let on = t_c - half_s;
    // Where its centre must be at `on` to be under the retina at `t_c`.
    let centre_on = xi(t_c) - speed_dps * half_s;
    LightBand {
        speed_dps,
        ..LightBand::fixed(
            centre_on - width_deg / 2.0,
            centre_on + width_deg / 2.0,
            1.0 / 7.0,
            8.0,
            on,
            t_c + half_s,
        )
    }
}

/// \[D\] `constant` with shadows that move over the floor at speeds other than the flow: in the
/// image (where the texture moves at +100 °/s) they cross the retina at −60, +30, +160 and
/// +250 °/s, one every 4.5 s. A shadow edge is contrast that is not attached to the texture:
/// time of travel sees it as motion at its own speed.
fn shadow_sweep() -> Result<World, String> {
    let motion = Motion::Pattern(OfProfile::new(vec![hold(22.0, 100.0)])?);
    let centre_deg = crate::optics::OpticsConfig::default().centre_x_deg();
    let xi = |t: f64| centre_deg - motion.displacement_deg(t, 1e-3);
    // The scene position under the retina falls at 100 °/s, so a shadow moving over the scene
    // at u crosses the retina at u + 100 °/s, as the texture (u = 0) does at +100: u = −160,
    // −70, +60, +150 give −60, +30, +160, +250.
    let bands = [(4.0, -160.0), (8.5, -70.0), (13.0, 60.0), (17.5, 150.0)]
        .iter()
        .map(|&(t_c, u)| shadow(&xi, t_c, 2.2, 30.0, u))
        .collect();
    let lighting = Lighting {
        bands,
        ..Lighting::constant(7e-4)
    };
    Ok(world(motion, lighting, SceneKind::Natural))
}

/// \[D\] `constant` over shadows standing still on the floor (a wall's, 30° wide, at 4 s; a
/// pole's, 10° wide, at 8 s: their edges are attached to the ground and move with the texture),
/// then the vehicle's own shadow standing still in the image over half the retina (it appears
/// at 12 s, when the sun comes out, and goes at 17 s): half the pixels step down 7× together.
fn shadow_still() -> Result<World, String> {
    let motion = Motion::Pattern(OfProfile::new(vec![hold(20.0, 100.0)])?);
    let centre_deg = crate::optics::OpticsConfig::default().centre_x_deg();
    let xi = |t: f64| centre_deg - motion.displacement_deg(t, 1e-3);
    let mut bands = vec![
        shadow(&xi, 4.0, 1.5, 30.0, 0.0),
        shadow(&xi, 8.0, 1.5, 10.0, 0.0),
    ];
    // Fixed in the image: it moves over the scene as the scene position under the retina does
    // (−100 °/s), covering the half of the retina at scene positions above its centre (pixels
    // 3–5 and 9–11; the penumbra reaches 2 and 8).
    let (on, off) = (12.0, 17.0);
    bands.push(LightBand {
        speed_dps: -100.0,
        ..LightBand::fixed(xi(on), xi(on) + 40.0, 1.0 / 7.0, 8.0, on, off)
    });
    let lighting = Lighting {
        bands,
        ..Lighting::constant(7e-4)
    };
    Ok(world(motion, lighting, SceneKind::Natural))
}

/// \[D\] a 4-decade fall to the paper's 1e-6 W/cm² floor (§2: 7 decades, down to ≈ 1e-6) and
/// back, log-linear.
fn dusk() -> Result<World, String> {
    Ok(world(
        Motion::Pattern(OfProfile::new(vec![hold(36.0, 100.0)])?),
        Lighting {
            keyframes: vec![
                (0.0, 1e-2),
                (2.0, 1e-2),
                (16.0, 1e-6),
                (20.0, 1e-6),
                (34.0, 1e-2),
                (36.0, 1e-2),
            ],
            ..Lighting::constant(1e-2)
        },
        SceneKind::Natural,
    ))
}

/// \[D\] light steps of ±1, ±2 and ±3 decades, both ways, at a constant `of_dps` (the pattern at
/// 0.08 m above 200 °/s, as in `paper-steps`, to keep its temporal frequencies in the band).
fn light_steps(of_dps: f64) -> Result<World, String> {
    Ok(world(
        Motion::Pattern(OfProfile::new(vec![OfSegment {
            duration_s: 24.0,
            distance_m: if of_dps <= 200.0 { 0.4 } else { 0.08 },
            shape: OfShape::Hold { of_dps },
        }])?),
        Lighting {
            keyframes: steps(&[1e-3, 1e-2, 1e-3, 1e-1, 1e-3, 1e-4, 1e-1, 1e-4], 3.0),
            ..Lighting::constant(1.0)
        },
        SceneKind::Natural,
    ))
}

fn light_steps_50() -> Result<World, String> {
    light_steps(50.0)
}

fn light_steps_200() -> Result<World, String> {
    light_steps(200.0)
}

fn light_steps_800() -> Result<World, String> {
    light_steps(800.0)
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

/// What a rig scenario's retinas look at.
#[derive(Debug, Clone, PartialEq)]
pub enum GroundSpec {
    /// The textured ground ([`Ground::textured`]).
    Textured(GroundConfig),
    /// A featureless ground of uniform reflectance.
    Uniform {
        /// Its reflectance.
        reflectance: f64,
    },
}

impl GroundSpec {
    /// Build the ground, its texture drawn from `seed`.
    pub fn build(&self, seed: u64) -> Result<Ground, GroundError> {
        match self {
            GroundSpec::Textured(cfg) => Ground::textured(cfg, seed),
            GroundSpec::Uniform { reflectance } => Ground::uniform(*reflectance),
        }
    }
}

/// A rig scenario's world: the flight, the ground and the light.
#[derive(Debug, Clone, PartialEq)]
pub struct RigWorld {
    /// The scripted flight.
    pub trajectory: Trajectory,
    /// The ground.
    pub ground: GroundSpec,
    /// The light (base levels and flicker; no bands).
    pub lighting: Lighting,
}

/// A named rig scenario: a vehicle carrying retinas at mount yaws (`spec/two-axis.md`).
#[derive(Debug, Clone, Copy)]
pub struct RigScenario {
    /// Name used on the command line.
    pub name: &'static str,
    /// One-line description.
    pub description: &'static str,
    /// Default sampling rate, Hz.
    pub default_fe_hz: u32,
    /// The default rig: one mount yaw per retina, degrees.
    pub default_mount_yaws_deg: &'static [f64],
    build: fn() -> Result<RigWorld, String>,
}

/// The two-retina rig (`0,90`): one retina along the body's forward axis, one along its right.
const RIG_TWO: &[f64] = &[0.0, 90.0];
/// One retina (`0`), for retinas with diagonal LMSs (`--lms hex`).
const RIG_ONE: &[f64] = &[0.0];

/// Every rig scenario, in listing order.
pub const RIG_SCENARIOS: &[RigScenario] = &[
    RigScenario {
        name: "hover",
        description: "hover at 1.5 m over the textured floor: slow drift (≤ 4.5 °/s of flow) and attitude wobble of a few °/s (20 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_TWO,
        build: hover,
    },
    RigScenario {
        name: "hover-3m",
        description: "the hover at 3 m, where the closed-loop holds fly (docs/fly-px4; ArduCopter settles at 2.5 m): the same drift in metres, half the flow (20 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_TWO,
        build: hover_3m,
    },
    RigScenario {
        name: "hover-steady",
        description: "the hover under a steady light (no flicker: outdoors, or DC-driven lamps); the recorded SITL hold replayed under it sends more of time of travel's chance matches (20 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_TWO,
        build: hover_steady,
    },
    RigScenario {
        name: "hover-3m-steady",
        description: "`hover-3m` under a steady light (20 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_TWO,
        build: hover_3m_steady,
    },
    RigScenario {
        name: "hover-blank",
        description: "the hover over a featureless floor (uniform reflectance): there is nothing to measure (20 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_TWO,
        build: hover_blank,
    },
    RigScenario {
        name: "square",
        description: "two laps of a 2 m square at 1.5 m, heading north, 1.0 m/s (38 °/s) stopping at each corner (25 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_TWO,
        build: square,
    },
    RigScenario {
        name: "circle",
        description: "two laps of a 1.5 m-radius circle at 0.8 m/s (31 °/s) and 1.5 m, heading fixed: motion in every body direction (26.6 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_TWO,
        build: circle,
    },
    RigScenario {
        name: "dash",
        description: "one lap of a 12 m square at 1.5 m, heading north, at 4 m/s (153 °/s) with 2-s speed blends: fast flight along the axes, where latency is measured at ≥ 100 °/s (21 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_TWO,
        build: dash,
    },
    RigScenario {
        name: "diagonal",
        description: "3 m legs at 45° to the body axes (NE, SW, NW, SE) at 1.2 m/s and 1.5 m: 46 °/s of flow, 32 °/s on each retina of 0,90 (29 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_TWO,
        build: diagonal,
    },
    RigScenario {
        name: "hex-hover",
        description: "`hover` for one retina with diagonal LMSs (20 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_ONE,
        build: hover,
    },
    RigScenario {
        name: "hex-square",
        description: "`square` for one retina with diagonal LMSs (25 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_ONE,
        build: square,
    },
    RigScenario {
        name: "hex-circle",
        description: "`circle` for one retina with diagonal LMSs (26.6 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_ONE,
        build: circle,
    },
    RigScenario {
        name: "hex-diagonal",
        description: "`diagonal` for one retina with diagonal LMSs (29 s)",
        default_fe_hz: 1000,
        default_mount_yaws_deg: RIG_ONE,
        build: diagonal,
    },
];

impl RigScenario {
    /// The rig scenario called `name`, if any.
    pub fn find(name: &str) -> Option<&'static RigScenario> {
        RIG_SCENARIOS.iter().find(|s| s.name == name)
    }

    /// Look a rig scenario up by name.
    pub fn by_name(name: &str) -> Result<&'static RigScenario, RigError> {
        Self::find(name).ok_or_else(|| {
            if SCENARIOS.iter().any(|s| s.name == name) {
                RigError::Config(format!(
                    "{name:?} is a single-retina scenario (see `Scenario`), not a rig one"
                ))
            } else {
                RigError::UnknownScenario(name.to_string())
            }
        })
    }

    /// The scenario's world (flight, ground, light).
    pub fn world(&self) -> Result<RigWorld, RigError> {
        (self.build)().map_err(RigError::Config)
    }

    /// The scenario's natural duration, s.
    pub fn duration_s(&self) -> Result<f64, RigError> {
        Ok(self.world()?.trajectory.duration_s())
    }

    /// The world with the options' scene applied: `natural` keeps only the procedural texture, a
    /// photograph replaces the default pair with itself over 2 m (weight 0.5).
    pub fn world_with(&self, opts: &SimOptions) -> Result<RigWorld, RigError> {
        if opts.faults != FaultConfig::default() {
            return Err(RigError::Config(
                "fault injection (jitter, drops, glitches) is for single-retina scenarios only"
                    .into(),
            ));
        }
        let mut world = self.world()?;
        if let Some(scene) = opts.scene {
            let GroundSpec::Textured(cfg) = &mut world.ground else {
                return Err(RigError::Config(format!(
                    "{}: the ground is featureless, a scene cannot be chosen",
                    self.name
                )));
            };
            cfg.photos = match scene {
                SceneKind::Natural => Vec::new(),
                kind => vec![PhotoLayer {
                    kind,
                    width_m: 2.0,
                    weight: 0.5,
                    angle_deg: 0.0,
                }],
            };
        }
        Ok(world)
    }

    /// The settings a run with `opts` uses (`duration_s`: the options', else the flight's).
    pub fn config(&self, world: &RigWorld, opts: &SimOptions) -> RigConfig {
        RigConfig::new(
            opts.fe_hz.unwrap_or(f64::from(self.default_fe_hz)),
            opts.seed,
            Some(opts.duration_s.unwrap_or(world.trajectory.duration_s())),
        )
    }

    /// A ready simulator flying the scenario with retinas at `mount_yaws_deg` (empty: the default
    /// rig).
    pub fn simulator(
        &self,
        opts: &SimOptions,
        mount_yaws_deg: &[f64],
    ) -> Result<RigSimulator, RigError> {
        self.simulator_posed(opts, mount_yaws_deg, false)
    }

    /// A simulator over the scenario's ground and light whose poses come from outside
    /// ([`RigSimulator::push_pose`]; the closed loop with a SITL). It runs for `opts.duration_s` from
    /// the first pose, or without end.
    pub fn track_simulator(
        &self,
        opts: &SimOptions,
        mount_yaws_deg: &[f64],
    ) -> Result<RigSimulator, RigError> {
        self.simulator_posed(opts, mount_yaws_deg, true)
    }

    /// [`Self::simulator`] (`tracked` false: the scenario's flight) or [`Self::track_simulator`]
    /// (`tracked`: poses from outside, for `opts.duration_s` or without end).
    fn simulator_posed(
        &self,
        opts: &SimOptions,
        mount_yaws_deg: &[f64],
        tracked: bool,
    ) -> Result<RigSimulator, RigError> {
        let world = self.world_with(opts)?;
        let mut cfg = self.config(&world, opts);
        if tracked {
            cfg.duration_s = opts.duration_s;
        }
        let ground = Arc::new(world.ground.build(ground_seed(opts.seed))?);
        let source = if tracked {
            PoseSource::Track(PoseTrack::new())
        } else {
            PoseSource::Scripted(world.trajectory)
        };
        RigSimulator::with_pose_source(
            cfg,
            ground,
            world.lighting,
            self.yaws_or_default(mount_yaws_deg),
            source,
        )
    }

    fn yaws_or_default<'a>(&self, mount_yaws_deg: &'a [f64]) -> &'a [f64] {
        if mount_yaws_deg.is_empty() {
            self.default_mount_yaws_deg
        } else {
            mount_yaws_deg
        }
    }
}

/// \[D\] Indoor light for the rig scenarios: 1e-3 W/cm² (the paper's arena) with 5 % 100 Hz flicker.
fn rig_light() -> Lighting {
    Lighting {
        flicker_depth: 0.05,
        ..Lighting::constant(1e-3)
    }
}

/// \[D\] The height of every rig scenario, m.
const RIG_HEIGHT_M: f64 = 1.5;

fn hover_trajectory(height_m: f64) -> Result<Trajectory, String> {
    // Drift 0.25 m at 0.05 Hz north and 0.2 m at 0.07 Hz east: ≤ 0.079 and 0.088 m/s, together
    // ≤ 0.118 m/s = 4.5 °/s of flow at 1.5 m.
    Trajectory::new(
        Path::Hover {
            amplitude_m: (0.25, 0.2),
            freq_hz: (0.05, 0.07),
            duration_s: 20.0,
        },
        height_m,
        0.0,
        0.0,
        Wobble::small(),
    )
}

fn hover_at(height_m: f64) -> Result<RigWorld, String> {
    Ok(RigWorld {
        trajectory: hover_trajectory(height_m)?,
        ground: GroundSpec::Textured(GroundConfig::default()),
        lighting: rig_light(),
    })
}

fn hover() -> Result<RigWorld, String> {
    hover_at(RIG_HEIGHT_M)
}

fn hover_3m() -> Result<RigWorld, String> {
    hover_at(3.0)
}

/// \[D\] The rig's light without its 5 % of 100 Hz flicker.
fn steady(w: RigWorld) -> RigWorld {
    RigWorld {
        lighting: Lighting::constant(w.lighting.base_w_cm2(0.0)),
        ..w
    }
}

fn hover_steady() -> Result<RigWorld, String> {
    hover_at(RIG_HEIGHT_M).map(steady)
}

fn hover_3m_steady() -> Result<RigWorld, String> {
    hover_at(3.0).map(steady)
}

fn hover_blank() -> Result<RigWorld, String> {
    Ok(RigWorld {
        trajectory: hover_trajectory(RIG_HEIGHT_M)?,
        ground: GroundSpec::Uniform {
            reflectance: GroundConfig::default().mean_reflectance,
        },
        lighting: rig_light(),
    })
}

/// Two laps of waypoints (flown by [`textured_flight`]: 1.5 m, heading north, 1-s hover first); speed blends of 1 s (peak
/// acceleration 1.9 m/s² at 1 m/s, an 11° tilt; peak tilt rate 34 °/s), no stop at the waypoints
/// (the speed passes through zero there).
fn legs(waypoints: &[(f64, f64)], cruise_m_s: f64) -> Path {
    Path::Legs {
        waypoints: waypoints.iter().chain(waypoints).copied().collect(),
        cruise_m_s,
        blend_s: 1.0,
        dwell_s: 0.0,
    }
}

/// 2 m square, north first. 1.0 m/s, not 0.5: at 1.5 m, 0.5 m/s is only 19 °/s, below the 25 °/s
/// the checks use.
fn square() -> Result<RigWorld, String> {
    textured_flight(legs(&[(2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 0.0)], 1.0))
}

/// r = 1.5 m at 0.8 m/s (centripetal 0.43 m/s², 2.5° of tilt), 2-s speed blends, 1-s hover first.
fn circle() -> Result<RigWorld, String> {
    textured_flight(Path::Circle {
        radius_m: 1.5,
        speed_m_s: 0.8,
        laps: 2.0,
        blend_s: 2.0,
    })
}

/// One lap of a 12 m square at 4 m/s and 1.5 m (153 °/s of flow on the legs), 2-s speed blends
/// (peak acceleration ≈ 3.8 m/s², a 21° tilt), 1-s hover first.
fn dash() -> Result<RigWorld, String> {
    textured_flight(Path::Legs {
        waypoints: vec![(12.0, 0.0), (12.0, 12.0), (0.0, 12.0), (0.0, 0.0)],
        cruise_m_s: 4.0,
        blend_s: 2.0,
        dwell_s: 0.0,
    })
}

/// `path` at 1.5 m, heading north, 1-s hover first, over the textured floor under the rig's light.
fn textured_flight(path: Path) -> Result<RigWorld, String> {
    Ok(RigWorld {
        trajectory: Trajectory::new(path, RIG_HEIGHT_M, 0.0, 1.0, Wobble::small())?,
        ground: GroundSpec::Textured(GroundConfig::default()),
        lighting: rig_light(),
    })
}

/// Out and back along both diagonals, 3 m each way.
fn diagonal() -> Result<RigWorld, String> {
    let d = 3.0 / 2f64.sqrt();
    textured_flight(legs(&[(d, d), (0.0, 0.0), (d, -d), (0.0, 0.0)], 1.2))
}
