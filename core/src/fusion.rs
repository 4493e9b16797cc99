//! Fusion of the 10 LMSs (and of both methods in hybrid mode) into one
//! estimate per output period.
//!
//! [`Fusion::push`] takes every measurement; [`Fusion::estimate`] at time
//! `now` looks at those of the last [`FusionConfig::window_s`] and computes:
//! 1. weights from each method's precision, `w = 1/σ²` (paper Table 1: σ = 16
//!    °/s for cross-correlation, 43 °/s for thresholding in flight), times the
//!    thresholding score (slope ratio) for thresholding;
//! 2. the weighted median `m` and the weighted median absolute deviation;
//!    robust scale `s = max(1.4826·MAD, min_scale_dps, rel_min_scale·|m|)`;
//! 3. inliers `|x − m| ≤ k·s` (k = 3); the estimate is their weighted mean
//!    (one pass: an iterated re-centring on small sets jumps between
//!    neighbours and breaks the monotonicity of the quality);
//! 4. **quality** (0–255) = 255 · `c` · `a`, with a count factor
//!    `c = n_eff / (n_eff + n_half)` (`n_eff` = inlier weight in units of the
//!    most precise method's weight) and an agreement factor
//!    `a = inlier weight fraction / (1 + (s / max(|m|, 10 °/s) / cv_ref)²)`
//!    (`cv_ref` = 0.1, the paper's precision mark). It falls when measurements
//!    are few, when they disagree (larger relative spread) and when many are
//!    rejected. A valid estimate never has quality 0 (PX4 ignores 0).
//!
//! With the gyro ([`Fusion::push_with_rotation`], [`Fusion::estimate_with_rotation`]) every
//! measurement's value counts as its value minus the rotational OF of the moment it describes
//! plus the present one: the flow a rotation makes is the body rates, known now, so the
//! estimate's rotation is current and only its translation is the measurements' (late) one; and
//! a wobble no longer spreads the window's measurements.
//!
//! A new estimate needs inliers from at least `min_lms` (2) LMSs (else the
//! window counts as empty) and a quality of at least `min_quality` (20; else
//! the estimate is invalid and the held one is dropped). With no measurement
//! in the window the last estimate is held and ages: its
//! quality falls linearly from its last value to 0 at `max_age_s` after the
//! newest measurement it used, and after that the estimate is invalid
//! (quality 0) — if it was confirmed: an estimate more than 30 % off the one
//! before it, or a cross-correlation one with none before it, is not held
//! until new measurements agree with it (`jump_rel`; a wrong match's value
//! after a gap no longer lingers); one that jumps from a recent estimate is not even sent
//! (quality 0) until then (`jump_withhold`), or until it has lasted `jump_confirm_s` (off by
//! default); and one more than 30 % off the estimate 0.05–0.1 s before it (a flow sliding fast
//! when its measurements stopped) is not held either (`hold_steady_s`). For a second after a
//! light change ([`Fusion::light_changed`]) the flow sent before it stands in for the second
//! LMS and for the confirmation (`light_recall_s`): light does not move the vehicle; and a
//! jump then must last 0.1 s before it is sent (`light_jump_confirm_s`). A jump to what the
//! estimate had been rejecting while a flow stood (a rival: a shadow's edge crossing a few LMSs
//! at a time) must last 0.2 s unless 4 LMSs agree with it (`rival_confirm_s`; meanwhile the flow
//! sent before it is held, as an empty window holds it); for a second after the estimator's
//! energy-transient test fired (a shadow's edge, [`Fusion::energy_transient`]) any jump must
//! last 0.05 s (`transient_jump_confirm_s`); and the latency
//! compensation's trend is applied only when the estimates of its window follow it (not across
//! a jump). Time is passed in; nothing here reads a clock.

use alloc::collections::VecDeque;
use alloc::vec::Vec;

use crate::config::ConfigError;
use crate::estimator::{Measurement, MethodKind};
use crate::time::TimeUs;

/// Fusion parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FusionConfig {
    /// Measurements older than this (relative to `now`) are not used, s. \[D\] 0.04 s.
    pub window_s: f64,
    /// Age after which a held estimate is invalid, s. \[D\] 0.25 s (ArduPilot
    /// zeroes flow after 0.5 s without messages; we give up earlier).
    pub max_age_s: f64,
    /// σ of one thresholding measurement, °/s. \[P\] Table 1: 43 °/s at 1 kHz in flight.
    pub threshold_sigma_dps: f64,
    /// σ of one cross-correlation measurement, °/s. \[P\] Table 1: 16 °/s at 500 Hz.
    pub xcorr_sigma_dps: f64,
    /// Rejection threshold in robust σ. \[D\] 3.
    pub reject_k: f64,
    /// Absolute floor of the robust scale, °/s. \[D\] 1 °/s.
    pub min_scale_dps: f64,
    /// Relative floor of the robust scale. \[D\] 0.02.
    pub rel_min_scale: f64,
    /// Effective measurement count at which the count factor is ½. \[D\] 2.
    pub n_half: f64,
    /// Relative spread at which the agreement factor is ½. \[P\] CV = 0.1 (§4.2).
    pub cv_ref: f64,
    /// Most measurements kept. \[D\] 8192 (0.8 s of 10 LMSs at 1 kHz).
    pub capacity: usize,
    /// Distinct LMSs the inliers must come from for a new estimate. \[D\] 2.
    pub min_lms: usize,
    /// Lowest quality of a new estimate; below it the estimate is invalid
    /// and the held one is dropped. \[D\] 20 (≈ 8 %):
    /// ArduPilot fuses any quality > 0 and PX4's `EKF2_OF_QMIN` defaults to
    /// 1, so an estimate the fusion itself rates as nearly worthless must not
    /// reach them as valid. 0 disables the gate.
    pub min_quality: u8,
    /// Latency compensation: extrapolate the fused value from the moment its measurements
    /// describe ([`Measurement::described`]) towards the present along the trend of the recent
    /// measurements, by [`FusionConfig::extrapolation_gain`] of the way, when the estimate's
    /// quality is at least [`FusionConfig::lag_min_quality`]; [`Estimate::lag_dps`] says how
    /// much. \[D\] on. Measured by `check --scenario all` (off → on: half the lag over a 0.3 s
    /// trend, quality ≥ 200; seed 1): `dash` (two retinas at 153 °/s) latency at |flow| ≥
    /// 100 °/s 55/51 → 31/28 ms (x/y; the target is 40 ms; seeds 2–4: 37/29, 33/32,
    /// 45/35 ms), `paper-flight` σ 12.0 → 10.8 °/s, `paper-steps` CV 0.001 → 0.009, `accel`
    /// latency 109 → 74 ms and σ 8.6 → 14.7 °/s, `reverse` σ 2.4 → 5.2 °/s, `shadow-sweep`
    /// wrong 2.1 → 2.4 %, the rest within 0.5 point (the same PASS/FAIL set). The whole lag
    /// (gain 1, as first tried over 0.15 s) cut it further (dash 7/0 ms) but the correlation
    /// window smooths what it measures, and what it smoothed cannot be extrapolated back:
    /// `paper-flight` σ 12.5, `accel` 20.4 °/s, `light-step` CV 0.073, `reverse` and `square`
    /// failing. With the gyro's rotation swapped into the measurements
    /// ([`Fusion::push_with_rotation`]) the trend is the translation's. Off, the estimate is
    /// the plain weighted mean (its translation lags by the correlation window and delay,
    /// ≈ 0.1–0.15 s).
    pub lag_compensation: bool,
    /// Measurements (by arrival) the trend is fitted over, s, at most 256 of them (thinned
    /// evenly: `check`'s figures within 0.3 point of all of them, 4.8× fewer fusion
    /// instructions on a Cortex-M7, `hil/firmware/README.md`). \[D\] 0.3 s (0.15 s: `dash`
    /// 28/18 ms but `paper-flight` σ 12.8 °/s and `circle` valid 97.4 % at gain 0.5 without
    /// the quality floor; 0.4 s at 0.35: 38/31 ms, `circle` 93.6 %).
    pub trend_window_s: f64,
    /// Longest extrapolation, s. \[D\] 0.3 s (the centre of a window at the 10 °/s grid end).
    pub max_extrapolation_s: f64,
    /// Largest trend used, °/s². \[D\] 2000 °/s² (the paper's flights stay below 260 °/s²; a
    /// step's transition must not throw the estimate further than that; 500 changed
    /// `check`'s figures by ≤ 0.5 point at gain 0.5).
    pub max_slope_dps2: f64,
    /// Fraction of the lag that is extrapolated. \[D\] 0.5 (measured over a 0.3 s trend with the
    /// quality floor: 0.35 left `dash` at 36/34 ms with `accel` σ 12.3 and `reverse` 4.0 °/s;
    /// 0.65 reached 26/24 ms but `accel` (CV 0.112 on `OPTICAL_FLOW_RAD`, limit 0.10) and
    /// `square` failed).
    pub extrapolation_gain: f64,
    /// Lowest quality of an estimate that is extrapolated ([`FusionConfig::lag_compensation`]);
    /// one below it is sent as measured. \[D\] 200 (measured at gain 0.35 over 0.3 s, `check
    /// --scenario all`, 0 → 200: `dash` 31/31 → 37/33 ms, `circle` valid 95.6 → 99.4 %,
    /// `shadow-sweep` wrong 2.5 → 2.1 %, `reverse` CV 0.056 → 0.040, `paper-flight` σ 10.6 →
    /// 11.0 °/s; 100 and 150 lay between).
    pub lag_min_quality: u8,
    /// An estimate more than this fraction (of max(|OF|, 10 °/s)) away from the one before it
    /// (of at most `max_age_s` ago), or a cross-correlation one with none before it (also after
    /// the `min_quality` gate dropped the held one), is unconfirmed: it is not held —
    /// once its measurements leave the window the output is invalid until fresh ones come —
    /// while one that agrees with its predecessor is held as before. A wrong match's value
    /// after a gap or a jump no longer lingers for `max_age_s` with a decaying quality.
    /// \[D\] 0.3 (the `check` criterion of a wrong message; measured on `check --scenario all`:
    /// 0.15 cost `flicker-pwm-10` 0.9 points of valid share, the rest within 0.3; 0.5 gave
    /// back `light-step`'s wrong 0.1 → 0.4 % and CV 0.028 → 0.034). 0 disables it.
    pub jump_rel: f64,
    /// A fresh estimate that jumps ([`FusionConfig::jump_rel`]) from a recent one (or a
    /// cross-correlation one right after the `min_quality` gate dropped the held one) is sent
    /// invalid (quality 0) until new measurements confirm it — agree with it, or with the last
    /// estimate sent — instead of being sent with its quality while its measurements are in the
    /// window: a burst of chance matches after a light step (measured with `flicker_ratio` 0.3:
    /// 910 °/s while the ground moved at 50 °/s, quality 51) otherwise reaches the autopilot. A
    /// true step in the flow waits for the next new measurements (one message with continuous
    /// cross-correlation; thresholding refreshes at 30–40 Hz). \[D\] true.
    pub jump_withhold: bool,
    /// How long a jump ([`FusionConfig::jump_rel`]) must be agreed with before it is confirmed,
    /// s: estimates on new measurements that agree with the jumped one stay unconfirmed (and
    /// withheld, [`FusionConfig::jump_withhold`]) until this long after the jump, unless they
    /// come back to the last estimate sent. 0: the first agreeing estimate confirms it.
    pub jump_confirm_s: f64,
    /// An estimate is held only if it agrees ([`FusionConfig::jump_rel`]) with the one of
    /// between this and twice this long before it, s: a flow that was sliding fast when its
    /// measurements stopped is not held at its last value. With the latency compensation on,
    /// also only while the translation's fitted trend (its slope, the rotation swapped for the
    /// gyro's) would not carry the flow beyond `jump_rel` of its value over the hold
    /// (`max_age_s`): a deceleration is not held either. Measured (`check`, seeds 1–4, before
    /// → after that second test): `paper-flight` σ 11.2, 12.3, 12.4, 12.3 → 9.8, 10.0, 9.8,
    /// 9.6 °/s, wrong messages 4.9–5.2 → 3.4–4.2 %, valid 95.2–95.9 → 93.7–94.6 %. 0: off.
    pub hold_steady_s: f64,
    /// For this long after a light change ([`Fusion::light_changed`]: the estimator's
    /// light-change gate), s, an estimate on the inliers of one LMS alone (fewer than
    /// `min_lms`; its quality as for one measurement: ≤ 85) is taken, and a cross-correlation
    /// one after a gap is no jump, when it agrees (`jump_rel`) with the last estimate sent
    /// valid within that time. A light step does not move the vehicle: the flow sent just before it
    /// confirms the first measurement after it, as a second LMS would. Only a light change
    /// opens this: after a gap in flight the flow has moved on (measured on `paper-flight`
    /// with no such condition, 6 of its 7 extra valid messages were > 30 % off). Measured
    /// (`check --scenario all --seed N`, N = 1…4, 0 → 1 s): the worst recovery after a light
    /// step `light-step` 0.54/0.48/0.55/0.60 → 0.50/0.47/0.55/0.57 s, `light-steps-50`
    /// 0.63/0.55/0.55/0.75 → 0.55/0.54/0.55/0.74 s, `light-steps-200` 0.46/0.47/0.67/0.56 →
    /// 0.43/0.47/0.48/0.53 s; the light-step scenarios' valid share +0.0…+0.9 points; the other
    /// scenarios' rows the same but `flicker-100`'s σ at seeds 3–4 (±0.1 °/s). \[D\] 1 s. 0: off.
    pub light_recall_s: f64,
    /// For [`FusionConfig::light_recall_s`] after a light change, a jump
    /// ([`FusionConfig::jump_rel`]) must last at least this long before it is sent valid, s
    /// (as [`FusionConfig::jump_confirm_s`], which applies when it is longer): the light moved
    /// nothing, and a flow that jumps right after it is more often a chance match on the
    /// adaptation's transient. The estimator tells of an instant step too small for its gate
    /// to hold ([`crate::estimator::LIGHT_STEP_TELL_LN`]). Measured (`check --scenario all
    /// --seed N`, N = 1…4, 0 → 0.1 s): `light-steps-50` seed 4 CV 0.081 → 0.024 (a −1-decade
    /// step's chance match at −25 °/s on two LMSs had been sent at −43…−50 °/s, quality 207),
    /// `light-step` seed 1 wrong 0.3 → 0.0 %; `paper-flight` valid 92.8 → 92.3 % at seed 2;
    /// every other row the same but `paper-sine`'s σ (−0.4…+0.1 °/s). \[D\] 0.1. 0: off (and
    /// off with `light_recall_s` 0).
    pub light_jump_confirm_s: f64,
    /// A jump ([`FusionConfig::jump_rel`]) to a rival must last at least this long before it
    /// is sent valid, s (as [`FusionConfig::jump_confirm_s`], which applies when it is
    /// longer). A rival is a cluster of measurements, at least [`RIVAL_SHARE`] of a window's
    /// weight, that the estimate rejected while it agreed with a flow sent for
    /// [`RIVAL_ESTABLISHED_S`] without a jump or a gap, within `max_age_s` before the jump.
    /// Inliers from [`RIVAL_BROAD_LMS`] LMSs confirm it at once: a whole image that changes its
    /// motion is measured by most LMSs together, a shadow's edge crossing the retina by one to
    /// three at a time. Measured (`check --scenario all --seed N`, N = 1…4, with the trend's
    /// consistency test, `Fusion::trend_followed`; README "Fusion and quality"): `shadow-sweep`
    /// CV 0.116/0.105/0.016/0.132 → 0.010/0.019/0.016/0.107, wrong 0.6/0.5/0.0/1.5 →
    /// 0.0/0.1/0.0/0.7 %, valid −0.5…0 points; `reverse` σ 5.2/5.2/5.4/3.7 →
    /// 2.6/5.1/3.4/3.7 °/s. While such a jump is withheld, the last estimate sent is held
    /// (`Fusion::held_sent`: quality falling to 0 at `max_age_s` after its newest
    /// measurement) instead of nothing: `shadow-sweep` valid 95.3/93.5/95.1/94.5 →
    /// 96.5/93.9/95.1/95.3 %, wrong and CV unchanged. \[D\] 0.2. 0: off.
    pub rival_confirm_s: f64,
    /// For [`TRANSIENT_RECENT_S`] after the estimator's energy-transient test fired
    /// ([`Fusion::energy_transient`]: an edge of light far stronger than the texture, a
    /// shadow's, crossing the retina), a jump ([`FusionConfig::jump_rel`]) must last at least
    /// this long before it is sent valid, s (as [`FusionConfig::jump_confirm_s`], which
    /// applies when it is longer). A jump then is more often the edge's speed than the
    /// ground's, and after a gap of more than `max_age_s` no flow stands to be rivalled
    /// ([`FusionConfig::rival_confirm_s`]). Measured (`check --scenario all --seed N`, N =
    /// 1…4, 0 → 0.05 s; README "Fusion and quality"): `shadow-sweep` CV
    /// 0.010/0.019/0.016/0.107 → 0.010/0.009/0.012/0.070, valid −0.0…−0.5 points;
    /// `paper-flight` σ 8.9/9.1/9.1/9.1 → 8.9/8.6/8.8/8.7 °/s, valid −0.3…−0.4 points.
    /// \[D\] 0.05. 0: off.
    pub transient_jump_confirm_s: f64,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            window_s: 0.04,
            max_age_s: 0.25,
            threshold_sigma_dps: 43.0,
            xcorr_sigma_dps: 16.0,
            reject_k: 3.0,
            min_scale_dps: 1.0,
            rel_min_scale: 0.02,
            n_half: 2.0,
            cv_ref: 0.1,
            capacity: 8192,
            min_lms: 2,
            min_quality: 20,
            lag_compensation: true,
            trend_window_s: 0.3,
            max_extrapolation_s: 0.3,
            max_slope_dps2: 2000.0,
            extrapolation_gain: 0.5,
            lag_min_quality: 200,
            jump_rel: 0.3,
            jump_withhold: true,
            jump_confirm_s: 0.0,
            hold_steady_s: 0.05,
            light_recall_s: 1.0,
            light_jump_confirm_s: 0.1,
            rival_confirm_s: 0.2,
            transient_jump_confirm_s: 0.05,
        }
    }
}

