//! Inbound MAVLink framing for byte streams (serial, pty, TCP) and datagrams (UDP).
//!
//! Bytes go in with [`Framer::push`]; complete, CRC-valid messages come out of
//! [`Framer::next_message`]. The framer finds a v2 (0xFD) or v1 (0xFE) start byte, computes the
//! frame length from the header, checks the CRC itself (with the dialect's CRC_EXTRA), then
//! parses exactly that slice with [`mavlink::MavlinkReader`]. Anything else is skipped one byte
//! at a time, so a real frame behind junk is never lost, and counted in [`Framer::bad_frames`].

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, Message};

use super::Inbound;
use crate::signing::SignatureBlock;

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
const IFLAG_SIGNED: u8 = 0x01;
const IFLAG_SYSID32: u8 = 0x02;
const SIGNATURE_LEN: usize = 13;
/// More buffered than this without a frame means nobody drains us or a peer floods junk.
const MAX_BUFFERED: usize = 64 * 1024;

/// Incremental MAVLink frame extractor. See the module docs.
#[derive(Debug, Default)]
pub struct Framer {
    buf: Vec<u8>,
    /// Currently inside a run of skipped bytes (a run counts once, plus once per failed frame).
    in_junk: bool,
    bad: u64,
}

enum Candidate {
    /// Not enough bytes yet to decide.
    Incomplete,
    /// Not a frame start: skip one byte.
    Bad,
    /// A complete frame of this many bytes, with this message id and CRC span end.
    Frame {
        len: usize,
        msg_id: u32,
        crc_at: usize,
    },
}

impl Framer {
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends inbound bytes.
    pub fn push(&mut self, data: &[u8]) {
        if self.buf.len() + data.len() > MAX_BUFFERED {
            // Keep the newest bytes; the discarded ones count as one junk run.
            self.skip_junk(self.buf.len());
            if data.len() > MAX_BUFFERED {
                self.buf
                    .extend_from_slice(&data[data.len() - MAX_BUFFERED..]);
                return;
            }
        }
        self.buf.extend_from_slice(data);
    }

    /// Number of bad frames / junk runs seen so far.
    pub fn bad_frames(&self) -> u64 {
        self.bad
    }

    /// Bytes waiting (an incomplete frame, or frames not yet taken).
    pub fn buffered(&self) -> usize {
        self.buf.len()
    }

    /// Ends a datagram: whatever remains cannot be completed by later datagrams.
    pub fn end_datagram(&mut self) {
        if !self.buf.is_empty() {
            let n = self.buf.len();
            self.skip_junk(n);
        }
        self.in_junk = false;
    }

    /// Discards everything buffered (e.g. after the stream was re-opened).
    pub fn reset(&mut self) {
        self.buf.clear();
        self.in_junk = false;
    }

    fn skip_junk(&mut self, n: usize) {
        if n == 0 {
            return;
        }
        if !self.in_junk {
            self.bad += 1;
            self.in_junk = true;
        }
        self.buf.drain(..n.min(self.buf.len()));
    }

    fn reject_candidate(&mut self, n: usize) {
        self.bad += 1;
        self.in_junk = true;
        self.buf.drain(..n.min(self.buf.len()));
    }

    fn candidate(&self) -> Candidate {
        let b = &self.buf;
        match b.first() {
            Some(&STX_V2) => {
                if b.len() < 3 {
                    return Candidate::Incomplete;
                }
                let flags = b[2];
                if flags & !(IFLAG_SIGNED | IFLAG_SYSID32) != 0 {
                    return Candidate::Bad;
                }
                let header = if flags & IFLAG_SYSID32 != 0 { 13 } else { 10 };
                let payload = usize::from(b[1]);
                let sig = if flags & IFLAG_SIGNED != 0 {
                    SIGNATURE_LEN
                } else {
                    0
                };
                let len = header + payload + 2 + sig;
                if b.len() < len {
                    return Candidate::Incomplete;
                }
                let id_at = header - 3;
                let msg_id = u32::from_le_bytes([b[id_at], b[id_at + 1], b[id_at + 2], 0]);
                Candidate::Frame {
                    len,
                    msg_id,
                    crc_at: header + payload,
                }
            }
            Some(&STX_V1) => {
                if b.len() < 2 {
                    return Candidate::Incomplete;
                }
                let payload = usize::from(b[1]);
                let len = 6 + payload + 2;
                if b.len() < len {
                    return Candidate::Incomplete;
                }
                Candidate::Frame {
                    len,
                    msg_id: u32::from(b[5]),
                    crc_at: 6 + payload,
                }
            }
            _ => Candidate::Bad,
        }
    }

    /// The next complete, valid inbound message, if the buffer holds one.
    pub fn next_message(&mut self) -> Option<(MavHeader, MavMessage)> {
        self.next_frame().map(|i| (i.header, i.msg))
    }

