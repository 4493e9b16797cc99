//! The simulator's truth of a run, on its own time axis (sample time, s): the OF and phase at each
//! sample, the steps of the OF (with the window around each left out of the error statistics) and
//! the light steps. Knows nothing of MAVLink or of the bridge.

use std::fs::File;
use std::io::BufWriter;

use super::tolerances::{Chain, JUMP_DPS};
use super::{CheckError, io_err};
use crate::replay::ReplayWriter;
use crate::scenario::{Scenario, SimOptions};

/// Index of the sample of `times` (increasing, period `dt`) nearest to `t` (the earlier on a tie);
/// None outside the run, more than one period before the first or after the last.
fn nearest(times: &[f64], dt: f64, t: f64) -> Option<usize> {
    let (first, last) = (*times.first()?, *times.last()?);
    if t < first - dt || t > last + dt {
        return None;
    }
    let i = times.partition_point(|&x| x < t);
    Some(if i == 0 {
        0
    } else if i >= times.len() || (t - times[i - 1]) <= (times[i] - t) {
        i - 1
    } else {
        i
    })
}

/// The truth of a run, one entry per sample.
pub(super) struct TruthSeries {
    pub t: Vec<f64>,
    of: Vec<f64>,
    phase: Vec<&'static str>,
    /// Steps of the truth: (time, settling window W).
    pub jumps: Vec<(f64, f64)>,
    /// When each light step happened (sample time, s; a step is a change of more than 3× from
    /// one sample to the next).
    pub light_step_times: Vec<f64>,
    /// Sample period, s.
    pub dt: f64,
    /// Adaptation time constant of the simulated pixels, s.
    pub pixel_tau_s: f64,
    chain: Chain,
}

impl TruthSeries {
    pub fn new(dt: f64, pixel_tau_s: f64, chain: Chain) -> Self {
        TruthSeries {
            t: Vec::new(),
            of: Vec::new(),
            phase: Vec::new(),
            jumps: Vec::new(),
            light_step_times: Vec::new(),
            dt,
            pixel_tau_s,
            chain,
        }
    }

    pub fn push(&mut self, t: &crate::sample::Truth, last_irr: &mut Option<f64>) {
        if let Some(&prev) = self.of.last()
            && (t.of_dps - prev).abs() > JUMP_DPS
        {
            self.jumps
                .push((t.t_s, self.chain.settling_s(prev, t.of_dps)));
        }
        if let Some(prev) = *last_irr {
            let r = t.irradiance_w_cm2 / prev.max(1e-30);
            if !(1.0 / 3.0..=3.0).contains(&r) {
                self.light_step_times.push(t.t_s);
            }
        }
        *last_irr = Some(t.irradiance_w_cm2);
        self.t.push(t.t_s);
        self.of.push(t.of_dps);
        self.phase.push(t.phase);
    }

    /// Simulated duration, s (the last sample's time plus one period).
    pub fn duration_s(&self) -> f64 {
        self.t.last().copied().unwrap_or(0.0) + self.dt
    }

    /// Truth nearest to `t`, None outside the run.
    pub fn at(&self, t: f64) -> Option<(f64, &'static str)> {
        let j = nearest(&self.t, self.dt, t)?;
        Some((self.of[j], self.phase[j]))
    }

    /// Within the settling window of a step.
    pub fn settling(&self, t: f64) -> bool {
        self.jumps.iter().any(|&(tj, w)| (t - tj).abs() <= w / 2.0)
    }
}

/// Simulates `scenario` and records its truth; writes the samples to `replay` if given (with
/// the vehicle's pitch rate, °/s, as one extra column when `gyro`: 0 on the bench scenarios,
/// where the sensor does not rotate).
pub(super) fn simulate_truth(
    scenario: &Scenario,
    opts: &SimOptions,
    mut replay: Option<&mut ReplayWriter<BufWriter<File>>>,
    gyro: bool,
) -> Result<TruthSeries, CheckError> {
    let mut sim = scenario.simulator(opts)?;
    let cfg = sim.config();
    let mut truth = TruthSeries::new(1.0 / cfg.fe_hz, cfg.pixel.tau_s, Chain::bridge_defaults());
    let mut last_irr = None;
    while let Some(s) = sim.next_sample() {
        if let Some(w) = replay.as_mut() {
            let q = [s.truth.flight.map_or(0.0, |f| f.pitch_rate_dps)];
            w.write(&s.sample, if gyro { &q } else { &[] })
                .map_err(io_err("writing the replay file"))?;
        }
        truth.push(&s.truth, &mut last_irr);
    }
    Ok(truth)
}

