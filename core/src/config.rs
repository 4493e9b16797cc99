//! Configuration of the estimator: every tunable, with the paper's value as
//! default. `\[P\]` = stated in the paper, `\[D\]` = our default where the paper
//! leaves a gap (spec `retina-and-algorithms.md`).

/// Which time-of-travel method(s) run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// Hysteresis thresholding (paper §3.1) at the full sampling rate.
    Threshold,
    /// Cross-correlation (paper §3.2), optionally decimated
    /// ([`XcorrConfig::decimation`]).
    Xcorr,
    /// Both at once: thresholding at the full rate and cross-correlation on a
    /// decimated stream — the combination the paper suggests in §6
    /// ("cross-correlation at 250 Hz with thresholding at 1 kHz").
    Hybrid,
}

/// Sub-sample interpolation of threshold crossing times.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Interpolation {
    /// On below 1 kHz, off at 1 kHz and above \[D\] (paper §6 and Expert 2012:
    /// interpolation helps at 200 Hz ≤ Fe < 1 kHz).
    Auto,
    /// Always interpolate crossing times linearly between two samples.
    On,
    /// Δt is a multiple of Te, exactly as the paper's thresholding \[P\] (§3.1).
    Off,
}

/// Thresholding time of travel (paper §3.1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ThresholdConfig {
    /// Full-scale reference of the band-passed signal that the thresholds are
    /// a fraction of. \[D\] The paper's "maximum signal amplitude"; the
    /// Michaelis–Menten output range does not depend on light, so a fixed
    /// reference (the normalised pixel range, 1.0) is used.
    pub full_scale: f64,
    /// High hysteresis threshold as a fraction of `full_scale`. \[P\] §3.1: 5 %.
    pub high_frac: f64,
    /// Low threshold as a fraction of the high one. \[P\] §3.1: half of it.
    pub low_of_high: f64,
    /// Shortest accepted time of travel, s. \[P\] §3.1: 4 ms.
    pub dt_min_s: f64,
    /// Longest accepted time of travel, s. \[P\] §3.1: 717 ms.
    pub dt_max_s: f64,
    /// Sub-sample crossing interpolation. \[D\] `Auto`.
    pub interpolation: Interpolation,
    /// Median filter over the last `n` outputs of each LMS (Roubieu 2013,
    /// cited in §6 to remove matching errors). \[P\] as an option; `None` = off
    /// \[D\]. Must be odd, 3..=15.
    pub median: Option<usize>,
}

impl Default for ThresholdConfig {
    fn default() -> Self {
        ThresholdConfig {
            full_scale: 1.0,
            high_frac: 0.05,
            low_of_high: 0.5,
            dt_min_s: 0.004,
            dt_max_s: 0.717,
            interpolation: Interpolation::Auto,
            median: None,
        }
    }
}

