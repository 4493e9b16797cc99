//! Physics of the simulated retina: adaptation, geometry of the time of travel, truth, noise,
//! determinism. Every expected value is computed here from the model's stated parameters.

use totflow_hil::lighting::Lighting;
use totflow_hil::motion::{Motion, OfProfile, OfSegment, OfShape};
use totflow_hil::optics::{OpticsConfig, View};
use totflow_hil::replay::ReplayWriter;
use totflow_hil::scenario::{SCENARIOS, Scenario, SimOptions};
use totflow_hil::scene::{NaturalConfig, SceneKind, Surface};
use totflow_hil::sim::{SimConfig, SimSample, Simulator, World};

mod common;
use common::{band_pass, best_lag, mean, std};

fn constant_world(of_dps: f64, irradiance_w_cm2: f64, duration_s: f64) -> World {
    World {
        motion: Motion::Pattern(
            OfProfile::new(vec![OfSegment {
                duration_s,
                distance_m: 0.4,
                shape: OfShape::Hold { of_dps },
            }])
            .unwrap(),
        ),
        lighting: Lighting::constant(irradiance_w_cm2),
        scene: SceneKind::Natural,
        natural: NaturalConfig::default(),
        texture_width_m: 1.0,
    }
}

fn run(world: World, cfg: SimConfig) -> Vec<SimSample> {
    Simulator::new(world, cfg).unwrap().collect()
}

fn pixel(samples: &[SimSample], k: usize) -> Vec<f64> {
    samples.iter().map(|s| f64::from(s.sample.px[k])).collect()
}

#[test]
fn time_of_travel_between_adjacent_pixels_is_delta_phi_over_of() {
    let fe = 1000.0;
    let optics = OpticsConfig::default();
    for of_dps in [100.0, 250.0, -100.0] {
        let samples = run(
            constant_world(of_dps, 7e-4, 8.0),
            SimConfig::new(fe, 11, 8.0),
        );
        // Skip the first second: the band-pass settles.
        let filtered: Vec<Vec<f64>> = (0..12)
            .map(|k| band_pass(&pixel(&samples, k), fe))
            .collect();
        let px = |k: usize| filtered[k][1000..].to_vec();
        // Δφ / |OF|: 43 ms at 100 °/s, 17.2 ms at 250 °/s.
        let expected_ms = optics.inter_pixel_deg / of_dps.abs() * 1000.0;
        let mut lags = Vec::new();
        for k in [0usize, 2, 4, 6, 9] {
            // Positive OF: the lower-index pixel leads; negative: the higher-index one.
            let (lead, lag) = if of_dps > 0.0 { (k, k + 1) } else { (k + 1, k) };
            let (l, rho) = best_lag(&px(lead), &px(lag), 200);
            assert!(
                (l - expected_ms).abs() <= 2.0,
                "OF {of_dps}: p{lead} → p{lag} peaks at {l:.1} ms, expected {expected_ms:.1} ms"
            );
            assert!(rho > 0.9, "OF {of_dps}: peak ρ {rho}");
            // The other order correlates worse at every delay that the true order would allow.
            let (_, rho_wrong) = best_lag(&px(lag), &px(lead), (expected_ms / 4.0) as usize);
            assert!(
                rho_wrong < rho - 0.05,
                "wrong direction ρ {rho_wrong} vs {rho}"
            );
            lags.push(l);
        }
        let m = mean(&lags);
        assert!(
            (m - expected_ms).abs() <= 0.6,
            "OF {of_dps}: mean delay {m:.2} ms over 5 pairs, expected {expected_ms:.2} ms ({lags:?})"
        );
    }
}

/// A scene that varies along one axis only, to look at the geometry without texture statistics.
struct OneAxis {
    along_x: bool,
}

impl Surface for OneAxis {
    fn reflectance(&self, x_m: f64, y_m: f64, _resolution_m: f64) -> f64 {
        let u = if self.along_x { x_m } else { y_m };
        // A few incommensurate sinusoids (period 1 m along x, where it must be periodic).
        let w = 2.0 * std::f64::consts::PI * u;
        0.5 + 0.15 * (3.0 * w).sin() + 0.1 * (7.0 * w + 1.0).sin() + 0.05 * (19.0 * w + 2.0).sin()
    }
    fn period_x_m(&self) -> f64 {
        1.0
    }
}