/// The truth of a rig run: the body flow at each sampling instant, in °/s (MAVLink convention,
/// `spec/two-axis.md`: a pure rotation gives the gyro, forward motion +y, rightward motion −x).
pub(super) struct RigTruthSeries {
    pub t: Vec<f64>,
    /// `flow_rate_x`, °/s.
    fx: Vec<f64>,
    /// `flow_rate_y`, °/s.
    fy: Vec<f64>,
    /// Sample period, s.
    pub dt: f64,
    /// Lowest and highest base irradiance of the run, W·cm⁻².
    pub irradiance_w_cm2: (f64, f64),
}

impl RigTruthSeries {
    pub fn new(dt: f64) -> Self {
        RigTruthSeries {
            t: Vec::new(),
            fx: Vec::new(),
            fy: Vec::new(),
            dt,
            irradiance_w_cm2: (f64::INFINITY, 0.0),
        }
    }

    pub fn push(&mut self, t: &crate::rig::RigTruth) {
        self.t.push(t.t_s);
        self.fx.push(t.flow_rate_x.to_degrees());
        self.fy.push(t.flow_rate_y.to_degrees());
        let (lo, hi) = self.irradiance_w_cm2;
        self.irradiance_w_cm2 = (lo.min(t.irradiance_w_cm2), hi.max(t.irradiance_w_cm2));
    }

    /// Simulated duration, s (the last instant's time plus one period).
    pub fn duration_s(&self) -> f64 {
        self.t.last().copied().unwrap_or(0.0) + self.dt
    }

    /// Body flow `(x, y)`, °/s, at the instant nearest to `t`; None outside the run.
    pub fn at(&self, t: f64) -> Option<(f64, f64)> {
        let j = nearest(&self.t, self.dt, t)?;
        Some((self.fx[j], self.fy[j]))
    }
}

/// Runs a rig simulation to its end, writing retina i's samples to `replays[i]` (with the
/// body rates p, q in °/s as two extra columns when `gyro`), and records the truth.
pub(super) fn simulate_rig_truth(
    mut sim: crate::rig::RigSimulator,
    replays: &mut [ReplayWriter<BufWriter<File>>],
    gyro: bool,
) -> Result<RigTruthSeries, CheckError> {
    let mut truth = RigTruthSeries::new(1.0 / sim.config().fe_hz);
    while let Some(s) = sim.next_instant() {
        let p = &s.truth.pose;
        let rates = [p.p.to_degrees(), p.q.to_degrees()];
        let extra: &[f64] = if gyro { &rates } else { &[] };
        for (w, r) in replays.iter_mut().zip(&s.retinas) {
            w.write(&r.sample, extra)
                .map_err(io_err("writing a replay file"))?;
        }
        truth.push(&s.truth);
    }
    Ok(truth)
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// A truth of `n` samples at 1 kHz with the OF `of(t)`.
    pub fn series(n: usize, of: impl Fn(f64) -> f64) -> TruthSeries {
        let mut tr = TruthSeries::new(0.001, 0.5, Chain::bridge_defaults());
        let mut irr = None;
        for i in 0..n {
            let t = i as f64 * 0.001;
            tr.push(
                &crate::sample::Truth {
                    t_s: t,
                    of_dps: of(t),
                    displacement_deg: 0.0,
                    irradiance_w_cm2: 1e-3,
                    distance_m: 0.4,
                    phase: "pattern",
                    flight: None,
                },
                &mut irr,
            );
        }
        tr
    }

    #[test]
    fn truth_lookup_and_steps() {
        let tr = series(2000, |t| if t < 0.9995 { 100.0 } else { 200.0 });
        assert_eq!(tr.at(0.9994).map(|x| x.0), Some(100.0));
        assert_eq!(tr.at(1.0004).map(|x| x.0), Some(200.0));
        assert!(tr.at(-0.1).is_none() && tr.at(2.1).is_none());
        assert_eq!(tr.jumps.len(), 1);
        assert!(tr.settling(1.05) && !tr.settling(1.5));
        assert!((tr.duration_s() - 2.0).abs() < 1e-9);
    }
}
