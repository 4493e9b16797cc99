//! Bad input never panics and never produces a measurement; timing faults
//! (jitter, gaps, jumps) are tolerated or reset the state cleanly.
mod common;

use common::{Kind, Retina, median};
use proptest::prelude::*;
use totflow_core::{
    Estimator, EstimatorConfig, EstimatorStats, Measurement, Method, Sample, TimeUs,
};

fn drain(est: &mut Estimator, out: &mut Vec<Measurement>) {
    while let Some(m) = est.poll_measurement() {
        out.push(m);
    }
}

fn hybrid() -> EstimatorConfig {
    EstimatorConfig {
        method: Method::Hybrid,
        ..Default::default()
    }
}

#[test]
fn bad_values_are_counted_and_never_measured() {
    let mut est = Estimator::new(hybrid()).unwrap();
    let mut ret = Retina::new(Kind::Bars, 2);
    let bad = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        1.5,
        -0.01,
        1.0000001,
    ];
    let mut out = Vec::new();
    let mut bad_times = Vec::new();
    let mut n_bad = 0;
    for i in 0..8000i64 {
        let mut s = ret.step(i * 1000, 200.0, 1e-3);
        // Every 37th sample has one bad pixel value.
        if i % 37 == 5 {
            s.px[(i % 12) as usize] = bad[(i / 37) as usize % bad.len()];
            bad_times.push(s.t);
            n_bad += 1;
        }
        est.handle_sample(&s);
        drain(&mut est, &mut out);
    }
    let st = est.stats();
    assert_eq!(st.bad_values, n_bad);
    assert!(
        out.iter().all(|m| !bad_times.contains(&m.t)),
        "a measurement on a bad sample"
    );
    assert!(
        out.iter()
            .all(|m| m.of_dps.is_finite() && m.score.is_finite())
    );
    // Single bad samples are one-sample gaps, filled: the estimator keeps measuring.
    assert_eq!(st.resets, 0, "{st:?}");
    // (the first one falls in the 16 intervals of the rate lock, before any filter runs)
    assert_eq!(st.filled, n_bad - 1);
    let mut xs: Vec<f64> = out
        .iter()
        .filter(|m| m.t.0 > 1_000_000)
        .map(|m| m.of_dps as f64)
        .collect();
    assert!(xs.len() > 5000);
    assert!((median(&mut xs) - 200.0).abs() < 5.0);
}

#[test]
fn a_stream_of_garbage_gives_nothing() {
    let mut est = Estimator::new(hybrid()).unwrap();
    let mut out = Vec::new();
    for i in 0..5000i64 {
        let v = if i % 2 == 0 { f32::NAN } else { 7.0 };
        est.handle_sample(&Sample {
            t: TimeUs(i * 1000),
            px: [v; 12],
        });
        drain(&mut est, &mut out);
    }
    assert!(out.is_empty());
    assert_eq!(est.stats().bad_values, 5000);
    assert_eq!(est.fe_hz(), None);
}

#[test]
fn rate_is_derived_from_jittery_timestamps_at_any_rate() {
    for fe in [100.0, 250.0, 500.0, 1000.0, 2000.0] {
        let mut est = Estimator::new(EstimatorConfig::default()).unwrap();
        let mut ret = Retina::new(Kind::Natural, 8);
        let mut rng = common::Rng::new(fe as u64);
        let mut out = Vec::new();
        let te_us = 1e6 / fe;
        for i in 0..(8.0 * fe) as i64 {
            // ±100 µs of timestamp jitter at most, and less than a quarter period.
            let j = ((rng.uniform() - 0.5) * 2.0 * 100f64.min(te_us / 4.0 - 1.0)).round() as i64;
            let t = (i as f64 * te_us).round() as i64 + j + 5_000_000;
            est.handle_sample(&ret.step(t, -250.0, 1.0 / fe));
            drain(&mut est, &mut out);
        }
        let locked = est.fe_hz().expect("locked");
        assert!((locked / fe - 1.0).abs() < 0.03, "fe {fe}: locked {locked}");
        let st = est.stats();
        assert_eq!(
            (st.resets, st.clock.rejected, st.clock.timing_errors),
            (0, 0, 0),
            "fe {fe}: {st:?}"
        );
        let mut xs: Vec<f64> = out.iter().map(|m| m.of_dps as f64).collect();
        assert!(xs.len() > 100, "fe {fe}: {}", xs.len());
        let med = median(&mut xs);
        assert!(
            (med + 250.0).abs() <= 2.5 + 0.02 * 250.0,
            "fe {fe}: median {med}"
        );
    }
}