#[test]
fn row_b_is_half_a_pixel_along_and_dphi_sqrt3_over_2_below_row_a() {
    let optics = OpticsConfig::default();
    let d = 0.4;
    let dphi = optics.inter_pixel_deg;
    // Along x: with a y-invariant scene, p_{k+6}(s) = p_k(s − Δφ/2) and p_{k+1}(s) = p_k(s − Δφ).
    let view = View::build(&OneAxis { along_x: true }, d, &optics);
    let (mut a, mut b) = ([0.0; 12], [0.0; 12]);
    for i in 0..200 {
        let s = i as f64 * 0.37;
        view.reflectances(s, &mut a);
        view.reflectances(s - dphi / 2.0, &mut b);
        for k in 0..5 {
            assert!((a[k + 6] - b[k]).abs() < 1e-4, "s {s}: p{} vs p{k}", k + 6);
        }
        view.reflectances(s - dphi, &mut b);
        for k in 0..5 {
            assert!((a[k + 1] - b[k]).abs() < 1e-4 && (a[k + 7] - b[k + 6]).abs() < 1e-4);
        }
    }
    // Across: with an x-invariant scene, row A sees the profile at y = 0 and row B at y = −Δφ·√3/2.
    let view = View::build(&OneAxis { along_x: false }, d, &optics);
    view.reflectances(0.0, &mut a);
    let sigma = optics.sigma_deg();
    let blurred_at = |y_deg: f64| {
        // Gaussian-weighted average across y, computed here independently (fine trapezoid rule).
        let (mut num, mut den) = (0.0, 0.0);
        for j in -4000..=4000 {
            let v = j as f64 * 0.001 * sigma;
            let w = (-0.5 * (v / sigma).powi(2)).exp();
            let y_m = (y_deg + v).to_radians() * d;
            num += w * OneAxis { along_x: false }.reflectance(0.0, y_m, 0.0);
            den += w;
        }
        num / den
    };
    let (ya, yb) = (blurred_at(0.0), blurred_at(-dphi * 3f64.sqrt() / 2.0));
    assert!(
        (ya - yb).abs() > 0.02,
        "the test scene must tell the rows apart"
    );
    for k in 0..6 {
        assert!((a[k] - ya).abs() < 2e-3, "p{k}: {} vs {ya}", a[k]);
        assert!(
            (a[k + 6] - yb).abs() < 2e-3,
            "p{}: {} vs {yb}",
            k + 6,
            a[k + 6]
        );
    }
}

#[test]
fn contrast_is_light_independent_from_1e5_to_1e1_and_outputs_do_not_saturate() {
    let mut stds = Vec::new();
    for e in [1e-5, 1e-4, 1e-3, 1e-2, 1e-1] {
        let samples = run(
            constant_world(100.0, e, 3.0),
            SimConfig::new(1000.0, 5, 3.0),
        );
        let s = &samples[1000..];
        let all: Vec<f64> = (0..12).flat_map(|k| pixel(s, k)).collect();
        assert!(all.iter().all(|v| (0.0..=1.0).contains(v)));
        let clipped = samples
            .iter()
            .flat_map(|s| s.codes)
            .filter(|&c| c == 0 || c == 1023)
            .count();
        assert_eq!(clipped, 0, "E = {e}: {clipped} clipped codes");
        let m = mean(&all);
        assert!((0.3..0.7).contains(&m), "E = {e}: mean output {m}");
        stds.push((
            e,
            mean(&(0..12).map(|k| std(&pixel(s, k))).collect::<Vec<_>>()),
        ));
    }
    let top = stds.last().unwrap().1;
    for &(e, sd) in &stds {
        // The dark current (1e-6 equivalent) costs ≈ 1e-6 / (0.4 E + 1e-6) of the contrast: 20 % at 1e-5.
        let dark_loss = 1e-6 / (0.4 * e + 1e-6);
        let expected = top * (1.0 - dark_loss);
        assert!(
            (sd / expected - 1.0).abs() < 0.12,
            "E = {e}: contrast {sd:.4} vs {expected:.4} (at 1e-1: {top:.4})"
        );
    }
    assert!(
        stds[0].1 > 0.7 * top,
        "contrast at 1e-5 {:.4} vs {top:.4}",
        stds[0].1
    );
}

