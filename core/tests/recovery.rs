//! Both methods recover a known, signed OF from synthetic pixel signals
//! (natural-like 1/f texture and sharp-edged bars), 25…1000 °/s, at
//! Fe = 100, 250, 500 and 1000 Hz.
mod common;

use common::{Kind, Retina, median};
use totflow_core::{Estimator, EstimatorConfig, Interpolation, Method, MethodKind};

struct Run {
    /// Median of the measurements, °/s.
    med: f64,
    /// Measurements per second over the 10 LMSs.
    rate: f64,
    /// Share of measurements with the wrong sign.
    wrong_sign: f64,
    values: Vec<f64>,
}

fn run(cfg: EstimatorConfig, kind: Kind, of: f64, fe: f64, secs: f64, seed: u64) -> Run {
    let mut est = Estimator::new(cfg).expect("valid config");
    let mut ret = Retina::new(kind, seed);
    let dt = 1.0 / fe;
    let n = (secs * fe) as i64;
    let skip_us = 1_000_000; // warm-up: band-pass settling and xcorr history (≤ 0.57 s)
    let mut values = Vec::new();
    for i in 0..n {
        let t = (i as f64 * dt * 1e6).round() as i64;
        est.handle_sample(&ret.step(t, of, dt));
        while let Some(m) = est.poll_measurement() {
            if m.t.0 >= skip_us {
                values.push(m.of_dps as f64);
            }
        }
    }
    let wrong = values.iter().filter(|v| v.signum() != of.signum()).count();
    let wrong_sign = if values.is_empty() {
        1.0
    } else {
        wrong as f64 / values.len() as f64
    };
    let rate = values.len() as f64 / (secs - 1.0);
    let med = median(&mut values.clone());
    Run {
        med,
        rate,
        wrong_sign,
        values,
    }
}

const OFS: [f64; 7] = [25.0, 50.0, 100.0, 200.0, 400.0, 700.0, 1000.0];
const FES: [f64; 4] = [100.0, 250.0, 500.0, 1000.0];

fn cfg(method: Method, fe: f64) -> EstimatorConfig {
    EstimatorConfig {
        method,
        fe_hz: Some(fe),
        ..Default::default()
    }
}

/// Cross-correlation: the median is within half a grid step (2.5 °/s) plus
/// 1 % of the truth; where the delay is below one sample (Fe = 100 Hz, |OF| >
/// 430 °/s) linear interpolation of a 30 Hz-band signal sampled at 100 Hz is
/// biased low, and 15 % is allowed. Output is required except where physics
/// leaves none: delays below a sample at 100 Hz on sharp bars (interpolated
/// edges never reach ρ > 0.99), and 25 °/s on the 1/f texture at Fe ≤ 250 Hz
/// (at 25 °/s the band-passed 1/f signal is weak and the 0.14 s window holds
/// 35 samples or fewer; the paper also loses precision there).
#[test]
fn xcorr_recovers_signed_of() {
    let mut checked = 0;
    for kind in [Kind::Natural, Kind::Bars] {
        for fe in FES {
            for of in OFS {
                for sign in [1.0, -1.0] {
                    let truth = sign * of;
                    let r = run(cfg(Method::Xcorr, fe), kind, truth, fe, 6.0, 3);
                    let sub_sample = 4.3 * fe / of < 1.0;
                    let may_be_silent = (sub_sample && kind == Kind::Bars)
                        || (of == 25.0 && fe <= 250.0 && kind == Kind::Natural);
                    let label = format!(
                        "xcorr {kind:?} Fe {fe} OF {truth}: median {} rate {:.1}/s wrong sign {:.3}",
                        r.med, r.rate, r.wrong_sign
                    );
                    if may_be_silent {
                        println!("not asserted: {label}");
                        continue;
                    }
                    assert!(r.values.len() >= 5, "no output: {label}");
                    let tol = if sub_sample {
                        0.15 * of
                    } else {
                        2.5 + 0.01 * of
                    };
                    assert!((r.med - truth).abs() <= tol, "{label} (tolerance {tol})");
                    // Slow OF: weak band-passed signals, few contrasts per window.
                    let sign_tol = if of >= 100.0 {
                        0.02
                    } else if of >= 50.0 {
                        0.1
                    } else {
                        0.2
                    };
                    assert!(r.wrong_sign <= sign_tol, "{label}");
                    checked += 1;
                }
            }
        }
    }
    assert!(checked >= 100, "{checked}");
}

