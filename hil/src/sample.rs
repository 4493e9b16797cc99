//! The sample and ground-truth types that leave the simulator. The sample is the core's one
//! sample type ([`totflow_core::Sample`], time in µs), the same the estimator, the wire codecs
//! and the bridge use.

pub use totflow_core::Sample;
pub use totflow_core::retina::N_PIXELS;
pub use totflow_core::wire::frame::ADC_FULL_SCALE;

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