    /// The same with the frame's signature block, if it is signed.
    pub fn next_frame(&mut self) -> Option<Inbound> {
        loop {
            // Find a start byte; everything before it is junk.
            match self.buf.iter().position(|&x| x == STX_V1 || x == STX_V2) {
                None => {
                    let n = self.buf.len();
                    self.skip_junk(n);
                    return None;
                }
                Some(p) => self.skip_junk(p),
            }
            match self.candidate() {
                Candidate::Incomplete => return None,
                Candidate::Bad => self.reject_candidate(1),
                Candidate::Frame {
                    len,
                    msg_id,
                    crc_at,
                } => {
                    let frame = &self.buf[..len];
                    let known = MavMessage::default_message_from_id(msg_id).is_some();
                    let crc_ok = known && {
                        let want = u16::from_le_bytes([frame[crc_at], frame[crc_at + 1]]);
                        mavlink::calculate_crc(&frame[1..crc_at], MavMessage::extra_crc(msg_id))
                            == want
                    };
                    if !crc_ok {
                        // Unknown id or corrupted: resync one byte further.
                        self.reject_candidate(1);
                        continue;
                    }
                    let mut rd = mavlink::MavlinkReader::with_capacity(len, frame);
                    let parsed = rd.read_any_message::<MavMessage>();
                    match parsed {
                        Ok((header, msg)) => {
                            let signature = SignatureBlock::of_frame(frame);
                            self.buf.drain(..len);
                            self.in_junk = false;
                            return Some(Inbound {
                                header,
                                msg,
                                signature,
                            });
                        }
                        // A CRC-valid frame we cannot decode (bad enum value…): skip it whole.
                        Err(_) => self.reject_candidate(len),
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::test_util::*;

    #[test]
    fn clean_stream_parses_every_frame_even_split_bytewise() {
        let mut bytes = Vec::new();
        for i in 0..5u8 {
            bytes.extend(frame(ours(i), &heartbeat()));
            bytes.extend(frame(gcs(i), &command_long()));
        }
        let mut f = Framer::new();
        let mut got = Vec::new();
        for b in &bytes {
            f.push(std::slice::from_ref(b));
            while let Some(m) = f.next_message() {
                got.push(m);
            }
        }
        assert_eq!(got.len(), 10);
        assert_eq!(f.bad_frames(), 0);
        assert_eq!(got[9].0, gcs(4));
        assert!(matches!(got[9].1, MavMessage::COMMAND_LONG(_)));
        assert_eq!(f.buffered(), 0);
    }

    #[test]
    fn garbage_and_corruption_are_counted_and_resynced() {
        let good = frame(gcs(7), &command_long());
        let mut corrupt = frame(ours(1), &heartbeat());
        let k = corrupt.len() - 3;
        corrupt[k] ^= 0x55; // payload byte: CRC fails
        let mut truncated = frame(ours(2), &heartbeat());
        truncated.truncate(8);

        let mut bytes = vec![0x00, 0x13, 0x37, 0xFD, 0x02, 0x99, 0xFE, 0x01]; // STX-like junk
        bytes.extend(&corrupt);
        bytes.extend(&truncated);
        bytes.extend(&good);
        bytes.extend(&[0xAA; 20]);
        bytes.extend(&good);

        let mut f = Framer::new();
        f.push(&bytes);
        let mut got = Vec::new();
        while let Some(m) = f.next_message() {
            got.push(m);
        }
        assert_eq!(got.len(), 2, "both good frames survive");
        assert!(
            got.iter().all(|(h, m)| *h == gcs(7)
                && matches!(m, MavMessage::COMMAND_LONG(d) if d.param1 == 106.0))
        );
        // junk run, bad flags candidate, v1 candidate, corrupt frame, truncated frame, tail junk...
        assert!(f.bad_frames() >= 3, "bad = {}", f.bad_frames());
    }

    #[test]
    fn v1_frames_and_unknown_ids_and_bad_flags() {
        let mut v1 = Vec::new();
        assert!(mavlink::write_v1_msg(&mut v1, gcs(3), &heartbeat()).is_ok());
        // A well-formed v2 frame with an unknown message id (0xABCDEF).
        let mut unknown = frame(ours(0), &heartbeat());
        unknown[7] = 0xEF;
        unknown[8] = 0xCD;
        unknown[9] = 0xAB;
        let mut bytes = unknown.clone();
        bytes.extend(&v1);
        let mut f = Framer::new();
        f.push(&bytes);
        let got = f.next_message();
        assert!(matches!(got, Some((h, MavMessage::HEARTBEAT(_))) if h == gcs(3)));
        assert!(f.bad_frames() >= 1);
        assert!(f.next_message().is_none());
    }

    #[test]
    fn signed_frame_length_is_honoured() {
        // Mark a frame as signed and append a 13-byte (unverified) signature; the CRC covers
        // the flags, so recompute it.
        let mut fr = frame(ours(9), &heartbeat());
        fr[2] |= 0x01;
        let n = fr.len();
        let crc = mavlink::calculate_crc(&fr[1..n - 2], MavMessage::extra_crc(0));
        fr[n - 2..].copy_from_slice(&crc.to_le_bytes());
        fr.extend([0u8; 13]);
        let mut bytes = fr.clone();
        bytes.extend(frame(gcs(1), &command_long()));
        let mut f = Framer::new();
        f.push(&bytes);
        assert!(matches!(f.next_message(), Some((h, MavMessage::HEARTBEAT(_))) if h == ours(9)));
        assert!(matches!(f.next_message(), Some((h, MavMessage::COMMAND_LONG(_))) if h == gcs(1)));
        assert_eq!(f.bad_frames(), 0);
    }

    #[test]
    fn datagram_leftovers_are_dropped() {
        let good = frame(gcs(1), &command_long());
        let mut f = Framer::new();
        f.push(&good[..good.len() - 1]);
        assert!(f.next_message().is_none());
        f.end_datagram();
        assert_eq!(f.bad_frames(), 1);
        f.push(&good);
        assert!(f.next_message().is_some());
    }

    #[test]
    fn flood_of_junk_stays_bounded() {
        let mut f = Framer::new();
        let junk = vec![0x42u8; 10_000];
        for _ in 0..20 {
            f.push(&junk);
        }
        assert!(f.buffered() <= MAX_BUFFERED);
        assert!(f.next_message().is_none());
        assert_eq!(f.buffered(), 0);
    }
}
