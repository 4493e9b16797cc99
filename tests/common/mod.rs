//! Peers the end-to-end tests need, found or set up by the tests themselves, so that the README's
//! test command passes on a fresh machine with nothing installed by hand.
//!
//! - [`python`]: a Python with pymavlink and MAVProxy — `$TOTFLOW_PYTHON` if set, else `.venv/bin/python`,
//!   created on first use with `python3 -m venv .venv` and `pip install -r
//!   tests/py/requirements.txt` (said on stderr). Safe when several test processes start at once:
//!   one creates the venv under a lock file, the others wait for it;
//! - [`peer_json`]: the JSON a run of that Python's peer (`tests/py/udp_peer.py`) printed, once it
//!   succeeded.
//!
//! Only when that is impossible (no `python3`, no package registry) does a test fail, with a
//! message naming the command that fixes it.
#![allow(dead_code)] // each test binary uses its own subset

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The project's root (the root package's manifest directory).
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn has_pymavlink(py: &Path) -> bool {
    py.exists()
        && Command::new(py)
            // MAVProxy (a real ground station) too: the parameter tests drive it.
            .args(["-c", "import pymavlink.dialects.v20.common, MAVProxy"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
}

fn pid_alive(pid: &str) -> bool {
    Path::new("/proc").join(pid.trim()).exists()
}

/// Holds `.venv.lock` while it lives; a lock left by a dead process is taken over.
struct Lock(PathBuf);

impl Lock {
    fn take(path: PathBuf) -> Result<Lock, String> {
        let t0 = Instant::now();
        loop {
            match OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut f) => {
                    let _ = write!(f, "{}", std::process::id());
                    return Ok(Lock(path));
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let holder = std::fs::read_to_string(&path).unwrap_or_default();
                    if !holder.trim().is_empty() && !pid_alive(&holder) {
                        let _ = std::fs::remove_file(&path);
                        continue;
                    }
                    if t0.elapsed() > Duration::from_secs(600) {
                        return Err(format!(
                            "{} held for 10 min by pid {holder}: remove it if that process is gone",
                            path.display()
                        ));
                    }
                    std::thread::sleep(Duration::from_millis(200));
                }
                Err(e) => return Err(format!("cannot create {}: {e}", path.display())),
            }
        }
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn run(cmd: &mut Command, what: &str) -> Result<(), String> {
    let out = cmd
        .output()
        .map_err(|e| format!("{what}: cannot start: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "{what} failed ({}):\n{}{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ))
    }
}

fn setup_python() -> Result<PathBuf, String> {
    if let Ok(p) = std::env::var("TOTFLOW_PYTHON") {
        let p = PathBuf::from(p);
        return if has_pymavlink(&p) {
            Ok(p)
        } else {
            Err(format!(
                "$TOTFLOW_PYTHON = {} lacks pymavlink or MAVProxy: `{} -m pip install -r tests/py/requirements.txt`",
                p.display(),
                p.display()
            ))
        };
    }
    let root = root();
    let venv = root.join(".venv");
    let py = venv.join("bin/python");
    if has_pymavlink(&py) {
        return Ok(py);
    }
    let _lock = Lock::take(root.join(".venv.lock"))?;
    if has_pymavlink(&py) {
        return Ok(py); // another test process made it while we waited
    }
    let fix = "python3 -m venv .venv && .venv/bin/pip install -r tests/py/requirements.txt";
    eprintln!(
        "totflow tests: no pymavlink + MAVProxy found; setting up {} with tests/py/requirements.txt (once)",
        venv.display()
    );
    if !py.exists() {
        run(
            Command::new("python3").arg("-m").arg("venv").arg(&venv),
            "python3 -m venv .venv",
        )
        .map_err(|e| format!("{e}\nfix: install python3 (with venv), then `{fix}`"))?;
    }
    run(
        Command::new(&py)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
                "-r",
            ])
            .arg(root.join("tests/py/requirements.txt")),
        "pip install -r tests/py/requirements.txt",
    )
    .map_err(|e| format!("{e}\nfix (needs access to PyPI): `{fix}`"))?;
    if has_pymavlink(&py) {
        eprintln!("totflow tests: {} ready", venv.display());
        Ok(py)
    } else {
        Err(format!(
            "pymavlink or MAVProxy still not importable from {}; fix: `{fix}`",
            py.display()
        ))
    }
}

/// What a run of the Python peer (`tests/py/udp_peer.py`) printed, its JSON; panics with its
/// stderr unless it succeeded.
#[track_caller]
pub fn peer_json(out: &Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

/// A Python interpreter with pymavlink (see the module docs). Panics, naming the fix, only when
/// none can be found or made.
pub fn python() -> PathBuf {
    static PY: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    match PY.get_or_init(setup_python) {
        Ok(p) => p.clone(),
        Err(e) => panic!("a Python with pymavlink is needed: {e}"),
    }
}

/// Whether this process may make a network namespace (root and iproute2): the autopilot SITLs run
/// in one of their own.
pub fn can_make_netns() -> bool {
    let name = format!("tfprobe{}", std::process::id());
    let ok = Command::new("ip")
        .args(["netns", "add", &name])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        let _ = Command::new("ip").args(["netns", "del", &name]).status();
    }
    ok
}

