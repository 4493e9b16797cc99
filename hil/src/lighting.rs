//! Lighting: the irradiance falling on the scene, in W·cm⁻², as a function of time and scene position.
//!
//! `E(t, ξ) = base(t) · bands(t, ξ) · (1 + m·cos(2π·f_flicker·t))`:
//! - `base(t)`: keyframes, interpolated log-linearly (two keyframes at the same time make a step);
//! - bands: bright stripes fixed on the ground/pattern (scene degrees), like daylight through blinds
//!   (paper §5.2), switched on over a time window; being fixed on the scene they move with the image;
//!   or shadows (gain < 1) that may also move over the scene at their own speed (a cloud's or a
//!   walker's shadow: not attached to the texture);
//! - flicker: fluorescent tubes at 100 Hz (twice the mains frequency). \[D\]

use core::f64::consts::PI;

/// A band of light or shadow on the scene (gain > 1 or < 1), fixed on it or moving over it.
#[derive(Debug, Clone, PartialEq)]
pub struct LightBand {
    /// Start of the band in scene coordinates ξ, degrees.
    pub from_deg: f64,
    /// End of the band, degrees.
    pub to_deg: f64,
    /// Irradiance gain inside the band (×).
    pub gain: f64,
    /// Width of the soft edges (cosine ramps), degrees. \[D\] 2°.
    pub edge_deg: f64,
    /// Band present from this time, s.
    pub on_s: f64,
    /// Band gone from this time, s.
    pub off_s: f64,
    /// Speed of the band over the scene, scene degrees per second (0: fixed on the ground, moving
    /// with the image; `from_deg`/`to_deg` are its place at `on_s`). \[D\] 0.
    pub speed_dps: f64,
}

impl LightBand {
    /// A band fixed on the scene, soft edges of `edge_deg`, present from `on_s` to `off_s`.
    pub fn fixed(
        from_deg: f64,
        to_deg: f64,
        gain: f64,
        edge_deg: f64,
        on_s: f64,
        off_s: f64,
    ) -> Self {
        LightBand {
            from_deg,
            to_deg,
            gain,
            edge_deg,
            on_s,
            off_s,
            speed_dps: 0.0,
        }
    }
}

/// Irradiance model.
#[derive(Debug, Clone, PartialEq)]
pub struct Lighting {
    /// (time s, irradiance W·cm⁻²) keyframes, non-decreasing in time.
    pub keyframes: Vec<(f64, f64)>,
    /// Bands of light or shadow.
    pub bands: Vec<LightBand>,
    /// Flicker modulation depth m (0 = none). \[D\] 0 unless the scenario has fluorescent light.
    pub flicker_depth: f64,
    /// Flicker frequency, Hz. \[D\] 100 Hz (50 Hz mains, full-wave).
    pub flicker_hz: f64,
}

impl Lighting {
    /// Constant irradiance, no bands, no flicker.
    pub fn constant(irradiance_w_cm2: f64) -> Self {
        Self {
            keyframes: vec![(0.0, irradiance_w_cm2)],
            bands: Vec::new(),
            flicker_depth: 0.0,
            flicker_hz: 100.0,
        }
    }

    /// Checks the values (positive irradiances, ordered keyframes, depth in [0, 1)).
    pub fn validate(&self) -> Result<(), String> {
        if self.keyframes.is_empty() {
            return Err("lighting needs at least one keyframe".into());
        }
        for w in self.keyframes.windows(2) {
            if w[1].0 < w[0].0 {
                return Err("lighting keyframes must be in time order".into());
            }
        }
        if self
            .keyframes
            .iter()
            .any(|&(t, e)| !(t.is_finite() && e > 0.0 && e.is_finite()))
        {
            return Err("irradiances must be positive numbers".into());
        }
        if !(0.0..1.0).contains(&self.flicker_depth)
            || self.flicker_hz.partial_cmp(&0.0) != Some(core::cmp::Ordering::Greater)
        {
            return Err("flicker depth must be in [0, 1), frequency > 0".into());
        }
        if self.bands.iter().any(|b| {
            !(b.gain > 0.0
                && b.gain.is_finite()
                && b.edge_deg >= 0.0
                && b.to_deg >= b.from_deg
                && b.speed_dps.is_finite())
        }) {
            return Err("bands need gain > 0, edge ≥ 0, to ≥ from, a finite speed".into());
        }
        Ok(())
    }

