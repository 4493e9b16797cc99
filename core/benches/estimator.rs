//! Estimator throughput: `cargo bench -p totflow-core`.
//!
//! Prints, for 10 LMSs at Fe = 100, 250, 500 and 1000 Hz, LMS-samples per
//! second and ns per LMS-sample of thresholding, cross-correlation with
//! running sums, cross-correlation computed directly (the paper's O(G·N))
//! and hybrid, the direct / running ratio measured side by side in the same
//! run, the CPU share of one core the real-time load would take, and 1000
//! LMSs at 1 kHz, and the whole chain of a two-retina rig at 1 kHz (two
//! estimators with the slow method, two fusions, the rig's least squares and
//! the slow method's calibration at 100 Hz), with the slow method on and off, and with
//! `--lms hex` (21 LMSs per retina, three fusions each).
//! Timings are wall-clock medians of 5 repetitions on
//! pre-generated samples (generation is not timed); the first second of each
//! stream (filter settling, cross-correlation history) is fed untimed.
//!
//! For repeatable instruction counts on a noisy machine, run one workload
//! under callgrind and divide by the LMS-samples it prints:
//! `TOTFLOW_BENCH_ONLY=xcorr:1000 valgrind --tool=callgrind
//! --toggle-collect='*timed_loop*' target/release/deps/estimator-<hash>`
//! (METHOD = threshold, xcorr, direct or hybrid; the binary is the one
//! `cargo bench -p totflow-core --no-run` names).
#[path = "../tests/common/mod.rs"]
mod common;

use std::hint::black_box;
use std::time::Instant;

use common::{Kind, Retina};
use totflow_core::retina::{LmsSet, lms_direction};
use totflow_core::rig::{Rig, RigConfig};
use totflow_core::{
    Estimate, Estimator, EstimatorConfig, Fusion, FusionConfig, Method, Sample, SlowConfig,
    SlowEstimate, TimeUs,
};

const WARMUP_S: f64 = 1.0;

fn samples(fe: f64, secs: f64, seed: u64) -> Vec<Sample> {
    let mut r = Retina::new(Kind::Natural, seed);
    let dt = 1.0 / fe;
    (0..(secs * fe) as i64)
        .map(|i| {
            let t = i as f64 * dt;
            // Flight-like OF: 70…215 °/s with pitch oscillations.
            let of = 140.0
                + 70.0 * (0.7 * t).sin()
                + 25.0 * (2.0 * std::f64::consts::PI * 3.0 * t).sin();
            r.step((t * 1e6).round() as i64, of, dt)
        })
        .collect()
}

fn new_est(method: Method, fe: f64, direct: bool) -> Estimator {
    let cfg = EstimatorConfig {
        method,
        fe_hz: Some(fe),
        ..Default::default()
    };
    if direct {
        Estimator::with_direct_xcorr(cfg)
    } else {
        Estimator::new(cfg)
    }
    .expect("valid config")
}

/// Seconds to process `timed` through `n_est` estimators (after the untimed warm-up), and measurements.
fn run_once(
    method: Method,
    fe: f64,
    direct: bool,
    n_est: usize,
    warm: &[Sample],
    timed: &[Sample],
) -> (f64, u64) {
    let mut ests: Vec<Estimator> = (0..n_est).map(|_| new_est(method, fe, direct)).collect();
    for s in warm {
        for e in ests.iter_mut() {
            e.handle_sample(s);
            while e.poll_measurement().is_some() {}
        }
    }
    let t0 = Instant::now();
    let n = timed_loop(&mut ests, timed);
    (t0.elapsed().as_secs_f64(), n)
}

/// The measured part, kept out of line so that callgrind can count it alone
/// (`--toggle-collect='*timed_loop*'`).
#[inline(never)]
fn timed_loop(ests: &mut [Estimator], timed: &[Sample]) -> u64 {
    let mut n = 0u64;
    for s in timed {
        for e in ests.iter_mut() {
            e.handle_sample(black_box(s));
            while let Some(m) = e.poll_measurement() {
                black_box(m);
                n += 1;
            }
        }
    }
    n
}

struct Figure {
    lms_samples_per_s: f64,
    ns_per_lms_sample: f64,
    meas_per_s: f64,
}