#[test]
fn gaps_and_jumps_reset_cleanly() {
    let cfg = EstimatorConfig {
        fe_hz: Some(1000.0),
        ..Default::default()
    };
    let mut est = Estimator::new(cfg).unwrap();
    let mut ret = Retina::new(Kind::Natural, 3);
    let mut out = Vec::new();
    let mut t = 0i64;
    let mut feed =
        |est: &mut Estimator, t: &mut i64, n: i64, of: f64, out: &mut Vec<Measurement>| {
            for _ in 0..n {
                est.handle_sample(&ret.step(*t, of, 1e-3));
                *t += 1000;
                drain(est, out);
            }
        };
    feed(&mut est, &mut t, 3000, 300.0, &mut out);
    // 3 missing samples: filled, no reset.
    t += 3000;
    feed(&mut est, &mut t, 1000, 300.0, &mut out);
    assert_eq!(est.stats().resets, 0);
    assert_eq!(est.stats().filled, 3);
    // A 2-second hole while the scene moves on at another speed: reset.
    t += 2_000_000;
    let jump_at = t;
    let before = out.len();
    feed(&mut est, &mut t, 3000, -500.0, &mut out);
    assert_eq!(est.stats().resets, 1);
    let after: Vec<&Measurement> = out[before..].iter().collect();
    // Nothing until the cross-correlation history has refilled (N + max lag ≈ 0.57 s),
    // and no stale value from before the gap.
    assert!(
        after.iter().all(|m| m.t.0 - jump_at >= 500_000),
        "{:?}",
        after.first()
    );
    let mut xs: Vec<f64> = after.iter().map(|m| m.of_dps as f64).collect();
    assert!(xs.len() > 1000);
    assert!((median(&mut xs) + 500.0).abs() <= 5.0);
    // Time going backwards: rejected, counted, no effect.
    let n_before = est.stats().processed;
    for k in 0..5 {
        est.handle_sample(&Sample {
            t: TimeUs(t - 500_000 - k),
            px: [0.5; 12],
        });
    }
    assert_eq!(est.stats().processed, n_before);
    assert_eq!(est.stats().clock.rejected, 5);
    feed(&mut est, &mut t, 10, -500.0, &mut out);
    assert_eq!(est.stats().resets, 1);
}

#[test]
fn a_board_reset_is_a_new_time_base() {
    let cfg = EstimatorConfig {
        fe_hz: Some(500.0),
        ..Default::default()
    };
    let mut est = Estimator::new(cfg).unwrap();
    let mut ret = Retina::new(Kind::Bars, 3);
    let mut out = Vec::new();
    for i in 0..2000i64 {
        est.handle_sample(&ret.step(100_000_000 + i * 2000, 150.0, 2e-3));
    }
    drain(&mut est, &mut out);
    let n1 = out.len();
    assert!(n1 > 500);
    // The board restarts its clock at 0.
    for i in 0..3000i64 {
        est.handle_sample(&ret.step(i * 2000, 150.0, 2e-3));
        drain(&mut est, &mut out);
    }
    let st = est.stats();
    assert_eq!(st.clock.time_base_restarts, 1);
    assert!(out.len() > n1 + 500, "measuring again after the restart");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
    /// Arbitrary values and timestamps: no panic, every measurement finite and
    /// within the range the methods can produce.
    #[test]
    fn arbitrary_input_never_panics(
        steps in proptest::collection::vec((-3000i64..6000, proptest::collection::vec(any::<f32>(), 12), any::<bool>()), 1..2000),
        method in prop_oneof![Just(Method::Threshold), Just(Method::Xcorr), Just(Method::Hybrid)],
    ) {
        let mut est = Estimator::new(EstimatorConfig { method, ..Default::default() }).unwrap();
        let mut t = 0i64;
        let mut out = Vec::new();
        for (dt, px, sane) in steps {
            t = t.saturating_add(dt);
            let mut p = [0f32; 12];
            for k in 0..12 {
                // Half of the samples are plausible, so the clock locks and the detectors run.
                p[k] = if sane { px[k].abs().fract() } else { px[k] };
            }
            est.handle_sample(&Sample { t: TimeUs(t), px: p });
            drain(&mut est, &mut out);
        }
        for m in &out {
            prop_assert!(m.of_dps.is_finite() && m.of_dps.abs() <= 1200.0 * 1.05, "{m:?}");
            prop_assert!(m.score.is_finite());
            prop_assert!(m.lms < 10);
        }
    }
}