/// Cross-correlation time of travel (paper §3.2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct XcorrConfig {
    /// Correlation window Tw, s. \[P\] §3.2: 0.14 s (N = Tw·Fe samples).
    pub window_s: f64,
    /// Smallest |OF| of the grid, °/s. \[D\] 10 °/s.
    pub of_min_dps: f64,
    /// Largest |OF| of the grid, °/s. \[D\] 1200 °/s.
    pub of_max_dps: f64,
    /// Constant OF step of the grid, °/s. \[P\] constant OF resolution; \[D\] 5 °/s.
    pub of_step_dps: f64,
    /// Minimum Pearson ρ at the argmax. \[P\] §3.2: 0.99.
    pub rho_min: f64,
    /// Run the cross-correlation on every `decimation`-th filtered sample
    /// (the band-pass's 30 Hz low-pass is the anti-alias filter). `None` =
    /// 1 for [`Method::Xcorr`], and for [`Method::Hybrid`] the largest factor
    /// that keeps the rate ≥ [`XcorrConfig::hybrid_min_rate_hz`]. \[D\]
    pub decimation: Option<u32>,
    /// Lowest cross-correlation rate the automatic hybrid decimation may go
    /// to, Hz. \[P\] §6 suggests 250 Hz.
    pub hybrid_min_rate_hz: f64,
    /// Noise gate: no output when the band-passed standard deviation of
    /// either pixel over the window is below this fraction of full scale: two
    /// windows of pure noise have only a handful of independent samples after
    /// the 3–30 Hz band-pass, and among 478 delays some reach ρ > 0.99 —
    /// invented flow when nothing moves. \[D\] 0.002. The simulated pixels'
    /// band-passed noise with nothing moving (shot noise and the ADC's; a
    /// scratch measurement, 12 pixels, 4 s) is 2.3e-3 FS at 1e-5 W·cm⁻², 8.3e-4
    /// at 1e-4, 3.1e-4 at 1e-3 and 1.8e-4 at 1e-2; the texture at 50 °/s gives
    /// 2.5e-2. So the gate is 2.4–11 × the noise from 1e-4 W·cm⁻² up and no
    /// guard below ≈ 2e-5, where ρ > 0.99 itself is. Until 2026-12 it was 0.004:
    /// after a −3-decade step the pixels' gain comes back with the adaptation
    /// (τ = 0.5 s) and the texture stays under 0.004 for ≈ 0.5 s
    /// (`light-steps-50`'s windows at seed 1 were all "flat" until 0.4 s after
    /// its −3-decade step). Measured (`check --scenario all --seed N`, N = 1…4,
    /// 0.004 → 0.002, with [`EstimatorConfig::light_step_decades`], whose instant-step
    /// test it needs: alone it let `light-steps-50` seed 3 through a step the
    /// ratio test missed, CV 0.285): the worst recovery after a light step
    /// `light-step` 0.50/0.47/0.55/0.57 → 0.48/0.40/0.44/0.42 s, `light-steps-50`
    /// 0.55/0.54/0.55/0.74 → 0.43/0.44/0.44/0.74 s (seed 4: a 20 ms dropout 0.72 s after
    /// a +1-decade step the flow stayed valid through), `light-steps-200`
    /// 0.43/0.47/0.48/0.53 → 0.43/0.37/0.48/0.45 s; `paper-sine` σ +0.8/+0.4/
    /// +0.8/+0.1 °/s (its 6e-7 and 7e-6 W·cm⁻² levels); `paper-flight` σ
    /// 9.5/9.9/9.6/9.4 → 9.0/9.5/10.0/9.1 °/s. At 0.003 `paper-sine` kept its σ
    /// (±0.1 °/s but +0.5 at seed 3) and the recovery reached 0.50–0.53 s at
    /// seeds 3–4.
    pub min_std: f64,
    /// Holds the running sums in `i64` instead of integer-valued `f64` ([`crate::xcorr::Acc`]):
    /// as exact and drift-free, for microcontrollers without a double-precision FPU
    /// (Cortex-M4F), where it makes the sliding sums integer adds and multiplies and forms each
    /// lag's N·Σuv − Σu·Σv exactly before one conversion. \[D\] false.
    pub integer_sums: bool,
    /// Drops an argmax when the other direction's best ρ passes ρ_min too
    /// ([`crate::xcorr::Hit::ambiguous`]). \[D\] true.
    pub reject_ambiguous: bool,
    /// Smallest peak contrast `(1 − ρ₀)/(1 − ρ)` of a hit: how much better the delay fits than
    /// no delay at all ([`crate::xcorr::Hit::rho_zero`]). \[D\] 3: measured on every `check`
    /// scenario's per-LMS measurements, it drops ≤ 0.1 % of those within 30 % of the truth
    /// (paper-steps' 1000 °/s, whose delay is 4 samples: 0.08 %) and 22 % of the wrong ones in
    /// two SITL holds replayed offline (ArduCopter, PX4). 0 disables it.
    pub min_peak_contrast: f64,
}

impl Default for XcorrConfig {
    fn default() -> Self {
        XcorrConfig {
            window_s: 0.14,
            of_min_dps: 10.0,
            of_max_dps: 1200.0,
            of_step_dps: 5.0,
            rho_min: 0.99,
            decimation: None,
            hybrid_min_rate_hz: 250.0,
            min_std: 0.002,
            integer_sums: false,
            reject_ambiguous: true,
            min_peak_contrast: 3.0,
        }
    }
}

