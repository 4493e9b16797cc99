//! From retina optical flow to body flow: the mounting of each retina on the vehicle.
//!
//! Frames (`two-axis.md`, `mavlink.md`): body flow `f = (flow_x, flow_y)` in rad/s, positive for a
//! right-hand rotation about the body x (forward) and y (right) axes, so a pure rotation reports
//! the gyro rates `(p, q)`, forward motion gives `+flow_y`, rightward motion `−flow_x`. A retina
//! facing down with its x axis at yaw ψ from forward (positive towards the right) measures the
//! component of `f` along `u(ψ) = R(ψ)·(0, −1) = (sin ψ, −cos ψ)`: `OF = u·f`.
//!
//! With one retina the component along `u⊥ = R(ψ)·(1, 0) = (cos ψ, sin ψ)` is not measured; it is
//! filled with the rotational flow the body rates predict, `u⊥·(p, q)` — i.e. the assumption of no
//! translation along it — and with 0 when no rates are known.
//!
//! [`Rig`] combines several retinas (and any two-axis observation) into one 2-D body flow by
//! weighted least squares on the normal equations: each observation `z_i = u_i·f + e_i`,
//! `e_i ~ N(0, σ_i²)`, adds `u_i u_iᵀ/σ_i²` to the information matrix `Λ` and `u_i z_i/σ_i²` to
//! `η`; `f = Λ⁻¹η`, its covariance `Λ⁻¹`. A direction along which `Λ` holds (almost) nothing is
//! unmeasured and filled as above. When both directions are measured, that projection solution
//! is refined under time of travel's own law: a retina's rows do not read the component `u·f`
//! of an oblique motion but `|f|²/(u·f)` (the delay between two pixels is `Δφ·(u·f)/|f|²`,
//! `hex-lms.md`; 2× the component at 45°), which is linear in `w = f/|f|²`: when the retinas'
//! time of travel alone spans both axes, closed form, then Gauss–Newton with the slow method's
//! (linear) observations, residuals on `1/OF` with σ `σ/OF²`. Along a retina's axis the two
//! agree; with one retina's rows the projection stands — unless, on a rig of two or more
//! retinas, the slow method (even beyond the speed and σ it is valid at) puts the motion off
//! that retina's axis: its rows then read no projection, and the slow method gives both axes
//! alone (as when time of travel measures nothing; [`RigConfig::slow_direction_max_dps`]).
//! With three or more observations spanning both axes, the one
//! with the largest normalised residual beyond [`RigConfig::reject_sigma`] is dropped (one
//! outlier retina cannot drag the flow) and the rest solved again. Before that, among two or
//! more time-of-travel readings, one more than [`RigConfig::off_axis_max_deg`] off the solved
//! flow's direction is dropped (off its axis a pair's correlation falls, and what still passes
//! the ρ gate there does not follow the law), with body rates even when that leaves one
//! direction measured.
//!
//! With `--lms hex` ([`Rig::with_lms`]) a retina's diagonal pairs are channels of their own,
//! mounted at its yaw plus 120° and 60°: one retina then measures three directions.
//!
//! σ of a retina's fused estimate comes from its quality `q` (0–255), inverting the map
//! `q = 255 / (1 + (σ/σ_ref)²)` with `σ_ref = cv_ref · max(|OF|, 10 °/s)` — the fusion's own
//! relative-precision scale; the rig's quality applies the same map to its weaker measured axis.
//! So one retina keeps its quality, and two orthogonal retinas report the weaker one's.

use nalgebra::{Matrix2, Matrix4, Rotation2, Vector2, Vector4};

use crate::fusion::Estimate;
use crate::lattice::LatticeEvent;
use crate::retina::LmsSet;
use crate::slow::SlowEstimate;
use crate::time::TimeUs;

/// How one retina is mounted: facing down, its x axis at `yaw_deg` from the body's forward axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mount {
    yaw_deg: f64,
    rot: Rotation2<f64>,
}

/// Body flow for the MAVLink messages: what the rig hands to the peripheral.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BodyFlow {
    /// Flow about the body x axis, rad/s.
    pub x_rad_s: f64,
    /// Flow about the body y axis, rad/s.
    pub y_rad_s: f64,
    /// 1…255 when valid, 0 otherwise.
    pub quality: u8,
    /// Whether there is an estimate at all (invalid: flow 0, quality 0).
    pub valid: bool,
}

impl Mount {
    /// A retina at yaw `yaw_deg` (degrees, towards the right for positive values).
    pub fn new(yaw_deg: f64) -> Mount {
        Mount {
            yaw_deg,
            rot: Rotation2::new(yaw_deg.to_radians()),
        }
    }

    /// The yaw, degrees.
    pub fn yaw_deg(&self) -> f64 {
        self.yaw_deg
    }

    /// The body-flow direction the retina measures, `u = (sin ψ, −cos ψ)`.
    pub fn axis(&self) -> Vector2<f64> {
        self.rot * Vector2::new(0.0, -1.0)
    }

    /// The direction it does not measure, `u⊥ = (cos ψ, sin ψ)`.
    pub fn perpendicular(&self) -> Vector2<f64> {
        self.rot * Vector2::new(1.0, 0.0)
    }

    /// Body flow (rad/s) from this retina alone: `of_rad_s` along [`Mount::axis`], the
    /// perpendicular component from the body rates `(p, q)` (rad/s) when known, else 0.
    pub fn body_flow_single(&self, of_rad_s: f64, rates: Option<(f64, f64)>) -> Vector2<f64> {
        let perp = rates.map_or(0.0, |(p, q)| self.perpendicular().dot(&Vector2::new(p, q)));
        self.axis() * of_rad_s + self.perpendicular() * perp
    }

    /// The body flow of one retina's fused estimate (see [`Mount::body_flow_single`]); an invalid
    /// estimate gives an invalid, zero flow.
    pub fn body_flow(&self, e: &Estimate, rates: Option<(f64, f64)>) -> BodyFlow {
        if !e.valid {
            return BodyFlow::default();
        }
        let f = self.body_flow_single(f64::from(e.of_dps).to_radians(), rates);
        BodyFlow {
            x_rad_s: f.x,
            y_rad_s: f.y,
            quality: e.quality.max(1),
            valid: true,
        }
    }
}

/// Parameters of the combination.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigConfig {
    /// Relative precision at which quality is ½ (as the fusion's `cv_ref`). \[P\] CV 0.1.
    pub cv_ref: f64,
    /// Low end of the OF scale of that precision, °/s. \[D\] 10 °/s (as the fusion's).
    pub of_ref_min_dps: f64,
    /// Smallest σ of one observation, °/s (a quality-255 estimate is not exact). \[D\] 0.2 °/s.
    pub min_sigma_dps: f64,
    /// A direction holding less than this fraction of the best-measured direction's information
    /// (1/σ²) counts as unmeasured (parallel retinas, or one retina alone). \[D\] 1e-4 (σ 100×
    /// worse).
    pub min_info_ratio: f64,
    /// One retina's rows (a rig of one channel): when the slow method's reading gives the
    /// axis across the rows with a quality below this (its σ against the flow across them, the
    /// same map and the same 20 as the fusion's default `min_quality`), that axis is left to the
    /// body rates as without the slow method (the single-axis rule), the rows' direction sent
    /// with its own quality, rather than both axes with a quality of a few units: an autopilot
    /// fuses any quality > 0 (ArduPilot) or ≥ 1 (PX4's `EKF2_OF_QMIN` default). Measured on
    /// `paper-flight` (one retina; the other axis's truth is 0): the slow method's reading of a
    /// yaw, or of flow beyond its range, was sent as 9–19 °/s across the rows with quality 1–4,
    /// 22 % of the valid messages; the 95th percentile of the other axis 8.5 → 0.0 °/s. The
    /// cost: one retina in hover sends its sideways drift only while the slow method's σ across
    /// the rows is below ≈ 3.4 °/s (for flows up to 10 °/s; 10 % of the flow above) — the
    /// normal rig is two retinas. Rigs of two or more channels keep both axes (their weak axis
    /// is still measured, and leaving it to the rates would tell the autopilot the vehicle
    /// cannot drift that way: at 20 `diagonal`'s valid share fell 97 → 44 % through the other
    /// tests). \[D\] 20. 0: off.
    pub min_axis_quality: u8,
    /// Normalised residual beyond which an observation is dropped (≥ 3 observations). \[D\] 3.
    pub reject_sigma: f64,
    /// Among two or more time-of-travel observations, one whose direction is more than this far
    /// from the solved flow's, degrees, is dropped, farthest first, while the rest still give a
    /// solution (with [`RigConfig::off_axis_to_one`] and body rates, also when that leaves one
    /// direction measured: the rates fill the other): off its axis a pair's correlation falls (`hex-lms.md`: ρ 0.999 on
    /// the axis, ≈ 0.86 at 30°, 0.54–0.70 at 60°) and what passes ρ > 0.99 there is locally
    /// one-dimensional structure, not the law — measured on `hex-diagonal` (one retina,
    /// `--lms hex`), readings within 30 % of the law: 78–92 % of them within 30° of the
    /// motion, 1–24 % at 60–105°, 32–41 % of the rows' at 30–45°. \[D\] 45° (`check --scenario
    /// all`, against no gate: `square` per-axis error 4.7/5.5 → 3.9/4.3 %, passing; `circle`
    /// 25.5/19.8 → 24.3/19.8 %, 16.7 → 15.8°; `diagonal` 15.4/19.0 → 15.8/19.4 %;
    /// `hex-square` 9.0/11.4 → 7.5/11.3 %; 35° read the same within 1 point; without
    /// `off_axis_to_one` the gate hardly acts on two retinas: `square` 4.6/5.5 %). 0: off.
    pub off_axis_max_deg: f64,
    /// Let [`RigConfig::off_axis_max_deg`] leave one direction measured. \[D\] on.
    pub off_axis_to_one: bool,
    /// A retina's slow-method estimate is left out while its time of travel measures at least
    /// this |OF|, °/s. \[D\] 40 °/s: the slow method is for 0…30 °/s; between 25 and 40 both are
    /// fused by σ (the hand-over), above it time of travel alone.
    pub slow_handover_dps: f64,
    /// After time of travel measured twice [`RigConfig::slow_handover_dps`] (80 °/s) on any
    /// retina, no slow-method estimate is used for this long, s: the flow cannot fall into the
    /// slow method's range that fast (≥ 133 °/s² for 0.3 s), and what it reads then is its
    /// failure beyond its range — `shadow-still` seed 2 at 100 °/s, while the vehicle's own
    /// shadow stood on half the retina and time of travel fell silent for 0.4 s, got the slow
    /// method's 0–4 °/s at quality 7–10 (CV 0.118). Measured (`check --scenario all --seed N`,
    /// N = 1…4, 0 → 0.3 s): `shadow-still` seed 2 CV 0.118 → 0.011 (valid 94.7 → 93.2 %),
    /// `paper-flight` valid −0.3/−0.5 points at seeds 3/4, the rig rows' per-axis errors
    /// −0.4…+0.2 points, every other row the same. Once twice the hand-over, not the hand-over
    /// itself: at 40 °/s (`reverse`'s ramp through 0 at 150 °/s²) valid −0.6/−0.8 points at
    /// seeds 1/4. \[D\] 0.3 s. 0: off.
    pub slow_after_fast_s: f64,
    /// Gain of the slow method before it is calibrated (estimate ÷ truth). \[D\] 1.
    pub slow_gain_prior: f64,
    /// Below this calibrated gain the slow method is not used (its texture aliases on the
    /// lattice). \[D\] 0.3.
    pub slow_gain_min: f64,
    /// Memory of the calibration, s. \[D\] 10 s.
    pub slow_gain_memory_s: f64,
    /// Below this consistency ([`SlowGain::consistency`]) the slow method is not used: its gain
    /// changes from one view of the floor to the next. \[D\] 0.7 (measured: the procedural floor at
    /// 0.4 m ≈ 0.9, the photographed grass at 0.4 m ≈ 0.5).
    pub slow_min_consistency: f64,
    /// Time of travel calibrates the slow method's gain while its |OF| is within this band, °/s,
    /// with quality ≥ 100. \[D\] 25…120 °/s: above it the slow method's linearisation fails.
    pub slow_calibration_dps: (f64, f64),
    /// The gyro calibration ([`GyroGain`]) high-passes the slow method's reading and the
    /// gyro's rotational flow at this corner, Hz, so that the translation (drift, slow in hover)
    /// drops out and the attitude wobble stays. \[D\] 0.3 Hz.
    pub gyro_highpass_hz: f64,
    /// Memory of the gyro calibration, s. \[D\] 30 s (a hover's wobble is a few °/s: it takes
    /// tens of seconds to pin the gain to ±10 %).
    pub gyro_memory_s: f64,
    /// Largest relative standard error of a gyro-calibrated gain in use. \[D\] 0.1.
    pub gyro_max_rel_se: f64,
    /// Use the gyro calibration as the slow method's gain ([`Rig::slow_gain`]) when it is
    /// pinned down. \[D\] off: it is computed and reported (the bridge's summary) but, measured,
    /// not yet trustworthy — `check`'s hover pins it only to ±15 % in 20 s (0.78 ± 0.16 and
    /// 1.01 ± 0.14 on the two retinas), the square's corners read 0.23 ± 0.09 on one retina
    /// (a manoeuvre's translation changes follow the tilt), and in the ArduCopter SITL's hold
    /// the two retinas of one vehicle over one floor read 0.83 and 1.40 (a tilt's translation
    /// is in phase with the rotation, `g/(h·ω²)` of it, and biases the ratio at low heights
    /// and wobble frequencies).
    pub use_gyro_gain: bool,
    /// The gyro calibrates only while the slow method reads at most this speed, °/s. \[D\] 15 °/s
    /// (hover and slow flight, where the slow method is used alone).
    pub gyro_max_speed_dps: f64,
    /// Variance inflation of the calibration's standard error for correlated estimates (the
    /// slow method's 50 Hz estimates overlap through its 0.15 s window). \[D\] 8.
    pub gyro_se_inflation: f64,
    /// The slow method vetoes its retina's time of travel when that reads more than this many
    /// times the speed the slow method allows, `|v| + slow_veto_sigmas·σ` (its measured
    /// estimate, valid or not, before its gain is divided out): a time-of-travel match the
    /// image's brightness changes cannot account for. In hover and slow flight the band-passed
    /// signals are slow ramps that two pixels of a row follow at some delay by chance (ρ > 0.99
    /// at −430 °/s while the slow method reads 12 ± 17 °/s: measured in the ArduCopter SITL's
    /// hold). \[D\] 3; measured on every `check` scenario (`hil`) and two SITL holds replayed
    /// offline, it drops no time-of-travel estimate within 30 % of the truth and 35–54 % of the
    /// wrong ones in the holds (at 2 it would drop 3.5 % of `shadow-still`'s good ones, where
    /// shadows standing on the floor hold the slow method's reading down). 0 disables it.
    pub slow_veto_ratio: f64,
    /// σ multiplier of that speed bound. \[D\] 2.
    pub slow_veto_sigmas: f64,
    /// A retina's rows also answer to the slow method along them: up to
    /// [`RigConfig::slow_direction_max_dps`], a time-of-travel estimate of a retina's rows
    /// channel that differs from the slow method's reading along the rows (its calibrated gain
    /// divided out, valid or not) by more than this many of that reading's σ is vetoed. Under
    /// steady light in hover (no flicker) the rows find ρ > 0.99 at a wrong delay on dozens of
    /// LMSs at once — +25, +40, −65 °/s while the truth along them was −15, −8, −19 °/s on the
    /// recorded ArduCopter hold (`tests/two_axis_e2e.rs`), within the ratio test's bound
    /// (3 × (|v| + 2σ) ≈ 100 °/s there, the slow method's σ being 9–14 °/s across both axes).
    /// A row reads `|f|²/(u·f)` of an oblique motion, up to 2× the component at 45°; off the
    /// rows by more than ≈ 20° their correlation falls below ρ 0.99 (`hex-lms.md`), so within
    /// the test's reach the law differs from the component by ≤ 13 %. The cost: a slow method
    /// that under-reads fast motion before time of travel has calibrated its gain
    /// ([`RigConfig::slow_calibration_dps`]) vetoes correct readings up to 80 °/s. \[D\] 3
    /// (measured: that hold's axis values > 0.5 rad/s off 80 → 14 of 2994 with the mains
    /// notches, 23 before them; `check --scenario all` the same PASS/FAIL set, `circle`
    /// 22.4/17.1 → 21.8/17.1 %, `paper-flight` valid 96.0 → 95.8 %; with the reach at the
    /// hand-over, 40 °/s: 60 on the hold; comparing with the law's interval `[v_x, 2·v_x]`
    /// instead of `v_x`, at 3σ: 77, at 2σ: 49). 0 disables it.
    pub slow_veto_along_sigmas: f64,
    /// When time of travel measures one direction only (one retina's rows), or nothing, on a
    /// rig of two or more mounts (retinas, or one retina's `--lms hex` directions), the slow
    /// method's estimates that saw the texture but were
    /// left out (time of travel's hand-over, or invalid for their speed or σ) are taken up to
    /// this speed, °/s (0: off, as for one retina: the other direction is the body rates'
    /// rotation). A row LMS reads `|f|²/(u·f)`, not the projection `u·f` (2× at 45°), and one
    /// that answers ρ > 0.99 off its axis sees locally one-dimensional structure: without the
    /// slow method a lone retina's reading of an oblique motion was sent 1.4–2× too large, the
    /// other axis as no translation. When those estimates put the motion off the measured
    /// direction ([`RigConfig::slow_direction_min_deg`]) they give both axes alone; when time
    /// of travel measures nothing, too. \[D\] 80 °/s (the slow method's direction error at 15–60
    /// °/s on the simulator's floor: median 8°, 90th percentile 30°; `check`: `diagonal` valid
    /// 56 → 97 %, 91 % with 60 °/s).
    /// The same decision is made in the hand-over band, where the slow method's valid
    /// estimates are fused beside time of travel's one direction and give the other axis:
    /// when they read the same motion along it (same sign, within 2×) and put it within
    /// [`RigConfig::slow_direction_min_deg`] of it, the reading stands and the body rates fill
    /// the other axis (measured, `check --scenario square,circle` seeds 1–4: `square` per-axis
    /// error 3.7/4.5, 3.9/3.2, 3.3/3.7, 4.5/3.0 → 3.5/3.6, 3.6/2.8, 3.3/3.3, 3.6/2.8 %;
    /// `circle` 21.6/17.0, 14.7/15.4, 15.6/18.0, 17.0/17.9 → 20.5/16.6, 14.9/14.8, 16.8/18.4,
    /// 17.3/16.8 %; the recorded SITL holds unchanged).
    pub slow_direction_max_dps: f64,
    /// Relative σ added to those estimates' covariance, of their speed (beyond the slow
    /// method's own model term). \[D\] 0.3 (0.5 gave `check` the same figures within 1 point).
    pub slow_direction_rel_sigma: f64,
    /// The slow method's direction counts as oblique when the flow solved from it and time of
    /// travel's one direction is more than this far off that direction, degrees (the reading,
    /// taken as the projection, pulls it towards the axis: ≈ 23° of true obliquity), and its
    /// perpendicular component differs from the body rates' fill by more than its σ. \[D\] 20° (10° gave the same `check` figures; without the
    /// σ test `square`, motion along the rows, lost 1–3 points of accuracy).
    pub slow_direction_min_deg: f64,
    /// Only estimates whose σ from the residuals alone ([`SlowEstimate::noise_sigma_dps`]) is
    /// at most this or the speed they read, °/s: the linearisation's residuals grow with the
    /// speed, the dark's noise does not (measured, `hover-dark`: 30–56 °/s at 2–15 °/s read;
    /// `diagonal`: 14–30 °/s at 8–60 °/s). \[D\] 20 (the slow method's own σ bound).
    pub slow_direction_max_noise_dps: f64,
    /// Track the translation from the retinas' lattice time-of-travel events
    /// ([`crate::lattice`], [`LatticeFlow`]) and fuse it. \[D\] on.
    pub use_lattice: bool,
    /// White-noise change of the translational flow's rate between events, rad/s² per √s.
    /// \[D\] 0.15: a hover's translation changes over about a second (0.1–0.5 measured on two SITL
    /// holds replayed offline: 0.15 fitted both best).
    pub lattice_q: f64,
    /// σ of an event's displacement, degrees. \[D\] 0.8° (measured on the SITL hold: median error
    /// 0.2–0.35° along the rows, 0.3–0.65° on the diagonals; σ 0.6–1° gave the same fit there).
    pub lattice_sigma_deg: f64,
    /// An event whose innovation exceeds this many σ is dropped (a chance match). \[D\] 3
    /// (measured on the SITL hold: 4 let enough chance matches through to pull the track away
    /// for seconds).
    pub lattice_gate_sigmas: f64,
    /// The track is offered to the fusion while its last accepted event is at most this old, s;
    /// after 3× as long it starts again. \[D\] 1.5 s.
    pub lattice_max_age_s: f64,
    /// Events a new track must take before it is offered (one chance match must not start a
    /// wrong one). \[D\] 3 (a guard, not tuned: 1 gave the same flow on the two SITL holds
    /// replayed offline, where restarts are rare).
    pub lattice_confirm: u32,
    /// How far past its last event the track extrapolates with its rate, s (then it holds).
    /// \[D\] 0.25 s (a guard: 0.1 and 0.5 gave the same flow on the two SITL holds, whose events
    /// come every few tens of ms).
    pub lattice_max_extrapolation_s: f64,
    /// σ of a new track's rate of change, rad/s². \[D\] 0.5 (a 20° tilt accelerates 3.6 m/s²,
    /// 1 rad/s² of flow at 3.5 m; 0.2 fitted the two SITL holds worse).
    pub lattice_rate_sigma0: f64,
}