impl FusionConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field, value: f64, why| Err(ConfigError::Invalid { field, value, why });
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.window_s) || self.window_s > 10.0 {
            return bad("fusion.window_s", self.window_s, "0 < window ≤ 10 s");
        }
        if !pos(self.max_age_s) || self.max_age_s > 60.0 {
            return bad("fusion.max_age_s", self.max_age_s, "0 < max age ≤ 60 s");
        }
        if !pos(self.threshold_sigma_dps) {
            return bad(
                "fusion.threshold_sigma_dps",
                self.threshold_sigma_dps,
                "> 0",
            );
        }
        if !pos(self.xcorr_sigma_dps) {
            return bad("fusion.xcorr_sigma_dps", self.xcorr_sigma_dps, "> 0");
        }
        if !pos(self.reject_k) {
            return bad("fusion.reject_k", self.reject_k, "> 0");
        }
        if !pos(self.min_scale_dps) {
            return bad("fusion.min_scale_dps", self.min_scale_dps, "> 0");
        }
        if !(self.rel_min_scale.is_finite() && self.rel_min_scale >= 0.0) {
            return bad("fusion.rel_min_scale", self.rel_min_scale, "≥ 0");
        }
        if !pos(self.n_half) {
            return bad("fusion.n_half", self.n_half, "> 0");
        }
        if !pos(self.cv_ref) {
            return bad("fusion.cv_ref", self.cv_ref, "> 0");
        }
        if !pos(self.trend_window_s) || self.trend_window_s > 10.0 {
            return bad(
                "fusion.trend_window_s",
                self.trend_window_s,
                "0 < window ≤ 10 s",
            );
        }
        if !(self.max_extrapolation_s.is_finite()
            && (0.0..=2.0).contains(&self.max_extrapolation_s))
        {
            return bad(
                "fusion.max_extrapolation_s",
                self.max_extrapolation_s,
                "0…2 s",
            );
        }
        if !(self.max_slope_dps2.is_finite() && self.max_slope_dps2 >= 0.0) {
            return bad("fusion.max_slope_dps2", self.max_slope_dps2, "≥ 0");
        }
        if !(1..=1 << 20).contains(&self.capacity) {
            return bad("fusion.capacity", self.capacity as f64, "1..=1048576");
        }
        if !(self.jump_rel.is_finite() && self.jump_rel >= 0.0) {
            return bad("fusion.jump_rel", self.jump_rel, "≥ 0 (0 = off)");
        }
        if !(self.extrapolation_gain.is_finite() && self.extrapolation_gain >= 0.0) {
            return bad("fusion.extrapolation_gain", self.extrapolation_gain, "≥ 0");
        }
        if !(self.jump_confirm_s.is_finite() && (0.0..=1.0).contains(&self.jump_confirm_s)) {
            return bad("fusion.jump_confirm_s", self.jump_confirm_s, "0 … 1 s");
        }
        if !(self.hold_steady_s.is_finite() && (0.0..=1.0).contains(&self.hold_steady_s)) {
            return bad("fusion.hold_steady_s", self.hold_steady_s, "0 … 1 s");
        }
        if !(self.light_recall_s.is_finite() && (0.0..=5.0).contains(&self.light_recall_s)) {
            return bad("fusion.light_recall_s", self.light_recall_s, "0 … 5 s");
        }
        if !(self.rival_confirm_s.is_finite() && (0.0..=1.0).contains(&self.rival_confirm_s)) {
            return bad("fusion.rival_confirm_s", self.rival_confirm_s, "0 … 1 s");
        }
        if !(self.transient_jump_confirm_s.is_finite()
            && (0.0..=1.0).contains(&self.transient_jump_confirm_s))
        {
            return bad(
                "fusion.transient_jump_confirm_s",
                self.transient_jump_confirm_s,
                "0 … 1 s",
            );
        }
        if !(self.light_jump_confirm_s.is_finite()
            && (0.0..=1.0).contains(&self.light_jump_confirm_s))
        {
            return bad(
                "fusion.light_jump_confirm_s",
                self.light_jump_confirm_s,
                "0 … 1 s",
            );
        }
        Ok(())
    }
}