#[test]
fn three_decade_steps_recover_within_a_few_tau() {
    let scenario = Scenario::by_name("light-step").unwrap();
    let world = scenario.world().unwrap();
    let cfg = scenario.config(
        &world,
        &SimOptions {
            seed: 3,
            ..SimOptions::default()
        },
    );
    let stepped: Vec<SimSample> = run(world.clone(), cfg.clone());
    let tau = cfg.pixel.tau_s;
    // Steps are where two keyframes share a time and the level changes.
    let steps: Vec<(f64, f64, f64)> = world
        .lighting
        .keyframes
        .windows(2)
        .filter(|w| w[0].0 == w[1].0 && w[0].1 != w[1].1)
        .map(|w| (w[0].0, w[0].1, w[1].1))
        .collect();
    assert!(steps.len() >= 4);
    let mut seen_big = false;
    for (t, before, after) in steps {
        let decades = (after / before).log10();
        // Reference: the same world (same texture, same motion, same noise) always at the new level.
        let mut constant = world.clone();
        constant.lighting = Lighting::constant(after);
        let reference = run(constant, cfg.clone());
        // Mean |difference| of the 12 outputs over a window.
        let diff = |t0: f64, t1: f64| {
            let d: Vec<f64> = stepped
                .iter()
                .zip(&reference)
                .filter(|(s, _)| s.sample.t.as_secs_f64() >= t0 && s.sample.t.as_secs_f64() < t1)
                .flat_map(|(s, r)| {
                    (0..12).map(move |k| f64::from((s.sample.px[k] - r.sample.px[k]).abs()))
                })
                .collect();
            mean(&d)
        };
        let just_after = diff(t + 0.005, t + 0.1);
        let late = diff(t + 4.0 * tau, t + 2.95);
        // The step is visible at first (the outputs are driven towards 1 or 0) …
        assert!(
            just_after > 0.25,
            "step at {t} s ({decades:+.1} decades): only {just_after:.3} off just after"
        );
        // … and absorbed after a few τ: the outputs are those of a sensor adapted to the new level.
        assert!(
            late < 0.04,
            "step at {t} s ({decades:+.1} decades): still {late:.3} off after 4 τ"
        );
        // And every output stayed inside [0, 1] without clipping at the ADC's ends for long.
        seen_big |= decades.abs() >= 2.99;
    }
    assert!(seen_big, "the scenario has no ±3-decade step");
    assert!(stepped.iter().all(|s| s.sample.is_valid()));
}

#[test]
fn truth_displacement_is_the_integral_of_of() {
    // Eq. 2 has a closed-form integral: s(t) = 180/π (B t − A sin(2πft)/(2πf)) with
    // A = (Vmax − Vmin)/2d, B = (Vmax + Vmin)/2d (the cosine term starts at its minimum).
    let samples: Vec<SimSample> = Scenario::by_name("paper-sine")
        .unwrap()
        .simulator(&SimOptions {
            duration_s: Some(10.0),
            ..SimOptions::default()
        })
        .unwrap()
        .collect();
    let (a, b, f) = ((1.22 - 0.18) / 0.8, (1.22 + 0.18) / 0.8, 0.2);
    for s in samples.iter().step_by(97) {
        let t = s.truth.t_s;
        let exact = (b * t
            - a * (2.0 * std::f64::consts::PI * f * t).sin() / (2.0 * std::f64::consts::PI * f))
            .to_degrees();
        assert!(
            (s.truth.displacement_deg - exact).abs() < 1e-3,
            "t = {t}: {} vs {exact}",
            s.truth.displacement_deg
        );
    }
    // Flight: displacement = trapezoidal sum of the per-sample OF, and OF = −(v/h + q).
    let flight: Vec<SimSample> = Scenario::by_name("paper-flight")
        .unwrap()
        .simulator(&SimOptions::default())
        .unwrap()
        .collect();
    let mut s_sum = 0.0;
    for w in flight.windows(2) {
        s_sum += 0.5 * (w[0].truth.of_dps + w[1].truth.of_dps) * (w[1].truth.t_s - w[0].truth.t_s);
        let tr = &w[1].truth;
        let fl = tr.flight.unwrap();
        let of = -(fl.speed_m_s / fl.height_m + fl.pitch_rate_dps.to_radians()).to_degrees();
        assert!((tr.of_dps - of).abs() < 1e-9);
    }
    let last = flight.last().unwrap().truth.displacement_deg;
    assert!((s_sum - last).abs() < 0.05, "∑ {s_sum} vs {last}");
    // The flight goes forward: most of the way the image moves towards −x.
    assert!(last < -1000.0, "flight displacement {last}");
    let peak = flight.iter().map(|s| s.truth.of_dps).fold(0.0f64, f64::min);
    assert!((-260.0..-200.0).contains(&peak), "peak OF {peak}");
}

