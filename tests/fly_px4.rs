//! The closed loop against a real PX4 SITL with its SIH physics (`totflow-hil fly --autopilot px4
//! --mission hold`): SIH's vehicle moves, the simulated retinas see its ground move, `totflow` (a
//! separate process) sends `OPTICAL_FLOW_RAD` to PX4's onboard port, and PX4 flies Offboard
//! position setpoints on EKF2's flow-only position (GPS off).
//!
//! Needs the PX4 tree (`$PX4_SITL`, else `../shared/tools/px4` beside the checkout, as CI has it)
//! and root for the private network namespace; without them the test says so and skips. One PX4
//! instance 0 per machine: the harness holds the same lock file as `tests/px4_sitl.rs`.

mod common;

use std::path::PathBuf;
use std::process::Command;

fn px4() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("PX4_SITL") {
        return Some(PathBuf::from(p));
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/tools/px4");
    p.join("bin/px4").exists().then_some(p)
}

#[test]
fn px4_flies_offboard_on_totflow_flow() {
    let Some(tree) = px4() else {
        eprintln!(
            "SKIPPED: no PX4 SITL tree (set $PX4_SITL, or put it at ../shared/tools/px4 with bin/px4 and etc/)"
        );
        return;
    };
    if !common::can_make_netns() {
        eprintln!(
            "SKIPPED: `ip netns add` failed (PX4 runs in a private network namespace: needs root and iproute2)"
        );
        return;
    }
    let report = std::env::temp_dir().join(format!("totflow-fly-px4-{}", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
        .args([
            "fly",
            "--autopilot",
            "px4",
            "--mission",
            "hold",
            "--duration",
            "30",
            "--px4",
        ])
        .arg(&tree)
        .arg("--report")
        .arg(&report)
        .env("TOTFLOW_BIN", env!("CARGO_BIN_EXE_totflow"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    eprintln!("{stdout}");
    let row: Vec<&str> = stdout
        .lines()
        .find(|l| l.starts_with("hold "))
        .unwrap_or_else(|| panic!("no hold row:\n{stdout}\n{stderr}"))
        .split_whitespace()
        .collect();
    // mission sensor drift_max drift_end closure ekf_err flown max_v v_lim max_h fusing healthy%
    // vel_ratio failsafes cpu result
    assert_eq!(row[1], "totflow");
    let num = |i: usize| {
        row[i]
            .parse::<f64>()
            .unwrap_or_else(|_| panic!("column {i}: {row:?}"))
    };
    // The loop closes: EKF2 fuses our flow (`cs_opt_flow` in its estimator_status_flags) and
    // PX4 raises no failsafe. "healthy" is the share of polls fusing with no flow rejection
    // (landing excluded): measured 86–100 % in correct runs (PX4 rejects a few of our hover
    // samples), so this only asks that it fuses, unrejected, most of the time.
    assert_eq!(row[10], "yes", "cs_opt_flow never seen: {stdout}");
    assert!(
        num(11) >= 50.0,
        "flow healthy (fused, not rejected) {}% of polls: {stdout}",
        row[11]
    );
    assert_eq!(row[13], "0", "failsafes: {stdout}");
    // Our flow, as PX4 took it (its own OPTICAL_FLOW_RAD stream), is signed like the true body
    // flow on both axes: measured (`totflow-hil fly --autopilot px4 --mission hold|box|all`, 9
    // flights) 0.80–0.86 on x and 0.84–0.93 on y; with the mounts given to totflow rotated by
    // 180° 0.08 on x (that run drifted 269 m and PX4 raised a failsafe).
    let sign = common::fly_flow_signs(&stdout, "hold");
    assert!(
        sign.len() == 2 && sign.iter().all(|&s| s >= 0.7),
        "flow vs truth sign shares: {sign:?}"
    );
    // It held position on our flow alone, within a bound that catches a broken loop: the
    // issue's target is 0.5 m and the README gives the measured figures (correct 20–60 s holds:
    // 2.1–11.5 m at most; PX4 on its own GPS 1.1–1.5 m); the sign-flipped run drifted 269 m.
    let drift = num(2);
    assert!(drift < 30.0, "hold drift {drift} m: {stdout}");
    assert!(report.join("px4-hold-totflow-top.png").exists());
    let _ = std::fs::remove_dir_all(&report);
}