fn measure(
    method: Method,
    fe: f64,
    direct: bool,
    n_est: usize,
    data: &[Sample],
    reps: usize,
) -> Figure {
    let w = (WARMUP_S * fe) as usize;
    let (warm, timed) = data.split_at(w.min(data.len()));
    let mut times = Vec::new();
    let mut meas = 0;
    for _ in 0..reps {
        let (t, n) = run_once(method, fe, direct, n_est, warm, timed);
        times.push(t);
        meas = n;
    }
    times.sort_by(f64::total_cmp);
    let t = times[times.len() / 2];
    let lms_samples = (timed.len() * n_est * 10) as f64;
    Figure {
        lms_samples_per_s: lms_samples / t,
        ns_per_lms_sample: t * 1e9 / lms_samples,
        meas_per_s: meas as f64 / (timed.len() as f64 / fe) / n_est as f64,
    }
}

/// Seconds to run the two-retina chain over `data[i]` (retina `i`) after the untimed warm-up
/// `w` samples, with the rig estimated every 10 ms of sample time (the fusions' latency
/// compensation on or off: `lag`); and the slow-method estimates made.
fn rig_once(data: &[Vec<Sample>; 2], w: usize, slow: bool, lms: LmsSet, lag: bool) -> (f64, u64) {
    let cfg = EstimatorConfig {
        fe_hz: Some(1000.0),
        lms,
        slow: SlowConfig {
            enabled: slow,
            ..SlowConfig::default()
        },
        ..Default::default()
    };
    let mut est: Vec<Estimator> = (0..2)
        .map(|_| Estimator::new(cfg).expect("valid config"))
        .collect();
    // One fusion per rig channel (a retina's rows, with `hex` its two diagonal directions).
    let mut rig = Rig::with_lms(RigConfig::default(), &[0.0, 90.0], lms);
    let ch = rig.mounts().len();
    let mut fus: Vec<Fusion> = (0..ch)
        .map(|_| {
            Fusion::new(FusionConfig {
                lag_compensation: lag,
                ..FusionConfig::default()
            })
            .expect("valid config")
        })
        .collect();
    let mut slows: Vec<Option<SlowEstimate>> = vec![None; ch];
    let mut estimates = vec![Estimate::default(); ch];
    let mut n = 0u64;
    let mut t0 = None;
    for (k, (s0, s1)) in data[0].iter().zip(&data[1]).enumerate() {
        if k == w {
            t0 = Some(Instant::now());
        }
        for (i, s) in [s0, s1].into_iter().enumerate() {
            est[i].handle_sample(black_box(s));
            while let Some(m) = est[i].poll_measurement() {
                if let Some(c) = rig.channel(i, lms_direction(usize::from(m.lms))) {
                    fus[c].push(&m);
                }
            }
            if let Some(e) = est[i].poll_slow() {
                slows[i] = Some(e);
                n += 1;
            }
        }
        if k % 10 == 0 {
            let now: TimeUs = s0.t;
            for (e, f) in estimates.iter_mut().zip(&mut fus) {
                *e = f.estimate(now);
            }
            rig.calibrate(&estimates, &slows);
            black_box(rig.estimate_with_slow(&estimates, &slows, None));
        }
    }
    (t0.map_or(0.0, |t| t.elapsed().as_secs_f64()), n)
}

fn name(method: Method, direct: bool) -> &'static str {
    match (method, direct) {
        (Method::Threshold, _) => "threshold",
        (Method::Xcorr, false) => "xcorr (running sums)",
        (Method::Xcorr, true) => "xcorr (direct)",
        (Method::Hybrid, _) => "hybrid",
    }
}

fn parse_method(s: &str) -> Option<(Method, bool)> {
    Some(match s {
        "threshold" => (Method::Threshold, false),
        "xcorr" => (Method::Xcorr, false),
        "direct" => (Method::Xcorr, true),
        "hybrid" => (Method::Hybrid, false),
        _ => return None,
    })
}