/// Everything the [`crate::Estimator`] needs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EstimatorConfig {
    /// Inter-pixel angle Δφ, degrees. \[P\] §2: 4.3°.
    pub delta_phi_deg: f64,
    /// Band-pass high-pass corner, Hz. \[P\] §3.1: 3 Hz.
    pub highpass_hz: f64,
    /// Band-pass low-pass corner (2nd-order Butterworth), Hz. \[P\] §3.1: 30 Hz.
    pub lowpass_hz: f64,
    /// Delay of the band-passed signals behind the light, s: measurements are stamped this much
    /// before the moment their pixel signals describe. \[D\] 0.01 s: the 30 Hz Butterworth
    /// low-pass's group delay (√2/(2π·30 Hz) = 7.5 ms) plus the 3 Hz high-pass's at ≈ 12 Hz.
    pub filter_delay_s: f64,
    /// Light-change gate: a sample where the band-passed common mode of the 12 pixels (their
    /// mean `c`) carries more than this many times the energy of their differences (`c² > k·d²`,
    /// `d²` their variance about `c`) and exceeds [`XcorrConfig::min_std`] is a light change, not
    /// motion (a step, the adaptation's recovery from it, a light ramp while little moves); every
    /// time-of-travel measurement whose window or pair spans such a sample is dropped. \[D\] 100:
    /// measured on the simulator (band-passed signals), a 2–3-decade step gives `c²/d²` of
    /// 130–800 for ≈ 0.2 s; texture in motion stays below 1 at the 90th percentile, but the
    /// paper's printed pattern, whose features are as large as the array, reaches 47 (99.9th
    /// percentile; 8 samples above 60 in `paper-steps`, none above 100). 0 disables it (and
    /// [`EstimatorConfig::light_step_decades`], the gate's other test, is separate).
    pub light_gate_ratio: f64,
    /// Instant-step test of the light-change gate: when, over 5 ms
    /// ([`crate::estimator::LIGHT_STEP_SPAN_S`]), every pixel's raw value moved the same way and
    /// their logits ln(V/(1 − V)) by this many decades of light on average, the light stepped,
    /// and the gate holds for [`crate::estimator::LIGHT_STEP_HOLD_S`]. A Michaelis–Menten
    /// pixel's logit moves by exactly the light's Δln E at a step (the adaptation σ has not
    /// moved yet), whatever the texture under it; texture moves a pixel's logit by at most ≈ 0.8
    /// per ms, the 12 never together, and a 30 % flicker by 0.36. The ratio test above misses
    /// a step under a high-contrast texture: each pixel's response to it is as large as its own
    /// level, so their differences carry the texture's contrast (`light-steps-50` seed 3's
    /// −3-decade step never reached a ratio of 100, and the pairs then matched the ringing at
    /// 430–825 °/s with ρ = 1.00). \[D\] 1.5 decades: a smaller step's ringing is the ratio
    /// test's and the zero-delay common mode's (`light-steps-*`' ±1-decade steps lost no flow
    /// with them alone). 0 disables it.
    pub light_step_decades: f64,
    /// Energy-transient test: a cross-correlation measurement is dropped when its two pixels'
    /// band-passed energy over the last correlation window (`xcorr.window_s`, leaky) is more
    /// than this many times their energy over the last [`crate::estimator::ENERGY_MEMORY_S`]:
    /// an edge far stronger than the texture — a shadow's — has entered the pair, and its own
    /// motion (the shadow's, not the ground's) would set the match. Not for thresholding,
    /// whose crossings come where the energy peaks (`check --method threshold`: with it,
    /// `paper-flight` valid 61.5 → 54.3 %). \[D\] 3.5. Measured (`check --scenario all --seed
    /// N`, N = 1…4, off → on): `shadow-sweep` wrong 1.3/3.8/1.4/1.8 → 0.6/0.5/0.0/1.5 %, CV
    /// 0.143/0.243/0.100/0.152 → 0.116/0.105/0.016/0.132; `paper-flight` valid −1.1 points at
    /// seeds 1–3 (σ within 0.1 °/s); at 3, `flicker-pwm` fails at seed 1 (94.3 % valid,
    /// limit 94.4); at 4 `shadow-sweep` seed 2 keeps 3.0 % wrong. The README's known limits
    /// have the rest. 0 disables it.
    pub max_energy_ratio: f64,
    /// Quality factor of the notches at the mains flicker frequencies, 100 and 120 Hz, after
    /// the band-pass ([`crate::bandpass::NotchCoeffs`]); each only where it is below 0.45·Fe.
    /// \[D\] 5 (−3 dB over 90–110 Hz and 108–132 Hz; the 3–30 Hz band within 1 %; both pixels of
    /// an LMS get the same filter, so the time of travel is unchanged). Measured by `check`:
    /// `flicker-100` bias +4.9 → 0.0 °/s at 100 °/s, `flicker-120` +2.5 → 0.0, `flicker-100-10`
    /// +2.1 → 0.0, the other scenarios within the README's figures (known limits, flicker). The
    /// rig scenarios' 5 % flicker had been hiding time of travel's chance matches in hover; with
    /// the notches they came back as under a steady light, which
    /// [`crate::rig::RigConfig::slow_veto_along_sigmas`] answers. 0 disables them.
    pub mains_notch_q: f64,
    /// Common-mode rejection: when the band-passed common mode of the 12 pixels carries, on a
    /// 0.5 s average, more than this many times the energy of their differences, something that
    /// is not motion moves all pixels together for longer than a light step does — flicker
    /// aliased into the band (an LED's ≈ 1 kHz PWM sampled at 1 kHz lands at a few Hz), a
    /// flickering or pulsing source — and the common mode is subtracted from every band-passed
    /// pixel before time of travel reads them. \[D\] 0 (off): since the zero-delay test
    /// ([`EstimatorConfig::flicker_ratio`]) it only ever acts where that test finds the common
    /// mode's structure to be motion's — large features moving, e.g. after a light step at
    /// 800 °/s — and removes the signal there (`check`: with it at 5, `light-steps-800` valid
    /// 96.5 → 87.1 %, CV 0.004 → 0.027, every other scenario the same). Its energy ratio as
    /// measured: 130–800 for ≈ 0.2 s after a 2–3-decade step, ≤ 47 for the paper's printed
    /// pattern in honest motion.
    pub common_mode_ratio: f64,
    /// Light that changes — flicker aliased into the band, a pulsing source, the adaptation's
    /// recovery after a step: the common mode is subtracted (each pixel its own share, its
    /// regression on it) while it carries more than this many times the differences' energy
    /// on a 0.5 s average *and* it reaches every pixel with no delay
    /// ([`EstimatorConfig::flicker_zero_delay`]). \[D\] 0.5 (0 disables the test).
    pub flicker_ratio: f64,
    /// The zero-delay test: in motion a pixel's difference from its row's mean is its lead or
    /// lag times the mean's change (a moving feature reaches the pixels one after the other),
    /// under light that changes it is its gain's difference times the mean itself (the light
    /// reaches every pixel at once). The test holds while the differences' energy explained by
    /// the rows' means (0.5 s) exceeds this many times the energy explained by their change.
    /// \[D\] 0.3 (`check --scenario all`: 0.15–0.3 read alike — 0.15 takes `shadow-sweep` to
    /// 2.0 % wrong but costs `light-steps-200` 1.4 points of valid share; at 0.5 `flicker-pwm`
    /// falls from 95.5 to 93.0 % valid, at 1.0 to 33 % with 63 % wrong).
    pub flicker_zero_delay: f64,
    /// Takes a spectral line out of the band-passed pixels' common mode while one is locked
    /// ([`crate::line`]): flicker aliased into the band at one frequency (an LED's ≈ 1 kHz PWM
    /// sampled at ≈ 1 kHz), too weak for the energy tests above to see. \[D\] true.
    pub line_cancel: bool,
    /// Runs the per-sample front end — band-pass, light gate, common mode, hysteresis — in
    /// `f32` instead of `f64` ([`crate::signal`]): for a microcontroller with a single-precision
    /// FPU (Cortex-M4F), where it takes thresholding at 1 kHz from 49.6 % to 4.56 % of a 168 MHz
    /// core (`cargo run --release -p totflow-firmware -- bench`). Crossing times, Δt, OF and the
    /// cross-correlation's exact integer sums stay `f64`. \[D\] false (`f64`, the reference every
    /// figure of the README is measured with).
    pub single_precision: bool,
    /// Method(s) to run. \[D\] cross-correlation, the more precise one (Table 1).
    pub method: Method,
    /// The LMSs: the paper's 10 rows, or with the hexagonal lattice's 11 diagonal pairs
    /// (`two-axis.md`, `--lms hex`). \[D\] rows.
    pub lms: crate::retina::LmsSet,
    /// Thresholding parameters.
    pub threshold: ThresholdConfig,
    /// Cross-correlation parameters.
    pub xcorr: XcorrConfig,
    /// The slow-motion method on the raw pixels (hover, 0…30 °/s; [`crate::slow`]).
    pub slow: crate::slow::SlowConfig,
    /// Nominal sampling rate, Hz. `None` \[D\]: derived from the timestamps
    /// (locked on the first [`EstimatorConfig::lock_intervals`] intervals and
    /// refined while running). `Some` fixes it (and sizes buffers for it).
    pub fe_hz: Option<f64>,
    /// Lowest sampling rate accepted, Hz. \[P\] the paper ran 100 Hz…1 kHz; \[D\] 100.
    pub min_fe_hz: f64,
    /// Highest sampling rate accepted, Hz; buffers are sized for it when
    /// `fe_hz` is `None`. \[D\] 2 kHz.
    pub max_fe_hz: f64,
    /// Sample intervals averaged to lock the rate. \[D\] 16.
    pub lock_intervals: u32,
    /// Timestamp jitter tolerated on each sample, µs. \[D\] ±100 µs. An interval
    /// is classified to the nearest whole number of periods; jitter must stay
    /// below half a period.
    pub jitter_us: i64,
    /// Gaps of up to this many missing samples are filled by linear
    /// interpolation of the raw pixel values (no measurement is emitted on a
    /// filled sample); longer gaps reset the detectors. \[D\] 4.
    pub max_fill_samples: u32,
    /// Consecutive samples with a timestamp at or before the previous one
    /// after which the estimator accepts the new time base (a board reset)
    /// and restarts. \[D\] 16.
    pub backwards_restart: u32,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            delta_phi_deg: 4.3,
            highpass_hz: 3.0,
            lowpass_hz: 30.0,
            filter_delay_s: 0.01,
            light_gate_ratio: 100.0,
            light_step_decades: 1.5,
            max_energy_ratio: 3.5,
            mains_notch_q: 5.0,
            common_mode_ratio: 0.0,
            flicker_ratio: 0.5,
            flicker_zero_delay: 0.3,
            line_cancel: true,
            single_precision: false,
            method: Method::Xcorr,
            lms: crate::retina::LmsSet::Rows,
            threshold: ThresholdConfig::default(),
            xcorr: XcorrConfig::default(),
            slow: crate::slow::SlowConfig::default(),
            fe_hz: None,
            min_fe_hz: 100.0,
            max_fe_hz: 2000.0,
            lock_intervals: 16,
            jitter_us: 100,
            max_fill_samples: 4,
            backwards_restart: 16,
        }
    }
}

