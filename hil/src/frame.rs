//! The sensor board's serial frame, v1: one retina sample per frame, little-endian, 42 bytes.
//!
//! | offset | size | field | notes |
//! |---|---|---|---|
//! | 0 | 2 | sync | `0xA5 0x5A` |
//! | 2 | 1 | version | `1` |
//! | 3 | 1 | flags | bit 0 `RESTART`: first frame after the board (re)started or reconnected; other bits 0 |
//! | 4 | 4 | seq | u32, +1 per sample taken (dropped samples leave gaps), wraps |
//! | 8 | 8 | t_us | u64, sample time in µs of the board's clock |
//! | 16 | 24 | codes | 12 × u16, pixel p0..p11, 10-bit ADC code (0..=1023; value = code / 1023) |
//! | 40 | 2 | crc | CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0) of bytes 2..40 |
//!
//! The decoder ([`FrameDecoder`]) is sans-I/O: push bytes in, poll frames out. It resynchronises on the
//! sync word after garbage or a corrupt frame, and counts what it had to throw away.

use crate::sample::{N_PIXELS, Sample};

/// Sync word, first byte then second.
pub const SYNC: [u8; 2] = [0xA5, 0x5A];
/// Frame version this module writes and reads.
pub const VERSION: u8 = 1;
/// Encoded size, bytes.
pub const FRAME_LEN: usize = 42;
/// Flag: first frame after a (re)start or reconnection (a sequence jump there is not a gap).
pub const FLAG_RESTART: u8 = 0x01;

/// One decoded (or to-be-encoded) frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame {
    /// Flags (`FLAG_RESTART`).
    pub flags: u8,
    /// Sequence number.
    pub seq: u32,
    /// Sample time, µs.
    pub t_us: u64,
    /// 10-bit codes of p0..p11 (a code above 1023 is a sensor glitch the frame carries faithfully).
    pub codes: [u16; N_PIXELS],
}

