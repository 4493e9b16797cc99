//! The Michaelis–Menten pixels (paper §2, Mafrica 2015) with one shared adaptation signal, plus the
//! sensor's imperfections: dark current, shot noise, per-pixel gain mismatch and the ADC.
//!
//! `σ(t) = LPF₁(mean_k I_k; τ)`, `V_k = I_kⁿ / (I_kⁿ + σⁿ)`. With `I = E·R` and `σ ≈ E·R̄` the output
//! `R/(R + R̄)` does not depend on E: that is the auto-adaptation. The dark current `I_d` adds to every
//! photocurrent, so when `E·R ≪ I_d` the contrast shrinks by `E·R̄ / (E·R̄ + I_d)` while the shot noise
//! (∝ √I) does not: the signal sinks into noise around 1e-6 W·cm⁻², as the paper reports (§6).
//!
//! **Where the low-pass acts** ([`Adaptation`]): by default in the log domain, `σ = exp(LPF₁(ln mean I))`.
//! The spec writes `LPF₁(mean I)`; for small variations (texture, flicker, bands) the two agree to first
//! order, but after a −3-decade step a linear filter leaves a mid-grey pixel at 1/3 instead of 1/2 even
//! after τ·ln(1000) ≈ 7 τ (σ must decay 1000-fold), while the paper's sensor recovers from ±3-decade steps
//! (Mafrica 2015) — which is what a capacitor on a subthreshold transistor's gate (a voltage ∝ ln I)
//! does. \[D\] `LogDomain`; `Linear` is kept as an option.
//!
//! The pixel model is continuous time: [`PixelArray::adapt`] advances σ by an exact first-order step
//! for any dt, and [`PixelArray::sample`] turns photocurrents into ADC codes at a sampling instant.

use crate::rng::Rng;
use crate::sample::{ADC_FULL_SCALE, N_PIXELS};

/// Domain in which the adaptation signal is low-pass filtered (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Adaptation {
    /// `σ = LPF₁(mean I)`.
    Linear,
    /// `σ = exp(LPF₁(ln mean I))`. \[D\]
    LogDomain,
}

/// Pixel and ADC parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct PixelConfig {
    /// Adaptation time constant τ, s. \[P\] §2: 0.5 s (47 nF external capacitor).
    pub tau_s: f64,
    /// Where the adaptation low-pass acts. \[D\] `LogDomain`.
    pub adaptation: Adaptation,
    /// Michaelis–Menten exponent n. \[D\] 1.
    pub mm_exponent: f64,
    /// Dark current as an equivalent irradiance, W·cm⁻². \[D\] 1e-6 (the paper's lower limit, §6).
    pub dark_w_cm2: f64,
    /// Shot-noise quantum: the photocurrent's noise variance per sample is `I · q`, in W·cm⁻² × W·cm⁻².
    /// \[D\] 5e-9: on the default natural scene at 100 °/s the per-sample SNR (signal std / noise std,
    /// before any band-pass; measured by `tests/sim.rs`) is 0.7 at 6e-7 W·cm⁻², 4.5 at 7e-6 and 46 at
    /// 7e-4. With the dark current this reproduces the paper (§4.2, §6): good down to 7e-6, strongly
    /// deteriorated at 6e-7 (no usable signal near 1e-6).
    pub shot_quantum_w_cm2: f64,
    /// Standard deviation of the per-pixel gain mismatch (fixed pattern), relative. \[D\] 1 %.
    pub gain_mismatch: f64,
    /// ADC resolution, bits. \[D\] 10 (codes 0..=1023).
    pub adc_bits: u32,
    /// ADC noise before quantisation, LSB rms. \[D\] 0.5 LSB: with the 0.29 LSB quantisation noise this
    /// leaves ≈ 9 effective bits.
    pub adc_noise_lsb: f64,
}

impl Default for PixelConfig {
    fn default() -> Self {
        Self {
            tau_s: 0.5,
            adaptation: Adaptation::LogDomain,
            mm_exponent: 1.0,
            dark_w_cm2: 1e-6,
            shot_quantum_w_cm2: 5e-9,
            gain_mismatch: 0.01,
            adc_bits: 10,
            adc_noise_lsb: 0.5,
        }
    }
}

impl PixelConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.tau_s > 0.0 && self.mm_exponent > 0.0) {
            return Err("pixel.tau_s and pixel.mm_exponent must be > 0".into());
        }
        if !(self.dark_w_cm2 >= 0.0 && self.shot_quantum_w_cm2 >= 0.0 && self.adc_noise_lsb >= 0.0)
        {
            return Err("pixel noise parameters must be ≥ 0".into());
        }
        if !(0.0..0.3).contains(&self.gain_mismatch) {
            return Err("pixel.gain_mismatch must be in [0, 0.3)".into());
        }
        if self.adc_bits != 10 {
            return Err(
                "pixel.adc_bits: only 10-bit codes are supported (replay and frame formats)".into(),
            );
        }
        Ok(())
    }
}

/// State of the 12 pixels.
#[derive(Debug, Clone)]
pub struct PixelArray {
    cfg: PixelConfig,
    gains: [f64; N_PIXELS],
    sigma_w_cm2: Option<f64>,
}

impl PixelArray {
    /// New array; the gain mismatch is drawn from `rng` once (fixed pattern).
    pub fn new(cfg: PixelConfig, rng: &mut Rng) -> Self {
        let mut gains = [1.0; N_PIXELS];
        for g in &mut gains {
            *g = (1.0 + cfg.gain_mismatch * rng.normal()).max(0.1);
        }
        Self {
            cfg,
            gains,
            sigma_w_cm2: None,
        }
    }