/// A configuration that cannot work, with the field that is wrong.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A field is out of its valid range.
    #[error("invalid configuration: {field} = {value} ({why})")]
    Invalid {
        /// The field's name, as in the config struct.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What range is expected.
        why: &'static str,
    },
}

fn check(ok: bool, field: &'static str, value: f64, why: &'static str) -> Result<(), ConfigError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::Invalid { field, value, why })
    }
}

impl EstimatorConfig {
    /// Checks every field; the [`crate::Estimator`] only accepts a valid config.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.slow.validate()?;
        check(
            (0.0..=0.5).contains(&self.filter_delay_s),
            "filter_delay_s",
            self.filter_delay_s,
            "0…0.5 s",
        )?;
        check(
            self.mains_notch_q == 0.0 || (0.5..=50.0).contains(&self.mains_notch_q),
            "mains_notch_q",
            self.mains_notch_q,
            "0 (off) or 0.5…50",
        )?;
        check(
            (0.0..=10.0).contains(&self.light_step_decades),
            "light_step_decades",
            self.light_step_decades,
            "0 (off) … 10 decades",
        )?;
        check(
            self.light_gate_ratio >= 0.0 && self.light_gate_ratio <= 1e6,
            "light_gate_ratio",
            self.light_gate_ratio,
            "0 (off) or a ratio ≤ 1e6",
        )?;
        check(
            self.max_energy_ratio == 0.0 || (1.0..=1e6).contains(&self.max_energy_ratio),
            "max_energy_ratio",
            self.max_energy_ratio,
            "0 (off) or a ratio of 1…1e6",
        )?;
        for (ok, name, v) in [
            (
                (0.0..=1e6).contains(&self.common_mode_ratio),
                "common_mode_ratio",
                self.common_mode_ratio,
            ),
            (
                (0.0..=1e6).contains(&self.flicker_ratio),
                "flicker_ratio",
                self.flicker_ratio,
            ),
        ] {
            check(ok, name, v, "0 (off) or a ratio ≤ 1e6")?;
        }
        check(
            self.flicker_zero_delay > 0.0 && self.flicker_zero_delay <= 1e6,
            "flicker_zero_delay",
            self.flicker_zero_delay,
            "a ratio in (0, 1e6]",
        )?;
        let t = &self.threshold;
        let x = &self.xcorr;
        check(
            self.delta_phi_deg > 0.0 && self.delta_phi_deg < 90.0,
            "delta_phi_deg",
            self.delta_phi_deg,
            "0 < Δφ < 90°",
        )?;
        check(
            self.min_fe_hz >= 10.0,
            "min_fe_hz",
            self.min_fe_hz,
            ">= 10 Hz",
        )?;
        check(
            self.max_fe_hz >= self.min_fe_hz && self.max_fe_hz <= 20_000.0,
            "max_fe_hz",
            self.max_fe_hz,
            "min_fe_hz..=20000 Hz",
        )?;
        if let Some(fe) = self.fe_hz {
            check(
                fe >= self.min_fe_hz && fe <= self.max_fe_hz,
                "fe_hz",
                fe,
                "within min_fe_hz..=max_fe_hz",
            )?;
        }
        // The low-pass corner must stay below Nyquist at the lowest rate.
        check(
            self.highpass_hz > 0.0 && self.highpass_hz < self.lowpass_hz,
            "highpass_hz",
            self.highpass_hz,
            "0 < highpass < lowpass",
        )?;
        check(
            self.lowpass_hz < 0.45 * self.min_fe_hz,
            "lowpass_hz",
            self.lowpass_hz,
            "below 0.45 × min_fe_hz (Nyquist)",
        )?;
        check(
            self.lock_intervals >= 2 && self.lock_intervals <= 10_000,
            "lock_intervals",
            self.lock_intervals as f64,
            "2..=10000",
        )?;
        check(
            self.jitter_us >= 0 && (self.jitter_us as f64) < 0.25e6 / self.max_fe_hz,
            "jitter_us",
            self.jitter_us as f64,
            "0 ≤ jitter < a quarter period at max_fe_hz",
        )?;
        check(
            self.max_fill_samples <= 64,
            "max_fill_samples",
            self.max_fill_samples as f64,
            "0..=64",
        )?;
        check(
            self.backwards_restart >= 1,
            "backwards_restart",
            self.backwards_restart as f64,
            ">= 1",
        )?;
        check(
            t.full_scale > 0.0,
            "threshold.full_scale",
            t.full_scale,
            "> 0",
        )?;
        check(
            t.high_frac > 0.0 && t.high_frac < 1.0,
            "threshold.high_frac",
            t.high_frac,
            "0..1",
        )?;
        check(
            t.low_of_high >= 0.0 && t.low_of_high < 1.0,
            "threshold.low_of_high",
            t.low_of_high,
            "0 ≤ low < 1 (fraction of high)",
        )?;
        check(
            t.dt_min_s >= 0.0 && t.dt_min_s < t.dt_max_s,
            "threshold.dt_min_s",
            t.dt_min_s,
            "0 ≤ dt_min < dt_max",
        )?;
        check(
            t.dt_max_s <= 10.0,
            "threshold.dt_max_s",
            t.dt_max_s,
            "≤ 10 s",
        )?;
        if let Some(n) = t.median {
            check(
                n % 2 == 1 && (3..=15).contains(&n),
                "threshold.median",
                n as f64,
                "odd, 3..=15",
            )?;
        }
        check(
            x.window_s > 0.0 && x.window_s <= 2.0,
            "xcorr.window_s",
            x.window_s,
            "0 < Tw ≤ 2 s",
        )?;
        check(
            x.of_min_dps > 0.0 && x.of_min_dps < x.of_max_dps,
            "xcorr.of_min_dps",
            x.of_min_dps,
            "0 < of_min < of_max",
        )?;
        check(
            x.of_step_dps > 0.0 && x.of_step_dps <= x.of_max_dps - x.of_min_dps,
            "xcorr.of_step_dps",
            x.of_step_dps,
            "0 < step ≤ of_max − of_min",
        )?;
        let g = (x.of_max_dps - x.of_min_dps) / x.of_step_dps;
        check(
            g <= 4096.0,
            "xcorr.of_step_dps",
            x.of_step_dps,
            "at most 4096 grid points per sign",
        )?;
        check(
            self.delta_phi_deg / x.of_min_dps <= 5.0,
            "xcorr.of_min_dps",
            x.of_min_dps,
            "longest delay Δφ/of_min ≤ 5 s",
        )?;
        check(
            x.rho_min > 0.0 && x.rho_min < 1.0,
            "xcorr.rho_min",
            x.rho_min,
            "0 < ρ_min < 1",
        )?;
        check(
            x.min_std >= 0.0 && x.min_std < 0.5,
            "xcorr.min_std",
            x.min_std,
            "0 ≤ min_std < 0.5 (fraction of full scale)",
        )?;
        check(
            x.min_peak_contrast.is_finite() && (0.0..=1000.0).contains(&x.min_peak_contrast),
            "xcorr.min_peak_contrast",
            x.min_peak_contrast,
            "0 ≤ contrast ≤ 1000 (0 = off)",
        )?;
        if let Some(d) = x.decimation {
            check(
                (1..=100).contains(&d),
                "xcorr.decimation",
                d as f64,
                "1..=100",
            )?;
        }
        check(
            x.hybrid_min_rate_hz >= self.min_fe_hz.min(100.0),
            "xcorr.hybrid_min_rate_hz",
            x.hybrid_min_rate_hz,
            ">= 100 Hz (or min_fe_hz)",
        )?;
        Ok(())
    }

    /// The cross-correlation decimation factor at sampling rate `fe_hz`.
    pub fn xcorr_decimation(&self, fe_hz: f64) -> u32 {
        if let Some(d) = self.xcorr.decimation {
            return d;
        }
        match self.method {
            Method::Hybrid => {
                let d = libm::floor(fe_hz / self.xcorr.hybrid_min_rate_hz) as u32;
                d.max(1)
            }
            _ => 1,
        }
    }

    /// Whether thresholding interpolates crossing times at `fe_hz`.
    pub fn threshold_interpolates(&self, fe_hz: f64) -> bool {
        match self.threshold.interpolation {
            Interpolation::On => true,
            Interpolation::Off => false,
            Interpolation::Auto => fe_hz < 999.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_papers() {
        let c = EstimatorConfig::default();
        c.validate().unwrap();
        assert_eq!(c.delta_phi_deg, 4.3);
        assert_eq!(c.threshold.dt_max_s, 0.717);
        assert_eq!(c.xcorr.window_s, 0.14);
        assert_eq!(c.xcorr.rho_min, 0.99);
    }

    #[test]
    fn bad_fields_are_named() {
        let mut c = EstimatorConfig::default();
        c.xcorr.rho_min = 1.5;
        match c.validate() {
            Err(ConfigError::Invalid { field, .. }) => assert_eq!(field, "xcorr.rho_min"),
            other => panic!("{other:?}"),
        }
        let mut c = EstimatorConfig::default();
        c.threshold.median = Some(4);
        assert!(c.validate().is_err());
        let c = EstimatorConfig {
            delta_phi_deg: f64::NAN,
            ..Default::default()
        };
        assert!(c.validate().is_err());
        let c = EstimatorConfig {
            fe_hz: Some(50.0),
            ..Default::default()
        };
        assert!(c.validate().is_err());
    }

    #[test]
    fn hybrid_decimation_keeps_250hz() {
        let c = EstimatorConfig {
            method: Method::Hybrid,
            ..Default::default()
        };
        assert_eq!(c.xcorr_decimation(1000.0), 4);
        assert_eq!(c.xcorr_decimation(500.0), 2);
        assert_eq!(c.xcorr_decimation(250.0), 1);
        assert_eq!(c.xcorr_decimation(100.0), 1);
        let c = EstimatorConfig::default();
        assert_eq!(c.xcorr_decimation(1000.0), 1);
    }
}