/// 8 s of a texture moving at 100 °/s under a 5 Hz swing of all pixels of `depth` (peak to peak)
/// — `added` to every pixel's output (`depth/2·sin`), else a lamp dimmed by up to `depth` (the
/// light multiplies every reflectance before the pixels' response) — through an estimator built
/// from `cfg`: (measurements from `from_s` on within 10 %, those measurements, the estimator's
/// counters).
fn under_a_swing(
    cfg: EstimatorConfig,
    depth: f64,
    added: bool,
    from_s: f64,
) -> (usize, usize, EstimatorStats) {
    let mut est = Estimator::new(cfg).unwrap();
    let mut ret = Retina::new(Kind::Natural, 7);
    let mut out = Vec::new();
    for i in 0..8000i64 {
        let phase = (core::f64::consts::TAU * 5.0 * i as f64 * 1e-3).sin();
        if !added {
            ret.light = 1.0 - 0.5 * depth * (1.0 + phase);
        }
        let mut s = ret.step(i * 1000, 100.0, 1e-3);
        if added {
            for p in s.px.iter_mut() {
                *p = (*p as f64 + 0.5 * depth * phase).clamp(0.0, 1.0) as f32;
            }
        }
        est.handle_sample(&s);
        drain(&mut est, &mut out);
    }
    out.retain(|m| m.t.0 as f64 * 1e-6 >= from_s);
    let good = out
        .iter()
        .filter(|m| (m.of_dps - 100.0).abs() <= 10.0)
        .count();
    (good, out.len(), est.stats())
}

/// The common-mode settings of the swing tests: the energy test's ratio and the zero-delay
/// test's.
fn common_mode(common_mode_ratio: f64, flicker_ratio: f64) -> EstimatorConfig {
    EstimatorConfig {
        common_mode_ratio,
        flicker_ratio,
        ..Default::default()
    }
}

/// Common-mode rejection: a swing added equally to all 12 pixels at 5 Hz, by the zero-delay test
/// (the default) and by the energy test alone (`common_mode_ratio` 5, off by default). With
/// either the swing is taken out of every pixel before time of travel reads them and the
/// measurements read the motion; with neither, the pairs correlate on the shared swing too and
/// many read something else.
#[test]
fn a_common_swing_of_all_pixels_is_removed_not_measured() {
    let fl = EstimatorConfig::default().flicker_ratio;
    let swing = |cfg| under_a_swing(cfg, 0.3, true, 0.0);
    let (good_on, n_on, st) = swing(common_mode(0.0, fl));
    let (good_energy, n_energy, st_energy) = swing(common_mode(5.0, 0.0));
    let (good_off, n_off, _) = swing(common_mode(0.0, 0.0));
    let (rejected, rejected_energy) = (st.common_mode_rejected, st_energy.common_mode_rejected);
    assert!(
        rejected > 5000 && rejected_energy > 5000,
        "{rejected} {rejected_energy}"
    );
    assert!(
        n_energy > 1000 && good_energy as f64 >= 0.9 * n_energy as f64,
        "with the energy test {good_energy} of {n_energy} within 10 %"
    );
    // Measured 84 %: the swing reaches every pixel at once, so the zero-delay test takes each
    // pixel's own share out, which for this swing — the same for all (added after the pixels'
    // response, unlike light) — is noisier than the plain common mode.
    assert!(
        n_on > 1000 && good_on as f64 >= 0.8 * n_on as f64,
        "with the rejection {good_on} of {n_on} within 10 %"
    );
    assert!(
        n_off > 1000 && (good_off as f64) < 0.5 * n_off as f64,
        "without it {good_off} of {n_off} within 10 %"
    );
}

