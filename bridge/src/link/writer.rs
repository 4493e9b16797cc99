//! Frame-atomic writes to a byte stream that may take only part of a frame (a non-blocking
//! socket, a tty queue). The rest of a partially written frame is kept and completed before any
//! new frame, so the peer's byte stream stays well framed; a frame that cannot start now is
//! dropped by the caller (backpressure) rather than queued.

use std::io::{self, Write};

use super::is_transient;

/// The result of one [`PartialWriter`] call.
#[derive(Debug)]
pub(crate) enum WriteOutcome {
    /// The frame went out (perhaps only its beginning: the rest is kept and goes first).
    Sent,
    /// Nothing of the frame went out: the stream is full (or an earlier rest is still pending).
    Backpressure,
    /// A transport error (anything but WouldBlock/TimedOut/Interrupted).
    Failed(io::Error),
}

/// Keeps the unwritten rest of the last frame. One per stream.
#[derive(Debug, Default)]
pub(crate) struct PartialWriter {
    pending: Vec<u8>,
}

/// Writes as much of `data` as the stream takes now: `(written, Ok)` when it is all written or
/// the stream is full, `(written, Err)` on a transport error (`Ok(0)` counts as one, as in
/// `write_all`: the stream cannot take bytes any more).
fn write_some<W: Write + ?Sized>(w: &mut W, data: &[u8]) -> (usize, io::Result<()>) {
    let mut done = 0;
    while done < data.len() {
        match w.write(&data[done..]) {
            Ok(0) => {
                return (
                    done,
                    Err(io::Error::new(io::ErrorKind::WriteZero, "wrote 0 bytes")),
                );
            }
            Ok(n) => done += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) if is_transient(&e) => break,
            Err(e) => return (done, Err(e)),
        }
    }
    (done, Ok(()))
}

impl PartialWriter {
    pub(crate) fn new() -> Self {
        Self::default()
    }

    /// Completes a pending rest: `Sent` when nothing is pending any more.
    pub(crate) fn finish<W: Write + ?Sized>(&mut self, w: &mut W) -> WriteOutcome {
        if self.pending.is_empty() {
            return WriteOutcome::Sent;
        }
        let (n, res) = write_some(w, &self.pending);
        self.pending.drain(..n);
        match res {
            Err(e) => WriteOutcome::Failed(e),
            Ok(()) if self.pending.is_empty() => WriteOutcome::Sent,
            Ok(()) => WriteOutcome::Backpressure,
        }
    }

    /// Completes a pending rest, then writes `frame` (one complete frame), keeping what did not
    /// fit. After `Backpressure` nothing of `frame` was written.
    pub(crate) fn write_frame<W: Write + ?Sized>(
        &mut self,
        w: &mut W,
        frame: &[u8],
    ) -> WriteOutcome {
        match self.finish(w) {
            WriteOutcome::Sent => {}
            other => return other,
        }
        let (n, res) = write_some(w, frame);
        if n > 0 {
            // Even after an error: if the stream survives, its next bytes must end this frame.
            self.pending.extend_from_slice(&frame[n..]);
        }
        match res {
            Err(e) => WriteOutcome::Failed(e),
            Ok(()) if n == 0 => WriteOutcome::Backpressure,
            Ok(()) => WriteOutcome::Sent,
        }
    }

    /// Forgets the pending rest (the stream it belonged to is gone).
    pub(crate) fn clear(&mut self) {
        self.pending.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Takes at most `room` bytes, then WouldBlock; or fails with `fail`.
    struct Pipe {
        out: Vec<u8>,
        room: usize,
        fail: Option<io::ErrorKind>,
    }

    impl Write for Pipe {
        fn write(&mut self, data: &[u8]) -> io::Result<usize> {
            if let Some(k) = self.fail {
                return Err(io::Error::from(k));
            }
            if self.room == 0 {
                return Err(io::Error::from(io::ErrorKind::WouldBlock));
            }
            // At most 3 bytes per call, to exercise the loop.
            let n = data.len().min(self.room).min(3);
            self.out.extend_from_slice(&data[..n]);
            self.room -= n;
            Ok(n)
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn partial_frames_are_completed_before_new_ones() {
        let mut p = Pipe {
            out: Vec::new(),
            room: 5,
            fail: None,
        };
        let mut w = PartialWriter::new();
        let a = [1u8; 8];
        let b = [2u8; 8];
        assert!(matches!(w.write_frame(&mut p, &a), WriteOutcome::Sent));
        assert_eq!(p.out.len(), 5);
        // The rest of `a` does not fit yet: `b` is refused whole.
        p.room = 2;
        assert!(matches!(
            w.write_frame(&mut p, &b),
            WriteOutcome::Backpressure
        ));
        p.room = 100;
        assert!(matches!(w.finish(&mut p), WriteOutcome::Sent));
        assert!(matches!(w.write_frame(&mut p, &b), WriteOutcome::Sent));
        let mut want = a.to_vec();
        want.extend_from_slice(&b);
        assert_eq!(p.out, want);
        // Full: nothing goes, nothing is kept.
        p.room = 0;
        assert!(matches!(
            w.write_frame(&mut p, &a),
            WriteOutcome::Backpressure
        ));
        assert!(w.pending.is_empty());
        p.fail = Some(io::ErrorKind::BrokenPipe);
        assert!(matches!(w.write_frame(&mut p, &a), WriteOutcome::Failed(_)));
    }
}
