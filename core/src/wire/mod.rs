//! Wire formats shared by the sensor board, the bridge and the harness.
//!
//! - [`frame`]: the sensor board's serial frame (42 bytes per sample) — encoder, CRC and a
//!   resynchronising decoder with a fixed-size buffer. No allocation: a sensor MCU can encode
//!   frames with exactly this code.
//! - [`replay`]: one row of a replay v1 file (`files.md`) — parse one line into a [`Sample`],
//!   format one sample as a line. Pure functions of text: opening, reading and numbering lines
//!   stays with the callers (bridge, hil).
//!
//! Both speak the core's one sample type, [`Sample`] (time in µs).
//!
//! [`Sample`]: crate::Sample

pub mod frame;
pub mod replay;
