//! The production cross-correlation (exact running sums) gives the same
//! outputs as the paper's direct computation: same grid point (except
//! near-ties inside the ρ tolerance), ρ within 1e-6, on 10 minutes of
//! realistic signals at 1 kHz, and still after an hour of samples, with the
//! running sums equal bit for bit to a fresh re-summation (no drift).
mod common;

use common::{Kind, Retina};
use totflow_core::EstimatorConfig;
use totflow_core::bandpass::{Bandpass, BandpassCoeffs};
use totflow_core::retina::{N_LMS, N_PIXELS, lms_pixels};
use totflow_core::xcorr::{DirectXcorr, Grid, GridSpec, Hit, Miss, RunningXcorr, quantise};

const TOL: f64 = 1e-6;
const RHO_MIN: f64 = 0.99;

/// Band-pass + quantisation of the 12 pixels, as the estimator does it.
struct FrontEnd {
    c: BandpassCoeffs,
    bp: [Bandpass; N_PIXELS],
}
impl FrontEnd {
    fn new(fe: f64) -> FrontEnd {
        FrontEnd {
            c: BandpassCoeffs::new(3.0, 30.0, fe).unwrap(),
            bp: [Bandpass::default(); N_PIXELS],
        }
    }
    fn step(&mut self, px: &[f32; N_PIXELS]) -> [f64; N_PIXELS] {
        let mut q = [0.0; N_PIXELS];
        for k in 0..N_PIXELS {
            q[k] = quantise(self.bp[k].step(&self.c, px[k] as f64));
        }
        q
    }
}

/// OF profile with reversals, slow and fast phases and accelerations, °/s.
fn of_profile(t: f64) -> f64 {
    let slow = 400.0 * (2.0 * std::f64::consts::PI * t / 47.0).sin();
    let fast = 250.0 * (2.0 * std::f64::consts::PI * t / 6.1).sin();
    let steps = if (t / 13.0) as i64 % 3 == 0 {
        300.0
    } else {
        0.0
    };
    slow + fast + steps
}

#[derive(Default, Debug)]
struct Tally {
    compared: u64,
    both_hit: u64,
    near_ties: u64,
    threshold_ties: u64,
}

/// Compares one evaluation of both implementations.
fn compare(
    g: &Grid,
    r: Result<Hit, Miss>,
    d: Result<Hit, Miss>,
    direct: &mut DirectXcorr,
    rho_buf: &mut [f64],
    tally: &mut Tally,
    at: &str,
) {
    tally.compared += 1;
    match (r, d) {
        (Ok(x), Ok(y)) => {
            tally.both_hit += 1;
            assert!(
                (x.rho - y.rho).abs() <= TOL,
                "{at}: ρ {} vs {}",
                x.rho,
                y.rho
            );
            if x.g != y.g {
                // Allowed only as a near-tie: the direct ρ at the running
                // choice must be within the tolerance of the direct maximum.
                direct.rho_grid(g, rho_buf);
                assert!(
                    (rho_buf[x.g] - y.rho).abs() <= TOL,
                    "{at}: grid {} vs {} (ρ {} vs {})",
                    x.g,
                    y.g,
                    rho_buf[x.g],
                    y.rho
                );
                tally.near_ties += 1;
            }
        }
        (Err(x), Err(y)) if x == y => {}
        (a, b) => {
            // A different verdict is allowed only when the best ρ sits within
            // the tolerance of ρ_min, or the best point ties with an edge point.
            direct.rho_grid(g, rho_buf);
            let best = rho_buf
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .fold(f64::NEG_INFINITY, f64::max);
            let best_inner = (0..g.len())
                .filter(|&i| !g.is_edge(i) && rho_buf[i].is_finite())
                .map(|i| rho_buf[i])
                .fold(f64::NEG_INFINITY, f64::max);
            let threshold_tie = (best - RHO_MIN).abs() <= TOL;
            let edge_tie = (best - best_inner).abs() <= TOL;
            assert!(
                threshold_tie || edge_tie,
                "{at}: running {a:?} vs direct {b:?}, best ρ {best}, best inner {best_inner}"
            );
            tally.threshold_ties += 1;
        }
    }
}