    /// Photocurrents (irradiance-equivalent W·cm⁻², noise-free) for the light reaching each pixel:
    /// gain × light + dark current.
    pub fn photocurrents(&self, light_w_cm2: &[f64; N_PIXELS], out: &mut [f64; N_PIXELS]) {
        for k in 0..N_PIXELS {
            out[k] = self.gains[k] * light_w_cm2[k] + self.cfg.dark_w_cm2;
        }
    }

    /// Advance the adaptation signal by dt with the mean photocurrent held over the step (exact
    /// first-order low-pass). The first call initialises σ to the mean: the sensor was on and adapted.
    pub fn adapt(&mut self, mean_current_w_cm2: f64, dt_s: f64) {
        self.sigma_w_cm2 = Some(match self.sigma_w_cm2 {
            None => mean_current_w_cm2,
            Some(s) => {
                let a = 1.0 - libm::exp(-dt_s / self.cfg.tau_s);
                match self.cfg.adaptation {
                    Adaptation::Linear => s + a * (mean_current_w_cm2 - s),
                    Adaptation::LogDomain => {
                        // Currents are > 0 whenever the dark current is; guard the logarithm anyway.
                        let (ls, lm) = (
                            libm::log(s.max(1e-30)),
                            libm::log(mean_current_w_cm2.max(1e-30)),
                        );
                        libm::exp(ls + a * (lm - ls))
                    }
                }
            }
        });
    }

    /// Current adaptation signal σ, W·cm⁻² (None before the first `adapt`).
    pub fn sigma_w_cm2(&self) -> Option<f64> {
        self.sigma_w_cm2
    }

    /// Noise-free Michaelis–Menten output of one photocurrent.
    pub fn mm(&self, current_w_cm2: f64) -> f64 {
        let sigma = self.sigma_w_cm2.unwrap_or(current_w_cm2);
        let n = self.cfg.mm_exponent;
        if n == 1.0 {
            current_w_cm2 / (current_w_cm2 + sigma)
        } else {
            let a = libm::pow(current_w_cm2, n);
            a / (a + libm::pow(sigma, n))
        }
    }

    /// Sample all pixels: shot noise on each photocurrent, MM, ADC noise, quantisation to 10-bit codes.
    pub fn sample(&self, currents: &[f64; N_PIXELS], rng: &mut Rng) -> [u16; N_PIXELS] {
        let full = f64::from(ADC_FULL_SCALE);
        let mut codes = [0u16; N_PIXELS];
        for (code, &i) in codes.iter_mut().zip(currents) {
            let noisy = (i + libm::sqrt(i * self.cfg.shot_quantum_w_cm2) * rng.normal()).max(0.0);
            let v = self.mm(noisy);
            let c = v * full + self.cfg.adc_noise_lsb * rng.normal();
            *code = libm::round(c).clamp(0.0, full) as u16;
        }
        codes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_is_light_independent_once_adapted() {
        let cfg = PixelConfig {
            dark_w_cm2: 0.0,
            gain_mismatch: 0.0,
            ..PixelConfig::default()
        };
        let mut rng = Rng::new(1);
        let reflectance = [0.2, 0.6];
        let mut outs = Vec::new();
        for e in [1e-5, 1e-3, 1e-1] {
            let mut p = PixelArray::new(cfg.clone(), &mut rng);
            p.adapt(e * 0.4, 0.001);
            outs.push([p.mm(e * reflectance[0]), p.mm(e * reflectance[1])]);
        }
        for o in &outs {
            assert!((o[0] - outs[0][0]).abs() < 1e-12 && (o[1] - outs[0][1]).abs() < 1e-12);
        }
        assert!((outs[0][0] - 0.2 / 0.6).abs() < 1e-12);
    }

    /// Output of a mid-grey pixel (R = R̄) t seconds after a step of the light by `decades`.
    fn after_step(adaptation: Adaptation, decades: f64, t_s: f64) -> f64 {
        let cfg = PixelConfig {
            adaptation,
            dark_w_cm2: 0.0,
            gain_mismatch: 0.0,
            ..PixelConfig::default()
        };
        let mut p = PixelArray::new(cfg, &mut Rng::new(1));
        let e0 = 1e-2;
        let e1 = e0 * 10f64.powf(decades);
        p.adapt(e0, 0.0);
        let dt = 1e-3;
        for _ in 0..(t_s / dt).round() as usize {
            p.adapt(e1, dt);
        }
        p.mm(e1)
    }

    #[test]
    fn log_domain_adaptation_recovers_from_3_decade_steps_both_ways_in_a_few_tau() {
        // Adapted, a mid-grey pixel sits at 0.5.
        for decades in [3.0, -3.0] {
            let v = after_step(Adaptation::LogDomain, decades, 4.0 * 0.5);
            assert!((v - 0.5).abs() < 0.05, "{decades:+} decades: {v} after 4 τ");
            let early = after_step(Adaptation::LogDomain, decades, 0.01);
            assert!(
                (early - 0.5).abs() > 0.45,
                "{decades:+} decades: {early} just after"
            );
        }
        // The linear filter recovers from the up-step but not from the down-step: σ must decay
        // 1000-fold, σ = I·(1 + 999·e^(−t/τ)), so after τ·ln(1000) ≈ 7 τ a mid-grey pixel is only at 1/3.
        assert!((after_step(Adaptation::Linear, 3.0, 2.0) - 0.5).abs() < 0.05);
        let down = after_step(Adaptation::Linear, -3.0, 2.0);
        assert!(down < 0.1, "linear, −3 decades: {down} after 4 τ");
        let later = after_step(Adaptation::Linear, -3.0, 0.5 * 1000f64.ln());
        assert!(
            (later - 1.0 / 3.0).abs() < 0.01,
            "linear, −3 decades: {later} after τ·ln 1000"
        );
    }
}
