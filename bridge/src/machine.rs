//! What the machine takes from the schedule's thread: how long it waited for a CPU, how late its
//! timed waits woke, and what the hypervisor stole from the virtual CPUs ([`Snapshot`]).
//!
//! The schedule's thread sleeps only in short timed waits (a live source's wait for frames, the
//! paced mode's idle). When such a wait returns later than asked, the thread was not running
//! when it should have been, and that is the machine's doing, not a call of the bridge's that
//! blocked: either it woke and waited for a CPU (which `/proc/thread-self/schedstat` also
//! counts) or its virtual CPU was stopped by the hypervisor, which nothing in the guest counts.
//! Measured on this project's 2-core Firecracker VM under `stress-ng --cpu 2`: 5 ms sleeps now
//! and then return after 100–105 ms with no run-queue wait at all (the host taking the virtual
//! CPU for ≈ 100 ms — its scheduling period, we guess; the cause is not visible from inside),
//! and the bridge's schedule skipped that long. The lateness is summed per thread
//! ([`late_ns`]) so that the stall accounting in [`crate::run`] can say how much of a stall the
//! machine took. A virtual CPU stopped while the thread was running is seen by neither: the
//! kernel counts it as steal time (`/proc/stat`), per CPU — on the same VM 0.7 s per CPU in 31 s
//! of `stress-ng --cpu 2` (if the stops last 100 ms, one every 4–5 s on each), and one bridge
//! stall of 153 ms had 56 ms of CPU wait, no late wake-up, and the rest unexplained until the
//! steal was read.

use std::cell::Cell;
use std::time::{Duration, Instant};

/// Lateness within this is the timer's grain and slack, not counted.
const GRACE: Duration = Duration::from_millis(1);

thread_local! {
    static LATE_NS: Cell<u64> = const { Cell::new(0) };
}

/// Sleeps `d` and counts how much longer than `d` (less `GRACE`) it took.
pub fn sleep(d: Duration) {
    let t = Instant::now();
    std::thread::sleep(d);
    note(t.elapsed(), d);
}

/// Counts a wait asked to last `asked` that took `took`.
fn note(took: Duration, asked: Duration) {
    if let Some(late) = took.checked_sub(asked + GRACE) {
        let ns = u64::try_from(late.as_nanos()).unwrap_or(u64::MAX);
        LATE_NS.with(|c| c.set(c.get().saturating_add(ns)));
    }
}

/// Nanoseconds this thread's timed waits have woken late, in all (less `GRACE` each).
pub fn late_ns() -> u64 {
    LATE_NS.with(Cell::get)
}

/// Nanoseconds this thread has spent runnable but waiting for a CPU (Linux schedstat).
fn runqueue_wait_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// CPUs whose steal time is followed (more are not looked at).
const MAX_CPUS: usize = 64;
/// The kernel's clock ticks in `/proc/stat`, µs (USER_HZ is 100 on every Linux ABI).
const TICK_US: i64 = 10_000;

/// Steal time of each CPU, ticks, from `/proc/stat`'s `cpuN` lines (the 8th value).
fn steal_ticks() -> Option<([u64; MAX_CPUS], usize)> {
    let text = std::fs::read_to_string("/proc/stat").ok()?;
    let mut out = [0u64; MAX_CPUS];
    let mut n = 0;
    for l in text.lines() {
        let Some(rest) = l.strip_prefix("cpu") else {
            continue;
        };
        if !rest.starts_with(|c: char| c.is_ascii_digit()) || n == MAX_CPUS {
            continue;
        }
        out[n] = rest.split_whitespace().nth(8)?.parse().ok()?;
        n += 1;
    }
    (n > 0).then_some((out, n))
}

/// The machine's counters at one moment.
#[derive(Clone, Copy, Debug)]
pub struct Snapshot {
    runqueue_ns: Option<u64>,
    late_ns: u64,
    steal: Option<([u64; MAX_CPUS], usize)>,
}

/// What the machine took between two snapshots, µs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Taken {
    /// Runnable, waiting for a CPU (`None`: not measurable here).
    pub cpu_wait_us: Option<i64>,
    /// Timed waits woken late ([`late_ns`]).
    pub late_wake_us: i64,
    /// The most steal time any one CPU had (`None`: not measurable here): an upper bound of what
    /// a stopped virtual CPU took from this thread.
    pub stolen_us: Option<i64>,
}

impl Snapshot {
    /// The counters now, for the calling thread.
    pub fn now() -> Snapshot {
        Snapshot {
            runqueue_ns: runqueue_wait_ns(),
            late_ns: late_ns(),
            steal: steal_ticks(),
        }
    }

    /// What the machine took since `earlier`.
    pub fn since(&self, earlier: &Snapshot) -> Taken {
        let stolen_us = match (self.steal, earlier.steal) {
            (Some((a, n)), Some((b, m))) if n == m => a[..n]
                .iter()
                .zip(&b[..n])
                .map(|(x, y)| x.saturating_sub(*y) as i64 * TICK_US)
                .max(),
            _ => None,
        };
        Taken {
            cpu_wait_us: self
                .runqueue_ns
                .zip(earlier.runqueue_ns)
                .map(|(a, b)| (a.saturating_sub(b) / 1000) as i64),
            late_wake_us: (self.late_ns.saturating_sub(earlier.late_ns) / 1000) as i64,
            stolen_us,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_lateness_beyond_the_grace_counts_per_thread() {
        let before = late_ns();
        note(Duration::from_micros(5_800), Duration::from_millis(5));
        assert_eq!(late_ns(), before, "within the grace");
        note(Duration::from_millis(105), Duration::from_millis(5));
        assert_eq!(late_ns() - before, 99_000_000);
        // Another thread has its own account.
        let other = std::thread::spawn(late_ns).join().unwrap();
        assert_eq!(other, 0);
        // A real sleep is at least as long as asked: it never counts negative.
        let b = late_ns();
        sleep(Duration::from_millis(1));
        assert!(late_ns() >= b);
    }

    #[test]
    fn snapshots_measure_what_was_taken_between_them() {
        let a = Snapshot::now();
        note(Duration::from_millis(30), Duration::from_millis(5));
        let b = Snapshot::now();
        let t = b.since(&a);
        assert_eq!(t.late_wake_us, 24_000);
        if cfg!(target_os = "linux") {
            assert!(t.cpu_wait_us.is_some_and(|w| w >= 0), "{t:?}");
            assert!(t.stolen_us.is_some_and(|s| s >= 0), "{t:?}");
        }
        // Steal of different CPU sets is not compared; a later snapshot never gives less than 0.
        let mut c = b;
        c.steal = c.steal.map(|(s, n)| (s, n + 1));
        assert_eq!(c.since(&a).stolen_us, None);
        assert_eq!(a.since(&b).late_wake_us, 0);
    }
}
