//! What `check` can run: the one-axis [`Scenario`]s and the rig (two-axis) checks ([`RigCheck`]),
//! one per [`RIG_SCENARIOS`] entry plus check-only variants of them (`hover-dark`).
//!
//! A variant changes only what the [`RigScenario`] API lets a caller change without touching the
//! scenario table: the light level (its flicker kept), through
//! [`RigSimulator::with_pose_source`] with the scenario's own world, config, ground and retinas.
//! `totflow-hil sim` does not know the variants; `check` does.

use std::sync::Arc;

use crate::rig::{PoseSource, RigError, RigSimulator, ground_seed};
use crate::scenario::{RIG_SCENARIOS, RigScenario, SCENARIOS, Scenario, SimOptions};

use super::CheckError;

/// A rig scenario as `check` runs it.
#[derive(Debug, Clone, Copy)]
pub struct RigCheck {
    /// Name on the command line and in the table.
    pub name: &'static str,
    /// The rig scenario flown (its default rig: one retina per mount yaw).
    pub rig: &'static RigScenario,
    /// Base irradiance replacing the scenario's, W·cm⁻² (its flicker kept); `None`: the scenario's.
    pub irradiance_w_cm2: Option<f64>,
}

/// Check-only variants: (name, rig scenario, irradiance W·cm⁻²).
///
/// `hover-dark`: the textured hover at 1e-6 W·cm⁻², the level at which the paper says the sensor no
/// longer delivers visual signals (§6; §4.2: "strongly deteriorated" at 6e-7) and the simulated
/// pixels' dark current: nothing should be measured.
const VARIANTS: &[(&str, &str, f64)] = &[("hover-dark", "hover", 1e-6)];

impl RigCheck {
    /// The scenario's default mount yaws, degrees.
    pub fn mount_yaws_deg(&self) -> &'static [f64] {
        self.rig.default_mount_yaws_deg
    }

    /// One retina with diagonal LMSs (`hex-*`): the bridge gets `--lms hex` when it has the option.
    pub fn is_hex(&self) -> bool {
        self.rig.name.starts_with("hex-")
    }

    /// The simulator of this check: the scenario's, with the light level replaced for a variant.
    pub fn simulator(&self, opts: &SimOptions) -> Result<RigSimulator, RigError> {
        let Some(level) = self.irradiance_w_cm2 else {
            return self.rig.simulator(opts, &[]);
        };
        let world = self.rig.world_with(opts)?;
        let cfg = self.rig.config(&world, opts);
        let ground = Arc::new(world.ground.build(ground_seed(opts.seed))?);
        let mut light = world.lighting;
        for k in &mut light.keyframes {
            k.1 = level;
        }
        RigSimulator::with_pose_source(
            cfg,
            ground,
            light,
            self.mount_yaws_deg(),
            PoseSource::Scripted(world.trajectory),
        )
    }
}

/// Every rig check, in listing order: the rig scenarios, each variant after its scenario's last
/// relative (`hover-dark` after `hover-blank`). A variant whose name the scenario table already
/// has is left out (the table's wins).
pub fn rig_checks() -> Vec<RigCheck> {
    let mut v: Vec<RigCheck> = RIG_SCENARIOS
        .iter()
        .map(|rig| RigCheck {
            name: rig.name,
            rig,
            irradiance_w_cm2: None,
        })
        .collect();
    for &(name, base, level) in VARIANTS {
        if v.iter().any(|c| c.name == name) {
            continue;
        }
        let Some(rig) = RigScenario::find(base) else {
            continue;
        };
        let at = v
            .iter()
            .rposition(|c| c.name.starts_with(base))
            .map_or(v.len(), |i| i + 1);
        v.insert(
            at,
            RigCheck {
                name,
                rig,
                irradiance_w_cm2: Some(level),
            },
        );
    }
    v
}

/// One scenario of a check run.
#[derive(Debug, Clone, Copy)]
pub enum CheckScenario {
    /// A single-retina scenario: the one-axis table.
    Axis(&'static Scenario),
    /// A rig scenario: the two-axis table.
    Rig(RigCheck),
}

impl CheckScenario {
    /// Its name.
    pub fn name(&self) -> &'static str {
        match self {
            CheckScenario::Axis(s) => s.name,
            CheckScenario::Rig(r) => r.name,
        }
    }

    /// Every scenario `check` knows (`--scenario all`): the one-axis ones, then the rig checks.
    pub fn all() -> Vec<CheckScenario> {
        SCENARIOS
            .iter()
            .map(CheckScenario::Axis)
            .chain(rig_checks().into_iter().map(CheckScenario::Rig))
            .collect()
    }

    /// The scenario called `name`.
    pub fn by_name(name: &str) -> Result<CheckScenario, CheckError> {
        if let Some(s) = SCENARIOS.iter().find(|s| s.name == name) {
            return Ok(CheckScenario::Axis(s));
        }
        if let Some(r) = rig_checks().into_iter().find(|r| r.name == name) {
            return Ok(CheckScenario::Rig(r));
        }
        let known: Vec<&str> = Self::all().iter().map(CheckScenario::name).collect();
        Err(CheckError::Usage(format!(
            "unknown scenario {name:?}: check knows {} (or all)",
            known.join(", ")
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_holds_every_scenario_once_and_the_dark_hover_after_the_blank_one() {
        let names: Vec<&str> = CheckScenario::all().iter().map(|s| s.name()).collect();
        for s in SCENARIOS {
            assert!(names.contains(&s.name));
        }
        for r in RIG_SCENARIOS {
            assert!(names.contains(&r.name));
        }
        let i = names.iter().position(|n| *n == "hover-dark").unwrap();
        assert_eq!(names[i - 1], "hover-blank");
        let mut sorted = names.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), names.len());
        assert!(CheckScenario::by_name("no-such").is_err());
        assert!(matches!(
            CheckScenario::by_name("square"),
            Ok(CheckScenario::Rig(_))
        ));
    }

    #[test]
    fn the_dark_variant_changes_only_the_light() {
        let opts = SimOptions {
            duration_s: Some(0.01),
            ..SimOptions::default()
        };
        let CheckScenario::Rig(dark) = CheckScenario::by_name("hover-dark").unwrap() else {
            panic!("hover-dark is a rig check");
        };
        let mut d = dark.simulator(&opts).unwrap();
        let mut h = RigScenario::by_name("hover")
            .unwrap()
            .simulator(&opts, &[])
            .unwrap();
        assert_eq!(d.mount_yaws_deg(), h.mount_yaws_deg());
        assert_eq!(d.lighting().flicker_depth, h.lighting().flicker_depth);
        let (a, b) = (d.next_instant().unwrap(), h.next_instant().unwrap());
        assert_eq!(a.truth.flow_rate_x, b.truth.flow_rate_x);
        assert_eq!(a.truth.irradiance_w_cm2, 1e-6);
        assert!(b.truth.irradiance_w_cm2 > 1e-4);
    }
}
