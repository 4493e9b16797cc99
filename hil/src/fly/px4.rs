//! PX4 as the closed loop's peer: its SITL with the built-in SIH physics (`../shared/tools/px4`),
//! started and stopped as a child process, and its own view of our flow read through its
//! `listener` client.
//!
//! PX4's module commands (`px4-listener`, `px4-param`, …) are links to the one `px4` binary,
//! which dispatches on its name; a tree copied without links has 3-byte files saying "px4"
//! instead, so the run builds a `bin/` of real links in its working directory. Only one
//! instance 0 may run per machine (PX4 locks `/tmp/px4_lock-0` and `/tmp/px4-sock-0` whatever
//! the network namespace): the harness holds [`INSTANCE_LOCK`] for as long as its PX4 runs, the
//! same lock the project's tests take.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::sitl::{PeerError, TempDir, stop};

/// The lock file every user of PX4 instance 0 in this project holds (`std::fs::File::lock`).
pub const INSTANCE_LOCK: &str = "totflow-px4-instance0.lock";
/// UDP port PX4's GCS link (its own port 18570 for instance 0) sends to: the harness binds it.
pub const GCS_LOCAL_PORT: u16 = 14550;
/// UDP port of PX4's onboard link (instance 0): where a peripheral such as `totflow` sends.
pub const ONBOARD_PORT: u16 = 14580;

/// PX4 custom modes as its HEARTBEAT reports them (main mode << 16 | sub mode << 24).
pub mod mode {
    /// Offboard (setpoints from the harness): main mode 6.
    pub const OFFBOARD: u32 = 6 << 16;
    /// The main mode of a custom mode.
    pub fn main(custom: u32) -> u32 {
        (custom >> 16) & 0xff
    }
}