/// Flicker too weak for the energy test (`common_mode_ratio` 5): a lamp dimmed by up to 30 % at
/// 5 Hz (an LED's ≈ 1 kHz PWM aliased by the sampling) multiplies the light on a texture moving
/// at 100 °/s, so each pixel swings by its own share (the Michaelis–Menten response compresses
/// the bright ones). The zero-delay test (`flicker_ratio`, `flicker_zero_delay`) sees that the
/// swing reaches every pixel at once and takes each pixel's own share out; with the energy test
/// alone the pairs correlate on the swing and most measurements read something else.
#[test]
fn flicker_reaching_every_pixel_at_once_is_removed_not_measured() {
    let fl = EstimatorConfig::default().flicker_ratio;
    let dimmed = |cfg| under_a_swing(cfg, 0.3, false, 0.0);
    let (good_on, n_on, st) = dimmed(common_mode(0.0, fl));
    let (good_off, n_off, st_off) = dimmed(common_mode(5.0, 0.0));
    let (rejected, rejected_off) = (st.common_mode_zero_delay, st_off.common_mode_rejected);
    eprintln!(
        "zero-delay test on: {good_on} of {n_on} within 10 %, {rejected} samples rejected; \
         energy test alone: {good_off} of {n_off}, {rejected_off}"
    );
    // Caught by the zero-delay test on nearly every sample (7862 of 8000), by the energy test
    // alone on few (245; 284 before the line canceller, which is on here).
    assert!(
        rejected > 5000 && rejected_off < 1000,
        "{rejected} {rejected_off}"
    );
    // Measured: 75 % with the test, 7 % without.
    assert!(
        n_on > 1000 && good_on as f64 >= 0.7 * n_on as f64,
        "with the zero-delay test {good_on} of {n_on} within 10 %"
    );
    assert!(
        (good_off as f64) < 0.2 * n_off.max(1) as f64,
        "without it {good_off} of {n_off} within 10 %"
    );
}

/// `n` samples at 1 kHz of `ret` moving at `of` °/s through an estimator built from `cfg`;
/// `before(i, ret)` sets up sample `i` (e.g. the light). Every measurement, and the estimator.
fn at_1khz(
    cfg: EstimatorConfig,
    mut ret: Retina,
    of: f64,
    n: i64,
    mut before: impl FnMut(i64, &mut Retina),
) -> (Vec<Measurement>, Estimator) {
    let mut est = Estimator::new(cfg).unwrap();
    let mut out = Vec::new();
    for i in 0..n {
        before(i, &mut ret);
        let s = ret.step(i * 1000, of, 1e-3);
        est.handle_sample(&s);
        drain(&mut est, &mut out);
    }
    (out, est)
}

/// The zero-delay test does not take motion for flicker: textures in honest motion at a steady
/// light — fine (1/f) and coarse (random bars, sharp edges), slow and fast, both ways — rarely
/// have their common mode removed (measured: 0–1.4 % of the samples, most at 200 °/s on the
/// 1/f texture), and what is removed then costs the measurements
/// nothing in accuracy — the share within 10 % of the truth moves by less than one point — but
/// up to 11 % of the measurements (the subtraction changes those samples for every
/// cross-correlation window that holds them, and some then miss ρ > 0.99).
#[test]
fn honest_motion_is_not_taken_for_flicker() {
    honest_motion_with_and_without(
        "taken for flicker",
        |on| EstimatorConfig {
            flicker_ratio: if on {
                EstimatorConfig::default().flicker_ratio
            } else {
                0.0
            },
            ..Default::default()
        },
        |s| s.common_mode_zero_delay,
        300,
    );
}

/// Every texture, speed and seed of the honest-motion tests at a steady light, through an
/// estimator with a feature on (`cfg(true)`) and off (`cfg(false)`): the samples it acted on
/// (`acted`, at most `max_acted` of 6000) cost no accuracy (the share within 10 % of the truth
/// moves by at most one point) and at most 15 % of the measurements.
fn honest_motion_with_and_without(
    what_it_did: &str,
    cfg: impl Fn(bool) -> EstimatorConfig,
    acted: impl Fn(&totflow_core::estimator::EstimatorStats) -> u64,
    max_acted: u64,
) {
    for kind in [Kind::Natural, Kind::Bars] {
        for of in [25.0, 50.0, 200.0, 800.0, -300.0] {
            for seed in [3, 11] {
                let run = |on: bool| {
                    let (out, est) = at_1khz(cfg(on), Retina::new(kind, seed), of, 6000, |_, _| {});
                    let good = out
                        .iter()
                        .filter(|m| (f64::from(m.of_dps) - of).abs() <= 0.1 * of.abs())
                        .count() as f64
                        / out.len().max(1) as f64;
                    (good, out.len(), acted(&est.stats()))
                };
                let (good, n, did) = run(true);
                let (good_off, n_off, _) = run(false);
                let what = format!(
                    "{kind:?} at {of} °/s (seed {seed}): {did} of 6000 samples {what_it_did}; \
                     {n} measurements, {:.1} % within 10 % ({n_off}, {:.1} % without)",
                    100.0 * good,
                    100.0 * good_off
                );
                eprintln!("{what}");
                assert!(n_off > 50 && did <= max_acted, "{what}");
                assert!((good - good_off).abs() <= 0.01, "{what}");
                assert!(n as f64 >= 0.85 * n_off as f64, "{what}");
            }
        }
    }
}

