//! The `totflow` child process: spawned by the runners, its stdout and stderr read in threads, its
//! port lines waited for, and always killed and reaped (no orphans, whatever happens). Knows nothing
//! of MAVLink or of the truth.

use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, ExitStatus};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

use super::{CheckError, io_err};

/// Kills and reaps the child when dropped (no orphans, whatever happens).
pub(crate) struct Reaper {
    pub child: Option<Child>,
}

impl Reaper {
    pub fn new(child: Child) -> Self {
        Reaper { child: Some(child) }
    }

    /// Waits up to `timeout` for the child to exit; kills it afterwards. Returns its exit status
    /// if it exited by itself.
    pub fn finish(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let mut child = self.child.take()?;
        let start = Instant::now();
        loop {
            match child.try_wait() {
                Ok(Some(st)) => return Some(st),
                Ok(None) if start.elapsed() < timeout => thread::sleep(Duration::from_millis(10)),
                _ => {
                    let _ = child.kill();
                    let _ = child.wait();
                    return None;
                }
            }
        }
    }
}

impl Drop for Reaper {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Stdout lines of a child, read in a thread.
pub(crate) fn line_reader(
    out: impl Read + Send + 'static,
) -> (mpsc::Receiver<String>, thread::JoinHandle<()>) {
    let (tx, rx) = mpsc::channel();
    let h = thread::spawn(move || {
        for line in BufReader::new(out).lines() {
            match line {
                Ok(l) => {
                    if tx.send(l).is_err() {
                        break;
                    }
                }
                Err(_) => break,
            }
        }
    });
    (rx, h)
}

/// The rest of the first line starting with `prefix`, waiting until `deadline`.
pub(crate) fn wait_prefix(
    rx: &mpsc::Receiver<String>,
    prefix: &str,
    deadline: Instant,
    bin: &str,
) -> Result<String, CheckError> {
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) => {
                if let Some(rest) = line.trim().strip_prefix(prefix) {
                    return Ok(rest.trim().to_string());
                }
            }
            Err(_) => {
                return Err(CheckError::Bridge {
                    bin: bin.to_string(),
                    why: format!("did not print '{prefix} …'"),
                });
            }
        }
    }
}

/// Runs `cmd` (stdout and stderr piped) to its end, killing it after `timeout`; returns its stdout
/// lines, or an error with its stderr if it failed.
pub(super) fn run_to_end(
    cmd: &mut Command,
    bin: &str,
    timeout: Duration,
) -> Result<Vec<String>, CheckError> {
    let child = cmd.spawn().map_err(io_err(format!("starting {bin}")))?;
    let mut reaper = Reaper::new(child);
    let (stdout_rx, h1) = match reaper.child.as_mut().and_then(|c| c.stdout.take()) {
        Some(s) => {
            let (rx, h) = line_reader(s);
            (Some(rx), Some(h))
        }
        None => (None, None),
    };
    let (stderr_rx, h2) = match reaper.child.as_mut().and_then(|c| c.stderr.take()) {
        Some(s) => {
            let (rx, h) = line_reader(s);
            (Some(rx), Some(h))
        }
        None => (None, None),
    };
    let status = reaper.finish(timeout);
    for h in [h1, h2].into_iter().flatten() {
        let _ = h.join();
    }
    let stdout: Vec<String> = stdout_rx
        .map(|r| r.try_iter().collect())
        .unwrap_or_default();
    let stderr: Vec<String> = stderr_rx
        .map(|r| r.try_iter().collect())
        .unwrap_or_default();
    match status {
        Some(st) if st.success() => Ok(stdout),
        Some(st) => Err(CheckError::Bridge {
            bin: bin.to_string(),
            why: format!("exited with {st}: {}", stderr.join(" | ")),
        }),
        None => Err(CheckError::Bridge {
            bin: bin.to_string(),
            why: format!("did not finish within {} s (killed)", timeout.as_secs_f64()),
        }),
    }
}