/// One fused optical-flow estimate.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Estimate {
    /// The time it was asked for.
    pub t: TimeUs,
    /// Fused signed OF, °/s (held value when aged; 0 before any measurement).
    pub of_dps: f32,
    /// 0 (invalid) … 255 (many agreeing measurements).
    pub quality: u8,
    /// Measurements used (inliers).
    pub n_used: u32,
    /// Measurements in the window (inliers and rejected).
    pub n_total: u32,
    /// Robust spread of the window's measurements (1.4826·MAD), °/s.
    pub spread_dps: f32,
    /// Time since the newest measurement used, s.
    pub age_s: f32,
    /// Whether autopilots may use it (quality > 0).
    pub valid: bool,
    /// The moment its measurements describe: the inliers' weighted mean of
    /// [`Measurement::described`] (a held estimate keeps its own; 0 when invalid).
    pub described: TimeUs,
    /// The latency compensation's extrapolation included in `of_dps`, °/s
    /// ([`FusionConfig::lag_compensation`]; 0 when none).
    pub lag_dps: f32,
    /// The moment whose body rotation `of_dps` carries: when it was fused, its measurements'
    /// rotations swapped for the rotation then ([`Fusion::estimate_with_rotation`]). A held
    /// estimate keeps it, so the rotation since is what brings it to the present — not the
    /// rotation since [`Estimate::described`], up to a window earlier.
    pub rotation_at: TimeUs,
}

impl Estimate {
    /// The value its measurements gave at [`Estimate::described`]: `of_dps` without the
    /// latency compensation's extrapolation. What is compared with other measurements of that
    /// moment (the slow method's, the speed bands), while `of_dps` is what is sent.
    pub fn measured_dps(&self) -> f32 {
        self.of_dps - self.lag_dps
    }