/// Mains flicker: a lamp on 50 Hz (60 Hz) mains dims by up to 30 % at 100 Hz (120 Hz). The
/// 30 Hz low-pass leaves −28 dB of it, and that residue is periodic: it adds a 10 ms (8.3 ms)
/// ripple to every pair's cross-correlation whose crest pulls the peak towards a multiple of
/// the period (at 100 °/s, Δt = 43 ms, towards 40 ms: a higher OF). The notches after the
/// band-pass (`mains_notch_q`) take it out: the median measurement reads the motion.
#[test]
fn mains_flicker_does_not_bias_time_of_travel() {
    for f_hz in [100.0, 120.0] {
        let run = |mains_notch_q: f64| {
            let cfg = EstimatorConfig {
                mains_notch_q,
                ..Default::default()
            };
            let (out, _) = at_1khz(cfg, Retina::new(Kind::Natural, 5), 100.0, 8000, |i, ret| {
                let phase = (core::f64::consts::TAU * f_hz * i as f64 * 1e-3).sin();
                ret.light = 1.0 - 0.15 * (1.0 + phase);
            });
            let mut v: Vec<f64> = out.iter().map(|m| f64::from(m.of_dps)).collect();
            (median(&mut v), out.len())
        };
        let (on, n_on) = run(EstimatorConfig::default().mains_notch_q);
        let (off, n_off) = run(0.0);
        eprintln!(
            "{f_hz} Hz flicker: median {on:.2} °/s ({n_on}) with the notches, {off:.2} ({n_off}) without"
        );
        assert!(
            n_on > 1000 && (on - 100.0).abs() < 1.0,
            "{f_hz} Hz: {on} ({n_on})"
        );
        assert!(
            off - 100.0 > 2.0,
            "{f_hz} Hz: without the notches {off} ({n_off})"
        );
    }
}

/// The line canceller (`line_cancel`, `totflow_core::line`) does not take honest motion for a
/// flicker line at any cost to the measurements: the textures and speeds of
/// `honest_motion_is_not_taken_for_flicker` at a steady light. A row's six pixels Δφ apart
/// average a texture out except near its spatial frequency 1/Δφ, so in slow motion their common
/// mode is itself a narrow band at v/Δφ (≈ 6 Hz at 25 °/s) — the trap a line test fell into
/// before; the canceller takes nothing out there (its floor on the line's share). These
/// textures repeat (a period of `LEN` pixels), so at a constant speed their common mode does hold
/// lines, and the canceller locks on one in 3 of the 20 runs (the 1/f texture at 200 and −300
/// °/s: 387–2130 of 6000 samples), costing up to 6 % of the measurements and at most 0.5 point
/// of those within 10 % (measured; the bounds are the zero-delay test's).
#[test]
fn honest_motion_is_not_taken_for_a_flicker_line() {
    honest_motion_with_and_without(
        "had a line taken out",
        |line_cancel| EstimatorConfig {
            line_cancel,
            ..Default::default()
        },
        |s| s.line_cancelled,
        6000,
    );
}

