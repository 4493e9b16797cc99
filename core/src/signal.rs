//! The precision of the per-sample front end (band-pass, common mode, hysteresis).
//!
//! `f64` is the default and the reference. `f32` ([`crate::EstimatorConfig::single_precision`])
//! is for microcontrollers whose FPU is single-precision only (Cortex-M4F), where every `f64`
//! operation is a software routine of 20–100 instructions: measured under QEMU, 60 % of the f64
//! front end's instructions on a Cortex-M4F are in `__adddf3`/`__muldf3`
//! (`hil/firmware/README.md`). What follows
//! a threshold crossing (its sub-sample time, Δt, the OF) and the cross-correlation's exact sums
//! stay `f64` in both.

use core::ops::{Add, Div, Mul, Neg, Sub, SubAssign};

/// A floating-point type the front end can run in: `f32` or `f64`.
pub trait Signal:
    Copy
    + Default
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + SubAssign
    + Into<f64>
    + core::fmt::Debug
{
    /// 0.
    const ZERO: Self;
    /// −0 (the start of a sum, as `Iterator::sum` has it).
    const NEG_ZERO: Self;
    /// 1.
    const ONE: Self;
    /// Rounds an `f64` to this type.
    fn from_f64(x: f64) -> Self;
    /// Widens or keeps an `f32`.
    fn from_f32(x: f32) -> Self;
    /// |x|.
    fn abs(self) -> Self;
    /// Widens or keeps as an `f64`.
    fn to_f64(self) -> f64;
}

impl Signal for f64 {
    const ZERO: f64 = 0.0;
    const NEG_ZERO: f64 = -0.0;
    const ONE: f64 = 1.0;
    #[inline(always)]
    fn from_f64(x: f64) -> f64 {
        x
    }
    #[inline(always)]
    fn from_f32(x: f32) -> f64 {
        f64::from(x)
    }
    #[inline(always)]
    fn abs(self) -> f64 {
        libm::fabs(self)
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
}

impl Signal for f32 {
    const ZERO: f32 = 0.0;
    const NEG_ZERO: f32 = -0.0;
    const ONE: f32 = 1.0;
    #[inline(always)]
    fn from_f64(x: f64) -> f32 {
        x as f32
    }
    #[inline(always)]
    fn from_f32(x: f32) -> f32 {
        x
    }
    #[inline(always)]
    fn abs(self) -> f32 {
        libm::fabsf(self)
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
}