    /// No estimate at `now` from a window of `n_total` measurements with spread `spread_dps`
    /// (withheld, or below the quality gate).
    fn invalid(now: TimeUs, n_total: u32, spread_dps: f64) -> Estimate {
        Estimate {
            t: now,
            n_total,
            spread_dps: spread_dps as f32,
            ..Default::default()
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Entry {
    t: TimeUs,
    /// The moment it describes, s relative to `t` (≤ 0).
    back_s: f64,
    of: f64,
    w: f64,
    lms: u8,
    /// The rotational OF the gyro gave at the moment it describes, °/s (NaN: unknown).
    rot: f64,
    /// Cross-correlation (else thresholding).
    xcorr: bool,
}

/// The fusion (see the module docs).
pub struct Fusion {
    cfg: FusionConfig,
    buf: VecDeque<Entry>,
    scratch: Vec<(f64, f64)>,
    dev: Vec<(f64, f64)>,
    /// The trend fit's thinned measurements: (time relative to now s, value, weight).
    trend_pts: Vec<(f64, f64, f64)>,
    last: Option<(Estimate, TimeUs)>,
    /// Whether the held estimate agreed with the one before it ([`FusionConfig::jump_rel`]).
    confirmed: bool,
    /// The last estimate jumped from a recent one and is withheld until confirmed
    /// ([`FusionConfig::jump_withhold`]).
    withheld: bool,
    /// The last estimate sent valid and its newest measurement: a return to it after a
    /// withheld burst is no jump, and it is held while a jump to a rival is withheld
    /// ([`FusionConfig::rival_confirm_s`]).
    sent: Option<(Estimate, TimeUs)>,
    /// When the `min_quality` gate last dropped the held estimate: a cross-correlation estimate
    /// right after it counts as a jump too.
    gated_at: Option<TimeUs>,
    /// When the unconfirmed jump the last estimate belongs to began
    /// ([`FusionConfig::jump_confirm_s`]).
    jump_at: Option<TimeUs>,
    /// Whether that jump went to a rival ([`FusionConfig::rival_confirm_s`]).
    jump_rival: bool,
    /// The last rival seen (its weighted median value, when).
    rival: Option<(f64, TimeUs)>,
    /// The estimates of the last `trend_window_s` (the moment each describes, its translation:
    /// its value less the rotation of when it was made, °/s): the latency compensation's trend
    /// is applied only when they follow it ([`TREND_EST_CAP`] at most).
    recent_est: VecDeque<(TimeUs, f64)>,
    /// Since when the flow sent has been sent without a jump or a gap of `max_age_s`.
    sent_since: Option<TimeUs>,
    /// Estimates of between [`FusionConfig::hold_steady_s`] and twice that ago (`anchor`) and
    /// of less than that (`anchor_next`, which becomes `anchor` once it is old enough), and
    /// whether the last estimate agreed with `anchor`.
    anchor: Option<(TimeUs, f64)>,
    anchor_next: Option<(TimeUs, f64)>,
    steady: bool,
    /// When the light last changed ([`Fusion::light_changed`]).
    light_at: Option<TimeUs>,
    /// When the estimator last saw an energy transient ([`Fusion::energy_transient`]).
    transient_at: Option<TimeUs>,
    /// The trend of the last estimate, °/s² (the centre of the next trend fit's inlier band).
    slope: f64,
    w_ref: f64,
    dropped: u64,
}

/// How long after an energy transient a jump must last
/// [`FusionConfig::transient_jump_confirm_s`], s (as long as the light recall after a light
/// change, [`FusionConfig::light_recall_s`]'s default).
pub const TRANSIENT_RECENT_S: f64 = 1.0;

/// Smallest share of a window's measurement weight the estimate rejects that is a rival
/// ([`FusionConfig::rival_confirm_s`]).
pub const RIVAL_SHARE: f64 = 0.2;

/// Inliers from at least this many LMSs confirm a jump to a rival at once.
pub const RIVAL_BROAD_LMS: usize = 4;

/// Most estimates kept for the trend's consistency test ([`Fusion::trend_followed`]): 0.3 s of
/// them at 200 Hz.
const TREND_EST_CAP: usize = 64;

/// How long the flow must have been sent without a jump or a gap for what an estimate rejects
/// to be a rival, s.
pub const RIVAL_ESTABLISHED_S: f64 = 0.5;

/// Most measurements the latency compensation's trend is fitted over
/// ([`FusionConfig::trend_window_s`]); a fuller window is thinned evenly.
const TREND_MAX_POINTS: usize = 256;

/// Weighted (lower) median of `v`, sorting it in place by value.
fn weighted_median(v: &mut [(f64, f64)]) -> f64 {
    v.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = v.iter().map(|e| e.1).sum();
    // A relative tolerance makes exact ties (cumulative weight = half) stable
    // against rounding, e.g. when the same measurements appear twice.
    let half = 0.5 * total * (1.0 - 1e-9);
    let mut acc = 0.0;
    for &(x, w) in v.iter() {
        acc += w;
        if acc >= half {
            return x;
        }
    }
    v.last().map_or(0.0, |e| e.0)
}

impl Fusion {
    /// A fusion with a validated configuration.
    pub fn new(cfg: FusionConfig) -> Result<Fusion, ConfigError> {
        cfg.validate()?;
        let s_best = cfg.xcorr_sigma_dps.min(cfg.threshold_sigma_dps);
        let w_ref = 1.0 / (s_best * s_best);
        Ok(Fusion {
            buf: VecDeque::with_capacity(cfg.capacity),
            scratch: Vec::with_capacity(cfg.capacity),
            dev: Vec::with_capacity(cfg.capacity),
            trend_pts: Vec::with_capacity(TREND_MAX_POINTS),
            last: None,
            confirmed: false,
            withheld: false,
            sent: None,
            gated_at: None,
            jump_at: None,
            jump_rival: false,
            rival: None,
            sent_since: None,
            recent_est: VecDeque::with_capacity(TREND_EST_CAP),
            anchor: None,
            anchor_next: None,
            steady: true,
            light_at: None,
            transient_at: None,
            slope: 0.0,
            w_ref,
            dropped: 0,
            cfg,
        })
    }

    /// Changes the lowest quality an estimate is valid with ([`FusionConfig::min_quality`]) from
    /// the next estimate on.
    pub fn set_min_quality(&mut self, q: u8) {
        self.cfg.min_quality = q;
    }

    /// Tells the fusion that the light changed at `t` (the estimator's light-change gate,
    /// [`crate::Estimator::poll_light_change`]; [`FusionConfig::light_recall_s`]). Calling it
    /// again with the same time changes nothing.
    pub fn light_changed(&mut self, t: TimeUs) {
        self.light_at = Some(self.light_at.map_or(t, |l| l.max(t)));
    }

    /// Tells the fusion that the estimator's energy-transient test fired at `t`
    /// ([`crate::Estimator::poll_energy_transient`]; [`FusionConfig::transient_jump_confirm_s`]).
    /// Calling it again with the same time changes nothing.
    pub fn energy_transient(&mut self, t: TimeUs) {
        self.transient_at = Some(self.transient_at.map_or(t, |l| l.max(t)));
    }

    /// Measurements dropped because the buffer was full.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Adds one measurement (non-finite values are ignored).
    pub fn push(&mut self, m: &Measurement) {
        self.push_with_rotation(m, f64::NAN);
    }

    /// Adds one measurement with the rotational OF along the retina's rows, °/s, that the gyro
    /// gave at the moment it describes ([`Measurement::described`]; NaN: unknown). An estimate
    /// asked with the present rotation ([`Fusion::estimate_with_rotation`]) swaps each
    /// measurement's rotation for the present one: a rotation's flow is the body rates, known now,
    /// so only the translation is left to the measurements' (late) moment.
    pub fn push_with_rotation(&mut self, m: &Measurement, rot_dps: f64) {
        let of = m.of_dps as f64;
        if !of.is_finite() {
            return;
        }
        let w = match m.method {
            MethodKind::Xcorr => 1.0 / (self.cfg.xcorr_sigma_dps * self.cfg.xcorr_sigma_dps),
            MethodKind::Threshold => {
                let s = if m.score.is_finite() {
                    (m.score as f64).clamp(0.05, 1.0)
                } else {
                    0.05
                };
                s / (self.cfg.threshold_sigma_dps * self.cfg.threshold_sigma_dps)
            }
        };
        if self.buf.len() == self.cfg.capacity {
            self.buf.pop_front();
            self.dropped += 1;
        }
        self.buf.push_back(Entry {
            t: m.t,
            back_s: -((m.t - m.described).max(0) as f64) * 1e-6,
            of,
            w,
            lms: m.lms,
            rot: rot_dps,
            xcorr: m.method == MethodKind::Xcorr,
        });
    }

    /// Forgets every measurement and the held estimate.
    pub fn reset(&mut self) {
        self.buf.clear();
        self.last = None;
        self.confirmed = false;
        self.withheld = false;
        self.sent = None;
        self.gated_at = None;
        self.jump_at = None;
        self.jump_rival = false;
        self.rival = None;
        self.sent_since = None;
        self.recent_est.clear();
        self.anchor = None;
        self.anchor_next = None;
        self.steady = true;
        self.light_at = None;
        self.transient_at = None;
        self.slope = 0.0;
    }

    /// The estimate at `now` (see the module docs).
    pub fn estimate(&mut self, now: TimeUs) -> Estimate {
        self.estimate_with_rotation(now, None)
    }

    /// As [`Fusion::estimate`], with the rotational OF along the rows now, °/s: each
    /// measurement pushed with its own rotation ([`Fusion::push_with_rotation`]) counts as its
    /// value minus that rotation plus this one.
    pub fn estimate_with_rotation(&mut self, now: TimeUs, rot_now_dps: Option<f64>) -> Estimate {
        let rn = rot_now_dps.filter(|r| r.is_finite());
        let val = move |e: &Entry| match rn {
            Some(r) if e.rot.is_finite() => e.of - e.rot + r,
            _ => e.of,
        };
        let win = libm::round(self.cfg.window_s * 1e6) as i64;
        let keep = if self.cfg.lag_compensation {
            win.max(libm::round(self.cfg.trend_window_s * 1e6) as i64)
        } else {
            win
        };
        while self.buf.front().is_some_and(|e| now - e.t >= keep) {
            self.buf.pop_front();
        }
        self.scratch.clear();
        let mut newest: Option<TimeUs> = None;
        for e in self.buf.iter().filter(|e| e.t <= now && now - e.t < win) {
            self.scratch.push((val(e), e.w));
            newest = Some(newest.map_or(e.t, |n: TimeUs| n.max(e.t)));
        }
        let Some(newest) = newest else {
            return self.aged(now);
        };
        let n_total = self.scratch.len() as u32;
        let w_all: f64 = self.scratch.iter().map(|e| e.1).sum();
        let (m, s) = self.center_scale();
        let k = self.cfg.reject_k * s;
        let (mut sw, mut swx, mut swtau, mut n_used, mut lms_seen) = (0.0, 0.0, 0.0, 0u32, 0u64);
        let mut all_xcorr = true;
        for e in self.buf.iter().filter(|e| e.t <= now && now - e.t < win) {
            let v = val(e);
            if libm::fabs(v - m) <= k {
                sw += e.w;
                swx += e.w * v;
                swtau += e.w * ((e.t - now) as f64 * 1e-6 + e.back_s);
                n_used += 1;
                lms_seen |= 1u64 << (e.lms % 64);
                all_xcorr &= e.xcorr;
            }
        }
        // A rival ([`FusionConfig::rival_confirm_s`]): what this estimate rejects, while it
        // agrees with the flow being sent.
        let max_age = libm::round(self.cfg.max_age_s * 1e6) as i64;
        if self.cfg.rival_confirm_s > 0.0
            && w_all - sw >= RIVAL_SHARE * w_all
            && self
                .sent_since
                .is_some_and(|t0| (now - t0) as f64 * 1e-6 >= RIVAL_ESTABLISHED_S)
            && self.near_sent(now, m, max_age)
        {
            self.dev.clear();
            self.dev.extend(
                self.scratch
                    .iter()
                    .copied()
                    .filter(|&(x, _)| libm::fabs(x - m) > k),
            );
            self.rival = Some((weighted_median(&mut self.dev), now));
        }
        // [`FusionConfig::light_recall_s`]: shortly after a light change, the flow sent before
        // it confirms an estimate (the light moved nothing).
        let recall_us = libm::round(self.cfg.light_recall_s * 1e6) as i64;
        let light_recent = recall_us > 0 && self.light_at.is_some_and(|t| now - t < recall_us);
        let recall = light_recent
            .then_some(self.sent)
            .flatten()
            .filter(|&(_, t)| now - t < recall_us)
            .map(|(e, t)| (e.of_dps, t));
        let jr = self.cfg.jump_rel;
        let recalled = move |x: f64| {
            recall
                .is_some_and(|(v, _)| libm::fabs(x - f64::from(v)) <= jump_bound(jr, f64::from(v)))
        };
        // One LMS alone is no consensus: a spurious match of one pixel pair
        // must not become the estimate (the held one ages instead) — unless it is recalled,
        // and then it counts as one measurement, however many it made.
        let lone = (lms_seen.count_ones() as usize) < self.cfg.min_lms;
        if n_used == 0 || (lone && !recalled(swx / sw)) {
            return self.aged(now);
        }
        let mut of = swx / sw;
        let n_eff = if lone {
            (sw / self.w_ref).min(1.0)
        } else {
            sw / self.w_ref
        };
        let c = n_eff / (n_eff + self.cfg.n_half);
        let cv = s / libm::fmax(libm::fabs(m), 10.0);
        let r = cv / self.cfg.cv_ref;
        let a = (sw / w_all) / (1.0 + r * r);
        let q = libm::round(255.0 * c * a).clamp(1.0, 255.0) as u8;
        let mut lag = 0.0;
        if self.cfg.lag_compensation {
            // The trend is fitted either way (its slope is the next fit's reference).
            let t = self.trend(now, of, swtau / sw, s, rn);
            let followed = self.trend_followed(now, of, swtau / sw, rn);
            if q >= self.cfg.lag_min_quality && followed {
                lag = t;
            }
            let tw = libm::round(self.cfg.trend_window_s * 1e6) as i64;
            while self.recent_est.front().is_some_and(|&(d, _)| now - d >= tw)
                || self.recent_est.len() == TREND_EST_CAP
            {
                self.recent_est.pop_front();
            }
            let described = now + libm::round(swtau / sw * 1e6) as i64;
            self.recent_est
                .push_back((described, of - rn.unwrap_or(0.0)));
        }
        of += lag;
        if lone && q < self.cfg.min_quality {
            // A recalled lone LMS that rates this low is no evidence against anything.
            return self.aged(now);
        }
        if q < self.cfg.min_quality {
            // Measurements that disagree this much are evidence against the
            // held estimate too: drop it rather than let it age on.
            self.last = None;
            self.gated_at = Some(now);
            return Estimate::invalid(now, n_total, s);
        }
        let est = Estimate {
            t: now,
            of_dps: of as f32,
            quality: q,
            n_used,
            n_total,
            spread_dps: s as f32,
            age_s: ((now - newest) as f64 * 1e-6) as f32,
            valid: true,
            described: now + libm::round(swtau / sw * 1e6) as i64,
            lag_dps: lag as f32,
            rotation_at: now,
        };
        // A fresh estimate is confirmed when it agrees with the one before it
        // ([`FusionConfig::jump_rel`]), on new measurements: the same ones fused again at the
        // next call confirm nothing.
        let new_data = self.last.is_none_or(|(_, t)| newest > t);
        // Agreeing with the last estimate sent valid, of at most `max_age_s` ago.
        let back_to_sent = self.near_sent(now, of, max_age);
        if new_data {
            let recent = |t: TimeUs| now - t < max_age;
            let before = self.last.filter(|&(_, t)| recent(t));
            let agrees = |p: f64| libm::fabs(of - p) <= jump_bound(jr, p);
            // Agreeing with the one before, or (after a withheld one) with the last one sent.
            // Cross-correlation measures continuously while the image moves: one estimate
            // after a gap is more often a chance match. Thresholding's come one per contrast,
            // sparse by nature. After a light change, agreeing with the flow sent before it is
            // no jump either (`recalled`).
            let jumped = jr > 0.0
                && match before {
                    Some((p, _)) => !agrees(f64::from(p.of_dps)) && !back_to_sent,
                    None => all_xcorr && !recalled(of),
                };
            if jumped {
                self.jump_rival = self.rival.is_some_and(|(r, t)| recent(t) && agrees(r));
            }
            let mut confirm_s = if light_recent {
                libm::fmax(self.cfg.jump_confirm_s, self.cfg.light_jump_confirm_s)
            } else {
                self.cfg.jump_confirm_s
            };
            let transient_us = libm::round(TRANSIENT_RECENT_S * 1e6) as i64;
            if self.transient_at.is_some_and(|t| now - t < transient_us) {
                confirm_s = libm::fmax(confirm_s, self.cfg.transient_jump_confirm_s);
            }
            let broad = lms_seen.count_ones() as usize >= RIVAL_BROAD_LMS;
            if self.jump_rival && !broad {
                confirm_s = libm::fmax(confirm_s, self.cfg.rival_confirm_s);
            }
            let confirm = libm::round(confirm_s * 1e6) as i64;
            self.jump_at = if jumped {
                Some(now)
            } else if back_to_sent || before.is_none() {
                None
            } else {
                // Agreeing with a jump: it stands once it has lasted `jump_confirm_s`.
                self.jump_at.filter(|&t0| now - t0 < confirm)
            };
            self.confirmed = self.jump_at.is_none();
            let steady_us = libm::round(self.cfg.hold_steady_s * 1e6) as i64;
            if steady_us > 0 {
                match self.anchor_next {
                    Some((t, _)) if now - t < steady_us => {}
                    _ => {
                        self.anchor = self.anchor_next;
                        self.anchor_next = Some((now, of));
                    }
                }
                // (With `jump_rel` 0 every estimate is held, as every one is confirmed.)
                self.steady = match self.anchor {
                    Some((t, v)) if jr > 0.0 && now - t <= 2 * steady_us => agrees(v),
                    _ => true,
                };
            }
            // Withheld: a jump from a recent estimate, or a cross-correlation one right after
            // the quality gate dropped the held one (measurements that disagreed).
            self.withheld = self.cfg.jump_withhold
                && !self.confirmed
                && (before.is_some() || self.gated_at.is_some_and(recent));
        }
        self.last = Some((est, newest));
        if self.withheld {
            if self.jump_rival
                && let Some(h) = self.held_sent(now, n_total)
            {
                // What is sent is the flow a later estimate must be steady against.
                if let Some((t, v)) = &mut self.anchor_next
                    && *t == now
                {
                    *v = f64::from(h.of_dps);
                }
                return h;
            }
            return Estimate::invalid(now, n_total, s);
        }
        if !back_to_sent {
            self.sent_since = Some(now);
        }
        self.sent = Some((est, newest));
        est
    }

    /// The last estimate sent, held as [`Fusion::aged`] holds: its quality falling to 0 at
    /// `max_age_s` after its newest measurement.
    fn held_sent(&self, now: TimeUs, n_total: u32) -> Option<Estimate> {
        let (e, newest) = self.sent?;
        let h = held(e, newest, now, n_total, self.cfg.max_age_s, true);
        h.valid.then_some(h)
    }

    /// The correction from the inliers' mean described time `tau_s` (s, relative to `now`) to
    /// `now`: the weighted least-squares trend of the measurements of the last
    /// `trend_window_s` that lie within `reject_k` robust σ of the line through (`tau_s`, `of`)
    /// with the previous trend, times the extrapolation. Stores the trend.
    fn trend(&mut self, now: TimeUs, of: f64, tau_s: f64, s: f64, rn: Option<f64>) -> f64 {
        let val = move |e: &Entry| match rn {
            Some(r) if e.rot.is_finite() => e.of - e.rot + r,
            _ => e.of,
        };
        let tw = libm::round(self.cfg.trend_window_s * 1e6) as i64;
        let b0 = self.slope;
        // At most [`TREND_MAX_POINTS`] of the window's measurements, evenly by arrival: one
        // LMS's cross-correlation measurements 1 ms apart share all but a sample of their
        // window, and the robust scale's median sorts what is kept.
        let in_window = |e: &&Entry| e.t <= now && now - e.t < tw;
        let n = self.buf.iter().filter(in_window).count();
        let stride = n.div_ceil(TREND_MAX_POINTS).max(1);
        self.trend_pts.clear();
        self.trend_pts.extend(
            self.buf
                .iter()
                .filter(in_window)
                .step_by(stride)
                .map(|e| ((e.t - now) as f64 * 1e-6 + e.back_s, val(e), e.w)),
        );
        // Distance from the line through the estimate with the last fit's slope.
        let off = |&(tau, v, _): &(f64, f64, f64)| libm::fabs(v - (of + b0 * (tau - tau_s)));
        self.dev.clear();
        self.dev
            .extend(self.trend_pts.iter().map(|p| (off(p), p.2)));
        let s_t = libm::fmax(1.4826 * weighted_median(&mut self.dev), s);
        let k = self.cfg.reject_k * s_t;
        let inliers = || self.trend_pts.iter().filter(move |p| off(p) <= k);
        let (mut sw, mut st, mut sx) = (0.0, 0.0, 0.0);
        for &(tau, x, w) in inliers() {
            sw += w;
            st += w * tau;
            sx += w * x;
        }
        if sw <= 0.0 {
            return 0.0;
        }
        let (tc, xc) = (st / sw, sx / sw);
        let (mut stt, mut stx) = (0.0, 0.0);
        for &(tau, x, w) in inliers() {
            stt += w * (tau - tc) * (tau - tc);
            stx += w * (tau - tc) * (x - xc);
        }
        // A weak prior towards no trend: one reference measurement at a 20 ms lever, so that
        // measurements all describing the same moment give no slope.
        let lambda = self.w_ref * 0.02 * 0.02;
        let b = (stx / (stt + lambda)).clamp(-self.cfg.max_slope_dps2, self.cfg.max_slope_dps2);
        self.slope = b;
        b * self.cfg.extrapolation_gain * (-tau_s).clamp(0.0, self.cfg.max_extrapolation_s)
    }

    /// Whether `x` agrees ([`FusionConfig::jump_rel`]) with the last estimate sent valid, if that
    /// is of less than `max_age_us` before `now`.
    fn near_sent(&self, now: TimeUs, x: f64, max_age_us: i64) -> bool {
        self.sent.is_some_and(|(e, t)| {
            let v = f64::from(e.of_dps);
            now - t < max_age_us && libm::fabs(x - v) <= jump_bound(self.cfg.jump_rel, v)
        })
    }

    /// Whether the estimates of the trend's window ([`Fusion::recent_est`]) follow the trend just
    /// fitted (`self.slope`) through the estimate `of` describing `tau_s` (s, relative to
    /// `now`), each within `jump_rel` of the line: a line fitted across a jump (a shadow's edge
    /// read at its own speed, then the ground again; a bench drum's flip) is no trend, and
    /// extrapolating it carries the flow past both. Translations are compared (each estimate's
    /// rotation then out, the present one `rn` out of `of`).
    fn trend_followed(&self, now: TimeUs, of: f64, tau_s: f64, rn: Option<f64>) -> bool {
        let tr = of - rn.unwrap_or(0.0);
        let b = self.slope;
        let bound = jump_bound(self.cfg.jump_rel, of);
        self.cfg.jump_rel <= 0.0
            || self.recent_est.iter().all(|&(d, v)| {
                let tau = (d - now) as f64 * 1e-6;
                libm::fabs(v - (tr + b * (tau - tau_s))) <= bound
            })
    }

    /// Weighted median and robust scale of `scratch`.
    fn center_scale(&mut self) -> (f64, f64) {
        let m = weighted_median(&mut self.scratch);
        self.dev.clear();
        self.dev
            .extend(self.scratch.iter().map(|&(x, w)| (libm::fabs(x - m), w)));
        let mad = weighted_median(&mut self.dev);
        let s = (1.4826 * mad)
            .max(self.cfg.min_scale_dps)
            .max(self.cfg.rel_min_scale * libm::fabs(m));
        (m, s)
    }

    fn aged(&mut self, now: TimeUs) -> Estimate {
        // An unconfirmed jump to a rival: the flow sent before it is what is held.
        if self.jump_rival
            && !self.confirmed
            && let Some(h) = self.held_sent(now, 0)
        {
            return h;
        }
        let Some((last, newest)) = self.last else {
            return Estimate {
                t: now,
                ..Default::default()
            };
        };
        // An unconfirmed estimate ([`FusionConfig::jump_rel`]) is not held.
        // [`FusionConfig::hold_steady_s`]: nor one its trend would carry beyond `jump_rel`.
        let sliding = self.cfg.hold_steady_s > 0.0
            && self.cfg.jump_rel > 0.0
            && libm::fabs(self.slope) * self.cfg.max_age_s
                > jump_bound(self.cfg.jump_rel, f64::from(last.of_dps));
        let keep = self.confirmed && self.steady && !sliding;
        held(last, newest, now, 0, self.cfg.max_age_s, keep)
    }
}

/// Estimate `e` (whose newest measurement is `newest`) held at `now` from no measurement: valid
/// with its quality falling linearly to 0 at `max_age_s`, if `keep`; else invalid (quality 0).
fn held(
    e: Estimate,
    newest: TimeUs,
    now: TimeUs,
    n_total: u32,
    max_age_s: f64,
    keep: bool,
) -> Estimate {
    let age = (now - newest) as f64 * 1e-6;
    let frac = if keep { 1.0 - age / max_age_s } else { 0.0 };
    let (quality, valid) = if frac > 0.0 {
        ((libm::round(e.quality as f64 * frac)).max(1.0) as u8, true)
    } else {
        (0, false)
    };
    Estimate {
        t: now,
        quality,
        valid,
        n_used: 0,
        n_total,
        age_s: age as f32,
        ..e
    }
}

/// How far a flow may move from `v` and still agree with it ([`FusionConfig::jump_rel`]):
/// `jump_rel` of it, of 10 °/s at least.
fn jump_bound(jump_rel: f64, v: f64) -> f64 {
    jump_rel * libm::fmax(libm::fabs(v), 10.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn meas(t: i64, of: f64, method: MethodKind) -> Measurement {
        Measurement {
            t: TimeUs(t),
            described: TimeUs(t),
            // Spread the measurements over the 10 LMSs.
            lms: ((t / 1000 + t) % 10) as u8,
            method,
            of_dps: of as f32,
            score: 1.0,
        }
    }

    #[test]
    fn latency_compensation_extrapolates_its_share_of_the_lag_along_the_trend() {
        // A ramp of 200 °/s² seen 70 ms late: every millisecond one measurement (LMS 0…9 in
        // turn) of the flow 70 ms before its arrival, OF(t) = 100 + 200·t.
        let truth = |t_s: f64| 100.0 + 200.0 * t_s;
        let run = |cfg: FusionConfig| {
            let mut f = Fusion::new(cfg).unwrap();
            let mut e = Estimate::default();
            for ms in 0..1000i64 {
                let t = 1_000_000 + ms * 1000;
                let described = t - 70_000;
                f.push(&Measurement {
                    t: TimeUs(t),
                    described: TimeUs(described),
                    lms: (ms % 10) as u8,
                    method: MethodKind::Xcorr,
                    of_dps: truth(described as f64 * 1e-6) as f32,
                    score: 1.0,
                });
                if ms % 10 == 9 {
                    e = f.estimate(TimeUs(t));
                }
            }
            e
        };
        let on = run(FusionConfig::default());
        assert!(on.valid && on.quality >= 200, "{on:?}");
        let (now, described) = (on.t.0 as f64 * 1e-6, on.described.0 as f64 * 1e-6);
        // The window's mean describes 70 ms + half the 40 ms window back: 89.5 ms.
        assert!((now - described - 0.0895).abs() < 1e-3, "{on:?}");
        // Measured: the truth at that moment; sent: half of the way to the present.
        assert!(
            (f64::from(on.measured_dps()) - truth(described)).abs() < 0.05,
            "{on:?}"
        );
        let want = truth(described) + 0.5 * 200.0 * (now - described);
        assert!(
            (f64::from(on.of_dps) - want).abs() < 0.2,
            "{on:?} against {want}"
        );
        assert!((f64::from(on.lag_dps) - 0.5 * 200.0 * 0.0895).abs() < 0.2);
        // The whole lag: the present.
        let full = run(FusionConfig {
            extrapolation_gain: 1.0,
            ..FusionConfig::default()
        });
        assert!(
            (f64::from(full.of_dps) - truth(now)).abs() < 0.3,
            "{full:?}"
        );
        // Off, or below its quality floor: the measured value.
        for cfg in [
            FusionConfig {
                lag_compensation: false,
                ..FusionConfig::default()
            },
            FusionConfig {
                lag_min_quality: 255,
                ..FusionConfig::default()
            },
        ] {
            let e = run(cfg);
            assert!(e.lag_dps == 0.0 && (f64::from(e.of_dps) - truth(described)).abs() < 0.05);
        }
    }

    fn fuse(vals: &[(f64, MethodKind)]) -> Estimate {
        let mut f = Fusion::new(FusionConfig::default()).unwrap();
        for (i, &(v, k)) in vals.iter().enumerate() {
            f.push(&meas(1_000_000 + i as i64, v, k));
        }
        f.estimate(TimeUs(1_010_000))
    }

    #[test]
    fn measurements_swap_the_rotation_they_saw_for_the_present_one() {
        // A wobble: the measurements saw rotations of −10…+9 °/s on top of a 50 °/s
        // translation. Without the gyro the estimate is their mean; with it, each is
        // translation + the present rotation (20 °/s): 70, and the spread (the wobble) is gone.
        let mut f = Fusion::new(FusionConfig::default()).unwrap();
        let mut g = Fusion::new(FusionConfig::default()).unwrap();
        for i in 0..20 {
            let rot = (i - 10) as f64;
            let m = meas(i * 1000, 50.0 + rot, MethodKind::Xcorr);
            f.push_with_rotation(&m, rot);
            g.push(&m);
        }
        let now = TimeUs(20_000);
        let plain = g.estimate(now);
        let with = f.estimate_with_rotation(now, Some(20.0));
        assert!((with.of_dps - 70.0).abs() < 1e-4, "{with:?}");
        assert!(with.spread_dps < plain.spread_dps && with.quality >= plain.quality);
        // No present rotation known: the measurements as they are.
        let without = f.estimate_with_rotation(now, None);
        assert!((without.of_dps - plain.of_dps).abs() < 1e-4);
        // A measurement pushed without its rotation keeps its value.
        let mut h = Fusion::new(FusionConfig::default()).unwrap();
        for i in 0..20 {
            h.push(&meas(i * 1000, 50.0, MethodKind::Xcorr));
        }
        assert!((h.estimate_with_rotation(now, Some(20.0)).of_dps - 50.0).abs() < 1e-4);
    }

    #[test]
    fn an_estimate_says_which_moment_it_describes() {
        // Equal-weight measurements made at 10…29 ms, each describing 70 ms before it was made.
        let mut f = Fusion::new(FusionConfig::default()).unwrap();
        for i in 10..30 {
            let mut m = meas(i * 1000, 100.0, MethodKind::Xcorr);
            m.described = TimeUs(i * 1000 - 70_000);
            f.push(&m);
        }
        let e = f.estimate(TimeUs(30_000));
        assert!(e.valid);
        // The window (40 ms) holds them all: mean made at 19.5 ms, described at −50.5 ms.
        assert_eq!(e.described, TimeUs(-50_500), "{e:?}");
        // A held estimate keeps the moment it described.
        assert_eq!(f.estimate(TimeUs(100_000)).described, TimeUs(-50_500));
    }

    #[test]
    fn ages_to_zero_quality() {
        let mut f = Fusion::new(FusionConfig::default()).unwrap();
        assert!(!f.estimate(TimeUs(0)).valid);
        for i in 0..20 {
            f.push(&meas(i * 1000, 100.0 + (i % 3) as f64, MethodKind::Xcorr));
            if i == 9 {
                // The estimate before confirms the next one ([`FusionConfig::jump_rel`]).
                assert!(f.estimate(TimeUs(10_000)).valid);
            }
        }
        let e = f.estimate(TimeUs(20_000));
        assert!(e.valid && e.quality > 100, "{e:?}");
        assert!((e.of_dps - 101.0).abs() < 1.0);
        let e1 = f.estimate(TimeUs(119_000));
        let e2 = f.estimate(TimeUs(219_000));
        assert!(
            e1.valid && e2.valid && e1.quality > e2.quality && e2.quality >= 1,
            "{e1:?} {e2:?}"
        );
        assert_eq!(e2.of_dps, e.of_dps);
        let e3 = f.estimate(TimeUs(300_000));
        assert!(!e3.valid && e3.quality == 0, "{e3:?}");
    }

    #[test]
    fn a_jump_or_a_lone_correlation_estimate_is_not_held() {
        // Estimates every 10 ms from measurements in the last 40 ms, then none from `stop` on:
        // how long the last estimate is held.
        // (A jump from a recent estimate is sent invalid: `jump_withhold`, off here, on below;
        // a flow that jumped less than `hold_steady_s` before it stopped is not held either:
        // off here, tested below.)
        let cfg = FusionConfig {
            jump_withhold: false,
            hold_steady_s: 0.0,
            ..FusionConfig::default()
        };
        let held_for = |vals: &[(i64, f64)], method: MethodKind| -> i64 {
            let mut f = Fusion::new(cfg).unwrap();
            let mut last = 0;
            for &(t, of) in vals {
                for k in 0..5 {
                    f.push(&meas(t - k * 1000, of, method));
                }
                assert!(f.estimate(TimeUs(t)).valid, "{t}");
                last = t;
            }
            let mut t = last;
            while f.estimate(TimeUs(t + 1000)).valid {
                t += 1000;
            }
            t - last
        };
        let xc = MethodKind::Xcorr;
        // 100 °/s, steadily: held until 0.25 s after its last measurement.
        let steady = [(10_000, 100.0), (20_000, 101.0)];
        assert_eq!(held_for(&steady, xc), 249_000);
        // One estimate alone after nothing (however often its measurements are fused again),
        // or one 50 % off the one before: its measurements' window (40 ms) and no more.
        // (38 ms: at 39 ms one LMS's measurement is left, no consensus.)
        assert_eq!(held_for(&[(10_000, 100.0)], xc), 38_000);
        let jump = [(10_000, 100.0), (20_000, 100.0), (70_000, 150.0)];
        assert_eq!(held_for(&jump, xc), 38_000);
        // New measurements that agree after the jump: held again.
        let back = [
            (10_000, 100.0),
            (20_000, 100.0),
            (70_000, 150.0),
            (80_000, 151.0),
        ];
        assert_eq!(held_for(&back, xc), 249_000);
        // Thresholding's estimates are sparse by nature: a lone one is held.
        assert_eq!(held_for(&[(10_000, 100.0)], MethodKind::Threshold), 249_000);
        // A NaN or negative ratio is a configuration error, not a fusion that never holds.
        for bad in [f64::NAN, -0.1, f64::INFINITY] {
            let c = FusionConfig {
                jump_rel: bad,
                ..FusionConfig::default()
            };
            assert!(Fusion::new(c).is_err(), "{bad}");
        }
        // Off: every estimate is held.
        let mut f = Fusion::new(FusionConfig {
            jump_rel: 0.0,
            ..FusionConfig::default()
        })
        .unwrap();
        f.push(&meas(10_000, 100.0, xc));
        f.push(&meas(9_000, 100.0, xc));
        assert!(f.estimate(TimeUs(10_000)).valid);
        assert!(f.estimate(TimeUs(200_000)).valid);
    }

    #[test]
    fn a_jump_stands_once_it_has_lasted_jump_confirm_s() {
        let xc = MethodKind::Xcorr;
        let at = |f: &mut Fusion, t: i64, of: f64| {
            for k in 0..5 {
                f.push(&meas(t - k * 1000, of, xc));
            }
            f.estimate(TimeUs(t))
        };
        let fusion = |confirm_s: f64| {
            Fusion::new(FusionConfig {
                jump_confirm_s: confirm_s,
                lag_compensation: false,
                ..FusionConfig::default()
            })
            .unwrap()
        };
        // 100 °/s, then from 100 ms on a reading at 160 °/s every 10 ms (a shadow's edge, or
        // a true step): the times it is sent valid at 160.
        let step = |confirm_s: f64, until: i64| -> Vec<i64> {
            let mut f = fusion(confirm_s);
            for t in (10_000..100_000).step_by(10_000) {
                assert!(at(&mut f, t, 100.0).valid);
            }
            (100_000..until)
                .step_by(10_000)
                .filter(|&t| {
                    let e = at(&mut f, t, 160.0);
                    e.valid && (e.of_dps - 160.0).abs() < 10.0
                })
                .collect()
        };
        // Off: once the fusion's window (40 ms) has moved onto the new value and the next
        // estimate agrees with it.
        let off = step(0.0, 250_000);
        assert_eq!(off.first(), Some(&130_000), "{off:?}");
        // 80 ms: from the first agreeing estimate at least 80 ms after the jump (the first
        // estimate more than 30 % off, at 120 ms), and on.
        let on = step(0.08, 250_000);
        assert_eq!(on.first(), Some(&200_000), "{on:?}");
        assert_eq!(on.len(), 5, "{on:?}");
        // A burst shorter than that is never sent, and the return to the value sent is at once.
        let mut f = fusion(0.08);
        for t in (10_000..100_000).step_by(10_000) {
            at(&mut f, t, 100.0);
        }
        for t in (100_000..190_000).step_by(10_000) {
            let e = at(&mut f, t, 160.0);
            assert!(!(e.valid && e.of_dps > 130.0), "{t}: {e:?}");
        }
        let back = at(&mut f, 240_000, 100.0);
        assert!(back.valid && (back.of_dps - 100.0).abs() < 1.0, "{back:?}");
        for bad in [f64::NAN, -0.01, 1.5] {
            let c = FusionConfig {
                jump_confirm_s: bad,
                ..FusionConfig::default()
            };
            assert!(Fusion::new(c).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_flow_sliding_fast_when_its_measurements_stop_is_not_held() {
        let xc = MethodKind::Xcorr;
        let cfg = FusionConfig {
            lag_compensation: false,
            ..FusionConfig::default()
        };
        assert_eq!(cfg.hold_steady_s, 0.05);
        // Estimates every 10 ms on `ramp(t)` until 300 ms, then no measurement: how long the
        // last one is held.
        let held_for = |cfg: FusionConfig, ramp: &dyn Fn(i64) -> f64| -> i64 {
            let mut f = Fusion::new(cfg).unwrap();
            for t in (10_000..=300_000).step_by(10_000) {
                for k in 0..5 {
                    f.push(&meas(t - k * 1000, ramp(t), xc));
                }
                assert!(f.estimate(TimeUs(t)).valid, "{t}");
            }
            let mut t = 300_000;
            while f.estimate(TimeUs(t + 1000)).valid {
                t += 1000;
            }
            t - 300_000
        };
        // Steady, or slowly changing (100 → 130 °/s over 0.3 s): held for `max_age_s`.
        assert_eq!(held_for(cfg, &|_| 100.0), 249_000);
        assert_eq!(held_for(cfg, &|t| 100.0 + t as f64 * 1e-4), 249_000);
        // Sliding 100 → 160 °/s over its last 60 ms, in steps too small to be a jump (8 %):
        // not held past its measurements' window.
        let slide = |t: i64| 100.0 + 60.0 * ((t - 240_000).max(0) as f64 / 60_000.0);
        assert!(held_for(cfg, &slide) < 40_000, "{}", held_for(cfg, &slide));
        // Off: held as a steady one.
        let off = FusionConfig {
            hold_steady_s: 0.0,
            ..cfg
        };
        assert_eq!(held_for(off, &slide), 249_000);
        // `jump_rel` 0: every estimate is confirmed, and held, sliding or not.
        let no_jumps = FusionConfig {
            jump_rel: 0.0,
            ..cfg
        };
        assert_eq!(held_for(no_jumps, &slide), 249_000);
    }

    #[test]
    fn with_the_latency_compensation_a_decelerating_flow_is_not_held() {
        let xc = MethodKind::Xcorr;
        let cfg = FusionConfig::default();
        assert!(cfg.lag_compensation && cfg.hold_steady_s > 0.0);
        // As above, with the trend fitted: estimates every 10 ms on `ramp(t)` until 300 ms,
        // then none; how long the last one is held, and the rotation moment it carries.
        let held = |cfg: FusionConfig, ramp: &dyn Fn(i64) -> f64| -> (i64, Estimate, TimeUs) {
            let mut f = Fusion::new(cfg).unwrap();
            for t in (10_000..=300_000).step_by(10_000) {
                for k in 0..5 {
                    f.push(&meas(t - k * 1000, ramp(t - k * 1000), xc));
                }
                let e = f.estimate(TimeUs(t));
                assert!(e.valid && e.rotation_at == TimeUs(t), "{t}: {e:?}");
            }
            // The first held estimate (no measurement in the window any more), if any, and
            // when the last one was fused.
            let (mut first, mut fused) = (Estimate::default(), TimeUs(300_000));
            let mut t = 300_000;
            loop {
                let e = f.estimate(TimeUs(t + 1000));
                if !e.valid {
                    break;
                }
                if e.n_used > 0 {
                    fused = e.t;
                } else if !first.valid {
                    first = e;
                }
                t += 1000;
            }
            (t - 300_000, first, fused)
        };
        // Steady, or changing by 60 °/s² (100 → 118 °/s over 0.3 s: 15 °/s over the 0.25 s
        // hold, within 30 % of it): held for `max_age_s`, carrying the rotation of its last
        // fusion.
        let (steady, e, fused) = held(cfg, &|_| 100.0);
        assert_eq!(steady, 249_000);
        // The rotation of its last fusion, not of the moment its measurements describe.
        assert!(e.valid && e.n_used == 0 && fused > TimeUs(300_000), "{e:?}");
        assert_eq!(e.rotation_at, fused, "{e:?}");
        assert!(e.described < TimeUs(300_000), "{e:?}");
        assert_eq!(held(cfg, &|t| 100.0 + t as f64 * 6e-5).0, 249_000);
        // Slowing from 150 by 300 °/s² (in steps of 2 %: no jump; 75 °/s over the hold, where
        // 30 % of its ≈ 65 °/s is 20): not held once its measurements leave the window.
        let slowing = |t: i64| 150.0 - 300.0 * t as f64 * 1e-6;
        let (n, _, _) = held(cfg, &slowing);
        assert!(n < 150_000, "{n}");
        // Without the steady-hold rule it is held as a steady one.
        let off = FusionConfig {
            hold_steady_s: 0.0,
            ..cfg
        };
        assert_eq!(held(off, &slowing).0, 249_000);
    }

    #[test]
    fn a_jump_from_a_recent_estimate_is_withheld_until_confirmed() {
        let xc = MethodKind::Xcorr;
        // Five measurements (five LMSs) of `of` ending at `t`, then the estimate at `t`.
        let at = |f: &mut Fusion, t: i64, vals: &[f64]| {
            for (k, &of) in vals.iter().enumerate() {
                f.push(&meas(t - k as i64 * 1000, of, xc));
            }
            f.estimate(TimeUs(t))
        };
        let fusion = |withhold: bool| {
            Fusion::new(FusionConfig {
                jump_withhold: withhold,
                ..FusionConfig::default()
            })
            .unwrap()
        };
        // 50 °/s, then a burst of chance matches at 910 °/s (after a light step), then 50 again.
        let burst = |withhold: bool| -> Vec<Estimate> {
            let mut f = fusion(withhold);
            let mut out = Vec::new();
            for (t, of) in [(10_000, 50.0), (20_000, 50.0), (100_000, 910.0)] {
                out.push(at(&mut f, t, &[of; 5]));
                // The same measurements fused again confirm nothing.
                out.push(f.estimate(TimeUs(t + 5000)));
            }
            for t in [200_000, 210_000] {
                out.push(at(&mut f, t, &[50.0; 5]));
            }
            out
        };
        let on = burst(true);
        assert!(on[..4].iter().all(|e| e.valid && e.quality > 0), "{on:?}");
        assert!(
            on[4..6].iter().all(|e| !e.valid && e.quality == 0),
            "{on:?}"
        );
        // Back at 50 °/s: it agrees with the last estimate sent, so it is sent at once (the
        // latency compensation's trend over the 50 °/s before the burst moves it by < 1 °/s).
        assert!(on[6].valid && (on[6].of_dps - 50.0).abs() < 1.0, "{on:?}");
        assert!(on[7].valid, "{on:?}");
        // Off: the 910 °/s estimate is sent, with a quality.
        let off = burst(false);
        assert!(
            off[4].valid && off[4].quality > 0 && off[4].of_dps > 900.0,
            "{off:?}"
        );

        // A true step, 50 → 910 °/s, held: withheld once, sent from the next new measurements.
        let mut f = fusion(true);
        at(&mut f, 10_000, &[50.0; 5]);
        assert!(!at(&mut f, 60_000, &[910.0; 5]).valid);
        let e = at(&mut f, 70_000, &[910.0; 5]);
        assert!(e.valid && (e.of_dps - 910.0).abs() < 1e-3, "{e:?}");

        // Right after the quality gate dropped the held estimate (measurements that disagree),
        // a cross-correlation burst is withheld too; without the gate it would be sent.
        let mut f = fusion(true);
        at(&mut f, 10_000, &[50.0; 5]);
        at(&mut f, 20_000, &[50.0; 5]);
        let gated = at(&mut f, 60_000, &[50.0, 400.0, -300.0, 900.0, -700.0]);
        assert!(!gated.valid, "{gated:?}");
        assert!(!at(&mut f, 100_000, &[910.0; 5]).valid);

        // Nothing recent to jump from (the last estimate is older than `max_age_s`, or none):
        // a cross-correlation estimate is sent (and, unconfirmed, not held).
        let mut f = fusion(true);
        at(&mut f, 10_000, &[50.0; 5]);
        let e = at(&mut f, 400_000, &[910.0; 5]);
        assert!(e.valid && e.quality > 0, "{e:?}");
        let mut f = fusion(true);
        assert!(at(&mut f, 10_000, &[80.0; 5]).valid);
    }

    #[test]
    fn few_or_disagreeing_measurements_lower_quality() {
        let x = MethodKind::Xcorr;
        // One LMS alone is no consensus: no estimate.
        let one = fuse(&[(100.0, x)]);
        assert!(!one.valid && one.quality == 0, "{one:?}");
        let two = fuse(&[(100.0, x); 2]);
        let many = fuse(&[(100.0, x); 20]);
        assert!(two.quality < many.quality && two.quality >= 1);
        let spread: Vec<_> = (0..20).map(|i| (70.0 + 3.0 * i as f64, x)).collect();
        let spread = fuse(&spread);
        assert!(spread.quality < many.quality / 2, "{spread:?} vs {many:?}");
        let t = fuse(&[(100.0, MethodKind::Threshold); 20]);
        assert!(
            t.quality < many.quality,
            "thresholding is less precise: {t:?}"
        );
    }

    #[test]
    fn after_a_light_change_one_lms_that_agrees_with_the_flow_before_it_is_taken() {
        // 100 °/s from every LMS for 0.2 s, then a light step at 0.2 s silences them all; at
        // 0.6 s (the held estimate long expired) one LMS measures again.
        let run = |cfg: FusionConfig, light: bool, after: f64| {
            let mut f = Fusion::new(cfg).unwrap();
            for ms in 0..200i64 {
                let t = ms * 1000;
                f.push(&meas(t, 100.0, MethodKind::Xcorr));
                if ms % 10 == 9 {
                    assert!(f.estimate(TimeUs(t)).valid);
                }
            }
            if light {
                f.light_changed(TimeUs(200_000));
                // Told again (every sample of the step): nothing changes.
                f.light_changed(TimeUs(190_000));
            }
            assert!(!f.estimate(TimeUs(500_000)).valid, "the hold expires");
            let lone = |t: i64| Measurement {
                lms: 3,
                ..meas(t, after, MethodKind::Xcorr)
            };
            let mut out = Vec::new();
            for ms in 600..620i64 {
                f.push(&lone(ms * 1000));
                if ms % 10 == 9 {
                    out.push(f.estimate(TimeUs(ms * 1000)));
                }
            }
            out
        };
        let d = FusionConfig::default();
        assert_eq!(d.light_recall_s, 1.0);
        // Recalled: valid from its first estimate, with a lone LMS's low quality.
        let r = run(d, true, 104.0);
        assert!(r.iter().all(|e| e.valid && e.quality < 128), "{r:?}");
        assert!((r[0].of_dps - 104.0).abs() < 0.5, "{r:?}");
        // Not without the light change, nor with the rule off, nor for a value the flow before
        // does not confirm (> 30 % off), nor once the flow sent is older than the recall.
        let off = FusionConfig {
            light_recall_s: 0.0,
            ..d
        };
        let short = FusionConfig {
            light_recall_s: 0.3,
            ..d
        };
        for (cfg, light, v) in [
            (d, false, 104.0),
            (off, true, 104.0),
            (d, true, 140.0),
            (short, true, 104.0),
        ] {
            let r = run(cfg, light, v);
            assert!(r.iter().all(|e| !e.valid), "{cfg:?} {light} {v}: {r:?}");
        }
        // Two LMSs after the step need no recall, but a cross-correlation estimate after a gap
        // is unconfirmed, not held once its measurements stop — unless the flow before the
        // step confirms it.
        let pair = |light: bool| {
            let mut f = Fusion::new(d).unwrap();
            for ms in 0..200i64 {
                f.push(&meas(ms * 1000, 100.0, MethodKind::Xcorr));
            }
            assert!(f.estimate(TimeUs(199_000)).valid);
            if light {
                f.light_changed(TimeUs(200_000));
            }
            assert!(!f.estimate(TimeUs(500_000)).valid);
            for (t, l) in [(600_000, 1u8), (601_000, 2)] {
                f.push(&Measurement {
                    lms: l,
                    ..meas(t, 98.0, MethodKind::Xcorr)
                });
            }
            assert!(f.estimate(TimeUs(601_000)).valid);
            f.estimate(TimeUs(700_000))
        };
        let (p1, p0) = (pair(true), pair(false));
        assert!(p1.valid && !p0.valid, "{p1:?} {p0:?}");
        // Out of range: a configuration error.
        for bad in [-1.0, 6.0, f64::NAN] {
            assert!(
                Fusion::new(FusionConfig {
                    light_recall_s: bad,
                    ..d
                })
                .is_err()
            );
        }
    }

    #[test]
    fn after_a_light_change_a_jump_must_last_before_it_is_sent() {
        // 100 °/s from every LMS for 0.2 s, a light step at 0.2 s silences them all; from
        // 0.35 s two LMSs read −25 °/s (a chance match on the adaptation) until `until` ms.
        let run = |cfg: FusionConfig, light: bool, v: f64, until: i64| {
            let mut f = Fusion::new(cfg).unwrap();
            for ms in 0..200i64 {
                f.push(&meas(ms * 1000, 100.0, MethodKind::Xcorr));
            }
            assert!(f.estimate(TimeUs(199_000)).valid);
            if light {
                f.light_changed(TimeUs(200_000));
            }
            let mut valid_from = None;
            for ms in 350..until {
                for l in [7u8, 8] {
                    f.push(&Measurement {
                        lms: l,
                        ..meas(ms * 1000, v, MethodKind::Xcorr)
                    });
                }
                let e = f.estimate(TimeUs(ms * 1000));
                if e.valid && valid_from.is_none() {
                    valid_from = Some(ms);
                }
            }
            valid_from
        };
        let d = FusionConfig::default();
        assert_eq!(d.light_jump_confirm_s, 0.1);
        // 23 ms of it: never sent after the light change; sent from its second estimate
        // without one, or with the rule off.
        assert_eq!(run(d, true, -25.0, 373), None);
        assert_eq!(run(d, false, -25.0, 373), Some(351));
        let off = FusionConfig {
            light_jump_confirm_s: 0.0,
            ..d
        };
        assert_eq!(run(off, true, -25.0, 373), Some(351));
        // A jump that lasts is sent once it has lasted 0.1 s.
        assert_eq!(run(d, true, -25.0, 520), Some(450));
        // The flow of before the step is no jump: at once.
        assert_eq!(run(d, true, 98.0, 373), Some(350));
        // Out of range: a configuration error.
        for bad in [-0.1, 1.5, f64::NAN] {
            assert!(
                Fusion::new(FusionConfig {
                    light_jump_confirm_s: bad,
                    ..d
                })
                .is_err()
            );
        }
    }

    #[test]
    fn a_jump_to_a_rival_must_last_unless_broad() {
        // 100 °/s from every LMS for `steady_ms`; then for 60 ms three LMSs of 0–5 still read
        // 100 while LMS 7 reads −55 (a shadow edge entering: a rival, a quarter of the weight);
        // then only the LMSs of `after` read −55 until `until` ms. Estimates every 10 ms; the
        // first valid one at −55, ms.
        let run = |cfg: FusionConfig, steady_ms: i64, after: &[u8], until: i64| {
            let mut f = Fusion::new(cfg).unwrap();
            let mut valid_from = None;
            let push = |f: &mut Fusion, ms: i64, l: u8, v: f64| {
                f.push(&Measurement {
                    lms: l,
                    ..meas(ms * 1000, v, MethodKind::Xcorr)
                });
            };
            for ms in 0..until {
                if ms < steady_ms {
                    push(&mut f, ms, (ms % 10) as u8, 100.0);
                } else if ms < steady_ms + 60 {
                    for l in 0..3u8 {
                        push(&mut f, ms, (ms % 2) as u8 * 3 + l, 100.0);
                    }
                    push(&mut f, ms, 7, -55.0);
                } else {
                    for &l in after {
                        push(&mut f, ms, l, -55.0);
                    }
                }
                if ms % 10 == 9 {
                    let e = f.estimate(TimeUs(ms * 1000));
                    if e.valid && e.of_dps < 0.0 && valid_from.is_none() {
                        valid_from = Some(ms - steady_ms - 60);
                    }
                    if e.valid && ms < steady_ms + 60 {
                        assert!((e.of_dps - 100.0).abs() < 1.0, "{ms}: {e:?}");
                    }
                }
            }
            valid_from
        };
        let d = FusionConfig::default();
        assert_eq!(d.rival_confirm_s, 0.2);
        let narrow: &[u8] = &[7, 8, 9];
        // The rival taken over by three LMSs: not sent for 0.2 s from the jump (the first
        // estimate whose window it holds, 20–30 ms after the others stopped)…
        assert_eq!(run(d, 1000, narrow, 1270), None);
        let late = run(d, 1000, narrow, 1500).unwrap();
        assert!((210..=240).contains(&late), "{late}");
        // … sent at its second estimate with the rule off,
        let off = FusionConfig {
            rival_confirm_s: 0.0,
            ..d
        };
        assert!(run(off, 1000, narrow, 1280).unwrap() <= 40);
        // when four LMSs or more agree with it (the whole image changed its motion),
        assert!(run(d, 1000, &[4, 5, 6, 7, 8, 9], 1280).unwrap() <= 40);
        // and when the flow it rivalled had not stood for RIVAL_ESTABLISHED_S.
        assert!(run(d, 300, narrow, 580).unwrap() <= 40);
        for bad in [-0.1, 1.5, f64::NAN] {
            assert!(
                Fusion::new(FusionConfig {
                    rival_confirm_s: bad,
                    ..d
                })
                .is_err()
            );
        }
    }

    #[test]
    fn the_flow_sent_is_held_while_a_jump_to_a_rival_is_withheld() {
        // As above: 100 °/s from every LMS for 1 s, 60 ms of 100 beside LMS 7's −55 (newest
        // 100 at 1059 ms), then LMSs 7–9 alone at −55: a rival, withheld for 0.2 s. The
        // estimates every 10 ms from 1060 ms: (ms, valid, value, quality, n_used).
        let run = |cfg: FusionConfig| {
            let mut f = Fusion::new(cfg).unwrap();
            let mut out = Vec::new();
            for ms in 0..1400i64 {
                let mut push = |l: u8, v: f64| {
                    f.push(&Measurement {
                        lms: l,
                        ..meas(ms * 1000, v, MethodKind::Xcorr)
                    })
                };
                if ms < 1000 {
                    push((ms % 10) as u8, 100.0);
                } else if ms < 1060 {
                    for l in 0..3u8 {
                        push((ms % 2) as u8 * 3 + l, 100.0);
                    }
                    push(7, -55.0);
                } else {
                    for l in [7, 8, 9] {
                        push(l, -55.0);
                    }
                }
                if ms % 10 == 9 {
                    let e = f.estimate(TimeUs(ms * 1000));
                    if ms >= 1060 {
                        out.push((ms, e.valid, e.of_dps, e.quality, e.n_used));
                    }
                }
            }
            out
        };
        let on = run(FusionConfig::default());
        // Held: the 100 sent before, from no measurement, its quality falling to 0 by
        // `max_age_s` (0.25 s) after its newest measurement…
        let held: Vec<_> = on.iter().filter(|e| e.1 && e.4 == 0).collect();
        assert!(held.len() >= 15, "{on:?}");
        for w in held.windows(2) {
            assert!(w[1].3 < w[0].3, "{on:?}");
        }
        for &&(ms, _, v, _, _) in &held {
            assert!((v - 100.0).abs() < 1.0 && ms < 1059 + 250, "{on:?}");
        }
        // … until the rival has lasted 0.2 s and is sent; nothing wrong in between.
        let first_rival = on.iter().find(|e| e.1 && e.2 < 0.0).unwrap().0;
        assert!((1270..=1300).contains(&first_rival), "{on:?}");
        assert!(on.iter().all(|e| !e.1 || e.2 > 99.0 || e.0 >= first_rival));
        // With the rule off the rival is sent at its second estimate and nothing is held.
        let off = run(FusionConfig {
            rival_confirm_s: 0.0,
            ..FusionConfig::default()
        });
        assert!(
            off.iter().filter(|e| e.1 && e.4 == 0).count() <= 2,
            "{off:?}"
        );
    }

    #[test]
    fn a_jump_just_after_an_energy_transient_must_last() {
        // 100 °/s from every LMS, then −60 from every LMS from `jump_ms` on; the estimator's
        // energy-transient test fired at `transient_ms` (if any). Estimates every 10 ms; the
        // first valid one at −60, ms after the jump.
        let run = |cfg: FusionConfig, jump_ms: i64, transient_ms: Option<i64>| {
            let mut f = Fusion::new(cfg).unwrap();
            for ms in 0..jump_ms + 300 {
                if transient_ms == Some(ms) {
                    f.energy_transient(TimeUs(ms * 1000));
                }
                let v = if ms < jump_ms { 100.0 } else { -60.0 };
                f.push(&Measurement {
                    lms: (ms % 10) as u8,
                    ..meas(ms * 1000, v, MethodKind::Xcorr)
                });
                if ms % 10 == 9 {
                    let e = f.estimate(TimeUs(ms * 1000));
                    if e.valid && e.of_dps < 0.0 {
                        return ms - jump_ms;
                    }
                }
            }
            i64::MAX
        };
        let d = FusionConfig::default();
        assert_eq!(d.transient_jump_confirm_s, 0.05);
        // Without a transient the jump is sent at the second estimate that agrees with it…
        let plain = run(d, 1000, None);
        assert!(plain <= 40, "{plain}");
        // … 0.2 s after one, only once it has lasted 50 ms,
        let after = run(d, 1000, Some(800));
        assert!(
            (50..=70).contains(&after) && after > plain,
            "{after} (without: {plain})"
        );
        // but not 1 s after it, nor with the rule off.
        assert_eq!(run(d, 1000, Some(0)), plain);
        let off = FusionConfig {
            transient_jump_confirm_s: 0.0,
            ..d
        };
        assert_eq!(run(off, 1000, Some(800)), plain);
        for bad in [-0.1, 1.5, f64::NAN] {
            assert!(
                Fusion::new(FusionConfig {
                    transient_jump_confirm_s: bad,
                    ..d
                })
                .is_err()
            );
        }
    }

    #[test]
    fn the_latency_compensation_does_not_extrapolate_across_a_jump() {
        // +150 °/s from every LMS, then −150 from 1 s on (a bench drum reversing at once).
        let mut f = Fusion::new(FusionConfig::default()).unwrap();
        let mut after = Vec::new();
        for ms in 0..1600i64 {
            let v = if ms < 1000 { 150.0 } else { -150.0 };
            f.push(&meas(ms * 1000, v, MethodKind::Xcorr));
            if ms % 10 == 9 {
                let e = f.estimate(TimeUs(ms * 1000));
                // (Until 1.03 s the window still holds a majority at +150.)
                if ms >= 1030 && e.valid {
                    after.push((ms, e));
                }
            }
        }
        // Sent from the second estimate after the flip, −150 with no trend (a line fitted
        // across the jump carried its first one to −156.8 °/s), and the trend comes back once
        // its window holds no jump (lag 0 again: the flow is constant).
        assert!(after[0].0 <= 1070, "{:?}", after[0]);
        for (ms, e) in &after {
            assert!((e.of_dps + 150.0).abs() < 3.0, "{ms}: {e:?}");
            assert!(e.lag_dps.abs() < 1.0, "{ms}: {e:?}");
        }
        assert!(after.last().unwrap().0 >= 1590);
    }

    #[test]
    fn worthless_estimates_are_invalid_and_drop_the_held_one() {
        let mut f = Fusion::new(FusionConfig::default()).unwrap();
        for i in 0..20 {
            f.push(&meas(i * 1000, 100.0, MethodKind::Xcorr));
        }
        assert!(f.estimate(TimeUs(20_000)).valid);
        // Three LMSs that disagree widely: quality below 20.
        for (t, v) in [(61_000, 60.0), (62_000, 100.0), (63_000, 140.0)] {
            f.push(&meas(t, v, MethodKind::Xcorr));
        }
        let e = f.estimate(TimeUs(63_000));
        assert!(!e.valid && e.quality == 0, "{e:?}");
        // Nothing new: the dropped estimate does not come back by ageing.
        assert!(!f.estimate(TimeUs(150_000)).valid);
        // With the gate off the same window gives a (poor) valid estimate.
        let mut g = Fusion::new(FusionConfig {
            min_quality: 0,
            ..Default::default()
        })
        .unwrap();
        for (t, v) in [(61_000, 60.0), (62_000, 100.0), (63_000, 140.0)] {
            g.push(&meas(t, v, MethodKind::Xcorr));
        }
        let e = g.estimate(TimeUs(63_000));
        assert!(e.valid && e.quality < 20, "{e:?}");
    }

    #[test]
    fn precision_weights_favour_xcorr() {
        let x = MethodKind::Xcorr;
        let th = MethodKind::Threshold;
        let mut v: Vec<_> = (0..10).map(|_| (100.0, x)).collect();
        v.extend((0..10).map(|_| (104.0, th)));
        let e = fuse(&v);
        assert!(e.of_dps > 100.0 && e.of_dps < 101.0, "{e:?}");
    }

    proptest! {
        #[test]
        fn outliers_below_30_percent_do_not_move_the_estimate(
            truth in prop_oneof![20.0f64..1000.0, -1000.0f64..-20.0],
            inl in proptest::collection::vec(-0.05f64..0.05, 5..40),
            out_err in proptest::collection::vec(prop_oneof![0.3f64..5.0, -5.0f64..-0.3, -3.0f64..-1.3], 0..17),
        ) {
            // Strictly below 30 %: 7·n_out < 3·n_in.
            let n_out = out_err.len().min((3 * inl.len() - 1) / 7);
            let x = MethodKind::Xcorr;
            let inliers: Vec<_> = inl.iter().map(|e| (truth * (1.0 + e), x)).collect();
            let mut all = inliers.clone();
            all.extend(out_err[..n_out].iter().map(|e| (truth * (1.0 + e), x)));
            let lo = inliers.iter().map(|v| v.0).fold(f64::INFINITY, f64::min);
            let hi = inliers.iter().map(|v| v.0).fold(f64::NEG_INFINITY, f64::max);
            let a = fuse(&inliers).of_dps as f64;
            let b = fuse(&all).of_dps as f64;
            prop_assert!((a - b).abs() <= (hi - lo) + 1e-3, "clean {a} with outliers {b} spread {}", hi - lo);
        }

        #[test]
        fn quality_is_monotonic_in_agreement(
            center in prop_oneof![15.0f64..1000.0, -1000.0f64..-15.0],
            d in proptest::collection::vec(-1.0f64..1.0, 1..30),
            l1 in 0.0f64..100.0,
            dl in 0.0f64..100.0,
            thr in proptest::collection::vec(any::<bool>(), 30),
        ) {
            // Centre the deviations on their median so scaling keeps the median.
            let kinds: Vec<_> = (0..d.len()).map(|i| if thr[i] { MethodKind::Threshold } else { MethodKind::Xcorr }).collect();
            let cfg = FusionConfig::default();
            let mut wd: Vec<(f64, f64)> = d.iter().zip(&kinds).map(|(&x, &k)| {
                let s = if k == MethodKind::Xcorr { cfg.xcorr_sigma_dps } else { cfg.threshold_sigma_dps };
                (x, 1.0 / (s * s))
            }).collect();
            let med = weighted_median(&mut wd);
            let set = |l: f64| -> Vec<(f64, MethodKind)> {
                d.iter().zip(&kinds).map(|(x, &k)| (center + l * (x - med), k)).collect()
            };
            let q1 = fuse(&set(l1)).quality;
            let q2 = fuse(&set(l1 + dl)).quality;
            prop_assert!(q1 >= q2, "λ {l1}: q {q1} < λ {}: q {q2}", l1 + dl);
            // More copies of the same measurements: never less quality.
            let mut twice = set(l1);
            twice.extend(set(l1));
            prop_assert!(fuse(&twice).quality >= q1);
        }
    }
}
