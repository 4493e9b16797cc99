//! The sample and ground-truth types that leave the simulator.

/// Number of Michaelis–Menten pixels of the M²APix retina (paper §2).
pub const N_PIXELS: usize = 12;

/// Full-scale code of the 10-bit ADC: a code `c` is the normalised output `c / ADC_FULL_SCALE`.
pub const ADC_FULL_SCALE: u16 = 1023;

/// One retina sample: time and the 12 pixel outputs normalised to [0, 1] (V / Vmax), pixel order of
/// `retina-and-algorithms.md` (`p0..p5` row A, `p6..p11` row B).
///
/// Values outside [0, 1] or NaN occur only when the simulator's glitch injection is on: they are the
/// malformed input a reader must reject.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Sample time, seconds.
    pub t_s: f64,
    /// Normalised pixel outputs.
    pub v: [f32; N_PIXELS],
}

/// Flight-specific ground truth (paper §5: the OF a downward sensor sees comes from the forward speed,
/// the height and the pitch rate).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightTruth {
    /// Body pitch rate q, nose-up positive (right-hand about body y, FRD), degrees per second.
    pub pitch_rate_dps: f64,
    /// Yaw rate r (right-hand about body z, down), degrees per second.
    pub yaw_rate_dps: f64,
    /// Height above the ground, metres.
    pub height_m: f64,
    /// Forward speed along body x, metres per second.
    pub speed_m_s: f64,
}

/// Ground truth at one sample time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    /// Time, seconds (the sample's time).
    pub t_s: f64,
    /// True optical flow along the retina's x axis, signed (positive: p0 sees a contrast before p1).
    pub of_dps: f64,
    /// Image displacement s(t) = ∫ OF dt since t = 0, degrees.
    pub displacement_deg: f64,
    /// Irradiance at the centre of the array (what a photodiode beside the sensor reads, no flicker),
    /// W·cm⁻².
    pub irradiance_w_cm2: f64,
    /// Viewing distance (pattern distance or height), metres.
    pub distance_m: f64,
    /// Phase label of the scenario (`pattern`, `arc`, `hover-yaw`, `straight`, …).
    pub phase: &'static str,
    /// Flight quantities, for flight scenarios.
    pub flight: Option<FlightTruth>,
}

impl Sample {
    /// A sample from 10-bit ADC codes (`code / 1023`); codes above full scale give values above 1.
    pub fn from_codes(t_s: f64, codes: &[u16; N_PIXELS]) -> Self {
        let mut v = [0.0f32; N_PIXELS];
        for (v, &c) in v.iter_mut().zip(codes) {
            *v = f32::from(c) / f32::from(ADC_FULL_SCALE);
        }
        Self { t_s, v }
    }

    /// True when every value is a number in [0, 1].
    pub fn is_valid(&self) -> bool {
        self.t_s.is_finite() && self.v.iter().all(|v| (0.0..=1.0).contains(v))
    }
}
