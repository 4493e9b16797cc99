//! The comparison of one decoded two-axis stream with the rig truth ([`RigStats`]) and the limits
//! it breaks ([`rig_failures`]).
//!
//! Every flow here is the MAVLink body flow in °/s: OPTICAL_FLOW's `flow_rate_x/y`, and
//! OPTICAL_FLOW_RAD's `integrated_x/y ÷ integration_time` placed at the middle of its interval,
//! against the truth's `flow_rate_x, flow_rate_y` (`spec/two-axis.md`). Definitions (each message
//! compared with the truth at its own time, "raw", unless a lag is named):
//! - **|flow|**: the length of the true 2-D flow vector, `hypot(flow_x, flow_y)`; "moving" messages
//!   are those with |flow| ≥ 25 °/s (the paper's lowest OF, [`MIN_REL_DPS`]) at their time;
//! - **valid share**: messages with quality > 0 over the moving messages (`valid`), and over all
//!   messages of the run (`valid_all`); every other statistic uses the valid messages only;
//! - **per axis** (x, y), error `e = measured − truth`: the raw bias and σ (lag 0); the latency, the
//!   lag `L` in 0…500 ms (1 ms steps) that minimises the mean |e| (clipped at 200 °/s) against the
//!   truth at `t − L`, as for the one-axis check, measured when that axis' truth spans ≥ 20 °/s
//!   over the valid messages; the bias and σ against the truth lagged by `L` (lag 0 when no
//!   latency was measured); and the **relative error**, the median over the valid moving messages
//!   of `|e| / |flow|` (raw: an autopilot that is not told the delay sees this);
//! - **magnitude error** of the vector, `(|measured| − |flow|) / |flow|` over the valid moving
//!   messages: its median (signed: below 0 reads too slow) and the 95th percentile of its absolute
//!   value;
//! - **direction error**: the angle between the measured and the true vector, 0…180°, over the valid
//!   moving messages (a measured vector of length 0 has no direction: 180°), median and 95th
//!   percentile, raw; the median is also given with each axis' truth lagged by its latency;
//! - **|error|**: the length of the error vector, median and 95th percentile over all valid
//!   messages (the hover figure);
//! - latency at |flow| ≥ 100 °/s: the per-axis latency over the valid messages with |flow| ≥ 100 °/s
//!   (the latency target), when there are at least [`MIN_FAST_MESSAGES`] of them;
//! - rate and longest gap from the messages' own wire times (as the one-axis check), the longest
//!   run of quality 0 while moving.

use super::decode::Obs;
use super::stats::{
    best_lag, longest_invalid_run_ms, mean_sd, rate_and_max_gap, rate_gap_failures,
};
use super::tolerances::{MIN_REL_DPS, RigTolerances};
use super::truth::RigTruthSeries;

/// |flow| from which the latency target applies, °/s.
pub(super) const FAST_DPS: f64 = 100.0;
/// Fewest valid messages at |flow| ≥ [`FAST_DPS`] to measure the latency there (1 s at 100 Hz).
const MIN_FAST_MESSAGES: usize = 100;

/// One axis of a two-axis stream against its truth.
#[derive(Debug, Clone, Default)]
pub struct AxisStats {
    /// Mean error against the unlagged truth, °/s.
    pub raw_bias_dps: Option<f64>,
    /// σ of the error against the unlagged truth, °/s.
    pub raw_sigma_dps: Option<f64>,
    /// Lag minimising the mean absolute error, ms (None when this axis' truth varies < 20 °/s).
    pub latency_ms: Option<f64>,
    /// Mean error against the truth lagged by the latency, °/s.
    pub bias_dps: Option<f64>,
    /// σ of the error against the truth lagged by the latency, °/s.
    pub sigma_dps: Option<f64>,
    /// Median of |error| / |flow| over the valid moving messages, raw.
    pub median_rel_err: Option<f64>,
    /// Latency over the valid messages with |flow| ≥ 100 °/s, ms.
    pub latency_fast_ms: Option<f64>,
}