impl Default for RigConfig {
    fn default() -> Self {
        RigConfig {
            cv_ref: 0.1,
            of_ref_min_dps: 10.0,
            min_sigma_dps: 0.2,
            min_info_ratio: 1e-4,
            min_axis_quality: 20,
            reject_sigma: 3.0,
            off_axis_max_deg: 45.0,
            off_axis_to_one: true,
            slow_handover_dps: 40.0,
            slow_after_fast_s: 0.3,
            slow_gain_prior: 1.0,
            slow_gain_min: 0.3,
            slow_gain_memory_s: 10.0,
            slow_min_consistency: 0.85,
            slow_calibration_dps: (25.0, 120.0),
            gyro_highpass_hz: 0.3,
            gyro_memory_s: 30.0,
            gyro_max_rel_se: 0.1,
            slow_veto_ratio: 3.0,
            slow_veto_sigmas: 2.0,
            slow_veto_along_sigmas: 3.0,
            slow_direction_max_dps: 80.0,
            slow_direction_rel_sigma: 0.3,
            slow_direction_min_deg: 20.0,
            slow_direction_max_noise_dps: 20.0,
            use_gyro_gain: false,
            gyro_max_speed_dps: 15.0,
            gyro_se_inflation: 8.0,
            use_lattice: true,
            lattice_q: 0.15,
            lattice_sigma_deg: 0.8,
            lattice_gate_sigmas: 3.0,
            lattice_max_age_s: 1.5,
            lattice_confirm: 3,
            lattice_max_extrapolation_s: 0.25,
            lattice_rate_sigma0: 0.5,
        }
    }
}

/// One observation of the body flow (rad/s).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Observation {
    /// One component: `value ≈ u·f`, `u` a unit vector.
    Along {
        /// Direction in body (flow_x, flow_y) coordinates.
        u: Vector2<f64>,
        /// Measured component, rad/s.
        value: f64,
        /// Its σ, rad/s.
        sigma: f64,
    },
    /// Both components with their covariance.
    Full {
        /// Measured flow, rad/s.
        value: Vector2<f64>,
        /// Its covariance, (rad/s)².
        cov: Matrix2<f64>,
    },
}

/// The rig's result.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RigEstimate {
    /// The body flow for the MAVLink messages.
    pub flow: BodyFlow,
    /// Covariance of the measured part, (rad/s)² (an unmeasured direction shows its σ as 0).
    pub cov: Matrix2<f64>,
    /// Observations used.
    pub used: u8,
    /// Observations dropped as outliers.
    pub rejected: u8,
    /// Directions measured: 0, 1 (the other filled from the body rates) or 2.
    pub axes: u8,
    /// Retinas whose time of travel the slow method vetoed ([`RigConfig::slow_veto_ratio`]).
    pub vetoed: u8,
}

/// The slow method's gain on one retina, calibrated against time of travel: forgetful sums of
/// `v_slow·v_tot` and `v_tot²` along the retina's x axis (the one time of travel measures).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SlowGain {
    sxy: f64,
    sxx: f64,
    syy: f64,
    last: Option<TimeUs>,
}

impl SlowGain {
    /// Enough calibration (the equivalent of ≥ 1 s of samples at 30 °/s, at 100 updates/s).
    const MIN_SXX: f64 = 100.0 * 900.0;

    /// The calibrated gain, if there is enough calibration.
    pub fn gain(&self) -> Option<f64> {
        (self.sxx >= Self::MIN_SXX).then(|| self.sxy / self.sxx)
    }

    /// How consistently the slow method follows time of travel: the regression's R²
    /// (`S_xy² / (S_xx·S_yy)`), 1 for a constant gain.
    pub fn consistency(&self) -> Option<f64> {
        (self.sxx >= Self::MIN_SXX && self.syy > 0.0)
            .then(|| self.sxy * self.sxy / (self.sxx * self.syy))
    }

    fn update(&mut self, t: TimeUs, v_slow: f64, v_tot: f64, memory_s: f64) {
        if let Some(l) = self.last {
            let dt = ((t - l) as f64 * 1e-6).max(0.0);
            let k = libm::exp(-dt / memory_s);
            self.sxy *= k;
            self.sxx *= k;
            self.syy *= k;
        }
        self.last = Some(t);
        self.sxy += v_slow * v_tot;
        self.sxx += v_tot * v_tot;
        self.syy += v_slow * v_slow;
    }
}

/// The gyro's correction of one retina's estimates: (for its fused time-of-travel estimate, for
/// its slow estimate), each the body rates now minus the rotation that estimate saw, rad/s
/// ([`Rig::estimate_compensated`]).
pub type RotDelta = (Option<Vector2<f64>>, Option<Vector2<f64>>);

/// Where a retina's slow-method gain comes from ([`Rig::slow_gain`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GainSource {
    /// Not calibrated: [`RigConfig::slow_gain_prior`].
    Prior,
    /// Calibrated against time of travel ([`Rig::calibrate`]).
    TimeOfTravel,
    /// Calibrated against the gyro ([`Rig::calibrate_gyro`]).
    Gyro,
}

/// The slow method's gain on one retina calibrated against the gyro: in hover the image moves
/// mostly because the vehicle rotates (attitude wobble), and a rotation's flow is the body rates
/// themselves (`two-axis.md`: a pure rotation reports the gyro rates). Both the slow method's
/// reading (retina frame) and the rotational flow at the moment the reading describes
/// ([`crate::rates::RateHistory`]) are high-passed ([`RigConfig::gyro_highpass_hz`]: the drift
/// drops out), and a forgetful regression through the origin over both axes gives the gain,
/// with its standard error from the residual (which holds the translation left after the
/// high-pass, noise, and the texture's own changes). The translation a tilt causes does not
/// average out: it is the rotation's double integral (`−(g/h)·∫∫ω`), in phase with the rotation
/// and `g/(h·(2πf)²)` of it at a wobble frequency `f`, so the ratio reads high — measured on four
/// PX4 SIH holds' true states at 3 m, by 9–23 % (README, PX4 section). Why it is not modelled
/// away yet is there too.
/// ArduPilot's own flow calibration (`FLOW_FXSCALER`) compares flow with the gyro the same way.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GyroGain {
    /// High-pass state: previous input and output of (slow x, slow y, rot x, rot y).
    x_prev: [f64; 4],
    y_prev: [f64; 4],
    sxy: f64,
    sxx: f64,
    syy: f64,
    n: f64,
    last: Option<TimeUs>,
}

impl GyroGain {
    /// Longest pause between two estimates the high-pass runs across, µs.
    const MAX_STEP_US: i64 = 500_000;
    /// Least rotational excitation before a gain is given, (°/s)²: ≈ 2 s of a 1 °/s wobble on
    /// both axes at 50 estimates/s.
    const MIN_SXX: f64 = 200.0;

    /// The gain and its standard error (`inflation` for correlated estimates), once the
    /// rotation has excited it enough.
    pub fn gain(&self, inflation: f64) -> Option<(f64, f64)> {
        if self.sxx < Self::MIN_SXX || self.n < 2.0 {
            return None;
        }
        let g = self.sxy / self.sxx;
        let res = libm::fmax(self.syy - self.sxy * g, 0.0) / self.n;
        Some((g, libm::sqrt(res / self.sxx * inflation)))
    }

    /// One slow estimate `v` (retina frame, °/s) made at `t` against the rotational flow `rot`
    /// (retina frame, °/s) at the moment it describes.
    fn update(&mut self, t: TimeUs, v: [f64; 2], rot: [f64; 2], cfg: &RigConfig) {
        let x = [v[0], v[1], rot[0], rot[1]];
        let dt_us = self.last.map(|l| t - l);
        self.last = Some(t);
        let Some(dt_us) = dt_us.filter(|&d| d > 0 && d <= Self::MAX_STEP_US) else {
            // A new start: prime the high-pass.
            self.x_prev = x;
            self.y_prev = [0.0; 4];
            return;
        };
        let dt = dt_us as f64 * 1e-6;
        let tau = 1.0 / (core::f64::consts::TAU * cfg.gyro_highpass_hz);
        let a = tau / (tau + dt);
        let mut y = [0.0; 4];
        for k in 0..4 {
            y[k] = a * (self.y_prev[k] + x[k] - self.x_prev[k]);
        }
        self.x_prev = x;
        self.y_prev = y;
        let k = libm::exp(-dt / cfg.gyro_memory_s);
        self.sxy = self.sxy * k + y[0] * y[2] + y[1] * y[3];
        self.sxx = self.sxx * k + y[2] * y[2] + y[3] * y[3];
        self.syy = self.syy * k + y[0] * y[0] + y[1] * y[1];
        self.n = self.n * k + 2.0;
    }
}

/// The vehicle's translational flow (body frame, rad/s) tracked from the retinas' lattice
/// time-of-travel events ([`crate::lattice`]). An event says the image moved by one lattice
/// vector `L` in `τ`: its mean flow over `[t − τ, t]` was `L/τ`. The rotation over the same
/// interval (the body rates' mean, [`crate::rates::RateHistory::mean_between`]) is taken out,
/// which leaves the mean translation over the lag. The translation changes slowly (a hover's
/// drift, the vehicle's inertia), so a Kalman filter tracks it with its rate of change — state
/// `(f, ḟ)` per axis, a white-noise rate change ([`RigConfig::lattice_q`]) decaying over 1 s
/// (an axis without events holds instead of running off along its last rate) — and each event
/// observes `u·(f − ḟ·τ/2)` along the directions it measured: the mean over the lag is the value
/// at its middle, half a lag back, so the lag is modelled and not a delay of the output. The
/// flow offered to the fusion is the track at the present moment plus the body rates now.
///
/// An event whose innovation exceeds [`RigConfig::lattice_gate_sigmas`] is dropped (a chance
/// match). A track that drops [`LatticeFlow::LOST_AFTER`] events in a row has lost the motion
/// (it followed a run of chance matches, or the motion changed faster than the model allows)
/// and starts again from the next event.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LatticeFlow {
    x: Vector4<f64>,
    p: Matrix4<f64>,
    last: Option<TimeUs>,
    last_accepted: Option<TimeUs>,
    gated_in_row: u32,
    since_restart: u32,
    /// Events accepted.
    pub accepted: u64,
    /// Events dropped by the gate.
    pub gated: u64,
    /// Times the track was lost and started again.
    pub restarts: u64,
}

impl Default for LatticeFlow {
    fn default() -> Self {
        LatticeFlow {
            x: Vector4::zeros(),
            p: Self::p0(RigConfig::default().lattice_rate_sigma0),
            last: None,
            last_accepted: None,
            gated_in_row: 0,
            since_restart: 0,
            accepted: 0,
            gated: 0,
            restarts: 0,
        }
    }
}

impl LatticeFlow {
    /// Dropped events in a row after which the track starts again.
    pub const LOST_AFTER: u32 = 8;

    /// Covariance of a new track: 0.5 rad/s (29 °/s) on the flow, `rate_sigma` on its rate.
    fn p0(rate_sigma: f64) -> Matrix4<f64> {
        let r2 = rate_sigma * rate_sigma;
        Matrix4::from_diagonal(&Vector4::new(0.25, 0.25, r2, r2))
    }

    fn restart(&mut self, cfg: &RigConfig) {
        self.x = Vector4::zeros();
        self.p = Self::p0(cfg.lattice_rate_sigma0);
        self.last = None;
        self.last_accepted = None;
        self.gated_in_row = 0;
        self.since_restart = 0;
    }

    /// Time constant with which the rate of change decays between events, s: an axis no event
    /// has measured for a while holds its value instead of running off along its last rate.
    const RATE_TAU_S: f64 = 1.0;

