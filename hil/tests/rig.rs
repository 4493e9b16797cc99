//! The rig simulator: several retinas on a vehicle whose pose drives the rendering. Expected values
//! come from the geometry (`spec/two-axis.md`), never from the simulator's own output.

use std::sync::Arc;
use std::time::Instant;

use totflow_hil::ground::{Ground, GroundConfig};
use totflow_hil::lighting::Lighting;
use totflow_hil::optics::OpticsConfig;
use totflow_hil::pose::{Pose, PoseTrack};
use totflow_hil::render::{RetinaGeometry, body_flow, retina_of_dps};
use totflow_hil::rig::{PoseSource, RigConfig, RigSample, RigSimulator, RigStep, ground_seed};
use totflow_hil::scenario::{RIG_SCENARIOS, RigScenario, Scenario, SimOptions};

mod common;
use common::{band_pass, best_lag, mean, std};

fn ground(seed: u64) -> Arc<Ground> {
    Arc::new(Ground::textured(&GroundConfig::default(), ground_seed(seed)).unwrap())
}

/// Fly at constant velocity (vel_n, vel_e), heading north, level, at `h`, for `duration_s`, the
/// poses pushed at 50 Hz into a track as a SITL would report them; every instant rendered.
fn fly_track(
    yaws: &[f64],
    vel: (f64, f64),
    h: f64,
    duration_s: f64,
    ground: Arc<Ground>,
) -> Vec<RigSample> {
    let mut sim = RigSimulator::with_pose_source(
        RigConfig::new(1000.0, 11, None),
        ground,
        Lighting::constant(7e-4),
        yaws,
        PoseSource::Track(PoseTrack::new()),
    )
    .unwrap();
    let mut out = Vec::new();
    let n = (duration_s * 50.0) as usize;
    for i in 0..=n {
        let t = i as f64 / 50.0;
        sim.push_pose(Pose {
            t_s: t,
            north_m: 3.0 + vel.0 * t,
            east_m: -1.0 + vel.1 * t,
            vel_n: vel.0,
            vel_e: vel.1,
            ..Pose::hover(t, h)
        })
        .unwrap();
        loop {
            match sim.step() {
                RigStep::Sample(s) => out.push(s),
                RigStep::Waiting { .. } => break,
                RigStep::End => unreachable!("a track without duration does not end"),
            }
        }
    }
    out
}

fn pixel(samples: &[RigSample], retina: usize, k: usize) -> Vec<f64> {
    samples
        .iter()
        .map(|s| f64::from(s.retinas[retina].sample.px[k]))
        .collect()
}

/// Check that along the rows of `retina` neighbouring pixels see the same signal Δφ/|OF| apart (the
/// translational flow at a pixel `θ` from nadir along the motion is `cos²θ` of the axis', so the
/// outer pairs are up to 3 % slower), the lower-index pixel first for positive OF.
fn assert_time_of_travel(samples: &[RigSample], retina: usize, of_dps: f64) {
    let fe = 1000.0;
    let geom = RetinaGeometry::new(
        &OpticsConfig::default(),
        samples[0].retinas[retina].mount_yaw_deg,
    );
    let filtered: Vec<Vec<f64>> = (0..12)
        .map(|k| band_pass(&pixel(samples, retina, k), fe)[1000..].to_vec())
        .collect();
    let mut errors = Vec::new();
    for k in [0usize, 1, 2, 3, 4, 6, 7, 8, 9, 10] {
        let (a, b) = (geom.angles_deg(k), geom.angles_deg(k + 1));
        let mid = (0.5 * (a.0 + b.0)).hypot(0.5 * (a.1 + b.1)).to_radians();
        let expected_ms = 4.3 / (of_dps.abs() * mid.cos().powi(2)) * 1000.0;
        let (lead, lag) = if of_dps > 0.0 { (k, k + 1) } else { (k + 1, k) };
        let (l, rho) = best_lag(&filtered[lead], &filtered[lag], 150);
        assert!(
            (l - expected_ms).abs() <= 0.03 * expected_ms + 1.0,
            "retina {retina}: p{lead} → p{lag} peaks at {l:.1} ms, expected {expected_ms:.1} ms"
        );
        assert!(rho > 0.9, "retina {retina}, p{lead} → p{lag}: peak ρ {rho}");
        let (_, wrong) = best_lag(&filtered[lag], &filtered[lead], 10);
        assert!(wrong < rho - 0.05, "wrong direction ρ {wrong} vs {rho}");
        errors.push(l - expected_ms);
    }
    let m = mean(&errors);
    assert!(
        m.abs() <= 0.01 * 4.3 / of_dps.abs() * 1000.0 + 0.3,
        "retina {retina}: mean delay error {m:.2} ms ({errors:?})"
    );
}

