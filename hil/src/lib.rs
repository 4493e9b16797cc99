//! # totflow-hil: the world outside the sensor
//!
//! A simulated M²APix retina (Vanhoutte et al. 2017, §2), the paper's experiments as named scenarios,
//! the replay file format, and the virtual sensor board's serial frame format.
//!
//! - [`scenario::Scenario`] / [`sim::Simulator`]: a streaming sample source (`next_sample()`, or
//!   iterate) of [`Sample`]s (the core's type, time in µs) with their [`sample::Truth`]. Time is simulated: nothing in the
//!   simulator reads a clock, the same seed gives the same samples on any machine.
//! - The model, module by module: [`optics`] (pixel directions, Gaussian acceptance integrated over a
//!   2-D [`scene`]), [`motion`] (OF profiles and flights, sign conventions derived there), [`lighting`]
//!   (levels, steps, bands, flicker), [`pixel`] (Michaelis–Menten adaptation, dark current, noise, ADC).
//! - Rig scenarios (several retinas on one vehicle, `spec/two-axis.md`): [`scenario::RigScenario`] /
//!   [`rig::RigSimulator`] yield per sampling instant one [`Sample`] per retina and the 2-D truth
//!   ([`rig::RigTruth`]: MAVLink body flow in rad/s, each retina's OF, the pose). The vehicle's
//!   [`pose::Pose`] comes from a scripted [`trajectory::Trajectory`] or from a [`pose::PoseTrack`] fed
//!   from outside (a SITL); [`render`] casts each pixel's ray onto the flat [`ground`] (photographs +
//!   1/f noise, pre-blurred Gaussian pyramids, 0.3–40 m) and gives the true flow.
//! - [`replay`]: replay v1 CSV files, writer and reader, over the row codec of
//!   [`totflow_core::wire::replay`] (`spec/files.md`).
//! - The sensor board's frame is [`totflow_core::wire::frame`] (shared with the bridge and firmware).
//!
//! Feature `harness` (default; the bridge turns it off and links only the simulator):
//! - `board`: the virtual sensor board that streams a scenario in real time over a serial port.
//! - `check`: `totflow-hil check`, the whole chain against the truth; `report`: the paper replica;
//!   `cli`: the `totflow-hil` command line; `soak`: `totflow-hil soak`, the bridge for half an hour
//!   with a board that leaves every minute and corrupts bytes (memory, rate, interval contiguity,
//!   reconnection, samples accounted for).
//!
//! Sign convention (fixed, `retina-and-algorithms.md`): positive OF = the image moves towards +x on the
//! retina, so p0 sees a contrast before p1.

#[cfg(feature = "harness")]
pub mod board;
#[cfg(feature = "harness")]
pub mod check;
#[cfg(feature = "harness")]
pub mod cli;
#[cfg(feature = "harness")]
pub mod fly;
pub mod ground;
pub mod lighting;
pub mod motion;
pub mod optics;
pub mod pixel;
pub mod pose;
pub mod render;
pub mod replay;
#[cfg(feature = "harness")]
pub mod report;
pub mod rig;
pub mod rng;
pub mod sample;
pub mod scenario;
pub mod scene;
pub mod sim;
#[cfg(feature = "harness")]
pub mod soak;
pub mod trajectory;

pub use pose::{Pose, PoseTrack};
pub use rig::{RigError, RigSample, RigSimulator, RigStep, RigTruth};
pub use sample::{N_PIXELS, Sample, Truth};
pub use scenario::{RIG_SCENARIOS, RigScenario, SCENARIOS, Scenario, SimOptions};
pub use sim::{SimSample, Simulator};