/// The PX4 tree: `explicit`, else `$PX4_SITL`, else `../shared/tools/px4` relative to the working
/// directory or to the executable's workspace, when it holds `bin/px4` and `etc/`.
pub fn find_px4(explicit: Option<&Path>) -> Option<PathBuf> {
    super::sitl::find_peer(
        explicit,
        "PX4_SITL",
        Path::new("../shared/tools/px4"),
        |p| p.join("bin/px4").exists() && p.join("etc").is_dir(),
    )
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PeerError + '_ {
    move |source| PeerError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// A `bin/` of real links to the tree's module commands, in `work`.
fn module_links(px4: &Path, work: &Path) -> Result<PathBuf, PeerError> {
    let bin = work.join("bin");
    fs::create_dir_all(&bin).map_err(io(&bin))?;
    let src = px4.join("bin");
    let main = fs::canonicalize(src.join("px4")).map_err(io(&src))?;
    for e in fs::read_dir(&src).map_err(io(&src))? {
        let e = e.map_err(io(&src))?;
        let name = e.file_name();
        let p = e.path();
        let text = fs::read(&p).unwrap_or_default();
        let target = if name == "px4"
            || (text.len() < 16 && String::from_utf8_lossy(&text).trim() == "px4")
        {
            main.clone()
        } else {
            fs::canonicalize(&p).unwrap_or(p)
        };
        let link = bin.join(&name);
        std::os::unix::fs::symlink(&target, &link).map_err(io(&link))?;
    }
    Ok(bin)
}

/// A running PX4 SITL (SIH quadrotor X), shut down and its directory removed on drop.
pub struct Px4 {
    child: Child,
    dir: TempDir,
    bin: PathBuf,
    _lock: fs::File,
}

impl Px4 {
    /// Starts the tree's `px4` in a fresh working directory with `params` (given as
    /// `PX4_PARAM_*` environment, which its startup script applies after the airframe's
    /// defaults). Waits for instance 0's lock first (up to 15 min, or until a signal).
    pub fn start(tree: &Path, params: &[(&str, f64)]) -> Result<Px4, PeerError> {
        let lock_path = std::env::temp_dir().join(INSTANCE_LOCK);
        let lock = fs::File::create(&lock_path).map_err(io(&lock_path))?;
        let t0 = Instant::now();
        let patience = Duration::from_secs(900);
        loop {
            match lock.try_lock() {
                Ok(()) => break,
                Err(fs::TryLockError::WouldBlock)
                    if t0.elapsed() < patience
                        && !super::STOP.load(std::sync::atomic::Ordering::Relaxed) =>
                {
                    std::thread::sleep(Duration::from_millis(200));
                }
                Err(fs::TryLockError::WouldBlock) => {
                    return Err(PeerError::Command {
                        what: format!("waiting for {}", lock_path.display()),
                        why: format!(
                            "another PX4 instance 0 of this project (a test or a fly run) held it for {:.0} s; one instance 0 per machine",
                            t0.elapsed().as_secs_f64()
                        ),
                    });
                }
                Err(fs::TryLockError::Error(e)) => {
                    return Err(PeerError::Io {
                        path: lock_path.display().to_string(),
                        source: e,
                    });
                }
            }
        }
        let dir = TempDir::new("px4")?;
        let bin = module_links(tree, dir.path())?;
        let log_path = dir.path().join("px4.log");
        let log = fs::File::create(&log_path).map_err(io(&log_path))?;
        let log2 = log.try_clone().map_err(io(&log_path))?;
        let path = format!(
            "{}:{}",
            bin.display(),
            std::env::var("PATH").unwrap_or_default()
        );
        let mut cmd = Command::new(bin.join("px4"));
        cmd.arg("-d")
            .arg(tree.join("etc"))
            .arg("-w")
            .arg(dir.path())
            .current_dir(dir.path())
            .env("HEADLESS", "1")
            .env("PX4_SIM_MODEL", "sihsim_quadx")
            .env("PX4_SIMULATOR", "sihsim")
            .env("PATH", path);
        for (k, v) in params {
            cmd.env(format!("PX4_PARAM_{k}"), format!("{v}"));
        }
        let child = cmd
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log2)
            .spawn()
            .map_err(|e| PeerError::Command {
                what: format!("starting PX4 {}", tree.join("bin/px4").display()),
                why: e.to_string(),
            })?;
        Ok(Px4 {
            child,
            dir,
            bin,
            _lock: lock,
        })
    }

    /// Its console log's last `lines` lines.
    pub fn log_tail(&self, lines: usize) -> String {
        let text = fs::read_to_string(self.dir.path().join("px4.log")).unwrap_or_default();
        let v: Vec<&str> = text.lines().collect();
        v[v.len().saturating_sub(lines)..].join("\n")
    }

    /// Its process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Whether it still runs.
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Polls `estimator_status_flags` every `every` in a thread until the returned handle drops.
    pub fn watch_flags(&self, every: Duration) -> FlagWatch {
        let shared = Arc::new(Mutex::new(FlagCounts::default()));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (s, st, bin) = (shared.clone(), stop.clone(), self.bin.clone());
        let thread = std::thread::spawn(move || {
            while !st.load(std::sync::atomic::Ordering::Relaxed) {
                let fields = listen(&bin, "estimator_status_flags");
                if !fields.is_empty() {
                    let mut c = s.lock().unwrap_or_else(|p| p.into_inner());
                    c.take(&fields);
                }
                std::thread::sleep(every);
            }
        });
        FlagWatch {
            shared,
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for Px4 {
    fn drop(&mut self) {
        let _ = run_bounded(
            Command::new(self.bin.join("px4-shutdown")),
            Duration::from_secs(3),
        );
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(5) {
            if matches!(self.child.try_wait(), Ok(Some(_))) {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = stop(&mut self.child, Duration::from_secs(2));
    }
}

/// One `listener TOPIC -n 1` print as (field, value) pairs (empty when it printed nothing).
pub fn listen(bin: &Path, topic: &str) -> Vec<(String, String)> {
    let mut cmd = Command::new(bin.join("px4-listener"));
    cmd.args([topic, "-n", "1"]);
    run_bounded(cmd, Duration::from_secs(5))
        .map(|out| parse_listener(&out))
        .unwrap_or_default()
}

/// Runs `cmd` (stdin closed, stderr dropped) and returns its stdout, or `None` when it could not
/// start or did not finish within `deadline` (then it is killed): a wedged PX4 server must not
/// hang the harness.
fn run_bounded(mut cmd: Command, deadline: Duration) -> Option<String> {
    use std::io::Read;
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .ok()?;
    let mut stdout = child.stdout.take()?;
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stdout.read_to_string(&mut s);
        s
    });
    let t0 = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(_)) => break,
            Ok(None) if t0.elapsed() < deadline => std::thread::sleep(Duration::from_millis(20)),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                return None;
            }
        }
    }
    reader.join().ok()
}

