//! Two retinas, two axes, end to end: one replay file per retina on the same clock (one
//! simulated vehicle), mounted at 0° and 90°, through the real `totflow` binary; both body axes
//! come out measured, with the signs of `mavlink.md` / `two-axis.md` (yaw-0 retina:
//! flow_y = −OF; yaw-90 retina: flow_x = +OF), decoded by the harness's decoder and by
//! pymavlink alike; and the same vehicle from two `sim:` sources.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use mavlink::dialects::common::MavMessage;

mod common;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("totflow-2axis-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn median(mut v: Vec<f64>) -> f64 {
    assert!(!v.is_empty());
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// 12 s of the `square` rig scenario at 0°/90°: one replay file per retina and the truth.
fn sim_square(fwd: &Path, right: &Path, truth: &Path) {
    let st = Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
        .args(["sim", "--scenario", "square", "--duration", "12", "--out"])
        .arg(fwd)
        .arg("--out")
        .arg(right)
        .arg("--truth")
        .arg(truth)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
}

/// The rig truth `totflow-hil sim` writes: (t, flow_rate_x, flow_rate_y), one row per sample.
fn rig_truth(path: &Path) -> Vec<(f64, f64, f64)> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines().filter(|l| !l.starts_with('#'));
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(&header[..3], ["t_s", "flow_rate_x", "flow_rate_y"]);
    lines
        .map(|l| {
            let f: Vec<f64> = l.split(',').take(3).map(|x| x.parse().unwrap()).collect();
            (f[0], f[1], f[2])
        })
        .collect()
}

#[test]
fn two_replay_retinas_at_0_and_90_degrees_measure_both_axes() {
    // One vehicle flying `square` (legs along the body axes, both signs, at 38 °/s), its two
    // retinas at 0° and 90° written as two replay files on the same clock; `totflow` reads them
    // as two sources. (Two unrelated one-axis scenarios would not be one flow field: on a
    // natural ground a retina's rows read |f|²/(u·f), and the rig solves under that law.)
    let (a, b, truth, out) = (
        tmp("fwd.csv"),
        tmp("right.csv"),
        tmp("sq-replay-truth.csv"),
        tmp("out.bin"),
    );
    sim_square(&a, &b, &truth);
    let o = Command::new(env!("CARGO_BIN_EXE_totflow"))
        .arg("--source")
        .arg(format!("replay:{}", a.display()))
        .arg("--source")
        .arg(format!("replay:{}", b.display()))
        .args(["--mount-yaw", "0,90", "--speed", "max", "--out"])
        .arg(format!("file:{}", out.display()))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let truth = rig_truth(&truth);
    let at = |t: f64| truth[((t * 1000.0).round() as usize).min(truth.len() - 1)];
    let bytes = std::fs::read(&out).unwrap();
    let frames = totflow_hil::check::read_v2_frames(&bytes);
    assert_eq!(frames.undecodable, 0);
    let flows: Vec<(f64, f64, f64, u8)> = frames
        .frames
        .iter()
        .filter_map(|f| match &f.msg {
            MavMessage::OPTICAL_FLOW(m) => Some((
                m.time_usec as f64 * 1e-6,
                f64::from(m.flow_rate_x),
                f64::from(m.flow_rate_y),
                m.quality,
            )),
            _ => None,
        })
        .collect();
    assert!(flows.len() > 1150, "{} OPTICAL_FLOW", flows.len());
    // Per axis, where the truth (≈ 0.12 s earlier: the measurements' lag) moves along it at
    // ≥ 25 °/s and the other axis is still: the sign rules (yaw-0 retina → flow_y, yaw-90 →
    // flow_x) and the magnitude.
    for axis in 0..2 {
        let (mut n, mut valid, mut signed, mut ratio) = (0, 0, 0, Vec::new());
        for f in &flows {
            let (_, tx, ty) = at(f.0 - 0.12);
            let (along, across, got) = if axis == 0 {
                (tx, ty, f.1)
            } else {
                (ty, tx, f.2)
            };
            if along.abs().to_degrees() < 25.0 || across.abs() > 0.2 * along.abs() {
                continue;
            }
            n += 1;
            if f.3 > 0 {
                valid += 1;
                signed += usize::from(got.signum() == along.signum());
                ratio.push(got / along);
            }
        }
        assert!(n > 150, "axis {axis}: {n} messages");
        let share = valid as f64 / n as f64;
        assert!(share > 0.8, "axis {axis}: valid {share}");
        // Measured (deterministic: seeded simulation, `--speed max`): x valid 344 of 376,
        // 320 signed right, median ratio 1.002; y 375 of 459, 367, 0.995.
        assert!(
            signed * 100 >= valid * 90,
            "axis {axis}: {signed} of {valid} signed right"
        );
        let r = median(ratio);
        assert!((r - 1.0).abs() < 0.1, "axis {axis}: median ratio {r}");
    }
    // pymavlink decodes the same stream with the same values.
    let py = Command::new(common::python())
        .arg(common::root().join("tests/py/udp_peer.py"))
        .arg("decode")
        .arg(&out)
        .output()
        .unwrap();
    let js = common::peer_json(&py);
    assert!(js.contains("\"errors\": 0"), "{js}");
    let list = |key: &str| -> Vec<f64> {
        let k = format!("\"{key}\": [");
        let i = js
            .find(&k)
            .unwrap_or_else(|| panic!("{key} missing in {js}"))
            + k.len();
        let end = js[i..].find(']').unwrap() + i;
        js[i..end]
            .split(',')
            .filter_map(|x| x.trim().parse().ok())
            .collect()
    };
    let (px, py_) = (list("flow_rate_x"), list("flow_rate_y"));
    assert_eq!(px.len(), flows.len());
    for (i, f) in flows.iter().enumerate() {
        assert!(
            (px[i] - f.1).abs() < 1e-6 && (py_[i] - f.2).abs() < 1e-6,
            "message {i}"
        );
    }
}

