//! # totflow-bridge — the `totflow` MAVLink optical-flow peripheral
//!
//! The shell around [`totflow_core`]: [`source`]s of retina samples (the built-in simulator, a
//! replay file, a sensor board on a serial port or a pty, over the reopenable [`port`]), the
//! estimator, fusion and mounting of the core, the MAVLink [`peripheral`] (fixed-rate
//! OPTICAL_FLOW / OPTICAL_FLOW_RAD / HEARTBEAT, commands, validated autopilot inputs; it encodes
//! every frame once) and the [`link`]s that write those bytes. [`config`] turns the command line
//! and TOML into a validated [`config::RunConfig`]; [`run::run`] pumps everything, with one
//! [`pacer`] per speed mode saying what time it is.
//!
//! The peripheral is sans-I/O (time, flow and messages in, frames out); only the pacers and the
//! wall-clock timing statistics read the clock.

pub use totflow_core as core;

/// Most retinas (sources) one bridge combines.
pub const MAX_RETINAS: usize = 8;

pub mod cli;
pub mod config;
pub mod fuzzing;
pub mod link;
pub mod machine;
pub mod pacer;
pub mod params;
pub mod peripheral;
pub mod port;
pub mod run;
pub mod signing;
pub mod source;