/// One two-axis stream against the rig truth (definitions in the module doc).
#[derive(Debug, Clone, Default)]
pub struct RigStats {
    /// Messages compared (within the run).
    pub n: usize,
    /// Of which moving (|flow| ≥ 25 °/s).
    pub n_moving: usize,
    /// Valid share of the moving messages (None: none moving).
    pub valid: Option<f64>,
    /// Valid share of all messages.
    pub valid_all: f64,
    /// Body x (`flow_rate_x`).
    pub x: AxisStats,
    /// Body y (`flow_rate_y`).
    pub y: AxisStats,
    /// Median signed relative magnitude error.
    pub mag_err_median: Option<f64>,
    /// 95th percentile of the absolute relative magnitude error.
    pub mag_err_p95: Option<f64>,
    /// Median direction error, degrees (raw).
    pub dir_err_median_deg: Option<f64>,
    /// 95th percentile of the direction error, degrees (raw).
    pub dir_err_p95_deg: Option<f64>,
    /// Median direction error with each axis' truth lagged by its latency, degrees.
    pub dir_err_median_lagged_deg: Option<f64>,
    /// Median |error vector| over all valid messages, °/s.
    pub err_median_dps: Option<f64>,
    /// 95th percentile of |error vector| over all valid messages, °/s.
    pub err_p95_dps: Option<f64>,
    /// Largest |flow| over the compared messages, °/s.
    pub max_flow_dps: f64,
    /// Valid messages at |flow| ≥ 100 °/s.
    pub n_fast: usize,
    /// Achieved rate, Hz (wire times).
    pub rate_hz: f64,
    /// Longest interval between messages, ms (wire times).
    pub max_gap_ms: f64,
    /// Longest run of quality 0 while |flow| ≥ 25 °/s, ms.
    pub invalid_run_ms: f64,
}