#[test]
fn two_sim_retinas_are_one_vehicle_and_measure_both_axes() {
    // `sim:square` twice at 0°/90°: the built-in rig simulator renders both retinas from the
    // same pose; compare the stream with the truth `totflow-hil sim` writes for the same seed.
    let (out, truth) = (tmp("sq.bin"), tmp("sq-truth.csv"));
    sim_square(&tmp("sq0.csv"), &tmp("sq1.csv"), &truth);
    let o = Command::new(env!("CARGO_BIN_EXE_totflow"))
        .args([
            "--source",
            "sim:square",
            "--source",
            "sim:square",
            "--mount-yaw",
            "0,90",
        ])
        .args(["--speed", "max", "--duration", "12", "--out"])
        .arg(format!("file:{}", out.display()))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let truth = rig_truth(&truth);
    let at = |t: f64| truth[((t * 1000.0).round() as usize).min(truth.len() - 1)];
    let frames = totflow_hil::check::read_v2_frames(&std::fs::read(&out).unwrap());
    let (mut n, mut valid, mut ex, mut ey) = (0, 0, Vec::new(), Vec::new());
    for f in &frames.frames {
        let MavMessage::OPTICAL_FLOW(m) = &f.msg else {
            continue;
        };
        // The truth ~0.12 s earlier: the measurements' own lag.
        let (_, tx, ty) = at(m.time_usec as f64 * 1e-6 - 0.12);
        if tx.hypot(ty).to_degrees() < 25.0 {
            continue;
        }
        n += 1;
        if m.quality > 0 {
            valid += 1;
            ex.push((f64::from(m.flow_rate_x) - tx).abs() / tx.hypot(ty));
            ey.push((f64::from(m.flow_rate_y) - ty).abs() / tx.hypot(ty));
        }
    }
    assert!(n > 500, "{n} messages above 25 °/s");
    let share = valid as f64 / n as f64;
    assert!(share > 0.8, "valid {share}");
    // Both axes follow the truth (loosely: `totflow-hil check --scenario square` holds the
    // real tolerances).
    assert!(
        median(ex.clone()) < 0.2 && median(ey.clone()) < 0.2,
        "x {} y {}",
        median(ex),
        median(ey)
    );
}