    /// Transition and process noise over `dt` seconds.
    fn transition(dt: f64, q: f64) -> (Matrix4<f64>, Matrix4<f64>) {
        let mut f = Matrix4::identity();
        let decay = libm::exp(-dt / Self::RATE_TAU_S);
        let reach = Self::RATE_TAU_S * (1.0 - decay);
        f[(0, 2)] = reach;
        f[(1, 3)] = reach;
        f[(2, 2)] = decay;
        f[(3, 3)] = decay;
        let q2 = q * q;
        let (a, b, c) = (q2 * dt * dt * dt / 3.0, q2 * dt * dt / 2.0, q2 * dt);
        let qm = Matrix4::new(
            a, 0.0, b, 0.0, //
            0.0, a, 0.0, b, //
            b, 0.0, c, 0.0, //
            0.0, b, 0.0, c,
        );
        (f, qm)
    }

    fn predict(&mut self, t: TimeUs, cfg: &RigConfig) {
        if let Some(l) = self.last {
            let dt = (t - l) as f64 * 1e-6;
            if dt > 0.0 {
                let (f, q) = Self::transition(dt, cfg.lattice_q);
                self.x = f * self.x;
                self.p = f * self.p * f.transpose() + q;
                self.last = Some(t);
            }
        } else {
            self.last = Some(t);
        }
    }

    /// Whether the scalar observation `h·x = z` (variance `r2`) passes the gate.
    fn passes(&self, h: &Vector4<f64>, z: f64, r2: f64, gate: f64) -> bool {
        let s = h.dot(&(self.p * h)) + r2;
        let nu = z - h.dot(&self.x);
        s > 0.0 && nu.is_finite() && nu * nu <= gate * gate * s
    }

    /// Applies the scalar observation `h·x = z` with variance `r2`.
    fn update(&mut self, h: &Vector4<f64>, z: f64, r2: f64) {
        let ph = self.p * h;
        let s = h.dot(&ph) + r2;
        let nu = z - h.dot(&self.x);
        let k = ph / s;
        self.x += k * nu;
        self.p -= k * ph.transpose();
        // Keep it symmetric against rounding over hours of updates.
        self.p = (self.p + self.p.transpose()) * 0.5;
    }

    /// The track at `now` (translational flow, its covariance) if it is fresh.
    pub fn at(&self, now: TimeUs, cfg: &RigConfig) -> Option<(Vector2<f64>, Matrix2<f64>)> {
        let age = (now - self.last_accepted?) as f64 * 1e-6;
        if age > cfg.lattice_max_age_s {
            return None;
        }
        let dt = self
            .last
            .map_or(0.0, |l| ((now - l) as f64 * 1e-6).max(0.0));
        let (f, q) = Self::transition(dt, cfg.lattice_q);
        let x = f * self.x;
        let p = f * self.p * f.transpose() + q;
        Some((
            Vector2::new(x[0], x[1]),
            p.fixed_view::<2, 2>(0, 0).into_owned(),
        ))
    }

    /// One event's observations: `(direction u, mean flow along u)` for up to two directions,
    /// at `t` over the lag `tau_s`, each with variance `r2`. Returns whether it was taken.
    fn observe(
        &mut self,
        t: TimeUs,
        tau_s: f64,
        obs: &[(Vector2<f64>, f64)],
        r2: f64,
        cfg: &RigConfig,
    ) -> bool {
        if let Some(l) = self.last_accepted
            && (t - l) as f64 * 1e-6 > 3.0 * cfg.lattice_max_age_s
        {
            self.restart(cfg);
        }
        self.predict(t, cfg);
        let h = |u: &Vector2<f64>| Vector4::new(u.x, u.y, -0.5 * tau_s * u.x, -0.5 * tau_s * u.y);
        let ok = obs
            .iter()
            .all(|(u, z)| self.passes(&h(u), *z, r2, cfg.lattice_gate_sigmas));
        if ok {
            for (u, z) in obs {
                self.update(&h(u), *z, r2);
            }
            self.accepted += 1;
            self.last_accepted = Some(t);
            self.gated_in_row = 0;
            self.since_restart = self.since_restart.saturating_add(1);
        } else {
            self.gated += 1;
            self.gated_in_row += 1;
            if self.gated_in_row >= Self::LOST_AFTER {
                self.restarts += 1;
                self.restart(cfg);
            }
        }
        ok
    }
}

/// Several retinas mounted on one vehicle (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct Rig {
    cfg: RigConfig,
    mounts: alloc::vec::Vec<Mount>,
    gains: alloc::vec::Vec<SlowGain>,
    gyro: alloc::vec::Vec<GyroGain>,
    /// Per channel (mount), the channel of its retina's rows (itself for a rows channel).
    parent: alloc::vec::Vec<usize>,
    /// Per retina, the directions of its extra channels, degrees from its rows.
    extra_deg: &'static [f64],
    lattice: LatticeFlow,
    /// The moment the next estimate is for ([`Rig::advance`]).
    now: Option<TimeUs>,
    /// The last moment time of travel measured fast flow (≥ `slow_handover_dps`).
    last_fast: Option<TimeUs>,
    /// The last moment it measured twice that ([`RigConfig::slow_after_fast_s`]).
    last_far: Option<TimeUs>,
}

/// Observations one estimate combines: up to 8 retinas × (3 time-of-travel directions + the slow
/// method), and the lattice track.
const MAX_OBS: usize = 40;

/// Eigen-decomposition of a symmetric 2×2 matrix: (λ_max, λ_min, unit eigenvector of λ_max).
fn eig2(m: &Matrix2<f64>) -> (f64, f64, Vector2<f64>) {
    let (a, b, d) = (m[(0, 0)], 0.5 * (m[(0, 1)] + m[(1, 0)]), m[(1, 1)]);
    let mean = 0.5 * (a + d);
    let r = libm::sqrt(0.25 * (a - d) * (a - d) + b * b);
    let (l1, l2) = (mean + r, mean - r);
    let v = if libm::fabs(b) > 1e-300 {
        Vector2::new(l1 - d, b)
    } else if a >= d {
        Vector2::new(1.0, 0.0)
    } else {
        Vector2::new(0.0, 1.0)
    };
    let n = libm::sqrt(v.x * v.x + v.y * v.y);
    (
        l1,
        l2,
        if n > 0.0 {
            v / n
        } else {
            Vector2::new(1.0, 0.0)
        },
    )
}

impl Rig {
    /// A rig of retinas at these mount yaws (degrees), in the order of their estimates.
    pub fn new(cfg: RigConfig, yaws_deg: &[f64]) -> Rig {
        Rig::with_lms(cfg, yaws_deg, LmsSet::Rows)
    }

