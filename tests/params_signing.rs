//! Parameters over MAVLink and MAVLink 2 signing, end to end: the `totflow` binary as a separate
//! process, driven by pymavlink (`tests/py/params_peer.py`, over UDP) and by MAVProxy, a real
//! ground station (over a pty, its commands typed on its stdin as a user would).
//!
//! Rates are measured from the messages' own `time_usec` (the schedule's clock), never from when a
//! reader saw them, so they hold on a busy machine.

use std::io::{BufRead, BufReader, Write};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver};
use std::thread;
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("totflow-params-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A running `totflow`; killed if the test fails before stopping it.
struct Bridge {
    child: Option<Child>,
    stderr: PathBuf,
    /// Reads stdout after its port line was taken (the summary comes at the end).
    stdout: Option<thread::JoinHandle<String>>,
}

impl Bridge {
    fn start(args: &[&str], dir: &Path, tag: &str) -> Bridge {
        let stderr = dir.join(format!("{tag}.stderr"));
        let child = Command::new(env!("CARGO_BIN_EXE_totflow"))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&stderr).unwrap())
            .spawn()
            .unwrap();
        Bridge {
            child: Some(child),
            stderr,
            stdout: None,
        }
    }

    /// Ctrl-C (SIGINT), then its summary (stdout) and log (stderr).
    fn stop(mut self) -> (String, String) {
        let mut c = self.child.take().unwrap();
        let _ = Command::new("kill")
            .args(["-INT", &c.id().to_string()])
            .status();
        let t0 = Instant::now();
        while c.try_wait().unwrap().is_none() {
            if t0.elapsed() > Duration::from_secs(10) {
                let _ = c.kill();
            }
            thread::sleep(Duration::from_millis(20));
        }
        let out = c.wait_with_output().unwrap();
        let err = std::fs::read_to_string(&self.stderr).unwrap_or_default();
        let mut text = String::from_utf8_lossy(&out.stdout).to_string();
        if let Some(h) = self.stdout.take() {
            text.push_str(&h.join().unwrap_or_default());
        }
        (text, err)
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn peer(args: &[&str]) -> Value {
    let out = Command::new(common::python())
        .arg(common::root().join("tests/py/params_peer.py"))
        .args(args)
        .output()
        .unwrap();
    let js = common::peer_json(&out);
    serde_json::from_str(js.trim()).unwrap_or_else(|e| panic!("{e}: {js}"))
}

fn values(v: &Value) -> Vec<(String, f64)> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["id"].as_str().unwrap().to_string(),
                p["value"].as_f64().unwrap(),
            )
        })
        .collect()
}

fn near(x: &Value, want: f64) -> bool {
    x.as_f64().is_some_and(|x| (x - want).abs() <= 0.005 * want)
}

