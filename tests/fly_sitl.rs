//! The closed loop against a real ArduCopter SITL (`totflow-hil fly --mission hold`): the SITL's
//! vehicle moves, the simulated retinas see its ground move, `totflow` (a separate process) sends
//! the flow to the SITL's flow port, and ArduCopter flies LOITER on it with GPS off.
//!
//! Needs the SITL binary (`$ARDUPILOT_SITL`, else `../shared/tools/ardupilot/arducopter` beside
//! the checkout, as CI has it) and root for the private network namespace the SITL runs in;
//! without them the test says so and skips.

mod common;

#[test]
fn arducopter_holds_position_on_totflow_flow() {
    let Some(bin) = common::ardupilot_or_skip() else {
        return;
    };
    let report = std::env::temp_dir().join(format!("totflow-fly-{}", std::process::id()));
    let (stdout, row) = common::fly_row(
        &[
            "--mission".as_ref(),
            "hold".as_ref(),
            "--duration".as_ref(),
            "30".as_ref(),
            "--ardupilot".as_ref(),
            bin.as_os_str(),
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
    // The loop closes: ArduPilot fuses our flow, finds the sensor healthy, raises no failsafe.
    assert_eq!(row[10], "yes", "EKF3 fusing optical flow: {stdout}");
    assert!(num(11) >= 99.0, "flow healthy {}%: {stdout}", row[11]);
    assert_eq!(row[13], "0", "failsafes: {stdout}");
    // Our flow follows the true body flow, signed, on both axes (the `flow vs truth` note): of
    // the samples where the true flow on an axis is ≥ 0.1 rad/s, the share ours has the same
    // sign. Measured (`totflow-hil fly --mission hold --duration 30`, 4 runs): 0.85–0.98 on
    // each axis — also in the two where wild messages dragged the correlation r down to
    // 0.18–0.31; with the mounts given to totflow rotated by 180° (both signs wrong) 0.48 / 0.07,
    // by 90° the other way (axes swapped) 0.47 / 0.32.
    let fit = common::fly_flow_fit(&stdout, "hold");
    assert!(
        common::fly_flow_signed(&fit),
        "flow vs truth (sign share, r): {fit:?}"
    );
    // It held position in LOITER on our flow alone. The target is 0.5 m (SITL's ideal
    // sensor: 0.2–0.35 m) and the README and the closing note give the measured figure; this
    // bound catches a broken loop: correct runs drifted 0.65–5.8 m at most (CI's included), the
    // sign-flipped and axis-swapped runs above 189–218 m (they still "fuse", healthy, with no
    // failsafe: ArduPilot does not notice).
    let drift = num(2);
    assert!(drift < 20.0, "hold drift {drift} m: {stdout}");
    assert!(report.join("hold-totflow-top.png").exists());
    let _ = std::fs::remove_dir_all(&report);
}

/// The sign check on `fly`'s `flow vs truth` note, without a SITL: a tight hold whose y flow
/// never reached 0.1 rad/s (sign share NaN) passes on its positive correlation; wrong signs fail
/// either way.
#[test]
fn the_flow_sign_check_reads_the_fit_note() {
    let note = |x: &str, y: &str| {
        format!(
            "hold     totflow  0.25\n  hold: flow vs truth (quality > 0, above 1 m): x {x}, y {y}\n"
        )
    };
    let ok = |x: &str, y: &str| common::fly_flow_signed(&common::fly_flow_fit(&note(x, y), "hold"));
    assert!(ok(
        "gain 0.79 r 0.69 sign 0.88",
        "gain 0.86 r 0.72 sign NaN"
    ));
    assert!(ok(
        "gain 0.79 r 0.69 sign 0.88",
        "gain 0.86 r 0.72 sign 0.91"
    ));
    // The mounts rotated by 180°: both signs wrong.
    assert!(!ok(
        "gain -0.7 r -0.6 sign 0.48",
        "gain -0.8 r -0.5 sign 0.07"
    ));
    // No sign share and a negative correlation, or no correlation either.
    assert!(!ok(
        "gain 0.79 r 0.69 sign 0.88",
        "gain -0.5 r -0.40 sign NaN"
    ));
    assert!(!ok("gain 0.79 r 0.69 sign 0.88", "gain NaN r NaN sign NaN"));
}