#[test]
fn rendered_pixels_show_the_time_of_travel_along_each_retinas_rows() {
    let (v, h): (f64, f64) = (1.5, 1.0);
    let g = ground(3);
    let of = (v / h).to_degrees(); // 85.9 °/s: Δφ/OF = 50 ms
    // Forward: the yaw-0 retina sees OF = −v/h, the yaw-90 one nothing.
    let fwd = fly_track(&[0.0, 90.0], (v, 0.0), h, 4.0, g.clone());
    assert_eq!(fwd.len(), 4001);
    let t = &fwd[2000];
    assert!((t.truth.flow_rate_y - v / h).abs() < 1e-12 && t.truth.flow_rate_x.abs() < 1e-12);
    assert!((t.retinas[0].of_dps + of).abs() < 1e-9 && t.retinas[1].of_dps.abs() < 1e-9);
    assert_time_of_travel(&fwd, 0, -of);
    // Leftward motion gives +flow_x: the yaw-90 retina reads OF = +v/h, the yaw-0 one nothing.
    let left = fly_track(&[0.0, 90.0], (0.0, -v), h, 4.0, g);
    let t = &left[2000];
    assert!((t.truth.flow_rate_x - v / h).abs() < 1e-12);
    assert!((t.retinas[1].of_dps - of).abs() < 1e-9 && t.retinas[0].of_dps.abs() < 1e-9);
    assert_time_of_travel(&left, 1, of);
}

/// A 1-D time of travel along a row, with the image moving at β to the row over an isotropic
/// texture, peaks where `|Δφ·x̂ − w·τ|` is smallest: `τ = Δφ·cos β / |w|`, i.e. `cos²β` of `Δφ/OF`
/// (`OF = |w| cos β`, the projection the truth reports): at 45° the delay is half of Δφ/OF. A
/// row-wise LMS therefore reads `|w|²/(w·x̂)` rather than the projection when the motion is oblique
/// (and with a lower ρ); this is the physics the `diagonal` scenarios exercise.
#[test]
fn oblique_motion_shortens_the_row_delay_by_cos_squared() {
    let (v, h) = (1.5, 1.0);
    let s = 0.5f64.sqrt();
    let run = fly_track(&[0.0], (v * s, v * s), h, 4.0, ground(4));
    let of = run[2000].retinas[0].of_dps;
    assert!((of + (v * s / h).to_degrees()).abs() < 1e-9);
    let filtered: Vec<Vec<f64>> = (0..12)
        .map(|k| band_pass(&pixel(&run, 0, k), 1000.0)[1000..].to_vec())
        .collect();
    let mut ratios = Vec::new();
    let mut rhos = Vec::new();
    for k in [1usize, 2, 3, 7, 8, 9] {
        let (l, rho) = best_lag(&filtered[k + 1], &filtered[k], 150);
        ratios.push(l / (4.3 / of.abs() * 1000.0));
        rhos.push(rho);
    }
    let r = mean(&ratios);
    eprintln!(
        "45° motion: row delay / (Δφ/OF) = {r:.3} ({ratios:.3?}), peak ρ {:.3}",
        mean(&rhos)
    );
    assert!((0.35..0.65).contains(&r), "ratio {r} ({ratios:?})");
}

