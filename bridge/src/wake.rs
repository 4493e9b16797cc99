//! Timed waits that measure how late they wake.
//!
//! The schedule's thread sleeps only in short timed waits (a live source's wait for frames, the
//! paced mode's idle). When such a wait returns later than asked, the thread was not running
//! when it should have been, and that is the machine's doing, not a call of the bridge's that
//! blocked: either it woke and waited for a CPU (which `/proc/thread-self/schedstat` also
//! counts) or its virtual CPU was stopped by the hypervisor, which nothing in the guest counts.
//! Measured on this project's 2-core Firecracker VM under `stress-ng --cpu 2`: 5 ms sleeps now
//! and then return after 100–105 ms with no run-queue wait at all (a whole 100 ms quota period
//! of the host), and the bridge's schedule skipped that long. The lateness is summed per thread
//! ([`late_ns`]) so that the stall accounting in [`crate::run`] can say how much of a stall the
//! machine took.

use std::cell::Cell;
use std::time::{Duration, Instant};

/// Lateness within this is the timer's grain and slack, not counted.
const GRACE: Duration = Duration::from_millis(1);

thread_local! {
    static LATE_NS: Cell<u64> = const { Cell::new(0) };
}

/// Sleeps `d` and counts how much longer than `d` (less [`GRACE`]) it took.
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

/// Nanoseconds this thread's timed waits have woken late, in all (less [`GRACE`] each).
pub fn late_ns() -> u64 {
    LATE_NS.with(Cell::get)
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
}