/// Thresholding: without interpolation (Fe = 1 kHz) Δt is quantised to Te,
/// so the median may be off by one sample: relative tolerance Te·OF/Δφ plus
/// 2 %; with interpolation (Fe < 1 kHz) 6 %, asserted where Δt ≥ 2·Te: with
/// fewer samples between the two crossings, the error of interpolating each
/// crossing linearly on a curved edge is a large part of Δt (the regime where
/// the paper's thresholding is poor: Figs. 10–11). The 1/f texture gives
/// band-passed signals below the 5 % threshold at |OF| ≤ 50 °/s: no output
/// there is the threshold doing its job. Sign: at most 5 % wrong; the
/// remaining wrong-sign pairs of a bidirectional LMS come from contrasts
/// closer together than Δφ (spatial aliasing, see `ThresholdLms`).
#[test]
fn threshold_recovers_signed_of() {
    let mut checked = 0;
    for kind in [Kind::Natural, Kind::Bars] {
        for fe in FES {
            for of in OFS {
                for sign in [1.0, -1.0] {
                    let truth = sign * of;
                    let c = cfg(Method::Threshold, fe);
                    let interp = c.threshold_interpolates(fe);
                    let dt_samples = 4.3 / of * fe;
                    if interp && dt_samples < 2.0 {
                        continue;
                    }
                    let r = run(c, kind, truth, fe, 6.0, 3);
                    let label = format!(
                        "threshold {kind:?} Fe {fe} OF {truth}: median {} rate {:.1}/s wrong sign {:.3}",
                        r.med, r.rate, r.wrong_sign
                    );
                    if r.values.len() < 5 {
                        assert!(kind == Kind::Natural && of <= 50.0, "no output: {label}");
                        continue;
                    }
                    let rel = if interp {
                        0.06
                    } else {
                        1.0 / dt_samples + 0.02
                    };
                    assert!(
                        (r.med / truth - 1.0).abs() <= rel,
                        "{label} (tolerance {rel})"
                    );
                    assert!(r.wrong_sign <= 0.05, "{label}");
                    checked += 1;
                }
            }
        }
    }
    assert!(checked >= 70, "{checked}");
}

/// The paper's thresholding: Δt is a whole number of sampling periods.
#[test]
fn threshold_without_interpolation_gives_multiples_of_te() {
    for fe in FES {
        let mut c = cfg(Method::Threshold, fe);
        c.threshold.interpolation = Interpolation::Off;
        let r = run(c, Kind::Bars, -150.0, fe, 4.0, 9);
        assert!(r.values.len() > 20, "Fe {fe}: {}", r.values.len());
        for of in &r.values {
            let dt_samples = 4.3 / of.abs() * fe;
            assert!(
                (dt_samples - dt_samples.round()).abs() < 1e-4,
                "Fe {fe}: OF {of} → Δt = {dt_samples} Te"
            );
        }
        // And with interpolation, they are not.
        let mut c = cfg(Method::Threshold, fe);
        c.threshold.interpolation = Interpolation::On;
        let r = run(c, Kind::Bars, -150.0, fe, 4.0, 9);
        let frac = r.values.iter().filter(|of| {
            let d = 4.3 / of.abs() * fe;
            (d - d.round()).abs() > 1e-3
        });
        assert!(frac.count() > r.values.len() / 2);
    }
}

/// The optional median filter (Roubieu 2013) passes the true OF through,
/// does not bias it, and does not add outliers.
#[test]
fn threshold_median_filter_keeps_the_truth() {
    let share_off = |r: &Run, truth: f64| {
        r.values
            .iter()
            .filter(|v| (*v / truth - 1.0).abs() > 0.3)
            .count() as f64
            / r.values.len() as f64
    };
    let plain = run(
        cfg(Method::Threshold, 500.0),
        Kind::Natural,
        400.0,
        500.0,
        20.0,
        5,
    );
    let mut c = cfg(Method::Threshold, 500.0);
    c.threshold.median = Some(5);
    let filtered = run(c, Kind::Natural, 400.0, 500.0, 20.0, 5);
    let (p, f) = (share_off(&plain, 400.0), share_off(&filtered, 400.0));
    println!("outliers: plain {p:.3}, median-5 {f:.3}");
    assert!(f <= p, "{f} vs {p}");
    assert!((filtered.med - 400.0).abs() < 10.0, "{}", filtered.med);
    assert!(filtered.values.len() as f64 > 0.9 * plain.values.len() as f64);
}

/// Hybrid: thresholding at the full rate and cross-correlation decimated to
/// 250 Hz; both produce measurements, the cross-correlation ones at the
/// decimated rate.
#[test]
fn hybrid_runs_both_methods() {
    let c = EstimatorConfig {
        method: Method::Hybrid,
        fe_hz: Some(1000.0),
        ..Default::default()
    };
    let mut est = Estimator::new(c).unwrap();
    let mut ret = Retina::new(Kind::Bars, 4);
    let (mut nt, mut nx) = (0, 0);
    let mut xs = Vec::new();
    for i in 0..6000i64 {
        est.handle_sample(&ret.step(i * 1000, -300.0, 1e-3));
        while let Some(m) = est.poll_measurement() {
            match m.method {
                MethodKind::Threshold => nt += 1,
                MethodKind::Xcorr => {
                    nx += 1;
                    xs.push(m.of_dps as f64);
                    assert_eq!(m.t.0 % 4000, 3000, "xcorr runs on every 4th sample");
                }
            }
        }
    }
    assert!(nt > 100 && nx > 1000, "{nt} {nx}");
    // 10 LMSs at 250 Hz: at most 2500 per second.
    assert!(nx <= 6 * 2500);
    assert!(
        (median(&mut xs) + 300.0).abs() <= 4.0,
        "{}",
        median(&mut xs)
    );
    assert_eq!(est.grid().n, 35);
}