/// `name: value` lines of a `listener` print.
pub fn parse_listener(text: &str) -> Vec<(String, String)> {
    text.lines()
        .filter_map(|l| {
            let (k, v) = l.split_once(':')?;
            let k = k.trim();
            (!k.is_empty() && !k.contains(' ')).then(|| (k.to_string(), v.trim().to_string()))
        })
        .collect()
}

/// What the polls of `estimator_status_flags` saw.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FlagCounts {
    /// Polls answered.
    pub polls: u64,
    /// Polls with `cs_opt_flow: True` (EKF2 fusing optical flow).
    pub fusing: u64,
    /// Polls with a `reject_optflow_*` or `fs_bad_optflow_*` flag set.
    pub rejecting: u64,
    /// Polls fusing with no such flag: the flow sensor healthy.
    pub clean: u64,
    /// Those flags' names, once each.
    pub rejections: Vec<String>,
}

impl FlagCounts {
    /// Counts one print.
    pub fn take(&mut self, fields: &[(String, String)]) {
        self.polls += 1;
        let is = |v: &str| v.eq_ignore_ascii_case("true");
        let fusing = fields.iter().any(|(k, v)| k == "cs_opt_flow" && is(v));
        if fusing {
            self.fusing += 1;
        }
        let bad: Vec<&String> = fields
            .iter()
            .filter(|(k, v)| {
                (k.starts_with("reject_optflow") || k.starts_with("fs_bad_optflow")) && is(v)
            })
            .map(|(k, _)| k)
            .collect();
        if !bad.is_empty() {
            self.rejecting += 1;
        } else if fusing {
            self.clean += 1;
        }
        for k in bad {
            if !self.rejections.contains(k) {
                self.rejections.push(k.clone());
            }
        }
    }
}

/// A running poll of `estimator_status_flags` ([`Px4::watch_flags`]); stops on drop.
pub struct FlagWatch {
    shared: Arc<Mutex<FlagCounts>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FlagWatch {
    /// The counts so far.
    pub fn counts(&self) -> FlagCounts {
        self.shared
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Starts counting afresh (from the moment the mission is judged).
    pub fn reset(&self) {
        *self.shared.lock().unwrap_or_else(|p| p.into_inner()) = FlagCounts::default();
    }
}

impl Drop for FlagWatch {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        // At most one bounded `listener` run and one poll interval.
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listener_prints_count_fusing_and_rejections() {
        let print = "TOPIC: estimator_status_flags\n estimator_status_flags\n    timestamp: 123 (0.004 seconds ago)\n    cs_opt_flow: True\n    cs_gps: False\n    reject_optflow_x: False\n    fs_bad_optflow_x: True\n";
        let f = parse_listener(print);
        assert!(f.iter().any(|(k, v)| k == "cs_opt_flow" && v == "True"));
        let mut c = FlagCounts::default();
        c.take(&f);
        c.take(&parse_listener(
            "    cs_opt_flow: False\n    reject_optflow_x: False\n",
        ));
        assert_eq!(c.polls, 2);
        assert_eq!(c.fusing, 1);
        assert_eq!(c.rejecting, 1);
        // The first poll fused but with a rejection, the second did not fuse: none clean.
        assert_eq!(c.clean, 0);
        c.take(&parse_listener(
            "    cs_opt_flow: True\n    reject_optflow_y: False\n",
        ));
        assert_eq!((c.polls, c.fusing, c.clean), (3, 2, 1));
        assert_eq!(c.rejections, vec!["fs_bad_optflow_x".to_string()]);
    }

    #[test]
    fn custom_modes_give_their_main_mode() {
        // What PX4's HEARTBEAT said in Offboard, Position, Altitude and Hold (measured).
        assert_eq!(mode::OFFBOARD, 0x60000);
        assert_eq!(mode::main(0x60000), 6);
        assert_eq!(mode::main(0x30000), 3);
        assert_eq!(mode::main(0x20000), 2);
        assert_eq!(mode::main(0x3040000), 4);
    }
}