#[test]
fn a_featureless_floor_leaves_only_noise() {
    let opts = SimOptions {
        duration_s: Some(3.0),
        ..SimOptions::default()
    };
    // The flicker (5 % at 100 Hz) moves every pixel alike; what differs between neighbours is the
    // ground, plus the pixels' own noise.
    let temporal = |name: &str| -> f64 {
        let run: Vec<RigSample> = RigScenario::by_name(name)
            .unwrap()
            .simulator(&opts, &[])
            .unwrap()
            .collect();
        // Std over time of the difference of neighbouring codes, averaged over both retinas' rows.
        let stds: Vec<f64> = (0..2)
            .flat_map(|r| [0usize, 1, 2, 3, 4, 6, 7, 8, 9, 10].map(move |k| (r, k)))
            .map(|(r, k)| {
                let d: Vec<f64> = run
                    .iter()
                    .map(|s| {
                        f64::from(s.retinas[r].codes[k + 1]) - f64::from(s.retinas[r].codes[k])
                    })
                    .collect();
                std(&d)
            })
            .collect();
        mean(&stds)
    };
    let blank = temporal("hover-blank");
    let textured = temporal("hover");
    eprintln!(
        "std of neighbour differences over 3 s: hover {textured:.1} LSB, hover-blank {blank:.2} LSB"
    );
    // Shot noise (≈ 1 LSB at 1e-3 W/cm²) and 0.5 LSB of ADC noise per pixel: ≈ 1.6 LSB for a difference.
    assert!(blank < 3.0, "blank floor: {blank} LSB");
    assert!(textured > 5.0 * blank, "hover {textured} vs blank {blank}");
}

/// The truth of each scripted flight, at 100 Hz over its whole duration (no rendering needed).
fn flows(name: &str) -> Vec<(f64, f64, f64, Vec<f64>, &'static str)> {
    let sc = RigScenario::by_name(name).unwrap();
    let tr = sc.world().unwrap().trajectory;
    let n = (tr.duration_s() * 100.0) as usize;
    (0..n)
        .map(|i| {
            let t = i as f64 / 100.0;
            let p = tr.pose(t);
            let f = body_flow(&p);
            let of: Vec<f64> = sc
                .default_mount_yaws_deg
                .iter()
                .map(|&y| retina_of_dps(y, &f))
                .collect();
            (
                t,
                f.flow_rate_x.to_degrees(),
                f.flow_rate_y.to_degrees(),
                of,
                tr.phase(t),
            )
        })
        .collect()
}

#[test]
fn scripted_flights_keep_the_flow_in_the_estimators_range() {
    for sc in RIG_SCENARIOS {
        let f = flows(sc.name);
        let d = sc.duration_s().unwrap();
        assert!((10.0..=40.0).contains(&d), "{}: {d} s", sc.name);
        let mag: Vec<f64> = f.iter().map(|x| x.1.hypot(x.2)).collect();
        let max = mag.iter().cloned().fold(0.0, f64::max);
        let above = mag.iter().filter(|&&m| m >= 25.0).count() as f64 / mag.len() as f64;
        eprintln!(
            "{:<13} |flow| max {max:6.1} °/s, ≥ 25 °/s {:5.1} % of the time",
            sc.name,
            100.0 * above
        );
        assert!(max <= 600.0, "{}: {max} °/s", sc.name);
        let base = sc.name.trim_start_matches("hex-");
        if base.starts_with("hover") {
            // Drift ≤ 4.5 °/s plus a few °/s of wobble.
            assert!(max < 12.0, "{}: {max} °/s", sc.name);
            let tr = sc.world().unwrap().trajectory;
            for i in 0..2000 {
                let p = tr.pose(i as f64 * 0.01);
                let drift = p.vel_n.hypot(p.vel_e) / p.height_m;
                assert!(drift.to_degrees() <= 5.0);
                assert!(p.p.abs().max(p.q.abs()).to_degrees() < 6.0);
            }
        } else {
            assert!(
                above > 0.5,
                "{}: only {:.0} % ≥ 25 °/s",
                sc.name,
                100.0 * above
            );
        }
    }
    // diagonal: while cruising both retinas of 0,90 see the same |OF|, ≈ 1.2/(1.5·√2) rad/s.
    let want = (1.2 / (1.5 * 2f64.sqrt())).to_degrees();
    for x in flows("diagonal").iter().filter(|x| x.4 == "cruise") {
        assert!(
            (x.3[0].abs() - want).abs() < 6.0 && (x.3[1].abs() - want).abs() < 6.0,
            "t {}: OF {:?}, want ±{want}",
            x.0,
            x.3
        );
    }
    // circle: the flow turns through every direction.
    let dirs: Vec<f64> = flows("circle")
        .iter()
        .filter(|x| x.4 == "circle")
        .map(|x| x.2.atan2(x.1))
        .collect();
    for q in 0..4 {
        let lo = -std::f64::consts::PI + q as f64 * std::f64::consts::FRAC_PI_2;
        assert!(
            dirs.iter()
                .any(|&d| d >= lo && d < lo + std::f64::consts::FRAC_PI_2),
            "no flow in quadrant {q}"
        );
    }
}

