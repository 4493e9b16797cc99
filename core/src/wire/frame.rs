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
//! [`FrameDecoder`] is sans-I/O and allocation-free (one frame's worth of buffer): push bytes in,
//! frames come out. It resynchronises on the sync word after garbage or a corrupt frame (the bytes
//! of a rejected candidate are scanned again, so a real frame behind a false sync is not lost) and
//! counts what it had to throw away.

use crate::estimator::Sample;
use crate::retina::N_PIXELS;
use crate::time::TimeUs;

/// Sync word, first byte then second.
pub const SYNC: [u8; 2] = [0xA5, 0x5A];
/// Frame version this module writes and reads.
pub const VERSION: u8 = 1;
/// Encoded size, bytes.
pub const FRAME_LEN: usize = 42;
/// Flag: first frame after a (re)start or reconnection — a new time base, and a sequence jump
/// there is not a gap.
pub const FLAG_RESTART: u8 = 0x01;
/// Full-scale code of the 10-bit ADC: code `c` is the normalised value `c / ADC_FULL_SCALE`.
pub const ADC_FULL_SCALE: u16 = 1023;

/// One decoded (or to-be-encoded) frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame {
    /// Flags ([`FLAG_RESTART`]).
    pub flags: u8,
    /// Sequence number.
    pub seq: u32,
    /// Sample time, µs of the board's clock.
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

