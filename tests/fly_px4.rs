//! The closed loop against a real PX4 SITL with its SIH physics (`totflow-hil fly --autopilot px4
//! --mission hold`): SIH's vehicle moves, the simulated retinas see its ground move, `totflow` (a
//! separate process) sends `OPTICAL_FLOW_RAD` to PX4's onboard port, and PX4 flies Offboard
//! position setpoints on EKF2's flow-only position (GPS off).
//!
//! Needs the PX4 tree (`$PX4_SITL`, else `../shared/tools/px4` beside the checkout, as CI has it)
//! and root for the private network namespace; without them the test says so and skips. One PX4
//! instance 0 per machine: the harness holds the same lock file as `tests/px4_sitl.rs`.

mod common;

#[test]
fn px4_flies_offboard_on_totflow_flow() {
    let Some(tree) = common::px4_tree_or_skip() else {
        return;
    };
    let report = std::env::temp_dir().join(format!("totflow-fly-px4-{}", std::process::id()));
    let (stdout, row) = common::fly_row(
        &[
            "--autopilot".as_ref(),
            "px4".as_ref(),
            "--mission".as_ref(),
            "hold".as_ref(),
            "--duration".as_ref(),
            "30".as_ref(),
            "--px4".as_ref(),
            tree.as_os_str(),
        ],
        &report,
        "hold",
    );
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
    // flow on both axes: measured (`totflow-hil fly --autopilot px4 --mission hold|box|all`, 12
    // flights) 0.80–0.86 on x and 0.84–0.93 on y; with the mounts given to totflow rotated by
    // 180° 0.08 on x (that run drifted 269 m and PX4 raised a failsafe).
    let fit = common::fly_flow_fit(&stdout, "hold");
    assert!(
        common::fly_flow_signed(&fit),
        "flow vs truth (sign share, r): {fit:?}"
    );
    // It held position on our flow alone, within a bound that catches a broken loop: the
    // issue's target is 0.5 m and the README gives the measured figures (correct 20–60 s holds:
    // 2.1–11.5 m at most; PX4 on its own GPS 1.1–1.5 m); the sign-flipped run drifted 269 m.
    let drift = num(2);
    assert!(drift < 30.0, "hold drift {drift} m: {stdout}");
    assert!(report.join("px4-hold-totflow-top.png").exists());
    let _ = std::fs::remove_dir_all(&report);
}
