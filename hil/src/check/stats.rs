//! The comparison of one decoded stream with the truth ([`StreamStats`]), the limits it breaks
//! ([`failures`]), and the bridge's rate against the wall clock in real time ([`wall_clock`]).
//!
//! Rates and gaps are computed from the messages' wire times ([`Obs::wire_t`]), never from when a
//! reader got them; only the wall-clock rate uses arrivals, through their lower envelope.

use super::decode::Obs;
use super::tolerances::{MIN_REL_DPS, OUTLIER_REL, RATE_HZ, Spec, Tolerances, WALL_MIN_SPAN_S};
use super::truth::TruthSeries;

/// Longest lag searched, s.
const MAX_LAG_S: f64 = 0.5;
/// Lag search step, s.
const LAG_STEP_S: f64 = 0.001;
/// Length of each end of a stream whose earliest arrival fixes the wall-clock span, s.
const WALL_END_S: f64 = 1.0;

/// The comparison of one stream with the truth.
#[derive(Debug, Clone, Default)]
pub struct StreamStats {
    /// Messages compared (in the run, excluded phases left out).
    pub n: usize,
    /// Share with quality > 0 (see the module doc for the denominator).
    pub valid: f64,
    /// Mean error against the unlagged truth, °/s.
    pub raw_bias_dps: Option<f64>,
    /// Mean error against the truth lagged by the latency, °/s.
    pub bias_dps: Option<f64>,
    /// Mean |truth| over the same messages, °/s.
    pub mean_truth_dps: Option<f64>,
    /// σ of the error, °/s.
    pub sigma_dps: Option<f64>,
    /// σ of the relative error.
    pub cv: Option<f64>,
    /// Share of errors > 30 %.
    pub outliers: Option<f64>,
    /// Share of valid messages with the truth's sign.
    pub sign: Option<f64>,
    /// Achieved rate, Hz (from the messages' `time_usec`).
    pub rate_hz: f64,
    /// Longest interval between messages, ms (from the messages' `time_usec`).
    pub max_gap_ms: f64,
    /// Longest run of invalid messages while |truth| ≥ 25 °/s, ms.
    pub invalid_run_ms: f64,
    /// Lag minimising the error, ms (None when the truth does not vary enough).
    pub latency_ms: Option<f64>,
    /// Largest |rate| on the other axis, rad/s (its truth is 0 in these one-axis scenarios).
    pub max_abs_x: f64,
    /// 95th percentile of |rate| on the other axis over valid messages, rad/s.
    pub p95_abs_x: f64,
    /// Share of the messages that are valid and read more than 2 °/s on either axis.
    pub valid_moving: f64,
    /// Per light step of the run, how long after it the flow was valid again, s, over the
    /// messages while |truth| ≥ 25 °/s (`light_recovery_s`); empty without light steps.
    pub light_recovery_s: Vec<Option<f64>>,
}

/// How far after a light step its loss of flow is looked for, s: within it a step's gap opens
/// (the fusion holds a steady estimate 0.25 s first), and the next step of the `light-step*`
/// scenarios comes 3 s later.
const LIGHT_GAP_SEARCH_S: f64 = 1.0;

/// For each light step at `steps` (s), how long after it the flow is valid again (s): the first
/// valid message after the first invalid one within [`LIGHT_GAP_SEARCH_S`] of the step, 0 when
/// no message there is invalid (the flow was never lost), the time to the last message when none
/// is valid again; None when the flow was not valid just before the step (the last message
/// before it, e.g. out of light below the sensor's floor: no flow for the step to lose).
/// `msgs`: (time s, valid), in time order.
pub(super) fn light_recovery_s(msgs: &[(f64, bool)], steps: &[f64]) -> Vec<Option<f64>> {
    steps
        .iter()
        .map(|&ts| {
            let from = msgs.partition_point(|m| m.0 < ts);
            if !msgs[..from].last().is_some_and(|m| m.1) {
                return None;
            }
            let Some(lost) = msgs[from..]
                .iter()
                .take_while(|m| m.0 <= ts + LIGHT_GAP_SEARCH_S)
                .position(|m| !m.1)
            else {
                return Some(0.0);
            };
            let rest = &msgs[from + lost..];
            rest.iter().find(|m| m.1).or(rest.last()).map(|m| m.0 - ts)
        })
        .collect()
}

