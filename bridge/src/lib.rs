//! # totflow-bridge — the `totflow` MAVLink optical-flow peripheral
//!
//! The shell around [`totflow_core`]: a [`source`] of retina samples (the
//! built-in simulator, a replay file, a sensor board on a serial port or a
//! pty), the estimator and fusion of the core, the MAVLink [`component`]
//! (fixed-rate OPTICAL_FLOW / OPTICAL_FLOW_RAD / HEARTBEAT, commands) and the
//! [`link`]s it streams to. [`config`] turns the command line and TOML into a
//! validated [`config::RunConfig`]; [`run::run`] pumps everything.
//!
//! The component is sans-I/O (time and messages in, messages out); only
//! [`run`] reads the wall clock.

pub use totflow_core as core;

pub mod cli;
pub mod component;
pub mod config;
pub mod link;
pub mod run;
pub mod source;