    /// Base irradiance (no bands, no flicker), W·cm⁻².
    pub fn base_w_cm2(&self, t_s: f64) -> f64 {
        let k = &self.keyframes;
        let i = k.partition_point(|&(t, _)| t <= t_s);
        if i == 0 {
            return k[0].1;
        }
        if i == k.len() {
            return k[k.len() - 1].1;
        }
        let (t0, e0) = k[i - 1];
        let (t1, e1) = k[i];
        if t1 <= t0 {
            return e1;
        }
        let x = (t_s - t0) / (t1 - t0);
        libm::exp(libm::log(e0) + x * (libm::log(e1) - libm::log(e0)))
    }

    /// Gain of the bands at scene position ξ (1 outside every band).
    pub fn band_gain(&self, t_s: f64, xi_deg: f64) -> f64 {
        let mut g = 1.0;
        for b in &self.bands {
            // In the band's own frame (it moves over the scene at `speed_dps`).
            let xi_deg = xi_deg - b.speed_dps * (t_s - b.on_s);
            if t_s < b.on_s
                || t_s >= b.off_s
                || xi_deg < b.from_deg - b.edge_deg / 2.0
                || xi_deg > b.to_deg + b.edge_deg / 2.0
            {
                continue;
            }
            let inside = if b.edge_deg <= 0.0 {
                f64::from(u8::from(xi_deg >= b.from_deg && xi_deg < b.to_deg))
            } else {
                let ramp = |d: f64| 0.5 - 0.5 * libm::cos(PI * (d / b.edge_deg).clamp(0.0, 1.0));
                ramp(xi_deg - b.from_deg + b.edge_deg / 2.0)
                    * ramp(b.to_deg - xi_deg + b.edge_deg / 2.0)
            };
            g *= 1.0 + (b.gain - 1.0) * inside;
        }
        g
    }

    /// Flicker factor at time t.
    pub fn flicker(&self, t_s: f64) -> f64 {
        if self.flicker_depth == 0.0 {
            1.0
        } else {
            1.0 + self.flicker_depth * libm::cos(2.0 * PI * self.flicker_hz * t_s)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keyframes_interpolate_in_log_and_step() {
        let l = Lighting {
            keyframes: vec![(0.0, 1e-4), (2.0, 1e-2), (2.0, 1e-5), (3.0, 1e-5)],
            ..Lighting::constant(1.0)
        };
        assert!((l.base_w_cm2(1.0) - 1e-3).abs() < 1e-12);
        assert!((l.base_w_cm2(2.0) - 1e-5).abs() < 1e-15);
        assert!((l.base_w_cm2(10.0) - 1e-5).abs() < 1e-15);
        assert!(l.validate().is_ok());
    }

    #[test]
    fn band_is_on_only_inside_its_window() {
        let l = Lighting {
            bands: vec![LightBand::fixed(10.0, 20.0, 100.0, 2.0, 1.0, 5.0)],
            ..Lighting::constant(1e-3)
        };
        assert_eq!(l.band_gain(0.5, 15.0), 1.0);
        assert!((l.band_gain(2.0, 15.0) - 100.0).abs() < 1e-9);
        assert_eq!(l.band_gain(2.0, 30.0), 1.0);
        let edge = l.band_gain(2.0, 10.0);
        assert!(edge > 1.0 && edge < 100.0);
    }

    #[test]
    fn a_moving_shadow_moves_over_the_scene_at_its_speed() {
        let l = Lighting {
            bands: vec![LightBand {
                speed_dps: -20.0,
                ..LightBand::fixed(10.0, 20.0, 0.1, 0.0, 1.0, 5.0)
            }],
            ..Lighting::constant(1e-3)
        };
        // At 1 s it spans 10…20°; at 2 s, 20° further down: −10…0°.
        assert!((l.band_gain(1.0, 15.0) - 0.1).abs() < 1e-12);
        assert_eq!(l.band_gain(2.0, 15.0), 1.0);
        assert!((l.band_gain(2.0, -5.0) - 0.1).abs() < 1e-12);
        assert_eq!(l.band_gain(5.0, -65.0), 1.0, "gone at off_s");
        let bad = Lighting {
            bands: vec![LightBand {
                speed_dps: f64::NAN,
                ..LightBand::fixed(10.0, 20.0, 0.1, 0.0, 1.0, 5.0)
            }],
            ..Lighting::constant(1e-3)
        };
        assert!(bad.validate().is_err());
    }
}