/// The normalised value of a 10-bit code (codes above full scale give values above 1, which the
/// estimator rejects as bad input).
pub fn code_value(code: u16) -> f32 {
    f32::from(code) / f32::from(ADC_FULL_SCALE)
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

    /// Decode a 42-byte candidate; `None` when the length, sync, version or CRC is wrong.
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

    /// Whether this frame starts a new time base (the board restarted or reconnected).
    pub fn is_restart(&self) -> bool {
        self.flags & FLAG_RESTART != 0
    }

    /// The frame as a sample: `t` = `t_us` (saturated to `i64`), values `code / 1023`.
    pub fn sample(&self) -> Sample {
        let mut px = [0.0f32; N_PIXELS];
        for (v, &c) in px.iter_mut().zip(&self.codes) {
            *v = code_value(c);
        }
        Sample {
            t: TimeUs(i64::try_from(self.t_us).unwrap_or(i64::MAX)),
            px,
        }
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

/// Streaming frame decoder with a fixed 42-byte buffer: [`FrameDecoder::push`] one byte at a
/// time, or iterate [`FrameDecoder::frames`] over a received chunk.
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    buf: [u8; FRAME_LEN],
    len: usize,
    last_seq: Option<u32>,
    stats: DecoderStats,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    /// An empty decoder.
    pub const fn new() -> Self {
        FrameDecoder {
            buf: [0; FRAME_LEN],
            len: 0,
            last_seq: None,
            stats: DecoderStats {
                frames: 0,
                corrupt: 0,
                skipped_bytes: 0,
                seq_gaps: 0,
                missing_frames: 0,
                seq_resets: 0,
            },
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Bytes of a partial frame held (0 when hunting for a sync word).
    pub fn buffered(&self) -> usize {
        self.len
    }

    /// Forgets a partial frame (e.g. when the port was lost): its bytes count as skipped.
    pub fn discard_partial(&mut self) {
        self.stats.skipped_bytes += self.len as u64;
        self.len = 0;
    }

    /// Frames completed by the bytes of `data`, in order.
    pub fn frames<'a>(&'a mut self, data: &'a [u8]) -> Frames<'a> {
        Frames { dec: self, data }
    }

    /// Takes one byte; returns the frame it completes, if any.
    pub fn push(&mut self, b: u8) -> Option<Frame> {
        match self.len {
            0 => {
                if b == SYNC[0] {
                    self.buf[0] = b;
                    self.len = 1;
                } else {
                    self.stats.skipped_bytes += 1;
                }
                return None;
            }
            1 => {
                if b == SYNC[1] {
                    self.buf[1] = b;
                    self.len = 2;
                } else {
                    // The held first sync byte was garbage; this one may start a frame.
                    self.stats.skipped_bytes += 1;
                    self.len = 0;
                    return self.push(b);
                }
                return None;
            }
            _ => {}
        }
        self.buf[self.len] = b;
        self.len += 1;
        if self.len == 3 && b != VERSION {
            self.reject();
            return None;
        }
        if self.len < FRAME_LEN {
            return None;
        }
        match Frame::decode(&self.buf) {
            Some(f) => {
                self.len = 0;
                self.account(&f);
                Some(f)
            }
            None => {
                self.reject();
                None
            }
        }
    }

    /// A candidate failed: count it, drop its first byte and scan the rest again.
    fn reject(&mut self) {
        self.stats.corrupt += 1;
        self.stats.skipped_bytes += 1;
        let n = self.len;
        let held = self.buf;
        self.len = 0;
        for &b in &held[1..n] {
            // Fewer than FRAME_LEN bytes: re-pushing them cannot complete a frame.
            let _ = self.push(b);
        }
    }

    fn account(&mut self, f: &Frame) {
        self.stats.frames += 1;
        if let Some(last) = self.last_seq
            && !f.is_restart()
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

/// Iterator over the frames a chunk of bytes completes ([`FrameDecoder::frames`]). Bytes not
/// consumed when it is dropped are lost: drain it.
pub struct Frames<'a> {
    dec: &'a mut FrameDecoder,
    data: &'a [u8],
}

impl Iterator for Frames<'_> {
    type Item = Frame;
    fn next(&mut self) -> Option<Frame> {
        while let Some((&b, rest)) = self.data.split_first() {
            self.data = rest;
            if let Some(f) = self.dec.push(b) {
                return Some(f);
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec::Vec;

    fn frame(seq: u32) -> Frame {
        Frame {
            flags: 0,
            seq,
            t_us: 1_000 * seq as u64,
            codes: [seq as u16 & 1023; N_PIXELS],
        }
    }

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
        assert!(f.is_restart());
        let s = f.sample();
        assert_eq!(s.t, TimeUs(0x0C0B_0A09_0807_0605));
        assert_eq!(s.px[10], 1.0);
        assert_eq!(s.px[11], 513.0 / 1023.0);
        assert!(
            code_value(2000) > 1.0,
            "a glitch code stays visible as a bad value"
        );
    }

    #[test]
    fn resynchronises_after_garbage_false_syncs_and_corruption() {
        let mut bytes = Vec::new();
        bytes.extend_from_slice(&[0x00, 0xA5, 0xA5, 0x5A, 0x07]); // false sync, bad version
        bytes.extend_from_slice(&frame(1).encode());
        let mut bad = frame(2).encode();
        bad[20] ^= 0xFF;
        bytes.extend_from_slice(&bad);
        // A false sync whose 42-byte window swallows the start of a real frame.
        bytes.extend_from_slice(&[0xA5, 0x5A, 1, 0, 9, 9]);
        bytes.extend_from_slice(&frame(3).encode());
        bytes.push(0xA5); // a trailing first sync byte waits for its partner
        let mut d = FrameDecoder::new();
        let got: Vec<u32> = d.frames(&bytes).map(|f| f.seq).collect();
        assert_eq!(got, [1, 3]);
        let s = d.stats();
        assert_eq!(s.frames, 2);
        assert_eq!(s.corrupt, 3, "{s:?}");
        assert_eq!(s.missing_frames, 1);
        assert_eq!(d.buffered(), 1);
        // Split anywhere: the same frames.
        for cut in 0..bytes.len() {
            let mut d = FrameDecoder::new();
            let mut got: Vec<u32> = d.frames(&bytes[..cut]).map(|f| f.seq).collect();
            got.extend(d.frames(&bytes[cut..]).map(|f| f.seq));
            assert_eq!(got, [1, 3], "cut at {cut}");
        }
    }

    #[test]
    fn restart_flag_is_not_a_gap() {
        let mut d = FrameDecoder::new();
        let mut r = frame(100);
        r.flags = FLAG_RESTART;
        let mut bytes = Vec::new();
        for f in [frame(1), frame(2), r, frame(101)] {
            bytes.extend_from_slice(&f.encode());
        }
        assert_eq!(d.frames(&bytes).count(), 4);
        assert_eq!(d.stats().seq_gaps, 0);
        assert_eq!(d.stats().seq_resets, 0);
    }
}