    /// A rig of retinas at these mount yaws (degrees) running the LMSs `lms`. With
    /// [`LmsSet::Hex`] each retina measures along three directions (`two-axis.md`: its rows,
    /// and its diagonal pairs at 120° and 60° from them), each a channel of its own: a mount at
    /// the retina's yaw plus that direction (a retina's direction `α` in its frame is
    /// `(cos(ψ+α), sin(ψ+α))` in the body's), combined like retinas. Channels `0..n` are the
    /// retinas' rows (so with [`LmsSet::Rows`] channel = retina); retina `i`'s direction `d`
    /// (1: 120°, 2: 60°) is channel [`Rig::channel`]`(i, d)` = `n + 2i + d − 1`. The slow
    /// method, its calibrations and the lattice belong to the rows channel; its slow estimate
    /// also vetoes the diagonal channels ([`Rig::vetoes`]).
    pub fn with_lms(cfg: RigConfig, yaws_deg: &[f64], lms: LmsSet) -> Rig {
        let extra_deg: &'static [f64] = match lms {
            LmsSet::Rows => &[],
            LmsSet::Hex => &[120.0, 60.0],
        };
        let n = yaws_deg.len();
        let mut mounts: alloc::vec::Vec<Mount> = yaws_deg.iter().map(|&y| Mount::new(y)).collect();
        let mut parent: alloc::vec::Vec<usize> = (0..n).collect();
        for (i, &y) in yaws_deg.iter().enumerate() {
            for &a in extra_deg {
                mounts.push(Mount::new(y + a));
                parent.push(i);
            }
        }
        let ch = mounts.len();
        Rig {
            cfg,
            mounts,
            gains: alloc::vec![SlowGain::default(); ch],
            gyro: alloc::vec![GyroGain::default(); ch],
            parent,
            extra_deg,
            lattice: LatticeFlow::default(),
            now: None,
            last_fast: None,
            last_far: None,
        }
    }

    /// How many retinas (channels `0..retinas()` are their rows).
    pub fn retinas(&self) -> usize {
        self.mounts.len() / (1 + self.extra_deg.len())
    }

    /// The channel of retina `i`'s direction `d` (0: rows, 1: 120°, 2: 60°; see
    /// [`Rig::with_lms`]), `None` when it has no such direction.
    pub fn channel(&self, i: usize, d: usize) -> Option<usize> {
        let n = self.retinas();
        if i >= n || d > self.extra_deg.len() {
            return None;
        }
        Some(if d == 0 {
            i
        } else {
            n + self.extra_deg.len() * i + d - 1
        })
    }

    /// The rows channel of channel `ch`'s retina (where its slow estimate is).
    fn parent_of(&self, ch: usize) -> usize {
        self.parent.get(ch).copied().unwrap_or(ch)
    }

    /// The mounts.
    pub fn mounts(&self) -> &[Mount] {
        &self.mounts
    }

    /// Re-mounts retina `i` at `yaw_deg` (a mounting changed at run time). Its gyro calibration
    /// starts again (it relates the retina's frame to the body's); its time-of-travel calibration
    /// of the slow method is in the retina's own frame and stays. Out of range: nothing.
    pub fn set_mount_yaw(&mut self, i: usize, yaw_deg: f64) {
        if i >= self.retinas() {
            return;
        }
        if let (Some(m), Some(g)) = (self.mounts.get_mut(i), self.gyro.get_mut(i)) {
            *m = Mount::new(yaw_deg);
            *g = GyroGain::default();
        }
        for (d, a) in self.extra_deg.iter().enumerate() {
            if let Some(ch) = self.channel(i, d + 1)
                && let Some(m) = self.mounts.get_mut(ch)
            {
                *m = Mount::new(yaw_deg + a);
            }
        }
    }

    /// The lattice track ([`LatticeFlow`]).
    pub fn lattice(&self) -> &LatticeFlow {
        &self.lattice
    }

    /// Feeds retina `i`'s lattice event ([`crate::lattice`]) with `rot_mean`, the body rates'
    /// mean `(p, q)` (rad/s) over the event's interval `[t − τ, t]`. Without rates the rotation
    /// cannot be taken out and the event is not used.
    pub fn lattice_event(&mut self, i: usize, ev: &LatticeEvent, rot_mean: Option<(f64, f64)>) {
        let (Some(m), Some((p, q)), true) = (self.mounts.get(i), rot_mean, self.cfg.use_lattice)
        else {
            return;
        };
        if !(ev.tau_s > 0.0 && ev.tau_s.is_finite()) {
            return;
        }
        // Fast flow measured lately: a match now is chance (the frames a lag apart are
        // unrelated), not the hover's translation.
        if self.fast_lately(ev.t) {
            let cfg = self.cfg;
            self.lattice.restart(&cfg);
            return;
        }
        let cfg = self.cfg;
        let rot = Vector2::new(p, q);
        // Retina frame → body: f = u·v_x + u⊥·v_y (rad/s).
        let v = [
            ev.disp_deg[0].to_radians() / ev.tau_s,
            ev.disp_deg[1].to_radians() / ev.tau_s,
        ];
        let sigma = cfg.lattice_sigma_deg.to_radians() / ev.tau_s;
        let obs = [
            (m.axis(), v[0] - m.axis().dot(&rot)),
            (m.perpendicular(), v[1] - m.perpendicular().dot(&rot)),
        ];
        // A row's event says nothing across the rows (its vector has no component there).
        let n = if ev.disp_deg[1] == 0.0 { 1 } else { 2 };
        self.lattice
            .observe(ev.t, ev.tau_s, &obs[..n], sigma * sigma, &cfg);
    }

    /// Sets the moment the next [`Rig::estimate_compensated`] is for (the lattice track is
    /// offered as it stands then), with the retinas' fused time-of-travel and slow estimates
    /// then: a time-of-travel estimate measuring fast flow
    /// (≥ [`RigConfig::slow_handover_dps`]) and not vetoed keeps the lattice track out for a
    /// while ([`Rig::lattice_event`]), one at twice that the slow method
    /// ([`RigConfig::slow_after_fast_s`]).
    pub fn advance(&mut self, now: TimeUs, estimates: &[Estimate], slow: &[Option<SlowEstimate>]) {
        self.now = Some(now);
        // The fastest valid, not vetoed time-of-travel reading at or above the hand-over.
        let handover = self.cfg.slow_handover_dps;
        let fastest = estimates
            .iter()
            .enumerate()
            .filter(|(i, t)| {
                t.valid
                    && libm::fabs(f64::from(t.measured_dps())) >= handover
                    && !self.vetoes(*i, t, slow.get(self.parent_of(*i)).copied().flatten())
            })
            .map(|(_, t)| libm::fabs(f64::from(t.measured_dps())))
            .fold(f64::NEG_INFINITY, f64::max);
        if fastest >= handover {
            self.last_fast = Some(now);
        }
        if fastest >= 2.0 * handover {
            self.last_far = Some(now);
        }
    }

    /// Whether time of travel measured fast flow within 2 × [`RigConfig::lattice_max_age_s`]
    /// before `t`.
    fn fast_lately(&self, t: TimeUs) -> bool {
        self.last_fast
            .is_some_and(|f| (t - f) as f64 * 1e-6 <= 2.0 * self.cfg.lattice_max_age_s)
    }

    /// The lattice track as an observation of the body flow at the present moment: the
    /// translation plus the body rates now. `None` when stale, unused or without rates.
    pub fn observe_lattice(&self, rates: Option<(f64, f64)>) -> Option<Observation> {
        let (true, Some(now), Some((p, q))) = (self.cfg.use_lattice, self.now, rates) else {
            return None;
        };
        if self.fast_lately(now) {
            return None;
        }
        let (x, cov) = self.lattice.at(now, &self.cfg)?;
        let floor = self.cfg.min_sigma_dps.to_radians();
        Some(Observation::Full {
            value: x + Vector2::new(p, q),
            cov: cov + Matrix2::identity() * (floor * floor),
        })
    }

    /// The slow method's consistency on retina `i`, once calibrated ([`SlowGain::consistency`]).
    pub fn slow_consistency(&self, i: usize) -> Option<f64> {
        self.gains.get(i).and_then(SlowGain::consistency)
    }

    /// The slow method's gain on retina `i` and where it comes from: the gyro's calibration when
    /// it is in use ([`RigConfig::use_gyro_gain`], off by default) and pinned to
    /// [`RigConfig::gyro_max_rel_se`] (it is measured on the floor under the vehicle now, at the
    /// slow speeds the slow method is used at), else time of travel's when that is consistent,
    /// else the prior.
    pub fn slow_gain(&self, i: usize) -> (f64, GainSource) {
        if let Some((g, _)) = self.gyro_gain(i) {
            return (g, GainSource::Gyro);
        }
        let tot = self.gains.get(i).and_then(|g| {
            g.gain().filter(|_| {
                g.consistency()
                    .is_some_and(|c| c >= self.cfg.slow_min_consistency)
            })
        });
        match tot {
            Some(g) => (g, GainSource::TimeOfTravel),
            None => (self.cfg.slow_gain_prior, GainSource::Prior),
        }
    }

    /// The gyro calibration of retina `i` (gain, standard error) when it is in use
    /// ([`RigConfig::use_gyro_gain`]) and good enough.
    pub fn gyro_gain(&self, i: usize) -> Option<(f64, f64)> {
        if !self.cfg.use_gyro_gain {
            return None;
        }
        self.gyro_gain_raw(i)
            .filter(|&(g, se)| g >= self.cfg.slow_gain_min && se <= self.cfg.gyro_max_rel_se * g)
    }

    /// The gyro calibration of retina `i` (gain, standard error) whatever its error.
    pub fn gyro_gain_raw(&self, i: usize) -> Option<(f64, f64)> {
        self.gyro
            .get(i)
            .and_then(|g| g.gain(self.cfg.gyro_se_inflation))
    }

    /// Lets the gyro calibrate retina `i`'s slow-method gain ([`GyroGain`]): `e` a new slow
    /// estimate, `rates` the body rates `(p, q)` (rad/s) as the estimate saw them: through the
    /// slow method's forgetting window ([`crate::rates::RateHistory::window_mean`], ending at
    /// [`SlowEstimate::described`] plus the window) — the window low-passes the wobble (a
    /// 3.5 Hz wobble keeps 29 % through 0.15 s), and the gain is the ratio to the rotation
    /// *seen*. Call it once per new estimate.
    pub fn calibrate_gyro(&mut self, i: usize, e: &SlowEstimate, rates: (f64, f64)) {
        let (Some(m), Some(g)) = (self.mounts.get(i), self.gyro.get_mut(i)) else {
            return;
        };
        let r = Vector2::new(rates.0, rates.1);
        // The rotation's image velocity in the retina frame: f = u·v_x + u⊥·v_y.
        let rot = [
            m.axis().dot(&r).to_degrees(),
            m.perpendicular().dot(&r).to_degrees(),
        ];
        let v = e.v_dps;
        if !(e.measured && v[0].is_finite() && v[1].is_finite() && rot[0].is_finite()) {
            return;
        }
        // Hover and slow flight only: in a manoeuvre the translation's changes follow the tilt
        // and would be read as rotation.
        if libm::sqrt(v[0] * v[0] + v[1] * v[1]) > self.cfg.gyro_max_speed_dps {
            g.last = None;
            return;
        }
        g.update(e.t, v, rot, &self.cfg);
    }

    /// σ (°/s) of a fused estimate from its quality (see the module docs); `None` when invalid.
    pub fn sigma_dps(&self, e: &Estimate) -> Option<f64> {
        if !e.valid || e.quality == 0 {
            return None;
        }
        let sref =
            self.cfg.cv_ref * libm::fmax(libm::fabs(f64::from(e.of_dps)), self.cfg.of_ref_min_dps);
        let k = libm::sqrt(libm::fmax(255.0 / f64::from(e.quality) - 1.0, 0.0));
        Some(libm::fmax(sref * k, self.cfg.min_sigma_dps))
    }

    /// Quality (1…255) of a component of `value_dps` known to σ `sigma_dps`.
    pub fn quality(&self, value_dps: f64, sigma_dps: f64) -> u8 {
        let sref = self.cfg.cv_ref * libm::fmax(libm::fabs(value_dps), self.cfg.of_ref_min_dps);
        let r = sigma_dps / sref;
        libm::round(255.0 / (1.0 + r * r)).clamp(1.0, 255.0) as u8
    }

    /// The observation of retina `i`'s fused estimate, if valid.
    pub fn observe(&self, i: usize, e: &Estimate) -> Option<Observation> {
        let m = self.mounts.get(i)?;
        let s = self.sigma_dps(e)?;
        Some(Observation::Along {
            u: m.axis(),
            value: f64::from(e.of_dps).to_radians(),
            sigma: s.to_radians(),
        })
    }

    /// The observation of retina `i`'s slow-method estimate (retina-frame image velocity, °/s),
    /// in body flow: `f = u·v_x + u⊥·v_y` (`u` = [`Mount::axis`], `u⊥` = [`Mount::perpendicular`]).
    /// The estimate is divided by the retina's calibrated gain ([`Rig::slow_gain`]), its σ too.
    pub fn observe_slow(&self, i: usize, e: &SlowEstimate) -> Option<Observation> {
        if !e.valid {
            return None;
        }
        self.slow_observation(i, e, 0.0)
    }

    /// Retina `i`'s slow estimate as a body-flow observation, its gain divided out (none while
    /// that gain is unusable or inconsistent), its covariance plus `extra_dps`² on each axis.
    fn slow_observation(&self, i: usize, e: &SlowEstimate, extra_dps: f64) -> Option<Observation> {
        let m = self.mounts.get(i)?;
        let (g, source) = self.slow_gain(i);
        let consistent = source == GainSource::Gyro
            || self
                .gains
                .get(i)
                .and_then(SlowGain::consistency)
                .is_none_or(|c| c >= self.cfg.slow_min_consistency);
        if g.is_nan() || g < self.cfg.slow_gain_min || !consistent {
            return None;
        }
        let rot = Matrix2::from_columns(&[m.axis(), m.perpendicular()]);
        let k = core::f64::consts::PI / 180.0 / g;
        let extra = Matrix2::identity() * (extra_dps * extra_dps);
        Some(Observation::Full {
            value: rot * e.v() * k,
            cov: (rot * e.cov() * rot.transpose() + extra) * (k * k),
        })
    }

    /// The observation of retina `i`'s slow-method estimate when time of travel measures one
    /// direction or none ([`RigConfig::slow_direction_max_dps`]): one left out (time of
    /// travel's hand-over, or invalid for its speed or σ) but that saw the texture, up to that
    /// speed and with noise below [`RigConfig::slow_direction_max_noise_dps`], its covariance
    /// inflated by [`RigConfig::slow_direction_rel_sigma`], its gain divided out as in
    /// [`Rig::observe_slow`].
    pub fn observe_slow_direction(&self, i: usize, e: &SlowEstimate) -> Option<Observation> {
        let speed = e.v().norm();
        let noise_max = libm::fmax(self.cfg.slow_direction_max_noise_dps, speed);
        if !e.measured
            || !speed.is_finite()
            || speed > self.cfg.slow_direction_max_dps
            || !e.noise_sigma_dps.is_finite()
            || e.noise_sigma_dps > noise_max
        {
            return None;
        }
        self.slow_observation(i, e, self.cfg.slow_direction_rel_sigma * speed)
    }

    /// Lets time of travel calibrate each retina's slow-method gain (see [`RigConfig`]), comparing
    /// its reading with what it would read of the slow method's motion under its law (oblique
    /// motion reads `|v|²/v_x`, more than `v_x`). A pair counts only while the slow method itself sees motion (≥ 5 °/s) in roughly the same amount
    /// (0.2…3× the time of travel): a flow field that is not one uniform motion — the expansion
    /// of a climb or descent near the ground, a spin — gives time of travel measurements on some
    /// rows while the slow method reads ≈ 0, and must not teach it a gain.
    pub fn calibrate(&mut self, estimates: &[Estimate], slow: &[Option<SlowEstimate>]) {
        let (lo, hi) = self.cfg.slow_calibration_dps;
        for (i, (t, s)) in estimates.iter().zip(slow).enumerate() {
            let (Some(s), Some(g)) = (s, self.gains.get_mut(i)) else {
                continue;
            };
            let v_tot = f64::from(t.measured_dps());
            // What time of travel would read of the slow method's motion (its law, see
            // `along_residual`): |v|²/v_x, within 45° of the rows only (beyond, v_x is small and
            // noisy, and the rows' correlation weak).
            let [vx, vy] = s.v_dps;
            if libm::fabs(vy) > libm::fabs(vx) {
                continue;
            }
            let v_slow = (vx * vx + vy * vy) / vx;
            let ratio = v_slow / v_tot;
            if t.valid
                && t.quality >= 100
                && (lo..=hi).contains(&libm::fabs(v_tot))
                && s.measured
                && libm::fabs(vx) >= 5.0
                && (0.2..=3.0).contains(&ratio)
            {
                g.update(s.t, v_slow, v_tot, self.cfg.slow_gain_memory_s);
            }
        }
    }

    /// Combines the channels' fused estimates (in mount order: the retinas' rows, then with
    /// `--lms hex` their diagonal directions, [`Rig::with_lms`]) with the body rates `(p, q)`
    /// (rad/s) used for an unmeasured direction.
    pub fn estimate(&self, estimates: &[Estimate], rates: Option<(f64, f64)>) -> RigEstimate {
        self.estimate_with_slow(estimates, &[], rates)
    }

    /// As [`Rig::estimate`], with each retina's slow-method estimate too (`slow[i]` for retina
    /// `i`'s rows channel `i`, `None` when it has none fresh, and for diagonal channels): both are observations of the same body flow, weighted
    /// by their σ, so the hand-over between them is smooth.
    pub fn estimate_with_slow(
        &self,
        estimates: &[Estimate],
        slow: &[Option<SlowEstimate>],
        rates: Option<(f64, f64)>,
    ) -> RigEstimate {
        self.estimate_compensated(estimates, slow, rates, &[])
    }

    /// As [`Rig::estimate_with_slow`], with each observation brought to the present by the gyro:
    /// `rot_delta[i] = (for the fused estimate, for the slow estimate)` of channel `i`, each the
    /// body rates now minus the rotation that estimate saw (rad/s, body axes; `None`: no
    /// correction). A rotation's flow *is* the body rates, so the part of the flow the vehicle's
    /// rotation makes is known now, exactly, while the estimates describe the past (the slow
    /// method low-passes through its 0.15 s window: a hover's 1–4 Hz attitude wobble comes out
    /// attenuated and late). Adding the difference keeps the estimates' translation and swaps
    /// their old rotation for the present one. The slow estimate's correction is added after
    /// its gain is divided out (the gyro's rotation is true flow); a time-of-travel reading gets
    /// the component along its rows.
    pub fn estimate_compensated(
        &self,
        estimates: &[Estimate],
        slow: &[Option<SlowEstimate>],
        rates: Option<(f64, f64)>,
        rot_delta: &[RotDelta],
    ) -> RigEstimate {
        let mut obs = [None; MAX_OBS];
        let mut n = 0;
        let mut vetoed = [false; MAX_OBS];
        let mut slow_in = [false; MAX_OBS];
        let delta = |i: usize| rot_delta.get(i).copied().unwrap_or((None, None));
        for (i, e) in estimates.iter().enumerate() {
            let veto = self.vetoes(i, e, slow.get(self.parent_of(i)).copied().flatten());
            if let Some(v) = vetoed.get_mut(i) {
                *v = veto;
            }
            if n < MAX_OBS
                && !veto
                && let Some(mut o) = self.observe(i, e)
            {
                if let (Some(d), Observation::Along { u, value, .. }) = (delta(i).0, &mut o) {
                    *value += u.dot(&d);
                }
                obs[n] = Some(o);
                n += 1;
            }
        }
        // Far beyond the slow method's range on any retina just before
        // ([`RigConfig::slow_after_fast_s`]).
        let far_lately = self.cfg.slow_after_fast_s > 0.0
            && self.now.is_some_and(|now| {
                self.last_far
                    .is_some_and(|f| (now - f) as f64 * 1e-6 <= self.cfg.slow_after_fast_s)
            });
        for (i, e) in slow.iter().enumerate() {
            // Time of travel fast on any of this retina's channels (its rows, or with
            // `--lms hex` a diagonal) and not vetoed, or `far_lately`.
            let fast = estimates.iter().enumerate().any(|(c, t)| {
                self.parent_of(c) == i
                    && !vetoed.get(c).copied().unwrap_or(false)
                    && t.valid
                    && libm::fabs(f64::from(t.measured_dps())) >= self.cfg.slow_handover_dps
            });
            if n < MAX_OBS
                && !fast
                && !far_lately
                && let Some(mut o) = e.as_ref().and_then(|e| self.observe_slow(i, e))
            {
                if let (Some(d), Observation::Full { value, .. }) = (delta(i).1, &mut o) {
                    *value += d;
                }
                obs[n] = Some(o);
                n += 1;
                if let Some(s) = slow_in.get_mut(i) {
                    *s = true;
                }
            }
        }
        // As the slow method's, the lattice track stands down once time of travel measures
        // fast flow on any retina ([`Rig::advance`] marks it, [`Rig::observe_lattice`] checks).
        if n < MAX_OBS
            && let Some(o) = self.observe_lattice(rates)
        {
            obs[n] = Some(o);
            n += 1;
        }
        let mut est = self.solve(&obs, rates);
        if est.axes == 2
            && self.mounts.len() >= 2
            && self.cfg.slow_direction_max_dps > 0.0
            && let Some((one, rest)) = self.time_of_travel_alone(&obs, rates)
            && agrees_along(&one, &rest)
            && !self.oblique(&one, &est)
        {
            // In the hand-over band the slow method is fused beside time of travel's one
            // direction and gives the other axis alone: it decides along or oblique there as
            // it does beyond the band (below) — along, the reading stands and the body rates
            // fill the other axis. Only where the other observations read the same along it:
            // a chance match in hover, which they contradict, must not stand alone.
            est = one;
        }
        if est.axes < 2 && self.mounts.len() >= 2 && self.cfg.slow_direction_max_dps > 0.0 {
            // Time of travel measures one direction (one retina's rows, or parallel retinas'),
            // or nothing: the slow estimates left out
            // (fast, or invalid for their speed or σ) may still give both.
            // `more`: every observation and those; `only`: the slow method's alone.
            let (mut more, mut only) = (obs, [None; MAX_OBS]);
            let mut k = 0;
            for o in obs.iter().flatten() {
                if matches!(o, Observation::Full { .. }) {
                    only[k] = Some(*o);
                    k += 1;
                }
            }
            let mut added = 0;
            for (i, e) in slow.iter().enumerate() {
                if n < MAX_OBS
                    && k < MAX_OBS
                    && !slow_in.get(i).copied().unwrap_or(true)
                    && let Some(mut o) = e.as_ref().and_then(|e| self.observe_slow_direction(i, e))
                {
                    if let (Some(d), Observation::Full { value, .. }) = (delta(i).1, &mut o) {
                        *value += d;
                    }
                    (more[n], only[k]) = (Some(o), Some(o));
                    (n, k, added) = (n + 1, k + 1, added + 1);
                }
            }
            if added > 0 {
                // With time of travel's one direction, the slow method decides whether the
                // motion is along it (then the reading stands, the body rates fill the other
                // axis) or oblique: then a lone retina's rows read no projection (a row LMS
                // that answers ρ > 0.99 off its axis sees locally one-dimensional structure
                // and reads its normal flow), and the slow method alone gives both axes.
                let alone = self.solve(&only, rates);
                let oblique = est.axes == 0 || {
                    let alt = self.solve(&more, rates);
                    (alt.axes == 2 && self.oblique(&est, &alt))
                        || (alone.axes == 2 && self.far_off(&est, &alone))
                };
                if oblique && alone.axes == 2 {
                    est = alone;
                }
            }
        }
        if let Some(one) = self.single_axis(&est, rates) {
            est = one;
        }
        est.vetoed = vetoed.iter().filter(|&&v| v).count() as u8;
        est
    }

    /// The solutions of `obs`' time-of-travel observations alone and of the others (the slow
    /// method's, the lattice's: two-axis) alone, when the first measure one direction and the
    /// others both.
    fn time_of_travel_alone(
        &self,
        obs: &[Option<Observation>; MAX_OBS],
        rates: Option<(f64, f64)>,
    ) -> Option<(RigEstimate, RigEstimate)> {
        let (mut tt, mut full) = ([None; MAX_OBS], [None; MAX_OBS]);
        let (mut k, mut j) = (0, 0);
        for o in obs.iter().flatten() {
            if matches!(o, Observation::Along { .. }) {
                tt[k] = Some(*o);
                k += 1;
            } else {
                full[j] = Some(*o);
                j += 1;
            }
        }
        if k == 0 || j == 0 {
            return None;
        }
        let (one, rest) = (self.solve(&tt, rates), self.solve(&full, rates));
        (one.axes == 1 && rest.axes == 2).then_some((one, rest))
    }

    /// One retina's rows ([`RigConfig::min_axis_quality`]): when `est` gives both axes but the
    /// one across the rows with a quality below the limit, `est` along the rows alone, the
    /// other axis from the body rates (none: no translation), with the rows' quality.
    fn single_axis(&self, est: &RigEstimate, rates: Option<(f64, f64)>) -> Option<RigEstimate> {
        let ([m], 2, true) = (self.mounts.as_slice(), est.axes, est.flow.valid) else {
            return None;
        };
        let f = Vector2::new(est.flow.x_rad_s, est.flow.y_rad_s);
        let across = m.perpendicular();
        let q_across = self.quality(
            across.dot(&f).to_degrees(),
            across_sigma(est, across).to_degrees(),
        );
        if q_across >= self.cfg.min_axis_quality {
            return None;
        }
        let u = m.axis();
        let along = u.dot(&f);
        let sigma = across_sigma(est, u);
        let g = m.body_flow_single(along, rates);
        Some(RigEstimate {
            flow: BodyFlow {
                x_rad_s: g.x,
                y_rad_s: g.y,
                quality: self.quality(along.to_degrees(), sigma.to_degrees()),
                valid: true,
            },
            cov: u * u.transpose() * (sigma * sigma),
            axes: 1,
            ..*est
        })
    }

    /// Whether `alt` (solved with the slow method's direction) leaves the one direction `one`
    /// measured by more than [`RigConfig::slow_direction_min_deg`]: a motion along a retina's
    /// rows reads its projection, and the body rates fill the other axis better than the slow
    /// method's noisier reading.
    fn oblique(&self, one: &RigEstimate, alt: &RigEstimate) -> bool {
        let Some((e1, e2)) = one_direction(one) else {
            return false;
        };
        let f = Vector2::new(alt.flow.x_rad_s, alt.flow.y_rad_s);
        let f1 = Vector2::new(one.flow.x_rad_s, one.flow.y_rad_s);
        // The perpendicular it gives, against the body rates' fill, beyond its own σ.
        off_by(e1, e2, f, self.cfg.slow_direction_min_deg)
            && libm::fabs(e2.dot(&(f - f1))) > across_sigma(alt, e2)
    }

    /// Whether `alone` (the slow method's estimates alone) puts the motion more than
    /// [`RigConfig::off_axis_max_deg`] off the one direction `one` measured, by more than its
    /// σ across it: then that direction's reading is no projection whatever it reads (a
    /// retina nearly across the motion answers a chance match, or `|f|²/(u·f)` ≫ `|f|`), while
    /// [`Rig::oblique`]'s test, on the solution the reading itself pulls towards its axis, can
    /// miss it (measured on `circle`: −216 °/s from 24 LMSs of the retina 80° off the motion,
    /// quality 132, sent as the flow).
    fn far_off(&self, one: &RigEstimate, alone: &RigEstimate) -> bool {
        let (true, Some((e1, e2))) = (self.cfg.off_axis_max_deg > 0.0, one_direction(one)) else {
            return false;
        };
        let f = Vector2::new(alone.flow.x_rad_s, alone.flow.y_rad_s);
        off_by(e1, e2, f, self.cfg.off_axis_max_deg)
            && libm::fabs(e2.dot(&f)) > across_sigma(alone, e2)
    }

    /// Whether the slow estimate `s` of a retina vetoes the time-of-travel estimate `e` of its
    /// channel `ch` ([`RigConfig::slow_veto_ratio`], [`RigConfig::slow_veto_along_sigmas`]).
    /// Here, as in the hand-over and the calibration, time of travel counts with its measured
    /// value ([`Estimate::measured_dps`]: without the fusion's latency compensation), which
    /// describes the moment the slow estimate does; what is solved and sent is extrapolated.
    pub fn vetoes(&self, ch: usize, e: &Estimate, s: Option<SlowEstimate>) -> bool {
        let Some(s) = s else {
            return false;
        };
        if !e.valid || !s.measured {
            return false;
        }
        let [vx, vy] = s.v_dps;
        let of = f64::from(e.measured_dps());
        if self.cfg.slow_veto_ratio > 0.0 {
            let sigma = libm::sqrt(libm::fmax(s.cov_dps2[0][0] + s.cov_dps2[1][1], 0.0));
            let bound = libm::sqrt(vx * vx + vy * vy) + self.cfg.slow_veto_sigmas * sigma;
            if bound.is_finite() && libm::fabs(of) > self.cfg.slow_veto_ratio * bound {
                return true;
            }
        }
        // Along the rows (a retina's rows channel, not its `--lms hex` diagonals), within the
        // slow method's range: its reading along them, its calibrated gain divided out.
        let k = self.cfg.slow_veto_along_sigmas;
        let parent = self.parent_of(ch);
        if k <= 0.0 || parent != ch || libm::fabs(of) > self.cfg.slow_direction_max_dps {
            return false;
        }
        let (g, _) = self.slow_gain(parent);
        let g = if g.is_finite() && g >= self.cfg.slow_gain_min {
            g
        } else {
            1.0
        };
        let sx = libm::sqrt(libm::fmax(s.cov_dps2[0][0], 0.0)) / g;
        let d = libm::fabs(of - vx / g);
        sx.is_finite() && d.is_finite() && d > k * sx
    }

    /// Weighted least squares over `obs` (see the module docs).
    pub fn solve(&self, obs: &[Option<Observation>], rates: Option<(f64, f64)>) -> RigEstimate {
        let mut use_ = [false; MAX_OBS];
        for (u, o) in use_.iter_mut().zip(obs) {
            *u = o.is_some();
        }
        let mut rejected = 0u8;
        loop {
            let n_used = use_.iter().filter(|&&u| u).count();
            let Some(sol) = self.solve_once(obs, &use_, rates) else {
                return RigEstimate::default();
            };
            if sol.axes < 2 {
                return RigEstimate { rejected, ..sol };
            }
            let f = Vector2::new(sol.flow.x_rad_s, sol.flow.y_rad_s);
            let along_used = obs
                .iter()
                .zip(&use_)
                .filter(|(o, u)| **u && matches!(o, Some(Observation::Along { .. })))
                .count();
            // Only among two or more time-of-travel directions: one retina's rows beside the
            // slow method keep the single-axis rule.
            if self.cfg.off_axis_max_deg > 0.0 && f.norm() > 0.0 && along_used >= 2 {
                // The time-of-travel observation farthest off the flow's direction, beyond it.
                let cos_max = libm::cos(self.cfg.off_axis_max_deg.to_radians());
                let mut far: Option<(usize, f64)> = None;
                for (i, o) in obs.iter().enumerate().take(MAX_OBS) {
                    if let (true, Some(Observation::Along { u, .. })) = (use_[i], o) {
                        let c = libm::fabs(u.dot(&f)) / f.norm();
                        if c < cos_max && far.is_none_or(|w| c < w.1) {
                            far = Some((i, c));
                        }
                    }
                }
                if let Some((i, _)) = far {
                    use_[i] = false;
                    let check = self.solve_once(obs, &use_, rates);
                    // Down to one direction only with the body rates to fill the other.
                    let to_one = self.cfg.off_axis_to_one && rates.is_some();
                    if check.is_some_and(|c| c.axes == 2 || to_one) {
                        rejected += 1;
                        continue;
                    }
                    use_[i] = true;
                }
            }
            if n_used < 3 {
                return RigEstimate { rejected, ..sol };
            }
            // The observation that fits worst, normalised by its own σ.
            let mut worst: Option<(usize, f64)> = None;
            for (i, o) in obs.iter().enumerate().take(MAX_OBS) {
                let (true, Some(o)) = (use_[i], o) else {
                    continue;
                };
                let r = match *o {
                    Observation::Along { u, value, sigma } => {
                        let (res, s) = along_residual(u, value, sigma, &f);
                        libm::fabs(res) / s
                    }
                    Observation::Full { value, cov } => {
                        let d = value - f;
                        cov.try_inverse()
                            .map_or(0.0, |ci| libm::sqrt(libm::fmax(d.dot(&(ci * d)), 0.0)))
                    }
                };
                if worst.is_none_or(|w| r > w.1) {
                    worst = Some((i, r));
                }
            }
            match worst {
                Some((i, r)) if r > self.cfg.reject_sigma => {
                    use_[i] = false;
                    // Dropping it must leave both axes measured, else keep what we had.
                    let check = self.solve_once(obs, &use_, rates);
                    if check.is_none_or(|c| c.axes < 2) {
                        return RigEstimate { rejected, ..sol };
                    }
                    rejected += 1;
                }
                _ => return RigEstimate { rejected, ..sol },
            }
        }
    }

    fn solve_once(
        &self,
        obs: &[Option<Observation>],
        use_: &[bool; MAX_OBS],
        rates: Option<(f64, f64)>,
    ) -> Option<RigEstimate> {
        let mut info = Matrix2::<f64>::zeros();
        let mut eta = Vector2::<f64>::zeros();
        let mut used = 0u8;
        for (i, o) in obs.iter().enumerate().take(MAX_OBS) {
            let (true, Some(o)) = (use_[i], o) else {
                continue;
            };
            match *o {
                Observation::Along { u, value, sigma } => {
                    let w = 1.0 / (sigma * sigma);
                    info += u * u.transpose() * w;
                    eta += u * (value * w);
                }
                Observation::Full { value, cov } => {
                    let ci = cov.try_inverse()?;
                    info += ci;
                    eta += ci * value;
                }
            }
            used += 1;
        }
        if used == 0 {
            return None;
        }
        let (l1, l2, e1) = eig2(&info);
        if !(l1 > 0.0 && l1.is_finite()) {
            return None;
        }
        if l2 >= self.cfg.min_info_ratio * l1 {
            let cov = info.try_inverse()?;
            let linear = cov * eta;
            let (f, cov) = refine(obs, use_, linear).unwrap_or((linear, cov));
            // Quality of the weaker axis: its σ against the flow along it.
            let (c1, _, ce) = eig2(&cov);
            let weak = ce.dot(&f).to_degrees();
            let q = self.quality(weak, libm::sqrt(c1).to_degrees());
            return Some(RigEstimate {
                flow: BodyFlow {
                    x_rad_s: f.x,
                    y_rad_s: f.y,
                    quality: q,
                    valid: true,
                },
                cov,
                used,
                rejected: 0,
                axes: 2,
                vetoed: 0,
            });
        }
        // One direction measured (e1): its component from the data, the other from the rates.
        let e2 = Vector2::new(-e1.y, e1.x);
        let along = e1.dot(&eta) / l1;
        let perp = rates.map_or(0.0, |(p, q)| e2.dot(&Vector2::new(p, q)));
        let f = e1 * along + e2 * perp;
        let q = self.quality(along.to_degrees(), libm::sqrt(1.0 / l1).to_degrees());
        Some(RigEstimate {
            flow: BodyFlow {
                x_rad_s: f.x,
                y_rad_s: f.y,
                quality: q,
                valid: true,
            },
            cov: e1 * e1.transpose() / l1,
            used,
            rejected: 0,
            axes: 1,
            vetoed: 0,
        })
    }
}

