//! Runs the estimator and the fusion on a synthetic retina (a 1/f texture
//! moving with the paper's Eq. 2 sinusoid, 25…175 °/s, reversed every other
//! period) and prints the fused flow against the truth: no hardware needed.
//!
//! `cargo run --release -p totflow-core --example demo [-- --method xcorr|threshold|hybrid --fe HZ --secs S]`
#[path = "../tests/common/mod.rs"]
mod common;

use common::{Kind, Retina};
use totflow_core::{Estimator, EstimatorConfig, Fusion, FusionConfig, Method, TimeUs};

fn main() {
    let mut method = Method::Xcorr;
    let mut fe = 1000.0;
    let mut secs = 20.0;
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    while i < args.len() {
        let v = args.get(i + 1).map(String::as_str).unwrap_or("");
        match args[i].as_str() {
            "--method" => {
                method = match v {
                    "xcorr" => Method::Xcorr,
                    "threshold" => Method::Threshold,
                    "hybrid" => Method::Hybrid,
                    _ => {
                        return eprintln!(
                            "--method: expected xcorr, threshold or hybrid, got '{v}'"
                        );
                    }
                }
            }
            "--fe" => match v.parse::<f64>() {
                Ok(x) if (100.0..=2000.0).contains(&x) => fe = x,
                _ => {
                    return eprintln!(
                        "--fe: expected a rate in Hz between 100 and 2000, got '{v}'"
                    );
                }
            },
            "--secs" => match v.parse::<f64>() {
                Ok(x) if x > 0.0 && x <= 3600.0 => secs = x,
                _ => return eprintln!("--secs: expected seconds in (0, 3600], got '{v}'"),
            },
            other => {
                return eprintln!("unknown option '{other}' (options: --method, --fe, --secs)");
            }
        }
        i += 2;
    }
    let cfg = EstimatorConfig {
        method,
        ..Default::default()
    };
    let mut est = match Estimator::new(cfg) {
        Ok(e) => e,
        Err(e) => return eprintln!("{e}"),
    };
    let mut fusion = Fusion::new(FusionConfig::default()).expect("default fusion config is valid");
    let mut retina = Retina::new(Kind::Natural, 1);
    let dt = 1.0 / fe;
    let period_us = 100_000; // print at 10 Hz
    let mut next_print = period_us;
    let (mut sum_err, mut n_err) = (0.0, 0);
    println!(
        "{:>6} {:>9} {:>9} {:>7} {:>6} {:>7}",
        "t_s", "true_dps", "fused_dps", "quality", "n", "spread"
    );
    let of_at = |t: f64| {
        // Eq. 2 with d = 0.4 m, 0.18…1.22 m/s, f = 0.2 Hz; sign flips every 5 s.
        let (vmin, vmax, d) = (0.18, 1.22, 0.4);
        let of = (180.0 / std::f64::consts::PI)
            * ((vmax - vmin) / (2.0 * d)
                * (2.0 * std::f64::consts::PI * 0.2 * t + std::f64::consts::PI).cos()
                + (vmax + vmin) / (2.0 * d));
        if (t / 5.0) as i64 % 2 == 0 { of } else { -of }
    };
    for k in 0..(secs * fe) as i64 {
        let t = k as f64 * dt;
        let t_us = (t * 1e6).round() as i64;
        let truth = of_at(t);
        est.handle_sample(&retina.step(t_us, truth, dt));
        while let Some(m) = est.poll_measurement() {
            fusion.push(&m);
        }
        if t_us >= next_print {
            next_print += period_us;
            let e = fusion.estimate(TimeUs(t_us));
            println!(
                "{:6.2} {:9.1} {:9.1} {:7} {:6} {:7.1}",
                t, truth, e.of_dps, e.quality, e.n_used, e.spread_dps
            );
            if e.valid {
                sum_err += (e.of_dps as f64 - truth).abs() / truth.abs();
                n_err += 1;
            }
        }
    }
    let s = est.stats();
    println!(
        "# {} samples, {} xcorr + {} threshold measurements, mean |error| of valid estimates {:.1} %",
        s.samples,
        s.xcorr_measurements,
        s.threshold_measurements,
        100.0 * sum_err / n_err.max(1) as f64
    );
}