/// The `q`-quantile (0…1) of `v`, nearest rank (the element at ⌊q·n⌋, as the one-axis p95).
fn quantile(v: &[f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let i = ((s.len() as f64 * q) as usize).min(s.len() - 1);
    Some(s[i])
}

fn median(v: &[f64]) -> Option<f64> {
    quantile(v, 0.5)
}

/// The message's body flow, °/s: OPTICAL_FLOW's `flow_rate_x/y` (or OPTICAL_FLOW_RAD's rates), as
/// [`Obs`] carries them (`x` in rad/s, `of = −flow_y` in °/s).
fn measured(o: &Obs) -> (f64, f64) {
    (o.x.to_degrees(), -o.of)
}

/// Angle between two vectors, degrees (0…180); 180 when either has no direction.
fn angle_deg(a: (f64, f64), b: (f64, f64)) -> f64 {
    let (na, nb) = (a.0.hypot(a.1), b.0.hypot(b.1));
    if na == 0.0 || nb == 0.0 {
        return 180.0;
    }
    let cross = a.0 * b.1 - a.1 * b.0;
    let dot = a.0 * b.0 + a.1 * b.1;
    cross.atan2(dot).abs().to_degrees()
}

/// Compares one stream's messages with the rig truth.
pub(super) fn evaluate_rig(obs: &[Obs], truth: &RigTruthSeries) -> RigStats {
    let mut s = RigStats::default();
    // (message, truth at its time)
    let cmp: Vec<(&Obs, (f64, f64))> = obs
        .iter()
        .filter_map(|o| truth.at(o.t).map(|t| (o, t)))
        .collect();
    s.n = cmp.len();
    let wire_t: Vec<f64> = cmp.iter().map(|(o, _)| o.wire_t).collect();
    (s.rate_hz, s.max_gap_ms) = rate_and_max_gap(&wire_t);
    if cmp.is_empty() {
        return s;
    }
    let mag = |t: (f64, f64)| t.0.hypot(t.1);
    s.max_flow_dps = cmp.iter().map(|(_, t)| mag(*t)).fold(0.0, f64::max);
    s.valid_all = cmp.iter().filter(|(o, _)| o.quality > 0).count() as f64 / cmp.len() as f64;
    let moving: Vec<&(&Obs, (f64, f64))> =
        cmp.iter().filter(|(_, t)| mag(*t) >= MIN_REL_DPS).collect();
    s.n_moving = moving.len();
    if !moving.is_empty() {
        s.valid =
            Some(moving.iter().filter(|(o, _)| o.quality > 0).count() as f64 / moving.len() as f64);
    }
    s.invalid_run_ms = longest_invalid_run_ms(
        cmp.iter()
            .map(|(o, t)| (o.t, o.quality == 0 && mag(*t) >= MIN_REL_DPS)),
    );
    let valid: Vec<(&Obs, (f64, f64))> =
        cmp.iter().filter(|(o, _)| o.quality > 0).copied().collect();
    if valid.is_empty() {
        return s;
    }
    let vm: Vec<(&Obs, (f64, f64))> = valid
        .iter()
        .filter(|(_, t)| mag(*t) >= MIN_REL_DPS)
        .copied()
        .collect();
    let fast: Vec<(&Obs, (f64, f64))> = valid
        .iter()
        .filter(|(_, t)| mag(*t) >= FAST_DPS)
        .copied()
        .collect();
    s.n_fast = fast.len();
    // One axis: `pick` chooses the component.
    let axis = |pick: fn((f64, f64)) -> f64| -> AxisStats {
        let mut a = AxisStats::default();
        let raw: Vec<f64> = valid
            .iter()
            .map(|(o, t)| pick(measured(o)) - pick(*t))
            .collect();
        if let Some((m, sd)) = mean_sd(&raw) {
            a.raw_bias_dps = Some(m);
            a.raw_sigma_dps = Some(sd);
        }
        let at = |t: f64| truth.at(t).map(pick);
        let msgs: Vec<(f64, f64)> = valid
            .iter()
            .map(|(o, _)| (o.t, pick(measured(o))))
            .collect();
        let lag = best_lag(&msgs, at);
        a.latency_ms = lag.map(|l| l * 1e3);
        let l = lag.unwrap_or(0.0);
        let lagged: Vec<f64> = msgs
            .iter()
            .filter_map(|&(t, m)| at(t - l).map(|v| m - v))
            .collect();
        if let Some((m, sd)) = mean_sd(&lagged) {
            a.bias_dps = Some(m);
            a.sigma_dps = Some(sd);
        }
        let rel: Vec<f64> = vm
            .iter()
            .map(|(o, t)| (pick(measured(o)) - pick(*t)).abs() / mag(*t))
            .collect();
        a.median_rel_err = median(&rel);
        if fast.len() >= MIN_FAST_MESSAGES {
            let fm: Vec<(f64, f64)> = fast.iter().map(|(o, _)| (o.t, pick(measured(o)))).collect();
            a.latency_fast_ms = best_lag(&fm, at).map(|l| l * 1e3);
        }
        a
    };
    s.x = axis(|v| v.0);
    s.y = axis(|v| v.1);
    let mag_err: Vec<f64> = vm
        .iter()
        .map(|(o, t)| (mag(measured(o)) - mag(*t)) / mag(*t))
        .collect();
    s.mag_err_median = median(&mag_err);
    s.mag_err_p95 = quantile(&mag_err.iter().map(|e| e.abs()).collect::<Vec<_>>(), 0.95);
    let dir: Vec<f64> = vm.iter().map(|(o, t)| angle_deg(measured(o), *t)).collect();
    s.dir_err_median_deg = median(&dir);
    s.dir_err_p95_deg = quantile(&dir, 0.95);
    let (lx, ly) = (
        s.x.latency_ms.unwrap_or(0.0) * 1e-3,
        s.y.latency_ms.unwrap_or(0.0) * 1e-3,
    );
    let dir_lagged: Vec<f64> = vm
        .iter()
        .filter_map(|(o, _)| {
            let tx = truth.at(o.t - lx)?.0;
            let ty = truth.at(o.t - ly)?.1;
            Some(angle_deg(measured(o), (tx, ty)))
        })
        .collect();
    s.dir_err_median_lagged_deg = median(&dir_lagged);
    let err: Vec<f64> = valid
        .iter()
        .map(|(o, t)| {
            let m = measured(o);
            (m.0 - t.0).hypot(m.1 - t.1)
        })
        .collect();
    s.err_median_dps = median(&err);
    s.err_p95_dps = quantile(&err, 0.95);
    s
}

/// The limits `s` breaks, as text (informational limits included: the caller decides what an
/// informational scenario's failures mean).
pub(super) fn rig_failures(s: &RigStats, t: &RigTolerances, what: &str) -> Vec<String> {
    let mut f = Vec::new();
    let pct = |x: f64| x * 100.0;
    if s.n == 0 {
        f.push(format!("{what}: no messages decoded"));
        return f;
    }
    let need = |f: &mut Vec<String>, name: &str| {
        f.push(format!("{what}: no valid moving message to compute {name}"));
    };
    if let Some(m) = t.min_valid {
        match s.valid {
            Some(v) if v < m => f.push(format!(
                "{what}: valid {:.1} % < {:.1} % (of the {} messages at |flow| ≥ {MIN_REL_DPS:.0} °/s)",
                pct(v),
                pct(m),
                s.n_moving
            )),
            Some(_) => {}
            None => f.push(format!(
                "{what}: no message at |flow| ≥ {MIN_REL_DPS:.0} °/s to compute the valid share"
            )),
        }
    }
    if let Some(m) = t.min_valid_all
        && s.valid_all < m
    {
        f.push(format!(
            "{what}: valid {:.1} % of all messages < {:.1} %",
            pct(s.valid_all),
            pct(m)
        ));
    }
    if let Some(m) = t.max_valid_all
        && s.valid_all > m
    {
        f.push(format!(
            "{what}: valid {:.1} % of all messages > {:.1} % (nothing can be measured: invented flow)",
            pct(s.valid_all),
            pct(m)
        ));
    }
    if let Some(m) = t.max_axis_rel_err {
        for (name, a) in [("x", &s.x), ("y", &s.y)] {
            match a.median_rel_err {
                Some(v) if v > m => f.push(format!(
                    "{what}: {name} axis median |error| {:.1} % of |flow| > {:.1} % (raw, |flow| ≥ {MIN_REL_DPS:.0} °/s)",
                    pct(v),
                    pct(m)
                )),
                Some(_) => {}
                None => need(&mut f, &format!("the {name} axis error")),
            }
        }
    }
    if let Some(m) = t.max_dir_err_deg {
        match s.dir_err_median_deg {
            Some(v) if v > m => f.push(format!(
                "{what}: direction error median {v:.2}° > {m:.1}° (p95 {}°; {}° with each axis lagged by its latency)",
                s.dir_err_p95_deg.map_or("-".into(), |x| format!("{x:.1}")),
                s.dir_err_median_lagged_deg
                    .map_or("-".into(), |x| format!("{x:.1}"))
            )),
            Some(_) => {}
            None => need(&mut f, "the direction error"),
        }
    }
    if let Some(m) = t.max_err_median_dps {
        match s.err_median_dps {
            Some(v) if v > m => f.push(format!(
                "{what}: |error| median {v:.2} °/s > {m:.1} °/s (p95 {} °/s)",
                s.err_p95_dps.map_or("-".into(), |x| format!("{x:.1}"))
            )),
            Some(_) => {}
            None => f.push(format!("{what}: no valid message to compute |error|")),
        }
    }
    rate_gap_failures(
        &mut f,
        what,
        (s.rate_hz, s.max_gap_ms),
        (t.max_rate_dev, t.max_gap_ms),
    );
    f
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::Pose;
    use crate::rig::RigTruth;

    /// A rig truth at 1 kHz for `n` samples with body flow `f(t)` in °/s.
    fn truth(n: usize, f: impl Fn(f64) -> (f64, f64)) -> RigTruthSeries {
        let mut tr = RigTruthSeries::new(0.001);
        for i in 0..n {
            let t = i as f64 * 0.001;
            let (x, y) = f(t);
            tr.push(&RigTruth {
                t_s: t,
                flow_rate_x: x.to_radians(),
                flow_rate_y: y.to_radians(),
                range_m: 1.5,
                height_m: 1.5,
                pose: Pose::default(),
                phase: "cruise",
                irradiance_w_cm2: 1e-3,
            });
        }
        tr
    }

    /// A message at `t` reading body flow `(x, y)` °/s.
    fn msg(t: f64, (x, y): (f64, f64), quality: u8) -> Obs {
        Obs {
            t,
            wire_t: t,
            of: -y,
            quality,
            x: x.to_radians(),
        }
    }

    fn circle(t: f64) -> (f64, f64) {
        let a = 0.5 * t;
        (40.0 * a.cos(), 40.0 * a.sin())
    }

    #[test]
    fn a_delayed_copy_gives_each_axis_its_lag_and_the_raw_direction_error_of_the_delay() {
        let tr = truth(20_000, circle);
        let obs: Vec<Obs> = (0..2000)
            .map(|k| {
                let t = k as f64 * 0.01;
                msg(t, circle(t - 0.1), 100)
            })
            .collect();
        let s = evaluate_rig(&obs, &tr);
        assert!(
            (s.rate_hz - 100.0).abs() < 1e-6 && s.max_gap_ms < 10.01,
            "{s:?}"
        );
        assert_eq!(s.valid, Some(1.0));
        assert_eq!(s.valid_all, 1.0);
        for a in [&s.x, &s.y] {
            assert!((a.latency_ms.unwrap() - 100.0).abs() < 1.5, "{a:?}");
            assert!(a.sigma_dps.unwrap() < 0.1, "{a:?}");
            assert!(a.raw_sigma_dps.unwrap() > 1.0, "{a:?}");
        }
        // The vector turns at 0.5 rad/s: 100 ms late is 2.86° of direction, none of magnitude.
        let d = s.dir_err_median_deg.unwrap();
        assert!((d - 0.1f64 * 0.5f64.to_degrees()).abs() < 0.05, "{d}");
        assert!(s.dir_err_median_lagged_deg.unwrap() < 0.1, "{s:?}");
        assert!(s.mag_err_median.unwrap().abs() < 1e-3, "{s:?}");
        // |e| = 2·40·sin(Δθ/2) with Δθ = 0.05 rad: 2.0 °/s.
        assert!((s.err_median_dps.unwrap() - 2.0).abs() < 0.01, "{s:?}");
        // Never 100 °/s: no latency there.
        assert_eq!(s.n_fast, 0);
        assert!(s.x.latency_fast_ms.is_none());
    }

    #[test]
    fn scale_and_invalid_messages_show_where_they_should() {
        // 10 % too slow on both axes; every 10th message invalid; the first second at rest.
        let f = |t: f64| if t < 1.0 { (0.0, 0.0) } else { (30.0, -30.0) };
        let tr = truth(5000, f);
        let obs: Vec<Obs> = (0..500)
            .map(|k| {
                let t = k as f64 * 0.01;
                let (x, y) = f(t);
                msg(t, (0.9 * x, 0.9 * y), if k % 10 == 0 { 0 } else { 50 })
            })
            .collect();
        let s = evaluate_rig(&obs, &tr);
        assert_eq!(s.n, 500);
        assert_eq!(s.n_moving, 400);
        assert!((s.valid.unwrap() - 0.9).abs() < 1e-9);
        assert!((s.mag_err_median.unwrap() + 0.1).abs() < 1e-6, "{s:?}");
        assert!(s.dir_err_median_deg.unwrap() < 1e-6, "{s:?}");
        // |e_x| / |flow| = 3 / 42.4.
        let r = 3.0 / 30f64.hypot(30.0);
        assert!((s.x.median_rel_err.unwrap() - r).abs() < 1e-6, "{s:?}");
        assert!((s.y.median_rel_err.unwrap() - r).abs() < 1e-6, "{s:?}");
        assert!((s.invalid_run_ms - 10.0).abs() < 1e-6, "{s:?}");
        let tol = RigTolerances {
            max_axis_rel_err: Some(0.05),
            max_dir_err_deg: Some(3.0),
            min_valid: Some(0.95),
            max_rate_dev: 0.01,
            max_gap_ms: 10.5,
            ..RigTolerances::default()
        };
        let fails = rig_failures(&s, &tol, "OPTICAL_FLOW");
        assert_eq!(fails.len(), 3, "{fails:?}"); // valid, x, y
    }

    #[test]
    fn nothing_valid_is_a_zero_valid_share_and_fails_the_limits_that_need_values() {
        let tr = truth(3000, |_| (0.0, 0.0));
        let obs: Vec<Obs> = (0..300)
            .map(|k| msg(k as f64 * 0.01, (0.0, 0.0), 0))
            .collect();
        let s = evaluate_rig(&obs, &tr);
        assert_eq!(s.valid_all, 0.0);
        assert!(s.valid.is_none() && s.err_median_dps.is_none());
        let blank = RigTolerances {
            max_valid_all: Some(0.02),
            max_rate_dev: 0.01,
            max_gap_ms: 10.5,
            ..RigTolerances::default()
        };
        assert!(rig_failures(&s, &blank, "x").is_empty());
        let hover = RigTolerances {
            min_valid_all: Some(0.9),
            max_err_median_dps: Some(2.0),
            ..blank
        };
        // valid share and |error| (no valid message to compute it)
        assert_eq!(rig_failures(&s, &hover, "x").len(), 2);
    }

    #[test]
    fn the_angle_between_vectors() {
        assert!((angle_deg((1.0, 0.0), (0.0, 1.0)) - 90.0).abs() < 1e-12);
        assert!((angle_deg((1.0, 0.0), (-1.0, -1e-12)) - 180.0).abs() < 1e-9);
        assert_eq!(angle_deg((0.0, 0.0), (1.0, 0.0)), 180.0);
    }
}
