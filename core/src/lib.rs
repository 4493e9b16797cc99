//! # totflow-core — the time-of-travel optical-flow estimator
//!
//! This crate turns the 12 pixel signals of an M²APix retina into signed
//! optical flow (OF), with the two *time-of-travel* methods of Vanhoutte et
//! al. 2017 (*Sensors* 17(3):571), and fuses the 10 local motion sensors
//! (LMSs) into one estimate.
//!
//! It is **sans-I/O** and `#![no_std]` (it uses `alloc`, once, at
//! construction): a [`Sample`] (timestamp + 12 normalised pixel values) goes
//! into [`Estimator::handle_sample`], [`Measurement`]s are pulled with
//! [`Estimator::poll_measurement`]; measurements go into [`Fusion::push`] and
//! an [`Estimate`] comes out of [`Fusion::estimate`] for a given time. Nothing
//! here reads a clock, a file or a port: time is data ([`TimeUs`]).
//!
//! Principal types:
//! - [`EstimatorConfig`]: every parameter, with the paper's values as defaults;
//! - [`Estimator`]: sample clock (rate lock, jitter, gaps), per-pixel
//!   [`bandpass`] filters, the [`line`](mod@line) canceller of aliased flicker, per-LMS [`threshold`]
//!   and [`xcorr`] detectors;
//! - [`xcorr::RunningXcorr`] (production, sliding exact sums, O(G) per sample)
//!   and [`xcorr::DirectXcorr`] (the paper's O(G·N) computation, kept as the
//!   reference for tests and benchmarks);
//! - [`Fusion`] / [`FusionConfig`] / [`Estimate`]: robust, precision-weighted
//!   fusion with an honest quality.
//!
//! Sign convention (spec `retina-and-algorithms.md`): positive OF means a
//! contrast is seen first by the lower-index pixel of a pair (`p0` before
//! `p1`), i.e. the image moves towards +x on the retina.
#![no_std]
#![forbid(unsafe_code)]
#![warn(missing_docs)]

extern crate alloc;
#[cfg(feature = "std")]
extern crate std;

pub mod bandpass;
pub mod clock;
pub mod config;
pub mod estimator;
pub mod fusion;
pub mod lattice;
pub mod line;
pub mod median;
pub mod rates;
pub mod retina;
pub mod rig;
pub mod signal;
pub mod slow;
pub mod threshold;
pub mod time;
pub mod wire;
pub mod xcorr;

pub use config::{
    ConfigError, EstimatorConfig, Interpolation, Method, ThresholdConfig, XcorrConfig,
};
pub use estimator::{Estimator, EstimatorStats, Measurement, MethodKind, Sample};
pub use fusion::{Estimate, Fusion, FusionConfig};
pub use rig::{BodyFlow, Mount};
pub use slow::{SlowConfig, SlowEstimate};
pub use time::TimeUs;
