//! # totflow-hil: the world outside the sensor
//!
//! A simulated M²APix retina (Vanhoutte et al. 2017, §2), the paper's experiments as named scenarios,
//! the replay file format, and the virtual sensor board's serial frame format.
//!
//! - [`scenario::Scenario`] / [`sim::Simulator`]: a streaming sample source (`next_sample()`, or
//!   iterate) of [`sample::Sample`]s with their [`sample::Truth`]. Time is simulated: nothing in the
//!   simulator reads a clock, the same seed gives the same samples on any machine.
//! - The model, module by module: [`optics`] (pixel directions, Gaussian acceptance integrated over a
//!   2-D [`scene`]), [`motion`] (OF profiles and flights, sign conventions derived there), [`lighting`]
//!   (levels, steps, bands, flicker), [`pixel`] (Michaelis–Menten adaptation, dark current, noise, ADC).
//! - [`replay`]: replay v1 CSV writer and reader (`spec/files.md`).
//! - [`frame`]: the sensor board's binary frame, encoder and resynchronising decoder.
//! - [`board`]: the virtual sensor board that streams a scenario in real time over a serial port.
//! - [`check`]: `totflow-hil check`, the whole chain against the truth.
//!
//! Sign convention (fixed, `retina-and-algorithms.md`): positive OF = the image moves towards +x on the
//! retina, so p0 sees a contrast before p1.

pub mod board;
pub mod check;
pub mod cli;
pub mod frame;
pub mod lighting;
pub mod motion;
pub mod optics;
pub mod pixel;
pub mod replay;
pub mod report;
pub mod rng;
pub mod sample;
pub mod scenario;
pub mod scene;
pub mod sim;

pub use sample::{N_PIXELS, Sample, Truth};
pub use scenario::{SCENARIOS, Scenario, SimOptions};
pub use sim::{SimSample, Simulator};
