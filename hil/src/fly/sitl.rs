//! The peers of the closed loop as child processes: an ArduCopter SITL and the `totflow` bridge,
//! and the private network namespace they run in.
//!
//! The SITL binds TCP and UDP sockets on every interface; `fly` therefore re-executes itself
//! inside a fresh, loopback-only network namespace (`ip netns`, root) and starts everything
//! there, so nothing is reachable from outside and two runs cannot collide on ports. Processes
//! are ended by PID (SIGTERM, then SIGKILL), the namespace deleted (after killing anything left
//! in it) and the temporary directories removed, whatever way the run ends.

use std::ffi::OsString;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The environment variable that tells a re-executed `fly` it runs in its private namespace.
pub const NETNS_ENV: &str = "TOTFLOW_FLY_NETNS";

/// Errors of the peers.
#[derive(Debug, thiserror::Error)]
pub enum PeerError {
    /// A command failed or could not start.
    #[error("{what}: {why}")]
    Command {
        /// What was run.
        what: String,
        /// Why it failed.
        why: String,
    },
    /// File or directory trouble.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// The error.
        source: std::io::Error,
    },
}

fn run(cmd: &mut Command, what: &str) -> Result<(), PeerError> {
    let out = cmd.output().map_err(|e| PeerError::Command {
        what: what.into(),
        why: e.to_string(),
    })?;
    if out.status.success() {
        Ok(())
    } else {
        Err(PeerError::Command {
            what: what.into(),
            why: format!(
                "{} {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        })
    }
}

/// Sends SIGTERM (via `kill`, std has only SIGKILL), waits up to `grace`, then SIGKILL.
pub fn stop(child: &mut Child, grace: Duration) -> Option<ExitStatus> {
    if let Ok(Some(s)) = child.try_wait() {
        return Some(s);
    }
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .stderr(Stdio::null())
        .status();
    let t0 = Instant::now();
    while t0.elapsed() < grace {
        if let Ok(Some(s)) = child.try_wait() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    child.wait().ok()
}

/// A private, loopback-only network namespace, deleted (with whatever still runs in it) on drop.
pub struct Netns {
    name: String,
}

impl Netns {
    /// Creates `tffly<pid>` with `lo` up. Needs root and iproute2.
    pub fn create() -> Result<Netns, PeerError> {
        let name = format!("tffly{}", std::process::id());
        run(
            Command::new("ip").args(["netns", "add", &name]),
            "ip netns add (a private network namespace needs root and iproute2; --no-netns runs on the host's loopback instead)",
        )?;
        let ns = Netns { name };
        run(
            Command::new("ip").args(["netns", "exec", &ns.name, "ip", "link", "set", "lo", "up"]),
            "ip link set lo up in the namespace",
        )?;
        Ok(ns)
    }

    /// Its name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// A command that runs `program` inside the namespace.
    pub fn command(&self, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.name]).arg(program);
        c
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        // Anything left in the namespace (a child of a killed run) is ended first.
        if let Ok(out) = Command::new("ip")
            .args(["netns", "pids", &self.name])
            .output()
        {
            for pid in String::from_utf8_lossy(&out.stdout).split_whitespace() {
                let _ = Command::new("kill").args(["-KILL", pid]).status();
            }
        }
        let _ = Command::new("ip")
            .args(["netns", "del", &self.name])
            .stderr(Stdio::null())
            .status();
    }
}

/// Runs this executable again with `args` inside a fresh private namespace and returns its exit
/// status; Ctrl-C/SIGTERM end the child (and everything in the namespace) cleanly.
pub fn reexec_in_netns(args: &[OsString]) -> Result<ExitStatus, PeerError> {
    let exe = std::env::current_exe().map_err(|e| PeerError::Command {
        what: "finding the running executable".into(),
        why: e.to_string(),
    })?;
    let ns = Netns::create()?;
    let mut child = ns
        .command(&exe)
        .args(args)
        .env(NETNS_ENV, ns.name())
        .spawn()
        .map_err(|e| PeerError::Command {
            what: format!("ip netns exec {} {}", ns.name(), exe.display()),
            why: e.to_string(),
        })?;
    let stop_flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let f = stop_flag.clone();
    let _ = ctrlc::set_handler(move || f.store(true, std::sync::atomic::Ordering::Relaxed));
    loop {
        if let Ok(Some(s)) = child.try_wait() {
            return Ok(s);
        }
        if stop_flag.load(std::sync::atomic::Ordering::Relaxed) {
            // The inner run stops its own children on SIGTERM and prints what it has.
            if let Some(s) = stop(&mut child, Duration::from_secs(10)) {
                return Ok(s);
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A temporary directory, removed on drop.
pub struct TempDir(PathBuf);

impl TempDir {
    /// A new directory under the system's temporary directory.
    pub fn new(label: &str) -> Result<TempDir, PeerError> {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let p = std::env::temp_dir().join(format!("totflow-{label}-{}-{n}", std::process::id()));
        fs::create_dir_all(&p).map_err(|source| PeerError::Io {
            path: p.display().to_string(),
            source,
        })?;
        Ok(TempDir(p))
    }

    /// Its path.
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

/// TCP port of the SITL's GCS link (`--serial0`).
pub const GCS_PORT: u16 = 5760;
/// TCP port of the SITL serial port the flow sensor connects to (`--serial1`, `FLOW_TYPE 5`).
pub const FLOW_PORT: u16 = 5762;

/// A running ArduCopter SITL, stopped and its directory removed on drop.
pub struct Sitl {
    child: Child,
    dir: TempDir,
    /// `--speedup` it runs at.
    pub speedup: f64,
}

impl Sitl {
    /// Starts `binary` with its defaults file beside it (`copter.parm`, when present) plus
    /// `params`, wiping stored parameters; GCS on `GCS_PORT`, the sensor's port on
    /// `FLOW_PORT`. Its console output goes to `sitl.log` in its directory.
    pub fn start(binary: &Path, params: &[(&str, f64)]) -> Result<Sitl, PeerError> {
        let dir = TempDir::new("sitl")?;
        let extra = dir.path().join("extra.parm");
        let text: String = params.iter().map(|(k, v)| format!("{k} {v}\n")).collect();
        fs::write(&extra, text).map_err(|source| PeerError::Io {
            path: extra.display().to_string(),
            source,
        })?;
        let mut defaults = Vec::new();
        if let Some(p) = binary.parent().map(|d| d.join("copter.parm"))
            && p.exists()
        {
            defaults.push(p.display().to_string());
        }
        defaults.push(extra.display().to_string());
        let log =
            fs::File::create(dir.path().join("sitl.log")).map_err(|source| PeerError::Io {
                path: dir.path().display().to_string(),
                source,
            })?;
        let log2 = log.try_clone().map_err(|source| PeerError::Io {
            path: "sitl.log".into(),
            source,
        })?;
        let child = Command::new(binary)
            .current_dir(dir.path())
            .args([
                "--model",
                "+",
                "--speedup",
                "1",
                "--sim-address=127.0.0.1",
                "-I0",
                "-w",
            ])
            .arg("--defaults")
            .arg(defaults.join(","))
            .args(["--serial0", &format!("tcp:{GCS_PORT}")])
            .args(["--serial1", &format!("tcp:{FLOW_PORT}")])
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log2)
            .spawn()
            .map_err(|e| PeerError::Command {
                what: format!("starting the SITL {}", binary.display()),
                why: e.to_string(),
            })?;
        Ok(Sitl {
            child,
            dir,
            speedup: 1.0,
        })
    }

    /// Its console log so far (for error messages).
    pub fn log_tail(&self, lines: usize) -> String {
        let text = fs::read_to_string(self.dir.path().join("sitl.log")).unwrap_or_default();
        let v: Vec<&str> = text.lines().collect();
        v[v.len().saturating_sub(lines)..].join("\n")
    }

    /// Its process id.
    pub fn pid(&self) -> Option<u32> {
        Some(self.child.id())
    }

    /// Whether it still runs.
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for Sitl {
    fn drop(&mut self) {
        let _ = stop(&mut self.child, Duration::from_secs(3));
    }
}

/// The SITL binary: `explicit`, else `$ARDUPILOT_SITL`, else `../shared/tools/ardupilot/arducopter`
/// relative to the working directory or to the executable's workspace, when present.
pub fn find_sitl(explicit: Option<&Path>) -> Option<PathBuf> {
    find_peer(
        explicit,
        "ARDUPILOT_SITL",
        Path::new("../shared/tools/ardupilot/arducopter"),
        Path::exists,
    )
}

/// A peer's path, absolute (peers run in their own working directories): `explicit`, else the
/// environment variable `env`, else `rel` relative to the working directory or to the
/// executable's workspace when `usable` says it is there.
pub fn find_peer(
    explicit: Option<&Path>,
    env: &str,
    rel: &Path,
    usable: fn(&Path) -> bool,
) -> Option<PathBuf> {
    let abs = |p: PathBuf| fs::canonicalize(&p).unwrap_or(p);
    if let Some(p) = explicit {
        return Some(abs(p.to_path_buf()));
    }
    if let Some(p) = std::env::var_os(env) {
        return Some(abs(PathBuf::from(p)));
    }
    let mut candidates = vec![rel.to_path_buf()];
    // target/release/totflow-hil → the workspace root is three levels up.
    if let Ok(exe) = std::env::current_exe()
        && let Some(root) = exe.ancestors().nth(3)
    {
        candidates.push(root.join(rel));
    }
    candidates.into_iter().find(|p| usable(p)).map(abs)
}