/// A lamp dimmed by up to 10 % at 5 Hz (an LED's PWM aliased by the sampling, as `check
/// --scenario flicker-pwm-10`) on a texture at 100 °/s: too weak for the energy tests, it pulls
/// the cross-correlation's peaks towards no delay; the line canceller takes it out.
#[test]
fn weak_aliased_flicker_is_taken_out_as_a_line() {
    // Counted after the lock (≈ 2 s).
    let run = |line_cancel: bool| {
        let cfg = EstimatorConfig {
            line_cancel,
            ..Default::default()
        };
        let (good, n, st) = under_a_swing(cfg, 0.1, false, 3.0);
        (good, n, st.line_cancelled)
    };
    let (good_on, n_on, taken) = run(true);
    let (good_off, n_off, _) = run(false);
    eprintln!(
        "line canceller on: {good_on} of {n_on} within 10 % after 3 s, a line taken out of \
         {taken} of 8000 samples; off: {good_off} of {n_off}"
    );
    assert!(taken > 5000, "{taken}");
    assert!(
        n_on > 500 && good_on as f64 >= 0.9 * n_on as f64,
        "{good_on} of {n_on}"
    );
    assert!(
        (good_off as f64) < 0.8 * n_off.max(1) as f64,
        "without the canceller {good_off} of {n_off}"
    );
}

/// The light-change gate's instant-step test (`light_step_decades`): a −3-decade step of the light
/// under a texture in motion holds the gate for `LIGHT_STEP_HOLD_S` from the step (nothing is
/// measured on a window that reaches into it), a −1-decade step does not hold it (the ratio
/// test and the zero-delay common mode take those) but is told to the fusion, and honest motion — both textures, slow and
/// fast, both ways — never trips it.
#[test]
fn an_instant_step_of_the_light_holds_the_gate_and_motion_never_trips_it() {
    use totflow_core::estimator::LIGHT_STEP_HOLD_S;
    let cfg = |on: bool| EstimatorConfig {
        light_step_decades: if on {
            EstimatorConfig::default().light_step_decades
        } else {
            0.0
        },
        ..Default::default()
    };
    let hold = (LIGHT_STEP_HOLD_S * 1e3).round() as u64;
    let step_at = 3000;
    // A high-contrast texture: each pixel's fall at the step is as large as its own level, so
    // the pixels' differences carry the texture's contrast and the ratio test misses the step.
    let retina = || {
        let mut r = Retina::new(Kind::Natural, 5);
        r.contrast = 1.0;
        r
    };
    let stepped = |on: bool, light: f64| {
        at_1khz(cfg(on), retina(), 100.0, 4000, |i, r| {
            if i == step_at {
                r.light = light;
            }
        })
    };
    let (out, mut est) = stepped(true, 1e-3);
    let (_, off) = stepped(false, 1e-3);
    let (on_n, off_n) = (
        est.stats().light_change_samples,
        off.stats().light_change_samples,
    );
    eprintln!("−3 decades: {on_n} samples flagged, {off_n} by the ratio test alone");
    assert!(on_n >= off_n + hold / 2 && on_n >= hold, "{on_n} {off_n}");
    let last = est.poll_light_change().expect("a light change").0;
    let expect = (step_at as u64 + hold - 1) * 1000;
    assert!(last >= expect as i64, "last gated sample at {last} µs");
    // The window (0.14 s) and the pair's delay after the hold.
    let quiet = (step_at * 1000)..(expect as i64 + 140_000);
    assert!(
        !out.iter().any(|m| quiet.contains(&m.t.0)),
        "{:?}",
        out.iter().find(|m| quiet.contains(&m.t.0))
    );
    // A −1-decade step: not held, but the fusion is told of it (`LIGHT_STEP_TELL_LN`).
    let (_, mut small_on) = stepped(true, 0.1);
    let (_, mut small_off) = stepped(false, 0.1);
    assert_eq!(
        small_on.stats().light_change_samples,
        small_off.stats().light_change_samples
    );
    let told = small_on.poll_light_change().map(|t| t.0);
    assert!(
        told.is_some_and(|t| (step_at * 1000..step_at * 1000 + 10_000).contains(&t)),
        "{told:?}"
    );
    assert!(
        small_off
            .poll_light_change()
            .is_none_or(|t| t.0 < step_at * 1000)
    );
    for kind in [Kind::Natural, Kind::Bars] {
        for of in [25.0, 200.0, 800.0, -300.0] {
            let (_, est) = at_1khz(cfg(true), Retina::new(kind, 3), of, 4000, |_, _| {});
            let (_, est_off) = at_1khz(cfg(false), Retina::new(kind, 3), of, 4000, |_, _| {});
            assert_eq!(
                est.stats().light_change_samples,
                est_off.stats().light_change_samples,
                "{kind:?} at {of} °/s"
            );
        }
    }
}