#[test]
fn parameters_over_mavlink_are_checked_kept_across_restarts_and_a_corrupt_file_is_survived() {
    let dir = tmp_dir("udp");
    let pfile = dir.join("params.toml");
    let pf = pfile.to_str().unwrap();
    let port = free_udp_port();
    let out = format!("udpout:127.0.0.1:{port}");
    let b = Bridge::start(
        &["--out", &out, "--params", pf, "--duration", "60"],
        &dir,
        "a",
    );
    let r = peer(&["params", &port.to_string()]);
    assert_eq!(r["heartbeat_src"], serde_json::json!([1, 192]), "{r}");
    let list = r["list"].as_array().unwrap();
    let names: Vec<&str> = list.iter().map(|p| p["id"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        ["TF_RATE", "TF_MIN_QUAL", "TF_METHOD", "TF_MSGS", "TF_YAW1"],
        "{r}"
    );
    for (i, p) in list.iter().enumerate() {
        assert_eq!(
            (p["index"].as_u64(), p["count"].as_u64()),
            (Some(i as u64), Some(5))
        );
    }
    // REAL32 = 9, INT32 = 6; the command line's values.
    assert_eq!(
        (list[0]["type"].as_u64(), list[0]["value"].as_f64()),
        (Some(9), Some(100.0))
    );
    assert_eq!(
        (list[2]["type"].as_u64(), list[2]["value"].as_f64()),
        (Some(6), Some(1.0))
    );
    assert_eq!(values(&r["set_rate"]), [("TF_RATE".into(), 50.0)]);
    assert!(near(&r["rate_after_set"], 50.0), "{r}");
    // Refused: the current value comes back; an unknown name gets no answer.
    assert_eq!(values(&r["set_rate_too_high"]), [("TF_RATE".into(), 50.0)]);
    assert_eq!(
        values(&r["set_qual_fraction"]),
        [("TF_MIN_QUAL".into(), 20.0)]
    );
    assert!(values(&r["set_unknown"]).is_empty(), "{r}");
    assert_eq!(values(&r["set_min_qual"]), [("TF_MIN_QUAL".into(), 30.0)]);
    let (summary, _) = b.stop();
    assert!(
        summary.contains("2 set, 2 refused, 1 unknown asked"),
        "{summary}"
    );
    let kept = std::fs::read_to_string(&pfile).unwrap();
    assert!(
        kept.contains("TF_RATE = 50.0") && kept.contains("TF_MIN_QUAL = 30"),
        "{kept}"
    );
    assert!(!kept.contains("TF_METHOD"), "never set: not kept: {kept}");

    // A restart keeps what the ground station set, over the command line's --rate.
    let b = Bridge::start(
        &[
            "--out",
            &out,
            "--params",
            pf,
            "--rate",
            "100",
            "--duration",
            "60",
        ],
        &dir,
        "b",
    );
    let r = peer(&["read", &port.to_string(), "TF_RATE"]);
    assert_eq!(values(&r["read"]), [("TF_RATE".into(), 50.0)], "{r}");
    assert!(near(&r["rate"], 50.0), "{r}");
    let (_, log) = b.stop();
    assert!(log.contains("set over MAVLink earlier"), "{log}");

    // A corrupt file: said, not used, the command line's values, and kept aside on the next set.
    std::fs::write(&pfile, "TF_RATE = = 3\n").unwrap();
    let b = Bridge::start(
        &["--out", &out, "--params", pf, "--duration", "60"],
        &dir,
        "c",
    );
    let r = peer(&["read", &port.to_string(), "TF_RATE"]);
    assert_eq!(values(&r["read"]), [("TF_RATE".into(), 100.0)], "{r}");
    assert!(near(&r["rate"], 100.0), "{r}");
    let (_, log) = b.stop();
    assert!(log.contains("is corrupt"), "{log}");
}

#[test]
fn with_a_signing_key_frames_are_signed_and_only_signed_commands_obeyed() {
    let dir = tmp_dir("sign");
    let key = dir.join("key");
    // One word: MAVProxy's `signing key` takes the first word only.
    std::fs::write(&key, "totflow-test-passphrase\n").unwrap();
    let k = key.to_str().unwrap();
    let port = free_udp_port();
    let out = format!("udpout:127.0.0.1:{port}");
    let b = Bridge::start(
        &["--out", &out, "--signing-key", k, "--duration", "60"],
        &dir,
        "a",
    );
    let r = peer(&["signing", &port.to_string(), "totflow-test-passphrase"]);
    assert_eq!(r["heartbeat_signed"], Value::Bool(true), "{r}");
    assert_eq!(r["all_signed"], Value::Bool(true), "{r}");
    assert!(r["frames_1s"].as_u64().unwrap() > 150, "{r}");
    // pymavlink verified every frame with the key.
    assert_eq!(r["badsig"].as_u64(), Some(0), "{r}");
    assert!(r["goodsig"].as_u64().unwrap() > 300, "{r}");
    // Unsigned and forged: no answer, no change. Signed: ACCEPTED (0), 10 Hz.
    assert!(
        r["unsigned_ack"].is_null() && r["forged_ack"].is_null(),
        "{r}"
    );
    assert!(near(&r["rate_after_unsigned"], 100.0), "{r}");
    assert!(near(&r["rate_after_forged"], 100.0), "{r}");
    assert_eq!(
        r["signed_ack"],
        serde_json::json!({"command": 511, "result": 0}),
        "{r}"
    );
    assert!(near(&r["rate_after_signed"], 10.0), "{r}");
    assert!(values(&r["unsigned_param"]).is_empty(), "{r}");
    assert_eq!(
        values(&r["signed_param"]),
        [("TF_MIN_QUAL".into(), 40.0)],
        "{r}"
    );
    let last = r["last_ts"].as_u64().unwrap();
    assert!(last > r["first_ts"].as_u64().unwrap(), "{r}");
    let (summary, log) = b.stop();
    assert!(
        summary.contains("inbound refused: 2 unsigned, 1 bad signature"),
        "{summary}"
    );
    assert!(log.contains("not signed (a signing key is set)"), "{log}");
    // The last timestamp is kept; a restart starts above it even if the clock were behind:
    // pretend the previous run signed a day ahead of this clock.
    let ts_file = dir.join("key.timestamp");
    let kept: u64 = std::fs::read_to_string(&ts_file)
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert!(kept >= last, "{kept} < {last}");
    let ahead = kept + 86_400 * 100_000;
    std::fs::write(&ts_file, format!("{ahead}\n")).unwrap();
    let b = Bridge::start(
        &["--out", &out, "--signing-key", k, "--duration", "60"],
        &dir,
        "b",
    );
    let r = peer(&["first_timestamp", &port.to_string()]);
    assert_eq!(r["signed"], Value::Bool(true), "{r}");
    assert!(r["ts"].as_u64().unwrap() > ahead, "{r} vs {ahead}");
    drop(b);
    // A key file that is not a key: exit 1, naming the file.
    std::fs::write(&key, "").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_totflow"))
        .args(["--signing-key", k, "--duration", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains(k) && err.contains("empty"), "{err}");
}

/// MAVProxy as a user drives it: lines typed on its stdin, its answers read from its stdout.
struct Gcs {
    child: Child,
    stdin: ChildStdin,
    lines: Receiver<String>,
    seen: Vec<String>,
}

impl Gcs {
    fn start(pty: &str, extra: &[&str]) -> Gcs {
        let py = common::python();
        let mavproxy = py.parent().unwrap().join("mavproxy.py");
        let mut child = Command::new(&py)
            .arg(mavproxy)
            .arg(format!("--master={pty},921600"))
            .args(["--source-system", "255", "--target-system", "1"])
            .args(["--target-component", "192", "--no-state"])
            .args(extra)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let stdin = child.stdin.take().unwrap();
        let out = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        Gcs {
            child,
            stdin,
            lines,
            seen: Vec::new(),
        }
    }

    fn say(&mut self, cmd: &str) {
        writeln!(self.stdin, "{cmd}").unwrap();
        self.stdin.flush().unwrap();
    }

    /// The first line from now on containing `what`, within `secs`.
    fn wait_for(&mut self, what: &str, secs: f64) -> Option<String> {
        let end = Instant::now() + Duration::from_secs_f64(secs);
        while let Some(left) = end.checked_duration_since(Instant::now()) {
            match self.lines.recv_timeout(left) {
                Ok(l) => {
                    self.seen.push(l.clone());
                    if l.contains(what) {
                        return Some(l);
                    }
                }
                Err(_) => break,
            }
        }
        None
    }

    fn transcript(&self) -> String {
        self.seen.join("\n")
    }

    /// Waits for a line containing `what`; fails the test with the transcript otherwise.
    #[track_caller]
    fn expect(&mut self, what: &str, secs: f64) {
        if self.wait_for(what, secs).is_none() {
            panic!("no '{what}' within {secs} s:\n{}", self.transcript());
        }
    }

    /// `param set NAME V`, then `param show NAME` until MAVProxy shows V (it shows its cached
    /// value, updated by our PARAM_VALUE).
    #[track_caller]
    fn set_and_see(&mut self, name: &str, v: f64) {
        self.say(&format!("param set {name} {v}"));
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(10) {
            self.say(&format!("param show {name}"));
            if self.wait_for(name, 2.0).and_then(|l| shown(&l, name)) == Some(v) {
                return;
            }
        }
        panic!("{name} never showed {v}:\n{}", self.transcript());
    }
}

impl Drop for Gcs {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The value MAVProxy printed for `name` in a `param show` line (`TF_RATE          50.0`).
fn shown(line: &str, name: &str) -> Option<f64> {
    let rest = line.trim_start_matches("MAV> ").trim().strip_prefix(name)?;
    rest.trim().parse().ok()
}

fn bridge_on_pty(dir: &Path, tag: &str, extra: &[&str]) -> (Bridge, String) {
    let mut args = vec!["--out", "pty", "--duration", "90"];
    args.extend_from_slice(extra);
    let mut b = Bridge::start(&args, dir, tag);
    let out = b.child.as_mut().unwrap().stdout.take().unwrap();
    let mut rd = BufReader::new(out);
    let mut line = String::new();
    loop {
        line.clear();
        assert!(rd.read_line(&mut line).unwrap() > 0, "no OUT PTY line");
        if let Some(p) = line.trim().strip_prefix("OUT PTY") {
            let p = p.trim().to_string();
            // Keep reading stdout (the summary comes at the end).
            b.stdout = Some(thread::spawn(move || {
                let mut s = String::new();
                let _ = std::io::Read::read_to_string(&mut rd, &mut s);
                s
            }));
            return (b, p);
        }
    }
}

#[test]
fn mavproxy_fetches_shows_and_sets_our_parameters_and_needs_the_key_when_one_is_set() {
    let dir = tmp_dir("mavproxy");
    let pfile = dir.join("params.toml");
    let pf = pfile.to_str().unwrap();
    let (b, pty) = bridge_on_pty(&dir, "a", &["--params", pf]);
    let mut g = Gcs::start(&pty, &[]);
    g.expect("Detected vehicle 1:192", 30.0);
    g.say("param fetch");
    g.expect("Received 5 parameters", 15.0);
    g.say("param show TF_RATE");
    let l = g.wait_for("TF_RATE", 5.0).unwrap_or_default();
    assert_eq!(shown(&l, "TF_RATE"), Some(100.0), "{}", g.transcript());
    g.set_and_see("TF_RATE", 50.0);
    // `watch OPTICAL_FLOW`: the stream at 50 Hz now, by its own time_usec.
    g.say("watch OPTICAL_FLOW");
    let mut t_us = Vec::new();
    let t0 = Instant::now();
    while t_us.len() < 60 && t0.elapsed() < Duration::from_secs(15) {
        if let Some(l) = g.wait_for("< OPTICAL_FLOW", 2.0)
            && let Some(t) = l
                .split("time_usec : ")
                .nth(1)
                .and_then(|r| r.split(',').next())
                .and_then(|x| x.trim().parse::<u64>().ok())
        {
            t_us.push(t);
        }
    }
    assert!(t_us.len() >= 60, "{}", g.transcript());
    let steps: Vec<u64> = t_us.windows(2).map(|w| w[1] - w[0]).collect();
    let at_50 = steps.iter().filter(|&&d| d == 20_000).count();
    assert!(at_50 * 10 >= steps.len() * 9, "steps {steps:?}");
    drop(g);
    let (summary, _) = b.stop();
    assert!(summary.contains(", 1 set, 0 refused"), "{summary}");
    assert!(
        std::fs::read_to_string(&pfile)
            .unwrap()
            .contains("TF_RATE = 50.0")
    );

    // With a key: MAVProxy without it gets nothing; with `signing key` it fetches and sets.
    let key = dir.join("key");
    std::fs::write(&key, "totflow-mavproxy-key\n").unwrap();
    let (b, pty) = bridge_on_pty(&dir, "b", &["--signing-key", key.to_str().unwrap()]);
    let mut g = Gcs::start(&pty, &[]);
    g.expect("Detected vehicle 1:192", 30.0);
    g.say("param fetch");
    assert!(
        g.wait_for("Received 5 parameters", 4.0).is_none(),
        "unsigned requests answered: {}",
        g.transcript()
    );
    g.say("signing key totflow-mavproxy-key");
    g.expect("Setup signing key", 5.0);
    g.say("param fetch");
    // Its FTP attempt of the list may still be timing out from before: allow for its retries.
    g.expect("Received 5 parameters", 30.0);
    g.set_and_see("TF_RATE", 25.0);
    drop(g);
    let (summary, _) = b.stop();
    assert!(summary.contains("1 set"), "{summary}");
    let refused: u64 = summary
        .split("inbound refused: ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(refused > 0, "{summary}");
}