/// Per-axis median |error| (of |flow|), median direction error (degrees) and valid share of the
/// OPTICAL_FLOW messages where |flow| ≥ 25 °/s (the truth 0.12 s earlier).
fn rig_errors(out: &Path, truth: &[(f64, f64, f64)]) -> (f64, f64, f64, f64) {
    let at = |t: f64| truth[((t * 1000.0).round() as usize).min(truth.len() - 1)];
    let frames = totflow_hil::check::read_v2_frames(&std::fs::read(out).unwrap());
    let (mut n, mut valid, mut ex, mut ey, mut dir) = (0, 0, vec![], vec![], vec![]);
    for f in &frames.frames {
        let MavMessage::OPTICAL_FLOW(m) = &f.msg else {
            continue;
        };
        let (_, tx, ty) = at(m.time_usec as f64 * 1e-6 - 0.12);
        let speed = tx.hypot(ty);
        if speed.to_degrees() < 25.0 {
            continue;
        }
        n += 1;
        if m.quality > 0 {
            let (gx, gy) = (f64::from(m.flow_rate_x), f64::from(m.flow_rate_y));
            valid += 1;
            ex.push((gx - tx).abs() / speed);
            ey.push((gy - ty).abs() / speed);
            let d = (gy.atan2(gx) - ty.atan2(tx)).to_degrees().rem_euclid(360.0);
            dir.push(d.min(360.0 - d));
        }
    }
    assert!(n > 400, "{n} messages above 25 °/s");
    (median(ex), median(ey), median(dir), valid as f64 / n as f64)
}

#[test]
fn one_retina_with_the_diagonal_lms_measures_both_axes() {
    // `hex-diagonal`: one retina (yaw 0) flying the body diagonals at 20–86 °/s — every leg
    // 45° off its rows. With the rows alone the axis across them is a guess (the body rates'
    // "no translation", or the slow method's direction up to 30 °/s); with `--lms hex` the
    // diagonal pairs (60°/120° in the retina, 15° off the motion) measure it.
    let truth_path = tmp("hexd-truth.csv");
    let st = Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
        .args([
            "sim",
            "--scenario",
            "hex-diagonal",
            "--duration",
            "15",
            "--out",
        ])
        .arg(tmp("hexd.csv"))
        .arg("--truth")
        .arg(&truth_path)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let truth = rig_truth(&truth_path);
    let run = |lms: &str| {
        let out = tmp(&format!("hexd-{lms}.bin"));
        let o = Command::new(env!("CARGO_BIN_EXE_totflow"))
            .args(["--source", "sim:hex-diagonal", "--lms", lms])
            .args(["--speed", "max", "--duration", "15", "--out"])
            .arg(format!("file:{}", out.display()))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        rig_errors(&out, &truth)
    };
    let (hx, hy, hdir, hvalid) = run("hex");
    let (rx, ry, rdir, rvalid) = run("rows");
    eprintln!(
        "hex: x {hx:.3} y {hy:.3} direction {hdir:.1}° valid {hvalid:.3}; rows: x {rx:.3} y {ry:.3} direction {rdir:.1}° valid {rvalid:.3}"
    );
    // Measured (seeded, `--speed max`, 15 s): hex x 0.20 y 0.19 direction 14° valid 0.94;
    // rows 0.68 / 0.54 / 44° / 0.29.
    assert!(
        hx < 0.3 && hy < 0.3 && hdir < 20.0 && hvalid > 0.85,
        "hex: x {hx:.2} y {hy:.2} direction {hdir:.1}° valid {hvalid:.2}"
    );
    assert!(
        rdir > 2.0 * hdir && rvalid < hvalid,
        "rows: x {rx:.2} y {ry:.2} direction {rdir:.1}° valid {rvalid:.2}, hex {hdir:.1}° {hvalid:.2}"
    );
}