/// CRC-16/CCITT-FALSE (check value of "123456789" = 0x29B1).
pub fn crc16_ccitt_false(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in data {
        crc ^= u16::from(b) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

impl Frame {
    /// Encode to the wire layout.
    pub fn encode(&self) -> [u8; FRAME_LEN] {
        let mut b = [0u8; FRAME_LEN];
        b[0..2].copy_from_slice(&SYNC);
        b[2] = VERSION;
        b[3] = self.flags;
        b[4..8].copy_from_slice(&self.seq.to_le_bytes());
        b[8..16].copy_from_slice(&self.t_us.to_le_bytes());
        for (k, c) in self.codes.iter().enumerate() {
            b[16 + 2 * k..18 + 2 * k].copy_from_slice(&c.to_le_bytes());
        }
        let crc = crc16_ccitt_false(&b[2..FRAME_LEN - 2]);
        b[FRAME_LEN - 2..].copy_from_slice(&crc.to_le_bytes());
        b
    }

    /// Decode a 42-byte candidate; None when the sync, version or CRC is wrong.
    pub fn decode(b: &[u8]) -> Option<Frame> {
        if b.len() < FRAME_LEN || b[0..2] != SYNC || b[2] != VERSION {
            return None;
        }
        let crc = u16::from_le_bytes([b[FRAME_LEN - 2], b[FRAME_LEN - 1]]);
        if crc != crc16_ccitt_false(&b[2..FRAME_LEN - 2]) {
            return None;
        }
        let mut codes = [0u16; N_PIXELS];
        for (k, c) in codes.iter_mut().enumerate() {
            *c = u16::from_le_bytes([b[16 + 2 * k], b[17 + 2 * k]]);
        }
        let mut seq = [0u8; 4];
        seq.copy_from_slice(&b[4..8]);
        let mut t = [0u8; 8];
        t.copy_from_slice(&b[8..16]);
        Some(Frame {
            flags: b[3],
            seq: u32::from_le_bytes(seq),
            t_us: u64::from_le_bytes(t),
            codes,
        })
    }

    /// The frame as a sample (`t_s = t_us / 1e6`, values `code / 1023`; invalid codes give values > 1).
    pub fn sample(&self) -> Sample {
        Sample::from_codes(self.t_us as f64 * 1e-6, &self.codes)
    }
}

/// What the decoder had to throw away or noticed missing.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Good frames decoded.
    pub frames: u64,
    /// Candidates at a sync word with a bad version or CRC (corrupt frames, or a false sync in garbage).
    pub corrupt: u64,
    /// Bytes discarded while looking for a sync word (garbage, or the remains of corrupt frames).
    pub skipped_bytes: u64,
    /// Sequence gaps: times the sequence number did not follow the previous frame's.
    pub seq_gaps: u64,
    /// Frames missing according to the sequence numbers (sum of the forward gaps).
    pub missing_frames: u64,
    /// Sequence going backwards or restarting without the `RESTART` flag.
    pub seq_resets: u64,
}

/// Streaming frame decoder. Push bytes with [`FrameDecoder::push`], pull frames with
/// [`FrameDecoder::poll`] until it returns None.
#[derive(Debug, Clone, Default)]
pub struct FrameDecoder {
    buf: Vec<u8>,
    pos: usize,
    last_seq: Option<u32>,
    stats: DecoderStats,
}

impl FrameDecoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Counters so far.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Append received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        if self.pos > 0 && self.pos >= self.buf.len() / 2 {
            self.buf.drain(..self.pos);
            self.pos = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// The next complete good frame, if the bytes pushed so far contain one.
    #[must_use]
    pub fn poll(&mut self) -> Option<Frame> {
        loop {
            let rest = &self.buf[self.pos..];
            let Some(i) = rest.windows(2).position(|w| w == SYNC) else {
                // Keep a trailing first sync byte: its partner may be in the next push.
                let keep = usize::from(rest.last() == Some(&SYNC[0]));
                let drop = rest.len() - keep;
                self.stats.skipped_bytes += drop as u64;
                self.pos += drop;
                return None;
            };
            self.stats.skipped_bytes += i as u64;
            self.pos += i;
            if self.buf.len() - self.pos < FRAME_LEN {
                return None;
            }
            match Frame::decode(&self.buf[self.pos..self.pos + FRAME_LEN]) {
                Some(f) => {
                    self.pos += FRAME_LEN;
                    self.account(&f);
                    return Some(f);
                }
                None => {
                    self.stats.corrupt += 1;
                    self.stats.skipped_bytes += 1;
                    self.pos += 1;
                }
            }
        }
    }

    fn account(&mut self, f: &Frame) {
        self.stats.frames += 1;
        if let Some(last) = self.last_seq
            && f.flags & FLAG_RESTART == 0
            && f.seq != last.wrapping_add(1)
        {
            let ahead = f.seq.wrapping_sub(last.wrapping_add(1));
            if ahead < u32::MAX / 2 {
                self.stats.seq_gaps += 1;
                self.stats.missing_frames += u64::from(ahead);
            } else {
                self.stats.seq_resets += 1;
            }
        }
        self.last_seq = Some(f.seq);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_check_value() {
        assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
    }

    #[test]
    fn golden_frame_layout() {
        let f = Frame {
            flags: FLAG_RESTART,
            seq: 0x0403_0201,
            t_us: 0x0C0B_0A09_0807_0605,
            codes: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 1023, 0x0201],
        };
        let b = f.encode();
        assert_eq!(&b[0..4], &[0xA5, 0x5A, 1, 1]);
        assert_eq!(&b[4..8], &[1, 2, 3, 4]);
        assert_eq!(&b[8..16], &[5, 6, 7, 8, 9, 10, 11, 12]);
        assert_eq!(&b[16..20], &[0, 0, 1, 0]);
        assert_eq!(&b[36..40], &[0xFF, 0x03, 0x01, 0x02]);
        let crc = crc16_ccitt_false(&b[2..40]);
        assert_eq!(&b[40..42], &crc.to_le_bytes());
        assert_eq!(Frame::decode(&b), Some(f));
    }
}
