//! The `f32` front end (`EstimatorConfig::single_precision`, for single-precision FPUs) against
//! the `f64` reference on the same samples: the same measurements, to rounding.
mod common;

use common::{Kind, Retina, median};
use totflow_core::{Estimator, EstimatorConfig, Method, MethodKind};

struct Run {
    thr: Vec<f64>,
    xc: Vec<f64>,
}

fn run(kind: Kind, of: f64, single: bool) -> Run {
    let fe = 1000.0;
    let cfg = EstimatorConfig {
        method: Method::Hybrid,
        fe_hz: Some(fe),
        single_precision: single,
        ..Default::default()
    };
    let mut est = Estimator::new(cfg).expect("valid config");
    let mut retina = Retina::new(kind, 7);
    let mut r = Run {
        thr: vec![],
        xc: vec![],
    };
    let dt = 1.0 / fe;
    for i in 0..(20.0 * fe) as i64 {
        let t = i as f64 * dt;
        est.handle_sample(&retina.step((t * 1e6).round() as i64, of, dt));
        while let Some(m) = est.poll_measurement() {
            match m.method {
                MethodKind::Threshold => r.thr.push(f64::from(m.of_dps)),
                MethodKind::Xcorr => r.xc.push(f64::from(m.of_dps)),
            }
        }
    }
    r
}

#[test]
fn single_precision_front_end_measures_what_double_does() {
    for (kind, of) in [
        (Kind::Bars, 120.0),
        (Kind::Natural, -150.0),
        (Kind::Bars, -400.0),
    ] {
        let d = run(kind, of, false);
        let s = run(kind, of, true);
        for (name, a, b) in [("threshold", &d.thr, &s.thr), ("xcorr", &d.xc, &s.xc)] {
            assert!(
                a.len() >= 20,
                "{kind:?} {of}: only {} {name} measurements in f64",
                a.len()
            );
            let (na, nb) = (a.len() as f64, b.len() as f64);
            assert!(
                (nb / na - 1.0).abs() < 0.05,
                "{kind:?} {of} {name}: {na} measurements in f64, {nb} in f32"
            );
            let (ma, mb) = (median(&mut a.clone()), median(&mut b.clone()));
            eprintln!("{kind:?} {of} {name}: n {na}/{nb} median {ma}/{mb}");
            assert!(
                (mb / ma - 1.0).abs() < 0.005,
                "{kind:?} {of} {name}: median {ma} in f64, {mb} in f32"
            );
            assert!(
                (mb / of - 1.0).abs() < 0.05,
                "{kind:?} {of} {name}: f32 median {mb} vs truth {of}"
            );
        }
    }
}