/// A real closed-loop hover, replayed: 30 s of an ArduCopter SITL's LOITER hold on totflow's flow
/// (its true poses, `tests/data/arducopter-hold-poses.csv`, recorded by `fly --report`), rendered
/// again by `sim --poses` over the `hover` ground and read by `totflow` from the two replay files.
/// The vehicle wobbles by ≈ 7 °/s of flow at 3.5 m: time of travel is blind, and its band-passed
/// signals are slow ramps on which a row pair finds ρ > 0.99 at some delay by chance (−430,
/// −85, +60 °/s in this flight). Those matches must not reach the output: the flow follows the
/// truth on both axes, and no valid message is far off it.
#[test]
fn a_recorded_sitl_hover_gives_flow_that_follows_the_truth() {
    let stats = replay_recorded_hold("", &[]);
    // Measured (deterministic: seeded simulation, `--speed max`), b10d625 with the slow
    // method's σ bound at 20 °/s: valid 2767 of 2799 messages; 26 axis values more than
    // 0.5 rad/s off, 2 more than 1 rad/s; x r 0.74, error rms 0.126 rad/s; y 0.75, 0.130 (true
    // flow 0.18 rad/s rms). The estimator before the peak tests, the veto and that bound: valid
    // 2324, 112 and 72 such values, x r 0.35 and rms 0.80, y 0.28 and 0.37.
    assert_follows_the_truth(stats);
}

/// The recorded hold's flow follows the truth: ≥ 90 % valid, at most 1 in 50 valid axis values
/// more than 0.5 rad/s off and 1 in 500 more than 1 rad/s, r > 0.6 and error rms < 0.2 rad/s on
/// both axes.
fn assert_follows_the_truth((n, valid, far, wild, axes): HoldStats) {
    assert!(n > 2500, "{n} messages");
    assert!(valid * 10 > n * 9, "valid {valid} of {n}");
    assert!(
        far * 50 <= valid,
        "{far} axis values > 0.5 rad/s off, of {valid}"
    );
    assert!(
        wild * 500 <= valid,
        "{wild} axis values > 1 rad/s off, of {valid}"
    );
    for (k, (r, rms, _)) in axes.iter().enumerate() {
        assert!(
            *r > 0.6 && *rms < 0.2,
            "axis {k}: r {r:.2}, error rms {rms:.3} rad/s"
        );
    }
}

/// The same hold under a steady light (`hover-steady`: no flicker, as outdoors). Before the mains
/// notches the `hover` ground's 5 % of 100 Hz flicker kept most of time of travel's chance matches
/// in hover below ρ 0.99 (2 873 cross-correlation measurements against 10 836 with them); with
/// the notches both lights give about as many (10 836 and 10 645), but not the same ones: 14 and
/// 44 axis values more than 0.5 rad/s off before the latency compensation, 21 and 47 with it.
#[test]
fn the_recorded_sitl_hover_under_a_steady_light_follows_the_truth_too() {
    assert_follows_the_truth(replay_recorded_hold_over("hover-steady", "-steady", &[]));
}

/// The same hold with the lattice time of travel (`--lattice`): the flow's gain comes to ≈ 1
/// where the slow method alone reads 0.55–0.8 of it.
#[test]
fn the_lattice_track_brings_the_recorded_hovers_gain_to_one() {
    let (_, _, _, _, off) = replay_recorded_hold("-off", &[]);
    let (n, valid, far, wild, on) = replay_recorded_hold("-lattice", &["--lattice"]);
    assert!(valid * 10 > n * 9, "valid {valid} of {n}");
    assert!(
        far * 50 <= valid && wild * 500 <= valid,
        "{far} / {wild} of {valid}"
    );
    for k in 0..2 {
        let ((r0, rms0, g0), (r1, rms1, g1)) = (off[k], on[k]);
        assert!(
            (0.8..1.25).contains(&g1) && g1 > g0 + 0.05,
            "axis {k}: gain {g0:.2} → {g1:.2}"
        );
        assert!(
            r1 > r0 && rms1 < rms0,
            "axis {k}: r {r0:.2} → {r1:.2}, rms {rms0:.3} → {rms1:.3}"
        );
    }
}