#[test]
fn running_equals_direct_on_ten_minutes_at_1khz() {
    let fe = 1000.0;
    let g = Grid::new(&GridSpec::from_config(&EstimatorConfig::default()), fe).unwrap();
    let mut fe_ = FrontEnd::new(fe);
    let mut run: Vec<RunningXcorr> = (0..N_LMS)
        .map(|_| {
            let mut r = RunningXcorr::new(g.history, g.len());
            r.configure(&g);
            r
        })
        .collect();
    let mut dir: Vec<DirectXcorr> = (0..N_LMS).map(|_| DirectXcorr::new(g.history)).collect();
    let mut retina = Retina::new(Kind::Natural, 11);
    let mut rho_r = vec![0.0; g.len()];
    let mut rho_d = vec![0.0; g.len()];
    let mut tally = Tally::default();
    let mut hits_running = 0u64;
    let n = 600 * 1000;
    for i in 0..n {
        let t = i as f64 / fe;
        // Light changes the contrast slowly (the pixels' adaptation is in the simulator, not here).
        retina.contrast = 0.15 + 0.1 * (t / 30.0).sin().abs();
        let q = fe_.step(&retina.step(i, of_profile(t), 1.0 / fe).px);
        let check = i % 211 == 0;
        for l in 0..N_LMS {
            let (a, b) = lms_pixels(l);
            run[l].push(q[a], q[b]);
            dir[l].push(q[a], q[b]);
            let r = run[l].evaluate(&g, RHO_MIN);
            hits_running += r.is_ok() as u64;
            if check {
                let d = dir[l].evaluate(&g, RHO_MIN);
                compare(
                    &g,
                    r,
                    d,
                    &mut dir[l],
                    &mut rho_d,
                    &mut tally,
                    &format!("sample {i} LMS {l}"),
                );
            }
        }
        // Every 20 s: every grid point's ρ, on one LMS.
        if i % 20_000 == 19_999 {
            let l = (i / 20_000) as usize % N_LMS;
            run[l].rho_grid(&mut rho_r);
            dir[l].rho_grid(&g, &mut rho_d);
            for k in 0..g.len() {
                let (x, y) = (rho_r[k], rho_d[k]);
                assert!(
                    x.is_nan() && y.is_nan() || (x - y).abs() <= TOL,
                    "sample {i} LMS {l} grid {k}: {x} vs {y}"
                );
            }
        }
    }
    println!("{tally:?}, running hits {hits_running}");
    assert!(run.iter().all(RunningXcorr::sums_are_exact));
    // The comparison must have covered many real outputs.
    assert!(tally.both_hit > 10_000, "{tally:?}");
    assert!(hits_running > 3_000_000, "{hits_running}");
    assert!(
        tally.near_ties + tally.threshold_ties < tally.compared / 100,
        "{tally:?}"
    );
}

#[test]
fn no_drift_after_one_hour_at_1khz() {
    let fe = 1000.0;
    let g = Grid::new(&GridSpec::from_config(&EstimatorConfig::default()), fe).unwrap();
    let mut fe_ = FrontEnd::new(fe);
    // One LMS per row.
    let lms = [0usize, 7];
    let mut run: Vec<RunningXcorr> = lms
        .iter()
        .map(|_| {
            let mut r = RunningXcorr::new(g.history, g.len());
            r.configure(&g);
            r
        })
        .collect();
    // The same sums in i64 (`XcorrConfig::integer_sums`).
    let mut runi: Vec<RunningXcorr<i64>> = lms
        .iter()
        .map(|_| {
            let mut r = RunningXcorr::new(g.history, g.len());
            r.configure(&g);
            r
        })
        .collect();
    let mut dir: Vec<DirectXcorr> = lms.iter().map(|_| DirectXcorr::new(g.history)).collect();
    let mut retina = Retina::new(Kind::Natural, 5);
    let mut int_hits = 0;
    let mut rho_d = vec![0.0; g.len()];
    let mut tally = Tally::default();
    let n: i64 = 3600 * 1000 + 2000;
    for i in 0..n {
        let t = i as f64 / fe;
        let q = fe_.step(&retina.step(i, of_profile(t), 1.0 / fe).px);
        let last = i >= n - 2000;
        for (j, &l) in lms.iter().enumerate() {
            let (a, b) = lms_pixels(l);
            run[j].push(q[a], q[b]);
            runi[j].push(q[a], q[b]);
            dir[j].push(q[a], q[b]);
            if last && i % 5 == 0 {
                let r = run[j].evaluate(&g, RHO_MIN);
                match (r, runi[j].evaluate(&g, RHO_MIN)) {
                    (Ok(x), Ok(y)) => {
                        assert_eq!(x.g, y.g, "sample {i} LMS {l}");
                        assert!((x.rho - y.rho).abs() < 1e-12, "sample {i} LMS {l}");
                        int_hits += 1;
                    }
                    (x, y) => assert_eq!(x, y, "sample {i} LMS {l}"),
                }
                let d = dir[j].evaluate(&g, RHO_MIN);
                compare(
                    &g,
                    r,
                    d,
                    &mut dir[j],
                    &mut rho_d,
                    &mut tally,
                    &format!("sample {i} LMS {l}"),
                );
            }
        }
        if i % 600_000 == 599_999 {
            for r in &run {
                assert!(r.sums_are_exact(), "sums drifted by sample {i}");
            }
            for r in &runi {
                assert!(r.sums_are_exact(), "i64 sums drifted by sample {i}");
            }
        }
    }
    assert!(run.iter().all(RunningXcorr::sums_are_exact));
    assert!(runi.iter().all(RunningXcorr::sums_are_exact));
    println!("{tally:?}, i64 hits {int_hits}");
    assert!(tally.both_hit > 50, "{tally:?}");
    assert!(int_hits > 50, "{int_hits}");
}
