//! File outputs: `file:PATH` (raw frames back to back) and `tlog:PATH` (each frame preceded by
//! a big-endian u64 timestamp in µs, the MAVProxy/QGroundControl layout). Output only.
//!
//! Buffered; flushed about once a second while running (so a crash loses little) and by
//! [`Link::flush`] at the end. A write error is counted and logged rate-limited in `send`;
//! `flush` reports it as an error.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::time::{Duration, Instant};

use super::{Inbound, Link, LinkError, LinkStats, WarnGate};

const FLUSH_EVERY: Duration = Duration::from_secs(1);

/// A raw or tlog MAVLink file.
pub struct FileLink {
    conn: String,
    tlog: bool,
    out: BufWriter<File>,
    stats: LinkStats,
    /// tlog: the record (timestamp + frame) assembled, so it is written in one piece.
    tx: Vec<u8>,
    last_flush: Instant,
    warn: WarnGate,
}

impl FileLink {
    /// Creates (truncates) `path`. `tlog` selects the timestamped layout.
    pub fn create(path: &str, tlog: bool) -> Result<Self, LinkError> {
        let conn = format!("{}:{path}", if tlog { "tlog" } else { "file" });
        let file = File::create(path).map_err(|source| LinkError::Open {
            conn: conn.clone(),
            source,
        })?;
        Ok(FileLink {
            conn,
            tlog,
            out: BufWriter::with_capacity(64 * 1024, file),
            stats: LinkStats::default(),
            tx: Vec::with_capacity(310),
            last_flush: Instant::now(),
            warn: WarnGate::default(),
        })
    }
}

impl Link for FileLink {
    fn send(&mut self, t_us: u64, frame: &[u8]) -> Result<bool, LinkError> {
        let record = if self.tlog {
            // Timestamp first, in the same buffer, so record and frame are written together.
            self.tx.clear();
            self.tx.extend_from_slice(&t_us.to_be_bytes());
            self.tx.extend_from_slice(frame);
            &self.tx[..]
        } else {
            frame
        };
        let mut res = self.out.write_all(record);
        let len = record.len() as u64;
        if res.is_ok() && self.last_flush.elapsed() >= FLUSH_EVERY {
            self.last_flush = Instant::now();
            res = self.out.flush();
        }
        match res {
            Ok(()) => {
                self.stats.frames_sent += 1;
                self.stats.bytes_sent += len;
                Ok(true)
            }
            Err(e) => {
                self.stats.send_errors += 1;
                if let Some(n) = self.warn.ready() {
                    tracing::warn!(link = %self.conn, suppressed = n, "write failed: {e}");
                }
                Ok(false)
            }
        }
    }

    fn try_recv_frame(&mut self) -> Option<Inbound> {
        None
    }

    fn describe(&self) -> String {
        self.conn.clone()
    }

    fn stats(&self) -> LinkStats {
        self.stats
    }

    fn flush(&mut self) -> Result<(), LinkError> {
        self.last_flush = Instant::now();
        self.out.flush().map_err(|source| LinkError::Io {
            conn: self.conn.clone(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use crate::link::test_util::*;
    use crate::link::{ConnSpec, open};

    fn tmp(name: &str) -> String {
        let dir = std::env::temp_dir().join(format!("totflow-link-{}", std::process::id()));
        let _ = std::fs::create_dir_all(&dir);
        dir.join(name).to_string_lossy().into_owned()
    }

    #[test]
    fn raw_file_decodes() {
        let path = tmp("raw.bin");
        let mut link = match open(&ConnSpec::File { path: path.clone() }, false) {
            Ok(o) => o.link,
            Err(e) => panic!("{e}"),
        };
        for i in 0..10u8 {
            assert_eq!(
                link.send(123, &frame(ours(i), &heartbeat())).ok(),
                Some(true)
            );
        }
        assert!(link.flush().is_ok());
        assert!(link.try_recv().is_none());
        let bytes = std::fs::read(&path).unwrap_or_default();
        assert_eq!(link.stats().bytes_sent, bytes.len() as u64);
        let got = decode_all(&bytes);
        assert_eq!(got.len(), 10);
        assert!(got.iter().all(|(h, m)| is_heartbeat_from_us(h, m)));
        assert_eq!(got[9].0.sequence, 9);
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn tlog_has_be_timestamps_before_each_frame() {
        let path = tmp("x.tlog");
        let mut link = match open(&ConnSpec::Tlog { path: path.clone() }, false) {
            Ok(o) => o.link,
            Err(e) => panic!("{e}"),
        };
        let t0 = 1_765_000_000_000_000u64;
        for i in 0..5u64 {
            let msg = if i % 2 == 0 {
                heartbeat()
            } else {
                command_long()
            };
            assert_eq!(
                link.send(t0 + i * 10_000, &frame(ours(i as u8), &msg)).ok(),
                Some(true)
            );
        }
        assert!(link.flush().is_ok());
        let bytes = std::fs::read(&path).unwrap_or_default();
        let mut at = 0;
        let mut n = 0u64;
        while at < bytes.len() {
            let mut ts = [0u8; 8];
            ts.copy_from_slice(&bytes[at..at + 8]);
            assert_eq!(u64::from_be_bytes(ts), t0 + n * 10_000);
            let len = 10 + usize::from(bytes[at + 9]) + 2;
            let got = decode_all(&bytes[at + 8..at + 8 + len]);
            assert_eq!(got.len(), 1);
            assert_eq!(got[0].0, ours(n as u8));
            at += 8 + len;
            n += 1;
        }
        assert_eq!(n, 5);
        let _ = std::fs::remove_file(&path);
    }
}