/// `--slow`: the slow method's estimates of the same hold, per retina, in the retina's frame —
/// along its rows `vx` is the paper's OF (`two-axis.md`: yaw-0 retina flow_y = −OF, yaw-90
/// retina flow_x = +OF), read below 1 of the truth (the slow method's gain, before the rig's).
#[test]
fn the_slow_log_holds_each_retinas_hover_estimates_in_its_frame() {
    let slow = tmp("hold-slow.csv");
    let slow_arg = slow.to_str().unwrap().to_owned();
    replay_recorded_hold("-slow", &["--slow", &slow_arg]);
    let truth = rig_truth(&tmp("hold-truth-slow.csv"));
    let at = |t: f64| {
        let i = truth.partition_point(|r| r.0 < t).clamp(1, truth.len() - 1);
        (truth[i].1.to_degrees(), truth[i].2.to_degrees())
    };
    let text = std::fs::read_to_string(&slow).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "t_s,retina,described_s,vx_dps,vy_dps,sx_dps,sy_dps,measured,valid,p_seen_dps,q_seen_dps,unexplained_dps"
    );
    let span = truth.last().unwrap().0 - truth[0].0;
    let t0 = truth[0].0 + 2.0;
    // Per retina: rows, measured, with rates seen; Σ v·Fᵀ and Σ F·Fᵀ (2×2) for v = B·F.
    let mut rows = [0usize; 2];
    let mut measured = [0usize; 2];
    let mut seen = [0usize; 2];
    let mut vf = [[[0.0f64; 2]; 2]; 2];
    let mut ff = [[[0.0f64; 2]; 2]; 2];
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        assert_eq!(f.len(), 12, "{l}");
        let num = |k: usize| f[k].parse::<f64>().unwrap();
        let (t, i, described) = (num(0), f[1].parse::<usize>().unwrap(), num(2));
        assert!((0.15..0.2).contains(&(t - described)), "{l}");
        rows[i] += 1;
        if t < t0 {
            continue;
        }
        seen[i] += usize::from(!f[9].is_empty() && !f[10].is_empty());
        if f[7] != "1" {
            continue;
        }
        measured[i] += 1;
        let (v, (fx, fy)) = ([num(3), num(4)], at(described));
        assert!(
            v.iter().chain(&[num(5), num(6)]).all(|x| x.is_finite()),
            "{l}"
        );
        for r in 0..2 {
            for c in 0..2 {
                vf[i][r][c] += v[r] * [fx, fy][c];
                ff[i][r][c] += [fx, fy][r] * [fx, fy][c];
            }
        }
    }
    for i in 0..2 {
        // 50 estimates per second per retina.
        let want = 50.0 * span;
        assert!(
            (rows[i] as f64 - want).abs() < 0.05 * want,
            "retina {i}: {rows:?} rows"
        );
        assert!(
            measured[i] * 10 > (rows[i] - 100) * 8,
            "retina {i}: {measured:?}"
        );
        assert!(seen[i] * 100 > (rows[i] - 100) * 95, "retina {i}: {seen:?}");
        // B = (Σ v·Fᵀ)(Σ F·Fᵀ)⁻¹; its first row is how vx reads the body flow.
        let m = ff[i];
        let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
        let inv = [
            [m[1][1] / det, -m[0][1] / det],
            [-m[1][0] / det, m[0][0] / det],
        ];
        let b = |r: usize, c: usize| vf[i][r][0] * inv[0][c] + vf[i][r][1] * inv[1][c];
        let (along, other) = if i == 0 {
            (-b(0, 1), b(0, 0))
        } else {
            (b(0, 0), b(0, 1))
        };
        eprintln!(
            "retina {i}: vx = {:.2}·flow_x + {:.2}·flow_y",
            b(0, 0),
            b(0, 1)
        );
        assert!(
            (0.3..1.2).contains(&along) && other.abs() < 0.5 * along,
            "retina {i}: vx reads {along:.2} of its axis, {other:.2} of the other"
        );
    }
}

/// (messages, valid, axis values > 0.5 rad/s off, > 1 rad/s off, per axis (r, error rms, gain)).
type HoldStats = (usize, usize, usize, usize, [(f64, f64, f64); 2]);

/// Replays the recorded ArduCopter SITL hold (`tests/data`) through the simulator and
/// `totflow` (with `extra` arguments). Returns (messages, valid, axis values > 0.5 rad/s off,
/// > 1 rad/s off, per axis (r, error rms, gain through the origin)).
fn replay_recorded_hold(tag: &str, extra: &[&str]) -> HoldStats {
    replay_recorded_hold_over("hover", tag, extra)
}