#[test]
fn every_rig_scenario_runs_with_its_rig_and_with_another() {
    for sc in RIG_SCENARIOS {
        let run: Vec<RigSample> = sc
            .simulator(
                &SimOptions {
                    duration_s: Some(0.25),
                    fe_hz: Some(500.0),
                    ..SimOptions::default()
                },
                &[],
            )
            .unwrap()
            .collect();
        assert_eq!(run.len(), 125, "{}", sc.name);
        let n = sc.default_mount_yaws_deg.len();
        assert_eq!(n, if sc.name.starts_with("hex-") { 1 } else { 2 });
        // Every rig scenario flies at 1.5 m but `hover-3m` (and its steady-light twin), the
        // hover where the loops fly.
        let height = if sc.name.starts_with("hover-3m") {
            3.0
        } else {
            1.5
        };
        for s in &run {
            assert_eq!(s.retinas.len(), n);
            assert!(s.retinas.iter().all(|r| r.sample.is_valid()));
            assert!((s.truth.height_m - height).abs() < 1e-12, "{}", sc.name);
        }
        assert!(!sc.description.is_empty() && sc.default_fe_hz == 1000);
        // The names are not single-retina scenarios, and the error says so.
        let e = Scenario::by_name(sc.name).unwrap_err().to_string();
        assert!(e.contains("rig scenario"), "{e}");
    }
    let three: Vec<RigSample> = RigScenario::by_name("circle")
        .unwrap()
        .simulator(
            &SimOptions {
                duration_s: Some(0.1),
                ..SimOptions::default()
            },
            &[0.0, 120.0, -120.0],
        )
        .unwrap()
        .collect();
    assert_eq!(three.len(), 100);
    assert_eq!(three[0].retinas.len(), 3);
    assert_eq!(three[0].retinas[2].mount_yaw_deg, -120.0);
    assert!(RigScenario::by_name("paper-flight").is_err());
    assert!(RigScenario::by_name("nope").is_err());
}

#[test]
fn retinas_are_deterministic_and_independent_of_the_others() {
    let opts = SimOptions {
        duration_s: Some(0.3),
        seed: 9,
        ..SimOptions::default()
    };
    let codes = |yaws: &[f64]| -> Vec<[u16; 12]> {
        RigScenario::by_name("square")
            .unwrap()
            .simulator(&opts, yaws)
            .unwrap()
            .map(|s| s.retinas[0].codes)
            .collect()
    };
    let a = codes(&[0.0, 90.0]);
    assert_eq!(a, codes(&[0.0, 90.0]));
    // Retina 0's mismatch, noise and ground depend on the seed and its index only.
    assert_eq!(a, codes(&[0.0]));
    let other: Vec<[u16; 12]> = RigScenario::by_name("square")
        .unwrap()
        .simulator(
            &SimOptions {
                seed: 10,
                ..opts.clone()
            },
            &[0.0],
        )
        .unwrap()
        .map(|s| s.retinas[0].codes)
        .collect();
    assert_ne!(a, other);
}

