//! # totflow-firmware — the estimator on the sensor board's microcontroller
//!
//! The same [`app`] runs in two places:
//! - on a Cortex-M (`thumbv7em-none-eabihf`: QEMU's `mps2-an386`, a Cortex-M4F, and `mps2-an500`,
//!   a Cortex-M7), where the binary reads its input over semihosting, counts its cost with
//!   SysTick under QEMU's `-icount` and prints both;
//! - on the host, where [`host`] writes the inputs from the simulator, runs the same [`app`] as
//!   the reference, builds the firmware, runs it under QEMU and compares.
//!
//! See `hil/firmware/README.md` for the commands, the input format and the measured counts.
#![no_std]
#![warn(missing_docs)]

extern crate alloc;
#[cfg(not(target_os = "none"))]
extern crate std;

pub mod app;
#[cfg(not(target_os = "none"))]
pub mod host;