/// [`replay_recorded_hold`] over the ground and light of the rig scenario `ground`.
fn replay_recorded_hold_over(ground: &str, tag: &str, extra: &[&str]) -> HoldStats {
    let poses = common::root().join("tests/data/arducopter-hold-poses.csv");
    let (a, b, truth, fused) = (
        tmp(&format!("hold-fwd{tag}.csv")),
        tmp(&format!("hold-right{tag}.csv")),
        tmp(&format!("hold-truth{tag}.csv")),
        tmp(&format!("hold-fused{tag}.csv")),
    );
    let st = Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
        .args(["sim", "--scenario", ground, "--poses"])
        .arg(&poses)
        .arg("--out")
        .arg(&a)
        .arg("--out")
        .arg(&b)
        .arg("--truth")
        .arg(&truth)
        .arg("--truth-columns")
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let o = Command::new(env!("CARGO_BIN_EXE_totflow"))
        .arg("--source")
        .arg(format!("replay:{}", a.display()))
        .arg("--source")
        .arg(format!("replay:{}", b.display()))
        .args(["--mount-yaw", "0,90", "--speed", "max", "--fused"])
        .arg(&fused)
        .args(["--out", "file:/dev/null"])
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let truth = rig_truth(&truth);
    let at = |t: f64| {
        let i = truth.partition_point(|r| r.0 < t).clamp(1, truth.len() - 1);
        let (p, q) = (truth[i - 1], truth[i]);
        let w = ((t - p.0) / (q.0 - p.0)).clamp(0.0, 1.0);
        (p.1 + w * (q.1 - p.1), p.2 + w * (q.2 - p.2))
    };
    // The fused log (files.md): …, flow_rate_x, flow_rate_y, flow_quality, axes.
    let text = std::fs::read_to_string(&fused).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (ct, cx, cy, cq) = (
        col("t_s"),
        col("flow_rate_x"),
        col("flow_rate_y"),
        col("flow_quality"),
    );
    // From 2 s in (the filters and the slow method's window have settled).
    let t0 = truth[0].0 + 2.0;
    let (mut n, mut valid, mut far, mut wild) = (0usize, 0usize, 0usize, 0usize);
    let mut pairs = [Vec::new(), Vec::new()];
    for l in lines {
        let f: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
        if f[ct] < t0 {
            continue;
        }
        n += 1;
        if f[cq] == 0.0 {
            continue;
        }
        valid += 1;
        let (tx, ty) = at(f[ct]);
        for (k, (got, want)) in [(f[cx], tx), (f[cy], ty)].into_iter().enumerate() {
            pairs[k].push((got, want));
            far += usize::from((got - want).abs() > 0.5);
            wild += usize::from((got - want).abs() > 1.0);
        }
    }
    let mut axes = [(0.0, 0.0, 0.0); 2];
    for (k, p) in pairs.iter().enumerate() {
        let m = p.len() as f64;
        let (mg, mw) = (
            p.iter().map(|x| x.0).sum::<f64>() / m,
            p.iter().map(|x| x.1).sum::<f64>() / m,
        );
        let (mut sgw, mut sgg, mut sww, mut see) = (0.0, 0.0, 0.0, 0.0);
        for (g, w) in p {
            sgw += (g - mg) * (w - mw);
            sgg += (g - mg) * (g - mg);
            sww += (w - mw) * (w - mw);
            see += (g - w) * (g - w);
        }
        let r = sgw / (sgg * sww).sqrt();
        let rms = (see / m).sqrt();
        let gain =
            p.iter().map(|x| x.0 * x.1).sum::<f64>() / p.iter().map(|x| x.1 * x.1).sum::<f64>();
        eprintln!(
            "{tag} axis {k}: r {r:.2}, error rms {rms:.3} rad/s, gain {gain:.2}, truth rms {:.3}",
            (sww / m).sqrt()
        );
        axes[k] = (r, rms, gain);
    }
    (n, valid, far, wild, axes)
}