/// Largest 95th percentile of |flow| on the axis the one-axis scenarios do not move, rad/s: 5 °/s,
/// the slow method's cross-axis error at its top speed (≈ 12 % of 30 °/s plus noise).
const OTHER_AXIS_P95_RAD_S: f64 = 5.0 * core::f64::consts::PI / 180.0;

/// Mean and sample standard deviation of `v`; None when it is empty.
pub(super) fn mean_sd(v: &[f64]) -> Option<(f64, f64)> {
    if v.is_empty() {
        return None;
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    Some((m, var.sqrt()))
}

/// Achieved rate, Hz, and longest interval, ms, of messages at wire times `wire_t` (s, in stream
/// order); zero for fewer than two messages.
pub(super) fn rate_and_max_gap(wire_t: &[f64]) -> (f64, f64) {
    if wire_t.len() < 2 {
        return (0.0, 0.0);
    }
    let span = wire_t[wire_t.len() - 1] - wire_t[0];
    let rate_hz = (wire_t.len() - 1) as f64 / span.max(1e-9);
    let max_gap_ms = wire_t
        .windows(2)
        .map(|w| (w[1] - w[0]) * 1e3)
        .fold(0.0, f64::max);
    (rate_hz, max_gap_ms)
}

/// Longest run of invalid messages, ms, over (time s, invalid while the truth moves) in stream
/// order; each message counts for one period at [`RATE_HZ`].
pub(super) fn longest_invalid_run_ms(msgs: impl IntoIterator<Item = (f64, bool)>) -> f64 {
    let (mut run_start, mut longest) = (None::<f64>, 0.0f64);
    for (t, invalid) in msgs {
        if invalid {
            let st = *run_start.get_or_insert(t);
            longest = longest.max(t - st + 1.0 / RATE_HZ);
        } else {
            run_start = None;
        }
    }
    longest * 1e3
}

/// The lag (s) minimising the mean |measured − truth(t − L)| over `msgs` (time s, measured °/s),
/// errors clipped at 200 °/s so a few wild values cannot pull it, over lags 0…[`MAX_LAG_S`] in
/// [`LAG_STEP_S`] steps where the truth covers more than half of the messages; None when the truth
/// spans < 20 °/s over them.
pub(super) fn best_lag(msgs: &[(f64, f64)], truth: impl Fn(f64) -> Option<f64>) -> Option<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &(t, _) in msgs {
        if let Some(v) = truth(t) {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if hi - lo < 20.0 {
        return None;
    }
    let mut best = (f64::INFINITY, 0.0);
    let steps = (MAX_LAG_S / LAG_STEP_S).round() as usize;
    for k in 0..=steps {
        let l = k as f64 * LAG_STEP_S;
        let (mut sum, mut n) = (0.0, 0usize);
        for &(t, m) in msgs {
            if let Some(v) = truth(t - l) {
                sum += (m - v).abs().min(200.0);
                n += 1;
            }
        }
        if n > msgs.len() / 2 {
            let mae = sum / n as f64;
            if mae < best.0 {
                best = (mae, l);
            }
        }
    }
    best.0.is_finite().then_some(best.1)
}

/// The limits on the rate (within `max_rate_dev` of [`RATE_HZ`]) and the longest gap
/// (`limit_gap_ms`) that a stream `what` with `rate_hz` and `max_gap_ms` breaks, pushed to `f`.
pub(super) fn rate_gap_failures(
    f: &mut Vec<String>,
    what: &str,
    (rate_hz, max_gap_ms): (f64, f64),
    (max_rate_dev, limit_gap_ms): (f64, f64),
) {
    if (rate_hz / RATE_HZ - 1.0).abs() > max_rate_dev {
        f.push(format!(
            "{what}: rate {rate_hz:.2} Hz not within {:.0} % of {RATE_HZ} Hz",
            max_rate_dev * 100.0
        ));
    }
    if max_gap_ms > limit_gap_ms {
        f.push(format!(
            "{what}: gap {max_gap_ms:.1} ms > {limit_gap_ms:.1} ms"
        ));
    }
}

/// Compares `obs` with `truth`; the rate and gap counts cover the messages within the run.
pub(super) fn evaluate(obs: &[Obs], truth: &TruthSeries, spec: &Spec, cv_min: f64) -> StreamStats {
    let included = |o: &Obs| -> Option<f64> {
        let (of, phase) = truth.at(o.t)?;
        (!spec.excluded_phases.contains(&phase)).then_some(of)
    };
    let in_run: Vec<&Obs> = obs.iter().filter(|o| truth.at(o.t).is_some()).collect();
    let mut s = StreamStats::default();
    // Rate and gaps over the whole run, on the wire's clock.
    let wire_t: Vec<f64> = in_run.iter().map(|o| o.wire_t).collect();
    (s.rate_hz, s.max_gap_ms) = rate_and_max_gap(&wire_t);
    s.max_abs_x = obs.iter().map(|o| o.x.abs()).fold(0.0, f64::max);
    let mut xs: Vec<f64> = obs
        .iter()
        .filter(|o| o.quality > 0)
        .map(|o| o.x.abs())
        .collect();
    xs.sort_by(f64::total_cmp);
    s.p95_abs_x = xs.get((xs.len() * 95) / 100).copied().unwrap_or(0.0);
    let cmp: Vec<(&Obs, f64)> = in_run
        .iter()
        .filter_map(|o| included(o).map(|of| (*o, of)))
        .collect();
    s.n = cmp.len();
    // Valid share.
    let moving: Vec<&(&Obs, f64)> = cmp
        .iter()
        .filter(|(_, of)| of.abs() >= MIN_REL_DPS)
        .collect();
    let denom: Vec<&(&Obs, f64)> = if moving.is_empty() {
        cmp.iter().collect()
    } else {
        moving
    };
    if !denom.is_empty() {
        s.valid = denom.iter().filter(|(o, _)| o.quality > 0).count() as f64 / denom.len() as f64;
    }
    // While the truth moves (as the valid share): below it an invalid message is no loss.
    let timeline: Vec<(f64, bool)> = cmp
        .iter()
        .filter(|(_, of)| of.abs() >= MIN_REL_DPS)
        .map(|(o, _)| (o.t, o.quality > 0))
        .collect();
    s.light_recovery_s = light_recovery_s(&timeline, &truth.light_step_times);
    // Longest invalid run while the truth moves.
    s.invalid_run_ms = longest_invalid_run_ms(
        cmp.iter()
            .map(|(o, of)| (o.t, o.quality == 0 && of.abs() >= MIN_REL_DPS)),
    );
    let valid: Vec<&Obs> = cmp
        .iter()
        .filter(|(o, _)| o.quality > 0)
        .map(|(o, _)| *o)
        .collect();
    if valid.is_empty() {
        return s;
    }
    // Latency: the lag that minimises the mean absolute error.
    let truth_at = |t: f64| -> Option<f64> {
        let (of, phase) = truth.at(t)?;
        (!spec.excluded_phases.contains(&phase)).then_some(of)
    };
    let truth_lagged = |o: &Obs, lag: f64| truth_at(o.t - lag);
    let msgs: Vec<(f64, f64)> = valid.iter().map(|o| (o.t, o.of)).collect();
    let best = best_lag(&msgs, truth_at);
    s.latency_ms = best.map(|l| l * 1e3);
    let lag = best.unwrap_or(0.0);
    // Errors against the truth lagged by `lag`, settling windows left out.
    let raw: Vec<f64> = valid
        .iter()
        .filter_map(|o| truth_lagged(o, 0.0).map(|of| o.of - of))
        .collect();
    s.raw_bias_dps = mean_sd(&raw).map(|m| m.0);
    let pairs: Vec<(f64, f64)> = valid
        .iter()
        .filter(|o| !truth.settling(o.t - lag))
        .filter_map(|o| truth_lagged(o, lag).map(|of| (o.of, of)))
        .collect();
    let err: Vec<f64> = pairs.iter().map(|(e, t)| e - t).collect();
    if let Some((m, sd)) = mean_sd(&err) {
        s.bias_dps = Some(m);
        s.sigma_dps = Some(sd);
        s.mean_truth_dps = Some(pairs.iter().map(|p| p.1.abs()).sum::<f64>() / pairs.len() as f64);
    }
    let rel: Vec<f64> = pairs
        .iter()
        .filter(|(_, t)| t.abs() >= cv_min)
        .map(|(e, t)| (e - t) / t.abs())
        .collect();
    s.cv = mean_sd(&rel).map(|m| m.1);
    let moving: Vec<&(f64, f64)> = pairs
        .iter()
        .filter(|(_, t)| t.abs() >= MIN_REL_DPS)
        .collect();
    if !moving.is_empty() {
        let n = moving.len() as f64;
        s.outliers = Some(
            moving
                .iter()
                .filter(|(e, t)| (e - t).abs() > OUTLIER_REL * t.abs())
                .count() as f64
                / n,
        );
        s.sign = Some(
            moving
                .iter()
                .filter(|(e, t)| e.signum() == t.signum())
                .count() as f64
                / n,
        );
    }
    s
}

/// The limits `s` breaks, as text.
pub(super) fn failures(s: &StreamStats, t: &Tolerances, what: &str) -> Vec<String> {
    let mut f = Vec::new();
    let pct = |x: f64| x * 100.0;
    if s.n == 0 {
        f.push(format!("{what}: no messages decoded"));
        return f;
    }
    if let Some(m) = t.min_valid
        && s.valid < m
    {
        f.push(format!(
            "{what}: valid {:.1} % < {:.1} %",
            pct(s.valid),
            pct(m)
        ));
    }
    if let Some(m) = t.max_valid
        && s.valid_moving > m
    {
        f.push(format!(
            "{what}: {:.1} % of the messages valid and reading > 2 °/s > {:.1} % (invented flow)",
            pct(s.valid_moving),
            pct(m)
        ));
    }
    if let (Some(m), Some(b), Some(mt)) = (t.max_rel_bias, s.bias_dps, s.mean_truth_dps)
        && mt > 0.0
        && b.abs() / mt > m
    {
        f.push(format!(
            "{what}: bias {b:+.1} °/s > {:.0} % of mean |truth| {mt:.0} °/s",
            pct(m)
        ));
    }
    let need = |f: &mut Vec<String>, name: &str, v: Option<f64>| {
        if v.is_none() {
            f.push(format!("{what}: no valid message to compute {name}"));
        }
    };
    if let Some(m) = t.max_sigma_dps {
        match s.sigma_dps {
            Some(v) if v > m => f.push(format!("{what}: σ {v:.1} °/s > {m:.1} °/s")),
            v => need(&mut f, "σ", v),
        }
    }
    if let Some(m) = t.max_cv {
        match s.cv {
            Some(v) if v > m => f.push(format!("{what}: CV {v:.3} > {m:.3}")),
            v => need(&mut f, "CV", v),
        }
    }
    if let Some(m) = t.max_outliers {
        match s.outliers {
            Some(v) if v > m => f.push(format!(
                "{what}: outliers {:.1} % > {:.1} %",
                pct(v),
                pct(m)
            )),
            v => need(&mut f, "outliers", v),
        }
    }
    if let Some(m) = t.min_sign {
        match s.sign {
            Some(v) if v < m => f.push(format!("{what}: sign {:.1} % < {:.1} %", pct(v), pct(m))),
            v => need(&mut f, "sign", v),
        }
    }
    rate_gap_failures(
        &mut f,
        what,
        (s.rate_hz, s.max_gap_ms),
        (t.max_rate_dev, t.max_gap_ms),
    );
    if let (Some(m), Some(l)) = (t.max_latency_ms, s.latency_ms)
        && l > m
    {
        f.push(format!("{what}: latency {l:.0} ms > {m:.0} ms"));
    }
    // The other axis: the truth is 0 there. Time of travel does not measure it (it must stay
    // exactly 0 without body rates); the slow method does, at low speeds, with the errors of a
    // 12-pixel lattice: 95 % of the valid messages within 5 °/s.
    if s.p95_abs_x > OTHER_AXIS_P95_RAD_S {
        f.push(format!(
            "{what}: the other (x) axis reads {:.1} °/s at the 95th percentile (> {:.0} °/s; max {:.1})",
            s.p95_abs_x.to_degrees(),
            OTHER_AXIS_P95_RAD_S.to_degrees(),
            s.max_abs_x.to_degrees()
        ));
    }
    f
}

/// The bridge's message rate against the wall clock (real time).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct WallClock {
    /// Wall-clock time from the first message to the last, s.
    pub span_s: f64,
    /// Messages per wall-clock second, Hz.
    pub rate_hz: f64,
}

/// The wall-clock rate of a stream of (`time_usec`, arrival) pairs, s, in stream order; `None`
/// when it spans less than [`WALL_MIN_SPAN_S`] on the wire.
///
/// A message cannot arrive before it was due, so arrival − `time_usec` is the bridge's lateness
/// plus the transport plus the reader's wake-up, all ≥ 0. The wall-clock span is the wire span
/// corrected by that delay at its two ends, each taken as the smallest over [`WALL_END_S`] (about
/// 100 messages): a reader descheduled now and then moves neither end, and each is within one
/// scheduling granularity of the truth as long as one message of its second was read promptly.
/// Hence the tolerance [`Tolerances::max_wall_rate_dev`].
pub(super) fn wall_clock(stamped: &[(f64, f64)]) -> Option<WallClock> {
    let (&(w0, _), &(w1, _)) = (stamped.first()?, stamped.last()?);
    if w1 - w0 < WALL_MIN_SPAN_S {
        return None;
    }
    let earliest = |lo: f64, hi: f64| {
        stamped
            .iter()
            .filter(|(w, _)| (lo..=hi).contains(w))
            .map(|(w, a)| a - w)
            .fold(f64::INFINITY, f64::min)
    };
    let (d0, d1) = (earliest(w0, w0 + WALL_END_S), earliest(w1 - WALL_END_S, w1));
    let span_s = (w1 - w0) + (d1 - d0);
    Some(WallClock {
        span_s,
        rate_hz: (stamped.len() - 1) as f64 / span_s.max(1e-9),
    })
}

#[cfg(test)]
mod tests {
    use super::super::tolerances::{TolContext, spec, tolerances};
    use super::super::truth::tests::series;
    use super::super::{Mode, ScenarioResult};
    use super::*;

    #[test]
    fn a_broken_limit_fails_unless_informational() {
        let ctx = TolContext {
            method: "xcorr",
            fe_hz: 500.0,
            duration_s: 11.0,
            mode: Mode::Max,
            light_steps: 0,
            pixel_tau_s: 0.5,
            stalls: Default::default(),
        };
        let mut t = tolerances("reverse", &ctx);
        let good = StreamStats {
            n: 1000,
            valid: 0.99,
            bias_dps: Some(0.5),
            mean_truth_dps: Some(120.0),
            sigma_dps: Some(5.0),
            cv: Some(0.05),
            outliers: Some(0.0),
            sign: Some(1.0),
            rate_hz: 100.0,
            max_gap_ms: 10.0,
            latency_ms: Some(120.0),
            ..StreamStats::default()
        };
        assert!(failures(&good, &t, "x").is_empty());
        let bad = StreamStats {
            cv: Some(0.2),
            max_gap_ms: 30.0,
            ..good.clone()
        };
        let f = failures(&bad, &t, "x");
        assert_eq!(f.len(), 2, "{f:?}");
        let mut r = ScenarioResult {
            name: "reverse",
            method: "xcorr".into(),
            fe_hz: 500.0,
            flow: bad.clone(),
            rad: bad,
            tol: t.clone(),
            failures: f,
            notes: vec![],
            series: vec![],
        };
        assert!(!r.ok() && r.verdict() == "FAIL");
        t.informational = true;
        r.tol = t;
        assert!(r.ok() && r.verdict() == "INFO");
    }

    #[test]
    fn the_flow_is_valid_again_when_the_gap_a_light_step_opens_closes() {
        // 100 Hz messages over 0–10 s; steps at 2, 5 and 8 s. After 2 s the flow is held until
        // 2.25 s and invalid until 2.6 s; after 5 s it is never lost; after 8 s it is lost at
        // 8.3 s for good.
        let msgs: Vec<(f64, bool)> = (0..1000)
            .map(|i| {
                let t = f64::from(i) * 0.01;
                (t, !((2.25..2.6).contains(&t) || t >= 8.3))
            })
            .collect();
        let r: Vec<f64> = light_recovery_s(&msgs, &[2.0, 5.0, 8.0])
            .into_iter()
            .map(Option::unwrap)
            .collect();
        assert!((r[0] - 0.6).abs() < 0.006, "{r:?}");
        assert_eq!(r[1], 0.0);
        assert!((r[2] - 1.99).abs() < 0.006, "{r:?}");
        // A step while the flow is already lost has nothing to lose.
        assert_eq!(light_recovery_s(&msgs, &[2.4, 9.0]), vec![None, None]);
        // A gap that opens later than the search window is not the step's.
        let late: Vec<(f64, bool)> = (0..400)
            .map(|i| {
                let t = f64::from(i) * 0.01;
                (t, !(2.5..2.7).contains(&t))
            })
            .collect();
        assert_eq!(light_recovery_s(&late, &[1.0]), vec![Some(0.0)]);
        assert!(light_recovery_s(&late, &[]).is_empty());
    }

    fn obs(t: f64, of: f64) -> Obs {
        Obs {
            t,
            wire_t: t,
            of,
            quality: 100,
            x: 0.0,
        }
    }

    #[test]
    fn a_delayed_copy_of_the_truth_gives_its_lag_and_no_error() {
        let tr = series(6000, |t| 100.0 + 50.0 * (t * 2.0).sin());
        let obs: Vec<Obs> = (0..600)
            .map(|k| {
                let t = k as f64 * 0.01;
                obs(t, 100.0 + 50.0 * ((t - 0.08) * 2.0).sin())
            })
            .collect();
        let sp = spec("reverse");
        let s = evaluate(&obs, &tr, &sp, 25.0);
        assert!((s.latency_ms.unwrap_or(0.0) - 80.0).abs() < 0.5, "{s:?}");
        assert!(s.sigma_dps.unwrap_or(1.0) < 0.5, "{s:?}");
        assert!((s.rate_hz - 100.0).abs() < 1e-6 && s.valid == 1.0);
        assert_eq!(s.sign, Some(1.0));
    }

    #[test]
    fn rate_and_gaps_come_from_the_wire_not_the_placement() {
        // Placed with a reader's jitter (one message 109 ms late), steady 10 ms on the wire.
        let tr = series(6000, |_| 100.0);
        let o: Vec<Obs> = (0..500)
            .map(|k| {
                let w = 0.5 + k as f64 * 0.01;
                let late = if k == 200 { 0.109 } else { 0.001 };
                Obs {
                    t: w + late,
                    ..obs(w, 100.0)
                }
            })
            .collect();
        let s = evaluate(&o, &tr, &spec("reverse"), 25.0);
        assert!((s.max_gap_ms - 10.0).abs() < 1e-6, "{s:?}");
        assert!((s.rate_hz - 100.0).abs() < 1e-6, "{s:?}");
    }

    #[test]
    fn the_wall_clock_rate_ignores_late_reads_and_needs_ten_seconds() {
        // 12 s at 100 Hz, arrivals 0.3 ms after due, every 7th read 40 ms late, and the first and
        // last ones very late: the envelope still gives the wall-clock span.
        let n = 1201;
        let s: Vec<(f64, f64)> = (0..n)
            .map(|k| {
                let w = 2.0 + k as f64 * 0.01;
                let late = if k == 0 || k == n - 1 {
                    0.2
                } else if k % 7 == 0 {
                    0.04
                } else {
                    0.0003
                };
                (w, w - 1.5 + late)
            })
            .collect();
        let c = wall_clock(&s).unwrap();
        assert!((c.span_s - 12.0).abs() < 1e-9, "{c:?}");
        assert!((c.rate_hz - 100.0).abs() < 1e-6, "{c:?}");
        // A bridge whose clock runs 2 % slow against the wall.
        let slow: Vec<(f64, f64)> = s.iter().map(|&(w, _)| (w, w * 1.02)).collect();
        // (the envelope of the last second sits at its start: off by 1 s × 2 % of drift)
        let c = wall_clock(&slow).unwrap();
        assert!((c.rate_hz / 100.0 - 1.0 / 1.02).abs() < 3e-3, "{c:?}");
        assert!(wall_clock(&s[..900]).is_none(), "9 s is not enough");
    }
}
