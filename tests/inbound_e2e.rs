//! A hostile or broken autopilot-side peer (issue: NaN and 1e30 body rates reached the wire):
//! over UDP, pymavlink sends ATTITUDE / HIGHRES_IMU / SCALED_IMU / DISTANCE_SENSOR with NaN, ±inf,
//! 1e30, rail and out-of-range values while `totflow` streams a replay; every OPTICAL_FLOW and
//! OPTICAL_FLOW_RAD field pymavlink decodes must be finite and in range, and the summary must
//! count the refusals.

use std::process::{Command, Stdio};
use std::time::Duration;

mod common;

#[test]
fn garbage_body_rates_and_distances_never_reach_the_wire() {
    let dir = std::env::temp_dir().join(format!("totflow-inbound-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let replay = dir.join("reverse.csv");
    let st = Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
        .args(["sim", "--scenario", "reverse", "--duration", "6", "--out"])
        .arg(&replay)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = sock.local_addr().unwrap().port();
    drop(sock);
    let py = Command::new(common::python())
        .arg(common::root().join("tests/py/udp_peer.py"))
        .args(["hostile", &port.to_string(), "6"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let out = Command::new(env!("CARGO_BIN_EXE_totflow"))
        .arg("--source")
        .arg(format!("replay:{}", replay.display()))
        .args(["--duration", "5", "--out"])
        .arg(format!("udpout:127.0.0.1:{port}"))
        .output()
        .unwrap();
    let summary = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{summary}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let js = common::peer_json(&py.wait_with_output().unwrap());
    // Non-finite values are printed as strings ('nan', 'inf'): none may appear.
    for bad in ["nan", "inf"] {
        assert!(
            !js.contains(&format!("\"{bad}\"")) && !js.contains(&format!("\"-{bad}\"")),
            "{bad} on the wire"
        );
    }
    let num_list = |field: &str| -> Vec<f64> {
        let key = format!("\"{field}\": ");
        js.match_indices(&key)
            .filter_map(|(i, _)| {
                let rest = &js[i + key.len()..];
                let end = rest.find([',', '}']).unwrap_or(rest.len());
                rest[..end].trim().parse().ok()
            })
            .collect()
    };
    let rates: Vec<f64> = num_list("flow_rate_x")
        .into_iter()
        .chain(num_list("flow_rate_y"))
        .collect();
    assert!(rates.len() > 2 * 400, "{} flow rates decoded", rates.len());
    assert!(
        rates.iter().all(|r| r.abs() <= 60.0),
        "a flow rate beyond 60 rad/s"
    );
    // The retina measures ±1.7 rad/s at most in `reverse`; the unmeasured axis must not be filled
    // from refused rates: everything stays a physical flow.
    assert!(
        rates.iter().all(|r| r.abs() < 5.0),
        "max {:?}",
        rates.iter().cloned().fold(0.0, f64::max)
    );
    for d in num_list("ground_distance")
        .into_iter()
        .chain(num_list("distance"))
    {
        assert!(d == -1.0, "a refused distance was used: {d}");
    }
    for c in num_list("flow_comp_m_x")
        .into_iter()
        .chain(num_list("flow_comp_m_y"))
    {
        assert!(c == 0.0, "flow_comp with no valid distance: {c}");
    }
    // The integrals are of a physical flow (below the 5 rad/s above) over their own interval:
    // one that stretched over a stall of a busy machine (the intervals tile time) holds more,
    // never a refused rate's.
    let times = num_list("integration_time_us");
    for axis in ["integrated_x", "integrated_y"] {
        let ints = num_list(axis);
        assert_eq!(ints.len(), times.len(), "{axis}");
        for (i, t) in ints.iter().zip(&times) {
            assert!(i.abs() <= 5.0 * t * 1e-6, "{axis} {i} over {t} µs");
        }
    }
    assert!(
        num_list("integration_time_us")
            .iter()
            .all(|&t| t > 0.0 && t <= 1e6)
    );
    // The summary counts what was refused, per kind.
    let line = summary
        .lines()
        .find(|l| l.contains("inbound refused"))
        .unwrap_or_else(|| panic!("no refusal line in\n{summary}"));
    let counts: Vec<u64> = line
        .split_whitespace()
        .filter_map(|w| w.parse().ok())
        .collect();
    assert_eq!(counts.len(), 4, "{line}");
    assert!(
        counts.iter().all(|&c| c > 10),
        "every kind refused repeatedly: {line}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
