//! The diagonal LMSs (`--lms hex`, `two-axis.md`) with a known answer: a 2-D texture (a sum of
//! plane waves in random directions, 1/f amplitudes, blurred by the pixels' 3° Gaussian) moving
//! along one of the lattice's directions is read by the LMSs of that direction at the speed of
//! the motion with its sign (`hex-lms.md`'s delay law on the axis); off the axis the others
//! answer too, and only their sign is asserted. Independent of the hil simulator.

mod common;

use common::{Rng, median};
use totflow_core::retina::{LmsSet, N_LMS, N_PIXELS, lms_direction, pixel_x_deg};
use totflow_core::{Estimator, EstimatorConfig, MethodKind, Sample, TimeUs};

const DPHI: f64 = 4.3;

/// Plane waves `(kx, ky, amplitude, phase)`, cycles per degree, already blurred.
fn texture(seed: u64) -> Vec<(f64, f64, f64, f64)> {
    let sigma = 3.0 / 2.3548;
    let mut rng = Rng::new(seed);
    (0..400)
        .map(|_| {
            // Spatial frequencies from 1/80 to 1/5 cycles per degree, log-uniform.
            let f = (1.0f64 / 80.0) * (16.0f64).powf(rng.uniform());
            let th = 2.0 * std::f64::consts::PI * rng.uniform();
            let k = 2.0 * std::f64::consts::PI * f;
            let blur = (-0.5 * k * k * sigma * sigma).exp();
            (
                f * th.cos(),
                f * th.sin(),
                blur / f.sqrt(),
                2.0 * std::f64::consts::PI * rng.uniform(),
            )
        })
        .collect()
}

/// Pixel `k`'s viewing direction in the retina frame, degrees (row B towards −y).
fn pixel(k: usize) -> (f64, f64) {
    let y = if k < 6 {
        0.0
    } else {
        -DPHI * 3f64.sqrt() / 2.0
    };
    (pixel_x_deg(k, DPHI), y)
}

/// Per direction, the median of the cross-correlation readings (°/s) of 4 s of the texture
/// moving at `speed` °/s in direction `deg` (retina frame), and how many there were.
fn readings(deg: f64, speed: f64, lms: LmsSet) -> [(f64, usize); 3] {
    let waves = texture(7);
    let raw = |x: f64, y: f64| {
        waves
            .iter()
            .map(|&(kx, ky, a, ph)| a * (2.0 * std::f64::consts::PI * (kx * x + ky * y) + ph).sin())
            .sum::<f64>()
    };
    let scale = 0.25 / (waves.iter().map(|w| w.2 * w.2).sum::<f64>() * 0.5).sqrt();
    let cfg = EstimatorConfig {
        lms,
        fe_hz: Some(1000.0),
        ..EstimatorConfig::default()
    };
    let mut est = Estimator::new(cfg).unwrap();
    let (vx, vy) = (
        speed * deg.to_radians().cos(),
        speed * deg.to_radians().sin(),
    );
    let mut got: [Vec<f64>; 3] = Default::default();
    for i in 0..4000 {
        let t = i as f64 * 1e-3;
        let mut px = [0f32; N_PIXELS];
        for (k, p) in px.iter_mut().enumerate() {
            // The texture moves by v: the pixel at x sees what was at x − v·t.
            let (x, y) = pixel(k);
            *p = (0.5 + scale * raw(x - vx * t, y - vy * t)).clamp(0.0, 1.0) as f32;
        }
        est.handle_sample(&Sample {
            t: TimeUs(i * 1000),
            px,
        });
        while let Some(m) = est.poll_measurement() {
            assert!(usize::from(m.lms) < lms.count());
            if m.method == MethodKind::Xcorr && i >= 1000 {
                got[lms_direction(usize::from(m.lms))].push(f64::from(m.of_dps));
            }
        }
    }
    got.map(|mut v| {
        let n = v.len();
        (if n > 0 { median(&mut v) } else { f64::NAN }, n)
    })
}

#[test]
fn each_direction_reads_the_motion_along_it_with_its_sign() {
    // Along the 60° pairs (L16..L20), both ways: they read ±100 °/s. 60° off the motion the
    // others answer too, but not under the law (it says ±200 °/s): measured, the rows read
    // +120 / −125 °/s (median of 1397 / 1073 readings), the 120° pairs +185 / −80 — what
    // passes ρ > 0.99 that far off is locally one-dimensional structure, the reason for the
    // rig's off-axis gate (`RigConfig::off_axis_max_deg`). Only their sign is asserted.
    for (deg, sign) in [(60.0, 1.0), (240.0, -1.0)] {
        let r = readings(deg, 100.0, LmsSet::Hex);
        let (diag, n) = r[2];
        assert!(n > 100, "{deg}°: {n} readings of the 60° pairs");
        assert!(
            (diag - sign * 100.0).abs() < 8.0,
            "{deg}°: the 60° pairs read {diag:.1} °/s"
        );
        assert!(r[0].0 * sign > 0.0, "{deg}°: the rows' sign {r:?}");
    }
    // Along the 120° pairs (L10..L15).
    let r = readings(120.0, 100.0, LmsSet::Hex);
    assert!(r[1].1 > 100 && (r[1].0 - 100.0).abs() < 8.0, "{r:?}");
    // Along the rows: the rows read it.
    let r = readings(0.0, 100.0, LmsSet::Hex);
    assert!(r[0].1 > 100 && (r[0].0 - 100.0).abs() < 8.0, "{r:?}");
    // The rows-only estimator emits no diagonal index.
    let r = readings(60.0, 100.0, LmsSet::Rows);
    assert!(r[0].1 > 0 && r[1].1 == 0 && r[2].1 == 0, "{r:?}");
    assert_eq!(LmsSet::Rows.count(), N_LMS);
}