fn main() {
    // One fixed workload for callgrind: METHOD:FE, 10 LMSs, 4 s after the warm-up.
    if let Ok(only) = std::env::var("TOTFLOW_BENCH_ONLY") {
        let parsed = only
            .split_once(':')
            .and_then(|(m, f)| Some((parse_method(m)?, f.parse::<f64>().ok()?)));
        let Some(((method, direct), fe)) = parsed else {
            eprintln!(
                "TOTFLOW_BENCH_ONLY: expected METHOD:FE with METHOD threshold|xcorr|direct|hybrid, got '{only}'"
            );
            std::process::exit(2);
        };
        let secs = if direct { 1.2 } else { 5.0 };
        let data = samples(fe, secs, 1);
        let w = (WARMUP_S * fe) as usize;
        let (warm, timed) = data.split_at(w);
        let (t, n) = run_once(method, fe, direct, 1, warm, timed);
        println!(
            "{}: Fe {fe} Hz, {} LMS-samples timed after {} warm-up samples ({:.3} s, {n} measurements)",
            name(method, direct),
            timed.len() * 10,
            warm.len(),
            t
        );
        return;
    }
    println!(
        "totflow-core estimator benchmark (10 LMSs unless stated; wall-clock medians of 5 runs)"
    );
    println!(
        "{:<22} {:>6} {:>16} {:>14} {:>12} {:>16}",
        "method", "Fe_Hz", "LMS-samples/s", "ns/LMS-sample", "CPU@realtime", "measurements/s"
    );
    for fe in [100.0, 250.0, 500.0, 1000.0] {
        let data = samples(fe, WARMUP_S + 4.0, 1);
        let direct_data = &data[..((WARMUP_S + 0.5) * fe) as usize];
        let mut running_ns = 0.0;
        for (method, direct) in [
            (Method::Threshold, false),
            (Method::Xcorr, false),
            (Method::Xcorr, true),
            (Method::Hybrid, false),
        ] {
            let d = if direct { direct_data } else { &data[..] };
            let f = measure(method, fe, direct, 1, d, 5);
            let cpu = 10.0 * fe / f.lms_samples_per_s * 100.0;
            println!(
                "{:<22} {:>6} {:>16.0} {:>14.1} {:>11.3}% {:>16.0}",
                name(method, direct),
                fe,
                f.lms_samples_per_s,
                f.ns_per_lms_sample,
                cpu,
                f.meas_per_s
            );
            if method == Method::Xcorr && !direct {
                running_ns = f.ns_per_lms_sample;
            }
            if direct {
                println!(
                    "{:<22} {:>6} direct / running sums = {:.1}x",
                    "  ratio",
                    fe,
                    f.ns_per_lms_sample / running_ns
                );
            }
        }
    }
    println!("1000 LMSs (100 retinas) at Fe = 1000 Hz:");
    let data = samples(1000.0, WARMUP_S + 1.0, 2);
    for method in [Method::Threshold, Method::Xcorr, Method::Hybrid] {
        let f = measure(method, 1000.0, false, 100, &data, 3);
        println!(
            "{:<22} {:>6} {:>16.0} {:>14.1} {:>11.1}%",
            name(method, false),
            1000,
            f.lms_samples_per_s,
            f.ns_per_lms_sample,
            1000.0 * 1000.0 / f.lms_samples_per_s * 100.0
        );
    }
    println!(
        "two-retina rig (0°/90°) at Fe = 1000 Hz: 2 estimators (xcorr), 2 fusions, rig at 100 Hz"
    );
    let secs = 4.0;
    let rig_data = [
        samples(1000.0, WARMUP_S + secs, 3),
        samples(1000.0, WARMUP_S + secs, 4),
    ];
    for (slow, lms, lag) in [
        (true, LmsSet::Rows, true),
        (true, LmsSet::Rows, false),
        (false, LmsSet::Rows, true),
        (true, LmsSet::Hex, true),
    ] {
        let runs: Vec<(f64, u64)> = (0..5)
            .map(|_| rig_once(&rig_data, (WARMUP_S * 1000.0) as usize, slow, lms, lag))
            .collect();
        let mut times: Vec<f64> = runs.iter().map(|r| r.0).collect();
        times.sort_by(f64::total_cmp);
        let t = times[2];
        let label = match (slow, lms, lag) {
            (true, LmsSet::Rows, true) => "rig, slow method on",
            (true, LmsSet::Rows, false) => "rig, no lag compens.",
            (false, _, _) => "rig, slow method off",
            (true, LmsSet::Hex, _) => "rig, --lms hex, slow on",
        };
        println!(
            "{:<22} {:>6} {:>16} {:>14.1} {:>11.2}%  ({:.0} slow estimates/s per retina)",
            label,
            1000,
            "-",
            t * 1e9 / (secs * 1000.0 * 2.0 * lms.count() as f64),
            t / secs * 100.0,
            runs[0].1 as f64 / (WARMUP_S + secs) / 2.0
        );
    }
}