/// The one direction a one-axis estimate measured (its covariance's major axis) and the one
/// across it; `None` when it measured nothing.
fn one_direction(one: &RigEstimate) -> Option<(Vector2<f64>, Vector2<f64>)> {
    let (l1, _, e1) = eig2(&one.cov);
    (l1 > 0.0).then(|| (e1, Vector2::new(-e1.y, e1.x)))
}

/// Whether the two-axis `rest` reads along the one direction `one` measures the same motion,
/// of the same sign and within a factor of 2 (the slow method's gain is divided out): it sees
/// the motion the reading describes.
fn agrees_along(one: &RigEstimate, rest: &RigEstimate) -> bool {
    let Some((e1, _)) = one_direction(one) else {
        return false;
    };
    let a = e1.dot(&Vector2::new(one.flow.x_rad_s, one.flow.y_rad_s));
    let b = e1.dot(&Vector2::new(rest.flow.x_rad_s, rest.flow.y_rad_s));
    a * b > 0.0 && libm::fabs(b) >= 0.5 * libm::fabs(a) && libm::fabs(b) <= 2.0 * libm::fabs(a)
}

/// Whether `f` lies more than `deg` degrees off the direction `e1` (`e2` across it).
fn off_by(e1: Vector2<f64>, e2: Vector2<f64>, f: Vector2<f64>, deg: f64) -> bool {
    libm::fabs(e2.dot(&f)) > libm::fabs(e1.dot(&f)) * libm::tan(deg.to_radians())
}

/// σ of estimate `e` along `e2`.
fn across_sigma(e: &RigEstimate, e2: Vector2<f64>) -> f64 {
    libm::sqrt(libm::fmax(e2.dot(&(e.cov * e2)), 0.0))
}

/// Time of travel's law (`hex-lms.md`): along direction `u` a motion `f` (isotropic texture)
/// gives the delay `Δφ·(u·f)/|f|²`, i.e. the reading `OF = |f|²/(u·f)` — the projection `u·f`
/// only when `f` is along `u`. The residual of an [`Observation::Along`] is taken on the inverse,
/// where the law is linear in `w = f/|f|²` and a retina nearly across the motion (delay ≈ 0,
/// `OF` → ∞) stays well-conditioned: `(1/OF − u·f/|f|², σ/OF²)`.
fn along_residual(u: Vector2<f64>, value: f64, sigma: f64, f: &Vector2<f64>) -> (f64, f64) {
    let n2 = f.norm_squared();
    let g = if n2 > 0.0 { u.dot(f) / n2 } else { 0.0 };
    if libm::fabs(value) < 1e-9 {
        // No delay the law allows (|OF| ≥ |f|): only a zero flow reads 0.
        return (value - u.dot(f), sigma);
    }
    (1.0 / value - g, sigma / (value * value))
}