/// The `flow vs truth` note of `fly`'s `mission` row: per axis (x, y) the share of the samples
/// with |true flow| ≥ 0.1 rad/s whose sign ours shares, and the correlation r.
pub fn fly_flow_fit(stdout: &str, mission: &str) -> Vec<(f64, f64)> {
    let prefix = format!("{mission}: flow vs truth (quality > 0, above 1 m): ");
    let fit = stdout
        .lines()
        .find_map(|l| l.trim().strip_prefix(prefix.as_str()))
        .unwrap_or_else(|| panic!("no flow fit note: {stdout}"));
    fit.split(", ")
        .map(|axis| {
            let w: Vec<&str> = axis.split_whitespace().collect();
            assert_eq!((w[1], w[3], w[5]), ("gain", "r", "sign"), "{fit}");
            (w[6].parse().unwrap(), w[4].parse().unwrap())
        })
        .collect()
}

/// Whether our flow is signed like the truth on both axes: a sign share ≥ 0.7 where the true
/// flow reached 0.1 rad/s; on an axis where it never did (the share is NaN: a hold so tight the
/// vehicle hardly moved that way — seen under load, 0.25 m of drift) the correlation must be
/// positive (a wrong sign makes it negative).
pub fn fly_flow_signed(fit: &[(f64, f64)]) -> bool {
    fit.len() == 2
        && fit.iter().all(
            |&(sign, r)| {
                if sign.is_nan() { r > 0.0 } else { sign >= 0.7 }
            },
        )
}

/// The PX4 SITL tree (`$PX4_SITL`, else `../shared/tools/px4` beside the checkout when it holds
/// `bin/px4`), with root for its private network namespace; `None` after saying on stderr why
/// the test skips.
pub fn px4_tree_or_skip() -> Option<PathBuf> {
    let tree = std::env::var_os("PX4_SITL").map(PathBuf::from).or_else(|| {
        let p = root().join("../shared/tools/px4");
        p.join("bin/px4").exists().then_some(p)
    });
    let Some(tree) = tree else {
        eprintln!(
            "SKIPPED: no PX4 SITL tree (set $PX4_SITL, or put it at ../shared/tools/px4 with bin/px4 and etc/)"
        );
        return None;
    };
    if !can_make_netns() {
        eprintln!(
            "SKIPPED: `ip netns add` failed (PX4 runs in a private network namespace: needs root and iproute2)"
        );
        return None;
    }
    Some(tree)
}

/// The ArduCopter SITL binary (`$ARDUPILOT_SITL`, else `../shared/tools/ardupilot/arducopter`),
/// with root for its private network namespace; `None` after saying on stderr why the test skips.
pub fn ardupilot_or_skip() -> Option<PathBuf> {
    let bin = std::env::var_os("ARDUPILOT_SITL")
        .map(PathBuf::from)
        .or_else(|| {
            let p = root().join("../shared/tools/ardupilot/arducopter");
            p.exists().then_some(p)
        });
    let Some(bin) = bin else {
        eprintln!(
            "SKIPPED: no ArduCopter SITL binary (set $ARDUPILOT_SITL, or put it at ../shared/tools/ardupilot/arducopter)"
        );
        return None;
    };
    if !can_make_netns() {
        eprintln!(
            "SKIPPED: `ip netns add` failed (the SITL runs in a private network namespace: needs root and iproute2)"
        );
        return None;
    }
    Some(bin)
}

/// Runs `totflow-hil fly ARGS --report REPORT` (with this build's `totflow`), echoes its table,
/// and returns its stdout and the columns of the first row of `mission`:
/// mission sensor drift_max drift_end closure ekf_err flown max_v v_lim max_h fusing healthy%
/// vel_ratio failsafes cpu result.
pub fn fly_row(args: &[&std::ffi::OsStr], report: &Path, mission: &str) -> (String, Vec<String>) {
    let out = Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
        .arg("fly")
        .args(args)
        .arg("--report")
        .arg(report)
        .env("TOTFLOW_BIN", env!("CARGO_BIN_EXE_totflow"))
        .output()
        .expect("totflow-hil runs");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stdout}");
    let row = stdout
        .lines()
        .find(|l| l.starts_with(&format!("{mission} ")))
        .unwrap_or_else(|| panic!("no {mission} row:\n{stdout}\n{stderr}"))
        .split_whitespace()
        .map(str::to_string)
        .collect();
    (stdout, row)
}