#[test]
fn low_light_has_a_much_worse_signal_to_noise_ratio() {
    let snr = |e: f64| {
        let noisy = run(
            constant_world(100.0, e, 3.0),
            SimConfig::new(1000.0, 9, 3.0),
        );
        let mut cfg = SimConfig::new(1000.0, 9, 3.0);
        cfg.pixel.shot_quantum_w_cm2 = 0.0;
        cfg.pixel.adc_noise_lsb = 0.0;
        let clean = run(constant_world(100.0, e, 3.0), cfg);
        let (mut sig, mut noise) = (0.0, 0.0);
        for k in 0..12 {
            let c = pixel(&clean[1000..], k);
            let n: Vec<f64> = pixel(&noisy[1000..], k)
                .iter()
                .zip(&c)
                .map(|(a, b)| a - b)
                .collect();
            sig += std(&c);
            noise += std(&n);
        }
        sig / noise
    };
    let (dim, mid, lab) = (snr(6e-7), snr(7e-6), snr(7e-4));
    eprintln!("per-sample SNR: {dim:.2} at 6e-7 W/cm², {mid:.2} at 7e-6, {lab:.1} at 7e-4");
    assert!(
        dim < mid && mid < lab,
        "SNR must grow with light: {dim} {mid} {lab}"
    );
    assert!(lab > 10.0, "SNR at 7e-4: {lab}");
    assert!(dim < 1.5, "SNR at 6e-7: {dim}");
    assert!(lab / dim > 10.0, "SNR 7e-4 {lab} vs 6e-7 {dim}");
}

fn replay_bytes(name: &str, seed: u64, duration_s: f64) -> Vec<u8> {
    let sim = Scenario::by_name(name)
        .unwrap()
        .simulator(&SimOptions {
            seed,
            duration_s: Some(duration_s),
            ..SimOptions::default()
        })
        .unwrap();
    let mut w = ReplayWriter::new(Vec::new(), &[format!("{name} seed {seed}")], &[]).unwrap();
    for s in sim {
        w.write(&s.sample, &[]).unwrap();
    }
    w.finish().unwrap()
}