/// Gauss–Newton on the observations under time of travel's law ([`along_residual`]) from the
/// law's closed form, when the [`Observation::Along`] used span both axes on their own (the slow
/// method's [`Observation::Full`] join it, linear). Returns the flow and its covariance, or
/// `None` (then the projection solution `f0` stands) when they do not, the flow is ≈ 0, or the
/// iteration does not settle.
fn refine(
    obs: &[Option<Observation>],
    use_: &[bool; MAX_OBS],
    f0: Vector2<f64>,
) -> Option<(Vector2<f64>, Matrix2<f64>)> {
    let used = || {
        obs.iter()
            .zip(use_)
            .take(MAX_OBS)
            .filter_map(|(o, &u)| o.filter(|_| u))
    };
    let along = |o: &Observation| match *o {
        Observation::Along { value, .. } => Some(value),
        Observation::Full { .. } => None,
    };
    if used().filter_map(|o| along(&o)).next().is_none()
        || used()
            .filter_map(|o| along(&o))
            .any(|v| libm::fabs(v) < 1e-9)
    {
        return None;
    }
    // Start from the law's closed form (w = f/|f|² is a linear least squares).
    let mut f = {
        let (mut info, mut eta) = (Matrix2::<f64>::zeros(), Vector2::<f64>::zeros());
        for o in used() {
            if let Observation::Along { u, value, sigma } = o {
                let w = libm::pow(value * value / sigma, 2.0);
                info += u * u.transpose() * w;
                eta += u * (w / value);
            }
        }
        // Only where the retinas alone measure both axes: one retina's rows with the slow
        // method beside them would read a slow-method gain error as motion across the rows (the
        // law ties |f|² to the reading), so that case keeps the projection.
        let (l1, l2, _) = eig2(&info);
        match info.try_inverse() {
            Some(ci) if l1 > 0.0 && l2 >= 1e-4 * l1 => {
                let w = ci * eta;
                let n2 = w.norm_squared();
                if n2 > 0.0 {
                    w / n2
                } else {
                    return None;
                }
            }
            _ => return None,
        }
    };
    let scale = libm::fmax(f0.norm(), f.norm());
    if !(scale > 1e-9 && scale.is_finite()) {
        return None;
    }
    for _ in 0..20 {
        let n2 = f.norm_squared();
        if !(n2 > 1e-18 && n2.is_finite()) {
            return None;
        }
        let (mut info, mut grad) = (Matrix2::<f64>::zeros(), Vector2::<f64>::zeros());
        for o in used() {
            match o {
                Observation::Along { u, value, sigma } => {
                    let (r, s) = along_residual(u, value, sigma, &f);
                    // ∂(u·f/|f|²)/∂f
                    let j = u / n2 - f * (2.0 * u.dot(&f) / (n2 * n2));
                    let w = 1.0 / (s * s);
                    info += j * j.transpose() * w;
                    grad += j * (r * w);
                }
                Observation::Full { value, cov } => {
                    let ci = cov.try_inverse()?;
                    info += ci;
                    grad += ci * (value - f);
                }
            }
        }
        let cov = info.try_inverse()?;
        let step = cov * grad;
        f += step;
        if !f.norm().is_finite() || f.norm() >= 10.0 * scale {
            return None;
        }
        if step.norm() <= 1e-10 * scale {
            return Some((f, cov));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Vector2<f64>, x: f64, y: f64) -> bool {
        (a.x - x).abs() < 1e-12 && (a.y - y).abs() < 1e-12
    }

    #[test]
    fn sign_rules_for_default_and_rotated_mounts() {
        // Forward flight: ground features move towards −x in the sensor → +Y body flow.
        let m = Mount::new(0.0);
        let f = m.body_flow_single(-1.0, None);
        assert!(close(f, 0.0, 1.0), "{f}");
        // Pure pitch rotation q: the retina sees OF = −q; the body flow equals the gyro.
        let q = 0.5;
        assert!(close(m.body_flow_single(-q, Some((0.0, q))), 0.0, q));
        // x along the body's right (yaw 90°): rightward motion moves features towards −x → −X.
        let m = Mount::new(90.0);
        let f = m.body_flow_single(-1.0, None);
        assert!(close(f, -1.0, 0.0), "{f}");
        // Pure roll p with that mounting: features move right, towards +x: OF = +p; gyro reported.
        let (p, q) = (0.3, -0.2);
        assert!(close(m.body_flow_single(p, Some((p, q))), p, q));
        // 45°: a pure rotation still reports the gyro.
        let m = Mount::new(45.0);
        let of = m.axis().dot(&Vector2::new(p, q));
        assert!(close(m.body_flow_single(of, Some((p, q))), p, q));
        assert!((m.axis().dot(&m.perpendicular())).abs() < 1e-15);
    }

    #[test]
    fn invalid_estimates_give_no_flow_and_valid_ones_quality_at_least_one() {
        let m = Mount::new(0.0);
        assert_eq!(
            m.body_flow(&Estimate::default(), Some((1.0, 1.0))),
            BodyFlow::default()
        );
        let e = Estimate {
            of_dps: -57.29578,
            valid: true,
            quality: 0,
            ..Default::default()
        };
        let b = m.body_flow(&e, None);
        assert!(b.valid && b.quality == 1 && (b.y_rad_s - 1.0).abs() < 1e-6);
    }

    fn est(of_dps: f32, quality: u8) -> Estimate {
        Estimate {
            of_dps,
            quality,
            valid: true,
            ..Default::default()
        }
    }

    /// A slow estimate that saw the texture, reading `(vx, vy)` °/s with the model's σ
    /// `0.3·|v|` and noise σ `noise` °/s, `valid` or not (beyond its speed or σ).
    fn model_slow(vx: f64, vy: f64, noise: f64, valid: bool) -> SlowEstimate {
        let s2 = (0.3 * libm::sqrt(vx * vx + vy * vy)).powi(2) + noise * noise;
        SlowEstimate {
            v_dps: [vx, vy],
            cov_dps2: [[s2, 0.0], [0.0, s2]],
            noise_sigma_dps: noise,
            measured: true,
            valid,
            ..Default::default()
        }
    }

    /// The default rig at 0°/90°, and the same without the slow method's direction.
    fn rig_and_no_slow_direction() -> (Rig, Rig) {
        let off = RigConfig {
            slow_direction_max_dps: 0.0,
            ..RigConfig::default()
        };
        (
            Rig::new(RigConfig::default(), &[0.0, 90.0]),
            Rig::new(off, &[0.0, 90.0]),
        )
    }

    fn deg(r: &RigEstimate) -> (f64, f64) {
        (r.flow.x_rad_s.to_degrees(), r.flow.y_rad_s.to_degrees())
    }

    #[test]
    fn in_the_hand_over_band_the_slow_method_decides_along_or_oblique_too() {
        // 30 °/s along retina 0's rows (body flow (0, 30) °/s: u = (0, −1) reads −30), below
        // the 40 °/s hand-over, so the slow estimates are fused beside it and give the other
        // axis. They are valid (≤ 30 °/s) with the model's σ 0.3·|v| and 3 °/s of noise.
        let valid_slow = |vx: f64, vy: f64| model_slow(vx, vy, 3.0, true);
        let (rig, off) = rig_and_no_slow_direction();
        let along = [est(-30.0, 150), Estimate::default()];
        let rates = Some((0.02, 0.1));
        // Retina 0's slow estimate in its frame (vx along its rows = −f_y, vy across = f_x),
        // retina 1's (vx = f_x, vy = f_y). Scattered within 20° of the rows: the reading
        // stands, the body rates fill x — where the fused solution took the slow method's x.
        for (fx, fy) in [(8.0, 29.0), (-6.0, 28.0)] {
            let s = [Some(valid_slow(-fy, fx)), Some(valid_slow(fx, fy))];
            let r = rig.estimate_with_slow(&along, &s, rates);
            assert_eq!(r.axes, 1, "{r:?}");
            assert!((r.flow.x_rad_s - 0.02).abs() < 1e-12, "{r:?}");
            assert!((deg(&r).1 - 30.0).abs() < 1e-9, "{r:?}");
            let r = off.estimate_with_slow(&along, &s, rates);
            assert_eq!(r.axes, 2, "{r:?}");
            assert!((deg(&r).0 - 0.02f64.to_degrees()).abs() > 1.0, "{r:?}");
        }
        // Put 40° off the rows by more than its σ: both axes, the slow method's x kept.
        let (fx, fy) = (25.0, 30.0);
        let s = [Some(valid_slow(-fy, fx)), Some(valid_slow(fx, fy))];
        let r = rig.estimate_with_slow(&along, &s, rates);
        assert_eq!(r.axes, 2, "{r:?}");
        assert!(deg(&r).0 > 10.0, "{r:?}");
        // Time of travel alone (no slow estimate): one axis as before.
        let r = rig.estimate_with_slow(&along, &[None, None], rates);
        assert_eq!(r.axes, 1, "{r:?}");
    }

    #[test]
    fn a_lone_retinas_reading_of_an_oblique_motion_gives_way_to_the_slow_method() {
        // Slow estimates beyond the speed the slow method is valid at (45 °/s > 30): they saw
        // the texture, their σ is the model's 0.3·|v| and their noise σ 15 °/s.
        let fast_slow = |vx: f64, vy: f64, noise: f64| model_slow(vx, vy, noise, false);
        let (rig, off) = rig_and_no_slow_direction();
        let law = Rig::new(law_only(), &[0.0, 90.0]);
        // Body flow (32, 32) °/s, at 45° to both retinas. Retina 0 (u = (0, −1)) sees
        // v = (−32, 32) and its rows read |f|²/(u·f) = −64; retina 1's rows nothing. The slow
        // estimates read it 10 % low and 5° off.
        let (a, b) = (29.0 * libm::cos(0.087), 29.0 * libm::sin(0.087));
        let s0 = fast_slow(-(a - b), a + b, 15.0);
        let s1 = fast_slow(a + b, a - b, 15.0);
        let tt = [est(-64.0, 150), Estimate::default()];
        let r = rig.estimate_with_slow(&tt, &[Some(s0), Some(s1)], None);
        let (x, y) = deg(&r);
        assert_eq!(r.axes, 2);
        assert!((x - 32.0).abs() < 6.0 && (y - 32.0).abs() < 6.0, "{r:?}");
        assert!(r.flow.quality > 0);
        // Without it, the reading is taken as the projection: y 2× too large, x "no translation".
        let r = off.estimate_with_slow(&tt, &[Some(s0), Some(s1)], None);
        assert_eq!(r.axes, 1);
        assert!(
            ((deg(&r).1) - 64.0).abs() < 1e-9 && deg(&r).0 == 0.0,
            "{r:?}"
        );
        // Along retina 0's rows (0, 40) °/s, the reading −40 stands and the body rates fill x,
        // however the slow estimates scatter within 20°.
        let along = [est(-40.0, 150), Estimate::default()];
        let rates = Some((0.02, 0.1));
        for (s0, s1) in [
            (fast_slow(-38.0, 4.0, 15.0), fast_slow(-4.0, 38.0, 15.0)),
            (fast_slow(-36.0, -9.0, 15.0), fast_slow(9.0, 36.0, 15.0)),
        ] {
            let r = rig.estimate_with_slow(&along, &[Some(s0), Some(s1)], rates);
            assert_eq!(r.axes, 1, "{r:?}");
            assert!((r.flow.x_rad_s - 0.02).abs() < 1e-12, "{r:?}");
            assert!((deg(&r).1 - 40.0).abs() < 1e-9, "{r:?}");
        }
        // The `circle` case: body flow (10, 30) °/s, 72° off retina 1's rows (body x), which
        // answered a chance −216 °/s from 24 LMSs with quality 132 while retina 0 measured
        // nothing; the solution with that reading pulled itself towards retina 1's axis and the
        // reading was sent. The slow estimates alone put the motion 72° off that axis: no
        // projection (`far_off`), whatever the solution with it says.
        let sd = |x: f64, y: f64, sigma: f64| RigEstimate {
            flow: BodyFlow {
                x_rad_s: x.to_radians(),
                y_rad_s: y.to_radians(),
                quality: 50,
                valid: true,
            },
            cov: Matrix2::identity() * sigma.to_radians().powi(2),
            axes: 2,
            ..RigEstimate::default()
        };
        let one = RigEstimate {
            cov: Matrix2::new(20f64.to_radians().powi(2), 0.0, 0.0, 0.0),
            axes: 1,
            ..sd(-216.0, 0.0, 0.0)
        };
        assert!(rig.far_off(&one, &sd(10.0, 30.0, 15.0)));
        // Within 45° of the axis, or across it by less than its σ: the reading may stand.
        assert!(!rig.far_off(&one, &sd(-30.0, 25.0, 15.0)));
        assert!(!rig.far_off(&one, &sd(3.0, 8.0, 15.0)));
        assert!(!law.far_off(&one, &sd(10.0, 30.0, 15.0)));
        // No time of travel at all: the fast slow estimates give the flow, with a low quality.
        let none = [Estimate::default(), Estimate::default()];
        let r = rig.estimate_with_slow(&none, &[Some(s0), Some(s1)], None);
        assert!(r.flow.valid && r.axes == 2, "{r:?}");
        assert!(
            (deg(&r).0 - 29.0).abs() < 5.0 && (deg(&r).1 - 29.0).abs() < 5.0,
            "{r:?}"
        );
        assert!(r.flow.quality < 100, "{r:?}");
        assert!(
            !off.estimate_with_slow(&none, &[Some(s0), Some(s1)], None)
                .flow
                .valid
        );
        // In the dark (noise σ 40 °/s at 6 °/s read), beyond 80 °/s, or where the slow method
        // did not see the texture: nothing.
        for s in [
            fast_slow(4.0, 4.5, 40.0),
            fast_slow(70.0, 60.0, 15.0),
            SlowEstimate {
                measured: false,
                ..s0
            },
        ] {
            let r = rig.estimate_with_slow(&none, &[Some(s), Some(s)], None);
            assert!(!r.flow.valid, "{s:?}: {r:?}");
        }
        // One retina alone keeps the single-axis rule (the issue's: documented).
        let one = Rig::new(RigConfig::default(), &[0.0]);
        let r = one.estimate_with_slow(&tt[..1], &[Some(s0)], None);
        assert_eq!(r.axes, 1);
        assert!((deg(&r).1 - 64.0).abs() < 1e-9, "{r:?}");
    }

    #[test]
    fn one_retina_is_the_single_axis_rule_with_its_own_quality() {
        for yaw in [0.0, 90.0, 45.0, -30.0] {
            let rig = Rig::new(RigConfig::default(), &[yaw]);
            let m = Mount::new(yaw);
            let rates = Some((0.3, -0.2));
            for (of, q) in [(-80.0f32, 200u8), (15.0, 40), (300.0, 255)] {
                let r = rig.estimate(&[est(of, q)], rates);
                let want = m.body_flow_single(f64::from(of).to_radians(), rates);
                assert!(
                    (r.flow.x_rad_s - want.x).abs() < 1e-9
                        && (r.flow.y_rad_s - want.y).abs() < 1e-9,
                    "{yaw} {r:?}"
                );
                assert_eq!(r.axes, 1);
                assert!(
                    i32::from(r.flow.quality).abs_diff(i32::from(q)) <= 1,
                    "{q} → {}",
                    r.flow.quality
                );
            }
        }
        let rig = Rig::new(RigConfig::default(), &[0.0]);
        assert!(!rig.estimate(&[Estimate::default()], None).flow.valid);
    }

    /// Each mount's reading of the body flow `f` under time of travel's law, `|f|²/(u·f)`, with
    /// quality `q`.
    fn law_readings(rig: &Rig, f: Vector2<f64>, q: u8) -> alloc::vec::Vec<Estimate> {
        rig.mounts()
            .iter()
            .map(|m| est((f.norm_squared() / m.axis().dot(&f)).to_degrees() as f32, q))
            .collect()
    }

    /// The law alone: every direction's reading taken, however far off the motion (the
    /// simulator's ideal readings below), without [`RigConfig::off_axis_max_deg`].
    fn law_only() -> RigConfig {
        RigConfig {
            off_axis_max_deg: 0.0,
            ..RigConfig::default()
        }
    }

    #[test]
    fn a_reading_far_off_the_motion_is_dropped() {
        // Motion along retina 0's rows at 40 °/s; retina 1 (90°) answers a chance 200 °/s. The
        // law alone bends the flow towards it; the off-axis gate drops it, and the rates fill
        // the axis nobody measures reliably.
        let f = Vector2::new(0.0, -40f64.to_radians());
        let e = [est(40.0, 200), est(200.0, 200)];
        let rates = Some((0.01, 0.0));
        let law = Rig::new(law_only(), &[0.0, 90.0]).estimate(&e, rates);
        assert_eq!(law.axes, 2);
        assert!((law.flow.x_rad_s - f.x).abs() > 0.05, "{law:?}");
        let rig = Rig::new(RigConfig::default(), &[0.0, 90.0]);
        let r = rig.estimate(&e, rates);
        assert_eq!((r.axes, r.rejected), (1, 1), "{r:?}");
        assert!((r.flow.x_rad_s - 0.01).abs() < 1e-9 && (r.flow.y_rad_s - f.y).abs() < 1e-9);
        // Without body rates nothing would fill the other axis: both stay.
        let r = rig.estimate(&e, None);
        assert_eq!((r.axes, r.rejected), (2, 0), "{r:?}");
        // 30° off retina 0's rows, 60° off retina 1's: with rates the 45° limit drops retina 1;
        // without, or with a limit past 60°, both stay and the law solves exactly.
        let f = Vector2::new(0.5, -3f64.sqrt() / 2.0) * 0.7;
        let ofs = law_readings(&rig, f, 200);
        let r = rig.estimate(&ofs, rates);
        assert_eq!((r.axes, r.rejected), (1, 1), "60° off: {r:?}");
        let r = rig.estimate(&ofs, None);
        assert_eq!((r.axes, r.rejected), (2, 0), "{r:?}");
        assert!((Vector2::new(r.flow.x_rad_s, r.flow.y_rad_s) - f).norm() < 1e-6);
        // One retina's rows beside the slow method: the single-axis rule, no gate (the slow
        // estimate puts the motion 60° off the rows; the reading still counts).
        let one = Rig::new(RigConfig::default(), &[0.0]);
        let obs = [
            one.observe(0, &est(40.0, 200)),
            Some(Observation::Full {
                value: Vector2::new(0.6, -0.35),
                cov: Matrix2::identity() * 1e-2,
            }),
        ];
        assert_eq!(one.solve(&obs, rates).rejected, 0);
        let r = Rig::new(
            RigConfig {
                off_axis_max_deg: 61.0,
                ..RigConfig::default()
            },
            &[0.0, 90.0],
        )
        .estimate(&ofs, None);
        assert_eq!((r.axes, r.rejected), (2, 0), "{r:?}");
        assert!((Vector2::new(r.flow.x_rad_s, r.flow.y_rad_s) - f).norm() < 1e-6);
    }

    #[test]
    fn hex_retinas_are_three_channels_each() {
        let mut rig = Rig::with_lms(RigConfig::default(), &[0.0, 90.0], LmsSet::Hex);
        assert_eq!((rig.mounts().len(), rig.retinas()), (6, 2));
        let yaws: alloc::vec::Vec<f64> = rig.mounts().iter().map(Mount::yaw_deg).collect();
        assert_eq!(yaws, [0.0, 90.0, 120.0, 60.0, 210.0, 150.0]);
        assert_eq!(
            (0..3)
                .map(|d| rig.channel(1, d))
                .collect::<alloc::vec::Vec<_>>(),
            [Some(1), Some(4), Some(5)]
        );
        assert_eq!((rig.channel(2, 0), rig.channel(0, 3)), (None, None));
        assert_eq!((rig.parent_of(3), rig.parent_of(5)), (0, 1));
        // A 60° channel reads the image velocity along the retina's 60° direction: body flow
        // (flow_x, flow_y) = (0, −1) is image velocity (1, 0) (forward), along x̂_r of yaw 0;
        // the 60° direction (½, √3/2) sees ½ of it.
        let f = Vector2::new(0.0, -1.0);
        assert!((rig.mounts()[3].axis().dot(&f) - 0.5).abs() < 1e-12);
        // Re-mounting retina 1 moves its diagonal channels too.
        rig.set_mount_yaw(1, 45.0);
        let yaws: alloc::vec::Vec<f64> = rig.mounts().iter().map(Mount::yaw_deg).collect();
        assert_eq!(yaws, [0.0, 45.0, 120.0, 60.0, 165.0, 105.0]);
        // The rows channel's slow estimate vetoes a diagonal's chance match.
        let s = SlowEstimate {
            v_dps: [3.0, 2.0],
            cov_dps2: [[1.0, 0.0], [0.0, 1.0]],
            measured: true,
            valid: true,
            ..Default::default()
        };
        let mut e = alloc::vec![Estimate::default(); 6];
        e[2] = est(300.0, 200);
        let slows = [Some(s), None, None, None, None, None];
        let r = rig.estimate_with_slow(&e, &slows, Some((0.0, 0.0)));
        assert_eq!(r.vetoed, 1, "{r:?}");
    }

    #[test]
    fn two_orthogonal_retinas_give_both_axes_and_the_weaker_quality() {
        // Forward 0.5 rad/s and rightward 0.2 rad/s of image motion: flow_y = 0.5·… let the
        // truth be f = (−0.3, 0.8) rad/s; retina yaw 0 reads u0·f, yaw 90 reads u90·f.
        // Each reads time of travel's law, |f|²/(u·f) (not the projection u·f).
        let f = Vector2::new(-0.3, 0.8);
        let law = |m: &Mount| (f.norm_squared() / m.axis().dot(&f)).to_degrees() as f32;
        let rig = Rig::new(law_only(), &[0.0, 90.0]);
        let ofs: alloc::vec::Vec<f32> = rig.mounts().iter().map(law).collect();
        let r = rig.estimate(&[est(ofs[0], 230), est(ofs[1], 120)], Some((5.0, 5.0)));
        assert!(
            (r.flow.x_rad_s - f.x).abs() < 1e-6 && (r.flow.y_rad_s - f.y).abs() < 1e-6,
            "{r:?}"
        );
        assert_eq!((r.axes, r.used), (2, 2));
        assert!(r.flow.quality.abs_diff(120) <= 1, "{r:?}");
        // Any two non-parallel axes work.
        let rig = Rig::new(law_only(), &[10.0, 70.0]);
        let e: alloc::vec::Vec<Estimate> = rig.mounts().iter().map(|m| est(law(m), 200)).collect();
        let r = rig.estimate(&e, None);
        assert!(
            (r.flow.x_rad_s - f.x).abs() < 1e-6 && (r.flow.y_rad_s - f.y).abs() < 1e-6,
            "{r:?}"
        );
        // Parallel retinas measure one axis only: the other comes from the rates.
        let rig = Rig::new(law_only(), &[0.0, 180.0]);
        let r = rig.estimate(&[est(-20.0, 200), est(20.0, 200)], Some((0.1, 0.0)));
        assert_eq!(r.axes, 1);
        assert!(
            (r.flow.x_rad_s - 0.1).abs() < 1e-9
                && (r.flow.y_rad_s - 20f64.to_radians()).abs() < 1e-9
        );
    }

    #[test]
    fn oblique_motion_is_read_under_time_of_travels_law() {
        // 45° to both retinas of 0,90 at 46 °/s: each row reads |f|²/(u·f) = 65 °/s, the
        // projection (what the plain least squares assumed) 32.5 °/s.
        let f = Vector2::new(-1.0, 1.0) * (46f64.to_radians() / 2f64.sqrt());
        let rig = Rig::new(law_only(), &[0.0, 90.0]);
        let law = |m: &Mount| (f.norm_squared() / m.axis().dot(&f)).to_degrees() as f32;
        let e: alloc::vec::Vec<Estimate> = rig.mounts().iter().map(|m| est(law(m), 200)).collect();
        assert!((f64::from(e[0].of_dps).abs() - 46.0 * 2f64.sqrt()).abs() < 1e-3);
        let r = rig.estimate(&e, None);
        assert!(
            (Vector2::new(r.flow.x_rad_s, r.flow.y_rad_s) - f).norm() < 1e-6,
            "{r:?}"
        );
        // Every direction, and a rig at other yaws with a third retina.
        for deg in (0..360).step_by(15) {
            let f = Vector2::new(
                f64::from(deg).to_radians().cos(),
                f64::from(deg).to_radians().sin(),
            ) * 0.8;
            let rig = Rig::new(law_only(), &[20.0, 80.0, 140.0]);
            // A retina (nearly) across the motion sees no delay it can measure: invalid.
            let e: alloc::vec::Vec<Estimate> = rig
                .mounts()
                .iter()
                .map(|m| {
                    let c = m.axis().dot(&f);
                    if c.abs() < 0.2 * f.norm() {
                        Estimate::default()
                    } else {
                        est((f.norm_squared() / c).to_degrees() as f32, 200)
                    }
                })
                .collect();
            let r = rig.estimate(&e, None);
            assert_eq!(r.axes, 2, "{deg}°");
            assert!(
                (Vector2::new(r.flow.x_rad_s, r.flow.y_rad_s) - f).norm() < 1e-5,
                "{deg}° {r:?}"
            );
        }
        // With a slow-method (two-axis, linear) observation in the hand-over zone: consistent
        // readings give the same flow; its weight pulls only as far as its σ says.
        let f = Vector2::new(0.3, 0.5);
        let rig = Rig::new(law_only(), &[0.0, 90.0]);
        let e = law_readings(&rig, f, 150);
        let mut obs = [None; 3];
        obs[0] = rig.observe(0, &e[0]);
        obs[1] = rig.observe(1, &e[1]);
        obs[2] = Some(Observation::Full {
            value: f,
            cov: Matrix2::identity() * 1e-4,
        });
        let r = rig.solve(&obs, None);
        assert!(
            (Vector2::new(r.flow.x_rad_s, r.flow.y_rad_s) - f).norm() < 1e-6,
            "{r:?}"
        );
        obs[2] = Some(Observation::Full {
            value: f * 0.5,
            cov: Matrix2::identity() * 1e-2,
        });
        let r = rig.solve(&obs, None);
        let got = Vector2::new(r.flow.x_rad_s, r.flow.y_rad_s);
        assert!(
            (got - f).norm() < (got - f * 0.5).norm() && (got - f).norm() > 1e-3,
            "{r:?}"
        );
    }

    #[test]
    fn three_retinas_reject_an_outlier_and_weights_follow_sigma() {
        let f = Vector2::new(0.4, -0.6);
        let yaws = [0.0, 60.0, 120.0, 90.0];
        let rig = Rig::new(law_only(), &yaws);
        let mut e = law_readings(&rig, f, 220);
        // A wrong retina: a sign error on one that reads the motion well (46 °/s). (Under the
        // law, a retina nearly across the motion — the one at 120° reads 642 °/s — pins
        // `u·f/|f|²` ≈ 0 whatever its sign, so an error there hardly matters.)
        e[1].of_dps = -e[1].of_dps;
        let r = rig.estimate(&e, None);
        assert_eq!((r.used, r.rejected), (3, 1), "{r:?}");
        assert!(
            (r.flow.x_rad_s - f.x).abs() < 1e-4 && (r.flow.y_rad_s - f.y).abs() < 1e-4,
            "{r:?}"
        );
        // Known answer of the weighted normal equations: two consistent readings of the same
        // axis with σ 1 and 2 average with weights 4:1.
        let obs = [
            Some(Observation::Along {
                u: Vector2::new(0.0, 1.0),
                value: 1.0,
                sigma: 0.01,
            }),
            Some(Observation::Along {
                u: Vector2::new(0.0, 1.0),
                value: 1.02,
                sigma: 0.02,
            }),
            Some(Observation::Along {
                u: Vector2::new(1.0, 0.0),
                value: 0.0,
                sigma: 0.01,
            }),
        ];
        let r = rig.solve(&obs, None);
        assert!((r.flow.y_rad_s - 1.004).abs() < 1e-12, "{r:?}");
        assert!((r.cov[(1, 1)] - 1.0 / (1.0 / 1e-4 + 1.0 / 4e-4)).abs() < 1e-12);
        // A two-axis observation alone measures both axes.
        let obs = [Some(Observation::Full {
            value: Vector2::new(0.01, -0.02),
            cov: Matrix2::new(1e-6, 0.0, 0.0, 4e-6),
        })];
        let r = rig.solve(&obs, None);
        assert_eq!(r.axes, 2);
        assert!((r.flow.x_rad_s - 0.01).abs() < 1e-12 && (r.flow.y_rad_s + 0.02).abs() < 1e-12);
    }

    #[test]
    fn the_gyro_brings_estimates_to_the_present() {
        // Hover, retina at yaw 0: the slow method saw (through its window) a rotation of
        // (p, q) = (2, −1) °/s on top of a drift of (0.5, 0) °/s; the gyro reads (5, 3) °/s now.
        // The output is the drift plus the present rotation.
        let rig = Rig::new(RigConfig::default(), &[0.0]);
        let seen = Vector2::new(2.5f64.to_radians(), (-1f64).to_radians());
        // Body (fx, fy) → retina frame: v_x = u·f = −fy, v_y = u⊥·f = fx.
        let s = SlowEstimate {
            v_dps: [-seen.y.to_degrees(), seen.x.to_degrees()],
            cov_dps2: [[1.0, 0.0], [0.0, 1.0]],
            valid: true,
            ..Default::default()
        };
        let now = Vector2::new(5f64.to_radians(), 3f64.to_radians());
        let rot_seen = Vector2::new(2f64.to_radians(), (-1f64).to_radians());
        let r = rig.estimate_compensated(
            &[Estimate::default()],
            &[Some(s)],
            None,
            &[(None, Some(now - rot_seen))],
        );
        assert!((r.flow.x_rad_s.to_degrees() - 5.5).abs() < 1e-9, "{r:?}");
        assert!((r.flow.y_rad_s.to_degrees() - 3.0).abs() < 1e-9, "{r:?}");
        // Without a correction it is the estimate as it was.
        let r0 = rig.estimate_with_slow(&[Estimate::default()], &[Some(s)], None);
        assert!((r0.flow.x_rad_s - seen.x).abs() < 1e-12);
        // A time-of-travel reading gets the component along its rows: −(Δq) for yaw 0.
        let tot = Estimate {
            of_dps: -40.0,
            quality: 255,
            valid: true,
            ..Default::default()
        };
        let d = Vector2::new(0.0, 4f64.to_radians());
        let r = rig.estimate_compensated(&[tot], &[], None, &[(Some(d), None)]);
        assert!((r.flow.y_rad_s.to_degrees() - 44.0).abs() < 1e-9, "{r:?}");
    }

    #[test]
    fn the_gyro_calibrates_the_slow_method_in_hover_and_not_in_a_manoeuvre() {
        // The slow method reads 0.6 of a wobble (1.2 Hz, 3 °/s, both axes) plus noise-free
        // drift; the rotation the gyro saw is given. After 20 s the gain is 0.6.
        let cfg = RigConfig {
            use_gyro_gain: true,
            ..RigConfig::default()
        };
        let mut rig = Rig::new(cfg, &[30.0]);
        assert!(rig.gyro_gain(0).is_none());
        let m = rig.mounts()[0];
        let mut noise = 0x2545_f491_u64;
        for k in 0..1000 {
            let t = k as f64 * 0.02;
            let w = core::f64::consts::TAU * 1.2 * t;
            let rates = (
                3f64.to_radians() * libm::sin(w),
                3f64.to_radians() * libm::cos(1.3 * w),
            );
            let r = Vector2::new(rates.0, rates.1);
            noise = noise
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let n = ((noise >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.5;
            let e = SlowEstimate {
                t: TimeUs::from_secs_f64(t),
                v_dps: [
                    0.6 * m.axis().dot(&r).to_degrees() + 1.0 + n,
                    0.6 * m.perpendicular().dot(&r).to_degrees() - 0.5,
                ],
                measured: true,
                valid: true,
                ..Default::default()
            };
            rig.calibrate_gyro(0, &e, rates);
        }
        let (g, se) = rig.gyro_gain(0).expect("calibrated");
        assert!((g - 0.6).abs() < 0.02 && se < 0.03, "{g} ± {se}");
        assert_eq!(rig.slow_gain(0), (g, GainSource::Gyro));
        // Off by default: computed, reported, not used.
        let mut off = rig.clone();
        off.cfg.use_gyro_gain = false;
        assert_eq!(off.slow_gain(0), (1.0, GainSource::Prior));
        assert!(off.gyro_gain_raw(0).is_some());
        // Fast: the slow method reads 40 °/s, a manoeuvre: nothing is learnt.
        let mut rig = Rig::new(RigConfig::default(), &[0.0]);
        for k in 0..1000 {
            let e = SlowEstimate {
                t: TimeUs(k * 20_000),
                v_dps: [40.0 + (k % 7) as f64, 0.0],
                measured: true,
                valid: true,
                ..Default::default()
            };
            rig.calibrate_gyro(0, &e, ((k % 5) as f64 * 0.01, 0.0));
        }
        assert!(rig.gyro_gain_raw(0).is_none());
    }

    /// A valid slow estimate reading `(vx, vy)` °/s (retina frame) with σ `s` on each axis.
    fn slow_reading(vx: f64, vy: f64, s: f64, measured: bool) -> SlowEstimate {
        SlowEstimate {
            v_dps: [vx, vy],
            cov_dps2: [[s * s, 0.0], [0.0, s * s]],
            valid: true,
            measured,
            ..Default::default()
        }
    }

    #[test]
    fn the_slow_method_vetoes_a_time_of_travel_match_it_cannot_account_for() {
        let slow = slow_reading;
        let rig = Rig::new(RigConfig::default(), &[0.0, 90.0]);
        // Hover: retina 0's rows report −430 °/s (a chance match on slow ramps) while its slow
        // method reads (3, −2) ± 4 °/s: 430 > 3 × (3.6 + 2 × 5.7). The slow method is used
        // instead, on both retinas.
        let fast = est(-430.0, 150);
        let s0 = slow(3.0, -2.0, 4.0, true);
        let s1 = slow(-1.0, 2.0, 4.0, true);
        assert!(rig.vetoes(0, &fast, Some(s0)));
        let r = rig.estimate_with_slow(&[fast, Estimate::default()], &[Some(s0), Some(s1)], None);
        assert_eq!(r.vetoed, 1);
        assert_eq!(r.axes, 2);
        assert!(r.flow.x_rad_s.to_degrees().abs() < 4.0, "{r:?}");
        assert!(r.flow.y_rad_s.to_degrees().abs() < 4.0, "{r:?}");
        // Without the veto the match takes retina 0 (≥ the hand-over speed, its slow estimate is
        // left out) and, against retina 1's slow estimate, pulls the flow 7 °/s off.
        let off = Rig::new(
            RigConfig {
                slow_veto_ratio: 0.0,
                slow_veto_along_sigmas: 0.0,
                ..RigConfig::default()
            },
            &[0.0, 90.0],
        );
        let r = off.estimate_with_slow(&[fast, Estimate::default()], &[Some(s0), Some(s1)], None);
        assert_eq!(r.vetoed, 0);
        assert!(r.flow.y_rad_s.to_degrees() > 5.0, "{r:?}");
        // A speed the slow method allows is not vetoed by the ratio: 60 °/s while it reads
        // 20 ± 6 (its model error grows with the speed) — 60 < 3 × (20 + 2 × 8.5) …
        let ratio_only = Rig::new(
            RigConfig {
                slow_veto_along_sigmas: 0.0,
                ..RigConfig::default()
            },
            &[0.0, 90.0],
        );
        let s20 = slow(20.0, 0.0, 6.0, true);
        assert!(!ratio_only.vetoes(0, &est(60.0, 150), Some(s20)));
        // … but along the rows 60 is 40 from 20, more than 3 × 6: the rows answer to the slow
        // method's reading there (uncalibrated, its gain is 1), on either retina, while a speed
        // within 3σ of it, or beyond its range (80 °/s), or a diagonal channel's, is not.
        assert!(rig.vetoes(0, &est(60.0, 150), Some(s20)));
        assert!(rig.vetoes(1, &est(-45.0, 150), Some(slow(2.0, 1.0, 8.0, true))));
        assert!(!rig.vetoes(0, &est(30.0, 150), Some(slow(24.0, 3.0, 4.0, true))));
        assert!(!rig.vetoes(0, &est(90.0, 150), Some(s20)));
        let hex = Rig::with_lms(RigConfig::default(), &[0.0], LmsSet::Hex);
        assert!(hex.vetoes(0, &est(60.0, 150), Some(s20)));
        assert!(!hex.vetoes(1, &est(60.0, 150), Some(s20)));
        // Nor is anything when the slow method did not measure, or time of travel is invalid.
        assert!(!rig.vetoes(0, &fast, Some(slow(3.0, -2.0, 4.0, false))));
        assert!(!rig.vetoes(0, &fast, None));
        assert!(!rig.vetoes(0, &Estimate::default(), Some(s0)));
    }

    #[test]
    fn one_retina_leaves_a_worthless_other_axis_to_the_rates() {
        let slow = |vx, vy, s| slow_reading(vx, vy, s, true);
        let both_cfg = RigConfig {
            min_axis_quality: 0,
            ..RigConfig::default()
        };
        // Time of travel 30 °/s along the rows (quality 200, σ ≈ 1.6 °/s); the slow method reads
        // (24, 12) ± 9 °/s in the retina frame: across the rows 12 ± 9 °/s, quality 4. At yaw 0
        // the rows are body −y, at yaw 90 body +x (the test is the across-rows axis's quality,
        // whichever body axis that is).
        let tot = est(30.0, 200);
        let s = slow(24.0, 12.0, 9.0);
        for yaw in [0.0, 90.0, 30.0] {
            let m = Mount::new(yaw);
            let (u, w) = (m.axis(), m.perpendicular());
            let both = Rig::new(both_cfg, &[yaw]);
            let r = both.estimate_with_slow(&[tot], &[Some(s)], None);
            let f = |r: &RigEstimate| Vector2::new(r.flow.x_rad_s, r.flow.y_rad_s);
            assert_eq!(r.axes, 2, "{yaw}: {r:?}");
            assert!(w.dot(&f(&r)).to_degrees() > 5.0, "{yaw}: {r:?}");
            let rig = Rig::new(RigConfig::default(), &[yaw]);
            for rates in [None, Some((0.05, -0.02))] {
                let r = rig.estimate_with_slow(&[tot], &[Some(s)], rates);
                assert_eq!(r.axes, 1, "{yaw}: {r:?}");
                // The rows' direction keeps the blend (as with the other axis measured), the
                // other is the rates' rotation, and the quality is the rows' own.
                let b = f(&both.estimate_with_slow(&[tot], &[Some(s)], rates));
                let along = u.dot(&f(&r));
                assert!((along - u.dot(&b)).abs() < 1e-12, "{yaw}: {r:?}");
                assert!(along.to_degrees() > 28.0, "{yaw}: {r:?}");
                let fill = rates.map_or(0.0, |(p, q)| w.dot(&Vector2::new(p, q)));
                assert!((w.dot(&f(&r)) - fill).abs() < 1e-12, "{yaw}: {r:?}");
                assert!(r.flow.valid && r.flow.quality >= 100, "{yaw}: {r:?}");
            }
            // A slow reading good enough across the rows (12 ± 1 °/s: quality 253) stays.
            let good = slow(24.0, 12.0, 1.0);
            assert_eq!(rig.estimate_with_slow(&[tot], &[Some(good)], None).axes, 2);
        }
        // Two retinas keep both axes however weak the second (its quality is below 20 here):
        // leaving it to the rates would say the vehicle cannot drift that way.
        let two = Rig::new(RigConfig::default(), &[0.0, 90.0]);
        let r = two.estimate_with_slow(&[tot, Estimate::default()], &[Some(s), Some(s)], None);
        assert_eq!(r.axes, 2, "{r:?}");
        assert!(r.flow.quality < 20, "{r:?}");
    }

    #[test]
    fn just_after_fast_time_of_travel_the_slow_method_is_not_used() {
        // One retina at 100 °/s by time of travel until 1 s, then silent; the slow method reads
        // 3 °/s (beyond its range it reads little). Left out for `slow_after_fast_s` after the
        // last fast estimate, used after it; used at once with the rule off, and after a flow
        // of 60 °/s (< 2 × the hand-over).
        let slow = Some(model_slow(3.0, 0.0, 1.0, true));
        let run = |cfg: RigConfig, of: f32| {
            let mut rig = Rig::new(cfg, &[0.0]);
            let fast = [est(of, 200)];
            // (No slow estimate then: a slow reading of 3 °/s would veto it.)
            rig.advance(TimeUs(1_000_000), &fast, &[None]);
            let none = [Estimate::default()];
            [1_200_000, 1_290_000, 1_310_000, 1_500_000].map(|t| {
                rig.advance(TimeUs(t), &none, &[slow]);
                rig.estimate_with_slow(&none, &[slow], None).flow.valid
            })
        };
        let d = RigConfig::default();
        assert_eq!(d.slow_after_fast_s, 0.3);
        assert_eq!(run(d, 100.0), [false, false, true, true]);
        assert_eq!(run(d, -100.0), [false, false, true, true]);
        assert_eq!(run(d, 60.0), [true; 4]);
        let off = RigConfig {
            slow_after_fast_s: 0.0,
            ..d
        };
        assert_eq!(run(off, 100.0), [true; 4]);
    }

    #[test]
    fn a_slow_estimate_maps_the_retina_frame_onto_the_body_and_blends_by_sigma() {
        // Yaw 0: v_x (the OF) is −flow_y, v_y is +flow_x. Hover with a little drift.
        let slow = |vx, vy, s| slow_reading(vx, vy, s, false);
        let rig = Rig::new(RigConfig::default(), &[0.0]);
        let r = rig.estimate_with_slow(&[Estimate::default()], &[Some(slow(-3.0, 2.0, 1.0))], None);
        assert_eq!(r.axes, 2, "one retina measures both axes in hover");
        assert!((r.flow.x_rad_s - 2f64.to_radians()).abs() < 1e-12);
        assert!((r.flow.y_rad_s - 3f64.to_radians()).abs() < 1e-12);
        // Yaw 90: v_x is +flow_x, v_y is +flow_y.
        let rig = Rig::new(RigConfig::default(), &[90.0]);
        let r = rig.estimate_with_slow(&[Estimate::default()], &[Some(slow(-3.0, 2.0, 1.0))], None);
        assert!((r.flow.x_rad_s + 3f64.to_radians()).abs() < 1e-12, "{r:?}");
        assert!((r.flow.y_rad_s - 2f64.to_radians()).abs() < 1e-12, "{r:?}");
        // With time of travel along x at 30 °/s (σ from quality 200 ≈ 1.6 °/s) and a slow reading
        // of 24 °/s (σ 9 °/s), the blend sits near the time of travel: no jump at the hand-over.
        let rig = Rig::new(RigConfig::default(), &[0.0]);
        let tot = Estimate {
            of_dps: 30.0,
            quality: 200,
            valid: true,
            ..Default::default()
        };
        let r = rig.estimate_with_slow(&[tot], &[Some(slow(24.0, 0.0, 9.0))], None);
        let of = -r.flow.y_rad_s.to_degrees();
        assert!(of > 29.0 && of < 30.0, "{of}");
        // Calibration: time of travel at 60 °/s while the slow method reads 36 (gain 0.6): after a
        // few seconds the slow readings are divided by 0.6.
        let mut rig = Rig::new(RigConfig::default(), &[0.0]);
        assert_eq!(rig.slow_gain(0), (1.0, GainSource::Prior));
        let tot = Estimate {
            of_dps: 60.0,
            quality: 200,
            valid: true,
            ..Default::default()
        };
        for k in 0..300 {
            let mut s = slow(36.0, 0.0, 5.0);
            s.measured = true;
            s.t = TimeUs(k * 10_000);
            rig.calibrate(&[tot], &[Some(s)]);
        }
        let (g, source) = rig.slow_gain(0);
        assert!(
            source == GainSource::TimeOfTravel && (g - 0.6).abs() < 1e-9,
            "{g}"
        );
        let r = rig.estimate_with_slow(&[Estimate::default()], &[Some(slow(3.0, 0.0, 0.5))], None);
        assert!((-r.flow.y_rad_s.to_degrees() - 5.0).abs() < 1e-9, "{r:?}");
        // A texture that aliases (gain 0.25): the slow method says nothing.
        let mut rig = Rig::new(RigConfig::default(), &[0.0]);
        for k in 0..300 {
            let mut s = slow(15.0, 0.0, 5.0);
            s.measured = true;
            s.t = TimeUs(k * 10_000);
            rig.calibrate(&[tot], &[Some(s)]);
        }
        let r = rig.estimate_with_slow(&[Estimate::default()], &[Some(slow(3.0, 0.0, 0.5))], None);
        assert!(!r.flow.valid, "{r:?}");
        // A climb near the ground: time of travel on some rows, the slow method ≈ 0 (not one
        // uniform motion): no calibration from it.
        let mut rig = Rig::new(RigConfig::default(), &[0.0]);
        for k in 0..300 {
            let mut s = slow(0.5, 0.0, 5.0);
            s.measured = true;
            s.t = TimeUs(k * 10_000);
            rig.calibrate(&[tot], &[Some(s)]);
        }
        assert_eq!(rig.slow_gain(0), (1.0, GainSource::Prior));
        // An invalid slow estimate is no observation.
        let mut bad = slow(1.0, 1.0, 1.0);
        bad.valid = false;
        let r = rig.estimate_with_slow(&[Estimate::default()], &[Some(bad)], None);
        assert!(!r.flow.valid);
    }

    /// Lattice events of a vehicle translating at `trans(t)` (body flow, rad/s) while rotating
    /// at `rot(t)`: every `every_s`, retina `k % 2` reports the moment its rows' image has moved
    /// by one Δφ (the lag found by fixed-point iteration on the true mean flow along its rows).
    /// Returns (event, the rates' true mean over its lag).
    fn lattice_events(
        rig: &Rig,
        t0: f64,
        t1: f64,
        every_s: f64,
        trans: &dyn Fn(f64) -> Vector2<f64>,
        rot: &dyn Fn(f64) -> Vector2<f64>,
    ) -> alloc::vec::Vec<(usize, LatticeEvent, (f64, f64))> {
        let dphi = 4.3f64;
        let mean = |f: &dyn Fn(f64) -> Vector2<f64>, a: f64, b: f64| {
            let n = 200;
            (0..n).fold(Vector2::zeros(), |acc, k| {
                acc + f(a + (b - a) * (k as f64 + 0.5) / n as f64)
            }) / n as f64
        };
        let mut out = alloc::vec::Vec::new();
        let mut k = 0usize;
        let mut t = t0;
        while t < t1 {
            let i = k % 2;
            let u = rig.mounts()[i].axis();
            let mut tau = 0.5;
            let mut ok = true;
            for _ in 0..30 {
                let v = u
                    .dot(&(mean(trans, t - tau, t) + mean(rot, t - tau, t)))
                    .to_degrees();
                if v.abs() < 1.0 {
                    ok = false;
                    break;
                }
                tau = (dphi / v.abs()).clamp(0.05, 2.0);
            }
            let v = u
                .dot(&(mean(trans, t - tau, t) + mean(rot, t - tau, t)))
                .to_degrees();
            if ok && tau < 1.0 && (v * tau - dphi * v.signum()).abs() < 0.01 {
                let r = mean(rot, t - tau, t);
                out.push((
                    i,
                    LatticeEvent {
                        t: TimeUs::from_secs_f64(t),
                        tau_s: tau,
                        disp_deg: [dphi * v.signum(), 0.0],
                        mismatch: 0.01,
                    },
                    (r.x, r.y),
                ));
            }
            k += 1;
            t += every_s;
        }
        out
    }

    fn track_at(rig: &mut Rig, t: f64, rates: Vector2<f64>) -> Option<Vector2<f64>> {
        rig.advance(TimeUs::from_secs_f64(t), &[], &[]);
        match rig.observe_lattice(Some((rates.x, rates.y)))? {
            Observation::Full { value, .. } => Some(value - rates),
            Observation::Along { .. } => None,
        }
    }

    #[test]
    fn the_lattice_track_follows_the_translation_and_takes_the_rotation_out() {
        let mut rig = Rig::new(RigConfig::default(), &[0.0, 90.0]);
        // Drifting (0.12, −0.09) rad/s, slowly changing, under a ±0.15 rad/s wobble at 0.7 Hz.
        let trans = |t: f64| {
            Vector2::new(
                0.12 + 0.03 * libm::sin(0.5 * t),
                -0.09 + 0.02 * libm::cos(0.3 * t),
            )
        };
        let rot = |t: f64| {
            let w = core::f64::consts::TAU * 0.7;
            Vector2::new(0.15 * libm::sin(w * t), 0.1 * libm::cos(w * t))
        };
        let evs = lattice_events(&rig, 1.0, 12.0, 0.02, &trans, &rot);
        assert!(evs.len() > 200, "{} events", evs.len());
        let mut worst: f64 = 0.0;
        for (i, ev, r) in &evs {
            rig.lattice_event(*i, ev, Some(*r));
            let t = ev.t.as_secs_f64();
            if t > 4.0
                && let Some(x) = track_at(&mut rig, t, rot(t))
            {
                worst = worst.max((x - trans(t)).norm());
            }
        }
        assert_eq!(rig.lattice().gated, 0);
        // Within 0.01 rad/s (0.6 °/s) of the translation once settled.
        assert!(worst < 0.01, "worst error {worst} rad/s");
        // Without the rates the rotation cannot be taken out: nothing is offered.
        rig.advance(TimeUs::from_secs_f64(12.0), &[], &[]);
        assert!(rig.observe_lattice(None).is_none());
        // Stale after lattice_max_age_s without an event.
        assert!(track_at(&mut rig, 11.98 + 1.6, Vector2::zeros()).is_none());
    }

    #[test]
    fn a_chance_match_is_gated_and_a_lost_track_starts_again() {
        let mut rig = Rig::new(RigConfig::default(), &[0.0, 90.0]);
        let a = |_: f64| Vector2::new(0.1, 0.08);
        let b = |_: f64| Vector2::new(-0.12, -0.1);
        let still = |_: f64| Vector2::zeros();
        for (i, ev, r) in lattice_events(&rig, 1.0, 4.0, 0.02, &a, &still) {
            rig.lattice_event(i, &ev, Some(r));
        }
        let before = track_at(&mut rig, 4.0, Vector2::zeros()).unwrap();
        assert!((before - a(0.0)).norm() < 0.005, "{before:?}");
        // One event of the opposite motion: a chance match, dropped; the track stands.
        let evs_b = lattice_events(&rig, 4.02, 8.0, 0.02, &b, &still);
        let (i, ev, r) = evs_b[0];
        rig.lattice_event(i, &ev, Some(r));
        assert_eq!(rig.lattice().gated, 1);
        let after = track_at(&mut rig, 4.03, Vector2::zeros()).unwrap();
        assert!((after - before).norm() < 1e-3, "{after:?}");
        // The motion really changed: after LOST_AFTER dropped events in a row the track starts
        // again and follows the new motion.
        for (i, ev, r) in evs_b.iter().skip(1) {
            rig.lattice_event(*i, ev, Some(*r));
        }
        assert_eq!(rig.lattice().restarts, 1);
        let now = track_at(&mut rig, 8.0, Vector2::zeros()).unwrap();
        assert!((now - b(0.0)).norm() < 0.005, "{now:?}");
    }

    #[test]
    fn fast_time_of_travel_keeps_the_lattice_track_out() {
        let mut rig = Rig::new(RigConfig::default(), &[0.0, 90.0]);
        let a = |_: f64| Vector2::new(0.1, 0.08);
        let still = |_: f64| Vector2::zeros();
        let evs = lattice_events(&rig, 1.0, 9.0, 0.02, &a, &still);
        let (first, rest): (alloc::vec::Vec<_>, alloc::vec::Vec<_>) = evs
            .into_iter()
            .partition(|(_, e, _)| e.t.as_secs_f64() < 3.0);
        for (i, ev, r) in first {
            rig.lattice_event(i, &ev, Some(r));
        }
        assert!(track_at(&mut rig, 3.0, Vector2::zeros()).is_some());
        // Retina 0's time of travel measures 80 °/s (≥ the hand-over): a match now is chance.
        rig.advance(TimeUs::from_secs_f64(3.0), &[est(80.0, 200)], &[]);
        assert!(rig.observe_lattice(Some((0.0, 0.0))).is_none());
        let accepted = rig.lattice().accepted;
        for (i, ev, r) in rest.iter().filter(|(_, e, _)| e.t.as_secs_f64() <= 6.0) {
            rig.lattice_event(*i, ev, Some(*r));
        }
        assert_eq!(rig.lattice().accepted, accepted, "events taken while fast");
        // Once time of travel has been slow for 2 × lattice_max_age_s, the track comes back.
        for (i, ev, r) in rest.iter().filter(|(_, e, _)| e.t.as_secs_f64() > 6.0) {
            rig.lattice_event(*i, ev, Some(*r));
        }
        assert!(rig.lattice().accepted > accepted + 50);
        let x = track_at(&mut rig, 9.0, Vector2::zeros()).expect("back");
        assert!((x - a(0.0)).norm() < 0.005, "{x:?}");
    }

    #[test]
    fn an_hour_of_lattice_events_keeps_the_track_sound() {
        // 20 events/s for an hour: the covariance stays symmetric, positive and bounded, the
        // track on the motion (no drift of the filter's arithmetic).
        let mut rig = Rig::new(RigConfig::default(), &[0.0, 90.0]);
        let cfg = RigConfig::default();
        let u = [rig.mounts()[0].axis(), rig.mounts()[1].axis()];
        let dphi: f64 = 4.3;
        let truth = |t: f64| {
            Vector2::new(
                0.2 + 0.1 * libm::sin(0.05 * t),
                -0.15 + 0.08 * libm::cos(0.04 * t),
            )
        };
        let mut worst: f64 = 0.0;
        for k in 0..72_000u64 {
            let t = 1.0 + k as f64 * 0.05;
            let i = (k % 2) as usize;
            let v = u[i].dot(&truth(t)).to_degrees();
            if v.abs() < 5.0 {
                continue;
            }
            let tau = dphi / v.abs();
            // The mean over the lag, to first order the value half a lag back.
            let vm = u[i].dot(&truth(t - 0.5 * tau)).to_degrees();
            let ev = LatticeEvent {
                t: TimeUs::from_secs_f64(t),
                tau_s: dphi / vm.abs(),
                disp_deg: [dphi * vm.signum(), 0.0],
                mismatch: 0.01,
            };
            rig.lattice_event(i, &ev, Some((0.0, 0.0)));
            if k % 1000 == 999
                && let Some((x, p)) = rig.lattice().at(ev.t, &cfg)
            {
                worst = worst.max((x - truth(t)).norm());
                assert!((p[(0, 1)] - p[(1, 0)]).abs() < 1e-15);
                assert!(p[(0, 0)] > 0.0 && p[(1, 1)] > 0.0 && p[(0, 0)] < 0.01);
                assert!(p[(0, 0)] * p[(1, 1)] >= p[(0, 1)] * p[(0, 1)]);
            }
        }
        assert!(worst < 0.02, "worst {worst}, {:?}", rig.lattice());
        assert_eq!(rig.lattice().restarts, 0);
    }
}