/// Speed of two retinas at 1 kHz (printed, not asserted: the machine may be busy).
#[test]
fn two_retinas_at_1_khz_run_much_faster_than_real_time() {
    let build = Instant::now();
    let sim = RigScenario::by_name("square")
        .unwrap()
        .simulator(
            &SimOptions {
                duration_s: Some(5.0),
                ..SimOptions::default()
            },
            &[0.0, 90.0],
        )
        .unwrap();
    let built = build.elapsed().as_secs_f64();
    let wall = Instant::now();
    let n = sim.count();
    let secs = wall.elapsed().as_secs_f64();
    assert_eq!(n, 5000);
    eprintln!(
        "square, 2 retinas, 1 kHz: 5 s simulated in {secs:.3} s ({:.0}× real time; ground built in {built:.3} s)",
        5.0 / secs
    );
}

#[test]
fn sim_command_writes_one_replay_per_retina_and_the_2d_truth() {
    use totflow_hil::replay::ReplayReader;
    let dir = std::env::temp_dir().join(format!("totflow-hil-rig-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = |n: &str| dir.join(n).to_string_lossy().into_owned();
    let args = |extra: &[&str]| {
        let mut v: Vec<String> = [
            "totflow-hil",
            "sim",
            "--scenario",
            "diagonal",
            "--fe",
            "500",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend(["--duration", "0.5"].iter().map(|s| s.to_string()));
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let (a, b, t) = (p("a.csv"), p("b.csv"), p("truth.csv"));
    totflow_hil::cli::run_args(args(&[
        "--out",
        &a,
        "--out",
        &b,
        "--truth",
        &t,
        "--truth-columns",
    ]))
    .unwrap();
    for f in [&a, &b] {
        let mut r = ReplayReader::open(f).unwrap().strict(true);
        let mut rows = 0;
        for row in r.by_ref() {
            row.unwrap();
            rows += 1;
        }
        assert_eq!(rows, 250);
        assert_eq!(
            r.extra_columns(),
            [
                "of_true_dps",
                "gyro_x_dps",
                "gyro_y_dps",
                "gyro_z_dps",
                "irradiance_w_cm2"
            ]
        );
    }
    let text = std::fs::read_to_string(&t).unwrap();
    assert!(text.contains("mount_yaw_deg=0,90"));
    let rows: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    assert!(
        rows[0].starts_with("t_s,flow_rate_x,flow_rate_y,of_dps_0,of_dps_1,height_m,phase,"),
        "{}",
        rows[0]
    );
    assert_eq!(rows.len(), 251);
    assert!(rows[1].contains(",hold,"));
    // One --out for a two-retina rig: the error names both counts.
    let e = totflow_hil::cli::run_args(args(&["--out", &a])).unwrap_err();
    let msg = format!("{e:#}");
    assert!(msg.contains("2 retina") && msg.contains("1 --out"), "{msg}");
    // Three yaws, three files.
    let c = p("c.csv");
    totflow_hil::cli::run_args(args(&[
        "--mount-yaw",
        "0,-45,90",
        "--out",
        &a,
        "--out",
        &b,
        "--out",
        &c,
    ]))
    .unwrap();
    let e = totflow_hil::cli::run_args(args(&["--mount-yaw", "0,x", "--out", &a, "--out", &b]))
        .unwrap_err();
    assert!(format!("{e:#}").contains("\"x\""));
    // Single-retina scenarios keep their one --out and refuse --mount-yaw.
    let one = |extra: &[&str]| {
        let mut v: Vec<String> = [
            "totflow-hil",
            "sim",
            "--scenario",
            "reverse",
            "--duration",
            "0.1",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend(extra.iter().map(|s| s.to_string()));
        totflow_hil::cli::run_args(v)
    };
    assert!(one(&["--out", &a]).is_ok());
    assert!(one(&["--out", &a, "--out", &b]).is_err());
    assert!(one(&["--out", &a, "--mount-yaw", "0"]).is_err());
    assert!(totflow_hil::cli::run_args(["totflow-hil", "scenarios"]).is_ok());
    let _ = std::fs::remove_dir_all(&dir);
}