#[test]
fn same_seed_gives_identical_bytes_and_another_seed_does_not() {
    let a = replay_bytes("paper-flight", 7, 2.0);
    let b = replay_bytes("paper-flight", 7, 2.0);
    let c = replay_bytes("paper-flight", 8, 2.0);
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert!(a.len() > 2000 * 13 * 8);
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// "Identical on any machine": the bytes are pinned. The simulator uses only integer random numbers,
/// the pure-Rust `libm` and Rust's own float formatting, so this hash must not depend on the platform.
/// If you changed the model or a default on purpose, update the pins (and say so in the commit).
/// (Re-pinned when replay rows moved to the core's codec, which writes values in their shortest
/// exact form instead of 6 decimals; the samples were checked unchanged: the old 6-decimal
/// formatting of the new samples still gave the old pins 0x229c…92f5 / 0x9719…8602.)
#[test]
fn output_bytes_are_pinned_across_machines() {
    let flight = fnv1a(&replay_bytes("paper-flight", 1, 0.5));
    let sine = fnv1a(&replay_bytes("paper-sine", 1, 0.5));
    assert_eq!(
        (flight, sine),
        (0xa6e5_48c8_d4d1_68fe, 0x294e_0b1c_12c0_5c0a),
        "pinned replay hashes changed: {flight:#x}, {sine:#x}"
    );
}

#[test]
fn every_scenario_runs_at_every_paper_rate() {
    for sc in SCENARIOS {
        for fe in [1000.0, 500.0, 250.0, 100.0] {
            let samples: Vec<SimSample> = sc
                .simulator(&SimOptions {
                    fe_hz: Some(fe),
                    duration_s: Some(1.0),
                    ..SimOptions::default()
                })
                .unwrap()
                .collect();
            assert_eq!(samples.len(), fe as usize, "{} at {fe} Hz", sc.name);
            for w in samples.windows(2) {
                assert!(
                    (w[1].sample.t.as_secs_f64() - w[0].sample.t.as_secs_f64() - 1.0 / fe).abs()
                        < 1e-9
                );
            }
            assert!(samples.iter().all(|s| s.sample.is_valid()));
        }
        assert!(!sc.description.is_empty() && sc.default_fe_hz >= 100);
    }
    // Down-sampling keeps the truth: the 250 Hz run samples the same OF as every 4th 1 kHz sample.
    let at = |fe: f64| -> Vec<f64> {
        Scenario::by_name("accel")
            .unwrap()
            .simulator(&SimOptions {
                fe_hz: Some(fe),
                ..SimOptions::default()
            })
            .unwrap()
            .map(|s| s.truth.of_dps)
            .collect()
    };
    let (fast, slow) = (at(1000.0), at(250.0));
    for (i, of) in slow.iter().enumerate() {
        assert!((fast[4 * i] - of).abs() < 1e-9);
    }
    // `accel` really exceeds the paper's 260 °/s².
    let max_acc = fast
        .windows(2)
        .map(|w| ((w[1] - w[0]) * 1000.0).abs())
        .fold(0.0, f64::max);
    assert!(max_acc > 260.0, "max OF acceleration {max_acc}");
}

#[test]
fn reverse_changes_sign_and_unknown_names_are_errors() {
    let of: Vec<f64> = Scenario::by_name("reverse")
        .unwrap()
        .simulator(&SimOptions::default())
        .unwrap()
        .map(|s| s.truth.of_dps)
        .collect();
    assert!(of.iter().any(|&o| o > 100.0) && of.iter().any(|&o| o < -100.0));
    assert!(Scenario::by_name("nope").is_err());
}

#[test]
fn faults_jitter_drops_and_glitches() {
    let mut opts = SimOptions {
        duration_s: Some(2.0),
        ..SimOptions::default()
    };
    opts.faults.jitter_s = 30e-6;
    opts.faults.drop_rate = 0.05;
    opts.faults.glitch_rate = 0.02;
    let samples: Vec<SimSample> = Scenario::by_name("reverse")
        .unwrap()
        .simulator(&opts)
        .unwrap()
        .collect();
    let n = samples.len();
    // 1000 instants at 500 Hz, 5 % dropped.
    assert!((900..990).contains(&n), "{n} samples");
    let glitched = samples.iter().filter(|s| !s.sample.is_valid()).count();
    assert!((5..45).contains(&glitched), "{glitched} glitched");
    let mut jitter = Vec::new();
    for w in samples.windows(2) {
        assert!(w[1].sample.t.as_secs_f64() > w[0].sample.t.as_secs_f64());
    }
    for s in &samples {
        let nominal = (s.sample.t.as_secs_f64() * 500.0).round() / 500.0;
        jitter.push(s.sample.t.as_secs_f64() - nominal);
    }
    let sd = std(&jitter);
    assert!((20e-6..40e-6).contains(&sd), "jitter sd {sd}");
    // Glitched codes are above full scale, so the board's frames carry them faithfully.
    for s in samples.iter().filter(|s| !s.sample.is_valid()) {
        assert!(s.codes.iter().any(|&c| c > 1023));
    }
}

#[test]
fn textures_scenes_all_give_usable_contrast() {
    for scene in [
        SceneKind::Natural,
        SceneKind::Grass,
        SceneKind::Gravel,
        SceneKind::Brick,
    ] {
        let mut w = constant_world(100.0, 1e-3, 2.0);
        w.scene = scene;
        let samples = run(w, SimConfig::new(500.0, 2, 2.0));
        let c = mean(
            &(0..12)
                .map(|k| std(&pixel(&samples, k)))
                .collect::<Vec<_>>(),
        );
        assert!(c > 0.01, "{scene:?}: contrast {c}");
    }
}

/// The light-change gate (`EstimatorConfig::light_gate_ratio`): through the estimator, the
/// `light-step` scenario's ±2–3-decade steps at a constant 100 °/s give wrong time-of-travel
/// measurements (> 30 % off) without it and hardly any with it, and measurements come back
/// within 0.5 s of every step, with the gate alone and with every default.
#[test]
fn light_steps_give_no_wrong_time_of_travel_with_the_light_gate() {
    use totflow_core::{Estimator, EstimatorConfig};
    let scenario = Scenario::by_name("light-step").unwrap();
    let world = scenario.world().unwrap();
    let cfg = scenario.config(&world, &SimOptions::default());
    let samples: Vec<SimSample> = run(world.clone(), cfg);
    let steps: Vec<f64> = world
        .lighting
        .keyframes
        .windows(2)
        .filter(|w| w[0].0 == w[1].0 && w[0].1 != w[1].1)
        .map(|w| w[0].0)
        .collect();
    assert!(steps.len() >= 4, "{steps:?}");
    // `peaks`: the cross-correlation's peak tests (ambiguity, peak contrast) on or off;
    // `common_mode`: the common-mode rejection as by default (the zero-delay test) or off.
    let measure = |ratio: f64, common_mode: bool, peaks: bool| {
        let d = EstimatorConfig::default();
        let mut est = Estimator::new(EstimatorConfig {
            light_gate_ratio: ratio,
            // The gate's instant-step test goes with it.
            light_step_decades: if ratio > 0.0 {
                d.light_step_decades
            } else {
                0.0
            },
            common_mode_ratio: if common_mode {
                d.common_mode_ratio
            } else {
                0.0
            },
            flicker_ratio: if common_mode { d.flicker_ratio } else { 0.0 },
            xcorr: totflow_core::XcorrConfig {
                reject_ambiguous: peaks && d.xcorr.reject_ambiguous,
                min_peak_contrast: if peaks {
                    d.xcorr.min_peak_contrast
                } else {
                    0.0
                },
                ..d.xcorr
            },
            ..d
        })
        .unwrap();
        let (mut n, mut wrong) = (0usize, 0usize);
        // Per step, the times (after it) of the measurements in the 2 s that follow.
        let mut after: Vec<Vec<f64>> = vec![Vec::new(); steps.len()];
        for s in &samples {
            est.handle_sample(&s.sample);
            while let Some(m) = est.poll_measurement() {
                let t = m.t.0 as f64 * 1e-6;
                n += 1;
                if (f64::from(m.of_dps) / s.truth.of_dps - 1.0).abs() > 0.3 {
                    wrong += 1;
                }
                for (i, &ts) in steps.iter().enumerate() {
                    if t > ts && t - ts < 2.0 {
                        after[i].push(t - ts);
                    }
                }
            }
        }
        // When measurements come back: the end of the first gap of ≥ 0.1 s that opens within
        // 0.3 s of the step (the windows that ended before the gate fired come first), or the
        // first measurement when there is no such gap.
        let back: Vec<f64> = after
            .iter()
            .map(|ts| {
                let mut ts = ts.clone();
                ts.sort_by(f64::total_cmp);
                ts.windows(2)
                    .find(|w| w[0] < 0.3 && w[1] - w[0] >= 0.1)
                    .map(|w| w[1])
                    .or(ts.first().copied())
                    .unwrap_or(f64::INFINITY)
            })
            .collect();
        (n, wrong, back, est.stats())
    };
    // Without any of them, the gate alone (common-mode rejection and the peak tests off), the
    // peak tests alone, then everything as by default.
    let d = EstimatorConfig::default();
    let (n_off, wrong_off, _, _) = measure(0.0, false, false);
    let (n_on, wrong_on, first_after, stats) = measure(d.light_gate_ratio, false, false);
    let (n_peaks, wrong_peaks, first_peaks, _) = measure(0.0, false, true);
    let (n_def, wrong_def, first_def, _) = measure(d.light_gate_ratio, true, true);
    eprintln!(
        "wrong/n: off {wrong_off}/{n_off}, gate {wrong_on}/{n_on}, peaks {wrong_peaks}/{n_peaks}, defaults {wrong_def}/{n_def}; first after each step: gate {first_after:.3?}, peaks {first_peaks:.3?}, defaults {first_def:.3?} s"
    );
    assert!(n_off > 10_000 && n_on * 10 > n_off * 9, "{n_on} of {n_off}");
    assert!(
        stats.light_change_samples > 0 && stats.light_gated > 0,
        "{stats:?}"
    );
    // Measured: 163 of 141 255 (0.12 %) gated, 3 789 of 147 147 (2.6 %) without the gate.
    assert!(
        wrong_on * 200 <= n_on && wrong_on * 10 < wrong_off,
        "wrong: {wrong_on} of {n_on} gated, {wrong_off} of {n_off} without the gate"
    );
    // The peak tests alone catch most of them too: the adaptation's recovery after a step is
    // common to all pixels, a slow transient that two pixels follow at any small delay.
    // Measured: 326 of 142 166 (0.2 %).
    assert!(
        wrong_peaks * 200 <= n_peaks && wrong_peaks * 5 < wrong_off && n_peaks * 10 > n_off * 9,
        "wrong: {wrong_peaks} of {n_peaks} with the peak tests, {wrong_off} of {n_off} without"
    );
    // With the common-mode rejection and its zero-delay test too (the defaults): measured 90 of
    // 98 669 (0.09 %; 55 of 124 020 before the zero-delay test, which takes each pixel's share of
    // the adaptation's recovery out for ≈ 0.5 s after a step and costs those windows' pairs —
    // the messages' valid share is the same, 93.3 against 93.4 %, `check --scenario light-step`).
    assert!(
        n_def * 10 > n_off * 6 && wrong_def * 1000 <= 2 * n_def,
        "wrong: {wrong_def} of {n_def} with the defaults"
    );
    // Measured (the end of the gap each step opens): gate alone 0.22–0.37 s, peak tests alone
    // 0.18–0.32 s, the defaults 0.23–0.39 s (0.23–0.51 s with the noise gate `xcorr.min_std` at
    // 0.004 and without the gate's instant-step test: the texture's signal stayed under the
    // noise gate while the pixels' gain came back). The light issue asks for 0.5 s.
    for (ts, (d, dd)) in steps.iter().zip(first_after.iter().zip(&first_def)) {
        assert!(
            *d < 0.5 && *dd < 0.5,
            "no measurement within 0.5 s (gate alone / defaults) of the step at {ts} s ({d} s, {dd} s)"
        );
    }
}

/// A shadow's edge sweeping over the ground carries 5–10× the texture's band-passed energy while
/// it crosses a pair, and the pair's correlation then reads the edge's own motion, not the
/// ground's (`shadow-sweep`: shadows crossing the retina at −60, +30, +160 and +250 °/s while
/// the ground moves at +100). The energy-transient test drops those measurements; on the ground
/// alone (`constant`) it drops almost none.
#[test]
fn a_shadow_edge_sweeping_over_the_ground_is_not_read_as_its_own_motion() {
    use totflow_core::{Estimator, EstimatorConfig};
    let measure = |name: &str, max_energy_ratio: f64| {
        let scenario = Scenario::by_name(name).unwrap();
        let world = scenario.world().unwrap();
        let opts = SimOptions {
            seed: 2,
            ..SimOptions::default()
        };
        let cfg = scenario.config(&world, &opts);
        let mut est = Estimator::new(EstimatorConfig {
            max_energy_ratio,
            ..EstimatorConfig::default()
        })
        .unwrap();
        let (mut n, mut wrong, mut told) = (0usize, 0usize, 0usize);
        for s in Simulator::new(world, cfg).unwrap() {
            est.handle_sample(&s.sample);
            // The fusion is told of the transients (`Fusion::energy_transient`).
            told += usize::from(est.poll_energy_transient().is_some());
            while let Some(m) = est.poll_measurement() {
                n += 1;
                if (f64::from(m.of_dps) / s.truth.of_dps - 1.0).abs() > 0.3 {
                    wrong += 1;
                }
            }
        }
        (n, wrong, est.stats().energy_transient, told)
    };
    let on = EstimatorConfig::default().max_energy_ratio;
    assert_eq!(on, 3.5);
    let (n_off, wrong_off, none, told_none) = measure("shadow-sweep", 0.0);
    let (n_on, wrong_on, dropped, told) = measure("shadow-sweep", on);
    eprintln!(
        "shadow-sweep wrong/n: off {wrong_off}/{n_off}, on {wrong_on}/{n_on}, dropped {dropped}"
    );
    assert_eq!((none, told_none), (0, 0));
    // Told at least once per shadow edge (eight cross the retina), at most once per drop.
    assert!(
        (8..=dropped as usize).contains(&told),
        "told {told} of {dropped}"
    );
    // Measured: 1 171 of 177 246 with the test (1 415 dropped), 2 582 of 178 657 without.
    assert!(
        wrong_on * 2 < wrong_off && n_on * 100 > n_off * 90,
        "wrong: {wrong_on} of {n_on} with the test, {wrong_off} of {n_off} without"
    );
    let (n_c, _, dropped_c, _) = measure("constant", on);
    eprintln!(
        "constant: dropped {dropped_c} of {}",
        n_c as u64 + dropped_c
    );
    // Measured: none of 563 182.
    assert!(dropped_c * 1000 < n_c as u64, "{dropped_c} of {n_c}");
}

/// The shadow scenarios' physics: a shadow moving over the floor crosses the retina at its own
/// speed in the image (not the texture's), one standing still on the floor at the texture's,
/// and the vehicle's own shadow (standing still in the image) darkens only the half of the
/// retina it covers. Measured on row A against the same world without the shadows: the moment
/// each pixel's output has fallen by half the pass's largest fall, fitted against its position.
#[test]
fn shadows_cross_the_retina_at_their_own_speed_in_the_image() {
    let optics = OpticsConfig::default();
    let xs: Vec<f64> = (0..6).map(|k| optics.pixel_direction_deg(k).0).collect();
    let runs = |name: &str| {
        let scenario = Scenario::by_name(name).unwrap();
        let world = scenario.world().unwrap();
        let cfg = scenario.config(&world, &SimOptions::default());
        let mut lit = world.clone();
        lit.lighting.bands.clear();
        (run(world, cfg.clone()), run(lit, cfg))
    };
    // Image speed of the darkening front over row A in [t0, t1], °/s.
    let front_speed = |shaded: &[SimSample], lit: &[SimSample], t0: f64, t1: f64| {
        let window: Vec<(f64, Vec<f64>)> = shaded
            .iter()
            .zip(lit)
            .map(|(s, l)| (s.sample.t.as_secs_f64(), s, l))
            .filter(|(t, _, _)| (t0..t1).contains(t))
            .map(|(t, s, l)| {
                let fall = (0..6)
                    .map(|k| f64::from(l.sample.px[k] - s.sample.px[k]))
                    .collect();
                (t, fall)
            })
            .collect();
        let times: Vec<f64> = (0..6)
            .map(|k| {
                let top = window.iter().map(|(_, f)| f[k]).fold(0.0, f64::max);
                assert!(
                    top > 0.05,
                    "pixel {k} hardly darkened ({top}) in {t0}…{t1} s"
                );
                window.iter().find(|(_, f)| f[k] >= 0.5 * top).unwrap().0
            })
            .collect();
        // Least-squares slope of time against position: s/°, its inverse the speed.
        let (mx, mt) = (mean(&xs), mean(&times));
        let sxt: f64 = xs
            .iter()
            .zip(&times)
            .map(|(x, t)| (x - mx) * (t - mt))
            .sum();
        let sxx: f64 = xs.iter().map(|x| (x - mx) * (x - mx)).sum();
        sxx / sxt
    };
    let (shaded, lit) = runs("shadow-sweep");
    for (t_c, speed) in [(4.0, -60.0), (8.5, 30.0), (13.0, 160.0), (17.5, 250.0)] {
        // The leading edge enters within 40° of travel before the shadow is centred.
        let reach = 40.0 / f64::abs(speed);
        let v = front_speed(&shaded, &lit, t_c - reach, t_c + 0.05);
        assert!(
            (v / speed - 1.0).abs() < 0.15,
            "pass at {t_c} s: front at {v:.0} °/s, expected {speed}"
        );
    }
    let (shaded, lit) = runs("shadow-still");
    for t_c in [4.0, 8.0] {
        let v = front_speed(&shaded, &lit, t_c - 0.4, t_c + 0.15);
        assert!(
            (v / 100.0 - 1.0).abs() < 0.15,
            "floor shadow at {t_c} s: front at {v:.0} °/s, expected the texture's 100"
        );
    }
    // Own shadow, 12–17 s: the retina's upper half (above its centre) dark, the lower lit.
    let fall = |k: usize| {
        let d: Vec<f64> = shaded
            .iter()
            .zip(&lit)
            .filter(|(s, _)| (13.0..16.0).contains(&s.sample.t.as_secs_f64()))
            .map(|(s, l)| f64::from(l.sample.px[k] - s.sample.px[k]))
            .collect();
        mean(&d)
    };
    // (The lit half reads brighter, not darker: the pixels' shared adaptation follows the mean.)
    assert!(fall(5) > 0.1 && fall(0) < 0.02, "{} {}", fall(0), fall(5));
}

/// The slow method's unexplained-change test (`SlowConfig::max_unexplained_dps`): in
/// `shadow-still` (seed 2), while the vehicle's own shadow stands still over half the retina and
/// the floor moves at 100 °/s, the slow method reads a near-hover (< 30 °/s) that it calls valid —
/// the shadow's edge holds its fit near 0 — less often with the test than without it (measured:
/// 156 against 187 estimates of the 250 in the shadow: it takes the worst, not all). Before the
/// shadow the slow method reads no such near-hover with or without it.
#[test]
fn a_shadow_standing_still_in_the_image_is_not_read_as_hover() {
    use totflow_core::{Estimator, EstimatorConfig, SlowConfig};
    let scenario = Scenario::by_name("shadow-still").unwrap();
    let world = scenario.world().unwrap();
    let opts = SimOptions {
        seed: 2,
        ..SimOptions::default()
    };
    let cfg = scenario.config(&world, &opts);
    let samples: Vec<SimSample> = run(world, cfg);
    // Valid slow estimates reading < 30 °/s (the truth is 100 °/s throughout), in the shadow
    // (12–17 s) and before it (2–12 s).
    let count = |slow: SlowConfig| {
        let mut est = Estimator::new(EstimatorConfig {
            slow,
            ..EstimatorConfig::default()
        })
        .unwrap();
        let (mut shadow, mut before) = (0usize, 0usize);
        for s in &samples {
            est.handle_sample(&s.sample);
            while est.poll_measurement().is_some() {}
            if let Some(e) = est.poll_slow()
                && e.valid
                && e.v().norm() < 30.0
            {
                let t = e.t.0 as f64 * 1e-6;
                if (12.0..17.0).contains(&t) {
                    shadow += 1;
                } else if (2.0..12.0).contains(&t) {
                    before += 1;
                }
            }
        }
        (shadow, before)
    };
    let with = count(SlowConfig::default());
    let without = count(SlowConfig {
        max_unexplained_dps: 0.0,
        ..SlowConfig::default()
    });
    eprintln!(
        "valid slow estimates < 30 °/s, in the shadow / before it: with the test {with:?}, without {without:?}"
    );
    assert!(with.0 * 10 < without.0 * 9, "{with:?} against {without:?}");
    assert_eq!((with.1, without.1), (0, 0));
}
